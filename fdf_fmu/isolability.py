"""Quantitative isolability of surface damage for one manoeuvre, from the exact Fisher
information of the damage degrees.

Plant, sampled exactly with a zero-order hold (:func:`~fdf_fmu.model.zoh`):
``x_{k+1} = Φ x_k + Γ u_k``, ``y_k = C x_k + D u_k + n_k``, ``n_k ~ N(0, R)`` white,
``R = diag(noise_std²)``.  Damage ``Z_i`` on surface ``i`` from sample ``k0`` replaces
``γ_i`` by ``(1 - Z_i) γ_i`` (and ``d_i`` by ``(1 - Z_i) d_i``), so ``y`` is *linear* in
``Z``: ``y_k = y_k(0) + Σ_i Z_i s_{i,k}`` with the output sensitivities

``s_{i,k} = C S_{i,k} - d_i u_{i,k}``, ``S_{i,k+1} = Φ S_{i,k} - γ_i u_{i,k}``, ``S_{i,k0} = 0``

(``s`` is zero before ``k0``).  The Fisher information of ``Z`` from ``y`` given ``u`` is
then exact, not a linearisation: ``F_ij = Σ_{k >= k0} s_{i,k}^T R^{-1} s_{j,k}``.

- **Detectability** of ``i`` against no fault: ``SNR_i = Z sqrt(F_ii)``, the Mahalanobis
  distance between the output signatures of ``Z_i = Z`` and of no damage.  The Cramér-Rao
  bound on the standard deviation of an unbiased estimate of ``Z_i`` (the others known
  zero) is ``1 / sqrt(F_ii)``.
- **Distinguishability** of ``i`` from ``j``: the smallest Mahalanobis distance between the
  signature of ``Z_i = Z`` and that of surface ``j`` at *any* degree ``Z_j``,
  ``d_ij² = min_{Z_j} ‖Z s_i - Z_j s_j‖²_{R^-1} = Z² (F_ii - F_ij² / F_jj)``.  For the
  linear Gaussian case this is twice the Kullback-Leibler divergence between the two
  hypotheses minimised over the alternative's parameter (Eriksson, Frisk & Krysander,
  Automatica 49(6), 2013).  It is not symmetric: ``d_ij`` asks whether fault ``i`` can be
  mistaken for some size of fault ``j``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ModelError
from .model import LinearModel, zoh

__all__ = ["isolability", "IsolabilityResult", "output_sensitivities", "format_isolability",
           "plot_isolability"]


@dataclass(frozen=True, eq=False)
class IsolabilityResult:
    """Result of :func:`isolability`.

    Attributes
    ----------
    surfaces : tuple of str
        The model's inputs (rows and columns in this order).
    Z : float
        Damage degree the distances are given for.
    h : float
    noise_std : ndarray, (m_y,)
        Sensor noise standard deviation per output (output units).
    onset_index : int
    n_samples : int
        Samples ``k >= onset_index`` that carry information.
    fisher : ndarray, (m_u, m_u)
        ``F``: the Fisher information of ``Z`` (per unit degree squared).
    snr : ndarray, (m_u,)
        ``Z sqrt(F_ii)``: detectability against no fault.
    crb_std : ndarray, (m_u,)
        ``1 / sqrt(F_ii)``: Cramér-Rao bound on std(Z_i) (inf if the surface never moves).
    distance : ndarray, (m_u, m_u)
        ``d_ij`` (row: true fault ``i``; column: the alternative ``j``); diagonal ``nan``.
    """

    surfaces: tuple
    Z: float
    h: float
    noise_std: np.ndarray
    onset_index: int
    n_samples: int
    fisher: np.ndarray
    snr: np.ndarray
    crb_std: np.ndarray
    distance: np.ndarray

    @property
    def matrix(self) -> np.ndarray:
        """``(m_u, 1 + m_u)``: column 0 against no fault (``snr``), then ``distance``."""
        return np.column_stack([self.snr, self.distance])

    @property
    def columns(self) -> tuple:
        return ("none", *self.surfaces)

    def to_dict(self) -> dict:
        clean = lambda M: [[None if not np.isfinite(x) else float(x) for x in r]  # noqa: E731
                           for r in np.atleast_2d(M)]
        return {"surfaces": list(self.surfaces), "columns": list(self.columns), "Z": self.Z,
                "h": self.h, "noise_std": self.noise_std.tolist(),
                "onset_index": self.onset_index, "n_samples": self.n_samples,
                "fisher": clean(self.fisher), "snr": self.snr.tolist(),
                "crb_std": clean(self.crb_std)[0], "matrix": clean(self.matrix)}


def output_sensitivities(model: LinearModel, U, h, onset_index=0) -> np.ndarray:
    """``s_{i,k} = ∂y_k/∂Z_i`` for every surface (module docstring).

    Parameters
    ----------
    model : LinearModel
    U : (N, m_u) array_like
        Surface commands per sample, in the inputs' units.
    h : float
        Sample time (s).
    onset_index : int
        First sample of the damage.

    Returns
    -------
    (N, m_y, m_u) ndarray
        Zero before ``onset_index``.
    """
    U = _inputs(model, U)
    N = U.shape[0]
    if not 0 <= onset_index < N:
        raise ModelError(f"onset_index {onset_index} is outside the {N} samples of U")
    Phi, Gam = zoh(model.A, model.B, h)
    S = np.zeros((model.n_states, model.n_inputs))
    out = np.zeros((N, model.n_outputs, model.n_inputs))
    for k in range(onset_index, N):
        out[k] = model.C @ S - model.D * U[k]
        # every surface at once: column i of S follows Φ S_i - γ_i u_i
        S = Phi @ S - Gam * U[k]
    return out


def _inputs(model, U):
    U = np.asarray(U, float)
    if U.ndim != 2 or U.shape[1] != model.n_inputs:
        raise ModelError(f"U must have shape (N, {model.n_inputs}) for model {model.name!r}, "
                         f"got {U.shape}")
    if not np.all(np.isfinite(U)):
        raise ModelError("U has a non-finite entry")
    return U


def _noise(model, noise_std):
    s = np.broadcast_to(np.asarray(noise_std, float), (model.n_outputs,)).copy()
    if not np.all(np.isfinite(s) & (s > 0)):
        raise ModelError(f"noise_std must be positive and finite for each of the "
                         f"{model.n_outputs} outputs, got {noise_std!r}")
    return s


def isolability(model: LinearModel, U, h, noise_std, *, Z=0.1,
                onset_index=0) -> IsolabilityResult:
    """How well each surface's damage can be told from no fault and from every other
    surface's, for the manoeuvre ``U`` and white sensor noise ``noise_std``.

    Parameters
    ----------
    model : LinearModel
    U : (N, m_u) array_like
        Surface commands per sample (inputs' units), held over each step.
    h : float
        Sample time (s).
    noise_std : float or (m_y,) array_like
        Standard deviation of the white noise on each output, per sample (output units).
    Z : float
        Damage degree the distances refer to.
    onset_index : int
        First sample of the damage; the data run to the end of ``U``.

    Returns
    -------
    IsolabilityResult
        Formulas in the module docstring.
    """
    if not (np.isfinite(Z) and 0 < Z <= 1):
        raise ModelError(f"the damage degree Z must be in (0, 1] (a fraction of the surface), "
                         f"got {Z!r}")
    std = _noise(model, noise_std)
    s = output_sensitivities(model, U, h, onset_index)
    w = s / std[None, :, None]  # whitened: R^{-1/2} s
    F = np.einsum("kyi,kyj->ij", w, w)
    d = np.diag(F).copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        crb = np.where(d > 0, 1.0 / np.sqrt(d), np.inf)
        resid = d[:, None] - np.where(d[None, :] > 0, F ** 2 / d[None, :], 0.0)
    # round-off can leave a tiny negative where two signatures are exactly parallel
    dist = Z * np.sqrt(np.maximum(resid, 0.0))
    np.fill_diagonal(dist, np.nan)
    return IsolabilityResult(tuple(model.input_names), float(Z), float(h), std, int(onset_index),
                             int(np.asarray(U).shape[0] - onset_index), F, Z * np.sqrt(d), crb,
                             dist)


def format_isolability(result: IsolabilityResult, width=10) -> str:
    """The matrix as a table: rows the true fault, columns no fault then each surface
    (Mahalanobis distances, ≈ standard deviations of the noise), and the CRB."""
    r = result
    short = [s[:width] for s in r.surfaces]
    head = f"{'true fault':<{width + 2}}" + "".join(f"{c[:width]:>{width + 1}}"
                                                    for c in ("none", *short))
    lines = [f"isolability at Z = {r.Z:g} ({r.n_samples} samples from index {r.onset_index}, "
             f"h = {r.h:g} s): distance in noise standard deviations", head + f"{'CRB std(Z)':>12}"]
    for i, name in enumerate(short):
        cells = "".join(f"{'-':>{width + 1}}" if not np.isfinite(x) else f"{x:>{width + 1}.3g}"
                        for x in r.matrix[i])
        lines.append(f"{name:<{width + 2}}{cells}{r.crb_std[i]:>12.3g}")
    return "\n".join(lines)


def plot_isolability(result: IsolabilityResult, path, *, title=None) -> Path:
    """Heat map of :attr:`IsolabilityResult.matrix` (log colour scale, values printed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    M = result.matrix
    fin = M[np.isfinite(M) & (M > 0)]
    lo, hi = (fin.min(), fin.max()) if fin.size else (1e-3, 1.0)
    fig, ax = plt.subplots(figsize=(1.3 * M.shape[1] + 2.5, 0.7 * M.shape[0] + 2.0))
    shown = np.where(np.isfinite(M) & (M > 0), M, np.nan)
    im = ax.imshow(shown, cmap="viridis", norm=LogNorm(vmin=lo, vmax=max(hi, lo * 1.01)))
    for (i, j), x in np.ndenumerate(M):
        txt = "–" if not np.isfinite(x) else f"{x:.3g}"
        bright = np.isfinite(x) and x > 0 and np.log(x / lo) > 0.6 * np.log(max(hi / lo, 1.0001))
        ax.text(j, i, txt, ha="center", va="center", fontsize=8,
                color="0.5" if not np.isfinite(x) else ("k" if bright else "w"))
    ax.set_xticks(range(M.shape[1]), result.columns, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(M.shape[0]), result.surfaces, fontsize=8)
    ax.set_xlabel("alternative hypothesis")
    ax.set_ylabel("true damaged surface")
    fig.colorbar(im, ax=ax, label="distance (noise standard deviations)")
    ax.set_title(title or f"isolability at Z = {result.Z:g}", fontsize=10)
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
