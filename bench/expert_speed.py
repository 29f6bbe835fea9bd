"""Expert-trainer speed against Stable-Baselines3's PPO, measured side by side in one run.

    python bench/expert_speed.py [--env Hopper-v5] [--steps 16384] [--repeats 2] [--threads 1]

Both trainers run the same number of environment steps on one torch thread, alternating (ours, SB3, ours, SB3,
...) so that a busy machine slows both alike; the best repeat of each counts. Three rows:

- ``rm (shipped)``: ``rm_discriminator.experts.trainer.train`` with the env's shipped preset (8 envs in-process).
- ``rm (SB3 setting)``: the same trainer with SB3's PPO defaults (1 env, 2048 steps, minibatch 64, 10 epochs).
- ``sb3``: ``stable_baselines3.PPO("MlpPolicy")`` with its defaults on ``VecNormalize`` (obs + reward, as ours).

Evaluations are excluded from both. The ratio column is env-steps/s relative to SB3. stable-baselines3 is not a
project dependency: ``pip install stable-baselines3`` in the venv to run the comparison; without it the bench says
so and prints our rows only.
"""

from __future__ import annotations

import argparse
import time

import torch

from rm_discriminator.core.config import PPOConfig
from rm_discriminator.experts.trainer import PPO_EXPERT_DEFAULTS, PPO_PRESETS, PRESETS, TrainConfig, train


def run_rm(env_id: str, steps: int, threads: int, sb3_setting: bool) -> float:
    preset = {
        k: v for k, v in PRESETS.get(env_id, {}).items() if k not in ("steps", "eval_every", "stop_return")
    }
    ppo_kw = {**PPO_EXPERT_DEFAULTS, **PPO_PRESETS.get(env_id, {})}
    if sb3_setting:
        preset.update(num_envs=1, num_steps=2048)
        ppo_kw.update(minibatch_size=64, update_epochs=10)
    cfg = TrainConfig(
        env=env_id, steps=steps, eval_every=0, eval_episodes=1, progress=False, threads=threads, **preset
    )
    t0 = time.perf_counter()
    res = train(cfg, PPOConfig(**ppo_kw), save=False, log=lambda s: None)
    # train() reports steps/s without its final evaluation; fall back on wall time if it ran none
    return res.train_steps_per_s if res.train_steps_per_s > 0 else res.env_steps / (time.perf_counter() - t0)


def run_sb3(env_id: str, steps: int, threads: int) -> float:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(threads)
    env = VecNormalize(DummyVecEnv([lambda: gym.make(env_id)]))
    model = PPO("MlpPolicy", env, seed=0, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="Hopper-v5", help="gymnasium MuJoCo id")
    p.add_argument(
        "--steps", type=int, default=16384, help="env steps per trainer per repeat (multiple of 2048)"
    )
    p.add_argument("--repeats", type=int, default=2, help="alternating repeats; the best of each counts")
    p.add_argument("--threads", type=int, default=1, help="torch threads for both trainers")
    args = p.parse_args()
    try:
        import stable_baselines3  # noqa: F401

        have_sb3 = True
    except ImportError:
        have_sb3 = False
        print(
            "stable-baselines3 is NOT installed: no SB3 comparison. `pip install stable-baselines3` in the venv "
            "(for this bench only; it is not a project dependency)."
        )
    rows: dict[str, list[float]] = {"rm (shipped)": [], "rm (SB3 setting)": [], "sb3": []}
    for _ in range(args.repeats):
        rows["rm (shipped)"].append(run_rm(args.env, args.steps, args.threads, sb3_setting=False))
        if have_sb3:
            rows["sb3"].append(run_sb3(args.env, args.steps, args.threads))
        rows["rm (SB3 setting)"].append(run_rm(args.env, args.steps, args.threads, sb3_setting=True))
    sb3 = max(rows["sb3"]) if rows["sb3"] else None
    print(f"\n{args.env}, {args.steps} env steps x {args.repeats} repeats, {args.threads} thread(s)")
    print(f"{'trainer':<18} {'env-steps/s (best)':>19} {'all repeats':>28} {'vs SB3':>8}")
    for name, vals in rows.items():
        if not vals:
            continue
        ratio = f"{max(vals) / sb3:.2f}x" if sb3 else "n/a"
        print(f"{name:<18} {max(vals):>19.0f} {', '.join(f'{v:.0f}' for v in vals):>28} {ratio:>8}")


if __name__ == "__main__":
    main()
