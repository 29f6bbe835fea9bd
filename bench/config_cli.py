"""run_system.py's command line: the hand-written rm_msgs_py.config against tyro on the same RunConfig tree.

    python bench/config_cli.py [--repeats 5]      # tyro must be importable (pip install --target DIR tyro)

Each measurement is a fresh interpreter (what a user waits for), the two engines alternating, so that a loaded
machine slows both alike; the table gives the median wall time of ``--help``, of importing the config classes
alone (the part both pay), and the error text of a bad choice, a bad type and a linked field.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

HAND = "from rm_discriminator.system.orchestrator import build_parser; p = build_parser(); p.parse_args({args!r})"
HAND_PLAN = "from rm_discriminator.system.orchestrator import make_plan; make_plan({args!r})"
TYRO = "import tyro; from rm_discriminator.system.config import RunConfig; tyro.cli(RunConfig, args={args!r})"
IMPORT = "import rm_discriminator.system.config"

CASES = {
    "bad choice": ["--algo.augment", "bogus"],
    "bad type": ["--ppo.update-epochs", "two"],
    "linked field": ["--sim.num-envs", "4"],
}


CPU: dict[str, list[float]] = {}
"""CPU seconds (user + system) of each measured child, by name: what a loaded machine does not inflate."""


def timed(code: str, name: str = "") -> tuple[float, subprocess.CompletedProcess]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if name:
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        CPU.setdefault(name, []).append(cpu)
    return wall, res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    times: dict[str, list[float]] = {"import only": [], "hand-written --help": [], "tyro --help": []}
    for _ in range(args.repeats):
        times["import only"].append(timed(IMPORT, "import only")[0])
        times["hand-written --help"].append(timed(HAND.format(args=["--help"]), "hand-written --help")[0])
        dt, res = timed(TYRO.format(args=["--help"]), "tyro --help")
        if res.returncode != 0:
            raise SystemExit(f"tyro failed: {res.stderr.strip()[-400:]}")
        times["tyro --help"].append(dt)
    print(f"python {sys.version.split()[0]}, {args.repeats} fresh interpreters each, alternating (median s)")
    print(f"  {'':22s} {'wall':>6s} {'(min)':>7s} {'cpu':>6s}")
    for name, values in times.items():
        cpu = statistics.median(CPU[name])
        print(f"  {name:22s} {statistics.median(values):6.3f} ({min(values):.3f}) {cpu:6.3f}")
    base = statistics.median(times["hand-written --help"])
    print(f"  tyro / hand-written   {statistics.median(times['tyro --help']) / base:.2f}x")
    for case, argv in CASES.items():
        _, hand = timed(HAND_PLAN.format(args=[*argv, "--out", "/nonexistent/bench"]))
        _, tyr = timed(TYRO.format(args=argv))
        hand_line = (hand.stderr.strip().splitlines() or [""])[-1].removeprefix(
            "rm_msgs_py.errors.ConfigError: "
        )
        tyro_lines = [
            ln.strip("│ ").strip() for ln in tyr.stderr.splitlines() if "─" not in ln and ln.strip("│ ")
        ]
        print(f"{case}: {' '.join(argv)}")
        print(f"  hand-written: {hand_line}")
        print(f"  tyro        : {' '.join(tyro_lines[:2]) or '(accepted: exit ' + str(tyr.returncode) + ')'}")


if __name__ == "__main__":
    main()
