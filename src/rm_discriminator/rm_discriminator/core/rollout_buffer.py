"""Assembles on-policy transitions from the frame and action streams into :class:`~rm_discriminator.core.learner.Rollout`s.

Inputs (from the learner node's callbacks, in any interleaving of the two topics):

- frames ``(env, ep, t, status)`` from the simulator; ``t == 0`` starts an episode;
- actions ``(env, ep, t, version, log pi(a|s))`` from the policy, each answering the frame ``(env, ep, t)``.

A transition ``(s^k_t, a_t, log pi, s^k_{t+1}, terminated, truncated)`` of environment e is complete when the
frame ``t``, its action and the frame ``t + 1`` of the same episode have all arrived; the status of frame
``t + 1`` gives the episode flags. Nothing relies on the order in which the two topics are delivered: they come
from two publishers (simulator, policy), and DDS orders the samples of one publisher only. An action may arrive
long after the frames that follow it (a sample repaired by the reliable protocol holds back the later samples
of its publisher): the stacks of recent steps are kept, across episode ends, for a window of
``late_window`` frames per environment, so a late action still completes its transition. An action that
repeats one already used (the policy answers a republished frame again) is counted in ``duplicate_actions``
and never makes a second transition.

Frames are stored once, in a ring buffer; a stacked state is k indices into it (oldest first, padded with the
episode's first frame at an episode start, exactly as rm_policy.framestack does for the policy). The Rollout
arrays are gathered from the ring only when a rollout is handed to the learner.

Stale transitions: a transition is kept only if its action was made by the learner's *current* policy version
(``version == current_version``). Older ones (made before the latest weights reached the policy, or before a
learner restart) are discarded and counted, never importance-corrected: PPO's ratio is computed against the
behaviour policy's log-probability, so slightly-off-policy data would be valid for the clipped objective, but
Algorithm 1 specifies on-policy rollouts of the current policy and the policy node's per-version step quota
(``steps_per_version``) makes stale transitions rare (only around restarts).

An environment whose episode start was not seen (the learner joined mid-episode) contributes nothing until its
next ``t = 0`` frame: its stacks could not be built faithfully. :meth:`unsynced_envs` tells the node which
environments to reset.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rm_discriminator.core.learner import Rollout


@dataclass
class _Transition:
    obs_ids: np.ndarray  # (k,) absolute frame ids of s^k_t
    next_ids: np.ndarray  # (k,) absolute frame ids of s^k_{t+1}
    action: np.ndarray  # (A,)
    log_prob: float
    terminated: bool
    truncated: bool
    value: float | None = None  # V(s^k_t) under the critic of the current version, once computed


@dataclass
class _Stack:
    ids: np.ndarray  # (k,) absolute frame ids of the stacked state, oldest first
    status: str  # of its newest frame
    used: bool = False  # the state s^k_t of a completed transition (its action was taken)


class _EnvState:
    """Per-environment history: the stacks of recent steps, and actions waiting for their frames."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.synced = False
        self.episode: int | None = None
        self.last_t = -1
        self.ids = np.zeros(k, dtype=np.int64)  # frame ids of the current stack, oldest first
        self.stacks: OrderedDict[tuple[int, int], _Stack] = OrderedDict()  # (ep, t), in arrival order
        self.actions: OrderedDict[tuple[int, int], tuple[np.ndarray, float, int]] = (
            OrderedDict()
        )  # (a, logp, v)
        self.done: deque[_Transition] = deque()


class RolloutBuffer:
    """Transitions of ``num_envs`` environments, gathered into Rollouts of ``steps_per_env`` steps per env.

    Args:
        num_envs: environments of the simulator.
        k: frames per stacked state.
        frame_shape: ``(C, H, W)`` of one frame.
        action_dim: actuators.
        steps_per_env: T of a rollout (c_max = T * num_envs).
        late_window: steps per environment during which an action may still arrive after its frame (default: a
            rollout, T + k + 4): the stacks of the last ``late_window * num_envs`` frames are kept.
        capacity: frames held in the ring (default: two rollouts plus the late window).
    """

    def __init__(
        self,
        num_envs: int,
        k: int,
        frame_shape: tuple[int, int, int],
        action_dim: int,
        steps_per_env: int,
        capacity: int | None = None,
        late_window: int | None = None,
    ) -> None:
        self.num_envs = int(num_envs)
        self.k = int(k)
        self.frame_shape = tuple(int(s) for s in frame_shape)
        self.action_dim = int(action_dim)
        self.steps_per_env = int(steps_per_env)
        self.late_window = int(late_window or self.steps_per_env + self.k + 4)
        self.capacity = int(
            capacity or (2 * (self.steps_per_env + self.k + 4) + self.late_window) * self.num_envs + 64
        )
        self._frames = np.zeros((self.capacity, *self.frame_shape), dtype=np.uint8)  # (F, C, H, W) ring
        self._next_id = 0
        self._envs = [_EnvState(self.k) for _ in range(self.num_envs)]
        self.current_version = 0
        self.actions_of_version = 0
        """Actions of ``current_version`` received (repeats included)."""
        self.counters = {
            "frames": 0,
            "repeated_frames": 0,
            "stale": 0,
            "unsynced": 0,
            "orphans": 0,
            "duplicate_actions": 0,
        }

    @property
    def frames_received(self) -> int:
        """Every frame given to :meth:`add_frame`: stored, republished or out of sync."""
        c = self.counters
        return c["frames"] + c["repeated_frames"] + c["unsynced"]

    # ------------------------------------------------------------------ inputs
    def set_version(self, version: int) -> None:
        """The learner's current policy version: completed transitions of other versions are dropped."""
        self.current_version = int(version)
        self.actions_of_version = 0
        for st in self._envs:  # completed transitions were made by another version: discard them
            self.counters["stale"] += len(st.done)
            st.done.clear()

    def add_frame(self, env: int, ep: int, t: int, status: str, frame: np.ndarray) -> None:
        """A frame from the simulator (already validated to ``frame_shape`` uint8)."""
        st = self._envs[env]
        if st.episode == ep and t == st.last_t:
            self.counters["repeated_frames"] += 1  # republished after an action timeout
            return
        if t == 0:
            if st.stacks and next(reversed(st.stacks))[0] >= ep:
                # episode numbers went back: a restarted simulator. Its history is not this one's.
                st.stacks.clear()
                st.actions.clear()
            fid = self._store(frame)
            st.synced, st.episode, st.last_t = True, ep, 0
            st.ids[:] = fid
            self._add_stack(st, ep, 0, status)
            return
        if not st.synced or st.episode != ep or t != st.last_t + 1:
            # joined mid-episode, or a frame was lost: no faithful stack until the next episode starts
            # (the stacks before the gap stay: late actions still complete their transitions)
            self.counters["unsynced"] += 1
            st.synced = False
            st.episode, st.last_t = ep, t
            return
        fid = self._store(frame)
        st.ids[:-1] = st.ids[1:]
        st.ids[-1] = fid
        st.last_t = t
        self._add_stack(st, ep, t, status)
        self._complete(env, ep, t - 1)

    def add_action(
        self, env: int, ep: int, t: int, version: int, log_prob: float, action: np.ndarray
    ) -> None:
        """An action from the policy, answering frame ``(env, ep, t)``."""
        self.actions_of_version += int(version) == self.current_version
        st = self._envs[env]
        stack = st.stacks.get((ep, t))
        if stack is not None and stack.used:
            self.counters["duplicate_actions"] += 1  # its transition is complete already
            return
        st.actions[(ep, t)] = (np.asarray(action, dtype=np.float32), float(log_prob), int(version))
        st.actions.move_to_end((ep, t))
        # actions whose frames never came (a restarted simulator): forget the oldest beyond the late window
        while len(st.actions) > self.late_window:
            st.actions.popitem(last=False)
            self.counters["orphans"] += 1
        self._complete(env, ep, t)

    # ------------------------------------------------------------------ assembly
    def _store(self, frame: np.ndarray) -> int:
        fid = self._next_id
        self._frames[fid % self.capacity] = frame
        self._next_id += 1
        self.counters["frames"] += 1
        return fid

    @property
    def _oldest_kept(self) -> int:
        """Frame id below which stacks are dropped: a transition completed later could not be gathered in time."""
        return self._next_id - self.late_window * self.num_envs

    def _add_stack(self, st: _EnvState, ep: int, t: int, status: str) -> None:
        st.stacks[(ep, t)] = _Stack(st.ids.copy(), status)
        oldest = self._oldest_kept
        while st.stacks and next(iter(st.stacks.values())).ids[0] < oldest:  # no action can be that late
            st.stacks.popitem(last=False)

    def _complete(self, env: int, ep: int, t: int) -> None:
        st = self._envs[env]
        obs, nxt = st.stacks.get((ep, t)), st.stacks.get((ep, t + 1))
        if obs is None or nxt is None or obs.used or (ep, t) not in st.actions:
            return
        if obs.ids[0] < self._oldest_kept:  # the stacks of an env that stood still: too old to use
            return
        action, logp, version = st.actions.pop((ep, t))
        obs.used = True
        if version != self.current_version:
            self.counters["stale"] += 1
            return
        st.done.append(
            _Transition(
                obs_ids=obs.ids,
                next_ids=nxt.ids,
                action=action,
                log_prob=logp,
                terminated=nxt.status == "terminated",
                truncated=nxt.status == "truncated",
            )
        )

    def unsynced_envs(self) -> list[int]:
        """Environments seen in the middle of an episode, waiting for an episode start (candidates for a reset
        request). An environment with no frame yet is not one: its first frame is still on its way, and a reset
        would void the action the policy may already have sent for it."""
        return [e for e, st in enumerate(self._envs) if not st.synced and st.episode is not None]

    def ready_counts(self) -> list[int]:
        """Completed current-version transitions per environment."""
        return [len(st.done) for st in self._envs]

    def missing_counts(self) -> list[int]:
        """Transitions of the current version each environment still lacks for a rollout, not counting one whose
        action arrived and whose next frame is still to come (the action answering the current frame)."""
        out = []
        for st in self._envs:
            current = st.actions.get((st.episode, st.last_t)) if st.synced else None
            pending = int(current is not None and current[2] == self.current_version)
            out.append(max(0, self.steps_per_env - len(st.done) - pending))
        return out

    @property
    def ready(self) -> bool:
        """True when every environment has ``steps_per_env`` completed transitions."""
        return all(len(st.done) >= self.steps_per_env for st in self._envs)

    def unvalued(self, limit: int) -> tuple[list, np.ndarray]:
        """Up to ``limit`` completed transitions of the next rollout whose ``V(s^k_t)`` is not known yet, and their
        stacked states ``(M, C*k, H, W)`` uint8 (a copy): for the learner to evaluate its critic while the rollout
        is still being collected. Give the values back with :meth:`set_values`."""
        refs = []
        for st in self._envs:
            for tr in list(st.done)[: self.steps_per_env]:
                if tr.value is None:
                    refs.append(tr)
                    if len(refs) == limit:
                        break
            if len(refs) == limit:
                break
        c, h, w = self.frame_shape
        ids = np.array([tr.obs_ids for tr in refs], dtype=np.int64).reshape(len(refs), self.k)
        return refs, self._frames[ids % self.capacity].reshape(len(refs), self.k * c, h, w)

    @staticmethod
    def set_values(refs: list, values: np.ndarray) -> None:
        """Attach the critic's values to the transitions :meth:`unvalued` returned (same order)."""
        for tr, v in zip(refs, np.asarray(values, dtype=np.float32).reshape(-1), strict=True):
            tr.value = float(v)

    def pop_rollout(self, partial_values: bool = False):
        """The next Rollout (T = steps_per_env per env), gathered from the ring; None when not ready. Its
        ``values`` are the :meth:`set_values` ones when every transition has one, else None; ``partial_values``:
        NaN where a transition has none (for a caller that completes them), None only when none has one."""

        if not self.ready:
            return None
        t_len, n = self.steps_per_env, self.num_envs
        trs = [[st.done.popleft() for _ in range(t_len)] for st in self._envs]  # [env][t]
        oldest = self._next_id - self.capacity
        obs_ids = np.array([[tr.obs_ids for tr in row] for row in trs]).transpose(1, 0, 2)  # (T, N, k)
        next_ids = np.array([[tr.next_ids for tr in row] for row in trs]).transpose(1, 0, 2)  # (T, N, k)
        if obs_ids.min() < oldest:
            raise RuntimeError(
                f"RolloutBuffer: frame ring of {self.capacity} frames overwritten before the rollout was taken; "
                "raise capacity"
            )
        c, h, w = self.frame_shape
        obs = self._frames[obs_ids % self.capacity].reshape(t_len, n, self.k * c, h, w)  # (T, N, C*k, H, W)
        next_obs = self._frames[next_ids % self.capacity].reshape(t_len, n, self.k * c, h, w)
        actions = np.array([[tr.action for tr in row] for row in trs], dtype=np.float32).transpose(1, 0, 2)
        log_probs = np.array([[tr.log_prob for tr in row] for row in trs], dtype=np.float32).T
        terminated = np.array([[tr.terminated for tr in row] for row in trs], dtype=bool).T
        truncated = np.array([[tr.truncated for tr in row] for row in trs], dtype=bool).T
        env_rewards = np.zeros((t_len, n), dtype=np.float32)  # the imitation learner never sees true rewards
        arrays = [obs, next_obs, actions, log_probs, terminated, truncated, env_rewards]
        values = None
        known = [[tr.value is not None for tr in row] for row in trs]
        if all(map(all, known)) or (partial_values and any(map(any, known))):
            values = np.array(
                [[np.nan if tr.value is None else tr.value for tr in row] for row in trs], np.float32
            )
            values = np.ascontiguousarray(values.T)
        return Rollout(*(np.ascontiguousarray(a) for a in arrays), values=values)


def fill_missing_values(
    values: np.ndarray, obs: np.ndarray, value_fn: Callable[[np.ndarray], np.ndarray], chunk: int
) -> np.ndarray:
    """``values`` ``(T, N)`` with its NaN entries replaced by ``value_fn`` of the rollout's stacked states ``obs``
    ``(T, N, C*k, H, W)``, in the chunks :meth:`RolloutBuffer.unvalued` gives once a rollout is complete:
    environment by environment in time order, ``chunk`` states at a time. A network's value of one state can
    depend in its last bits on the other states of its pass, so a rollout valued partly during collection and
    partly here gets the same numbers as one valued entirely during collection (one environment)."""
    values = np.array(values, dtype=np.float32)  # a copy
    envs, steps = np.nonzero(np.isnan(values.T))  # environment by environment, in time order
    for i in range(0, len(envs), chunk):
        e, t = envs[i : i + chunk], steps[i : i + chunk]
        values[t, e] = np.asarray(value_fn(obs[t, e]), dtype=np.float32).reshape(-1)
    return values
