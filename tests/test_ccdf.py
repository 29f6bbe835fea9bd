"""CCDF and area under it on hand-computed examples (rm_discriminator.experiments.ccdf)."""

from __future__ import annotations

import numpy as np
import pytest

from rm_discriminator.experiments.ccdf import (
    CCDFError,
    area_on_grid,
    area_under_ccdf,
    ccdf_points,
    ccdf_stats,
    common_step_budget,
    pool_returns,
    survival,
)


def test_survival_hand_computed():
    # returns 1, 2, 2, 5: S(x) = #{R > x} / 4
    r = [2.0, 5.0, 1.0, 2.0]
    s = survival(r, [0.0, 1.0, 1.5, 2.0, 4.9, 5.0, 9.0])
    np.testing.assert_allclose(s, [1.0, 0.75, 0.75, 0.25, 0.25, 0.0, 0.0])


def test_ccdf_points_are_the_jumps():
    x, s = ccdf_points([2.0, 5.0, 1.0, 2.0])
    np.testing.assert_allclose(x, [1.0, 2.0, 5.0])
    np.testing.assert_allclose(s, [0.75, 0.25, 0.0])


def test_area_is_sum_of_returns_for_the_paper_table():
    # integral_0^inf #{R > x} dx for returns 1, 2, 2, 5, by hand:
    # x in [0,1): 4 above, [1,2): 3 above, [2,5): 1 above -> 4*1 + 3*1 + 1*3 = 10 = 1 + 2 + 2 + 5
    a = area_under_ccdf([2.0, 5.0, 1.0, 2.0])
    assert a == {"area": 10.0, "area_normalized": 2.5, "n": 4.0}


def test_area_with_negative_returns_is_signed():
    # Reacher-like returns -3, -1, 2, by hand: integral_0^inf #{R > x} dx = 1 * 2 = 2;
    # integral_-inf^0 #{R <= x} dx: x in [-3,-1): 1 at or below, [-1,0): 2 -> 1*2 + 2*1 = 4; area = 2 - 4 = -2
    a = area_under_ccdf([-3.0, -1.0, 2.0])
    assert a["area"] == pytest.approx(-2.0)
    assert a["area_normalized"] == pytest.approx(-2.0 / 3)


def test_area_reference_shifts_the_origin():
    # from the random policy's return -10: sum(R - (-10)) = 7 + 9 + 12 = 28
    assert area_under_ccdf([-3.0, -1.0, 2.0], reference=-10.0)["area"] == pytest.approx(28.0)


def test_grid_integral_matches_closed_form():
    rng = np.random.default_rng(0)
    r = rng.normal(300.0, 120.0, size=57)
    lo = min(0.0, r.min())
    grid = np.concatenate([[lo], np.sort(r), [r.max() + 1.0]])
    grid = np.unique(grid)
    assert area_on_grid(r, grid) == pytest.approx(float(np.sum(r - lo)), rel=1e-12)
    assert area_on_grid(r, grid, normalized=True) == pytest.approx(float(np.mean(r - lo)), rel=1e-12)


def test_grid_integral_bounded_range_by_hand():
    # returns 1, 2, 2, 5 on thresholds [1.5, 3]: 3 above on [1.5, 2), 1 above on [2, 3) -> 3*0.5 + 1*1
    assert area_on_grid([1.0, 2.0, 2.0, 5.0], [1.5, 2.0, 3.0]) == pytest.approx(0.5 * 3 + 1.0 * 1)


def test_pool_returns_uses_common_budget():
    seed0 = ([1000, 2000, 3000], [10.0, 20.0, 30.0])
    seed1 = ([1000, 2000], [11.0, 21.0])  # stopped earlier: budget = 2000
    assert common_step_budget([seed0[0], seed1[0]]) == 2000.0
    np.testing.assert_allclose(pool_returns([seed0, seed1]), [10.0, 20.0, 11.0, 21.0])
    np.testing.assert_allclose(pool_returns([seed0, seed1], step_budget=1000), [10.0, 11.0])
    assert area_under_ccdf(pool_returns([seed0, seed1]))["area"] == pytest.approx(62.0)


def test_stats_are_namespaced():
    st = ccdf_stats([1.0, 2.0, 3.0])
    assert set(st) == {"ccdf/area", "ccdf/area_normalized", "ccdf/n", "ccdf/mean", "ccdf/median", "ccdf/max"}
    assert st["ccdf/area"] == 6.0 and st["ccdf/median"] == 2.0


def test_errors_say_what_and_how():
    with pytest.raises(CCDFError, match="no returns to summarise: expected at least one"):
        area_under_ccdf([])
    with pytest.raises(CCDFError, match=r"NaN/inf values \[nan\]"):
        survival([1.0, float("nan")], [0.0])
    with pytest.raises(CCDFError, match="run 0: 2 steps but 3 returns"):
        pool_returns([([1, 2], [1.0, 2.0, 3.0])])
    with pytest.raises(CCDFError, match="run 1 has no evaluation point"):
        common_step_budget([[1, 2], []])
    with pytest.raises(CCDFError, match="returns at steps <= 5"):
        pool_returns([([10, 20], [1.0, 2.0])], step_budget=5)
    with pytest.raises(CCDFError, match="strictly increasing"):
        area_on_grid([1.0], [2.0, 1.0])
