"""No lost transitions, no duplicate rollouts: simulator, policy and learner in real processes, with a relay.

The learner's frame and action subscriptions are remapped (``--ros-args -r``) to ``/relay/w0/...``; a relay node in
this process forwards the simulator's frames and the policy's actions to it, with two faults a real run meets:

- iteration 1 (version 0): one action is held back until four more frames of its environment went through, as a
  sample that the reliable protocol has to repair holds back its publisher's later samples. The learner must
  still complete that transition: exactly c_max actions of version 0.
- iteration 2 (version 1): one action never reaches the learner (every copy dropped), as a lost message. The
  learner must grant exactly that one missing step: the policy makes c_max + 1 actions of version 1, not a
  second rollout.

Neither iteration may discard a transition (``charts/stale_transitions`` stays 0).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]
ENV = "InvertedPendulum-v5"
N_ENVS = 2
C_MAX = 16  # 8 steps per env and version
K = 2
RELAY = "/relay/w0"


class Relay:
    """Forwards frames and actions to the learner's remapped topics; holds back or drops one action.

    ``hold`` / ``drop``: (version, env, n): the n-th distinct action of that version for that env (counted from 1).
    The held one (every copy of it) is forwarded after ``HOLD_FRAMES`` more frames of its env; the dropped one never.
    """

    HOLD_FRAMES = 4

    def __init__(self, rclpy, hold: tuple[int, int, int], drop: tuple[int, int, int]) -> None:
        from sensor_msgs.msg import Image, JointState

        from rm_msgs_py import qos
        from rm_msgs_py.topics import Topics

        self.node = rclpy.create_node("relay")
        topics = Topics(0)
        self.hold, self.drop = hold, drop
        self.lock = threading.Lock()
        self.actions: dict[
            int, set[tuple[int, int, int]]
        ] = {}  # version -> distinct (env, ep, t) from the policy
        self.held_key: tuple[int, int, int] | None = None
        self.held: list = []
        self.frames_since_hold = 0
        self.released = False
        self.dropped_key: tuple[int, int, int] | None = None
        self.frame_pub = self.node.create_publisher(Image, f"{RELAY}/frame", qos.LOCKSTEP)
        self.action_pub = self.node.create_publisher(JointState, f"{RELAY}/action", qos.LOCKSTEP)
        self.node.create_subscription(Image, topics.frame, self._on_frame, qos.LOCKSTEP)
        self.node.create_subscription(JointState, topics.action, self._on_action, qos.LOCKSTEP)

    def _on_frame(self, msg) -> None:
        from rm_msgs_py.convert import parse_frame_tag

        self.frame_pub.publish(msg)
        tag = parse_frame_tag(msg.header.frame_id)
        with self.lock:
            if self.held_key is None or self.released or tag.env != self.held_key[0]:
                return
            self.frames_since_hold += 1
            if self.frames_since_hold < self.HOLD_FRAMES:
                return
            self.released = True
            held = list(self.held)
        for m in held:
            self.action_pub.publish(m)

    def _on_action(self, msg) -> None:
        from rm_msgs_py.convert import parse_action_tag

        tag = parse_action_tag(msg.header.frame_id)
        with self.lock:
            seen = self.actions.setdefault(tag.version, set())
            if tag.key not in seen:
                seen.add(tag.key)
                n = sum(1 for key in seen if key[0] == tag.env)
                if (tag.version, tag.env, n) == self.hold:
                    self.held_key = tag.key
                if (tag.version, tag.env, n) == self.drop:
                    self.dropped_key = tag.key
            if tag.key == self.dropped_key:
                return
            if tag.key == self.held_key and not self.released:
                self.held.append(msg)
                return
        self.action_pub.publish(msg)

    def count(self, version: int) -> int:
        with self.lock:
            return len(self.actions.get(version, ()))


def rows(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_late_and_lost_actions_cost_no_stale_transition_and_no_second_rollout(
    tmp_path, ros_env, spawn, demos
):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    run_dir = tmp_path / "run"
    rclpy.init()
    executor = SingleThreadedExecutor()  # one thread: the relay forwards in the order it receives
    relay = Relay(rclpy, hold=(0, 0, 2), drop=(1, 1, 2))
    executor.add_node(relay.node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        learner = spawn(
            ["-m", "rm_discriminator", "--ros-args",
             "-r", f"/rm/w0/frame:={RELAY}/frame", "-r", f"/rm/w0/action:={RELAY}/action",
             "-p", f"env_id:={ENV}", "-p", "variant:=baseline", "-p", f"k:={K}", "-p", f"num_envs:={N_ENVS}",
             "-p", f"demos:={demos}", "-p", "num_demos:=4", "-p", f"c_max:={C_MAX}", "-p", f"steps:={3 * C_MAX}",
             "-p", "algo.t_max:=1", "-p", "algo.d_max:=1", "-p", "algo.disc_batch_size:=16",
             "-p", "ppo.minibatch_size:=16", "-p", "device:=cpu", "-p", f"run_dir:={run_dir}",
             "-p", "regrant_s:=4.0", "-p", "torch_threads:=1"],
        )  # fmt: skip
        # the simulator publishes its first frames once someone listens: the learner must be matched by then,
        # or it would join mid-episode and reset an environment
        deadline = time.monotonic() + 180
        while relay.frame_pub.get_subscription_count() == 0 or relay.action_pub.get_subscription_count() == 0:
            assert learner.poll() is None, f"the learner died:\n{learner.communicate()[0]}"
            assert time.monotonic() < deadline, "the learner did not subscribe to the relay's topics"
            time.sleep(0.2)
        # the relay's writers see the learner's readers; give the readers the moment they may need to see the
        # writers back (a frame sent before that is not delivered, and the learner would resynchronise that
        # environment: a legitimate second rollout this test would count)
        time.sleep(2.0)
        sim = spawn(
            ["-m", "rm_sim", "--ros-args", "-p", f"env:={ENV}", "-p", f"num_envs:={N_ENVS}",
             "-p", "action_timeout_s:=0.5", "-p", "publish_state:=false"],
        )  # fmt: skip
        policy = spawn(
            ["-m", "rm_policy", "--ros-args", "-p", f"env_id:={ENV}", "-p", "variant:=baseline", "-p", f"k:={K}",
             "-p", f"num_envs:={N_ENVS}", "-p", f"steps_per_version:={C_MAX}", "-p", "device:=cpu"],
        )  # fmt: skip
        # version 2's first actions mean the policy is done with version 1 (the learner is still running then: a
        # process that exits may take its latched weights with it before they arrive)
        deadline = time.monotonic() + 300
        while len(rows(run_dir)) < 2 or relay.count(2) == 0:
            for name, proc in (("learner", learner), ("simulator", sim), ("policy", policy)):
                assert proc.poll() is None, f"the {name} died:\n{proc.communicate()[0]}"
            assert time.monotonic() < deadline, (
                f"timed out: {len(rows(run_dir))} iterations, actions per version "
                f"{ {v: relay.count(v) for v in sorted(relay.actions)} }"
            )
            time.sleep(0.2)
        assert relay.released and relay.dropped_key is not None
        learner.terminate()
        out = learner.communicate(timeout=120)[0]
    finally:
        executor.shutdown(timeout_sec=2)
        relay.node.destroy_node()
        rclpy.try_shutdown()
    first, second = rows(run_dir)[:2]
    assert [first["charts/stale_transitions"], second["charts/stale_transitions"]] == [0, 0], out
    # the held action completed its transition: one rollout's worth of version-0 actions. (A grant may still come
    # while the policy is starting and the simulator republishes its first frames; it only tops the quota up to
    # what is missing, which the exact count checks.)
    assert relay.count(0) == C_MAX, out
    # the dropped one was granted again, alone: c_max + 1 actions of version 1
    assert (
        second["charts/quota_grants"] - first["charts/quota_grants"] == 1 and relay.count(1) == C_MAX + 1
    ), out
    assert "granting the policy the 1 missing step(s) of v=1 (per env [0, 1])" in out


REGRANT_S = 3.0


def test_no_grant_before_the_version_is_served_until_three_periods(tmp_path, spawn, demos):
    """Frames arrive, no policy answers: no grant for 3 x regrant_s (a policy still starting would get it on top of
    the actions it is about to send), then one (a learner restarted after the policy spent its quota recovers)."""
    run_dir = tmp_path / "run"
    learner = spawn(
        ["-m", "rm_discriminator", "--ros-args",
         "-p", f"env_id:={ENV}", "-p", "variant:=baseline", "-p", f"k:={K}", "-p", f"num_envs:={N_ENVS}",
         "-p", f"demos:={demos}", "-p", "num_demos:=4", "-p", f"c_max:={C_MAX}", "-p", f"steps:={C_MAX}",
         "-p", "device:=cpu", "-p", f"run_dir:={run_dir}", "-p", f"regrant_s:={REGRANT_S}", "-p", "torch_threads:=1"],
    )  # fmt: skip
    sim = spawn(
        ["-m", "rm_sim", "--ros-args", "-p", f"env:={ENV}", "-p", f"num_envs:={N_ENVS}",
         "-p", "action_timeout_s:=0.3", "-p", "publish_state:=false"],
    )  # fmt: skip
    deadline = time.monotonic() + 180
    while not (run_dir / "metrics.jsonl").is_file() and not any(run_dir.glob("**/params*")):
        assert learner.poll() is None and sim.poll() is None, "a node died"
        assert time.monotonic() < deadline, "the learner did not start"
        time.sleep(0.2)
    time.sleep(
        4 * REGRANT_S + 4
    )  # the learner's clock starts when it publishes version 0; frames flow meanwhile
    learner.terminate()
    out = learner.communicate(timeout=120)[0]
    lines = [line for line in out.splitlines() if "granting the policy" in line]
    assert lines, f"no grant after 3 x regrant_s without any action:\n{out}"
    assert "0/16 collected" in lines[0], out
    stamps = [
        float(line.split("[", 2)[2].split("]", 1)[0])
        for line in out.splitlines()
        if line.startswith("[INFO]")
    ]
    first_grant = float(lines[0].split("[", 2)[2].split("]", 1)[0])
    # before the fix the grant came as soon as frames had flowed for regrant_s: about 5 s after the start here
    assert first_grant - stamps[0] > 3 * REGRANT_S, (
        f"a grant {first_grant - stamps[0]:.1f} s after the start:\n{out}"
    )
