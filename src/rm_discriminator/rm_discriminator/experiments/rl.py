"""Plain RL from pixels, in-process (no ROS): the paper's RL comparison of Nature / Large IMPALA / Local /
Non-Local agents, trained by the same PPO on the environment's reward.

    python -m rm_discriminator.experiments.rl --env Hopper-v5 --arch nonlocal --steps 1000000 --out runs/rl_hopper_nonlocal

Each iteration collects ``c_max`` transitions from ``--envs`` in-process :class:`rm_sim.pixel_env.PixelEnv` s with
k-frame stacks (:class:`rm_discriminator.core.learner.Collector`) and runs :meth:`Learner.update` with
``reward_mode="env"``. Writes ``metrics.jsonl`` (one JSON object per iteration: the learner's namespaced metrics
plus ``charts/episode_return`` over the episodes finished in the iteration) and ``checkpoint.safetensors``
(rm_discriminator.core.checkpoint; ``--resume`` continues from it) into ``--out``, and ``run.yaml``: the run's
identity for ``rm_discriminator.experiments.report`` (method ``rl-<arch>+env-reward``) and its whole configuration.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import yaml
from tqdm import tqdm

from rm_discriminator.core.checkpoint import restore_learner, save_learner
from rm_discriminator.core.config import LearnerConfig, PPOConfig
from rm_discriminator.core.learner import Collector, Learner, collect_rollout
from rm_msgs_py import run_folder
from rm_msgs_py.config import check_choice, parse_args, to_dict
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import set_random_seed
from rm_sim.pixel_env import PixelEnv
from rm_sim.specs import ENV_IDS

ARCH_CHOICES = ("nature", "impala", "local", "nonlocal")
RL_AUGMENT_CHOICES = ("none", "policy")
"""LearnerConfig.augment choices that apply without a reward network."""


@dataclass
class RLConfig:
    """Plain RL from pixels with PPO (the paper's RL comparison)."""

    env: str = "Hopper-v5"
    """Environment id (rm_sim.specs.ENV_IDS)."""
    arch: str = "nonlocal"
    """Policy and value stacks: nature, impala, local, nonlocal (each network has its own stack)."""
    steps: int = 1_000_000
    """Environment steps to train for (all environments together)."""
    envs: int = 1
    """In-process environments stepped in lockstep."""
    k: int = 4
    """Frames per stacked state."""
    colors: int = 1
    """1 grayscale (paper), 3 RGB."""
    c_max: int = 1024
    """Transitions per rollout (ppo-gail-pytorch rollout_len: 1024)."""
    log_std_init: float = math.log(0.6)
    """Initial log standard deviation of the Gaussian policy (LearnerConfig.log_std_init)."""
    standardize_rewards: bool = False
    """Standardise each rollout's rewards before GAE (LearnerConfig.standardize_rewards)."""
    gamma: float = PPOConfig.gamma
    """Discount factor (PPOConfig.gamma)."""
    target_kl: float | None = PPOConfig.target_kl
    """Stop each PPO update early once a minibatch's approx-KL exceeds this (PPOConfig.target_kl); None: never."""
    augment: str = "none"
    """Random shift of the states of PPO's minibatches (LearnerConfig.augment): none or policy."""
    seed: int = 0
    """Seed of the networks, the learner's RNGs and the environments (env e starts with seed + e)."""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""
    out: str = "runs/rl"
    """Output folder: metrics.jsonl and checkpoint.safetensors."""
    resume: bool = False
    """Continue from OUT/checkpoint.safetensors if it exists."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:

        check_choice("env", self.env, ENV_IDS)
        check_choice("arch", self.arch, ARCH_CHOICES)
        check_choice("colors", self.colors, (1, 3))
        check_choice("device", self.device, ("auto", "cpu", "cuda"))
        check_choice("augment", self.augment, RL_AUGMENT_CHOICES)
        for name in ("steps", "envs", "k", "c_max"):
            if getattr(self, name) < 1:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected an integer >= 1")
        if self.seed < 0 or self.threads < 0:
            raise ConfigError(
                f"invalid seed {self.seed!r} / threads {self.threads!r}: expected integers >= 0"
            )
        self.learner_config()  # the learner's own checks (log_std_init, ...) at start-up, before any file
        self.ppo_config()

    @property
    def out_dir(self) -> Path:
        """The output folder as a Path."""
        return Path(self.out)

    def learner_config(self):
        """The :class:`~rm_discriminator.core.learner.LearnerConfig` of the run: plain RL on the environment's reward."""

        return LearnerConfig(
            variant="baseline",
            arch=self.arch,
            reward_mode="env",
            k=self.k,
            colors=self.colors,
            c_max=self.c_max,
            total_steps=self.steps,
            log_std_init=self.log_std_init,
            standardize_rewards=self.standardize_rewards,
            augment=self.augment,
            device=self.device,
            seed=self.seed,
        )

    def ppo_config(self) -> PPOConfig:
        """The run's :class:`~rm_discriminator.core.ppo.PPOConfig`: its defaults, with gamma and target_kl from here."""
        return PPOConfig(gamma=self.gamma, target_kl=self.target_kl)


RUN_FILE = "run.yaml"
"""The run's identity and configuration in its output folder (one of report.CONFIG_FILES)."""


def run_identity(cfg: RLConfig) -> dict:
    """What ``RUN_FILE`` holds: env, variant ``rl-<arch>``, k, seed and the tag ``env-reward`` that the report
    groups the run by, then the whole configuration under ``rl``."""
    return {
        "env": cfg.env,
        "variant": f"rl-{cfg.arch}",
        "k": cfg.k,
        "seed": cfg.seed,
        "tag": "env-reward",
        "rl": to_dict(cfg),
    }


def train(cfg: RLConfig) -> Path:
    """Train; returns the output folder."""
    set_random_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    run_folder.atomic_write(out / RUN_FILE, yaml.safe_dump(run_identity(cfg), sort_keys=False))
    ckpt = out / "checkpoint.safetensors"
    learner_cfg = cfg.learner_config()
    first = PixelEnv(cfg.env, seed=cfg.seed, colors=cfg.colors)
    envs = [first] + [
        PixelEnv(cfg.env, seed=cfg.seed + e, colors=cfg.colors, share_renderer_with=first)
        for e in range(1, cfg.envs)
    ]
    learner = Learner(learner_cfg, first.spec.action_dim, cfg.ppo_config())
    if cfg.resume and ckpt.exists():
        restore_learner(ckpt, learner)
    collector = Collector(envs, k=cfg.k, seed=cfg.seed + 1000 * learner.iteration)
    bar = None
    if cfg.progress:
        bar = tqdm(total=cfg.steps, initial=learner.env_steps, unit="step", dynamic_ncols=True)
    try:
        with open(out / run_folder.METRICS_JSONL, "a") as log:
            while learner.env_steps < cfg.steps:
                seen = len(collector.episodes)
                t0 = time.perf_counter()
                rollout = collect_rollout(collector, learner)
                collect_s = time.perf_counter() - t0
                metrics = learner.update(rollout)
                episodes = collector.episodes[seen:]
                if episodes:
                    metrics["charts/episode_return"] = sum(e.ret for e in episodes) / len(episodes)
                    metrics["charts/episode_length"] = sum(e.length for e in episodes) / len(episodes)
                metrics["charts/collect_seconds"] = collect_s
                log.write(json.dumps(metrics) + "\n")
                log.flush()
                save_learner(ckpt, learner, extra={"env_id": cfg.env, "rl_config": to_dict(cfg)})
                if bar is not None:
                    bar.update(rollout.num_transitions)
                    if episodes:
                        bar.set_postfix(ret=f"{metrics['charts/episode_return']:.1f}")
    finally:
        if bar is not None:
            bar.close()
        for env in envs[::-1]:
            env.close()
    return out


def main(argv: Sequence[str] | None = None) -> None:
    cfg = parse_args(RLConfig, argv, prog="python -m rm_discriminator.experiments.rl")
    try:
        out = train(cfg)
    except KeyboardInterrupt:  # Ctrl-C / kill -INT: the checkpoint of the last whole iteration is on disk
        ckpt = cfg.out_dir / "checkpoint.safetensors"
        print(
            f"interrupted: {ckpt} holds the last finished iteration"
            + ("" if ckpt.exists() else " (none finished yet: no checkpoint)")
            + f"; continue with --resume --out {cfg.out}",
            file=sys.stderr,
        )
        raise SystemExit(130) from None
    print(f"metrics: {out / 'metrics.jsonl'}\ncheckpoint: {out / 'checkpoint.safetensors'}")


if __name__ == "__main__":
    main()
