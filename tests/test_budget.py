"""Which calibration budget item dominates each surface (fdf_fmu/budget.py), checked
against what must hold: biases are nuisances (exactly the noise's evidence), the model
uncertainty's evidence on the calibration flights is the calibration's own largest score,
and an undeclared turbulence is far outside the budget while a declared one is not."""

import numpy as np
import pytest

from fdf_fmu.budget import BUDGET_ITEMS, BUDGET_TURBULENCE, budget_breakdown
from fdf_fmu.errors import ScenarioError

SHORT = dict(seeds=[1000], manoeuvres=("gentle", "hard"), amplitudes=(1.0,), duration=6.0)


def test_biases_at_the_bound_leave_the_noises_evidence(detector):
    b = budget_breakdown(detector, items=("noise", "sensor bias"), **SHORT)
    assert b.items == ("noise", "sensor bias")
    assert b.dominant == b.dominant_within_budget == ("noise",) * len(b.surfaces)  # a tie
    assert np.all(b.evidence[0] > 0)
    # estimated as nuisances, a constant bias of any size changes no fit (Λ); the
    # evidence's scale 1 + κ² E reads the predicted outputs, which the observer moves by
    # a part of the bias: 1e-4 here
    assert np.allclose(b.evidence[1], b.evidence[0], rtol=1e-3)


def test_model_uncertainty_on_the_calibration_flights_is_the_calibrations_largest_score(
        detector):
    """The same fault-free flights as calibrate_diagnosis (seeds, manoeuvres, amplitudes,
    20 s): the largest evidence is the score the calibration recorded and set the
    threshold from."""
    cal = detector.settings.calibration["diagnosis"]
    b = budget_breakdown(detector, items=("model uncertainty",), seeds=cal["seeds"],
                         manoeuvres=cal["manoeuvres"], amplitudes=cal["amplitudes"],
                         duration=cal["duration"], uncertainty=cal["uncertainty"])
    assert b.evidence.max() == pytest.approx(cal["measured"]["largest_score"], rel=1e-9)
    assert b.evidence.max() < b.threshold


def test_turbulence_is_outside_the_budget_until_declared(detector):
    quiet = budget_breakdown(detector, items=("turbulence",), **SHORT)
    declared = budget_breakdown(detector.with_settings(turbulence_rms=BUDGET_TURBULENCE),
                                items=("turbulence",), **SHORT)
    assert quiet.dominant == ("turbulence",) * len(quiet.surfaces)
    assert quiet.dominant_within_budget == (None,) * len(quiet.surfaces)
    assert quiet.evidence.max() > 10 * quiet.threshold
    assert declared.evidence.max() < quiet.evidence.max() / 10


def test_what_does_not_apply_is_named_and_unknown_items_refused(detector):
    b = budget_breakdown(detector, items=("actuator model error", "noise"), **SHORT)
    assert b.items == ("noise",) and "actuator model error" in b.not_applicable
    assert set(b.to_dict()) >= {"surfaces", "items", "evidence", "dominant", "threshold"}
    with pytest.raises(ScenarioError, match="'wind'"):
        budget_breakdown(detector, items=("wind",), **SHORT)
    assert len(BUDGET_ITEMS) == 6


def test_with_declared_latency_biases_still_leave_the_noises_evidence():
    """The fly-by-wire model declares 30 ms and 10 ms of latency: the delay line's first
    samples are its zeros, in which a bias steps in; the windows start after that fill,
    so a bias is again a nuisance: the likelihood ratios (the evidence with no model-error
    scale, κ = 0) are the noise's (before the fix the rudder's went from 4.2 to 7.6 on
    these flights)."""
    from fdf_fmu.detector import load_detector
    fbw = load_detector("fighter_h0.5km_ma0.6_fbw").with_settings(model_error_level=0.0)
    b = budget_breakdown(fbw, items=("noise", "sensor bias"), seeds=[1000, 1001],
                         manoeuvres=("gentle", "rudder_doublet"), amplitudes=(1.5,),
                         duration=3.0)
    assert np.allclose(b.evidence[1], b.evidence[0], rtol=2e-3)


def test_the_actuator_time_scale_nuisance_brings_a_20_percent_error_inside_the_budget():
    """The fly-by-wire detector estimates each actuator's time-scale error: a ±20 %
    error of every time constant then leaves evidence below the threshold (and within
    2 × the noise's on these flights).  Without the nuisance (the same calibration), the
    lag nuisances alone leave several times the threshold: the error is not a lag."""
    from fdf_fmu.detector import load_detector
    fbw = load_detector("fighter_h0.5km_ma0.6_fbw")
    assert fbw.settings.actuator_nuisance_std == 0.2
    short = dict(items=("noise", "actuator model error"), seeds=[1000, 1001],
                 manoeuvres=("pitch_doublet", "roll_doublet"), amplitudes=(1.5,),
                 duration=6.0)
    b = budget_breakdown(fbw, **short)
    noise, actuator = b.evidence
    assert actuator.max() < b.threshold
    assert np.all(actuator <= 2.0 * noise + 1.0)
    without = budget_breakdown(fbw.with_settings(actuator_nuisance_std=0.0), **short)
    assert without.evidence[1].max() > 2.0 * b.threshold
