"""Campaign statistics from the per-run result rows (pandas in, pandas out).

Definitions (the report states them too)
----------------------------------------
numerical failure
    A run whose residual or threshold went non-finite, or whose samples the kernel
    refused (``numerical_failure``).  Its verdicts say nothing about the detector, so it
    is counted in its own column (``numerical_failures``) and left out of every other
    count and rate: it is neither a false alarm nor a clean run, neither detected nor
    missed.
false alarm
    An alarm in a fault-free run, or before the onset in a faulty run.
excited run
    A faulty run whose damaged surface deflects by at least
    :data:`fdf_fmu.flight.SIGNIFICANT_DEFLECTION` after the onset
    (``excitation_time`` is set).  By Theorem 1 a damaged surface that does not move is
    invisible, so detection and isolation rates are over excited runs; runs that are not
    excited are counted separately.
missed detection
    An excited faulty run without an alarm after the onset.
detection delay
    First alarm after the onset minus the onset (``detection_delay``) or minus the first
    significant deflection after the onset (``delay_from_excitation``).
correct isolation
    The isolated surface is the damaged one.  The confusion matrix has the true surface
    (or ``none``) as rows and the isolated surface (or ``none`` = nothing isolated) as
    columns; its rows sum to the numbers of runs.
degree error
    Estimate minus true ``Z`` for correctly isolated runs, for the corrected estimator
    (``fault_degree_estimate``) and the paper's eq. 20, at the end of the flight and 3 s
    after isolation (``_3s``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .config import NO_FAULT

__all__ = ["valid_runs", "numerical_failures", "false_alarm_table", "detection_table", "confusion_matrix", "isolation_accuracy",
           "delay_table", "degree_error_table", "detection_vs_degree", "isolation_vs_signal",
           "at_levels", "clopper_pearson_upper", "clopper_pearson_interval", "ESTIMATORS",
           "DIAGNOSIS_LABELS",
           "group_false_alarm_table", "group_single_fault_table", "double_fault_table",
           "outcome_table", "degree_estimates", "coverage_table", "matched_cells",
           "small_fault_runs", "small_fault_table", "smallest_isolated_table"]

#: estimator label: (column at the end of the flight, column 3 s after isolation)
ESTIMATORS = {"corrected": ("fault_degree_estimate", "fault_degree_estimate_3s"),
              "paper eq. 20": ("fault_degree_paper_eq20", "fault_degree_paper_eq20_3s")}


def clopper_pearson_upper(k, n, confidence=0.95):
    """One-sided upper confidence bound of a rate from ``k`` events in ``n`` trials
    (``1 - (1-c)^(1/n)`` for ``k = 0``: ≈ 3/n, the rule of three)."""
    from scipy.stats import beta
    k, n = np.asarray(k, float), np.asarray(n, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        ub = beta.ppf(confidence, k + 1, n - k)
    return np.where(k >= n, 1.0, np.where(n > 0, ub, np.nan))


def clopper_pearson_interval(k, n, confidence=0.95):
    """Two-sided (equal-tailed) confidence interval ``(low, high)`` of a rate from ``k``
    events in ``n`` trials; nan without trials."""
    from scipy.stats import beta
    k, n = np.asarray(k, float), np.asarray(n, float)
    a = (1.0 - confidence) / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        lo = np.where(k > 0, beta.ppf(a, k, n - k + 1), 0.0)
        hi = np.where(k < n, beta.ppf(1.0 - a, k + 1, n - k), 1.0)
    none = ~(n > 0)
    return np.where(none, np.nan, lo), np.where(none, np.nan, hi)


def at_levels(df: pd.DataFrame, noise=None, uncertainty=None) -> pd.DataFrame:
    """Rows at the given noise and/or uncertainty level (all when None)."""
    m = np.ones(len(df), bool)
    if noise is not None:
        m &= np.isclose(df["noise"].to_numpy(), noise)
    if uncertainty is not None:
        m &= np.isclose(df["uncertainty"].to_numpy(), uncertainty)
    return df[m]


def _failed_mask(df) -> np.ndarray:
    """True for the rows that are numerical failures (none in a table without the column)."""
    if "numerical_failure" not in df:
        return np.zeros(len(df), bool)
    return df["numerical_failure"].fillna(False).astype(bool).to_numpy()


def valid_runs(df: pd.DataFrame) -> pd.DataFrame:
    """The rows that are not numerical failures."""
    return df[~_failed_mask(df)]


def numerical_failures(df: pd.DataFrame) -> pd.DataFrame:
    """The rows that are numerical failures."""
    return df[_failed_mask(df)]


def _faulty(df):
    return df[df["fault_surface"] != NO_FAULT]


def _excited(df):
    f = _faulty(valid_runs(df))
    return f[f["excitation_time"].notna()]


def _second_fault(df) -> np.ndarray:
    """Rows with a second damaged surface."""
    if "second_fault_surface" not in df:
        return np.zeros(len(df), bool)
    s = df["second_fault_surface"]
    return (s.notna() & (s != NO_FAULT)).to_numpy()


def without_second_fault(df: pd.DataFrame) -> pd.DataFrame:
    """The rows with at most one damaged surface: the isolation of one surface is what
    the seed's tables count (``isolated_surface`` is 0 for a double; its diagnosis is in
    :func:`double_fault_table`)."""
    return df[~_second_fault(df)]


def false_alarm_table(df: pd.DataFrame) -> pd.DataFrame:
    """False alarms per threshold mode, noise and uncertainty level.

    Columns: ``fault_free_runs``, ``false_alarms`` (fault-free runs with an alarm),
    ``false_alarm_rate``, ``rate_upper95`` (Clopper-Pearson), ``faulty_runs``,
    ``pre_onset_false_alarms`` (faulty runs alarmed before the onset),
    ``max_ratio`` (largest residual-to-threshold ratio without a fault), and
    ``numerical_failures`` (runs of either kind that failed numerically: not in the
    other columns).
    """
    keys = ["threshold_mode", "noise", "uncertainty"]
    ok = valid_runs(df)
    ff = ok[ok["fault_surface"] == NO_FAULT]
    fa = _faulty(ok)
    a = ff.groupby(keys).agg(fault_free_runs=("run_id", "size"), false_alarms=("false_alarm", "sum"))
    b = fa.groupby(keys).agg(faulty_runs=("run_id", "size"), pre_onset_false_alarms=("false_alarm", "sum"))
    c = ok.groupby(keys).agg(max_ratio=("max_ratio_fault_free", "max"))
    nf = numerical_failures(df).groupby(keys).size().rename("numerical_failures")
    t = a.join(b, how="outer").join(c, how="outer").join(nf, how="outer")
    for k in ("fault_free_runs", "false_alarms", "faulty_runs", "pre_onset_false_alarms",
              "numerical_failures"):
        t[k] = t[k].fillna(0).astype(int)
    t["false_alarm_rate"] = t["false_alarms"] / t["fault_free_runs"].where(t["fault_free_runs"] > 0)
    t["rate_upper95"] = clopper_pearson_upper(t["false_alarms"], t["fault_free_runs"])
    return t[["fault_free_runs", "false_alarms", "false_alarm_rate", "rate_upper95", "faulty_runs",
              "pre_onset_false_alarms", "max_ratio", "numerical_failures"]].reset_index()


def detection_table(df: pd.DataFrame, by=("threshold_mode", "fault_degree")) -> pd.DataFrame:
    """Detection over excited faulty runs: ``excited_runs``, ``detected``, ``missed``,
    ``missed_rate``, ``missed_upper95``, ``isolated`` (correctly: a double with both
    surfaces named), ``isolation_rate``, ``not_excited_runs`` (faulty runs whose surface
    never moved significantly) and ``numerical_failures`` (faulty runs that failed
    numerically: not in the other columns)."""
    by = list(by)
    f = _faulty(valid_runs(df))
    e = _excited(df)
    if "all_damage_named" in e:  # a double's isolated_surface is 0 by definition
        e = e.assign(correctly_isolated=np.where(_second_fault(e), e["all_damage_named"],
                                                 e["correctly_isolated"]).astype(bool))
    t = e.groupby(by).agg(excited_runs=("run_id", "size"), detected=("detected", "sum"),
                          isolated=("correctly_isolated", "sum"))
    ne = f[f["excitation_time"].isna()].groupby(by).size().rename("not_excited_runs")
    nf = _faulty(numerical_failures(df)).groupby(by).size().rename("numerical_failures")
    t = t.join(ne, how="outer").join(nf, how="outer").fillna(0).astype(int)
    t["missed"] = t["excited_runs"] - t["detected"]
    n = t["excited_runs"].where(t["excited_runs"] > 0)
    t["missed_rate"] = t["missed"] / n
    t["missed_upper95"] = clopper_pearson_upper(t["missed"], t["excited_runs"])
    t["isolation_rate"] = t["isolated"] / n
    return t[["excited_runs", "detected", "missed", "missed_rate", "missed_upper95", "isolated",
              "isolation_rate", "not_excited_runs", "numerical_failures"]].reset_index()


def confusion_matrix(df: pd.DataFrame, surfaces) -> pd.DataFrame:
    """Isolation confusion matrix: rows = true surface (``surfaces`` then ``none``),
    columns = isolated surface (same labels); integer counts of the rows of ``df``
    (pass one threshold mode and stage); numerical failures are left out."""
    df = without_second_fault(valid_runs(df))
    labels = [*surfaces, NO_FAULT]
    m = pd.crosstab(pd.Categorical(df["fault_surface"], categories=labels),
                    pd.Categorical(df["isolated_surface"], categories=labels), dropna=False)
    m = m.reindex(index=labels, columns=labels, fill_value=0).astype(int)
    m.index.name, m.columns.name = "true surface", "isolated"
    return m


def isolation_accuracy(df: pd.DataFrame, surfaces) -> pd.DataFrame:
    """Per damaged surface over excited runs: ``runs``, ``correct``, ``wrong_surface``,
    ``not_isolated``, ``accuracy``, and over all surfaces in the last row (``all``); single
    faults only (:func:`without_second_fault`)."""
    e = without_second_fault(_excited(df))
    rows = []
    for s in [*surfaces, "all"]:
        r = e if s == "all" else e[e["fault_surface"] == s]
        n = len(r)
        correct = int(r["correctly_isolated"].sum())
        none = int((r["isolated_surface"] == NO_FAULT).sum())
        rows.append({"surface": s, "runs": n, "correct": correct, "wrong_surface": n - correct - none,
                     "not_isolated": none, "accuracy": correct / n if n else np.nan})
    return pd.DataFrame(rows)


def _quantiles(x: pd.Series) -> dict:
    x = x.dropna()
    if not len(x):
        return {"n": 0, "median": np.nan, "p90": np.nan, "p99": np.nan, "max": np.nan}
    return {"n": int(len(x)), "median": float(x.median()), "p90": float(x.quantile(0.9)),
            "p99": float(x.quantile(0.99)), "max": float(x.max())}


def delay_table(df: pd.DataFrame) -> pd.DataFrame:
    """Detection-delay distribution of detected excited runs per mode and ``Z``, from the
    onset and from the first significant deflection (s)."""
    e = _excited(df)
    e = e[e["detected"]]
    rows = []
    for (mode, z), g in e.groupby(["threshold_mode", "fault_degree"]):
        for ref, col in (("onset", "detection_delay"), ("excitation", "delay_from_excitation")):
            rows.append({"threshold_mode": mode, "fault_degree": z, "from": ref, **_quantiles(g[col])})
    return pd.DataFrame(rows)


def degree_errors(df: pd.DataFrame) -> pd.DataFrame:
    """Long table of degree errors of correctly isolated runs: ``estimator``, ``when``
    (``end`` or ``3 s``), ``error`` (estimate − Z, nan = no estimate)."""
    df = valid_runs(df)
    c = df[df["correctly_isolated"]]
    parts = []
    for name, (end, at3) in ESTIMATORS.items():
        for when, col in (("end", end), ("3 s", at3)):
            parts.append(pd.DataFrame({"threshold_mode": c["threshold_mode"].to_numpy(),
                                       "fault_degree": c["fault_degree"].to_numpy(),
                                       "estimator": name, "when": when,
                                       "error": (c[col] - c["fault_degree"]).to_numpy()}))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def degree_error_table(df: pd.DataFrame, by=("estimator", "when", "fault_degree")) -> pd.DataFrame:
    """Degree-error statistics of correctly isolated runs: ``runs``, ``estimated`` (runs
    with an estimate), ``bias`` (mean error), ``std``, ``median_abs``, ``p95_abs``,
    ``max_abs``, ``within_0.05`` (share of estimates within ±0.05 of Z)."""
    e = degree_errors(df)
    rows = []
    for key, g in e.groupby(list(by)):
        x = g["error"].dropna()
        a = x.abs()
        rows.append({**dict(zip(by, key if isinstance(key, tuple) else (key,))), "runs": len(g),
                     "estimated": len(x), "bias": x.mean(), "std": x.std(ddof=1) if len(x) > 1 else np.nan,
                     "median_abs": a.median(), "p95_abs": a.quantile(0.95) if len(a) else np.nan,
                     "max_abs": a.max(), "within_0.05": (a <= 0.05).mean() if len(a) else np.nan})
    return pd.DataFrame(rows)


def detection_vs_degree(df: pd.DataFrame) -> pd.DataFrame:
    """Detection probability (and its 95 % bounds) against ``Z`` per threshold mode over
    excited runs: at the zero-false-alarm operating point when ``df`` is the ``zero_fa``
    stage, the ROC-style comparison of the modes."""
    t = detection_table(df)
    k, n = t["detected"].to_numpy(float), t["excited_runs"].to_numpy(float)
    lo, hi = clopper_pearson_interval(k, n)
    return pd.DataFrame({"threshold_mode": t["threshold_mode"], "fault_degree": t["fault_degree"],
                         "runs": t["excited_runs"], "detection_probability": k / np.where(n > 0, n, np.nan),
                         "low95": lo, "high95": hi})


def isolation_vs_signal(df: pd.DataFrame, edges_deg=(0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2, 4)) -> pd.DataFrame:
    """Detection and isolation rates of excited runs against the fault signal
    ``Z · fault_input_rms`` (in degrees), binned: by Theorem 1 the residual a fault
    leaves is proportional to it, so this is what decides isolation under noise; single
    faults only (:func:`without_second_fault`)."""
    e = without_second_fault(_excited(df))
    sig = np.degrees(e["fault_degree"] * e["fault_input_rms"])
    edges = list(edges_deg) + [np.inf]
    b = pd.cut(sig, edges, right=False)
    g = e.assign(signal_bin=b).groupby(["threshold_mode", "signal_bin"], observed=True)
    t = g.agg(runs=("run_id", "size"), detected=("detected", "mean"), isolated=("correctly_isolated", "mean"))
    return t.reset_index().rename(columns={"detected": "detection_rate", "isolated": "isolation_rate"})


# ---------------------------------------------------------------- per-group tables (issue 11)
#: ``diagnosis`` codes by name (:mod:`fdf_fmu.runtime.diagnosis`), for the outcome table.
DIAGNOSIS_LABELS = ("nominal", "single", "double", "ambiguous", "mismatch")
#: Degree tolerance of the double-fault target (each Z within ±0.05).
DOUBLE_DEGREE_TOLERANCE = 0.05


def _single(df):
    """Faulty rows with one damaged surface (no second fault)."""
    return without_second_fault(_faulty(valid_runs(df)))


def _double(df):
    """Valid rows with a second fault."""
    ok = valid_runs(df)
    return ok[_second_fault(ok)]


def group_false_alarm_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per group: ``fault_free_runs``, ``named`` (a fault named: single, double or
    ambiguous), ``mismatch`` (model mismatch reported), ``named_upper95``
    (Clopper-Pearson), ``faulty_runs`` and ``pre_onset_named`` (faulty runs that named a
    fault before the onset), ``numerical_failures``."""
    rows = []
    for g, d in df.groupby("group", sort=False):
        ok = valid_runs(d)
        ff, fa = ok[ok["fault_surface"] == NO_FAULT], _faulty(ok)
        named = int(ff["false_alarm"].sum())
        rows.append({"group": g, "fault_free_runs": len(ff), "named": named,
                     "mismatch": int(ff["false_mismatch"].sum()),
                     "named_upper95": float(clopper_pearson_upper(named, len(ff))) if len(ff) else np.nan,
                     "faulty_runs": len(fa), "pre_onset_named": int(fa["false_alarm"].sum()),
                     "numerical_failures": int(len(numerical_failures(d)))})
    return pd.DataFrame(rows)


def group_single_fault_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per group, single faults on excited runs: ``runs_z_ge_0.2``, ``isolated`` (the
    damaged surface alone named), ``isolation_rate``; ``runs_z_ge_0.3``, ``missed`` (no
    fault named after the onset); ``not_excited`` (faulty runs never excited)."""
    rows = []
    for g, d in df.groupby("group", sort=False):
        s = _single(d)
        if not len(s):
            continue
        e = s[s["excitation_time"].notna()]
        z2, z3 = e[e["fault_degree"] >= 0.2 - 1e-12], e[e["fault_degree"] >= 0.3 - 1e-12]
        iso = int(z2["correctly_isolated"].sum())
        rows.append({"group": g, "runs_z_ge_0.2": len(z2), "isolated": iso,
                     "isolation_rate": iso / len(z2) if len(z2) else np.nan,
                     "runs_z_ge_0.3": len(z3), "missed": int((~z3["detected"]).sum()),
                     "not_excited": int(s["excitation_time"].isna().sum())})
    return pd.DataFrame(rows)


def _within(est, true, tol):
    return (est - true).abs() <= tol + 1e-12


def double_fault_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per group, double faults with both surfaces excited: ``runs``, ``both_named``
    (the diagnosis names exactly the two), ``both_named_rate``, ``degrees_within``
    (of those, each ``Z`` within ±:data:`DOUBLE_DEGREE_TOLERANCE`) and its rate."""
    rows = []
    for g, d in _double(df).groupby("group", sort=False):
        e = d[d["excitation_time"].notna() & d["second_excitation_time"].notna()]
        both = e[e["all_damage_named"]]
        ok = int((_within(both["degree_1"], both["fault_degree"], DOUBLE_DEGREE_TOLERANCE) &
                  _within(both["degree_2"], both["second_fault_degree"],
                          DOUBLE_DEGREE_TOLERANCE)).sum())
        rows.append({"group": g, "runs": len(e), "both_named": len(both),
                     "both_named_rate": len(both) / len(e) if len(e) else np.nan,
                     "degrees_within": ok, "degrees_within_rate": ok / len(both) if len(both) else np.nan,
                     "not_excited": int(len(d) - len(e))})
    return pd.DataFrame(rows)


def outcome_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per group: ``runs``, ``wrong_surface_valid`` (at some step an undamaged surface
    was named with a "valid" degree: a confident wrong answer), its rate and upper 95 %
    bound, and the final diagnosis counts (:data:`DIAGNOSIS_LABELS`)."""
    rows = []
    for g, d in df.groupby("group", sort=False):
        ok = valid_runs(d)
        wrong = int(ok["wrong_surface_valid"].sum())
        row = {"group": g, "runs": len(ok), "wrong_surface_valid": wrong,
               "wrong_rate": wrong / len(ok) if len(ok) else np.nan,
               "wrong_upper95": float(clopper_pearson_upper(wrong, len(ok))) if len(ok) else np.nan}
        for code, label in enumerate(DIAGNOSIS_LABELS):
            row[label] = int((ok["diagnosis"] == code).sum())
        rows.append(row)
    return pd.DataFrame(rows)


def degree_estimates(df: pd.DataFrame) -> pd.DataFrame:
    """Long table of the end-of-flight estimates of every *true* damaged surface that
    the diagnosis names: ``group``, ``surface``, ``true``, ``estimate``, ``std``,
    ``status`` (first and second faults alike)."""
    ok = valid_runs(df)
    parts = []
    for j, surf, true in (("1", "fault_surface", "fault_degree"),
                          ("2", "second_fault_surface", "second_fault_degree")):
        d = ok[(ok[surf] != NO_FAULT) & ok[f"degree_{j}"].notna()]
        parts.append(pd.DataFrame({"group": d["group"].to_numpy(), "surface": d[surf].to_numpy(),
                                   "true": d[true].to_numpy(), "estimate": d[f"degree_{j}"].to_numpy(),
                                   "std": d[f"degree_std_{j}"].to_numpy(),
                                   "status": d[f"degree_status_{j}"].to_numpy()}))
    return pd.concat(parts, ignore_index=True)


def coverage_table(df: pd.DataFrame, valid_status: int = 2) -> pd.DataFrame:
    """±2σ coverage per group and surface: over estimates with status ``valid``
    (``valid``), ``covered`` (``|Ẑ - Z| <= 2σ``), ``coverage`` with its two-sided 95 %
    Clopper-Pearson interval (``low95``, ``high95``: a rate measured on some hundred
    flights is uncertain by a few points), the median ``|Ẑ - Z| / σ``
    (``median_abs_z_score``) and ``estimates`` of any status."""
    e = degree_estimates(df)
    rows = []
    for (g, s), d in e.groupby(["group", "surface"], sort=False):
        v = d[d["status"] == valid_status]
        cov = (v["estimate"] - v["true"]).abs() <= 2 * v["std"]
        rows.append({"group": g, "surface": s, "estimates": len(d), "valid": len(v),
                     "covered": int(cov.sum()), "coverage": cov.mean() if len(v) else np.nan,
                     **dict(zip(("low95", "high95"), map(float, clopper_pearson_interval(
                         int(cov.sum()), len(v))))),
                     "median_abs_z_score": float(((v["estimate"] - v["true"]).abs() / v["std"]).median())
                     if len(v) else np.nan})
    return pd.DataFrame(rows)


#: Columns that make flights identical except for their noise (and seed).
_SAME_FLIGHT = ("group", "fault_surface", "fault_degree", "manoeuvre", "amplitude", "fault_onset",
                "duration", "noise")


def matched_cells(df: pd.DataFrame, min_runs: int = 5) -> pd.DataFrame:
    """Single-fault cells of matched-model flights (no uncertainty, no effect), identical
    except for the noise, with at least ``min_runs`` correctly isolated runs: ``runs``,
    ``mean``, ``empirical_std`` of Ẑ (end of flight), ``mean_reported_std``, ``run_id``
    (one run of the cell, to compute its bound) and ``isolation_time`` (median)."""
    s = _single(df)
    effects = [c for c in ("actuator_lag", "turbulence_rms", "measurement_delay_max",
                           "sensor_bias_fraction") if c in s]
    m = s[(s["uncertainty"] == 0) & s["correctly_isolated"] & s["degree_1"].notna()]
    for c in effects:
        m = m[m[c] == 0]
    if "actuator_scale" in m:  # the truth actuators as modelled
        m = m[m["actuator_scale"] == 1]
    rows = []
    for key, d in m.groupby(list(_SAME_FLIGHT), sort=False):
        if len(d) < min_runs:
            continue
        rows.append({**dict(zip(_SAME_FLIGHT, key)), "runs": len(d), "mean": d["degree_1"].mean(),
                     "empirical_std": d["degree_1"].std(ddof=1),
                     "mean_reported_std": d["degree_std_1"].mean(),
                     "run_id": int(d["run_id"].iloc[0]),
                     "isolation_time": float(d["isolation_time"].median())})
    return pd.DataFrame(rows)


def small_fault_runs(df: pd.DataFrame, degree: float = 0.05) -> pd.DataFrame:
    """The excited single faults of ``Z = degree``: the runs a small-fault P_D counts."""
    s = _single(df)
    return s[s["excitation_time"].notna() & np.isclose(s["fault_degree"], degree)]


def small_fault_table(df: pd.DataFrame, degree: float = 0.05) -> pd.DataFrame:
    """Per group, excited single faults of ``Z = degree``: ``runs``, ``detected``, P_D
    (``detection_probability``), ``isolated`` and its rate, beside the group's fault
    names without a fault (fault-free runs and before the onset, ``false_alarms``): P_D
    is at zero false alarms when that count is 0."""
    rows = []
    for g, d in df.groupby("group", sort=False):
        e = small_fault_runs(d, degree)
        if not len(e):
            continue
        rows.append({"group": g, "fault_degree": degree, "runs": len(e),
                     "detected": int(e["detected"].sum()),
                     "detection_probability": e["detected"].mean(),
                     "isolated": int(e["correctly_isolated"].sum()),
                     "isolation_rate": e["correctly_isolated"].mean(),
                     "false_alarms": int(valid_runs(d)["false_alarm"].sum())})
    return pd.DataFrame(rows)


def detectability_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per group and Z, excited single faults split by the filter's own
    ``detectable_degree`` of the damaged surface (the smallest from a diagnosis window
    after the onset on,
    ``fault_detectable_degree``): ``Z`` at least that degree (``above``) or below it,
    with the detected count and rate of each: an honest output detects few of the
    second."""
    if "fault_detectable_degree" not in df:
        return pd.DataFrame()
    s = _single(df)
    s = s[s["excitation_time"].notna() & s["fault_detectable_degree"].notna()]
    rows = []
    for (g, z), d in s.groupby(["group", "fault_degree"], sort=False):
        above = d["fault_degree"] >= d["fault_detectable_degree"]
        row = {"group": g, "fault_degree": z, "runs": len(d)}
        for tag, part in (("above", d[above]), ("below", d[~above])):
            row[f"{tag}_runs"] = len(part)
            row[f"{tag}_detected"] = int(part["detected"].sum())
            row[f"{tag}_rate"] = part["detected"].mean() if len(part) else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def smallest_isolated_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per group and surface, over the single-fault ``Z`` values flown: the smallest
    ``Z`` from which every excited run, at that and every larger ``Z``, is isolated
    correctly (nan: not even the largest), and the largest ``Z`` with a failure."""
    rows = []
    s = _single(df)
    e = s[s["excitation_time"].notna()]
    for (g, surf), d in e.groupby(["group", "fault_surface"], sort=False):
        ok = d.groupby("fault_degree")["correctly_isolated"].all().sort_index()
        smallest, failing = np.nan, np.nan
        for z, good in ok[::-1].items():
            if not good:
                failing = z
                break
            smallest = z
        rows.append({"group": g, "surface": surf, "degrees": len(ok), "runs": len(d),
                     "smallest_z_isolated_in_all_seeds": smallest, "largest_z_failing": failing})
    return pd.DataFrame(rows)
