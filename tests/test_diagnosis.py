"""The hypothesis-tested diagnosis (fdf_fmu.runtime.diagnosis): the regression is exact,
the nuisances are exact, the whitening matches the known noise model, and the decisions
name the right hypothesis."""

import numpy as np
import pytest
import scipy.linalg

from fdf_fmu.detector import load_detector
from fdf_fmu.errors import KernelInputError
from fdf_fmu.flight.plant import flight_data
from fdf_fmu.flight.scenario import Scenario
from fdf_fmu.runtime import diagnosis as dg
from fdf_fmu.runtime.latency import DelayLine


@pytest.fixture(scope="module")
def detector():
    return load_detector()


def _fly(detector, sc, bias=None, seconds=None):
    """The kernel's last output over a flight (Y plus an optional constant bias)."""
    t, U, X, Y, _ = flight_data([sc], detector)
    if bias is not None:
        Y = Y + np.asarray(bias)
    k = detector.kernel(sc.step_size, batch=1)
    n = len(t) if seconds is None else int(round(seconds / sc.step_size))
    for i in range(n):
        o = k.step(U[0, i], Y[0, i], sc.step_size)
    return o


def _surface(detector, name):
    return detector.bank.surfaces.index(name)


@pytest.mark.parametrize("surface,Z", [("rudder", 0.3), ("left_aileron", 0.12)])
def test_noiseless_single_fault_degree_is_exact(detector, surface, Z):
    # fault from t = 0 and no noise: every window's regression holds exactly
    sc = Scenario(manoeuvre="hard", fault_surface=surface, fault_degree=Z, fault_onset=0.0,
                  noise=0.0, duration=6.0)
    o = _fly(detector, sc)
    i = _surface(detector, surface)
    assert o.diagnosis == dg.DIAGNOSIS_SINGLE
    assert np.flatnonzero(o.damaged).tolist() == [i]
    assert o.fault_degree[i] == pytest.approx(Z, abs=1e-6)


def test_the_window_evidence_holds_the_windows_an_evaluation_restarts(detector):
    """What calibration reads is every window as the evaluation saw it: the windows that
    had lived ``diagnosis_window``, which judge the fit of no fault, included, before they
    start afresh.  Noise-free and damaged from t = 0, each evaluated window's rudder
    degree is exact, the full ones too."""
    sc = Scenario(manoeuvre="hard", fault_surface="rudder", fault_degree=0.3, fault_onset=0.0,
                  noise=0.0, duration=1.5 * detector.settings.diagnosis_window + 1.0)
    t, U, X, Y, _ = flight_data([sc], detector)
    k = detector.kernel(sc.step_size, batch=1)
    i = _surface(detector, "rudder")
    full_degrees, restarted = [], 0
    for j in range(len(t)):
        before = k.window_evidence
        o = k.step(U[0, j], Y[0, j], sc.step_size)
        w = k.window_evidence
        if not np.isfinite(o.diagnosis_score).all():
            assert w is before  # between evaluations the last one's evidence stays
            continue
        assert w is not before
        full = w.evaluated[0] & (w.life[0] == 1.0)
        full_degrees += w.degree[0, full, i].tolist()
        if before is not None:  # a full window is young at the next evaluation
            was_full = before.evaluated[0] & (before.life[0] == 1.0)
            restarted += int(np.count_nonzero(was_full))
            assert np.all(w.life[0, was_full] < 0.5)
    assert len(full_degrees) >= 5 and restarted >= 5
    assert np.allclose(full_degrees, 0.3, atol=1e-6), full_degrees


def test_constant_sensor_bias_is_a_nuisance_exactly(detector):
    # the bias columns absorb a constant bias on every output: same degree to round-off
    sc = Scenario(manoeuvre="hard", fault_surface="rudder", fault_degree=0.25, fault_onset=0.0,
                  noise=0.0, duration=6.0)
    bias = np.deg2rad([0.4, -0.3, 0.5, 0.2, -0.45])
    a, b = _fly(detector, sc), _fly(detector, sc, bias=bias)
    i = _surface(detector, "rudder")
    assert b.diagnosis == dg.DIAGNOSIS_SINGLE and b.damaged[i]
    assert b.fault_degree[i] == pytest.approx(a.fault_degree[i], abs=1e-6)
    assert b.fault_degree[i] == pytest.approx(0.25, abs=1e-6)


def test_fault_free_biased_flight_is_nominal(detector):
    sc = Scenario(manoeuvre="hard", noise=1.0, duration=8.0, seed=3)
    o = _fly(detector, sc, bias=np.deg2rad([0.5, 0.5, 0.5, 0.5, 0.5]))
    assert o.diagnosis == dg.DIAGNOSIS_NOMINAL and not o.fault_detected
    assert not o.damaged.any()


def test_noiseless_double_fault_both_degrees_exact(detector):
    sc = Scenario(manoeuvre="hard", fault_surface="left_horizontal_tail", fault_degree=0.3,
                  fault_onset=0.0, noise=0.0, duration=6.0)
    t, U, X, Y, _ = flight_data([sc], detector)
    # the second fault by linearity: y(Z1, Z2) = y(Z1) + y(Z2) - y(0), exact for a linear plant
    sc2 = Scenario(manoeuvre="hard", fault_surface="right_aileron", fault_degree=0.3,
                   fault_onset=0.0, noise=0.0, duration=6.0)
    sc0 = Scenario(manoeuvre="hard", noise=0.0, duration=6.0)
    Y2 = flight_data([sc2], detector)[3]
    Y0 = flight_data([sc0], detector)[3]
    Y = Y + Y2 - Y0
    k = detector.kernel(sc.step_size, batch=1)
    for i in range(len(t)):
        o = k.step(U[0, i], Y[0, i], sc.step_size)
    a, b = _surface(detector, "left_horizontal_tail"), _surface(detector, "right_aileron")
    assert o.diagnosis == dg.DIAGNOSIS_DOUBLE
    assert sorted(np.flatnonzero(o.damaged).tolist()) == sorted([a, b])
    assert o.fault_degree[a] == pytest.approx(0.3, abs=1e-6)
    assert o.fault_degree[b] == pytest.approx(0.3, abs=1e-6)


def test_whitened_innovations_have_the_known_covariance(detector):
    # with sensor noise only, W ε is white with unit covariance (the GLS premise)
    m, s = detector.model, detector.settings
    h = 0.01
    idx = [m.input_index(nm) for nm in detector.bank.surfaces]
    std = np.array(s.output_noise_std)
    dm = dg.DiagnosisModel(m, idx, h, std, 0.0, 0.5, 200, 20, 30)
    sc = Scenario(manoeuvre="hard", noise=1.0, duration=15.0, seed=11)
    t, U, X, Y, _ = flight_data([sc], detector)
    xh = np.zeros(m.n_states)
    E = []
    for k in range(len(t)):
        eps = Y[0, k] - dm.C @ xh - dm.D @ U[0, k]
        E.append(dm.W @ eps)
        xh = dm.Phi @ xh + dm.Gam @ U[0, k] + dm.K @ eps
    E = np.array(E[100:])
    cov = E.T @ E / len(E)
    # a sample covariance of N = 1400 white samples: entries within 5/sqrt(N)
    assert np.abs(cov - np.eye(m.n_outputs)).max() < 5 / np.sqrt(len(E))
    lag1 = E[1:].T @ E[:-1] / len(E)
    assert np.abs(lag1).max() < 5 / np.sqrt(len(E))


def test_kalman_gain_solves_the_riccati_equation(detector):
    m = detector.model
    dm = dg.DiagnosisModel(m, [0, 1], 0.01, np.full(m.n_outputs, 1e-3), 0.03, 0.5, 200, 20, 30)
    # with turbulence the observer has two Gauss-Markov states more, and its gain is the
    # steady-state Kalman predictor's: P = Φ P Φᵀ - Φ P Cᵀ S⁻¹ C P Φᵀ + Q
    assert dm.na == m.n_states + 2
    R = np.eye(m.n_outputs) * 1e-6
    Q = dg._turbulence_covariance(m, 0.01, 0.03, 0.5)
    P = scipy.linalg.solve_discrete_are(dm.Phi.T, dm.C.T, Q, R)
    S = dm.C @ P @ dm.C.T + R
    assert np.allclose(dm.K, dm.Phi @ P @ dm.C.T @ np.linalg.inv(S), rtol=1e-9, atol=1e-12)
    assert np.allclose(dm.W @ S @ dm.W.T, np.eye(m.n_outputs), atol=1e-9)
    assert np.max(np.abs(np.linalg.eigvals(dm.G))) < 1


def test_turbulence_covariance_matches_a_fine_quadrature(detector):
    # Van Loan against a direct quadrature of ∫ e^{Aτ} Qc e^{Aᵀτ} dτ
    m = detector.model
    h, rms, tau = 0.05, 0.04, 0.5
    Q = dg._turbulence_covariance(m, h, rms, tau)
    idx = dg.turbulence_states(m)
    n, nt = m.n_states, len(idx)
    A = np.zeros((n + nt, n + nt))
    A[:n, :n] = m.A
    A[idx, n + np.arange(nt)] = 1.0
    A[n:, n:] = -np.eye(nt) / tau
    Qc = np.zeros_like(A)
    Qc[n:, n:] = np.eye(nt) * 2 * rms ** 2 / tau
    taus = np.linspace(0, h, 2001)
    vals = np.array([scipy.linalg.expm(A * s) @ Qc @ scipy.linalg.expm(A * s).T for s in taus])
    ref = np.trapezoid(vals, taus, axis=0)
    assert np.allclose(Q, ref, rtol=1e-5, atol=1e-14)


def test_the_lag_prior_sits_on_the_lags_only(detector):
    m = detector.model
    idx = [m.input_index(nm) for nm in detector.bank.surfaces]
    std = np.array(detector.settings.output_noise_std)
    args = (m, idx, 0.01, std, 0.0, 0.5, 200, 20, 30, 5)
    dm = dg.DiagnosisModel(*args, True, 0.004)
    lags = m.n_inputs + m.n_outputs
    assert dm.n_nuisance == m.n_states + m.n_outputs + lags
    # free response and biases unpenalised; every input lag and output latency 1/σ²
    assert not dm.nuisance_prior[:m.n_states + m.n_outputs].any()
    assert np.array_equal(dm.nuisance_prior[-lags:], np.full(lags, 1 / 0.004 ** 2))
    assert not dg.DiagnosisModel(*args, True, 0.0).nuisance_prior.any()  # unbounded
    assert not dg.DiagnosisModel(*args, False, 0.004).nuisance_prior.any()  # no lags
    with pytest.raises(KernelInputError, match="lag_nuisance_std = 1e-200 s"):
        detector.with_settings(lag_nuisance_std=1e-200)  # its precision would overflow
    with pytest.raises(KernelInputError, match="lag_nuisance_std = 1e-200 s"):
        detector.kernel(0.01).set_parameter("lag_nuisance_std", 1e-200)  # the FMUs' path


def test_a_detector_file_from_before_the_lag_prior_keeps_its_lags_unbounded(detector,
                                                                            tmp_path):
    import json
    from fdf_fmu.detector import detector_path, load_detector
    data = json.loads(detector_path(detector.model.name).read_text())
    assert data["settings"]["lag_nuisance_std"] == 0.01  # the packaged one has the prior
    del data["settings"]["lag_nuisance_std"]
    old = tmp_path / "old.detector.json"
    old.write_text(json.dumps(data))
    assert load_detector(detector.model, path=old).settings.lag_nuisance_std == 0.0


@pytest.mark.parametrize("lag_std", [0.0, 0.01, 1e-4])
def test_elimination_is_the_penalised_least_squares(lag_std):
    # (M_s, m_s, RSS_0) from the Gram matrix against scipy's least squares on the
    # regression with the prior as pseudo-observations: rows sqrt(P) under the nuisances,
    # zero under the signatures and the innovation
    rng = np.random.default_rng(5)
    n_free, n_lag, q, rows = 4, 3, 3, 200
    nn = n_free + n_lag
    X = rng.standard_normal((rows, nn + q + 1))
    X[:, n_free:nn] *= 30.0  # a lag's regressor is large per second of lag
    X[:, nn - 1] = 0.0  # a lag the manoeuvre never excites: absent, whatever its prior
    prior = np.r_[np.zeros(n_free), np.full(n_lag, 1 / lag_std ** 2 if lag_std else 0.0)]
    dm = type("DM", (), {"n_nuisance": nn, "q": q, "nuisance_prior": prior})()
    Ms, ms, rss0, n_eff = dg._eliminate(dm, X.T @ X)
    # the parameters the fit spends: the trace of the nuisances' hat matrix, the absent
    # lag none
    G = X[:, :nn - 1].T @ X[:, :nn - 1]
    assert n_eff == pytest.approx(np.trace(np.linalg.solve(G + np.diag(prior[:nn - 1]), G)),
                                  rel=1e-7)
    assert n_eff <= nn - 1
    aug = np.vstack([X, np.hstack([np.diag(np.sqrt(prior)), np.zeros((nn, q + 1))])])
    N, rest = aug[:, :nn - 1], aug[:, nn:]  # the absent lag is no regressor
    coef = scipy.linalg.lstsq(N, rest)[0]
    R = rest - N @ coef  # signatures and innovation with the nuisances fitted out
    G = R.T @ R
    assert np.allclose(Ms, G[:q, :q], rtol=1e-7, atol=1e-7 * np.abs(G).max())
    assert np.allclose(ms, G[:q, q], rtol=1e-7, atol=1e-7 * np.abs(G).max())
    assert rss0 == pytest.approx(G[q, q], rel=1e-7)


def test_a_non_finite_window_fails_alone():
    # an overflowed window (nan in its Gram matrix) gets nan, which the step's checksum
    # reports; the other windows of the batch keep their exact elimination
    rng = np.random.default_rng(6)
    nn, q = 5, 2
    X = rng.standard_normal((3, 40, nn + q + 1))
    grams = np.einsum("bri,brj->bij", X, X)
    grams[1, 0, 0] = np.nan
    dm = type("DM", (), {"n_nuisance": nn, "q": q, "nuisance_prior": np.zeros(nn)})()
    Ms, ms, rss0, _ = dg._eliminate(dm, grams)
    assert np.isnan(rss0[1]) and np.isnan(Ms[1]).all()
    for b in (0, 2):
        alone = dg._eliminate(dm, grams[b])
        coef = scipy.linalg.lstsq(X[b, :, :nn], X[b, :, nn:])[0]
        R = X[b, :, nn:] - X[b, :, :nn] @ coef
        assert np.allclose(Ms[b], (R.T @ R)[:q, :q], rtol=1e-7)  # the ridge's 1e-8
        assert np.allclose(Ms[b], alone[0], rtol=1e-12) and rss0[b] == pytest.approx(alone[2])


def test_hypotheses_are_none_singles_pairs():
    assert dg.hypotheses(3) == [(), (0,), (1,), (2,), (0, 1), (0, 2), (1, 2)]


def test_delay_line_aligns_every_column_exactly():
    line = DelayLine([0, 2, 1], n_inputs=2)
    assert line.D == 2 and line.lag.tolist() == [2, 2, 2, 0, 1]
    rng = np.random.default_rng(0)
    # outputs arrive late by their delay: y_j,k = truth_j[k - d_j]
    truth = rng.normal(size=(30, 5))
    arrived = truth.copy()
    for j, d in zip((2, 3, 4), (0, 2, 1)):
        arrived[:, j] = np.concatenate([np.zeros(d), truth[:30 - d, j]])
    buf = line.zeros(1, 5)
    aligned = []
    for k in range(30):
        x, buf = line.push(buf, arrived[k][None])
        aligned.append(x[0])
    aligned = np.array(aligned)
    # every column is the truth at t_(k-D)
    assert np.array_equal(aligned[2:], truth[:28])


def _variant(detector, **keys):
    """The detector on its model with extra model-file keys (actuators, latency)."""
    from fdf_fmu.detector import Detector
    from fdf_fmu.model import model_from_dict
    d = detector.model.to_dict()
    d.update(keys)
    return Detector(model_from_dict(d), detector.bank, detector.settings)


def test_modelled_actuators_keep_the_degree_exact(detector):
    # commands through a 40 ms actuator: the diagnosis runs on the augmented model, exact
    det = _variant(detector, actuators={"default": {"time_constant": 0.04}}, inputs_are="commands")
    assert det.model.n_states == detector.model.n_states + 5
    sc = Scenario(manoeuvre="hard", fault_surface="left_aileron", fault_degree=0.2,
                  fault_onset=0.0, noise=0.0, duration=6.0)
    o = _fly(det, sc)
    i = _surface(det, "left_aileron")
    assert o.diagnosis == dg.DIAGNOSIS_SINGLE and np.flatnonzero(o.damaged).tolist() == [i]
    assert o.fault_degree[i] == pytest.approx(0.2, abs=1e-6)


def test_declared_latency_is_aligned_exactly(detector):
    # alpha and beta arrive 3 steps late in the truth and in the model: exact again; the
    # same flight with the latency left undeclared is not
    det = _variant(detector, measurement_delay={"alpha": 0.03, "beta": 0.03})
    sc = Scenario(manoeuvre="hard", fault_surface="rudder", fault_degree=0.3, fault_onset=0.0,
                  noise=0.0, duration=6.0, measurement_delay=(0.03, 0.0, 0.03, 0.0, 0.0))
    o = _fly(det, sc)
    i = _surface(det, "rudder")
    assert o.diagnosis == dg.DIAGNOSIS_SINGLE and o.damaged[i]
    assert o.fault_degree[i] == pytest.approx(0.3, abs=1e-6)
    undeclared = _fly(detector, sc)
    assert not (undeclared.diagnosis == dg.DIAGNOSIS_SINGLE
                and undeclared.fault_degree[i] == pytest.approx(0.3, abs=1e-6))


def test_a_latency_off_the_step_grid_is_refused(detector):
    from fdf_fmu.errors import FdfError
    det = _variant(detector, measurement_delay={"alpha": 0.015})
    with pytest.raises(FdfError, match="alpha"):
        det.kernel(0.01)


def test_switching_the_diagnosis_off_leaves_the_seed_outputs_unchanged(detector):
    """The threshold calibration runs with the diagnosis off: the seed's residuals,
    measures, thresholds, alarms and isolation are bit for bit those of the full kernel,
    and the diagnosis stays nominal."""
    sc = Scenario(manoeuvre="hard", fault_surface="rudder", fault_degree=0.3, fault_onset=3.0,
                  duration=6.0, seed=11)
    t, U, X, Y, _ = flight_data([sc], detector)
    on, off = detector.kernel(sc.step_size), detector.kernel(sc.step_size)
    off.diagnosis_enabled = False
    seen_fault = False
    for i in range(len(t)):
        a, b = on.step(U[0, i], Y[0, i], sc.step_size), off.step(U[0, i], Y[0, i], sc.step_size)
        for name in ("residual", "residual_measure", "threshold", "alarm", "purity",
                     "input_measure", "seed_isolated_surface", "fault_degree_paper"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert b.diagnosis == dg.DIAGNOSIS_NOMINAL and not np.any(b.damaged)
        seen_fault |= a.diagnosis == dg.DIAGNOSIS_SINGLE
    assert seen_fault and a.seed_isolated_surface > 0  # the flight does exercise both


def test_normalised_residual_of_noise_is_one_in_young_and_old_windows(detector):
    # matched model, noise only, no model error declared: RSS_0 / dof of the oldest
    # evaluated window has mean 1 whatever its length, once the penalised lags count as
    # the parameters they spend (counted as full ones, the 0.2-0.4 s windows read ~1.1)
    det = detector.with_settings(model_error_level=0.0, diagnosis_threshold=1e300,
                                 consistency_budget=1e300)
    manoeuvres = ("gentle", "pitch_doublet", "roll_doublet", "rudder_doublet", "hard",
                  "multisine")
    flights = [Scenario(manoeuvre=manoeuvres[i % 6], amplitude=(0.25, 0.75, 1.5)[i % 3],
                        duration=2.5, seed=40_000 + i) for i in range(96)]
    t, U, X, Y, _ = flight_data(flights, det)
    kernel = det.kernel(0.01, batch=len(flights))
    young, old = [], []
    for k in range(len(t)):
        o = kernel.step_batch(U[:, k], Y[:, k], 0.01)
        if np.isfinite(o.diagnosis_fit).all():  # an evaluation step
            (young if t[k] < 0.4 else old if t[k] > 2.0 else []).append(o.diagnosis_fit)
    young, old = np.concatenate(young), np.concatenate(old)
    assert young.size >= 96 * 3 and old.size >= 96 * 5
    # standard error of either mean below 0.01 (sqrt(2/dof) per window, 96 flights)
    assert np.mean(young) == pytest.approx(1.0, abs=0.03)
    assert np.mean(old) == pytest.approx(1.0, abs=0.02)


def test_each_surface_widens_its_own_error_bar_by_its_weight(detector):
    # the degree's standard error is σ_noise √(1 + (κ_d w_i)² E): weights that all equal w
    # are the level κ_d w, and one surface's weight moves that surface's error bar only
    sc = Scenario(manoeuvre="hard", fault_surface="rudder", fault_degree=0.3, fault_onset=1.0,
                  uncertainty=0.005, seed=8, duration=6.0)
    q = len(detector.bank.surfaces)
    kd = 2e-3
    i = _surface(detector, "rudder")

    def std(level, weights):
        o = _fly(detector.with_settings(degree_model_error_level=level,
                                        degree_model_error_weights=weights), sc)
        assert o.diagnosis == dg.DIAGNOSIS_SINGLE and o.damaged[i]
        return o.fault_degree_std[i], o.fault_degree[i]

    plain, z = std(kd, ())
    assert std(kd / 4, (4.0,) * q) == pytest.approx((plain, z), rel=1e-12)
    noise = std(0.0, ())[0]
    wider = std(kd, tuple(3.0 if k == i else 1.0 for k in range(q)))[0]
    E = ((plain / noise) ** 2 - 1.0) / kd ** 2  # the estimation window's energy
    assert wider == pytest.approx(noise * np.sqrt(1.0 + (3 * kd) ** 2 * E), rel=1e-9)
    other = std(kd, tuple(3.0 if k != i else 1.0 for k in range(q)))[0]
    assert other == pytest.approx(plain, rel=1e-12)  # the others' weights: not its own


@pytest.mark.parametrize("weights, message", [
    ((1.0, -0.5, 1.0, 1.0, 1.0), "degree_model_error_weights must hold finite values >= 0"),
    ((1.0, 1.0), "degree_model_error_weights has 2 values, expected one per monitored"),
    ((1.0, float("nan"), 1.0, 1.0, 1.0), "got nan")])
def test_bad_degree_weights_are_refused_naming_them(detector, weights, message):
    with pytest.raises(KernelInputError, match=message):
        detector.with_settings(degree_model_error_weights=weights)


def test_a_degree_is_valid_only_once_the_damage_is_established():
    from types import SimpleNamespace
    from fdf_fmu.runtime import kernel as K
    s = SimpleNamespace(degree_std_gate=0.02, degree_min_time=0.5)
    g = SimpleNamespace(degree=np.array([[0.014, 0.05, -0.002, 0.3, 0.2]]),
                        std=np.array([[0.015, 0.015, 0.01, 0.03, 0.01]]),
                        est_time=np.array([1.0]), damaged=np.array([[True] * 4 + [False]]))
    assert K._degree_status(g, s).tolist() == [[K.DEGREE_ESTIMATING, K.DEGREE_VALID,
                                                K.DEGREE_OUT_OF_RANGE, K.DEGREE_ESTIMATING,
                                                K.DEGREE_NONE]]


def test_a_wrong_surface_fitted_first_is_never_named(detector):
    # default-campaign flight 1991: a left-tail fault first fitted the right aileron, whose
    # degree 0.014 ± 0.015 passed the 0.02 gate for 0.05 s before the revision.  With the
    # diagnosis settings of before the false-alarm calibration the flight named the wrong
    # surface first; the fit that is not damage (the tail's signature better explained by
    # a degree outside [floor, 1]) now makes those windows model mismatch, unconfirmed,
    # and the aileron is never named
    from fdf_fmu.campaign import load_campaign
    from fdf_fmu.masters.inprocess import run_scenario
    sc = next(s for k, _, s in load_campaign().scenarios() if k == 1991)
    assert (sc.fault_surface, sc.fault_degree, sc.manoeuvre) == ("left_horizontal_tail", 0.3,
                                                                 "multisine")
    before = detector.with_settings(model_error_level=3.0260114785640767e-4,
                                    diagnosis_threshold=30.03380077707986,
                                    consistency_budget=0.3765089293868462)
    r = run_scenario(sc, before)
    status, names = r.signals["fault_degree_status"], r.surface_names
    wrong = [i for i, n in enumerate(names) if n != "left_horizontal_tail"]
    assert not r.signals["damaged"][:, wrong].any()
    assert not (status[:, wrong] == 2).any()
    assert r.summary["degree_statuses"] == {"left_horizontal_tail": 2}
    assert r.summary["degrees"]["left_horizontal_tail"] == pytest.approx(0.3, abs=0.02)


def _fbw_with_second_order_rudder():
    from fdf_fmu.model import load_model, model_from_dict
    d = load_model("fighter_h0.5km_ma0.6_fbw").to_dict()
    d["actuators"] = {**d["actuators"], "rudder": {"natural_frequency": 30.0, "damping": 0.6}}
    return model_from_dict(d)


@pytest.mark.parametrize("h", [0.01, 0.05])
def test_actuator_time_scale_drive_is_the_exact_sampled_sensitivity(h):
    """The drive of an actuator's relative time-scale error, propagated open loop through
    Φ on the nominal state's rate, equals the central difference of the exact ZOH plant
    whose actuator is (1 ± ε) times slower: exact in h (a first-order and a second-order
    actuator, a 50 ms step too), first order in ε only."""
    m = _fbw_with_second_order_rudder()
    dm = dg.DiagnosisModel(m, list(range(m.n_inputs)), h, np.full(m.n_outputs, 1e-3), 0.0,
                           0.5, 200, 20, 30, actuator_std=0.2)
    assert dm.n_act == m.n_inputs
    U = np.random.default_rng(3).normal(0, 0.05, (60, m.n_inputs))
    eps = 1e-5
    for c, (i, _) in enumerate(m.actuator_states()):
        def states(scale):
            acts = list(m.actuators)
            acts[i] = acts[i].time_scaled(scale)
            Phi, Gam = dg.zoh(m.with_actuators(acts).A, m.with_actuators(acts).B, h)
            x, out = np.zeros(m.n_states), []
            for u in U:
                out.append(x)
                x = Phi @ x + Gam @ u
            return np.array(out)
        fd = (states(1 + eps) - states(1 - eps)) / (2 * eps)
        x0, sens, s = states(1.0), [], np.zeros(m.n_states)
        for x, u in zip(x0, U):
            sens.append(s)
            s = dm.Phi @ s + dm.act_drive[c] @ (dm.Ac @ x + dm.Bc @ u)
        # the airframe's states (what the outputs see): a scaled second-order actuator's
        # canonical form holds its rate in other units than (A/c, B/c) would
        n = m.aircraft_model().n_states
        sens, fd = np.array(sens)[:, :n], fd[:, :n]
        scale = np.abs(fd).max()
        assert scale > 0
        assert np.abs(sens - fd).max() <= 1e-6 * scale, (i, np.abs(sens - fd).max() / scale)


def test_the_actuator_prior_sits_on_the_actuator_nuisances_last():
    m = _fbw_with_second_order_rudder()
    args = (m, list(range(m.n_inputs)), 0.01, np.full(m.n_outputs, 1e-3), 0.0, 0.5, 200, 20,
            30, 5)
    dm = dg.DiagnosisModel(*args, True, 0.004, actuator_std=0.25)
    assert dm.n_act == m.n_inputs
    assert np.array_equal(dm.nuisance_prior[-dm.n_act:], np.full(dm.n_act, 1 / 0.25 ** 2))
    lags = slice(m.n_states + m.n_outputs, dm.n_nuisance - dm.n_act)
    assert np.array_equal(dm.nuisance_prior[lags], np.full(m.n_inputs + m.n_outputs,
                                                           1 / 0.004 ** 2))
    unbounded_lags = dg.DiagnosisModel(*args, True, 0.0, actuator_std=0.25).nuisance_prior
    assert np.count_nonzero(unbounded_lags) == dm.n_act
    assert dg.DiagnosisModel(*args, True, 0.004).n_act == 0  # not estimated
    positions = load_detector().model  # no actuators to be wrong
    assert dg.DiagnosisModel(positions, [0, 1], 0.01, np.full(positions.n_outputs, 1e-3),
                             0.0, 0.5, 200, 20, 30, actuator_std=0.2).n_act == 0
    with pytest.raises(KernelInputError, match="actuator_nuisance_std = 1e-200"):
        load_detector().with_settings(actuator_nuisance_std=1e-200)


def test_a_file_calibrated_without_the_actuator_nuisance_keeps_it_off(tmp_path):
    """Its diagnosis was calibrated without the nuisance (the file holds the calibration
    record): loading must not add it; a file saved before any calibration gets the
    default."""
    import json
    from fdf_fmu.detector import detector_path
    data = json.loads(detector_path("fighter_h0.5km_ma0.6_fbw").read_text())
    data["settings"].pop("actuator_nuisance_std", None)
    (tmp_path / "old.json").write_text(json.dumps(data))
    old = load_detector("fighter_h0.5km_ma0.6_fbw", tmp_path / "old.json")
    assert old.settings.actuator_nuisance_std == 0.0
    assert old.kernel(0.01)._diagnosis_model(0.01).n_act == 0
    # a detector saved before calibration (every setting written, no calibration record)
    from fdf_fmu.bank import paper_bank
    from fdf_fmu.calibration import default_noise_std
    from fdf_fmu.detector import new_detector, save_detector
    m = old.model
    save_detector(new_detector(m, paper_bank(), default_noise_std(m)), tmp_path / "new.json")
    data = json.loads((tmp_path / "new.json").read_text())
    assert "diagnosis_threshold" in data["settings"]
    data["settings"].pop("actuator_nuisance_std")
    (tmp_path / "fresh.json").write_text(json.dumps(data))
    fresh = load_detector("fighter_h0.5km_ma0.6_fbw", tmp_path / "fresh.json")
    assert fresh.settings.actuator_nuisance_std == 0.2
    assert fresh.kernel(0.01)._diagnosis_model(0.01).n_act == 5


def test_with_declared_latency_the_estimation_window_starts_after_the_fill():
    """The fly-by-wire model declares 30 ms and 10 ms of latency: the delay line's first
    samples pad the slower outputs with zeros, in which a constant sensor bias steps in.
    The estimation window (the whole fault-free flight, what calibration reads for the
    degree's error bar) starts after that fill, as the windows do, so a bias is a
    nuisance there too: its likelihood ratios are those of the flight without the bias,
    exactly when every regressor is independent of the data (no lag or actuator
    nuisances: theirs are driven by the observer's state, which the bias moves)."""
    fbw = load_detector("fighter_h0.5km_ma0.6_fbw").with_settings(lag_nuisances=0,
                                                                   actuator_nuisance_std=0.0)
    delays = fbw.model.measurement_delays
    sc = Scenario(manoeuvre="gentle", amplitude=1.0, duration=3.0, step_size=0.01, seed=5,
                  measurement_delay=delays)
    t, U, _, Y, _ = flight_data([sc], fbw)
    bias = np.radians([0.5, -0.5, 0.5, 0.5, -0.5])
    fits = []
    for Yb in (Y, Y + bias):
        k = fbw.kernel(0.01, batch=1)
        for i in range(len(t)):
            k.step(U[0, i], Yb[0, i], 0.01)
        fits.append(k.estimation_window_fits())
    (lam0, _), (lam1, _) = fits
    assert np.all(np.isfinite(lam0)) and lam0.max() > 0.5  # noise: about χ²₁
    # to the nuisance ridge's round-off (with the padded samples in: up to 4.6 apart)
    assert np.allclose(lam1, lam0, rtol=1e-5, atol=1e-4)


def test_the_inverse_gram_diagonal_is_scipys():
    """The lags' prior share needs diag((L Lᵀ)⁻¹) of a stack of Cholesky factors."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(7, 3, 10, 10))
    A = A @ np.swapaxes(A, -1, -2) + 1e-3 * np.eye(10)  # conditioned up to about 1e6
    got = dg._inverse_gram_diagonal(np.linalg.cholesky(A))
    ref = np.array([[np.diag(scipy.linalg.inv(a)) for a in row] for row in A])
    assert np.allclose(got, ref, rtol=1e-9, atol=0)


GANGED_CASES = {
    # extra input: (two damage cases that fly the same outputs, the candidates, a single
    # the others cannot impersonate)
    "spoiler": (((("aileron", 0.3), ("rudder", 0.3)), (("spoiler", 0.6),)),
                [True, True, True], ("rudder", 0.3)),
    "lower_rudder": (((("rudder", 0.3), ("lower_rudder", 0.4)), (("rudder", 0.42),)),
                     [False, True, True], ("aileron", 0.3)),
}


@pytest.mark.parametrize("extra", sorted(GANGED_CASES))
def test_a_surface_others_impersonate_is_ambiguous_never_a_confident_single(extra, tmp_path):
    """On the ganged plants (tests/ganged_surfaces.py) two damage cases fly the same
    outputs.  The spoiler, whose signature is half the aileron's plus half the rudder's,
    wins the penalised score over the pair, so without the disjoint-pair rule
    "aileron 0.3 + rudder 0.3" was the spoiler with a valid 0.601.  The lower rudder is
    collinear with the rudder: their pair is not identifiable and the lower alone would
    need Z = 1.4, so without the tie rule "rudder 0.3 + lower 0.4" was the rudder with a
    valid 0.42.  Each is ambiguous over the surfaces involved, never a named single; a
    single the others cannot impersonate is still isolated, and an ambiguity stands
    after the manoeuvre stops."""
    from ganged_surfaces import MOTION_END, ganged_detector, ganged_manoeuvre, ganged_scenario
    from fdf_fmu.masters.inprocess import run_batch
    (case_a, case_b), candidates, (alone, z) = GANGED_CASES[extra]
    det, csv = ganged_detector(extra), ganged_manoeuvre(tmp_path, extra)
    flights = [ganged_scenario(csv, case_a), ganged_scenario(csv, case_b),
               ganged_scenario(csv, ((alone, z),))]
    _, _, _, Y, _ = flight_data(flights, det)
    # the premise, independently of the filter: the two damage cases fly the same outputs
    assert np.max(np.abs(Y[0] - Y[1])) <= 1e-9 * np.max(np.abs(Y[0]))
    assert np.max(np.abs(Y[0] - Y[2])) > 1e-3 * np.max(np.abs(Y[0]))
    first, second, single = run_batch(flights, det, record=True)
    t = first.t
    moving, still = t < MOTION_END, t >= MOTION_END + 1.0
    for r in (first, second):
        code = np.asarray(r.signals["diagnosis"])
        assert not np.any(code == dg.DIAGNOSIS_SINGLE) and not np.any(r.signals["damaged"])
        assert np.any(code[moving] == dg.DIAGNOSIS_AMBIGUOUS)
        assert np.all(code[still] == dg.DIAGNOSIS_AMBIGUOUS)  # no fault does not undo it
        assert r.signals["candidate"][-1].tolist() == candidates
        assert not np.any(np.asarray(r.signals["fault_degree_status"]) == 2)
    code = np.asarray(single.signals["diagnosis"])
    assert code[-1] == dg.DIAGNOSIS_SINGLE
    assert single.signals["damaged"][-1].tolist() == [n == alone for n in single.surface_names]
    assert single.summary["degrees"][alone] == pytest.approx(z, abs=0.02)


def test_a_second_fault_adding_little_evidence_is_still_named():
    """F-16, its Schroeder manoeuvre: aileron 0.44 + rudder 0.29 adds only ~3 % to the
    aileron's evidence (the two signatures correlate), which the old relative pair
    penalty of 0.05 hid (the aileron alone was named, with a valid degree).  Both are
    named at the packaged 0.02, each error bar holding its truth; at 0.05 too since a
    pair, once adopted, is held while its estimation window supports it (before, the
    next deciding window that preferred the aileron undid it)."""
    from fdf_fmu.masters.inprocess import run_batch
    det = load_detector("f16_lateral_502fts")
    assert det.settings.pair_relative_penalty == 0.02
    sc = Scenario(manoeuvre="schroeder", duration=15.0, step_size=0.01, fault_surface="aileron",
                  fault_degree=0.44, fault_onset=3.0, extra_faults=(("rudder", 0.29, 3.0),),
                  noise=1.0, uncertainty=0.005, seed=100, name="weak_second")
    now, before = (run_batch([sc], d, record=True)[0] for d in
                   (det, det.with_settings(pair_relative_penalty=0.05)))
    assert int(now.signals["diagnosis"][-1]) == dg.DIAGNOSIS_DOUBLE
    for name, z in (("aileron", 0.44), ("rudder", 0.29)):
        est, std = now.summary["degrees"][name], now.summary["degree_stds"][name]
        assert abs(est - z) <= 3 * std  # the error bar holds the truth
        if now.summary["degree_statuses"][name] == 2:  # a valid degree is a close one
            assert abs(est - z) <= 0.05
    assert int(before.signals["diagnosis"][-1]) == dg.DIAGNOSIS_DOUBLE
    assert before.signals["damaged"][-1, det.model.input_names.index("rudder")]


def test_a_relaxed_stability_airframe_with_an_integrator_gets_a_predictor():
    """An unstable short period beside a pitch-angle integrator (a relaxed-stability
    longitudinal model): without process noise the predictor's Riccati equation has no
    solution (the integrator gets none), and calibration failed with scipy's 'symplectic
    pencil' message.  The predictor is then solved with the stated noise floor on every
    state: exact for that equation, and a stable error dynamics."""
    from fdf_fmu.model import model_from_dict, zoh
    m = model_from_dict({
        "name": "relaxed", "A": [[-1.2, 1, 0], [2, -1, 0], [0, 1, 0]],
        "B": [[-0.15, -0.35], [-12, -2], [0, 0]], "C": [[0, 1, 0], [0, 0, 1], [24.5, 0, 0]],
        "D": [[0, 0], [0, 0], [3.06, 7.14]],
        "states": [{"name": "alpha", "unit": "rad"}, {"name": "q", "unit": "rad/s"},
                   {"name": "theta", "unit": "rad"}],
        "inputs": [{"name": "elevator", "unit": "rad"}, {"name": "flaperon", "unit": "rad"}],
        "outputs": [{"name": "q_meas", "unit": "rad/s"}, {"name": "theta_meas", "unit": "rad"},
                    {"name": "nz", "unit": "g", "min": -5, "max": 9}]})
    h, std = 0.01, np.array([0.000873, 0.000873, 0.005])
    Phi, _ = zoh(m.A, m.B, h)
    R = np.diag(std ** 2)
    with pytest.raises((ValueError, np.linalg.LinAlgError)):
        scipy.linalg.solve_discrete_are(Phi.T, m.C.T, np.zeros((3, 3)), R)
    dm = dg.DiagnosisModel(m, [0, 1], h, std, 0.0, 0.5, 200, 20, 30)
    floor = dg.PROCESS_NOISE_FLOOR * std.min() ** 2 * h
    assert dm.process_noise_floor == pytest.approx(floor, rel=1e-12)
    P = scipy.linalg.solve_discrete_are(Phi.T, m.C.T, floor * np.eye(3), R)
    S = m.C @ P @ m.C.T + R
    np.testing.assert_allclose(dm.K, Phi @ P @ m.C.T @ np.linalg.inv(S), rtol=1e-9, atol=0)
    assert np.abs(np.linalg.eigvals(dm.G)).max() < 1.0
    # a model whose equation is solvable keeps its exact predictor
    fighter = load_detector().model
    ok = dg.DiagnosisModel(fighter, [0, 1], h, np.full(5, 1e-3), 0.0, 0.5, 200, 20, 30)
    assert ok.process_noise_floor == 0.0


def test_a_weak_second_fault_is_held_once_adopted():
    """F-16, rudder 0.23 + aileron 0.42 (models/campaigns/f16.toml, double flight 211):
    in 2 s windows the rudder adds about as much evidence as model error can, and the
    diagnosis flipped between the pair and the aileron alone, ending with the aileron
    and a *valid* Ẑ = 0.374 ± 0.017 for a true 0.415 (2.4 σ off).  A standing pair now
    gives way to its own surface only when its estimation window no longer supports it:
    the flight ends a double, both surfaces named."""
    from pathlib import Path
    from fdf_fmu.campaign import load_campaign
    from fdf_fmu.campaign.engine import campaign_detector
    from fdf_fmu.masters.inprocess import run_batch
    c = load_campaign(Path(__file__).resolve().parent.parent / "models" / "campaigns" / "f16.toml")
    sc = next(sc for _, g, sc in c.scenarios() if sc.seed == 400211)
    assert (sc.fault_surface, round(sc.fault_degree, 3)) == ("rudder", 0.231)
    assert (sc.extra_faults[0][0], round(sc.extra_faults[0][1], 3)) == ("aileron", 0.415)
    res = run_batch([sc], campaign_detector(c), record=True)[0]
    assert int(res.signals["diagnosis"][-1]) == dg.DIAGNOSIS_DOUBLE
    assert res.signals["damaged"][-1].all()  # aileron and rudder
    for name, z in (("aileron", sc.extra_faults[0][1]), ("rudder", sc.fault_degree)):
        est, std = res.summary["degrees"][name], res.summary["degree_stds"][name]
        assert abs(est - z) <= 3 * std, (name, est, std)


def test_a_second_surface_only_the_estimation_window_sees_voids_a_valid_degree():
    """Transport with the packaged 2 s windows (models/campaigns/transport_2s_window.toml,
    double flight 415): lower rudder 0.388 + upper rudder 0.233, surfaces at |cos| 0.9987
    in the outputs.  The 2 s windows never name the pair, and the lower rudder alone came
    out with a *valid* Ẑ = 0.236 ± 0.010 (15 σ off: it had absorbed the other fault).  The
    estimation window sees the upper rudder far above its error, so the degree now carries
    the two hypotheses' difference: no surface the diagnosis names keeps a valid degree
    that misses its damage by 3 σ."""
    from pathlib import Path
    from fdf_fmu.campaign import load_campaign
    from fdf_fmu.campaign.engine import campaign_detector
    from fdf_fmu.masters.inprocess import run_batch
    from fdf_fmu.runtime import DEGREE_VALID
    c = load_campaign(Path(__file__).resolve().parent.parent / "models" / "campaigns"
                      / "transport_2s_window.toml")
    sc = next(sc for _, g, sc in c.scenarios() if sc.seed == 420415)
    true = {sc.fault_surface: sc.fault_degree, **{f[0]: f[1] for f in sc.extra_faults}}
    assert {k: round(v, 3) for k, v in true.items()} == {"lower_rudder": 0.388,
                                                         "upper_rudder": 0.233}
    res = run_batch([sc], campaign_detector(c), record=True)[0]
    named = [k for k, v in res.summary["degrees"].items() if v is not None]
    assert named and set(named) <= set(true)
    for k, name in enumerate(res.surface_names):
        if name in named and res.signals["fault_degree_status"][-1][k] == DEGREE_VALID:
            est, std = res.summary["degrees"][name], res.summary["degree_stds"][name]
            assert abs(est - true[name]) <= 3 * std, (name, est, std)
    assert res.summary["degree_stds"]["lower_rudder"] > 0.03  # was 0.010


def _energy_rich_rudder_flight():
    """A hard manoeuvre with rudder damage 0.2 and the documented 0.5 % model
    uncertainty, to a detector that declares 2 deg/s of turbulence (the turbulence
    campaign's): from about 4 s after the onset the windows hold so much output energy
    that the fault's evidence, discounted for the model error, is below the threshold,
    while no fault does not fit them (measured)."""
    return Scenario(manoeuvre="hard", amplitude=1.2257, duration=15.0, step_size=0.01,
                    fault_surface="rudder", fault_degree=0.2, fault_onset=7.2386,
                    noise=1.0, uncertainty=0.005, seed=320142, name="energy_rich")


def test_a_standing_fault_that_still_fits_is_not_withdrawn_to_mismatch(detector):
    """A window too rich in model-error energy for the fault's evidence to count, where
    no fault does not fit, is no evidence against the standing fault when the fault's
    own hypothesis fits it: the rudder stays named to the end, its degree's error bar
    holding the truth.  Before, such windows turned it into a model mismatch at 12.54 s,
    then nominal, and the rudder came back at 14.39 s (in the same flight with the
    turbulence flown, run 142 of the turbulence campaign, the mismatch lasted to the
    end)."""
    from fdf_fmu.masters.inprocess import run_batch
    sc = _energy_rich_rudder_flight()
    detector = detector.with_settings(turbulence_rms=np.deg2rad(2.0))
    k = detector.kernel(sc.step_size, batch=1)
    t, U, X, Y, _ = flight_data([sc], detector)
    rudder = _surface(detector, "rudder")
    nominal_rejected = False
    codes, named = [], []
    for i in range(len(t)):
        o = k.step(U[0, i], Y[0, i], sc.step_size)
        codes.append(int(o.diagnosis))
        named.append(int(o.isolated_surface))
        w = k.window_evidence
        if t[i] > sc.fault_onset + 4.0 and w is not None and w.evaluated[0].any():
            oldest = np.argmax(np.where(w.evaluated[0], w.life[0], -1))
            bound = dg.consistency_bound(detector.settings, w.dof[0, oldest], w.life[0, oldest])
            nominal_rejected |= bool(w.residual[0, oldest] > bound)
    assert nominal_rejected  # the flight does exercise a window where no fault misfits
    codes, named = np.asarray(codes), np.asarray(named)
    first = int(np.argmax(codes == dg.DIAGNOSIS_SINGLE))
    assert codes[first] == dg.DIAGNOSIS_SINGLE and t[first] < sc.fault_onset + 1.0
    assert np.all(codes[first:] == dg.DIAGNOSIS_SINGLE), sorted(set(codes[first:]))
    assert np.all(named[first:] == rudder + 1)
    res = run_batch([sc], detector)[0].summary
    z, std = res["degrees"]["rudder"], res["degree_stds"]["rudder"]
    assert abs(z - 0.2) <= 2 * std, (z, std)


def _roll_rate_in_the_wrong_unit(detector, seed=0):
    """A fault-free hard manoeuvre whose roll rate is recorded 57.3 times too small (as
    if in rad/s for a model in deg/s): the commands ``U`` and measurements ``Y``."""
    sc = Scenario(manoeuvre="hard", duration=10.0, noise=1.0, seed=seed, name="p_unit")
    t, U, X, Y, _ = flight_data([sc], detector)
    Y = Y.copy()
    Y[..., detector.model.output_names.index("p")] /= np.rad2deg(1.0)
    return sc, U, Y


def _episodes(codes, damaged):
    """The named episodes of a flight: (first step, damaged set) of every run of steps
    with a single or double fault on one set of surfaces."""
    out, prev = [], None
    for i, (c, d) in enumerate(zip(codes, damaged)):
        key = tuple(np.flatnonzero(d)) if c in (dg.DIAGNOSIS_SINGLE, dg.DIAGNOSIS_DOUBLE) else None
        if key is not None and key != prev:
            out.append((i, key))
        prev = key
    return out


def _flown(detector, U, Y, h):
    k = detector.kernel(h, batch=1)
    outs = [k.step(U[0, i], Y[0, i], h) for i in range(U.shape[1])]
    return (np.array([int(o.diagnosis) for o in outs]),
            np.array([np.array(o.damaged, bool) for o in outs]))


def test_a_hypothesis_the_data_contradicted_is_not_adopted_again(detector):
    """A roll rate in the wrong unit: the ailerons' damage fits a short window, is
    adopted, and its estimation window then puts the degrees far outside [0, 1], so it
    is withdrawn to model mismatch.  That hypothesis is refuted: no later window adopts
    it again, and the flight ends model mismatch with no surface damaged.  Before, the
    diagnosis cycled between the ailerons' double fault (degrees 0.3-2.9, once 'valid')
    and model mismatch to the end (13 episodes, half the flight), and ended on it."""
    sc, U, Y = _roll_rate_in_the_wrong_unit(detector)
    codes, damaged = _flown(detector, U, Y, sc.step_size)
    episodes = _episodes(codes, damaged)
    assert episodes  # the misfit does fit a short window: the rule is exercised
    named = [key for _, key in episodes]
    assert len(named) == len(set(named)), episodes  # no hypothesis named twice
    assert codes[-1] == dg.DIAGNOSIS_MISMATCH and not damaged[-1].any()


def test_a_wrong_pair_withdrawn_leaves_the_right_pair_open(detector):
    """A double fault (right tail 0.45, left aileron 0.35) first named as a wrong pair
    that holds one damaged surface (the right tail with the right aileron): the wrong
    partner pushes the damaged surface's degree out of range, so the pair is withdrawn.
    Only that pair is refuted, not its surfaces: the right pair is named after it and
    ends the flight (run 680 of the realism campaign, which ended model mismatch when
    the withdrawn pair's surfaces were refuted)."""
    sc = Scenario(manoeuvre="hard", amplitude=0.959256015785855, duration=15.0,
                  fault_surface="right_horizontal_tail", fault_degree=0.4469036518607067,
                  fault_onset=4.7374138905266285, noise=1.0, uncertainty=0.005, seed=300680,
                  extra_faults=(("left_aileron", 0.35230987898517097, 4.7374138905266285),),
                  name="wrong_pair")
    t, U, X, Y, _ = flight_data([sc], detector)
    codes, damaged = _flown(detector, U, Y, sc.step_size)
    truth = (_surface(detector, "right_horizontal_tail"), _surface(detector, "left_aileron"))
    wrong = (_surface(detector, "right_horizontal_tail"), _surface(detector, "right_aileron"))
    episodes = _episodes(codes, damaged)
    i_wrong = next(i for i, key in episodes if key == wrong)
    i_truth = next(i for i, key in episodes if key == truth)
    assert i_wrong < i_truth and dg.DIAGNOSIS_MISMATCH in codes[i_wrong:i_truth]
    assert codes[-1] == dg.DIAGNOSIS_DOUBLE and tuple(np.flatnonzero(damaged[-1])) == truth


def test_a_pair_its_window_no_longer_supports_gives_way_to_mismatch_not_a_refuted_single(
        detector):
    """A standing pair whose estimation window no longer supports its second surface gives
    way to the better of its singles (_unsupported_pairs), unless that single was
    refuted: then to model mismatch (it was adopted again that way before)."""
    k = detector.kernel(0.01)
    dm, s = k._context(0.01).dm, k.settings
    pair = len(dm.hyps) - 1
    i, j = dm.slots[pair]
    lam = np.zeros((1, len(dm.hyps) - 1))
    lam[0, i], lam[0, j], lam[0, pair - 1] = 100.0, 1.0, 100.5  # the pair adds ~nothing to i
    st = dg.DiagnosisState.zeros(1, dm)
    new = {key: getattr(st, key) for key in dg.DiagnosisState.__slots__}
    new.update(code=np.array([dg.DIAGNOSIS_DOUBLE]), hyp=np.array([pair]),
               est_age=np.array([dm.window_steps]), est_energy=np.array([1.0]))
    out = dg._unsupported_pairs(dm, s, new, 5.0, lam)
    assert out["code"][0] == dg.DIAGNOSIS_SINGLE and out["hyp"][0] == 1 + i
    new["refuted"] = new["refuted"].copy()
    new["refuted"][0, 1 + i] = True
    out = dg._unsupported_pairs(dm, s, new, 5.0, lam)
    assert out["code"][0] == dg.DIAGNOSIS_MISMATCH and out["hyp"][0] == 0


def test_a_refuted_hypothesis_is_state_and_reset_clears_it(detector):
    """The refutation is part of the kernel's state: it survives a get_state/set_state
    round trip into a fresh kernel (the same decisions from there on), and reset() ends
    it (the flight flown again from the start gives the same decisions as the first
    time)."""
    sc, U, Y = _roll_rate_in_the_wrong_unit(detector)
    h, n = sc.step_size, U.shape[1]
    k = detector.kernel(h, batch=1)
    first = [int(k.step(U[0, i], Y[0, i], h).diagnosis) for i in range(n // 2)]
    saved = k.get_state()
    rest = [int(k.step(U[0, i], Y[0, i], h).diagnosis) for i in range(n // 2, n)]
    other = detector.kernel(h, batch=1)
    other.set_state(saved)
    assert [int(other.step(U[0, i], Y[0, i], h).diagnosis) for i in range(n // 2, n)] == rest
    k.reset()
    assert [int(k.step(U[0, i], Y[0, i], h).diagnosis) for i in range(n // 2)] == first


def _detectable_over_flight(detector, sc):
    """The kernel's detectable degrees at every step (bank order), and the times."""
    t, U, X, Y, _ = flight_data([sc], detector)
    k = detector.kernel(sc.step_size, batch=1)
    return t, np.array([k.step(U[0, i], Y[0, i], sc.step_size).detectable_degree
                        for i in range(len(t))])


def test_the_detectable_degree_is_inverse_in_the_input_amplitude(detector):
    """Noise-free, matched, no model-error allowance and no floor, and no penalised
    nuisance (a lag's prior does not grow with the input): a surface's signature is
    linear in ``u`` and the projection onto the unpenalised nuisances (biases, free
    response) does not depend on it, so its eliminated energy ``M_ii`` grows with the
    amplitude squared and its detectable degree ``√(threshold / M_ii)`` halves when the
    amplitude doubles, at every step."""
    det = detector.with_settings(model_error_level=0.0, degree_floor=1e-9, lag_nuisances=0)
    base = Scenario(manoeuvre="hard", amplitude=0.3, duration=6.0, step_size=0.01,
                    noise=0.0, uncertainty=0.0, seed=3, name="lin")
    from dataclasses import replace
    _, d1 = _detectable_over_flight(det, base)
    _, d2 = _detectable_over_flight(det, replace(base, amplitude=0.6))
    assert np.array_equal(np.isnan(d1), np.isnan(d2)) and np.isfinite(d1).sum() > 1000
    ok = np.isfinite(d1)
    np.testing.assert_allclose(d2[ok], d1[ok] / 2.0, rtol=1e-7)


def _held_or_moved_tails(tmp_path, moving: bool):
    """A flight whose horizontal tails step to 0.02 rad at 1 s and are then held (or
    oscillate about it), the left one losing half of itself at 5 s."""
    t = np.arange(0, 12.0 + 1e-9, 0.01)
    tail = np.where(t >= 1.0, 0.02, 0.0)
    if moving:
        tail = tail + np.where(t >= 1.0, 0.01 * np.sin(2 * np.pi * 0.7 * t), 0.0)
    path = tmp_path / ("moving.csv" if moving else "held.csv")
    rows = ["time,right_horizontal_tail,left_horizontal_tail,right_aileron,left_aileron,rudder"]
    rows += [f"{a:.2f},{b:.17g},{b:.17g},0,0,0" for a, b in zip(t, tail)]
    path.write_text("\n".join(rows) + "\n")
    return Scenario(manoeuvre=str(path), amplitude=1.0, duration=12.0, step_size=0.01,
                    fault_surface="left_horizontal_tail", fault_degree=0.5, fault_onset=5.0,
                    noise=1.0, uncertainty=0.0, seed=4, name=path.stem)


def test_a_held_surface_reveals_no_damage_and_says_so(detector, tmp_path):
    """Half of a tail held at a constant deflection is a constant offset of the
    residual once the step's transient has passed, which a sensor bias explains as
    well: no damage of it is detectable, and its detectable degree says so (above 1)
    while the flight stays nominal.  The same tails oscillating reveal damage of a few
    percent, and the fault is named.  Surfaces that never move have none (nan)."""
    from fdf_fmu.masters.inprocess import run_scenario
    left = _surface(detector, "left_horizontal_tail")
    rudder = _surface(detector, "rudder")
    for moving in (False, True):
        sc = _held_or_moved_tails(tmp_path, moving)
        t, d = _detectable_over_flight(detector, sc)
        late = t >= 4.0  # every window began after the step's transient
        res = run_scenario(sc, detector)
        assert np.all(np.isnan(d[:, rudder]))
        if moving:
            assert np.all(d[late, left] < 0.1), np.nanmax(d[late, left])
            assert res.summary["isolated_surface"] == "left_horizontal_tail"
        else:
            assert np.all(d[late, left] > 1.0), np.nanmin(d[late, left])
            assert not res.summary["detected"]
            assert res.summary["detectable_degrees"]["left_horizontal_tail"] > 1.0


def test_damage_well_above_the_detectable_degree_is_named_and_well_below_is_not(detector):
    """The detectable degree is the damage whose noise-free evidence reaches the
    threshold: at three times the flight's own detectable degree the fault is named,
    at a third of it not (the noise adds a χ²₁ to an evidence of a ninth of the
    threshold), over seeds and surfaces of a matched gentle flight."""
    from dataclasses import replace
    from fdf_fmu.masters.inprocess import run_batch
    base = Scenario(manoeuvre="gentle", amplitude=0.8, duration=12.0, step_size=0.01,
                    noise=1.0, uncertainty=0.0, seed=0, name="d")
    surfaces = ("left_horizontal_tail", "right_aileron", "rudder")
    probe = run_batch([replace(base, fault_surface=s, fault_degree=0.0, fault_onset=5.0,
                               seed=40 + k) for k, s in enumerate(surfaces)], detector)
    flights = []
    for k, (s, r) in enumerate(zip(surfaces, probe)):
        d = r.summary["detectable_degrees"][s]
        assert d is not None and 0.02 <= d < 0.2, (s, d)
        for factor in (3.0, 1.0 / 3.0):
            flights.append((factor, replace(base, fault_surface=s, fault_degree=factor * d,
                                            fault_onset=5.0, seed=40 + k)))
    out = run_batch([f for _, f in flights], detector)
    for (factor, sc), r in zip(flights, out):
        assert r.summary["detected"] == (factor > 1), (sc.fault_surface, sc.fault_degree)


def test_the_detectable_degree_of_a_flight_counts_no_excitation_from_before_the_onset(
        detector):
    """The summary's detectable degree is taken from a diagnosis window after the onset
    on, when every window began after it: damage that comes as the pitch doublet ends is
    not revealed, and the flight says so (before, windows reaching back over the doublet
    gave the floor, 0.02, and the miss looked like one the data could have avoided)."""
    from fdf_fmu.manoeuvres import manoeuvre_commands
    from fdf_fmu.masters.inprocess import run_batch
    t = np.arange(0.0, 10.0, 0.01)
    U = np.asarray(manoeuvre_commands(detector.model, "pitch_doublet", t)[0])
    moving = np.flatnonzero(np.abs(U[:, detector.model.input_index("left_horizontal_tail")]) > 0)
    end = float(t[moving[-1]])
    flights = [Scenario(manoeuvre="pitch_doublet", duration=10.0, noise=1.0, seed=7,
                        fault_surface="left_horizontal_tail", fault_degree=0.3,
                        fault_onset=round(end + d, 2), name=f"late{d}")
               for d in (-0.3, 0.0, 0.2)]
    during, at_end, after = (r.summary for r in run_batch(flights, detector))
    assert during["detected"] and during["detectable_degrees"]["left_horizontal_tail"] <= 0.3
    for s in (at_end, after):
        d = s["detectable_degrees"]["left_horizontal_tail"]
        assert not s["detected"] and (d is None or d > 0.3), d


def test_flights_out_of_step_in_a_batch_report_only_their_own_evaluations(detector):
    """A sample refused to one flight of a batch puts its block out of step with the
    other's: at each evaluation only the flights whose block completed have a score, a
    fit and evaluated windows in the evidence (the others' flush is not committed)."""
    from fdf_fmu.flight import paper_scenario
    t, U, X, Y, _ = flight_data([paper_scenario(duration=4.0, fault_surface=None,
                                                fault_degree=0.0)], detector)
    U2, Y2 = np.repeat(U, 2, axis=0), np.repeat(Y, 2, axis=0)
    Y2[1, 100, 0] = 1e3  # outside the plausible range: refused to flight 1 only
    k = detector.kernel(0.01, batch=2)
    apart = 0
    for j in range(len(t)):
        o = k.step_batch(U2[:, j], Y2[:, j], 0.01)
        assert bool(o.rejected[1]) == (j == 100) and not o.rejected[0]
        scored = np.isfinite(o.diagnosis_score)
        if scored.any():
            evaluated = k.window_evidence.evaluated.any(axis=1)
            assert not np.any(evaluated & ~scored), j
            assert not np.any(np.isfinite(o.diagnosis_fit) & ~scored), j
            apart += int(scored[0] != scored[1] and evaluated.any())
    assert apart >= 10  # the flights did evaluate at different steps


def _late_pitch_doublet_flights(seeds=(7, 8)):
    """Pitch doublets (every 5 s) whose left tail loses 30 % of itself 0.3 s before the
    last doublet ends (7.99 s): the diagnosis names it about 0.2 s after the surfaces
    stopped, when no later sample adds anything of the degree."""
    return [Scenario(manoeuvre="pitch_doublet", duration=10.0, noise=1.0, seed=s,
                     fault_surface="left_horizontal_tail", fault_degree=0.3,
                     fault_onset=7.69, name=f"late{s}") for s in seeds]


def test_a_fault_named_after_the_surfaces_stopped_still_gets_its_degree(detector):
    """The estimation window begins at the first evidence; on these flights that is after
    the doublet ended, so it holds no excitation and the degree was never given (it
    stayed none to the end).  The older window that holds the evidence, the doublet's
    samples with it, is taken over when it restarts: the degree is given, with a standard
    error that is the data's (wide: a tenth of a second of damaged doublet), and it covers
    the truth."""
    from fdf_fmu.masters.inprocess import run_batch
    i = _surface(detector, "left_horizontal_tail")
    for r in run_batch(_late_pitch_doublet_flights(), detector, record=True):
        s = r.summary
        assert s["isolated_surface"] == "left_horizontal_tail"
        assert s["isolation_time"] > 7.99  # named once the surfaces had stopped
        z, sd = s["degrees"]["left_horizontal_tail"], s["degree_stds"]["left_horizontal_tail"]
        assert z is not None and 0.0 < sd <= 1.0, (z, sd)
        assert abs(z - 0.3) <= 2.0 * sd, (z, sd)
        assert np.isfinite(np.asarray(r.signals["fault_degree"])[-1, i])  # the output too


def _gentle_tail_in_turbulence():
    """The turbulence campaign's weakest faulty flight (run 174: Z·rms(u) 0.08°, its
    detectable degree 0.18): gentle sines move the right tail and the right aileron alike
    in the only 2 s window that reaches the threshold (their eliminated signatures
    correlate at +0.92 there), and no later 2 s window holds enough evidence alone."""
    sc = Scenario(manoeuvre="gentle", amplitude=0.5766543220370585, duration=15.0,
                  fault_surface="right_horizontal_tail", fault_degree=0.2,
                  fault_onset=3.7020110313252608, noise=1.0, uncertainty=0.005, seed=320174,
                  turbulence_rms=0.01435078220922796, turbulence_time=0.5, name="run174")
    return sc, load_detector().with_settings(turbulence_rms=np.deg2rad(2.0))


def test_an_ambiguity_its_estimation_window_resolves_becomes_the_single():
    """A standing ambiguity could be resolved only by a 2 s window's outcome, so it stayed
    ambiguous to the end.  Its estimation window, judged by the same rules (threshold,
    margin, consistency) once a diagnosis window long, names the right tail alone: that
    is adopted, within the ambiguity's candidates."""
    from fdf_fmu.masters.inprocess import run_batch
    sc, det = _gentle_tail_in_turbulence()
    (r,) = run_batch([sc], det, record=True)
    codes = np.asarray(r.signals["diagnosis"])
    first = int(np.argmax(codes == dg.DIAGNOSIS_AMBIGUOUS))
    assert codes[first] == dg.DIAGNOSIS_AMBIGUOUS  # ambiguous first ...
    assert codes[-1] == dg.DIAGNOSIS_SINGLE and set(codes[first:]) == {3, 1}  # ... then single
    s = r.summary
    assert s["isolated_surface"] == "right_horizontal_tail" and not s["false_alarm"]
    z, sd = s["degrees"]["right_horizontal_tail"], s["degree_stds"]["right_horizontal_tail"]
    assert abs(z - 0.2) <= 2.0 * sd, (z, sd)


def _zoh_plant(A, B, h):
    """An independent zero-order hold of ``(A, B)`` over ``h`` (one exponential)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * h)
    return E[:n, :n], E[:n, n:]


def test_the_uncertainty_sensitivity_is_the_first_order_change_of_the_innovation(detector):
    """``usig_p`` is the derivative of the predictor's innovation with respect to airframe
    entry ``p`` (a relative change): a plant whose entry is ``θ_p (1 + δ)`` gives
    innovations that differ from the matched plant's by ``δ C usig_p + O(δ²)``.  The
    plants are simulated here by an exponential of their own; the A entry and the B entry
    of the largest effect, over a noise-free hard manoeuvre."""
    det = detector.with_settings(degree_model_uncertainty=0.005)
    sc = Scenario(manoeuvre="hard", duration=4.0, noise=0.0, uncertainty=0.0, name="s")
    t, U, X, Y, _ = flight_data([sc], det)
    m, h, delta = det.model, sc.step_size, 1e-6
    entries = [("A", idx) for idx in zip(*np.nonzero(m.A))] + [
        ("B", idx) for idx in zip(*np.nonzero(m.B))]

    def innovations(Yp):
        k = det.kernel(h, batch=1)
        eps, usig = [], []
        for j in range(len(t)):
            dg = k._state.dg
            eps.append(Yp[j] - dg.xh[0] @ m.C.T - U[0, j] @ m.D.T)
            usig.append(dg.usig[0] @ m.C.T)  # (P, m_y): C usig_p
            k.step(U[0, j], Yp[j], h)
        return np.array(eps), np.array(usig)

    eps0, Cusig = innovations(Y[0])
    assert Cusig.shape[1] == len(entries)
    big = np.abs(Cusig).max(axis=(0, 2))
    for key in ("A", "B"):
        p = max((i for i, (kk, _) in enumerate(entries) if kk == key), key=lambda i: big[i])
        A, B = m.A.copy(), m.B.copy()
        (A if key == "A" else B)[entries[p][1]] *= 1.0 + delta
        Phi, Gam = _zoh_plant(A, B, h)
        x, Yp = np.zeros(m.n_states), []
        for j in range(len(t)):
            Yp.append(m.C @ x + m.D @ U[0, j])
            x = Phi @ x + Gam @ U[0, j]
        eps, _ = innovations(np.array(Yp))
        d = (eps - eps0) / delta
        assert np.abs(d - Cusig[:, p]).max() <= 1e-5 * np.abs(Cusig[:, p]).max(), key


def test_the_propagated_model_uncertainty_covers_each_flights_own_model_error(detector):
    """With the declared 0.5 % propagated (no fitted factor: ``degree_model_error_level``
    0), ±2σ covers the damage of flights that each fly their own 0.5 % model draw; the
    noise's error bar alone does not (the model draw's error is many times the noise's)."""
    from fdf_fmu.masters.inprocess import run_batch
    rng = np.random.default_rng(11)
    surfaces = list(detector.bank.surfaces)
    flights = [Scenario(manoeuvre=man, amplitude=float(rng.uniform(0.5, 1.0)), duration=12.0,
                        fault_surface=surfaces[j % len(surfaces)],
                        fault_degree=float(rng.uniform(0.2, 0.5)),
                        fault_onset=float(rng.uniform(2, 5)), noise=1.0, uncertainty=0.005,
                        seed=640000 + j, name=f"c{j}")
               for j, man in enumerate(["hard", "gentle"] * 10)]
    noise_only = detector.with_settings(degree_model_error_level=0.0,
                                        degree_model_uncertainty=0.0)
    covered = {}
    for label, det in (("noise", noise_only),
                       ("propagated", noise_only.with_settings(degree_model_uncertainty=0.005))):
        z = []
        for sc, r in zip(flights, run_batch(flights, det)):
            s = r.summary
            if s["isolated_surface"] == sc.fault_surface:
                z.append((s["degrees"][sc.fault_surface] - sc.fault_degree)
                         / s["degree_stds"][sc.fault_surface])
        assert len(z) >= 18, label
        covered[label] = np.mean(np.abs(z) <= 2.0)
    assert covered["propagated"] >= 0.9 and covered["noise"] <= 0.6, covered


def test_the_declared_turbulence_is_in_rad_per_second_whatever_the_state_unit(detector):
    """``turbulence_rms`` is rad/s (as the truth plant flies it and the budget declares it):
    the same airframe with its states in degrees (A unchanged under a uniform scaling) has
    the turbulence covariance (180/π)² times the radian one's.  Before, the degree model
    took 2°/s written in rad/s as 0.035°/s, and turbulent flights ended in model mismatch."""
    from dataclasses import replace
    m = detector.model
    deg = replace(m, states=tuple(replace(s, unit=s.unit.replace("rad", "deg"))
                                  for s in m.states))
    rad_q = dg._turbulence_covariance(m, 0.01, np.deg2rad(2.0), 0.5)
    deg_q = dg._turbulence_covariance(deg, 0.01, np.deg2rad(2.0), 0.5)
    assert np.abs(rad_q).max() > 0
    assert np.allclose(deg_q, (180.0 / np.pi) ** 2 * rad_q, rtol=1e-12, atol=0.0)
    other = replace(m, states=tuple(replace(s, unit="m") if s.name == "beta" else s
                                    for s in m.states))
    with pytest.raises(ValueError, match="'beta', whose unit 'm' is not rad or deg"):
        dg._turbulence_covariance(other, 0.01, 0.01, 0.5)


def test_declared_turbulence_on_a_model_without_alpha_or_beta_is_refused(detector):
    """``turbulence_rms`` drives the derivatives of the states named alpha and beta; a
    model with neither cannot carry it, and the kernel refuses it naming the setting and
    the states (before, the diagnosis observer silently had no turbulence, as if 0 had
    been declared, where a scenario's turbulence on the same model is refused)."""
    from dataclasses import replace
    m = detector.model
    names = {"alpha": "aoa", "beta": "sideslip"}
    renamed = replace(m, states=tuple(replace(s, name=names.get(s.name, s.name))
                                      for s in m.states))
    det = replace(detector, model=renamed)
    with pytest.raises(KernelInputError, match=r"turbulence_rms = 0.02 .*alpha and beta.*"
                                               r"neither \(states: aoa, q, sideslip"):
        det.with_settings(turbulence_rms=0.02).kernel(0.01)
    k = det.kernel(0.01)
    with pytest.raises(KernelInputError, match=r"turbulence_rms = 0.02 .*neither"):
        k.set_parameter("turbulence_rms", 0.02)
    assert k.settings.turbulence_rms == 0.0


def test_a_surface_more_effective_than_the_model_is_never_another_surfaces_damage(detector):
    """A surface 20 % more effective than the model (the rudder ×1.2 of a user trial, here
    each surface in turn) is no damage: its best fit is a negative degree, which the
    hypotheses that name damage cannot hold, and the nearest admissible one (another
    surface, or a pair) then fits only by absorbing it.  When the fit that is not damage
    beats the best damage by the margin, the window is model mismatch.  Measured on these
    15 flights: before, 10 ended naming damage (a single or a double of other surfaces);
    now none does."""
    surfaces = detector.model.input_names
    t = U = None
    rows, cases = [], []
    for man in ("hard", "gentle", "multisine"):
        sc = Scenario(manoeuvre=man, duration=12.0, noise=1.0, uncertainty=0.0, seed=3,
                      name=man)
        t, U, X, Y, _ = flight_data([sc], detector)
        m = detector.model
        noise = Y[0] - X[0] @ m.C.T - U[0] @ m.D.T
        for surface in surfaces:
            B = m.B.copy()
            B[:, m.input_index(surface)] *= 1.2
            Phi, Gam = _zoh_plant(m.A, B, sc.step_size)
            x, Yp = np.zeros(m.n_states), []
            for j in range(len(t)):
                Yp.append(m.C @ x + m.D @ U[0, j])
                x = Phi @ x + Gam @ U[0, j]
            rows.append((U[0], np.array(Yp) + noise))
            cases.append((man, surface))
    Ub, Yb = np.array([u for u, _ in rows]), np.array([y for _, y in rows])
    k = detector.kernel(0.01, batch=len(rows))
    for j in range(Ub.shape[1]):
        o = k.step_batch(Ub[:, j], Yb[:, j], 0.01)
    ends = {case: int(c) for case, c in zip(cases, np.ravel(o.diagnosis))}
    assert all(c in (dg.DIAGNOSIS_NOMINAL, dg.DIAGNOSIS_MISMATCH) for c in ends.values()), ends
    assert sum(c == dg.DIAGNOSIS_MISMATCH for c in ends.values()) >= 8, ends
