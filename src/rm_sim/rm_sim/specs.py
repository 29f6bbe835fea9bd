"""Environment definitions: gymnasium's MuJoCo -v5 tasks, re-implemented on the bare MuJoCo model.

Each task uses gymnasium 1.4's own model XML (read from the installed ``gymnasium`` package), its frame skip,
its reset distribution, observation, reward and termination, and its registered time limit, so that returns
compare with published numbers and experts trained on ``gymnasium.make(env_id)`` observations transfer. The
equivalence is checked step by step against gymnasium's unwrapped environments in ``tests/test_sim_env.py``.

The simulation is stepped on the unwrapped model (``mj_step`` with ``nstep=frame_skip`` then
``mj_rnePostConstraint``, exactly gymnasium's ``do_simulation``) without gymnasium's wrappers, which cost more
per step than the physics itself.

What we add on top of gymnasium: the camera each task is rendered from (:class:`CameraSpec`) and the
floor's render-grid spacing (a rendering-only parameter, see ``rm_sim.render``).
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import os
from typing import ClassVar

import mujoco
import numpy as np

from rm_msgs_py.errors import ConfigError

ENV_IDS: tuple[str, ...] = ("Hopper-v5", "Walker2d-v5", "InvertedPendulum-v5", "Reacher-v5")
"""The environments this package simulates (gymnasium ids)."""

CAMERA_MODES = ("tracking", "free")


def gymnasium_assets_dir() -> str:
    """The folder holding gymnasium's MuJoCo model XML files (the source of truth for the models)."""
    import gymnasium.envs.mujoco as gym_mujoco  # only to locate the XML files; no gymnasium env is built

    return os.path.join(os.path.dirname(gym_mujoco.__file__), "assets")


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """How a task is filmed: a MuJoCo abstract camera (``mjvCamera``)."""

    mode: str
    """'tracking' (``mjCAMERA_TRACKING``: the look-at point follows the subtree centre of mass of
    ``trackbodyid`` every frame) or 'free' (``mjCAMERA_FREE``: fixed look-at point)."""
    distance: float
    """Distance from the look-at point to the camera (m)."""
    elevation: float
    """Camera elevation (degrees; negative looks down, -90 is straight down)."""
    azimuth: float = 90.0
    """Camera azimuth (degrees; MuJoCo's default 90 looks along +y, i.e. films the x-z plane from the side)."""
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Look-at point (m). For 'tracking' MuJoCo overwrites it with the tracked body's subtree COM each frame."""
    trackbodyid: int = -1
    """Body followed by a 'tracking' camera (gymnasium's 2 for Hopper/Walker2d); -1 for 'free'."""
    note: str = ""
    """Why this camera (shown in docs/simulator.md (Environments) and in ``PixelEnv.spec.camera.description``)."""

    def __post_init__(self) -> None:
        if self.mode not in CAMERA_MODES:
            raise ConfigError(f"invalid camera mode {self.mode!r}: expected one of {', '.join(CAMERA_MODES)}")
        if self.mode == "tracking" and self.trackbodyid < 1:
            raise ConfigError(
                f"invalid trackbodyid {self.trackbodyid!r} for a tracking camera: expected a body id >= 1"
            )

    @property
    def mjv_type(self) -> int:
        """The ``mjtCamera`` enum value of ``mode``."""
        return int(
            mujoco.mjtCamera.mjCAMERA_TRACKING if self.mode == "tracking" else mujoco.mjtCamera.mjCAMERA_FREE
        )

    @property
    def description(self) -> str:
        """One human-readable line describing the camera."""
        where = (
            f"tracking body {self.trackbodyid}"
            if self.mode == "tracking"
            else f"fixed, look-at {self.lookat}"
        )
        text = f"{self.mode} camera ({where}), distance {self.distance} m, elevation {self.elevation} deg, azimuth {self.azimuth} deg"
        return f"{text}: {self.note}" if self.note else text


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Static facts about one environment (computed once from the model XML)."""

    env_id: str
    """The gymnasium id, e.g. 'Hopper-v5'."""
    action_dim: int
    """Number of actuators (length of an action)."""
    action_low: np.ndarray
    """Lower bound of each action component (the actuators' ctrlrange; read-only float64 array)."""
    action_high: np.ndarray
    """Upper bound of each action component (read-only float64 array)."""
    obs_dim: int
    """Length of the proprioceptive observation (gymnasium's observation)."""
    dt: float
    """Control period in seconds: model timestep * frame_skip (simulation time per step)."""
    frame_skip: int
    """MuJoCo steps per environment step."""
    max_episode_steps: int
    """Time limit: an episode is truncated after this many steps (gymnasium's registered value)."""
    joint_names: tuple[str, ...]
    """Names of the model joints, in qpos/qvel order (all joints here are 1-dof: nq == nv == njnt)."""
    actuator_names: tuple[str, ...]
    """Names of the actuators, in action order (anonymous actuators are named after their joint)."""
    camera: CameraSpec
    """The camera the frames are rendered from."""
    xml_path: str
    """Path of gymnasium's model XML file."""
    floor_grid_spacing: float | None
    """Render-grid spacing set on the floor plane (rendering only), or None to keep the XML's."""
    marker_sizes: tuple[tuple[str, float], ...] = ()
    """(geom name, radius in m) of visual-only marker geoms drawn larger than in the XML (rendering only)."""

    def __eq__(self, other: object) -> bool:  # arrays make the generated __eq__ ambiguous
        return isinstance(other, EnvSpec) and self.env_id == other.env_id

    def __hash__(self) -> int:
        return hash(self.env_id)


# ----------------------------------------------------------------------------------------------------------
# tasks: reset distribution, observation, reward and termination of each gymnasium environment
# ----------------------------------------------------------------------------------------------------------
class Task(abc.ABC):
    """One gymnasium MuJoCo task on a bare ``MjModel``/``MjData`` (subclasses mirror gymnasium's code)."""

    env_id: ClassVar[str]
    xml_file: ClassVar[str]
    frame_skip: ClassVar[int]
    max_episode_steps: ClassVar[int]
    camera: ClassVar[CameraSpec]
    floor_grid_spacing: ClassVar[float | None] = None
    marker_sizes: ClassVar[tuple[tuple[str, float], ...]] = ()
    """Visual-only geoms (contype = conaffinity = 0) drawn with another radius: (geom name, radius in m)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.dt = float(model.opt.timestep * self.frame_skip)

    @abc.abstractmethod
    def reset_model(self, model, data, rng: np.random.Generator, init_qpos, init_qvel) -> None:
        """Set qpos/qvel of a freshly ``mj_resetData``-ed ``data`` (no ``mj_forward``; the caller does it)."""

    @abc.abstractmethod
    def observation(self, data) -> np.ndarray:
        """The gymnasium observation (float64)."""

    def before_step(self, data) -> float:
        """Whatever the reward needs from the state before the step (the torso x for the locomotion tasks)."""
        return 0.0

    @abc.abstractmethod
    def reward(self, model, data, action: np.ndarray, before: float) -> tuple[float, bool, dict[str, float]]:
        """(reward, terminated, reward terms) after the simulation step taken with ``action``."""


class _Locomotion(Task):
    """Hopper-v5 and Walker2d-v5: forward velocity + alive bonus - control cost; fall = termination."""

    forward_reward_weight = 1.0
    ctrl_cost_weight = 1e-3
    healthy_reward = 1.0
    reset_noise_scale = 5e-3
    healthy_z_range: ClassVar[tuple[float, float]]
    healthy_angle_range: ClassVar[tuple[float, float]]

    def reset_model(self, model, data, rng, init_qpos, init_qvel) -> None:
        lo, hi = -self.reset_noise_scale, self.reset_noise_scale
        data.qpos[:] = init_qpos + rng.uniform(low=lo, high=hi, size=model.nq)
        data.qvel[:] = init_qvel + rng.uniform(low=lo, high=hi, size=model.nv)

    def observation(self, data) -> np.ndarray:
        position = data.qpos.flatten()[1:]  # the torso x is excluded, as in gymnasium's default
        velocity = np.clip(data.qvel.flatten(), -10, 10)
        return np.concatenate((position, velocity)).ravel()

    def before_step(self, data) -> float:
        return float(data.qpos[0])

    def is_healthy(self, data) -> bool:
        z, angle = data.qpos[1:3]
        min_z, max_z = self.healthy_z_range
        min_angle, max_angle = self.healthy_angle_range
        return bool(min_z < z < max_z and min_angle < angle < max_angle)

    def reward(self, model, data, action, before):
        x_velocity = (data.qpos[0] - before) / self.dt
        healthy = self.is_healthy(data)
        forward_reward = self.forward_reward_weight * x_velocity
        healthy_reward = healthy * self.healthy_reward
        ctrl_cost = self.ctrl_cost_weight * np.square(action).sum()  # = np.sum(np.square(.)), 3 us less
        reward = (forward_reward + healthy_reward) - ctrl_cost
        terms = {
            "x_position": float(data.qpos[0]),
            "x_velocity": float(x_velocity),
            "reward_forward": float(forward_reward),
            "reward_ctrl": float(-ctrl_cost),
            "reward_survive": float(healthy_reward),
        }
        return float(reward), not healthy, terms


class HopperTask(_Locomotion):
    env_id = "Hopper-v5"
    xml_file = "hopper.xml"
    frame_skip = 4
    max_episode_steps = 1000
    healthy_z_range = (0.7, float("inf"))
    healthy_angle_range = (-0.2, 0.2)
    healthy_state_range = (-100.0, 100.0)
    floor_grid_spacing = 1.0
    camera = CameraSpec(
        mode="tracking",
        trackbodyid=2,
        distance=3.0,
        elevation=-20.0,
        lookat=(0.0, 0.0, 1.15),
        note="gymnasium's Hopper settings with mjCAMERA_TRACKING, so the body never leaves the frame",
    )

    def is_healthy(self, data) -> bool:
        # gymnasium: all(lo < state_vector()[2:] < hi); the same test on Python floats (NaN fails it too)
        lo, hi = self.healthy_state_range
        healthy_state = all(lo < x < hi for x in data.qpos[2:].tolist() + data.qvel.tolist())
        return healthy_state and super().is_healthy(data)


class Walker2dTask(_Locomotion):
    env_id = "Walker2d-v5"
    xml_file = "walker2d_v5.xml"
    frame_skip = 4
    max_episode_steps = 1000
    healthy_z_range = (0.8, 2.0)
    healthy_angle_range = (-1.0, 1.0)
    floor_grid_spacing = None  # already 40 in the XML
    camera = CameraSpec(
        mode="tracking",
        trackbodyid=2,
        distance=4.0,
        elevation=-20.0,
        lookat=(0.0, 0.0, 1.15),
        note="gymnasium's Walker2d settings with mjCAMERA_TRACKING, so the body never leaves the frame",
    )


class InvertedPendulumTask(Task):
    env_id = "InvertedPendulum-v5"
    xml_file = "inverted_pendulum.xml"
    frame_skip = 2
    max_episode_steps = 1000
    reset_noise_scale = 0.01
    camera = CameraSpec(
        mode="free",
        distance=2.6,
        elevation=-10.0,
        lookat=(0.0, 0.0, 0.25),
        note="fixed side view of the whole rail (cart range +-1 m) and the 0.6 m pole",
    )

    def reset_model(self, model, data, rng, init_qpos, init_qvel) -> None:
        lo, hi = -self.reset_noise_scale, self.reset_noise_scale
        data.qpos[:] = init_qpos + rng.uniform(size=model.nq, low=lo, high=hi)
        data.qvel[:] = init_qvel + rng.uniform(size=model.nv, low=lo, high=hi)

    def observation(self, data) -> np.ndarray:
        return np.concatenate([data.qpos, data.qvel]).ravel()

    def reward(self, model, data, action, before):
        obs = self.observation(data)
        terminated = bool(not np.isfinite(obs).all() or (np.abs(obs[1]) > 0.2))
        reward = float(int(not terminated))
        return reward, terminated, {"reward_survive": reward}


class ReacherTask(Task):
    env_id = "Reacher-v5"
    xml_file = "reacher.xml"
    frame_skip = 2
    max_episode_steps = 50
    reward_dist_weight = 1.0
    reward_control_weight = 1.0
    camera = CameraSpec(
        mode="free",
        distance=0.6,
        elevation=-90.0,
        azimuth=90.0,
        lookat=(0.0, 0.0, 0.0),
        note="top-down view of the 0.5 m x 0.5 m square the arm can reach (gymnasium's default leaves arm and "
        "target a few pixels wide at 84x84); the target is drawn with radius 2 cm instead of 9 mm",
    )
    marker_sizes = (("target", 0.02),)  # 9 mm is 1.5 px at 84x84; 2 cm is 6.7 px. No collision, mass fixed.

    def __init__(self, model) -> None:
        super().__init__(model)
        self._fingertip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "fingertip")
        self._target = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "target")

    def reset_model(self, model, data, rng, init_qpos, init_qvel) -> None:
        qpos = rng.uniform(low=-0.1, high=0.1, size=model.nq) + init_qpos
        while True:
            goal = rng.uniform(low=-0.2, high=0.2, size=2)
            if np.linalg.norm(goal) < 0.2:
                break
        qpos[-2:] = goal
        qvel = init_qvel + rng.uniform(low=-0.005, high=0.005, size=model.nv)
        qvel[-2:] = 0
        data.qpos[:] = qpos
        data.qvel[:] = qvel

    def observation(self, data) -> np.ndarray:
        theta = data.qpos.flatten()[:2]
        return np.concatenate(
            [
                np.cos(theta),
                np.sin(theta),
                data.qpos.flatten()[2:],
                data.qvel.flatten()[:2],
                (data.xpos[self._fingertip] - data.xpos[self._target])[:2],
            ]
        )

    def reward(self, model, data, action, before):
        vec = data.xpos[self._fingertip] - data.xpos[self._target]
        reward_dist = -np.linalg.norm(vec) * self.reward_dist_weight
        reward_ctrl = -np.square(action).sum() * self.reward_control_weight
        reward = reward_dist + reward_ctrl
        return float(reward), False, {"reward_dist": float(reward_dist), "reward_ctrl": float(reward_ctrl)}


TASKS: dict[str, type[Task]] = {
    t.env_id: t for t in (HopperTask, Walker2dTask, InvertedPendulumTask, ReacherTask)
}
assert tuple(TASKS) == ENV_IDS


def check_env_id(env_id: str) -> None:
    """Raise ConfigError unless ``env_id`` is one of :data:`ENV_IDS` (the message lists them)."""
    if env_id not in TASKS:
        raise ConfigError(
            f"unknown environment {env_id!r}: expected one of {', '.join(ENV_IDS)} "
            "(gymnasium ids; the -v5 versions, see docs/simulator.md (Environments) for the paper's -v3)"
        )


def task_class(env_id: str) -> type[Task]:
    """The :class:`Task` subclass of ``env_id`` (ConfigError with the valid ids if unknown)."""
    check_env_id(env_id)
    return TASKS[env_id]


def load_model(env_id: str) -> mujoco.MjModel:
    """A fresh ``MjModel`` of ``env_id`` from gymnasium's XML (each env gets its own: rendering edits it)."""
    return mujoco.MjModel.from_xml_path(os.path.join(gymnasium_assets_dir(), task_class(env_id).xml_file))


def _names(model: mujoco.MjModel, obj: int, count: int) -> list[str]:
    return [mujoco.mj_id2name(model, obj, i) or "" for i in range(count)]


@functools.cache
def get_spec(env_id: str) -> EnvSpec:
    """The :class:`EnvSpec` of ``env_id``; raises ConfigError listing the valid ids if it is unknown."""
    cls = task_class(env_id)
    model = load_model(env_id)
    bounds = model.actuator_ctrlrange.astype(np.float64).copy()
    low, high = bounds[:, 0].copy(), bounds[:, 1].copy()
    low.flags.writeable = False
    high.flags.writeable = False
    joints = _names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)
    actuators = _names(model, mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu)
    for i, name in enumerate(actuators):
        if not name:  # Reacher's motors have no name: use the joint they drive
            actuators[i] = joints[int(model.actuator_trnid[i, 0])]
    assert model.nq == model.nv == model.njnt, "every joint of these tasks is 1-dof"
    task = cls(model)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    obs_dim = int(task.observation(data).shape[0])
    return EnvSpec(
        env_id=env_id,
        action_dim=int(model.nu),
        action_low=low,
        action_high=high,
        obs_dim=obs_dim,
        dt=task.dt,
        frame_skip=cls.frame_skip,
        max_episode_steps=cls.max_episode_steps,
        joint_names=tuple(joints),
        actuator_names=tuple(actuators),
        camera=cls.camera,
        xml_path=os.path.join(gymnasium_assets_dir(), cls.xml_file),
        floor_grid_spacing=cls.floor_grid_spacing,
        marker_sizes=cls.marker_sizes,
    )
