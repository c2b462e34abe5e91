"""Checks of a linear model with numbers, and what each finding means for fault
detection and isolation (FDI) of surface damage.

:func:`check_model` reports:

- **B**: rank and singular values.  Damage of surface ``i`` enters along ``b_i`` (seed
  eq. 17), so a rank-deficient ``B`` means some surface acts as a combination of others
  and cannot be isolated from them; a small ``σ_min/σ_max`` means a filter holding all
  surfaces is ill-conditioned.
- **Output directions**: the cosine of every pair of ``C b_i`` and of every pair of first
  non-zero Markov parameters ``C A^(v_i - 1) b_i`` (``v_i`` the detection order), the
  directions a Beard-Jones filter gives each fault's residual.
- **Observability**: rank of ``[C; C Â; …; C Â^(n-1)]`` with ``Â = A / ‖A‖`` (scale-free:
  the conditioning of the raw matrix depends on the time unit) and its condition number;
  the unobservable modes themselves by the PBH test (``[A - λI; C]`` loses rank), named by
  their states.  An unobservable mode is an **error**: it is an eigenvalue of ``A - L C``
  for every gain ``L`` and an invariant zero of every ``(C, A, F̂_i)``, and the Beard-Jones
  design (:func:`fdf_fmu.design.design_filter`) assigns all ``n`` eigenvalues, so no filter
  of the model can be designed (``design`` and ``calibrate`` refuse it).
- **Stability**: the eigenvalues of ``A``; unstable (with the time to double, and what
  that does to the manoeuvres generated from the model) and marginal ones.
- **Outputs and units**: an output whose rows of ``C`` and ``D`` are zero (it measures
  nothing); an output reading one state whose angle or rate unit disagrees with the
  state's (``C = 1`` from ``deg/s`` to ``rad/s``); a unit that looks like a typo of one
  with defaults (``dge/s``), with a "did you mean".

:func:`check_time_scales` refuses (:class:`ModelError`) a model with a mode faster than a
step can follow, naming the entry of ``A`` that makes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .analysis import detection_order
from .errors import DesignError, ModelError
from .model import DEFAULT_RANGES, LinearModel, default_sensor_bias_bound, unit_suggestion

__all__ = ["check_model", "ModelReport", "Finding", "format_model_report",
           "check_time_scales", "unobservable_modes",
           "B_RATIO_WARN", "COLLINEAR_WARN", "OBSERVABILITY_COND_WARN", "PBH_RTOL"]

#: σ_min(B)/σ_max(B) below this is reported as nearly rank deficient.
B_RATIO_WARN = 1e-3
#: |cos| between two surfaces' output directions at or above this is reported.
COLLINEAR_WARN = 0.99
#: Condition number of the scale-free observability matrix above this is reported.
OBSERVABILITY_COND_WARN = 1e8
#: A mode ``λ`` is unobservable when ``σ_min([A - λI; C])`` is below this times
#: ``max(|λ|, ‖C‖, 1)`` (and above the round-off of ``λ`` itself, ``1e3 ε ‖A‖``).
PBH_RTOL = 1e-9


@dataclass(frozen=True)
class Finding:
    """One warning (or note): ``code`` names the check, ``message`` gives the number and
    what it means for detection and isolation."""

    code: str
    severity: str  # "error" (no filter can be designed), "warning" or "note"
    message: str


@dataclass(frozen=True, eq=False)
class ModelReport:
    """Result of :func:`check_model`.

    Attributes
    ----------
    model_name : str
    input_names : tuple of str
    rank_B : int
    singular_values_B : ndarray
    B_ratio : float
        ``σ_min(B) / σ_max(B)`` (0 when rank deficient).
    detection_orders : tuple
        ``v_i`` per input (``None``: undetectable).
    CB_cosines : ndarray, (m_u, m_u)
        ``|cos|`` between the columns of ``C B`` (``nan`` where a column is zero).
    markov_cosines : ndarray, (m_u, m_u)
        ``|cos|`` between the first non-zero Markov parameters ``C A^(v_i - 1) b_i``.
    observability_rank : int
    observability_singular_values : ndarray
    observability_condition : float
    unobservable_modes : ndarray
        Eigenvalues of ``A`` whose modes the outputs never see (PBH test), one of a pair.
    eigenvalues : ndarray
    unstable : ndarray
        Eigenvalues with ``Re λ > tol``.
    marginal : ndarray
        Eigenvalues with ``|Re λ| <= tol`` (``tol = 1e-9 max(1, ‖A‖)``).
    findings : tuple of Finding
    """

    model_name: str
    input_names: tuple
    rank_B: int
    singular_values_B: np.ndarray
    B_ratio: float
    detection_orders: tuple
    CB_cosines: np.ndarray
    markov_cosines: np.ndarray
    observability_rank: int
    observability_singular_values: np.ndarray
    observability_condition: float
    unobservable_modes: np.ndarray
    eigenvalues: np.ndarray
    unstable: np.ndarray
    marginal: np.ndarray
    findings: tuple

    @property
    def warnings(self) -> tuple:
        return tuple(f for f in self.findings if f.severity == "warning")

    @property
    def errors(self) -> tuple:
        """Findings that make every filter design of the model fail."""
        return tuple(f for f in self.findings if f.severity == "error")

    def to_dict(self) -> dict:
        cz = lambda z: [[float(x.real), float(x.imag)] for x in np.asarray(z, complex)]  # noqa: E731
        nan = lambda M: [[None if not np.isfinite(x) else float(x) for x in r] for r in M]  # noqa: E731
        return {"model": self.model_name, "inputs": list(self.input_names),
                "rank_B": self.rank_B, "singular_values_B": self.singular_values_B.tolist(),
                "B_ratio": self.B_ratio, "detection_orders": list(self.detection_orders),
                "CB_cosines": nan(self.CB_cosines), "markov_cosines": nan(self.markov_cosines),
                "observability_rank": self.observability_rank,
                "observability_singular_values": self.observability_singular_values.tolist(),
                "observability_condition": self.observability_condition,
                "unobservable_modes": cz(self.unobservable_modes),
                "eigenvalues": cz(self.eigenvalues), "unstable": cz(self.unstable),
                "marginal": cz(self.marginal),
                "findings": [{"code": f.code, "severity": f.severity, "message": f.message}
                             for f in self.findings]}


def _abs_cosines(D):
    n = np.linalg.norm(D, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        Dn = np.where(n > 0, D / np.where(n > 0, n, 1.0), np.nan)
    return np.abs(Dn.T @ Dn)


def _markov(A, C, B):
    orders, cols = [], []
    for i in range(B.shape[1]):
        try:
            v = detection_order(A, C, B[:, i])
        except DesignError:
            orders.append(None)
            cols.append(np.zeros(C.shape[0]))
            continue
        orders.append(v)
        cols.append(C @ np.linalg.matrix_power(A, v - 1) @ B[:, i])
    return tuple(orders), np.column_stack(cols)


def _observability(A, C):
    n = A.shape[0]
    Ah = A / max(np.linalg.norm(A, 2), 1e-300)
    blocks, M = [], C.copy()
    for _ in range(n):
        blocks.append(M)
        M = M @ Ah
    s = np.linalg.svd(np.vstack(blocks), compute_uv=False)
    rank = int(np.sum(s > 1e-10 * s[0])) if s[0] > 0 else 0
    cond = float(s[0] / s[n - 1]) if rank == n else float("inf")
    return rank, s, cond


def unobservable_modes(A, C, *, rtol=PBH_RTOL):
    """The modes of ``A`` the outputs ``y = C x`` never see, by the PBH test: per
    eigenvalue ``λ`` (one of a conjugate pair), ``[A - λI; C]`` without full column rank.

    Returns
    -------
    list of (complex, ndarray)
        ``(λ, v)``: the eigenvalue and its unit mode shape (``A v = λ v``, ``C v ≈ 0``).
    """
    A, C = np.asarray(A, float), np.asarray(C, float)
    n = A.shape[0]
    floor = 1e3 * np.finfo(float).eps * np.linalg.norm(A, 2)
    out = []
    for lam in np.linalg.eigvals(A):
        if lam.imag < 0 or any(abs(lam - mu) <= max(floor, 1e-9 * abs(lam)) for mu, _ in out):
            continue
        _, s, Vh = np.linalg.svd(np.vstack([A - lam * np.eye(n), C.astype(complex)]))
        if s[-1] <= max(rtol * max(abs(lam), np.linalg.norm(C, 2), 1.0), floor):
            out.append((complex(lam), Vh[-1].conj()))
    return out


def _mode_states(v, names) -> str:
    """The states a mode shape mostly moves (at least 30 % of its largest entry)."""
    a = np.abs(v)
    return ", ".join(nm for nm, x in zip(names, a) if x >= 0.3 * a.max())


def check_model(model: LinearModel, *, collinear_cos=COLLINEAR_WARN, b_ratio=B_RATIO_WARN,
                observability_cond=OBSERVABILITY_COND_WARN) -> ModelReport:
    """Check ``model`` for what limits detection and isolation of surface damage.

    Parameters
    ----------
    model : LinearModel
    collinear_cos : float
        Report surface pairs whose output directions have ``|cos|`` at or above this.
    b_ratio : float
        Report ``B`` as nearly rank deficient below this ``σ_min/σ_max``.
    observability_cond : float
        Report poor observability above this condition number.

    Returns
    -------
    ModelReport
        Numbers and :class:`Finding` s; nothing is raised for a bad model.
    """
    A, B, C = model.A, model.B, model.C
    names = tuple(model.input_names)
    sB = np.linalg.svd(B, compute_uv=False)
    tolB = max(B.shape) * np.finfo(float).eps * (sB[0] if sB.size else 0.0)
    rank_B = int(np.sum(sB > tolB))
    ratio = float(sB[-1] / sB[0]) if rank_B == min(B.shape) and sB[0] > 0 else 0.0
    orders, markov = _markov(A, C, B)
    cb_cos, mk_cos = _abs_cosines(C @ B), _abs_cosines(markov)
    obs_rank, obs_s, obs_cond = _observability(A, C)
    # the modes themselves where the rank says some are hidden (a barely observable one,
    # full rank, is the conditioning's concern)
    hidden = unobservable_modes(A, C) if obs_rank < model.n_states else []
    eig = np.linalg.eigvals(A)
    tol = 1e-9 * max(1.0, np.linalg.norm(A, 2))
    unstable, marginal = eig[eig.real > tol], eig[np.abs(eig.real) <= tol]
    findings = (_b_findings(rank_B, sB, ratio, b_ratio, names)
                + _direction_findings(orders, C @ B, mk_cos, collinear_cos, names)
                + _observability_findings(obs_rank, obs_cond, model.n_states, observability_cond,
                                          hidden, model.state_names)
                + _stability_findings(unstable, marginal)
                + _output_findings(model) + _unit_findings(model))
    modes = np.array([lam for lam, _ in hidden], complex)
    return ModelReport(model.name, names, rank_B, sB, ratio, orders, cb_cos, mk_cos, obs_rank,
                       obs_s, obs_cond, modes, eig, unstable, marginal, tuple(findings))


def _b_findings(rank, s, ratio, limit, names):
    m = len(names)
    if rank < m:
        return [Finding("B_rank", "warning",
                        f"rank(B) = {rank} < {m} surfaces (singular values {_g(s)}): some "
                        "surface acts as a combination of others, so damage on it cannot be "
                        "isolated from damage on those (nor its degree estimated separately); "
                        "monitor fewer surfaces or group them")]
    if ratio < limit:
        return [Finding("B_conditioning", "warning",
                        f"σ_min(B)/σ_max(B) = {ratio:.2e} < {limit:g} (σ_min = {s[-1]:.3g}): B is "
                        "nearly rank deficient; one filter for all surfaces would be ill-"
                        "conditioned (tiny separability margin, large noise gain): split the "
                        "surfaces over several filters (fdf_fmu.autobank.choose_bank)")]
    return []


def _direction_findings(orders, CB, cos, limit, names):
    out = []
    for i, v in enumerate(orders):
        if v is None:
            out.append(Finding("undetectable", "warning",
                               f"{names[i]}: C A^k b = 0 for every k: its damage never reaches "
                               "the measured outputs and cannot be detected; measure another "
                               "state or drop it"))
        elif v > 1:
            out.append(Finding("detection_order", "note",
                               f"{names[i]}: C b = 0 (‖C b‖ = {np.linalg.norm(CB[:, i]):.1e}), "
                               f"detection order {v}: its residual appears through "
                               f"C A^{v - 1} b, {v - 1} integration(s) late, and it uses {v} "
                               "eigenvalues of a filter"))
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            c = cos[i, j]
            if np.isfinite(c) and c >= limit:
                ang = np.degrees(np.arccos(min(c, 1.0)))
                out.append(Finding("collinear", "warning",
                                   f"{names[i]} and {names[j]}: output directions nearly "
                                   f"collinear (|cos| = {c:.4f}, {ang:.2f}° apart): one filter "
                                   "can separate them only with a tiny margin, and their "
                                   "residuals look alike in any bank; isolating them rests on "
                                   "their different time histories"))
    return out


def _observability_findings(rank, cond, n, limit, hidden, state_names):
    if hidden:
        pair = lambda z: f"{z.real:.4g}±{z.imag:.4g}j" if z.imag else f"{z.real:.4g}"  # noqa: E731
        modes = ", ".join(f"λ = {pair(lam)} (moving {_mode_states(v, state_names)})"
                          for lam, v in hidden)
        return [Finding("unobservable", "error",
                        f"observability rank {rank} < n = {n}: mode(s) {modes} never reach "
                        "the outputs (C v = 0 for the mode shape v). No filter gain L moves "
                        "them (they stay eigenvalues of A - L C, invariant zeros of every "
                        "(C, A, F̂_i)), and the Beard-Jones design assigns all n eigenvalues, "
                        "so no detection filter of this model can be designed: design and "
                        "calibrate refuse it. Measure one of those states, or remove the "
                        "states the outputs never see from the model; damage exciting only "
                        "them cannot be detected anyway")]
    if rank < n:
        return [Finding("unobservable", "warning",
                        f"observability rank {rank} < n = {n}: {n - rank} mode(s) are invisible "
                        "in the outputs; no filter gain moves them, so they must be stable, and "
                        "damage exciting only them cannot be detected")]
    if cond > limit:
        return [Finding("observability_conditioning", "warning",
                        f"scale-free observability matrix has cond = {cond:.2e} > {limit:g}: "
                        "some state combination is barely visible; filter gains to place "
                        "eigenvalues there are large and amplify noise")]
    return []


def _stability_findings(unstable, marginal):
    out = []
    if unstable.size:
        fast = float(np.max(unstable.real))
        out.append(Finding("unstable", "warning",
                           f"unstable eigenvalue(s) {_g(unstable)}: the linear model diverges "
                           f"(the fastest mode doubles every {math.log(2) / fast:.3g} s); the "
                           "filter can still be stable, but a flight leaves the linear region "
                           "quickly, so manoeuvres must be short and model error grows. The "
                           "manoeuvres generated from the model (doublet, 3211, schroeder) are "
                           "scaled to keep the linear states inside the envelope to the end of "
                           f"the flight, which this mode grows by e^({fast:.3g} T) (x"
                           f"{_growth(fast * 10)} over 10 s): they come out small, and so do "
                           "the SNRs calibrate and analyse find with them; use shorter flights, "
                           "or a model with the flight-control loop closed"))
    if marginal.size:
        out.append(Finding("marginal", "warning",
                           f"marginal eigenvalue(s) {_g(marginal)} (|Re λ| ≈ 0): an integrator "
                           "(e.g. a heading or bank angle) whose drift the filter must observe; "
                           "a constant bias there never decays"))
    return out


def _growth(x) -> str:
    return f"{math.exp(x):.2g}" if x < 700 else f"e^{x:.0f}"


#: The angle and rate units with defaults, in rad and rad/s.
_IN_RAD = {"rad": ("an angle", 1.0), "deg": ("an angle", math.pi / 180),
           "rad/s": ("a rate", 1.0), "deg/s": ("a rate", math.pi / 180)}


def _output_findings(model) -> list:
    """Outputs that measure nothing, and outputs reading one state whose angle or rate
    unit the ``C`` entry does not convert."""
    out = []
    for k, y in enumerate(model.outputs):
        c, d = model.C[k], model.D[k]
        if not np.any(c) and not np.any(d):
            out.append(Finding("dead_output", "warning",
                               f"output {y.name}: its rows of C and D are zero: it measures "
                               "nothing but its sensor noise, so it adds nothing to detection "
                               "and isolation; fill in its row or drop the output"))
            continue
        nz = np.flatnonzero(c)
        if nz.size == 1 and not np.any(d):
            x = model.states[nz[0]]
            text = _unit_mismatch(y, x, float(c[nz[0]]))
            if text:
                out.append(Finding("unit_mismatch", "warning", text))
    return out


def _unit_mismatch(y, x, c) -> str:
    """Why ``y = c x`` contradicts the units of ``y`` and ``x`` ("" when it does not)."""
    if y.unit not in _IN_RAD or x.unit not in _IN_RAD:
        return ""
    (ky, ry), (kx, rx) = _IN_RAD[y.unit], _IN_RAD[x.unit]
    head = f"output {y.name} ({y.unit}) reads state {x.name} ({x.unit}) alone, C = {c:.6g}"
    if ky != kx:
        return (f"{head}: {ky} cannot be a multiple of {kx}; one of the two units is wrong")
    f = rx / ry  # 1 state unit in output units
    if math.isclose(abs(c), f, rel_tol=1e-3):
        return ""
    if f == 1.0 and not any(math.isclose(abs(c), v, rel_tol=1e-3)
                            for v in (180 / math.pi, math.pi / 180)):
        return ""  # the same unit and a gain: a scaled sensor
    lo, hi = DEFAULT_RANGES[y.unit]
    return (f"{head}, but 1 {x.unit} is {f:.6g} {y.unit}: one of the units is wrong, or C "
            f"should be {f:.6g}; as written {y.name} carries {x.unit} numbers under a "
            f"{y.unit} label, so its default range ({lo:g} to {hi:g}), sensor-bias bound "
            f"({default_sensor_bias_bound(y.unit):.4g}) and documented noise are a "
            f"{y.unit} signal's, {max(abs(c) / f, f / abs(c)):.3g} times off")


def _unit_findings(model) -> list:
    """Units that look like typos of a unit with defaults."""
    out = []
    for what, signals in (("state", model.states), ("input", model.inputs),
                          ("output", model.outputs)):
        for s in signals:
            hint = unit_suggestion(s.unit)
            if hint:
                out.append(Finding("unit", "warning",
                                   f"{what} {s.name}: unit {s.unit!r} has no defaults"
                                   f"{hint} As written it gets the fallback range (-1e6 to "
                                   "1e6), no sensor-bias bound and no documented noise"))
    return out


def check_time_scales(model, h: float) -> None:
    """Refuse a model with a mode the step ``h`` cannot follow: an oscillation with fewer
    than two samples a period (``h |Im λ| > π``, as a recording's step is refused) or an
    unstable mode that more than doubles between two samples (``h Re λ > ln 2``); a fast
    stable real mode is fine (the hold is exact).  Such modes come from an entry of ``A``
    no aircraft has (a slip of the exponent or the unit): the message names the entry that
    makes the mode, from the eigenvalue's sensitivities ``|A_ij w_i v_j / (w^T v)|``.

    Raises
    ------
    ModelError
    """
    air = model.aircraft_model()
    A = air.A
    if not A.size:
        return
    lam, W, V = scipy.linalg.eig(A, left=True, right=True)
    over = np.maximum(h * np.abs(lam.imag) / math.pi, h * lam.real / math.log(2))
    k = int(np.argmax(over))
    if over[k] <= 1:
        return
    z = lam[k]
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.abs(A * np.outer(W[:, k].conj(), V[:, k]) / (W[:, k].conj() @ V[:, k]))
    if not np.all(np.isfinite(share)):  # a defective eigenvalue: the largest entry
        share = np.abs(A)
    i, j = np.unravel_index(int(np.argmax(share)), A.shape)
    names = air.state_names
    why = (f"doubles every {math.log(2) / z.real:.3g} s" if h * z.real > math.log(2) else
           f"oscillates at {abs(z.imag):.4g} rad/s, {2 * math.pi / abs(z.imag):.3g} s a period")
    raise ModelError(f"{air.source}: A[{i}][{j}] = {A[i, j]:.6g} (d{names[i]}/dt per "
                     f"{names[j]}) makes a mode λ = {_g(z)[1:-1]} 1/s that {why}: faster than "
                     f"the step h = {h:g} s can follow (an oscillation needs two samples a "
                     "period, h |Im λ| <= π; an unstable mode may at most double per step, "
                     f"h Re λ <= ln 2; here {over[k]:.3g} times over). No aircraft mode is "
                     "that fast: check that entry's value and units, or give a smaller step")


def _g(z):
    z = np.atleast_1d(z)
    if np.iscomplexobj(z) and np.any(np.abs(np.imag(z)) > 0):
        return "{" + ", ".join(f"{x.real:.4g}{x.imag:+.4g}j" if x.imag else f"{x.real:.4g}"
                               for x in z) + "}"
    return "{" + ", ".join(f"{float(np.real(x)):.4g}" for x in z) + "}"


def format_model_report(report: ModelReport) -> str:
    """The report as text: the numbers, then every finding."""
    r = report
    lines = [f"model {r.model_name}: {len(r.input_names)} surfaces, {r.eigenvalues.size} states",
             f"  B: rank {r.rank_B}, singular values {_g(r.singular_values_B)}, "
             f"σ_min/σ_max = {r.B_ratio:.3g}",
             "  detection orders: " + ", ".join(f"{n} {v if v else '-'}"
                                                for n, v in zip(r.input_names, r.detection_orders)),
             f"  observability: rank {r.observability_rank} of {r.eigenvalues.size}, cond "
             f"{r.observability_condition:.3g} (scale-free)",
             f"  eigenvalues of A: {_g(r.eigenvalues)}",
             "  largest |cos| between output directions:"]
    q = len(r.input_names)
    pairs = sorted(((r.markov_cosines[i, j], i, j) for i in range(q) for j in range(i + 1, q)
                    if np.isfinite(r.markov_cosines[i, j])), reverse=True)
    for c, i, j in pairs[:5]:
        lines.append(f"    {r.input_names[i]} / {r.input_names[j]}: {c:.4f}")
    lines += [f"  {f.severity}: {f.message}" for f in r.findings] or ["  no warnings"]
    return "\n".join(lines)
