"""OpenBLAS threads and the kernel: one thread against OpenBLAS's default, side by side.

    python benchmarks/bench_blas_threads.py [--steps 300] [--copies 2]

The kernel's matrices are tiny, so BLAS threads bring no speed; when several processes
share the cores (pytest-xdist workers, dask workers, a host running other FMUs) the extra
threads spin against each other.  Each workload runs in fresh subprocesses (OpenBLAS
reads ``OPENBLAS_NUM_THREADS`` when it loads), alone and as ``--copies`` concurrent
copies, with the variable unset (OpenBLAS's default: one thread per core) and set to 1.
Workloads: kernel steps at a step size that changes every step (a new discretisation per
step: expm, a Riccati solve, triangular solves) and a batched kernel over 20 flights.
Prints the median seconds per workload and the ratios default / one thread.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

WORKLOAD = r"""
import sys, time
import numpy as np
from fdf_fmu.detector import load_detector
from fdf_fmu.flight import paper_scenario
from fdf_fmu.masters.inprocess import run_batch
kind, steps = sys.argv[1], int(sys.argv[2])
det = load_detector()
t0 = time.perf_counter()
if kind == "variable_step":
    rng = np.random.default_rng(3)
    kern = det.kernel(0.01)
    u, y = np.zeros(det.model.n_inputs), np.zeros(det.model.n_outputs)
    for h in rng.uniform(0.0099, 0.0101, steps):
        kern.step(u, y, h)
else:
    run_batch([paper_scenario(seed=s, duration=steps * 0.01) for s in range(20)], det)
print(time.perf_counter() - t0)
"""


def _run(kind: str, steps: int, copies: int, threads: str | None) -> float:
    """Median seconds of ``copies`` concurrent subprocesses of one workload."""
    env = dict(os.environ)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        env.pop(name, None)
        if threads is not None:
            env[name] = threads
    procs = [subprocess.Popen([sys.executable, "-c", WORKLOAD, kind, str(steps)], env=env,
                              stdout=subprocess.PIPE, text=True) for _ in range(copies)]
    times = [float(p.communicate()[0].split()[-1]) for p in procs]
    return statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--copies", type=int, default=os.cpu_count() or 2,
                   help="concurrent copies in the loaded case (default: one per core)")
    args = p.parse_args(argv)
    print(f"{os.cpu_count()} cores; seconds per workload (median of the copies)")
    print(f"{'workload':16s} {'copies':>6s} {'default':>9s} {'1 thread':>9s} {'ratio':>7s}")
    for kind in ("variable_step", "batch"):
        for copies in (1, args.copies):
            start = time.perf_counter()
            default = _run(kind, args.steps, copies, None)
            one = _run(kind, args.steps, copies, "1")
            print(f"{kind:16s} {copies:6d} {default:9.3f} {one:9.3f} {default / one:7.2f}x"
                  f"   ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
