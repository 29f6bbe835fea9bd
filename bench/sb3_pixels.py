"""Side by side: SB3's PPO("CnnPolicy") on the registered pixel environment, and this project's plain RL
(rm_discriminator.experiments.rl) with the Nature and Non-Local agents, on the same observations, steps and threads.

    pip install --no-deps --target .extra -r requirements-bench.txt   # SB3 is optional: not a dependency
    PYTHONPATH=$PYTHONPATH:.extra python bench/sb3_pixels.py --steps 20000 --threads 2

Every agent trains from ``(k*C, 84, 84)`` uint8 stacks of one environment (``RelationalMimic/<Task>-pixels-v5``
for SB3, ``rm_sim.pixel_env.PixelEnv`` + ``rm_sim.framestack.FrameStack`` in-process for rm_discriminator.experiments.rl: the same
frames and stacks, tests/test_sim_gym.py), with the same PPO budget: rollouts of ``--c-max`` transitions, 4
epochs of minibatches of 128, gamma 0.99, GAE lambda 0.95, clip 0.2, learning rate 2.5e-4 annealed, gradient
norm 0.5 (PPOConfig's defaults; SB3 keeps its own value-loss weight, initial log-std and network). Then each is
evaluated by the same ``rm_discriminator.experiments.evaluation.evaluate_policy`` (mean action, ``--eval-episodes`` episodes
from seeds 1000, 1001, ...). env-steps/s = training steps / training wall-clock seconds (collection and updates).
The agents run one after the other in this process; on a shared machine compare the ratios, not the values.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

AGENTS = ("sb3", "nature", "nonlocal")


def train_sb3(env_id: str, steps: int, k: int, c_max: int, seed: int) -> tuple[object, float]:
    import gymnasium
    from stable_baselines3 import PPO

    import rm_sim.gym  # registers the ids
    from rm_discriminator.core.config import PPOConfig

    ppo = PPOConfig()
    env = gymnasium.make(rm_sim.gym.gym_id(env_id), k=k)
    model = PPO(
        "CnnPolicy",
        env,
        n_steps=c_max,
        batch_size=ppo.minibatch_size,
        n_epochs=ppo.update_epochs,
        gamma=ppo.gamma,
        gae_lambda=ppo.gae_lambda,
        clip_range=ppo.clip_coef,
        learning_rate=lambda remaining: ppo.learning_rate * remaining,  # annealed, as anneal_lr
        max_grad_norm=ppo.max_grad_norm,
        ent_coef=ppo.ent_coef,
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - t0
    env.close()

    def act(stacks: np.ndarray) -> np.ndarray:
        return model.predict(stacks, deterministic=True)[0]  # (B, A)

    return act, seconds


def train_project(arch: str, env_id: str, steps: int, k: int, c_max: int, seed: int, threads: int, out: Path):
    from rm_discriminator.experiments.evaluation import actor_fn_of, load_policy
    from rm_discriminator.experiments.rl import RLConfig, train

    cfg = RLConfig(
        env=env_id,
        arch=arch,
        steps=steps,
        k=k,
        c_max=c_max,
        seed=seed,
        device="cpu",
        threads=threads,
        out=str(out),
        progress=False,
    )
    t0 = time.perf_counter()
    train(cfg)
    seconds = time.perf_counter() - t0
    policy = load_policy(out / "checkpoint.safetensors", env_id=env_id)
    return actor_fn_of(policy.actor, "cpu", sample=False, seed=seed), seconds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--env", default="InvertedPendulum-v5", help="task (rm_sim.specs.ENV_IDS)")
    p.add_argument(
        "--agents", default=",".join(AGENTS), help=f"comma-separated subset of {', '.join(AGENTS)}"
    )
    p.add_argument("--steps", type=int, default=20_000, help="training env-steps of each agent")
    p.add_argument("--c-max", type=int, default=1024, help="transitions per rollout (SB3's n_steps)")
    p.add_argument("--k", type=int, default=4, help="frames per stacked observation")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads of every agent")
    p.add_argument("--seed", type=int, default=0, help="seed of the networks and the training environment")
    p.add_argument("--eval-episodes", type=int, default=5, help="evaluation episodes (seeds 1000, 1001, ...)")
    p.add_argument("--json", action="store_true", help="print one JSON line per agent instead of the table")
    args = p.parse_args(argv)
    agents = [a.strip() for a in args.agents.split(",") if a.strip()]
    bad = [a for a in agents if a not in AGENTS]
    if bad:
        p.error(f"unknown agents {bad}: expected a comma-separated subset of {', '.join(AGENTS)}")
    if "sb3" in agents:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            p.error(
                "stable-baselines3 is not installed: pip install --no-deps --target .extra -r "
                "requirements-bench.txt, then PYTHONPATH=$PYTHONPATH:.extra (or --agents nature,nonlocal)"
            )
    from rm_discriminator.experiments.evaluation import evaluate_policy

    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory(prefix="sb3_pixels_") as tmp:
        for agent in agents:
            if agent == "sb3":
                act, seconds = train_sb3(args.env, args.steps, args.k, args.c_max, args.seed)
                name = 'SB3 PPO("CnnPolicy")'
            else:
                act, seconds = train_project(
                    agent,
                    args.env,
                    args.steps,
                    args.k,
                    args.c_max,
                    args.seed,
                    args.threads,
                    Path(tmp) / agent,
                )
                name = f"rm_discriminator.experiments.rl --arch {agent}"
            # the step budget rounds up to whole rollouts: both count every transition they collected
            steps = -(-args.steps // args.c_max) * args.c_max
            result = evaluate_policy(act, args.env, args.eval_episodes, seed=1000, k=args.k)
            row = {
                "agent": name,
                "env": args.env,
                "train_steps": steps,
                "threads": args.threads,
                "train_seconds": round(seconds, 1),
                "env_steps_per_s": round(steps / seconds, 1),
                "eval_mean_return": round(float(result["mean_return"]), 2),
                "eval_std_return": round(float(result["std_return"]), 2),
                "eval_episodes": args.eval_episodes,
            }
            rows.append(row)
            if args.json:
                print(json.dumps(row), flush=True)
    if not args.json:
        print(
            f"{args.env}, {rows[0]['train_steps'] if rows else 0} training steps each, {args.threads} threads"
        )
        print("| agent | env-steps/s | train s | eval return (mean +/- std) |\n| --- | --- | --- | --- |")
        for r in rows:
            print(
                f"| {r['agent']} | {r['env_steps_per_s']} | {r['train_seconds']} | "
                f"{r['eval_mean_return']} +/- {r['eval_std_return']} ({r['eval_episodes']} episodes) |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
