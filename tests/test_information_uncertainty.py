"""The bound on the damage degree with the model uncertainty as random parameters
(fdf_fmu/flight/information.py) against independent constructions: central differences
of the truth simulation of perturbed plants, the dense generalised-least-squares
information with the model error's covariance, and a Monte-Carlo of that estimator on
plants drawn as the campaigns draw them (uniform, not Gaussian, errors)."""

from dataclasses import replace

import numpy as np
import pytest

from fdf_fmu.errors import ScenarioError
from fdf_fmu.flight import paper_scenario, scenario_inputs, sensor_noise, simulate_plants
from fdf_fmu.flight.information import (fault_degree_bound, parameter_sensitivities,
                                        scenario_degree_bound, smallest_detectable_degree)
from fdf_fmu.flight.scenario import perturbed_model
from fdf_fmu.model import load_model

LHT = "left_horizontal_tail"


def entries(model):
    air = model.aircraft_model()
    return [(w, i, j) for w, M in (("A", air.A), ("B", air.B)) for i, j in zip(*np.nonzero(M))]


def moved(model, which, i, j, rel):
    """The model with airframe entry (i, j) of A or B scaled by 1 + rel."""
    air = model.aircraft_model()
    M = getattr(air, which).copy()
    M[i, j] *= 1 + rel
    return model.with_aircraft(air.with_matrices(**{which: M}))


def truth_parameter_sensitivities(model, U, h, eps=1e-5):
    """∂y/∂ε per airframe entry by central differences of the plant simulation."""
    plants = [moved(model, w, i, j, s * eps) for w, i, j in entries(model) for s in (1, -1)]
    _, Y = simulate_plants(plants, np.broadcast_to(U, (len(plants), *U.shape)).copy(), h,
                           [(None, 0.0, np.inf)] * len(plants))
    return np.moveaxis((Y[0::2] - Y[1::2]) / (2 * eps), 0, 2)


@pytest.fixture(scope="module")
def flight(detector):
    sc = paper_scenario(duration=7.0)
    _, U = scenario_inputs(sc, detector.model)
    return sc, U, np.asarray(detector.settings.output_noise_std)


@pytest.mark.parametrize("name", ["fighter_h0.5km_ma0.6", "fighter_h0.5km_ma0.6_fbw"])
def test_parameter_sensitivities_are_central_differences_of_the_truth(name):
    """Positions and, with actuator states, commands."""
    model = load_model(name)
    sc = paper_scenario(duration=4.0)
    _, U = scenario_inputs(sc, model)
    labels, T = parameter_sensitivities(model, U, sc.step_size, level=0.005)
    ref = truth_parameter_sensitivities(model, U, sc.step_size) * 0.005 / np.sqrt(3)
    assert len(labels) == len(entries(model)) == T.shape[2]
    assert labels[0].startswith("A[") and labels[-1].startswith("B[")
    assert np.abs(ref).max() > 1e-6
    # central differences are exact up to O(eps²) of a quadratic-and-higher response
    assert np.allclose(T, ref, rtol=0, atol=1e-6 * np.abs(ref).max())


def test_information_is_the_dense_gls_information_with_the_model_error_covariance(
        detector, flight):
    sc, U, std = flight
    model, h = detector.model, sc.step_size
    t0, t1 = 5.0, 6.0
    k = slice(500, 601)
    S = fault_degree_bound(model, U, h, {LHT: 5.0}, std, t_start=t0, t_end=t1)
    T = truth_parameter_sensitivities(model, U, h)[k] * 0.005 / np.sqrt(3)
    s = simulate_plants([model] * 2, np.array([U, U]), h,
                        [(LHT, 1.0, 5.0), (None, 0.0, np.inf)])[1]
    s = (s[0] - s[1])[k].reshape(-1)
    Tm = T.reshape(len(s), -1)
    cov = np.diag(np.tile(std ** 2, k.stop - k.start)) + Tm @ Tm.T
    F = s @ np.linalg.solve(cov, s)
    b = fault_degree_bound(model, U, h, {LHT: 5.0}, std, t_start=t0, t_end=t1,
                           model_uncertainty=0.005)
    assert b.model_uncertainty == 0.005
    assert b.information[0, 0] == pytest.approx(F, rel=1e-6)
    # the uncertainty costs information here, by more than round-off
    assert b.std[0] > 1.05 * S.std[0]
    # with the initial state unknown too: the GLS information after projecting it out
    bn = fault_degree_bound(model, U, h, {LHT: 5.0}, std, t_start=t0, t_end=t1,
                            nuisances=("initial_state",), model_uncertainty=0.005)
    free = simulate_plants([model] * model.n_states,
                           np.zeros((model.n_states, k.stop - k.start, model.n_inputs)), h,
                           [(None, 0.0, np.inf)] * model.n_states, np.eye(model.n_states))[1]
    X = (np.moveaxis(free, 0, 2) / std[None, :, None]).reshape(len(s), -1)
    W = np.diag(np.tile(1 / std, k.stop - k.start))
    # whiten by the noise, then the nuisance is flat and the model error Gaussian
    Ci = np.linalg.inv(np.eye(len(s)) + W @ Tm @ Tm.T @ W)
    sw = W @ s
    Fn = sw @ Ci @ sw - sw @ Ci @ X @ np.linalg.solve(X.T @ Ci @ X, X.T @ Ci @ sw)
    assert bn.information[0, 0] == pytest.approx(Fn, rel=1e-6)
    assert bn.std[0] > b.std[0]


def test_gls_on_uniformly_perturbed_plants_attains_the_bound(detector, flight):
    """300 plants drawn as the campaigns draw them (each entry of A and B off by
    U[-0.5 %, 0.5 %]), each with its own noise; the degree fitted by GLS with the model
    error's covariance (from finite differences) over 1 s after the onset."""
    sc, U, std = flight
    model, h, Z = detector.model, sc.step_size, 0.1
    k = slice(500, 601)
    draws = range(300)
    plants = [perturbed_model(model, 0.005, 7000 + d) for d in draws]
    _, Y = simulate_plants(plants, np.broadcast_to(U, (len(plants), *U.shape)).copy(), h,
                           [(LHT, Z, 5.0)] * len(plants))
    _, Y0 = simulate_plants([model] * 2, np.array([U, U]), h,
                            [(LHT, 1.0, 5.0), (None, 0.0, np.inf)])
    s = (Y0[0] - Y0[1])[k].reshape(-1)  # the response to unit damage
    T = (truth_parameter_sensitivities(model, U, h)[k] * 0.005 / np.sqrt(3)).reshape(len(s), -1)
    cov = np.diag(np.tile(std ** 2, k.stop - k.start)) + T @ T.T
    noise = np.array([sensor_noise(replace(sc, seed=9000 + d), std)[k] for d in draws])
    data = (Y[:, k] + noise - Y0[1][k][None]).reshape(len(plants), -1)
    w = np.linalg.solve(cov, s)
    Zhat = data @ w / (s @ w)
    b = fault_degree_bound(model, U, h, {LHT: 5.0}, std, t_start=5.0, t_end=6.0,
                           model_uncertainty=0.005)
    matched = fault_degree_bound(model, U, h, {LHT: 5.0}, std, t_start=5.0, t_end=6.0)
    assert b.std[0] > 1.2 * matched.std[0]  # the uncertainty dominates here
    # 300 draws: relative standard error of a std 1/sqrt(598) = 0.04; allow 3.5 of them
    assert Zhat.std(ddof=1) / b.std[0] == pytest.approx(1.0, abs=0.14)
    assert abs(Zhat.mean() - Z) < 4 * b.std[0] / np.sqrt(len(plants))


def test_zero_uncertainty_is_the_matched_bound_and_more_costs_more(detector, flight):
    sc, U, std = flight
    model, h = detector.model, sc.step_size
    matched = fault_degree_bound(model, U, h, {LHT: 5.0}, std)
    assert matched.model_uncertainty == 0.0
    zero = fault_degree_bound(model, U, h, {LHT: 5.0}, std, model_uncertainty=0.0)
    assert np.array_equal(zero.information, matched.information)
    prev = matched.std[0]
    for level in (1e-4, 1e-3, 5e-3, 2e-2):
        b = fault_degree_bound(model, U, h, {LHT: 5.0}, std, model_uncertainty=level)
        assert b.std[0] > prev
        prev = b.std[0]
    tiny = fault_degree_bound(model, U, h, {LHT: 5.0}, std, model_uncertainty=1e-9)
    assert tiny.std[0] == pytest.approx(matched.std[0], rel=1e-9)


def test_scenario_functions_pass_the_level_through(detector):
    sc = paper_scenario()
    d = smallest_detectable_degree(sc, detector, within=3.0, model_uncertainty=0.005)
    assert d.model_uncertainty == 0.005
    for s, z in zip(d.surfaces, d.z_min):
        b = scenario_degree_bound(sc, detector, surfaces=(s,), t_start=sc.fault_onset,
                                  t_end=sc.fault_onset + 3.0, model_uncertainty=0.005)
        assert z == pytest.approx(4.0 * b.std[0], rel=1e-12)


def test_a_bad_level_is_named(detector, flight):
    sc, U, std = flight
    for bad in (-0.01, 1.0, float("nan"), True, "0.005"):
        with pytest.raises(ScenarioError, match=f"model_uncertainty.*{bad!r}"):
            fault_degree_bound(detector.model, U, sc.step_size, {LHT: 5.0}, std,
                               model_uncertainty=bad)
