"""Memory of many FMU instances in one process, measured side by side.

    python benchmarks/bench_memory.py [--instances 500]

Creates and frees N instances (instantiate, initialise, terminate, free) of the filter
FMU, the bare pythonfmu pass-through FMU with the same variable counts (pythonfmu's own
floor) and the C plant FMU (fmpy's floor), after a warm-up of 20 each, and prints the
growth of the resident set size and of ``sys.path``.
"""

from __future__ import annotations

import argparse
import gc
import os
import shutil
import sys
import tempfile
from pathlib import Path


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def growth(path: Path, n: int) -> tuple[float, int]:
    from fmpy import extract

    from fdf_fmu.masters.fmpy_host import FmuInstance
    unzipped = extract(str(path), tempfile.mkdtemp(prefix="fdf_bench_memory_"))

    def cycle(name):
        inst = FmuInstance(path, name, unzipped=unzipped)
        inst.initialize(0.0)
        inst.close()

    for k in range(20):
        cycle(f"warm{k}")
    gc.collect()
    r0, p0 = rss_mb(), len(sys.path)
    for k in range(n):
        cycle(f"i{k}")
    gc.collect()
    shutil.rmtree(unzipped, ignore_errors=True)
    return rss_mb() - r0, len(sys.path) - p0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=500)
    args = ap.parse_args(argv)
    from fmpy import read_model_description

    from fdf_fmu.detector import load_detector
    from fdf_fmu.fmu import build_passthrough_fmu
    from fdf_fmu.masters.fmpy_master import build_fmus
    with tempfile.TemporaryDirectory() as tmp:
        fmus = build_fmus(load_detector(), 0.01, Path(tmp) / "dist")
        md = read_model_description(str(fmus.filter))
        n_in = sum(v.causality == "input" for v in md.modelVariables)
        n_out = sum(v.causality == "output" for v in md.modelVariables)
        floor = build_passthrough_fmu(n_in, n_out, Path(tmp) / "floor")
        print(f"{args.instances} instances created and freed, after 20 warm-up ones:")
        for label, path in (("filter FMU (pythonfmu)", fmus.filter),
                            ("pass-through (pythonfmu floor)", floor),
                            ("plant FMU (C, fmpy floor)", fmus.plant)):
            mb, paths = growth(path, args.instances)
            print(f"  {label:32s} RSS {mb:+7.2f} MB ({mb / args.instances * 1e3:6.1f} KB "
                  f"each), sys.path {paths:+d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
