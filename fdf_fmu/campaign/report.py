"""Campaign report: ``report.md`` and ``report.html`` with tables and matplotlib figures
(PNG, Agg backend) in the campaign's output folder."""

from __future__ import annotations

import html
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import metrics as M
from .config import NO_FAULT, Campaign

__all__ = ["headline", "write_report", "md_inline_html"]



def _save(fig, figs: dict, figdir, key: str, name: str) -> None:
    """Lay out, write ``figures/<name>`` and record it under ``key``."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    figs[key] = f"figures/{name}"
    fig.savefig(figdir / name, dpi=110)
    plt.close(fig)

def _fmt(v, digits=3):
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "–" if np.isnan(v) else ("∞" if v > 0 else "-∞")
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.{digits}g}"
        return f"{v:.{digits}f}".rstrip("0").rstrip(".") if "." in f"{v:.{digits}f}" else f"{v:.{digits}f}"
    return str(v)


_STRONG = re.compile(r"\*\*(\S(?:.*?\S)?)\*\*")
_EM = re.compile(r"(?<![\w*])\*(\S(?:.*?\S)?)\*(?![\w*])")
_CODE = re.compile(r"`([^`]+)`")


def md_inline_html(text: str) -> str:
    """A report paragraph (markdown with ``**strong**``, ``*emphasis*`` and
    ```code```) as HTML: escaped first, so nothing in the text becomes markup except
    these three."""
    out = html.escape(text)
    out = _CODE.sub(r"<code>\1</code>", out)
    out = _STRONG.sub(r"<strong>\1</strong>", out)
    return _EM.sub(r"<em>\1</em>", out)


def _md_table(df: pd.DataFrame, index=False) -> str:
    d = df.reset_index() if index else df
    cols = [str(c) for c in d.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in d.itertuples(index=False):
        lines.append("| " + " | ".join(_fmt(v) for v in row) + " |")
    return "\n".join(lines)


def _html_table(df: pd.DataFrame, index=False) -> str:
    d = df.reset_index() if index else df
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in d.columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>"
                   for row in d.itertuples(index=False))
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def headline(df: pd.DataFrame, campaign: Campaign, surfaces, ops=None) -> dict:
    """The numbers the campaign must show, at the reference noise and uncertainty."""
    ref = campaign.reference
    cal = M.at_levels(df[df["stage"] == "calibrated"], ref["noise"], ref["uncertainty"])
    out = {"reference": ref, "modes": {}}
    cal_all = df[df["stage"] == "calibrated"]
    for mode in campaign.thresholds:
        d_all = cal[cal["threshold_mode"] == mode]
        every = cal_all[cal_all["threshold_mode"] == mode]  # every noise and uncertainty level
        failed_every = M.numerical_failures(every)
        failed = M.numerical_failures(d_all)
        d = M.valid_runs(d_all)  # a numerical failure is neither a false alarm nor a miss
        ff = d[d["fault_surface"] == NO_FAULT]
        det = M.detection_table(d, by=["fault_degree"])
        strong = d[d["fault_degree"] >= 0.2 - 1e-12]
        iso = M.isolation_accuracy(strong, surfaces)
        out["modes"][mode] = {
            "runs": int(len(d_all)), "numerical_failures": int(len(failed)),
            "runs_all_levels": int(len(every)),
            "numerical_failures_all_levels": int(len(failed_every)),
            "numerical_failure_runs": [int(r) for r in failed_every["run_id"]][:20],
            "fault_free_runs": int(len(ff)), "false_alarms": int(ff["false_alarm"].sum()),
            "false_alarm_rate": float(ff["false_alarm"].mean()) if len(ff) else None,
            "pre_onset_false_alarms": int(d[d["fault_surface"] != NO_FAULT]["false_alarm"].sum()),
            "missed_by_degree": {float(r.fault_degree): {"missed": int(r.missed), "excited": int(r.excited_runs)}
                                 for r in det.itertuples()},
            "isolation_accuracy_z_ge_0.2": {r.surface: float(r.accuracy) for r in iso.itertuples()},
        }
    if ops:
        out["operating_points"] = {m: v["scale"] for m, v in ops.items()}
        z = M.at_levels(df[df["stage"] == "zero_fa"], ref["noise"], ref["uncertainty"])
        if len(z):
            dv = M.detection_vs_degree(z)
            out["detection_at_zero_false_alarm"] = {
                m: {float(r.fault_degree): float(r.detection_probability)
                    for r in dv[dv["threshold_mode"] == m].itertuples()} for m in campaign.thresholds}
    return out


# ---------------------------------------------------------------- figures
_COLORS = {"adaptive": "tab:blue", "fixed": "tab:orange"}


@dataclass(frozen=True)
class _Views:
    """The slices of the runs table that the figures and the sections show."""

    cal: pd.DataFrame  # calibrated thresholds, every noise and uncertainty level
    calr: pd.DataFrame  # calibrated thresholds at the reference levels
    zfa: pd.DataFrame  # zero-false-alarm operating points at the reference levels
    modes: list  # threshold modes, the campaign's order


def _views(df, campaign) -> _Views:
    ref = campaign.reference
    cal = df[df["stage"] == "calibrated"]
    return _Views(cal=cal, calr=M.at_levels(cal, ref["noise"], ref["uncertainty"]),
                  zfa=M.at_levels(df[df["stage"] == "zero_fa"], ref["noise"], ref["uncertainty"]),
                  modes=list(campaign.thresholds))


def _fig_detection(v: _Views, plt):
    """Detection probability vs Z: calibrated and zero-false-alarm points."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, (label, d) in zip(axes, (("calibrated thresholds", v.calr), ("at zero false alarms", v.zfa))):
        if len(d):
            dv = M.detection_vs_degree(d)
            for m in v.modes:
                r = dv[dv["threshold_mode"] == m]
                ax.errorbar(r["fault_degree"], r["detection_probability"],
                            yerr=[r["detection_probability"] - r["low95"], r["high95"] - r["detection_probability"]],
                            marker="o", capsize=3, label=m, color=_COLORS.get(m))
        ax.set_xlabel("damage degree Z")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("detection probability (excited runs)")
    axes[0].legend()
    return fig


def _fig_ratio(v: _Views, plt):
    """Residual-to-threshold ratio of fault-free stretches."""
    calr = v.calr
    fig, ax = plt.subplots(figsize=(7, 3.8))
    bins = np.geomspace(max(1e-2, calr["max_ratio_fault_free"].min()), max(2, calr["max_ratio_fault_free"].max()), 50)
    for m in v.modes:
        ax.hist(calr[calr["threshold_mode"] == m]["max_ratio_fault_free"], bins=bins, alpha=0.6,
                label=m, color=_COLORS.get(m))
    ax.axvline(1.0, color="k", ls="--", lw=1, label="threshold")
    ax.set_xscale("log")
    ax.set_xlabel("max residual / threshold without fault (per run)")
    ax.set_ylabel("runs")
    ax.legend()
    return fig


def _fig_false_alarms(v: _Views, plt):
    """False-alarm rate vs uncertainty and noise."""
    fa = M.false_alarm_table(v.cal)
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for m in v.modes:
        for nz, ls in zip(sorted(fa["noise"].unique()), ("-", "--", ":", "-.")):
            r = fa[(fa["threshold_mode"] == m) & np.isclose(fa["noise"], nz) & (fa["fault_free_runs"] > 0)]
            ax.plot(r["uncertainty"], r["false_alarm_rate"], marker="o", ls=ls, color=_COLORS.get(m),
                    label=f"{m}, noise ×{nz:g}")
    ax.set_xlabel("model uncertainty level")
    ax.set_ylabel("false-alarm rate (fault-free runs)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def _fig_delays(v: _Views, plt):
    """Detection delays, from the onset and from the first significant deflection."""
    calr = v.calr
    e = calr[(calr["fault_surface"] != NO_FAULT) & calr["detected"] & calr["excitation_time"].notna()]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, col, title in ((axes[0], "detection_delay", "from onset"),
                           (axes[1], "delay_from_excitation", "from first significant deflection")):
        hi = max(0.5, float(e[col].quantile(0.99))) if len(e) else 1.0
        bins = np.linspace(0, hi, 40)
        for m in v.modes:
            ax.hist(e[e["threshold_mode"] == m][col].clip(upper=hi), bins=bins, alpha=0.6, label=m,
                    color=_COLORS.get(m))
        ax.set_xlabel(f"detection delay {title} (s)")
        ax.set_title(title)
    axes[0].set_ylabel("runs")
    axes[0].legend()
    return fig


def _fig_degree(v: _Views, plt):
    """Degree errors: corrected vs eq. 20 (first mode, end and 3 s)."""
    calr, first = v.calr, v.modes[0]
    err = M.degree_errors(calr[calr["threshold_mode"] == first])
    fig, ax = plt.subplots(figsize=(8, 4))
    labels, data = [], []
    for est in M.ESTIMATORS:
        for when in ("3 s", "end"):
            x = err[(err["estimator"] == est) & (err["when"] == when)]["error"].dropna()
            labels.append(f"{est}\n{when}")
            data.append(x.to_numpy())
    ax.boxplot(data, whis=(5, 95), showfliers=False)
    ax.set_xticks(range(1, len(labels) + 1), labels)
    ax.set_yscale("symlog", linthresh=0.05)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("estimate − Z (symlog)")
    ax.set_title(f"degree error, correctly isolated runs ({first} threshold); whiskers 5–95 %")
    return fig


def _fig_confusion(v: _Views, surfaces, plt):
    """Confusion matrix (first mode, Z >= 0.2, excited, and fault-free runs)."""
    calr, first = v.calr, v.modes[0]
    d = calr[(calr["threshold_mode"] == first) & ((calr["fault_surface"] == NO_FAULT) |
                                                 ((calr["fault_degree"] >= 0.2 - 1e-12) & calr["excitation_time"].notna()))]
    cm = M.confusion_matrix(d, surfaces)
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    frac = cm.to_numpy() / np.maximum(cm.to_numpy().sum(axis=1, keepdims=True), 1)
    ax.imshow(frac, cmap="Blues", vmin=0, vmax=1)
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            ax.text(j, i, str(cm.iat[i, j]), ha="center", va="center",
                    color="white" if frac[i, j] > 0.5 else "black", fontsize=9)
    short = [s.replace("horizontal_tail", "HT").replace("_aileron", " ail.").replace("_", " ") for s in cm.index]
    ax.set_xticks(range(len(short)), short, rotation=45, ha="right")
    ax.set_yticks(range(len(short)), short)
    ax.set_xlabel("isolated")
    ax.set_ylabel("true")
    ax.set_title(f"isolation, Z ≥ 0.2 excited + fault-free ({first})")
    return fig


def _fig_signal(v: _Views, plt):
    """Detection and isolation rate vs the fault signal (first mode)."""
    t = M.isolation_vs_signal(v.calr[v.calr["threshold_mode"] == v.modes[0]])
    fig, ax = plt.subplots(figsize=(7, 3.8))
    x = np.arange(len(t))
    ax.plot(x, t["detection_rate"], marker="o", label="detected")
    ax.plot(x, t["isolation_rate"], marker="s", label="correctly isolated")
    ax.axhline(0.95, color="k", ls=":", lw=1)
    ax.set_xticks(x, [str(b) for b in t["signal_bin"]], rotation=30, ha="right", fontsize=8)
    ax.set_xlabel("fault signal Z · RMS(u_i after onset) (deg)")
    ax.set_ylabel("rate")
    ax.legend()
    ax.grid(alpha=0.3)
    return fig


def _figures(df, campaign, surfaces, figdir: Path) -> dict:
    """Draw every figure into ``figdir``; returns ``{key: "figures/<name>.png"}``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figdir.mkdir(parents=True, exist_ok=True)
    v = _views(df, campaign)
    figs = {}
    _save(_fig_detection(v, plt), figs, figdir, "detection", "detection_vs_degree.png")
    _save(_fig_ratio(v, plt), figs, figdir, "ratio", "fault_free_ratio.png")
    _save(_fig_false_alarms(v, plt), figs, figdir, "false_alarms", "false_alarm_rate.png")
    _save(_fig_delays(v, plt), figs, figdir, "delays", "delays.png")
    _save(_fig_degree(v, plt), figs, figdir, "degree", "degree_error.png")
    _save(_fig_confusion(v, surfaces, plt), figs, figdir, "confusion", "confusion.png")
    _save(_fig_signal(v, plt), figs, figdir, "signal", "isolation_vs_signal.png")
    return figs


# ---------------------------------------------------------------- document
@dataclass(frozen=True)
class _Section:
    """One section of the report: a title, paragraphs, tables and figures, in this order."""

    title: str
    paras: list
    tables: list = field(default_factory=list)
    figures: list = field(default_factory=list)


def _campaign_section(df, campaign, head: dict, modes: list, info) -> _Section:
    ref = campaign.reference
    runs = int(df[df["stage"] == "calibrated"]["run_id"].nunique())
    wall = f"{info['wall_seconds']:.1f} s" if info and "wall_seconds" in info else "–"
    intro = [f"Campaign **{campaign.name}** ({campaign.source}): {runs} flights, each evaluated with "
             f"the {' and the '.join(modes)} threshold on the same inputs, noise and perturbed plant "
             f"(scenario seeds {campaign.first_seed}…{campaign.first_seed + runs - 1}). Wall time "
             f"of the batch stages: {wall}.",
             f"Verdicts refer to the reference levels: sensor noise ×{ref['noise']:g} of the documented "
             f"noise, model uncertainty {ref['uncertainty']:g} (every A, B entry scaled by 1 + level·U[-1, 1]).",
             "Definitions: a *false alarm* is an alarm in a fault-free run or before the onset; rates of "
             "detection and isolation are over *excited* faulty runs (the damaged surface deflects ≥ 0.25° "
             "after the onset; Theorem 1: an unmoved damaged surface is invisible); delays are given from "
             "the onset and from that first significant deflection."]
    intro.append("Numerical failures (a residual or threshold that went non-finite, or samples the "
                 "kernel refused; such a flight is counted neither as missed nor as a false alarm, "
                 "nor in any rate): " + "; ".join(
                     f"{m} {h['numerical_failures_all_levels']}/{h['runs_all_levels']} over all "
                     f"levels, {h['numerical_failures']}/{h['runs']} at the reference levels"
                     + (f" (runs {h['numerical_failure_runs']})" if h["numerical_failure_runs"] else "")
                     for m, h in head["modes"].items()) + ".")
    groups = pd.DataFrame([{"group": g.name, "runs": g.runs, "grid": ", ".join(g.grid) or "–"} for g in campaign.groups])
    return _Section("Campaign", intro, [groups], [])


def _detection_sections(v: _Views, figs: dict) -> list:
    """False alarms, missed detections per Z, and detection by manoeuvre."""
    calr = v.calr
    fa_all = M.false_alarm_table(v.cal)
    det = M.detection_table(calr)
    man = M.detection_table(calr[calr["fault_degree"] >= 0.2 - 1e-12], by=["threshold_mode", "manoeuvre"])
    return [
        _Section("False alarms", [
            "Fault-free runs with an alarm, per threshold mode, noise and uncertainty level "
            "(rate_upper95: one-sided 95 % Clopper-Pearson bound; max_ratio: the largest residual-to-threshold "
            "ratio of any fault-free stretch)."], [fa_all], [figs["false_alarms"], figs["ratio"]]),
        _Section("Detection (missed-detection rate per Z)", [
            "Excited faulty runs at the reference levels; not_excited_runs are faulty runs whose damaged "
            "surface never deflected significantly after the onset (not counted as missed)."], [det], []),
        _Section("Detection and isolation for Z ≥ 0.2 by manoeuvre", [], [man], []),
    ]


def _isolation_tables(v: _Views, surfaces) -> list:
    """Accuracy per mode and surface, confusion matrix, rate vs signal, accuracy by manoeuvre."""
    calr, modes = v.calr, v.modes
    iso_tabs = []
    for m in modes:
        strong = calr[(calr["threshold_mode"] == m) & (calr["fault_degree"] >= 0.2 - 1e-12)]
        t = M.isolation_accuracy(strong, surfaces)
        t.insert(0, "threshold_mode", m)
        iso_tabs.append(t)
    d0 = calr[(calr["threshold_mode"] == modes[0])]
    cm_all = M.confusion_matrix(d0[(d0["fault_surface"] == NO_FAULT) | d0["excitation_time"].notna()], surfaces)
    sig = M.isolation_vs_signal(calr)
    e0 = M.without_second_fault(
        calr[(calr["threshold_mode"] == modes[0]) & (calr["fault_surface"] != NO_FAULT) &
             calr["excitation_time"].notna() & (calr["fault_degree"] >= 0.2 - 1e-12)])
    by_mv = (e0.pivot_table(index="fault_surface", columns="manoeuvre", values="correctly_isolated",
                            aggfunc="mean").reindex([s for s in surfaces if s in set(e0["fault_surface"])]))
    return [pd.concat(iso_tabs, ignore_index=True), cm_all.reset_index(), sig, by_mv.reset_index()]


def _isolation_section(v: _Views, surfaces, figs: dict) -> _Section:
    first = v.modes[0]
    return _Section("Isolation", [
        "Isolation accuracy over excited single-fault runs with Z ≥ 0.2, per damaged surface (double "
        "faults are in the Groups tables). wrong_surface = another "
        "surface isolated; not_isolated = no surface isolated by the end of the flight (detection without a "
        "confident direction: purity below min_purity).",
        f"Confusion matrix ({first} threshold, all Z, excited faulty runs and fault-free runs; rows sum to "
        "the run counts). The figure shows Z ≥ 0.2.",
        "Detection and isolation rate against the fault signal Z·RMS(u_i after onset): by Theorem 1 the "
        "fault's residual is proportional to it, so isolation failures concentrate where it is small "
        "(gentle flight, late onsets).",
        f"Last table: isolation accuracy for Z ≥ 0.2 per surface and manoeuvre ({first} threshold; – = the "
        "manoeuvre does not move that surface)."],
        _isolation_tables(v, surfaces), [figs["confusion"], figs["signal"]])


def _delay_and_degree_sections(v: _Views, figs: dict) -> list:
    calr, first = v.calr, v.modes[0]
    deg = M.degree_error_table(calr[calr["threshold_mode"] == first])
    deg_all = M.degree_error_table(calr[calr["threshold_mode"] == first], by=("estimator", "when"))
    return [
        _Section("Detection delay", ["Seconds; detected excited runs at the reference levels."],
                 [M.delay_table(calr)], [figs["delays"]]),
        _Section("Fault-degree error: corrected estimator vs paper eq. 20", [
            f"Estimate − Z over correctly isolated runs ({first} threshold, reference levels), at the end of the "
            "flight and 3 s after isolation. 'estimated' counts runs with an estimate at that time."],
            [deg_all, deg], [figs["degree"]]),
    ]


def _zero_false_alarm_section(v: _Views, ops: dict, figs: dict) -> _Section:
    opt = pd.DataFrame([{"threshold_mode": m, **o} for m, o in ops.items()])
    paras = ["Each threshold scaled to the smallest level at which no fault-free stretch of this campaign "
             "(fault-free runs and faulty runs before the onset, reference levels) reaches it: "
             "scale = (1 + 1e-3) · max ratio. The point is fitted on these runs (in-sample). Detection "
             "probability against Z at that point is the ROC-style comparison: at equal (zero) false "
             "alarms, the mode that detects more is better."]
    tabs = [opt]
    if len(v.zfa):
        tabs.append(M.false_alarm_table(v.zfa))
        tabs.append(M.detection_vs_degree(v.zfa))
    return _Section("Adaptive vs fixed threshold at zero false alarms", paras, tabs, [figs["detection"]])


def _fmu_section(fmu: dict) -> _Section:
    if not fmu.get("available"):
        return _Section("Batch engine vs FMUs", [f"Not run: {fmu.get('reason')}"], [], [])
    sd = pd.DataFrame([{"signal": k, "max |batch − FMU|": v} for k, v in fmu["max_signal_difference"].items()])
    nd = pd.DataFrame([{"summary field": k, "max |batch − FMU|": v} for k, v in fmu["max_summary_difference"].items()])
    paras = [f"Runs {fmu['runs']} re-flown through the plant FMU and the filter FMU with fmpy "
             f"(fdf_fmu.masters.fmpy_master) for the modes {fmu['modes']}. Largest signal difference: "
             f"{_fmt(fmu['largest_difference'])}; decision mismatches: {len(fmu['decision_mismatches'])}"
             f"{' ' + str(fmu['decision_mismatches']) if fmu['decision_mismatches'] else ''}. "
             f"Seconds per flight: batch engine (one flight) {fmu['seconds_per_run']['batch_single']:.3f}, "
             f"FMU loop {fmu['seconds_per_run']['fmu']:.3f}."]
    return _Section("Batch engine vs FMUs", paras, [sd, nd], [])


def _worst_case_tables(worst: dict) -> list:
    """Fault-free worst case per mode, its grid by manoeuvre, smallest Z isolated."""
    rows = []
    for m, w in worst["fault_free"].items():
        r = w["refined"]
        rows.append({"threshold_mode": m, "grid points": w["grid_points"], "grid points alarmed": w["false_alarm_points"],
                     "worst manoeuvre": r["manoeuvre"], "amplitude": r["amplitude"], "seed": r["seed"],
                     "max ratio": r["max_ratio"], "false alarm": r["false_alarm"]})
    bym = pd.DataFrame([{"threshold_mode": m, **p} for m, w in worst["fault_free"].items()
                        for p in w["by_manoeuvre"].values()])
    sm = pd.DataFrame([{"surface": s, "smallest Z isolated in every seed": r["smallest_z"],
                        "largest Z failing": r["largest_failing_z"]} for s, r in worst["smallest_degree"].items()])
    return [pd.DataFrame(rows), bym, sm]


def _worst_case_section(worst: dict) -> _Section:
    st = worst["settings"]
    paras = [
        f"Fault-free worst case: grid over manoeuvres × {len(st['amplitudes'])} amplitudes in "
        f"{st['amplitude']} × seeds {st['seeds'][0]}…{st['seeds'][1] - 1} at noise ×{st['noise']:g}, "
        f"uncertainty {st['uncertainty']:g}, then a bounded Brent search over the amplitude for the "
        "worst (manoeuvre, seed) and from the campaign's fault-free flights closest to an alarm "
        "(duration and amplitude range of the search; the campaign's flights may differ). "
        "A max ratio below 1 means no alarm.",
        f"Smallest Z isolated: {st['isolation_manoeuvre']} manoeuvre ×{st['isolation_amplitude']:g}, onset "
        f"{st['onset']} s, seeds {st['isolation_seeds'][0]}…{st['isolation_seeds'][1] - 1}, adaptive "
        f"threshold; {st['degree_points']} log-spaced Z in {st['degree_range']} then "
        f"{st['refine_steps']} bisection steps. The value is the smallest Z from which on every larger "
        "grid Z is isolated correctly in every seed."]
    return _Section("Worst case", paras, _worst_case_tables(worst), [])


def efficiency_table(df: pd.DataFrame, campaign: Campaign) -> pd.DataFrame:
    """:func:`metrics.matched_cells` with the Cramér-Rao bound of each cell's flight
    (:func:`fdf_fmu.flight.information.scenario_degree_bound`, the detector's model and
    documented noise): from the onset to the end (``bound``), and from the median
    isolation time with the state there unknown (``bound_from_isolation``, the data the
    estimator has), and ``std / bound`` for both."""
    cells = M.matched_cells(df)
    if not len(cells):
        return cells
    from ..flight.information import estimate_bounds
    from .engine import campaign_detector
    det = campaign_detector(campaign)
    by_id = {rid: sc for rid, _, sc in campaign.scenarios()}
    bounds = [estimate_bounds(by_id[r.run_id], det, r.isolation_time) for r in cells.itertuples()]
    cells = cells.drop(columns=["run_id"]).assign(
        bound=[b["bound"] for b in bounds],
        bound_from_isolation=[b["bound_from_isolation"] for b in bounds])
    cells["std_over_bound"] = cells["empirical_std"] / cells["bound"]
    cells["std_over_bound_from_isolation"] = cells["empirical_std"] / cells["bound_from_isolation"]
    return cells


def _limits(sc, det, t_window):
    """``4 σ`` of the bound (the smallest Z detectable at SNR 4) for a flight's own
    fault: from rest to the end (the flight's data) and over the diagnosis window from
    ``t_window`` (initial state unknown), each matched and at the flight's uncertainty;
    the sensor biases unknown too where the flight has them.  ``window_bias_robust``:
    the window at the flight's uncertainty with the biases unknown whether or not the
    flight has any, as a diagnosis that rides out the declared biases must take them (it
    estimates them in every window).  None where the bound does not describe the flight
    (:func:`~fdf_fmu.flight.information.why_no_bound`) or the window starts at its last
    sample."""
    from ..flight.information import (flight_end, flight_nuisances, scenario_degree_bound,
                                      why_no_bound)
    end = flight_end(sc)
    if why_no_bound(sc, det) is not None or not t_window < end:
        return None
    t1 = min(t_window + det.settings.diagnosis_window, end)
    flat = flight_nuisances(sc, det.model)
    out = {}
    for tag, level in (("matched", 0.0), ("uncertain", sc.uncertainty)):
        out[f"flight_{tag}"] = 4 * scenario_degree_bound(
            sc, det, t_start=0.0, nuisances=flat, model_uncertainty=level).std[0]
        out[f"window_{tag}"] = 4 * scenario_degree_bound(
            sc, det, t_start=t_window, t_end=t1, nuisances=("initial_state",) + flat,
            model_uncertainty=level).std[0]
    out["window_bias_robust"] = 4 * scenario_degree_bound(
        sc, det, t_start=t_window, t_end=t1, nuisances=("initial_state", "sensor_bias"),
        model_uncertainty=sc.uncertainty).std[0]
    return out


def physical_limit_table(df: pd.DataFrame, campaign: Campaign,
                         degree: float = 0.05) -> pd.DataFrame:
    """Per group, the excited single faults of ``Z = degree`` (the runs of
    :func:`metrics.small_fault_table`) against the physical limit: the smallest Z
    detectable at SNR 4 (:func:`fdf_fmu.flight.information.scenario_degree_bound`, the
    detector's model and documented noise), from all of the flight's data and from one
    diagnosis window from the excitation, with the matched model and with the flight's
    model uncertainty as a prior.  ``limit_*`` is the share of runs where ``degree`` is
    above that smallest Z, beside the detector's P_D; ``median_z_min_*`` the medians.
    Runs the bound does not describe (no noise, turbulence, actuator or latency errors)
    are left out, and a group with none."""
    from .engine import campaign_detector
    e = M.small_fault_runs(df, degree)
    if not len(e):
        return pd.DataFrame()
    det = campaign_detector(campaign)
    by_id = {rid: sc for rid, _, sc in campaign.scenarios()}
    rows = []
    for g, d in e.groupby("group", sort=False):
        lims = [_limits(by_id[r.run_id], det, r.excitation_time) for r in d.itertuples()]
        keep = [x is not None for x in lims]
        if not any(keep):
            continue
        d, lim = d[keep], pd.DataFrame([x for x in lims if x is not None])
        row = {"group": g, "fault_degree": degree, "runs": len(d),
               "uncertainty": float(d["uncertainty"].max()),
               "detection_probability": d["detected"].mean()}
        for c in lim:
            row[f"limit_{c}"] = float((lim[c] <= degree).mean())
        for c in lim:
            row[f"median_z_min_{c}"] = float(lim[c].median())
        rows.append(row)
    return pd.DataFrame(rows)


def group_tables(df: pd.DataFrame, campaign: Campaign) -> dict:
    """The per-group tables of the issue-11 targets (calibrated stage, the first
    threshold mode): ``false_alarms``, ``single_faults``, ``double_faults``,
    ``outcomes``, ``coverage``, ``efficiency``, ``small_faults``, ``physical_limit``,
    ``detectability``,
    ``smallest_isolated``."""
    d = df[(df["stage"] == "calibrated") & (df["threshold_mode"] == campaign.thresholds[0])]
    if "diagnosis" not in d:
        return {}
    return {"false_alarms": M.group_false_alarm_table(d),
            "single_faults": M.group_single_fault_table(d),
            "double_faults": M.double_fault_table(d), "outcomes": M.outcome_table(d),
            "coverage": M.coverage_table(d), "efficiency": efficiency_table(d, campaign),
            "small_faults": M.small_fault_table(d),
            "physical_limit": physical_limit_table(d, campaign),
            "detectability": M.detectability_table(d),
            "smallest_isolated": M.smallest_isolated_table(d)}


#: What each group table shows, and the target it answers.
_GROUP_TABLE_TEXT = {
    "false_alarms": "False alarms per group: a fault named (single, double or ambiguous) in a "
                    "fault-free run, and model mismatch reported there (target: 0 named).",
    "single_faults": "Single faults on excited runs: isolation at Z ≥ 0.2 (target ≥ 99 %) and "
                     "missed detections (no fault named after the onset) at Z ≥ 0.3 (target 0).",
    "double_faults": "Double faults with both surfaces excited: both named (target ≥ 90 %), and of "
                     "those each Z within ±0.05 (target ≥ 90 %).",
    "outcomes": "A wrong surface named with a \"valid\" degree at any step (target ≤ 1 % in the "
                "unmodelled groups), and the final diagnosis of every run.",
    "coverage": "Error bar: ±2σ covers the true Z (estimates with status valid at the end, every "
                "true damaged surface the diagnosis names; target 92-98 %; low95-high95: its two-sided "
                "95 % Clopper-Pearson interval).",
    "efficiency": "Efficiency on matched-model flights (no uncertainty, no effect; runs identical "
                  "but for the noise): empirical std of Ẑ at the end against the Cramér-Rao bound "
                  "(target ≤ 1.5×).",
    "small_faults": "P_D for Z = 0.05 (excited single faults), beside the group's false alarms: "
                    "at zero false alarms when that count is 0 (target ≥ 0.95).",
    "physical_limit": "The physical limit of those runs: the share where Z = 0.05 is at least "
                      "4 Cramér-Rao standard deviations (SNR 4), from all of the flight's data "
                      "(flight_*) and from one diagnosis window after the excitation with the "
                      "state there unknown (window_*), with the matched model and with the "
                      "flight's model uncertainty as a prior on every entry of A and B "
                      "(*_uncertain), and in that window with the sensor biases unknown too, "
                      "as a diagnosis that rides out the declared biases must take them "
                      "(window_bias_robust); and the median smallest Z at SNR 4. SNR 4 is the issue's "
                      "yardstick, so the share estimates the P_D of an efficient detector "
                      "(not a strict ceiling).",
    "detectability": "The filter's own detectable_degree output against the truth: excited "
                     "single faults whose Z is at least the damaged surface's smallest "
                     "detectable degree from the onset on (above_*) or below it (below_*), "
                     "and how many of each were detected. The output is the degree whose "
                     "noise-free evidence reaches the threshold: the edge of the test, "
                     "seldom detected below it.",
    "smallest_isolated": "The smallest Z from which every flown Z is isolated in all seeds "
                         "(target ≤ 0.02; only the flown grid values can be found).",
}


def _groups_section(tables: dict) -> _Section:
    paras, tabs = [], []
    for key, text in _GROUP_TABLE_TEXT.items():
        t = tables.get(key)
        if t is not None and len(t):
            paras.append(f"Table {len(tabs) + 1}: {text}")
            tabs.append(t)
    return _Section("Groups (realism effects and the diagnosis)", paras, tabs, [])


def _render_md(name: str, sections: list) -> str:
    md = [f"# Campaign report: {name}", ""]
    for sec in sections:
        md += [f"## {sec.title}", ""]
        for p in sec.paras:
            md += [p, ""]
        for t in sec.tables:
            md += [_md_table(t), ""]
        for f in sec.figures:
            md += [f"![{Path(f).stem}]({f})", ""]
    return "\n".join(md)


def _render_html(name: str, sections: list) -> str:
    body = []
    for sec in sections:
        body.append(f"<h2>{html.escape(sec.title)}</h2>")
        body.extend(f"<p>{md_inline_html(p)}</p>" for p in sec.paras)
        body.extend(_html_table(t) for t in sec.tables)
        body.extend(f'<img src="{html.escape(f)}" alt="{html.escape(Path(f).stem)}">' for f in sec.figures)
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>Campaign report: "
            f"{html.escape(name)}</title><style>body{{font-family:sans-serif;max-width:1100px;margin:auto}}"
            "table{border-collapse:collapse;margin:8px 0;font-size:13px}td,th{border:1px solid #bbb;padding:2px 6px;"
            "text-align:right}img{max-width:100%}</style></head><body>"
            f"<h1>Campaign report: {html.escape(name)}</h1>" + "".join(body) + "</body></html>")


def write_report(out_dir, df: pd.DataFrame, campaign: Campaign, surfaces, *, info=None, fmu=None,
                 worst=None, ops=None) -> dict:
    """Write ``report.md``, ``report.html`` and ``figures/*.png``; return the headline.

    Parameters
    ----------
    out_dir : path
        The campaign's output folder.
    df : pandas.DataFrame
        The runs table (:func:`fdf_fmu.campaign.engine.load_runs`).
    campaign : Campaign
    surfaces : list of str
        The bank's surfaces, in the order of the tables.
    info, fmu, worst, ops : dict, optional
        Run info (wall time), FMU check, worst-case search and zero-false-alarm
        operating points; a section is left out when its input is None.

    Returns
    -------
    dict
        The headline (:func:`headline`), also written to ``headline.json``.
    """
    out = Path(out_dir)
    v = _views(df, campaign)
    figs = _figures(df, campaign, surfaces, out / "figures")
    head = headline(df, campaign, surfaces, ops)
    sections = [_campaign_section(df, campaign, head, v.modes, info),
                *_detection_sections(v, figs),
                _isolation_section(v, surfaces, figs),
                *_delay_and_degree_sections(v, figs)]
    tables = group_tables(df, campaign)
    if tables:
        sections.append(_groups_section(tables))
        head["groups"] = {k: t.to_dict(orient="records") for k, t in tables.items()}
    if ops:
        sections.append(_zero_false_alarm_section(v, ops, figs))
    if fmu is not None:
        sections.append(_fmu_section(fmu))
    if worst is not None:
        sections.append(_worst_case_section(worst))
    (out / "report.md").write_text(_render_md(campaign.name, sections), encoding="utf-8")
    (out / "report.html").write_text(_render_html(campaign.name, sections), encoding="utf-8")
    (out / "headline.json").write_text(json.dumps(head, indent=2, default=str) + "\n", encoding="utf-8")
    return head
