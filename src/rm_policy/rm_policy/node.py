"""PolicyNode: stacks k frames per environment and answers every frame with an action of the current policy.

Data flow (one worker ``w``, topics of rm_msgs_py.topics):

- ``/rm/w{w}/frame`` (from the simulator): one frame per environment per step, tagged ``env ep t status``.
  ``t == 0`` starts an episode: that environment's stack is reset (padded with the first frame, see
  rm_policy.framestack); a frame whose status is ``terminated``/``truncated`` ends it and gets no action.
  A frame that repeats the last one of its environment (the simulator republishes after an action timeout)
  is not stacked twice: the action already sent for it is sent again, unchanged. A frame of an episode whose
  start this node did not see (it was restarted mid-episode) is not answered: the node requests a reset of that
  environment on ``/rm/w{w}/reset`` instead, so that no action is computed from an incomplete stack.
- ``/rm/w{w}/action`` (to the simulator and the learner): ``effort`` = the action, tag
  ``env ep t v logp``: the frame it answers, the policy version that produced it and ``log pi(a|s)``.
  Frames travel once (simulator -> policy and learner); the learner rebuilds the same stacks from them.
- ``/rm/w{w}/policy_weights`` (from the learner, latched): safetensors bytes + version. A new version is
  loaded between two batches only, never during one, and every action carries the version that made it.

Inference runs in its own thread over all frames that are waiting (a batch over environments); callbacks
only queue messages, so the subscriptions always drain.

Steps per version (``steps_per_version``): Algorithm 1 collects c_max transitions with the current policy, then
updates. With ``steps_per_version = c_max`` the policy answers ``c_max / num_envs`` frames per environment
with each version and then waits for the next weights; the simulator waits with it (it steps only on actions),
so the two cores go to the learner while it trains instead of producing transitions it would discard as stale.
``0`` = no limit (evaluation, or asynchronous training). Every new weights message starts a fresh quota. When a
transition of the current version went missing on its way to the learner, the learner sends a grant on
``/rm/w{w}/grant`` (version, steps still missing per environment): the quota of that version is raised to the
actions already sent plus the missing ones (never lowered, never reset), so only the missing steps are made. A
grant for another version than the one loaded is ignored.
"""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import torch
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Int32, UInt8MultiArray, UInt32MultiArray

from rm_msgs_py import qos
from rm_msgs_py.config import from_ros_parameters
from rm_msgs_py.convert import (
    ActionTag,
    action_to_msg,
    image_to_frame,
    msg_to_grant,
    msg_to_weights,
    parse_frame_tag,
    time_to_ns,
)
from rm_msgs_py.errors import MessageValidationError
from rm_msgs_py.runtime import exit_on_help, resolve_device, run_node, set_random_seed
from rm_msgs_py.topics import Topics
from rm_policy.agent import Agent
from rm_policy.attention import AttentionPublisher
from rm_policy.config import PolicyNodeConfig
from rm_policy.framestack import FrameStack
from rm_policy.overlay import parse_query
from rm_sim.specs import get_spec


class PolicyNode(Node):
    """ROS 2 node serving the policy; see the module docstring for the protocol."""

    def __init__(self, config: PolicyNodeConfig | None = None, **node_kwargs) -> None:
        super().__init__("rm_policy", **node_kwargs)

        self.config = cfg = config if config is not None else from_ros_parameters(self, PolicyNodeConfig)
        set_random_seed(cfg.seed)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        spec = get_spec(cfg.env_id)
        self.action_names = tuple(spec.actuator_names)
        self.topics = Topics(cfg.worker)
        self.agent = Agent(
            cfg.variant, cfg.in_channels, spec.action_dim, resolve_device(cfg.device), cfg.seed,
            num_envs=cfg.num_envs, noise_correlation=cfg.noise_correlation,
        )  # fmt: skip
        self.stacks = FrameStack(cfg.num_envs, cfg.k, (cfg.colors, cfg.size, cfg.size))

        self._lock = threading.Condition()
        self._queue: list[tuple[object, object]] = []  # (FrameTag, Image) received, not processed yet
        self._new_weights: tuple[int, dict] | None = None
        self._new_grant: tuple[int, list[int]] | None = None
        self._stop = False
        # per env, touched only by the inference thread:
        self._last_key: list[tuple[int, int, int] | None] = [None] * cfg.num_envs  # last frame stacked
        self._waiting: dict[int, tuple[object, int]] = {}  # env -> (tag, stamp_ns) stacked, not answered yet
        self._answers: dict[int, JointState] = {}  # env -> last action sent (for republished frames)
        self._acted = np.zeros(cfg.num_envs, dtype=np.int64)  # actions sent with the current version
        self._quota = np.full(cfg.num_envs, cfg.steps_per_env, dtype=np.int64)  # allowed with it (if limited)
        self.counters = {
            "frames": 0,
            "actions": 0,
            "batches": 0,
            "repeats": 0,
            "bad": 0,
            "swaps": 0,
            "resets_asked": 0,
            "grants": 0,
            "repeated_weights": 0,
        }

        self._action_pub = self.create_publisher(JointState, self.topics.action, qos.LOCKSTEP)
        self._reset_pub = self.create_publisher(Int32, self.topics.reset, qos.MONITOR)
        self._episode: list[int | None] = [None] * cfg.num_envs  # episode whose start this node stacked
        self._reset_asked: list[float] = [0.0] * cfg.num_envs
        self.create_subscription(Image, self.topics.frame, self._on_frame, qos.LOCKSTEP)
        self.create_subscription(UInt8MultiArray, self.topics.policy_weights, self._on_weights, qos.LATCHED)
        self.create_subscription(UInt32MultiArray, self.topics.grant, self._on_grant, qos.BY_STREAM["grant"])
        self._attention = None
        if cfg.attention_hz > 0:
            self._attention = AttentionPublisher(
                self, cfg.worker, "policy", self.agent.actor, cfg.attention_hz,
                parse_query(cfg.attention_query, cfg.size), cfg.colors, cfg.attention_scale,
            )  # fmt: skip
        self._thread = threading.Thread(target=self._loop, name="policy-inference", daemon=True)
        self._thread.start()
        self.get_logger().info(
            f"policy {cfg.variant} k={cfg.k} colors={cfg.colors} envs={cfg.num_envs} on {self.agent.device}: "
            f"{self.topics.frame} -> {self.topics.action}, weights from {self.topics.policy_weights}"
        )

    # ------------------------------------------------------------------ callbacks: queue only
    def _on_frame(self, msg) -> None:

        try:
            tag = parse_frame_tag(msg.header.frame_id)
            if not 0 <= tag.env < self.config.num_envs:
                raise MessageValidationError(
                    f"frame for env {tag.env}: expected 0 <= env < num_envs={self.config.num_envs}"
                )
        except MessageValidationError as exc:
            self.counters["bad"] += 1
            self.get_logger().warning(f"rejected frame: {exc}")
            return
        with self._lock:
            self._queue.append((tag, msg))
            self._lock.notify_all()

    def _on_weights(self, msg) -> None:

        try:
            version, state_dict, _meta = msg_to_weights(msg)
        except MessageValidationError as exc:
            self.counters["bad"] += 1
            self.get_logger().error(f"rejected policy weights: {exc}")
            return
        with self._lock:
            self._new_weights = (version, state_dict)
            self._lock.notify_all()

    def _on_grant(self, msg) -> None:

        try:
            grant = msg_to_grant(msg, self.config.num_envs)
        except MessageValidationError as exc:
            self.counters["bad"] += 1
            self.get_logger().error(f"rejected grant: {exc}")
            return
        with self._lock:
            self._new_grant = grant
            self._lock.notify_all()

    # ------------------------------------------------------------------ inference thread
    def _loop(self) -> None:
        wait_s = self.config.batch_wait_ms / 1000.0
        while True:
            with self._lock:
                while (
                    not self._stop
                    and not self._queue
                    and self._new_weights is None
                    and self._new_grant is None
                ):
                    self._lock.wait(0.5)
                if self._stop:
                    return
                # give the other environments' frames a moment to arrive: one batch for all of them
                # (environments stacked but not answered yet send no new frame)
                expected = self.config.num_envs - len(self._waiting)
                deadline = time.monotonic() + wait_s
                while (
                    self._queue
                    and len({tag.env for tag, _ in self._queue}) < expected
                    and not self._stop
                    and time.monotonic() < deadline
                ):
                    self._lock.wait(max(0.0, deadline - time.monotonic()))
                weights, self._new_weights = self._new_weights, None
                grant, self._new_grant = self._new_grant, None
                batch, self._queue = self._queue, []
            try:
                if weights is not None:  # between batches only
                    self._swap(*weights)
                if grant is not None:  # after the weights it may belong to
                    self._top_up(*grant)
                for tag, msg in batch:  # arrival order: an env's frames are stacked in sequence
                    self._stack(tag, msg)
                self._answer()
            except Exception as exc:  # noqa: BLE001 - the node keeps serving; the error is logged
                self.get_logger().error(f"policy inference failed: {type(exc).__name__}: {exc}")

    def _swap(self, version: int, state_dict: dict) -> None:
        if self.agent.has_weights and version == self.agent.version:
            # the same version again (a latched sample delivered twice, a restarted learner): its quota stands;
            # only a grant adds to it
            self.counters["repeated_weights"] += 1
            return
        try:
            self.agent.load(state_dict, version)
        except MessageValidationError as exc:
            self.counters["bad"] += 1
            self.get_logger().error(str(exc))
            return
        self._acted[:] = 0
        self._quota[:] = self.config.steps_per_env
        self.counters["swaps"] += 1
        self.get_logger().info(f"loaded policy weights v={version}")

    def _top_up(self, version: int, missing: list[int]) -> None:
        """A grant: ``missing[e]`` more actions of ``version`` for env e, on top of those already sent."""
        if not self.config.steps_per_env:
            return  # no quota to raise
        if not self.agent.has_weights or version != self.agent.version:
            self.get_logger().info(
                f"ignored grant for v={version}: serving v={self.agent.version if self.agent.has_weights else None}"
            )
            return
        # never below the quota already granted: a grant sent while actions were still on their way would lower it
        self._quota[:] = np.maximum(self._quota, self._acted + np.asarray(missing, dtype=np.int64))
        self.counters["grants"] += 1
        self.get_logger().info(
            f"grant v={version}: {sum(missing)} more step(s) (per env {list(missing)}, sent {self._acted.tolist()})"
        )

    def _stack(self, tag, msg) -> None:

        e = tag.env
        if tag.key == self._last_key[e]:
            self.counters["repeats"] += 1
            answer = self._answers.get(e)
            if answer is not None and answer.header.frame_id.startswith(f"env={e} ep={tag.ep} t={tag.t} "):
                self._action_pub.publish(answer)  # the simulator did not get it: the same action again
            elif not tag.done and tag.t > 0 and self._episode[e] != tag.ep:
                self._ask_reset(e)  # the reset request may have been lost (e.g. sent before discovery)
            return
        try:
            frame = image_to_frame(msg, colors=self.config.colors, size=self.config.size)
        except MessageValidationError as exc:
            self.counters["bad"] += 1
            self.get_logger().warning(f"rejected frame {tag.encode()}: {exc}")
            return
        self.counters["frames"] += 1
        self._last_key[e] = tag.key
        self._answers.pop(e, None)
        self._waiting.pop(e, None)
        if tag.done:
            return  # an episode's last frame takes no action; t=0 of the next one follows
        if tag.t == 0:
            self._episode[e] = tag.ep
            self.agent.start_episode(e)
        elif self._episode[e] != tag.ep:
            # joined mid-episode (this node restarted): no faithful stack; ask the simulator for a new episode
            self._ask_reset(e)
            return
        self.stacks.observe(e, frame, tag.t)
        self._waiting[e] = (tag, time_to_ns(msg.header.stamp))

    def _ask_reset(self, env: int) -> None:

        now = time.monotonic()
        if now - self._reset_asked[env] > 2.0:
            self._reset_asked[env] = now
            self.counters["resets_asked"] += 1
            self._reset_pub.publish(Int32(data=env))
            self.get_logger().info(f"env {env}: episode start not seen (joined mid-episode): reset requested")

    def _answer(self) -> None:

        cfg = self.config
        if not self._waiting or (cfg.wait_for_weights and not self.agent.has_weights):
            return
        envs = sorted(e for e in self._waiting if not cfg.steps_per_env or self._acted[e] < self._quota[e])
        if not envs:
            return
        stacks = self.stacks.stacks(envs)  # (B, C*k, H, W)
        tap = self._attention if self._attention is not None and self._attention.due() else None
        with tap.capture() if tap is not None else contextlib.nullcontext() as block_inputs:
            actions, logps = self.agent.act(stacks, deterministic=cfg.deterministic, envs=envs)
        version = self.agent.version
        for i, e in enumerate(envs):
            tag, stamp_ns = self._waiting.pop(e)
            atag = ActionTag(env=e, ep=tag.ep, t=tag.t, version=version, log_prob=float(logps[i]))
            msg = action_to_msg(actions[i], atag, stamp_ns, self.action_names)
            self._action_pub.publish(msg)
            self._answers[e] = msg
            self._acted[e] += 1
        self.counters["actions"] += len(envs)
        self.counters["batches"] += 1
        if tap is not None:  # after the actions went out: the map of the batch's first env
            tag = self._answers[envs[0]]
            tap.publish(block_inputs, stacks[0], 0, time_to_ns(tag.header.stamp), tag.header.frame_id)

    def stop(self) -> None:
        """Stop the inference thread (called on shutdown)."""
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        self._thread.join(timeout=5.0)


def main(args=None) -> int:
    """Console script ``rm_policy`` / ``python -m rm_policy``: run the node until SIGINT/SIGTERM (``--help``: its
    ROS parameters)."""
    exit_on_help(PolicyNodeConfig, args, "rm_policy")
    return run_node(
        PolicyNode, args, executor=lambda node: node.config.executor, on_shutdown=lambda node: node.stop()
    )


if __name__ == "__main__":
    raise SystemExit(main())
