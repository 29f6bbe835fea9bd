"""The policy node against malformed frames and weights, one kind per table row, all through one real node.

The PolicyNode runs in this process (its counters and network can be inspected) next to a tester node that
publishes frames and weights on the real topics and records the actions. Every row checks four things: the node
is alive (it still answers a frame), its ``bad`` counter went up by exactly one, one log line names the fault,
and the run state is unchanged: the network's tensors and version are bit-identical, and a frame of the same
pixels is answered with a bit-identical action.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from malformed import BAD_FRAMES, assert_one_rejection, frame_msg, wait_for

pytestmark = pytest.mark.ros

MARKERS = ("rejected", "do not fit")  # the policy node's log lines for bad input

ENV = "InvertedPendulum-v5"
K = 2


def actor_state(k: int = K, action_dim: int = 1, seed: int = 1) -> dict[str, torch.Tensor]:
    from rm_policy.variants import build_actor

    torch.manual_seed(seed)
    return {n: v.detach().clone() for n, v in build_actor("baseline", k, action_dim).state_dict().items()}


def weights_msg(sd: dict, version: int):
    from rm_msgs_py.convert import weights_to_msg

    return weights_to_msg(sd, version)


def _edit(fn):
    sd = actor_state()
    fn(sd)
    return weights_msg(sd, 2)


def _label(text: str):
    msg = weights_msg(actor_state(), 2)
    msg.layout.dim[0].label = text
    return msg


def _data(blob: bytes):
    msg = weights_msg(actor_state(), 2)
    msg.data = blob
    return msg


def _no_label():
    msg = weights_msg(actor_state(), 2)
    msg.layout.dim = []
    return msg


def _metadata_version():
    from rm_msgs_py.convert import weights_to_msg

    msg = weights_to_msg(actor_state(), 2)
    msg.layout.dim[0].label = "safetensors v=3"
    return msg


def _set(key, value):
    def fn(sd):
        sd[key] = value

    return fn


def _nan(sd):
    sd["mean.weight"][0, 0] = float("nan")


def _inf(sd):
    sd["mean.bias"][0] = float("inf")


BAD_WEIGHTS = [  # (kind, message factory, text the log line must contain)
    ("wrong action size", lambda: weights_msg(actor_state(action_dim=2), 2), "mean.weight (2, 256) instead of (1, 256)"),
    ("wrong k", lambda: weights_msg(actor_state(k=K + 1), 2), f"encoder.convs.0.weight (16, {K + 1}, 7, 7) instead of (16, {K}, 7, 7)"),
    ("missing key", lambda: _edit(lambda sd: sd.pop("mean.bias")), "missing key(s) mean.bias"),
    ("extra key", lambda: _edit(_set("extra.weight", torch.zeros(3))), "unexpected key(s) extra.weight"),
    ("NaN tensor", lambda: _edit(_nan), "NaN or inf in mean.weight"),
    ("inf tensor", lambda: _edit(_inf), "NaN or inf in mean.bias"),
    ("huge tensor", lambda: _edit(_set("mean.weight", torch.zeros(1, 2_000_000))), "(1, 2000000) instead of"),
    ("wrong dtype", lambda: _edit(lambda sd: sd.update({"mean.weight": sd["mean.weight"].double()})),
     "mean.weight torch.float64 instead of torch.float32"),
    ("no version label", _no_label, "no 'safetensors v=<version>' label"),
    ("non-integer version", lambda: _label("safetensors v=two"), "version is not an integer"),
    ("negative version", lambda: _label("safetensors v=-4"), "version -4 is negative"),
    ("label and metadata versions differ", _metadata_version, "says v=3 but the safetensors metadata says"),
    ("empty", lambda: _data(b""), "weights message v=2 is empty"),
    ("non-safetensors bytes", lambda: _data(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}......"),
     "is not valid safetensors data"),
]  # fmt: skip
WRONG_ENV = (
    "wrong env index",
    lambda ep: frame_msg(f"env=7 ep={ep} t=0 status=running"),
    "frame for env 7: expected 0 <= env < num_envs=2",
)


class Peer:
    """Publishes frames and weights; records the actions."""

    def __init__(self, rclpy) -> None:
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import UInt8MultiArray

        from rm_msgs_py import qos
        from rm_msgs_py.topics import Topics

        topics = Topics(0)
        self.node = rclpy.create_node("policy_bad_input_tester")
        self.lock = threading.Lock()
        self.actions: dict[tuple, tuple] = {}  # (env, ep, t) -> (version, logp, effort bytes)
        self.frame_pub = self.node.create_publisher(Image, topics.frame, qos.LOCKSTEP)
        self.weights_pub = self.node.create_publisher(UInt8MultiArray, topics.policy_weights, qos.LATCHED)
        self.node.create_subscription(JointState, topics.action, self._on_action, qos.LOCKSTEP)

    def _on_action(self, msg) -> None:
        from rm_msgs_py.convert import msg_to_action

        tag, action = msg_to_action(msg, 1)
        with self.lock:
            self.actions[tag.key] = (tag.version, tag.log_prob, action.tobytes())


@pytest.fixture
def rig(ros_env):
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from rm_policy.node import PolicyNode, PolicyNodeConfig

    rclpy.init()
    tester = Peer(rclpy)
    policy = PolicyNode(
        PolicyNodeConfig(env_id=ENV, variant="baseline", k=K, num_envs=2, device="cpu", deterministic=True)
    )
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(tester.node)
    executor.add_node(policy)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    wait_for(lambda: tester.frame_pub.get_subscription_count() >= 1, "the policy to subscribe to frames")
    yield tester, policy
    policy.stop()
    executor.shutdown(timeout_sec=2)
    policy.destroy_node()
    tester.node.destroy_node()
    rclpy.try_shutdown()


def act(tester: Peer, ep: int) -> tuple:
    """Send env 0's first frame of episode ``ep`` (always the same pixels) and return its action."""
    tester.frame_pub.publish(frame_msg(f"env=0 ep={ep} t=0 status=running"))
    key = (0, ep, 0)
    wait_for(lambda: key in tester.actions, f"the action for episode {ep}")
    with tester.lock:
        return tester.actions[key]


def same_network(policy, reference: dict[str, torch.Tensor]) -> bool:
    current = policy.agent.actor.state_dict()
    return current.keys() == reference.keys() and all(
        torch.equal(current[n], reference[n]) for n in reference
    )


def test_malformed_weights_leave_the_network_and_its_version_untouched(rig, capfd):
    tester, policy = rig
    good = actor_state()
    tester.weights_pub.publish(weights_msg(good, 1))
    wait_for(lambda: policy.counters["swaps"] == 1, "the first weights")
    reference = act(tester, ep=0)
    assert reference[0] == 1
    capfd.readouterr()
    for i, (kind, make, fragment) in enumerate(BAD_WEIGHTS, start=1):
        before = policy.counters["bad"]
        tester.weights_pub.publish(make())
        assert_one_rejection(lambda: policy.counters["bad"], before, capfd, fragment, kind, MARKERS)
        assert policy.agent.version == 1 and policy.counters["swaps"] == 1, kind
        assert same_network(policy, good), f"{kind}: the network was (partly) overwritten"
        assert act(tester, ep=i) == reference, f"{kind}: the action for the same frame changed"
    assert policy._thread.is_alive()
    tester.weights_pub.publish(weights_msg(actor_state(seed=2), 9))  # a good message is still taken
    wait_for(lambda: policy.counters["swaps"] == 2, "good weights after the bad ones")
    assert act(tester, ep=100)[0] == 9


def test_malformed_frames_are_rejected_one_by_one(rig, capfd):
    tester, policy = rig
    tester.weights_pub.publish(weights_msg(actor_state(), 1))
    wait_for(lambda: policy.counters["swaps"] == 1, "the first weights")
    reference = act(tester, ep=0)
    capfd.readouterr()
    rows = [*BAD_FRAMES, WRONG_ENV]
    for i, (kind, make, fragment) in enumerate(rows, start=1):
        before = policy.counters["bad"]
        counts = {k: policy.counters[k] for k in ("frames", "actions", "batches")}
        stacks = policy.stacks.stacks([0, 1]).copy()
        last = list(policy._last_key)
        tester.frame_pub.publish(make(1000 + i))
        assert_one_rejection(lambda: policy.counters["bad"], before, capfd, fragment, kind, MARKERS)
        assert {k: policy.counters[k] for k in counts} == counts, kind
        assert np.array_equal(policy.stacks.stacks([0, 1]), stacks) and policy._last_key == last, kind
        assert act(tester, ep=i) == reference, f"{kind}: the node does not answer the same frame the same way"
    assert policy._thread.is_alive() and policy.agent.version == 1
