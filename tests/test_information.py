"""The Cramér-Rao bound of the damage degrees (fdf_fmu/flight/information.py) against
independent constructions: finite differences of the truth simulation (exact, the
outputs being linear in Z), a Monte-Carlo of the oracle least-squares estimator, scipy's
least-squares covariance of the augmented regression, and the isolability module."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg

from fdf_fmu.errors import ModelError, ScenarioError
from fdf_fmu.flight import paper_scenario, scenario_inputs, sensor_noise, simulate_plants
from fdf_fmu.flight.information import (damage_sensitivities, estimate_bounds,
                                        fault_degree_bound, scenario_degree_bound,
                                        smallest_detectable_degree, why_not_a_bound)

LHT, RAIL = "left_horizontal_tail", "right_aileron"


@pytest.fixture(scope="module")
def short_flight(detector):
    """The paper's manoeuvre over 8 s: commands, step, noise std."""
    sc = paper_scenario(duration=8.0)
    _, U = scenario_inputs(sc, detector.model)
    return sc, U, np.asarray(detector.settings.output_noise_std)


def truth_sensitivity(model, U, h, surface, onset):
    """∂y/∂Z from the truth simulation: y(Z = 1) - y(Z = 0), exact for a linear plant."""
    _, Y = simulate_plants([model] * 2, np.array([U, U]), h,
                           [(surface, 1.0, onset), (None, 0.0, np.inf)])
    return Y[0] - Y[1]


def truth_free_response(model, n):
    """Outputs of the unforced plant from each unit initial state, (n, m_y, n_states)."""
    X0 = np.eye(model.n_states)
    _, Y = simulate_plants([model] * model.n_states, np.zeros((model.n_states, n,
                                                                model.n_inputs)), 0.01,
                           [(None, 0.0, np.inf)] * model.n_states, X0)
    return np.moveaxis(Y, 0, 2)


def window(t0, t1, h, N):
    return slice(int(round(t0 / h)), min(int(round(t1 / h)) + 1, N))


def test_sensitivities_and_information_equal_finite_differences_of_the_truth(detector,
                                                                            short_flight):
    sc, U, std = short_flight
    model, h = detector.model, sc.step_size
    # one onset on a sample, one strictly inside a step (split exactly by the plant)
    faults = [(LHT, 5.0), (RAIL, 4.0037)]
    s = damage_sensitivities(model, U, h, faults)
    ref = np.stack([truth_sensitivity(model, U, h, f, t) for f, t in faults], axis=2)
    assert np.abs(ref).max() > 1e-3  # the manoeuvre moves both surfaces
    assert np.allclose(s, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    assert np.all(s[:400, :, 1] == 0) and np.any(s[401, :, 1] != 0)
    # linearity of the truth in Z, the premise of the exact information
    _, Y = simulate_plants([model] * 2, np.array([U, U]), h,
                           [(LHT, 0.37, 5.0), (None, 0.0, np.inf)])
    assert np.allclose(Y[0] - Y[1], 0.37 * ref[:, :, 0], rtol=0, atol=1e-13)
    b = fault_degree_bound(model, U, h, faults, std, t_start=4.5, t_end=7.5)
    w = ref[window(4.5, 7.5, h, len(U))] / std[None, :, None]
    F = np.einsum("kyi,kyj->ij", w, w)
    assert b.n_samples == 301 and (b.t_start, b.t_end) == (4.5, 7.5)
    assert np.allclose(b.information, F, rtol=1e-9)
    assert np.allclose(b.std, np.sqrt(np.diag(np.linalg.inv(F))), rtol=1e-9)


def test_oracle_least_squares_attains_the_bound(detector):
    """200 seeded flights of the paper's damage; the oracle (onset and initial state
    known) fits both the left tail and the right aileron by least squares of
    y - y(Z = 0) on the truth sensitivities."""
    sc = paper_scenario(duration=9.0)
    model, h = detector.model, sc.step_size
    _, U = scenario_inputs(sc, model)
    std = np.asarray(detector.settings.output_noise_std)
    _, Y = simulate_plants([model] * 2, np.array([U, U]), h,
                           [(LHT, sc.fault_degree, 5.0), (None, 0.0, np.inf)])
    k = window(5.0, 8.29, h, len(U))
    X = np.stack([truth_sensitivity(model, U, h, f, 5.0) for f in (LHT, RAIL)], axis=2)
    X = (X[k] / std[None, :, None]).reshape(-1, 2)
    seeds = range(200)
    noise = np.array([sensor_noise(replace(sc, seed=s), std)[k] for s in seeds])
    data = ((Y[0, k] - Y[1, k])[None] + noise) / std  # (seeds, samples, m_y)
    Zhat = np.linalg.lstsq(X, data.reshape(len(seeds), -1).T, rcond=None)[0]
    b = scenario_degree_bound(sc, detector, surfaces=(LHT, RAIL), t_end=8.29)
    # sample std of 200 draws: relative standard error 1/sqrt(2·199) = 0.05; allow 3 of them
    assert np.allclose(Zhat.std(axis=1, ddof=1) / b.std, 1.0, atol=0.15)
    # unbiased: the mean within 4 standard errors of the truth
    assert np.all(np.abs(Zhat.mean(axis=1) - [sc.fault_degree, 0.0]) < 4 * b.std / np.sqrt(200))


@pytest.mark.parametrize("t_start", [5.0, 5.8])
def test_nuisance_bound_is_the_least_squares_covariance_of_the_augmented_regression(
        detector, short_flight, t_start):
    sc, U, std = short_flight
    model, h = detector.model, sc.step_size
    faults = [(LHT, 5.0), (RAIL, 5.0)]
    k = window(t_start, 7.0, h, len(U))
    n = k.stop - k.start
    S = np.stack([truth_sensitivity(model, U, h, f, t) for f, t in faults], axis=2)[k]
    free = truth_free_response(model, n)
    bias = np.broadcast_to(np.eye(model.n_outputs), (n, model.n_outputs, model.n_outputs))
    plain = fault_degree_bound(model, U, h, faults, std, t_start=t_start, t_end=7.0)
    previous = plain.std
    for nuisances, cols in ((("initial_state",), [S, free]),
                            (("initial_state", "sensor_bias"), [S, free, bias])):
        X = (np.concatenate(cols, axis=2) / std[None, :, None]).reshape(n * len(std), -1)
        # covariance of the least-squares coefficients of white unit noise: X⁺ X⁺ᵀ
        pinv = scipy.linalg.lstsq(X, np.eye(X.shape[0]))[0]
        cov = (pinv @ pinv.T)[:2, :2]
        b = fault_degree_bound(model, U, h, faults, std, t_start=t_start, t_end=7.0,
                               nuisances=nuisances)
        assert b.nuisances == nuisances
        assert np.allclose(np.linalg.inv(b.information), cov, rtol=1e-6)
        assert np.allclose(b.std, np.sqrt(np.diag(cov)), rtol=1e-6)
        # an unknown nuisance can only cost information
        assert np.all(b.std >= previous * (1 - 1e-12)) and np.any(b.std > 1.01 * previous)
        previous = b.std


def test_bound_follows_noise_and_excitation_linearly(detector, short_flight):
    sc, U, std = short_flight
    model, h = detector.model, sc.step_size
    base = fault_degree_bound(model, U, h, {LHT: 5.0}, std)
    assert np.allclose(fault_degree_bound(model, U, h, {LHT: 5.0}, 3 * std).std, 3 * base.std,
                       rtol=1e-12)
    assert np.allclose(fault_degree_bound(model, 2 * U, h, {LHT: 5.0}, std).std,
                       base.std / 2, rtol=1e-12)
    # more data never loses information
    longer = fault_degree_bound(model, U, h, {LHT: 5.0}, std, t_start=4.0)
    shorter = fault_degree_bound(model, U, h, {LHT: 5.0}, std, t_end=6.0)
    assert longer.std[0] == pytest.approx(base.std[0], rel=1e-12)  # nothing before the onset
    assert shorter.std[0] > base.std[0]


def test_a_surface_that_never_moves_has_no_bound(detector, short_flight):
    sc, U, std = short_flight
    model, h = detector.model, sc.step_size
    still = U.copy()
    still[:, model.input_index(RAIL)] = 0.0
    pair = fault_degree_bound(model, still, h, {LHT: 5.0, RAIL: 5.0}, std)
    alone = fault_degree_bound(model, still, h, {LHT: 5.0}, std)
    assert np.isinf(pair.std[1])
    assert pair.std[0] == pytest.approx(alone.std[0], rel=1e-9)
    assert np.isinf(fault_degree_bound(model, still, h, {RAIL: 5.0}, std).std[0])


def test_damage_the_unknown_state_explains_has_no_bound(detector):
    """A surface that stopped moving before the window: with the state at the window's
    start unknown, what its damage did is a free response the state explains, so the
    window holds no information on Z and the bound is infinite (it was the round-off of
    the projection, about 1e-28, giving a 'bound' of 4e13)."""
    model, h = detector.model, 0.01
    std = np.asarray(detector.settings.output_noise_std)
    U = np.zeros((800, model.n_inputs))
    U[100:120, model.input_index(LHT)], U[120:140, model.input_index(LHT)] = 0.05, -0.05
    assert np.isfinite(fault_degree_bound(model, U, h, {LHT: 0.5}, std, t_start=1.5).std[0])
    for nuisances in (("initial_state",), ("initial_state", "sensor_bias")):
        b = fault_degree_bound(model, U, h, {LHT: 0.5}, std, t_start=1.5, nuisances=nuisances)
        assert np.isinf(b.std[0]) and b.information[0, 0] == 0.0, (nuisances, b.std)
    # a window the surface still moves in keeps its bound
    moving = fault_degree_bound(model, U, h, {LHT: 0.5}, std, t_start=1.2,
                                nuisances=("initial_state",))
    assert 0 < moving.std[0] < 0.1


def test_a_bound_that_says_nothing_of_the_degree_is_named():
    """A bound on std(Z) is one where it is finite and at most 1 (a degree lies in
    [0, 1]); else why not; nan (none computed) is left to the caller."""
    assert why_not_a_bound(0.0014) is None and why_not_a_bound(1.0) is None
    assert why_not_a_bound(float("nan")) is None
    assert "not excited" in why_not_a_bound(float("inf"))
    assert "above 1" in why_not_a_bound(3.4e12)


def test_agrees_with_the_isolability_module(detector, short_flight):
    from fdf_fmu.isolability import isolability
    sc, U, std = short_flight
    model, h = detector.model, sc.step_size
    iso = isolability(model, U, h, std, onset_index=500)
    for surface in model.input_names:
        b = fault_degree_bound(model, U, h, {surface: 5.0}, std)
        i = model.input_index(surface)
        assert b.information[0, 0] == pytest.approx(iso.fisher[i, i], rel=1e-10)


def test_the_issues_numbers_on_the_paper_flight(detector):
    """Issue 11 (an independent prototype): the bound on std(Z) is 0.00049 from the onset
    to the end and 0.00084 to 3 s after the isolation at 5.29 s."""
    sc = paper_scenario()
    assert scenario_degree_bound(sc, detector).std[0] == pytest.approx(0.00049, abs=5e-6)
    assert scenario_degree_bound(sc, detector, t_end=8.29).std[0] == pytest.approx(0.00084,
                                                                                   abs=5e-6)


def test_smallest_detectable_degree_is_snr_times_the_single_fault_bound(detector):
    sc = paper_scenario(amplitude=1.0)
    d = smallest_detectable_degree(sc, detector, snr=4.0, within=3.0,
                                   nuisances=("initial_state",))
    assert d.surfaces == tuple(detector.model.input_names)
    for s, z in zip(d.surfaces, d.z_min):
        b = scenario_degree_bound(sc, detector, surfaces=(s,), t_end=8.0,
                                  nuisances=("initial_state",))
        assert z == pytest.approx(4.0 * b.std[0], rel=1e-12)
        assert z == pytest.approx(b.smallest_detectable(4.0)[0], rel=1e-12)


def test_bad_input_is_named(detector, short_flight):
    sc, U, std = short_flight
    model, h = detector.model, sc.step_size
    with pytest.raises(ModelError, match="'elevon'"):
        fault_degree_bound(model, U, h, {"elevon": 5.0}, std)
    for kw, value in (("t_end", 9.5), ("t_start", -1.0), ("t_end", float("nan"))):
        with pytest.raises(ScenarioError, match=f"{kw}.*{value!r}"):
            fault_degree_bound(model, U, h, {LHT: 5.0}, std, **{kw: value})
    with pytest.raises(ScenarioError, match="holds no sample"):
        fault_degree_bound(model, U, h, {LHT: 5.0}, std, t_start=6.0, t_end=5.0)
    with pytest.raises(ScenarioError, match="onset.*12.0"):
        fault_degree_bound(model, U, h, {LHT: 12.0}, std)
    for bad in (0.0, -1e-3, float("inf")):
        noise = std.copy()
        noise[2] = bad
        with pytest.raises(ScenarioError, match=f"{model.output_names[2]!r}.*{bad!r}"):
            fault_degree_bound(model, U, h, {LHT: 5.0}, noise)
    with pytest.raises(ScenarioError, match="one value per output"):
        fault_degree_bound(model, U, h, {LHT: 5.0}, std[:3])
    with pytest.raises(ScenarioError, match="'bias'"):
        fault_degree_bound(model, U, h, {LHT: 5.0}, std, nuisances=("bias",))
    with pytest.raises(ScenarioError, match="noise must be > 0.*0.0"):
        scenario_degree_bound(replace(sc, noise=0.0), detector)
    with pytest.raises(ScenarioError, match="no damaged surface"):
        scenario_degree_bound(replace(sc, fault_surface=None), detector)
    with pytest.raises(ScenarioError, match="signal-to-noise.*-4"):
        smallest_detectable_degree(sc, detector, snr=-4)


def test_estimate_bounds_are_the_flights_own(detector):
    """Beside an estimate: the bound of the flight's fault from the onset and from the
    isolation (state unknown there); a second fault is unknown too; nan without a fault,
    without noise, or without an isolation."""
    sc = paper_scenario()
    b = estimate_bounds(sc, detector, 5.24)
    assert b["bound"] == pytest.approx(scenario_degree_bound(sc, detector).std[0], rel=1e-12)
    assert b["bound_from_isolation"] == pytest.approx(scenario_degree_bound(
        sc, detector, t_start=5.24, nuisances=("initial_state",)).std[0], rel=1e-12)
    assert np.isnan(estimate_bounds(sc, detector, None)["bound_from_isolation"])
    assert np.isnan(estimate_bounds(sc, detector, float("nan"))["bound_from_isolation"])
    for other in (replace(sc, fault_surface=None), replace(sc, noise=0.0)):
        assert all(np.isnan(v) for v in estimate_bounds(other, detector, 5.24).values())
    double = replace(sc, extra_faults=((RAIL, 0.3, 5.0),))
    joint = fault_degree_bound(detector.model, scenario_inputs(sc, detector.model)[1],
                               sc.step_size, [(LHT, 5.0), (RAIL, 5.0)],
                               np.asarray(detector.settings.output_noise_std))
    assert estimate_bounds(double, detector)["bound"] == pytest.approx(joint.std[0], rel=1e-12)
    assert joint.std[0] > b["bound"]
    # a second fault of degree 0 is no unknown
    assert estimate_bounds(replace(sc, extra_faults=((RAIL, 0.0, 5.0),)), detector)["bound"] \
        == pytest.approx(b["bound"], rel=1e-12)
    end = (sc.steps - 1) * sc.step_size
    # an onset after the last sample is refused by name, not answered as a bound of nothing
    for late in (replace(sc, extra_faults=((RAIL, 0.3, 99.0),)), replace(sc, duration=4.0)):
        with pytest.raises(ScenarioError, match="is not inside the flight"):
            estimate_bounds(late, detector)
    # an isolation at the last sample leaves no data
    assert np.isnan(estimate_bounds(sc, detector, end)["bound_from_isolation"])
    # effects the bound does not model: none; sensor biases: unknown too, so larger
    for effect in ({"turbulence_rms": 0.01}, {"actuator_lag": 0.005},
                   {"measurement_delay": 0.01}):
        assert np.isnan(estimate_bounds(replace(sc, **effect), detector, 5.24)["bound"])
    biased = estimate_bounds(replace(sc, sensor_bias=0.001), detector, 5.24)
    assert biased["bound"] == pytest.approx(scenario_degree_bound(
        sc, detector, nuisances=("sensor_bias",)).std[0], rel=1e-12)
    assert biased["bound"] > b["bound"]
