"""``python -m rm_sim.demos record|import|info``: the demonstrations command line.

    python -m rm_sim.demos record --env Hopper-v5 --episodes 8 --out demos/hopper
    python -m rm_sim.demos import camera_bag/ clip.mp4 demos/mine --env Hopper-v5 [--topic /cam/image_raw]
    python -m rm_sim.demos info demos/hopper [--json]

Each sub-command's flags come from its config dataclass (``--help`` lists them with their docstrings;
``--config FILE.yaml`` supplies values). Bad input ends with one line ``error: ...`` and exit status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from rm_msgs_py.config import parse_args
from rm_msgs_py.errors import ConfigError
from rm_sim.demos.errors import DemoError

COMMANDS = ("record", "import", "info")
USAGE = "usage: python -m rm_sim.demos {record,import,info} [--help] ..."


def _leading_positionals(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split ``argv`` into its leading non-flag arguments and the rest."""
    pos = []
    for i, a in enumerate(argv):
        if a.startswith("-"):
            return pos, list(argv[i:])
        pos.append(a)
    return pos, []


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE + "\n\n" + (__doc__ or ""))
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    prog = f"python -m rm_sim.demos {command}"
    try:
        if command == "record":
            from rm_sim.demos.record import RecordConfig, record

            cfg = parse_args(RecordConfig, rest, prog=prog)
            info = record(cfg)
            print(
                f"wrote {cfg.out}: {len(info.episodes)} episodes, {info.num_frames} frames, {info.frame_rate_hz:g} Hz"
            )
        elif command == "import":
            from rm_sim.demos.importer import ImportConfig, import_demos

            pos, flags = _leading_positionals(rest)
            if len(pos) >= 2:
                flags = ["--sources", *pos[:-1], "--out", pos[-1], *flags]
            elif pos:
                flags = ["--sources", *pos, *flags]
            cfg = parse_args(ImportConfig, flags, prog=prog)
            info = import_demos(cfg)
            print(
                f"wrote {cfg.out}: {len(info.episodes)} episodes, {info.num_frames} frames, {info.frame_rate_hz:g} Hz"
            )
        elif command == "info":
            from rm_sim.demos.info import InfoConfig, run_info

            pos, flags = _leading_positionals(rest)
            if pos:
                flags = ["--path", pos[0], *pos[1:], *flags]
            print(run_info(parse_args(InfoConfig, flags, prog=prog)))
        else:
            print(
                f"{USAGE}\nerror: unknown command {command!r}: expected one of {', '.join(COMMANDS)}",
                file=sys.stderr,
            )
            return 2
    except (DemoError, ConfigError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; nothing was written", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `... info DIR | head`: the reader left; not an error
        sys.stdout = None
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
