"""Model checks: numbers against independent numpy computations on constructed models."""

import json

import numpy as np
import pytest

from fdf_fmu.model import load_model, model_from_dict
from fdf_fmu.model_checks import check_model, format_model_report


def _sig(p, k):
    return [{"name": f"{p}{i}", "unit": "1"} for i in range(k)]


def _model(A, B, C):
    A, B, C = (np.asarray(M, float) for M in (A, B, C))
    return model_from_dict({"A": A.tolist(), "B": B.tolist(), "C": C.tolist(),
                            "states": _sig("x", A.shape[0]), "inputs": _sig("u", B.shape[1]),
                            "outputs": _sig("y", C.shape[0])})


def _codes(rep):
    return [f.code for f in rep.findings]


def test_fighter_numbers_and_the_B_warning(fighter):
    rep = check_model(fighter)
    s = np.linalg.svd(fighter.B, compute_uv=False)
    assert np.allclose(rep.singular_values_B, s)
    assert rep.rank_B == 5 and rep.B_ratio == pytest.approx(s[-1] / s[0])
    assert rep.B_ratio < 1e-3  # σ_min(B) ≈ 0.005 (the model file's provenance says so)
    [f] = [f for f in rep.findings if f.code == "B_conditioning"]
    assert f"{s[-1] / s[0]:.2e}" in f.message and "split" in f.message
    # C = I: the output directions are B's columns
    Bn = fighter.B / np.linalg.norm(fighter.B, axis=0)
    assert np.allclose(rep.markov_cosines, np.abs(Bn.T @ Bn))
    assert np.allclose(rep.CB_cosines, rep.markov_cosines)
    assert rep.observability_rank == 5 and rep.unstable.size == 0 and rep.marginal.size == 0
    assert "collinear" not in _codes(rep)  # worst pair is the ailerons, |cos| = 0.93
    json.dumps(rep.to_dict())
    assert "σ_min/σ_max" in format_model_report(rep)


def test_rank_deficient_B(fighter):
    B = np.array(fighter.B)
    B[:, 4] = B[:, 0] + 0.5 * B[:, 2]
    rep = check_model(_model(fighter.A, B, fighter.C))
    assert rep.rank_B == 4 == np.linalg.matrix_rank(B) and rep.B_ratio == 0.0
    [f] = [f for f in rep.findings if f.code == "B_rank"]
    assert "rank(B) = 4 < 5" in f.message and "cannot be" in f.message


def test_small_sigma_min_is_reported_with_its_number():
    rng = np.random.default_rng(1)
    U = np.linalg.qr(rng.normal(size=(5, 5)))[0]
    W = np.linalg.qr(rng.normal(size=(5, 5)))[0]
    s = np.array([3.0, 2.0, 1.0, 0.5, 0.0017])
    B = U @ np.diag(s) @ W.T
    rep = check_model(_model(-np.eye(5) + 0.1 * rng.normal(size=(5, 5)), B, np.eye(5)))
    assert np.allclose(rep.singular_values_B, s)
    [f] = [f for f in rep.findings if f.code == "B_conditioning"]
    assert "5.67e-04" in f.message and "0.0017" in f.message
    clean = check_model(_model(-np.eye(5), U @ np.diag([3, 2, 1, 0.5, 0.1]) @ W.T, np.eye(5)))
    assert "B_conditioning" not in _codes(clean) and "B_rank" not in _codes(clean)


def test_collinear_pair_and_second_order_markov_parameter():
    f16 = load_model("f16_lateral_502fts")
    # a third input entering the bank angle only: C b = 0 (phi unmeasured), so its residual
    # direction is the second Markov parameter C A b; a fourth nearly parallel to the rudder
    b_phi = np.array([0.0, 1.0, 0.0, 0.0])
    b_twin = f16.B[:, 1] * 1.3 + np.array([0, 0, 1e-4, 0])
    B = np.column_stack([f16.B, b_phi, b_twin])
    rep = check_model(_model(f16.A, B, f16.C))
    assert rep.detection_orders == (1, 1, 2, 1)
    assert np.isnan(rep.CB_cosines[2, 0])  # C b = 0 has no direction
    d = f16.C @ f16.A @ b_phi
    d0 = f16.C @ f16.B[:, 0]
    want = abs(d @ d0) / np.linalg.norm(d) / np.linalg.norm(d0)
    assert rep.markov_cosines[2, 0] == pytest.approx(want, rel=1e-12)
    assert "detection_order" in _codes(rep)
    [f] = [f for f in rep.findings if f.code == "collinear"]
    c = rep.markov_cosines[1, 3]
    assert c > 0.99 and f"{c:.4f}" in f.message and "u1 and u3" in f.message


def test_undetectable_unobservable_unstable_marginal():
    A = np.diag([0.5, 0.0, -1.0, -2.0])  # unstable, marginal, stable, stable (unmeasured)
    C = np.eye(4)[:3]
    B = np.column_stack([np.eye(4)[:, 0], np.eye(4)[:, 3]])
    rep = check_model(_model(A, B, C))
    codes = _codes(rep)
    for code in ("unstable", "marginal", "unobservable", "undetectable"):
        assert code in codes
    assert rep.observability_rank == 3
    assert np.allclose(rep.unstable, [0.5]) and np.allclose(rep.marginal, [0.0])
    assert rep.detection_orders[1] is None
    text = format_model_report(rep)
    assert "u1: C A^k b = 0" in text and "0.5" in text


def test_observability_conditioning_is_scale_free(fighter):
    # rescaling time (A -> c A) must not change the scale-free observability numbers
    r1, r2 = check_model(fighter), check_model(_model(50 * fighter.A, fighter.B, fighter.C))
    assert r1.observability_condition == pytest.approx(r2.observability_condition, rel=1e-9)
    # x2 reaches the only output through a 1e-9 coupling: barely observable
    A = np.array([[-1.0, 1e-9], [0.0, -2.0]])
    rep = check_model(_model(A, np.eye(2), [[1.0, 0.0]]))
    assert rep.observability_condition > 1e8
    assert "observability_conditioning" in _codes(rep)


def _fighter_dict():
    from fdf_fmu.model import models_dir
    return json.loads((models_dir() / "fighter_h0.5km_ma0.6.json").read_text(encoding="utf-8"))


def test_an_unobservable_mode_is_an_error_naming_its_states_and_no_filter_is_designed(fighter):
    """The fighter measuring only its lateral states: the short period (alpha, q) never
    reaches the outputs.  It stays an eigenvalue of A - L C for every L, so the design,
    which assigns all n eigenvalues, always fails: an error, not a warning."""
    from fdf_fmu.design import design_filter
    from fdf_fmu.errors import DesignError
    d = _fighter_dict()
    d["C"], d["D"] = np.eye(5)[2:].tolist(), "zeros(3,5)"  # beta, p, r
    model = model_from_dict(d)
    rep = check_model(model)
    [f] = [f for f in rep.findings if f.code == "unobservable"]
    assert f.severity == "error" and f in rep.errors and f not in rep.warnings
    short = np.linalg.eigvals(fighter.A[:2, :2])
    assert np.allclose(sorted(rep.unobservable_modes, key=abs), [short[short.imag > 0][0]])
    assert f"{short.real[0]:.4g}±{abs(short.imag[0]):.4g}j" in f.message
    assert "(moving alpha, q)" in f.message and "design and calibrate refuse it" in f.message
    assert "error: observability rank 3 < n = 5" in format_model_report(rep)
    data = json.loads(json.dumps(rep.to_dict()))
    assert np.allclose(data["unobservable_modes"], [[rep.unobservable_modes[0].real,
                                                     rep.unobservable_modes[0].imag]])
    assert {"code": "unobservable", "severity": "error", "message": f.message} in data["findings"]
    lateral = model.fault_directions(["right_aileron", "rudder"])
    with pytest.raises(DesignError):
        design_filter(model.A, model.C, lateral, [[-2, -3, -4], [-5], [-6]])
    assert check_model(fighter).errors == ()


def test_an_output_that_measures_nothing_and_units_that_c_does_not_convert():
    d = _fighter_dict()
    d["C"] = np.eye(5).tolist()
    d["outputs"] = [{"name": s["name"] + "_m", "unit": s["unit"]} for s in d["states"]]
    d["C"][4] = [0.0] * 5  # r_m: zero rows of C and D
    d["outputs"][1]["unit"] = "deg/s"  # q_m in deg/s reads q in rad/s with C = 1
    d["outputs"][3]["unit"] = "deg"  # p_m an angle reading the rate p
    codes = {(f.code, f.message.split(" ")[1]): f for f in check_model(model_from_dict(d)).findings}
    dead = codes["dead_output", "r_m:"]
    assert dead.severity == "warning" and "rows of C and D are zero" in dead.message
    q = codes["unit_mismatch", "q_m"]
    assert "reads state q (rad/s) alone, C = 1" in q.message and "57.2958 deg/s" in q.message
    assert "C should be 57.2958" in q.message and "57.3 times off" in q.message
    assert "an angle cannot be a multiple of a rate" in codes["unit_mismatch", "p_m"].message
    # the conversion written into C, or a gain between equal units: no warning
    d["C"][1][1], d["outputs"][3]["unit"] = 180 / np.pi, "rad/s"
    d["C"][0][0] = 2.0
    left = [f.code for f in check_model(model_from_dict(d)).findings]
    assert "unit_mismatch" not in left and "dead_output" in left


@pytest.mark.parametrize("unit, hint", [("dge/s", "deg/s"), ("degre/s", "deg/s"),
                                        ("radd", "rad"), ("deg/s^2", None), ("mrad", None),
                                        ("m/s", None), ("degC", None), ("deg/min", None)])
def test_a_unit_that_looks_like_a_typo_gets_a_did_you_mean(unit, hint):
    d = _fighter_dict()
    d["states"][1]["unit"] = unit
    found = [f for f in check_model(model_from_dict(d)).findings
             if f.code == "unit" and f.message.startswith("state")]  # and output q
    if hint is None:
        assert found == []
    else:
        [f] = found
        assert f.message.startswith(f"state q: unit {unit!r}")
        assert f"did you mean {hint!r}?" in f.message and "fallback range" in f.message


def test_an_unstable_model_says_how_fast_and_what_it_does_to_generated_manoeuvres():
    A = np.diag([0.5, -1.0])
    [f] = [f for f in check_model(_model(A, np.eye(2), np.eye(2))).findings if f.code == "unstable"]
    assert f"doubles every {np.log(2) / 0.5:.3g} s" in f.message
    assert "generated from the model" in f.message and f"x{np.exp(5):.2g} over 10 s" in f.message


def test_a_mode_faster_than_the_step_is_refused_naming_the_entry(fighter):
    from fdf_fmu.errors import ModelError
    from fdf_fmu.model import available_models
    from fdf_fmu.model_checks import check_time_scales
    for name in available_models():
        check_time_scales(load_model(name), 0.05)
    d = _fighter_dict()
    d["A"][3][2] = 1e12  # dp/dt per beta, an exponent slip
    with pytest.raises(ModelError) as exc:
        check_time_scales(model_from_dict(d, source="plane.json"), 0.01)
    msg = str(exc.value)
    assert msg.startswith("plane.json: A[3][2] = 1e+12 (dp/dt per beta)")
    assert "h = 0.01 s" in msg and "No aircraft mode is that fast" in msg
    # an oscillation with fewer than two samples a period, and an unstable mode that
    # more than doubles in a step; a fast stable real mode is exact under the hold
    osc = _model([[0.0, 400.0], [-400.0, 0.0]], np.eye(2), np.eye(2))
    with pytest.raises(ModelError, match=r"A\[0\]\[1\] = 400 .*oscillates at 400 rad/s"):
        check_time_scales(osc, 0.01)
    check_time_scales(osc, 0.005)
    with pytest.raises(ModelError, match="doubles every"):
        check_time_scales(_model([[100.0]], [[1.0]], [[1.0]]), 0.01)
    check_time_scales(_model([[-1e6]], [[1.0]], [[1.0]]), 0.01)
