"""Campaign report: ``report.md`` and ``report.html`` with tables and matplotlib figures
(PNG, Agg backend) in the campaign's output folder."""

from __future__ import annotations

import html
import json
import re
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
def _figures(df, campaign, surfaces, figdir: Path) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figdir.mkdir(parents=True, exist_ok=True)
    ref = campaign.reference
    cal = df[df["stage"] == "calibrated"]
    calr = M.at_levels(cal, ref["noise"], ref["uncertainty"])
    zfa = M.at_levels(df[df["stage"] == "zero_fa"], ref["noise"], ref["uncertainty"])
    modes = list(campaign.thresholds)
    colors = {"adaptive": "tab:blue", "fixed": "tab:orange"}
    figs = {}

    # 1. detection probability vs Z: calibrated and zero-false-alarm points
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, (label, d) in zip(axes, (("calibrated thresholds", calr), ("at zero false alarms", zfa))):
        if len(d):
            dv = M.detection_vs_degree(d)
            for m in modes:
                r = dv[dv["threshold_mode"] == m]
                ax.errorbar(r["fault_degree"], r["detection_probability"],
                            yerr=[r["detection_probability"] - r["low95"], r["high95"] - r["detection_probability"]],
                            marker="o", capsize=3, label=m, color=colors.get(m))
        ax.set_xlabel("damage degree Z")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("detection probability (excited runs)")
    axes[0].legend()
    _save(fig, figs, figdir, "detection", "detection_vs_degree.png")

    # 2. residual-to-threshold ratio of fault-free stretches
    fig, ax = plt.subplots(figsize=(7, 3.8))
    bins = np.geomspace(max(1e-2, calr["max_ratio_fault_free"].min()), max(2, calr["max_ratio_fault_free"].max()), 50)
    for m in modes:
        ax.hist(calr[calr["threshold_mode"] == m]["max_ratio_fault_free"], bins=bins, alpha=0.6,
                label=m, color=colors.get(m))
    ax.axvline(1.0, color="k", ls="--", lw=1, label="threshold")
    ax.set_xscale("log")
    ax.set_xlabel("max residual / threshold without fault (per run)")
    ax.set_ylabel("runs")
    ax.legend()
    _save(fig, figs, figdir, "ratio", "fault_free_ratio.png")

    # 3. false-alarm rate vs uncertainty and noise
    fa = M.false_alarm_table(cal)
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for m in modes:
        for nz, ls in zip(sorted(fa["noise"].unique()), ("-", "--", ":", "-.")):
            r = fa[(fa["threshold_mode"] == m) & np.isclose(fa["noise"], nz) & (fa["fault_free_runs"] > 0)]
            ax.plot(r["uncertainty"], r["false_alarm_rate"], marker="o", ls=ls, color=colors.get(m),
                    label=f"{m}, noise ×{nz:g}")
    ax.set_xlabel("model uncertainty level")
    ax.set_ylabel("false-alarm rate (fault-free runs)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, figs, figdir, "false_alarms", "false_alarm_rate.png")

    # 4. delays
    e = calr[(calr["fault_surface"] != NO_FAULT) & calr["detected"] & calr["excitation_time"].notna()]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, col, title in ((axes[0], "detection_delay", "from onset"),
                           (axes[1], "delay_from_excitation", "from first significant deflection")):
        hi = max(0.5, float(e[col].quantile(0.99))) if len(e) else 1.0
        bins = np.linspace(0, hi, 40)
        for m in modes:
            ax.hist(e[e["threshold_mode"] == m][col].clip(upper=hi), bins=bins, alpha=0.6, label=m,
                    color=colors.get(m))
        ax.set_xlabel(f"detection delay {title} (s)")
        ax.set_title(title)
    axes[0].set_ylabel("runs")
    axes[0].legend()
    _save(fig, figs, figdir, "delays", "delays.png")

    # 5. degree errors: corrected vs eq. 20 (adaptive, end and 3 s)
    err = M.degree_errors(calr[calr["threshold_mode"] == modes[0]])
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
    ax.set_title(f"degree error, correctly isolated runs ({modes[0]} threshold); whiskers 5–95 %")
    _save(fig, figs, figdir, "degree", "degree_error.png")

    # 6. confusion matrix (first mode, Z >= 0.2, excited)
    d = calr[(calr["threshold_mode"] == modes[0]) & ((calr["fault_surface"] == NO_FAULT) |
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
    ax.set_title(f"isolation, Z ≥ 0.2 excited + fault-free ({modes[0]})")
    _save(fig, figs, figdir, "confusion", "confusion.png")

    # 7. isolation vs fault signal
    t = M.isolation_vs_signal(calr[calr["threshold_mode"] == modes[0]])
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
    _save(fig, figs, figdir, "signal", "isolation_vs_signal.png")
    return figs


# ---------------------------------------------------------------- document
def write_report(out_dir, df: pd.DataFrame, campaign: Campaign, surfaces, *, info=None, fmu=None,
                 worst=None, ops=None) -> dict:
    """Write ``report.md``, ``report.html`` and ``figures/*.png``; return the headline."""
    out = Path(out_dir)
    ref = campaign.reference
    cal = df[df["stage"] == "calibrated"]
    calr = M.at_levels(cal, ref["noise"], ref["uncertainty"])
    zfa = M.at_levels(df[df["stage"] == "zero_fa"], ref["noise"], ref["uncertainty"])
    modes = list(campaign.thresholds)
    figs = _figures(df, campaign, surfaces, out / "figures")
    head = headline(df, campaign, surfaces, ops)
    sections = []  # (title, paragraphs, [tables], [figures])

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
    sections.append(("Campaign", intro, [groups], []))

    fa_all = M.false_alarm_table(cal)
    sections.append(("False alarms", [
        "Fault-free runs with an alarm, per threshold mode, noise and uncertainty level "
        "(rate_upper95: one-sided 95 % Clopper-Pearson bound; max_ratio: the largest residual-to-threshold "
        "ratio of any fault-free stretch)."], [fa_all], [figs["false_alarms"], figs["ratio"]]))

    det = M.detection_table(calr)
    sections.append(("Detection (missed-detection rate per Z)", [
        "Excited faulty runs at the reference levels; not_excited_runs are faulty runs whose damaged "
        "surface never deflected significantly after the onset (not counted as missed)."], [det], []))
    man = M.detection_table(calr[calr["fault_degree"] >= 0.2 - 1e-12], by=["threshold_mode", "manoeuvre"])
    sections.append(("Detection and isolation for Z ≥ 0.2 by manoeuvre", [], [man], []))

    iso_tabs = []
    for m in modes:
        strong = calr[(calr["threshold_mode"] == m) & (calr["fault_degree"] >= 0.2 - 1e-12)]
        t = M.isolation_accuracy(strong, surfaces)
        t.insert(0, "threshold_mode", m)
        iso_tabs.append(t)
    d0 = calr[(calr["threshold_mode"] == modes[0])]
    cm_all = M.confusion_matrix(d0[(d0["fault_surface"] == NO_FAULT) | d0["excitation_time"].notna()], surfaces)
    sig = M.isolation_vs_signal(calr)
    e0 = calr[(calr["threshold_mode"] == modes[0]) & (calr["fault_surface"] != NO_FAULT) &
              calr["excitation_time"].notna() & (calr["fault_degree"] >= 0.2 - 1e-12)]
    by_mv = (e0.pivot_table(index="fault_surface", columns="manoeuvre", values="correctly_isolated",
                            aggfunc="mean").reindex([s for s in surfaces if s in set(e0["fault_surface"])]))
    sections.append(("Isolation", [
        "Isolation accuracy over excited runs with Z ≥ 0.2, per damaged surface. wrong_surface = another "
        "surface isolated; not_isolated = no surface isolated by the end of the flight (detection without a "
        "confident direction: purity below min_purity).",
        f"Confusion matrix ({modes[0]} threshold, all Z, excited faulty runs and fault-free runs; rows sum to "
        "the run counts). The figure shows Z ≥ 0.2.",
        "Detection and isolation rate against the fault signal Z·RMS(u_i after onset): by Theorem 1 the "
        "fault's residual is proportional to it, so isolation failures concentrate where it is small "
        "(gentle flight, late onsets).",
        f"Last table: isolation accuracy for Z ≥ 0.2 per surface and manoeuvre ({modes[0]} threshold; – = the "
        "manoeuvre does not move that surface)."],
        [pd.concat(iso_tabs, ignore_index=True), cm_all.reset_index(), sig, by_mv.reset_index()],
        [figs["confusion"], figs["signal"]]))

    sections.append(("Detection delay", ["Seconds; detected excited runs at the reference levels."],
                     [M.delay_table(calr)], [figs["delays"]]))

    deg = M.degree_error_table(calr[calr["threshold_mode"] == modes[0]])
    deg_all = M.degree_error_table(calr[calr["threshold_mode"] == modes[0]], by=("estimator", "when"))
    sections.append(("Fault-degree error: corrected estimator vs paper eq. 20", [
        f"Estimate − Z over correctly isolated runs ({modes[0]} threshold, reference levels), at the end of the "
        "flight and 3 s after isolation. 'estimated' counts runs with an estimate at that time."],
        [deg_all, deg], [figs["degree"]]))

    if ops:
        opt = pd.DataFrame([{"threshold_mode": m, **v} for m, v in ops.items()])
        paras = ["Each threshold scaled to the smallest level at which no fault-free stretch of this campaign "
                 "(fault-free runs and faulty runs before the onset, reference levels) reaches it: "
                 "scale = (1 + 1e-3) · max ratio. The point is fitted on these runs (in-sample). Detection "
                 "probability against Z at that point is the ROC-style comparison: at equal (zero) false "
                 "alarms, the mode that detects more is better."]
        tabs = [opt]
        if len(zfa):
            tabs.append(M.false_alarm_table(zfa))
            tabs.append(M.detection_vs_degree(zfa))
        sections.append(("Adaptive vs fixed threshold at zero false alarms", paras, tabs, [figs["detection"]]))

    if fmu is not None:
        if fmu.get("available"):
            sd = pd.DataFrame([{"signal": k, "max |batch − FMU|": v} for k, v in fmu["max_signal_difference"].items()])
            nd = pd.DataFrame([{"summary field": k, "max |batch − FMU|": v} for k, v in fmu["max_summary_difference"].items()])
            paras = [f"Runs {fmu['runs']} re-flown through the plant FMU and the filter FMU with fmpy "
                     f"(fdf_fmu.masters.fmpy_master) for the modes {fmu['modes']}. Largest signal difference: "
                     f"{_fmt(fmu['largest_difference'])}; decision mismatches: {len(fmu['decision_mismatches'])}"
                     f"{' ' + str(fmu['decision_mismatches']) if fmu['decision_mismatches'] else ''}. "
                     f"Seconds per flight: batch engine (one flight) {fmu['seconds_per_run']['batch_single']:.3f}, "
                     f"FMU loop {fmu['seconds_per_run']['fmu']:.3f}."]
            sections.append(("Batch engine vs FMUs", paras, [sd, nd], []))
        else:
            sections.append(("Batch engine vs FMUs", [f"Not run: {fmu.get('reason')}"], [], []))

    if worst is not None:
        paras, tabs = [], []
        rows = []
        for m, w in worst["fault_free"].items():
            r = w["refined"]
            rows.append({"threshold_mode": m, "grid points": w["grid_points"], "grid points alarmed": w["false_alarm_points"],
                         "worst manoeuvre": r["manoeuvre"], "amplitude": r["amplitude"], "seed": r["seed"],
                         "max ratio": r["max_ratio"], "false alarm": r["false_alarm"]})
        tabs.append(pd.DataFrame(rows))
        bym = pd.DataFrame([{"threshold_mode": m, **p} for m, w in worst["fault_free"].items()
                            for p in w["by_manoeuvre"].values()])
        tabs.append(bym)
        sm = pd.DataFrame([{"surface": s, "smallest Z isolated in every seed": r["smallest_z"],
                            "largest Z failing": r["largest_failing_z"]} for s, r in worst["smallest_degree"].items()])
        tabs.append(sm)
        st = worst["settings"]
        paras.append(f"Fault-free worst case: grid over manoeuvres × {len(st['amplitudes'])} amplitudes in "
                     f"{st['amplitude']} × seeds {st['seeds'][0]}…{st['seeds'][1] - 1} at noise ×{st['noise']:g}, "
                     f"uncertainty {st['uncertainty']:g}, then a bounded Brent search over the amplitude for the "
                     "worst (manoeuvre, seed) and from the campaign's fault-free flights closest to an alarm "
                     "(duration and amplitude range of the search; the campaign's flights may differ). "
                     "A max ratio below 1 means no alarm.")
        paras.append(f"Smallest Z isolated: {st['isolation_manoeuvre']} manoeuvre ×{st['isolation_amplitude']:g}, onset "
                     f"{st['onset']} s, seeds {st['isolation_seeds'][0]}…{st['isolation_seeds'][1] - 1}, adaptive "
                     f"threshold; {st['degree_points']} log-spaced Z in {st['degree_range']} then "
                     f"{st['refine_steps']} bisection steps. The value is the smallest Z from which on every larger "
                     "grid Z is isolated correctly in every seed.")
        sections.append(("Worst case", paras, tabs, []))

    # render
    md = [f"# Campaign report: {campaign.name}", ""]
    body = []
    for title, paras, tabs, fs in sections:
        md += [f"## {title}", ""]
        body.append(f"<h2>{html.escape(title)}</h2>")
        for p in paras:
            md += [p, ""]
            body.append(f"<p>{md_inline_html(p)}</p>")
        for t in tabs:
            md += [_md_table(t), ""]
            body.append(_html_table(t))
        for f in fs:
            md += [f"![{Path(f).stem}]({f})", ""]
            body.append(f'<img src="{html.escape(f)}" alt="{html.escape(Path(f).stem)}">')
    (out / "report.md").write_text("\n".join(md), encoding="utf-8")
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>Campaign report: "
            f"{html.escape(campaign.name)}</title><style>body{{font-family:sans-serif;max-width:1100px;margin:auto}}"
            "table{border-collapse:collapse;margin:8px 0;font-size:13px}td,th{border:1px solid #bbb;padding:2px 6px;"
            "text-align:right}img{max-width:100%}</style></head><body>"
            f"<h1>Campaign report: {html.escape(campaign.name)}</h1>" + "".join(body) + "</body></html>")
    (out / "report.html").write_text(page, encoding="utf-8")
    (out / "headline.json").write_text(json.dumps(head, indent=2, default=str) + "\n", encoding="utf-8")
    return head
