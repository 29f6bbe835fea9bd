"""Proprioceptive PPO experts: train, evaluate, and load the shipped ones.

``python -m rm_discriminator.experts.trainer train --env Hopper-v5 [--steps N --seed S --out DIR]`` trains an MLP policy
with :mod:`rm_discriminator.core.ppo` on the proprioceptive state of several in-process environments, with running
observation normalisation (frozen at evaluation and saved with the policy), reward scaling by the running std
of the discounted return, clipped actions, a progress bar and periodic deterministic evaluation; the best
evaluation so far is written to ``DIR/<env>.safetensors`` + ``DIR/<env>.json`` (atomically) as it happens.

``python -m rm_discriminator.experts.trainer evaluate --env Hopper-v5 --episodes 10 --json`` evaluates the shipped
expert (``rm_discriminator/experts/``) and prints ``{"env", "mean_return", "std_return", "episodes"}``.

``load_expert(env_id) -> ExpertPolicy``: a callable from gymnasium proprioceptive observations to
deterministic actions, its observation normaliser frozen inside. Weights are safetensors, the rest JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from rm_discriminator.core.config import PPOConfig
from rm_discriminator.core.ppo import PPO, compute_gae
from rm_msgs_py.config import add_arguments, check_choice, check_range, namespace_to_config, to_dict
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import DEVICES, resolve_device, set_random_seed
from rm_policy.loading import StateDictMismatch, load_state_dict_checked
from rm_policy.nets import Actor, Critic, MLPEncoder
from rm_policy.noise import CorrelatedNoise
from rm_sim.pixel_env import PixelEnv

EXPERTS_DIR = Path(__file__).resolve().parent / "shipped"
"""Where the shipped experts live: ``<env_id>.safetensors`` (weights, normaliser) + ``<env_id>.json``."""

ENV_IDS = ("InvertedPendulum-v5", "Reacher-v5", "Hopper-v5", "Walker2d-v5")
"""The environments of the paper's experiments, each with a tuned preset below."""

TARGETS = {"InvertedPendulum-v5": 1000.0, "Reacher-v5": -5.0, "Hopper-v5": 3000.0, "Walker2d-v5": 4000.0}
"""Mean evaluation return each shipped expert must reach, within 3M environment steps."""

PRESETS: dict[str, dict[str, Any]] = {
    "InvertedPendulum-v5": {"steps": 150_000, "stop_return": 1000.0, "eval_every": 10_240},
    "Reacher-v5": {"steps": 1_000_000, "eval_every": 50_000},
    "Hopper-v5": {"steps": 3_000_000, "eval_every": 50_000},
    "Walker2d-v5": {"steps": 3_000_000, "eval_every": 50_000},
}
"""Per-environment overrides of :class:`TrainConfig` defaults (flags override these)."""

PPO_EXPERT_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "update_epochs": 10,
    "minibatch_size": 64,
    "gae_lambda": 0.95,
    "gamma": 0.99,
    "clip_coef": 0.2,
    "ent_coef": 0.0,
    "max_grad_norm": 0.5,
}
"""PPO hyperparameters of the experts (CleanRL's ppo_continuous_action / Schulman 2017's MuJoCo setting:
lr 3e-4 annealed, 10 epochs, minibatch 64, 2048 transitions per rollout); flags ``--ppo-...`` override them."""

PPO_PRESETS: dict[str, dict[str, Any]] = {
    "Hopper-v5": {"minibatch_size": 128},
    "Walker2d-v5": {"minibatch_size": 128},
}
"""Per-environment overrides of :data:`PPO_EXPERT_DEFAULTS`: minibatch 128 (the issue's PPO default) halves the
update cost of the 3M-step runs on this project's 2 shared CPU cores."""


@dataclass
class TrainConfig:
    """Train a proprioceptive PPO expert (``python -m rm_discriminator.experts.trainer train``)."""

    env: str = "Hopper-v5"
    """Gymnasium MuJoCo environment id (presets exist for InvertedPendulum-v5, Reacher-v5, Hopper-v5,
    Walker2d-v5; other MuJoCo ids use the generic defaults)."""
    steps: int = 1_000_000
    """Total environment steps of training (the presets: 150k pendulum, 1M Reacher, 3M Hopper / Walker2d)."""
    seed: int = 0
    """Seed of Python / NumPy / PyTorch and of the environments (env i gets seed + i)."""
    out: str = "runs/experts"
    """Directory where the best-so-far expert is written as <env>.safetensors + <env>.json."""
    num_envs: int = 8
    """Environments stepped in-process in lockstep (one batched policy forward per step)."""
    num_steps: int = 256
    """Steps per environment per rollout: the PPO batch is num_envs * num_steps (2048, as CleanRL)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the policy and value MLPs (Schulman 2017 / CleanRL: 64, 64)."""
    activation: str = "tanh"
    """Hidden activation of the MLPs (tanh: Schulman 2017; Andrychowicz et al. 2021)."""
    log_std_init: float = math.log(0.6)
    """Initial log-std of the Gaussian policy (ppo-gail-pytorch: log 0.6)."""
    noise_correlation: float = 0.0
    """Lag-1 autocorrelation of each environment's action noise in [0, 0.999] (rm_policy.noise, restarted per
    episode); 0 = independent noise per step."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to [-obs_clip, obs_clip] (baselines' VecNormalize: 10)."""
    reward_clip: float = 10.0
    """Scaled rewards are clipped to [-reward_clip, reward_clip] (baselines' VecNormalize: 10)."""
    scale_rewards: bool = True
    """Divide rewards by the running std of the discounted return (baselines' VecNormalize)."""
    eval_every: int = 50_000
    """Evaluate the deterministic policy every this many environment steps (0: only at the end)."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    stop_return: float | None = None
    """Stop training once an evaluation's mean return reaches this (None: train all the steps)."""
    threads: int = 1
    """torch intra-op threads (1 is fastest for these small networks)."""
    device: str = "cpu"
    """auto | cpu | cuda; these MLPs are faster on CPU, so cpu is the default."""
    progress: bool = True
    """Show a tqdm progress bar."""

    def __post_init__(self) -> None:
        check_choice("device", self.device, DEVICES)
        check_choice("activation", self.activation, ("tanh", "relu"))
        check_range("noise_correlation", self.noise_correlation, 0.0, 0.999)
        for name in ("steps", "num_envs", "num_steps", "eval_episodes", "threads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected an integer >= 1")
        if self.eval_every < 0:
            raise ConfigError(
                f"invalid eval_every {self.eval_every!r}: expected 0 (end only) or a step count"
            )
        if self.seed < 0:
            raise ConfigError(f"invalid seed {self.seed!r}: expected a non-negative integer")

    @property
    def batch_size(self) -> int:
        """Transitions per PPO update."""
        return self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        """Rollout + update iterations: ceil(steps / batch_size)."""
        return -(-self.steps // self.batch_size)


@dataclass
class EvaluateConfig:
    """Evaluate a shipped (or given) expert (``python -m rm_discriminator.experts.trainer evaluate``)."""

    env: str = "Hopper-v5"
    """Environment id of the expert to evaluate."""
    episodes: int = 10
    """Number of evaluation episodes."""
    seed: int = 1000
    """Seed of the first evaluation episode (episode i is reset with seed + i)."""
    dir: str = ""
    """Directory holding <env>.safetensors + <env>.json; empty: the shipped experts."""
    json: bool = False
    """Print one JSON object {env, mean_return, std_return, episodes} instead of a sentence."""
    record: bool = False
    """Also write the result (with seed and command) into the expert's JSON as ``independent_evaluation``: the
    training-time ``evaluation`` is the best of several, hence optimistic; this one is on fresh seeds."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"invalid episodes {self.episodes!r}: expected an integer >= 1")


# ----------------------------------------------------------------------------------------------- environments


class ProprioEnv:
    """The project's environment core (``rm_sim.pixel_env.PixelEnv``, render=False) seen through its proprioceptive
    observation: ``reset(seed) -> obs``, ``step(action) -> (obs, reward, terminated, truncated)``, float32 obs.
    PixelEnv reproduces gymnasium's -v5 dynamics, rewards, terminations, time limits and reset noise exactly."""

    def __init__(self, env_id: str):
        self.env = PixelEnv(env_id, render=False)
        spec = self.env.spec
        self.action_low = np.asarray(spec.action_low, np.float32)
        self.action_high = np.asarray(spec.action_high, np.float32)
        self.obs_dim = int(spec.obs_dim)
        self.action_dim = int(spec.action_dim)

    def reset(self, seed: int | None = None) -> np.ndarray:
        self.env.reset(seed=seed)
        return self.env.proprio_obs().astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        _, reward, terminated, truncated, _ = self.env.step(action)
        return self.env.proprio_obs().astype(np.float32), float(reward), bool(terminated), bool(truncated)


def make_env(env_id: str) -> ProprioEnv:
    """One proprioceptive environment for ``env_id`` (ConfigError listing the valid ids if unknown)."""
    return ProprioEnv(env_id)


class VecEnv:
    """``num_envs`` environments stepped in lockstep in this process, auto-reset.

    ``step`` returns the TRUE next observation (the final one for an episode that just ended) separately from
    the observation the policy sees next (the reset one), so that time-limit truncation can bootstrap.
    """

    def __init__(self, env_id: str, num_envs: int, seed: int, make: Callable[[str], Any] | None = None):
        self.envs = [(make or make_env)(env_id) for _ in range(num_envs)]
        self.action_low = self.envs[0].action_low
        self.action_high = self.envs[0].action_high
        self.obs_dim = self.envs[0].obs_dim
        self.action_dim = self.envs[0].action_dim
        self.seed = seed
        self.ep_return = np.zeros(num_envs)
        self.ep_length = np.zeros(num_envs, dtype=np.int64)

    def reset(self) -> np.ndarray:
        return np.stack([env.reset(seed=self.seed + i) for i, env in enumerate(self.envs)]).astype(np.float32)

    def step(self, actions: np.ndarray):
        """-> (obs, rewards, terminated, truncated, next_obs_true, finished [(return, length), ...])."""
        n = len(self.envs)
        obs = np.empty((n, self.obs_dim), np.float32)
        true_next = np.empty((n, self.obs_dim), np.float32)
        rewards = np.empty(n, np.float32)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        finished = []
        clipped = np.clip(actions, self.action_low, self.action_high)
        for i, env in enumerate(self.envs):
            o, r, term, trunc = env.step(clipped[i])
            rewards[i] = r
            true_next[i] = o
            self.ep_return[i] += r
            self.ep_length[i] += 1
            if term or trunc:
                terminated[i], truncated[i] = term, trunc and not term
                finished.append((float(self.ep_return[i]), int(self.ep_length[i])))
                self.ep_return[i], self.ep_length[i] = 0.0, 0
                o = env.reset()
            obs[i] = o
        return obs, rewards, terminated, truncated, true_next, finished


class RunningMeanStd:
    """Running mean / variance over batches (Chan et al.'s parallel update), float64."""

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = epsilon

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        batch_mean, batch_var, batch_count = x.mean(0), x.var(0), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        self.var = m2 / total
        self.count = total


def normalize_obs(obs: np.ndarray, mean: np.ndarray, var: np.ndarray, clip: float) -> np.ndarray:
    """(obs - mean) / sqrt(var + 1e-8) clipped to [-clip, clip], float32."""
    return np.clip((obs - mean) / np.sqrt(var + 1e-8), -clip, clip).astype(np.float32)


# ----------------------------------------------------------------------------------------------- the policy


def build_actor(obs_dim: int, action_dim: int, hidden: Sequence[int], activation: str, log_std_init: float):
    """The expert's actor: ``rm_policy.nets.Actor`` on an ``MLPEncoder``."""
    return Actor(MLPEncoder(obs_dim, hidden, activation), action_dim, log_std_init=log_std_init)


class ExpertPolicy:
    """A trained expert: ``policy(obs) -> action``, deterministic (the Gaussian mean), clipped to the bounds.

    ``obs`` is a gymnasium proprioceptive observation ``(obs_dim,)`` or a batch ``(B, obs_dim)``; the
    observation normaliser is frozen inside. ``meta`` holds the JSON next to the weights.
    """

    def __init__(self, actor: Actor, obs_mean: np.ndarray, obs_var: np.ndarray, meta: dict[str, Any]):
        self.actor = actor.eval()
        self.obs_mean = np.asarray(obs_mean, np.float64)
        self.obs_var = np.asarray(obs_var, np.float64)
        self.meta = meta
        self.env_id = meta["env"]
        self.obs_clip = float(meta["obs_clip"])
        self.action_low = np.asarray(meta["action_low"], np.float32)
        self.action_high = np.asarray(meta["action_high"], np.float32)

    @property
    def obs_dim(self) -> int:
        return int(self.obs_mean.shape[0])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        if batch.ndim != 2 or batch.shape[1] != self.obs_dim:
            raise ValueError(
                f"ExpertPolicy({self.env_id}): observation of shape {obs.shape}; expected ({self.obs_dim},) "
                f"or (B, {self.obs_dim}), the gymnasium proprioceptive observation of {self.env_id}"
            )
        x = torch.from_numpy(normalize_obs(batch, self.obs_mean, self.obs_var, self.obs_clip))
        with torch.no_grad():
            action, _ = self.actor.act(x, deterministic=True)
        action = np.clip(action.numpy(), self.action_low, self.action_high)
        return action[0] if single else action


def save_expert(out_dir: str | Path, actor: Actor, obs_rms: RunningMeanStd, meta: dict[str, Any]) -> Path:
    """Write ``<env>.safetensors`` (actor weights + normaliser) and ``<env>.json`` atomically; return the
    weights path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env_id = meta["env"]
    tensors = {f"actor.{k}": v.detach().cpu().contiguous() for k, v in actor.state_dict().items()}
    tensors["obs_rms.mean"] = torch.from_numpy(obs_rms.mean.copy())
    tensors["obs_rms.var"] = torch.from_numpy(obs_rms.var.copy())
    weights, info = out / f"{env_id}.safetensors", out / f"{env_id}.json"
    tmp_w, tmp_i = weights.with_suffix(".safetensors.tmp"), info.with_suffix(".json.tmp")
    save_file(tensors, str(tmp_w))
    tmp_i.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp_w, weights)
    os.replace(tmp_i, info)
    return weights


def load_expert(env_id: str, directory: str | Path | None = None) -> ExpertPolicy:
    """Load the expert of ``env_id`` from ``directory`` (default: the shipped ones); safetensors + JSON only."""
    d = Path(directory) if directory else EXPERTS_DIR
    weights, info = d / f"{env_id}.safetensors", d / f"{env_id}.json"
    if not weights.is_file() or not info.is_file():
        shipped = sorted(p.stem for p in EXPERTS_DIR.glob("*.safetensors")) if EXPERTS_DIR.is_dir() else []
        raise FileNotFoundError(
            f"no expert for {env_id!r} in {d}: expected {weights.name} and {info.name}; shipped experts: "
            f"{shipped or 'none'}; train one with `python -m rm_discriminator.experts.trainer train --env {env_id} "
            f"--out {d}`"
        )
    meta = json.loads(info.read_text())
    tensors = load_file(str(weights))
    actor = build_actor(
        meta["obs_dim"], meta["action_dim"], meta["hidden"], meta["activation"], meta["log_std_init"]
    )
    try:
        load_state_dict_checked(
            actor, {k[len("actor.") :]: v for k, v in tensors.items() if k.startswith("actor.")}
        )
    except StateDictMismatch as exc:
        raise ValueError(
            f"expert {weights} does not fit the network its {info.name} describes ({exc}); expected the pair "
            f"written by `python -m rm_discriminator.experts.trainer train --env {env_id}`: train it again"
        ) from None
    return ExpertPolicy(actor, tensors["obs_rms.mean"].numpy(), tensors["obs_rms.var"].numpy(), meta)


def evaluate_policy(
    policy, env_id: str, episodes: int, seed: int, make: Callable[[str], Any] | None = None
) -> dict[str, Any]:
    """Run ``episodes`` episodes of ``policy(obs batch) -> actions`` in parallel environments (episode i reset
    with seed + i; ``make(env_id)`` builds them, default :func:`make_env`); return {env, mean_return,
    std_return, episodes, returns, lengths}."""
    envs = [(make or make_env)(env_id) for _ in range(episodes)]
    obs = np.stack([env.reset(seed=seed + i) for i, env in enumerate(envs)]).astype(np.float32)
    returns, lengths = np.zeros(episodes), np.zeros(episodes, dtype=np.int64)
    alive = np.ones(episodes, bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        actions = policy(obs[idx])
        for j, i in enumerate(idx):
            o, r, term, trunc = envs[i].step(actions[j])
            obs[i] = o
            returns[i] += r
            lengths[i] += 1
            if term or trunc:
                alive[i] = False
    return {
        "env": env_id,
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "episodes": episodes,
        "returns": [float(r) for r in returns],
        "lengths": [int(n) for n in lengths],
    }


# ----------------------------------------------------------------------------------------------- training


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    best_eval: dict[str, Any] | None
    """The best periodic evaluation (the one saved), or None if none ran."""
    env_steps: int
    """Environment steps taken."""
    wall_clock_s: float
    """Training wall-clock time in seconds (evaluations included)."""
    train_steps_per_s: float
    """Environment steps per second of training alone (rollouts + updates, evaluations excluded)."""
    history: list[dict[str, float]] = field(default_factory=list)
    """One row per evaluation: step, mean_return, std_return."""
    saved: Path | None = None
    """Path of the saved weights, if any were saved."""


def train(
    cfg: TrainConfig,
    ppo_cfg: PPOConfig,
    command: str = "",
    save: bool = True,
    log=print,
    make_env: Callable[[str], Any] | None = None,
) -> TrainResult:
    """Train an expert for ``cfg.env``; save the best evaluation so far under ``cfg.out`` as it happens.

    ``make_env(env_id)`` builds the training and evaluation environments (default: :class:`ProprioEnv`; the
    offset probe task passes its own, ``rm_discriminator.experts.offset``)."""
    torch.set_num_threads(cfg.threads)
    set_random_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    sample_gen = torch.Generator(device=device).manual_seed(cfg.seed + 1)
    envs = VecEnv(cfg.env, cfg.num_envs, cfg.seed, make=make_env)
    n, t_len, obs_dim, act_dim = cfg.num_envs, cfg.num_steps, envs.obs_dim, envs.action_dim
    actor = build_actor(obs_dim, act_dim, cfg.hidden, cfg.activation, cfg.log_std_init).to(device)
    critic = Critic(MLPEncoder(obs_dim, cfg.hidden, cfg.activation)).to(device)
    ppo = PPO(actor, critic, *PPO.make_optimizers(actor, critic, ppo_cfg), ppo_cfg)
    noise = (
        CorrelatedNoise(n, act_dim, cfg.noise_correlation, sample_gen) if cfg.noise_correlation > 0 else None
    )
    obs_rms, ret_rms = RunningMeanStd((obs_dim,)), RunningMeanStd(())
    disc_return = np.zeros(n)

    buf_obs = np.zeros((t_len, n, obs_dim), np.float32)
    buf_next = np.zeros((t_len, n, obs_dim), np.float32)
    buf_act = np.zeros((t_len, n, act_dim), np.float32)
    buf_logp = np.zeros((t_len, n), np.float32)
    buf_rew = np.zeros((t_len, n), np.float32)
    buf_term = np.zeros((t_len, n), bool)
    buf_trunc = np.zeros((t_len, n), bool)

    raw_obs = envs.reset()
    obs_rms.update(raw_obs)
    meta_base = {
        "env": cfg.env,
        "obs_dim": obs_dim,
        "action_dim": act_dim,
        "hidden": list(cfg.hidden),
        "activation": cfg.activation,
        "log_std_init": cfg.log_std_init,
        "obs_clip": cfg.obs_clip,
        "action_low": envs.action_low.tolist(),
        "action_high": envs.action_high.tolist(),
        "command": command,
        "seed": cfg.seed,
        "train_config": to_dict(cfg),
        "ppo_config": to_dict(ppo_cfg),
    }
    result = TrainResult(best_eval=None, env_steps=0, wall_clock_s=0.0, train_steps_per_s=0.0)
    start = time.perf_counter()
    eval_time = 0.0
    next_eval = cfg.eval_every if cfg.eval_every > 0 else cfg.steps
    recent: list[float] = []
    bar = None
    if cfg.progress:
        bar = tqdm(
            total=cfg.num_iterations * cfg.batch_size, unit="step", dynamic_ncols=True, file=sys.stderr
        )

    def run_eval(step: int) -> bool:
        nonlocal eval_time
        t0 = time.perf_counter()
        policy = ExpertPolicy(actor.cpu(), obs_rms.mean, obs_rms.var, meta_base)
        ev = evaluate_policy(policy, cfg.env, cfg.eval_episodes, seed=cfg.seed + 100_000, make=make_env)
        actor.to(device).train()
        eval_time += time.perf_counter() - t0
        row = {"step": step, "mean_return": ev["mean_return"], "std_return": ev["std_return"]}
        result.history.append(row)
        log(f"eval step={step} mean_return={ev['mean_return']:.2f} std={ev['std_return']:.2f}")
        if result.best_eval is None or ev["mean_return"] >= result.best_eval["mean_return"]:
            result.best_eval = {**ev, "step": step}
            if save:
                meta = {
                    **meta_base,
                    "steps": step,
                    "wall_clock_s": round(time.perf_counter() - start, 1),
                    "evaluation": {k: ev[k] for k in ("mean_return", "std_return", "episodes", "returns")},
                    "evaluation_seed": cfg.seed + 100_000,
                }
                result.saved = save_expert(cfg.out, actor.cpu(), obs_rms, meta)
                actor.to(device)
        return cfg.stop_return is not None and ev["mean_return"] >= cfg.stop_return

    step = 0
    for iteration in range(cfg.num_iterations):
        progress = iteration / cfg.num_iterations
        actor.eval()
        for t in range(t_len):
            obs_n = normalize_obs(raw_obs, obs_rms.mean, obs_rms.var, cfg.obs_clip)
            with torch.no_grad():
                eps = None if noise is None else noise.draw(range(n))
                action, logp = actor.act(torch.from_numpy(obs_n).to(device), generator=sample_gen, noise=eps)
            action_np = action.cpu().numpy()
            raw_obs, rew, term, trunc, true_next, finished = envs.step(action_np)
            if noise is not None:
                for e in np.flatnonzero(term | trunc):
                    noise.restart(int(e))
            obs_rms.update(raw_obs)
            buf_obs[t] = obs_n
            buf_next[t] = normalize_obs(true_next, obs_rms.mean, obs_rms.var, cfg.obs_clip)
            buf_act[t] = action_np
            buf_logp[t] = logp.cpu().numpy()
            if cfg.scale_rewards:
                disc_return = disc_return * ppo_cfg.gamma + rew
                ret_rms.update(disc_return)
                rew = np.clip(rew / np.sqrt(ret_rms.var + 1e-8), -cfg.reward_clip, cfg.reward_clip)
                disc_return[term | trunc] = 0.0
            buf_rew[t] = rew
            buf_term[t], buf_trunc[t] = term, trunc
            for ret, _length in finished:
                recent.append(ret)
        step += n * t_len
        actor.train()
        with torch.no_grad():
            obs_t = torch.from_numpy(buf_obs).to(device)
            values = critic(obs_t.reshape(-1, obs_dim)).reshape(t_len, n)
            next_values = critic(torch.from_numpy(buf_next).to(device).reshape(-1, obs_dim)).reshape(t_len, n)
        adv, ret = compute_gae(
            torch.from_numpy(buf_rew).to(device),
            values,
            next_values,
            torch.from_numpy(buf_term).to(device),
            torch.from_numpy(buf_trunc).to(device),
            ppo_cfg.gamma,
            ppo_cfg.gae_lambda,
        )
        batch = {
            "obs": obs_t.reshape(-1, obs_dim),
            "actions": torch.from_numpy(buf_act).to(device).reshape(-1, act_dim),
            "old_log_prob": torch.from_numpy(buf_logp).to(device).reshape(-1),
            "advantages": adv.reshape(-1),
            "returns": ret.reshape(-1),
            "values": values.reshape(-1),
        }
        metrics = ppo.update(batch, gen, progress=progress)
        if bar is not None:
            bar.update(n * t_len)
            if recent:
                bar.set_postfix(
                    ret=f"{np.mean(recent[-20:]):.1f}",
                    kl=f"{metrics['ppo/approx_kl']:.4f}",
                    best=f"{result.best_eval['mean_return']:.1f}" if result.best_eval else "-",
                )
        if step >= next_eval or iteration == cfg.num_iterations - 1:
            next_eval += cfg.eval_every if cfg.eval_every > 0 else cfg.steps
            if run_eval(step):
                break
    if bar is not None:
        bar.close()
    result.env_steps = step
    result.wall_clock_s = time.perf_counter() - start
    result.train_steps_per_s = step / max(result.wall_clock_s - eval_time, 1e-9)
    return result


# ----------------------------------------------------------------------------------------------- CLI


def _train_parser(sub) -> None:
    p = sub.add_parser(
        "train", help=TrainConfig.__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    add_arguments(p, TrainConfig)
    add_arguments(p, PPOConfig, prefix="ppo_")


def _evaluate_parser(sub) -> None:
    p = sub.add_parser("evaluate", help=EvaluateConfig.__doc__)
    add_arguments(p, EvaluateConfig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rm_discriminator.experts.trainer", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)
    _evaluate_parser(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    ns = parser.parse_args(argv)
    try:
        if ns.command == "train":
            env_id = ns.env or TrainConfig.env
            cfg = namespace_to_config(TrainConfig, ns, yaml_values=PRESETS.get(env_id, {}))
            ppo_cfg = namespace_to_config(
                PPOConfig,
                ns,
                prefix="ppo_",
                yaml_values={**PPO_EXPERT_DEFAULTS, **PPO_PRESETS.get(env_id, {})},
            )
            command = "python -m rm_discriminator.experts.trainer " + shlex.join(argv)
            res = train(cfg, ppo_cfg, command=command, log=lambda s: print(s, file=sys.stderr, flush=True))
            summary = {
                "env": cfg.env,
                "env_steps": res.env_steps,
                "wall_clock_s": round(res.wall_clock_s, 1),
                "train_steps_per_s": round(res.train_steps_per_s, 1),
                "best_eval": {k: res.best_eval[k] for k in ("step", "mean_return", "std_return")}
                if res.best_eval
                else None,
                "saved": str(res.saved) if res.saved else None,
            }
            print(json.dumps(summary))
        else:
            cfg = namespace_to_config(EvaluateConfig, ns)
            policy = load_expert(cfg.env, cfg.dir or None)
            ev = evaluate_policy(policy, cfg.env, cfg.episodes, cfg.seed)
            out = {k: ev[k] for k in ("env", "mean_return", "std_return", "episodes")}
            if cfg.record:
                info = Path(cfg.dir or EXPERTS_DIR) / f"{cfg.env}.json"
                meta = json.loads(info.read_text())
                meta["independent_evaluation"] = {
                    **out,
                    "returns": ev["returns"],
                    "seed": cfg.seed,
                    "command": "python -m rm_discriminator.experts.trainer " + shlex.join(argv),
                }
                tmp = info.with_suffix(".json.tmp")
                tmp.write_text(json.dumps(meta, indent=2) + "\n")
                os.replace(tmp, info)
            if cfg.json:
                print(json.dumps(out))
            else:
                print(
                    f"{cfg.env}: mean return {out['mean_return']:.2f} +- {out['std_return']:.2f} over "
                    f"{cfg.episodes} episodes"
                )
    except (ConfigError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
