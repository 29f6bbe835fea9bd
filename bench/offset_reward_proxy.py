#!/usr/bin/env python3
"""The offset probe without pixels: PPO from the proprioceptive state on a fixed reward profile r(x).

    python bench/offset_reward_proxy.py [--profile X:R,...] [--noise-correlation 0.95] [--steps 184320]

Does PPO find x* when the reward is what a run's discriminator says, held fixed? The reward of a step is
``r(x)`` (linear interpolation of ``--profile``, the numbers ``bench/offset_reward_profile.py`` prints for a
run's checkpoint) while the pole stands, 0 on the step it falls; InvertedPendulum-v5's own termination. The
policy sees InvertedPendulum's ``(x, theta, x_dot, theta_dot)``, not x*, and learns with the project's expert
trainer (``rm_discriminator.experts.trainer.train``) and the pixel learner's PPO settings (4 epochs of 128-
transition minibatches, learning rate 2.5e-4, 4 environments x 256 steps, no reward scaling) unless told
otherwise. Each evaluation (4 episodes, mean action) prints the return and the mean |x - x*|.

The default profile is the one measured on the session-8 offset run's checkpoint (docs/learning-check.md,
"What the reward says about the cart's position"), extended to 0.02 at x = -1 m and 0.3 at x = +1 m.
"""

from __future__ import annotations

import argparse
import json
import tempfile

import numpy as np

from rm_discriminator.core.config import PPOConfig
from rm_discriminator.experts import trainer
from rm_discriminator.experts.offset import BASE_ENV, cart_x, evaluate_expert
from rm_sim.pixel_env import PixelEnv

DEFAULT_PROFILE = "-1:0.02,0:0.159,0.1:0.297,0.2:0.720,0.3:1.291,0.4:1.824,0.5:2.086,0.6:1.563,1:0.3"


class ProfileRewardEnv:
    """InvertedPendulum-v5 on its proprioceptive state, paid ``r(x)`` per step while the pole stands."""

    def __init__(self, xs: np.ndarray, rs: np.ndarray):
        self.env = PixelEnv(BASE_ENV, render=False)
        spec = self.env.spec
        self.action_low = np.asarray(spec.action_low, np.float32)
        self.action_high = np.asarray(spec.action_high, np.float32)
        self.obs_dim, self.action_dim = int(spec.obs_dim), int(spec.action_dim)
        self.xs, self.rs = xs, rs

    def reset(self, seed: int | None = None) -> np.ndarray:
        self.env.reset(seed=seed)
        return self.env.proprio_obs().astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        _, _, terminated, truncated, _ = self.env.step(action)
        reward = 0.0 if terminated else float(np.interp(cart_x(self.env), self.xs, self.rs))
        return self.env.proprio_obs().astype(np.float32), reward, bool(terminated), bool(truncated)


def parse_profile(text: str) -> tuple[np.ndarray, np.ndarray]:
    """``"x:r,x:r,..."`` -> sorted ``(xs, rs)``."""
    try:
        pairs = sorted((float(x), float(r)) for x, r in (item.split(":") for item in text.split(",")))
    except ValueError:
        raise SystemExit(
            f"invalid --profile {text!r}: expected comma-separated x:reward pairs, e.g. 0:0.16,0.5:2.1"
        ) from None
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--profile", default=DEFAULT_PROFILE, help="the reward per step at cart positions, x:r,..."
    )
    p.add_argument("--target-x", type=float, default=0.5, help="x* of the probe metric (m)")
    p.add_argument("--noise-correlation", type=float, default=0.0, help="lag-1 autocorrelation of the noise")
    p.add_argument("--log-std-init", type=float, default=trainer.TrainConfig.log_std_init)
    p.add_argument("--steps", type=int, default=184_320)
    p.add_argument("--eval-every", type=int, default=20_480)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the evaluations as one JSON list")
    args = p.parse_args(argv)
    xs, rs = parse_profile(args.profile)
    cfg = trainer.TrainConfig(
        env="offset-proxy", steps=args.steps, seed=args.seed, num_envs=4, num_steps=256, scale_rewards=False,
        log_std_init=args.log_std_init, noise_correlation=args.noise_correlation, eval_every=args.eval_every,
        eval_episodes=4, progress=False,
    )  # fmt: skip
    ppo = PPOConfig(learning_rate=2.5e-4, update_epochs=4, minibatch_size=128)
    with tempfile.TemporaryDirectory() as tmp:
        cfg.out = tmp
        result = trainer.train(cfg, ppo, log=lambda _: None, make_env=lambda _: ProfileRewardEnv(xs, rs))
        best = trainer.load_expert(cfg.env, tmp)  # the best evaluation's policy (saved by train)
    ev = evaluate_expert(best, args.target_x, episodes=4, seed=args.seed + 100_000)
    rows = [{"step": row["step"], "profile_return": row["mean_return"]} for row in result.history]
    summary = {"evaluations": rows, "best_step": result.best_eval["step"], "true_return": ev["mean_return"],
               "mean_abs_offset": ev["mean_abs_offset"]}  # fmt: skip
    if args.json:
        print(json.dumps(summary))
        return 0
    for row in rows:
        print(f"step {row['step']:>7}  return on the profile {row['profile_return']:8.1f}")
    print(
        f"best evaluation (step {summary['best_step']}): true return {ev['mean_return']:.1f}, "
        f"mean |x - x*| {ev['mean_abs_offset']:.3f} m"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
