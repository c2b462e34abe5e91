"""Detectability analysis for Beard-Jones detection filters (seed paper, section 2).

For a pair ``(C, A)`` and fault directions ``F = [f_1 ... f_q]`` this module gives
the detection orders ``v_i``, the detection spaces ``T_i``, the output directions
``C A^(v_i - 1) f_i``, the output-separability margin, ``v_0``, the complementary
fault sets ``F̂_i`` of eq. 15 and the invariant zeros of every ``(C, A, F̂_i)``.

The same functions serve continuous and discrete (sampled-data) designs: nothing here
depends on whether ``A`` is a generator or a transition matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from .errors import DesignError

__all__ = ["DesignError", "FaultAnalysis", "analyse_faults", "detection_order",
           "invariant_zeros", "complementary_sets", "DEFAULT_RTOL", "generic_numbers"]

#: Relative tolerance used for numerical rank decisions.
DEFAULT_RTOL = 1e-9


def generic_numbers(count: int, salt: int = 0) -> np.ndarray:
    """Deterministic, generic (equidistributed, irrational-step) numbers in (-1, 1).

    Used where an algorithm needs "random" directions only to avoid a non-generic
    coincidence.  No ``numpy.random``: this code also runs inside the FMU, where numpy
    random generators crashed host processes at exit (pythonfmu pitfall).
    """
    k = np.arange(1, count + 1) + 7919 * salt
    return 2.0 * np.mod(k * 0.6180339887498949 + np.sqrt(2.0) * salt, 1.0) - 1.0



@dataclass(frozen=True, eq=False)
class FaultAnalysis:
    """Result of :func:`analyse_faults`.

    Attributes
    ----------
    detection_orders : tuple of int
        ``v_i``: smallest ``k >= 1`` with ``C A^(k-1) f_i != 0``.
    detection_spaces : tuple of ndarray
        ``T_i = [f_i, A f_i, ..., A^(v_i-1) f_i]``, shape (n, v_i).
    output_directions : ndarray
        (m, q) array whose column ``i`` is ``C A^(v_i-1) f_i``: the direction of the
        residual that fault ``i`` produces.
    separability_margin : float
        ``σ_min`` of ``output_directions`` (0 means not output separable).
    separability_margin_normalised : float
        The same with unit-norm columns: scale-free, in [0, 1].
    v0 : int
        ``n - Σ v_i``: number of eigenvalues not tied to any detection space.
    mutually_detectable : bool
        The detection spaces are independent, output separable and ``Σ v_i <= n``.
    complementary_sets : tuple of ndarray
        ``F̂_0 = [T_1 ... T_q]`` and ``F̂_i`` = all detection spaces but ``T_i`` (eq. 15).
    invariant_zeros : tuple of ndarray
        Invariant zeros of ``(C, A, F̂_i)`` for ``i = 0..q``; the eigenvalues assigned in
        ``Λ_i`` must avoid them.
    """

    detection_orders: tuple
    detection_spaces: tuple
    output_directions: np.ndarray
    separability_margin: float
    separability_margin_normalised: float
    v0: int
    mutually_detectable: bool
    complementary_sets: tuple
    invariant_zeros: tuple


def _check_matrix(M, name, *, shape=None, ndim=2):
    try:
        M = np.asarray(M, dtype=float)
    except (TypeError, ValueError):
        raise DesignError(f"{name} must be a real numeric array, got {M!r:.80}") from None
    if M.ndim != ndim:
        raise DesignError(f"{name} must be {ndim}-D, got shape {M.shape}")
    if shape is not None:
        for k, (got, want) in enumerate(zip(M.shape, shape)):
            if want is not None and got != want:
                raise DesignError(f"{name} has shape {M.shape}; dimension {k} must be {want}")
    if not np.all(np.isfinite(M)):
        idx = tuple(np.argwhere(~np.isfinite(M))[0])
        raise DesignError(f"{name} has a non-finite entry at {idx}: {M[idx]}")
    return M


def check_system(A, C, faults):
    """Validate and convert ``A`` (n×n), ``C`` (m×n) and ``faults`` (n×q)."""
    A = _check_matrix(A, "A")
    if A.shape[0] != A.shape[1]:
        raise DesignError(f"A must be square, got shape {A.shape}")
    n = A.shape[0]
    C = _check_matrix(C, "C", shape=(None, n))
    F = np.asarray(faults, dtype=float) if not isinstance(faults, np.ndarray) else faults
    if F.ndim == 1:
        F = F.reshape(-1, 1)
    F = _check_matrix(F, "faults", shape=(n, None))
    if F.shape[1] == 0:
        raise DesignError("faults has no columns: give at least one fault direction")
    return A, C, F


def detection_order(A, C, f, *, rtol=DEFAULT_RTOL) -> int:
    """Detection order of fault direction ``f``: smallest ``k >= 1`` with ``C A^(k-1) f != 0``.

    "Zero" is judged relative to ``‖C‖ ‖A‖^(k-1) ‖f‖`` with tolerance ``rtol``.

    Raises
    ------
    DesignError
        If ``C A^k f`` vanishes for every ``k < n``: the fault cannot be seen at the output.
    """
    n = A.shape[0]
    nc, na, nf = np.linalg.norm(C, 2), max(np.linalg.norm(A, 2), 1e-300), np.linalg.norm(f)
    if nf == 0:
        raise DesignError("a fault direction is the zero vector: it cannot be detected")
    g = np.array(f, dtype=float)
    for k in range(1, n + 1):
        if np.linalg.norm(C @ g) > rtol * nc * na ** (k - 1) * nf:
            return k
        g = A @ g
    raise DesignError(f"fault direction {np.array2string(np.asarray(f), precision=4)} is "
                      f"undetectable: C A^k f = 0 for k = 0..{n - 1} (it never reaches the "
                      "measured outputs; measure another state or drop this fault)")


def complementary_sets(spaces):
    """``F̂_0 = [T_1 … T_q]`` and ``F̂_i`` = every ``T_j`` with ``j != i`` (seed eq. 15)."""
    n = spaces[0].shape[0]
    full = np.hstack(spaces)
    out = [full]
    for i in range(len(spaces)):
        others = [T for j, T in enumerate(spaces) if j != i]
        out.append(np.hstack(others) if others else np.zeros((n, 0)))
    return tuple(out)


def _rosenbrock(A, B, C, D):
    n = A.shape[0]
    k, m = B.shape[1], C.shape[0]
    M = np.block([[A, B], [C, D]])
    N = np.zeros_like(M)
    N[:n, :n] = np.eye(n)
    return M, N, n, k, m


def _rank_drop(M, N, lam, rank, rtol):
    # rank drop below the normal rank, judged relative to the largest singular value
    s = np.linalg.svd(M - lam * N, compute_uv=False)
    return rank >= 1 and s[rank - 1] <= rtol * 1e3 * s[0]


def invariant_zeros(A, B, C, D=None, *, rtol=DEFAULT_RTOL) -> np.ndarray:
    """Invariant zeros of ``(A, B, C, D)``: where the Rosenbrock pencil
    ``[[A - λI, B], [C, D]]`` loses rank.

    A square pencil is solved directly as a generalized eigenvalue problem
    (:func:`scipy.linalg.eigvals`).  A non-square pencil (more outputs than inputs,
    or the transpose) is squared down twice with fixed generic combinations of
    its outputs; a zero of the original system is a zero of every square-down, so the
    common finite eigenvalues are the candidates, and each candidate is confirmed by
    a rank test of the original pencil.

    Returns
    -------
    ndarray of complex
        The zeros, sorted; empty if there are none.
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    C = np.asarray(C, float)
    if D is None:
        D = np.zeros((C.shape[0], B.shape[1]))
    m, k = C.shape[0], B.shape[1]
    if m < k:  # zeros are invariant under transposition
        return invariant_zeros(A.T, C.T, B.T, D.T, rtol=rtol)
    M, N, n, k, m = _rosenbrock(A, B, C, D)
    g = generic_numbers(2, salt=1)
    probe = complex(g[0], g[1])
    normal_rank = np.linalg.matrix_rank(M - probe * N, tol=rtol * np.linalg.norm(M, 2) * 1e3)

    def finite_eigs(Ms, Ns):
        w, beta = sla.eig(Ms, Ns, right=False, homogeneous_eigvals=True)
        keep = np.abs(beta) > 1e-10 * np.maximum(np.abs(w), 1.0)
        return w[keep] / beta[keep]

    if m == k:
        cand = finite_eigs(M, N)
        other = None
    else:
        sets = []
        for trial in range(2):
            G0 = generic_numbers(m * k, salt=2 + trial).reshape(m, k)
            R = np.linalg.qr(G0)[0].T  # k x m, orthonormal rows
            Q = sla.block_diag(np.eye(n), R)
            sets.append(finite_eigs(Q @ M, Q @ N))
        cand, other = sets
    scale = max(1.0, np.linalg.norm(A, 2))
    zeros = []
    for lam in cand:
        if other is not None and (other.size == 0 or np.min(np.abs(other - lam)) > 1e-6 * scale):
            continue
        if _rank_drop(M, N, lam, normal_rank, rtol):
            zeros.append(lam)
    z = np.array(zeros, dtype=complex)
    return z[np.lexsort((z.imag, z.real))] if z.size else z


def analyse_faults(A, C, faults, *, rtol=DEFAULT_RTOL, require_solvable=True) -> FaultAnalysis:
    """Detection orders, detection spaces, separability and zeros of a fault set.

    Parameters
    ----------
    A : (n, n) array_like
        State matrix (continuous ``A`` or discrete transition matrix ``Φ``).
    C : (m, n) array_like
        Output matrix.
    faults : (n, q) array_like
        Fault directions ``f_i`` as columns (for surface damage, columns of ``B``;
        seed eq. 17).
    rtol : float
        Relative tolerance of rank decisions.
    require_solvable : bool
        Raise :class:`DesignError` when the faults are not mutually detectable
        (default); otherwise return the analysis with ``mutually_detectable=False``.

    Returns
    -------
    FaultAnalysis

    Raises
    ------
    DesignError
        A fault is undetectable, there are fewer outputs than faults, the faults are not
        output separable, ``Σ v_i > n``, or the detection spaces are dependent.

    References
    ----------
    Hu & Liu (2001), section 2, step 1 and eq. 15; Definition 1 (output separability).
    """
    A, C, F = check_system(A, C, faults)
    n, q, m = A.shape[0], F.shape[1], C.shape[0]
    if require_solvable and q > m:
        raise DesignError(f"{q} faults cannot be isolated with {m} outputs: a Beard-Jones "
                          "filter needs at least one output per fault; split the faults "
                          "over several filters or measure more outputs")
    orders, spaces, D = _detection_spaces(A, C, F, rtol)
    sv = np.linalg.svd(D, compute_uv=False)
    margin = float(sv[-1]) if q <= m else 0.0
    Dn = D / np.linalg.norm(D, axis=0)
    margin_n = float(np.linalg.svd(Dn, compute_uv=False)[-1]) if q <= m else 0.0
    v0 = n - sum(orders)
    full = np.hstack(spaces)
    indep = v0 >= 0 and np.linalg.matrix_rank(full, tol=rtol * np.linalg.norm(full, 2)) == full.shape[1]
    separable = q <= m and margin_n > rtol * 1e3
    sets = complementary_sets(spaces)
    zeros = tuple(invariant_zeros(A, Fi, C, rtol=rtol) if Fi.shape[1] else
                  invariant_zeros(A, np.zeros((n, 0)), C, rtol=rtol) for Fi in sets)
    ok = separable and indep
    if require_solvable and not ok:
        _raise_unsolvable(separable, margin_n, v0, orders, n)
    return FaultAnalysis(tuple(orders), tuple(spaces), D, margin, margin_n, v0, ok, sets, zeros)


def _detection_spaces(A, C, F, rtol):
    """Detection orders ``v_i``, spaces ``T_i = [f_i … A^(v_i-1) f_i]`` and the output
    directions ``C A^(v_i-1) f_i`` as the columns of one array."""
    n = A.shape[0]
    orders, spaces, dirs = [], [], []
    for i in range(F.shape[1]):
        v = detection_order(A, C, F[:, i], rtol=rtol)
        T = np.empty((n, v))
        g = F[:, i].copy()
        for k in range(v):
            T[:, k] = g
            g = A @ g
        orders.append(v)
        spaces.append(T)
        dirs.append(C @ T[:, -1])
    return orders, spaces, np.column_stack(dirs)


def _raise_unsolvable(separable, margin_n, v0, orders, n):
    """The :class:`DesignError` saying which mutual-detectability condition fails."""
    if not separable:
        raise DesignError(
            "faults are not output separable: the output directions C A^(v_i-1) f_i are "
            f"linearly dependent (normalised σ_min = {margin_n:.3e}); drop or regroup "
            "faults so that each filter's directions are independent")
    if v0 < 0:
        raise DesignError(f"sum of detection orders {sum(orders)} exceeds the state "
                          f"dimension {n}: the detection spaces cannot fit; use fewer faults")
    raise DesignError("detection spaces are linearly dependent (rank of [T_1 … T_q] < Σ v_i): "
                      "the faults are not mutually detectable; regroup them")
