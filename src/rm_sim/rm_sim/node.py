"""``SimNode``: the simulator as a ROS 2 node, a thin lockstep wrapper around N ``PixelEnv``s.

The simulator is the time master. Environment ``e`` steps exactly once per action whose tag ``(env, ep, t)``
equals its current frame's; anything else is ignored and counted: a *duplicate* (the action just applied, e.g.
sent twice or answering a republished frame) or *out of date* (an older frame, or one that does not exist yet).
Nothing is driven by ROS-time timers: a step happens when its action arrives. One steady-clock watchdog
publishes each environment's first frame once ``frame_subscribers`` subscribers listen (run_system.py: the policy
and the learner, so that the learner sees the episode start too: a learner that misses it loses that episode's
transitions, and the policy's steps must be granted again), and republishes a frame whose action has not arrived
within ``action_timeout_s`` (counted; recovers from a lost message). A learner or policy that restarts later
finds the simulator mid-episode and asks for a reset (``/rm/w{w}/reset``).

At an episode end the frame carries ``status=terminated`` or ``status=truncated`` and takes no action: the node
publishes the episode statistics, resets the environment and publishes ``t=0`` of the next episode. A reset
request (``std_msgs/Int32`` on ``/rm/w{w}/reset``: an index, or -1 for all) does the same at once.

Bad input never crashes the node and never steps an environment: a malformed action message (bad tag, wrong
size, NaN/inf, unknown env index) or reset request is logged with what was wrong and counted in
``actions_rejected``. In-range actions are clipped to the action space (``PixelEnv.check_action``).

Threads (``step_thread``, default off): every environment operation (construction, step, reset, rendering,
close) runs in one stepping thread that owns the environments and their GL context, and publishes the frames;
the executor thread only receives, checks and matches actions and hands them over. MuJoCo's step and render
release the GIL, so receiving the next environment's action overlaps the current one's physics. Matching stays
in the executor thread: an action is taken only when its tag is the current frame's and that frame still
waits for its action (``accepting``); the stepping thread checks the tag again before it steps, so an action
overtaken by a reset request is dropped (counted out of date). With ``step_thread: false`` (the default: on 2
cores the thread measured slower, docs/simulator.md (The node, Throughput)) the same code runs inline in the callback.

The state (``/rm/w{w}/state``) and ``/clock`` are published only while they have a subscriber (``ros2 topic
echo`` is one): nobody pays for a message nobody reads.

Stamps: ``header.stamp`` of a frame/state is that environment's simulation time since the node started
(``steps * dt`` over all its episodes, so stamps never go back); ``/clock`` is the latest of them.

Run: ``rm_sim --env Hopper-v5 --num-envs 4`` or ``python -m rm_sim --ros-args -p env:=Walker2d-v5``.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Int32

from rm_msgs_py import qos
from rm_msgs_py.config import from_ros_parameters, parse_args, to_dict
from rm_msgs_py.convert import (
    NS_PER_S,
    FrameTag,
    clock_msg,
    frame_to_image,
    msg_to_action,
    state_to_msg,
    stats_to_diagnostic,
)
from rm_msgs_py.errors import MessageValidationError
from rm_msgs_py.runtime import run_node, split_ros_args
from rm_msgs_py.topics import Topics
from rm_sim.config import SimConfig
from rm_sim.lockstep import DUPLICATE, OLDER, TAKE, match_action
from rm_sim.pixel_env import ActionError, PixelEnv

__all__ = ["SimConfig", "SimNode", "main"]

COUNTERS = (
    "actions_applied",
    "actions_duplicate",
    "actions_out_of_date",
    "actions_rejected",
    "frames_republished",
    "resets_requested",
    "episodes",
)
"""Counters kept by the node (attribute ``counters``, logged at shutdown, copied into every episode message)."""

FIRST_FRAME_NOTE_S = 60.0
"""Seconds without enough frame subscribers after which the node says once that it is still waiting for them."""

EPISODE_STATUS_NAME = "rm_sim/episode"
"""``DiagnosticStatus.name`` of the episode statistics messages."""


@dataclass
class _Slot:
    """Lockstep bookkeeping of one environment."""

    env: PixelEnv
    ep: int = 0
    t: int = 0
    steps_total: int = 0
    last_applied: tuple[int, int] | None = None
    frame_msg: Image | None = None
    published_at: float | None = None  # monotonic time of the last publish of frame_msg; None = never
    accepting: bool = True  # the current frame waits for its action (False: taken, or a terminal frame)


class _Stepper:
    """Runs callables in one thread, in order (``threaded``), or inline in the caller.

    ``submit`` hands a call over and returns; ``call`` waits for its result (raising what it raised). An
    exception in a submitted call is reported to ``on_error`` and the thread goes on.
    """

    def __init__(self, threaded: bool, on_error: Callable[[str], None], name: str = "rm_sim-step") -> None:
        self._on_error = on_error
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True) if threaded else None
        if self._thread is not None:
            self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, args, done = job
            try:
                outcome = (True, fn(*args))
            except BaseException as exc:  # noqa: BLE001  (the thread must survive; the error is reported)
                outcome = (False, exc)
                if done is None:
                    self._on_error(f"{fn.__name__} failed: {traceback.format_exc()}")
            if done is not None:
                done.append(outcome)
                done[0].set()

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        if self._thread is None:
            fn(*args)
        else:
            self._jobs.put((fn, args, None))

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        if self._thread is None:
            return fn(*args)
        done: list = [threading.Event()]
        self._jobs.put((fn, args, done))
        done[0].wait()
        ok, value = done[1]
        if not ok:
            raise value
        return value

    def stop(self, timeout: float = 10.0) -> None:
        if self._thread is not None and self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join(timeout)


class SimNode(Node):
    """N MuJoCo environments in lockstep on ``/rm/w{worker}/action``; frames on ``/rm/w{worker}/frame``."""

    def __init__(self, config: SimConfig | None = None, *, node_name: str = "rm_sim") -> None:
        super().__init__(node_name)
        overrides = to_dict(config) if config is not None else None
        self.config = cfg = from_ros_parameters(self, SimConfig, overrides=overrides)
        self.topics = Topics(cfg.worker)
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._lock = (
            threading.Lock()
        )  # slot bookkeeping and counters, shared by the executor and stepping threads
        self._stepper = _Stepper(cfg.step_thread, lambda text: self.get_logger().error(text))
        envs = self._stepper.call(self._make_envs)
        first = envs[0]
        self.spec = first.spec
        self._dt_ns = self.spec.dt * NS_PER_S
        self._slots = [_Slot(env=e) for e in envs]
        self._clock_ns = 0

        t = self.topics
        self._frame_pub = self.create_publisher(Image, t.frame, qos.LOCKSTEP)
        self._state_pub = (
            self.create_publisher(JointState, t.state, qos.MONITOR) if cfg.publish_state else None
        )
        self._episode_pub = self.create_publisher(DiagnosticArray, t.episode, qos.MONITOR)
        self._clock_pub = None
        if cfg.clock_enabled:
            self._clock_pub = self.create_publisher(ClockMsg, t.clock, qos.CLOCK)
        self.create_subscription(JointState, t.action, self._on_action, qos.LOCKSTEP)
        self.create_subscription(Int32, t.reset, self._on_reset, qos.MONITOR)

        self._stepper.call(self._first_frames)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        period = 0.05 if cfg.action_timeout_s == 0 else min(0.05, cfg.action_timeout_s / 4)
        self._watchdog = self.create_timer(period, self._on_watchdog, clock=steady)
        self._started = time.monotonic()
        self._waiting_logged = False
        self.get_logger().info(
            f"{cfg.env} x{cfg.num_envs} on {t.ns}: {cfg.colors}x{cfg.size}x{cfg.size} frames, "
            f"backend {first._renderer.backend}, {self.spec.camera.description}; dt {self.spec.dt} s, "
            f"time limit {self.spec.max_episode_steps} steps, seeds {cfg.seed}..{cfg.env_seed(cfg.num_envs - 1)}"
        )

    # ------------------------------------------------------------------------------------------------------
    # environment operations (run by the stepper: in the stepping thread, or inline)
    # ------------------------------------------------------------------------------------------------------
    def _make_envs(self) -> list[PixelEnv]:
        cfg = self.config
        first = PixelEnv(
            cfg.env,
            seed=cfg.env_seed(0),
            colors=cfg.colors,
            size=cfg.size,
            backend=cfg.render_backend,
            occlusion=cfg.occlusion,
        )
        return [first] + [
            PixelEnv(
                cfg.env,
                seed=cfg.env_seed(i),
                colors=cfg.colors,
                size=cfg.size,
                occlusion=cfg.occlusion,
                share_renderer_with=first,
            )
            for i in range(1, cfg.num_envs)
        ]

    def _first_frames(self) -> None:
        for index, slot in enumerate(self._slots):
            frame, _ = slot.env.reset()
            slot.frame_msg = self._frame_message_at(index, slot, frame, "running")

    def _close_envs(self) -> None:
        for slot in reversed(self._slots):
            slot.env.close()

    # ------------------------------------------------------------------------------------------------------
    # public read-only views (tests, benchmarks)
    # ------------------------------------------------------------------------------------------------------
    @property
    def envs(self) -> list[PixelEnv]:
        """The environments, by index."""
        return [s.env for s in self._slots]

    def current_tag(self, env: int) -> FrameTag:
        """The tag of environment ``env``'s current frame (the one waiting for an action)."""
        s = self._slots[env]
        return FrameTag(env=env, ep=s.ep, t=s.t)

    def summary(self) -> str:
        """One line with every counter."""
        return ", ".join(f"{k}={v}" for k, v in self.counters.items())

    # ------------------------------------------------------------------------------------------------------
    # messages
    # ------------------------------------------------------------------------------------------------------
    def _stamp_ns(self, slot: _Slot) -> int:
        return round(slot.steps_total * self._dt_ns)

    def _publish_frame(self, slot: _Slot, msg: Image, accepting: bool) -> None:
        """Publish a new current frame; ``accepting``: it waits for an action (False for a terminal frame)."""
        with self._lock:  # the watchdog republishes under the same lock: frames of a slot stay in order
            slot.frame_msg = msg
            slot.accepting = accepting
            slot.published_at = time.monotonic()
            self._frame_pub.publish(msg)

    def _publish_state(self, index: int, slot: _Slot, status: str, reward: float | None) -> None:
        # only while someone listens (a message costs ~30 us to build and publish, the check 1 us)
        if self._state_pub is None or not self._state_pub.get_subscription_count():
            return
        env = slot.env
        tag = FrameTag(env=index, ep=slot.ep, t=slot.t, status=status, reward=reward)
        applied = env.action if slot.t > 0 else None
        msg = state_to_msg(
            env.data.qpos, env.data.qvel, applied, tag, self._stamp_ns(slot), self.spec.joint_names
        )
        self._state_pub.publish(msg)

    def _publish_clock(self, slot: _Slot) -> None:
        ns = self._stamp_ns(slot)
        if ns > self._clock_ns:
            self._clock_ns = ns
            if self._clock_pub.get_subscription_count():
                self._clock_pub.publish(clock_msg(ns))

    def _publish_episode(self, index: int, slot: _Slot, ended_by: str) -> None:
        env = slot.env
        with self._lock:
            self.counters["episodes"] += 1
            counters = dict(self.counters)
        values = {
            "env": index,
            "ep": slot.ep,
            "return": float(env.episode_return),
            "length": int(env.elapsed_steps),
            "terminated": bool(env.terminated),
            "truncated": bool(env.truncated),
            "ended_by": ended_by,
            "env_id": self.spec.env_id,
            "sim_time_s": self._stamp_ns(slot) / NS_PER_S,
            **counters,
        }
        self._episode_pub.publish(
            stats_to_diagnostic(EPISODE_STATUS_NAME, values, self._stamp_ns(slot), self.spec.env_id)
        )

    def _start_episode(self, index: int, slot: _Slot) -> None:
        frame, _ = slot.env.reset()
        with self._lock:
            slot.ep += 1
            slot.t = 0
            slot.last_applied = None
        self._publish_frame(slot, self._frame_message_at(index, slot, frame, "running"), accepting=True)
        self._publish_state(index, slot, "running", None)

    def _frame_message_at(self, index: int, slot: _Slot, frame: np.ndarray, status: str) -> Image:
        tag = FrameTag(env=index, ep=slot.ep, t=slot.t, status=status)
        return frame_to_image(frame, self._stamp_ns(slot), tag.encode())

    # ------------------------------------------------------------------------------------------------------
    # callbacks
    # ------------------------------------------------------------------------------------------------------
    def _reject(self, what: str) -> None:
        with self._lock:
            self.counters["actions_rejected"] += 1
            n = self.counters["actions_rejected"]
        self.get_logger().error(f"rejected action ({n} so far): {what}; no step taken")

    def _on_action(self, msg: JointState) -> None:
        try:
            tag, action = msg_to_action(msg, self.spec.action_dim)
        except MessageValidationError as exc:
            self._reject(str(exc))
            return
        index = tag.env
        if index >= len(self._slots):
            self._reject(
                f"action tag {msg.header.frame_id!r} names env {index}: expected 0..{len(self._slots) - 1}"
            )
            return
        slot = self._slots[index]
        try:
            action = slot.env.check_action(action)
        except ActionError as exc:
            self._reject(str(exc))
            return
        key = (tag.ep, tag.t)
        with self._lock:
            take = match_action(key, (slot.ep, slot.t), slot.accepting, slot.last_applied) == TAKE
            if take:
                slot.accepting = False
        if not take:
            self._ignore(index, slot, key)
            return
        self._stepper.submit(self._apply, index, slot, key, action)

    def _apply(self, index: int, slot: _Slot, key: tuple[int, int], action: np.ndarray) -> None:
        """Step environment ``index`` with the action of its frame ``key`` and publish what follows."""
        if key != (slot.ep, slot.t):  # a reset request overtook it
            self._ignore(index, slot, key)
            return
        frame, reward, terminated, truncated, _ = slot.env.step_checked(action)  # checked on arrival
        status = "terminated" if terminated else "truncated" if truncated else "running"
        with self._lock:
            self.counters["actions_applied"] += 1
            slot.last_applied = key
            slot.t += 1
            slot.steps_total += 1
        done = terminated or truncated
        self._publish_frame(slot, self._frame_message_at(index, slot, frame, status), accepting=not done)
        self._publish_state(index, slot, status, reward)
        if self._clock_pub is not None:
            self._publish_clock(slot)
        if done:
            self._publish_episode(index, slot, status)
            self._start_episode(index, slot)

    def _ignore(self, index: int, slot: _Slot, key: tuple[int, int]) -> None:
        log = self.get_logger()
        what = f"ignored action env={index} ep={key[0]} t={key[1]}"
        with self._lock:
            current = (slot.ep, slot.t)
            # TAKE here (the frame arrived after the action was turned away) is reported as a future frame
            verdict = match_action(key, current, slot.accepting, slot.last_applied)
            duplicate = verdict == DUPLICATE
            kind = "actions_duplicate" if duplicate else "actions_out_of_date"
            self.counters[kind] += 1
            n = self.counters[kind]
        # one call site per kind: rclpy throttles per call site (at most one line per second of each kind)
        if duplicate:
            log.warning(
                f"{what}: the action for this frame was already applied (actions_duplicate={n})",
                throttle_duration_sec=1.0,
            )
        elif verdict == OLDER:
            log.warning(
                f"{what}: the frame is older than the current one ep={current[0]} t={current[1]} "
                f"(actions_out_of_date={n})",
                throttle_duration_sec=1.0,
            )
        else:
            log.warning(
                f"{what}: no such frame yet (current ep={current[0]} t={current[1]}) "
                f"(actions_out_of_date={n})",
                throttle_duration_sec=1.0,
            )

    def _on_reset(self, msg: Int32) -> None:
        n = len(self._slots)
        which = int(msg.data)
        if which != -1 and not (0 <= which < n):
            self.counters["actions_rejected"] += 1
            self.get_logger().error(
                f"rejected reset request {which}: expected an env index 0..{n - 1} or -1 for all; nothing reset"
            )
            return
        self._stepper.submit(self._reset_envs, range(n) if which == -1 else (which,))

    def _reset_envs(self, indices: Sequence[int]) -> None:
        for index in indices:
            slot = self._slots[index]
            with self._lock:
                self.counters["resets_requested"] += 1
                slot.accepting = False
            if slot.env.elapsed_steps > 0:
                self._publish_episode(index, slot, "reset")
            self._start_episode(index, slot)

    def _on_watchdog(self) -> None:
        now = time.monotonic()
        timeout = self.config.action_timeout_s
        subscribers = self._frame_pub.get_subscription_count()
        listening = subscribers >= self.config.frame_subscribers
        if (
            not listening
            and not self._waiting_logged
            and now - self._started > FIRST_FRAME_NOTE_S
            and any(slot.published_at is None for slot in self._slots)
        ):
            self._waiting_logged = True
            self.get_logger().info(
                f"waiting for {self.config.frame_subscribers} subscribers of {self.topics.frame} before the first "
                f"frame ({subscribers} so far; frame_subscribers sets the number)"
            )
        with self._lock:
            for slot in self._slots:
                if slot.published_at is None:  # the first frame, once someone listens
                    if not listening:
                        continue
                elif timeout > 0 and slot.accepting and now - slot.published_at > timeout:
                    self.counters["frames_republished"] += 1
                else:
                    continue
                slot.published_at = now
                self._frame_pub.publish(slot.frame_msg)  # under the lock: never after a newer frame

    def destroy_node(self) -> None:
        self.get_logger().info(f"stopping: {self.summary()}")
        try:
            self._stepper.call(self._close_envs)
        finally:
            self._stepper.stop()
        super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    """``rm_sim [--env ID --num-envs N ...] [--ros-args -p name:=value ...]``: flags set defaults, ROS parameters
    override them."""
    argv = sys.argv[1:] if argv is None else list(argv)
    flags, ros_args = split_ros_args(argv)
    config = parse_args(SimConfig, flags, prog="rm_sim") if flags else None
    return run_node(
        lambda: SimNode(config), ["rm_sim", *ros_args], executor=lambda node: node.config.executor
    )


if __name__ == "__main__":
    sys.exit(main())
