"""Figures of a flight (like the seed's Fig. 2), its animation, and the adaptive- versus
fixed-threshold comparison.  Matplotlib with the Agg backend: no display needed."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .flight import FlightResult  # noqa: E402

__all__ = ["plot_flight", "animate_flight", "plot_threshold_comparison"]

_LABEL = {"right_horizontal_tail": "right HT", "left_horizontal_tail": "left HT",
          "right_aileron": "right aileron", "left_aileron": "left aileron", "rudder": "rudder"}


def _label(name):
    return _LABEL.get(name, name)


def _axes(res: FlightResult):
    q = len(res.surface_names)
    fig, axes = plt.subplots(q + 2, 1, figsize=(9, 1.6 * (q + 2) + 0.6), sharex=True)
    return fig, axes


def _draw(res: FlightResult, axes, upto=None):
    sig, t = res.signals, res.t
    k = len(t) if upto is None else upto
    sc = res.scenario
    for i, name in enumerate(res.surface_names):
        ax = axes[i]
        ax.clear()
        ax.plot(t[:k], sig["residual_measure"][:k, i], lw=1.2, label="residual measure")
        ax.plot(t[:k], sig["threshold"][:k, i], "r--", lw=1, label="threshold")
        al = sig["alarm"][:k, i]
        if al.any():
            ax.fill_between(t[:k], 0, 1, where=al, color="orange", alpha=0.25,
                            transform=ax.get_xaxis_transform(), label="alarm")
        ax.set_ylabel(_label(name), fontsize=8)
        ax.tick_params(labelsize=7)
        if sc.fault_surface == name:
            ax.set_title(f"damaged: {_label(name)}, Z = {sc.fault_degree:g} from t = "
                         f"{sc.fault_onset:g} s", fontsize=8, loc="left")
    axes[0].legend(fontsize=7, loc="upper left", ncol=3)
    ax = axes[-2]
    ax.clear()
    ax.step(t[:k], sig["isolated_surface"][:k], where="post", color="k")
    ax.set_yticks(range(len(res.surface_names) + 1))
    ax.set_yticklabels(["none"] + [_label(s) for s in res.surface_names], fontsize=7)
    ax.set_ylabel("isolated", fontsize=8)
    ax = axes[-1]
    ax.clear()
    iso = sig["isolated_surface"][:k]
    rows = np.arange(k)
    col = np.maximum(iso - 1, 0)
    z = np.where(iso > 0, sig["fault_degree"][rows, col], np.nan)
    zp = np.where(iso > 0, sig["fault_degree_paper"][rows, col], np.nan)
    ax.plot(t[:k], z, label="Z estimate (corrected)")
    ax.plot(t[:k], zp, ":", label="Z, paper eq. 20")
    if sc.fault_surface:
        ax.axhline(sc.fault_degree, color="g", lw=0.8, label="true Z")
    ax.set_ylim(-0.1, 1.1)
    ax.set_ylabel("degree", fontsize=8)
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, loc="upper left", ncol=3)
    ax.set_xlim(t[0], t[-1])


def plot_flight(res: FlightResult, path) -> Path:
    """Residual measures against thresholds per surface, alarms, isolated surface and the
    degree estimates (corrected and the paper's eq. 20) against the true value."""
    fig, axes = _axes(res)
    _draw(res, axes)
    fig.suptitle(f"fdf-fmu: scenario '{res.scenario.name}' ({res.scenario.manoeuvre}, "
                 f"amplitude {res.scenario.amplitude:g})", fontsize=10)
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def animate_flight(res: FlightResult, path, frames: int = 60, fps: int = 10) -> Path:
    """GIF animation of :func:`plot_flight` (the seed shows its result as an animation)."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    fig, axes = _axes(res)
    ks = np.linspace(2, len(res.t), frames).astype(int)
    anim = FuncAnimation(fig, lambda k: _draw(res, axes, int(k)), frames=ks)
    p = Path(path)
    anim.save(p, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return p


def plot_threshold_comparison(adaptive: FlightResult, fixed: FlightResult, path,
                              title="") -> Path:
    """Same flight, adaptive vs fixed threshold: per surface, measure and both thresholds."""
    q = len(adaptive.surface_names)
    fig, axes = plt.subplots(q, 1, figsize=(9, 1.5 * q + 1), sharex=True)
    t = adaptive.t
    for i, name in enumerate(adaptive.surface_names):
        ax = axes[i]
        ax.plot(t, adaptive.signals["residual_measure"][:, i], lw=1.1, label="residual measure")
        ax.plot(t, adaptive.signals["threshold"][:, i], "g--", lw=1, label="adaptive threshold")
        ax.plot(t, fixed.signals["threshold"][:, i], "r:", lw=1.2, label="fixed threshold")
        fa = fixed.signals["alarm"][:, i]
        if fa.any():
            ax.fill_between(t, 0, 1, where=fa, color="red", alpha=0.15,
                            transform=ax.get_xaxis_transform(), label="fixed-threshold alarm")
        ax.set_ylabel(_label(name), fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, ncol=4, loc="upper left")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or "adaptive vs fixed threshold", fontsize=10)
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
