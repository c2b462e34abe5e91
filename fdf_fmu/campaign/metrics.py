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
           "at_levels", "clopper_pearson_upper", "ESTIMATORS"]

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
    ``missed_rate``, ``missed_upper95``, ``isolated`` (correctly), ``isolation_rate``,
    ``not_excited_runs`` (faulty runs whose surface never moved significantly) and
    ``numerical_failures`` (faulty runs that failed numerically: not in the other columns)."""
    by = list(by)
    f = _faulty(valid_runs(df))
    e = _excited(df)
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
    df = valid_runs(df)
    labels = [*surfaces, NO_FAULT]
    m = pd.crosstab(pd.Categorical(df["fault_surface"], categories=labels),
                    pd.Categorical(df["isolated_surface"], categories=labels), dropna=False)
    m = m.reindex(index=labels, columns=labels, fill_value=0).astype(int)
    m.index.name, m.columns.name = "true surface", "isolated"
    return m


def isolation_accuracy(df: pd.DataFrame, surfaces) -> pd.DataFrame:
    """Per damaged surface over excited runs: ``runs``, ``correct``, ``wrong_surface``,
    ``not_isolated``, ``accuracy``, and over all surfaces in the last row (``all``)."""
    e = _excited(df)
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
    from scipy.stats import beta
    k, n = t["detected"].to_numpy(float), t["excited_runs"].to_numpy(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        lo = np.where(k > 0, beta.ppf(0.025, k, n - k + 1), 0.0)
        hi = np.where(k < n, beta.ppf(0.975, k + 1, n - k), 1.0)
    return pd.DataFrame({"threshold_mode": t["threshold_mode"], "fault_degree": t["fault_degree"],
                         "runs": t["excited_runs"], "detection_probability": k / np.where(n > 0, n, np.nan),
                         "low95": lo, "high95": hi})


def isolation_vs_signal(df: pd.DataFrame, edges_deg=(0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2, 4)) -> pd.DataFrame:
    """Detection and isolation rates of excited runs against the fault signal
    ``Z · fault_input_rms`` (in degrees), binned: by Theorem 1 the residual a fault
    leaves is proportional to it, so this is what decides isolation under noise."""
    e = _excited(df)
    sig = np.degrees(e["fault_degree"] * e["fault_input_rms"])
    edges = list(edges_deg) + [np.inf]
    b = pd.cut(sig, edges, right=False)
    g = e.assign(signal_bin=b).groupby(["threshold_mode", "signal_bin"], observed=True)
    t = g.agg(runs=("run_id", "size"), detected=("detected", "mean"), isolated=("correctly_isolated", "mean"))
    return t.reset_index().rename(columns={"detected": "detection_rate", "isolated": "isolation_rate"})
