"""The consistency bound of a diagnosis window and its calibrated budget: the χ² bound
widened by ``budget · life^exponent``, and the curve calibration fits to the excess of
fault-free windows (fdf_fmu.runtime.diagnosis.consistency_bound,
fdf_fmu.calibration.consistency_budget_shape), against scipy's χ² quantile and
hand-made curves."""

import numpy as np
import pytest
from scipy import stats

from fdf_fmu.calibration import CONSISTENCY_EXPONENTS, consistency_budget_shape
from fdf_fmu.runtime.diagnosis import CONSISTENCY_Z, consistency_bound
from fdf_fmu.runtime.settings import DetectorSettings

LIVES = np.arange(1, 21) / 20.0


@pytest.mark.parametrize("dof", [20, 80, 160, 1000, 5000])
def test_the_chi2_bound_is_the_chi2_quantile(dof):
    """Without a budget the bound is the χ²_dof / dof quantile as far out as
    CONSISTENCY_Z standard normal deviations, within 2 % from 20 dof (scipy's exact
    quantile; the normal approximation 1 + z √(2/dof) is 10 % short at 80)."""
    exact = stats.chi2.isf(stats.norm.sf(CONSISTENCY_Z), dof) / dof
    s = DetectorSettings(consistency_budget=0.0)
    assert consistency_bound(s, float(dof), 1.0) == pytest.approx(exact, rel=0.02)


def test_exponent_zero_is_the_same_budget_at_every_age():
    s = DetectorSettings(consistency_budget=0.3)
    bare = DetectorSettings(consistency_budget=0.0)
    dof = np.array([80.0, 500.0, 980.0])
    for life in (0.05, 0.5, 1.0):
        assert np.allclose(consistency_bound(s, dof, life),
                           consistency_bound(bare, dof, life) + 0.3, rtol=1e-15)


def test_the_budget_grows_as_the_power_of_the_window_life():
    s = DetectorSettings(consistency_budget=4.0, consistency_budget_exponent=3.0)
    dof = 1000.0
    c = 2.0 / (9.0 * dof)
    noise = (1.0 - c + CONSISTENCY_Z * np.sqrt(c)) ** 3  # Wilson-Hilferty
    assert consistency_bound(s, dof, 1.0) == pytest.approx(4.0 + noise, rel=1e-15)
    assert consistency_bound(s, dof, 0.5) == pytest.approx(0.5 + noise, rel=1e-15)
    assert consistency_bound(s, dof, 0.0) == pytest.approx(noise, rel=1e-15)


@pytest.mark.parametrize("p", CONSISTENCY_EXPONENTS)
def test_an_exact_power_law_is_found(p):
    b, exponent = consistency_budget_shape(LIVES, 2.5 * LIVES ** p)
    assert exponent == p and b == pytest.approx(2.5, rel=1e-12)


def test_the_curve_bounds_every_excess_and_is_the_lowest_on_average():
    rng = np.random.default_rng(7)
    excess = 3.0 * LIVES ** 2.6 + rng.uniform(-0.05, 0.05, LIVES.size)
    b, p = consistency_budget_shape(LIVES, excess)
    assert np.all(b * LIVES ** p >= excess - 1e-12)
    mean = np.mean(b * LIVES ** p)
    for q in CONSISTENCY_EXPONENTS:  # any other exponent's bounding curve is higher
        assert np.mean(np.max(np.maximum(excess, 0) / LIVES ** q) * LIVES ** q) >= mean - 1e-12


def test_no_excess_needs_no_budget():
    assert consistency_budget_shape(LIVES, -0.1 * np.ones(LIVES.size)) == (0.0, 0.0)
    assert consistency_budget_shape([], []) == (0.0, 0.0)


def test_a_young_excess_keeps_the_budget_flat():
    """An excess in the youngest windows (noise beyond the χ² bound's 5σ) cannot be
    bounded by a steep curve that is still low at the end: the flat budget is lowest."""
    excess = np.where(LIVES < 0.1, 0.2, 0.1)
    assert consistency_budget_shape(LIVES, excess) == (pytest.approx(0.2), 0.0)


@pytest.mark.parametrize("lives", [[0.0, 0.5], [0.5, 1.5], [np.nan]])
def test_lives_outside_a_window_are_refused(lives):
    with pytest.raises(ValueError, match="window lives must be in"):
        consistency_budget_shape(lives, np.ones(len(lives)))
