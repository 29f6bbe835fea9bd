"""CCDF edge cases: input kinds, grid bounds, error texts, the reference of the stats (rm_discriminator.experiments.ccdf)."""

from __future__ import annotations

import numpy as np
import pytest

from rm_discriminator.experiments.ccdf import (
    CCDFError,
    area_on_grid,
    area_under_ccdf,
    ccdf_stats,
    common_step_budget,
    pool_returns,
)


def test_generators_and_integer_arrays_are_read_as_float_returns():
    # one-shot iterators (not only lists/arrays) are accepted everywhere a series is
    stats = ccdf_stats(r for r in [1, 2, 6])
    assert stats["ccdf/area"] == 9.0 and stats["ccdf/mean"] == 3.0
    assert common_step_budget([(s for s in [10, 30]), (s for s in [20])]) == 20.0
    pooled = pool_returns([((s for s in [10, 20, 30]), (r for r in [1, 2, 3])), ([10, 40], [7, 8])])
    # budget = min(30, 40) = 30: run 0 keeps all three, run 1 keeps the return logged at step 10
    np.testing.assert_array_equal(pooled, [1.0, 2.0, 3.0, 7.0])
    assert pooled.dtype == np.float64  # integer returns come back as float64
    ints = pool_returns([(np.array([1, 2]), np.array([3, 4]))])
    assert ints.dtype == np.float64


def test_a_two_point_grid_is_the_smallest_valid_one():
    # returns 1, 3 on [0, 2]: S = 1 on [0, 2) -> normalised area 2, unnormalised 2 * N = 4
    assert area_on_grid([1.0, 3.0], [0.0, 2.0], normalized=True) == 2.0
    assert area_on_grid([1.0, 3.0], [0.0, 2.0]) == 4.0
    with pytest.raises(CCDFError, match=r"grid of 3 points: expected at least 2 strictly increasing"):
        area_on_grid([1.0], [0.0, 1.0, 1.0])  # a repeated threshold
    with pytest.raises(CCDFError, match=r"grid of 1 points"):
        area_on_grid([1.0], [0.0])


def test_error_texts_name_the_fault_and_the_fix():
    with pytest.raises(CCDFError, match=r"^no returns to summarise: .* before the step budget$"):
        ccdf_stats([])
    with pytest.raises(
        CCDFError, match=r"^returns contain NaN/inf values \[nan, inf, -inf\]: expected finite"
    ):
        ccdf_stats([1.0, np.nan, np.inf, -np.inf, np.nan])  # the first three bad values only
    with pytest.raises(CCDFError, match=r"^invalid reference nan: expected a finite threshold"):
        area_under_ccdf([1.0], reference=float("nan"))
    with pytest.raises(CCDFError, match=r"^no runs to take a common step budget over: expected at least one"):
        common_step_budget([])
    with pytest.raises(
        CCDFError, match=r"^run 1 has no evaluation point: .*train past their first evaluation$"
    ):
        common_step_budget([[1.0], []])
    with pytest.raises(
        CCDFError, match=r"^no runs to pool: expected at least one \(steps, returns\) series$"
    ):
        pool_returns([])


def test_a_single_run_has_its_own_last_step_as_budget():
    assert common_step_budget([[5.0, 2.0]]) == 5.0


def test_stats_use_the_reference():
    # returns 1, 2, 6 against reference 2: area = (1-2) + (2-2) + (6-2) = 3, normalised 1
    stats = ccdf_stats([1.0, 2.0, 6.0], reference=2.0)
    assert stats["ccdf/area"] == 3.0 and stats["ccdf/area_normalized"] == 1.0
    assert stats["ccdf/median"] == 2.0 and stats["ccdf/max"] == 6.0 and stats["ccdf/n"] == 3.0
