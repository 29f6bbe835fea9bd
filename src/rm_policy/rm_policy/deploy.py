"""Deploy mode: a trained policy acting on any camera stream, one action per frame, at the camera's rate.

``python -m rm_policy --ros-args -p mode:=deploy -p image_topic:=/camera/image_raw -p checkpoint:=runs/<name>``
(or the ``rm_deploy`` console script, ``python -m rm_policy.deploy --ros-args ...``).

- Subscribes to ``image_topic``: a ``sensor_msgs/Image`` (mono8, mono16, rgb8, bgr8, rgba8, bgra8; depth images
  such as 16UC1 are refused with a clear error) or, for a topic ending in ``/compressed`` (or
  ``image_transport: compressed``), a ``sensor_msgs/CompressedImage`` (JPEG or PNG), of any size.
- Converts each frame exactly as demonstrations are imported (``rm_msgs_py.convert.to_agent_frame``, the
  importer's own function: optional crop, cv2.INTER_AREA to 84x84, BT.601 luma or RGB), stacks the last k
  (``rm_policy.framestack``: padded with the first frame after a reset) and publishes the policy's action as
  ``sensor_msgs/JointState`` on ``action_topic`` (``name`` = the actuators, ``effort`` = the action,
  ``header.stamp`` = the frame's stamp, ``frame_id`` = ``env=0 ep=E t=T v=ITERATION logp=...``).
- Not lockstep: the callback only keeps the newest frame; the inference thread takes it when it is free. A frame
  replaced before it was used is dropped (counted). A gap between two used frames longer than ``reset_gap_s``
  (header stamps; arrival times for unstamped frames), or a stamp going backwards, starts a new stack
  (``ep`` + 1, ``t`` = 0).
- Action limits for a robot driver: ``clip`` to the environment's action space, and ``max_delta``, the largest
  change of each component from one published action to the next (the first action is not rate-limited).

The checkpoint is a learner checkpoint or run folder, read with ``rm_policy.trained.load_policy``
(safetensors + JSON, nothing unpickled).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image, JointState

from rm_msgs_py import qos
from rm_msgs_py.config import from_ros_parameters
from rm_msgs_py.convert import ActionTag, action_to_msg, camera_pixels, time_to_ns, to_agent_frame
from rm_msgs_py.errors import ConfigError, MessageValidationError
from rm_msgs_py.runtime import exit_on_help, resolve_device, run_node, set_random_seed
from rm_policy.agent import Agent
from rm_policy.config import DeployConfig
from rm_policy.framestack import FrameStack
from rm_policy.trained import PolicyLoadError, load_policy
from rm_sim.specs import get_spec


def limit_action(
    action: np.ndarray, previous: np.ndarray | None, low: np.ndarray | None, high: np.ndarray | None,
    max_delta: float,
) -> np.ndarray:  # fmt: skip
    """The action a driver may send: at most ``max_delta`` (> 0) from ``previous`` per component, then clipped
    to ``[low, high]`` (when given)."""
    a = np.asarray(action, dtype=np.float64)
    if max_delta > 0 and previous is not None:
        a = previous + np.clip(a - previous, -max_delta, max_delta)
    if low is not None:
        a = np.clip(a, low, high)
    return a


class DeployNode(Node):
    """ROS 2 node running a trained policy on a camera topic; see the module docstring."""

    def __init__(self, config: DeployConfig | None = None, **node_kwargs) -> None:
        super().__init__("rm_deploy", **node_kwargs)

        self.config = cfg = config if config is not None else from_ros_parameters(self, DeployConfig)
        set_random_seed(cfg.seed)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        try:
            policy = load_policy(cfg.checkpoint, device="cpu", env_id=cfg.env_id)
        except (PolicyLoadError, ValueError) as exc:
            raise ConfigError(f"invalid checkpoint {cfg.checkpoint!r}: {exc}") from None
        spec = get_spec(policy.env_id)
        self.colors, self.k, self.env_id = policy.colors, policy.k, policy.env_id
        self.action_names = tuple(spec.actuator_names)
        self.low, self.high = (spec.action_low, spec.action_high) if cfg.clip else (None, None)
        self.agent = Agent(policy.variant, policy.colors * policy.k, spec.action_dim, resolve_device(cfg.device),
                           cfg.seed)  # fmt: skip
        self.agent.load(policy.actor.state_dict(), _iteration(policy.checkpoint))
        self.stacks = FrameStack(1, policy.k, (policy.colors, 84, 84))
        self.counters = {"received": 0, "frames": 0, "actions": 0, "dropped": 0, "bad": 0, "resets": 0}
        self.last_frame: np.ndarray | None = None
        """The latest converted frame ``(C, 84, 84)`` uint8."""
        self._episode, self._t = -1, 0
        self._last_stamp: int | None = None
        self._previous: np.ndarray | None = None
        self._lock = threading.Condition()
        self._pending = None  # (msg, arrival_ns): the newest frame not used yet
        self._stop = False

        camera_qos = QoSProfile(
            reliability=ReliabilityPolicy.RELIABLE if cfg.camera_reliable else ReliabilityPolicy.BEST_EFFORT,
            history=HistoryPolicy.KEEP_LAST,
            depth=qos.CAMERA.depth,
        )
        msg_type = CompressedImage if cfg.compressed else Image
        self.create_subscription(msg_type, cfg.image_topic, self._on_image, camera_qos)
        self._action_pub = self.create_publisher(JointState, cfg.action_topic, qos.MONITOR)
        self._thread = threading.Thread(target=self._loop, name="deploy-inference", daemon=True)
        self._thread.start()
        self.get_logger().info(
            f"deploy {policy.variant} k={policy.k} colors={policy.colors} ({policy.env_id}, {policy.checkpoint.name}) "
            f"on {self.agent.device}: {cfg.image_topic} ({msg_type.__name__}) -> {cfg.action_topic}"
        )

    # ------------------------------------------------------------------ callback: keep the newest frame only
    def _on_image(self, msg) -> None:
        with self._lock:
            self.counters["received"] += 1
            if self._pending is not None:
                self.counters["dropped"] += 1  # replaced before the inference thread could use it
            self._pending = (msg, time.time_ns())
            self._lock.notify_all()

    # ------------------------------------------------------------------ inference thread
    def _loop(self) -> None:
        while True:
            with self._lock:
                while not self._stop and self._pending is None:
                    self._lock.wait(0.5)
                if self._stop:
                    return
                (msg, arrival_ns), self._pending = self._pending, None
            try:
                self._act(msg, arrival_ns)
            except Exception as exc:  # noqa: BLE001 - the node keeps serving; the error is logged
                self.get_logger().error(f"deploy inference failed: {type(exc).__name__}: {exc}")

    def _act(self, msg, arrival_ns: int) -> None:

        cfg = self.config
        try:
            pixels, encoding = camera_pixels(msg)
            frame = to_agent_frame(pixels, encoding, self.colors, cfg.crop)
        except (MessageValidationError, ValueError) as exc:
            self.counters["bad"] += 1
            self.get_logger().warning(
                f"rejected camera frame on {cfg.image_topic}: {exc}; skipped", throttle_duration_sec=2.0
            )
            return
        self.counters["frames"] += 1
        self.last_frame = frame
        stamp = time_to_ns(msg.header.stamp) or arrival_ns
        gap = None if self._last_stamp is None else stamp - self._last_stamp
        self._last_stamp = stamp
        if gap is None or gap < 0 or gap > cfg.reset_gap_s * 1e9:
            self._episode, self._t = self._episode + 1, 0
            self.counters["resets"] += 1
        else:
            self._t += 1
        self.stacks.observe(0, frame, self._t)
        actions, logps = self.agent.act(self.stacks.stacks([0]), deterministic=cfg.deterministic)
        action = limit_action(actions[0], self._previous, self.low, self.high, cfg.max_delta)
        self._previous = action
        tag = ActionTag(
            env=0, ep=self._episode, t=self._t, version=self.agent.version, log_prob=float(logps[0])
        )
        self._action_pub.publish(action_to_msg(action, tag, stamp, self.action_names))
        self.counters["actions"] += 1

    def stop(self) -> None:
        """Stop the inference thread and log the counters (called on shutdown)."""
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        self._thread.join(timeout=5.0)
        c = self.counters
        self.get_logger().info(
            f"deploy counters: received={c['received']} frames={c['frames']} actions={c['actions']} "
            f"dropped={c['dropped']} bad={c['bad']} resets={c['resets']}"
        )


def _iteration(checkpoint) -> int:
    """The learner iteration of ``iter_<n>.safetensors`` (the action tags' version), 0 when not named so."""
    try:
        return int(str(checkpoint.stem).split("_")[1])
    except (IndexError, ValueError):
        return 0


def wants_deploy(argv: list[str]) -> bool:
    """Whether ROS arguments select deploy mode (``-p mode:=deploy`` / ``--param mode:=deploy``)."""
    return any(a in ("mode:=deploy", "rm_deploy:mode:=deploy") for a in argv)


def main(args=None) -> int:
    """Console script ``rm_deploy`` / ``python -m rm_policy.deploy``: run the deployed policy until SIGINT/SIGTERM
    (``--help``: its ROS parameters)."""
    exit_on_help(DeployConfig, args, "rm_deploy")
    return run_node(
        DeployNode, args, executor=lambda node: node.config.executor, on_shutdown=lambda node: node.stop()
    )


if __name__ == "__main__":
    raise SystemExit(main())
