"""Score of one module's mutmut run: killed / (mutants - equivalent); survivors go to stderr.

Usage: python bench/mutation_report.py MODULE RESULTS_TXT EQUIVALENT_TXT [--seconds S]

RESULTS_TXT is ``mutmut results --all true`` (lines ``<mutant>: <status>``). EQUIVALENT_TXT lists the mutants
judged equivalent, one per line: ``<mutant>  <one-line reason>`` (``#`` starts a comment). Mutant names carry a
per-function number, so a change to a function renumbers its mutants: re-judge its entries after such a change.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

KILLED = {"killed", "timeout", "caught by type check", "segfault"}


def read_equivalent(path: Path) -> dict[str, str]:
    out = {}
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, _, reason = line.partition(" ")
        out[name] = reason.strip()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("module")
    ap.add_argument("results", type=Path)
    ap.add_argument("equivalent", type=Path)
    ap.add_argument("--seconds", type=float, default=None, help="wall time of the run (for s/mutant)")
    a = ap.parse_args(argv)
    status = {}
    for line in a.results.read_text().splitlines():
        name, sep, st = line.strip().rpartition(": ")
        if sep:
            status[name] = st
    equivalent = read_equivalent(a.equivalent)
    counts = Counter()
    for name, st in sorted(status.items()):
        if st in KILLED:
            counts["killed"] += 1
        elif name in equivalent:
            counts["equivalent"] += 1
            print(f"  {a.module}: equivalent {name}  ({equivalent[name]})", file=sys.stderr)
        else:
            counts["survived"] += 1
            print(f"  {a.module}: SURVIVED {name} [{st}]", file=sys.stderr)
    total = len(status)
    scored = total - counts["equivalent"]
    score = 100.0 * counts["killed"] / scored if scored else float("nan")
    per = f"{a.seconds / total:.2f}" if a.seconds and total else "-"
    print(
        f"{a.module:<15} {total:>8} {counts['killed']:>7} {counts['survived']:>9} {counts['equivalent']:>11}"
        f" {score:>6.1f}% {per:>9}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
