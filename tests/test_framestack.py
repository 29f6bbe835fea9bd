"""FrameStack: oldest-first order, padding at episode start, independence of environments, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rm_msgs_py.errors import MessageValidationError
from rm_policy.framestack import FrameStack


def _frame(value: int, shape=(1, 4, 5)) -> np.ndarray:
    return np.full(shape, value, dtype=np.uint8)


def test_reset_pads_with_first_frame_and_push_shifts_oldest_first():
    fs = FrameStack(num_envs=1, k=3, frame_shape=(1, 4, 5))
    s0 = fs.reset(0, _frame(7))
    assert s0.shape == (3, 4, 5)
    assert [int(s0[i, 0, 0]) for i in range(3)] == [7, 7, 7]
    fs.push(0, _frame(8))
    fs.push(0, _frame(9))
    assert [int(fs.stack(0)[i, 0, 0]) for i in range(3)] == [7, 8, 9]
    fs.push(0, _frame(10))
    assert [int(fs.stack(0)[i, 0, 0]) for i in range(3)] == [8, 9, 10]


def test_rgb_frames_keep_their_channels_together():
    fs = FrameStack(num_envs=1, k=2, frame_shape=(3, 2, 2))
    a = np.stack([_frame(1, (2, 2)), _frame(2, (2, 2)), _frame(3, (2, 2))])
    b = np.stack([_frame(4, (2, 2)), _frame(5, (2, 2)), _frame(6, (2, 2))])
    fs.reset(0, a)
    fs.push(0, b)
    assert fs.stack(0)[:, 0, 0].tolist() == [1, 2, 3, 4, 5, 6]


def test_new_episode_never_sees_previous_frames():
    fs = FrameStack(num_envs=2, k=4, frame_shape=(1, 4, 5))
    for t, v in enumerate([1, 2, 3, 4, 5]):
        fs.observe(0, _frame(v), t)
        fs.observe(1, _frame(100 + v), t)
    # env 0 starts a new episode (t=0) while env 1 continues
    fs.observe(0, _frame(50), 0)
    fs.observe(1, _frame(106), 5)
    assert set(np.unique(fs.stack(0)).tolist()) == {50}
    assert fs.stack(1)[:, 0, 0].tolist() == [103, 104, 105, 106]


def test_stacks_returns_copy_of_selected_envs():
    fs = FrameStack(num_envs=3, k=2, frame_shape=(1, 4, 5))
    for e in range(3):
        fs.reset(e, _frame(e))
    batch = fs.stacks([2, 0])
    assert batch.shape == (2, 2, 4, 5) and batch.dtype == np.uint8
    assert batch[:, 0, 0, 0].tolist() == [2, 0]
    batch[:] = 99  # a copy: the internal buffer is untouched
    assert int(fs.stack(2)[0, 0, 0]) == 2
    assert fs.stacks().shape == (3, 2, 4, 5)


def test_stack_is_a_copy():
    fs = FrameStack(num_envs=1, k=2, frame_shape=(1, 4, 5))
    fs.reset(0, _frame(1))
    s = fs.stack(0)
    fs.push(0, _frame(2))
    assert int(s[1, 0, 0]) == 1


def test_push_without_reset_pads():
    fs = FrameStack(num_envs=1, k=3, frame_shape=(1, 4, 5))
    assert not fs.is_ready(0)
    fs.push(0, _frame(5))
    assert fs.is_ready(0)
    assert fs.stack(0)[:, 0, 0].tolist() == [5, 5, 5]


def test_bad_frame_and_env_index_errors_say_what_was_expected():
    fs = FrameStack(num_envs=2, k=2, frame_shape=(1, 4, 5))
    with pytest.raises(MessageValidationError, match=r"expected \(1, 4, 5\) uint8"):
        fs.reset(0, np.zeros((1, 4, 4), dtype=np.uint8))
    with pytest.raises(MessageValidationError, match=r"expected \(1, 4, 5\) uint8"):
        fs.reset(0, np.zeros((1, 4, 5), dtype=np.float32))
    with pytest.raises(MessageValidationError, match=r"expected 0 <= env < 2"):
        fs.push(2, _frame(1))
    with pytest.raises(MessageValidationError, match=r"expected 0 <= env < 2"):
        fs.stacks([0, 5])
    with pytest.raises(ValueError, match="k must be >= 1"):
        FrameStack(1, 0, (1, 4, 5))
    with pytest.raises(ValueError, match=r"frame_shape must be \(C, H, W\)"):
        FrameStack(1, 2, (4, 5))


@settings(max_examples=40, deadline=None)
@given(
    k=st.integers(1, 5),
    lengths=st.lists(st.integers(1, 9), min_size=1, max_size=4),
)
def test_matches_reference_stacking(k, lengths):
    """Against a direct reference: stack of t = frames[max(0, t-k+1-i)...] padded with the episode's first frame."""
    fs = FrameStack(num_envs=1, k=k, frame_shape=(1, 2, 2))
    value = 0
    for length in lengths:
        episode = []
        for t in range(length):
            value = (value + 1) % 256
            episode.append(value)
            got = fs.observe(0, _frame(value, (1, 2, 2)), t)[:, 0, 0].tolist()
            want = [episode[max(0, t - k + 1 + i)] for i in range(k)]
            assert got == want
