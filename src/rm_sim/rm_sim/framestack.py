"""Per-environment, reset-aware stacking of the last k frames.

A stacked state ``s^k_t`` is ``(C*k, H, W)`` uint8, oldest frame first: ``[s_{t-k+1}, ..., s_t]``, each frame
contributing its C channels (DEVELOPERS.md, "Conventions").

Padding at an episode start: ``reset(env, frame)`` fills all k slots of that environment with copies of the
first frame of the new episode, so ``s^k_0 = [s_0, s_0, ..., s_0]``. A new episode therefore never sees a frame
of the previous one, and the stack has the same shape at every step (the convention of the Atari frame-stacking
wrappers and of the demonstration loader, which pads the expert stacks the same way).

Storage is one ``(N, C*k, H, W)`` uint8 array; ``push`` shifts one environment's stack left by C channels (one
``memmove`` of ``(k-1)*C*H*W`` bytes) and writes the new frame at the end. No per-pixel Python work.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rm_msgs_py.config import check_range
from rm_msgs_py.errors import MessageValidationError

MAX_K = 64
"""The most frames a stacked state may hold."""


def check_k(k: int) -> None:
    """The one rule for k (frames per stacked state), used by every config that has a k: ConfigError otherwise."""
    check_range("k", k, 1, MAX_K)


class FrameStack:
    """k-frame stacks of ``num_envs`` environments, each reset independently.

    Args:
        num_envs: number of environments N (>= 1).
        k: number of stacked frames (>= 1).
        frame_shape: shape of one frame, ``(C, H, W)``.
    """

    def __init__(self, num_envs: int, k: int, frame_shape: Sequence[int]) -> None:
        if int(num_envs) < 1:
            raise ValueError(
                f"FrameStack: num_envs must be >= 1, got {num_envs}; pass the number of environments."
            )
        if int(k) < 1:
            raise ValueError(
                f"FrameStack: k must be >= 1, got {k}; pass the number of frames to stack (e.g. 4)."
            )
        shape = tuple(int(s) for s in frame_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(
                f"FrameStack: frame_shape must be (C, H, W) with positive sizes, got {tuple(frame_shape)}; "
                "pass e.g. (1, 84, 84) for grayscale."
            )
        self.num_envs = int(num_envs)
        self.k = int(k)
        self.frame_shape: tuple[int, int, int] = shape  # (C, H, W)
        c, h, w = shape
        self._buf = np.zeros((self.num_envs, c * self.k, h, w), dtype=np.uint8)  # (N, C*k, H, W)
        self._ready = np.zeros(self.num_envs, dtype=bool)

    @property
    def channels(self) -> int:
        """Channels per frame, C."""
        return self.frame_shape[0]

    @property
    def stack_shape(self) -> tuple[int, int, int]:
        """Shape of one stacked state, ``(C*k, H, W)``."""
        c, h, w = self.frame_shape
        return (c * self.k, h, w)

    def is_ready(self, env_idx: int) -> bool:
        """True once ``reset`` has been called for this environment."""
        return bool(self._ready[self._check_env(env_idx)])

    def _check_env(self, env_idx: int) -> int:
        e = int(env_idx)
        if not 0 <= e < self.num_envs:
            raise MessageValidationError(
                f"FrameStack: environment index {env_idx} is out of range; expected 0 <= env < {self.num_envs}. "
                "Check that the policy's num_envs matches the simulator's."
            )
        return e

    def _check_frame(self, frame: np.ndarray) -> np.ndarray:
        arr = np.asarray(frame)
        if arr.dtype != np.uint8 or arr.shape != self.frame_shape:
            raise MessageValidationError(
                f"FrameStack: frame has shape {arr.shape} and dtype {arr.dtype}; expected {self.frame_shape} uint8 "
                "(C, H, W). Check the simulator's #colors and image size against the policy's configuration."
            )
        return arr

    def reset(self, env_idx: int, frame: np.ndarray) -> np.ndarray:
        """Start a new episode in ``env_idx``: every slot becomes ``frame``. Returns the stack (a view)."""
        e = self._check_env(env_idx)
        arr = self._check_frame(frame)
        c = self.channels
        # (k, C, H, W) view of this env's stack <- broadcast of the first frame
        self._buf[e].reshape(self.k, c, *self.frame_shape[1:])[:] = arr[None]
        self._ready[e] = True
        return self._buf[e]

    def push(self, env_idx: int, frame: np.ndarray) -> np.ndarray:
        """Append ``frame`` to ``env_idx``'s stack, dropping the oldest. Returns the stack (a view).

        Pushing into an environment that was never reset is a reset (the stack is padded with ``frame``).
        """
        e = self._check_env(env_idx)
        if not self._ready[e]:
            return self.reset(e, frame)
        arr = self._check_frame(frame)
        c = self.channels
        if self.k > 1:
            self._buf[e, :-c] = self._buf[e, c:]  # overlapping copy: numpy handles it as memmove
        self._buf[e, -c:] = arr
        return self._buf[e]

    def observe(self, env_idx: int, frame: np.ndarray, t: int) -> np.ndarray:
        """``reset`` when ``t == 0`` (first frame of an episode), ``push`` otherwise."""
        return self.reset(env_idx, frame) if int(t) == 0 else self.push(env_idx, frame)

    def stack(self, env_idx: int) -> np.ndarray:
        """A copy of one environment's stacked state, ``(C*k, H, W)`` uint8."""
        return self._buf[self._check_env(env_idx)].copy()

    def stacks(self, env_indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Copy of the stacks of ``env_indices`` (all environments by default): ``(n, C*k, H, W)`` uint8."""
        if env_indices is None:
            return self._buf.copy()
        idx = np.asarray(env_indices, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_envs):
            raise MessageValidationError(
                f"FrameStack: environment indices {idx.tolist()} out of range; expected 0 <= env < "
                f"{self.num_envs}."
            )
        return self._buf[idx]  # fancy indexing copies
