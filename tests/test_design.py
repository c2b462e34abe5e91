"""Design library: structure promised by the left-eigenvector assignment (seed section 2)."""

import json
import warnings

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from conftest import angle_to_subspace
from fdf_fmu.analysis import DesignError, analyse_faults, invariant_zeros
from fdf_fmu.bank import design_bank, paper_bank, zoh
from fdf_fmu.design import DesignWarning, design_filter
from fdf_fmu.model import load_model, models_dir


def _multiset_close(a, b, rtol=1e-8):
    a, b = np.sort_complex(np.asarray(a, complex)), np.sort_complex(np.asarray(b, complex))
    scale = max(1.0, np.max(np.abs(b)))
    # greedy matching: robust to the ordering of near-equal repeated values
    left = list(a)
    for z in b:
        k = int(np.argmin([abs(z - w) for w in left]))
        if abs(z - left[k]) > rtol * scale:
            return False
        left.pop(k)
    return True


def _invariance(G, T):
    """‖(I - P_T) G T‖ / ‖G‖ computed here, independently of the library."""
    Q, _ = np.linalg.qr(T)
    GT = G @ Q
    return np.linalg.norm(GT - Q @ Q.T @ GT, 2) / np.linalg.norm(G, 2)


def _check_design(d, A, C, F, spectra, rtol=1e-8):
    G = A - d.L @ C
    assert np.allclose(G, d.G, atol=1e-12 * np.linalg.norm(G))
    assert np.allclose(d.paper_gain, -d.L)
    for T in d.detection_spaces:
        assert _invariance(G, T) <= 1e-9
    assert _multiset_close(np.linalg.eigvals(G), np.concatenate([np.asarray(s, complex) for s in spectra]),
                           rtol)
    assert np.isrealobj(d.L)


# ----------------------------------------------------------------- the paper's filters

def test_paper_filter_2_reproduces_printed_L2(fighter):
    raw = json.loads((models_dir() / "fighter_h0.5km_ma0.6.json").read_text())
    L2 = np.array(raw["paper_designs"]["filter_2"]["printed_gain_L2_paper_convention"])
    F = fighter.fault_directions(["right_aileron", "left_aileron"])
    spectra = [[-3, -3, -3], [-3], [-3]]
    d = design_filter(fighter.A, fighter.C, F, spectra)
    assert np.max(np.abs(d.paper_gain - L2)) < 0.5e-4  # printed to 4 decimals
    _check_design(d, fighter.A, fighter.C, F, spectra)


def test_paper_filter_1_spectrum_and_invariance(fighter):
    F = fighter.fault_directions(["right_horizontal_tail", "left_horizontal_tail", "rudder"])
    spectra = [[-2, -3], [-3], [-3], [-3]]
    d = design_filter(fighter.A, fighter.C, F, spectra)
    assert d.detection_orders == (1, 1, 1)
    assert d.analysis.v0 == 2
    assert _multiset_close(d.closed_loop_eigenvalues, [-2, -3, -3, -3, -3])
    _check_design(d, fighter.A, fighter.C, F, spectra)
    # singular values reported are those of V; conditioning is moderate (no small one)
    assert np.allclose(d.singular_values_V, np.linalg.svd(d.V, compute_uv=False))
    assert d.singular_values_V.min() > 0.3


def test_conditioning_sweep_never_worse_than_start(fighter):
    F = fighter.fault_directions(["right_horizontal_tail", "left_horizontal_tail", "rudder"])
    spectra = [[-2, -3], [-3], [-3], [-3]]
    swept = design_filter(fighter.A, fighter.C, F, spectra)
    unswept = design_filter(fighter.A, fighter.C, F, spectra, max_sweeps=0)
    assert swept.condition_number <= unswept.condition_number * (1 + 1e-12)


@pytest.mark.parametrize("which", [0, 1])
def test_residual_stays_in_fault_direction(fighter, which):
    """e' = G e + f_i mu(t), e(0) = 0 (scipy solve_ivp): C e stays in C T_i."""
    bank = paper_bank()
    spec = bank.filters[which]
    d = design_bank(fighter, bank)[which]
    for i, name in enumerate(spec.faults):
        f = fighter.B[:, fighter.input_index(name)]
        mu = lambda t: np.sin(3 * t) + 0.5 * np.cos(0.7 * t) + 0.2
        sol = solve_ivp(lambda t, e: d.G @ e + f * mu(t), (0, 6), np.zeros(fighter.n_states),
                        rtol=1e-12, atol=1e-14, dense_output=True)
        CT = fighter.C @ d.detection_spaces[i]
        for t in np.linspace(0.05, 6, 60):
            r = fighter.C @ sol.sol(t)
            assert angle_to_subspace(r, CT) <= 1e-6
        # and it is not trivially zero
        assert np.linalg.norm(fighter.C @ sol.sol(3.0)) > 1e-3


def test_discrete_design_exact_sampled_data(fighter):
    h = 0.01
    designs = design_bank(fighter, paper_bank(), h=h)
    Phi, Gam = zoh(fighter.A, fighter.B, h)
    assert np.allclose(Phi, sla.expm(fighter.A * h), rtol=0, atol=1e-14)
    for spec, d in zip(paper_bank().filters, designs):
        Fd = Gam[:, [fighter.input_index(n) for n in spec.faults]]
        want = [np.exp(np.asarray(s, complex) * h) for s in spec.spectra]
        _check_design(d, Phi, fighter.C, Fd, want)
        assert d.domain == "discrete"


def test_f16_lateral_partial_measurement():
    m = load_model("f16_lateral_502fts")
    assert m.n_outputs == 3 and not np.allclose(m.C, np.eye(4)[:3])
    spectra = [[-2, -2.5], [-3], [-4]]
    d = design_filter(m.A, m.C, m.B, spectra)
    _check_design(d, m.A, m.C, m.B, spectra)
    for i in range(2):
        f = m.B[:, i]
        sol = solve_ivp(lambda t, e: d.G @ e + f * np.sin(2 * t), (0, 4), np.zeros(4),
                        rtol=1e-12, atol=1e-14, dense_output=True)
        for t in np.linspace(0.1, 4, 20):
            assert angle_to_subspace(m.C @ sol.sol(t), m.C @ d.detection_spaces[i]) <= 1e-6


def test_repeated_eigenvalue_rejected_where_admissible_space_too_small():
    m = load_model("f16_lateral_502fts")
    with pytest.raises(DesignError, match="appears 2 times.*dimension 1"):
        design_filter(m.A, m.C, m.B, [[-2, -2], [-3], [-4]])


# ----------------------------------------------------------------- bad input

def _zero_system():
    """Companion system with a transmission zero at -1 common to both outputs."""
    A = np.array([[0.0, 1, 0], [0, 0, 1], [-6, -11, -6]])
    C = np.array([[1.0, 1, 0], [0, 1, 1]])
    f = np.array([[0.0], [0], [1]])
    return A, C, f


def test_invariant_zeros_match_transfer_function():
    A, C, f = _zero_system()
    z = invariant_zeros(A, f, C)
    assert z.shape == (1,) and abs(z[0] + 1) < 1e-9
    # the pencil really loses rank there, and only there
    P = lambda s: np.block([[A - s * np.eye(3), f], [C, np.zeros((2, 1))]])
    assert np.linalg.svd(P(-1.0), compute_uv=False)[-1] < 1e-12
    assert np.linalg.svd(P(-2.0), compute_uv=False)[-1] > 1e-3


@pytest.mark.parametrize("args, message", [
    (lambda m: (m.A[:4], m.C, m.B[:, :2]), "A must be square"),
    (lambda m: (m.A, m.C[:, :4], m.B[:, :2]), "C has shape"),
    (lambda m: (np.where(np.eye(5) == 1, np.nan, m.A), m.C, m.B[:, :2]), "non-finite"),
    (lambda m: (m.A, m.C, m.B[:4, :2]), "faults has shape"),
])
def test_bad_shapes_and_values(fighter, args, message):
    A, C, F = args(fighter)
    with pytest.raises(DesignError, match=message):
        design_filter(A, C, F, [[-3, -3, -3], [-3], [-3]])


@pytest.mark.parametrize("spectra, message", [
    ([[-3 + 1j, -3, -3], [-3], [-3]], "not closed under complex conjugation"),
    ([[-3, -3, 0.5], [-3], [-3]], "unstable"),
    ([[-3, -3], [-3], [-3]], "Λ_0 has 2 eigenvalue.*needs 3"),
    ([[-3, -3, -3], [-3]], "q \\+ 1 = 3 sets"),
    ([[-3, -3, np.nan], [-3], [-3]], "non-finite"),
])
def test_bad_spectra(fighter, spectra, message):
    F = fighter.fault_directions(["right_aileron", "left_aileron"])
    with pytest.raises(DesignError, match=message):
        design_filter(fighter.A, fighter.C, F, spectra)


def test_eigenvalue_at_invariant_zero_rejected():
    A, C, f = _zero_system()
    with pytest.raises(DesignError, match="invariant zero of \\(C, A, F̂_0\\)"):
        design_filter(A, C, f, [[-1, -4], [-5]])
    # away from the zero the zero still constrains the structure: the admissible left
    # eigenvector for every λ in Λ_0 is the same vector [1, 1, 0] (it annihilates f and
    # maps into the row space of C for all λ), and the error says so
    with pytest.raises(DesignError, match="invariant zeros.*-1"):
        design_filter(A, C, f, [[-2.5, -4], [-5]])


def test_non_separable_faults_rejected(fighter):
    f = fighter.B[:, [0]]
    with pytest.raises(DesignError, match="not output separable"):
        design_filter(fighter.A, fighter.C, np.hstack([f, 2 * f]), [[-3, -3, -3], [-3], [-3]])


def test_undetectable_and_too_many_faults():
    # a direction that only drives an unobservable mode never reaches the output
    A = np.diag([-1.0, -2.0])
    C = np.array([[1.0, 0.0]])
    with pytest.raises(DesignError, match="undetectable"):
        design_filter(A, C, np.array([[0.0], [1.0]]), [[-3], [-4]])
    with pytest.raises(DesignError, match="2 faults cannot be isolated with 1 outputs"):
        analyse_faults(A, C, np.eye(2))


def test_poor_conditioning_warns():
    m = load_model("f16_lateral_502fts")
    with pytest.warns(DesignWarning, match="poorly conditioned"):
        design_filter(m.A, m.C, m.B, [[-2, -2.5], [-3], [-4]], warn_condition=10.0)


# ----------------------------------------------------------------- property tests

@st.composite
def _systems(draw):
    n = draw(st.integers(3, 6))
    m = draw(st.integers(2, n))
    q = draw(st.integers(1, min(2, m - 1) if m > 2 else 1))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    C = rng.normal(size=(m, n))
    orders = [draw(st.sampled_from([1, 2])) for _ in range(q)]
    cols = []
    for v in orders:
        if v == 1:
            cols.append(rng.normal(size=n))
        else:  # C f = 0: f in the null space of C (exists since m < n needed)
            N = sla.null_space(C)
            cols.append(N @ rng.normal(size=N.shape[1]) if N.shape[1] else rng.normal(size=n))
    F = np.column_stack(cols)
    # distinct stable eigenvalues, one complex pair where room allows
    vals = list(-np.sort(rng.uniform(0.5, 6.0, size=n)))
    return A, C, F, vals, draw(st.booleans())


def _independent_reason_holds(msg, A, C, F, spectra):
    """Check a DesignError's stated reason with independent computations."""
    n, m, q = A.shape[0], C.shape[0], F.shape[1]
    if "cannot be isolated with" in msg:
        return q > m
    orders = []
    for i in range(q):
        g, v = F[:, i], None
        for k in range(1, n + 1):
            if np.linalg.norm(C @ g) > 1e-9 * np.linalg.norm(C, 2) * np.linalg.norm(A, 2) ** (k - 1) * np.linalg.norm(F[:, i]):
                v = k
                break
            g = A @ g
        orders.append(v)
    if "undetectable" in msg:
        return None in orders
    dirs = np.column_stack([C @ np.linalg.matrix_power(A, v - 1) @ F[:, i] for i, v in enumerate(orders)])
    if "not output separable" in msg:
        dn = dirs / np.linalg.norm(dirs, axis=0)
        return np.linalg.svd(dn, compute_uv=False)[-1] < 1e-5
    if "exceeds the state dimension" in msg:
        return sum(orders) > n
    if "detection spaces are linearly dependent" in msg:
        T = np.column_stack([np.linalg.matrix_power(A, k) @ F[:, i] for i, v in enumerate(orders)
                             for k in range(v)])
        return np.linalg.matrix_rank(T) < T.shape[1]
    # anything else (a mis-sized set, a degenerate admissible space, an eigenvalue on an
    # invariant zero) is not expected for distinct random eigenvalues: count it as false
    return False


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(_systems())
def test_random_designs_keep_their_promises(system):
    A, C, F, vals, use_pair = system
    try:
        an = analyse_faults(A, C, F)
    except DesignError as exc:
        assert _independent_reason_holds(str(exc), A, C, F, None), str(exc)
        return
    sizes = [an.v0, *an.detection_orders]
    pool = list(vals)
    spectra = []
    for s in sizes:
        if use_pair and s >= 2 and len(pool) >= 2:
            re_ = pool.pop()
            pool.pop()
            spectra.append([re_ + 0.7j, re_ - 0.7j] + [pool.pop() for _ in range(s - 2)])
            use_pair = False
        else:
            spectra.append([pool.pop() for _ in range(s)])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DesignWarning)
        try:
            d = design_filter(A, C, F, spectra)
        except DesignError as exc:
            if "achieved eigenvalues miss" in str(exc):  # refused as too ill-conditioned:
                return  # the refusal is the promised structure; nothing to check beyond it
            assert _independent_reason_holds(str(exc), A, C, F, spectra), str(exc)
            return
    requested = np.concatenate([np.asarray(s, complex) for s in spectra])
    if caught:  # a flagged design must be flagged for a true reason
        assert d.condition_number > 1e6 or not _multiset_close(
            np.linalg.eigvals(A - d.L @ C), requested, 1e-8)
        return
    # an accepted, unflagged design keeps every promise at the tolerances
    for T in d.detection_spaces:
        assert _invariance(A - d.L @ C, T) <= 1e-9
    assert _multiset_close(np.linalg.eigvals(A - d.L @ C), requested, 1e-8)
