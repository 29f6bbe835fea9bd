"""RolloutBuffer bookkeeping on hand-built streams: counters, windows, the ring, values (no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from rm_discriminator.core.rollout_buffer import RolloutBuffer

SHAPE = (1, 2, 2)


def frame(value: int) -> np.ndarray:
    return np.full(SHAPE, value, dtype=np.uint8)


def stack_values(stack: np.ndarray) -> list[int]:
    return [int(v) for v in stack[:, 0, 0]]


def step(
    buf: RolloutBuffer, env: int, ep: int, t: int, value: int, version: int = 0, status: str = "running"
):
    """Frame (env, ep, t) then its action."""
    buf.add_frame(env, ep, t, status, frame(value))
    buf.add_action(env, ep, t, version, -0.5, np.array([float(value)]))


def test_default_windows_follow_the_rollout_length():
    # T = 4, k = 3, N = 2: late window T + k + 4 = 11 steps; ring (2 * 11 + 11) * 2 + 64 = 130 frames
    buf = RolloutBuffer(num_envs=2, k=3, frame_shape=SHAPE, action_dim=1, steps_per_env=4)
    assert buf.late_window == 11 and buf.capacity == 130
    given = RolloutBuffer(
        num_envs=2, k=3, frame_shape=SHAPE, action_dim=1, steps_per_env=4, capacity=50, late_window=6
    )
    assert given.late_window == 6 and given.capacity == 50


def test_frames_received_counts_stored_repeated_and_unsynced_frames():
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=4)
    buf.add_frame(0, 0, 0, "running", frame(1))  # stored
    buf.add_frame(0, 0, 0, "running", frame(1))  # repeated
    buf.add_frame(0, 0, 2, "running", frame(3))  # t=1 lost: unsynced
    buf.add_frame(0, 0, 3, "running", frame(4))  # still unsynced
    assert (
        buf.counters["frames"] == 1 and buf.counters["repeated_frames"] == 1 and buf.counters["unsynced"] == 2
    )
    assert buf.frames_received == 4


def test_actions_whose_frames_never_come_are_forgotten_beyond_the_late_window():
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=2, late_window=3)
    for t in range(5):  # actions for frames of an episode the buffer never saw
        buf.add_action(0, 9, t, 0, -1.0, np.array([0.0]))
    assert buf.counters["orphans"] == 2  # 5 actions, 3 kept


def test_a_stack_older_than_the_late_window_completes_nothing():
    # late window 2 steps x 1 env: once frames t=0..3 are in, the stack of t=0 is dropped
    buf = RolloutBuffer(num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=1, late_window=2)
    for t in range(4):
        buf.add_frame(0, 0, t, "running", frame(t))
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.0]))  # too late
    assert buf.ready_counts() == [0]
    buf.add_action(0, 0, 2, 0, -1.0, np.array([2.0]))  # within the window
    assert buf.ready_counts() == [1]
    r = buf.pop_rollout()
    assert stack_values(r.obs[0, 0]) == [2] and stack_values(r.next_obs[0, 0]) == [3]


def test_a_repeated_episode_number_at_t0_is_a_restarted_simulator():
    buf = RolloutBuffer(num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=1)
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_frame(0, 0, 1, "running", frame(2))
    buf.add_frame(0, 0, 0, "running", frame(7))  # ep 0 starts again: another process
    buf.add_action(0, 0, 1, 0, -1.0, np.array([0.0]))  # answers the old process's t=1
    buf.add_frame(0, 0, 1, "running", frame(8))
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.0]))
    r = buf.pop_rollout()
    assert stack_values(r.obs[0, 0]) == [7] and stack_values(r.next_obs[0, 0]) == [8]
    # a NEW episode number at t=0 keeps the history: a late action of the previous episode still completes
    buf = RolloutBuffer(num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=1)
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_frame(0, 0, 1, "terminated", frame(2))
    buf.add_frame(0, 1, 0, "running", frame(3))
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.0]))
    r = buf.pop_rollout()
    assert stack_values(r.obs[0, 0]) == [1] and r.terminated[0, 0]


def test_missing_counts_count_a_pending_action_only_for_the_current_version_and_a_synced_env():
    buf = RolloutBuffer(num_envs=2, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=3)
    buf.set_version(2)
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_action(0, 0, 0, 1, -1.0, np.array([0.0]))  # an old version's action: it will be stale
    buf.add_frame(1, 4, 5, "running", frame(1))  # env 1 joined mid-episode
    buf.add_action(1, 4, 5, 2, -1.0, np.array([0.0]))  # of the current version, but env 1 is not synced
    assert buf.missing_counts() == [3, 3]


def test_unvalued_stops_at_the_limit_and_skips_valued_transitions():
    buf = RolloutBuffer(num_envs=2, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=2)
    for e in range(2):
        for t in range(3):
            step(buf, e, 0, t, 10 * e + t)
    refs, stacks = buf.unvalued(1)
    assert len(refs) == 1 and stacks.shape == (1, 1, 2, 2) and stack_values(stacks[0]) == [0]
    buf.set_values(refs, np.array([7.0]))
    refs, stacks = buf.unvalued(2)  # the next two without a value: env 0's t=1, env 1's t=0
    assert [stack_values(s) for s in stacks] == [[1], [10]]
    refs, stacks = buf.unvalued(10)
    assert [stack_values(s) for s in stacks] == [[1], [10], [11]]
    buf.set_values(refs, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(buf.pop_rollout().values, [[7.0, 2.0], [1.0, 3.0]])


def test_rollout_arrays_per_step_and_env():
    buf = RolloutBuffer(num_envs=2, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=2)
    for e in range(2):
        for t in range(2):
            buf.add_frame(e, 0, t, "running", frame(10 * e + t))
            buf.add_action(e, 0, t, 0, -(10 * e + t) / 10.0, np.array([float(10 * e + t)]))
        buf.add_frame(e, 0, 2, "truncated" if e else "terminated", frame(10 * e + 2))
    r = buf.pop_rollout()
    assert r.actions.shape == (2, 2, 1) and r.log_probs.shape == (2, 2)
    np.testing.assert_array_equal(r.actions[:, :, 0], [[0.0, 10.0], [1.0, 11.0]])
    np.testing.assert_allclose(r.log_probs, [[0.0, -1.0], [-0.1, -1.1]])
    assert r.terminated.tolist() == [[False, False], [True, False]]
    assert r.truncated.tolist() == [[False, False], [False, True]]
    assert r.env_rewards.shape == (2, 2) and not r.env_rewards.any()  # the imitation learner sees no reward
    assert r.values is None


def test_an_overwritten_ring_is_an_error_that_names_the_fix():
    buf = RolloutBuffer(
        num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=2, capacity=3, late_window=8
    )
    for t in range(3):
        step(buf, 0, 0, t, t)
    assert buf.ready
    for t in range(3, 6):  # more frames than the ring holds before the rollout is taken
        buf.add_frame(0, 0, t, "running", frame(t))
    with pytest.raises(
        RuntimeError,
        match=r"^RolloutBuffer: frame ring of 3 frames overwritten before the rollout was taken; raise capacity$",
    ):
        buf.pop_rollout()


def test_counters_count_every_event():
    buf = RolloutBuffer(num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=8)
    buf.set_version(1)
    step(buf, 0, 0, 0, 0, version=0)  # stale once frame t=1 completes it
    buf.add_frame(0, 0, 0, "running", frame(0))  # repeated
    buf.add_frame(0, 0, 0, "running", frame(0))  # repeated
    step(buf, 0, 0, 1, 1, version=0)  # stale once frame t=2 completes it
    step(buf, 0, 0, 2, 2, version=1)
    buf.add_frame(0, 0, 3, "running", frame(3))
    buf.add_action(0, 0, 2, 1, -0.5, np.array([2.0]))  # duplicate: (0, 2) is complete
    buf.add_action(0, 0, 1, 0, -0.5, np.array([1.0]))  # duplicate: (0, 1) was used (stale)
    c = buf.counters
    assert (c["frames"], c["repeated_frames"], c["stale"], c["duplicate_actions"]) == (4, 2, 2, 2)
    assert buf.ready_counts() == [1]


def test_the_oldest_waiting_action_is_forgotten_first():
    buf = RolloutBuffer(num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=3, late_window=3)
    for t in range(4):  # four actions arrive before their frames: the one for t=0 is dropped
        buf.add_action(0, 0, t, 0, -0.5, np.array([float(t)]))
    assert buf.counters["orphans"] == 1
    for t in range(5):
        buf.add_frame(0, 0, t, "running", frame(t))
    np.testing.assert_array_equal(buf.pop_rollout().actions[:, 0, 0], [1.0, 2.0, 3.0])


def test_a_restart_forgets_the_actions_of_the_old_process():
    buf = RolloutBuffer(num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=1)
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_frame(0, 0, 1, "running", frame(2))
    buf.add_action(0, 0, 1, 0, -1.0, np.array([0.0]))  # its next frame never comes from the old process
    buf.add_frame(0, 0, 0, "running", frame(7))  # ep 0 starts again (not a newer episode): another process
    buf.add_frame(0, 0, 1, "running", frame(8))
    buf.add_frame(0, 0, 2, "running", frame(9))
    assert buf.ready_counts() == [0]  # the old action must not pair the new process's frames 8 -> 9


def test_rollout_dtypes():
    buf = RolloutBuffer(num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=1)
    step(buf, 0, 0, 0, 1)
    buf.add_frame(0, 0, 1, "running", frame(2))
    refs, _ = buf.unvalued(1)
    buf.set_values(refs, np.array([[0.25]]))  # any shape with one value per transition
    r = buf.pop_rollout()
    assert r.obs.dtype == np.uint8 and r.next_obs.dtype == np.uint8
    assert (
        r.actions.dtype == np.float32
        and r.log_probs.dtype == np.float32
        and r.env_rewards.dtype == np.float32
    )
    assert r.terminated.dtype == np.bool_ and r.truncated.dtype == np.bool_ and r.values.dtype == np.float32
    assert r.values.tolist() == [[0.25]]


def test_set_values_takes_a_row_of_values():
    buf = RolloutBuffer(num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=3)
    for t in range(3):
        step(buf, 0, 0, t, t)
    buf.add_frame(0, 0, 3, "running", frame(3))
    refs, _ = buf.unvalued(3)
    buf.set_values(refs, np.array([[1.0, 2.0, 3.0]]))  # (1, 3)
    np.testing.assert_array_equal(buf.pop_rollout().values[:, 0], [1.0, 2.0, 3.0])


def test_a_ring_filled_exactly_still_gives_its_rollout():
    # ring of 3 frames, frames 0, 1, 2: the oldest stack (frame 0) is still in the ring
    buf = RolloutBuffer(
        num_envs=1, k=1, frame_shape=SHAPE, action_dim=1, steps_per_env=2, capacity=3, late_window=8
    )
    step(buf, 0, 0, 0, 0)
    step(buf, 0, 0, 1, 1)
    buf.add_frame(0, 0, 2, "running", frame(2))
    r = buf.pop_rollout()
    assert [stack_values(r.obs[t, 0]) for t in range(2)] == [[0], [1]]
