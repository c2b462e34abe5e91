"""Truth-plant effects of a scenario (double faults, unmodelled actuator lag, time-scaled
actuators, measurement delay, sensor bias, turbulence), each against an independent
construction; with every effect off the flights are those of the code before them."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from fdf_fmu.detector import load_detector
from fdf_fmu.errors import ScenarioError
from fdf_fmu.flight import Scenario, flight_data, paper_scenario, sensor_noise
from fdf_fmu.model import load_model, model_from_dict

H = 0.01


@pytest.fixture(scope="module")
def det():
    return load_detector()


def _stand_in(model, std=None):
    return SimpleNamespace(model=model, settings=SimpleNamespace(output_noise_std=std))


def _clean(sc, det):
    """Noise-free outputs and the noise of one flight."""
    t, U, X, Y, P = flight_data([sc], det)
    noise = sensor_noise(sc, np.array(det.settings.output_noise_std or
                                      np.zeros(det.model.n_outputs)))
    return U[0], X[0], Y[0] - noise, noise


#: Three seeded random projections (weights uniform in [-1, 1], ``default_rng(20261224)``
#: drawn in this order) of each flight's (U, X, Y) and plant (A, B), as the code before
#: the effects existed (commit 82395aa) computes them.  Projections rather than a digest
#: of the bytes: numpy and scipy releases move the last bit of a simulation (numpy 2.4.6
#: with scipy 1.17.1 changed the digest of that very commit's flights), while any change
#: of a sample beyond round-off moves a projection.
_BEFORE_EFFECTS = {
    "U": [[-1.5483569336765064, -2.3889571860584553, 0.4533445980782823],
          [-3.096713867353013, -4.777914372116911, 0.9066891961565646],
          [-2.1676997071471105, -3.34454006048184, 0.6346824373095952]],
    "X": [[1.7676145392660576, 13.424182144055813, -0.596321806109958],
          [9.620125862763242, 25.2876487217008, -2.3850663273544934],
          [2.88531852018543, 18.670529790211244, -0.7002461968270055]],
    "Y": [[-16.852480374819127, 1.4971493251406653, 5.472774376742796],
          [-32.69916992438753, 3.370787638952149, 9.784222156237902],
          [-24.407565340228754, 2.2044677790769938, 7.787357021425352]],
    "A": [[18.21431102243762, -21.21186151698753, 25.349899533729698],
          [18.192299493262393, -21.189502848430195, 25.318855592641675],
          [18.21431102243762, -21.21186151698753, 25.349899533729698]],
    "B": [[7.762831049237171, -1.2352275498178296, 7.800684446419728],
          [7.818011985606953, -1.255730634828968, 7.824762878969247],
          [7.762831049237171, -1.2352275498178296, 7.800684446419728]],
}


def test_flights_without_effects_are_those_of_the_code_before_them(det):
    # a paper flight, a perturbed off-grid rudder fault and a clean one
    scs = [paper_scenario(), Scenario(manoeuvre="hard", uncertainty=0.005, seed=3,
                                      fault_surface="rudder", fault_degree=0.3, fault_onset=4.005),
           Scenario(manoeuvre="hard", amplitude=0.7, seed=5)]
    t, U, X, Y, P = flight_data(scs, det)
    np.testing.assert_array_equal(t, np.arange(1500) * H)
    rng = np.random.default_rng(20261224)
    arrays = {"U": U, "X": X, "Y": Y, "A": np.array([p.A for p in P]),
              "B": np.array([p.B for p in P])}
    for name, a in arrays.items():
        v = a.reshape(len(scs), -1)
        weights = 2.0 * rng.random((3, v.shape[1])) - 1.0
        np.testing.assert_allclose(v @ weights.T, _BEFORE_EFFECTS[name], rtol=1e-11,
                                   atol=0, err_msg=name)


def test_effect_path_with_neutral_effects_equals_the_plain_path(det):
    sc = paper_scenario(uncertainty=0.01, seed=4)
    neutral = replace(sc, extra_faults=(("rudder", 0.0, 3.0),))  # a zero-degree extra fault
    a, b = flight_data([sc], det), flight_data([neutral], det)
    for x, y in zip(a[:4], b[:4]):
        assert np.max(np.abs(x - y)) <= 1e-13 * max(np.max(np.abs(x)), 1.0)


def _reference_faults(model, U, h, faults):
    """Step by step, each step cut at the onsets inside it; every piece integrated by the
    exponential of [[A, B_eff], [0, 0]] with the columns damaged on that piece."""
    n, m = model.n_states, model.n_inputs
    x = np.zeros(n)
    X = np.zeros((len(U), n))
    cache = {}

    def step_matrix(length, damaged):
        if (length, damaged) not in cache:
            Beff = model.B.copy()
            for s, Z, _ in faults:
                if s in damaged:
                    Beff[:, model.input_index(s)] *= 1 - Z
            M = np.zeros((n + m, n + m))
            M[:n, :n], M[:n, n:] = model.A, Beff
            cache[length, damaged] = scipy.linalg.expm(M * length)
        return cache[length, damaged]

    for k in range(len(U)):
        X[k] = x
        t0, t1 = k * h, (k + 1) * h
        cuts = sorted({t0, t1, *[f[2] for f in faults if t0 < f[2] < t1]})
        for a, b in zip(cuts[:-1], cuts[1:]):
            damaged = tuple(s for s, _, onset in faults if a >= onset - 1e-12)
            E = step_matrix(h if (a, b) == (t0, t1) else b - a, damaged)
            x = E[:n, :n] @ x + E[:n, n:] @ U[k]
    return X


@pytest.mark.parametrize("extra", [(("right_aileron", 0.3, 5.0),),
                                   (("right_aileron", 0.3, 6.237), ("rudder", 0.5, 6.2345)),
                                   (("right_aileron", 0.4, 5.003),)])
def test_double_faults_against_a_piecewise_exact_reference(det, extra):
    sc = paper_scenario(fault_onset=5.003, extra_faults=extra, noise=0.0, duration=8.0)
    U, X, Y, _ = _clean(sc, det)
    faults = [("left_horizontal_tail", 0.2, 5.003), *extra]
    Xref = _reference_faults(det.model, U, H, faults)
    assert np.max(np.abs(X - Xref)) <= 1e-12 * np.max(np.abs(Xref))
    single = _clean(replace(sc, extra_faults=()), det)[1]
    assert np.max(np.abs(X - single)) > 1e-4 * np.max(np.abs(single))  # the second fault acts


def test_unmodelled_actuator_lag_against_scipy_lsim(det):
    tau = 0.02
    sc = paper_scenario(actuator_lag=tau, noise=0.0, duration=6.0, fault_onset=2.0)
    U, X, Y, _ = _clean(sc, det)
    m = det.model
    # independent cascade: every input through 1/(tau s + 1), the damage scaling the
    # lagged left-tail input from the onset (two lsim runs, the second from the state
    # of the first at the onset)
    n, k = m.n_states, m.n_inputs
    A = np.block([[m.A, m.B], [np.zeros((k, n)), -np.eye(k) / tau]])
    B = np.vstack([np.zeros((n, k)), np.eye(k) / tau])
    Bd = B.copy()
    Bd[:, 1] *= 0.8
    Cx = np.hstack([np.eye(n), np.zeros((n, k))])
    t = np.arange(len(U)) * H
    k0 = 200
    _, _, Z1 = scipy.signal.lsim((A, B, Cx, np.zeros((n, k))), U[:k0 + 1], t[:k0 + 1], interp=False)
    _, Y2, _ = scipy.signal.lsim((A, Bd, Cx, np.zeros((n, k))), U[k0:], t[k0:] - t[k0],
                                 X0=Z1[-1], interp=False)
    Yref = np.vstack([Z1[:k0, :n], Y2])
    assert np.max(np.abs(Y - Yref)) <= 1e-9 * np.max(np.abs(Yref))
    assert np.max(np.abs(X - Yref)) <= 1e-9 * np.max(np.abs(Yref))  # X: the model's states


def test_actuator_scale_equals_a_model_with_scaled_actuators():
    base = load_model().to_dict()
    m = model_from_dict({**base, "inputs_are": "commands",
                         "actuators": {"default": {"time_constant": 0.04},
                                       "rudder": {"natural_frequency": 40.0, "damping": 0.7}}})
    slow = model_from_dict({**base, "inputs_are": "commands",
                            "actuators": {"default": {"time_constant": 0.05},
                                          "rudder": {"natural_frequency": 32.0, "damping": 0.7}}})
    sc = paper_scenario(actuator_scale=1.25, noise=0.0, duration=6.0)
    _, _, _, Y, _ = flight_data([sc], _stand_in(m))
    _, _, _, Yref, _ = flight_data([replace(sc, actuator_scale=1.0)], _stand_in(slow))
    assert np.max(np.abs(Y - Yref)) <= 1e-11 * np.max(np.abs(Yref))
    _, _, _, Ynom, _ = flight_data([replace(sc, actuator_scale=1.0)], _stand_in(m))
    assert np.max(np.abs(Y - Ynom)) > 1e-3 * np.max(np.abs(Ynom))
    # one scale per input: the tails and the rudder slower, the ailerons faster
    mixed = model_from_dict({**base, "inputs_are": "commands",
                             "actuators": {"default": {"time_constant": 0.05},
                                           "right_aileron": {"time_constant": 0.032},
                                           "left_aileron": {"time_constant": 0.032},
                                           "rudder": {"natural_frequency": 32.0,
                                                      "damping": 0.7}}})
    per_input = replace(sc, actuator_scale=(1.25, 1.25, 0.8, 0.8, 1.25))
    assert per_input.actuator_error and not replace(sc, actuator_scale=(1.0,) * 5).actuator_error
    _, _, _, Yp, _ = flight_data([per_input], _stand_in(m))
    _, _, _, Ypref, _ = flight_data([replace(sc, actuator_scale=1.0)], _stand_in(mixed))
    assert np.max(np.abs(Yp - Ypref)) <= 1e-11 * np.max(np.abs(Ypref))


def test_measurement_delay_and_bias_shift_and_offset_the_outputs(det):
    sc = paper_scenario(duration=4.0, fault_onset=1.0)
    _, _, Y0, noise = _clean(sc, det)
    delays = (0.0, 0.01, 0.03, 0.0, 0.04)
    bias = (0.001, -0.002, 0.003, 0.0, 0.01)
    _, _, Yd, noise_d = _clean(replace(sc, measurement_delay=delays, sensor_bias=bias), det)
    assert np.array_equal(noise, noise_d)
    for j, d in enumerate(delays):
        s = int(round(d / H))
        assert np.allclose(Yd[:s, j], bias[j], rtol=0, atol=1e-15)  # at rest before t = 0
        assert np.max(np.abs(Yd[s:, j] - bias[j] - Y0[:len(Y0) - s, j])) <= 1e-15
    _, _, Yall, _ = _clean(replace(sc, measurement_delay=0.02), det)
    assert np.max(np.abs(Yall[2:] - Y0[:-2])) <= 1e-15 and np.all(Yall[:2] == 0)


def test_turbulence_has_its_stationary_covariance(det):
    m = det.model
    rms, T = np.radians(2.0), 0.5
    flights = [Scenario(manoeuvre="hard", amplitude=0.0, duration=40.0, noise=0.0, seed=s,
                        turbulence_rms=rms, turbulence_time=T) for s in range(12)]
    _, _, X, Y, _ = flight_data(flights, det)
    assert np.array_equal(Y, X @ m.C.T)  # no noise, no other input: the turbulence alone
    Xs = X[:, 1000:].reshape(-1, m.n_states)  # after 10 s the start has decayed
    # the joint continuous system [x; w_alpha; w_beta] and its stationary covariance
    ia, ib = m.state_names.index("alpha"), m.state_names.index("beta")
    n = m.n_states
    F = np.zeros((n + 2, n + 2))
    F[:n, :n] = m.A
    F[ia, n], F[ib, n + 1] = 1.0, 1.0
    F[n:, n:] = -np.eye(2) / T
    G = np.zeros((n + 2, 2))
    G[n:, :] = np.eye(2) * np.sqrt(2 / T) * rms
    P = scipy.linalg.solve_continuous_lyapunov(F, -G @ G.T)[:n, :n]
    emp = Xs.T @ Xs / len(Xs)
    std = np.sqrt(np.diag(P))
    assert np.allclose(np.sqrt(np.diag(emp)), std, rtol=0.12)
    assert abs(np.mean(Xs[:, ia])) < 0.2 * std[ia]
    # independent streams: the noise of a noisy flight does not change with turbulence
    sc = paper_scenario(duration=3.0, fault_onset=1.0)
    calm, windy = _clean(sc, det), _clean(replace(sc, turbulence_rms=rms), det)
    assert np.array_equal(calm[3], windy[3])
    assert np.max(np.abs(calm[1] - windy[1])) > 0


@pytest.mark.parametrize("changes, message", [
    ({"extra_faults": (("left_horizontal_tail", 0.3, 5.0),)}, "damaged twice"),
    ({"extra_faults": (("ruder", 0.3, 5.0),)}, "no input 'ruder'"),
    ({"extra_faults": (("rudder", 1.3, 5.0),)}, r"degree 1.3 must be in \[0, 1\]"),
    ({"extra_faults": ("rudder",)}, r"extra_faults\[0\] must be \(surface, degree, onset\)"),
    ({"actuator_lag": -0.01}, "actuator_lag must be a finite number >= 0.0, got -0.01"),
    ({"actuator_scale": 1.2}, "actuator_scale = 1.2 needs a model whose inputs are commands"),
    ({"actuator_scale": 0.0}, "actuator_scale of input 'right_horizontal_tail' must be a "
                              "finite number > 0, got 0.0"),
    ({"actuator_scale": (1.0, 1.0, float("nan"), 1.0, 1.0)},
     "actuator_scale of input 'right_aileron' must be a finite number > 0, got nan"),
    ({"actuator_scale": (1.1, 0.9)}, "actuator_scale must be one number or one per input"),
    ({"measurement_delay": 0.015}, r"measurement_delay of output 'alpha' = 0.015 s must be >= 0 "
                                   r"and a multiple of the step 0.01 s"),
    ({"measurement_delay": (0.01, 0.02)}, "one number or one per output"),
    ({"sensor_bias": (0.0, 0.0, float("nan"), 0.0, 0.0)}, "sensor_bias of output 'beta' must be finite"),
    ({"turbulence_rms": float("inf")}, "turbulence_rms must be a finite number"),
    ({"turbulence_time": 0.0}, "turbulence_time must be a finite number > 0.0"),
])
def test_bad_effects_are_refused(det, changes, message):
    with pytest.raises(ScenarioError, match=message):
        replace(paper_scenario(), **changes).validate(det.model)


def test_turbulence_needs_alpha_or_beta():
    toy = model_from_dict({"states": [{"name": "x1", "unit": "rad"}],
                           "inputs": [{"name": "u", "unit": "rad"}],
                           "A": [[-1.0]], "B": [[1.0]], "C": [[1.0]]})
    sc = Scenario(manoeuvre="hard", turbulence_rms=0.01)
    with pytest.raises(ScenarioError, match="needs a state named alpha or beta"):
        sc._validate_effects(toy)
