"""Topic names of the running system: the single place they are spelled.

A *worker* is one simulator + policy + learner group (``run_system.py --learners N`` starts N of them); its topics
live under ``/rm/w{worker}/``. ``/clock`` is global, as ROS expects (with several workers only worker 0's
simulator publishes it).
"""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "/rm"
CLOCK = "/clock"
DEPLOY_ACTION = "/rm/deploy/action"
"""Default action topic of a deployed policy (rm_policy.deploy; its ``action_topic`` parameter changes it)."""


def namespace(worker: int = 0) -> str:
    """``/rm/w{worker}``: the namespace of one simulator/policy/learner group."""
    if not isinstance(worker, int) or worker < 0:
        raise ValueError(f"invalid worker {worker!r}: expected a non-negative integer")
    return f"{ROOT}/w{worker}"


@dataclass(frozen=True)
class Topics:
    """All topic names of one worker."""

    worker: int = 0

    @property
    def ns(self) -> str:
        return namespace(self.worker)

    @property
    def frame(self) -> str:
        """sensor_msgs/Image, simulator -> policy and learner: one rendered frame of one env per step."""
        return f"{self.ns}/frame"

    @property
    def action(self) -> str:
        """sensor_msgs/JointState, policy -> simulator and learner: the action answering one frame."""
        return f"{self.ns}/action"

    @property
    def state(self) -> str:
        """sensor_msgs/JointState, simulator -> monitors: proprioceptive state; reward in the tag (monitoring)."""
        return f"{self.ns}/state"

    @property
    def episode(self) -> str:
        """diagnostic_msgs/DiagnosticArray, simulator -> learner/monitors: statistics at every episode end."""
        return f"{self.ns}/episode"

    @property
    def reset(self) -> str:
        """std_msgs/Int32, anyone -> simulator: reset env index i (or all, -1)."""
        return f"{self.ns}/reset"

    @property
    def policy_weights(self) -> str:
        """std_msgs/UInt8MultiArray, learner -> policy: versioned safetensors bytes of the policy network."""
        return f"{self.ns}/policy_weights"

    @property
    def grant(self) -> str:
        """std_msgs/UInt32MultiArray, learner -> policy: transitions of the current version still missing per env."""
        return f"{self.ns}/grant"

    @property
    def metrics(self) -> str:
        """diagnostic_msgs/DiagnosticArray, learner -> monitors: namespaced learner metrics per iteration."""
        return f"{self.ns}/metrics"

    def attention(self, net: str, block: str) -> str:
        """sensor_msgs/Image (rgb8), policy/learner -> viewers: attention overlay of one relational block of one
        network (``net`` policy, value or reward; ``block`` block0, block1, ...)."""
        return f"{self.ns}/attention/{net}/{block}"

    @property
    def clock(self) -> str:
        """rosgraph_msgs/Clock, simulator: simulation time (worker 0 only)."""
        return CLOCK

    def all(self) -> dict[str, str]:
        """Stream name -> topic name, for printing and for the README table test."""
        names = (
            "frame",
            "action",
            "state",
            "episode",
            "reset",
            "policy_weights",
            "grant",
            "metrics",
            "clock",
        )
        return {**{n: getattr(self, n) for n in names}, "attention": self.attention("<net>", "<block>")}


TYPES = {
    "frame": "sensor_msgs/msg/Image",
    "action": "sensor_msgs/msg/JointState",
    "state": "sensor_msgs/msg/JointState",
    "episode": "diagnostic_msgs/msg/DiagnosticArray",
    "reset": "std_msgs/msg/Int32",
    "policy_weights": "std_msgs/msg/UInt8MultiArray",
    "grant": "std_msgs/msg/UInt32MultiArray",
    "metrics": "diagnostic_msgs/msg/DiagnosticArray",
    "clock": "rosgraph_msgs/msg/Clock",
    "attention": "sensor_msgs/msg/Image",
}
"""Stream name -> ROS 2 message type (all from common_interfaces / rcl_interfaces: no custom .msg)."""
