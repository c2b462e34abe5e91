"""The physical limit of the fault-degree estimate: the exact Fisher information of the
damage degrees, and its inverse, the Cramér-Rao bound.

Plant, sampled exactly with a zero-order hold (:func:`~fdf_fmu.model.zoh`), as the truth
simulation :func:`~fdf_fmu.flight.plant.simulate_plants` flies it:
``x_{k+1} = Φ x_k + Γ u_k``, ``y_k = C x_k + D u_k + n_k``, ``n_k ~ N(0, R)`` white,
``R = diag(noise_std²)``.  Damage ``Z_j`` on surface ``i_j`` from its onset ``τ_j`` makes
the column ``γ_i`` into ``(1 - Z_j) γ_i``; an onset inside a step splits that step, so the
damaged part of the step is the hold over ``[τ_j, t_{k+1})``.  The feedthrough ``D u`` is
not damaged (as in the plant FMU).  So ``y`` is *linear* in ``Z``,
``y_k = y_k(0) + Σ_j Z_j s_{j,k}``, with the open-loop sensitivities

``s_{j,k} = C S_{j,k}``,  ``S_{j,k+1} = Φ S_{j,k} - γ_i u_{i,k}`` from ``S_j = 0`` at the
onset (plus ``-Γ_{h-σ} e_i u_{i,k}`` over a split step, ``σ`` the part before the onset).

The Fisher information of ``Z`` from ``y`` given ``u`` over the samples of a window
``t_start <= t_k <= t_end`` is then exact, not a linearisation:
``F = Σ_k s_kᵀ R⁻¹ s_k``, and ``√(F⁻¹)_jj`` bounds the standard deviation of any unbiased
estimate of ``Z_j`` from those samples.

Nuisance parameters unknown too enter linearly as well:

- ``"initial_state"``: the state at the window's first sample ``k0`` (a free response
  ``C Φ^{k-k0} x_{k0}``; it also absorbs what the damage did before the window);
- ``"sensor_bias"``: a constant bias on each output.

The bound is then the inverse of the Schur complement of the augmented information,
``F_ZZ - F_Zν F_νν⁻¹ F_νZ``: the information that remains once the nuisances are fitted.

Model uncertainty enters as random parameters with a prior: every nonzero entry ``θ`` of
the airframe's ``A`` and ``B`` off by ``ε θ``, ``ε`` of zero mean and variance
``level²/3`` (the moments of the campaigns' ``U[-level, level]`` perturbation,
:func:`~fdf_fmu.flight.scenario.perturbed_model`).  To first order in ``ε`` the outputs
move by ``Σ_θ ε_θ t_θ``, ``t_θ = ∂y/∂θ · θ`` (:func:`parameter_sensitivities`), so
the model error is a Gaussian-equivalent coloured noise ``T Σ Tᵀ`` beside ``R``, and the
information left for ``Z`` is ``Sᵀ (R + T Σ Tᵀ)⁻¹ S`` (the Bayesian information of a
linear-Gaussian model; Van Trees 1968).  Its inverse bounds the error of any estimator
linear in the data, or of any estimator when the parameter errors are Gaussian: the
part of the small-fault floor that model uncertainty sets, whatever the detector.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..errors import ScenarioError
from ..model import LinearModel, zoh
from .plant import onset_step
from .scenario import Scenario, scenario_inputs

__all__ = ["NUISANCES", "DegreeBound", "DetectableDegree", "WindowInformation",
           "best_window_information", "window_fits",
           "damage_sensitivities",
           "efficiency_columns", "estimate_bounds", "flight_end", "flight_nuisances",
           "free_response", "parameter_sensitivities", "why_no_bound", "why_not_a_bound",
           "fault_degree_bound", "scenario_degree_bound", "smallest_detectable_degree"]

#: The nuisance parameters :func:`fault_degree_bound` can treat as unknown.
NUISANCES = ("initial_state", "sensor_bias")

# Relative size below which an eigenvalue of the information counts as zero: a direction
# of Z the data do not see (a surface that never moves) has an infinite bound, not 1e16.
# So does a degree whose information the nuisances take (below this fraction of what it
# had before them): the round-off of the projection is no information.
_NULL_TOL = 1e-12

#: The largest bound on std(Ẑ) that says something of a degree in [0, 1].
MEANINGFUL_BOUND = 1.0


@dataclass(frozen=True, eq=False)
class DegreeBound:
    """The Cramér-Rao bound on the damage degrees over one data window.

    Attributes
    ----------
    surfaces : tuple of str
        The damaged surfaces (the order of ``std`` and ``information``).
    onsets : tuple of float
        Each surface's damage onset (s).
    t_start, t_end : float
        The window: the samples ``t_start <= t_k <= t_end`` are the data.
    n_samples : int
        Samples in the window.
    noise_std : ndarray, (m_y,)
        Sensor noise standard deviation per output (output units).
    nuisances : tuple of str
        The unknowns besides ``Z`` (names from :data:`NUISANCES`).
    model_uncertainty : float
        Relative level of the airframe's parameter errors, random with a prior (0: the
        matched model).
    information : ndarray, (q, q)
        Fisher information of ``Z`` (per unit degree squared); with nuisances, the Schur
        complement of the augmented information; with model uncertainty, what the
        parameter errors leave of it.
    std : ndarray, (q,)
        Cramér-Rao bound on ``std(Ẑ_j)``; ``inf`` for a surface the window cannot see.
    """

    surfaces: tuple
    onsets: tuple
    t_start: float
    t_end: float
    n_samples: int
    noise_std: np.ndarray
    nuisances: tuple
    model_uncertainty: float
    information: np.ndarray
    std: np.ndarray

    def smallest_detectable(self, snr: float = 4.0) -> np.ndarray:
        """``Z_min = snr · std``: the degree whose estimate stands ``snr`` bound standard
        deviations clear of zero, per surface."""
        return _snr(snr) * self.std


@dataclass(frozen=True, eq=False)
class DetectableDegree:
    """The smallest damage degree of each surface detectable at a signal-to-noise ratio
    within a time after the onset (each surface alone against no damage).

    Attributes
    ----------
    surfaces : tuple of str
    snr : float
        Required ``Z / std(Ẑ)``.
    onset, within : float
        The data are the samples from the onset to ``onset + within`` (s).
    nuisances : tuple of str
    model_uncertainty : float
    z_min : ndarray, (q,)
        ``snr`` × the bound of each surface's own single-fault window (``inf`` if unseen).
    """

    surfaces: tuple
    snr: float
    onset: float
    within: float
    nuisances: tuple
    model_uncertainty: float
    z_min: np.ndarray


def _snr(snr):
    if isinstance(snr, bool) or not isinstance(snr, (int, float)) or not (np.isfinite(snr)
                                                                          and snr > 0):
        raise ScenarioError(f"the signal-to-noise ratio must be a positive number, got {snr!r}")
    return float(snr)


def _faults(model: LinearModel, faults, duration: float):
    """``((input index, onset), ...)`` from a mapping or pairs ``surface -> onset``."""
    pairs = list(faults.items()) if isinstance(faults, Mapping) else list(faults)
    if not pairs:
        raise ScenarioError("no damaged surface given: name at least one (surface, onset)")
    out, seen = [], set()
    for item in pairs:
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            raise ScenarioError(f"a fault is a (surface, onset) pair, got {item!r}")
        surface, onset = item
        i = model.input_index(surface)  # ModelError naming the surface and the inputs
        if i in seen:
            raise ScenarioError(f"surface {surface!r} is given twice")
        seen.add(i)
        if isinstance(onset, bool) or not isinstance(onset, (int, float)) \
                or not 0 <= onset <= duration:
            raise ScenarioError(f"the onset of {surface!r} must be a time within the flight "
                                f"[0, {duration:g}] s, got {onset!r}")
        out.append((i, float(onset)))
    return out


def _commands(model: LinearModel, U, h):
    if not (isinstance(h, (int, float)) and not isinstance(h, bool) and np.isfinite(h)
            and h > 0):
        raise ScenarioError(f"step size h must be a positive number of seconds, got {h!r}")
    U = np.asarray(U, float)
    if U.ndim != 2 or U.shape[1] != model.n_inputs or U.shape[0] < 1:
        raise ScenarioError(f"U must have shape (steps, {model.n_inputs}) for model "
                            f"{model.name!r}, got {U.shape}")
    bad = np.argwhere(~np.isfinite(U))
    if bad.size:
        k, i = bad[0]
        raise ScenarioError(f"command {model.input_names[i]!r} is {U[k, i]!r} at step {k}")
    return U


def damage_sensitivities(model: LinearModel, U, h: float, faults) -> np.ndarray:
    """``s_{j,k} = ∂y_k/∂Z_j``: the open-loop output sensitivities to each damage degree.

    Parameters
    ----------
    model : LinearModel
    U : (N, m_u) array_like
        Surface commands, held over each step ``[t_k, t_k + h)``.
    h : float
        Step (s).
    faults : mapping or sequence of (str, float)
        Damaged surface (an input name) -> its onset (s, within ``[0, N h]``).

    Returns
    -------
    (N, m_y, q) ndarray
        Exact (the outputs are linear in ``Z``); zero up to each onset.

    Raises
    ------
    ModelError
        An unknown surface (the message lists the model's inputs).
    ScenarioError
        A repeated surface, an onset outside the flight, a bad step or bad commands.
    """
    U = _commands(model, U, h)
    N = U.shape[0]
    fl = _faults(model, faults, N * h)
    idx = np.array([i for i, _ in fl])
    Phi, Gam = zoh(model.A, model.B, h)
    steps = [onset_step(onset, h) for _, onset in fl]
    k_full = np.array([k for k, _ in steps])
    # damaged part of a split step: the hold over [onset, t_k + h) only
    G_split = np.zeros((model.n_states, len(fl)))
    for j, ((i, _), (_, split)) in enumerate(zip(fl, steps)):
        if split is not None:
            G_split[:, j] = zoh(model.A, model.B, h - split)[1][:, i]
    split_step = np.array([k - 1 if s is not None else -1 for k, s in steps])
    S = np.zeros((model.n_states, len(fl)))
    out = np.zeros((N, model.n_outputs, len(fl)))
    for k in range(N):
        out[k] = model.C @ S
        u = U[k, idx]
        S = Phi @ S - Gam[:, idx] * (u * (k >= k_full)) - G_split * (u * (k == split_step))
    return out


def free_response(model: LinearModel, h: float, n: int) -> np.ndarray:
    """``C Φ^j`` for ``j = 0 .. n-1``, (n, m_y, n_states): the outputs' sensitivity to the
    state at the first sample."""
    Phi, _ = zoh(model.A, model.B, h)
    out = np.zeros((n, model.n_outputs, model.n_states))
    P = np.eye(model.n_states)
    for j in range(n):
        out[j] = model.C @ P
        P = Phi @ P
    return out


def _level(level) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not (
            np.isfinite(level) and 0 <= level < 1):
        raise ScenarioError(f"model_uncertainty must be a relative level in [0, 1), got "
                            f"{level!r}")
    return float(level)


def _parameter_derivatives(model: LinearModel):
    """``(label, ∂A/∂θ·θ, ∂B/∂θ·θ)`` of the full model for every nonzero entry ``θ`` of
    the airframe's ``A`` and ``B``.  The full model is linear in the airframe's entries
    (actuators only append states), so a difference is the exact derivative."""
    air = model.aircraft_model()
    out = []
    for which, M in (("A", air.A), ("B", air.B)):
        for i, j in zip(*np.nonzero(M)):
            E = np.zeros_like(M)
            E[i, j] = M[i, j]
            moved = model.with_aircraft(air.with_matrices(**{which: M + E}))
            cols = air.input_names if which == "B" else air.state_names
            out.append((f"{which}[{air.state_names[i]}, {cols[j]}]", moved.A - model.A,
                        moved.B - model.B))
    return out


def parameter_sensitivities(model: LinearModel, U, h: float, level: float = 1.0):
    """``∂y_k/∂ε_θ · σ``: the outputs' sensitivity to a relative error ``ε_θ`` of each
    nonzero entry ``θ`` of the airframe's ``A`` and ``B``, in units of its prior standard
    deviation ``σ = level/√3`` (the campaigns' uniform perturbation), along the
    fault-free flight from rest.

    Parameters
    ----------
    model : LinearModel
    U : (N, m_u) array_like
        Commands, held over each step.
    h : float
        Step (s).
    level : float
        Relative uncertainty level, in ``[0, 1)``.

    Returns
    -------
    labels : tuple of str
        ``"A[state, state]"`` or ``"B[state, input]"`` per parameter.
    T : (N, m_y, p) ndarray
        Exact in sampled data for the linearised plant: the sensitivity states follow
        ``Ṡ = A S + ∂A x + ∂B u``, held with the commands (one exponential of the
        block-triangular system per parameter).
    """
    U = _commands(model, U, h)
    level = _level(level)
    n = model.n_states
    params = _parameter_derivatives(model)
    Phi, Gam = zoh(model.A, model.B, h)
    # [x; S] with x' = A x + B u, S' = dA x + A S + dB u: Φ_θ and Γ_θ are the lower blocks
    Phi_t, Gam_t = [], []
    for _, dA, dB in params:
        A2 = np.block([[model.A, np.zeros((n, n))], [dA, model.A]])
        P2, G2 = zoh(A2, np.vstack([model.B, dB]), h)
        Phi_t.append(P2[n:, :n])
        Gam_t.append(G2[n:])
    Phi_t, Gam_t = np.array(Phi_t), np.array(Gam_t)
    N = U.shape[0]
    x = np.zeros(n)
    S = np.zeros((len(params), n))
    out = np.zeros((N, model.n_outputs, len(params)))
    for k in range(N):
        out[k] = model.C @ S.T
        S = S @ Phi.T + Phi_t @ x + Gam_t @ U[k]
        x = Phi @ x + Gam @ U[k]
    return tuple(lab for lab, _, _ in params), out * (level / np.sqrt(3.0))


def _noise_std(model: LinearModel, noise_std) -> np.ndarray:
    s = np.asarray(noise_std, float)
    if s.ndim == 0:
        s = np.full(model.n_outputs, float(s))
    if s.shape != (model.n_outputs,):
        raise ScenarioError(f"noise_std needs one value per output ({model.n_outputs}: "
                            f"{', '.join(model.output_names)}), got {np.asarray(noise_std)!r}")
    bad = [(name, v) for name, v in zip(model.output_names, s) if not (np.isfinite(v) and v > 0)]
    if bad:
        raise ScenarioError(f"the sensor noise std of output {bad[0][0]!r} must be a positive "
                            f"number, got {bad[0][1]!r}")
    return s


def _window(t_start, t_end, default_start, h, N):
    """First and one-past-last sample of the window, checked against the flight."""
    duration = N * h
    t0 = default_start if t_start is None else t_start
    t1 = (N - 1) * h if t_end is None else t_end
    for name, v in (("t_start", t0), ("t_end", t1)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= duration:
            raise ScenarioError(f"window {name} must be a time within the flight "
                                f"[0, {duration:g}] s, got {v!r}")
    # a sample time that equals a window edge up to round-off belongs to the window
    k0 = int(np.ceil(t0 / h - 1e-9))
    k1 = min(int(np.floor(t1 / h + 1e-9)) + 1, N)
    if k1 <= k0:
        raise ScenarioError(f"the window [{t0!r}, {t1!r}] s holds no sample of the flight "
                            f"(step {h:g} s)")
    return float(t0), float(t1), k0, k1


def _nuisance_regressors(model, h, nuisances, n):
    """Sensitivities of the window's outputs to each nuisance, (n, m_y, p)."""
    unknown = [x for x in nuisances if x not in NUISANCES]
    if unknown:
        raise ScenarioError(f"unknown nuisance {unknown[0]!r}; the nuisances are "
                            f"{', '.join(NUISANCES)}")
    if len(set(nuisances)) != len(nuisances):
        raise ScenarioError(f"a nuisance is named twice in {tuple(nuisances)!r}")
    cols = [np.zeros((n, model.n_outputs, 0))]
    if "initial_state" in nuisances:
        cols.append(free_response(model, h, n))
    if "sensor_bias" in nuisances:
        cols.append(np.broadcast_to(np.eye(model.n_outputs), (n, model.n_outputs,
                                                              model.n_outputs)))
    return np.concatenate(cols, axis=2)


def _bound_std(F: np.ndarray) -> np.ndarray:
    """``√(F⁻¹)_jj``; ``inf`` where ``e_j`` is not in the range of ``F`` (unseen)."""
    w, V = np.linalg.eigh(F)
    null = w <= _NULL_TOL * max(w.max(initial=0.0), 0.0)
    if not null.any():
        return np.sqrt(np.diag(V @ np.diag(1 / w) @ V.T))
    inv = V[:, ~null] @ np.diag(1 / w[~null]) @ V[:, ~null].T
    seen = np.linalg.norm(V[:, null], axis=1) < 1e-6
    return np.where(seen, np.sqrt(np.maximum(np.diag(inv), 0.0)), np.inf)


def _information(s, nu, T, std) -> np.ndarray:
    """Fisher information of ``Z`` over one window's samples: the sensitivities ``s``
    (n, m_y, q), nuisance regressors ``nu`` (n, m_y, p) and parameter sensitivities ``T``
    (n, m_y, r) whitened by the noise ``std`` (m_y,)."""
    Sw = (s / std[None, :, None]).reshape(-1, s.shape[2])
    Nw = (nu / std[None, :, None]).reshape(Sw.shape[0], nu.shape[2])
    Tw = (T / std[None, :, None]).reshape(Sw.shape[0], T.shape[2])
    if Nw.shape[1]:
        # The Schur complement F_ZZ - F_Zν F_νν⁻¹ F_νZ is the information left in the part
        # of s orthogonal to the nuisance regressors.  Projecting (an SVD of the regressors)
        # keeps it accurate where the normal equations would square their conditioning
        # (a slow mode's free response is nearly a constant bias).
        Q, sv, _ = np.linalg.svd(Nw, full_matrices=False)
        Q = Q[:, sv > sv[0] * max(Nw.shape) * np.finfo(float).eps]
        Sw = Sw - Q @ (Q.T @ Sw)
        Tw = Tw - Q @ (Q.T @ Tw)
    F = Sw.T @ Sw
    if Tw.shape[1]:
        # Sᵀ(I + T Tᵀ)⁻¹S with T = W Σ Vᵀ: (I + T Tᵀ)⁻¹ = I - W diag(σ²/(1+σ²)) Wᵀ
        W, sv, _ = np.linalg.svd(Tw, full_matrices=False)
        P = W.T @ Sw
        F = F - P.T @ (P * (sv ** 2 / (1 + sv ** 2))[:, None])
    # a degree the nuisances explain entirely (a surface that stopped before the window,
    # the state there unknown) keeps only the projection's round-off: no information
    raw = np.einsum("kij,kij->j", s / std[None, :, None], s / std[None, :, None])
    lost = ~(np.diagonal(F) > _NULL_TOL * raw)
    if lost.any():
        F = F.copy()
        F[lost, :] = 0.0
        F[:, lost] = 0.0
    return F


def fault_degree_bound(model: LinearModel, U, h: float, faults, noise_std, *, t_start=None,
                       t_end=None, nuisances=(), model_uncertainty=0.0) -> DegreeBound:
    """The Cramér-Rao bound on the damage degrees from the samples of a window.

    Parameters
    ----------
    model : LinearModel
        The plant (matched: the bound is for data from this very model).
    U : (N, m_u) array_like
        Surface commands per step (the inputs' units).
    h : float
        Step (s).
    faults : mapping or sequence of (str, float)
        Damaged surface -> onset (s); one entry per degree ``Z_j``.
    noise_std : float or (m_y,) array_like
        White sensor noise standard deviation per output and sample (> 0).
    t_start, t_end : float, optional
        The window (s); default from the earliest onset to the last sample.
    nuisances : sequence of str
        Unknowns besides ``Z``, from :data:`NUISANCES`.
    model_uncertainty : float
        Relative level of random errors in the airframe's ``A`` and ``B`` (see the
        module), in ``[0, 1)``; 0 (default) for the matched model.

    Returns
    -------
    DegreeBound

    Raises
    ------
    ModelError
        An unknown surface.
    ScenarioError
        A window, onset or noise outside its domain, or an unknown nuisance (each named
        with its value).
    """
    U = _commands(model, U, h)
    N = U.shape[0]
    std = _noise_std(model, noise_std)
    s = damage_sensitivities(model, U, h, faults)
    onsets = tuple(float(o) for _, o in _faults(model, faults, N * h))
    t0, t1, k0, k1 = _window(t_start, t_end, min(onsets), h, N)
    nuisances = tuple(nuisances)
    level = _level(model_uncertainty)
    nu = _nuisance_regressors(model, h, nuisances, k1 - k0)
    T = (parameter_sensitivities(model, U[:k1], h, level)[1][k0:k1] if level > 0
         else np.zeros((k1 - k0, model.n_outputs, 0)))  # up to the window's last sample
    F = _information(s[k0:k1], nu, T, std)
    names = tuple(model.input_names[i] for i, _ in _faults(model, faults, N * h))
    return DegreeBound(names, onsets, t0, t1, k1 - k0, std, nuisances, level, F,
                       _bound_std(F))


def window_fits(window, h: float, n_samples: int) -> bool:
    """Whether a window of ``window`` seconds (its samples at both ends) fits in a flight
    of ``n_samples`` samples of step ``h``."""
    return bool(np.isfinite(window) and window > 0
                and int(round(window / h)) + 1 <= n_samples)


@dataclass(frozen=True, eq=False)
class WindowInformation:
    """The damage degrees' information in the best window of a flight, per surface.

    Attributes
    ----------
    surfaces : tuple of str
    window : float
        The window's length (s).
    information : ndarray, (q,)
        Each surface's largest single-fault information over the windows (per unit degree
        squared); ``1/√information`` is the bound on ``std(Ẑ)`` in that window.
    start : ndarray, (q,)
        Where that window starts (s).
    separated : ndarray, (q, q)
        ``[i, j]``: the largest information on ``Z_i`` with ``Z_j`` unknown too,
        ``F_ii - F_ij² / F_jj`` of one window (``information`` on the diagonal): what is
        left to tell ``i``'s damage from ``j``'s when both may be damaged.
    """

    surfaces: tuple
    window: float
    information: np.ndarray
    start: np.ndarray
    separated: np.ndarray


def best_window_information(model: LinearModel, U, h: float, surfaces, noise_std,
                            window: float, *, stride: float = 0.25, nuisances=NUISANCES,
                            model_uncertainty=0.0) -> WindowInformation:
    """Each surface's information on its own damage degree in the best window of a flight.

    Every surface is damaged from the first sample; windows of ``window`` seconds start
    every ``stride`` seconds.  For each surface alone (a single-fault hypothesis), the
    information of :func:`fault_degree_bound` over each window, with ``nuisances``
    unknown and the model uncertainty as a prior, and its largest value; and for each
    pair, the largest left once the other surface's degree is unknown too.

    Parameters
    ----------
    model : LinearModel
    U : (N, m_u) array_like
        Commands per step.
    h : float
        Step (s).
    surfaces : sequence of str
        The damaged surfaces (inputs of ``model``).
    noise_std : float or (m_y,) array_like
        Sensor noise standard deviation per output and sample.
    window, stride : float
        Window length and the spacing of its starts (s).
    nuisances : sequence of str
        From :data:`NUISANCES` (default: both, as a diagnosis that estimates the state
        and the sensor biases in every window).
    model_uncertainty : float
        Relative level of the airframe's parameter errors, in ``[0, 1)``.

    Returns
    -------
    WindowInformation

    Raises
    ------
    ModelError, ScenarioError
        As :func:`fault_degree_bound`; a window longer than the flight, or a stride that is
        not a positive number of seconds.
    """
    U = _commands(model, U, h)
    N = U.shape[0]
    n = int(round(window / h)) + 1
    if not (isinstance(window, (int, float)) and window_fits(window, h, N)):
        raise ScenarioError(f"window must be a positive time within the flight "
                            f"({(N - 1) * h:g} s), got {window!r}")
    if isinstance(stride, bool) or not (isinstance(stride, (int, float)) and stride > 0):
        raise ScenarioError(f"stride must be a positive number of seconds, got {stride!r}")
    std = _noise_std(model, noise_std)
    s = damage_sensitivities(model, U, h, {name: 0.0 for name in surfaces})
    level = _level(model_uncertainty)
    T = (parameter_sensitivities(model, U, h, level)[1] if level > 0
         else np.zeros((N, model.n_outputs, 0)))  # causal: a window's rows are its own
    nu = _nuisance_regressors(model, h, tuple(nuisances), n)
    starts = np.arange(0, N - n + 1, max(1, int(round(stride / h))))
    F = np.array([_information(s[k:k + n], nu, T[k:k + n], std) for k in starts])
    diag = np.diagonal(F, axis1=1, axis2=2)  # (K, q)
    with np.errstate(divide="ignore", invalid="ignore"):
        sep = diag[:, :, None] - F ** 2 / diag[:, None, :]
    sep = np.where(np.isfinite(sep), sep, diag[:, :, None])  # j never moves: nothing to tell
    q = diag.shape[1]
    sep[:, np.arange(q), np.arange(q)] = diag
    best = np.argmax(diag, axis=0)
    return WindowInformation(tuple(surfaces), float(window), diag[best, np.arange(q)],
                             starts[best] * h, sep.max(axis=0))


def _scenario_noise(sc: Scenario, detector) -> np.ndarray:
    doc = detector.settings.output_noise_std
    if not doc:
        raise ScenarioError("the detector documents no output_noise_std, so the sensor "
                            "noise of the scenario is unknown; set it in the detector's "
                            "settings")
    if sc.noise <= 0:
        raise ScenarioError(f"scenario noise must be > 0 for a noise-limited bound, got "
                            f"{sc.noise!r} (noise-free data determine Z exactly)")
    return sc.noise * np.asarray(doc, float)


def scenario_degree_bound(sc: Scenario, detector, *, surfaces=None, t_start=None, t_end=None,
                          nuisances=(), model_uncertainty=0.0) -> DegreeBound:
    """:func:`fault_degree_bound` for a scenario's flight.

    The commands are the scenario's (:func:`~fdf_fmu.flight.scenario.scenario_inputs`),
    the noise ``sc.noise`` × the detector's ``settings.output_noise_std``, the model the
    detector's own.  The scenario's model uncertainty is one draw, a bias; it enters the
    bound only as ``model_uncertainty``, a prior (pass ``sc.uncertainty`` for its level).

    Parameters
    ----------
    sc : Scenario
    detector : Detector
    surfaces : sequence of str, optional
        Damaged surfaces, each from ``sc.fault_onset``; default the scenario's fault.
    t_start, t_end, nuisances, model_uncertainty
        As in :func:`fault_degree_bound`.

    Returns
    -------
    DegreeBound

    Raises
    ------
    ScenarioError
        An invalid scenario, no surface, no documented noise, or a bad window.
    """
    model = detector.model
    sc.validate(model)
    if surfaces is None:
        if sc.fault_surface is None:
            raise ScenarioError("the scenario has no damaged surface: name the surfaces "
                                "whose bound you want")
        surfaces = (sc.fault_surface,)
    if isinstance(surfaces, str):
        surfaces = (surfaces,)
    std = _scenario_noise(sc, detector)
    _, U = scenario_inputs(sc, model)
    return fault_degree_bound(model, U, sc.step_size, [(s, sc.fault_onset) for s in surfaces],
                              std, t_start=t_start, t_end=t_end, nuisances=nuisances,
                              model_uncertainty=model_uncertainty)


def flight_end(sc: Scenario) -> float:
    """Time of a flight's last sample (s)."""
    return (sc.steps - 1) * sc.step_size


def why_no_bound(sc: Scenario, detector) -> str | None:
    """Why the matched bound does not describe the flight's data (None when it does):
    noise, a documented noise model, and no effect the bound leaves out (turbulence, an
    unmodelled actuator lag or time constant, a latency other than the declared one).
    A sensor bias it does describe, as a nuisance (:func:`flight_nuisances`)."""
    model = detector.model
    if sc.noise <= 0:
        return "no sensor noise"
    if not detector.settings.output_noise_std:
        return "the detector documents no output_noise_std"
    if sc.turbulence_rms > 0 or sc.actuator_lag > 0 or sc.actuator_error:
        return "turbulence or an actuator error the bound does not model"
    declared = np.asarray(model.measurement_delays, float)
    if not np.allclose(np.broadcast_to(np.asarray(sc.measurement_delay, float),
                                       declared.shape), declared):
        return "a latency other than the declared one"
    return None


def flight_nuisances(sc: Scenario, model: LinearModel) -> tuple:
    """The flat nuisances a flight's data hold besides any initial state: its sensor
    biases, when it has any."""
    return ("sensor_bias",) if np.any(sc.biases(model) != 0) else ()


def estimate_bounds(sc: Scenario, detector, isolation_time=None) -> dict:
    """The Cramér-Rao bound beside a flight's degree estimate (its efficiency): the
    bound of the scenario's first fault, any second one unknown too, with the detector's
    matched model and documented noise, from the first onset to the end (``bound``) and
    from the isolation to the end with the state there unknown (``bound_from_isolation``:
    the data the estimator has).  A flight with sensor biases has them unknown too.

    Parameters
    ----------
    sc : Scenario
    detector : Detector
    isolation_time : float, optional
        When the fault was isolated (s); None or nan: not isolated.

    Returns
    -------
    dict
        ``{"bound": float, "bound_from_isolation": float}``; nan where the flight has no
        fault or :func:`why_no_bound` says the bound does not describe its data, and the
        second nan where there was no
        isolation (or it came at or after the last sample); ``inf`` for a fault the data
        do not see.
    """
    model = detector.model
    sc.validate(model)  # refuses an onset outside the flight by name
    out = {"bound": np.nan, "bound_from_isolation": np.nan}
    end = flight_end(sc)
    if sc.fault_surface is None or sc.fault_degree <= 0 \
            or why_no_bound(sc, detector) is not None:
        return out
    std = _scenario_noise(sc, detector)
    _, U = scenario_inputs(sc, model)
    faults = [(sc.fault_surface, sc.fault_onset)] + [
        (surface, onset) for surface, degree, onset in sc.extra_faults if degree > 0]
    flat = flight_nuisances(sc, model)
    bound = lambda t0, nu: float(fault_degree_bound(model, U, sc.step_size, faults, std,
                                                    t_start=t0, nuisances=nu).std[0])
    out["bound"] = bound(min(o for _, o in faults), flat)
    if isolation_time is not None and np.isfinite(isolation_time) \
            and sc.fault_onset <= isolation_time < end:
        out["bound_from_isolation"] = bound(float(isolation_time), ("initial_state",) + flat)
    return out


def why_not_a_bound(value) -> str | None:
    """Why a Cramér-Rao bound on ``std(Ẑ)`` says nothing of the degree (None when it
    does, or for nan: no bound computed, which its caller knows the reason of): an
    infinite one, data that do not see the damage (no information left once the
    nuisances are fitted: :data:`_NULL_TOL`), or one above :data:`MEANINGFUL_BOUND`, for
    a degree in [0, 1]."""
    v = float(value)
    if np.isnan(v) or v <= MEANINGFUL_BOUND:
        return None
    if np.isinf(v):
        return ("not excited: nothing in these data shows the damage, or what does the "
                "unknown state explains as well")
    return (f"above {MEANINGFUL_BOUND:g} ({v:.3g}): the data hold nothing of a degree in "
            "[0, 1]")


def efficiency_columns(bounds: dict, reported_std) -> dict:
    """The columns beside a flight's estimate: ``fault_degree_bound`` and
    ``fault_degree_bound_from_isolation`` (:func:`estimate_bounds`), and
    ``fault_degree_std_over_bound``, the reported std over the latter (nan without
    either, or against an infinite bound)."""
    lim = bounds["bound_from_isolation"]
    ratio = float(reported_std) / lim if reported_std is not None and np.isfinite(lim) \
        else float("nan")
    return {"fault_degree_bound": bounds["bound"], "fault_degree_bound_from_isolation": lim,
            "fault_degree_std_over_bound": ratio}


def smallest_detectable_degree(sc: Scenario, detector, *, snr: float = 4.0,
                               within: float = 3.0, surfaces=None, nuisances=(),
                               model_uncertainty=0.0) -> DetectableDegree:
    """The smallest ``Z`` of each surface detectable at ``snr`` from the samples within
    ``within`` seconds of the scenario's onset: ``Z_min = snr`` × the bound of that
    surface damaged alone (the others known intact).

    Parameters
    ----------
    sc : Scenario
        Its commands, onset and noise (its own fault surface and degree do not matter).
    detector : Detector
    snr : float
        Required ratio of ``Z`` to the bound on ``std(Ẑ)`` (> 0).
    within : float
        Seconds of data after the onset (> 0, inside the flight).
    surfaces : sequence of str, optional
        Default every input of the model.
    nuisances, model_uncertainty
        As in :func:`fault_degree_bound`.

    Returns
    -------
    DetectableDegree
    """
    snr = _snr(snr)
    if isinstance(within, bool) or not isinstance(within, (int, float)) or not (
            np.isfinite(within) and within > 0):
        raise ScenarioError(f"within must be a positive number of seconds, got {within!r}")
    names = tuple(detector.model.input_names if surfaces is None else surfaces)
    bounds = [scenario_degree_bound(sc, detector, surfaces=(s,), t_start=sc.fault_onset,
                                    t_end=sc.fault_onset + within, nuisances=nuisances,
                                    model_uncertainty=model_uncertainty)
              for s in names]
    return DetectableDegree(names, snr, float(sc.fault_onset), float(within), tuple(nuisances),
                            _level(model_uncertainty),
                            np.array([snr * b.std[0] for b in bounds]))
