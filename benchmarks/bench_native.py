"""The native filter FMU's cost per step, side by side (ratios from one run, no asserts).

* in an fmpy loop (setReal of u and y, doStep, getReal/getInteger/getBoolean of every
  recorded output): the native filter FMU, the C plant FMU (setReal u, doStep, getReal
  y) and the pythonfmu filter FMU on the paper flight's inputs;
* in the plain C host (tests/c_host/native_host.c): median over flights of the
  processor time per step, the estimator running after the isolation;
* the floor: the flops of one step counted from the C loops' dimensions.

Run: ``PYTHONPATH=$PWD python benchmarks/bench_native.py``.
"""

import json
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def _loop(fmu, names_in, U, Y, outputs, h):
    from fdf_fmu.masters.fmpy_host import FmuInstance
    with FmuInstance(fmu, "bench", logging_on=False) as inst:
        inst.initialize(0.0)
        vin = [inst.vr[n] for n in names_in]
        groups = {t: [inst.vr[n] for n in outputs.get(t, [])] for t in ("Real", "Integer", "Boolean")}
        X = np.concatenate((U, Y), axis=1)[:, :len(vin)].tolist()
        f = inst.fmu
        t0 = time.perf_counter()
        for k, x in enumerate(X):
            f.setReal(vin, x)
            f.doStep(k * h, h)
            f.getReal(groups["Real"])
            if groups["Integer"]:
                f.getInteger(groups["Integer"])
                f.getBoolean(groups["Boolean"])
        return (time.perf_counter() - t0) / len(X)


def _flops(d) -> int:
    """Multiply-adds of one step of the seed's stages as 2 flops each (product, mean
    squares, estimator, check)."""
    n, mu, my, nf, q, v = d.n, d.mu, d.my, d.nf, d.q, d.vmax
    nrow, ncol = nf * n + nf * my + 2 * q, nf * n + mu + my
    align = (3 * n + mu + 4 * my) * (3 * n + 2 * mu + 2 * my)
    est = my * (n * (v + 2)) + my * (v + 2) ** 2 + n * n * (v + 1)
    return 2 * (nrow * ncol + align + est) + 10 * q


def _diagnosis_flops(dm) -> tuple:
    """Multiply-adds (2 flops each) of the diagnosis: every step (innovation, rows, block
    sums, observer and signatures), and every evaluation (once per block: the block
    added to every window and the estimation window, and every window's elimination by
    LU and its hypotheses), as counted from the C loops."""
    na, my, q, M, L = dm.na, dm.my, dm.q, dm.n_windows, dm.interval_steps
    mu, nsig = dm.Gam.shape[1], dm.n_sig_nuisance + dm.q
    nx, nn = nsig + 1, dm.n_nuisance
    # the model's state rate (latencies, actuator time scales), its output rate, and the
    # actuator time-scale drives
    lag = (na * (na + mu) if dm.n_lag_out or dm.n_act else 0) + \
        (my * na if dm.n_lag_out else 0) + dm.n_act * na * na
    per_step = (my * (na + mu) + my * na * nsig + my * my * nx + lag
                + na * nx * my + nx * (nx + 1) // 2 * my + na * (na + mu + my)
                + na * na * nsig
                # the block's free-response rows W C Pi, their Gram, Pi' = G Pi
                + my * na * na + na * (na + 1) // 2 * my + na ** 3)
    per_window = 3 * na ** 3 + 2 * na * na * nx + nx * nx
    # the LU carries the signatures, the innovation and a unit vector per penalised
    # nuisance (for the priors' share of the effective degrees of freedom) as right-hand
    # sides
    rhs = q + 1 + dm.n_lag_in + dm.n_lag_out + dm.n_act
    solve = nn ** 3 // 3 + nn * nn * rhs + (q + 1) ** 2 * nn + 10 * len(dm.hyps)
    per_eval = (M + 1) * per_window + M * solve
    return 2 * per_step, 2 * per_eval, L


def main():
    from c_hosts import compile_c_host
    from fdf_fmu.detector import load_detector
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.fmu.interface import output_variable_names
    from fdf_fmu.fmu.native import build_native_fmu
    from fdf_fmu.masters.fmpy_master import build_fmus
    from fdf_fmu.masters.inprocess import run_scenario
    from fdf_fmu.runtime import build_spec
    import test_native_fmu as t

    det = load_detector()
    h = 0.01
    sc = paper_scenario()
    flight = run_scenario(sc, det)
    U, Y = flight.u, flight.y
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fmus = build_fmus(det, h, tmp)
        spec = json.loads(json.dumps(build_spec(det.model, det.bank, det.settings, h)))
        native = build_native_fmu(spec, tmp)
        import fmpy
        md = fmpy.read_model_description(str(native))
        types = {v.name: v.type for v in md.modelVariables}
        rec = output_variable_names(U.shape[1], len([v for v in types if v.startswith("residual[")]))
        outputs = {}
        for name in rec:
            outputs.setdefault(types[name], []).append(name)
        names_in = [f"u[{j + 1}]" for j in range(U.shape[1])] + [f"y[{j + 1}]" for j in range(Y.shape[1])]
        per = {"native filter": _loop(native, names_in, U, Y, outputs, h),
               "C plant": _loop(fmus.plant, names_in[:U.shape[1]], U, Y,
                                {"Real": [f"y[{j + 1}]" for j in range(Y.shape[1])]}, h),
               "pythonfmu filter": _loop(fmus.filter, names_in, U, Y, outputs, h)}
        unpacked = tmp / "u"
        with zipfile.ZipFile(native) as zf:
            zf.extractall(unpacked)
        host = compile_c_host("native_host.c", tmp / "host")
        nat = {"fmu": native, "dir": unpacked, "md": md, "guid": md.guid, "out": tmp}
        _, stdout = t._replay(host, nat, U[None].repeat(20, 0), Y[None].repeat(20, 0))
        host_ns = float(stdout.split()[-1])
    print("per step in an fmpy loop (paper flight, 1500 steps):")
    for k, s in per.items():
        print(f"  {k:18s} {s * 1e6:8.2f} us")
    print(f"  native / C plant        {per['native filter'] / per['C plant']:.2f}x")
    print(f"  pythonfmu / native      {per['pythonfmu filter'] / per['native filter']:.1f}x")
    d = det.kernel(h)._cache[h]  # noqa: SLF001 - the dimensions of the shipped design
    fl = _flops(d)
    step_fl, eval_fl, L = _diagnosis_flops(det.kernel(h)._context(h).dm)  # noqa: SLF001
    mean_fl = fl + step_fl + eval_fl / L
    print(f"C host, median over 20 flights of the mean time per step: {host_ns / 1e3:.2f} us")
    print(f"flops per step: seed stages {fl}, diagnosis {step_fl} every step + {eval_fl} "
          f"every {L} steps; mean {mean_fl:.0f} (a 10 GFLOP/s core would need "
          f"{mean_fl / 10e9 * 1e9:.0f} ns)")


if __name__ == "__main__":
    main()
