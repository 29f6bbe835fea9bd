"""QoS profile of every stream, and why (facts measured on Fast DDS, localhost, 2 cores).

- Lockstep streams (frame, action): RELIABLE, VOLATILE, KEEP_LAST. A lost frame or action would stall the
  simulator (it steps only on the action answering its current frame), so they are reliable. The depth is
  large enough that a learner busy for a moment (GIL held by a training step) does not lose history: the
  simulator publishes at most one frame per env per step, and the policy answers each, so 1000 samples hold
  over a second of traffic.
- Monitoring streams (state, episode, metrics): RELIABLE, VOLATILE, KEEP_LAST 100; cheap, and an
  ``ros2 topic echo`` started late needs no history. The small control streams (reset, grant) use the same
  profile: a request is meant for the nodes running when it is sent (a policy that starts later gets a fresh
  quota with the latched weights).
- Policy weights: RELIABLE + TRANSIENT_LOCAL, depth 1 ("latched"): a 2 MB message sent best-effort was lost
  73-96% of the time here, and a policy node that starts (or restarts) late must get the current weights.
- Attention overlays (view): RELIABLE, VOLATILE, KEEP_LAST 1: a viewer wants the latest map only, and an
  image history of 100 would hold megabytes per topic in the writer.
- /clock: BEST_EFFORT, KEEP_LAST 1, as ROS's own clock publishers do (``ros2 topic echo /clock`` matches it).

``ros2 topic echo`` from a ROS 2 Jazzy install picks compatible QoS automatically for all of these.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

LOCKSTEP_DEPTH = 1000
MONITOR_DEPTH = 100

LOCKSTEP = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=LOCKSTEP_DEPTH,
)
"""frame and action: reliable, keep-last 1000."""

MONITOR = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=MONITOR_DEPTH,
)
"""state, episode, metrics, reset, grant: reliable, keep-last 100."""

LATCHED = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
"""policy_weights: reliable + transient local, depth 1 (late joiners get the latest version)."""

VIEW = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
"""attention overlays: reliable, keep-last 1 (viewers want the latest image)."""

CAMERA = QoSProfile(
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
)
"""A deployed policy's camera subscription: best effort (compatible with every camera publisher), keep-last 5
(the node keeps only the newest frame anyway; rm_policy.deploy)."""

CLOCK = QoSProfile(
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
"""/clock: best effort, keep-last 1."""

BY_STREAM = {
    "frame": LOCKSTEP,
    "action": LOCKSTEP,
    "state": MONITOR,
    "episode": MONITOR,
    "reset": MONITOR,
    "policy_weights": LATCHED,
    "grant": MONITOR,
    "metrics": MONITOR,
    "clock": CLOCK,
    "attention": VIEW,
}
"""Stream name (as in rm_msgs_py.topics.Topics.all()) -> QoS profile."""


def describe(profile: QoSProfile) -> str:
    """Short text of a profile, as in the README's topic table, e.g. ``reliable, volatile, keep-last 1000``."""
    rel = "reliable" if profile.reliability == ReliabilityPolicy.RELIABLE else "best-effort"
    dur = "transient-local" if profile.durability == DurabilityPolicy.TRANSIENT_LOCAL else "volatile"
    return f"{rel}, {dur}, keep-last {profile.depth}"
