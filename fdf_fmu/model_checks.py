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
  the conditioning of the raw matrix depends on the time unit) and its condition number.
- **Stability**: the eigenvalues of ``A``; unstable and marginal ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .analysis import detection_order
from .errors import DesignError
from .model import LinearModel

__all__ = ["check_model", "ModelReport", "Finding", "format_model_report",
           "B_RATIO_WARN", "COLLINEAR_WARN", "OBSERVABILITY_COND_WARN"]

#: σ_min(B)/σ_max(B) below this is reported as nearly rank deficient.
B_RATIO_WARN = 1e-3
#: |cos| between two surfaces' output directions at or above this is reported.
COLLINEAR_WARN = 0.99
#: Condition number of the scale-free observability matrix above this is reported.
OBSERVABILITY_COND_WARN = 1e8


@dataclass(frozen=True)
class Finding:
    """One warning (or note): ``code`` names the check, ``message`` gives the number and
    what it means for detection and isolation."""

    code: str
    severity: str  # "warning" or "note"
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
    eigenvalues: np.ndarray
    unstable: np.ndarray
    marginal: np.ndarray
    findings: tuple

    @property
    def warnings(self) -> tuple:
        return tuple(f for f in self.findings if f.severity == "warning")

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
    eig = np.linalg.eigvals(A)
    tol = 1e-9 * max(1.0, np.linalg.norm(A, 2))
    unstable, marginal = eig[eig.real > tol], eig[np.abs(eig.real) <= tol]
    findings = (_b_findings(rank_B, sB, ratio, b_ratio, names)
                + _direction_findings(orders, C @ B, mk_cos, collinear_cos, names)
                + _observability_findings(obs_rank, obs_cond, model.n_states, observability_cond)
                + _stability_findings(unstable, marginal))
    return ModelReport(model.name, names, rank_B, sB, ratio, orders, cb_cos, mk_cos, obs_rank,
                       obs_s, obs_cond, eig, unstable, marginal, tuple(findings))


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


def _observability_findings(rank, cond, n, limit):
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
        out.append(Finding("unstable", "warning",
                           f"unstable eigenvalue(s) {_g(unstable)}: the linear model diverges; "
                           "the filter can still be stable, but a flight leaves the linear "
                           "region quickly, so manoeuvres must be short and model error grows"))
    if marginal.size:
        out.append(Finding("marginal", "warning",
                           f"marginal eigenvalue(s) {_g(marginal)} (|Re λ| ≈ 0): an integrator "
                           "(e.g. a heading or bank angle) whose drift the filter must observe; "
                           "a constant bias there never decays"))
    return out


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
             f"  observability: rank {r.observability_rank}, cond {r.observability_condition:.3g}"
             " (scale-free)",
             f"  eigenvalues of A: {_g(r.eigenvalues)}",
             "  largest |cos| between output directions:"]
    q = len(r.input_names)
    pairs = sorted(((r.markov_cosines[i, j], i, j) for i in range(q) for j in range(i + 1, q)
                    if np.isfinite(r.markov_cosines[i, j])), reverse=True)
    for c, i, j in pairs[:5]:
        lines.append(f"    {r.input_names[i]} / {r.input_names[j]}: {c:.4f}")
    lines += [f"  {f.severity}: {f.message}" for f in r.findings] or ["  no warnings"]
    return "\n".join(lines)
