"""The report's figures (matplotlib, and torch + MuJoCo for the attention maps), behind
``python -m rm_discriminator.experiments.report``.

``rm_discriminator.experiments.report`` reads the runs, computes the tables and imports this module once, in
``write_summary``, so that ``--help``, bad flags and the reading/table functions never import matplotlib or torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import torch

from rm_discriminator.experiments.ccdf import area_under_ccdf, ccdf_points, pool_returns
from rm_discriminator.experiments.evaluate import DEFAULT_EVAL_SEED
from rm_discriminator.experiments.evaluation import load_network, load_policy
from rm_discriminator.experiments.report import (
    EVALUATION_CURVES,
    RunRecord,
    evaluation_curve,
    mean_std_curve,
    method_name,
)
from rm_msgs_py import run_folder
from rm_policy.attention import attention_maps
from rm_policy.framestack import FrameStack
from rm_policy.overlay import Query, attention_panels
from rm_sim.pixel_env import PixelEnv


def use_file_backend() -> None:
    """Draw into files only (Agg): no display needed."""
    matplotlib.use("Agg")


def _colors(methods: Sequence[str]) -> dict[str, Any]:
    cmap = matplotlib.colormaps["tab10"]
    return {m: cmap(i % 10) for i, m in enumerate(methods)}


def _finish(fig, ax, path: Path) -> None:
    """Grid and legend, then write the figure to ``path`` and close it."""
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_curves(env: str, k: int, methods: dict[str, list[RunRecord]], budget: float, path: Path) -> None:
    """Mean true return across seeds vs environment steps, +/- std envelope, one colour per method."""
    colors = _colors(list(methods))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for method, rs in methods.items():
        x, mean, std = mean_std_curve(rs, budget)
        c = colors[method]
        ax.plot(x, mean, color=c, lw=1.6, label=f"{method_name(method)} ({len(rs)} seeds)")
        ax.fill_between(x, mean - std, mean + std, color=c, alpha=0.18, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("true return (mean across seeds, +/- std)")
    ax.set_title(f"{env}, k={k}")
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-2, 3))
    _finish(fig, ax, path)


def plot_evaluation_curve(
    env: str, k: int, methods: dict[str, list[RunRecord]], key: str, path: Path
) -> None:
    """``key`` of each run's clean evaluation records vs environment steps, one line per run."""
    colors = _colors(list(methods))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for method, rs in methods.items():
        for r in rs:
            steps, values = evaluation_curve(r, key)
            if steps.size:
                ax.plot(
                    steps,
                    values,
                    "o-",
                    color=colors[method],
                    lw=1.4,
                    label=f"{method_name(method)}: {r.path.name}",
                )
    curve = EVALUATION_CURVES[key]
    ax.set_xlabel("environment steps")
    ax.set_ylabel(curve.ylabel)
    ax.set_title(f"{env}, k={k}: {curve.title}")
    if curve.y_from_zero:
        ax.set_ylim(bottom=0)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-2, 3))
    _finish(fig, ax, path)


def plot_ccdf(env: str, k: int, methods: dict[str, list[RunRecord]], budget: float, path: Path) -> None:
    """Empirical CCDF of the pooled returns (all seeds, all evaluation points up to the budget) per method."""
    colors = _colors(list(methods))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for method, rs in methods.items():
        pooled = pool_returns([(r.steps, r.returns) for r in rs], step_budget=budget)
        x, s = ccdf_points(pooled)
        ax.step(
            np.concatenate([[x[0]], x]),
            np.concatenate([[1.0], s]),
            where="post",
            color=colors[method],
            lw=1.6,
            label=f"{method_name(method)} (area {area_under_ccdf(pooled)['area']:,.0f})",
        )
    ax.set_xlabel("return threshold x")
    ax.set_ylabel("P(return > x)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"CCDF of returns, {env}, k={k} (steps <= {budget:,.0f})")
    _finish(fig, ax, path)


ATTENTION_POINTS = 3
"""Checkpoints of a run shown in its attention figure (evenly spread over the ones it kept)."""


def attention_state(env_id: str, k: int, colors: int, seed: int) -> np.ndarray:
    """A fixed stacked state ``(C*k, 84, 84)`` uint8 to draw maps on: episode ``seed``, after k-1 zero actions."""
    with PixelEnv(env_id, seed=seed, colors=colors) as env:
        frame, _ = env.reset(seed=seed)
        stacks = FrameStack(1, k, frame.shape)
        stacks.reset(0, frame)
        for _ in range(k - 1):
            frame, *_ = env.step(np.zeros(env.spec.action_dim))
            stacks.push(0, frame)
    return stacks.stack(0)


def plot_attention(run: RunRecord, path: Path, points: int = ATTENTION_POINTS) -> bool:
    """Attention maps of the run's networks at a few checkpoints (rows), one column per relational block, all on
    the same state (``attention_state``, the evaluation seed). False (nothing written) when the run kept no
    checkpoint or its networks have no relational block."""
    folder = run.path / run_folder.CHECKPOINTS
    iterations = run_folder.checkpoint_iterations(folder)
    if not iterations:
        return False
    picks = sorted(
        {iterations[round(i)] for i in np.linspace(0, len(iterations) - 1, min(points, len(iterations)))}
    )
    rows, state = [], None
    for it in picks:
        ckpt = run_folder.checkpoint_path(folder, it)
        policy = load_policy(ckpt, env_id=run.env)
        if state is None:
            state = attention_state(policy.env_id, policy.k, policy.colors, DEFAULT_EVAL_SEED)
        x = torch.from_numpy(state[None])  # (1, C*k, 84, 84)
        nets = {
            "policy": policy.actor,
            "value": load_network(ckpt, "value"),
            "reward": load_network(ckpt, "reward"),
        }
        panels = []
        for net, module in nets.items():
            if module is None:
                continue
            for block, (attn, grid) in attention_maps(module, x).items():
                panels.append((f"{net} {block} ({grid[0]}x{grid[1]})", attention_panels(state, policy.colors, attn,
                                                                                       grid, Query("centre"))))  # fmt: skip
        if not panels:
            return False
        rows.append((f"iter {it}\nstep {policy.global_step:,}", panels))
    cols = len(rows[0][1])
    fig, axes = plt.subplots(len(rows), cols, figsize=(3.4 * cols, 2.0 * len(rows)), squeeze=False)
    for r, (label, panels) in enumerate(rows):
        for c, (title, image) in enumerate(panels):
            ax = axes[r][c]
            ax.imshow(image, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(title + "\ncentre query | received", fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
    fig.suptitle(f"{run.path.name}: attention (same state, evaluation seed)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
