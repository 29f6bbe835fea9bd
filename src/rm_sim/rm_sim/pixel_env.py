"""``PixelEnv``: one MuJoCo environment that returns rendered frames, without ROS.

The core the simulator node wraps, and what benchmarks, expert training (``render=False``) and tests use::

    env = PixelEnv("Hopper-v5", seed=0)           # grayscale 84x84 frames, EGL
    frame, info = env.reset()                     # frame: (1, 84, 84) uint8
    frame, reward, terminated, truncated, info = env.step(np.zeros(env.spec.action_dim))
    obs = env.proprio_obs()                       # exactly gymnasium's observation (float64)

Semantics follow gymnasium's ``gymnasium.make(env_id)``: same reset distribution for the same seed (a NumPy
``PCG64`` generator seeded at the first ``reset``, or by ``reset(seed=...)``), same reward and termination, and
``truncated`` once ``elapsed_steps`` reaches the time limit. Two differences, both deliberate: actions are
clipped to the action space before they are applied (and the control cost is computed on the clipped action),
and an action with the wrong size or a NaN/inf is refused with :class:`ActionError` instead of being passed on.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from rm_msgs_py.errors import ConfigError
from rm_sim.render import COLORS, FrameRenderer, RenderSettings
from rm_sim.specs import EnvSpec, get_spec, load_model, task_class

__all__ = ["ActionError", "EpisodeOverError", "Occlusion", "PixelEnv", "check_action"]


class ActionError(ValueError):
    """An action that cannot be applied (wrong size, NaN/inf, not numeric); no step was taken."""


class EpisodeOverError(RuntimeError):
    """``step`` after the episode ended (terminated or truncated) or before the first ``reset``."""


def check_action(
    spec: EnvSpec, action, low: np.ndarray | None = None, high: np.ndarray | None = None
) -> np.ndarray:
    """``action`` for ``spec``'s task as a float64 array of the right size, clipped to the action space (``low``,
    ``high``: the bounds as arrays, default ``spec``'s); ActionError if it is not numeric, has the wrong size or
    holds NaN/inf. No step is taken here: the simulator node and the gymnasium face check before they act."""
    low = np.asarray(spec.action_low) if low is None else low
    high = np.asarray(spec.action_high) if high is None else high
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ActionError(
            f"action for {spec.env_id} is not numeric ({exc}): expected {spec.action_dim} floats"
        ) from None
    if a.shape != (spec.action_dim,):
        raise ActionError(
            f"action for {spec.env_id} has shape {a.shape}: expected ({spec.action_dim},), "
            f"one value per actuator {list(spec.actuator_names)}"
        )
    if not np.isfinite(a).all():
        raise ActionError(
            f"action for {spec.env_id} contains NaN/inf {a.tolist()}: expected finite values in "
            f"[{low.tolist()}, {high.tolist()}]"
        )
    return np.minimum(np.maximum(a, low), high)  # = np.clip, without its wrapper overhead


@dataclasses.dataclass(frozen=True)
class Occlusion:
    """A square patch that covers part of every frame for ``duration`` steps out of every ``period`` steps.

    For the robustness study: the patch is visible on the frames whose episode step ``t`` satisfies
    ``t % period < duration`` (so it comes and goes at a fixed period, from the first frame of each episode).
    """

    period: int
    """Steps between the starts of two occlusions (>= 1)."""
    duration: int
    """Steps the patch stays (1 <= duration <= period; duration == period occludes every frame)."""
    size: int
    """Side of the square patch in pixels (>= 1, at most the frame size)."""
    value: int = 0
    """Pixel value of the patch in every channel (0 = black, 255 = white)."""
    top: int | None = None
    """Row of the patch's top edge; None centres it vertically."""
    left: int | None = None
    """Column of the patch's left edge; None centres it horizontally."""

    def __post_init__(self) -> None:
        if self.period < 1:
            raise ConfigError(f"invalid occlusion period {self.period!r}: expected an integer >= 1 (steps)")
        if not (1 <= self.duration <= self.period):
            raise ConfigError(
                f"invalid occlusion duration {self.duration!r}: expected an integer in [1, period={self.period}]"
            )
        if self.size < 1:
            raise ConfigError(f"invalid occlusion size {self.size!r}: expected an integer >= 1 (pixels)")
        if not (0 <= self.value <= 255):
            raise ConfigError(f"invalid occlusion value {self.value!r}: expected an integer in [0, 255]")
        for name in ("top", "left"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise ConfigError(
                    f"invalid occlusion {name} {v!r}: expected an integer >= 0 or None (centred)"
                )

    def active(self, t: int) -> bool:
        """Whether the patch covers the frame of episode step ``t``."""
        return t % self.period < self.duration

    def window(self, frame_size: int) -> tuple[slice, slice]:
        """(rows, cols) slices of the patch in a ``frame_size`` x ``frame_size`` frame."""
        if self.size > frame_size:
            raise ConfigError(
                f"invalid occlusion size {self.size!r}: larger than the frame ({frame_size} pixels)"
            )
        top = (frame_size - self.size) // 2 if self.top is None else self.top
        left = (frame_size - self.size) // 2 if self.left is None else self.left
        if top + self.size > frame_size or left + self.size > frame_size:
            raise ConfigError(
                f"invalid occlusion position top={top}, left={left}: a {self.size}-pixel patch must fit "
                f"inside the {frame_size}x{frame_size} frame"
            )
        return slice(top, top + self.size), slice(left, left + self.size)

    def apply(self, frame: np.ndarray, t: int) -> np.ndarray:
        """Paint the patch on ``frame`` (C, H, W) in place if it is active at step ``t``; returns ``frame``."""
        if self.active(t):
            rows, cols = self.window(frame.shape[-1])
            frame[:, rows, cols] = self.value
        return frame


class PixelEnv:
    """One gymnasium-equivalent MuJoCo environment that renders ``(colors, size, size)`` uint8 frames."""

    def __init__(
        self,
        env_id: str,
        *,
        seed: int | None = None,
        colors: int = 1,
        size: int = 84,
        backend: str | None = None,
        render: bool = True,
        occlusion: Occlusion | None = None,
        render_settings: RenderSettings = RenderSettings(),
        share_renderer_with: PixelEnv | None = None,
    ) -> None:
        """
        Args:
            env_id: one of ``rm_sim.specs.ENV_IDS``.
            seed: seed of the first ``reset`` (None: fresh entropy, as gymnasium).
            colors: 1 (grayscale, ITU-R 601 luma) or 3 (RGB).
            size: frame height and width in pixels.
            backend: 'egl' or 'osmesa'; None -> ``$MUJOCO_GL`` or 'egl'.
            render: False creates no GL context; ``reset``/``step`` then return ``None`` as the frame.
            occlusion: an optional :class:`Occlusion` painted on the frames.
            render_settings: the renderer's knobs (defaults: the fast settings of ``rm_sim.render``).
            share_renderer_with: another rendering ``PixelEnv`` of the same env id, colors and size whose
                model and GL context this one shares (one context for N environments in one process).
        """
        self._task_cls = task_class(env_id)
        self.spec: EnvSpec = get_spec(env_id)
        if colors not in COLORS:
            raise ConfigError(f"invalid colors {colors!r}: expected one of 1 (grayscale), 3 (RGB)")
        if seed is not None and (not isinstance(seed, int | np.integer) or seed < 0):
            raise ConfigError(f"invalid seed {seed!r}: expected a non-negative integer or None")
        if occlusion is not None:
            occlusion.window(size)  # validates that it fits
        self.colors = colors
        self.size = size
        self.occlusion = occlusion
        self._renderer: FrameRenderer | None = None
        self._owns_renderer = False
        if share_renderer_with is not None:
            other = share_renderer_with
            if not render or other._renderer is None:
                raise ConfigError("share_renderer_with needs render=True on both environments")
            if (other.spec.env_id, other.colors, other.size) != (env_id, colors, size):
                raise ConfigError(
                    f"share_renderer_with: {other.spec.env_id} colors={other.colors} size={other.size} cannot "
                    f"render {env_id} colors={colors} size={size}: expected the same env id, colors and size"
                )
            self.model = other.model
            self._renderer = other._renderer
        else:
            self.model = load_model(env_id)
            if render:
                self._renderer = FrameRenderer(
                    self.model,
                    self.spec.camera,
                    size=size,
                    colors=colors,
                    backend=backend,
                    settings=render_settings,
                    floor_grid_spacing=self.spec.floor_grid_spacing,
                    marker_sizes=self.spec.marker_sizes,
                )
                self._owns_renderer = True
        self.data = mujoco.MjData(self.model)
        self._task = self._task_cls(self.model)
        self._init_qpos = self.data.qpos.ravel().copy()
        self._init_qvel = self.data.qvel.ravel().copy()
        self._seed = seed
        self._rng: np.random.Generator | None = None
        self._low = np.asarray(self.spec.action_low)
        self._high = np.asarray(self.spec.action_high)
        self.action = np.zeros(self.spec.action_dim)
        """The last applied (clipped) action."""
        self.elapsed_steps = 0
        """Steps taken in the current episode (the step index ``t`` of the current frame)."""
        self.episode_return = 0.0
        """Sum of the true rewards of the current episode so far."""
        self.episode_count = 0
        """Episodes started (1 after the first reset)."""
        self.done = True
        """Whether the current episode is over (terminated or truncated), or no reset happened yet."""
        self.terminated = False
        """Whether the current episode ended by termination."""
        self.truncated = False
        """Whether the current episode ended by the time limit."""

    # ------------------------------------------------------------------------------------------------------
    @property
    def render_enabled(self) -> bool:
        """Whether this environment renders frames."""
        return self._renderer is not None

    @property
    def sim_time(self) -> float:
        """MuJoCo simulation time of the current state (s), reset to 0 at each episode start."""
        return float(self.data.time)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of a frame."""
        return (self.colors, self.size, self.size)

    def reset(self, seed: int | None = None) -> tuple[np.ndarray | None, dict]:
        """Start a new episode; ``seed`` reseeds the generator (None: continue the current stream)."""
        if seed is not None:
            if not isinstance(seed, int | np.integer) or seed < 0:
                raise ConfigError(f"invalid seed {seed!r}: expected a non-negative integer or None")
            self._rng = np.random.default_rng(int(seed))
        elif self._rng is None:
            self._rng = np.random.default_rng(self._seed)
        mujoco.mj_resetData(self.model, self.data)
        self._task.reset_model(self.model, self.data, self._rng, self._init_qpos, self._init_qvel)
        mujoco.mj_forward(self.model, self.data)
        self.action = np.zeros(self.spec.action_dim)
        self.elapsed_steps = 0
        self.episode_return = 0.0
        self.episode_count += 1
        self.done = self.terminated = self.truncated = False
        if self._renderer is not None:
            self._renderer.reset_camera()
        return self.render_frame() if self._renderer is not None else None, self._info({})

    def check_action(self, action) -> np.ndarray:
        """``action`` as a float64 array of the right size, clipped to the action space; ActionError if not."""
        return check_action(self.spec, action, self._low, self._high)

    def step(self, action) -> tuple[np.ndarray | None, float, bool, bool, dict]:
        """Apply ``action`` (clipped to the action space) for ``frame_skip`` MuJoCo steps; ActionError for an
        action that :meth:`check_action` rejects, EpisodeOverError when no episode is running."""
        return self.step_checked(self.check_action(action))

    def step_checked(self, a: np.ndarray) -> tuple[np.ndarray | None, float, bool, bool, dict]:
        """:meth:`step` for an action that :meth:`check_action` has returned (the node checks each action
        before it accepts it for a frame, so the hot path does not check it twice). Raises
        EpisodeOverError like :meth:`step`."""
        if self.done:
            raise EpisodeOverError(
                f"step() on {self.spec.env_id} with no running episode "
                f"({'no reset yet' if self.episode_count == 0 else 'the episode ended'}): call reset() first"
            )
        before = self._task.before_step(self.data)
        self.data.ctrl[:] = a
        mujoco.mj_step(self.model, self.data, nstep=self.spec.frame_skip)
        mujoco.mj_rnePostConstraint(self.model, self.data)
        reward, terminated, terms = self._task.reward(self.model, self.data, a, before)
        self.action = a
        self.elapsed_steps += 1
        self.episode_return += reward
        truncated = self.elapsed_steps >= self.spec.max_episode_steps
        self.terminated, self.truncated = terminated, truncated
        self.done = terminated or truncated
        frame = self.render_frame() if self._renderer is not None else None
        return frame, reward, terminated, truncated, self._info(terms)

    def render_frame(self) -> np.ndarray:
        """A new frame of the current state (with the occlusion patch if one is active)."""
        if self._renderer is None:
            raise ConfigError(f"render_frame() on a {self.spec.env_id} PixelEnv made with render=False")
        frame = self._renderer.render(self.data)
        if self.occlusion is not None:
            self.occlusion.apply(frame, self.elapsed_steps)
        return frame

    def proprio_obs(self) -> np.ndarray:
        """gymnasium's observation of the current state (float64)."""
        return self._task.observation(self.data)

    def _info(self, terms: dict[str, float]) -> dict:
        info = dict(terms)
        info["t"] = self.elapsed_steps
        info["episode_return"] = self.episode_return
        if self.done and self.episode_count:
            info["episode"] = {"return": self.episode_return, "length": self.elapsed_steps}
        return info

    def close(self) -> None:
        """Free the renderer (if this environment owns it). Idempotent."""
        if self._renderer is not None and self._owns_renderer:
            self._renderer.close()
        self._renderer = None

    def __enter__(self) -> PixelEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
