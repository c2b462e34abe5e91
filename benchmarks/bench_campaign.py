"""Runs per second of the batch engine against the FMU co-simulation loop, measured side
by side on the same scenarios in one run.

    python benchmarks/bench_campaign.py [--runs 200] [--fmu-runs 6]

The batch engine (:func:`fdf_fmu.masters.inprocess.run_batch`, one process, no dask) flies
``--runs`` scenarios of the default campaign in one vectorised call; the FMU loop
(:func:`fdf_fmu.masters.fmpy_master.run_cosim`: plant FMU + pythonfmu filter FMU under fmpy) flies the
first ``--fmu-runs`` of the same scenarios one after another (FMU build excluded: it is
done once before timing).  Both use the adaptive threshold.  The ratio is of runs per
second, i.e. of the time per flight.

``--propagation-cost`` also flies the batch with ``degree_model_uncertainty = 0`` (the
declared model uncertainty not propagated into the error bars: the fitted level instead),
alternating with the detector's own setting, and prints the ratio of the two.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--fmu-runs", type=int, default=6)
    ap.add_argument("--propagation-cost", action="store_true",
                    help="also time the batch without the model uncertainty's propagation")
    args = ap.parse_args(argv)
    from fdf_fmu.campaign import load_campaign
    from fdf_fmu.campaign.engine import campaign_detector
    from fdf_fmu.masters.fmpy_master import run_cosim
    from fdf_fmu.masters.inprocess import run_batch

    c = load_campaign()
    runs = c.scenarios()
    rng = np.random.default_rng(12345)
    pick = rng.choice(len(runs), size=args.runs, replace=False)
    scs = [runs[i][2] for i in pick]
    det = campaign_detector(c).with_settings(threshold_mode=0)
    run_cosim(scs[0], det)  # build the FMUs once, outside the timing
    t0 = time.perf_counter()
    batch = run_batch(scs, det)
    t_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    fmu = [run_cosim(sc, det) for sc in scs[:args.fmu_runs]]
    t_fmu = time.perf_counter() - t0
    same = all(a.summary["isolated_surface"] == b.summary["isolated_surface"] and
               a.summary["detected"] == b.summary["detected"] for a, b in zip(batch, fmu))
    steps = scs[0].steps
    rb, rf = args.runs / t_batch, args.fmu_runs / t_fmu
    print(f"scenarios: {args.runs} of the default campaign ({steps} steps of {scs[0].step_size} s each)")
    print(f"batch engine : {args.runs:5d} runs in {t_batch:7.2f} s -> {rb:8.1f} runs/s (one process)")
    print(f"FMU loop     : {args.fmu_runs:5d} runs in {t_fmu:7.2f} s -> {rf:8.2f} runs/s")
    print(f"ratio        : {rb / rf:.0f}x  (goal >= 50x); FMU decisions equal to batch: {same}")
    if args.propagation_cost:
        _propagation_cost(scs, det, run_batch)
    return 0


def _propagation_cost(scs, det, run_batch, repeats=2):
    """Batch time with the detector's ``degree_model_uncertainty`` against 0, alternating
    (so a machine that slows down weighs on both), best of ``repeats``."""
    rho = det.settings.degree_model_uncertainty
    off = det.with_settings(degree_model_uncertainty=0.0)
    times = {rho: [], 0.0: []}
    for _ in range(repeats):
        for value, d in ((rho, det), (0.0, off)):
            t0 = time.perf_counter()
            run_batch(scs, d)
            times[value].append(time.perf_counter() - t0)
    t_on, t_off = min(times[rho]), min(times[0.0])
    print(f"propagation  : degree_model_uncertainty {rho}: {len(scs) / t_on:7.1f} runs/s, "
          f"0: {len(scs) / t_off:7.1f} runs/s -> the propagation costs {t_on / t_off:.2f}x")


if __name__ == "__main__":
    raise SystemExit(main())
