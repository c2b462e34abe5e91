"""The diagnosis threshold for a stated false-alarm probability (fdf_fmu.false_alarm):
the confirmable score of a flight, the exponential tail and its quantile, against scipy's
distributions and hand-worked sequences."""

import math

import numpy as np
import pytest
from scipy import stats

from fdf_fmu.false_alarm import (TAIL_SHARE, confirmable_scores, false_alarm_threshold,
                                 format_false_alarm, tail_fit)


def test_a_score_confirms_only_what_it_holds_for_the_whole_wait():
    # evaluations every 0.05 s, wait 0.1 s: three evaluations in a row must be above
    times = np.arange(8) * 0.05
    spike = [0, 40, 50, 0, 0, 0, 0, 0]          # two evaluations: never confirmed at 40
    plateau = [0, 30, 35, 32, 0, 0, 0, 0]      # three: confirmed up to their least, 30
    long = [0, 0, 0, 12, 20, 18, 25, 24]       # runs 20-18-25 and 18-25-24: the best is 18
    nothing = [np.nan] * 8                      # never evaluated: no fault
    got = confirmable_scores(np.array([spike, plateau, long, nothing]).T, times, 0.1)
    np.testing.assert_array_equal(got, [0.0, 30.0, 18.0, 0.0])
    # no wait: one evaluation confirms, so it is the largest score
    np.testing.assert_array_equal(
        confirmable_scores(np.array([spike, plateau]).T, times, 0.0), [50.0, 35.0])
    # a wait longer than the flight confirms nothing
    np.testing.assert_array_equal(
        confirmable_scores(np.array([plateau]).T, times, 1.0), [0.0])


def test_confirmable_scores_refuse_misshapen_input():
    with pytest.raises(ValueError, match="evaluations, flights"):
        confirmable_scores(np.zeros((4, 2)), np.arange(3.0), 0.1)
    with pytest.raises(ValueError, match="increase"):
        confirmable_scores(np.zeros((3, 2)), np.array([0.0, 0.1, 0.1]), 0.1)


@pytest.mark.parametrize("p", [1e-3, 1e-4])
def test_the_exponential_tail_finds_an_exponential_quantile(p):
    # excesses over any level of an exponential are exponential: the fit is exact in law,
    # so its 90 % interval must hold the true quantile in most of 40 seeded samples
    loc, scale = 5.0, 2.5
    truth = stats.expon.ppf(1 - p, loc=loc, scale=scale)
    inside, errors = 0, []
    for seed in range(40):
        x = stats.expon.rvs(loc=loc, scale=scale, size=900, random_state=seed)
        fit = tail_fit(x, p)
        inside += fit.interval[0] <= truth <= fit.interval[1]
        errors.append(fit.quantile - truth)
        assert fit.flights == 900 and fit.largest == x.max()
        assert fit.share == pytest.approx(TAIL_SHARE, abs=1 / 900)
    assert inside >= 32, inside                    # 80 % of 40 for a 90 % interval
    assert abs(np.mean(errors)) < 0.1 * (truth - loc), np.mean(errors)


def test_the_tail_of_gumbel_maxima_is_found_too():
    # a maximum over many chi-square-like evaluations is Gumbel: its far tail is
    # exponential with the Gumbel's scale
    mu, beta = 8.0, 2.5
    x = stats.gumbel_r.rvs(loc=mu, scale=beta, size=4000, random_state=7)
    fit = tail_fit(x, 1e-4)
    assert fit.scale == pytest.approx(beta, rel=0.15)
    truth = stats.gumbel_r.ppf(1 - 1e-4, loc=mu, scale=beta)
    assert fit.interval[0] <= truth <= fit.interval[1]
    assert fit.exceedance(fit.quantile) == pytest.approx(1e-4, rel=1e-9)


def test_the_threshold_is_the_pooled_quantile_or_the_floor():
    rng = np.random.default_rng(3)
    calm = stats.expon.rvs(loc=2.0, scale=1.5, size=300, random_state=rng)
    wild = stats.expon.rvs(loc=6.0, scale=2.5, size=300, random_state=rng)
    got = false_alarm_threshold({"calm": calm, "wild": wild}, 1e-4, floor=5.0)
    pooled = tail_fit(np.concatenate([calm, wild]), 1e-4)
    assert got.governed_by == "tail" and got.threshold == pooled.quantile
    # the manoeuvres' own probabilities add up to the pooled one, weighted by flights
    per = {mv: p for mv, _, _, p in got.manoeuvres}
    assert (per["calm"] + per["wild"]) / 2 == pytest.approx(1e-4, rel=1e-9)
    assert per["wild"] > 10 * per["calm"]          # the wild manoeuvre carries the tail
    high = false_alarm_threshold({"calm": calm, "wild": wild}, 1e-4, floor=100.0)
    assert high.governed_by == "floor" and high.threshold == 100.0
    assert high.to_dict()["tail"]["fitted_probability"] < 1e-4
    text = format_false_alarm(got.to_dict())
    assert "probability 0.0001" in text and "wild" in text and "calm" in text


@pytest.mark.parametrize("p", [0.0, -1e-4, TAIL_SHARE, 0.5, math.nan])
def test_a_probability_the_tail_cannot_give_is_refused(p):
    with pytest.raises(ValueError, match="false-alarm probability"):
        tail_fit(np.arange(100.0), p)


def test_too_few_flights_for_a_tail_are_refused():
    with pytest.raises(ValueError, match="at least 25"):
        tail_fit(np.arange(24.0), 1e-4)
    with pytest.raises(ValueError, match="finite"):
        tail_fit(np.r_[np.arange(30.0), np.nan], 1e-4)


def test_the_confirmable_score_is_what_the_kernel_needs_to_name_a_fault():
    """Fly fault-free flights with the threshold out of reach, then again with a
    threshold that a fifth of them exceed: a flight names a fault only if its confirmable
    score is above that threshold (the statistic errs on the side of a false alarm), and
    most of those above it do (measured: 17 of 18)."""
    from fdf_fmu.calibration import confirmable_flight_scores
    from fdf_fmu.detector import load_detector
    from fdf_fmu.flight import Scenario
    from fdf_fmu.masters.inprocess import run_batch
    det = load_detector("f16_lateral_502fts")
    # the documented noise and model uncertainty (beyond them the diagnosis says model
    # mismatch, which is not a fault named)
    flights = [Scenario(manoeuvre=mv, amplitude=a, duration=10.0, noise=1.0, uncertainty=0.005,
                        seed=4_000_000 + 10 * i + j, name="fa")
               for i, mv in enumerate(("gentle", "hard", "multisine"))
               for j, a in enumerate(np.linspace(0.25, 1.5, 30))]
    scores = confirmable_flight_scores(det, flights)
    threshold = float(np.quantile(scores, 0.8))
    assert threshold > 0
    runs = run_batch(flights, det.with_settings(diagnosis_threshold=threshold), record=True)
    named = np.array([np.isin(np.asarray(r.signals["diagnosis"]), (1, 2, 3)).any()
                      for r in runs])
    assert not np.any(named & (scores <= threshold)), scores[named & (scores <= threshold)]
    above = scores > threshold
    assert above.sum() >= 10 and named[above].mean() >= 0.5, (above.sum(), named[above].mean())


def test_calibration_states_its_rate_and_its_level_covers_the_tail_flights():
    """A quick calibration of the F-16's diagnosis: the threshold is the recorded tail's,
    and the model-error level keeps every admissible single-surface evidence of every
    tail flight (each with its own model draw) at or below 25, replayed here from the
    documented seeds through the kernel's raw window fits.  The consistency budget's
    curve holds every window's residual of those flights, so none of them is ever model
    mismatch (their windows' χ² excess is recorded life by life, and reproduced)."""
    from fdf_fmu.calibration import (MIN_DIAGNOSIS_THRESHOLD, TAIL_SEEDS, calibrate_diagnosis,
                                     confirmable_flight_scores)
    from fdf_fmu.detector import load_detector
    from fdf_fmu.flight import Scenario, flight_data
    count = 25
    det = calibrate_diagnosis(load_detector("f16_lateral_502fts"), seeds=[1000], duration=10.0,
                              tail_flights=count, false_alarm_probability=1e-3)
    record = det.settings.calibration["diagnosis"]
    fa = record["false_alarm"]
    assert fa["probability"] == 1e-3 and det.settings.diagnosis_threshold == fa["threshold"]
    assert fa["threshold"] >= MIN_DIAGNOSIS_THRESHOLD
    assert fa["tail"]["flights"] == count * len(record["manoeuvres"])
    kappa, floor = det.settings.model_error_level, det.settings.degree_floor
    budget, exponent = det.settings.consistency_budget, det.settings.consistency_budget_exponent
    largest_evidence, largest_score, excess, codes = 0.0, 0.0, {}, set()
    for i, mv in enumerate(record["manoeuvres"]):
        flights = [Scenario(manoeuvre=mv, amplitude=float(a), duration=10.0, noise=1.0,
                            uncertainty=0.005, seed=TAIL_SEEDS.start + i * count + j,
                            name="tail")
                   for j, a in enumerate(np.linspace(0.25, 1.5, count))]
        largest_score = max(largest_score, confirmable_flight_scores(det, flights).max())
        t, U, _, Y, _ = flight_data(flights, det)
        kernel = det.with_settings(diagnosis_threshold=1e300).kernel(0.01, batch=len(flights))
        for k in range(len(t)):
            o = kernel.step_batch(U[:, k], Y[:, k], 0.01)
            if np.isfinite(o.diagnosis_score).any():
                w = kernel.window_evidence
                evidence = w.evidence / (1.0 + kappa ** 2 * w.energy[..., None])
                ok = w.evaluated[..., None] & (w.degree >= floor) & (w.degree <= 1.0)
                largest_evidence = max(largest_evidence, float(np.max(np.where(ok, evidence, 0))))
                ratio, dof, life, evaluated = w.residual, w.dof, w.life, w.evaluated
                c = 2.0 / (9.0 * dof)  # Wilson-Hilferty's χ² quantile 5σ out
                chi2 = (1.0 - c + 5.0 * np.sqrt(c)) ** 3
                over = ratio - (chi2 + budget * life ** exponent)
                assert not np.any(evaluated & (over > 1e-9)), float(np.max(over[evaluated]))
                for f, e in zip(life[evaluated], (ratio - chi2)[evaluated]):
                    excess[float(f)] = max(excess.get(float(f), -np.inf), float(e))
            codes.update(np.unique(o.diagnosis).tolist())
    # at κ / safety the largest is 25 exactly; at κ it is below, 25 / safety² at most far out
    assert largest_evidence <= MIN_DIAGNOSIS_THRESHOLD * (1 + 1e-9)
    assert largest_score == pytest.approx(fa["tail"]["largest"], rel=1e-12)
    assert codes == {0}  # nominal throughout: no mismatch
    # the budget holds each tail flight's own need, and the rate its tail states
    ctail = record["measured"]["consistency_tail"]
    assert ctail["flights"] == fa["tail"]["flights"]
    assert budget >= max(ctail["quantile"], ctail["largest"], 0.0)
    recorded = record["measured"]["residual_excess"]
    assert sorted(excess) == pytest.approx(recorded["lives"], rel=1e-12)
    assert [excess[f] for f in sorted(excess)] == pytest.approx(recorded["tail"], rel=1e-9)


@pytest.mark.parametrize("options, message", [
    ({"false_alarm_probability": 0.2}, "must be in (0, 0.2), got 0.2"),
    ({"false_alarm_probability": True}, "got True"),
    ({"tail_flights": 24}, "at least 25 flights per manoeuvre, got 24"),
    ({"tail_flights": 30.0}, "got 30.0"),
])
def test_calibrate_refuses_a_bad_rate_or_tail_before_any_flight(options, message, monkeypatch):
    from fdf_fmu import calibration
    from fdf_fmu.detector import load_detector
    from fdf_fmu.errors import ScenarioError

    def no_flight(*args, **kwargs):
        raise AssertionError("a flight was flown before the options were checked")
    monkeypatch.setattr(calibration, "_seed_thresholds", no_flight)
    with pytest.raises(ScenarioError, match=message.replace("(", r"\(").replace(")", r"\)")):
        calibration.calibrate(load_detector("f16_lateral_502fts"), **options)
