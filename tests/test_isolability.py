"""Isolability matrix: sensitivities by finite differences of an independent plain ZOH
simulation, Fisher information and distances against their definitions."""

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import minimize_scalar

from fdf_fmu.flight import simulate_plant
from fdf_fmu.isolability import (format_isolability, isolability, output_sensitivities,
                                 plot_isolability)
from fdf_fmu.manoeuvres import manoeuvre
from fdf_fmu.model import model_from_dict

DEG = np.pi / 180


def _plain_zoh_outputs(A, B, C, D, U, h, surface, Z, k0):
    """y_k of x_{k+1} = Φ x_k + Γ_k u_k, y_k = C x_k + D_k u_k, with column ``surface``
    of Γ and D scaled by (1 - Z) from sample k0 on; Φ, Γ from a Van Loan exponential."""
    n, m = B.shape
    E = sla.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * h)
    Phi, Gam = E[:n, :n], E[:n, n:]
    x = np.zeros(n)
    Y = np.zeros((U.shape[0], C.shape[0]))
    for k, u in enumerate(U):
        scale = np.ones(m)
        if k >= k0:
            scale[surface] = 1 - Z
        Y[k] = C @ x + D @ (scale * u)
        x = Phi @ x + Gam @ (scale * u)
    return Y


def _model(A, B, C, D):
    sig = lambda p, k: [{"name": f"{p}{i}", "unit": "1"} for i in range(k)]  # noqa: E731
    return model_from_dict({"A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "D": D.tolist(),
                            "states": sig("x", A.shape[0]), "inputs": sig("u", B.shape[1]),
                            "outputs": sig("y", C.shape[0])})


@pytest.fixture(scope="module")
def random_case():
    rng = np.random.default_rng(11)
    n, m, p = 4, 3, 3
    A = rng.normal(size=(n, n))
    A -= (np.max(np.linalg.eigvals(A).real) + 0.5) * np.eye(n)
    B, C, D = rng.normal(size=(n, m)), rng.normal(size=(p, n)), 0.3 * rng.normal(size=(p, m))
    t = np.arange(300) * 0.02
    U = np.column_stack([np.sin(1.3 * t), np.sign(np.sin(0.7 * t + 1)), np.cos(2.1 * t) * t / 6])
    return _model(A, B, C, D), U, 0.02, 80


def test_sensitivities_are_central_differences_of_a_plain_zoh_simulation(random_case):
    model, U, h, k0 = random_case
    S = output_sensitivities(model, U, h, k0)
    A, B, C, D = model.A, model.B, model.C, model.D
    scale = np.max(np.abs(S))
    for i in range(model.n_inputs):
        # y is linear in Z: a central difference at any Z and step is exact up to round-off
        fd = (_plain_zoh_outputs(A, B, C, D, U, h, i, 0.4, k0)
              - _plain_zoh_outputs(A, B, C, D, U, h, i, 0.2, k0)) / 0.2
        assert np.max(np.abs(S[:, :, i] - fd)) <= 1e-10 * scale
        assert np.all(S[:k0, :, i] == 0)


def test_fisher_and_distances_against_their_definitions(random_case):
    model, U, h, k0 = random_case
    std = np.array([0.1, 0.2, 0.05])
    res = isolability(model, U, h, std, Z=0.3, onset_index=k0)
    A, B, C, D = model.A, model.B, model.C, model.D
    y0 = _plain_zoh_outputs(A, B, C, D, U, h, 0, 0.0, k0)
    sig = [(_plain_zoh_outputs(A, B, C, D, U, h, i, 1.0, k0) - y0) for i in range(3)]
    Rinv = np.diag(1 / std ** 2)
    F = np.array([[sum(a @ Rinv @ b for a, b in zip(sig[i], sig[j])) for j in range(3)]
                  for i in range(3)])
    assert np.allclose(res.fisher, F, rtol=1e-9)
    assert np.allclose(res.crb_std, 1 / np.sqrt(np.diag(F)), rtol=1e-9)
    assert np.allclose(res.snr, 0.3 * np.sqrt(np.diag(F)), rtol=1e-9)
    for i in range(3):
        for j in range(3):
            if i == j:
                assert np.isnan(res.distance[i, j])
                continue
            # the closest size of fault j, found numerically on the simulated signatures
            f = lambda zj: np.sum(((0.3 * sig[i] - zj * sig[j]) / std) ** 2)  # noqa: E731
            best = minimize_scalar(f, bracket=(-5, 5), tol=1e-12).fun
            assert res.distance[i, j] == pytest.approx(np.sqrt(best), rel=1e-6)
    assert res.matrix.shape == (3, 4) and res.columns[0] == "none"
    assert np.array_equal(res.matrix[:, 0], res.snr)


def test_scaling_and_degenerate_cases(random_case):
    model, U, h, k0 = random_case
    r1 = isolability(model, U, h, 0.1, Z=0.2, onset_index=k0)
    r2 = isolability(model, U, h, 0.2, Z=0.4, onset_index=k0)
    # distances scale as Z / noise: doubling both changes nothing
    assert np.allclose(r1.snr, r2.snr) and np.allclose(r1.distance, r2.distance, equal_nan=True)
    # a surface that never moves is invisible (Theorem 1): no information
    U0 = U.copy()
    U0[:, 1] = 0
    r0 = isolability(model, U0, h, 0.1, onset_index=k0)
    assert r0.fisher[1, 1] == 0 and r0.snr[1] == 0 and np.isinf(r0.crb_std[1])
    assert np.allclose(r0.distance[1, [0, 2]], 0)
    # a duplicated surface cannot be told from its twin at any degree
    B2 = np.column_stack([model.B, 2 * model.B[:, 0]])
    D2 = np.column_stack([model.D, 2 * model.D[:, 0]])
    twin = _model(model.A, B2, model.C, D2)
    r = isolability(twin, np.column_stack([U, U[:, 0]]), h, 0.1, onset_index=k0)
    assert r.distance[0, 3] <= 1e-6 * r.snr[0] and r.distance[3, 0] <= 1e-6 * r.snr[3]


def test_crb_on_the_paper_flight(fighter):
    # hard manoeuvre at half amplitude, h = 0.01 s, 0.05 deg and 0.05 deg/s white noise,
    # left horizontal tail from 5 s, data to 15 s (DESIGN.md: CRB on std(Z) = 0.00049)
    h = 0.01
    t = np.arange(1500) * h
    U = manoeuvre("hard", t, fighter.input_names, 0.5, [s.unit for s in fighter.inputs])
    res = isolability(fighter, U, h, 0.05 * DEG, Z=0.2, onset_index=500)
    k = fighter.input_index("left_horizontal_tail")
    assert res.crb_std[k] == pytest.approx(0.00049, rel=0.02)
    # the independent plant simulation of the project gives the same signature
    _, y0 = simulate_plant(fighter, U, h)
    _, y1 = simulate_plant(fighter, U, h, "left_horizontal_tail", 1.0, 5.0)
    F = np.sum(((y1 - y0) / (0.05 * DEG)) ** 2)
    assert res.fisher[k, k] == pytest.approx(F, rel=1e-9)


def test_table_and_heat_map(random_case, tmp_path):
    model, U, h, k0 = random_case
    res = isolability(model, U, h, 0.1, onset_index=k0)
    text = format_isolability(res)
    assert len(text.splitlines()) == 2 + model.n_inputs and "none" in text
    assert f"{res.snr[0]:.3g}" in text
    p = plot_isolability(res, tmp_path / "iso.png")
    assert p.is_file() and p.stat().st_size > 5000
    assert res.to_dict()["matrix"][0][1] is None  # the diagonal


# ------------------------------------------------------------- flight figures (plots.py)

@pytest.fixture(scope="module")
def flights():
    from fdf_fmu.detector import load_detector
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.masters.inprocess import run_scenario
    det = load_detector()
    faulty = run_scenario(paper_scenario(duration=8.0), det)
    # fault-free hard manoeuvre with model error: the fixed threshold false-alarms
    sc = paper_scenario(duration=10.0, fault_surface=None, fault_degree=0.0, amplitude=1.0,
                        uncertainty=0.005, seed=402, name="custom")
    adaptive = run_scenario(sc, det.with_settings(threshold_mode=0))
    fixed = run_scenario(sc, det.with_settings(threshold_mode=1))
    return faulty, adaptive, fixed


def test_flight_figure_labels_legend_and_z_order(flights, tmp_path):
    import matplotlib.pyplot as plt
    from fdf_fmu.plots import flight_figure, plot_flight
    res = flights[0]
    fig = flight_figure(res)
    try:
        axes = fig.axes
        q = len(res.surface_names)
        for ax in axes[:q]:
            assert "residual measure (output units)" in ax.get_ylabel().replace("\n", " ")
        labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
        assert "alarm" in labels and "residual measure" in labels
        z = axes[-1]
        lines = {ln.get_label(): ln for ln in z.get_lines()}
        est, truth = lines["Z estimate (corrected)"], lines["true Z"]
        assert est.get_zorder() > truth.get_zorder()
        assert truth.get_linestyle() == "--" and est.get_marker() not in (None, "None", "")
        assert est.get_color() != truth.get_color()
        assert "degree" in z.get_ylabel() and z.get_xlabel() == "time (s)"
    finally:
        plt.close(fig)
    p = plot_flight(res, tmp_path / "flight.png")
    assert p.stat().st_size > 10_000


def test_comparison_title_states_each_verdict(flights, tmp_path):
    import matplotlib.pyplot as plt
    from fdf_fmu.plots import plot_threshold_comparison, threshold_comparison_figure
    _, adaptive, fixed = flights
    assert fixed.summary["seed_false_alarm"] and not adaptive.summary["seed_false_alarm"]
    fig = threshold_comparison_figure(adaptive, fixed, title="hard ×1")
    try:
        title = fig._suptitle.get_text()
        t = fixed.summary["seed_first_false_alarm_time"]
        assert title == f"hard ×1\nadaptive: no false alarm / fixed: false alarm at t = {t:.2f} s"
        assert "True" not in title and "False" not in title
        labels = [x.get_text() for x in fig.axes[0].get_legend().get_texts()]
        assert "fixed-threshold alarm" in labels
    finally:
        plt.close(fig)
    p = plot_threshold_comparison(adaptive, fixed, tmp_path / "cmp.png")
    assert p.stat().st_size > 10_000


def test_animation_frames_carry_the_time(flights, tmp_path):
    from PIL import Image
    from fdf_fmu.plots import animate_flight, frame_title
    res = flights[0]
    assert frame_title(res, 301).endswith(f"t = {res.t[300]:.2f} s")
    assert frame_title(res, 301).startswith("fdf-fmu: scenario 'paper'")
    p = animate_flight(res, tmp_path / "a.gif", frames=2)
    with Image.open(p) as im:
        assert im.n_frames == 2
