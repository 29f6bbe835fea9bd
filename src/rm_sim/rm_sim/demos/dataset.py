"""Expert stacked states ``s^k`` for the discriminator, built by indexing frames stored once.

A demo's frames are kept once, ``(N, C, H, W)`` uint8. The dataset holds an index table ``(len, k)`` of frame
numbers: row j lists the k frames of one stacked state, oldest first (``[s_{t-k+1}, ..., s_t]``), every one of
them from the same episode; at an episode start the first frame is repeated (the convention of
``rm_policy.framestack`` and DEVELOPERS.md). A batch is one fancy-indexing gather: memory is N frames plus
``len * k`` indices, never ``len * k`` frames.

Time-misalignment options (the robustness study of the paper's conclusion), applied per episode before stacking:

- ``rate_mismatch = r``: the demo is played r times faster than the agent's control rate: the episode's frame
  sequence becomes frames ``floor(j * r)`` for j = 0, 1, ... while inside the episode (r = 2 keeps every second
  frame, the expert looks twice as fast; r = 0.5 shows every frame twice, half as fast).
- ``frame_offset = o``: the demo starts o control steps late (o > 0: the episode's first o frames are dropped)
  or early (o < 0: the first frame is shown |o| extra times, the expert standing still before it starts).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rm_msgs_py import convert
from rm_msgs_py.errors import ConfigError
from rm_sim.demos.errors import DemoError
from rm_sim.demos.storage import Demo, EpisodeInfo, read_demo


def episode_sequence(length: int, *, frame_offset: int = 0, rate_mismatch: float | None = None) -> np.ndarray:
    """Positions (within an episode of ``length`` frames) of the frames the agent-side episode shows, in order."""
    if rate_mismatch is None or rate_mismatch == 1.0:
        seq = np.arange(length, dtype=np.int64)
    else:
        count = math.ceil(length / rate_mismatch - 1e-9)
        seq = np.floor(np.arange(count) * rate_mismatch + 1e-9).astype(np.int64)
        seq = seq[seq < length]
    if frame_offset > 0:
        seq = seq[frame_offset:]
    elif frame_offset < 0:
        seq = np.concatenate([np.full(-frame_offset, seq[0], dtype=np.int64), seq])
    return seq


def stack_index(sequence: np.ndarray, k: int) -> np.ndarray:
    """``(len(sequence), k)``: row j = the sequence entries at j-k+1 .. j, clamped at 0 (first-frame padding)."""
    j = np.arange(len(sequence))[:, None] + np.arange(k)[None, :] - (k - 1)  # (M, k) positions, oldest first
    return sequence[np.clip(j, 0, None)]


class DemoDataset:
    """The stacked expert states of a demo folder, sampled uniformly for the discriminator.

    Args:
        path: a demo folder (``python -m rm_sim.demos record|import``) or its ``.mcap`` file.
        k: frames per stacked state (the config's ``k``; the paper uses 4 and 8).
        num_demos: use the first N episodes (``--demos N``; the paper uses 8); None = all of them.
        colors: channels the agent sees: 1 (grayscale) or 3 (RGB). An RGB demo can be used as grayscale
            (exactly the renderer's BT.601 conversion); a grayscale demo cannot become RGB.
        frame_offset: time misalignment in control steps (see the module docstring); 0 = aligned.
        rate_mismatch: play-back speed factor of the demo relative to the control rate; None = matched.
    """

    def __init__(
        self,
        path: str | Path,
        k: int,
        num_demos: int | None = None,
        colors: int = 1,
        frame_offset: int = 0,
        rate_mismatch: float | None = None,
    ) -> None:
        if not isinstance(k, int) or k < 1:
            raise ConfigError(f"invalid k {k!r}: expected an integer >= 1 (frames per stacked state)")
        if colors not in convert.ENCODING_BY_COLORS:
            raise ConfigError(f"invalid colors {colors!r}: expected one of 1 (grayscale), 3 (RGB)")
        if num_demos is not None and (not isinstance(num_demos, int) or num_demos < 1):
            raise ConfigError(f"invalid num_demos {num_demos!r}: expected an integer >= 1, or None for all")
        if not isinstance(frame_offset, int):
            raise ConfigError(f"invalid frame_offset {frame_offset!r}: expected an integer (control steps)")
        if rate_mismatch is not None and not (rate_mismatch > 0 and math.isfinite(rate_mismatch)):
            raise ConfigError(
                f"invalid rate_mismatch {rate_mismatch!r}: expected a positive speed factor (e.g. 0.5, 2), or None"
            )
        demo = read_demo(path)
        info = demo.info
        available = len(info.episodes)
        if num_demos is not None and num_demos > available:
            raise DemoError(
                f"{path}: {num_demos} demonstrations requested but the demo has {available} episode(s): record "
                f"more (`python -m rm_sim.demos record --episodes {num_demos}`) or pass --demos {available}"
            )
        episodes = info.episodes[: num_demos or available]
        used = episodes[-1].stop
        self.path = Path(path)
        self.info = info
        self.k = k
        self.colors = colors
        self.frame_offset = frame_offset
        self.rate_mismatch = rate_mismatch
        self.episodes: tuple[EpisodeInfo, ...] = episodes
        self.frames = _frames_in_colors(demo, used, colors)
        """All frames of the used episodes, stored once: (F, colors, H, W) uint8."""

        rows, owners = [], []
        for ep in episodes:
            seq = episode_sequence(ep.length, frame_offset=frame_offset, rate_mismatch=rate_mismatch)
            if len(seq) == 0:
                raise DemoError(
                    f"{path}: episode {ep.index} has {ep.length} frames, none left after frame_offset="
                    f"{frame_offset} / rate_mismatch={rate_mismatch}: use a smaller offset"
                )
            rows.append(stack_index(ep.start + seq, k))
            owners.append(np.full(len(seq), ep.index, dtype=np.int64))
        self.index = np.concatenate(rows).astype(np.int32 if used < 2**31 else np.int64)
        """(len, k) frame numbers of every stacked state, oldest first."""
        self.episode_of = np.concatenate(owners)
        """(len,) episode index of every stacked state."""

    def __len__(self) -> int:
        return len(self.index)

    @property
    def state_shape(self) -> tuple[int, int, int]:
        """Shape of one stacked state: (colors * k, H, W)."""
        return (self.colors * self.k, *self.frames.shape[2:])

    @property
    def nbytes(self) -> int:
        """Memory held: frames + index tables."""
        return int(self.frames.nbytes + self.index.nbytes + self.episode_of.nbytes)

    def stacks(self, rows: np.ndarray) -> np.ndarray:
        """The stacked states of ``rows`` (indices into the dataset): (len(rows), colors*k, H, W) uint8."""
        gathered = self.frames[self.index[np.asarray(rows)]]  # (B, k, C, H, W)
        return gathered.reshape(len(gathered), *self.state_shape)

    def __getitem__(self, i: int) -> np.ndarray:
        """One stacked state (colors*k, H, W)."""
        return self.stacks(np.array([i]))[0]

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """A uniform minibatch of stacked states, (B, colors*k, H, W) uint8: without replacement when
        ``batch_size <= len(self)``, else with replacement."""
        if not isinstance(batch_size, int | np.integer) or batch_size < 1:
            raise ConfigError(f"invalid batch_size {batch_size!r}: expected an integer >= 1")
        batch_size = int(batch_size)
        return self.stacks(rng.choice(len(self), size=batch_size, replace=batch_size > len(self)))


def _frames_in_colors(demo: Demo, used: int, colors: int) -> np.ndarray:
    frames = demo.frames[:used]
    if demo.info.colors == colors:  # a copy when only some episodes are used, so the rest can be freed
        return frames if used == len(demo.frames) else frames.copy()
    if demo.info.colors == 1:
        raise DemoError(
            f"{demo.path}: the demo is grayscale (mono8) but colors={colors} was requested: record or import it "
            "with --colors 3, or train with colors=1"
        )
    n, _, h, w = frames.shape  # RGB -> gray with the renderer's formula (BT.601 as OpenCV computes it)
    rgb = np.ascontiguousarray(frames.transpose(0, 2, 3, 1)).reshape(n * h, w, 3)
    gray = convert.to_agent_pixels(rgb, "rgb8", 1)  # (n*h, w, 1)
    return np.ascontiguousarray(gray.reshape(n, h, w)[:, None])
