"""A minimal action responder: answers every frame of the simulator node with an action (tests, benchmarks).

Not a policy: it answers each non-terminal frame at once with a fixed or random action, echoing the frame's tag,
so that the simulator's lockstep, reset and statistics paths can be exercised and timed without a network.
It stops after ``max_frames`` frames (0 = never) and prints one JSON line with what it saw: frames, terminal
frames, and the wall-clock seconds of the frames after ``warmup_frames`` (``timed_frames`` / ``seconds`` = the
round-trip frame rate).

``python -m rm_sim.responder --env Hopper-v5 --action zeros --max-frames 2000``
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState

from rm_msgs_py import qos
from rm_msgs_py.config import check_choice, check_range, parse_args
from rm_msgs_py.convert import ActionTag, action_to_msg, parse_frame_tag, time_to_ns
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import EXECUTORS, request_stop, run_node
from rm_msgs_py.topics import Topics
from rm_sim.specs import check_env_id, get_spec

ACTIONS = ("zeros", "random", "high")


@dataclass
class ResponderConfig:
    """Answers every frame on /rm/w{worker}/frame with an action on /rm/w{worker}/action."""

    env: str = "Hopper-v5"
    """Environment id (sets the action size and the actuator names)."""
    worker: int = 0
    """Worker index of the simulator to answer."""
    action: str = "zeros"
    """zeros, random (uniform in the action space, seeded) or high (the upper bound of every actuator)."""
    seed: int = 0
    """Seed of the random actions."""
    max_frames: int = 0
    """Stop after this many frames (0 = run until interrupted)."""
    warmup_frames: int = 0
    """Frames answered before the clock of the reported frames/s starts (discovery, first-frame latency)."""
    executor: str = "events"
    """rclpy executor: events, single or multi (rm_msgs_py.runtime.EXECUTORS)."""

    def __post_init__(self) -> None:
        check_env_id(self.env)
        check_range("worker", self.worker, 0)
        check_choice("action", self.action, ACTIONS)
        check_range("max_frames", self.max_frames, 0)
        check_range("warmup_frames", self.warmup_frames, 0)
        check_choice("executor", self.executor, EXECUTORS)
        if self.max_frames and self.warmup_frames >= self.max_frames:
            raise ConfigError(
                f"invalid warmup_frames {self.warmup_frames}: expected fewer than max_frames={self.max_frames}"
            )


class Responder(Node):
    """Echoes each frame's tag in an action; counts frames, episodes and terminal frames."""

    def __init__(self, config: ResponderConfig) -> None:
        super().__init__("rm_sim_responder")
        self.config = config
        spec = get_spec(config.env)
        self._names = spec.actuator_names
        self._low, self._high = np.asarray(spec.action_low), np.asarray(spec.action_high)
        self._rng = np.random.default_rng(config.seed)
        topics = Topics(config.worker)
        self._pub = self.create_publisher(JointState, topics.action, qos.LOCKSTEP)
        self.create_subscription(Image, topics.frame, self._on_frame, qos.LOCKSTEP)
        self.frames = 0
        self.terminal = 0
        self.first_frame_at: float | None = None
        self.done = False

    def _action(self) -> np.ndarray:
        if self.config.action == "random":
            return self._rng.uniform(self._low, self._high)
        if self.config.action == "high":
            return self._high.copy()
        return np.zeros(len(self._names))

    def _on_frame(self, msg: Image) -> None:
        if self.done:
            return
        self.frames += 1
        if self.frames == self.config.warmup_frames + 1:
            self.first_frame_at = time.perf_counter()
        tag = parse_frame_tag(msg.header.frame_id)
        if tag.done:
            self.terminal += 1
        else:
            atag = ActionTag(env=tag.env, ep=tag.ep, t=tag.t, version=0, log_prob=0.0)
            self._pub.publish(action_to_msg(self._action(), atag, time_to_ns(msg.header.stamp), self._names))
        if self.config.max_frames and self.frames >= self.config.max_frames:
            self.done = True
            elapsed = time.perf_counter() - self.first_frame_at
            timed = self.frames - self.config.warmup_frames
            report = {
                "frames": self.frames,
                "terminal": self.terminal,
                "timed_frames": timed,
                "seconds": elapsed,
            }
            print(json.dumps(report), flush=True)
            request_stop()  # run_node leaves its spin loop and shuts down cleanly


def main(argv: Sequence[str] | None = None) -> int:
    config = parse_args(ResponderConfig, sys.argv[1:] if argv is None else argv, prog="rm_sim.responder")
    return run_node(lambda: Responder(config), ["rm_sim_responder"], executor=config.executor)


if __name__ == "__main__":
    sys.exit(main())
