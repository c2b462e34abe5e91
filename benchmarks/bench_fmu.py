"""Microseconds per communication step of the filter FMU, its pythonfmu floor, the
in-process kernel and the C plant FMU, measured side by side in one run.

    python benchmarks/bench_fmu.py [--steps 1500] [--repeats 7]

(a) the filter FMU (pythonfmu) in an fmpy ``FMU2Slave`` loop: setReal(u, y), doStep,
    getReal / getInteger / getBoolean of every output;
(b) the bare pythonfmu pass-through FMU with the same numbers of inputs and outputs
    (every output Real, read in one getReal) in the same loop: the floor;
(c) the in-process kernel, ``DetectorKernel.step(u, y, h)``, and the same split into
    the steps before isolation and those with the fault-degree estimator running;
(d) the C plant FMU in the same loop: setReal(u), doStep, getReal(y).

Inputs are the paper scenario's commands and noisy measurements, so the filter does
its real work (the fault is detected and estimated within the run).  Each repetition
runs (a), (b), (c), (d) one after the other on fresh instances (FMU loading and
initialisation excluded); the numbers are medians over the repetitions.  FMU builds
happen once, before timing, in a temporary folder.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path


def _slave(path: Path, name: str):
    """An initialised instance of the project's fmpy host."""
    from fdf_fmu.masters.fmpy_host import FmuInstance
    inst = FmuInstance(path, name, logging_on=False)
    inst.initialize(0.0)
    return inst


def _outputs(inst, vtype):
    return [v.valueReference for v in inst.outputs_by_type()[vtype]]


def _loop(slave, in_vrs, inputs, h, reals, ints, bools) -> float:
    """Seconds for len(inputs) steps of set inputs / doStep / get outputs."""
    f = slave.fmu
    t = 0.0
    start = time.perf_counter()
    for k in range(len(inputs)):
        f.setReal(in_vrs, inputs[k])
        f.doStep(t, h)
        if reals:
            f.getReal(reals)
        if ints:
            f.getInteger(ints)
        if bools:
            f.getBoolean(bools)
        t += h
    return time.perf_counter() - start


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500, help="steps per repetition (<= 1500)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--compare-with", type=Path, default=None, metavar="FMU",
                    help="another filter FMU (e.g. built from an earlier commit) timed in the "
                         "same loop, interleaved")
    args = ap.parse_args(argv)

    from fdf_fmu.masters.fmpy_master import build_fmus
    from fdf_fmu.detector import load_detector
    from fdf_fmu.fmu import build_passthrough_fmu
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.masters.inprocess import run_scenario

    detector = load_detector()
    sc = paper_scenario()
    h = sc.step_size
    ref = run_scenario(sc, detector)  # commands and noisy measurements of the paper flight
    n = min(args.steps, len(ref.t))
    U, Y = ref.u[:n], ref.y[:n]
    m, p = U.shape[1], Y.shape[1]

    tmp = Path(tempfile.mkdtemp(prefix="fdf_bench_fmu_"))
    try:
        fmus = build_fmus(detector, h, tmp)
        probe = _slave(fmus.filter, "probe")
        f_reals, f_ints, f_bools = (_outputs(probe, "Real"), _outputs(probe, "Integer"),
                                    _outputs(probe, "Boolean"))
        f_in_names = [f"u[{j + 1}]" for j in range(m)] + [f"y[{k + 1}]" for k in range(p)]
        f_in = [probe.vr[v] for v in f_in_names]
        probe.close()
        n_out = len(f_reals) + len(f_ints) + len(f_bools)
        floor_path = build_passthrough_fmu(m + p, n_out, tmp)

        filt_inputs = [list(U[k]) + list(Y[k]) for k in range(n)]
        plant_inputs = [list(U[k]) for k in range(n)]
        times = {"a": [], "b": [], "c": [], "d": [], "c0": [], "c1": []}
        for rep in range(args.repeats):
            s = _slave(fmus.filter, f"filter{rep}")
            times["a"].append(_loop(s, f_in, filt_inputs, h, f_reals, f_ints, f_bools))
            s.close()
            if args.compare_with:
                s = _slave(args.compare_with, f"other{rep}")
                times.setdefault("e", []).append(_loop(
                    s, [s.vr[v] for v in f_in_names], filt_inputs, h, _outputs(s, "Real"),
                    _outputs(s, "Integer"), _outputs(s, "Boolean")))
                s.close()
            s = _slave(floor_path, f"floor{rep}")
            pin = [s.vr[f"in[{i + 1}]"] for i in range(m + p)]
            times["b"].append(_loop(s, pin, filt_inputs, h, _outputs(s, "Real"), [], []))
            s.close()
            kernel = detector.kernel(h)
            clock = time.perf_counter
            split = [0.0, 0.0]  # before isolation, estimator running
            counts = [0, 0]
            start = clock()
            for k in range(n):
                t0 = clock()
                o = kernel.step(U[k], Y[k], h)
                active = int(o.isolated_surface > 0)
                split[active] += clock() - t0
                counts[active] += 1
            times["c"].append(clock() - start)
            times["c0"].append(split[0] / max(counts[0], 1))
            times["c1"].append(split[1] / max(counts[1], 1))
            s = _slave(fmus.plant, f"plant{rep}")
            pu = [s.vr[f"u[{j + 1}]"] for j in range(m)]
            py = [s.vr[f"y[{k + 1}]"] for k in range(p)]
            times["d"].append(_loop(s, pu, plant_inputs, h, py, [], []))
            s.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    per = {k: (1 if k in ("c0", "c1") else n) for k in times}
    us = {k: 1e6 * statistics.median(v) / per[k] for k, v in times.items()}
    spread = {k: 1e6 * (max(v) - min(v)) / per[k] for k, v in times.items()}
    labels = {"a": "filter FMU (pythonfmu) in fmpy loop",
              "b": f"pass-through pythonfmu floor ({m + p} in / {n_out} out)",
              "c": "in-process kernel DetectorKernel.step",
              "d": "C plant FMU in fmpy loop"}
    print(f"{n} steps x {args.repeats} interleaved repetitions, median (max - min) per step")
    for k in "abcd":
        print(f"  ({k}) {labels[k]:<46s} {us[k]:8.1f} us  ({spread[k]:.1f})")
        if k == "c":
            for j, what in (("c0", "before isolation"), ("c1", "estimator running")):
                print(f"      {'kernel step, ' + what:<46s} {us[j]:8.1f} us  ({spread[j]:.1f})")
    print(f"  filter FMU / pythonfmu floor       {us['a'] / us['b']:6.2f} x   (goal <= 3 x)")
    print(f"  kernel share of the filter FMU step {100 * us['c'] / us['a']:5.1f} %")
    print(f"  FMU overhead over the kernel        {us['a'] - us['c']:6.1f} us per step")
    print(f"  filter FMU / C plant FMU           {us['a'] / us['d']:6.2f} x")
    if "e" in us:
        print(f"  (e) {str(args.compare_with)[-46:]:<46s} {us['e']:8.1f} us  ({spread['e']:.1f})")
        print(f"  filter FMU / compared FMU           {us['a'] / us['e']:6.2f} x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
