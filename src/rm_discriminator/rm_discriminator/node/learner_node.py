"""LearnerNode: Algorithm 1 (rm_discriminator.core.learner) behind ROS topics.

Subscribes (worker ``w``): ``/rm/w{w}/frame`` (simulator), ``/rm/w{w}/action`` (policy: action, version, log-prob),
``/rm/w{w}/episode`` (true returns, for monitoring only). Publishes: ``/rm/w{w}/policy_weights`` (safetensors +
version, reliable + transient local depth 1: a policy that starts late gets the current weights),
``/rm/w{w}/grant`` (quota top-ups, see below) and
``/rm/w{w}/metrics`` (DiagnosticArray, namespaced keys ``charts/ losses/ disc/ ppo/ reward/``), and reset
requests on ``/rm/w{w}/reset`` for environments whose episode start it has not seen.

Threads: the ROS callbacks only validate messages and hand them to the :class:`RolloutBuffer` (under a lock).
The Algorithm-1 update runs in :meth:`LearnerNode.train`: on the main thread in the ``rm_discriminator``
process (the executor spins on its own thread), on a thread of the node's own where the node is built as a
library; the executor keeps draining the subscriptions meanwhile.
Iteration ``i``: the buffer fills with ``c_max`` transitions made by policy version ``i`` (stale ones are
discarded, see rm_discriminator.core.rollout_buffer), the training loop runs ``Learner.update``, then publishes
version ``i + 1``. When the policy node's per-version quota is spent and a transition went missing for good (a lost
message, a restarted simulator, a reset), the learner publishes a *grant* on ``/rm/w{w}/grant`` after
``regrant_s`` seconds without progress: the number of transitions of the current version each environment still
lacks. The policy tops its quota up by exactly that much, so it makes only the missing steps.

Files in ``run_dir`` (worker 0; worker w > 0 under ``workers/w{w}/``): ``metrics.jsonl`` and ``metrics.csv`` (one
row per iteration), ``tensorboard/``, ``checkpoints/`` (every ``checkpoint_every`` iterations and on
shutdown), ``status.json`` (progress; ``done: true`` when the budget is spent). At start-up the node resumes
from the latest checkpoint in its folder, if any (metrics rows after it are dropped: the run continues from
exactly that state).
"""

from __future__ import annotations

import copy
import csv
import functools
import json
import math
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Int32, UInt8MultiArray, UInt32MultiArray
from torch.utils.tensorboard import SummaryWriter

from rm_discriminator.core import distributed
from rm_discriminator.core.checkpoint import CheckpointError, restore_learner, save_learner
from rm_discriminator.core.learner import Learner
from rm_discriminator.core.rollout_buffer import RolloutBuffer, fill_missing_values
from rm_discriminator.experts.record import default_demos
from rm_discriminator.node.config import LearnerNodeConfig
from rm_msgs_py import qos, run_folder
from rm_msgs_py.config import from_ros_parameters
from rm_msgs_py.convert import (
    diagnostic_to_stats,
    grant_to_msg,
    image_to_frame,
    msg_to_action,
    parse_frame_tag,
    stats_to_diagnostic,
    time_to_ns,
    weights_to_msg,
)
from rm_msgs_py.errors import ConfigError, MessageValidationError
from rm_msgs_py.runtime import (
    exit_on_help,
    request_stop,
    resolve_device,
    run_node,
    set_random_seed,
    stop_requested,
)
from rm_msgs_py.topics import Topics
from rm_policy.attention import AttentionPublisher
from rm_policy.framestack import FrameStack
from rm_policy.overlay import parse_query
from rm_sim.demos import DemoDataset
from rm_sim.demos.errors import DemoError
from rm_sim.specs import get_spec

VALUE_CHUNK = 64
"""Completed transitions per critic pass while a rollout is collected (values_during_collection): small, so that
the pass left when the rollout completes is short."""


# ----------------------------------------------------------------------------------------------------------
# metrics files
# ----------------------------------------------------------------------------------------------------------
class MetricsLog:
    """metrics.jsonl (append, one row per iteration), metrics.csv (rewritten from it), TensorBoard."""

    def __init__(self, folder: Path, keep_until_iteration: int) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.jsonl = folder / run_folder.METRICS_JSONL
        self.csv = folder / run_folder.METRICS_CSV
        self.rows = [
            r
            for r in run_folder.read_jsonl(self.jsonl)
            if r.get("charts/iteration", 0) <= keep_until_iteration
        ]
        run_folder.atomic_write(self.jsonl, "".join(json.dumps(r) + "\n" for r in self.rows))
        self._write_csv()

        step = int(self.rows[-1]["charts/global_step"]) if self.rows else 0
        self.tb = SummaryWriter(
            str(folder / run_folder.TENSORBOARD), purge_step=step + 1 if self.rows else None
        )

    def append(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self._write_csv()
        step = int(row["charts/global_step"])
        for key, value in row.items():
            if isinstance(value, int | float) and not isinstance(value, bool) and "/" in key:
                self.tb.add_scalar(key, value, step)
        self.tb.flush()

    def _write_csv(self) -> None:
        keys: list[str] = []
        for r in self.rows:
            keys.extend(k for k in r if k not in keys)
        tmp = self.csv.with_name(self.csv.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=keys)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.csv)

    def close(self) -> None:
        self.tb.close()


def _check_episode_values(values: dict[str, Any]) -> None:
    """Raise MessageValidationError unless the episode statistics' return is a finite number and its length a
    non-negative integer (when present)."""
    ret = values.get("return")
    if ret is not None and (isinstance(ret, bool | str) or not math.isfinite(ret)):
        raise MessageValidationError(f"episode statistics: return={ret!r}; expected a finite number")
    length = values.get("length", 0)
    if isinstance(length, bool) or not isinstance(length, int) or length < 0:
        raise MessageValidationError(f"episode statistics: length={length!r}; expected an integer >= 0")


# ----------------------------------------------------------------------------------------------------------
# the node
# ----------------------------------------------------------------------------------------------------------
class LearnerNode(Node):
    """ROS 2 node running Algorithm 1 on the transitions of one simulator/policy worker."""

    def __init__(
        self, config: LearnerNodeConfig | None = None, train_in_thread: bool = True, **node_kwargs
    ) -> None:
        """``train_in_thread``: run :meth:`train` on a thread of the node's own (False: the caller runs it, as
        :func:`main` does on the main thread)."""
        super().__init__("rm_learner", **node_kwargs)

        self.config = cfg = config if config is not None else from_ros_parameters(self, LearnerNodeConfig)
        self.topics = t = Topics(cfg.worker)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self._training = False
        self._ready_to_learn = False
        self._ready_at: float | None = None
        """When the rollout being collected became complete (None until it is)."""
        self._pending: dict[str, float] | None = None
        """The last update's metrics while its critic steps run on the learner's critic thread."""
        self.returns: deque[float] = deque(maxlen=10)
        self.lengths: deque[int] = deque(maxlen=10)
        self.episodes_seen = 0
        self.bad_messages = 0
        # subscriptions first: frames that arrive while the networks are built wait in the reader queues
        self.create_subscription(Image, t.frame, self._on_frame, qos.LOCKSTEP)
        self.create_subscription(JointState, t.action, self._on_action, qos.LOCKSTEP)
        self.create_subscription(DiagnosticArray, t.episode, self._on_episode, qos.MONITOR)
        self._weights_pub = self.create_publisher(UInt8MultiArray, t.policy_weights, qos.LATCHED)
        self._grant_pub = self.create_publisher(UInt32MultiArray, t.grant, qos.BY_STREAM["grant"])
        self.grants_sent = 0
        self._metrics_pub = self.create_publisher(DiagnosticArray, t.metrics, qos.MONITOR)
        self._reset_pub = self.create_publisher(Int32, t.reset, qos.MONITOR)

        self._build()
        self._attention = self._build_attention() if cfg.attention_hz > 0 else None
        self.publish_weights()
        self._thread: threading.Thread | None = None
        if train_in_thread:
            self._thread = threading.Thread(target=self.train, name="learner-training", daemon=True)
            self._thread.start()
        self.create_timer(1.0, self._on_timer)
        if self._attention is not None:
            self.create_timer(1.0 / cfg.attention_hz, self._on_attention_timer)
        self.get_logger().info(
            f"learner {cfg.variant} k={cfg.k} c_max={cfg.c_max} on {self.learner.device}: version {self.version}, "
            f"step {self.global_step}/{cfg.steps}"
        )

    # ------------------------------------------------------------------ construction
    def _build(self) -> None:

        cfg = self.config
        set_random_seed(cfg.seed)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        spec = get_spec(cfg.env_id)
        self.action_dim = spec.action_dim
        device = resolve_device(cfg.device)
        self.group = distributed.init_learners(
            cfg.worker, cfg.world_size, device=device, timeout_s=cfg.collective_timeout_s
        )
        self.learner = Learner(cfg.algo, self.action_dim, ppo=cfg.ppo, group=self.group)
        # the demonstrations are read by the training loop, while the first rollout is collected with the
        # weights published below (read here, they would hold back its start by a second or more)
        self.demos: DemoDataset | None = None
        self.version = 0
        self.global_step = 0
        self.started = time.monotonic()
        self.last_checkpoint_iteration = -1
        out = cfg.out_dir
        self.checkpoint_dir = out / run_folder.CHECKPOINTS if out else None
        resumed = self._resume()
        self.metrics_log = MetricsLog(out, self.learner.iteration) if out else None
        self.buffer = RolloutBuffer(
            cfg.num_envs, cfg.k, (cfg.colors, cfg.size, cfg.size), self.action_dim, cfg.steps_per_env
        )
        self.buffer.set_version(self.version)
        self._mark_progress()
        self._last_grant = self._weights_at = time.monotonic()
        self._stall_seen = False
        self._reset_sent: dict[int, float] = {}
        self._steps_at_start = self.global_step
        if resumed:
            self.get_logger().info(
                f"resumed from {resumed} at iteration {self.version}, step {self.global_step}"
            )

    def _build_attention(self) -> dict[str, Any]:
        """Copies of the value and reward networks (refreshed after each update, so that drawing a map never
        touches the networks being trained) with their attention publishers, and env 0's own frame stack."""

        cfg = self.config
        query = parse_query(cfg.attention_query, cfg.size)
        nets = {}
        for net, module in (("value", self.learner.critic), ("reward", self.learner.disc)):
            if module is None:
                continue
            snapshot = copy.deepcopy(module).eval()
            pub = AttentionPublisher(self, cfg.worker, net, snapshot, cfg.attention_hz, query, cfg.colors,
                                     cfg.attention_scale)  # fmt: skip
            if pub.blocks:
                nets[net] = (module, snapshot, pub)
        return {
            "nets": nets,
            "lock": threading.Lock(),
            "stack": FrameStack(1, cfg.k, (cfg.colors, cfg.size, cfg.size)),
            "last": None,  # (stamp_ns, tag text) of env 0's latest stacked frame
        }

    def _refresh_attention(self) -> None:
        """After an update: the copies take the new weights (training thread)."""
        att = self._attention
        with att["lock"]:
            for module, snapshot, _pub in att["nets"].values():
                snapshot.load_state_dict(module.state_dict())

    def _on_attention_timer(self) -> None:
        """Draw and publish the value/reward maps on env 0's latest stacked state (one sample: a few ms)."""

        att = self._attention
        with att["lock"]:
            if att["last"] is None or not att["nets"]:
                return
            stack = att["stack"].stacks([0])  # (1, C*k, H, W)
            stamp_ns, frame_id = att["last"]
            x = self.learner.to_device(stack)
            for _module, snapshot, pub in att["nets"].values():
                if not pub.has_viewer():  # the timer sets the rate; nothing is drawn for nobody
                    continue
                with torch.no_grad(), pub.capture() as inputs:
                    snapshot(x)
                pub.publish(inputs, stack[0], 0, stamp_ns, frame_id)

    def _load_demos(self) -> DemoDataset:
        """The expert's stacked states (a DemoError for an unusable folder or configuration)."""
        cfg = self.config
        path = (
            default_demos(cfg.env_id, cfg.colors) if cfg.demos == "default" else Path(cfg.demos).expanduser()
        )
        self.demo_path = path
        rate = cfg.demo_rate_mismatch if cfg.demo_rate_mismatch not in (0.0, 1.0) else None
        return DemoDataset(
            path,
            cfg.k,
            cfg.num_demos,
            colors=cfg.colors,
            frame_offset=cfg.demo_frame_offset,
            rate_mismatch=rate,
        )

    # ------------------------------------------------------------------ checkpoints
    def _resume(self) -> str | None:

        if self.checkpoint_dir is None:
            return None

        # learners must resume from the same iteration: the latest one every learner has a checkpoint of (a Ctrl-C
        # can stop one learner an iteration after another; on several hosts their folders are on different disks)
        iteration = distributed.common_iteration(run_folder.checkpoint_iterations(self.checkpoint_dir))
        path = run_folder.checkpoint_path(self.checkpoint_dir, iteration) if iteration is not None else None
        if path is None:
            return None
        extra = restore_learner(path, self.learner)
        self.version = int(extra.get("version", self.learner.iteration))
        self.global_step = int(extra.get("global_step", self.learner.env_steps * self.config.world_size))
        self.last_checkpoint_iteration = self.learner.iteration
        return str(path)

    def save_checkpoint(self) -> Path | None:
        """Checkpoint the learner's state (atomic write; rm_discriminator.core.checkpoint), keep the last 3."""

        if self.checkpoint_dir is None or self.learner.iteration == self.last_checkpoint_iteration:
            return None
        self.learner.finish_update()  # a checkpoint holds whole iterations
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        extra = {"version": self.version, "global_step": self.global_step, "env_id": self.config.env_id}
        path = save_learner(
            run_folder.checkpoint_path(self.checkpoint_dir, self.learner.iteration), self.learner, extra=extra
        )
        self.last_checkpoint_iteration = self.learner.iteration
        run_folder.prune_checkpoints(self.checkpoint_dir)
        self._write_status(done=self.global_step >= self.config.steps)
        return path

    def _write_status(self, done: bool) -> None:
        out = self.config.out_dir
        if out is None:
            return
        status = {
            "done": bool(done),
            "global_step": self.global_step,
            "iteration": self.learner.iteration,
            "version": self.version,
            "checkpoint_iteration": self.last_checkpoint_iteration,
            "time": time.time(),
        }
        run_folder.atomic_write(out / run_folder.STATUS, json.dumps(status, indent=1))

    # ------------------------------------------------------------------ publishing
    def publish_weights(self) -> None:

        msg = weights_to_msg(self.learner.policy_state_dict(), self.version, {"variant": self.config.variant})
        self._weights_pub.publish(msg)
        self._last_grant = self._weights_at = time.monotonic()

    def publish_grant(self, missing: list[int]) -> None:
        """Grant the policy ``missing[e]`` more steps of the current version for environment e."""

        self._grant_pub.publish(grant_to_msg(self.version, missing))
        self.grants_sent += 1
        self._last_grant = time.monotonic()

    def _publish_metrics(self, name: str, values: dict[str, Any]) -> None:

        self._metrics_pub.publish(
            stats_to_diagnostic(
                name, values, self.get_clock().now().nanoseconds, f"learner-w{self.config.worker}"
            )
        )

    # ------------------------------------------------------------------ callbacks (no heavy work)
    def _on_frame(self, msg) -> None:

        cfg = self.config
        try:
            tag = parse_frame_tag(msg.header.frame_id)
            if not 0 <= tag.env < cfg.num_envs:
                raise MessageValidationError(f"frame for env {tag.env}: expected 0 <= env < {cfg.num_envs}")
            frame = image_to_frame(msg, colors=cfg.colors, size=cfg.size)
        except MessageValidationError as exc:
            self._reject("frame", exc)
            return
        with self._wake:
            before = self.buffer.ready_counts()
            self.buffer.add_frame(tag.env, tag.ep, tag.t, tag.status, frame)
            self._after_input(before)
        if self._attention is not None and tag.env == 0:
            with self._attention["lock"]:
                self._attention["stack"].observe(0, frame, tag.t)
                self._attention["last"] = (time_to_ns(msg.header.stamp), msg.header.frame_id)

    def _on_action(self, msg) -> None:

        try:
            tag, action = msg_to_action(msg, self.action_dim)
            if not 0 <= tag.env < self.config.num_envs:
                raise MessageValidationError(
                    f"action for env {tag.env}: expected 0 <= env < {self.config.num_envs}"
                )
        except MessageValidationError as exc:
            self._reject("action", exc)
            return
        with self._wake:
            before = self.buffer.ready_counts()
            self.buffer.add_action(tag.env, tag.ep, tag.t, tag.version, tag.log_prob, action)
            self._after_input(before)

    def _reject(self, what: str, exc: MessageValidationError) -> None:
        self.bad_messages += 1
        self.get_logger().warning(f"rejected {what} ({self.bad_messages} bad messages so far): {exc}")

    def _mark_progress(self) -> None:
        """A transition completed (or an update ended): the stall clock and the frame count restart."""
        self._last_progress = time.monotonic()
        self._frames_at_progress = self.buffer.frames_received

    def _after_input(self, before: list[int]) -> None:
        if self.buffer.ready_counts() != before:
            self._mark_progress()
        if self.buffer.ready:
            if self._ready_at is None:
                self._ready_at = time.monotonic()
            self._wake.notify_all()

    def _on_episode(self, msg) -> None:

        try:
            _name, values = diagnostic_to_stats(msg)
            _check_episode_values(values)
        except MessageValidationError as exc:
            self._reject("episode statistics", exc)
            return
        if values.get("ended_by") == "reset":
            return  # cut short by a reset request: not a return of the policy
        if "return" in values:
            self.returns.append(float(values["return"]))
            self.lengths.append(int(values.get("length", 0)))
            self.episodes_seen += 1

    def _on_timer(self) -> None:

        now = time.monotonic()
        with self._lock:
            training = self._training
            unsynced = self.buffer.unsynced_envs()
            # a stall: frames keep coming (the simulator republishes one it got no action for) and no
            # transition completes; before any frame arrives the simulator or the policy is still starting.
            # Before the first action of this version the policy is starting or loading the weights with its
            # quota unspent, and a grant could add to actions still on their way; a learner restarted after the
            # policy spent that quota receives none, and grants after three periods
            served = self.buffer.actions_of_version > 0 or now - self._weights_at > 3 * self.config.regrant_s
            stalled = (
                not training
                and not self.buffer.ready
                and now - self._last_progress > self.config.regrant_s
                and self.buffer.frames_received > self._frames_at_progress
                and served
            )
            counts = self.buffer.ready_counts()
            missing = self.buffer.missing_counts()
        # a stall seen on two ticks in a row: after a pause of this process the timer runs before the
        # subscriptions have delivered what arrived meanwhile
        stalled, self._stall_seen = stalled and self._stall_seen, stalled
        # environments whose episode start this learner did not see: ask the simulator to restart them
        for e in unsynced:
            if now - self._reset_sent.get(e, 0.0) > 3.0:
                self.get_logger().info(
                    f"environment {e}: this learner did not see its episode start; asking the simulator to "
                    "restart it (its transitions until then are not used)"
                )
                self._reset_pub.publish(Int32(data=e))
                self._reset_sent[e] = now
        if stalled and now - self._last_grant > self.config.regrant_s and any(missing):
            self.get_logger().info(
                f"no new transition for {self.config.regrant_s:g} s ({sum(counts)}/{self.config.c_max} collected): "
                f"granting the policy the {sum(missing)} missing step(s) of v={self.version} (per env {missing})"
            )
            self.publish_grant(missing)
            self._mark_progress()
        self._publish_metrics("progress", self._chart_values())

    def _chart_values(self) -> dict[str, Any]:
        elapsed = max(time.monotonic() - self.started, 1e-9)
        values: dict[str, Any] = {
            "charts/global_step": self.global_step,
            "charts/iteration": self.learner.iteration,
            "charts/policy_version": self.version,
            "charts/steps_per_s": (self.global_step - self._steps_at_start) / elapsed,
            "charts/episodes": self.episodes_seen,
            "charts/stale_transitions": self.buffer.counters["stale"],
            "charts/quota_grants": self.grants_sent,
            "charts/duplicate_actions": self.buffer.counters["duplicate_actions"],
            "charts/unsynced_frames": self.buffer.counters["unsynced"],
            "charts/bad_messages": self.bad_messages,
        }
        if self.returns:
            values["charts/episode_return"] = float(np.mean(self.returns))
            values["charts/episode_length"] = float(np.mean(self.lengths))
        if self._last_metrics:
            for key in ("disc/accuracy", "disc/accuracy_expert", "disc/accuracy_agent"):
                if key in self._last_metrics:
                    values[key] = self._last_metrics[key]
        return values

    _last_metrics: dict[str, float] = {}

    # ------------------------------------------------------------------ training thread
    def train(self) -> None:
        """The training loop: V(s_t) chunks while a rollout is collected, then its update, until the budget is
        spent or a stop is asked for (:meth:`shutdown`, or SIGINT / SIGTERM through run_node)."""

        cfg = self.config
        if self.demos is None:
            self.demos = self._load_demos()
            self.get_logger().info(f"demos {self.demo_path} ({len(self.demos)} stacked states)")
        chunk = VALUE_CHUNK if cfg.values_during_collection else 0
        # the critic's steps on their own thread (a single learner: several exchange gradients in a collective)
        critic_thread = cfg.critic_during_collection and cfg.critic_thread and cfg.world_size == 1
        while True:
            with self._wake:
                if self._stop or stop_requested():
                    break
                critic_running = self.learner.critic_running
                # V(s_t) needs the critic of this rollout's update: not before its steps are done
                refs, stacks = self.buffer.unvalued(chunk) if chunk and not critic_running else ([], None)
                # a chunk of V(s_t) is worth a critic pass once it is full, or when it completes the rollout
                valuing = bool(refs) and (len(refs) == chunk or self.buffer.ready)
                ending = self._pending is not None and not critic_running
                if not (valuing or ending):
                    # a complete rollout goes to the next update beside the critic's steps, unless the iteration
                    # they belong to must be checkpointed first (a checkpoint holds whole iterations)
                    if not self.buffer.ready or (self._pending is not None and self._checkpoint_due()):
                        self._wake.wait(0.2)
                        continue
                    rollout = self.buffer.pop_rollout(partial_values=True)
                    self._training = True
                    rollout_times = self._rollout_times()
            if ending:
                self._end_pending()
                continue
            if valuing:
                values = self.learner.values(self.learner.to_device(stacks))  # outside the lock: frames go on
                with self._wake:
                    self.buffer.set_values(refs, values.cpu().numpy())
                continue
            wait = None
            if self._pending is not None:  # the critic's steps still run: they end inside the update
                wait = functools.partial(self._values_after_critic, rollout)
            try:
                metrics = self.learner.update(
                    rollout, self.demos, defer_critic=cfg.critic_during_collection, wait_for_values=wait
                )
            except Exception as exc:  # a broken update must not leave a silently idle learner
                self._update_failed(exc)
            metrics.update(rollout_times)
            with self._wake:
                self.version = self.learner.iteration
                self.global_step = self.learner.env_steps * cfg.world_size
                self.buffer.set_version(self.version)
                done = self.global_step >= cfg.steps
                self._training = done  # after the last update no rollout is awaited: no stall to look for
                self._mark_progress()
            if done:  # no rollout follows: the critic's steps take every core, then the final weights go out
                metrics.update(self._finish_critic(threads=None))
                self.publish_weights()
                self._end_iteration(metrics)
                self.get_logger().info(f"budget of {cfg.steps} steps spent: stopping")
                with self._wake:
                    self._stop = True
                # run_node's spin loop stops and shuts down; shutting the context down from this thread instead
                # races with the executor building its wait set (RCLError, exit status 1: a needless restart)
                request_stop()
                return
            self.publish_weights()  # the next rollout starts now
            if critic_thread:
                self._pending = metrics
                self.learner.start_critic().add_done_callback(self._wake_training)
            else:
                # the critic's steps while that rollout is collected, on one core (the policy and simulator use
                # the other)
                metrics.update(self._finish_critic(threads=1 if cfg.critic_during_collection else None))
                self._end_iteration(metrics)
        # stopped while the critic's steps ran: their iteration is recorded whole
        if self._pending is not None:
            self._end_pending()

    def _wake_training(self, _future=None) -> None:
        with self._wake:
            self._wake.notify_all()

    def _checkpoint_due(self) -> bool:
        return self.learner.iteration % self.config.checkpoint_every == 0

    def _rollout_times(self) -> dict[str, float]:
        """``time/collect_s`` (weights published -> the rollout's last transition) and ``time/rollout_wait_s``
        (how long the complete rollout waited for the training loop), for the rollout just taken."""
        now = time.monotonic()
        ready = self._ready_at if self._ready_at is not None else now
        self._ready_at = None
        return {"time/collect_s": ready - self._weights_at, "time/rollout_wait_s": now - ready}

    def _finish_critic(self, threads: int | None = None) -> dict[str, float]:
        try:
            return self.learner.finish_update(threads=threads)
        except Exception as exc:
            self._update_failed(exc)

    def _values_after_critic(self, rollout) -> np.ndarray | None:
        """``wait_for_values`` of an update that started beside the critic's steps: wait for them, record their
        iteration, and give V(s_t) of ``rollout`` with the missing ones computed as the collection would have."""
        self._end_pending()
        if not self.config.values_during_collection:
            return None  # the update computes them all
        known = rollout.values if rollout.values is not None else np.full(rollout.log_probs.shape, np.nan)
        return fill_missing_values(
            known,
            rollout.obs,
            lambda stacks: self.learner.values(self.learner.to_device(stacks)).cpu().numpy(),
            VALUE_CHUNK,
        )

    def _end_pending(self) -> None:
        """Wait for the critic's steps on the critic thread, and end their iteration."""
        metrics = self._pending
        assert metrics is not None
        metrics.update(self._finish_critic())
        self._end_iteration(metrics)

    def _end_iteration(self, metrics: dict[str, float]) -> None:
        """An iteration is whole (its critic steps done): its metrics row, and its checkpoint when due."""
        self._pending = None
        metrics = distributed.mean_metrics(metrics)
        if self._attention is not None:
            self._refresh_attention()
        metrics.pop("charts/env_reward_mean", None)  # true rewards are not sent to the learner: always 0
        self._last_metrics = dict(metrics)
        row = {**metrics, **self._chart_values(), "charts/wall_time_s": time.time()}
        self._publish_metrics("learner", row)
        if self.metrics_log is not None:  # each worker in its own folder
            self.metrics_log.append(row)
        if self._checkpoint_due() or self.global_step >= self.config.steps:
            self.save_checkpoint()
        else:
            self._write_status(done=False)

    def _update_failed(self, exc: Exception) -> NoReturn:
        self.get_logger().fatal(f"learner update failed: {type(exc).__name__}: {exc}")
        self._training = False
        os._exit(1)  # the supervisor restarts the learner from its last checkpoint

    def shutdown(self) -> None:
        """Stop training (the update in progress completes), write the final checkpoint, close the files."""
        with self._wake:
            self._stop = True
            self._wake.notify_all()
        if self._thread is not None and threading.current_thread() is not self._thread:
            self._thread.join(timeout=600)
        try:
            if self.demos is not None:  # else the training loop never started (or its demonstrations failed)
                self.save_checkpoint()
        finally:
            if self.metrics_log is not None:
                self.metrics_log.close()
            distributed.shutdown_learners()


def main(args=None) -> int:
    """Console script ``rm_discriminator`` / ``python -m rm_discriminator``: run the learner node (``--help``: its
    ROS parameters)."""
    exit_on_help(LearnerNodeConfig, args, "rm_discriminator")
    # an unusable demo or checkpoint fails every start the same way: exit as for a configuration error
    # the updates run on the main thread, the thread whose OpenMP team PyTorch made while the node was built
    return run_node(
        functools.partial(LearnerNode, train_in_thread=False),
        args,
        executor=lambda node: node.config.executor,
        on_shutdown=lambda node: node.shutdown(),
        config_errors=(ConfigError, DemoError, CheckpointError),
        main_loop=lambda node: node.train(),
    )


if __name__ == "__main__":
    raise SystemExit(main())
