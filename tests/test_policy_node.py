"""PolicyNode against a real simulator node process (InvertedPendulum-v5, 2 environments) over real topics.

The policy node runs in this process (so that its frame stacks can be inspected) next to a "tester" node that
plays the learner's part: it publishes weights and records every frame and action.
"""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.ros

ENV = "InvertedPendulum-v5"
N_ENVS = 2
K = 3


def weights_with_constant_mean(bias: float) -> dict[str, torch.Tensor]:
    """Actor weights whose mean action is ``bias`` whatever the frames (mean head: weight 0, bias ``bias``)."""
    from rm_policy.variants import build_actor

    actor = build_actor("baseline", K, 1)
    sd = {k: v.detach().clone() for k, v in actor.state_dict().items()}
    sd["mean.weight"].zero_()
    sd["mean.bias"].fill_(bias)
    return sd


class TopicRecorder:
    """A node that publishes weights and records frames and actions (the learner's view of the topics)."""

    def __init__(self, rclpy) -> None:
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import UInt8MultiArray

        from rm_msgs_py import qos
        from rm_msgs_py.topics import Topics

        self.node = rclpy.create_node("tester")
        self.topics = Topics(0)
        self.lock = threading.Lock()
        self.frames: list[tuple] = []  # (tag, frame)
        self.actions: list[tuple] = []  # (tag, action)
        self.node.create_subscription(Image, self.topics.frame, self._on_frame, qos.LOCKSTEP)
        self.node.create_subscription(JointState, self.topics.action, self._on_action, qos.LOCKSTEP)
        self.weights_pub = self.node.create_publisher(
            UInt8MultiArray, self.topics.policy_weights, qos.LATCHED
        )

    def _on_frame(self, msg) -> None:
        from rm_msgs_py.convert import image_to_frame, parse_frame_tag

        with self.lock:
            self.frames.append((parse_frame_tag(msg.header.frame_id), image_to_frame(msg)))

    def _on_action(self, msg) -> None:
        from rm_msgs_py.convert import msg_to_action

        with self.lock:
            self.actions.append(msg_to_action(msg, 1))

    def publish(self, bias: float, version: int) -> None:
        from rm_msgs_py.convert import weights_to_msg

        self.weights_pub.publish(weights_to_msg(weights_with_constant_mean(bias), version))

    def wait(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return
            time.sleep(0.02)
        with self.lock:
            n_f, n_a = len(self.frames), len(self.actions)
        pytest.fail(f"timed out after {timeout} s waiting for {what} ({n_f} frames, {n_a} actions seen)")


@pytest.fixture
def system(ros_env, spawn):
    """A simulator process, and in this process the tester and a PolicyNode factory, spun by one executor."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    sim = spawn(
        ["-m", "rm_sim", "--ros-args", "-p", f"env:={ENV}", "-p", f"num_envs:={N_ENVS}", "-p",
         "action_timeout_s:=0.5", "-p", "publish_state:=false"],
    )  # fmt: skip
    rclpy.init()
    executor = MultiThreadedExecutor(num_threads=3)
    tester = TopicRecorder(rclpy)
    executor.add_node(tester.node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    nodes = []

    def make_policy(**overrides):
        from rm_policy.node import PolicyNode, PolicyNodeConfig

        cfg = PolicyNodeConfig(
            env_id=ENV, variant="baseline", k=K, num_envs=N_ENVS, device="cpu", **overrides
        )
        node = PolicyNode(cfg)
        nodes.append(node)
        executor.add_node(node)
        return node

    # the simulator is up once its first frames arrive (it publishes when a subscriber is there)
    tester.wait(
        lambda: {t.env for t, _ in tester.frames} == set(range(N_ENVS)), 120, "the simulator's first frames"
    )
    yield tester, make_policy
    for node in nodes:
        node.stop()
    executor.shutdown(timeout_sec=2)
    for node in nodes:
        node.destroy_node()
    tester.node.destroy_node()
    rclpy.try_shutdown()
    assert sim.poll() is None, "the simulator died during the test"


def dedupe(actions):
    """Actions by (env, ep, t); a frame republished by the simulator is answered again with the same action."""
    seen = {}
    for tag, a in actions:
        key = tag.key
        if key in seen:
            prev_tag, prev_a = seen[key]
            assert (prev_tag.version, prev_tag.log_prob, prev_a.tolist()) == (
                tag.version,
                tag.log_prob,
                a.tolist(),
            )
            continue
        seen[key] = (tag, a)
    return list(seen.values())


def test_hot_swap_under_running_simulator_loses_no_step(system):
    tester, make_policy = system
    make_policy(deterministic=True)
    biases = {0: -0.2, 1: 0.3, 2: 0.1}
    tester.publish(biases[0], 0)
    for version in (1, 2):
        tester.wait(
            lambda v=version: sum(t.version == v - 1 for t, _ in tester.actions) >= 20, 120, f"v{version - 1}"
        )
        tester.publish(biases[version], version)  # while the simulator runs
    tester.wait(lambda: sum(t.version == 2 for t, _ in tester.actions) >= 20, 120, "actions of v2")
    with tester.lock:
        actions = list(tester.actions)
        frames = list(tester.frames)
    unique = dedupe(actions)
    # every action was made by exactly the weights its tag names (a swap never happens inside a batch)
    for tag, a in unique:
        assert a[0] == pytest.approx(biases[tag.version], abs=1e-6), tag
    for env in range(N_ENVS):
        mine = [tag for tag, _ in unique if tag.env == env]
        # versions only go up, in the order the simulator stepped
        assert [t.version for t in mine] == sorted(t.version for t in mine)
        assert {t.version for t in mine} >= {1, 2}
        # no lost step: within each episode t = 0, 1, 2, ... without a gap; episodes follow each other
        by_ep: dict[int, list[int]] = {}
        for t in mine:
            by_ep.setdefault(t.ep, []).append(t.t)
        eps = sorted(by_ep)
        assert eps == list(range(eps[0], eps[-1] + 1))
        for ep in eps[1:]:
            assert by_ep[ep] == list(range(len(by_ep[ep]))), (env, ep, by_ep[ep])
        assert by_ep[eps[0]] == list(range(by_ep[eps[0]][0], by_ep[eps[0]][0] + len(by_ep[eps[0]])))
    # the frames that end an episode got no action
    ends = {t.key for t, _ in frames if t.done}
    assert ends, "no episode ended: the test did not cover resets"
    assert not ends & {t.key for t, _ in unique}


def reference_stack(frames, env: int, k: int):
    """The stack of ``env``'s latest non-terminal frame, built from the recorded frames; None if its episode
    start was not recorded."""
    mine = [(t, f) for t, f in frames if t.env == env and not t.done]
    last = mine[-1][0]
    episode = {t.t: f for t, f in mine if t.ep == last.ep}
    if 0 not in episode:
        return None, last
    seq = [episode[max(0, last.t - k + 1 + i)] for i in range(k)]
    return np.concatenate(seq), last


def test_frame_stacks_across_resets(system):
    tester, make_policy = system
    steps_per_env = 6
    policy = make_policy(steps_per_version=steps_per_env * N_ENVS)
    compared, after_reset = 0, 0
    for round_ in range(5):  # each weights message grants 6 more steps per env, then the policy waits
        n_before = len(tester.actions)
        tester.publish(0.5, round_)
        tester.wait(
            lambda n=n_before: len(dedupe(tester.actions[n:])) >= steps_per_env * N_ENVS, 120, "a quota"
        )
        # the frames answering the last actions arrive, then nothing moves: wait until the policy has stacked
        # the latest frame the tester saw of every env (its last frame key), i.e. both views agree on "now"
        time.sleep(0.3)

        def caught_up() -> bool:
            latest = {}
            for tag, _ in tester.frames:
                latest[tag.env] = tag.key
            return all(policy._last_key[e] == latest.get(e) for e in range(N_ENVS))

        tester.wait(caught_up, 60, "the policy to stack the latest frames")
        with tester.lock:
            frames = list(tester.frames)
        for env in range(N_ENVS):
            ref, last = reference_stack(frames, env, K)
            if ref is None:
                continue
            np.testing.assert_array_equal(policy.stacks.stack(env), ref, err_msg=f"env {env} at {last}")
            compared += 1
            after_reset += last.ep > 0
    assert compared >= 6 and after_reset >= 1, (compared, after_reset)
    assert policy.counters["bad"] == 0


@pytest.mark.parametrize(
    ("module", "option"),
    [("rm_sim", "--num-envs"), ("rm_policy", "steps_per_version"), ("rm_discriminator", "ppo.learning_rate")],
)
def test_help_of_each_node_prints_its_options_and_starts_no_node(module, option, ros_env):
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", module, "--help"], env=ros_env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: {module} ") and option in proc.stdout
    assert "[INFO]" not in proc.stdout + proc.stderr  # the node never started


def test_correlated_noise_carries_through_each_episode_and_restarts_at_its_start(system):
    tester, make_policy = system
    make_policy(noise_correlation=0.9)
    tester.publish(0.0, 0)  # mean action 0: each action is std * eps_t
    tester.wait(lambda: len(tester.actions) >= 1200, 180, "1200 actions")
    with tester.lock:
        unique = dedupe(list(tester.actions))
    std = float(weights_with_constant_mean(0.0)["log_std"].exp())
    within, across = [], []
    for env in range(N_ENVS):
        mine = sorted((t.ep, t.t, a[0] / std) for t, a in unique if t.env == env)
        for (ep0, t0, e0), (ep1, t1, e1) in zip(mine, mine[1:]):
            if ep1 == ep0 and t1 == t0 + 1:
                within.append((e0, e1))
            elif ep1 == ep0 + 1 and t1 == 0:
                across.append((e0, e1))
    within_corr = np.corrcoef(np.array(within).T)[0, 1]
    across_corr = np.corrcoef(np.array(across).T)[0, 1]
    assert len(across) >= 30, f"only {len(across)} episode starts seen"
    assert within_corr > 0.75, (within_corr, len(within))  # the process runs on from step to step
    assert abs(across_corr) < 0.45, (across_corr, len(across))  # and starts afresh with each episode


@pytest.mark.parametrize("executor", ["events", "single"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_node_process_stops_cleanly_on_sigint_and_sigterm(spawn, signal_after_start, executor, sig):
    """``python -m rm_policy`` spins the executor its ``executor`` parameter names and leaves through the clean
    shutdown path (inference thread stopped, exit status 0) on Ctrl-C and on SIGTERM."""
    proc = spawn(
        ["-m", "rm_policy", "--ros-args", "-p", f"env_id:={ENV}", "-p", "variant:=baseline", "-p", f"k:={K}",
         "-p", "device:=cpu", "-p", f"executor:={executor}"],
    )  # fmt: skip
    code, out = signal_after_start(proc, "policy baseline", sig)
    assert code == 0, out
    assert "Traceback" not in out, out
