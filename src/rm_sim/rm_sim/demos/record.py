"""Demonstration recording: run a policy in its environment and save what the agent would see.

``python -m rm_sim.demos record --expert random`` records uniform random actions; the experts (the shipped ones,
trained ones, the offset probe's) live in rm_discriminator, which records with them through :func:`record`
(``python -m rm_discriminator.experts.record``).

Every visited state is rendered by :class:`rm_sim.pixel_env.PixelEnv` exactly as the simulator node renders it for the
agent (same renderer, same default render settings, same camera, 84x84, grayscale or RGB), one frame per
environment step: the reset frame ``t = 0`` and one frame after each step, the last one tagged ``terminated`` or
``truncated``. Episode i is reset with seed ``seed + i``; the ``random`` expert draws uniform actions from
``set_random_seed(seed)``'s generator, so a recording is reproducible frame for frame.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from tqdm import tqdm

from rm_msgs_py.config import check_choice, check_range
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import set_random_seed
from rm_sim.demos.errors import DemoError
from rm_sim.demos.storage import DemoInfo, DemoWriter
from rm_sim.pixel_env import PixelEnv
from rm_sim.specs import check_env_id

EXPERT_CHOICES = ("shipped", "random")
BACKEND_CHOICES = ("auto", "egl", "osmesa")


@dataclass
class RecordConfig:
    """Record demonstrations: run an expert and store every frame it visits as a ROS 2 bag (MCAP)."""

    env: str = "Hopper-v5"
    """Environment id: Hopper-v5, Walker2d-v5, InvertedPendulum-v5 or Reacher-v5."""
    out: str = ""
    """Output demo folder (a rosbag2 folder: metadata.yaml + .mcap); must not exist unless --overwrite."""
    episodes: int = 8
    """Number of episodes to record (the paper uses 8 demonstrations)."""
    expert: str = "shipped"
    """Policy to record: 'shipped' (the expert shipped with rm_discriminator), 'random' (uniform random actions,
    for tests), or a folder holding ENV.safetensors + ENV.json of a trained expert."""
    seed: int = 0
    """Episode i is reset with seed + i; the random expert's actions come from this seed too."""
    colors: int = 1
    """Channels per frame: 1 = grayscale (mono8, as in the paper), 3 = RGB (rgb8)."""
    backend: str = "auto"
    """Headless GL backend: auto ($MUJOCO_GL, else egl), egl or osmesa."""
    overwrite: bool = False
    """Replace the output folder if it exists (atomically: the old one stays until the new one is complete)."""
    progress: bool = True
    """Show a progress bar on stderr."""

    def __post_init__(self) -> None:

        check_env_id(self.env)
        if not self.out:
            raise ConfigError("invalid out '': expected the output demo folder, e.g. --out demos/hopper")
        check_range("episodes", self.episodes, 1)
        check_range("seed", self.seed, 0)
        check_choice("colors", self.colors, (1, 3))
        check_choice("backend", self.backend, BACKEND_CHOICES)
        if self.expert not in EXPERT_CHOICES and not Path(self.expert).is_dir():
            raise ConfigError(
                f"invalid expert {self.expert!r}: expected one of {', '.join(EXPERT_CHOICES)} or an existing "
                "folder holding ENV.safetensors and ENV.json"
            )

    @property
    def render_backend(self) -> str | None:
        """The ``backend`` argument of PixelEnv (None = $MUJOCO_GL or egl)."""
        return None if self.backend == "auto" else self.backend


EXPERT_COMMAND = "python -m rm_discriminator.experts.record"
"""Records with an expert (the shipped one or a trained folder): the experts live in rm_discriminator."""


def random_policy(env: Any, rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """policy(proprio_obs) -> uniform random action within the environment's bounds, drawn from ``rng``."""
    low, high = np.asarray(env.spec.action_low), np.asarray(env.spec.action_high)
    return lambda _obs: rng.uniform(low, high)


def render_description(env: Any) -> dict[str, Any]:
    """How the frames are made: the renderer's settings and backend, the camera, the frame format, MuJoCo."""
    renderer = env._renderer  # noqa: SLF001  (PixelEnv exposes no public accessor for its renderer)
    return {
        "renderer": "rm_sim.render.FrameRenderer",
        "settings": dataclasses.asdict(renderer.settings),
        "backend": renderer.backend,
        "camera": {**dataclasses.asdict(env.spec.camera), "description": env.spec.camera.description},
        "floor_grid_spacing": env.spec.floor_grid_spacing,
        "marker_sizes": dict(env.spec.marker_sizes),
        "size": env.size,
        "colors": env.colors,
        "grayscale": "ITU-R BT.601 luma, cv2.COLOR_RGB2GRAY" if env.colors == 1 else None,
        "mujoco": mujoco.__version__,
    }


def record(
    cfg: RecordConfig,
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
    who: dict[str, Any] | None = None,
) -> DemoInfo:
    """Record ``cfg.episodes`` episodes of the expert into ``cfg.out``; returns the demo's description.

    ``policy(proprio_obs) -> action`` records that policy (the caller that owns it, ``rm_discriminator.experts``,
    passes the shipped, a trained or the offset probe's expert in); ``who`` then describes it in the demo's source
    metadata. Without ``policy`` only ``cfg.expert == 'random'`` is recorded here."""
    rng = set_random_seed(cfg.seed)
    with PixelEnv(cfg.env, seed=cfg.seed, colors=cfg.colors, backend=cfg.render_backend) as env:
        if policy is None:
            if cfg.expert != "random":
                raise DemoError(
                    f"expert {cfg.expert!r} needs the experts of rm_discriminator: record with `{EXPERT_COMMAND} "
                    f"--env {cfg.env} --out {cfg.out} --expert {cfg.expert}` (same flags); here only --expert random"
                )
            policy, who = random_policy(env, rng), {"expert": "random"}
        source = {"kind": "record", "seed": cfg.seed, **(who or {"expert": "given policy"})}
        writer = DemoWriter(
            cfg.out,
            env_id=cfg.env,
            colors=cfg.colors,
            size=env.size,
            dt=env.spec.dt,
            render=render_description(env),
            source=source,
            overwrite=cfg.overwrite,
        )
        bar = tqdm(
            total=cfg.episodes, unit="ep", desc=f"record {cfg.env}", disable=not cfg.progress, file=sys.stderr
        )
        with writer, bar:
            for i in range(cfg.episodes):
                seed = cfg.seed + i
                frame, _ = env.reset(seed=seed)
                writer.begin_episode(seed=seed)
                writer.add_frame(frame)
                while not env.done:
                    frame, _reward, terminated, truncated, _ = env.step(policy(env.proprio_obs()))
                    status = "terminated" if terminated else "truncated" if truncated else "running"
                    writer.add_frame(frame, status)
                    if env.elapsed_steps % 100 == 0:
                        bar.set_postfix(step=env.elapsed_steps, ret=f"{env.episode_return:.1f}")
                ep = writer.end_episode(env.episode_return)
                bar.set_postfix(steps=ep.steps, ret=f"{ep.true_return:.1f}")
                bar.update(1)
        return writer.info
