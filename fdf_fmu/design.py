"""Beard-Jones detection filter synthesis by left-eigenvector assignment (seed section 2).

Convention: the filter is the observer ``xh' = A xh + B u + L (y - C xh)``, so the
error ``e = x - xh`` obeys ``e' = G e + f_i mu_i`` with ``G = A - L C``.  The paper
writes the closed loop as ``A + L C``; its printed gain is ``paper_gain = -L``.

Method (:func:`design_filter`)
------------------------------
For every ``λ ∈ Λ_i`` the admissible left eigenvectors are the ``v`` of the null
space of ``[[A^T - λI, C^T], [F̂_i^T, 0]]`` (seed eqs. 9, 10, 15): ``v`` is a left
eigenvector of ``A - L C`` orthogonal to every other detection space.  Because the
``n - v_i`` eigenvectors outside ``Λ_i`` all annihilate ``T_i``, ``T_i`` is
``G``-invariant.  Where an admissible space has more than one dimension the vectors
are chosen to make ``V`` as well conditioned as possible, by a Kautsky-Nichols
(method 0) sweep: each column in turn is replaced by the unit vector of its
admissible space closest to the orthogonal complement of the other columns, which
never decreases ``|det V|``.  A complex pair is updated together in real form
(``Re v``, ``Im v``): the admissible ``v`` maximising ``|det|`` is the eigenvector of
the largest-magnitude eigenvalue of a small symmetric matrix.  The sweep starts
from generic (fixed, deterministic) admissible vectors.
Then ``V^T L = -W^T`` (seed step 4, in the convention ``G = A - L C``) is solved in
real arithmetic (a conjugate pair contributes its real and imaginary parts).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .analysis import DEFAULT_RTOL, DesignError, FaultAnalysis, analyse_faults, generic_numbers

__all__ = ["FilterDesign", "DesignError", "DesignWarning", "design_filter",
           "check_spectra", "invariance_errors", "eigenvalue_error"]


class DesignWarning(UserWarning):
    """The design succeeded but is poorly conditioned (not robust to model error)."""


@dataclass(frozen=True, eq=False)
class FilterDesign:
    """A Beard-Jones detection filter and the diagnostics of its synthesis.

    Attributes
    ----------
    L : ndarray, (n, m)
        Filter gain, convention ``G = A - L C``.
    G : ndarray, (n, n)
        Closed-loop error matrix ``A - L C``.
    paper_gain : ndarray, (n, m)
        ``-L``: the gain in the seed paper's sign convention (its printed ``L2``).
    A, C, faults : ndarray
        The data the filter was designed for.
    detection_orders : tuple of int
    detection_spaces : tuple of ndarray
        ``T_i`` (n × v_i); ``G T_i ⊆ T_i``.
    output_directions : ndarray, (m, q)
        ``C A^(v_i-1) f_i``: fault ``i`` drives the residual only along column ``i``.
    spectra : tuple of ndarray
        The requested ``Λ_0, Λ_1, …, Λ_q``.
    V : ndarray, (n, n) complex
        Assigned left eigenvectors as columns (unit norm), ordered as the spectra.
    W : ndarray, (m, n) complex
        The matching ``w`` of ``[A^T - λI, C^T; F̂_i^T, 0][v; w] = 0``.
    singular_values_V : ndarray
        Singular values of ``V``; none small means the eigenstructure is robust
        (seed section 5, step 3).
    condition_number : float
        ``cond(V)``, the sensitivity of the assigned eigenvalues.
    closed_loop_eigenvalues : ndarray
        Eigenvalues of ``G`` actually achieved (sorted).
    eigenvalue_error : float
        Largest distance between achieved and requested eigenvalues (matched as
        multisets), relative to ``max(1, |λ|)``; above 1e-8 a :class:`DesignWarning` is
        issued, above 1e-6 the design is refused.
    invariance_errors : ndarray, (q,)
        ``‖(I - P_Ti) G T_i‖ / ‖G‖`` for every fault: zero up to round-off.
    analysis : FaultAnalysis
    domain : {"continuous", "discrete"}
    sweeps : int
        Conditioning sweeps performed.
    """

    L: np.ndarray
    G: np.ndarray
    paper_gain: np.ndarray
    A: np.ndarray
    C: np.ndarray
    faults: np.ndarray
    detection_orders: tuple
    detection_spaces: tuple
    output_directions: np.ndarray
    spectra: tuple
    V: np.ndarray
    W: np.ndarray
    singular_values_V: np.ndarray
    condition_number: float
    closed_loop_eigenvalues: np.ndarray
    eigenvalue_error: float
    invariance_errors: np.ndarray
    analysis: FaultAnalysis
    domain: str
    sweeps: int


def _sorted(z):
    z = np.asarray(z, dtype=complex)
    return z[np.lexsort((z.imag, z.real))]


def eigenvalue_error(achieved, requested) -> float:
    """Largest ``|achieved - requested| / max(1, |requested|)`` after greedy multiset
    matching (each requested value takes the nearest unused achieved one)."""
    left = list(np.asarray(achieved, complex))
    worst = 0.0
    for z in np.asarray(requested, complex):
        k = int(np.argmin([abs(z - w) for w in left]))
        worst = max(worst, abs(z - left.pop(k)) / max(1.0, abs(z)))
    return worst


def invariance_errors(G, spaces) -> np.ndarray:
    """``‖(I - P_T) G T‖ / ‖G‖`` for each detection space ``T`` (P_T: orthogonal projector)."""
    gn = max(np.linalg.norm(G, 2), 1e-300)
    out = []
    for T in spaces:
        Q = np.linalg.qr(T)[0]
        GT = G @ Q
        out.append(np.linalg.norm(GT - Q @ (Q.T @ GT), 2) / gn)
    return np.array(out)


def check_spectra(spectra, orders, v0, *, domain="continuous", scale=1.0):
    """Validate the eigenvalue sets ``[Λ_0, Λ_1, …, Λ_q]``.

    Each set must hold exactly ``v_i`` finite values (``v_0`` for ``Λ_0``), be closed
    under complex conjugation and be strictly stable (``Re λ < 0`` for a continuous
    design, ``|λ| < 1`` for a discrete one).

    Returns
    -------
    tuple of ndarray (complex)

    Raises
    ------
    DesignError
    """
    q = len(orders)
    try:
        sets = list(spectra)
    except TypeError:
        raise DesignError(f"spectra must be a sequence [Λ_0, Λ_1, …, Λ_{q}], got {spectra!r}") from None
    if len(sets) != q + 1:
        raise DesignError(f"spectra must hold q + 1 = {q + 1} sets [Λ_0, Λ_1, …, Λ_{q}] "
                          f"for {q} fault(s), got {len(sets)}")
    out = []
    tol = 1e-12 * max(scale, 1.0)
    for i, (lam, want) in enumerate(zip(sets, (v0, *orders))):
        try:
            z = np.atleast_1d(np.asarray(lam, dtype=complex))
        except (TypeError, ValueError):
            raise DesignError(f"Λ_{i} = {lam!r} is not a sequence of numbers") from None
        if z.ndim != 1:
            raise DesignError(f"Λ_{i} must be a flat sequence of numbers, got shape {z.shape}")
        if z.size != want:
            what = "v_0 = n - Σ v_i" if i == 0 else f"the detection order v_{i}"
            raise DesignError(f"Λ_{i} has {z.size} eigenvalue(s) but needs {want} "
                              f"({what} = {want}); got {_fmt(z)}")
        if not np.all(np.isfinite(z)):
            raise DesignError(f"Λ_{i} has a non-finite eigenvalue: {_fmt(z)}")
        z = np.where(np.abs(z.imag) <= tol, z.real + 0j, z)
        if not np.allclose(_sorted(z), _sorted(z.conj()), rtol=0, atol=1e-9 * max(scale, 1.0)):
            raise DesignError(f"Λ_{i} = {_fmt(z)} is not closed under complex conjugation: "
                              "add the conjugate of every complex eigenvalue, or L cannot be real")
        unstable = (z.real >= 0) if domain == "continuous" else (np.abs(z) >= 1)
        if np.any(unstable):
            rule = "Re λ < 0" if domain == "continuous" else "|λ| < 1"
            raise DesignError(f"Λ_{i} has unstable eigenvalue(s) {_fmt(z[unstable])}: a detection "
                              f"filter must be stable ({rule})")
        out.append(z)
    return tuple(out)


def _fmt(z):
    return "{" + ", ".join(f"{x.real:g}" if x.imag == 0 else f"{x.real:g}{x.imag:+g}j"
                           for x in np.atleast_1d(z)) + "}"


def _admissible_space(A, C, Fi, lam, rtol):
    """Orthonormal basis of the v-part of the null space of the eq. 9/10 pencil
    ``[[A^T - λI, C^T], [F̂_i^T, 0]]``: the left eigenvectors for ``λ`` that are
    orthogonal to every other fault's detection space."""
    n, m = A.shape[0], C.shape[0]
    real = lam.imag == 0
    lamv = lam.real if real else lam
    M = np.block([[A.T - lamv * np.eye(n), C.T],
                  [Fi.T, np.zeros((Fi.shape[1], m))]])
    if real:
        M = M.real
    _, s, Vh = np.linalg.svd(M)
    tol = rtol * 1e3 * max(s[0], 1.0)
    rank = int(np.sum(s > tol))
    N = Vh[rank:].conj().T  # null space basis, (n+m) x k
    if N.shape[1] == 0:
        return np.zeros((n, 0), dtype=M.dtype)
    U, sv, _ = np.linalg.svd(N[:n], full_matrices=False)
    d = int(np.sum(sv > 1e-8))
    return U[:, :d]


def design_filter(A, C, faults, spectra, *, domain="continuous", rtol=DEFAULT_RTOL,
                  max_sweeps=50, warn_condition=1e6) -> FilterDesign:
    """Design a Beard-Jones detection filter by left-eigenvector assignment.

    Parameters
    ----------
    A : (n, n) array_like
        State matrix (for ``domain="discrete"``: the transition matrix ``Φ``).
    C : (m, n) array_like
        Output matrix.
    faults : (n, q) array_like
        Fault directions ``f_i`` as columns.
    spectra : sequence of q + 1 sequences of complex
        ``[Λ_0, …, Λ_q]``: ``Λ_i`` (``|Λ_i| = v_i``) is ``G``'s spectrum on ``T_i``, ``Λ_0``
        (``v_0`` values, may be empty) the rest; conjugate-closed, strictly stable, a value
        repeated at most the dimension of its admissible space (``G`` non-defective).
    domain : {"continuous", "discrete"}
        Stability region used to validate the spectra.
    rtol : float
        Relative tolerance of rank decisions.
    max_sweeps : int
        Maximum conditioning sweeps (module docstring, *Method*).
    warn_condition : float
        Emit :class:`DesignWarning` when ``cond(V)`` exceeds this.

    Returns
    -------
    FilterDesign

    Raises
    ------
    DesignError
        The faults are not mutually detectable (:func:`~fdf_fmu.analysis.analyse_faults`),
        a spectrum is malformed, unstable, not conjugate-closed, holds an invariant zero of
        ``(C, A, F̂_i)``, or repeats a value beyond the dimension of its admissible space.

    References
    ----------
    Hu & Liu (2001), section 2, eqs. 9-15, steps 1-4; Kautsky, Nichols & Van Dooren (1985).
    """
    if domain not in ("continuous", "discrete"):
        raise DesignError(f"domain must be 'continuous' or 'discrete', got {domain!r}")
    an = analyse_faults(A, C, faults, rtol=rtol)
    A, C = np.asarray(A, float), np.asarray(C, float)
    F = np.asarray(faults, float).reshape(A.shape[0], -1)
    scale = max(1.0, np.linalg.norm(A, 2))
    sets = check_spectra(spectra, an.detection_orders, an.v0, domain=domain, scale=scale)
    columns = _assignment_columns(A, C, an, sets, scale, rtol)
    Vr, slots = _initial_vectors(columns, A.shape[0])
    Vr, sweeps = _conditioning_sweeps(Vr, slots, max_sweeps)
    V, W = _complex_eigenvectors(A, C, Vr, columns, slots)
    L = _solve_gain(V, W, slots, an)
    G = A - L @ C
    sv, cond, eig, eig_err = _check_assignment(G, V, sets, warn_condition)
    return FilterDesign(L=L, G=G, paper_gain=-L, A=A, C=C, faults=F,
                        detection_orders=an.detection_orders, detection_spaces=an.detection_spaces,
                        output_directions=an.output_directions, spectra=sets, V=V, W=W,
                        singular_values_V=sv, condition_number=cond, closed_loop_eigenvalues=eig,
                        eigenvalue_error=eig_err, analysis=an, domain=domain, sweeps=sweeps,
                        invariance_errors=invariance_errors(G, an.detection_spaces))


# ---------------------------------------------------------------- the steps of design_filter

def _assignment_columns(A, C, an, sets, scale, rtol):
    """Step 2 (seed eqs. 9, 10, 15): one entry ``(set index, λ, admissible basis, slot)``
    per assigned eigenvalue; a conjugate pair appears once, under its ``Im λ > 0`` member.

    Raises :class:`DesignError` where ``λ`` is an invariant zero of ``(C, A, F̂_i)`` or is
    repeated beyond the dimension of its admissible space."""
    columns = []
    for i, lam_set in enumerate(sets):
        Fi = an.complementary_sets[i]
        zeros = an.invariant_zeros[i]
        for lam in np.unique(lam_set):
            if lam.imag < 0:
                continue  # handled as the conjugate of its partner
            if zeros.size and np.min(np.abs(zeros - lam)) <= 1e-8 * scale:
                raise DesignError(
                    f"eigenvalue {_fmt(lam)} of Λ_{i} is an invariant zero of (C, A, F̂_{i}) "
                    f"(zeros: {_fmt(zeros)}): there it cannot be assigned; move it")
            mult = int(np.sum(lam_set == lam))
            S = _admissible_space(A, C, Fi, lam, rtol)
            if S.shape[1] < mult:
                what = ("appears %d times but" % mult) if mult > 1 else "is requested but"
                raise DesignError(
                    f"eigenvalue {_fmt(lam)} of Λ_{i} {what} its admissible left-eigenvector "
                    f"space has dimension {S.shape[1]}; the equations degenerate there "
                    "(G would be defective or unassignable): use distinct values in Λ_"
                    f"{i}")
            for slot in range(mult):
                columns.append((i, lam, S, slot))
    return columns


def _initial_vectors(columns, n):
    """Generic admissible starting vectors in real form, and the slot table
    ``(first column, is complex, basis S)``.

    A real eigenvalue owns one column v, a conjugate pair owns two, Re v and Im v;
    span{v, v̄} = span{Re v, Im v}, so V (complex) and Vr (real) have the same rank and
    |det V| = 2^(pairs) |det Vr|.  The coefficients are fixed irrational-step numbers:
    independent, deterministic, no numpy.random."""
    Vr = np.zeros((n, n))
    slots = []
    c = 0
    for i, lam, S, slot in columns:
        cplx = lam.imag != 0
        coef = generic_numbers(2 * S.shape[1], salt=10 + c)
        if cplx:
            z = S @ (coef[:S.shape[1]] + 1j * coef[S.shape[1]:])
            z /= np.linalg.norm(z)
            Vr[:, c], Vr[:, c + 1] = z.real, z.imag
        else:
            z = S.real @ coef[:S.shape[1]]
            Vr[:, c] = z / np.linalg.norm(z)
        slots.append((c, cplx, S))
        c += 2 if cplx else 1
    if c != n:  # cannot happen after check_spectra; guard the invariant
        raise DesignError(f"internal: assigned {c} eigenvectors for n = {n}")
    return Vr, slots


def _logdet(M):
    return float(np.sum(np.log(np.maximum(np.linalg.svd(M, compute_uv=False), 1e-300))))


def _conditioning_sweeps(Vr, slots, max_sweeps):
    """Kautsky-Nichols method-0 sweeps over the slots until ``log|det Vr|`` stops
    growing (each update never decreases it).  Updates ``Vr`` in place; returns it and
    the number of sweeps performed."""
    best = _logdet(Vr)
    sweeps = 0
    for sweeps in range(1, max_sweeps + 1):
        for j, cplx, S in slots:
            if S.shape[1] == 1 and not cplx:
                continue
            rest = np.delete(Vr, [j, j + 1] if cplx else [j], axis=1)
            Y = np.linalg.svd(rest, full_matrices=True)[0][:, rest.shape[1]:]
            if cplx:
                _update_pair(Vr, j, S, Y)
            else:
                _update_real(Vr, j, S, Y)
        now = _logdet(Vr)
        if now - best < 1e-12:
            best = max(best, now)
            break
        best = now
    return Vr, sweeps


def _update_real(Vr, j, S, Y):
    """|det Vr| ∝ |y^T v|: v = S S^T y, the admissible unit vector closest to y."""
    g = S.real.T @ Y[:, 0]
    if np.linalg.norm(g) > 1e-14:
        Vr[:, j] = S.real @ (g / np.linalg.norm(g))


def _update_pair(Vr, j, S, Y):
    """|det Vr| ∝ |det(Y^T [Re v, Im v])| = |ζ^T K ζ| for v = S z, ζ = [Re z; Im z]:
    the maximiser is the eigenvector of the largest-magnitude eigenvalue of sym(K)."""
    R1 = np.hstack([S.real, -S.imag])
    R2 = np.hstack([S.imag, S.real])
    u1, u2 = R1.T @ Y[:, 0], R1.T @ Y[:, 1]
    w1, w2 = R2.T @ Y[:, 0], R2.T @ Y[:, 1]
    K = np.outer(u1, w2) - np.outer(u2, w1)
    ev, evec = np.linalg.eigh((K + K.T) / 2)
    zeta = evec[:, np.argmax(np.abs(ev))]
    d_ = S.shape[1]
    v = S @ (zeta[:d_] + 1j * zeta[d_:])
    Vr[:, j], Vr[:, j + 1] = v.real, v.imag


def _complex_eigenvectors(A, C, Vr, columns, slots):
    """Unit-norm complex left eigenvectors ``V`` and their ``w`` (columns of ``W``) from
    ``(A^T - λI) v + C^T w = 0``, solved for ``w`` by least squares."""
    n, m = A.shape[0], C.shape[0]
    V = np.zeros((n, n), dtype=complex)
    lam_cols = np.zeros(n, dtype=complex)
    for (i, lam, S, slot), (j, cplx, _) in zip(columns, slots):
        if cplx:
            v = Vr[:, j] + 1j * Vr[:, j + 1]
            v = v / np.linalg.norm(v)
            V[:, j], V[:, j + 1] = v, v.conj()
            lam_cols[j], lam_cols[j + 1] = lam, lam.conjugate()
        else:
            V[:, j] = Vr[:, j] / np.linalg.norm(Vr[:, j])
            lam_cols[j] = lam
    W = np.zeros((m, n), dtype=complex)
    for k in range(n):
        rhs = -(A.T - lam_cols[k] * np.eye(n)) @ V[:, k]
        W[:, k] = np.linalg.lstsq(C.T.astype(complex), rhs, rcond=None)[0]
    return V, W


def _solve_gain(V, W, slots, an):
    """Seed step 4 in the convention ``G = A - L C``: ``V^T L = -W^T`` in real arithmetic
    (a conjugate pair contributes its real and imaginary parts)."""
    n = V.shape[0]
    rows_V, rows_W = [], []
    for j, cplx, _ in slots:
        if cplx:
            rows_V += [V[:, j].real, V[:, j].imag]
            rows_W += [W[:, j].real, W[:, j].imag]
        else:
            rows_V.append(V[:, j].real)
            rows_W.append(W[:, j].real)
    Vr, Wr = np.array(rows_V), np.array(rows_W)
    if np.linalg.matrix_rank(Vr) < n:
        zs = [f"F̂_{i}: {_fmt(z)}" for i, z in enumerate(an.invariant_zeros) if z.size]
        hint = (f"; (C, A, F̂_i) has invariant zeros ({'; '.join(zs)}), which make the "
                "admissible spaces of different eigenvalues coincide (they are fixed modes "
                "of any filter of this structure): drop or regroup faults, or measure more"
                if zs else "; choose different eigenvalues")
        raise DesignError("the assigned left eigenvectors are linearly dependent: the spectra "
                          "cannot be assigned together" + hint)
    L = -sla.solve(Vr, Wr)
    L.setflags(write=False)
    return L


def _check_assignment(G, V, sets, warn_condition):
    """Conditioning of ``V`` and the achieved eigenvalues: warn above ``warn_condition``
    or an eigenvalue error of 1e-8, refuse above an eigenvalue error of 1e-6."""
    sv = np.linalg.svd(V, compute_uv=False)
    cond = float(sv[0] / sv[-1])
    if cond > warn_condition:
        warnings.warn(f"detection filter is poorly conditioned: cond(V) = {cond:.3e} > "
                      f"{warn_condition:.0e}; the assigned eigenstructure is sensitive to "
                      "model error (move eigenvalues apart or away from the open-loop ones)",
                      DesignWarning, stacklevel=3)
    eig = _sorted(np.linalg.eigvals(G))
    eig_err = eigenvalue_error(eig, np.concatenate(sets))
    if eig_err > 1e-6:
        raise DesignError(f"the achieved eigenvalues miss the requested ones by {eig_err:.2e} "
                          f"(relative): the assignment is too ill-conditioned (cond(V) = "
                          f"{cond:.2e}); move eigenvalues apart or away from the open-loop ones")
    if eig_err > 1e-8:
        warnings.warn(f"achieved eigenvalues differ from the requested ones by {eig_err:.2e} "
                      f"(relative; cond(V) = {cond:.2e})", DesignWarning, stacklevel=3)
    return sv, cond, eig, eig_err
