"""The gymnasium face: the pixel environments, and a running simulator node, as ``gymnasium.Env`` s.

``import rm_sim.gym`` registers one id per task of :data:`rm_sim.specs.ENV_IDS` (``Hopper-v5`` ->
``RelationalMimic/Hopper-pixels-v5``), plus ``RelationalMimic/Ros-pixels-v0`` for :class:`RosPixelEnv`::

    import gymnasium, rm_sim.gym
    env = gymnasium.make("RelationalMimic/Hopper-pixels-v5", k=4, colors=1, occlusion=None)
    obs, info = env.reset(seed=0)        # obs: (C*k, 84, 84) uint8, the stack the policy sees
    # or without the import: gymnasium.make("rm_sim.gym:RelationalMimic/Hopper-pixels-v5")

gymnasium 1.x has no plugin entry points (1.0 removed them); its ``"module:id"`` form imports this module.

:class:`PixelGymEnv` is a thin layer over :class:`rm_sim.pixel_env.PixelEnv` (task, reward, termination, time limit,
seeding, rendering) and :class:`rm_sim.framestack.FrameStack` (the stacks, padded with the first frame at an
episode start). :class:`RosPixelEnv` drives environment ``env_index`` of a simulator node over its topics, in
lockstep by step tag, stacking the frames with the same ``FrameStack``: a gymnasium agent acts in the running
ROS system (``ros2 topic echo /rm/w0/action`` shows its actions).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
import rclpy
from gymnasium import spaces
from rcl_interfaces.srv import GetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import parameter_value_to_python
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Int32

from rm_msgs_py import qos
from rm_msgs_py.config import check_choice, check_range
from rm_msgs_py.convert import ActionTag, action_to_msg, image_to_frame, parse_frame_tag, time_to_ns
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.topics import Topics
from rm_sim.framestack import FrameStack
from rm_sim.pixel_env import EpisodeOverError, Occlusion, PixelEnv, check_action
from rm_sim.render import BACKENDS, COLORS
from rm_sim.specs import ENV_IDS, EnvSpec, check_env_id, get_spec, task_class

__all__ = [
    "GYM_IDS",
    "NAMESPACE",
    "ROS_ID",
    "PixelGymConfig",
    "PixelGymEnv",
    "RosPixelConfig",
    "RosPixelEnv",
    "SimulatorTimeoutError",
    "gym_id",
]

NAMESPACE = "RelationalMimic"
RENDER_MODES = ("rgb_array",)


def gym_id(env_id: str) -> str:
    """The registered id of task ``env_id``: ``Hopper-v5`` -> ``RelationalMimic/Hopper-pixels-v5``."""
    check_env_id(env_id)
    name, version = env_id.rsplit("-v", 1)
    return f"{NAMESPACE}/{name}-pixels-v{version}"


GYM_IDS: dict[str, str] = {gym_id(e): e for e in ENV_IDS}
"""Registered id -> task id (rm_sim.specs.ENV_IDS)."""
ROS_ID = f"{NAMESPACE}/Ros-pixels-v0"
"""Registered id of :class:`RosPixelEnv` (``gymnasium.make(ROS_ID, worker=0, env_index=0, env=...)``)."""


def _check_occlusion(value: Any) -> Occlusion | None:
    if value is None or isinstance(value, Occlusion):
        return value
    if isinstance(value, Mapping):
        names = [f.name for f in dataclasses.fields(Occlusion)]
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ConfigError(f"invalid occlusion keys {unknown}: expected some of {', '.join(names)}")
        return Occlusion(**value)
    raise ConfigError(
        f"invalid occlusion {value!r}: expected None, an rm_sim.pixel_env.Occlusion or a dict of its fields "
        "(period, duration, size, value, top, left)"
    )


@dataclass
class PixelGymConfig:
    """The options of ``gymnasium.make(RelationalMimic/<Task>-pixels-v5, ...)``."""

    k: int = 4
    """Frames per stacked observation (the observation is (colors*k, size, size) uint8, oldest frame first)."""
    colors: int = 1
    """Channels per frame: 1 = grayscale (ITU-R 601 luma), 3 = RGB."""
    occlusion: Occlusion | None = None
    """Robustness study: an rm_sim.pixel_env.Occlusion (or a dict of its fields) painted on the frames; None = none."""
    size: int = 84
    """Frame height and width in pixels."""
    render_mode: str | None = None
    """None, or rgb_array: render() returns the newest frame as (size, size, 3) uint8."""
    backend: str | None = None
    """Headless GL backend: egl or osmesa; None = $MUJOCO_GL, else egl."""

    def __post_init__(self) -> None:
        check_range("k", self.k, 1, 64)
        check_choice("colors", self.colors, COLORS)
        self.occlusion = _check_occlusion(self.occlusion)
        check_range("size", self.size, 8, 4096)
        check_choice("render_mode", self.render_mode, (None, *RENDER_MODES))
        check_choice("backend", self.backend, (None, *BACKENDS))
        if self.occlusion is not None:
            self.occlusion.window(self.size)


@dataclass
class RosPixelConfig:
    """The options of :class:`RosPixelEnv` (``gymnasium.make(RelationalMimic/Ros-pixels-v0, ...)``)."""

    worker: int = 0
    """Worker index of the simulator node: its topics live under /rm/w{worker}/."""
    env_index: int = 0
    """Which of the simulator's environments to drive (0 <= env_index < its --num-envs)."""
    env: str = "Hopper-v5"
    """The simulator's task (its --env): sets the action space; checked against the joints it publishes."""
    k: int = 4
    """Frames per stacked observation."""
    colors: int = 1
    """The simulator's --colors (1 grayscale, 3 RGB); frames of another format are refused."""
    size: int = 84
    """The simulator's --size (frame height and width in pixels)."""
    timeout_s: float = 10.0
    """Seconds to wait for the simulator (discovery, a frame, a reward) before raising SimulatorTimeoutError."""
    render_mode: str | None = None
    """None, or rgb_array: render() returns the newest frame as (size, size, 3) uint8."""

    def __post_init__(self) -> None:
        check_range("worker", self.worker, 0)
        check_range("env_index", self.env_index, 0)
        check_env_id(self.env)
        check_range("k", self.k, 1, 64)
        check_choice("colors", self.colors, COLORS)
        check_range("size", self.size, 8, 4096)
        check_range("timeout_s", self.timeout_s, 0.001)
        check_choice("render_mode", self.render_mode, (None, *RENDER_MODES))


def _config(cls: type, what: str, options: dict[str, Any]) -> Any:
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(options) - set(names))
    if unknown:
        raise ConfigError(
            f"unknown option(s) {', '.join(unknown)} for {what}: expected some of {', '.join(names)}"
        )
    return cls(**options)


class _StackedPixels(gymnasium.Env):
    """What both faces share: the spaces, the frame stack of one environment, ``render``."""

    metadata = {
        "render_modes": list(RENDER_MODES),
        "render_fps": 50,
    }  # render_fps: 1/dt of the task, per instance

    def _setup(self, spec: EnvSpec, k: int, colors: int, size: int, render_mode: str | None) -> None:
        self.task_spec = spec
        """The task's rm_sim.specs.EnvSpec."""
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / spec.dt}
        self._stack = FrameStack(1, k, (colors, size, size))
        self.observation_space = spaces.Box(0, 255, self._stack.stack_shape, np.uint8)  # (C*k, H, W)
        self.action_space = spaces.Box(
            np.asarray(spec.action_low, np.float32),
            np.asarray(spec.action_high, np.float32),
            dtype=np.float32,
        )  # (A,), gymnasium's MuJoCo action space
        self._frame: np.ndarray | None = None  # (C, H, W) uint8, the newest frame

    def _observe(self, frame: np.ndarray, t: int) -> np.ndarray:
        self._frame = frame
        return self._stack.observe(0, frame, t).copy()  # (C*k, H, W); a copy: the stack is reused

    def render(self) -> np.ndarray | None:
        """The newest frame as ``(H, W, 3)`` uint8 RGB (grayscale repeated) in ``rgb_array`` mode, else None."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() without a render_mode: make the environment with render_mode='rgb_array'"
            )
            return None
        if self._frame is None:
            raise EpisodeOverError("render() before the first reset(): call reset() first")
        hwc = np.transpose(self._frame, (1, 2, 0))  # (H, W, C)
        return np.ascontiguousarray(np.repeat(hwc, 3, axis=2) if hwc.shape[2] == 1 else hwc)


class PixelGymEnv(_StackedPixels):
    """One pixel environment as a ``gymnasium.Env``: :class:`PixelEnv` frames, stacked k at a time.

    Reward, ``terminated`` / ``truncated`` (the task's time limit), the reset distribution for a seed and the
    info dict are PixelEnv's; ``reset(seed=s)`` seeds PixelEnv's generator with ``s`` (and ``np_random``).
    """

    def __init__(self, env_id: str, **options: Any) -> None:
        cfg = self.config = _config(PixelGymConfig, gym_id(env_id), options)
        self._env = PixelEnv(
            env_id, colors=cfg.colors, size=cfg.size, backend=cfg.backend, occlusion=cfg.occlusion
        )
        self._setup(self._env.spec, cfg.k, cfg.colors, cfg.size, cfg.render_mode)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        frame, info = self._env.reset(seed=seed)
        return self._observe(frame, 0), info

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        frame, reward, terminated, truncated, info = self._env.step(action)
        return self._observe(frame, self._env.elapsed_steps), reward, terminated, truncated, info

    def close(self) -> None:
        self._env.close()


class SimulatorTimeoutError(TimeoutError):
    """The simulator node did not answer in time (not started, gone, or another ROS domain)."""


class RosPixelEnv(_StackedPixels):
    """Environment ``env_index`` of a running simulator node (``python -m rm_sim``) as a ``gymnasium.Env``.

    ``reset`` takes the environment's next episode: the one the simulator has just started (after a terminal
    frame, or at its start) if no action answered its ``t=0`` frame yet, else a reset request on
    ``/rm/w{worker}/reset`` and its ``t=0`` frame. ``step`` publishes the action tagged with the current frame's
    ``(env, ep, t)`` on ``/rm/w{worker}/action`` and waits for frame ``t+1``, and for its true reward on the
    state stream; a republished current frame (the action was lost) gets the same action again, as the policy
    node does. Episodes, seeds and frames are the simulator's: environment i of ``rm_sim --seed S`` starts from
    seed S + i, as ``reset(seed=S + i)`` of the registered pixel environment does, and gives the same
    observations for the same actions. ``reset(seed=...)`` seeds only ``np_random``: a reset request cannot
    reseed the simulator, so the spec says ``nondeterministic``.

    Run the simulator alone (no policy node answers its frames) and drive each of its environments from at
    most one RosPixelEnv. Every wait ends after ``timeout_s`` with a :class:`SimulatorTimeoutError`.
    """

    def __init__(self, **options: Any) -> None:

        cfg = self.config = _config(RosPixelConfig, "RosPixelEnv", options)
        self.spec = dataclasses.replace(gymnasium.spec(ROS_ID), kwargs=dataclasses.asdict(cfg))
        self._setup(get_spec(cfg.env), cfg.k, cfg.colors, cfg.size, cfg.render_mode)
        self.topics = Topics(cfg.worker)
        self._frames: dict[tuple[int, int], Any] = {}  # (ep, t) -> (FrameTag, Image) of env_index
        self._rewards: dict[tuple[int, int], float | None] = {}  # (ep, t) -> reward into that frame
        self._latest: Any = None  # FrameTag of env_index with the largest (ep, t) seen
        self._tag: Any = None  # FrameTag of the current frame (None: no episode running)
        self._answer: Any = None  # the action message sent for the current frame
        self._acted: tuple[int, int] | None = None  # (ep, t) of the last frame we answered
        self._return = 0.0
        self._stamp_ns = 0  # simulation time of the current frame (the action echoes it)
        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        self._node = rclpy.create_node(f"rm_gym_w{cfg.worker}_env{cfg.env_index}", context=self._context)
        t = self.topics
        self._frame_sub = self._node.create_subscription(Image, t.frame, self._on_frame, qos.LOCKSTEP)
        self._state_sub = self._node.create_subscription(JointState, t.state, self._on_state, qos.MONITOR)
        self._action_pub = self._node.create_publisher(JointState, t.action, qos.LOCKSTEP)
        self._reset_pub = self._node.create_publisher(Int32, t.reset, qos.MONITOR)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._Int32 = Int32
        self._connected = False
        self._closed = False

    # ------------------------------------------------------------------------------------------------------
    # callbacks (run inside _wait, in the caller's thread)
    # ------------------------------------------------------------------------------------------------------
    def _on_frame(self, msg) -> None:

        tag = parse_frame_tag(msg.header.frame_id)
        if tag.env != self.config.env_index:
            return
        self._frames[(tag.ep, tag.t)] = (tag, msg)
        if self._latest is None or (tag.ep, tag.t) >= (self._latest.ep, self._latest.t):
            self._latest = tag

    def _on_state(self, msg) -> None:

        tag = parse_frame_tag(msg.header.frame_id)
        if tag.env == self.config.env_index:
            self._rewards[(tag.ep, tag.t)] = tag.reward

    # ------------------------------------------------------------------------------------------------------
    def _where(self) -> str:
        return (
            f"the simulator on {self.topics.ns} (ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}; start it "
            f"with: python -m rm_sim --env {self.config.env} --worker {self.config.worker} "
            f"--num-envs {self.config.env_index + 1} --colors {self.config.colors})"
        )

    def _wait(self, ready: Callable[[], bool], what: str) -> None:
        """Spin until ``ready()``; SimulatorTimeoutError after ``config.timeout_s``."""
        deadline = time.monotonic() + self.config.timeout_s
        while not ready():
            if time.monotonic() > deadline:
                alive = self._frame_sub.get_publisher_count() > 0
                raise SimulatorTimeoutError(
                    f"no {what} within {self.config.timeout_s} s: "
                    + (
                        "the simulator is there but silent"
                        if alive
                        else f"no simulator publishes {self.topics.frame}"
                    )
                    + f". Expected {self._where()}"
                )
            self._executor.spin_once(timeout_sec=0.02)

    def _connect(self) -> None:
        """Wait for the simulator's endpoints, then check its settings (its ROS parameters) against ours."""
        if self._connected:
            return
        t = self.topics
        self._wait(
            lambda: (
                self._frame_sub.get_publisher_count() > 0
                and self._action_pub.get_subscription_count() > 0
                and self._reset_pub.get_subscription_count() > 0
            ),
            f"simulator on {t.frame}, {t.action} and {t.reset}",
        )
        self._check_settings(self._simulator_parameters())
        self._wait(lambda: self._state_sub.get_publisher_count() > 0, f"publisher of {t.state}")
        self._connected = True

    def _simulator_parameters(self) -> dict[str, Any]:
        """env, num_envs, colors, size and publish_state of the node that publishes the frames."""

        def publisher():  # the graph names a new endpoint's node a moment after the endpoint itself
            infos = self._node.get_publishers_info_by_topic(self.topics.frame)
            return next((i for i in infos if not i.node_name.startswith("_NODE_NAME_UNKNOWN")), None)

        self._wait(lambda: publisher() is not None, f"name of the node publishing {self.topics.frame}")
        info = publisher()
        service = f"{info.node_namespace.rstrip('/')}/{info.node_name}/get_parameters"
        client = self._node.create_client(GetParameters, service)
        try:
            self._wait(client.service_is_ready, f"parameter service {service}")
            names = ["env", "num_envs", "colors", "size", "publish_state"]
            future = client.call_async(GetParameters.Request(names=names))
            self._wait(future.done, f"answer of {service}")
            values = [parameter_value_to_python(v) for v in future.result().values]
        finally:
            self._node.destroy_client(client)
        return dict(zip(names, values))

    def _check_settings(self, sim: Mapping[str, Any]) -> None:
        cfg = self.config
        wrong = [
            f"{name}={sim[name]!r} (ours: {name}={ours!r})"
            for name, ours in (("env", cfg.env), ("colors", cfg.colors), ("size", cfg.size))
            if sim.get(name) != ours
        ]
        if sim.get("num_envs") is not None and cfg.env_index >= sim["num_envs"]:
            wrong.append(
                f"num_envs={sim['num_envs']} (ours: env_index={cfg.env_index}, expected below num_envs)"
            )
        if sim.get("publish_state") is False:
            wrong.append("publish_state=False (RosPixelEnv reads the true reward from the state stream)")
        if wrong:
            raise ConfigError(
                f"the simulator on {self.topics.ns} does not match this RosPixelEnv: {'; '.join(wrong)}. "
                "Pass the simulator's env, colors and size (and an env_index below its num_envs), or restart it "
                "with ours (--publish-state for the reward)"
            )

    def _take(self, ep: int, t: int) -> tuple[Any, np.ndarray]:
        """The frame (ep, t) of env_index as (tag, frame); earlier frames are dropped."""

        tag, msg = self._frames[(ep, t)]
        for key in [k for k in self._frames if k <= (ep, t)]:
            del self._frames[key]
        frame = image_to_frame(msg, colors=self.config.colors, size=self.config.size)  # (C, H, W) uint8
        self._stamp_ns = time_to_ns(msg.header.stamp)
        return tag, frame

    # ------------------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._check_open()
        self._connect()
        i = self.config.env_index
        # the simulator publishes its current frames to a new subscriber, and republishes a frame that waits for
        # its action every action_timeout_s
        self._wait(
            lambda: self._latest is not None,
            f"frame of env {i} (a simulator started with --action-timeout-s 0 sends each frame once only)",
        )
        latest = self._latest
        if latest.done:  # the simulator has started the next episode
            target = latest.ep + 1
        elif latest.t == 0 and self._acted != (latest.ep, 0):
            target = latest.ep  # a fresh episode nobody acted in
        else:
            target = latest.ep + 1
            self._reset_pub.publish(self._Int32(data=i))
        self._wait(
            lambda: any(ep >= target and t == 0 for ep, t in self._frames),
            f"t=0 frame of env {i} (episode >= {target})",
        )
        ep = min(ep for ep, t in self._frames if ep >= target and t == 0)
        tag, frame = self._take(ep, 0)
        for key in [k for k in self._rewards if k <= (ep, 0)]:
            del self._rewards[key]
        self._tag, self._answer, self._return = tag, None, 0.0
        return self._observe(frame, 0), {"t": 0, "ep": tag.ep, "episode_return": 0.0}

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:

        self._check_open()
        tag = self._tag
        if tag is None:
            raise EpisodeOverError(
                f"step() on {self.config.env} env {self.config.env_index} with no running episode: call reset() first"
            )
        a = check_action(self.task_spec, action)  # (A,) float64, clipped as the simulator clips
        atag = ActionTag(env=tag.env, ep=tag.ep, t=tag.t, version=0, log_prob=0.0)
        self._answer = action_to_msg(
            a, atag, self._stamp_ns, self.task_spec.actuator_names
        )  # echoes the stamp
        self._action_pub.publish(self._answer)
        self._acted = (tag.ep, tag.t)
        nxt = (tag.ep, tag.t + 1)

        def arrived() -> bool:
            if (tag.ep, tag.t) in self._frames:  # the current frame again: our action was lost
                del self._frames[(tag.ep, tag.t)]
                self._action_pub.publish(self._answer)
            return nxt in self._frames and nxt in self._rewards

        self._wait(
            arrived,
            f"frame and reward env={tag.env} ep={tag.ep} t={tag.t + 1} after the action for t={tag.t}",
        )
        new, frame = self._take(*nxt)
        reward = self._rewards.pop(nxt)
        for key in [k for k in self._rewards if k < nxt]:
            del self._rewards[key]
        self._return += reward
        info = {"t": new.t, "ep": new.ep, "episode_return": self._return}
        if new.done:
            info["episode"] = {"return": self._return, "length": new.t}
            self._tag = None
        else:
            self._tag = new
        obs = self._observe(frame, new.t)
        return obs, reward, new.status == "terminated", new.status == "truncated", info

    def _check_open(self) -> None:
        if self._closed:
            raise EpisodeOverError("RosPixelEnv is closed: make a new one")

    def close(self) -> None:
        """Leave the ROS graph (the simulator keeps running). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._executor.shutdown()
        self._node.destroy_node()
        rclpy.try_shutdown(context=self._context)


def _register() -> None:
    for registered, env_id in GYM_IDS.items():
        gymnasium.register(
            id=registered,
            entry_point="rm_sim.gym:PixelGymEnv",
            kwargs={"env_id": env_id},
            max_episode_steps=task_class(env_id).max_episode_steps,
        )
    gymnasium.register(id=ROS_ID, entry_point="rm_sim.gym:RosPixelEnv", nondeterministic=True)


_register()
