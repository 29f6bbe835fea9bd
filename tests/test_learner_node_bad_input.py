"""The learner node against malformed frames, actions and episode statistics, one kind per table row, all
through one real node (in this process, so that its counters and buffer can be inspected) and real publishers.

Every row checks: the node is alive (its training thread runs and a valid message is still taken), its
``bad_messages`` counter went up by exactly one, one log line names the fault, and the run state (rollout
buffer, version, step, episode returns) is unchanged.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from malformed import BAD_ACTIONS, BAD_FRAMES, assert_one_rejection, wait_for

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]
ENV = "InvertedPendulum-v5"


def _statuses(n: int):
    from diagnostic_msgs.msg import DiagnosticArray

    from rm_msgs_py.convert import stats_to_diagnostic

    msg = stats_to_diagnostic("rm_sim/episode", {"return": 1.0, "length": 3}, 0)
    msg.status = list(msg.status) * n if n else []
    assert isinstance(msg, DiagnosticArray)
    return msg


def _episode(**values):
    from rm_msgs_py.convert import stats_to_diagnostic

    return stats_to_diagnostic("rm_sim/episode", {"env": 0, "ep": 0, "ended_by": "terminated", **values}, 0)


BAD_EPISODES = [
    ("no status", lambda: _statuses(0), "statistics message has 0 statuses: expected exactly 1"),
    ("two statuses", lambda: _statuses(2), "statistics message has 2 statuses: expected exactly 1"),
    ("non-numeric return", lambda: _episode(**{"return": "lots", "length": 3}), "return='lots'; expected a finite"),
    ("NaN return", lambda: _episode(**{"return": float("nan"), "length": 3}), "return=nan; expected a finite"),
    ("inf return", lambda: _episode(**{"return": float("inf"), "length": 3}), "return=inf; expected a finite"),
    ("negative length", lambda: _episode(**{"return": 1.0, "length": -2}), "length=-2; expected an integer"),
    ("fractional length", lambda: _episode(**{"return": 1.0, "length": 2.5}), "length=2.5; expected an integer"),
]  # fmt: skip


class Peer:
    def __init__(self, rclpy) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import Image, JointState

        from rm_msgs_py import qos
        from rm_msgs_py.topics import Topics

        t = Topics(0)
        self.node = rclpy.create_node("learner_bad_input_peer")
        self.pubs = {
            "frame": self.node.create_publisher(Image, t.frame, qos.LOCKSTEP),
            "action": self.node.create_publisher(JointState, t.action, qos.LOCKSTEP),
            "episode": self.node.create_publisher(DiagnosticArray, t.episode, qos.MONITOR),
        }


@pytest.fixture
def rig(ros_env, demos):
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from rm_discriminator.node.config import LearnerNodeConfig
    from rm_discriminator.node.learner_node import LearnerNode

    rclpy.init()
    peer = Peer(rclpy)
    learner = LearnerNode(
        LearnerNodeConfig(
            env_id=ENV, variant="baseline", k=2, num_envs=1, demos=str(demos), num_demos=2, c_max=4096,
            steps=8192, device="cpu", torch_threads=1,
        )
    )  # fmt: skip
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(peer.node)
    executor.add_node(learner)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    wait_for(
        lambda: all(p.get_subscription_count() >= 1 for p in peer.pubs.values()),
        "the learner's subscriptions",
    )
    yield peer, learner
    learner.shutdown()
    executor.shutdown(timeout_sec=2)
    learner.destroy_node()
    peer.node.destroy_node()
    rclpy.try_shutdown()


def run_state(learner) -> tuple:
    buf = learner.buffer
    return (
        dict(buf.counters),
        buf.ready_counts(),
        buf.unsynced_envs(),
        learner.version,
        learner.global_step,
        learner.episodes_seen,
        list(learner.returns),
        [sorted(st.actions) for st in buf._envs],
    )


ROWS = (
    [("frame", kind, make, text) for kind, make, text in BAD_FRAMES]
    + [("frame", "wrong env index (1 env)", lambda ep: _frame("env=1 ep=0 t=0 status=running"), "frame for env 1: expected 0 <= env < 1")]
    + [("action", kind, make, text) for kind, make, text in BAD_ACTIONS]
    + [("action", "wrong env index", lambda: _action("env=3 ep=0 t=0 v=0 logp=0.0"), "action for env 3: expected 0")]
    + [("episode", kind, make, text) for kind, make, text in BAD_EPISODES]
)  # fmt: skip


def _frame(tag):
    from malformed import frame_msg

    return frame_msg(tag)


def _action(tag):
    from rm_msgs_py.convert import ActionTag, action_to_msg, parse_action_tag

    a = parse_action_tag(tag)
    return action_to_msg([0.0], ActionTag(a.env, a.ep, a.t, a.version, a.log_prob), 0, ["hinge"])


def test_malformed_messages_are_rejected_one_by_one(rig, capfd):
    peer, learner = rig
    # one valid frame first: env 0 is synchronised, so a bad frame taken by mistake would change the buffer
    peer.pubs["frame"].publish(_frame("env=0 ep=0 t=0 status=running"))
    wait_for(lambda: learner.buffer.counters["frames"] == 1, "the first frame")
    capfd.readouterr()
    for i, (topic, kind, make, text) in enumerate(ROWS):
        before, state = learner.bad_messages, run_state(learner)
        peer.pubs[topic].publish(make(1000 + i) if topic == "frame" else make())
        assert_one_rejection(lambda: learner.bad_messages, before, capfd, text, f"{topic}: {kind}")
        assert run_state(learner) == state, f"{topic}: {kind} changed the run state"
    assert learner._thread.is_alive()
    # still taking valid input: an episode cut short by a reset is not a return of the policy, a finished one is
    peer.pubs["episode"].publish(_episode(**{"return": 99.0, "length": 4, "ended_by": "reset"}))
    peer.pubs["episode"].publish(_episode(**{"return": 5.0, "length": 4}))
    wait_for(lambda: learner.episodes_seen == 1, "the valid episode statistics")
    assert list(learner.returns) == [5.0] and list(learner.lengths) == [4]
    peer.pubs["frame"].publish(_frame("env=0 ep=0 t=1 status=running"))
    wait_for(lambda: learner.buffer.counters["frames"] == 2, "a valid frame after the bad ones")
    assert learner.buffer.unsynced_envs() == [] and learner.bad_messages == len(ROWS)
