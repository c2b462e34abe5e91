"""Fault-degree estimation after isolation (seed section 4, corrected).

After isolation at ``t_df`` the error of the isolated surface's filter is
``e_k = G^(k-k_df) e_df + Z e_ref,k`` with the reference system
``e_ref,k+1 = G e_ref,k - γ_i u_i,k``, ``e_ref,df = 0`` (seed eq. 19, sign chosen so that
``Z`` enters positively), and ``e_df ∈ T_i`` (the fault's detection space).  So
``r_k = C G^(k-k_df) T_i a + Z C e_ref,k``: linear in the unknowns ``(a, Z)``, solved by
whitened least squares over the growing window since ``t_df``.  The seed drops the free
response ``C G^(k-k_df) e_df``; its eq. 20 is reported beside it for comparison.

The state is packed into three arrays per flight so that one step is a few stacked
matrix products (:class:`EstimatorState`); :class:`EstimatorLayout` names every block of
them, and nothing else indexes them.
"""

from __future__ import annotations

import functools

import numpy as np

from .spec import Discretisation

__all__ = ["DEGREE_NONE", "DEGREE_ESTIMATING", "DEGREE_VALID", "DEGREE_OUT_OF_RANGE",
           "EstimatorLayout", "EstimatorState", "Estimate", "step_matrices", "estimate",
           "predict_regressors"]

#: ``fault_degree_status`` values.
DEGREE_NONE, DEGREE_ESTIMATING, DEGREE_VALID, DEGREE_OUT_OF_RANGE = 0, 1, 2, 3


class EstimatorLayout:
    """Where every quantity of the estimator lives in its packed arrays.

    ``Z`` (B, n + m_u + R + m_y, v + 3), rows and columns:

    =========  ============================  ====================================
    rows       column ``Q`` (0 .. v-1)       column ``ref`` (v), ``res`` (v+1)
    =========  ============================  ====================================
    ``e``      ``Q = G^k T_i`` (free resp.)  ``e_ref`` in ``ref``
    ``u``      0                             the step's ``u`` in ``ref`` (scratch)
    ``r``      0                             the step's residuals in ``res`` (scratch)
    ``df``     0                             ``r_df``, own residual at ``t_df``, in ``res``
    =========  ============================  ====================================

    The last column is zero: it gives the zero entries of the Gram block below.

    ``Haug`` (B, v + 2, v + 3): ``[[H, g, e_last], [g^T, rr, 0]]``, the normal equations
    ``H θ = g`` of the parameters ``θ = [a (v), Z]`` (block ``theta``), the residual
    energy ``rr`` and the unit vector ``e_last`` on ``Z`` solved beside ``g`` (block
    ``rhs``).  Row ``g_row`` before ``rr`` accumulates ``g^T`` as a by-product of the one
    Gram product and is never read.

    ``cnt`` (B, 2): ``[N m_y, est_time]``, residual samples and estimation time.

    Parameters
    ----------
    n, mu, R, my, v : int
        States, inputs, stacked residuals of all filters, outputs, largest detection order.
    """

    def __init__(self, n: int, mu: int, R: int, my: int, v: int):
        self.v = v
        # Z rows
        self.e = slice(0, n)
        self.u = slice(n, n + mu)
        self.r = slice(n + mu, n + mu + R)
        self.df = slice(n + mu + R, n + mu + R + my)
        self.z_rows = n + mu + R + my
        # Z columns
        self.Q = slice(0, v)
        self.ref = v
        self.res = v + 1
        self.z_cols = v + 3
        # Haug
        self.theta = slice(0, v + 1)
        self.g = v + 1  # column of g; with row g_row: rr
        self.g_row = v + 1
        self.unit = v + 2
        self.rhs = slice(v + 1, v + 3)
        self.theta_z = v  # index of Z in theta
        self.h_shape = (v + 2, v + 3)
        # the step's product P = Mk @ Z: 2 m_y Gram rows, then the propagated e rows
        self.gram_rows = slice(0, 2 * my)
        self.p_e = slice(2 * my, 2 * my + n)
        # Gram of the Gram rows read as (m_y, 2c): whitened columns 0..c-1 and
        # unwhitened c..2c-1, both ordered like Z's columns
        self.c = v + 3
        self.ref_unwhitened = self.c + v  # C e_ref
        self.diff_unwhitened = self.c + v + 1  # r_own - r_df
        # cnt columns
        self.count = 0
        self.time = 1


class EstimatorState:
    """Packed estimator state of a batch (see :class:`EstimatorLayout`); the arrays are
    never written in place once built, so a state can be kept while a step is tried."""

    __slots__ = ("Z", "Haug", "cnt")

    def __init__(self, Z, Haug, cnt):
        self.Z, self.Haug, self.cnt = Z, Haug, cnt

    @classmethod
    def zeros(cls, batch: int, lay: EstimatorLayout) -> "EstimatorState":
        Haug = np.zeros((batch,) + lay.h_shape)
        Haug[:, lay.theta_z, lay.unit] = 1.0
        return cls(np.zeros((batch, lay.z_rows, lay.z_cols)), Haug, np.zeros((batch, 2)))

    def fields(self, lay: EstimatorLayout, n_outputs: int) -> dict:
        """The documented fields (views): ``Q, e_ref, r_df, H, g, rr, N, est_time``."""
        Z, Hg, cnt = self.Z, self.Haug, self.cnt
        return {"e_ref": Z[:, lay.e, lay.ref], "Q": Z[:, lay.e, lay.Q],
                "r_df": Z[:, lay.df, lay.res], "H": Hg[:, lay.theta, lay.theta],
                "g": Hg[:, lay.theta, lay.g], "rr": Hg[:, lay.g_row, lay.g],
                "N": (cnt[:, lay.count] / n_outputs).astype(int),
                "est_time": cnt[:, lay.time]}

    @classmethod
    def from_fields(cls, f: dict, lay: EstimatorLayout, n_outputs: int) -> "EstimatorState":
        """The inverse of :meth:`fields` (scratch rows zero)."""
        st = cls.zeros(len(f["N"]), lay)
        st.Z[:, lay.e, lay.Q] = f["Q"]
        st.Z[:, lay.e, lay.ref] = f["e_ref"]
        st.Z[:, lay.df, lay.res] = f["r_df"]
        st.Haug[:, lay.theta, lay.theta] = f["H"]
        st.Haug[:, lay.theta, lay.g] = f["g"]
        st.Haug[:, lay.g_row, lay.g] = f["rr"]
        st.cnt[:, lay.count] = f["N"] * float(n_outputs)
        st.cnt[:, lay.time] = f["est_time"]
        return st


def step_matrices(d: Discretisation, w, lay: EstimatorLayout):
    """Per-surface matrix ``Mk[i]`` of one estimator step with output weights ``w``.

    ``Mk[i] @ Z`` stacks the whitened regressors and residual ``[w C Q, w C e_ref, w r_own,
    0]`` (m_y rows, even rows), the unwhitened ``[., C e_ref, r_own - r_df, .]`` (m_y
    rows, odd rows) and the propagated ``e`` rows of ``Z``, ``[G Q, G e_ref - γ_i u_i, 0,
    0]``; the ``u`` and ``r`` rows of ``Z`` are written by the step before the product.
    """
    n, my, q = d.n, d.my, d.q
    Mk = np.zeros((q, 2 * my + n, lay.z_rows))
    e, df = lay.e, lay.df
    for i in range(q):
        j = d.surface_filter[i]
        own = slice(lay.r.start + j * my, lay.r.start + (j + 1) * my)
        # whitened and unwhitened rows interleaved: P[:, :2 m_y] read as (m_y, 2 c)
        # puts the two blocks side by side without a copy
        Mk[i, 0:2 * my:2, e] = w[:, None] * d.C
        Mk[i, 0:2 * my:2, own] = np.diag(w)
        Mk[i, 1:2 * my:2, e] = d.C
        Mk[i, 1:2 * my:2, own] = np.eye(my)
        Mk[i, 1:2 * my:2, df] = -np.eye(my)
        Mk[i, lay.p_e, e] = d.G[i]
        Mk[i, lay.p_e, lay.u.start + d.input_index[i]] = -d.gamma[i]
    return Mk


class Estimate:
    """The estimator's step for the isolated flights ``act``.

    Attributes
    ----------
    act : slice or ndarray of int
        The flights estimated (all: ``slice(None)``).
    surf : ndarray of int, (len(act),)
        Their isolated surfaces (0-based).
    state : EstimatorState
        The new state of the whole batch (rows outside ``act`` unchanged).
    checksum : ndarray, (len(act),)
        Per estimated flight, the sum of its new propagated ``e`` rows and normal
        equations (``Haug`` holds the Gram of the other rows): finite iff they all are, or
        so large that the sum overflows, which the kernel treats as a failure too.
    degree, std, paper : ndarray, (len(act),)
        ``Z`` (nan until well posed), its standard error and the seed's eq. 20.
    status : ndarray of int, (len(act),)
    """

    __slots__ = ("act", "surf", "state", "checksum", "degree", "std", "paper", "status")

    def __init__(self, act, surf, state, checksum, degree, std, paper, status):
        self.act, self.surf, self.state, self.checksum = act, surf, state, checksum
        self.degree, self.std, self.paper, self.status = degree, std, paper, status


def estimate(ctx, prev: EstimatorState, isolated, n_isolated: int, new_iso, r, U) -> Estimate:
    """One estimator step for every isolated flight.

    Parameters
    ----------
    ctx : _Context
        Step-size and settings constants (:class:`fdf_fmu.runtime.kernel` builds it):
        ``d`` (:class:`Discretisation`), ``lay``, ``ev`` (evaluation constants), ``Mk``.
    prev : EstimatorState
    isolated : ndarray of int, (B,)
        Isolated surface of every flight (1-based, 0 = none), including this step's.
    n_isolated : int
        How many flights are isolated (> 0).
    new_iso : ndarray of bool, (B,)
        Isolated at this step: the estimator starts.
    r, U : ndarray
        The step's residuals (B, R) and inputs (B, m_u).
    """
    lay = ctx.lay
    # all flights isolated (always so for the FMU once isolated): no gather; Z is the
    # step's own copy either way (it is written), the others are replaced, not written
    if n_isolated == isolated.size:
        act = slice(None)
        Z, Hg, cnt = prev.Z.copy(), prev.Haug, prev.cnt
        fresh, ra, Ua, iso = new_iso, r, U, isolated
    else:
        act = np.flatnonzero(isolated)
        Z, Hg, cnt, fresh, ra, Ua, iso = (a[act] for a in (prev.Z, prev.Haug, prev.cnt, new_iso,
                                                            r, U, isolated))
    surf = iso - 1
    if np.count_nonzero(fresh):
        Hg, cnt = _start(ctx, Z, Hg, cnt, fresh, surf, ra)
    P, Hg, cnt, ref_norm, diff_norm = _accumulate(ctx, Z, Hg, cnt, surf, Ua, ra)
    with np.errstate(divide="ignore", invalid="ignore"):  # 0/0 where not yet defined
        zhat, zstd = _solve(ctx, Hg, cnt, surf)
        # paper eq. 20: ‖r(t) - r(t_df)‖ / ‖C e_ref‖ (the sign is lost in the norm)
        paper = np.where(ref_norm > 0, diff_norm / ref_norm, np.nan)
    ev = ctx.ev
    # zstd is NaN where there is no estimate, so the gate also says well posed
    valid = (zstd <= ev.settings.degree_std_gate) & (cnt[:, lay.time] >= ev.valid_after)
    status = np.where(valid, np.where((zhat >= 0) & (zhat <= 1), DEGREE_VALID,
                                      DEGREE_OUT_OF_RANGE), DEGREE_ESTIMATING)
    Z[:, lay.e] = P[:, lay.p_e]  # propagated e rows (u, r scratch and r_df stay)
    # finite iff the new state is: the propagated e rows, and Hg (it holds the Gram of
    # the other rows of P)
    k = P.shape[0]
    checksum = np.add.reduce(P[:, lay.p_e].reshape(k, -1), axis=1)
    checksum += np.add.reduce(Hg.reshape(k, -1), axis=1)
    return Estimate(act, surf, _merged(prev, act, Z, Hg, cnt), checksum, zhat, zstd, paper,
                    status)


def predict_regressors(ctx, prev: EstimatorState, surf: int, u) -> EstimatorState:
    """The estimator over a step whose sample is not used (batch of one, surface ``surf``
    isolated): the error of the isolated filter then takes the open-loop step
    ``e' = Φ e - γ_i Z u_i`` (no innovation), so the regressors do too, ``Q' = Φ Q`` and
    ``e_ref' = Φ e_ref - γ_i u_i``; no residual sample is added, the estimation time goes
    on."""
    d, lay = ctx.d, ctx.lay
    Z, cnt = prev.Z.copy(), prev.cnt.copy()
    Z[0, lay.e] = d.Phi @ Z[0, lay.e]
    Z[0, lay.e, lay.ref] -= d.gamma[surf] * u[d.input_index[surf]]
    cnt[0, lay.time] += ctx.h
    return EstimatorState(Z, prev.Haug, cnt)


def _start(ctx, Z, Hg, cnt, fresh, surf, ra):
    """Start the estimator of the flights ``fresh`` (isolated at this step): ``Q`` = the
    detection space, ``e_ref = 0``, ``r_df`` = own residual now, empty normal equations.
    ``Z`` is the step's own copy; ``Hg`` and ``cnt`` are copied before writing."""
    d, lay = ctx.d, ctx.lay
    Hg, cnt = Hg.copy(), cnt.copy()
    sf = surf[fresh]
    Z[fresh] = 0.0
    Z[fresh, lay.e, lay.Q] = d.T[sf]
    own = ra.reshape(ra.shape[0], -1, d.my)[fresh, d.surface_filter[sf]]
    Z[fresh, lay.df, lay.res] = own
    Hg[fresh] = 0.0
    Hg[fresh, lay.theta_z, lay.unit] = 1.0
    cnt[fresh] = 0.0
    return Hg, cnt


def _accumulate(ctx, Z, Hg, cnt, surf, Ua, ra):
    """The step's product ``P = Mk @ Z`` and the normal equations grown by
    ``[φ, w r]^T [φ, w r]``; also the two norms of eq. 20."""
    lay = ctx.lay
    Z[:, lay.u, lay.ref] = Ua
    Z[:, lay.r, lay.res] = ra
    P = ctx.Mk.take(surf, axis=0) @ Z
    # Gram products of the whitened block (normal equations) and of the unwhitened
    # one (eq. 20 norms) in one matmul: [Pw, Pu]^T [Pw, Pu] (blocks side by side)
    c = lay.c
    top = P[:, lay.gram_rows].reshape(P.shape[0], ctx.d.my, 2 * c)
    gram = top.transpose(0, 2, 1) @ top
    Hg = Hg + gram[:, :lay.h_shape[0], :c]
    cnt = cnt + ctx.ev.count_step  # [N m_y, est_time] + [m_y, h]
    ref_norm, diff_norm = np.sqrt(gram.diagonal(axis1=1, axis2=2)[
        :, lay.ref_unwhitened:lay.diff_unwhitened + 1]).T
    return P, Hg, cnt, ref_norm, diff_norm


def _solve(ctx, Hg, cnt, surf):
    """``Z`` (the last parameter) and its standard error from the normal equations, nan
    where they are not yet well posed (collinear regressors or no degree of freedom)."""
    d, lay = ctx.d, ctx.lay
    Hs = Hg[:, lay.theta, lay.theta]
    if d.mixed_orders:
        Hs = Hs + d.pad[surf]
        dof = cnt[:, lay.count] - d.p_eff[surf]
    else:
        dof = cnt[:, lay.count] - (lay.v + 1)
    # well posed when the regressors are not collinear: det(H) / Π diag(H) measures it
    # (the caller ignores 0/0: nan, not well posed)
    colin = _det(Hs) / np.multiply.reduce(Hs.diagonal(axis1=1, axis2=2), axis=1)
    ok = colin > 1e-10 if d.dof_positive else (dof > 0) & (colin > 1e-10)
    n_ok = np.count_nonzero(ok)
    if n_ok == 0:
        nan = np.full(ok.size, np.nan)
        return nan, nan.copy()
    everywhere = n_ok == ok.size
    sel = slice(None) if everywhere else ok
    # X = H⁻¹ [g, e_last] in one solve (Hg holds [g, e_last] beside H), then
    # [g, e_last]^T X = [[g·θ, .], [θ_last, (H⁻¹)_last,last]]
    ge = Hg[sel, lay.theta, lay.rhs]
    W = ge.transpose(0, 2, 1) @ solve_stack(Hs[sel], ge)
    sigma2 = np.maximum(Hg[sel, lay.g_row, lay.g] - W[:, 0, 0], 0.0) / dof[sel]
    # the residual noise is coloured by the filter: calibrated inflation
    f = ctx.ev.std_factor
    var_last = sigma2 * W[:, 1, 1] * (f * f)
    if everywhere:
        return W[:, 1, 0], np.sqrt(var_last)
    zhat = np.full(ok.size, np.nan)
    zstd = np.full(ok.size, np.nan)
    zhat[ok] = W[:, 1, 0]
    zstd[ok] = np.sqrt(var_last)
    return zhat, zstd


def _merged(prev: EstimatorState, act, Z, Hg, cnt) -> EstimatorState:
    """The batch's new state: the estimated rows ``act`` replaced, the others kept."""
    if isinstance(act, slice):
        return EstimatorState(Z, Hg, cnt)
    out = EstimatorState(prev.Z.copy(), prev.Haug.copy(), prev.cnt.copy())
    out.Z[act], out.Haug[act], out.cnt[act] = Z, Hg, cnt
    return out


def _linalg_gufuncs():
    """``np.linalg.det`` and ``np.linalg.solve`` without their Python wrappers.

    For the estimator's 2x2 systems the wrappers (argument checks, type resolution, an
    error-state context) cost several times the LAPACK call; the gufuncs underneath are
    the same code, so the numbers are the same.  The estimator only calls them on float64
    stacks of square matrices it has checked to be nonsingular (``colin > 1e-10``), so
    the wrappers' checks and LinAlgError have nothing to do there.  If numpy's private
    module is missing or does not give the public functions' results on a probe, the
    public functions are used."""
    try:
        from numpy.linalg import _umath_linalg as ul
        det = functools.partial(ul.det, signature="d->d")
        solve = functools.partial(ul.solve, signature="dd->d")
        a = np.array([[[2.0, 0.5], [0.5, 3.0]], [[1.0, 2.0], [3.0, 1.0]]])
        b = np.array([[[1.0, 0.0], [2.0, 1.0]], [[0.5, 0.0], [-1.0, 1.0]]])
        if np.array_equal(det(a), np.linalg.det(a)) and \
                np.array_equal(solve(a, b), np.linalg.solve(a, b)):
            return det, solve
    except Exception:  # noqa: BLE001 - any trouble: the public API
        pass
    return np.linalg.det, np.linalg.solve


_det, solve_stack = _linalg_gufuncs()
