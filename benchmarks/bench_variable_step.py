"""Cost and memory of the kernel when the master changes the step size every step, and
memory of many kernel instances, measured in one run.

    python benchmarks/bench_variable_step.py [--steps 4000] [--instances 500]

(a) ``DetectorKernel.step`` with a fixed ``h = 0.01`` for ``--steps`` steps;
(b) the same steps with ``h`` drawn uniformly in [0.0099, 0.0101] (seeded): every step
    is a new step size, discretised exactly with the gains of the 0.01 s design (within
    ``REUSE_TOLERANCE``); the caches keep at most ``CACHE_SIZE`` step sizes;
(c) ``--instances`` kernels created from the spec, stepped 10 times and freed, one after
    the other.

Prints µs per step of (a) and (b), their ratio, and the resident memory (RSS, from
/proc/self/statm) before and after (b) and (c).  Goals: RSS growth of (b) below 20 MB,
no growth from (c).  The inputs are the paper flight's commands and measurements
(repeated if more steps are asked for).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time

import numpy as np

GOAL_MB = 20.0


def rss_mb() -> float:
    """Current resident set size (MB)."""
    with open("/proc/self/statm") as f:
        resident = int(f.read().split()[1])
    return resident * os.sysconf("SC_PAGE_SIZE") / 1e6


def run(kernel, U, Y, hs) -> float:
    """Seconds for ``len(hs)`` steps."""
    n = len(U)
    start = time.perf_counter()
    for k, h in enumerate(hs):
        kernel.step(U[k % n], Y[k % n], h)
    return time.perf_counter() - start


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--instances", type=int, default=500)
    args = ap.parse_args(argv)

    from fdf_fmu.detector import load_detector
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.masters.inprocess import run_scenario
    from fdf_fmu.runtime import DetectorKernel, build_spec
    from fdf_fmu.runtime.kernel import CACHE_SIZE

    detector = load_detector()
    h0 = 0.01
    ref = run_scenario(paper_scenario(), detector)
    U, Y = [list(u) for u in ref.u], [list(y) for y in ref.y]
    spec = json.loads(json.dumps(build_spec(detector.model, detector.bank, detector.settings, h0)))
    rng = np.random.default_rng(2024)
    variable = [float(h) for h in rng.uniform(0.0099, 0.0101, args.steps)]
    fixed = [h0] * args.steps

    # warm up both paths once (imports, first design) outside the measurement
    warm = DetectorKernel.from_spec(spec)
    run(warm, U, Y, fixed[:50] + variable[:CACHE_SIZE + 2])
    del warm
    gc.collect()

    kernel = DetectorKernel.from_spec(spec)
    t_fixed = run(kernel, U, Y, fixed)
    kernel = DetectorKernel.from_spec(spec)
    gc.collect()
    rss0 = rss_mb()
    t_var = run(kernel, U, Y, variable)
    gc.collect()
    rss1 = rss_mb()
    cached = len(kernel._cache)
    del kernel
    gc.collect()

    rss2 = rss_mb()
    for _ in range(args.instances):
        k = DetectorKernel.from_spec(spec)
        run(k, U, Y, fixed[:10])
        del k
    gc.collect()
    rss3 = rss_mb()

    n = args.steps
    print(f"{n} steps of DetectorKernel.step, one run")
    print(f"  (a) fixed h = {h0}                      {1e6 * t_fixed / n:10.1f} us per step")
    print(f"  (b) h uniform in [0.0099, 0.0101]        {1e6 * t_var / n:10.1f} us per step "
          f"({t_var / t_fixed:.0f} x (a): an exact discretisation per new h)")
    print(f"      RSS {rss0:.1f} -> {rss1:.1f} MB: growth {rss1 - rss0:+.1f} MB "
          f"(goal < {GOAL_MB:g} MB; {cached} step sizes cached, CACHE_SIZE = {CACHE_SIZE})")
    print(f"  (c) {args.instances} kernels created, stepped 10 times and freed")
    print(f"      RSS {rss2:.1f} -> {rss3:.1f} MB: growth {rss3 - rss2:+.1f} MB")
    ok = rss1 - rss0 < GOAL_MB and rss3 - rss2 < GOAL_MB / 4
    print("  memory goals met" if ok else "  MEMORY GOAL MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
