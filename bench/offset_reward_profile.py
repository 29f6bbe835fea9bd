#!/usr/bin/env python3
"""How the learned reward of an offset-probe run depends on where the cart is held.

    python bench/offset_reward_profile.py RUN [--targets 0,0.1,0.2,0.3,0.4,0.5,0.6] [--episodes 2] [--after 300]

For each x* in ``--targets`` the offset expert's episodes are recorded (the agent's renderer and stacking, a
temporary demo folder), and the surrogate reward ``-log(1 - D(s^k))`` of the run's last checkpoint is averaged
over the stacked states after step ``--after`` of each episode, where the expert holds the cart at x*. A reward
that can lead the agent to the demonstrations' x* rises steadily as x* approaches it; a reward that is flat
away from it and rises only near it tells positions apart only where their pictures overlap, and gives PPO
nothing to climb from where the agent is.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from rm_discriminator.core.checkpoint import load_learner
from rm_discriminator.experts.offset import OffsetRecordConfig, record_offset
from rm_msgs_py.run_folder import latest_checkpoint
from rm_sim.demos.dataset import DemoDataset


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="run folder of an offset-probe run (its checkpoints/)")
    p.add_argument("--targets", default="0,0.1,0.2,0.3,0.4,0.5,0.6", help="comma-separated x* (m)")
    p.add_argument("--episodes", type=int, default=2, help="expert episodes per x*")
    p.add_argument("--after", type=int, default=300, help="use the stacked states after this step")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    targets = [float(t) for t in args.targets.split(",")]
    ckpt = latest_checkpoint(args.run / "checkpoints")
    if ckpt is None:
        raise SystemExit(f"offset_reward_profile: {args.run}/checkpoints holds no checkpoint")
    learner, _ = load_learner(ckpt, device="cpu")
    k = learner.config.k
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for x in targets:
            out = Path(tmp) / f"x{x:+.2f}"
            record_offset(
                OffsetRecordConfig(target_x=x, out=str(out), episodes=args.episodes, progress=False)
            )
            data = DemoDataset(out, k=k)
            start = {ep.index: ep.start for ep in data.episodes}
            step = data.index[:, -1] - np.array(
                [start[e] for e in data.episode_of]
            )  # of each stack's last frame
            keep = np.flatnonzero(step >= args.after)
            with torch.no_grad():
                r = learner.rewards(learner.to_device(data.stacks(keep))).numpy()
            rows.append(
                {
                    "target_x": x,
                    "stacks": int(len(keep)),
                    "reward_mean": float(r.mean()),
                    "reward_std": float(r.std()),
                }
            )
    if args.json:
        print(json.dumps({"checkpoint": str(ckpt), "rows": rows}))
        return 0
    print(f"reward of {ckpt} on the offset expert's frames held at x* (stacks after step {args.after})")
    print(f"{'x* (m)':>7s} {'stacks':>7s} {'reward mean':>12s} {'std':>7s}")
    for row in rows:
        print(
            f"{row['target_x']:7.2f} {row['stacks']:7d} {row['reward_mean']:12.3f} {row['reward_std']:7.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
