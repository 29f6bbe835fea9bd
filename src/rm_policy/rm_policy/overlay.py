"""Attention overlays: a relational block's attention map drawn over the frame it looked at (numpy + OpenCV).

Pure functions, no torch and no ROS: the policy and learner nodes (attention topics), ``evaluate --attention``
(video) and ``report`` (figure) all draw with these. A block's attention is ``attn (N, N)`` over the ``N = h*w``
positions of its feature grid, row ``i`` = where query position ``i`` looks (a softmax: each row sums to 1).
Two maps are drawn, each a heatmap blended over the latest frame of the stacked state:

- the **query map** ``attn[q]``: where one chosen query position ``q`` looks (``centre``, ``max``: the position
  that receives the most attention, or ``x,y`` in frame pixels); the query's cell is outlined in white;
- the **received map** ``attn.mean(0)``: the attention mass each position receives, averaged over all queries.

Both sum to 1 over the positions. A heatmap is normalised by its own maximum (the hottest cell is the top of the
colour map, ``cv2.COLORMAP_JET``) and upsampled to the frame with nearest-neighbour (one block per grid cell).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rm_msgs_py.errors import ConfigError

ALPHA = 0.5
"""Weight of the heatmap in the blend ``(1 - ALPHA) * frame + ALPHA * heat``."""
MARKER_RGB = (255, 255, 255)
"""Colour of the outline drawn around the query's cell."""
QUERY_HELP = (
    "centre, max (the position that receives the most attention) or x,y (frame pixels, 0 <= x, y < 84)"
)


@dataclass(frozen=True)
class Query:
    """Which query position's attention to draw: ``kind`` centre | max | xy (then ``x``, ``y`` in frame pixels)."""

    kind: str
    x: int = 0
    y: int = 0


def parse_query(text: str, frame_size: int = 84) -> Query:
    """``"centre"`` / ``"center"`` / ``"max"`` / ``"x,y"`` -> :class:`Query`; ConfigError otherwise."""
    t = str(text).strip().lower()
    if t in ("centre", "center"):
        return Query("centre")
    if t == "max":
        return Query("max")
    parts = t.split(",")
    try:
        x, y = (int(p) for p in parts)
    except ValueError:
        raise ConfigError(f"invalid attention_query {text!r}: expected {QUERY_HELP}") from None
    if not (0 <= x < frame_size and 0 <= y < frame_size):
        raise ConfigError(
            f"invalid attention_query {text!r}: x,y must lie in the {frame_size}x{frame_size} frame; expected "
            f"{QUERY_HELP}"
        )
    return Query("xy", x, y)


def received_mass(attn: np.ndarray) -> np.ndarray:
    """``attn (N, N) -> (N,)``: the attention each position j receives, averaged over the queries i."""
    return np.asarray(attn, dtype=np.float64).mean(axis=0)  # (N,)


def query_index(query: Query, grid: tuple[int, int], attn: np.ndarray, frame_size: int = 84) -> int:
    """The flat grid position ``row * w + col`` of ``query`` on a ``grid = (h, w)`` feature grid."""
    h, w = grid
    if query.kind == "max":
        return int(np.argmax(received_mass(attn)))
    if query.kind == "centre":
        return (h // 2) * w + w // 2
    row = min(h - 1, query.y * h // frame_size)
    col = min(w - 1, query.x * w // frame_size)
    return row * w + col


def latest_frame_rgb(stack: np.ndarray, colors: int) -> np.ndarray:
    """The last frame of a stacked state ``(C*k, H, W)`` uint8 as ``(H, W, 3)`` RGB (grayscale repeated)."""
    frame = np.asarray(stack)[-colors:]  # (C, H, W)
    if colors == 1:
        return np.repeat(frame[0][:, :, None], 3, axis=2)
    return np.ascontiguousarray(np.transpose(frame, (1, 2, 0)))  # (H, W, 3)


def _cv2() -> Any:
    """OpenCV, imported on first use: parsing a query (``--help`` of the evaluation) needs none."""
    import cv2

    return cv2


def heatmap_rgb(values: np.ndarray, grid: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """``values (h*w,)`` -> ``(H, W, 3)`` uint8 RGB heatmap: normalised by its maximum, nearest-neighbour upsampled."""
    cv2 = _cv2()
    grid_map = np.asarray(values, dtype=np.float64).reshape(grid)  # (h, w)
    top = grid_map.max()
    levels = np.rint(255.0 * grid_map / top) if top > 0 else np.zeros_like(grid_map)
    levels = np.clip(levels, 0, 255).astype(np.uint8)  # (h, w)
    levels = cv2.resize(levels, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)  # (H, W)
    return cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)  # (H, W, 3)


def blend(frame_rgb: np.ndarray, heat_rgb: np.ndarray, alpha: float = ALPHA) -> np.ndarray:
    """``(1 - alpha) * frame + alpha * heat``, rounded, uint8 ``(H, W, 3)``."""
    out = (1.0 - alpha) * frame_rgb.astype(np.float64) + alpha * heat_rgb.astype(np.float64)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def cell_box(index: int, grid: tuple[int, int], size: tuple[int, int]) -> tuple[int, int, int, int]:
    """Pixel box ``(x0, y0, x1, y1)`` (exclusive ends) of grid cell ``index`` once upsampled to ``size = (H, W)``
    with nearest-neighbour (OpenCV maps pixel p to cell ``floor(p * n / size)``)."""
    h, w = grid
    row, col = divmod(int(index), w)
    ys = np.flatnonzero((np.arange(size[0]) * h) // size[0] == row)
    xs = np.flatnonzero((np.arange(size[1]) * w) // size[1] == col)
    return int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1


def attention_panels(
    stack: np.ndarray,
    colors: int,
    attn: np.ndarray,
    grid: tuple[int, int],
    query: Query,
    scale: int = 1,
) -> np.ndarray:
    """The overlay of one block: ``[query map | received map]`` side by side, ``(H*scale, 2*W*scale, 3)`` uint8 RGB.

    ``stack (C*k, H, W)`` uint8 is the stacked state the block saw (its latest frame is drawn), ``attn (N, N)``
    the block's attention on its ``grid = (h, w)`` (N = h*w).
    """
    cv2 = _cv2()
    frame = latest_frame_rgb(stack, colors)  # (H, W, 3)
    size = frame.shape[:2]
    attn = np.asarray(attn, dtype=np.float64)
    n = grid[0] * grid[1]
    if attn.shape != (n, n):
        raise ValueError(
            f"attention map of shape {attn.shape}: expected ({n}, {n}) for a {grid[0]}x{grid[1]} grid"
        )
    q = query_index(query, grid, attn, size[0])
    left = blend(frame, heatmap_rgb(attn[q], grid, size))
    x0, y0, x1, y1 = cell_box(q, grid, size)
    cv2.rectangle(left, (x0, y0), (x1 - 1, y1 - 1), MARKER_RGB, 1)
    right = blend(frame, heatmap_rgb(received_mass(attn), grid, size))
    out = np.concatenate([left, right], axis=1)  # (H, 2W, 3)
    if scale > 1:
        out = cv2.resize(out, (out.shape[1] * scale, out.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(out)


def side_by_side(images: Sequence[np.ndarray]) -> np.ndarray:
    """RGB images of one height next to each other (shorter ones padded with black at the bottom)."""
    height = max(im.shape[0] for im in images)
    padded = [
        np.pad(im, ((0, height - im.shape[0]), (0, 0), (0, 0))) if im.shape[0] < height else im
        for im in images
    ]
    return np.ascontiguousarray(np.concatenate(padded, axis=1))
