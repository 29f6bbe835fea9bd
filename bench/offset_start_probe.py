#!/usr/bin/env python3
"""Does an offset-probe run's policy balance the pole where it has not been? Start the cart elsewhere and see.

    python bench/offset_start_probe.py RUN_OR_CHECKPOINT [--starts=-0.3,0,0.15,0.3,0.5] [--episodes 3]

Every episode of InvertedPendulum-v5 starts at x = 0 +- 0.01, so a policy learned from pixels has seen the cart
only near there. For each start offset the cart's initial position is moved by that much (the rest of the
initial state as the environment draws it) and the policy's mean action runs from pixels for up to 1000 steps.
A policy that balances wherever the cart is lasts 1000 steps from every start; one that learned the pictures of
x = 0 only falls within a few steps of a start 0.15 m away. Prints, per start, the episode lengths and the mean
and last cart position. Not part of the task: the probe's own evaluation always starts at x = 0.
"""

from __future__ import annotations

import argparse
import json

import mujoco
import numpy as np
import torch

from rm_discriminator.experiments.evaluation import actor_fn_of, load_policy
from rm_discriminator.experts.offset import BASE_ENV, cart_x
from rm_policy.framestack import FrameStack
from rm_sim.pixel_env import PixelEnv


def run_from(act, k: int, colors: int, start: float, seed: int, max_steps: int) -> tuple[int, list[float]]:
    """One episode of ``act`` with the cart's initial x moved by ``start``; its length and cart positions."""
    with PixelEnv(BASE_ENV, seed=seed, colors=colors) as env:
        env.reset(seed=seed)
        env.data.qpos[0] += start
        mujoco.mj_forward(env.model, env.data)
        stacks = FrameStack(1, k, env.frame_shape)
        stacks.reset(0, env.render_frame())
        xs: list[float] = []
        for _ in range(max_steps):
            frame, _, terminated, truncated, _ = env.step(act(stacks.stacks())[0])
            xs.append(cart_x(env))
            if terminated or truncated:
                break
            stacks.push(0, frame)
    return len(xs), xs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a run folder (its latest checkpoint) or a learner checkpoint")
    p.add_argument(
        "--starts", default="-0.3,0,0.15,0.3,0.5", help="comma-separated start offsets of the cart (m)"
    )
    p.add_argument("--episodes", type=int, default=3, help="episodes per start (seeds 100, 101, ...)")
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--json", action="store_true", help="print one JSON list")
    args = p.parse_args(argv)
    try:
        starts = [float(s) for s in args.starts.split(",")]
    except ValueError:
        raise SystemExit(
            f"invalid --starts {args.starts!r}: expected comma-separated metres, e.g. 0,0.15,0.3"
        ) from None
    torch.set_num_threads(1)
    policy = load_policy(args.run, env_id=BASE_ENV)
    act = actor_fn_of(policy.actor, "cpu", sample=False, seed=0)
    rows = []
    for start in starts:
        runs = [
            run_from(act, policy.k, policy.colors, start, 100 + i, args.max_steps)
            for i in range(args.episodes)
        ]
        row = {
            "start": start,
            "lengths": [n for n, _ in runs],
            "mean_x": [round(float(np.mean(xs)), 3) for _, xs in runs],
            "last_x": [round(xs[-1], 3) for _, xs in runs],
        }
        rows.append(row)
        if not args.json:
            print(
                f"start {start:+.2f} m: lengths {row['lengths']}, mean x {row['mean_x']}, last x {row['last_x']}"
            )
    if args.json:
        print(json.dumps({"checkpoint": str(policy.checkpoint), "steps": policy.steps, "starts": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
