"""``python -m rm_sim.demos record|import|info``: the demonstrations command line.

    python -m rm_sim.demos record --env Hopper-v5 --episodes 8 --out demos/random --expert random
    python -m rm_sim.demos import camera_bag/ clip.mp4 demos/mine --env Hopper-v5 [--topic /cam/image_raw]
    python -m rm_sim.demos info demos/hopper [--json]

Each sub-command's flags come from its config dataclass (``--help`` lists them with their docstrings;
``--config FILE.yaml`` supplies values). Bad input ends with one line ``error: ...`` and exit status 2.
Recording with an expert (the shipped one, a trained one) is ``python -m rm_discriminator.experts.record`` with
the same flags: the experts live in rm_discriminator.
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from collections.abc import Sequence

from rm_msgs_py.config import parse_args
from rm_sim.demos.cli import run_command, wrote

COMMANDS = ("record", "import", "info")
USAGE = "usage: python -m rm_sim.demos {record,import,info} [--help] ..."


def split_positionals(argv: Sequence[str], cls: type) -> tuple[list[str], list[str]]:
    """(positional arguments, flags with their values) of ``argv`` for the config dataclass ``cls``.

    A flag of a bool field takes no value, one of a tuple field takes the values up to the next ``--flag``,
    any other flag one value (as the argparse parser of ``rm_msgs_py.config`` reads them).
    """
    hints = typing.get_type_hints(cls)
    takes: dict[str, int | str] = {"config": 1, "help": 0, "h": 0}
    for f in dataclasses.fields(cls):
        name, tp = f.name.replace("_", "-"), hints[f.name]
        if tp is bool:
            takes[name] = takes["no-" + name] = 0
        elif typing.get_origin(tp) is tuple:
            takes[name] = "+"
        else:
            takes[name] = 1
    pos: list[str] = []
    flags: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        i += 1
        if not arg.startswith("-") or arg == "-":
            pos.append(arg)
            continue
        flags.append(arg)
        name = arg.lstrip("-")
        if "=" in name:
            continue
        n = takes.get(name, 1)
        if n == 1 and i < len(argv):
            flags.append(argv[i])
            i += 1
        elif n == "+":
            while i < len(argv) and not argv[i].startswith("--"):
                flags.append(argv[i])
                i += 1
    return pos, flags


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE + "\n\n" + (__doc__ or ""))
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    prog = f"python -m rm_sim.demos {command}"
    if command not in COMMANDS:
        print(
            f"{USAGE}\nerror: unknown command {command!r}: expected one of {', '.join(COMMANDS)}",
            file=sys.stderr,
        )
        return 2

    def body() -> None:
        if command == "record":
            from rm_sim.demos.record import RecordConfig, record

            cfg = parse_args(RecordConfig, rest, prog=prog)
            info = record(cfg)
            print(wrote(cfg.out, info))
        elif command == "import":
            from rm_sim.demos.importer import ImportConfig, import_demos

            pos, flags = split_positionals(rest, ImportConfig)
            if len(pos) >= 2:
                flags = ["--sources", *pos[:-1], "--out", pos[-1], *flags]
            elif pos:
                flags = ["--sources", *pos, *flags]
            cfg = parse_args(ImportConfig, flags, prog=prog)
            info = import_demos(cfg)
            print(wrote(cfg.out, info))
        elif command == "info":
            from rm_sim.demos.info import InfoConfig, run_info

            pos, flags = split_positionals(rest, InfoConfig)
            if pos:
                flags = ["--path", *pos, *flags]
            print(run_info(parse_args(InfoConfig, flags, prog=prog)))

    return run_command(prog, body)


if __name__ == "__main__":
    sys.exit(main())
