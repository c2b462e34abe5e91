"""Worst-case search.

Two questions, answered by a grid search on the batch engine refined with
:func:`scipy.optimize.minimize_scalar` (for the continuous amplitude) or bisection (for
the degree):

1. Which **fault-free** flight comes closest to a false alarm?  The objective is the
   largest residual-to-threshold ratio over the flight (``max_ratio_fault_free``; an
   alarm needs a ratio above 1 for the persistence time), searched over manoeuvre,
   amplitude and seed at the reference noise and model uncertainty, for every threshold
   mode.  The seed draws both the sensor noise and the model perturbation.
2. What is the **smallest Z still isolated**?  Per surface, in a given manoeuvre, the
   smallest degree such that it and every larger degree of the grid are isolated
   correctly in every seed of a seed set; the grid step is then refined by bisection.

Fault onset does not enter question 1 (a fault-free flight has none); for question 2 it
is fixed (``onset``) so that the result is a property of the degree.
"""

from __future__ import annotations

import json

import numpy as np

from ..flight import Scenario
from ..masters.inprocess import run_batch
from .config import THRESHOLD_MODES, Campaign

__all__ = ["worst_case_search", "fault_free_grid", "smallest_isolated_degree"]


def _detector(key, mode):
    from .engine import _detector_cached
    det = _detector_cached(*key)
    return det.with_settings(threshold_mode=THRESHOLD_MODES[mode])


def fault_free_grid(key, mode, manoeuvre, amplitudes, seeds, noise, uncertainty, duration, h):
    """Max residual-to-threshold ratio of fault-free flights on an amplitude × seed grid.

    Returns
    -------
    list of dict
        ``manoeuvre, amplitude, seed, max_ratio, false_alarm`` per grid point.
    """
    det = _detector(key, mode)
    grid = [(a, s) for a in amplitudes for s in seeds]
    scs = [Scenario(manoeuvre=manoeuvre, amplitude=float(a), duration=duration, step_size=h,
                    noise=noise, uncertainty=uncertainty, seed=int(s), name="worst-fault-free")
           for a, s in grid]
    res = run_batch(scs, det)
    return [{"threshold_mode": mode, "manoeuvre": manoeuvre, "amplitude": float(a), "seed": int(s),
             "max_ratio": float(r.summary["max_ratio_fault_free"]),
             "false_alarm": bool(r.summary["false_alarm"])} for (a, s), r in zip(grid, res)]


def refine_amplitude(key, mode, manoeuvre, seed, bounds, noise, uncertainty, duration, h, start):
    """Maximise the fault-free ratio over the amplitude (bounded Brent) for one manoeuvre
    and seed; returns the best point found (never worse than ``start``)."""
    from scipy.optimize import minimize_scalar
    det = _detector(key, mode)
    flown = {}  # amplitude -> summary: the best point is not flown a second time

    def ratio(a):
        a = float(a)
        if a not in flown:
            sc = Scenario(manoeuvre=manoeuvre, amplitude=a, duration=duration, step_size=h,
                          noise=noise, uncertainty=uncertainty, seed=int(seed), name="worst-refine")
            flown[a] = run_batch([sc], det)[0].summary
        return flown[a]

    opt = minimize_scalar(lambda a: -ratio(a)["max_ratio_fault_free"], bounds=tuple(bounds),
                          method="bounded", options={"xatol": 1e-3 * (bounds[1] - bounds[0]), "maxiter": 16})
    best = {"amplitude": float(opt.x), "max_ratio": float(-opt.fun), "evaluations": int(opt.nfev)}
    if best["max_ratio"] < start["max_ratio"]:
        best = {"amplitude": start["amplitude"], "max_ratio": start["max_ratio"],
                "evaluations": int(opt.nfev)}
    best["false_alarm"] = bool(ratio(best["amplitude"])["false_alarm"])
    return {"threshold_mode": mode, "manoeuvre": manoeuvre, "seed": int(seed), **best}


def smallest_isolated_degree(key, surface, manoeuvre, amplitude, onset, seeds, degrees,
                             refine_steps, noise, uncertainty, duration, h):
    """Smallest ``Z`` isolated correctly in every seed (adaptive threshold).

    Returns
    -------
    dict
        ``surface``, ``grid`` (per degree: share detected and isolated), ``smallest_z``
        (the smallest grid degree from which on every larger one isolates in every seed,
        refined by bisection; None if even the largest fails) and ``largest_failing_z``.
    """
    det = _detector(key, "adaptive")

    def rates(zs):
        scs = [Scenario(manoeuvre=manoeuvre, amplitude=amplitude, duration=duration, step_size=h,
                        fault_surface=surface, fault_degree=float(z), fault_onset=onset, noise=noise,
                        uncertainty=uncertainty, seed=int(s), name="worst-degree")
               for z in zs for s in seeds]
        res = run_batch(scs, det)
        out = []
        for i, z in enumerate(zs):
            part = res[i * len(seeds):(i + 1) * len(seeds)]
            out.append({"z": float(z), "detected": float(np.mean([r.summary["detected"] for r in part])),
                        "isolated": float(np.mean([r.summary["correctly_isolated"] for r in part]))})
        return out

    grid = rates(degrees)
    ok = [g["isolated"] == 1.0 for g in grid]
    first = None  # first index from which every larger degree isolates in every seed
    for i in range(len(ok) - 1, -1, -1):
        if not ok[i]:
            break
        first = i
    if first is None:
        return {"surface": surface, "grid": grid, "smallest_z": None,
                "largest_failing_z": float(degrees[-1])}
    hi = float(degrees[first])
    lo = float(degrees[first - 1]) if first > 0 else None
    if lo is not None:
        for _ in range(refine_steps):
            mid = 0.5 * (lo + hi)
            if rates([mid])[0]["isolated"] == 1.0:
                hi = mid
            else:
                lo = mid
    return {"surface": surface, "grid": grid, "smallest_z": hi, "largest_failing_z": lo}


def _wait(futures, bar):
    """Results of ``futures`` in order, advancing ``bar`` (or None) as each completes."""
    if bar is not None:
        from dask.distributed import as_completed
        for _ in as_completed(futures):
            bar.update(1)
    return [f.result() for f in futures]


def worst_case_search(campaign: Campaign, client, *, log=print, runs=None, starts=3,
                      progress=False) -> dict:
    """Run both searches on the dask client (one task per manoeuvre, mode and surface),
    with a tqdm progress bar over the tasks when ``progress``.

    The amplitude refinement starts from the grid's worst point and, when ``runs`` (the
    campaign's result rows) is given, also from the ``starts`` fault-free campaign flights
    at the reference levels closest to an alarm: the seed is a lottery over noise and
    model perturbation, and the campaign has sampled far more seeds than the grid.

    Returns
    -------
    dict
        ``fault_free``: per mode the grid's worst point and its refinement, and the
        worst point per manoeuvre; ``smallest_degree``: per surface; ``settings``.
    """
    from .engine import _detector_key, campaign_detector
    cfg = campaign.worst_case
    det = campaign_detector(campaign)
    key = _detector_key(campaign)
    noise, unc = campaign.reference["noise"], campaign.reference["uncertainty"]
    g0 = campaign.groups[0].factors
    duration = float(g0["duration"]["values"][0])
    h = float(g0["step_size"]["values"][0])
    amps = np.linspace(cfg["amplitude"][0], cfg["amplitude"][1], 6).tolist()
    seeds = list(range(*cfg["seeds"]))
    futs = [client.submit(fault_free_grid, key, m, mv, amps, seeds, noise, unc, duration, h, pure=False)
            for m in campaign.thresholds for mv in cfg["manoeuvres"]]
    surfaces = list(det.bank.surfaces)
    degrees = np.geomspace(cfg["degree_range"][0], cfg["degree_range"][1], cfg["degree_points"]).tolist()
    iso_seeds = list(range(*cfg["isolation_seeds"]))
    dfuts = [client.submit(smallest_isolated_degree, key, s, cfg["isolation_manoeuvre"],
                           cfg["isolation_amplitude"], cfg["onset"], iso_seeds, degrees,
                           cfg["refine_steps"], noise, unc, duration, h, pure=False) for s in surfaces]
    bar = None
    if progress:
        from tqdm import tqdm
        n_refine = len(campaign.thresholds) * (1 + (starts if runs is not None and len(runs) else 0))
        bar = tqdm(total=len(futs) + len(dfuts) + n_refine, unit="task", desc="worst case",
                   mininterval=0.5, leave=True)
    try:
        return _collect(campaign, client, cfg, key, futs, dfuts, runs, starts, noise, unc,
                        duration, h, amps, degrees, bar)
    finally:
        if bar is not None:
            bar.close()


def _collect(campaign, client, cfg, key, futs, dfuts, runs, starts, noise, unc, duration, h,
             amps, degrees, bar):
    grid = [p for r in _wait(futs, bar) for p in r]
    per_mode = {}
    refine = []
    for m in campaign.thresholds:
        pts = [p for p in grid if p["threshold_mode"] == m]
        worst = max(pts, key=lambda p: p["max_ratio"])
        by_mv = {}
        for p in pts:
            if p["manoeuvre"] not in by_mv or p["max_ratio"] > by_mv[p["manoeuvre"]]["max_ratio"]:
                by_mv[p["manoeuvre"]] = p
        per_mode[m] = {"grid_points": len(pts), "grid_worst": worst, "by_manoeuvre": by_mv,
                       "false_alarm_points": int(sum(p["false_alarm"] for p in pts))}
        cands = [worst]
        if runs is not None and len(runs):
            ff = runs[(runs["stage"] == "calibrated") & (runs["threshold_mode"] == m) &
                      (runs["fault_surface"] == "none") & np.isclose(runs["noise"], noise) &
                      np.isclose(runs["uncertainty"], unc)]
            for r in ff.nlargest(starts, "max_ratio_fault_free").itertuples():
                cands.append({"manoeuvre": r.manoeuvre, "seed": int(r.seed), "amplitude": float(r.amplitude),
                              "max_ratio": float(r.max_ratio_fault_free), "from": f"campaign run {r.run_id}"})
        refine.append([client.submit(refine_amplitude, key, m, p["manoeuvre"], p["seed"], cfg["amplitude"],
                                     noise, unc, duration, h, p, pure=False) for p in cands])
    if bar is not None:  # the number of starting points is known only now
        bar.total = len(futs) + len(dfuts) + sum(len(fs) for fs in refine)
        bar.refresh()
    refined = _wait([f for fs in refine for f in fs], bar)
    pos = 0
    for m, fs in zip(campaign.thresholds, refine):
        results = refined[pos:pos + len(fs)]
        pos += len(fs)
        per_mode[m]["refinements"] = results
        per_mode[m]["refined"] = max(results, key=lambda r: r["max_ratio"])
    smallest = {r["surface"]: r for r in _wait(dfuts, bar)}
    out = {"settings": {**cfg, "noise": noise, "uncertainty": unc, "duration": duration,
                        "step_size": h, "amplitudes": amps, "degrees": degrees},
           "fault_free": per_mode, "smallest_degree": smallest}
    json.dumps(out)  # JSON-ready
    return out
