"""The campaign engine: chunks of runs as dask tasks over the batch simulation, results
streamed to Parquet per chunk, resumable.

Stages
------
``calibrated``
    Every run, once per threshold mode, at the detector's threshold scale.  The modes
    see the *same* flights: a scenario's inputs, noise and perturbed plant depend only on
    its fields and seed, so :func:`fdf_fmu.masters.inprocess.run_batch` is called once per mode
    on the same scenario list.
``zero_fa``
    The runs at the reference noise and uncertainty again, with each mode's threshold
    scaled to its *zero-false-alarm operating point*: the smallest scale at which no
    fault-free stretch of the ``calibrated`` stage (fault-free runs, and faulty runs
    before onset) reaches the threshold, ``s* = (1 + margin) · max(residual/threshold)``.
    Detection probability against ``Z`` at this point is the ROC-style comparison of
    the modes.  The point is fitted on the campaign's own fault-free runs (in-sample).

Files in the output folder
--------------------------
``campaign.json``     the campaign as run and its fingerprint (a resume must match it):
                      digests of the campaign, of the model and detector file *contents*
                      and the package version, so that a resume after an edit of any of
                      them is refused, naming what changed;
``runs/<stage>-<chunk>.parquet``  one file per finished chunk, written atomically by the
                      client as the task completes, so an interruption loses at most the
                      chunks in flight and a rerun skips the files present;
``operating_points.json``  the zero-false-alarm scales;
``fmu_check.json``, ``worst_case.json``  the FMU agreement check and the worst-case
                      search as ``{"cache_key", "result"}``: reused by a resume with the
                      same fingerprint and settings (written by :mod:`.cli`);
``report_key.json``   what the report in the folder was made from, so a resume that
                      changes nothing does not redraw it.

A flight the kernel refuses (its numbers broke) becomes a row with
``numerical_failure`` true instead of ending its chunk.
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pandas as pd

from ..flight import Scenario
from ..masters.inprocess import run_batch
from .config import NO_FAULT, THRESHOLD_MODES, Campaign
from ..errors import CampaignOutputError, ScenarioError

__all__ = ["run_campaign", "evaluate_chunk", "load_runs", "campaign_detector", "open_client",
           "chunk_tasks", "scenario_rows", "STAGES", "ZERO_FA_MARGIN", "CampaignOutputError"]

STAGES = ("calibrated", "zero_fa")
#: Relative margin above the largest fault-free residual-to-threshold ratio.
ZERO_FA_MARGIN = 1e-3



# ---------------------------------------------------------------- detector on the workers
@functools.lru_cache(maxsize=8)
def _detector_cached(model, detector, settings_json, content=None):
    # `content` (the digests of the model and detector files) is only part of the cache
    # key: a long-lived worker must not reuse a detector whose file was edited since
    from ..detector import load_detector
    det = load_detector(model, path=detector)
    return det.with_settings(**json.loads(settings_json))


def campaign_detector(campaign: Campaign):
    """The campaign's detector (model, detector file and settings overrides)."""
    return _detector_cached(*_detector_key(campaign))


def _detector_key(campaign: Campaign):
    parts = campaign.fingerprint_parts()
    return (campaign.model, campaign.detector, json.dumps(campaign.settings, sort_keys=True),
            f"{parts['model']}/{parts['detector']}")


# ---------------------------------------------------------------- one chunk
_SCENARIO_COLUMNS = ("manoeuvre", "amplitude", "duration", "step_size", "fault_surface",
                     "fault_degree", "fault_onset", "noise", "uncertainty", "seed")
_SUMMARY_COLUMNS = ("numerical_failure", "invalid_samples", "false_alarm", "first_false_alarm_time", "max_ratio_fault_free", "detected",
                    "detection_time", "detection_delay", "excitation_time",
                    "delay_from_excitation", "isolated_surface", "isolation_time",
                    "correctly_isolated", "fault_degree_estimate", "fault_degree_std",
                    "fault_degree_status", "fault_degree_paper_eq20", "fault_degree_estimate_3s",
                    "fault_degree_std_3s", "fault_degree_status_3s", "fault_degree_paper_eq20_3s")
_FLOATS = ("amplitude", "duration", "step_size", "fault_degree", "fault_onset", "noise",
           "uncertainty", "first_false_alarm_time", "max_ratio_fault_free", "detection_time",
           "detection_delay", "excitation_time", "delay_from_excitation", "isolation_time",
           "fault_degree_estimate", "fault_degree_std", "fault_degree_paper_eq20",
           "fault_degree_estimate_3s", "fault_degree_std_3s", "fault_degree_paper_eq20_3s",
           "threshold_scale", "fault_input_rms", "second_fault_degree", "second_fault_onset",
           "actuator_lag", "actuator_scale", "actuator_scale_min", "actuator_scale_max",
           "turbulence_rms", "measurement_delay_max",
           "sensor_bias_fraction", "degree_1", "degree_std_1", "degree_2", "degree_std_2",
           "second_excitation_time", "fault_degree_bound", "fault_degree_bound_from_isolation",
           "fault_degree_std_over_bound", "fault_detectable_degree")


def scenario_rows(stage, mode, scale, runs, results, input_names, model=None,
                  detector=None, bounds=None) -> list[dict]:
    """Result rows (one per run) from :func:`run_batch` results.

    Besides the scenario fields and the summary, each row holds
    ``fault_input_rms``: the RMS (rad) of the damaged surface's command from the onset to
    the end of the flight (0 for fault-free runs).  By Theorem 1 the fault's residual is
    ``Z`` times a filtered version of that command, so ``Z · fault_input_rms`` is the size
    of the fault signal the filter has to find.  With ``detector``, also the Cramér-Rao
    bound beside the estimate (:func:`~fdf_fmu.flight.information.estimate_bounds`):
    ``fault_degree_bound``, ``fault_degree_bound_from_isolation`` and
    ``fault_degree_std_over_bound`` (the reported std over the latter); ``bounds`` (a
    dict) caches them by run and isolation time across calls.  ``fault_detectable_degree``
    is the filter's own ``detectable_degree`` of the damaged surface, the smallest from
    the onset on (nan for fault-free runs and an unmoved surface).
    """
    rows = []
    bounds = {} if bounds is None else bounds
    for (run_id, group, sc), res in zip(runs, results):
        row = {"run_id": int(run_id), "group": group, "stage": stage, "threshold_mode": mode,
               "threshold_scale": float(scale)}
        for k in _SCENARIO_COLUMNS:
            row[k] = getattr(sc, k)
        row["fault_surface"] = sc.fault_surface or NO_FAULT
        s = res.summary
        for k in _SUMMARY_COLUMNS:
            row[k] = s.get(k)
        row["isolated_surface"] = s.get("isolated_surface") or NO_FAULT
        rms = 0.0
        if sc.fault_surface is not None and sc.fault_degree > 0:
            col = res.u[:, list(input_names).index(sc.fault_surface)]
            after = res.t >= sc.fault_onset - 1e-12
            rms = float(np.sqrt(np.mean(col[after] ** 2))) if after.any() else 0.0
        row["fault_input_rms"] = rms
        # None (no window moved it) becomes nan with the other float columns (_frame)
        row["fault_detectable_degree"] = (s.get("detectable_degrees", {}).get(sc.fault_surface)
                                          if rms else None)
        if detector is not None:
            row.update(_bound_columns(run_id, sc, detector, s, bounds))
        row.update(_realism_columns(sc, res, input_names, model))
        rows.append(row)
    return rows


def _bound_columns(run_id, sc, detector, summary, cache) -> dict:
    from ..flight.information import efficiency_columns, estimate_bounds
    iso = summary.get("isolation_time")
    iso = None if iso is None or not np.isfinite(iso) else float(iso)
    key = (int(run_id), iso)
    if key not in cache:
        try:
            cache[key] = estimate_bounds(sc, detector, iso)
        except ScenarioError:  # a bound never ends a chunk: none for this run
            cache[key] = {"bound": np.nan, "bound_from_isolation": np.nan}
    return efficiency_columns(cache[key], summary.get("fault_degree_std"))


#: Diagnosis columns of a row, from :meth:`fdf_fmu.flight.FlightSummary.summary`.
_DIAGNOSIS_COLUMNS = ("diagnosis", "false_mismatch", "all_damage_named", "wrong_surface_valid")


def _actuator_scale_columns(scale) -> dict:
    """A flight's truth actuator time scales (one number, or one per input) for its row:
    ``actuator_scale``, the one farthest from 1 in ratio (1 iff every actuator is as
    modelled), and the smallest and largest."""
    v = np.atleast_1d(np.asarray(scale, float))
    return {"actuator_scale": float(v[np.argmax(np.abs(np.log(v)))]),
            "actuator_scale_min": float(v.min()), "actuator_scale_max": float(v.max())}


def _realism_columns(sc, res, input_names, model) -> dict:
    """The realism effects of a flight and its diagnosis, one column each.

    ``second_*``: the second fault (``"none"``, 0, nan when there is none);
    ``measurement_delay_max`` (s) and ``sensor_bias_fraction`` (the largest
    ``|bias_j| / sensor_bias_bound_j``); ``damaged`` and ``candidates``: the diagnosed
    surfaces at the end, joined by ``+`` (``"none"``); ``degree_1``, ``degree_std_1``,
    ``degree_status_1`` (and ``_2``): the estimate of the first (second) *true* damaged
    surface when the diagnosis names it at the end (nan, 0 otherwise);
    ``second_excitation_time``: the second surface's first significant deflection after
    its onset (nan: never, or no second fault)."""
    from ..flight import SIGNIFICANT_DEFLECTION
    s = res.summary
    second = sc.extra_faults[0] if sc.extra_faults else (NO_FAULT, 0.0, float("nan"))
    out = {"second_fault_surface": second[0], "second_fault_degree": float(second[1]),
           "second_fault_onset": float(second[2]), "actuator_lag": float(sc.actuator_lag),
           **_actuator_scale_columns(sc.actuator_scale),
           "turbulence_rms": float(sc.turbulence_rms)}
    delay = np.atleast_1d(np.asarray(sc.measurement_delay, float))
    out["measurement_delay_max"] = float(delay.max())
    bound = model.sensor_bias_bound if model is not None else (1.0,)
    out["sensor_bias_fraction"] = sensor_bias_fraction(sc.sensor_bias, bound)
    for k in _DIAGNOSIS_COLUMNS:
        out[k] = s.get(k)
    out["damaged"] = "+".join(s.get("damaged") or []) or NO_FAULT
    out["candidates"] = "+".join(s.get("candidates") or []) or NO_FAULT
    degrees, stds, status = (s.get(k) or {} for k in ("degrees", "degree_stds", "degree_statuses"))
    for j, surface in (("1", sc.fault_surface), ("2", second[0])):
        out[f"degree_{j}"] = degrees.get(surface)
        out[f"degree_std_{j}"] = stds.get(surface)
        out[f"degree_status_{j}"] = int(status.get(surface, 0))
    out["second_excitation_time"] = float("nan")
    if second[0] != NO_FAULT and len(res.u):
        col = res.u[:, list(input_names).index(second[0])]
        idx = np.flatnonzero((res.t >= second[2] - 1e-12) & (np.abs(col) >= SIGNIFICANT_DEFLECTION))
        if idx.size:
            out["second_excitation_time"] = float(res.t[idx[0]])
    return out


def sensor_bias_fraction(bias, bound) -> float:
    """The largest ``|bias_j| / bound_j`` (0 without a bias).  An output without a bound
    (0: a unit other than angles and rates) has none to be within: a bias on it is
    ``inf``, none is 0 (not 0 / 0)."""
    bias, bound = np.broadcast_arrays(np.abs(np.atleast_1d(np.asarray(bias, float))),
                                      np.asarray(bound, float))
    if not bias.any():
        return 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = np.where(bound > 0, bias / bound, np.where(bias > 0, np.inf, 0.0))
    return float(np.max(fraction))


def _frame(rows) -> pd.DataFrame:
    df = pd.DataFrame(rows)
    for k in _FLOATS:
        if k in df:
            df[k] = pd.to_numeric(df[k], errors="coerce").astype("float64")
    for k in ("numerical_failure", "false_alarm", "detected", "correctly_isolated",
              "false_mismatch", "all_damage_named", "wrong_surface_valid"):
        df[k] = df[k].fillna(False).astype(bool)
    for k in ("run_id", "seed", "invalid_samples", "fault_degree_status", "fault_degree_status_3s",
              "degree_status_1", "degree_status_2"):
        df[k] = df[k].astype("int64")
    df["diagnosis"] = pd.to_numeric(df["diagnosis"], errors="coerce").fillna(-1).astype("int64")
    return df


def evaluate_chunk(task: dict) -> pd.DataFrame:
    """Evaluate one chunk (runs on a dask worker).

    Parameters
    ----------
    task : dict
        ``detector`` (model, detector file, settings JSON), ``stage``, ``chunk``,
        ``modes`` {mode name: threshold scale}, ``runs`` [(run_id, group, scenario dict)].

    Returns
    -------
    pandas.DataFrame
        One row per run and mode, sorted by (run_id, threshold_mode).
    """
    det = _detector_cached(*task["detector"])
    runs = [(rid, g, Scenario(**sd)) for rid, g, sd in task["runs"]]
    by_timing = defaultdict(list)
    for r in runs:
        by_timing[(r[2].step_size, r[2].steps)].append(r)
    rows, bounds = [], {}
    for mode, scale in task["modes"].items():
        d = det.with_settings(threshold_mode=THRESHOLD_MODES[mode], threshold_scale=float(scale))
        for batch in by_timing.values():
            results = _run_batch_or_fail(batch, d)
            rows += scenario_rows(task["stage"], mode, scale, batch, results, det.model.input_names,
                                  det.model, det, bounds)
    df = _frame(rows)
    return df.sort_values(["run_id", "threshold_mode"], kind="stable").reset_index(drop=True)


def _run_batch_or_fail(batch, det):
    """:func:`run_batch` on the batch's scenarios; when the kernel refuses the batch (a
    flight's numbers broke, e.g. a plant that overflowed), each flight is flown alone and
    the ones the kernel refuses become numerical-failure results instead of ending the
    campaign."""
    from ..errors import KernelInputError
    scs = [r[2] for r in batch]
    try:
        return run_batch(scs, det)
    except KernelInputError:
        if len(scs) == 1:
            return [_failed_result(scs[0], det)]
    return [_run_batch_or_fail([r], det)[0] for r in batch]


def _failed_result(sc, det):
    """The result of a flight the kernel refused: a numerical failure over all its steps,
    with no verdict."""
    from ..flight import FlightResult, scenario_inputs
    t, U = scenario_inputs(sc, det.model)
    summary = {k: None for k in _SUMMARY_COLUMNS}
    summary.update(numerical_failure=True, invalid_samples=int(sc.steps), false_alarm=False,
                   detected=False, correctly_isolated=False, fault_degree_status=0,
                   fault_degree_status_3s=0, max_ratio_fault_free=float("nan"))
    empty = np.empty((len(t), 0))
    return FlightResult(sc, list(det.bank.surfaces), t, U, empty, empty, {}, summary)


def chunk_tasks(campaign: Campaign, stage: str, modes: dict, runs) -> list[dict]:
    """Split runs into the chunk tasks of a stage (chunk ``c`` = runs ``c·size …``)."""
    size = campaign.chunk_size
    key = _detector_key(campaign)
    tasks = []
    for c in range(0, len(runs), size):
        part = runs[c:c + size]
        tasks.append({"detector": key, "stage": stage, "chunk": c // size, "modes": dict(modes),
                      "runs": [(rid, g, asdict(sc)) for rid, g, sc in part]})
    return tasks


# ---------------------------------------------------------------- files
def _chunk_path(out: Path, stage: str, chunk: int) -> Path:
    return out / "runs" / f"{stage}-{chunk:05d}.parquet"


def _write_atomic_parquet(df: pd.DataFrame, path: Path):
    """Write ``df`` to ``path`` through a temporary file renamed into place, so a chunk
    file is either complete or absent; the temporary file is removed whatever stops the
    write (an error, Ctrl-C), so no stray ``.tmp`` stays in the campaign folder."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        df.to_parquet(tmp, index=False, engine="pyarrow")
        os.replace(tmp, path)
    finally:
        try:
            tmp.unlink()
        except FileNotFoundError:  # renamed into place: nothing left behind
            pass


def load_runs(out_dir, stage: str | None = None) -> pd.DataFrame:
    """All finished result rows of a campaign folder (optionally one stage), sorted by
    stage, run id and threshold mode.

    Raises
    ------
    CampaignOutputError
        If a (run, stage, mode) appears twice.
    """
    files = sorted((Path(out_dir) / "runs").glob(f"{stage or '*'}-*.parquet"))
    if not files:
        return pd.DataFrame()
    df = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    dup = df.duplicated(["stage", "run_id", "threshold_mode"])
    if dup.any():
        raise CampaignOutputError(f"{out_dir}: {int(dup.sum())} duplicate result rows "
                                  f"(first: {df[dup].iloc[0][['stage', 'run_id', 'threshold_mode']].tolist()})")
    return df.sort_values(["stage", "run_id", "threshold_mode"], kind="stable").reset_index(drop=True)


#: What each fingerprint part stands for, in messages.
_PART_NAMES = {"campaign": "the campaign (file content, --runs, --chunk-size)",
               "model": "the model file's content", "detector": "the detector file's content",
               "version": "the fdf-fmu version"}


def _prepare_out(campaign: Campaign, out: Path, runs_total: int):
    """Create the output folder, or check that the one there holds this campaign: same
    campaign, same model and detector *content*, same package version.

    Raises
    ------
    CampaignOutputError
        The folder holds results of another campaign, or of this one with another
        model, detector or version; the message names what changed.
    """
    parts = campaign.fingerprint_parts()
    meta = {"name": campaign.name, "fingerprint": campaign.fingerprint(), "runs": runs_total,
            "source": campaign.source, "fingerprint_parts": parts,
            "model_file": campaign.inputs.get("model_file"),
            "detector_file": campaign.inputs.get("detector_file"), "campaign": campaign.raw}
    f = out / "campaign.json"
    if f.exists():
        try:
            old = json.loads(f.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise CampaignOutputError(f"{f}: cannot read the campaign record ({exc}); use "
                                      "another --out or delete the folder") from None
        if not isinstance(old, dict):
            old = {}
        if old.get("fingerprint") != meta["fingerprint"]:
            old_parts = old.get("fingerprint_parts")
            if isinstance(old_parts, dict):
                changed = [f"{_PART_NAMES[k]} ({old_parts.get(k)} -> {v})"
                           for k, v in parts.items() if old_parts.get(k) != v]
            else:
                changed = ["the record predates content fingerprints"]
            if old.get("name") != campaign.name:
                what = f"another campaign ({old.get('name')!r}, {old.get('runs')} runs)"
            else:
                what = f"campaign {campaign.name!r} run with other inputs"
            raise CampaignOutputError(
                f"{out} holds results of {what}; changed: {'; '.join(changed)}. Resuming would "
                "mix results of both; use another --out or delete the folder")
    else:
        out.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(meta, indent=2, default=str) + "\n", encoding="utf-8")
    (out / "runs").mkdir(exist_ok=True)


# ---------------------------------------------------------------- dask
def open_client(scheduler: str | None = None, workers: int = 2):
    """A dask client: on ``scheduler`` (``tcp://host:port``) or on a new local cluster of
    ``workers`` single-threaded worker processes.  Returns ``(client, cluster or None)``."""
    from dask.distributed import Client, LocalCluster
    if scheduler:
        return Client(scheduler, timeout="30s"), None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=40)
    return Client(cluster), cluster


def _run_stage(client, campaign, out, stage, modes, runs, progress, log) -> dict:
    from dask.distributed import as_completed
    tasks = chunk_tasks(campaign, stage, modes, runs)
    todo = [t for t in tasks if not _chunk_path(out, stage, t["chunk"]).exists()]
    done = len(tasks) - len(todo)
    if done:
        log(f"{stage}: {done} of {len(tasks)} chunks already on disk, skipped")
    if not todo:
        return {"chunks": len(tasks), "computed": 0, "seconds": 0.0}
    t0 = time.perf_counter()
    futures = [client.submit(evaluate_chunk, t, pure=False, key=f"{stage}-{t['chunk']:05d}-{campaign.fingerprint()}")
               for t in todo]
    index = {f.key: t["chunk"] for f, t in zip(futures, todo)}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=sum(len(t["runs"]) for t in todo), unit="run", desc=stage,
                   mininterval=0.5, leave=True)
    try:
        for fut in as_completed(futures):
            df = fut.result()
            _write_atomic_parquet(df, _chunk_path(out, stage, index[fut.key]))
            if bar is not None:
                bar.update(df["run_id"].nunique())
            fut.release()
    finally:
        if bar is not None:
            bar.close()
    return {"chunks": len(tasks), "computed": len(todo), "seconds": time.perf_counter() - t0}


def operating_points(calibrated: pd.DataFrame, reference: dict, modes) -> dict:
    """Zero-false-alarm threshold scale per mode from the ``calibrated`` stage rows at
    the reference levels: ``(1 + ZERO_FA_MARGIN) · scale · max(max_ratio_fault_free)``."""
    ref = _at_reference(calibrated, reference)
    if "numerical_failure" in ref:  # a failed flight's ratio says nothing about the threshold
        ref = ref[~ref["numerical_failure"].astype(bool)]
    out = {}
    for mode in modes:
        r = ref[ref["threshold_mode"] == mode]
        worst = float(np.nanmax(r["max_ratio_fault_free"])) if len(r) else float("nan")
        scale = float(r["threshold_scale"].iloc[0]) if len(r) else 1.0
        out[mode] = {"max_ratio": worst, "base_scale": scale,
                     "scale": (1 + ZERO_FA_MARGIN) * worst * scale, "runs": int(len(r))}
    return out


def _at_reference(df, reference):
    return df[np.isclose(df["noise"], reference["noise"]) &
              np.isclose(df["uncertainty"], reference["uncertainty"])]


def run_campaign(campaign: Campaign, out_dir, *, scheduler=None, workers=2, progress=True,
                 log=print, client=None) -> dict:
    """Run (or resume) a campaign's stages into ``out_dir``.

    Parameters
    ----------
    campaign : Campaign
    out_dir : str or Path
    scheduler : str, optional
        Address of an existing dask scheduler; a local cluster otherwise.
    workers : int
        Worker processes of the local cluster.
    progress : bool
        Show a tqdm progress bar per stage.
    log : callable
    client : dask.distributed.Client, optional
        Use this client (and leave it open).

    Returns
    -------
    dict
        ``runs``, per-stage timing, the operating points, the wall time.
    """
    out = Path(out_dir)
    t0 = time.perf_counter()
    runs = campaign.scenarios()
    _prepare_out(campaign, out, len(runs))
    own = client is None
    cluster = None
    if own:
        client, cluster = open_client(scheduler, workers)
    info = {"runs": len(runs), "modes": list(campaign.thresholds), "stages": {}}
    try:
        det = campaign_detector(campaign)
        base = {m: det.settings.threshold_scale for m in campaign.thresholds}
        info["stages"]["calibrated"] = _run_stage(client, campaign, out, "calibrated", base, runs,
                                                  progress, log)
        if campaign.zero_false_alarm:
            cal = load_runs(out, "calibrated")
            ops = operating_points(cal, campaign.reference, campaign.thresholds)
            (out / "operating_points.json").write_text(json.dumps(ops, indent=2) + "\n", encoding="utf-8")
            info["operating_points"] = ops
            ref_runs = [r for r in runs if np.isclose(r[2].noise, campaign.reference["noise"]) and
                        np.isclose(r[2].uncertainty, campaign.reference["uncertainty"])]
            scales = {m: ops[m]["scale"] for m in campaign.thresholds if np.isfinite(ops[m]["scale"])}
            if ref_runs and scales:
                info["stages"]["zero_fa"] = _run_stage(client, campaign, out, "zero_fa", scales,
                                                       ref_runs, progress, log)
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
    info["wall_seconds"] = time.perf_counter() - t0
    return info


# ---------------------------------------------------------------- FMU back end
#: Summary fields compared exactly between the batch engine and the FMUs.
DECISION_FIELDS = ("numerical_failure", "false_alarm", "detected", "isolated_surface", "correctly_isolated",
                   "fault_degree_status", "fault_degree_status_3s")
#: Summary fields compared numerically (times in s, degrees, ratios).
NUMERIC_FIELDS = ("detection_time", "isolation_time", "max_ratio_fault_free",
                  "fault_degree_estimate", "fault_degree_paper_eq20", "fault_degree_estimate_3s",
                  "fault_degree_paper_eq20_3s")


def fmu_sample(campaign: Campaign, k: int) -> list:
    """``k`` runs spread evenly over the campaign (fault-free and faulty alike)."""
    runs = campaign.scenarios()
    if k <= 0:
        return []
    idx = np.unique(np.linspace(0, len(runs) - 1, min(k, len(runs))).round().astype(int))
    return [runs[i] for i in idx]


def fmu_agreement(campaign: Campaign, k: int, *, fmu_dir=None, log=print) -> dict:
    """Re-fly ``k`` runs through the plant and filter FMUs (:func:`fdf_fmu.masters.fmpy_master.run_cosim`)
    for every threshold mode and compare with the batch engine.

    Returns
    -------
    dict
        ``available`` (False with a ``reason`` if the co-simulation cannot run), ``runs``,
        ``max_signal_difference`` per signal (largest absolute difference over all
        sampled runs and steps), ``max_summary_difference`` per numeric summary field,
        ``decision_mismatches`` (list of (run_id, mode, field, batch, fmu)), and the
        seconds per run of both back ends.
    """
    if k <= 0:
        return {"available": False, "reason": "no FMU sample requested (--fmu-sample 0)"}
    try:
        from ..masters.fmpy_master import run_cosim, signal_differences
    except ImportError as exc:
        return {"available": False, "reason": f"fdf_fmu.masters.fmpy_master not importable: {exc}"}
    sample = fmu_sample(campaign, k)
    det0 = campaign_detector(campaign)
    sig_diff = {}
    sum_diff = {}
    mismatches = []
    t_fmu = t_batch = 0.0
    n = 0
    for mode in campaign.thresholds:
        det = det0.with_settings(threshold_mode=THRESHOLD_MODES[mode])
        for run_id, group, sc in sample:
            t0 = time.perf_counter()
            b = run_batch([sc], det, record=True)[0]
            t1 = time.perf_counter()
            try:
                f = run_cosim(sc, det, fmu_dir=fmu_dir)
            except Exception as exc:  # report, do not hide: the campaign itself is done
                return {"available": False, "reason": f"run_cosim failed on run {run_id}: {exc}"}
            t2 = time.perf_counter()
            t_batch += t1 - t0
            t_fmu += t2 - t1
            n += 1
            for name, d in signal_differences(b, f).items():
                sig_diff[name] = max(sig_diff.get(name, 0.0), d)
            for name in DECISION_FIELDS:
                if b.summary[name] != f.summary[name]:
                    mismatches.append((int(run_id), mode, name, b.summary[name], f.summary[name]))
            for name in NUMERIC_FIELDS:
                x, y = b.summary[name], f.summary[name]
                if x is None and y is None:
                    d = 0.0
                elif x is None or y is None:
                    d = float("inf")
                else:
                    d = abs(x - y)
                sum_diff[name] = max(sum_diff.get(name, 0.0), d)
    out = {"available": True, "runs": [int(r[0]) for r in sample], "modes": list(campaign.thresholds),
           "max_signal_difference": sig_diff, "max_summary_difference": sum_diff,
           "decision_mismatches": mismatches,
           "largest_difference": max(sig_diff.values()) if sig_diff else None,
           "seconds_per_run": {"batch_single": t_batch / n, "fmu": t_fmu / n}}
    log(f"FMU check: {n} flights, largest signal difference {out['largest_difference']:.3g}, "
        f"{len(mismatches)} decision mismatches")
    return out
