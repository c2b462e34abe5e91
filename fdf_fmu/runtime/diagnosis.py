"""Hypothesis-tested diagnosis: which surfaces are damaged, by how much, or that the data
fit no fault (Willsky & Jones 1976; Basseville & Nikiforov 1993, ch. 7), vectorised
over a batch of flights.

By Theorem 1 every surface's effect on a residual is computable from its input, so the
innovation of one observer is a linear regression (``docs/theory.md``)::

    ε_k = Σ_i Z_i s_i,k + C G^(k-k0) e_k0 + Σ_j β_j b_j,k + w_k

- the observer is the steady-state Kalman predictor of the sampled model (optionally with
  first-order Gauss-Markov turbulence states), so ``w`` is white with the *known*
  covariance ``S = C P Cᵀ + R`` and whitening by ``S^(-1/2)`` makes least squares the
  generalised (GLS) one, with no empirical factor;
- ``s_i`` (signature of surface ``i``): the response of the error ``e = x - x̂`` to
  ``-γ_i u_i``, exact in sampled data; ``b_j``: to a unit constant bias on output ``j``;
  ``C G^(k-k0)``: the free response from the window start ``k0``, which also absorbs
  whatever happened before ``k0`` (the signatures are run from ``t = 0``);
- windows start every ``diagnosis_window_spacing`` and live ``diagnosis_window``; each
  holds the Gram matrix of ``[free, bias, signatures, ε]``.  The nuisances (free response
  and biases) are eliminated by a Schur complement, then every hypothesis (none, each
  surface, each pair) is a 1x1 or 2x2 solve.

Decision (per window, then the window with the best score: the GLR over onset times):
the log-likelihood ratio of hypothesis ``h`` against none is ``Λ_h / 2`` with
``Λ_h = RSS_0 - RSS_h`` (χ²_|h| under no fault); its score is ``Λ_h`` for a single
surface and ``Λ_h - penalty - ρ Λ_1`` for a pair, ``Λ_1`` the best single's (a misfit of a
large signal, from model error or an onset inside the window, grows with the signal).
A hypothesis is admissible when every degree in it is at least ``degree_floor`` (a
smaller damage cannot be told from model uncertainty) and at most 1 (to 3 σ).  The best
admissible score above ``diagnosis_threshold`` is a fault; it is *ambiguous* when another
admissible hypothesis scores within ``diagnosis_margin``, or a winning single is matched
within the margin by the unpenalised evidence of a pair without it, or tied with an
excited partner (their pair not identifiable), and *model mismatch* when its
normalised residual ``RSS_h / dof`` exceeds the χ² bound widened by
``consistency_budget · life^consistency_budget_exponent`` (:func:`consistency_bound`:
``life`` the fraction of ``diagnosis_window`` the window has lived).  No fault and an
inconsistent residual is model mismatch too.
An outcome must persist ``isolation_confirm_time`` to be adopted; a standing fault is
revised only by a hypothesis that beats it by the margin in the deciding window, and
neither it nor a standing ambiguity is undone by an outcome of no fault.  A standing pair
gives way to one of its own surfaces only when its estimation window no longer supports
the second one (:func:`_pair_support`): a 2 s window cannot tell a weak second fault from
model error, a long one can.

After adoption the degrees come from an estimation window anchored at the deciding
window's start that grows while the diagnosis stands: GLS with the nuisances, standard
error from the known noise model.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.linalg

from ..model import LinearModel, zoh

__all__ = ["DIAGNOSIS_NOMINAL", "DIAGNOSIS_SINGLE", "DIAGNOSIS_DOUBLE", "DIAGNOSIS_AMBIGUOUS",
           "DIAGNOSIS_MISMATCH", "DIAGNOSIS_NAMES", "DiagnosisModel", "DiagnosisState",
           "DiagnosisStep", "diagnose", "estimation_window_fits", "idle", "model_error_scale",
           "predict", "hypotheses",
           "turbulence_states", "WindowEvidence"]

#: ``diagnosis`` output values.
DIAGNOSIS_NOMINAL, DIAGNOSIS_SINGLE, DIAGNOSIS_DOUBLE, DIAGNOSIS_AMBIGUOUS, \
    DIAGNOSIS_MISMATCH = 0, 1, 2, 3, 4
DIAGNOSIS_NAMES = ("nominal", "single fault", "double fault", "ambiguous", "model mismatch")

#: z-score of the χ² consistency bound (beyond the budget): :func:`chi2_bound`.
CONSISTENCY_Z = 5.0
#: Model mismatch is adopted after this many times ``isolation_confirm_time``.
MISMATCH_CONFIRM_FACTOR = 5.0
#: A pair whose two signatures are this collinear (1 - correlation²) is not identifiable.
PAIR_COLLINEARITY = 1e-6
#: Scores this close (relative to the top, or absolute below 1) are equal: collinear
#: surfaces score alike to round-off, and an ambiguous outcome tracks the first of them,
#: whichever arithmetic (numpy or the native C) computed it.
TIE_TOLERANCE = 1e-9
#: Ridge on the equilibrated nuisance block of a Gram matrix: keeps the elimination
#: defined while a young window cannot yet separate the free response from the biases,
#: or nuisances are exactly dependent over it (symmetric surfaces commanded alike).  The
#: round-off along such a direction is amplified by 1 / ridge into the result: 1e-10
#: made batched and single runs differ by 1e-9 in a degree, 1e-8 by 2e-10; it drops only
#: directions that explain less than 1e-8 of a nuisance's energy.
NUISANCE_RIDGE = 1e-8
#: Whitened energy (sum of squares over a window, in units of one sample's noise
#: variance) below which a regressor counts as absent: it could change no fit.
ENERGY_FLOOR = 1e-12
#: Added to the equilibrated (unit-diagonal) signature block before the Cholesky
#: factorisation that eliminates the nuisances, and taken off after: it costs an absolute
#: round-off of about 1e-16 in the unit-scaled complement, what its subtraction costs
#: anyway.
SCHUR_SHIFT = 1.0

#: Most diagnosis windows a kernel keeps at once (every one holds a Gram matrix per flight).
MAX_WINDOWS = 1000

#: A second surface counts as seen in a standing single's estimation window when its
#: degree in the pair stands this many of its standard errors above 0 (far beyond what
#: the calibrated model error of a degree gives at 2).
SECOND_SURFACE_Z = 3.0

_TURBULENCE_NAMES = ("alpha", "beta")


def hypotheses(q: int) -> list[tuple[int, ...]]:
    """None, each surface, each pair (0-based surfaces, bank order)."""
    return [()] + [(i,) for i in range(q)] + list(itertools.combinations(range(q), 2))


def turbulence_states(model: LinearModel) -> list[int]:
    """Indices of the states whose derivatives carry the turbulence model (the states
    named alpha and beta, whichever exist)."""
    low = [s.lower() for s in model.state_names]
    return [low.index(n) for n in _TURBULENCE_NAMES if n in low]


class DiagnosisModel:
    """The constant matrices of the diagnosis for one step size.

    Parameters
    ----------
    model : LinearModel
        The (possibly actuator-augmented) model the filter was designed on.
    input_index : ndarray of int, (q,)
        Input of every monitored surface (bank order).
    h : float
    noise_std : ndarray, (m_y,)
        Sensor-noise standard deviation per output (the documented noise model).
    turbulence_rms, turbulence_time : float
        Gauss-Markov turbulence on the derivatives of :func:`turbulence_states` (rad/s,
        s); 0 rms: none.
    window_steps, spacing_steps, min_steps : int
        Window life, spacing of window starts, least window length evaluated (steps).
    interval_steps : int
        The windows are evaluated (and a diagnosis adopted) every this many steps; they
        take every sample.
    lag_nuisances : bool
        Also estimate a small lag of every input and latency of every output.
    lag_std : float
        Prior standard deviation (s) of those lags; 0: unbounded (the settings refuse
        one below :data:`~fdf_fmu.runtime.settings.MIN_LAG_STD`).
    actuator_std : float
        Prior standard deviation of the relative error of every modelled actuator's time
        scale (``τ``, ``1/ω``: the actuator ``G(s (1 + ε))``), estimated as a nuisance
        when the model's inputs are commands; 0: not estimated.
    fill_steps : int
        Samples at the start that are not data: the delay line's fill, which pads the
        later samples of the slower outputs with its zeros (a bias then steps in).  The
        windows start after them, rounded up to whole blocks.
    model_uncertainty : float
        Declared relative uncertainty of every nonzero airframe entry of ``A`` and ``B``
        (uniform within ± it), propagated to first order into the degrees' standard
        errors (:func:`_uncertainty_drives`); 0: not propagated.
    """

    def __init__(self, model: LinearModel, input_index, h: float, noise_std, turbulence_rms,
                 turbulence_time, window_steps: int, spacing_steps: int, min_steps: int,
                 interval_steps: int = 1, lag_nuisances: bool = False, lag_std: float = 0.0,
                 fill_steps: int = 0, actuator_std: float = 0.0,
                 model_uncertainty: float = 0.0):
        Phi, Gam, C, Ac, Bc = _sampled_model(model, h, turbulence_rms, turbulence_time)
        Qd = _turbulence_covariance(model, h, turbulence_rms, turbulence_time)
        R = np.diag(np.asarray(noise_std, float) ** 2)
        P, self.process_noise_floor = _predictor_covariance(Phi, C, Qd, R, h)
        S = C @ P @ C.T + R
        K = Phi @ P @ C.T @ np.linalg.inv(S)  # predictor gain: x̂' = Φ x̂ + Γ u + K ε
        self.h = h
        self.Phi, self.Gam, self.C, self.D = Phi, Gam, C, model.D
        self.K, self.G = K, Phi - K @ C
        self.W = np.linalg.inv(np.linalg.cholesky(S))  # W S Wᵀ = I
        na, my = Phi.shape[0], C.shape[0]
        q = len(input_index)
        self.na, self.my, self.q = na, my, q
        self.input_index = np.asarray(input_index, int)
        # nuisance signatures: output biases (drive -K e_j, constant, direct e_j); with
        # lag_nuisances also a small lag ε_i of every input (drive Φ b_i (u_i,k-1 - u_i,k):
        # the first-order effect of a held input arriving ε late) and a small latency ε_j of
        # every output (direct -ẏ_j e_j, drive K e_j ẏ_j, ẏ predicted by the model);
        # and a relative time-scale error ε of every actuator (drive -N_i ż_i,
        # :func:`_actuator_scale_drives`); then the surfaces (drive -γ_i u_i)
        mu = Gam.shape[1]
        self.n_lag_in = mu if lag_nuisances else 0
        self.n_lag_out = my if lag_nuisances else 0
        self.act_drive = (_actuator_scale_drives(model, Ac, h) if actuator_std > 0
                          else np.zeros((0, na, na)))
        self.n_act = len(self.act_drive)
        n_lags = my + self.n_lag_in + self.n_lag_out
        self.act = slice(n_lags, n_lags + self.n_act)
        self.n_sig_nuisance = n_lags + self.n_act
        self.bias_drive = -K
        self.lag_in_drive = Phi @ Bc
        self.Ac, self.Bc = Ac, Bc
        self.surface_gamma = -Gam[:, self.input_index]
        self.lag_out = slice(my + self.n_lag_in, n_lags)
        self.hyps = hypotheses(q)
        self.pairs = np.array([h for h in self.hyps if len(h) == 2], int).reshape(-1, 2)
        self.members = np.zeros((len(self.hyps), q), bool)  # surfaces of every hypothesis
        self.slots = np.full((len(self.hyps), 2), -1)  # the same by slot (-1: none)
        for k, hyp in enumerate(self.hyps):
            self.members[k, list(hyp)] = True
            self.slots[k, :len(hyp)] = hyp
        self.size = self.members[1:].sum(axis=1)  # surfaces per hypothesis after none
        self.n_nuisance = na + self.n_sig_nuisance
        self.unc_level = float(model_uncertainty)
        self.unc_state_drive, self.unc_input_drive = (
            _uncertainty_drives(model, h, turbulence_rms, turbulence_time, Ac, Bc)
            if model_uncertainty > 0 else (np.zeros((0, na, na)), np.zeros((0, na, mu))))
        self.n_unc = len(self.unc_state_drive)
        # a Gaussian prior N(0, lag_std²) on each lag and latency (seconds, as the
        # parameters are): its precision adds to their Gram diagonal, so the elimination
        # is the penalised least squares.  Unbounded, a lag explains away the signature
        # of a slowly moving surface (a lag's regressor is then nearly another's span)
        # (an actuator's time-scale error is dimensionless, a fraction of its scale)
        self.nuisance_prior = np.zeros(self.n_nuisance)
        if lag_nuisances and lag_std > 0:
            self.nuisance_prior[na + my:na + n_lags] = 1.0 / (lag_std * lag_std)
        if self.n_act:
            self.nuisance_prior[na + n_lags:] = 1.0 / (actuator_std * actuator_std)
        self.width = self.n_nuisance + q + 1
        self.window_steps, self.spacing_steps, self.min_steps = (
            window_steps, spacing_steps, min_steps)
        # samples are summed in blocks of L steps and the windows updated once per block
        # (exact: within a block a window's free-response regressor is W C Π_j ψ_start,
        # Π_j the product of the block's error transitions so far, whatever their step
        # sizes); window starts and lives are whole blocks
        L = self.interval_steps = max(1, int(interval_steps))
        self.spacing_steps = L * max(1, int(round(spacing_steps / L)))
        self.window_steps = self.spacing_steps * max(1, int(round(window_steps / self.spacing_steps)))
        self.n_windows = self.window_steps // self.spacing_steps
        self.start_steps = L * -(-int(fill_steps) // L)  # whole blocks
        # every window's age at a reset: it counts down to its start
        self.first_age = -(self.start_steps + np.arange(self.n_windows) * self.spacing_steps)
        self.WC = self.W @ C


#: With no process noise the predictor's Riccati equation has no solution when a mode on
#: the unit circle gets none (an integrator such as the pitch angle beside an unstable
#: short period): then every state gets a random walk of this fraction of the smallest
#: sensor-noise variance per second, far below anything a flight can tell.
PROCESS_NOISE_FLOOR = 1e-6


def _predictor_covariance(Phi, C, Qd, R, h):
    """The predictor's steady-state error covariance and the process-noise floor it
    needed (0: none): ``solve_discrete_are`` as it is, else with
    :data:`PROCESS_NOISE_FLOOR` added to every state."""
    try:
        return scipy.linalg.solve_discrete_are(Phi.T, C.T, Qd, R), 0.0
    except (ValueError, np.linalg.LinAlgError):
        floor = PROCESS_NOISE_FLOOR * float(np.min(np.diag(R))) * h
        P = scipy.linalg.solve_discrete_are(Phi.T, C.T, Qd + floor * np.eye(len(Phi)), R)
        return P, floor


def _turbulence_indices(model, rms) -> list[int]:
    """:func:`turbulence_states` of a model flown with turbulence ``rms`` ([] for 0);
    ValueError for a model that has none (the turbulence would silently be none)."""
    if not rms > 0:
        return []
    idx = turbulence_states(model)
    if not idx:
        raise ValueError(f"turbulence_rms = {rms!r} rad/s drives the derivatives of the "
                         f"states named alpha and beta, and model {model.name!r} has "
                         f"neither (states: {', '.join(model.state_names)}); declare 0")
    return idx


def _augmented_model(model, rms, tau):
    """``(C, A, B)`` continuous, of the model with the turbulence states appended (when
    modelled)."""
    idx = _turbulence_indices(model, rms)
    if not idx:
        return model.C, model.A, model.B
    A, B, n, nt = model.A, model.B, model.n_states, len(idx)
    Aa = np.zeros((n + nt, n + nt))
    Aa[:n, :n] = A
    Aa[idx, n + np.arange(nt)] = 1.0
    Aa[n:, n:] = -np.eye(nt) / tau
    Ba = np.vstack([B, np.zeros((nt, B.shape[1]))])
    return np.hstack([model.C, np.zeros((model.C.shape[0], nt))]), Aa, Ba


def _sampled_model(model, h, rms, tau):
    """``(Φ, Γ, C, A, B)`` of the model with the turbulence states appended (when
    modelled); ``A, B`` continuous."""
    C, A, B = _augmented_model(model, rms, tau)
    Phi, Gam = zoh(A, B, h)
    return Phi, Gam, C, A, B


def _uncertainty_drives(model, h, rms, tau, Ac, Bc):
    """Per nonzero airframe entry ``θ_p`` (``A``'s row by row, then ``B``'s): the exact
    first-order change of the sampled ``(Φ, Γ)`` when the entry changes by itself (a
    relative change of 1), ``(P, na, na)`` and ``(P, na, m_u)``.

    A plant whose entry is ``θ_p (1 + ε_p)`` steps ``x' = (Φ + ε_p ∂Φ_p) x + (Γ + ε_p ∂Γ_p) u``;
    the model's predictor error then gains ``ε_p (∂Φ_p x + ∂Γ_p u)`` per step, which these
    drive.  ``∂Φ_p, ∂Γ_p`` are the Fréchet derivative of ``exp([[A, B], [0, 0]] h)`` in the
    entry's direction, through the actuators and turbulence states as the model holds them
    (the augmentation is linear in the airframe)."""
    air = model.aircraft_model()
    na, mu = Bc.shape
    M = np.zeros((na + mu, na + mu))
    M[:na, :na], M[:na, na:] = Ac, Bc
    state, inputs = [], []
    for key, mat in (("A", air.A), ("B", air.B)):
        for idx in zip(*np.nonzero(mat)):
            E = np.zeros_like(mat)
            E[idx] = mat[idx]
            changed = model.with_aircraft(air.with_matrices(**{key: mat + E}))
            Ap, Bp = _augmented_model(changed, rms, tau)[1:]
            D = np.zeros_like(M)
            D[:na, :na], D[:na, na:] = Ap - Ac, Bp - Bc
            F = scipy.linalg.expm_frechet(M * h, D * h, compute_expm=False)
            state.append(F[:na, :na])
            inputs.append(F[:na, na:])
    return np.array(state).reshape(-1, na, na), np.array(inputs).reshape(-1, na, mu)


def _actuator_scale_drives(model, Ac, h):
    """Per actuator of a commands model: the drive of its relative time-scale error
    ``ε`` over one step, as a matrix ``D_i`` (na, na) on ``ż = A x̂ + B u``.

    An actuator ``(1 + ε)`` times slower has ``z_i' = (A_i z_i + b_i u_i) / (1 + ε)``: to
    first order a disturbance ``-ε ż_i`` on its own states.  Under the hold ``ż_i(t_k + s)
    = e^{A_i s} ż_i(t_k)``, so the step's effect on the state is exactly ``-ε N_i ż_i(t_k)``
    with ``N_i = ∫_0^h e^{A (h - s)} E_i e^{A_i s} ds`` (``E_i`` its states' columns of
    the identity), the top-right block of one exponential.  ``D_i`` holds ``-N_i`` in
    the actuator's columns, zero elsewhere."""
    na = Ac.shape[0]
    drives = []
    for _, rows in model.actuator_states():
        k = rows.stop - rows.start
        M = np.zeros((na + k, na + k))
        M[:na, :na] = Ac
        M[np.arange(rows.start, rows.stop), na + np.arange(k)] = 1.0  # E_i
        M[na:, na:] = Ac[rows, rows]
        D = np.zeros((na, na))
        D[:, rows] = -scipy.linalg.expm(M * h)[:na, na:]
        drives.append(D)
    return np.array(drives).reshape(-1, na, na)


def turbulence_unit_scale(model: LinearModel, idx) -> np.ndarray:
    """Per turbulence state, its unit per radian: ``turbulence_rms`` is in rad/s on the
    derivative of a state in rad or deg (the truth plant's convention,
    :func:`fdf_fmu.flight.plant.turbulence_response`); ValueError for another unit."""
    scale = []
    for i in idx:
        unit = model.states[i].unit
        if unit not in ("rad", "deg"):
            raise ValueError(f"turbulence_rms is in rad/s on the derivative of state "
                             f"{model.states[i].name!r}, whose unit {unit!r} is not rad or deg")
        scale.append(1.0 if unit == "rad" else 180.0 / np.pi)
    return np.array(scale)


def _turbulence_covariance(model, h, rms, tau):
    """Exact sampled process-noise covariance of the turbulence (Van Loan), zero without;
    ``rms`` in rad/s, converted to each state's unit."""
    idx = _turbulence_indices(model, rms)
    n, nt = model.n_states, len(idx)
    N = n + nt
    if not idx:
        return np.zeros((n, n))
    Aa = np.zeros((N, N))
    Aa[:n, :n] = model.A
    Aa[idx, n + np.arange(nt)] = 1.0
    Aa[n:, n:] = -np.eye(nt) / tau
    Qc = np.zeros((N, N))
    sigma = rms * turbulence_unit_scale(model, idx)  # stationary rms, the state's unit/s
    Qc[n:, n:] = np.diag(2.0 * sigma * sigma / tau)
    M = np.block([[-Aa, Qc], [np.zeros((N, N)), Aa.T]]) * h
    E = scipy.linalg.expm(M)
    Phi = E[N:, N:].T
    Qd = Phi @ E[:N, N:]
    return 0.5 * (Qd + Qd.T)


class DiagnosisState:
    """The diagnosis state of a batch (never written in place once built).

    Attributes
    ----------
    xh : (B, na)  observer state
    sig : (B, na, m_y + q)  bias and surface signature states
    psi : (B, M, na, na)  free-response states of the windows
    gram : (B, M, p+1, p+1)  Gram matrices of the windows
    age : (B, M) int  samples in each window (< 0: not started)
    est_gram, est_psi, est_age : the estimation window
    hyp : (B,) int  adopted hypothesis (index in :func:`hypotheses`; 0 none)
    code : (B,) int  adopted diagnosis
    candidate : (B, q) bool
    decided_time : (B,)  when the adopted diagnosis was adopted (nan: never)
    pend_hyp, pend_code : (B,) int  the outcome waiting for confirmation
    pend_time : (B,)  since when
    detected : (B,) bool  a fault (single, double or ambiguous) was adopted at least once
    detection_time : (B,)  when first (nan before)
    tick : (B,) int  samples in the current block (the windows are updated and
        evaluated when it completes)
    blk_fx, blk_xx, blk_ff : the current block's sums ``Σ_j (W C Π_j)ᵀ X_j``,
        ``Σ_j X_jᵀ X_j`` and ``Σ_j (W C Π_j)ᵀ (W C Π_j)`` of the shared regressor rows
        ``X_j`` (:func:`_shared_rows`) and the free-response rows
    blk_pi : (B, na, na)  ``Π_j``: the error transition from the block's start
    degree, std : (B, q)  the adopted hypothesis's degrees at the last evaluation
    detectable : (B, q)  each surface's detectable degree at the last evaluation
        (:func:`detectable_degrees`; nan while no evaluated window has moved it)
    energy : (B, M), est_energy, blk_energy : (B,)  whitened energy of the predicted
        outputs in every window, the estimation window and the current block
    prev_u : (B, m_u)  the previous step's inputs (for the input-lag signatures)
    usig : (B, P, na)  the predictor error's sensitivity to each uncertain airframe entry
        (``dm.n_unc``; :func:`_uncertainty_drives`)
    unc : (B, M, q, P), est_unc, blk_unc : (B, q, P)  ``Σ σ_iᵀ W C usig_p`` of the
        surfaces' whitened signature rows ``σ_i`` in every window, the estimation window and
        the current block
    refuted : (B, H) bool  hypotheses the flight's data contradicted (a standing fault
        withdrawn on its degrees, :func:`_withdrawn`): not adopted again as a single or
        double fault
    """

    __slots__ = ("xh", "sig", "psi", "gram", "age", "est_gram", "est_psi", "est_age", "hyp",
                 "code", "candidate", "decided_time", "pend_hyp", "pend_code", "pend_time",
                 "detected", "detection_time", "tick", "blk_fx", "blk_xx", "degree", "std",
                 "energy", "est_energy", "blk_energy", "prev_u", "blk_ff", "blk_pi",
                 "detectable", "usig", "unc", "est_unc", "blk_unc", "refuted")

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw[k])

    @classmethod
    def zeros(cls, batch: int, dm: DiagnosisModel) -> "DiagnosisState":
        B, M, na, P1 = batch, dm.n_windows, dm.na, dm.width
        return cls(xh=np.zeros((B, na)), sig=np.zeros((B, na, dm.n_sig_nuisance + dm.q)),
                   prev_u=np.zeros((B, dm.Gam.shape[1])),
                   psi=np.broadcast_to(np.eye(na), (B, M, na, na)).copy(),
                   gram=np.zeros((B, M, P1, P1)), age=np.tile(dm.first_age, (B, 1)),
                   est_gram=np.zeros((B, P1, P1)), est_psi=np.broadcast_to(
                       np.eye(na), (B, na, na)).copy(), est_age=np.zeros(B, int),
                   hyp=np.zeros(B, int), code=np.zeros(B, int),
                   candidate=np.zeros((B, dm.q), bool), decided_time=np.full(B, np.nan),
                   pend_hyp=np.zeros(B, int), pend_code=np.zeros(B, int),
                   pend_time=np.full(B, np.nan), detected=np.zeros(B, bool),
                   detection_time=np.full(B, np.nan), tick=np.zeros(B, int),
                   blk_fx=np.zeros((B, na, P1 - na)), blk_xx=np.zeros((B, P1 - na, P1 - na)),
                   degree=np.full((B, dm.q), np.nan), std=np.full((B, dm.q), np.nan),
                   energy=np.zeros((B, M)), est_energy=np.zeros(B), blk_energy=np.zeros(B),
                   blk_ff=np.zeros((B, na, na)),
                   blk_pi=np.broadcast_to(np.eye(na), (B, na, na)).copy(),
                   detectable=np.full((B, dm.q), np.nan),
                   usig=np.zeros((B, dm.n_unc, na)), unc=np.zeros((B, M, dm.q, dm.n_unc)),
                   est_unc=np.zeros((B, dm.q, dm.n_unc)),
                   blk_unc=np.zeros((B, dm.q, dm.n_unc)),
                   refuted=np.zeros((B, len(dm.hyps)), bool))

    def fields(self) -> dict:
        return {f"dg_{k}": getattr(self, k) for k in self.__slots__}

    @classmethod
    def from_fields(cls, f: dict) -> "DiagnosisState":
        return cls(**{k: np.array(f[f"dg_{k}"]) for k in cls.__slots__})

    def kept(self, new: "DiagnosisState", keep) -> "DiagnosisState":
        """``new`` with the flights ``keep`` back at this state."""
        def pick(a, b):
            return np.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
        return DiagnosisState(**{k: pick(getattr(self, k), getattr(new, k))
                                 for k in self.__slots__})


class DiagnosisStep:
    """One step's diagnosis: the new state and the outputs (bank order).

    Attributes
    ----------
    state : DiagnosisState
    code : (B,) int
    damaged, candidate : (B, q) bool
    degree, std : (B, q)  degrees of the damaged surfaces (nan elsewhere)
    detectable : (B, q)  every surface's detectable degree (:func:`detectable_degrees`)
    est_time : (B,)  length of the estimation window (s)
    score : (B,) or None
        Best admissible score of the deciding window (0 if none), at an evaluation step;
        None between evaluations.
    fit : (B,) or None
        Normalised residual ``RSS/dof`` of the outcome's hypothesis in its window (the
        oldest window's for no fault; nan before a window is long enough); None between
        evaluations.
    windows : WindowEvidence or None
        Every window as this step's evaluation saw it (None between evaluations).
    checksum : (B,)  finite iff the new state is
    """

    __slots__ = ("state", "code", "damaged", "candidate", "degree", "std", "est_time",
                 "score", "fit", "checksum", "detectable", "windows")

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw[k])


def diagnose(dm: DiagnosisModel, s, prev: DiagnosisState, U, Y, t) -> DiagnosisStep:
    """One diagnosis step of a batch on checked ``U`` (B, m_u), ``Y`` (B, m_y) at ``t``.

    ``s`` holds the settings (:class:`~.settings.DetectorSettings`).  The sample joins
    the current block; when the block completes, the windows take it and are evaluated.
    """
    predicted = prev.xh @ dm.C.T + U @ dm.D.T
    eps = Y - predicted  # innovation
    xdot = _state_rate(dm, prev, U)
    ydot = xdot @ dm.C.T if dm.n_lag_out else None
    X = _shared_rows(dm, prev.sig, eps, ydot)  # (B, m_y, p_x), whitened
    wy = predicted @ dm.W.T
    F = dm.WC @ prev.blk_pi  # (B, m_y, na): the free-response rows of this sample
    Ft = np.swapaxes(F, -1, -2)
    kw = {k: getattr(prev, k) for k in DiagnosisState.__slots__}
    kw.update(blk_fx=prev.blk_fx + Ft @ X, blk_ff=prev.blk_ff + Ft @ F,
              blk_xx=prev.blk_xx + np.swapaxes(X, -1, -2) @ X, tick=prev.tick + 1,
              blk_pi=dm.G @ prev.blk_pi,
              blk_energy=prev.blk_energy + np.einsum("bm,bm->b", wy, wy))
    if dm.n_unc:
        surfaces = X[:, :, dm.n_sig_nuisance:dm.n_sig_nuisance + dm.q]  # (B, m_y, q)
        kw["blk_unc"] = prev.blk_unc + np.einsum("bmq,bpm->bqp", surfaces,
                                                 prev.usig @ dm.WC.T)
    kw["usig"] = _propagated_sensitivities(dm, dm.G, prev, U)
    # propagate to t_{k+1}
    kw["xh"] = prev.xh @ dm.Phi.T + U @ dm.Gam.T + eps @ dm.K.T
    kw["sig"] = sig = _propagated_signatures(dm, dm.G, prev, U, ydot, xdot)
    kw["prev_u"] = U
    new = DiagnosisState(**kw)
    score = fit = windows = None
    complete = new.tick == dm.interval_steps
    if complete.any():
        new, score, fit, windows = _evaluate(dm, s, new, complete, t)
    damaged = dm.members[new.hyp] & ((new.code == DIAGNOSIS_SINGLE)
                                     | (new.code == DIAGNOSIS_DOUBLE))[:, None]
    degree = np.where(damaged, new.degree, np.nan)
    std = np.where(damaged, new.std, np.nan)
    B = len(eps)
    checksum = np.add.reduce(new.xh, axis=1) + np.add.reduce(sig.reshape(B, -1), axis=1)
    for blk in (new.blk_fx, new.blk_xx, new.blk_ff, new.blk_pi, new.usig, new.blk_unc):
        checksum += np.add.reduce(blk.reshape(B, -1), axis=1)
    if score is not None:  # the windows change only when evaluated (finite before)
        for win in (new.gram, new.est_gram, new.unc, new.est_unc):
            checksum += np.add.reduce(win.reshape(B, -1), axis=1)
    return DiagnosisStep(state=new, code=new.code, damaged=damaged, candidate=new.candidate,
                         degree=degree, std=std, est_time=new.est_age * dm.h,
                         score=score, fit=fit, checksum=checksum, detectable=new.detectable,
                         windows=windows)


def idle(dm: DiagnosisModel, prev: DiagnosisState) -> DiagnosisStep:
    """The step of a kernel whose diagnosis is switched off: the state and the adopted
    outcome stay as they are (nominal from a reset), nothing is damaged."""
    B = prev.code.shape[0]
    none = np.zeros((B, dm.q), bool)
    return DiagnosisStep(state=prev, code=prev.code, damaged=none, candidate=prev.candidate,
                         degree=np.full((B, dm.q), np.nan), std=np.full((B, dm.q), np.nan),
                         est_time=prev.est_age * dm.h, score=None, fit=None,
                         checksum=np.zeros(B), detectable=prev.detectable, windows=None)


def _flush(dm, st: DiagnosisState) -> dict:
    """The current block added to every window and to the estimation window: the new
    ``gram, psi, age, est_gram, est_psi, est_age`` (windows not started stay empty)."""
    n = st.tick  # (B,) samples in the block
    fx, xx = st.blk_fx, st.blk_xx
    psi = np.concatenate([st.psi, st.est_psi[:, None]], axis=1)  # (B, M+1, na, na)
    FF = np.swapaxes(psi, -1, -2) @ st.blk_ff[:, None] @ psi
    FX = np.swapaxes(psi, -1, -2) @ fx[:, None]
    active = (st.age >= 0)[..., None, None]
    # the block's Gram [[FF, FX], [FXᵀ, xx]] in every window's coordinates (the estimation
    # window's last), built whole and added in one pass: the windows' Gram matrices are
    # most of the state's memory traffic, and numpy is slow on their small sub-blocks
    B, M1, na = psi.shape[0], psi.shape[1], dm.na
    blk = np.empty((B, M1, dm.width, dm.width))
    blk[..., :na, :na], blk[..., :na, na:] = FF, FX
    blk[..., na:, :na] = np.swapaxes(FX, -1, -2)
    blk[..., na:, na:] = xx[:, None]
    took = (n > 0)[:, None, None, None]
    gram = st.gram + blk[:, :-1]
    idle = ~(active & took)[..., 0, 0]  # windows not started keep their (empty) Gram
    if idle.any():
        gram[idle] = st.gram[idle]
    # the estimation window, too, starts after the delay line's fill (window 0 starts
    # first, and once started it only ever restarts)
    started = st.age[:, 0] >= 0
    est_gram = st.est_gram + np.where((took[:, 0] & started[:, None, None]), blk[:, -1], 0.0)
    new_psi = st.blk_pi[:, None] @ psi
    e = st.blk_energy
    return {"gram": gram, "psi": np.where(active, new_psi[:, :-1], st.psi),
            "age": st.age + n[:, None], "est_gram": est_gram,
            "est_psi": np.where(started[:, None, None], new_psi[:, -1], st.est_psi),
            "est_age": st.est_age + np.where(started, n, 0),
            "energy": st.energy + np.where(active[..., 0, 0], e[:, None], 0.0),
            "est_energy": st.est_energy + np.where(started, e, 0.0),
            "blk_energy": np.zeros_like(e),
            "unc": st.unc + np.where(active, st.blk_unc[:, None], 0.0),
            "est_unc": st.est_unc + np.where(started[:, None, None], st.blk_unc, 0.0),
            "blk_unc": np.zeros_like(st.blk_unc),
            "blk_fx": np.zeros_like(fx), "blk_xx": np.zeros_like(xx), "tick": np.zeros_like(n),
            "blk_ff": np.zeros_like(st.blk_ff),
            "blk_pi": np.broadcast_to(np.eye(dm.na), st.blk_pi.shape).copy()}


def _restart_expired(dm, kw: dict) -> dict:
    """Windows that have lived ``window_steps`` start afresh (after their evaluation)."""
    expired = kw["age"] >= dm.window_steps
    if expired.any():
        kw["age"] = np.where(expired, 0, kw["age"])
        kw["energy"] = np.where(expired, 0.0, kw["energy"])
        kw["unc"] = np.where(expired[..., None, None], 0.0, kw["unc"])
        kw["psi"] = np.where(expired[..., None, None], np.eye(dm.na), kw["psi"])
        kw["gram"][expired] = 0.0  # a fresh array from _flush, in no state yet
    return kw


def _evaluate(dm, s, st: DiagnosisState, complete, t):
    """The flights whose block is ``complete``: windows updated, evaluated, the outcome
    confirmed or revised, the degrees re-estimated.  Returns ``(state, score, fit,
    windows)``, the score and fit nan and the windows not evaluated for the other flights
    (their flush is not committed)."""
    kw = {k: getattr(st, k) for k in DiagnosisState.__slots__}
    flushed = _flush(dm, st)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        outcome = _windows_outcome(dm, s, flushed["gram"], flushed["age"], flushed["energy"])
        outcome = _refuted_as_mismatch(st.refuted, outcome)
        dec = _adopt(dm, s, st, outcome, flushed, t)
    new = dict(kw)
    new.update(flushed)
    new.update(dec)
    new["detectable"] = outcome["detectable"]
    new = _take_over_silent(dm, s, new, outcome["evidence"])  # before the windows restart
    new = _restart_expired(dm, new)
    if np.count_nonzero(new["hyp"]):
        # one elimination of the estimation window (kept by the pairs' revision) serves
        # the revision, the degrees and the second surface
        new = _resolved_ambiguities(dm, s, new, t)
        Ms, ms, fits = _gram_fits(dm, new["est_gram"])
        new = _unsupported_pairs(dm, s, new, t, fits[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            new["degree"], std = _degrees(dm, Ms, ms, new["hyp"])
            new["std"] = degree_std(dm, s, std, new["est_energy"], new["est_gram"],
                                    new["est_unc"])
            new["std"] = _second_surface(dm, s, fits, new)
        # a window younger than the evaluated ones cannot yet separate the nuisances: no
        # degree from it (it would be ill-conditioned, not an estimate)
        # (nor while its standard error exceeds 1: it says nothing of a fraction in [0, 1])
        young = (new["est_age"] < dm.min_steps)[:, None] | ~(new["std"] <= 1.0)
        new["degree"] = np.where(young, np.nan, new["degree"])
        new["std"] = np.where(young, np.nan, new["std"])
        new = _withdrawn(dm, s, new)
    if not complete.all():
        c = complete
        new = {k: np.where(c.reshape((-1,) + (1,) * (np.ndim(v) - 1)), v, kw[k])
               for k, v in new.items()}
    windows = outcome["windows"].without(~complete)
    score, fit = (np.where(complete, outcome[k], np.nan) for k in ("score", "fit"))
    return DiagnosisState(**new), score, fit, windows


def predict(dm: DiagnosisModel, prev: DiagnosisState, U) -> DiagnosisState:
    """Over a step whose sample is not used: the observer, the signatures and the
    block's free-response transition take the open-loop step (no innovation: ``Φ``
    instead of ``G``, no bias drive); the windows gain no sample, the decisions hold."""
    kw = {k: getattr(prev, k) for k in DiagnosisState.__slots__}
    sig = _propagated_signatures(dm, dm.Phi, prev, U, None, _state_rate(dm, prev, U),
                                 measured=False)
    kw.update(xh=prev.xh @ dm.Phi.T + U @ dm.Gam.T, sig=sig, blk_pi=dm.Phi @ prev.blk_pi,
              prev_u=U, usig=_propagated_sensitivities(dm, dm.Phi, prev, U))
    return DiagnosisState(**kw)


def _propagated_sensitivities(dm, A, prev: DiagnosisState, U):
    """``usig' = A usig + ∂Φ_p x̂ + ∂Γ_p u`` (``A``: ``G`` for a used sample, ``Φ`` for a
    skipped one, as the signatures): the predictor error a plant whose entry ``p`` is off
    by its own value would add, the predicted state standing in for the plant's."""
    if not dm.n_unc:
        return prev.usig
    return (prev.usig @ A.T + np.einsum("pij,bj->bpi", dm.unc_state_drive, prev.xh)
            + np.einsum("pij,bj->bpi", dm.unc_input_drive, U))


def degree_uncertainty_variance(dm, est_gram, est_unc):
    """First-order variance (B, q) of each surface's degree over the declared model
    uncertainty: ``(ρ²/3) Σ_p J_p²`` with ``J_p = Σ σ_iᵀ W C usig_p / Σ σ_iᵀ σ_i`` the
    change of the degree per relative change of entry ``p`` (uniform draws within ± ρ
    have variance ρ²/3).  The sums are the estimation window's, raw: the nuisances'
    elimination, which the degree itself has, is left out (within 10-30 % on the
    measured flights, ``docs/theory.md``).  Infinite for a surface that has not moved."""
    c = dm.n_nuisance + np.arange(dm.q)
    energy = est_gram[:, c, c]  # (B, q): Σ σ_iᵀ σ_i
    with np.errstate(divide="ignore", invalid="ignore"):
        J = est_unc / energy[..., None]
        var = dm.unc_level ** 2 / 3.0 * np.einsum("bqp,bqp->bq", J, J)
    return np.where(energy > ENERGY_FLOOR, var, np.inf)


def degree_variance(dm, s, noise_var, est_energy, est_gram, est_unc, surfaces=None):
    """The variance of a degree from the noise's GLS one ``noise_var`` (B, ...) of the
    surfaces ``surfaces`` (an index array into the q, its shape the trailing ones; all q
    in bank order by default): plus the declared model uncertainty propagated
    (:func:`degree_uncertainty_variance`), or times the calibrated model error of a
    degree, ``1 + κ_d² E``, of the estimation window."""
    idx = np.arange(dm.q) if surfaces is None else np.asarray(surfaces)
    if dm.n_unc:
        return noise_var + degree_uncertainty_variance(dm, est_gram, est_unc)[:, idx]
    k = degree_error_levels(s, dm.q)[idx]
    return noise_var * (1.0 + k * k * est_energy.reshape((-1,) + (1,) * idx.ndim))


def degree_std(dm, s, noise_std, est_energy, est_gram, est_unc):
    """Each surface's standard error (B, q) from the noise's GLS one
    (:func:`degree_variance`)."""
    return np.sqrt(degree_variance(dm, s, noise_std ** 2, est_energy, est_gram, est_unc))


def estimation_window_fits(dm: DiagnosisModel, st: DiagnosisState):
    """The estimation window's single-surface likelihood ratios ``Λ`` (B, q) and output
    energy ``E`` (B,): on a fault-free flight (no fault adopted) the window holds the
    whole flight, and ``Λ_i = Z_i² / var_i`` is the squared z-score of the apparent degree
    that noise and model error give.  What calibration reads for the degree's model-error
    level."""
    lam = _gram_fits(dm, st.est_gram)[2][0]
    return lam[..., :dm.q], st.est_energy


class WindowEvidence:
    """What an evaluation saw in every diagnosis window, before the windows that had
    lived ``diagnosis_window`` restart: what calibration reads to measure the model error
    and the residual excess the budget makes (the full windows included, which the
    diagnosis judges the fit of no fault by).  Shapes (B, M, q) or (B, M), bank order.

    Attributes
    ----------
    degree, evidence : each single surface's degree and likelihood ratio ``Λ``
    energy : the windows' whitened output energy ``E``
    residual, dof : the normalised residual of no fault ``RSS_0 / (dof + κ² E)`` and its
        degrees of freedom
    life : the fraction of ``diagnosis_window`` each window has lived
    evaluated : the window was long enough to be evaluated, in a flight that evaluated
    """

    __slots__ = ("degree", "evidence", "energy", "residual", "dof", "life", "evaluated")

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw[k])

    def without(self, flights) -> "WindowEvidence":
        """The same with ``flights`` (B,) bool not evaluated."""
        kw = {k: getattr(self, k) for k in self.__slots__}
        kw["evaluated"] = self.evaluated & ~np.asarray(flights, bool)[:, None]
        return WindowEvidence(**kw)


def _nominal_residual(dm, rss0, n_eff, age, inflate):
    """``(RSS_0 / expected, dof)`` of no fault per window: ``dof = n m_y - n_eff`` (at
    least 1) and the expected residual ``dof + κ² E`` (``inflate`` is ``1 + κ² E``)."""
    dof = np.maximum(age * dm.my - n_eff, 1)
    return rss0 / (dof + inflate - 1.0), dof


def _gram_fits(dm, gram):
    """``(M_s, m_s, fits)`` of a stack of Gram matrices: the nuisances eliminated
    (:func:`_eliminate`) and every hypothesis fitted (:func:`_hypothesis_fits`)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        Ms, ms, _, _ = _eliminate(dm, gram)
        return Ms, ms, _hypothesis_fits(dm, Ms, ms)


def _admissible(s, Z, V, inflate):
    """Per hypothesis and slot (..., H-1, 2): the degree lies in ``[degree_floor, 1 +
    3σ]``, ``σ`` the noise's widened by the window's model-error scale ``inflate``."""
    tol = 3.0 * np.sqrt(np.maximum(V, 0.0) * inflate[..., None, None])
    return (Z >= s.degree_floor) & (Z <= 1.0 + tol)


def _state_rate(dm, prev, U):
    """The model's state derivative ``A x̂ + B u`` at the step's start (the latency and
    actuator time-scale signatures' drives), None when neither is estimated."""
    if not (dm.n_lag_out or dm.n_act):
        return None
    return prev.xh @ dm.Ac.T + U @ dm.Bc.T


def _propagated_signatures(dm, G, prev, U, ydot, xdot, measured=True):
    """The signature states at the next step, with the error dynamics ``G`` (``Φ`` over
    a step without a measurement: no innovation, so no bias or latency drive; an
    actuator's time-scale error acts on the state either way)."""
    sig = G @ prev.sig
    my, nl = dm.my, dm.n_lag_in
    if measured:
        sig[:, :, :my] += dm.bias_drive
        if ydot is not None:
            sig[:, :, dm.lag_out] += dm.K * ydot[:, None, :]
    if nl:
        sig[:, :, my:my + nl] += dm.lag_in_drive * (prev.prev_u - U)[:, None, :]
    if dm.n_act:
        sig[:, :, dm.act] += np.einsum("cij,bj->bic", dm.act_drive, xdot)
    sig[:, :, dm.n_sig_nuisance:] += dm.surface_gamma * U[:, None, dm.input_index]
    return sig


def _shared_rows(dm, sig, eps, ydot):
    """Whitened regressor rows shared by every window: ``W [C sig + direct, ε]``; the
    direct terms are a bias's ``e_j`` and a latency's ``-ẏ_j e_j``."""
    X = dm.C @ sig  # (B, m_y, nuisances + q)
    my = dm.my
    X[:, range(my), range(my)] += 1.0
    if ydot is not None:
        cols = range(dm.lag_out.start, dm.lag_out.stop)
        X[:, range(my), cols] -= ydot
    X = np.concatenate([X, eps[:, :, None]], axis=2)
    return dm.W @ X


def _eliminate(dm, gram):
    """Nuisances eliminated (Schur complement): ``(M_s, m_s, RSS_0)`` of the signatures.

    A regressor whose whitened energy in the window is below ``ENERGY_FLOOR`` counts as
    absent: such a column is round-off (a latency regressor of an output the manoeuvre
    never moves is exactly zero in one summation order and 1e-26 in another), and
    equilibration would make it a unit regressor of pure round-off.  The priors'
    precisions (``dm.nuisance_prior``: the lags', the actuator time scales') are added to
    their Gram diagonal: with them the elimination is the penalised least squares.

    One Cholesky factorisation of the whole equilibrated Gram matrix gives the Schur
    complement as ``L₂₂ L₂₂ᵀ`` (half the work of a solve against the nuisance block);
    the signature block is shifted by ``SCHUR_SHIFT`` so that the factorisation exists
    where the complement is singular (a surface not excited), and the shift is taken off
    after.

    Also returns the effective number of nuisance parameters ``n_eff`` the window's fit
    spends, the trace of the nuisances' hat matrix ``tr((G + P)⁻¹ G)``: a present
    unpenalised regressor counts 1, a lag counts less the more its prior outweighs its
    data, an absent regressor 0.  ``RSS_0 / (n - n_eff)`` then has mean 1 under noise at
    every window length (``docs/theory.md`` §13).  The penalised nuisances are the
    trailing ones (the lags and actuator time scales), so the diagonal of their block of
    ``(G + P)⁻¹`` comes from the trailing block ``L_tt`` of the same factor:
    ``(L_tt L_ttᵀ)⁻¹``."""
    nn, q = dm.n_nuisance, dm.q
    prior = dm.nuisance_prior
    # equilibrated (unit diagonal): the nuisances' units differ by orders of magnitude (a
    # bias, a lag in seconds), and the ridge is then the same for each; absent: scale 0
    diag = np.diagonal(gram, axis1=-2, axis2=-1)
    e = diag + np.concatenate([prior, np.zeros(q + 1)])
    present = diag > ENERGY_FLOOR
    scale = np.where(present, 1.0 / np.sqrt(np.where(present, e, 1.0)), 0.0)
    A = gram * (scale[..., :, None] * scale[..., None, :])  # one pass over the stack
    k = np.arange(nn + q + 1)
    A[..., k[:nn], k[:nn]] += prior * scale[..., :nn] ** 2 + NUISANCE_RIDGE
    A[..., k[nn:], k[nn:]] += SCHUR_SHIFT
    L = _cholesky_stack(A)
    n_eff = (np.count_nonzero(present[..., :nn], axis=-1)
             - _prior_share(prior, scale[..., :nn], L))
    L = L[..., nn:, nn:]
    Sch = L @ np.swapaxes(L, -1, -2)
    Sch[..., k[:q + 1], k[:q + 1]] -= SCHUR_SHIFT
    sig = present[..., nn:]
    unscale = np.where(sig, np.sqrt(np.where(sig, e[..., nn:], 0.0)), 0.0)
    Sch *= unscale[..., :, None] * unscale[..., None, :]
    return Sch[..., :q, :q], Sch[..., :q, q], Sch[..., q, q], n_eff


def _prior_share(prior, scale, L):
    """``tr((G + P)⁻¹ P)``: the parameters the priors (of the lags and actuator time
    scales) take back from the fit, from the Cholesky factor ``L`` of the equilibrated
    Gram matrix (``scale``: the nuisances' equilibration, 0 for an absent regressor)."""
    pen = np.flatnonzero(prior > 0)
    if not pen.size:
        return 0.0
    nn = prior.size
    if not np.array_equal(pen, np.arange(nn - pen.size, nn)):
        raise ValueError("the penalised nuisances must be the trailing ones")
    t = slice(nn - pen.size, nn)
    diag = _inverse_gram_diagonal(L[..., t, t])
    return np.einsum("...j,...j->...", prior[t] * scale[..., t] ** 2, diag)


def _inverse_gram_diagonal(L):
    """The diagonal of ``(L Lᵀ)⁻¹`` for a stack of lower-triangular ``L``: the column
    sums of squares of ``X = L⁻¹``, by forward substitution row by row (numpy has no
    batched triangular solve; a general inverse of the stack is 3 times slower)."""
    n = L.shape[-1]
    X = np.zeros_like(L)
    inv_diag = 1.0 / np.diagonal(L, axis1=-2, axis2=-1)
    for i in range(n):
        row = -np.einsum("...k,...kj->...j", L[..., i, :i], X[..., :i, :])
        row[..., i] += 1.0
        X[..., i, :] = row * inv_diag[..., i, None]
    return np.einsum("...ij,...ij->...j", X, X)


def _cholesky_stack(A):
    """Lower Cholesky factors of a stack of matrices; a matrix without one (non-finite
    after an overflow) gets nan, which the step's checksum reports as a numerical
    failure, instead of failing the whole batch."""
    try:
        return np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        flat = A.reshape((-1,) + A.shape[-2:])
        L = np.full_like(flat, np.nan)
        for i, a in enumerate(flat):
            try:
                L[i] = np.linalg.cholesky(a)
            except np.linalg.LinAlgError:
                pass
        return L.reshape(A.shape)


def _hypothesis_fits(dm, Ms, ms):
    """Per hypothesis (after none): ``Λ`` (..., H-1), degrees and variances (..., H-1, 2)
    (the second column unused for singles), and per pair whether it is *tied* (...,
    P): both surfaces excited but their signatures collinear, so no data tell their
    shares of the damage apart."""
    dM = np.diagonal(Ms, axis1=-2, axis2=-1)
    # a surface not excited in a window is 0/0, which the caller ignores (round-off
    # energy counts as none, as for the nuisances)
    excited = dM > ENERGY_FLOOR
    dM, ms = np.where(excited, dM, 0.0), np.where(excited, ms, 0.0)
    z1 = ms / dM
    lam1 = ms * z1
    v1 = 1.0 / dM
    i, j = dm.pairs[:, 0], dm.pairs[:, 1]
    a, b, c = dM[..., i], dM[..., j], Ms[..., i, j]
    det = a * b - c * c
    mi, mj = ms[..., i], ms[..., j]
    zi, zj = (b * mi - c * mj) / det, (a * mj - c * mi) / det
    lam2 = mi * zi + mj * zj
    identifiable = det > PAIR_COLLINEARITY * a * b
    lam2 = np.where(identifiable, lam2, -np.inf)
    tied = ~identifiable & excited[..., i] & excited[..., j]
    H1 = dm.size.size
    Z = np.empty(lam1.shape[:-1] + (H1, 2))
    V = np.empty_like(Z)
    q = dm.q
    Z[..., :q, 0] = Z[..., :q, 1] = z1
    V[..., :q, 0] = V[..., :q, 1] = v1
    Z[..., q:, 0], Z[..., q:, 1] = zi, zj
    V[..., q:, 0], V[..., q:, 1] = b / det, a / det
    return np.concatenate([lam1, lam2], axis=-1), Z, V, tied


def degree_error_weights(s, q: int) -> np.ndarray:
    """Each surface's calibrated weight on ``degree_model_error_level`` (bank order; 1
    for every surface when the settings hold none)."""
    return np.asarray(s.degree_model_error_weights or np.ones(q), float)


def degree_error_levels(s, q: int) -> np.ndarray:
    """Each surface's model-error level of its degree (bank order): the declared
    ``degree_model_error_level`` times the surface's weight."""
    return s.degree_model_error_level * degree_error_weights(s, q)


def model_error_scale(s, energy):
    """``1 + κ² E`` per window: how much the declared model error inflates the residual
    beside the noise.  ``E`` is the whitened energy of the predicted outputs in the window
    and ``κ`` (``model_error_level``) the relative model error: by Cauchy-Schwarz the
    apparent degree it produces on surface ``i`` is at most ``κ √(E / M_ii)``, so its
    variance is ``κ² E`` times the noise variance ``1 / M_ii`` of the degree."""
    k = s.model_error_level
    return 1.0 + k * k * energy


def chi2_bound(dof):
    """The ``CONSISTENCY_Z``-sigma upper quantile of ``χ²_dof / dof`` (Wilson-Hilferty:
    ``(χ²/dof)^(1/3)`` is nearly normal; ``1 + z √(2/dof)`` is short by 0.2 at 80 dof,
    the youngest windows')."""
    c = 2.0 / (9.0 * dof)
    r = 1.0 - c + CONSISTENCY_Z * np.sqrt(c)
    return r * r * r


def consistency_bound(s, dof, life):
    """The largest normalised residual ``RSS / expected`` consistent with the noise and
    the model error, of a window with ``dof`` degrees of freedom that has lived the
    fraction ``life`` of ``diagnosis_window``: the χ² bound (:func:`chi2_bound`) widened
    by ``consistency_budget · life^consistency_budget_exponent``.  A model error the
    window's free response cannot absorb (a mode's frequency error drifts the response
    away from any free one) grows steeply with the window's age; exponent 0 is the same
    budget at every age."""
    return chi2_bound(dof) + s.consistency_budget * np.power(life, s.consistency_budget_exponent)


def _scores(dm, s, lam, Z, V, inflate, eligible):
    """Every window's hypotheses (B, M, H-1): the evidence ``Λ / (1 + κ² E)``, whether
    admissible, the score (admissible and evaluated: the evidence less the pair
    penalty; -inf elsewhere); and per window (B, M) the best score of a fit that is not
    damage."""
    size = dm.size
    evidence = lam / inflate[..., None]
    ok = _admissible(s, Z, V, inflate)
    ok = ok[..., 0] & np.where(size == 2, ok[..., 1], True)
    # a pair must beat the best single by the penalty plus a fraction of that single's Λ:
    # a misfit of a large signal (model error, an onset inside the window) grows with it
    lam1 = np.max(np.where(ok & (size == 1), evidence, 0.0), axis=-1, keepdims=True)
    extra = (s.diagnosis_penalty + s.pair_relative_penalty * lam1) * (size - 1)
    score = np.where(ok & eligible[..., None], evidence - extra, -np.inf)
    # the best fit that is not damage: a degree below the floor (a surface more effective
    # than the model says) or above 1 (one reversed), scored as a fault would be
    not_damage = np.max(np.where(~ok & np.isfinite(evidence) & eligible[..., None],
                                 evidence - extra, -np.inf), axis=2)
    return evidence, ok, score, not_damage


def _windows_outcome(dm, s, gram, age, energy) -> dict:
    """The outcome of the deciding window of every flight: ``code``, ``hyp``, ``score``,
    ``window``, ``candidate`` (B, q) and the score of every hypothesis there."""
    B = gram.shape[0]
    Ms, ms, rss0, n_eff = _eliminate(dm, gram)
    lam, Z, V, tied = _hypothesis_fits(dm, Ms, ms)  # (B, M, H-1), tied (B, M, P)
    size = dm.size
    inflate = model_error_scale(s, energy)  # (B, M)
    eligible = age >= dm.min_steps
    evidence, ok, score, not_damage = _scores(dm, s, lam, Z, V, inflate, eligible)
    dof = np.maximum(age[..., None] * dm.my - n_eff[..., None] - size, 1)
    # the residual a hypothesis leaves: noise (dof) plus at most the model error κ² E
    expected = dof + (inflate - 1.0)[..., None]
    ratio = (rss0[..., None] - lam) / expected
    life = age / dm.window_steps
    consistent = ratio <= consistency_bound(s, dof, life[..., None])
    best = np.argmax(score, axis=2)  # (B, M)
    best_score = np.take_along_axis(score, best[..., None], 2)[..., 0]
    # a window whose best damage a fit that is not damage beats by the margin does not fit
    best_fits = np.take_along_axis(consistent, best[..., None], 2)[..., 0] & ~(
        not_damage >= best_score + s.diagnosis_margin)
    # deciding window: the GLR over onsets, among the windows whose best hypothesis fits
    # (one that began before a strong fault's onset misfits its older samples)
    fitting = np.where(best_fits, best_score, -np.inf)
    w = np.argmax(fitting, axis=1)
    r = np.arange(B)
    unfit = ~np.isfinite(fitting[r, w]) | (fitting[r, w] <= s.diagnosis_threshold)
    w = np.where(unfit, np.argmax(best_score, axis=1), w)
    sc, hb = score[r, w], best[r, w]
    top = best_score[r, w]
    fault = top > s.diagnosis_threshold
    close = (sc >= (top - s.diagnosis_margin)[:, None]) & np.isfinite(sc)
    ev = np.where(ok[r, w] & eligible[r, w, None], evidence[r, w], -np.inf)
    close |= _rival_pairs(dm, s, ev, hb, top)
    candidate = (close[..., None] & dm.members[None, 1:]).any(axis=1) & fault[:, None]
    hb = _parsimonious(dm, close, hb)
    ambiguous = (close.sum(axis=1) > 1) & (hb < 0)
    first_top = np.argmax(sc >= (top - TIE_TOLERANCE * np.maximum(np.abs(top), 1.0))[:, None],
                          axis=1)
    hb = np.where(hb < 0, first_top, hb)
    tie = _ties(dm, tied[r, w], hb)
    ambiguous |= tie.any(axis=1)
    candidate |= (tie[..., None] & dm.members[None, 1 + dm.q:]).any(axis=1) & fault[:, None]
    cons = consistent[r, w, hb]
    # a fault that a change the model cannot call damage explains better by the margin
    # is model mismatch: never a confident wrong surface
    cons &= ~(not_damage[r, w] >= top + s.diagnosis_margin)
    code = np.where(size[hb] == 2, DIAGNOSIS_DOUBLE, DIAGNOSIS_SINGLE)
    code = np.where(ambiguous, DIAGNOSIS_AMBIGUOUS, code)
    code = np.where(cons, code, DIAGNOSIS_MISMATCH)
    # no fault: nominal if the longest evaluated window fits no fault within the bound
    oldest = np.argmax(np.where(eligible, age, -1), axis=1)
    window_ratio0, window_dof0 = _nominal_residual(dm, rss0, n_eff, age, inflate)
    ratio0, dof0 = window_ratio0[r, oldest], window_dof0[r, oldest]
    nominal_ok = (ratio0 <= consistency_bound(s, dof0, life[r, oldest])) | ~eligible[r, oldest]
    code = np.where(fault, code, np.where(nominal_ok, DIAGNOSIS_NOMINAL, DIAGNOSIS_MISMATCH))
    hyp = np.where(fault & (code != DIAGNOSIS_MISMATCH), hb + 1, 0)
    rss = np.where(eligible[..., None], rss0[..., None] - lam, np.nan)  # (B, M, H-1)
    ratio = np.where(fault, rss[r, w, hb] / expected[r, w, hb], ratio0)
    # which hypotheses the window that judged the fit (the deciding one, or the oldest
    # for no fault) still holds: admissible, evaluated and consistent
    judged = np.where(fault, w, oldest)
    holds = consistent[r, judged] & np.isfinite(score[r, judged])
    return {"code": code, "hyp": hyp, "score": np.where(np.isfinite(top), top, 0.0),
            "fit": np.where(eligible[r, oldest], ratio, np.nan), "window": w,
            "scores": sc, "candidate": candidate & (code == DIAGNOSIS_AMBIGUOUS)[:, None],
            "holds": holds, "detectable": detectable_degrees(s, Ms, inflate, eligible),
            # every window's evidence per hypothesis where it is admissible and fits (-inf
            # elsewhere and where not evaluated), for the estimation window's takeover
            # (_take_over_silent)
            "evidence": np.where(ok & consistent & eligible[..., None], evidence, -np.inf),
            "windows": WindowEvidence(degree=Z[..., :dm.q, 0], evidence=lam[..., :dm.q],
                                      energy=energy, residual=window_ratio0, dof=window_dof0,
                                      life=life, evaluated=eligible)}


def detectable_degrees(s, Ms, inflate, eligible):
    """Each surface's *detectable degree* (B, q): the smallest damage whose evidence in
    the best evaluated window, without noise, reaches ``diagnosis_threshold``,
    ``Z² M_ii / (1 + κ² E) = threshold`` (``M_ii``: the surface's signature energy once
    the nuisances are eliminated), and at least ``degree_floor``, below which no damage
    is named.  It is the edge of the window's test: a smaller damage is seldom named, a
    larger one more often the larger it is (the confirmation and the noise decide near
    it); a flight that has not moved a surface enough says nothing of its smaller
    damage.  nan where no evaluated window has moved it."""
    dM = np.diagonal(Ms, axis1=-2, axis2=-1)  # (B, M, q)
    seen = eligible[..., None] & (dM > ENERGY_FLOOR)
    z2 = s.diagnosis_threshold * inflate[..., None] / np.where(seen, dM, 1.0)
    z2 = np.min(np.where(seen, z2, np.inf), axis=1)
    return np.where(np.isfinite(z2), np.maximum(np.sqrt(z2), s.degree_floor), np.nan)


def _rival_pairs(dm, s, evidence, best, top):
    """Pairs (B, H-1) as close as the winner when it is a single (``best``): admissible
    (``evidence`` finite, unpenalised) and within the margin of its score ``top``.  A
    single that wins only by the pair penalty, over a pair that fits as well, cannot be
    told from that pair: a disjoint one makes it ambiguous (surfaces that impersonate
    another, as ganged ones), one that only extends it keeps it (parsimony)."""
    size = dm.size
    return (size[None] == 2) & (size[best] == 1)[:, None] & np.isfinite(evidence) & (
        evidence >= (top - s.diagnosis_margin)[:, None])


def _ties(dm, tied, best):
    """Pairs (B, P) that tie the winner ``best``, a single, with an excited partner
    (``tied``: their signatures collinear): no data tell the single from any split of
    its damage with that partner, so the outcome is ambiguous over the two."""
    pair_members = dm.members[1 + dm.q:]  # (P, q)
    return tied & (dm.size[best] == 1)[:, None] & \
        (pair_members[None] & dm.members[1:][best][:, None]).any(axis=2)


def _parsimonious(dm, close, best):
    """Among hypotheses that score within the margin (``close``, (B, H-1)): the one
    that every other contains, if it is among them (a single surface that a pair only
    extends is that single fault: the second surface is not supported); else -1
    (ambiguous).  A lone close hypothesis is itself."""
    members = dm.members[1:]  # (H-1, q)
    common = np.logical_and.reduce(np.where(close[..., None], members[None], True), axis=1)
    match = close & np.all(members[None] == common[:, None], axis=2)
    return np.where(match.any(axis=1), np.argmax(match, axis=1), -1)


def _adopt(dm, s, prev, out, flushed: dict, t) -> dict:
    """Confirmation and revision: the adopted diagnosis after this evaluation (the
    windows and the estimation window as updated by this block, ``flushed``)."""
    gram, psi, age = flushed["gram"], flushed["psi"], flushed["age"]
    code, hyp = out["code"], out["hyp"]
    same = (code == prev.pend_code) & (hyp == prev.pend_hyp)
    pend_time = np.where(same, prev.pend_time, t)
    # model mismatch must persist longer: right after an onset no window fits yet
    wait = np.where(code == DIAGNOSIS_MISMATCH, MISMATCH_CONFIRM_FACTOR, 1.0) * \
        s.isolation_confirm_time
    confirmed = (t - pend_time) >= wait - 1e-9 * max(dm.h, 1.0)
    standing_fault = (prev.code == DIAGNOSIS_SINGLE) | (prev.code == DIAGNOSIS_DOUBLE)
    # a standing fault gives way only to a hypothesis that beats it by the margin in the
    # deciding window, or to a persistent model mismatch that it does not fit itself (a
    # window too rich in model-error energy for its evidence to count, where no fault
    # does not fit, is no evidence against the standing one); nominal outcomes do not
    # undo it, nor a standing ambiguity (damage does not heal when the manoeuvre stops),
    # which any other outcome resolves
    r = np.arange(len(code))
    cur = np.maximum(prev.hyp - 1, 0)
    cur_score = np.where(prev.hyp > 0, out["scores"][r, cur], -np.inf)
    beats = out["score"] >= cur_score + s.diagnosis_margin
    cur_holds = (prev.hyp > 0) & out["holds"][r, cur]
    allowed = np.where(standing_fault,
                       ((code == DIAGNOSIS_SINGLE) | (code == DIAGNOSIS_DOUBLE)) & beats
                       | ((code == DIAGNOSIS_MISMATCH) & ~cur_holds),
                       (prev.code != DIAGNOSIS_AMBIGUOUS) | (code != DIAGNOSIS_NOMINAL))
    # nor does a deciding window undo a standing pair in favour of one of its own
    # surfaces while the pair's estimation window supports it (_pair_support)
    inside = _within_standing_pair(dm, prev, code, hyp)
    if inside.any():
        lam = _gram_fits(dm, flushed["est_gram"])[2][0]
        held, _ = _pair_support(dm, s, lam, flushed["est_energy"], flushed["est_age"],
                                prev.hyp)
        allowed &= ~(inside & held)
    changed = (code != prev.code) | (hyp != prev.hyp) | (
        (code == DIAGNOSIS_AMBIGUOUS) & np.any(out["candidate"] != prev.candidate, axis=1))
    adopt = confirmed & allowed & changed
    anchor = adopt & (hyp > 0)
    w = out["window"]
    if anchor.any():
        w = np.where(anchor, _anchor_window(dm, age, t, pend_time, w), w)
    est_gram = np.where(anchor[:, None, None], gram[r, w], flushed["est_gram"])
    est_psi = np.where(anchor[:, None, None], psi[r, w], flushed["est_psi"])
    est_age = np.where(anchor, age[r, w], flushed["est_age"])
    est_energy = np.where(anchor, flushed["energy"][r, w], flushed["est_energy"])
    est_unc = np.where(anchor[:, None, None], flushed["unc"][r, w], flushed["est_unc"])
    fault = adopt & (code >= DIAGNOSIS_SINGLE) & (code <= DIAGNOSIS_AMBIGUOUS)
    first = fault & ~prev.detected
    return {"detected": prev.detected | fault,
            "detection_time": np.where(first, t, prev.detection_time),
            "est_gram": est_gram, "est_psi": est_psi, "est_age": est_age,
            "est_energy": est_energy, "est_unc": est_unc,
            "hyp": np.where(adopt, hyp, prev.hyp), "code": np.where(adopt, code, prev.code),
            "candidate": np.where(adopt[:, None], out["candidate"], prev.candidate),
            "decided_time": np.where(adopt, t, prev.decided_time),
            "pend_hyp": hyp, "pend_code": code, "pend_time": pend_time}


def _within_standing_pair(dm, prev, code, hyp):
    """Flights whose standing double would become a single of one of its own surfaces."""
    inside = ~np.any(dm.members[hyp] & ~dm.members[prev.hyp], axis=1)
    return (prev.code == DIAGNOSIS_DOUBLE) & (code == DIAGNOSIS_SINGLE) & inside


def _pair_support(dm, s, lam, est_energy, est_age, hyp):
    """Whether the estimation window (its hypotheses' ``Λ``, ``lam``) still supports each
    standing pair ``hyp``: the pair adds at least ``diagnosis_penalty +
    pair_relative_penalty / 2`` times the better single's evidence (half the adoption's,
    for hysteresis), or the window is younger than ``diagnosis_min_window``; and that
    single's hypothesis.  (B,) bool and int; no pair: True."""
    evidence = lam / model_error_scale(s, est_energy)[:, None]
    r = np.arange(len(hyp))
    slots = dm.slots[hyp]
    i, j = np.maximum(slots[:, 0], 0), np.maximum(slots[:, 1], 0)
    e_i, e_j, e_pair = evidence[r, i], evidence[r, j], evidence[r, np.maximum(hyp - 1, 0)]
    e1 = np.maximum(e_i, e_j)
    adds = e_pair - e1 >= s.diagnosis_penalty + 0.5 * s.pair_relative_penalty * e1
    held = (slots[:, 1] < 0) | (est_age < dm.min_steps) | adds
    return held, 1 + np.where(e_i >= e_j, i, j)


def _unsupported_pairs(dm, s, new: dict, t, lam) -> dict:
    """A standing double gives way to the better of its two singles when its estimation
    window, once a diagnosis window long, no longer supports the second surface
    (:func:`_pair_support`; ``lam``: the estimation window's ``Λ``).  The estimation
    window is kept: the single is nested in the pair.

    Why the estimation window: in a diagnosis window the free response absorbs much of a
    slow surface's signature, and model error alone can give a wrong pair a few per cent
    more evidence than the true single, as much as a true weak second fault adds; in a
    window from the onset to the end the two are an order of magnitude apart
    (``docs/theory.md`` §13)."""
    pair = (new["code"] == DIAGNOSIS_DOUBLE) & (new["est_age"] >= dm.window_steps)
    if not pair.any():
        return new
    held, single = _pair_support(dm, s, lam, new["est_energy"], new["est_age"], new["hyp"])
    down = pair & ~held
    if not down.any():
        return new
    # a refuted single is not adopted this way either: the pair gives way to mismatch
    refuted = new["refuted"][np.arange(len(down)), single]
    return dict(new, hyp=np.where(down, np.where(refuted, 0, single), new["hyp"]),
                code=np.where(down, np.where(refuted, DIAGNOSIS_MISMATCH, DIAGNOSIS_SINGLE),
                              new["code"]),
                decided_time=np.where(down, t, new["decided_time"]))


def _resolved_ambiguities(dm, s, new: dict, t) -> dict:
    """A standing ambiguity is resolved by its estimation window once that window is a
    diagnosis window long: when the window, judged by the very rules of a diagnosis window
    (:func:`_windows_outcome`: above ``diagnosis_threshold``, consistent, beating every
    other admissible hypothesis and every rival pair by ``diagnosis_margin``), names a
    single or a double whose surfaces are all among the ambiguity's candidates, that is
    adopted.  The estimation window is kept (it holds the evidence).

    Why: a 2 s window in which two surfaces move alike (slow sines in phase) cannot tell
    them apart, and the windows that later move them differently may each hold too
    little evidence to reach the threshold alone; the growing window holds both."""
    amb = (new["code"] == DIAGNOSIS_AMBIGUOUS) & (new["hyp"] > 0) & (
        new["est_age"] >= dm.window_steps)
    if not amb.any():
        return new
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        o = _windows_outcome(dm, s, new["est_gram"][:, None], new["est_age"][:, None],
                             new["est_energy"][:, None])
    named = (o["code"] == DIAGNOSIS_SINGLE) | (o["code"] == DIAGNOSIS_DOUBLE)
    inside = ~np.any(dm.members[o["hyp"]] & ~new["candidate"], axis=1)
    inside &= ~new["refuted"][np.arange(len(amb)), o["hyp"]]
    go = amb & named & (o["hyp"] > 0) & inside
    if not go.any():
        return new
    return dict(new, hyp=np.where(go, o["hyp"], new["hyp"]),
                code=np.where(go, o["code"], new["code"]),
                candidate=np.where(go[:, None], False, new["candidate"]),
                decided_time=np.where(go, t, new["decided_time"]))


def _withdrawn(dm, s, new: dict) -> dict:
    """A standing fault whose estimation window, once long enough, contradicts it (a
    degree below the floor or above 1 by more than 3 σ) becomes model mismatch: the data
    fitted the fault over a short window only.  Never a confident wrong answer.  The
    hypothesis is refuted for the rest of the flight (:func:`_refuted_as_mismatch`)."""
    long_enough = new["est_age"] * dm.h >= s.degree_min_time
    degree, std, hyp = new["degree"], new["std"], new["hyp"]
    with np.errstate(invalid="ignore"):
        bad = (degree + 3 * std < s.degree_floor) | (degree - 3 * std > 1.0)
    wrong = long_enough & np.any(bad & dm.members[hyp], axis=1) & (hyp > 0)
    if wrong.any():
        refuted = new["refuted"].copy()
        refuted[np.flatnonzero(wrong), hyp[wrong]] = True
        new = dict(new, code=np.where(wrong, DIAGNOSIS_MISMATCH, new["code"]),
                   hyp=np.where(wrong, 0, hyp), refuted=refuted)
    return new


def _refuted_as_mismatch(refuted, out: dict) -> dict:
    """A deciding window's single or double fault that was refuted is model mismatch.

    Why: a hypothesis is refuted when it was adopted and then its estimation window, a
    degree's worth of data long, put a degree outside [floor, 1] by 3 σ: a model that
    does not fit the flight (a signal in the wrong units, a wrong sign), not that damage.
    The same misfit then fits the same hypothesis again in the next short window, whose
    error bar is wide enough to admit it, and the answer would cycle between it and model
    mismatch for the rest of the flight.  Only the hypothesis is refuted, not its
    surfaces: a wrong pair with one damaged surface (the other's signature pushing the
    damaged one's degree out of range) is withdrawn too, and the right pair must stay
    open (three double faults of the realism campaign)."""
    named = (out["code"] == DIAGNOSIS_SINGLE) | (out["code"] == DIAGNOSIS_DOUBLE)
    hit = named & refuted[np.arange(len(named)), out["hyp"]]
    if not hit.any():
        return out
    return dict(out, code=np.where(hit, DIAGNOSIS_MISMATCH, out["code"]),
                hyp=np.where(hit, 0, out["hyp"]))



def _anchor_window(dm, age, t, evidence_time, fallback):
    """Where the estimation window of a newly adopted fault starts: the youngest window
    that started no later than the first evidence of the outcome (``evidence_time``).
    The fault began before that evidence; a window that began before the onset would
    misfit its older samples with a constant degree and bias the estimate, so the
    window nearest the evidence is the safe one (it gives up the data between the onset
    and the evidence, which the standard error then reflects)."""
    start = np.reshape(t, (-1, 1)) - (age - 1) * dm.h  # (B, M): first sample of each window
    ok = (age > 0) & (start <= evidence_time[:, None] + 1e-9 * max(dm.h, 1.0))
    w = np.argmin(np.where(ok, age, np.iinfo(np.int64).max), axis=1)
    return np.where(ok.any(axis=1), w, fallback)


def _take_over_silent(dm, s, new: dict, evidence) -> dict:
    """The estimation window of a standing fault that says nothing of its degree (the
    standard error of an adopted surface above 1, or none) takes over the youngest
    diagnosis window that began before it and holds the fault's evidence (the adopted
    hypothesis admissible and consistent there, its evidence, ``evidence`` (B, M, H-1),
    at least ``diagnosis_threshold``) when that window restarts, once the estimation
    window has lived ``degree_min_time``.

    The estimation window begins at the first evidence (:func:`_anchor_window`).  When
    the surfaces stopped moving before it (a pulse manoeuvre whose response carries the
    evidence after the stick is back), the samples that hold the degree lie before the
    window and no later sample adds any: the degree would never be given.  They stay in
    the older windows until those restart.  Taken over then, not at the adoption, a flight
    whose surfaces move again within a window's life keeps its own window, which holds no
    sample from before the onset; the youngest window holding the evidence holds the
    fewest (a constant degree misfits them and biases the estimate)."""
    hyp = new["hyp"]
    if not np.any(hyp > 0):
        return new
    r = np.arange(len(hyp))
    age = new["age"]
    ev = evidence[r, :, np.maximum(hyp - 1, 0)]  # (B, M): the adopted hypothesis's
    held = (hyp > 0)[:, None] & (age > new["est_age"][:, None]) & (ev >= s.diagnosis_threshold)
    w = np.argmin(np.where(held, age, np.iinfo(np.int64).max), axis=1)
    due = held.any(axis=1) & (age[r, w] >= dm.window_steps) & (
        new["est_age"] * dm.h >= s.degree_min_time)
    if not due.any():
        return new
    Ms, ms, _ = _gram_fits(dm, new["est_gram"])
    with np.errstate(divide="ignore", invalid="ignore"):
        std = degree_std(dm, s, _degrees(dm, Ms, ms, hyp)[1], new["est_energy"],
                         new["est_gram"], new["est_unc"])
    take = due & ~np.all((std <= 1.0) | ~dm.members[hyp], axis=1)
    if not take.any():
        return new
    out = dict(new)
    for k, src in (("est_gram", "gram"), ("est_psi", "psi"), ("est_age", "age"),
                   ("est_energy", "energy"), ("est_unc", "unc")):
        a = new[src][r, w]
        out[k] = np.where(take.reshape((-1,) + (1,) * (a.ndim - 1)), a, new[k])
    return out


def _second_surface(dm, s, fits, new: dict):
    """A standing single's standard errors ``new["std"]`` (B, q), widened where its
    estimation window (its hypotheses' ``fits``) holds a second surface the diagnosis
    windows have not named.

    The single's surface ``i`` with a second surface ``j``: where the pair's degrees are
    admissible and ``Z_j`` stands :data:`SECOND_SURFACE_Z` of its own standard errors
    (the model error of a degree included) above 0, some of the damage the single gives
    ``i`` may be ``j``'s.  Its degree then carries the difference between the two
    hypotheses' estimates of ``Z_i`` too (the between-hypotheses variance of a model
    average): on near-collinear surfaces the single's degree absorbs the second fault,
    biased, with an error bar that knows nothing of it (``docs/theory.md`` §13)."""
    std = new["std"]
    q = dm.q
    single = (new["code"] == DIAGNOSIS_SINGLE) & (new["hyp"] >= 1) & (new["hyp"] <= q) & (
        new["est_age"] >= dm.min_steps)
    if not single.any() or not len(dm.pairs):  # (one surface: no pair)
        return std
    lam, Z, V, _ = fits
    inflate = model_error_scale(s, new["est_energy"])
    Zp, Vp = Z[:, q:], V[:, q:]  # (B, P, 2)
    ok = _admissible(s, Z, V, inflate)[:, q:].all(axis=-1) & (
        lam[:, q:] > -np.inf)  # identifiable (not collinear to round-off)
    sd = np.sqrt(degree_variance(dm, s, np.maximum(Vp, 0.0), new["est_energy"],
                                 new["est_gram"], new["est_unc"], dm.pairs))  # each slot's
    r = np.arange(len(single))
    i = np.where(single, new["hyp"] - 1, 0)  # the single's surface (0 where no single)
    first = dm.pairs[None, :, 0] == i[:, None]
    holds = first | (dm.pairs[None, :, 1] == i[:, None])
    z_other = np.where(first, Zp[..., 1], Zp[..., 0])
    sd_other = np.where(first, sd[..., 1], sd[..., 0])
    seen = single[:, None] & holds & ok & (z_other >= SECOND_SURFACE_Z * sd_other)
    between = (np.where(first, Zp[..., 0], Zp[..., 1]) - new["degree"][r, i][:, None]) ** 2
    worst = np.fmax.reduce(np.where(seen, between, 0.0), axis=1)
    out = std.copy()
    out[r, i] = np.where(seen.any(axis=1), np.sqrt(std[r, i] ** 2 + worst), std[r, i])
    return out


def _degrees(dm, Ms, ms, hyp):
    """Degrees and standard errors (B, q) of the adopted hypothesis from the estimation
    window's eliminated information ``Ms, ms`` (nan where none)."""
    B, q = Ms.shape[0], dm.q
    r = np.arange(B)
    slots = dm.slots[hyp]  # (B, 2) surface of each slot, -1: none
    i, j = np.maximum(slots[:, 0], 0), np.maximum(slots[:, 1], 0)
    a, b, c = Ms[r, i, i], Ms[r, j, j], Ms[r, i, j]
    mi, mj = ms[r, i], ms[r, j]
    pair = slots[:, 1] >= 0
    det = np.where(pair, a * b - c * c, a)
    zi = np.where(pair, (b * mi - c * mj) / det, mi / a)
    zj = (a * mj - c * mi) / det
    vi = np.where(pair, b / det, 1.0 / a)
    vj = a / det
    deg = np.full((B, q + 1), np.nan)  # column q collects the unused slots
    std = np.full((B, q + 1), np.nan)
    for slot, (z, v) in enumerate(((zi, vi), (zj, vj))):
        col = np.where(slots[:, slot] >= 0, slots[:, slot], q)
        deg[r, col] = z
        std[r, col] = np.sqrt(np.where(v >= 0, v, np.nan))
    deg[:, q] = std[:, q] = np.nan
    return deg[:, :q], std[:, :q]
