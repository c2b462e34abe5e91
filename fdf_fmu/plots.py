"""Figures of a flight (like the seed's Fig. 2), its animation, and the adaptive- versus
fixed-threshold comparison.  Matplotlib with the Agg backend: no display needed."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from .flight import FlightResult  # noqa: E402

__all__ = ["plot_flight", "animate_flight", "plot_threshold_comparison", "flight_figure",
           "threshold_comparison_figure", "comparison_title", "frame_title"]

_LABEL = {"right_horizontal_tail": "right HT", "left_horizontal_tail": "left HT",
          "right_aileron": "right aileron", "left_aileron": "left aileron", "rudder": "rudder"}


def _label(name):
    return _LABEL.get(name, name)


_RESIDUAL_UNITS = "residual measure\n(output units)"
_ALARM = dict(color="orange", alpha=0.25)
_FIXED_ALARM = dict(color="red", alpha=0.15)


def _axes(res: FlightResult):
    q = len(res.surface_names)
    fig, axes = plt.subplots(q + 2, 1, figsize=(9, 1.6 * (q + 2) + 0.8), sharex=True)
    return fig, axes


def _residual_axis(ax, res, i, name, k):
    sig, t, sc = res.signals, res.t, res.scenario
    ax.clear()
    ax.plot(t[:k], sig["residual_measure"][:k, i], color="C0", lw=1.2, label="residual measure")
    ax.plot(t[:k], sig["threshold"][:k, i], "r--", lw=1, label="adaptive threshold")
    al = sig["alarm"][:k, i]
    if al.any():
        ax.fill_between(t[:k], 0, 1, where=al, transform=ax.get_xaxis_transform(), **_ALARM)
    # the measure mixes the outputs' units (rad, rad/s, …): it has no single unit
    ax.set_ylabel(f"{_label(name)}:\n{_RESIDUAL_UNITS}", fontsize=7)
    ax.tick_params(labelsize=7)
    if sc.fault_surface == name:
        ax.set_title(f"damaged: {_label(name)}, Z = {sc.fault_degree:g} from t = "
                     f"{sc.fault_onset:g} s", fontsize=8, loc="left")


def _degree_axis(ax, res, k):
    sig, t, sc = res.signals, res.t, res.scenario
    ax.clear()
    iso = sig["isolated_surface"][:k]
    rows = np.arange(k)
    col = np.maximum(iso - 1, 0)
    z = np.where(iso > 0, sig["fault_degree"][rows, col], np.nan)
    zp = np.where(iso > 0, sig["fault_degree_paper"][rows, col], np.nan)
    if sc.fault_surface:
        # the truth underneath, dashed, so that the estimate converging onto it stays visible
        ax.axhline(sc.fault_degree, color="0.35", ls="--", lw=1.4, zorder=1, label="true Z")
    ax.plot(t[:k], zp, ":", color="C2", lw=1.2, zorder=2, label="Z, paper eq. 20")
    ax.plot(t[:k], z, color="C3", lw=1.3, marker="o", ms=3, markevery=max(1, k // 25),
            zorder=3, label="Z estimate (corrected)")
    ax.set_ylim(-0.1, 1.1)
    ax.set_ylabel("degree Z", fontsize=8)
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, loc="upper left", ncol=3)
    ax.set_xlim(t[0], t[-1])


def _draw(res: FlightResult, axes, upto=None):
    sig, t = res.signals, res.t
    k = len(t) if upto is None else upto
    for i, name in enumerate(res.surface_names):
        _residual_axis(axes[i], res, i, name, k)
    handles, _ = axes[0].get_legend_handles_labels()
    handles.append(Patch(label="alarm", **_ALARM))
    # above the first axis, clear of the curves
    axes[0].legend(handles=handles, fontsize=7, loc="lower right", bbox_to_anchor=(1.0, 1.0),
                   ncol=3, frameon=False, borderaxespad=0.1)
    ax = axes[-2]
    ax.clear()
    ax.step(t[:k], sig["isolated_surface"][:k], where="post", color="k")
    ax.set_yticks(range(len(res.surface_names) + 1))
    ax.set_yticklabels(["none"] + [_label(s) for s in res.surface_names], fontsize=7)
    ax.set_ylabel("isolated", fontsize=8)
    _degree_axis(axes[-1], res, k)


def _flight_title(res: FlightResult) -> str:
    return (f"fdf-fmu: scenario '{res.scenario.name}' ({res.scenario.manoeuvre}, "
            f"amplitude {res.scenario.amplitude:g})")


def flight_figure(res: FlightResult):
    """The figure of :func:`plot_flight` (open; the caller closes it)."""
    fig, axes = _axes(res)
    _draw(res, axes)
    fig.suptitle(_flight_title(res), fontsize=10)
    fig.tight_layout()
    return fig


def plot_flight(res: FlightResult, path) -> Path:
    """Residual measures against thresholds per surface, alarms, isolated surface and the
    degree estimates (corrected and the paper's eq. 20) against the true value."""
    fig = flight_figure(res)
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def frame_title(res: FlightResult, k: int) -> str:
    """Title of the animation frame showing the first ``k`` samples: the scenario and
    the time of the last one."""
    return f"{_flight_title(res)}: t = {res.t[k - 1]:.2f} s"


def animate_flight(res: FlightResult, path, frames: int = 60, fps: int = 10) -> Path:
    """GIF animation of :func:`plot_flight` (the seed shows its result as an animation);
    every frame's title gives its time."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    fig, axes = _axes(res)
    ks = np.linspace(2, len(res.t), frames).astype(int)
    title = fig.suptitle("", fontsize=10)

    def frame(k):
        _draw(res, axes, int(k))
        title.set_text(frame_title(res, int(k)))

    frame(ks[0])
    fig.tight_layout()
    anim = FuncAnimation(fig, frame, frames=ks)
    p = Path(path)
    anim.save(p, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return p


def _verdict(name, res: FlightResult) -> str:
    """The seed threshold's verdict (the comparison is of thresholds, not diagnoses)."""
    s = res.summary
    if not s.get("seed_false_alarm"):
        return f"{name}: no false alarm"
    t = s.get("seed_first_false_alarm_time")
    return f"{name}: false alarm" + ("" if t is None else f" at t = {t:.2f} s")


def comparison_title(adaptive: FlightResult, fixed: FlightResult) -> str:
    """``"adaptive: no false alarm / fixed: false alarm at t = … s"`` from the summaries."""
    return f"{_verdict('adaptive', adaptive)} / {_verdict('fixed', fixed)}"


def threshold_comparison_figure(adaptive: FlightResult, fixed: FlightResult, title=None):
    """The figure of :func:`plot_threshold_comparison` (open; the caller closes it)."""
    q = len(adaptive.surface_names)
    fig, axes = plt.subplots(q, 1, figsize=(9, 1.5 * q + 1.3), sharex=True)
    axes = np.atleast_1d(axes)
    t = adaptive.t
    for i, name in enumerate(adaptive.surface_names):
        ax = axes[i]
        ax.plot(t, adaptive.signals["residual_measure"][:, i], lw=1.1, label="residual measure")
        ax.plot(t, adaptive.signals["threshold"][:, i], "g--", lw=1, label="adaptive threshold")
        ax.plot(t, fixed.signals["threshold"][:, i], "r:", lw=1.2, label="fixed threshold")
        fa = fixed.signals["alarm"][:, i]
        if fa.any():
            ax.fill_between(t, 0, 1, where=fa, transform=ax.get_xaxis_transform(), **_FIXED_ALARM)
        ax.set_ylabel(f"{_label(name)}:\n{_RESIDUAL_UNITS}", fontsize=7)
        ax.tick_params(labelsize=7)
    handles, _ = axes[0].get_legend_handles_labels()
    handles.append(Patch(label="fixed-threshold alarm", **_FIXED_ALARM))
    axes[0].legend(handles=handles, fontsize=7, ncol=4, loc="lower right",
                   bbox_to_anchor=(1.0, 1.0), frameon=False, borderaxespad=0.1)
    axes[-1].set_xlabel("time (s)")
    verdict = comparison_title(adaptive, fixed)
    fig.suptitle(verdict if not title else f"{title}\n{verdict}", fontsize=10)
    fig.tight_layout()
    return fig


def plot_threshold_comparison(adaptive: FlightResult, fixed: FlightResult, path,
                              title=None) -> Path:
    """Same flight, adaptive vs fixed threshold: per surface, measure and both thresholds.
    The title states each threshold's verdict (:func:`comparison_title`); a given
    ``title`` goes above it."""
    fig = threshold_comparison_figure(adaptive, fixed, title)
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
