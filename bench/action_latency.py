"""The policy's batch-1 action (``rm_policy.agent.Agent.act``: stacked frames in, action and log-probability out),
back to back and after a pause as between lockstep frames, optionally against another revision in one run.

    python bench/action_latency.py [--variant rm-nl-nl] [--k 4] [--pause-ms 3] [--baseline-rev REV] [--rounds 3]

Each measurement is a child process on one torch thread (as the policy node runs), untrained weights (the cost does
not depend on them); with ``--baseline-rev`` the children of REV's code (a temporary git worktree) and of this
checkout alternate ``--rounds`` times, and the best round of each side is kept (the machine is shared). The pause
matters: after a few milliseconds asleep, the caches and the branch predictors no longer hold the action's code and
data, and an action costs more than in a tight loop.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from worktree import REPO, pythonpath, worktree


def child(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from rm_policy.agent import Agent

    torch.set_num_threads(1)
    agent = Agent(args.variant, args.k, args.action_dim, torch.device("cpu"), seed=0)
    stacks = np.random.default_rng(0).integers(0, 256, (1, args.k, 84, 84), dtype=np.uint8)
    out = {}
    for name, pause in (("back_to_back", 0.0), ("after_pause", args.pause_ms / 1000.0)):
        times = []
        for i in range(args.actions + 30):
            if pause:
                time.sleep(pause)
            start = time.perf_counter()
            agent.act(stacks)
            if i >= 30:  # warm-up
                times.append(time.perf_counter() - start)
        out[name] = {"min_ms": 1000 * min(times), "median_ms": 1000 * float(np.median(times))}
    return out


def measure(tree, args: argparse.Namespace) -> dict:
    env = dict(os.environ, PYTHONPATH=pythonpath(tree))
    argv = [sys.executable, __file__, "--child", "--variant", args.variant, "--k", str(args.k)]
    argv += [
        "--action-dim",
        str(args.action_dim),
        "--actions",
        str(args.actions),
        "--pause-ms",
        str(args.pause_ms),
    ]
    done = subprocess.run(argv, env=env, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", default="rm-nl-nl", help="policy variant (rm_policy.variants)")
    p.add_argument("--k", type=int, default=4, help="stacked grayscale frames")
    p.add_argument("--action-dim", type=int, default=3, help="actuators (Hopper: 3)")
    p.add_argument("--actions", type=int, default=400, help="timed actions per measurement")
    p.add_argument(
        "--pause-ms", type=float, default=3.0, help="sleep before each action of the paused measurement"
    )
    p.add_argument("--rounds", type=int, default=3, help="alternations with --baseline-rev")
    p.add_argument("--baseline-rev", default="", help="also time the code of git revision REV")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return 0
    best: dict[tuple[str, str], dict] = {}

    def keep(label: str, result: dict) -> None:
        for name, row in result.items():
            old = best.get((label, name))
            best[(label, name)] = {k: min(v, old[k]) if old else v for k, v in row.items()}

    def rounds(trees: list) -> None:
        for r in range(args.rounds):
            for label, src in trees:
                keep(label, measure(src, args))
            print(f"  round {r + 1} of {args.rounds} done", file=sys.stderr, flush=True)

    labels = ["current"]
    if args.baseline_rev:
        labels.insert(0, args.baseline_rev)
        with worktree(args.baseline_rev) as tree:
            rounds([(args.baseline_rev, tree), ("current", REPO)])
    else:
        rounds([("current", REPO)])
    print(
        f"batch-1 action, {args.variant}, k={args.k}, one torch thread (ms, best of {args.rounds} processes)"
    )
    print(
        f"{'code':12} {'back to back: min':>18} {'median':>7} {'after ' + str(args.pause_ms) + ' ms: min':>20} {'median':>7}"
    )
    for label in labels:
        a, b = best[(label, "back_to_back")], best[(label, "after_pause")]
        print(
            f"{label:12} {a['min_ms']:18.2f} {a['median_ms']:7.2f} {b['min_ms']:20.2f} {b['median_ms']:7.2f}"
        )
    if len(labels) == 2:
        old, new = (best[(label, "after_pause")]["median_ms"] for label in labels)
        old_b, new_b = (best[(label, "back_to_back")]["median_ms"] for label in labels)
        print(f"speed-up (medians): back to back {old_b / new_b:.2f}x, after a pause {old / new:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
