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
