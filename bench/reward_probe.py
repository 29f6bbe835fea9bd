#!/usr/bin/env python3
"""Does the learned reward rank behaviour the way the task does? An offline probe of the reward network, no ROS.

Policies between "do nothing" and the expert are made by scaling the shipped proprioceptive expert's action,
``a = alpha * expert(s) + noise`` for each alpha in ``--alphas`` (alpha 0: zero actions plus the noise; 1: the
expert, no noise). Their episodes are rendered with the agent's own renderer and stacked like the agent's input.
A reward network of ``--variant`` is then trained as in Algorithm 1 (the learner's own discriminator update:
BCE, entropy bonus, gradient penalty, spectral norm), agent side = the alpha-0 stacks, expert side = the
demonstrations, and every ``--every`` updates the probe prints the mean surrogate reward
``-log(1 - D(s^k_{t+1}))`` of each alpha group, of the demonstrations, and the correlation of the per-transition
surrogate reward with the true reward over the non-expert groups.

A reward that is informative about the task ranks the alpha groups in order and correlates with the true reward.
A gap between "demos" and alpha 1 (fresh expert episodes) measures how much the network memorised of the
demonstrations themselves (e.g. their target positions on Reacher).

    python bench/reward_probe.py --env Reacher-v5 --demos runs/lc_s4/demos/Reacher-v5-e640 --updates 150

Measured with that command (docs/learning-check.md, Notes on the runs; 111 s on 2 cores): after 150 updates the mean rewards of
alpha 0, 0.25, 0.5, 0.75, 1 were 0.527, 0.642, 0.683, 0.722, 0.751 (true returns -12.5 ... -3.9), the demos'
0.954, and the correlation with the true reward 0.40.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--env", default="Reacher-v5", help="environment with a shipped expert (rm_sim.specs.ENV_IDS)"
    )
    p.add_argument(
        "--demos", type=Path, required=True, help="demo folder (python -m rm_discriminator.experts.record)"
    )
    p.add_argument(
        "--variant", default="rm-nl-nl", help="whose reward network: baseline, rm-l-l, rm-l-nl, rm-nl-nl"
    )
    p.add_argument("--alphas", default="0,0.25,0.5,0.75,1", help="comma-separated expert-action scales")
    p.add_argument("--noise", type=float, default=0.15, help="std of the Gaussian action noise (alpha < 1)")
    p.add_argument("--episodes", type=int, default=12, help="episodes per alpha group")
    p.add_argument("--max-steps", type=int, default=50, help="steps per episode at most")
    p.add_argument("--updates", type=int, default=150, help="discriminator updates")
    p.add_argument("--every", type=int, default=25, help="print every this many updates")
    p.add_argument("--k", type=int, default=4, help="frames per stacked state")
    p.add_argument("--colors", type=int, default=1, choices=(1, 3), help="1 grayscale, 3 RGB")
    p.add_argument("--disc-lr", type=float, default=5e-4, help="LearnerConfig.disc_lr")
    p.add_argument("--nu", type=float, default=10.0, help="LearnerConfig.nu (gradient-penalty weight)")
    p.add_argument("--seed", type=int, default=0, help="seed of the networks, the noise and the episodes")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    args = p.parse_args(argv)
    try:
        args.alphas = [float(a) for a in args.alphas.split(",")]
    except ValueError:
        p.error(f"invalid --alphas {args.alphas!r}: expected comma-separated numbers, e.g. 0,0.5,1")
    if not args.alphas or args.alphas[0] != 0.0:
        p.error(f"invalid --alphas {args.alphas}: the first group must be 0 (the agent side of the training)")
    for name in ("episodes", "max_steps", "updates", "every", "k"):
        if getattr(args, name) < 1:
            p.error(f"invalid --{name.replace('_', '-')} {getattr(args, name)}: expected an integer >= 1")
    return args


def rollouts(args, expert, alpha: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Stacked next states ``s^k_{t+1}`` and true rewards of ``args.episodes`` episodes of the alpha policy."""
    from rm_policy.framestack import FrameStack
    from rm_sim.pixel_env import PixelEnv

    stacks, rewards, returns = [], [], []
    with PixelEnv(args.env, colors=args.colors) as env:
        low, high = np.asarray(env.spec.action_low), np.asarray(env.spec.action_high)
        for ep in range(args.episodes):
            frame, _ = env.reset(seed=args.seed + 5000 + ep)
            fs = FrameStack(1, args.k, frame.shape)
            fs.reset(0, frame)
            ret = 0.0
            for _ in range(args.max_steps):
                action = alpha * expert(env.proprio_obs())
                if alpha < 1:
                    action = action + args.noise * rng.standard_normal(action.shape)
                frame, r, terminated, truncated, _ = env.step(np.clip(action, low, high))
                stacks.append(fs.push(0, frame).copy())
                rewards.append(r)
                ret += r
                if terminated or truncated:
                    break
            returns.append(ret)
    return {"stacks": np.stack(stacks), "rewards": np.asarray(rewards), "return": float(np.mean(returns))}


def main(argv=None) -> int:
    args = parse(argv)
    import torch

    from rm_discriminator.core.config import LearnerConfig
    from rm_discriminator.core.learner import Learner
    from rm_discriminator.experts.trainer import load_expert
    from rm_msgs_py.runtime import set_random_seed
    from rm_sim.demos.dataset import DemoDataset
    from rm_sim.specs import get_spec

    set_random_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    expert = load_expert(args.env)
    groups = {a: rollouts(args, expert, a, rng) for a in args.alphas}
    demos = DemoDataset(args.demos, k=args.k, colors=args.colors)
    cfg = LearnerConfig(
        variant=args.variant, k=args.k, colors=args.colors, disc_lr=args.disc_lr, nu=args.nu, seed=args.seed
    )
    learner = Learner(cfg, get_spec(args.env).action_dim)

    demo_eval = learner.to_device(demos.sample(min(len(demos), 600), np.random.default_rng(args.seed + 1)))
    # converted once, scored at every report
    inputs = {a: learner.to_device(groups[a]["stacks"]) for a in args.alphas}
    agent = inputs[0.0]
    history = []
    for a in args.alphas:
        print(
            f"alpha {a:<5g} true return {groups[a]['return']:9.2f}  ({len(groups[a]['rewards'])} transitions)"
        )
    t0 = time.perf_counter()
    for u in range(1, args.updates + 1):
        b = min(cfg.disc_batch_size, len(agent))
        idx = torch.from_numpy(learner.rng.choice(len(agent), size=b, replace=False))
        stats = learner.discriminator_update(agent[idx], learner.to_device(demos.sample(b, learner.rng)))
        if u % args.every and u != args.updates:
            continue
        scored = {a: learner.rewards(inputs[a]).cpu().numpy() for a in args.alphas}
        means = {a: float(scored[a].mean()) for a in args.alphas}
        pool = [a for a in args.alphas if a < 1]
        r_sur = np.concatenate([scored[a] for a in pool])
        r_true = np.concatenate([groups[a]["rewards"] for a in pool])
        corr = (
            float(np.corrcoef(r_sur, r_true)[0, 1]) if r_sur.std() > 0 and r_true.std() > 0 else float("nan")
        )
        row = {
            "update": u,
            "seconds": time.perf_counter() - t0,
            "accuracy": stats["disc/accuracy"],
            "reward_by_alpha": means,
            "reward_demos": float(learner.rewards(demo_eval).mean()),
            "corr_true_reward": corr,
        }
        history.append(row)
        print(
            f"update {u:4d} ({row['seconds']:5.0f} s) acc {row['accuracy']:.2f}  reward by alpha "
            + " ".join(f"{means[a]:.3f}" for a in args.alphas)
            + f"  demos {row['reward_demos']:.3f}  corr(reward, true reward) {corr:.3f}",
            flush=True,
        )
    if args.json:
        out = {
            "env": args.env,
            "variant": args.variant,
            "true_return_by_alpha": {a: groups[a]["return"] for a in args.alphas},
            "history": history,
        }
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
