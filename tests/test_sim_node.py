"""The simulator node over real topics: the node runs in its own process on the test's ROS domain; the test is
the action responder (an rclpy node in this process) and checks lockstep, resets, statistics and bad input."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections import deque

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Int32

from rm_msgs_py import qos
from rm_msgs_py.convert import (
    ActionTag,
    action_to_msg,
    diagnostic_to_stats,
    image_to_frame,
    msg_to_state,
    parse_frame_tag,
    time_to_ns,
)
from rm_msgs_py.topics import Topics
from rm_sim.node import _Stepper
from rm_sim.pixel_env import PixelEnv
from rm_sim.specs import get_spec

pytestmark = pytest.mark.ros

SAFETY_S = 90.0  # only a guard against a hung node on a loaded CI machine; nothing here measures time


class Harness:
    """The test side: receives frames/state/episodes/clock, sends actions and reset requests."""

    def __init__(self, proc: subprocess.Popen, env_id: str) -> None:
        self.proc = proc
        self.spec = get_spec(env_id)
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("sim_test_harness", context=self.context)
        t = Topics(0)
        self.frames: deque[Image] = deque()
        self.states: deque[JointState] = deque()
        self.episodes: deque[DiagnosticArray] = deque()
        self.clock: list[int] = []
        self.node.create_subscription(Image, t.frame, lambda m: self.frames.append(m), qos.LOCKSTEP)
        self.node.create_subscription(JointState, t.state, lambda m: self.states.append(m), qos.MONITOR)
        self.node.create_subscription(
            DiagnosticArray, t.episode, lambda m: self.episodes.append(m), qos.MONITOR
        )
        self.node.create_subscription(
            Clock, t.clock, lambda m: self.clock.append(time_to_ns(m.clock)), qos.CLOCK
        )
        self.action_pub = self.node.create_publisher(JointState, t.action, qos.LOCKSTEP)
        self.reset_pub = self.node.create_publisher(Int32, t.reset, qos.MONITOR)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _wait(self, queue: deque, what: str):
        deadline = time.monotonic() + SAFETY_S
        while not queue:
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"the simulator exited ({self.proc.returncode}) waiting for {what}:\n{self.output()}"
                )
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} from the simulator:\n{self.output()}")
            self.executor.spin_once(timeout_sec=0.05)
        return queue.popleft()

    def frame(self):
        msg = self._wait(self.frames, "frame")
        return parse_frame_tag(msg.header.frame_id), msg

    def episode(self) -> dict:
        name, values = diagnostic_to_stats(self._wait(self.episodes, "episode statistics"))
        assert name == "rm_sim/episode"
        return values

    def state(self):
        return msg_to_state(self._wait(self.states, "state"))

    def act(self, tag, action, *, ep=None, t=None, env=None) -> None:
        atag = ActionTag(
            env=tag.env if env is None else env,
            ep=tag.ep if ep is None else ep,
            t=tag.t if t is None else t,
            version=0,
            log_prob=0.0,
        )
        self.action_pub.publish(action_to_msg(np.asarray(action, float), atag, 0, self.spec.actuator_names))

    def send_raw(self, frame_id: str, effort) -> None:
        msg = JointState()
        msg.header.frame_id = frame_id
        msg.name = list(self.spec.actuator_names)[: len(effort)]
        msg.effort = [float(x) for x in effort]
        self.action_pub.publish(msg)

    def reset(self, which: int) -> None:
        self.reset_pub.publish(Int32(data=which))

    def output(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            out, _ = self.proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out or ""

    def close(self) -> str:
        out = self.output()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        return out


def start_sim(spawn, *flags: str) -> subprocess.Popen:
    return spawn(["-m", "rm_sim", *flags])


STEPPING = pytest.mark.parametrize(
    "stepping", [["--step-thread"], ["--no-step-thread"]], ids=["step-thread", "inline"]
)  # the environments stepped in the node's stepping thread or inline in the action callback (default)


@STEPPING
def test_lockstep_episodes_and_statistics_match_pixelenv(spawn, stepping):
    """Two InvertedPendulum envs over ROS: every frame equals PixelEnv's with the same seed and actions, t
    advances by exactly one per action, terminal frames are followed by t=0 of the next episode, and the
    episode statistics carry the true return and length."""
    env_id, seed = "InvertedPendulum-v5", 11
    proc = start_sim(
        spawn, "--env", env_id, "--num-envs", "2", "--seed", str(seed), "--action-timeout-s", "20", *stepping
    )
    h = Harness(proc, env_id)
    refs = [PixelEnv(env_id, seed=seed + i) for i in range(2)]
    ref_frames = [r.reset()[0] for r in refs]
    rng = np.random.default_rng(0)
    expect = {0: (0, 0), 1: (0, 0)}
    ended = {0: 0, 1: 0}
    last_stamp = {0: -1, 1: -1}
    ref_states = {}  # (env, ep, t) -> PixelEnv's (qpos, qvel, reward) after the step into t
    try:
        while min(ended.values()) < 2:
            tag, msg = h.frame()
            i = tag.env
            assert (tag.ep, tag.t) == expect[i], f"env {i}: got ep={tag.ep} t={tag.t}, expected {expect[i]}"
            assert msg.encoding == "mono8" and (msg.height, msg.width) == (84, 84)
            assert np.array_equal(image_to_frame(msg, colors=1, size=84), ref_frames[i]), (
                f"frame {tag} differs"
            )
            stamp = time_to_ns(msg.header.stamp)
            assert stamp >= last_stamp[i]
            last_stamp[i] = stamp
            if tag.done:
                stats = h.episode()
                assert stats["env"] == i and stats["ep"] == tag.ep and stats["length"] == tag.t
                assert stats["return"] == refs[i].episode_return and stats[tag.status] is True
                assert stats["ended_by"] == tag.status
                ended[i] += 1
                expect[i] = (tag.ep + 1, 0)
                ref_frames[i] = refs[i].reset()[0]
                continue
            action = rng.uniform(-0.5, 0.5, size=1)
            frame, reward, terminated, truncated, _ = refs[i].step(action)
            ref_frames[i] = frame
            ref_states[(i, tag.ep, tag.t + 1)] = (refs[i].data.qpos.copy(), refs[i].data.qvel.copy(), reward)
            h.act(tag, action)
            expect[i] = (tag.ep, tag.t + 1)
        # the state stream carries qpos/qvel, the applied action and the true reward (monitoring only)
        h.executor.spin_once(timeout_sec=0.2)
        compared = 0
        for s in h.states:
            stag, qpos, qvel, applied = msg_to_state(s)
            if stag.key in ref_states:
                ref_qpos, ref_qvel, ref_reward = ref_states[stag.key]
                assert qpos.tolist() == ref_qpos.tolist() and qvel.tolist() == ref_qvel.tolist(), stag
                assert stag.reward == ref_reward and len(applied) == 1, stag
                compared += 1
        assert compared >= len(ref_states) // 2, (compared, len(ref_states))
        h.executor.spin_once(timeout_sec=0.2)
        assert h.clock and h.clock == sorted(h.clock), "/clock must be published and never go back"
    finally:
        out = h.close()
    assert "actions_applied=" in out and "actions_rejected=0" in out, out


@STEPPING
def test_bad_input_is_rejected_and_counted_and_the_node_keeps_running(spawn, stepping):
    env_id = "Hopper-v5"
    proc = start_sim(
        spawn, "--env", env_id, "--num-envs", "1", "--seed", "0", "--action-timeout-s", "20", *stepping
    )
    h = Harness(proc, env_id)
    try:
        tag, _ = h.frame()
        assert (tag.ep, tag.t) == (0, 0)
        ok = "env=0 ep=0 t=0 v=0 logp=0.0"
        h.send_raw(ok, [0.0, 0.0])  # wrong size
        h.send_raw(ok, [0.0, float("nan"), 0.0])  # NaN
        h.send_raw(ok, [float("inf"), 0.0, 0.0])  # inf
        h.send_raw("env=0 ep=0 t=zero v=0 logp=0.0", [0.0, 0.0, 0.0])  # malformed tag
        h.send_raw("not a tag", [0.0, 0.0, 0.0])  # malformed tag
        h.send_raw(ok, [])  # empty effort
        h.act(tag, [0.0, 0.0, 0.0], env=5)  # no such env
        h.act(tag, [0.0, 0.0, 0.0], t=7)  # a frame that does not exist yet
        h.reset(3)  # bad reset request: no env 3
        h.act(tag, [5.0, -5.0, 0.0])  # valid: out of range is clipped, one step
        tag1, _ = h.frame()
        assert (tag1.ep, tag1.t) == (0, 1), "exactly one step for the one valid action, none for the bad ones"
        _, _, _, applied = h.state()  # t=1 state (the t=0 one was published before we subscribed or first)
        while len(applied) == 0:
            _, _, _, applied = h.state()
        assert applied.tolist() == [1.0, -1.0, 0.0], "the applied action is clipped to the action space"
        h.act(tag, [0.0, 0.0, 0.0])  # duplicate of the applied action (ep=0, t=0)
        h.act(tag1, [0.0, 0.0, 0.0])  # valid again
        tag2, _ = h.frame()
        assert (tag2.ep, tag2.t) == (0, 2)
        h.reset(0)  # reset request: statistics of the interrupted episode, then t=0 of episode 1
        stats = h.episode()
        assert stats["ended_by"] == "reset" and stats["length"] == 2 and stats["ep"] == 0
        assert stats["actions_rejected"] == 8, stats  # 7 bad actions + 1 bad reset request
        assert stats["actions_out_of_date"] == 1 and stats["actions_duplicate"] == 1
        assert stats["actions_applied"] == 2 and stats["resets_requested"] == 1
        tag3, _ = h.frame()
        assert (tag3.ep, tag3.t) == (1, 0)
        assert proc.poll() is None, "the node must survive bad input"
    finally:
        out = h.close()
    assert "action effort has 2 values: expected 3; no step taken" in out, out
    assert "action effort contains NaN or inf" in out
    assert "t='zero' is not an integer" in out
    assert "token 'not' is not key=value" in out
    assert "empty effort array: expected 3 values" in out
    assert "names env 5: expected 0..0" in out
    assert "no such frame yet (current ep=0 t=0)" in out
    assert "rejected reset request 3: expected an env index 0..0 or -1 for all" in out
    assert "the action for this frame was already applied" in out


def test_lost_action_the_frame_is_republished(spawn):
    env_id = "InvertedPendulum-v5"
    proc = start_sim(spawn, "--env", env_id, "--action-timeout-s", "0.3", "--no-publish-state")
    h = Harness(proc, env_id)
    try:
        tag, first = h.frame()
        again, second = h.frame()  # we did not answer: the same frame comes again after the timeout
        assert again == tag and bytes(second.data) == bytes(first.data)
        h.act(tag, [0.0])
        while True:
            nxt, _ = h.frame()
            if nxt.t == 1:
                break
            assert nxt == tag  # more republished copies may arrive before our action is seen
        h.reset(-1)
        stats = h.episode()
        assert stats["frames_republished"] >= 1 and stats["actions_applied"] == 1
        assert not h.states, "--no-publish-state publishes no state"
    finally:
        h.close()


def test_first_frame_waits_for_frame_subscribers(spawn):
    """With frame_subscribers 2 (run_system.py: the policy and the learner) one subscriber gets no frame; once the
    second one subscribes, both get the episode's first frame, t=0."""
    env_id = "InvertedPendulum-v5"
    proc = start_sim(spawn, "--env", env_id, "--frame-subscribers", "2", "--action-timeout-s", "0.3")
    h = Harness(proc, env_id)
    try:
        frame_topic = Topics(0).frame
        deadline = time.monotonic() + SAFETY_S
        sub = next(s for s in h.node.subscriptions if s.topic_name == frame_topic)
        while sub.get_publisher_count() == 0:  # the simulator's frame publisher reaches us
            assert proc.poll() is None and time.monotonic() < deadline, h.output()
            h.executor.spin_once(timeout_sec=0.05)
        quiet = time.monotonic() + 2.0  # 40 watchdog periods, 6 republish timeouts
        while time.monotonic() < quiet:
            h.executor.spin_once(timeout_sec=0.05)
        assert len(h.frames) == 0, f"{len(h.frames)} frame(s) published with one subscriber of two"
        second: deque[Image] = deque()
        h.node.create_subscription(Image, frame_topic, lambda m: second.append(m), qos.LOCKSTEP)
        tag, _ = h.frame()
        assert (tag.ep, tag.t) == (0, 0)
        while not second:
            assert time.monotonic() < deadline, "the second subscriber got no frame"
            h.executor.spin_once(timeout_sec=0.05)
        assert parse_frame_tag(second[0].header.frame_id) == tag
    finally:
        h.close()


def test_responder_process_drives_the_node(spawn):
    """The benchmark's responder (another process) drives several episodes of two environments."""
    proc = start_sim(spawn, "--env", "Reacher-v5", "--num-envs", "2", "--colors", "3")
    resp = spawn(
        ["-m", "rm_sim.responder", "--env", "Reacher-v5", "--max-frames", "240", "--action", "random"]
    )
    try:
        out, _ = resp.communicate(timeout=SAFETY_S * 2)
    finally:
        proc.terminate()
        node_out, _ = proc.communicate(timeout=30)
    assert resp.returncode == 0, out
    report = json.loads(out.strip().splitlines()[-1])
    assert report["frames"] == 240
    assert report["terminal"] >= 2, report  # Reacher truncates at 50 steps: 2 envs x 2 episodes in 240 frames
    assert "episodes=" in node_out and "actions_rejected=0" in node_out, node_out


def _run_sim(ros_env, *args: str) -> tuple[int, str]:
    out = subprocess.run(
        [sys.executable, "-m", "rm_sim", *args], env=ros_env, capture_output=True, text=True, timeout=120
    )
    return out.returncode, out.stdout + out.stderr


def test_bad_configuration_exits_with_the_valid_choices(ros_env):
    code, text = _run_sim(ros_env, "--env", "Hopper-v3")
    assert code == 2
    assert (
        "unknown environment 'Hopper-v3': expected one of Hopper-v5, Walker2d-v5, InvertedPendulum-v5, Reacher-v5"
        in text
    )
    code, text = _run_sim(ros_env, "--ros-args", "-p", "colors:=2")
    assert code == 2
    assert "invalid colors 2: expected one of 1, 3" in text
    code, text = _run_sim(ros_env, "--ros-args", "-p", "executor:=fast")
    assert code == 2
    assert "invalid executor 'fast': expected one of single, multi, events" in text, text


@pytest.mark.parametrize("executor", ["events", "single"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_node_stops_cleanly_on_sigint_and_sigterm(spawn, signal_after_start, executor, sig):
    """Ctrl-C / SIGTERM end the node through its clean shutdown path with either executor, also while its
    watchdog timer fires every 50 ms (the EventsExecutor swallows exceptions raised inside callbacks)."""
    proc = start_sim(
        spawn, "--env", "InvertedPendulum-v5", "--executor", executor, "--action-timeout-s", "0.05"
    )
    code, out = signal_after_start(proc, "InvertedPendulum-v5 x1", sig, SAFETY_S)
    assert code == 0, out
    assert "stopping: actions_applied=0" in out, out


def test_stepper_runs_in_order_in_its_thread_and_survives_errors():
    errors: list[str] = []
    stepper = _Stepper(True, errors.append)
    seen: list[tuple[int, str]] = []
    try:
        for i in range(50):
            stepper.submit(lambda i=i: seen.append((i, threading.current_thread().name)))
        stepper.submit(lambda: 1 / 0)  # reported, and the thread goes on
        assert stepper.call(lambda: len(seen)) == 50
        assert [i for i, _ in seen] == list(range(50)) and {n for _, n in seen} == {"rm_sim-step"}
        assert len(errors) == 1 and "ZeroDivisionError" in errors[0]
        with pytest.raises(ValueError, match="raised to the caller"):
            stepper.call(lambda: (_ for _ in ()).throw(ValueError("raised to the caller")))
    finally:
        stepper.stop()
    inline = _Stepper(False, errors.append)
    assert inline.call(threading.current_thread) is threading.current_thread()
