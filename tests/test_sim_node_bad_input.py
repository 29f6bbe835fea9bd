"""The simulator node against malformed and mismatched actions and reset requests, one kind per table row, all
through one real node (in this process, so that its counters and environments can be inspected) and real
publishers.

Every row checks: the node is alive (a valid action still steps it), the counter of the row's kind went up by
exactly one, one log line names the fault, and the run state (current frame, MuJoCo state, the other counters)
is unchanged: no step was taken.
"""

from __future__ import annotations

import threading
import time

import pytest
from malformed import BAD_ACTIONS, _joint_state, assert_one_rejection, wait_for

pytestmark = pytest.mark.ros

ENV = "InvertedPendulum-v5"


class Peer:
    def __init__(self, rclpy) -> None:
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import Int32

        from rm_msgs_py import qos
        from rm_msgs_py.topics import Topics

        t = Topics(0)
        self.node = rclpy.create_node("sim_bad_input_peer")
        self.frames: list[str] = []
        self.node.create_subscription(
            Image, t.frame, lambda m: self.frames.append(m.header.frame_id), qos.LOCKSTEP
        )
        self.action_pub = self.node.create_publisher(JointState, t.action, qos.LOCKSTEP)
        self.reset_pub = self.node.create_publisher(Int32, t.reset, qos.MONITOR)

    def act(self, ep: int, t: int, value: float = 0.1) -> None:
        self.action_pub.publish(_joint_state(f"env=0 ep={ep} t={t} v=0 logp=0.0", [value]))

    def reset(self, which: int) -> None:
        from std_msgs.msg import Int32

        self.reset_pub.publish(Int32(data=which))


@pytest.fixture
def rig(ros_env):
    """The node with its stepping thread: that thread owns the GL context, while this process's executor threads
    run the callbacks (inline stepping would render from an executor thread, not the context's)."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from rm_sim.config import SimConfig
    from rm_sim.node import SimNode

    rclpy.init()
    peer = Peer(rclpy)
    sim = SimNode(
        SimConfig(env=ENV, num_envs=1, action_timeout_s=0.0, publish_state=False, publish_clock=False,
                  step_thread=True)
    )  # fmt: skip
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(peer.node)
    executor.add_node(sim)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    wait_for(lambda: peer.frames, "the first frame")
    yield peer, sim
    executor.shutdown(timeout_sec=2)
    sim.destroy_node()
    peer.node.destroy_node()
    rclpy.try_shutdown()


def run_state(sim, *, but: str) -> tuple:
    env = sim.envs[0]
    counters = {k: v for k, v in sim.counters.items() if k != but}
    return sim.current_tag(0), env.data.qpos.tobytes(), env.data.qvel.tobytes(), counters, env.elapsed_steps


def step(peer, sim) -> None:
    tag = sim.current_tag(0)
    peer.act(tag.ep, tag.t)
    wait_for(lambda: sim.current_tag(0).t == tag.t + 1, f"the step from {tag}")


REJECTED = [
    *[(kind, lambda make=make: ("action", make()), text) for kind, make, text in BAD_ACTIONS],
    ("wrong env index", lambda: ("action", _joint_state("env=3 ep=0 t=1 v=0 logp=0.0", [0.0])),
     "names env 3: expected 0..0"),
    ("reset of no such env", lambda: ("reset", 3), "rejected reset request 3: expected an env index 0..0 or -1"),
    ("reset of a negative env", lambda: ("reset", -2), "rejected reset request -2"),
]  # fmt: skip


def test_malformed_actions_and_resets_are_rejected_one_by_one(rig, capfd):
    peer, sim = rig
    step(peer, sim)  # now at ep=0 t=1: the rows below must not step it
    capfd.readouterr()
    for kind, make, text in REJECTED:
        before, state = sim.counters["actions_rejected"], run_state(sim, but="actions_rejected")
        topic, payload = make()
        peer.action_pub.publish(payload) if topic == "action" else peer.reset(payload)
        assert_one_rejection(lambda: sim.counters["actions_rejected"], before, capfd, text, kind)
        assert run_state(sim, but="actions_rejected") == state, f"{kind}: the run state changed"
    step(peer, sim)  # alive: a valid action still steps it
    assert sim.current_tag(0).t == 2


def test_lockstep_ignores_older_duplicate_future_and_other_episode_actions(rig, capfd):
    """An action steps an env only when both its episode and its step are the current frame's."""
    peer, sim = rig
    step(peer, sim)
    step(peer, sim)  # ep=0 t=2; the last applied action was for t=1
    capfd.readouterr()
    rows = [  # (kind, (ep, t), counter, text)
        ("older frame", (0, 0), "actions_out_of_date", "the frame is older than the current one ep=0 t=2"),
        ("duplicate", (0, 1), "actions_duplicate", "the action for this frame was already applied"),
        ("future frame", (0, 9), "actions_out_of_date", "no such frame yet (current ep=0 t=2)"),
        ("later episode", (1, 2), "actions_out_of_date", "no such frame yet (current ep=0 t=2)"),
    ]

    def check(kind, key, counter, text):
        before, state = sim.counters[counter], run_state(sim, but=counter)
        peer.act(*key)
        assert_one_rejection(
            lambda: sim.counters[counter], before, capfd, text, kind, markers=("ignored action",)
        )
        assert run_state(sim, but=counter) == state, f"{kind}: the run state changed"

    for i, row in enumerate(rows):
        if i == 3:
            time.sleep(1.1)  # rclpy throttles each log call site to one line per second
        check(*row)
    # after a reset to episode 1, the action for t=0 of episode 0 names the right t but the wrong episode
    peer.reset(0)
    wait_for(lambda: sim.current_tag(0).ep == 1, "the reset to episode 1")
    capfd.readouterr()
    time.sleep(1.1)
    check("episode before the reset", (0, 0), "actions_out_of_date", "older than the current one ep=1 t=0")
    step(peer, sim)  # the action for the current frame (ep=1 t=0) is taken
    assert (sim.current_tag(0).ep, sim.current_tag(0).t) == (1, 1) and sim.counters["actions_applied"] == 3
