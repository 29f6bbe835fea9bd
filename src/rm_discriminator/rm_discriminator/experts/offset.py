"""The offset probe task: InvertedPendulum-v5 where the demonstrations hold the cart at x* on the rail.

On InvertedPendulum-v5 a constant reward learns to balance as well as imitation does, so a return of 1000 shows
learning from pixels, not imitation. Here the expert balances the pole AND holds the cart at an offset position
x* (default +0.5 m; any x* in [-0.6, 0.6]); the imitation agent sees only the frames of these demonstrations,
and the task's own reward and termination are unchanged (1 per step while the pole stands). Surviving is then
not enough: the probe metric is the mean |x - x*| over the evaluation episodes, beside the true return.

- :class:`OffsetPendulumEnv`: the expert's training environment, on the proprioceptive state with x* appended
  to the observation (x* drawn per episode during training, so one expert serves every x*) and a reward that
  pays balance and closeness to x*.
- :func:`conditioned` turns the x*-conditioned expert into a ``policy(proprio_obs) -> action`` for one x*.
- :func:`evaluate_expert`: true return and mean |x - x*| of a proprioceptive policy.
- :func:`offset_demos`: the demonstrations of one x*, recorded from the shipped offset expert on first use.

Command line::

    python -m rm_discriminator.experts.offset train [--steps N --seed S --out DIR]     # the expert (shipped one: see JSON)
    python -m rm_discriminator.experts.offset evaluate --target-x 0.5 -0.4 [--episodes 10] [--json]
    python -m rm_discriminator.experts.offset record --target-x -0.4 [--out DIR] [--episodes 8]   # demos for any x*
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rm_discriminator.core.config import PPOConfig
from rm_discriminator.experts import trainer as expert_mod
from rm_msgs_py.config import add_arguments, check_choice, check_range, namespace_to_config, to_dict
from rm_msgs_py.errors import ConfigError
from rm_sim.demos.defaults import DEFAULT_EPISODES, DEFAULT_SEED, cache_root, cached_demos, render_fingerprint
from rm_sim.demos.record import RecordConfig, record
from rm_sim.pixel_env import PixelEnv

BASE_ENV = "InvertedPendulum-v5"
"""The environment the imitation agent runs in (unchanged reward and termination)."""

OFFSET_EXPERT = "InvertedPendulum-v5-offset"
"""Name of the x*-conditioned expert (``rm_discriminator/experts/shipped/InvertedPendulum-v5-offset.*``)."""

DEFAULT_TARGET_X = 0.5
"""The shipped default x* (m)."""

TARGET_RANGE = (-0.6, 0.6)
"""The x* the task supports (m): the cart and its 0.6 m pole stay inside the rail (+-1 m) and the camera's view."""

TRAIN_RANGE = (-0.7, 0.7)
"""x* is drawn uniformly from this range per training episode (a margin beyond TARGET_RANGE)."""

CLOSENESS_SCALE = 0.25
"""Length scale (m) of the expert's closeness reward exp(-|x - x*| / scale)."""

PROBE_MAX_OFFSET = 0.1
"""The probe's pass mark (m): mean |x - x*| below this (the imitation target and the expert's test)."""


def check_target_x(target_x: float, name: str = "target_x") -> float:
    """``target_x`` as a float if it lies in :data:`TARGET_RANGE`, else ConfigError naming the range."""
    lo, hi = TARGET_RANGE
    x = float(target_x)
    if not (np.isfinite(x) and lo <= x <= hi):
        raise ConfigError(
            f"invalid {name} {target_x!r}: expected a cart position x* in [{lo}, {hi}] m (the rail is +-1 m; "
            f"the default is {DEFAULT_TARGET_X})"
        )
    return x


def cart_x(env: PixelEnv) -> float:
    """The cart's position on the rail (m): InvertedPendulum's slider joint, qpos[0]."""
    return float(env.data.qpos[0])


def abs_offsets(xs: Sequence[float] | np.ndarray, target_x: float) -> float:
    """Mean |x - x*| (m) over the cart positions ``xs`` of one episode (NaN for an empty episode)."""
    x = np.asarray(xs, dtype=np.float64)
    return float(np.abs(x - float(target_x)).mean()) if x.size else float("nan")


def offset_reward(x: float, target_x: float, alive: float) -> float:
    """The expert's training reward: the task's own ``alive`` reward (1 while the pole stands) plus
    closeness ``exp(-|x - x*| / CLOSENESS_SCALE)`` in (0, 1], paid only while alive. Never negative, so that
    dropping the pole never pays."""
    return float(alive) * (1.0 + float(np.exp(-abs(x - target_x) / CLOSENESS_SCALE)))


# ----------------------------------------------------------------------------------------------- the expert's env


class OffsetPendulumEnv:
    """The offset expert's training/evaluation environment (the interface of ``expert.ProprioEnv``).

    Observation: InvertedPendulum-v5's ``(x, theta, x_dot, theta_dot)`` with x* appended, float32 ``(5,)``.
    Reward: :func:`offset_reward`; termination and time limit: the task's own. ``target_x`` None draws x*
    uniformly from :data:`TRAIN_RANGE` at every reset (from a generator seeded by the first seeded reset).
    """

    def __init__(self, target_x: float | None = None):
        self.env = PixelEnv(BASE_ENV, render=False)
        spec = self.env.spec
        self.action_low = np.asarray(spec.action_low, np.float32)
        self.action_high = np.asarray(spec.action_high, np.float32)
        self.obs_dim = int(spec.obs_dim) + 1
        self.action_dim = int(spec.action_dim)
        self.fixed_target = None if target_x is None else float(target_x)
        self.target_x = DEFAULT_TARGET_X if target_x is None else float(target_x)
        self._rng = np.random.default_rng(0)

    def _obs(self) -> np.ndarray:
        return np.append(self.env.proprio_obs(), self.target_x).astype(np.float32)

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self.fixed_target is None:
            self.target_x = float(self._rng.uniform(*TRAIN_RANGE))
        self.env.reset(seed=seed)
        return self._obs()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        _, reward, terminated, truncated, _ = self.env.step(action)
        shaped = offset_reward(cart_x(self.env), self.target_x, 0.0 if terminated else reward)
        return self._obs(), shaped, bool(terminated), bool(truncated)


def make_training_env(env_id: str) -> OffsetPendulumEnv:
    """``make_env`` for ``expert.train`` / ``expert.evaluate_policy``: x* drawn per episode."""
    if env_id != OFFSET_EXPERT:
        raise ConfigError(f"invalid env {env_id!r}: the offset task's expert is {OFFSET_EXPERT!r}")
    return OffsetPendulumEnv()


def conditioned(
    policy: Callable[[np.ndarray], np.ndarray], target_x: float
) -> Callable[[np.ndarray], np.ndarray]:
    """``policy(obs + [x*]) -> action`` as a ``policy(obs) -> action`` on InvertedPendulum-v5's own observation
    ``(4,)`` or ``(B, 4)`` (what ``rm_sim.demos.record`` and the evaluations give a policy)."""
    x = float(target_x)

    def act(obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        col = np.full(obs.shape[:-1] + (1,), x, np.float32)
        return policy(np.concatenate([obs, col], axis=-1))

    return act


def load_offset_expert(directory: str | Path | None = None):
    """The x*-conditioned ``expert.ExpertPolicy`` (default: the shipped one); observation ``(5,)``."""
    return expert_mod.load_expert(OFFSET_EXPERT, directory)


def evaluate_expert(
    policy: Callable[[np.ndarray], np.ndarray], target_x: float, episodes: int, seed: int
) -> dict[str, Any]:
    """Run ``episodes`` episodes of ``policy(obs (B, 4)) -> actions`` on InvertedPendulum-v5 (episode i reset
    with seed + i), all in lockstep; return the TRUE return and the probe metric:
    ``{target_x, episodes, seed, mean_return, std_return, returns, lengths, mean_abs_offset, abs_offsets}``.

    The probe metric of an episode is the mean |x - x*| over the cart positions after each of its steps."""
    check_range("episodes", episodes, 1)
    envs = [PixelEnv(BASE_ENV, render=False) for _ in range(episodes)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    returns, lengths = np.zeros(episodes), np.zeros(episodes, dtype=np.int64)
    xs: list[list[float]] = [[] for _ in range(episodes)]
    alive = np.ones(episodes, bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        actions = policy(np.stack([envs[i].proprio_obs() for i in idx]).astype(np.float32))
        for j, i in enumerate(idx):
            _, r, term, trunc, _ = envs[i].step(actions[j])
            returns[i] += r
            lengths[i] += 1
            xs[i].append(cart_x(envs[i]))
            if term or trunc:
                alive[i] = False
    offsets = [abs_offsets(x, target_x) for x in xs]
    return {
        "target_x": float(target_x),
        "episodes": int(episodes),
        "seed": int(seed),
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "returns": [float(r) for r in returns],
        "lengths": [int(n) for n in lengths],
        "mean_abs_offset": float(np.mean(offsets)),
        "abs_offsets": offsets,
    }


def zero_policy(obs: np.ndarray) -> np.ndarray:
    """Zero actions for a batch of observations ``(B, obs_dim) -> (B, 1)``."""
    return np.zeros((np.asarray(obs).shape[0], 1), np.float32)


# ----------------------------------------------------------------------------------------------- demonstrations


def demos_name(target_x: float, colors: int, episodes: int, seed: int) -> str:
    """Folder name of the offset demos of one x* (the render fingerprint is appended by :func:`offset_demos`)."""
    return f"{OFFSET_EXPERT}{float(target_x):+.2f}-c{colors}-e{episodes}-s{seed}"


def record_offset(cfg: OffsetRecordConfig, policy=None):
    """Record the offset expert's demonstrations for ``cfg.target_x`` into ``cfg.out`` (``rm_sim.demos.record``
    with the conditioned policy passed in); returns the demo's ``DemoInfo``."""

    expert = policy if policy is not None else load_offset_expert(cfg.expert_dir or None)
    rec = RecordConfig(
        env=BASE_ENV,
        out=cfg.out,
        episodes=cfg.episodes,
        seed=cfg.seed,
        colors=cfg.colors,
        backend=cfg.backend,
        overwrite=cfg.overwrite,
        progress=cfg.progress,
    )
    meta = {k: v for k, v in expert.meta.items() if isinstance(v, str | int | float | bool)}
    who = {"expert": OFFSET_EXPERT, "target_x": float(cfg.target_x), "expert_meta": meta}
    return record(rec, policy=conditioned(expert, cfg.target_x), who=who)


def offset_demos_path(target_x: float = DEFAULT_TARGET_X, colors: int = 1) -> Path:
    """Where the cached offset demos of ``target_x`` live (8 episodes, seed 0), whether or not they exist yet."""

    name = demos_name(check_target_x(target_x), colors, DEFAULT_EPISODES, DEFAULT_SEED)
    return cache_root() / "demos" / f"{name}-r{render_fingerprint(BASE_ENV)}"


def offset_demos(target_x: float = DEFAULT_TARGET_X, colors: int = 1, *, progress: bool = False) -> Path:
    """The offset demos of ``target_x`` (8 episodes, seed 0), recorded from the shipped offset expert on first
    use and cached like the default demos (``rm_sim.demos.defaults``); returns the folder."""

    path = offset_demos_path(target_x, colors)
    cfg = OffsetRecordConfig(
        target_x=target_x,
        out=str(path),
        episodes=DEFAULT_EPISODES,
        seed=DEFAULT_SEED,
        colors=colors,
        progress=progress,
    )
    return cached_demos(path, lambda: record_offset(cfg))


# ----------------------------------------------------------------------------------------------- CLI

PRESET: dict[str, Any] = {"env": OFFSET_EXPERT, "steps": 1_000_000, "eval_every": 20_480, "eval_episodes": 16}
"""TrainConfig values of the offset expert (flags override them)."""


@dataclass
class OffsetRecordConfig:
    """Record the offset expert's demonstrations for one x* (a rosbag2 folder like any demo folder)."""

    target_x: float = DEFAULT_TARGET_X
    """Cart position x* (m) the expert holds, in [-0.6, 0.6]."""
    out: str = ""
    """Output demo folder; empty: the cached 8-episode, seed-0 folder recorded on first use (path printed)."""
    episodes: int = 8
    """Number of episodes to record (the paper uses 8 demonstrations)."""
    seed: int = 0
    """Episode i is reset with seed + i."""
    colors: int = 1
    """Channels per frame: 1 = grayscale (mono8, as in the paper), 3 = RGB (rgb8)."""
    backend: str = "auto"
    """Headless GL backend: auto ($MUJOCO_GL, else egl), egl or osmesa."""
    expert_dir: str = ""
    """Folder holding InvertedPendulum-v5-offset.safetensors + .json; empty: the shipped offset expert."""
    overwrite: bool = False
    """Replace the output folder if it exists."""
    progress: bool = True
    """Show a progress bar on stderr."""

    def __post_init__(self) -> None:
        self.target_x = check_target_x(self.target_x)
        check_range("episodes", self.episodes, 1)
        check_range("seed", self.seed, 0)
        check_choice("colors", self.colors, (1, 3))


@dataclass
class OffsetEvaluateConfig:
    """Evaluate the offset expert (and zero actions) on InvertedPendulum-v5: true return and mean |x - x*|."""

    target_x: tuple[float, ...] = (DEFAULT_TARGET_X,)
    """The x* (m) to evaluate, each in [-0.6, 0.6]."""
    episodes: int = 10
    """Evaluation episodes per x*."""
    seed: int = 1_000_000
    """Seed of the first episode (episode i is reset with seed + i): rm_discriminator.experiments.evaluate's default."""
    expert_dir: str = ""
    """Folder holding InvertedPendulum-v5-offset.safetensors + .json; empty: the shipped offset expert."""
    json: bool = False
    """Print one JSON object per line instead of sentences."""
    record: bool = False
    """Also write the rows (with the command) into the expert's JSON as ``probe_evaluation``."""

    def __post_init__(self) -> None:
        self.target_x = tuple(check_target_x(x) for x in self.target_x)
        check_range("episodes", self.episodes, 1)
        check_range("seed", self.seed, 0)


def run_evaluate(cfg: OffsetEvaluateConfig) -> list[dict[str, Any]]:
    """Rows ``{policy, target_x, mean_return, mean_abs_offset, ...}`` for the expert and zero actions."""
    expert = load_offset_expert(cfg.expert_dir or None)
    rows = []
    for x in cfg.target_x:
        for name, pol in (("expert", conditioned(expert, x)), ("zero", zero_policy)):
            ev = evaluate_expert(pol, x, cfg.episodes, cfg.seed)
            rows.append({"policy": name, **{k: v for k, v in ev.items() if k not in ("abs_offsets",)}})
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rm_discriminator.experts.offset", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "train", help="train the x*-conditioned expert (rm_discriminator.experts.trainer's trainer)"
    )
    add_arguments(p, expert_mod.TrainConfig)
    add_arguments(p, PPOConfig, prefix="ppo_")
    add_arguments(sub.add_parser("evaluate", help=OffsetEvaluateConfig.__doc__), OffsetEvaluateConfig)
    add_arguments(sub.add_parser("record", help=OffsetRecordConfig.__doc__), OffsetRecordConfig)
    argv = list(sys.argv[1:] if argv is None else argv)
    ns = parser.parse_args(argv)
    command = "python -m rm_discriminator.experts.offset " + shlex.join(argv)
    try:
        if ns.command == "train":
            cfg = namespace_to_config(expert_mod.TrainConfig, ns, yaml_values=PRESET)
            if cfg.env != OFFSET_EXPERT:
                raise ConfigError(f"invalid env {cfg.env!r}: the offset expert trains on {OFFSET_EXPERT!r}")
            ppo_cfg = namespace_to_config(
                PPOConfig, ns, prefix="ppo_", yaml_values=expert_mod.PPO_EXPERT_DEFAULTS
            )
            res = expert_mod.train(
                cfg,
                ppo_cfg,
                command=command,
                make_env=make_training_env,
                log=lambda s: print(s, file=sys.stderr, flush=True),
            )
            best = res.best_eval
            print(
                json.dumps(
                    {
                        "env": cfg.env,
                        "env_steps": res.env_steps,
                        "wall_clock_s": round(res.wall_clock_s, 1),
                        "best_eval": {k: best[k] for k in ("step", "mean_return")} if best else None,
                        "saved": str(res.saved) if res.saved else None,
                        "train_config": to_dict(cfg),
                    }
                )
            )
        elif ns.command == "evaluate":
            cfg = namespace_to_config(OffsetEvaluateConfig, ns)
            rows = run_evaluate(cfg)
            if cfg.record:
                info = Path(cfg.expert_dir or expert_mod.EXPERTS_DIR) / f"{OFFSET_EXPERT}.json"
                meta = json.loads(info.read_text())
                meta["probe_evaluation"] = {"command": command, "rows": rows}
                tmp = info.with_suffix(".json.tmp")
                tmp.write_text(json.dumps(meta, indent=2) + "\n")
                os.replace(tmp, info)
            for row in rows:
                if cfg.json:
                    print(json.dumps({k: v for k, v in row.items() if k not in ("returns", "lengths")}))
                else:
                    print(
                        f"x* = {row['target_x']:+.2f} {row['policy']:6s}: true return {row['mean_return']:7.1f} "
                        f"+- {row['std_return']:.1f}, mean |x - x*| {row['mean_abs_offset']:.3f} m "
                        f"({row['episodes']} episodes, seeds {row['seed']}..)"
                    )
        else:
            cfg = namespace_to_config(OffsetRecordConfig, ns)
            if not cfg.out:
                path = offset_demos(cfg.target_x, cfg.colors, progress=cfg.progress)
                print(f"offset demos of x* = {cfg.target_x:+.2f}: {path}")
            else:
                info = record_offset(cfg)
                print(
                    f"wrote {cfg.out}: {len(info.episodes)} episodes, {info.num_frames} frames, x* = {cfg.target_x:+.2f}"
                )
    except (ConfigError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # DemoError (an existing --out without --overwrite, ...)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
