#!/usr/bin/env python3
"""How far correlated action noise moves a balancing cart (the offset probe's exploration, without pixels).

    python bench/offset_noise_probe.py [--sigmas 0.15,0.6] [--rhos 0,0.9,0.95,0.98,0.99] [--episodes 6]

A balancing controller stands in for a pixel policy that has learned to balance: the offset expert holding the
cart at x* = 0, on the proprioceptive state. Each episode adds ``sigma * eps_t`` to its action, with ``eps_t``
from ``rm_policy.noise.CorrelatedNoise`` (lag-1 autocorrelation ``rho``; 0 = the paper's independent noise),
and the table gives the episode length, the standard deviation of the cart position x over the episode and its
largest |x|: how much of the rail such an agent's rollouts visit, and so how much of the learned reward's slope
towards the demonstrations' x* PPO gets to see.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from rm_discriminator.experts.offset import BASE_ENV, cart_x, conditioned, load_offset_expert
from rm_policy.noise import CorrelatedNoise
from rm_sim.pixel_env import PixelEnv


def rollout_stats(policy, sigma: float, rho: float, episodes: int, seed: int) -> dict:
    """Mean episode length, std of x and max |x| of ``episodes`` noisy episodes of ``policy``."""
    noise = CorrelatedNoise(1, 1, rho, torch.Generator().manual_seed(seed))
    lengths, stds, maxima = [], [], []
    for i in range(episodes):
        env = PixelEnv(BASE_ENV, render=False)
        env.reset(seed=seed + i)
        noise.restart(0)
        xs = []
        for _ in range(1000):
            action = policy(env.proprio_obs()[None].astype(np.float32))[0]
            _, _, term, trunc, _ = env.step(action + sigma * noise.draw([0])[0].numpy())
            xs.append(cart_x(env))
            if term or trunc:
                break
        lengths.append(len(xs))
        stds.append(float(np.std(xs)))
        maxima.append(float(np.max(np.abs(xs))))
    return {"sigma": sigma, "rho": rho, "length": float(np.mean(lengths)), "x_std": float(np.mean(stds)),
            "max_abs_x": float(np.mean(maxima))}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sigmas", default="0.15,0.6", help="comma-separated noise std (the policy's std)")
    p.add_argument("--rhos", default="0,0.9,0.95,0.98,0.99", help="comma-separated lag-1 autocorrelations")
    p.add_argument("--episodes", type=int, default=6, help="episodes per (sigma, rho)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON list")
    args = p.parse_args(argv)
    policy = conditioned(load_offset_expert(), 0.0)
    rows = []
    if not args.json:
        print(f"{'sigma':>6} {'rho':>6} {'length':>7} {'std x (m)':>10} {'max |x| (m)':>12}")
    for sigma in (float(s) for s in args.sigmas.split(",")):
        for rho in (float(r) for r in args.rhos.split(",")):
            row = rollout_stats(policy, sigma, rho, args.episodes, args.seed)
            rows.append(row)
            if not args.json:
                print(
                    f"{sigma:6.2f} {rho:6.3f} {row['length']:7.0f} {row['x_std']:10.3f} {row['max_abs_x']:12.3f}"
                )
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
