"""The empirical CCDF (survival function) of returns and the area under it, as in the paper's tables.

Definitions (also in docs/evaluation.md, The CCDF and the area under it: definitions):

**Pooled returns.** For one method (variant) on one environment and one k, every seed contributes the
return it logged at each *evaluation point* (the mean true return of the evaluation episodes run at that
point of training), for every point whose environment step is ``<= step_budget``. The returns of all seeds
are pooled into one sample ``R_1..R_N`` (N = seeds x evaluation points). The step budget is the same for
every method of a table: by default the largest step that *every* run of the table reached
(:func:`common_step_budget`), so that no method is credited for training longer. This is the author's
protocol (his plotting script truncates every seed to a common number of evaluation points, concatenates
them and sorts them), see below.

**CCDF.** ``S(x) = #{i : R_i > x} / N``, the fraction of pooled returns strictly above threshold ``x``:
a right-continuous step function, 1 below the smallest return, 0 from the largest on, with its jumps at
the distinct pooled returns. :func:`ccdf_points` gives exactly those jumps (the threshold grid of the plots);
:func:`survival` evaluates ``S`` on any grid.

**Area under the CCDF (the tables).** The paper's numbers (e.g. 524,189 for the Hopper baseline, k=4) are far
larger than any Hopper return (~3,500), so they are not the area under the *normalised* CCDF (which, from 0,
is the mean return). They are the area under the *unnormalised* survival function, the count
``N * S(x) = #{R_i > x}``, integrated over the threshold from 0::

    A = integral_0^inf #{R_i > x} dx  -  integral_-inf^0 #{R_i <= x} dx  =  sum_i R_i

(the second term only matters for negative returns, e.g. Reacher's, and makes ``A`` the signed area, so that
``A = sum_i R_i`` for every sample). This is what the author's script prints: ``cats.sum()`` of the sorted
pooled returns it plots as the CCDF (lionelblonde/ppo-gail-pytorch, ``plotter.py``). With 10 seeds and the 145
Hopper evaluation points of his plots, 524,189 is a mean return of ~362, a plausible value for a baseline.
``A`` grows with both the returns and the number of evaluation points before the budget: it rewards a method
that is good *early and throughout* training, like the area under the learning curve (it is that area in units
of evaluation points, times the number of seeds). :func:`area_under_ccdf` also returns ``A / N`` (the
normalised area = the mean pooled return) for readers who want a number on the scale of a return.

All functions are pure: numpy in, numpy arrays or ``dict[str, float]`` out.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

__all__ = [
    "CCDFError",
    "area_on_grid",
    "area_under_ccdf",
    "ccdf_points",
    "ccdf_stats",
    "common_step_budget",
    "pool_returns",
    "survival",
]


class CCDFError(ValueError):
    """Returns that cannot be summarised (empty, NaN/inf, mismatched steps)."""


def _returns(returns: Iterable[float] | np.ndarray, what: str = "returns") -> np.ndarray:
    r = np.asarray(
        list(returns) if not isinstance(returns, np.ndarray) else returns, dtype=np.float64
    ).ravel()
    if r.size == 0:
        raise CCDFError(
            f"no {what} to summarise: expected at least one episode return; check that the runs logged "
            "evaluation returns before the step budget"
        )
    if not np.isfinite(r).all():
        bad = r[~np.isfinite(r)][:3].tolist()
        raise CCDFError(f"{what} contain NaN/inf values {bad}: expected finite episode returns")
    return r


def survival(returns: Iterable[float] | np.ndarray, thresholds: Iterable[float] | np.ndarray) -> np.ndarray:
    """``S(x) = #{R_i > x} / N`` at every threshold ``x`` (float64 array, same shape as ``thresholds``)."""
    r = np.sort(_returns(returns))
    x = np.asarray(thresholds, dtype=np.float64)
    above = r.size - np.searchsorted(r, x, side="right")  # #{R_i > x}
    return above / r.size


def ccdf_points(returns: Iterable[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The jumps of the empirical CCDF: ``(x, S(x))`` at every distinct return, ascending.

    ``S`` is 1 left of ``x[0]`` and equals ``S(x[j])`` on ``[x[j], x[j+1])``; ``S(x[-1]) = 0``. Plot with
    ``plt.step(x, s, where="post")`` after prepending ``(x[0], 1)``.
    """
    r = np.sort(_returns(returns))
    x = np.unique(r)
    above = r.size - np.searchsorted(r, x, side="right")
    return x, above / r.size


def area_under_ccdf(returns: Iterable[float] | np.ndarray, reference: float = 0.0) -> dict[str, float]:
    """Signed area between the unnormalised survival function ``#{R_i > x}`` and the threshold ``reference``.

    ``area = integral_ref^inf #{R_i > x} dx - integral_-inf^ref #{R_i <= x} dx = sum_i (R_i - ref)`` (the paper's
    table with ``reference = 0``); ``area_normalized = area / N`` (the area under ``S`` itself, = mean - ref).
    Returns ``{"area", "area_normalized", "n"}``.
    """
    r = _returns(returns)
    if not np.isfinite(reference):
        raise CCDFError(
            f"invalid reference {reference!r}: expected a finite threshold (0 for the paper's table)"
        )
    area = float(np.sum(r - float(reference)))
    return {"area": area, "area_normalized": area / r.size, "n": float(r.size)}


def area_on_grid(
    returns: Iterable[float] | np.ndarray, grid: Iterable[float] | np.ndarray, normalized: bool = False
) -> float:
    """Numerical integral of the unnormalised (or normalised) CCDF over an ascending ``grid`` (left Riemann sum).

    ``sum_j S(grid[j]) * (grid[j+1] - grid[j])`` times N unless ``normalized``: the area over thresholds in
    ``[grid[0], grid[-1]]``. Exact when the grid contains every return (``S`` is constant between returns), and
    then equal to ``sum_i (R_i - grid[0])`` if ``grid[0] <= min R``: a check of :func:`area_under_ccdf`, and a
    way to integrate over a bounded threshold range (e.g. only thresholds above the random policy's return).
    """
    r = _returns(returns)
    g = np.asarray(grid, dtype=np.float64).ravel()
    if g.size < 2 or not np.all(np.diff(g) > 0):
        raise CCDFError(
            f"invalid threshold grid of {g.size} points: expected at least 2 strictly increasing thresholds"
        )
    s = survival(r, g[:-1])
    area = float(np.sum(s * np.diff(g)))
    return area if normalized else area * r.size


def common_step_budget(step_series: Sequence[Iterable[float] | np.ndarray]) -> float:
    """The largest environment step that every run reached: ``min over runs of max(steps)``."""
    if len(step_series) == 0:
        raise CCDFError("no runs to take a common step budget over: expected at least one run's steps")
    ends = []
    for i, steps in enumerate(step_series):
        s = np.asarray(list(steps) if not isinstance(steps, np.ndarray) else steps, dtype=np.float64)
        if s.size == 0:
            raise CCDFError(
                f"run {i} has no evaluation point: expected at least one (step, return) pair per run; "
                "drop runs that logged nothing or let them train past their first evaluation"
            )
        ends.append(float(s.max()))
    return min(ends)


def pool_returns(
    runs: Sequence[tuple[Iterable[float] | np.ndarray, Iterable[float] | np.ndarray]],
    step_budget: float | None = None,
) -> np.ndarray:
    """Pool the ``(steps, returns)`` series of several runs (seeds): every return logged at ``step <= budget``.

    ``step_budget`` None = :func:`common_step_budget` of these runs. Returns a flat float64 array (run order,
    then step order).
    """
    if len(runs) == 0:
        raise CCDFError("no runs to pool: expected at least one (steps, returns) series")
    pairs = []
    for i, (steps, rets) in enumerate(runs):
        s = np.asarray(list(steps) if not isinstance(steps, np.ndarray) else steps, dtype=np.float64).ravel()
        r = np.asarray(list(rets) if not isinstance(rets, np.ndarray) else rets, dtype=np.float64).ravel()
        if s.shape != r.shape:
            raise CCDFError(
                f"run {i}: {s.size} steps but {r.size} returns: expected one environment step per return"
            )
        pairs.append((s, r))
    budget = common_step_budget([s for s, _ in pairs]) if step_budget is None else float(step_budget)
    pooled = [r[s <= budget] for s, r in pairs]
    out = np.concatenate(pooled) if pooled else np.zeros(0)
    return _returns(out, what=f"returns at steps <= {budget:g}")


def ccdf_stats(returns: Iterable[float] | np.ndarray, reference: float = 0.0) -> dict[str, float]:
    """Summary of a pooled sample, namespaced for logs: ``ccdf/area``, ``ccdf/area_normalized``, ``ccdf/n``,
    ``ccdf/mean``, ``ccdf/median``, ``ccdf/max``."""
    r = _returns(returns)
    a = area_under_ccdf(r, reference)
    return {
        "ccdf/area": a["area"],
        "ccdf/area_normalized": a["area_normalized"],
        "ccdf/n": a["n"],
        "ccdf/mean": float(r.mean()),
        "ccdf/median": float(np.median(r)),
        "ccdf/max": float(r.max()),
    }
