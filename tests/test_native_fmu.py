"""The native (generated C) filter FMU, back to back against the runtime kernel.

The kernel is the model, the C the generated code: same inputs, every output compared
(relative to the signal's scale), every decision identical.  Importers: fmpy (FMU2Slave
through the co-simulation master, simulate_fmu, validate), the plain C host
``tests/c_host/native_host.c`` (linux64, and win64 under wine), valgrind and an
ASan/UBSan build of host and FMU, FMI Library (``tests/c_host/fmil_filter_host.c``,
built with ``tests/fmil.py``) and libcosim (libcosimpy, with the plant FMU).
"""

import json
import re
import shutil
import struct
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")

from fdf_fmu.fmu.interface import NO_ESTIMATE, decode_outputs, output_variable_names  # noqa: E402
from fdf_fmu.fmu.native import NativeBuildError, build_native_fmu  # noqa: E402
from fdf_fmu.runtime import build_spec  # noqa: E402

from c_hosts import C_HOST, FMPY_C, compile_c_host  # noqa: E402
from fmu_checks import (assert_continuity_at_clock_time, assert_outputs_current_follows_the_samples,  # noqa: E402
                        fmutool_check, resealed)

H = 0.01
TOL = 1e-9
DECISIONS = ("alarm", "fault_detected", "isolated_surface", "fault_degree_status", "diagnosis",
             "damaged", "candidate")


def _spec(det, h=H) -> dict:
    """The detector's build spec as the FMU's resources hold it (through JSON)."""
    return json.loads(json.dumps(build_spec(det.model, det.bank, det.settings, h)))


@pytest.fixture(scope="module")
def native(detector, tmp_path_factory):
    """The native FMU (designs for 0.01 and 0.02 s), unpacked, with its GUID."""
    out = tmp_path_factory.mktemp("native")
    spec = _spec(detector)
    fmu = build_native_fmu(spec, out, steps=[H, 2 * H])
    unpacked = out / "unpacked"
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(unpacked)
    md = fmpy.read_model_description(str(fmu))
    return {"fmu": fmu, "dir": unpacked, "md": md, "guid": md.guid, "out": out, "spec": spec}


@pytest.fixture(scope="module")
def host(native):
    return compile_c_host("native_host.c", native["out"] / "native_host")


def _vrs(md):
    by_name = {v.name: v for v in md.modelVariables}
    inputs = [v.valueReference for v in md.modelVariables if v.causality == "input"]
    outs = [by_name[n] for n in output_variable_names(
        sum(1 for v in md.modelVariables if v.name.startswith("alarm[")),
        sum(1 for v in md.modelVariables if v.name.startswith("residual[")))]
    groups = {t: [v for v in outs if v.type == t] for t in ("Real", "Integer", "Boolean")}
    return inputs, groups


def _replay(host, native, U, Y, h=H, library=None, runner=(), probe=False):
    """Fly every flight (U, Y: (B, N, m)) through the C host; decoded outputs per flight
    (and with ``probe``, on a library built with -DGLUE_PROBE, the probe's values
    (B, N, 3): diagnosis score and fit, the seed's latched isolation in bank order)."""
    inputs, groups = _vrs(native["md"])
    B, N = U.shape[:2]
    work = native["out"]
    blob = struct.pack("<6id", B, N, len(inputs), *(len(groups[t]) for t in
                                                   ("Real", "Integer", "Boolean")), h)
    for vrs in [inputs] + [[v.valueReference for v in groups[t]]
                           for t in ("Real", "Integer", "Boolean")]:
        blob += struct.pack(f"<{len(vrs)}I", *vrs)
    blob += np.ascontiguousarray(np.concatenate((U, Y), axis=2), "<f8").tobytes()
    (work / "flights.bin").write_bytes(blob)
    lib = library or native["dir"] / "binaries/linux64/FaultDetectionFilterNative.so"
    proc = subprocess.run([*runner, str(host), "probe" if probe else "replay", str(lib),
                           native["guid"],
                           str(work / "flights.bin"), str(work / "out.bin")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    names = [v.name for t in ("Real", "Integer", "Boolean") for v in groups[t]]
    extra = 3 if probe else 0
    raw = np.fromfile(work / "out.bin", "<f8").reshape(B, N, 1 + len(names) + extra)
    assert np.all(raw[:, :, 0] == 0), "a doStep did not return fmi2OK"
    outs = [decode_outputs({n: raw[b, :, 1 + i] for i, n in enumerate(names)})
            for b in range(B)]
    if probe:
        return outs, proc.stdout, raw[:, :, 1 + len(names):]
    return outs, proc.stdout


def _worst(ref: dict, got, names=None) -> dict:
    """Largest difference of every signal relative to its scale; decisions exactly."""
    out = {}
    for k in names or ref:
        r, g = np.asarray(ref[k], float), np.asarray(getattr(got, k), float)
        assert r.shape == g.shape, k
        assert np.array_equal(np.isnan(r), np.isnan(g)), f"{k}: NaN at different steps"
        d = np.where(np.isnan(r), 0.0, np.abs(r - g))
        scale = max(float(np.nanmax(np.abs(r))) if np.any(np.isfinite(r)) else 0.0, 1e-300)
        out[k] = float(d.max()) / scale if d.size else 0.0
    return out


def _flights(detector, scenarios):
    """Inputs, outputs and the kernel's recorded flights (one batch: the kernel's batched
    and single runs agree, tests/test_kernel.py::test_batch_equals_single_runs)."""
    from fdf_fmu.flight.plant import flight_data
    from fdf_fmu.masters.inprocess import run_batch
    _, U, _, Y, _ = flight_data(scenarios, detector)
    return U, Y, run_batch(scenarios, detector, record=True)


def test_paper_flight_through_fmpy_agrees_with_the_kernel(native, detector):
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.fmu.plant import build_plant_fmu
    from fdf_fmu.masters.fmpy_master import FMUPaths, run_cosim
    from fdf_fmu.masters.inprocess import run_scenario
    sc = paper_scenario()
    plant = build_plant_fmu(detector.model, native["out"])
    res = run_cosim(sc, detector, fmus=FMUPaths(plant, native["fmu"]))
    ref = run_scenario(sc, detector)
    worst, ratio = _run_agreement(res, ref)
    print("paper flight, worst relative difference per signal:", worst, "|dZ|/std", ratio)
    assert max(worst.values()) <= TOL, worst
    assert ratio <= 1e-6
    for key in ("detection_time", "isolation_time", "isolated_surface", "fault_degree_status"):
        assert res.summary[key] == ref.summary[key], key
    assert res.summary["isolated_surface"] == "left_horizontal_tail"


def _run_agreement(res, ref):
    """A master's flight result against the kernel's (run_scenario): decisions identical
    (asserted); (worst relative difference per signal, degrees where valid, and the
    worst |dZ| / std)."""
    worst = {}
    for k in res.signals:
        if k in ref.signals and k not in DEGREES:
            r, g = np.asarray(ref.signals[k], float), np.asarray(res.signals[k], float)
            assert np.array_equal(np.isnan(r), np.isnan(g)), k
            if k in DECISIONS:
                assert np.array_equal(r, g), f"decision {k} differs"
            d = np.where(np.isnan(r), 0, np.abs(r - g))
            worst[k] = float(d.max()) / max(float(np.nanmax(np.abs(r))), 1e-300)
    deg, ratio = _degree_agreement(ref.signals, _Signals(res.signals))
    worst.update(deg)
    return worst, ratio


class _Signals:
    """Recorded signals (a dict) read as attributes, like decoded outputs."""

    def __init__(self, signals):
        self.__dict__.update({k: np.asarray(v) for k, v in signals.items()})


#: The degrees and their standard errors are compared where the estimate is reported
#: valid (status 2 or 3): before, a young estimation window's nuisance block is
#: conditioned only by the kernel's relative ridge (1e-10), so round-off in the order of
#: the sums (LAPACK's blocked LU against the C's) is amplified up to 1e10 -- there they
#: must agree to 1e-6 of their own standard error, far below any statistical meaning.
#: The detectable degrees likewise, each to 1e-6 of itself (:func:`_detectable_agreement`).
DEGREES = ("fault_degree", "fault_degree_std", "detectable_degree")


def _degree_agreement(ref, got):
    """(worst relative difference of the degrees and stds at valid steps, worst
    |dZ| / std at every estimated step)."""
    z, s = np.asarray(ref["fault_degree"]), np.asarray(ref["fault_degree_std"])
    valid = np.asarray(ref["fault_degree_status"]) >= 2
    worst = {}
    for k, r in (("fault_degree", z), ("fault_degree_std", s)):
        g = getattr(got, k)
        assert np.array_equal(np.isnan(r), np.isnan(g)), f"{k}: NaN at different steps"
        d = np.where(valid, np.abs(r - g), 0.0)
        worst[k] = float(d.max()) / max(float(np.max(np.abs(np.where(valid, r, 0.0)))), 1e-300)
    est = np.isfinite(s)
    ratio = np.abs(z - got.fault_degree)[est] / s[est]
    _detectable_agreement(ref, got)
    return worst, float(ratio.max()) if ratio.size else 0.0


def _detectable_agreement(ref, got) -> None:
    """The detectable degrees, each to 1e-6 of itself (NaN at the same steps): a degree
    is ``√(threshold (1 + κ² E) / M_ii)``, and ``M_ii``, a signature's energy left after
    the nuisances, is known to round-off over the fraction of its energy left (below
    1e-8 for a surface a window barely moves, or one whose signature the free response
    nearly explains), far below any statistical meaning."""
    r, g = np.asarray(ref["detectable_degree"]), np.asarray(got.detectable_degree)
    assert np.array_equal(np.isnan(r), np.isnan(g)), "detectable_degree: NaN at different steps"
    finite = np.isfinite(r)
    rel = np.abs(r[finite] - g[finite]) / r[finite]
    assert rel.size == 0 or rel.max() <= 1e-6, float(rel.max())


def _back_to_back(refs, got) -> tuple[int, dict, float]:
    """(decision mismatches, worst relative difference per signal, worst |dZ| / std) of
    the kernel's flights against the C host's."""
    worst, mismatches, per_std = {}, 0, 0.0
    for ref, g in zip(refs, got):
        for k in DECISIONS:
            mismatches += int(not np.array_equal(np.asarray(ref.signals[k]), getattr(g, k)))
        names = [k for k in ref.signals if hasattr(g, k) and k not in DEGREES]
        deg, ratio = _degree_agreement(ref.signals, g)
        per_std = max(per_std, ratio)
        for k, v in {**_worst(ref.signals, g, names), **deg}.items():
            worst[k] = max(worst.get(k, 0.0), v)
    return mismatches, worst, per_std


#: Campaign flights of the back-to-back comparison: the default campaign's (every
#: surface, fault-free flights, the seed's grid) and the realism campaign's (double
#: faults, biases, unmodelled lag, latency and bias), spread evenly over each.
CAMPAIGN_SAMPLES = (("default", 60), ("realism", 40))


@pytest.mark.parametrize("name, k", CAMPAIGN_SAMPLES)
def test_campaign_flights_agree_with_the_kernel_in_the_c_host(native, host, name, k):
    from fdf_fmu.campaign.config import default_campaign_path, load_campaign
    from fdf_fmu.campaign.engine import campaign_detector, fmu_sample
    campaign = load_campaign(default_campaign_path().parent / f"{name}.toml")
    runs = fmu_sample(campaign, k)
    det = campaign_detector(campaign)
    assert _spec(det) == native["spec"], f"campaign {name}'s detector is not the FMU's"
    scenarios = [sc for _, _, sc in runs]
    assert len(scenarios) == k and len({sc.fault_surface for sc in scenarios}) == 6
    U, Y, refs = _flights(det, scenarios)
    got, _ = _replay(host, native, U, Y)
    mismatches, worst, per_std = _back_to_back(refs, got)
    print(f"{k} flights of campaign {name}: {mismatches} decision mismatches, worst "
          f"relative difference: {worst}; worst |dZ|/std: {per_std:.3g}")
    assert mismatches == 0
    assert max(worst.values()) <= TOL, worst
    assert per_std <= 1e-6
    # the flights are not trivial: nominal, single faults, several surfaces isolated
    codes = {int(c) for r in refs for c in np.asarray(r.signals["diagnosis"])}
    isolated = [int(np.asarray(r.signals["isolated_surface"])[-1]) for r in refs]
    assert {0, 1} <= codes and 0 in isolated and len(set(isolated)) >= 4, (codes, isolated)
    if name == "realism":
        assert any(sc.extra_faults for sc in scenarios) and 2 in codes


def _realism_flights():
    """Double faults and truth-plant effects the model does not contain (an actuator
    lag, a larger one, an undeclared sample of latency, a sensor bias, turbulence), and
    one fault-free flight of each, the paper flight and a fault-free one: the
    diagnosis's nominal, single, double-fault, ambiguous and mismatch paths."""
    from fdf_fmu.flight import paper_scenario
    pairs = [("left_horizontal_tail", "right_aileron"), ("right_horizontal_tail", "rudder"),
             ("left_aileron", "rudder"), ("right_horizontal_tail", "left_aileron")]
    out = [paper_scenario(amplitude=1.0, fault_surface=a, fault_degree=0.3,
                          extra_faults=((b, 0.3, 5.0),), seed=10 + k, name=f"double{k}")
           for k, (a, b) in enumerate(pairs)]
    effects = [{"actuator_lag": 0.02}, {"actuator_lag": 0.05}, {"measurement_delay": 0.01},
               {"sensor_bias": 0.004}, {"turbulence_rms": 0.03}]
    for k, e in enumerate(effects):
        out.append(paper_scenario(seed=20 + k, name=f"effect{k}", **e))
        out.append(paper_scenario(seed=30 + k, name=f"free{k}", fault_surface=None,
                                  fault_degree=0.0, **e))
    return out + [paper_scenario(name="paper"),
                  paper_scenario(name="free", fault_surface=None, fault_degree=0.0)]


@pytest.fixture(scope="module")
def probe_library(native):
    """The native FMU's own sources built with -DGLUE_PROBE (a test build: glue_probe
    reports the kernel's diagnostics that are no FMU variable)."""
    src = native["dir"] / "sources"
    lib = native["out"] / "native_probe.so"
    subprocess.run(["gcc", "-std=c99", "-shared", "-fPIC", "-O2", "-DGLUE_PROBE", f"-I{src}",
                    *map(str, sorted(src.glob("*.c"))), "-lm", "-o", str(lib)], check=True)
    return lib


def _kernel_diagnostics(detector, U, Y, h=H):
    """The kernel's diagnosis_score, diagnosis_fit and seed_isolated_surface (B, N, 3)."""
    B, N = U.shape[:2]
    kernel = detector.kernel(h, batch=B)
    out = np.empty((B, N, 3))
    for k in range(N):
        o = kernel.step_batch(U[:, k], Y[:, k], h)
        out[:, k] = np.stack((o.diagnosis_score, o.diagnosis_fit, o.seed_isolated_surface), 1)
    return out


def _diagnostics_agreement(ref, got) -> dict:
    """Worst relative difference of the score and the fit (NaN at the same steps), and
    the seed's isolation exactly."""
    assert np.array_equal(ref[..., 2], got[..., 2]), "seed_isolated_surface differs"
    worst = {}
    for i, k in enumerate(("diagnosis_score", "diagnosis_fit")):
        r, g = ref[..., i], got[..., i]
        assert np.array_equal(np.isnan(r), np.isnan(g)), f"{k}: NaN at different steps"
        d = np.where(np.isnan(r), 0.0, np.abs(r - g))
        worst[k] = float(d.max()) / max(float(np.nanmax(np.abs(r))), 1e-300)
    return worst


def test_double_faults_and_unmodelled_effects_agree_with_the_kernel(native, host, detector,
                                                                    probe_library):
    scenarios = _realism_flights()
    U, Y, refs = _flights(detector, scenarios)
    got, _, probed = _replay(host, native, U, Y, library=probe_library, probe=True)
    worst = _diagnostics_agreement(_kernel_diagnostics(detector, U, Y), probed)
    mismatches, signals, per_std = _back_to_back(refs, got)
    worst.update(signals)
    print(f"{len(scenarios)} double-fault and effect flights: {worst}; |dZ|/std {per_std:.3g}")
    assert mismatches == 0
    assert max(worst.values()) <= TOL and per_std <= 1e-6
    codes = {int(c) for r in refs for c in np.asarray(r.signals["diagnosis"])}
    assert {0, 1, 2, 3, 4} <= codes, codes  # every diagnosis, ambiguity and mismatch too
    assert any(np.asarray(r.signals["candidate"]).any() for r in refs)
    assert np.isfinite(probed[..., :2]).any() and probed[..., 2].max() > 0


@pytest.fixture(scope="module")
def effects_detector(detector):
    """The fighter with modelled actuators (inputs are commands: first order, the rudder
    second order; their time-scale errors estimated as nuisances) and a declared latency
    of 2 samples on every output but p."""
    from dataclasses import replace
    from fdf_fmu.model import model_from_dict
    d = {**detector.model.to_dict(), "inputs_are": "commands",
         "actuators": {"default": {"time_constant": 0.04},
                       "rudder": {"natural_frequency": 40.0, "damping": 0.7}},
         "measurement_delay": {"default": 0.02, "p": 0.0}}
    return replace(detector.with_settings(actuator_nuisance_std=0.2), model=model_from_dict(d))


def _built_linux64(det, out):
    """The detector's native FMU for linux64 only, unpacked in ``out``."""
    fmu = build_native_fmu(_spec(det), out, platforms=["linux64"])
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(out / "unpacked")
    md = fmpy.read_model_description(str(fmu))
    return {"fmu": fmu, "dir": out / "unpacked", "md": md, "guid": md.guid, "out": out}


def _agree(host, built, det, scenarios) -> list:
    """Replay the flights through the C host: decisions equal to the kernel's, reals
    within TOL (young windows' degrees by |ΔZ|/std); the kernel's results."""
    U, Y, refs = _flights(det, scenarios)
    got, _ = _replay(host, built, U, Y)
    worst = {}
    for ref, g in zip(refs, got):
        for k in DECISIONS:
            assert np.array_equal(np.asarray(ref.signals[k]), getattr(g, k)), k
        names = [k for k in ref.signals if hasattr(g, k) and k not in DEGREES]
        deg, ratio = _degree_agreement(ref.signals, g)
        assert ratio <= 1e-6
        for k, v in {**_worst(ref.signals, g, names), **deg}.items():
            worst[k] = max(worst.get(k, 0.0), v)
    print(worst)
    assert max(worst.values()) <= TOL, worst
    return refs


@pytest.fixture(scope="module")
def native_effects(effects_detector, tmp_path_factory):
    return _built_linux64(effects_detector, tmp_path_factory.mktemp("native_effects"))


def test_actuators_and_declared_latency_agree_with_the_kernel(native_effects, host,
                                                              effects_detector):
    """The C's actuator line (the bank on the modelled positions, the diagnosis on the
    commands) and delay line against the kernel's, on flights whose plant has the same
    actuators and latency."""
    from fdf_fmu.flight import paper_scenario
    delay = tuple(0.0 if n == "p" else 0.02 for n in effects_detector.model.output_names)
    scenarios = [paper_scenario(measurement_delay=delay, seed=s, fault_surface=f,
                                fault_degree=0.0 if f is None else 0.25, name=f"fx{s}")
                 for s, f in ((1, "left_horizontal_tail"), (2, "rudder"), (3, None))]
    refs = _agree(host, native_effects, effects_detector, scenarios)
    assert int(np.asarray(refs[0].signals["diagnosis"])[-1]) == 1  # a fault was named


def test_without_lag_nuisances_and_with_own_degree_weights_agrees(detector, host,
                                                                 tmp_path):
    """No lag nuisances (no penalised column: every nuisance a full parameter, the C's
    unit right-hand sides none) and uneven degree weights: the C against the kernel."""
    from fdf_fmu.flight import paper_scenario
    det = detector.with_settings(lag_nuisances=0,
                                 degree_model_error_weights=(0.5, 1.0, 2.0, 1.5, 0.8))
    scenarios = [paper_scenario(seed=s, fault_surface=f, name=f"nl{s}")
                 for s, f in ((4, "left_horizontal_tail"), (5, "rudder"))]
    refs = _agree(host, _built_linux64(det, tmp_path), det, scenarios)
    assert [int(np.asarray(r.signals["diagnosis"])[-1]) for r in refs] == [1, 1]


def test_a_budget_growing_over_the_window_life_agrees(detector, host, tmp_path):
    """``consistency_budget_exponent``: young windows get less of the budget than old
    ones.  On a flight with an unmodelled 50 ms actuator lag that changes the outcome
    sequence (an ambiguity the flat budget does not give, measured), and the C agrees."""
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.masters.inprocess import run_scenario
    sc = paper_scenario(seed=21, actuator_lag=0.05, name="lag")
    det = detector.with_settings(consistency_budget=0.2, consistency_budget_exponent=8.0)
    flat = run_scenario(sc, detector.with_settings(consistency_budget=0.2))
    (ref,) = _agree(host, _built_linux64(det, tmp_path), det, [sc])
    codes = np.asarray(ref.signals["diagnosis"])
    assert not np.array_equal(codes, np.asarray(flat.signals["diagnosis"]))
    assert 4 in codes  # a model mismatch among them


def test_a_standing_fault_that_still_fits_is_kept_in_the_c_too(detector, host, tmp_path):
    """A standing fault is not withdrawn to model mismatch by a window whose no-fault
    residual misfits while the fault's own hypothesis fits it
    (``test_diagnosis.py::test_a_standing_fault_that_still_fits_is_not_withdrawn_to_mismatch``,
    whose flight and detector these are): the C takes the same path."""
    from test_diagnosis import _energy_rich_rudder_flight
    sc = _energy_rich_rudder_flight()
    det = detector.with_settings(turbulence_rms=np.deg2rad(2.0))
    (ref,) = _agree(host, _built_linux64(det, tmp_path), det, [sc])
    codes = np.asarray(ref.signals["diagnosis"])
    first = int(np.argmax(codes == 1))
    assert first > 0 and np.all(codes[first:] == 1)


def test_a_refuted_hypothesis_is_not_adopted_again_in_the_c_too(native, host, detector):
    """The refutation of a withdrawn fault
    (``test_diagnosis.py::test_a_hypothesis_the_data_contradicted_is_not_adopted_again``,
    whose recording this is): the C's diagnosis and damaged flags step for step as the
    kernel's, ending model mismatch."""
    from test_diagnosis import _roll_rate_in_the_wrong_unit
    sc, U, Y = _roll_rate_in_the_wrong_unit(detector)
    (got,), _ = _replay(host, native, U, Y)
    k = detector.kernel(sc.step_size, batch=1)
    outs = [k.step(U[0, i], Y[0, i], sc.step_size) for i in range(U.shape[1])]
    codes = np.array([int(o.diagnosis) for o in outs])
    assert 2 in codes or 1 in codes
    assert codes[-1] == 4
    assert np.array_equal(np.asarray(got.diagnosis), codes)
    damaged = np.zeros((len(outs), detector.model.n_inputs), bool)  # bank -> input order
    for j, name in enumerate(detector.bank.surfaces):
        damaged[:, detector.model.input_index(name)] = [o.damaged[j] for o in outs]
    assert damaged.any() and np.array_equal(np.asarray(got.damaged, bool), damaged)


def test_a_fault_named_after_the_surfaces_stopped_gets_its_degree_in_the_c_too(native, host,
                                                                              detector):
    """The estimation window's takeover of an older window that holds the evidence
    (``test_diagnosis.py::test_a_fault_named_after_the_surfaces_stopped_still_gets_its_degree``,
    whose flights these are): the C takes it at the same evaluation."""
    from test_diagnosis import _late_pitch_doublet_flights
    refs = _agree(host, native, detector, _late_pitch_doublet_flights())
    i = detector.model.input_index("left_horizontal_tail")
    for ref in refs:
        assert np.isfinite(np.asarray(ref.signals["fault_degree"])[-1, i])


def test_an_ambiguity_its_estimation_window_resolves_is_resolved_in_the_c_too(host, tmp_path):
    """The estimation window judged as a diagnosis window
    (``test_diagnosis.py::test_an_ambiguity_its_estimation_window_resolves_becomes_the_single``,
    whose flight and detector these are): the C resolves it at the same evaluation."""
    from test_diagnosis import _gentle_tail_in_turbulence
    sc, det = _gentle_tail_in_turbulence()
    (ref,) = _agree(host, _built_linux64(det, tmp_path), det, [sc])
    codes = np.asarray(ref.signals["diagnosis"])
    assert 3 in codes and codes[-1] == 1


def test_the_propagated_model_uncertainty_agrees_in_the_c(host, tmp_path, detector):
    """``degree_model_uncertainty``: the sensitivities, their sums per window and the
    degrees' standard errors in the C against the kernel's, on single and double faults
    with their own model draws, and a late pitch doublet (the estimation window's
    takeover); the standard errors are the propagated ones, not the noise's alone."""
    from dataclasses import replace
    from fdf_fmu.flight import Scenario, paper_scenario
    from test_diagnosis import _late_pitch_doublet_flights
    det = detector.with_settings(degree_model_error_level=0.0, degree_model_uncertainty=0.005)
    flights = [replace(paper_scenario(seed=31, name="paper"), duration=10.0),
               Scenario(manoeuvre="hard", duration=10.0, fault_surface="rudder",
                        fault_degree=0.3, fault_onset=2.0,
                        extra_faults=(("left_aileron", 0.3, 2.0),), noise=1.0,
                        uncertainty=0.005, seed=5, name="double")] + _late_pitch_doublet_flights((7,))
    refs = _agree(host, _built_linux64(det, tmp_path), det, flights)
    plain = detector.with_settings(degree_model_error_level=0.0, degree_model_uncertainty=0.0)
    from fdf_fmu.masters.inprocess import run_scenario
    wider = []
    for sc, ref in zip(flights, refs):
        std = np.asarray(ref.signals["fault_degree_std"])
        noise = np.asarray(run_scenario(sc, plain).signals["fault_degree_std"])
        both = np.isfinite(std) & np.isfinite(noise)
        assert both.any() and np.all(std[both] >= noise[both]), sc.name
        wider.append(bool(np.any(std[both] > 2.0 * noise[both])))
    assert wider[:2] == [True, True], wider  # the hard manoeuvres' model error dominates


@pytest.mark.parametrize("extra, cases, single", [
    ("spoiler", [(("aileron", 0.3), ("rudder", 0.3)), (("spoiler", 0.6),)], ("rudder", 0.3)),
    ("lower_rudder", [(("rudder", 0.3), ("lower_rudder", 0.4)), (("rudder", 0.42),)],
     ("aileron", 0.3))])
def test_an_impersonated_surface_is_ambiguous_in_the_c_too(host, tmp_path, extra, cases,
                                                          single):
    """The ganged plants (tests/ganged_surfaces.py): two damage cases a single surface
    and a pair (or a tied pair) share, and a single the others cannot impersonate, with
    the manoeuvre stopping before the end: the C's decisions are the kernel's (ambiguous
    standing after the motion, the distinct single named)."""
    from ganged_surfaces import ganged_detector, ganged_manoeuvre, ganged_scenario
    det, csv = ganged_detector(extra), ganged_manoeuvre(tmp_path, extra)
    scenarios = [ganged_scenario(csv, faults, seed=2 + k)
                 for k, faults in enumerate(cases + [(single,)])]
    refs = _agree(host, _built_linux64(det, tmp_path), det, scenarios)
    assert [int(np.asarray(r.signals["diagnosis"])[-1]) for r in refs] == [3, 3, 1]


def test_a_one_surface_bank_agrees_with_the_kernel(host, tmp_path):
    """The F-16 with a bank of its aileron alone (q = 1: one-element Gram blocks, no pair
    hypotheses): the C against the kernel."""
    from fdf_fmu.bank import FilterBank, FilterSpec
    from fdf_fmu.detector import Detector, load_detector
    from fdf_fmu.flight import Scenario
    f16 = load_detector("f16_lateral_502fts")
    det = Detector(f16.model, FilterBank((FilterSpec("aileron", ("aileron",), None),)),
                   f16.settings.for_surfaces(1))
    scenarios = [Scenario(manoeuvre=m, fault_surface=f, fault_degree=0.3, fault_onset=3.0,
                          duration=8.0, seed=s, name=f"q1-{s}")
                 for s, m, f in ((6, "hard", "aileron"), (7, "multisine", None))]
    refs = _agree(host, _built_linux64(det, tmp_path), det, scenarios)
    assert int(np.asarray(refs[0].signals["diagnosis"])[-1]) == 1  # the aileron named


def test_a_bad_sample_with_declared_latency_is_an_error(native_effects):
    """The delay line cannot skip a sample (as the kernel's skip refuses): fmi2Error."""
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst = _instance(native_effects)
    try:
        u = [inst.vr[f"u[{j}]"] for j in range(1, 6)]
        y = [inst.vr[f"y[{j}]"] for j in range(1, 6)]
        inst.call("setReal", u + y, [0.0] * 10)
        assert inst.status("doStep", 0.0, H) == OK
        inst.call("setReal", u + y, [0.0] * 9 + [float("nan")])
        assert inst.status("doStep", H, H) == ERROR
        assert "declared measurement delay" in inst.log_text()
    finally:
        inst.close()


def test_fmpy_validates_fmutool_checks_and_fmpy_simulates_it(native):
    from fmpy.validation import validate_fmu
    assert validate_fmu(str(native["fmu"])) == []
    fmutool_check(native["fmu"])
    res = fmpy.simulate_fmu(str(native["fmu"]), stop_time=0.5, output_interval=H,
                            output=["residual_time", "fault_detected", "rejected_samples"])
    assert np.allclose(res["residual_time"][1:], np.arange(len(res) - 1) * H)
    assert not res["fault_detected"].any() and not res["rejected_samples"].any()


def test_same_contract_as_the_pythonfmu_filter(native, fmus):
    py = fmpy.read_model_description(str(fmus.filter))
    nat = native["md"]
    fields = ("name", "valueReference", "type", "causality", "variability", "initial",
              "unit", "min", "max", "start")
    assert [tuple(getattr(v, f) for f in fields) for v in nat.modelVariables] == \
        [tuple(getattr(v, f) for f in fields) for v in py.modelVariables]
    # the same descriptions, but where the native FMU behaves otherwise: it refuses
    # another step size and another value of a setting that sizes its tables
    from fdf_fmu.runtime.settings import DIAGNOSIS_STRUCTURE
    for n, p in zip(nat.modelVariables, py.modelVariables):
        if n.name in DIAGNOSIS_STRUCTURE:
            assert n.description == p.description + (
                "; fixed when this FMU was built: another value is refused with fmi2Error "
                "(rebuild to change it)"), n.name
        elif n.name == "design_step_size":
            assert "re-discretised" in p.description and "refused" in n.description
        else:
            assert n.description == p.description, n.name
    # the start texts are the contract's values exactly (pythonfmu wrote 16 digits:
    # model_error_level was 1-2 ulp off the value the slave runs with)
    from fdf_fmu.fmu.interface import filter_interface
    from fdf_fmu.runtime import DetectorKernel
    contract = filter_interface(DetectorKernel.from_spec(native["spec"])).variables
    for v, c in zip(py.modelVariables, contract):
        if v.type == "Real" and v.start is not None:
            assert float(v.start) == float(c.start), v.name
    assert nat.coSimulation.canHandleVariableCommunicationStepSize  # two steps shipped
    import xml.etree.ElementTree as ET

    def categories(fmu):
        with zipfile.ZipFile(fmu) as zf:
            root = ET.fromstring(zf.read("modelDescription.xml"))
        return [(c.get("name"), c.get("description")) for c in root.iter("Category")]
    from fdf_fmu.fmu.interface import GLUE_LOG_CATEGORIES, LOG_CATEGORIES
    assert categories(native["fmu"]) == list(GLUE_LOG_CATEGORIES.items())
    assert categories(fmus.filter) == list(LOG_CATEGORIES.items())
    assert set(GLUE_LOG_CATEGORIES) <= set(LOG_CATEGORIES)
    # the glue logs under exactly the categories the C FMUs declare
    from fdf_fmu.fmu.native import _C_DIR
    glue = (_C_DIR / "fmi2_glue.c").read_text()
    names = re.search(r"category_names\[N_CATEGORIES\] = \{([^}]*)\}", glue).group(1)
    assert re.findall(r'"(\w+)"', names) == list(GLUE_LOG_CATEGORIES)


def _instance(native):
    from fdf_fmu.masters.fmpy_host import FmuInstance
    inst = FmuInstance(native["fmu"], "native")
    inst.initialize(0.0)
    return inst


def _initializing(native):
    """An instance in initialization mode (where start values are set)."""
    from fdf_fmu.masters.fmpy_host import FmuInstance
    inst = FmuInstance(native["fmu"], "native")
    inst.call("setupExperiment", None, 0.0)
    inst.call("enterInitializationMode")
    return inst


def test_other_step_sizes_are_refused_naming_the_allowed_ones(native):
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst = _instance(native)
    try:
        assert inst.status("doStep", 0.0, 2 * H) == OK  # the second shipped design
        assert inst.status("doStep", 2 * H, 0.015) == ERROR
        text = inst.log_text()
        assert "0.015" in text and "0.01" in text and "0.02" in text
        # the FMI error state: nothing steps until a reset
        assert inst.status("doStep", 2 * H, H) == ERROR
        assert "error state" in inst.log_text()
    finally:
        inst.close()


def test_bad_samples_are_skipped_with_a_warning_and_bad_parameters_refused(native):
    """A sample it cannot use is skipped (the step done without it) with fmi2Warning, so
    a master goes on; a refused parameter makes doStep fmi2Discard until it is set."""
    from fdf_fmu.masters.fmpy_host import DISCARD, ERROR, OK, WARNING
    inst = _instance(native)
    try:
        u = [inst.vr[f"u[{j}]"] for j in range(1, 6)]
        y = [inst.vr[f"y[{j}]"] for j in range(1, 6)]
        inst.call("setReal", u + y, [0.0] * 9 + [float("nan")])
        assert inst.status("doStep", 0.0, H) == WARNING
        assert "y[5]" in inst.log_text() and "finite" in inst.log_text()
        inst.call("setReal", u + y, [4.0] + [0.0] * 9)  # u[1] outside [-pi, pi]
        assert inst.status("doStep", H, H) == WARNING
        assert "plausible range" in inst.log_text()
        assert inst.read({"Integer": [v for v in inst.md.modelVariables
                                      if v.name == "rejected_samples"]}) == {"rejected_samples": 2}
        assert inst.status("setReal", [inst.vr["min_purity"]], [1.5]) == ERROR
        assert "min_purity" in inst.log_text() and "1.5" in inst.log_text()
        inst.call("setReal", u + y, [0.0] * 10)
        assert inst.status("doStep", 2 * H, H) == DISCARD  # refused until set validly
        inst.call("setReal", [inst.vr["min_purity"]], [0.9])
        assert inst.status("doStep", 3 * H, H) == OK
        assert inst.status("setReal", [inst.vr["window_time"]], [1.0]) == ERROR  # fixed
        assert inst.status("setReal", [inst.vr["residual_time"]], [1.0]) == ERROR  # output
    finally:
        inst.close()


def test_forged_state_is_refused(native):
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst = _instance(native)
    try:
        state = inst.call("getFMUstate")
        blob = bytearray(inst.call("serializeFMUstate", state))
        assert inst.status("deSerializeFMUstate", bytes(blob[:-8])) == ERROR
        # a header whose parameter value is not the one its filter state runs with
        at = bytes(blob).find(struct.pack("<d", 0.9))  # min_purity, first in the values
        assert at > 0
        forged = blob[:at] + struct.pack("<d", 0.95) + blob[at + 8:]
        assert inst.status("deSerializeFMUstate", bytes(forged)) == ERROR
        assert "digest mismatch" in inst.log_text()  # damaged: refused before any field
        assert inst.status("deSerializeFMUstate", resealed(forged)) == ERROR
        assert "min_purity" in inst.log_text() and "runs with" in inst.log_text()
        assert inst.status("deSerializeFMUstate", b"XXXX" + bytes(blob[4:])) == ERROR
        assert "bad header" in inst.log_text()
        restored = inst.call("deSerializeFMUstate", bytes(blob))
        assert inst.status("setFMUstate", restored) == OK
    finally:
        inst.close()


def test_damaged_state_bytes_are_refused(native):
    """A serialised state with any one byte of its payload changed is refused (digest),
    whatever the byte: most of a state is floats that every range check would pass."""
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst = _instance(native)
    try:
        blob = bytes(inst.call("serializeFMUstate", inst.call("getFMUstate")))
        rng = np.random.default_rng(20261224)
        for at in rng.integers(88, len(blob), 40):
            damaged = bytearray(blob)
            damaged[at] ^= 1 << int(rng.integers(8))
            assert inst.status("deSerializeFMUstate", bytes(damaged)) == ERROR, at
            assert "digest mismatch" in inst.log_text()
        assert inst.status("setFMUstate", inst.call("deSerializeFMUstate", blob)) == OK
    finally:
        inst.close()


def test_a_minimum_window_longer_than_the_window_is_refused(native):
    """A start value that would leave every flight nominal (no window ever evaluated):
    fmi2Error naming it and its value, as the kernel refuses it; a user found it
    accepted, every step fmi2OK and the fault never named."""
    from fdf_fmu.masters.fmpy_host import ERROR
    inst = _initializing(native)
    try:
        assert inst.status("setReal", [inst.vr["diagnosis_min_window"]], [3600.0]) == ERROR
        assert "no window would ever be evaluated" in inst.log_text() and "3600" in inst.log_text()
    finally:
        inst.close()


def test_skipped_samples_continue_as_the_kernels_skip(native, detector):
    """Samples refused by the FMU (fmi2Warning) are predicted over as the kernel's skip()
    does (the diagnosis's block goes to the windows first, then the open-loop step): the
    decisions and degrees that follow agree with the kernel's."""
    from fdf_fmu.flight import paper_scenario
    codes = _skips_agree(native, detector, paper_scenario())
    assert 1 in codes  # the fault was named after the skips


@pytest.fixture(scope="module")
def commands_detector(detector):
    """Inputs are commands, no declared latency (so samples can be skipped): a
    first-order, a biproper, a second-order actuator and an input without one; the
    actuators' time-scale errors estimated."""
    from dataclasses import replace
    from fdf_fmu.model import model_from_dict
    d = {**detector.model.to_dict(), "inputs_are": "commands",
         "actuators": {"right_horizontal_tail": {"time_constant": 0.05},
                       "left_horizontal_tail": {"time_constant": 0.05},
                       "right_aileron": {"num": [2.0, 40.0], "den": [1.0, 40.0]},
                       "rudder": {"natural_frequency": 40.0, "damping": 0.7}}}
    return replace(detector.with_settings(actuator_nuisance_std=0.2), model=model_from_dict(d))


def test_skipped_samples_of_a_commands_model_continue_as_the_kernels_skip(commands_detector,
                                                                          tmp_path):
    """The same with the actuator line: over a skipped sample the bank's prediction takes
    the airframe's exact input term and the diagnosis the actuators' time-scale drives,
    as the kernel's skip(); the residuals agree too."""
    from fdf_fmu.flight import paper_scenario
    built = _built_linux64(commands_detector, tmp_path)
    codes = _skips_agree(built, commands_detector, paper_scenario(), residuals=True)
    assert 1 in codes


def _skips_agree(built, det, scenario, residuals=False) -> set:
    """Fly the first 7.5 s of ``scenario`` through the built FMU with three samples
    refused, against the kernel with skip(); the diagnosis codes seen."""
    from fdf_fmu.masters.fmpy_host import OK, WARNING
    from fdf_fmu.runtime import DetectorKernel
    U, Y, _ = _flights(det, [scenario])
    U, Y = U[0, :750], Y[0, :750]
    bad = {312, 313, 547}  # one inside a block, one completing it, one alone
    kernel = DetectorKernel.from_spec(_spec(det))
    inst = _instance(built)
    md = {v.name: v for v in inst.md.modelVariables}
    n_res = len([v for v in md if v.startswith("residual[")])
    watch = {"Real": [md[f"fault_degree[{j}]"] for j in range(1, 6)]
             + [md[f"residual[{j}]"] for j in range(1, n_res + 1)],
             "Integer": [md["diagnosis"], md["isolated_surface"]]}
    vin = [inst.vr[f"u[{j}]"] for j in range(1, 6)] + [inst.vr[f"y[{j}]"] for j in range(1, 6)]
    worst, per_std, res_err, codes = 0.0, 0.0, 0.0, set()
    try:
        for k in range(len(U)):
            y = Y[k].copy()
            if k in bad:
                y[4] = float("nan")
            inst.call("setReal", vin, list(U[k]) + list(y))
            status = inst.status("doStep", k * H, H)
            if k in bad:
                assert status == WARNING
                kernel.skip(U[k], H)
                continue
            assert status == OK
            ref = kernel.step(U[k], Y[k], H)
            got = inst.read(watch)
            assert got["diagnosis"] == int(ref.diagnosis), k
            codes.add(got["diagnosis"])
            r = np.array([got[f"residual[{j}]"] for j in range(1, n_res + 1)])
            res_err = max(res_err, float(np.max(np.abs(r - ref.residual))
                                         / max(np.max(np.abs(ref.residual)), 1e-300)))
            # the damaged surfaces' degrees (the FMU numbers surfaces as the inputs)
            z = np.sort([got[f"fault_degree[{j}]"] for j in range(1, 6)
                         if got[f"fault_degree[{j}]"] != NO_ESTIMATE])
            est = np.isfinite(ref.fault_degree)
            order = np.argsort(ref.fault_degree[est])
            zr, sr = ref.fault_degree[est][order], ref.fault_degree_std[est][order]
            valid = ref.fault_degree_status[est][order] >= 2
            assert z.shape == zr.shape, k
            if z.size:  # relative where valid, against the std everywhere (see DEGREES)
                worst = max(worst, float(np.max(np.where(valid, np.abs(z - zr), 0.0)
                                                / np.abs(zr))))
                per_std = max(per_std, float(np.max(np.abs(z - zr) / sr)))
    finally:
        inst.close()
    assert worst <= TOL and per_std <= 1e-6, (worst, per_std)
    if residuals:
        assert res_err <= TOL, res_err
    return codes


def test_forged_diagnosis_state_is_refused(native):
    """A diagnosis time no step could have produced is refused by name, as the kernel's
    _check_diagnosis_fields does; the instance keeps its state."""
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst = _instance(native)
    try:
        blob = bytes(inst.call("serializeFMUstate", inst.call("getFMUstate")))
        # fdf_filter.h: before any evaluation the 2 q degrees are NaN, the two energies
        # 0, then the decided, pending and detection times NaN; the last is
        # dg_detection_time
        nan, zero = struct.pack("<d", float("nan")), struct.pack("<d", 0.0)
        at = blob.find(nan * 10 + zero * 2 + nan * 3)
        assert at > 0
        at += 14 * 8
        forged = resealed(blob[:at] + struct.pack("<d", -1.0) + blob[at + 8:])
        assert inst.status("deSerializeFMUstate", forged) == ERROR
        assert "dg_detection_time" in inst.log_text() and "-1" in inst.log_text()
        assert inst.status("setFMUstate", inst.call("deSerializeFMUstate", blob)) == OK
    finally:
        inst.close()


def test_diagnosis_structure_is_fixed_at_build(native):
    """The windows, their blocks and the observer's turbulence model are generated
    tables: another value is refused naming the built one, even before initialisation."""
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst = _initializing(native)
    try:
        assert inst.status("setReal", [inst.vr["diagnosis_window"]], [3.0]) == ERROR
        assert "diagnosis_window" in inst.log_text() and "rebuild" in inst.log_text()
        assert inst.status("setReal", [inst.vr["turbulence_rms"]], [0.01]) == ERROR
        assert inst.status("setReal", [inst.vr["lag_nuisance_std"]], [0.02]) == ERROR
        assert "lag_nuisance_std = 0.02" in inst.log_text()
        assert inst.status("setReal", [inst.vr["diagnosis_min_window"]], [0.5]) == OK
    finally:
        inst.close()


def test_the_native_fmu_fixes_every_structural_setting_the_kernel_does(native):
    """Every setting the kernel takes before its first step only
    (settings.DIAGNOSIS_STRUCTURE) is refused at another value by the native FMU, even
    before initialisation, and its built value is accepted."""
    from fdf_fmu.masters.fmpy_host import ERROR, FmuInstance, OK
    from fdf_fmu.runtime.settings import DIAGNOSIS_STRUCTURE
    md = {v.name: v for v in native["md"].modelVariables}
    for name in DIAGNOSIS_STRUCTURE:
        inst = FmuInstance(native["fmu"], "native")
        try:
            v = md[name]
            start = float(v.start)
            other = 1.0 - start if v.type == "Integer" else (2.0 * start if start else 0.1)
            setter = "setInteger" if v.type == "Integer" else "setReal"
            cast = int if v.type == "Integer" else float
            assert inst.status(setter, [v.valueReference], [cast(other)]) == ERROR, name
            assert name in inst.log_text() and "rebuild" in inst.log_text()
        finally:
            inst.close()
        inst = FmuInstance(native["fmu"], "native")
        try:
            assert inst.status(setter, [v.valueReference], [cast(start)]) == OK, name
        finally:
            inst.close()


def test_build_refuses_what_it_cannot_ship(detector, tmp_path):
    spec = _spec(detector)
    with pytest.raises(NativeBuildError, match="not distinct"):
        build_native_fmu(spec, tmp_path, steps=[H, H])
    with pytest.raises(NativeBuildError, match="C identifier"):
        build_native_fmu(spec, tmp_path, model_identifier="bad name")
    # a declared delay is samples of the design step: 30 ms are 1.5 samples of 20 ms
    from fdf_fmu.detector import load_detector
    fbw = _spec(load_detector("fighter_h0.5km_ma0.6_fbw"))
    with pytest.raises(NativeBuildError, match=r"h = 0.02 s: .*alpha 0.03 s.*design step"):
        build_native_fmu(fbw, tmp_path, steps=[H, 2 * H])
    assert not list(tmp_path.glob("*.fmu"))


def test_valgrind_ten_cycles_clean(native, host, detector):
    if shutil.which("valgrind") is None:
        pytest.skip("valgrind is not installed (Debian: apt-get install valgrind)")
    from fdf_fmu.flight import paper_scenario
    U, Y, _ = _flights(detector, [paper_scenario()])
    _replay(host, native, U[:, :200], Y[:, :200])  # writes flights.bin
    proc = subprocess.run(
        ["valgrind", "--error-exitcode=3", "--leak-check=full", "--errors-for-leak-kinds=definite",
         str(host), "cycles", str(native["dir"] / "binaries/linux64/FaultDetectionFilterNative.so"),
         native["guid"], str(native["out"] / "flights.bin"), "10", "100"],
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "ERROR SUMMARY: 0 errors" in proc.stderr
    assert "definitely lost: 0 bytes" in proc.stderr or "no leaks are possible" in proc.stderr
    assert proc.stdout.count("identical 1") == 10


def test_asan_ubsan_build_runs_the_cycles_clean(native, detector, tmp_path):
    from fdf_fmu.flight import paper_scenario
    src = native["dir"] / "sources"
    san = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g"]
    lib = tmp_path / "native_asan.so"
    subprocess.run(["gcc", "-std=c99", "-shared", "-fPIC", *san, f"-I{src}",
                    *map(str, sorted(src.glob("*.c"))), "-lm", "-o", str(lib)], check=True)
    exe = compile_c_host("native_host.c", tmp_path / "host_asan", flags=("-O1", *san))
    U, Y, _ = _flights(detector, [paper_scenario()])
    host = compile_c_host("native_host.c", tmp_path / "host")
    _replay(host, native, U[:, :200], Y[:, :200])
    proc = subprocess.run([str(exe), "cycles", str(lib), native["guid"],
                           str(native["out"] / "flights.bin"), "10", "100"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("identical 1") == 10 and "runtime error" not in proc.stderr


def test_win64_build_under_wine_agrees_with_the_kernel(native, detector, tmp_path):
    from fdf_fmu.fmu.plant import WIN64_COMPILER
    dll = native["dir"] / "binaries/win64/FaultDetectionFilterNative.dll"
    if shutil.which(WIN64_COMPILER) is None or not dll.is_file():
        pytest.skip(f"{WIN64_COMPILER} is not installed (Debian: gcc-mingw-w64-x86-64)")
    wine = shutil.which("wine") or shutil.which("wine64")
    if wine is None:
        pytest.skip("wine is not installed (Debian: apt-get install wine)")
    from fdf_fmu.flight import paper_scenario
    exe = compile_c_host("native_host.c", tmp_path / "native_host.exe", win64=True)
    U, Y, refs = _flights(detector, [paper_scenario()])
    env_runner = ("env", f"WINEPREFIX={tmp_path / 'wine'}", "WINEDEBUG=-all", wine)
    got, _ = _replay(exe, native, U, Y, library=dll, runner=env_runner)
    subprocess.run(["env", f"WINEPREFIX={tmp_path / 'wine'}", "wineserver", "-k"],
                   capture_output=True)
    for k in DECISIONS:
        assert np.array_equal(np.asarray(refs[0].signals[k]), getattr(got[0], k)), k
    worst = _worst(refs[0].signals, got[0], [k for k in refs[0].signals
                                             if hasattr(got[0], k) and k not in DEGREES])
    deg, ratio = _degree_agreement(refs[0].signals, got[0])
    worst.update(deg)
    print("win64 under wine, paper flight:", worst, "|dZ|/std", ratio)
    assert max(worst.values()) <= TOL and ratio <= 1e-6


def test_sources_rebuild_the_binary_with_the_documented_command(native, tmp_path):
    src = native["dir"] / "sources"
    assert (src / "buildDescription.xml").is_file() and (src / "fmi2Functions.h").is_file()
    out = tmp_path / "rebuilt.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-std=c99", "-I.",
                    *sorted(p.name for p in src.glob("*.c")), "-lm", "-o", str(out)],
                   cwd=src, check=True)
    assert out.stat().st_size > 0
    assert FMPY_C.is_dir() and C_HOST.is_dir()


# --------------------------------------------------------------- FMI Library (FMIL)

def _agreement(refs, got):
    """Over flights: (decision signals that differ, worst relative difference per
    signal (degrees where valid, see DEGREES), worst |dZ| / std)."""
    mismatches, worst, per_std = [], {}, 0.0
    for ref, g in zip(refs, got, strict=True):
        mismatches += [k for k in DECISIONS
                       if not np.array_equal(np.asarray(ref.signals[k]), getattr(g, k))]
        names = [k for k in ref.signals if hasattr(g, k) and k not in DEGREES]
        deg, ratio = _degree_agreement(ref.signals, g)
        per_std = max(per_std, ratio)
        for k, v in {**_worst(ref.signals, g, names), **deg}.items():
            worst[k] = max(worst.get(k, 0.0), v)
    return mismatches, worst, per_std


@pytest.fixture(scope="module")
def fmil_filter_host(native):
    """tests/c_host/fmil_filter_host.c compiled against FMIL (built once per machine
    from ../shared/third_party by tests/fmil.py; skipped with the reason without it)."""
    import fmil
    try:
        prefix = fmil.fmil_install()
    except fmil.Unavailable as exc:
        pytest.skip(str(exc))
    return fmil.compile_host(C_HOST / "fmil_filter_host.c", native["out"] / "fmil_filter_host",
                             prefix)


def _fmil_run(exe, native, U, Y, name, h=H, state_step=None, runner=()):
    """One flight (U, Y: (N, m)) through the FMIL host: the finished process and its
    output CSV.  The input columns are named by the model description's inputs (u then
    y)."""
    work = native["out"]
    names = [v.name for v in native["md"].modelVariables if v.causality == "input"]
    data = np.concatenate((U, Y), axis=1)
    assert data.shape[1] == len(names)
    csv_in, csv_out = work / f"fmil_{name}_in.csv", work / f"fmil_{name}_out.csv"
    with open(csv_in, "w") as f:
        f.write(",".join(["time"] + names) + "\n")
        for k, row in enumerate(data):
            f.write(",".join([repr(k * h)] + [repr(float(v)) for v in row]) + "\n")
    args = [*runner, str(exe), str(native["fmu"]), str(work / f"fmil_{name}_unzip"), repr(h),
            str(csv_in), str(csv_out)] + ([] if state_step is None else [str(state_step)])
    return subprocess.run(args, capture_output=True, text=True, timeout=600), csv_out


def _fmil_replay(exe, native, U, Y, name, **options):
    """As _fmil_run, which must succeed: the decoded outputs and the process."""
    import pandas as pd
    proc, csv_out = _fmil_run(exe, native, U, Y, name, **options)
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = pd.read_csv(csv_out)
    assert len(table) == len(U) and np.all(table["status"] == 0), "a doStep was not fmi2OK"
    return decode_outputs({c: table[c].to_numpy() for c in table.columns}), proc


def test_paper_and_double_fault_flights_through_fmil_agree_with_the_kernel(
        native, fmil_filter_host, detector):
    """FMI Library (the FMU Compliance Checker's, PyFMI's and OpenModelica's loader)
    unzips the native FMU, reads its model description and loads the binary; the
    outputs of the paper flight and of a double-fault flight agree with the kernel's
    (decisions identical), and an FMU state taken, serialized and deserialized through
    FMIL mid-flight replays the rest of the flight bit for bit."""
    from fdf_fmu.flight import paper_scenario
    scenarios = [paper_scenario(name="paper"),
                 paper_scenario(amplitude=1.0, fault_surface="left_horizontal_tail",
                                fault_degree=0.3, extra_faults=(("right_aileron", 0.3, 5.0),),
                                seed=10, name="double")]
    U, Y, refs = _flights(detector, scenarios)
    got, stdout = [], ""
    for b, sc in enumerate(scenarios):
        g, out = _fmil_replay(fmil_filter_host, native, U[b], Y[b], sc.name,
                              state_step=len(U[b]) // 2 if b == 0 else None)
        got.append(g)
        stdout += out.stdout
    mismatches, worst, per_std = _agreement(refs, got)
    print("FMIL, paper and double-fault flights, worst relative difference:", worst,
          f"worst |dZ|/std {per_std:.3g}; {stdout.strip()}")
    assert mismatches == []
    assert max(worst.values()) <= TOL, worst
    assert per_std <= 1e-6
    assert f"state_step {len(U[0]) // 2} bytes " in stdout and stdout.rstrip().endswith(
        "identical 1")
    # the flights are not trivial: the paper's fault isolated, the double fault named
    assert int(np.asarray(refs[0].signals["isolated_surface"])[-1]) != 0
    assert 2 in {int(c) for c in np.asarray(refs[1].signals["diagnosis"])}


def test_fmil_host_is_memcheck_clean_and_reports_fmi_errors(native, fmil_filter_host,
                                                           detector):
    """valgrind: the FMIL host with FMIL and the FMU frees everything, no memory error,
    through a state round trip; a step size the FMU refuses ends the run with exit 1,
    the FMU's message (through FMIL's logger) and the failed call on stderr."""
    if shutil.which("valgrind") is None:
        pytest.skip("valgrind is not installed (Debian: apt-get install valgrind)")
    from fdf_fmu.flight import paper_scenario
    U, Y, _ = _flights(detector, [paper_scenario()])
    _, proc = _fmil_replay(fmil_filter_host, native, U[0, :200], Y[0, :200], "memcheck",
                           state_step=100, runner=("valgrind", "--error-exitcode=3",
                                                   "--leak-check=full"))
    assert "ERROR SUMMARY: 0 errors" in proc.stderr
    assert "All heap blocks were freed" in proc.stderr, proc.stderr[-2000:]
    assert "identical 1" in proc.stdout
    refused, _ = _fmil_run(fmil_filter_host, native, U[0, :20], Y[0, :20], "refused",
                           h=0.015)
    assert refused.returncode == 1
    assert "fmi2DoStep failed: Error" in refused.stderr and "0.015" in refused.stderr


# ------------------------------------------------------------------------ libcosim

def test_paper_flight_through_libcosim_agrees_with_the_kernel(native, detector):
    """libcosim (its own master, FMU loading through FMIL, step sizes from integer
    nanoseconds, 1 ulp off 0.01) runs the plant FMU with the native filter FMU: the
    flight agrees with the kernel's as through fmpy (decisions identical)."""
    pytest.importorskip("libcosimpy", reason="libcosimpy (libcosim's Python binding) cannot "
                                              "be imported here")
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.fmu.plant import build_plant_fmu
    from fdf_fmu.masters.fmpy_master import FMUPaths
    from fdf_fmu.masters.inprocess import run_scenario
    from fdf_fmu.masters.libcosim import run_libcosim
    sc = paper_scenario()
    plant = build_plant_fmu(detector.model, native["out"])
    res = run_libcosim(sc, detector, FMUPaths(plant, native["fmu"]))
    ref = run_scenario(sc, detector)
    worst, ratio = _run_agreement(res, ref)
    print("libcosim, paper flight, worst relative difference per signal:", worst,
          "|dZ|/std", ratio)
    assert max(worst.values()) <= TOL, worst
    assert ratio <= 1e-6
    for key in ("detection_time", "isolation_time", "isolated_surface", "fault_degree_status"):
        assert res.summary[key] == ref.summary[key], key
    assert res.summary["isolated_surface"] == "left_horizontal_tail"


def test_plant_and_filter_share_one_glue(native, fmus):
    """Both C FMUs ship the same fmi2_glue.{c,h}, byte for byte, and define no FMI
    function elsewhere; a call the glue refuses gets the same answer from both."""
    import re

    from fdf_fmu.masters.fmpy_host import FmuInstance
    glue_dir = Path(__file__).resolve().parents[1] / "fdf_fmu" / "fmu" / "c"
    with zipfile.ZipFile(fmus.plant) as zf:
        plant_src = {n[len("sources/"):]: zf.read(n) for n in zf.namelist()
                     if n.startswith("sources/") and n.endswith((".c", ".h"))}
    filter_src = {p.name: p.read_bytes() for p in (native["dir"] / "sources").iterdir()
                  if p.suffix in (".c", ".h")}
    for name in ("fmi2_glue.c", "fmi2_glue.h"):
        assert plant_src[name] == filter_src[name] == (glue_dir / name).read_bytes(), name
    definition = re.compile(rb"^(?:fmi2Status|fmi2Component|void|const char \*)\s*fmi2[A-Z]\w*\(",
                            re.M)
    for sources in (plant_src, filter_src):
        defining = {n for n, text in sources.items() if definition.search(text)}
        assert defining == {"fmi2_glue.c"}, defining
    for path in (fmus.plant, native["fmu"]):
        inst = FmuInstance(path, "shared")
        try:
            inst.initialize(0.0)
            n = len(inst.md.modelVariables)
            assert inst.status("getReal", [n]) == 3  # fmi2Error
            assert inst.messages[-1][1:] == (
                "logStatusError", f"fmi2GetReal: unknown value reference {n} "
                f"(this FMU has 0..{n - 1})")
        finally:
            inst.close()


_SMALL_STACK_HOST = """
import sys, threading
from fdf_fmu.masters.fmpy_host import FmuInstance, OK
done = []
def run():
    inst = FmuInstance(sys.argv[1], "native")
    inst.initialize(0.0)
    vin = [inst.vr[f"u[{j}]"] for j in range(1, 6)] + [inst.vr[f"y[{j}]"] for j in range(1, 6)]
    for k in range(300):
        inst.call("setReal", vin, [0.001] * 10)
        done.append(inst.status("doStep", k * 0.01, 0.01) == OK)
    inst.close()
threading.stack_size(128 * 1024)
t = threading.Thread(target=run)
t.start()
t.join()
print(sum(done))
"""


def _run_on_a_small_stack(fmu) -> None:
    import subprocess
    import sys
    run = subprocess.run([sys.executable, "-c", _SMALL_STACK_HOST, str(fmu)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, (run.returncode, run.stderr[-500:])
    assert run.stdout.split()[-1] == "300"


def test_a_host_thread_with_a_small_stack_runs_the_native_fmu(native_effects):
    """The step's new state (with the diagnosis windows' Gram matrices, 268 KB for a
    fly-by-wire build) lives in the instance's scratch memory, not on the importer's
    stack: a host thread with a 128 KB stack runs 300 steps (it segfaulted at 256 KB)."""
    _run_on_a_small_stack(native_effects["fmu"])


def _first_int_define(built, name: str) -> int:
    """A dimension of the build, read from the FMU's generated ``filter_config.h``."""
    import re
    text = (built["dir"] / "sources" / "filter_config.h").read_text()
    return int(re.search(rf"^#define {name} (\d+)$", text, re.M).group(1))


def test_many_diagnosis_windows_stay_off_the_host_stack(detector, tmp_path):
    """An evaluation's per-window scores live in the instance's scratch too: a build with
    400 windows (about 200 KB of scores) runs 300 steps, 60 evaluations, in a host thread
    with a 128 KB stack (it segfaulted with the scores on the stack)."""
    det = detector.with_settings(diagnosis_window=20.0, diagnosis_window_spacing=0.05)
    built = _built_linux64(det, tmp_path)
    assert _first_int_define(built, "FDF_NW") == 400
    _run_on_a_small_stack(built["fmu"])


@pytest.mark.parametrize("which", ["native", "pythonfmu"])
def test_a_set_with_one_bad_reference_sets_nothing(native, fmus, which):
    """Every reference of a set call is checked before any value is stored, in both
    filter FMUs: the pythonfmu FMU stored the good values beside the refused one."""
    from fdf_fmu.masters.fmpy_host import FmuInstance
    inst = FmuInstance(native["fmu"] if which == "native" else fmus.filter, which)
    try:
        inst.initialize(0.0)
        good = [inst.vr["min_purity"], inst.vr["u[1]"]]
        before = inst.call("getReal", good)
        inst.status("setReal", good + [inst.vr["residual_time"]], [0.95, 0.1, 1.0])
        assert "residual_time" in inst.log_text() and "cannot be set" in inst.log_text()
        assert inst.call("getReal", good) == before
        inst.status("setReal", [good[1], 10 ** 6], [0.2, 0.0])
        assert "unknown value reference 1000000" in inst.log_text()
        assert inst.call("getReal", good) == before
    finally:
        inst.close()


def _single_fault_state(native, detector):
    """An instance that has flown the paper flight until the diagnosis names a single
    fault, and its serialised state."""
    from fdf_fmu.flight import paper_scenario
    U, Y, _ = _flights(detector, [paper_scenario(duration=7.0)])
    inst = _instance(native)
    vin = [inst.vr[f"u[{j}]"] for j in range(1, 6)] + [inst.vr[f"y[{j}]"] for j in range(1, 6)]
    for k in range(U.shape[1]):
        inst.call("setReal", vin, list(U[0, k]) + list(Y[0, k]))
        inst.call("doStep", k * H, H)
    assert inst.read({"Integer": [inst.variables["diagnosis"]]})["diagnosis"] == 1
    return inst, bytes(inst.call("serializeFMUstate", inst.call("getFMUstate")))


def test_a_forged_state_whose_hypothesis_contradicts_its_code_is_refused(native, detector):
    """A resealed state (digest recomputed) naming a single fault with a pair's
    hypothesis was accepted and read past the end of a table when published; so was a
    window age no step can reach.  Both are refused, naming the field."""
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst, blob = _single_fault_state(native, detector)
    try:
        # the adopted and pending single (the left tail, hypothesis 2) and detected, as
        # the state's consecutive ints dg_hyp, dg_code, dg_pend_hyp, dg_pend_code, dg_detected
        decided = struct.pack("<5i", 2, 1, 2, 1, 1)
        at = blob.find(decided)
        assert at > 0 and blob.find(decided, at + 1) < 0
        pair = blob[:at] + struct.pack("<i", 7) + blob[at + 4:]
        assert inst.status("deSerializeFMUstate", resealed(pair)) == ERROR
        assert "'dg_hyp' holds 7" in inst.log_text() and "dg_code 1" in inst.log_text()
        assert "dg_hyp" in inst.get_string("error_message")
        inst.call("reset")
        inst.initialize(0.0)
        # the window ages precede these ints: the last window's is the int before dg_est_age
        aged = blob[:at - 8] + struct.pack("<i", 2 ** 31 - 1) + blob[at - 4:]
        assert inst.status("deSerializeFMUstate", resealed(aged)) == ERROR
        assert "'dg_age' holds 2147483647" in inst.log_text()
        inst.call("reset")
        inst.initialize(0.0)
        assert inst.status("setFMUstate", inst.call("deSerializeFMUstate", blob)) == OK
    finally:
        inst.close()


def test_status_queries_after_a_refused_step_keep_the_filter_usable(native):
    """FMI 2.0 (4.2.3) lets a master ask fmi2Terminated after a step that was not OK (the
    FMU Compliance Checker does on every one): it is answered, a status the FMU does not
    have is fmi2Discard, and neither puts the filter in the error state."""
    from fmpy.fmi2 import fmi2DoStepStatus, fmi2PendingStatus, fmi2Terminated
    from fdf_fmu.masters.fmpy_host import DISCARD, OK, WARNING
    inst = _instance(native)
    try:
        vin = [inst.vr[f"u[{j}]"] for j in range(1, 6)] + [inst.vr[f"y[{j}]"] for j in range(1, 6)]
        inst.call("setReal", vin, [0.0] * 9 + [float("nan")])
        assert inst.status("doStep", 0.0, H) == WARNING
        assert inst.call("getBooleanStatus", fmi2Terminated) is False
        assert inst.status("getStatus", fmi2DoStepStatus) == DISCARD
        assert inst.status("getStringStatus", fmi2PendingStatus) == DISCARD
        assert inst.call("getRealStatus", 2) == H  # fmi2LastSuccessfulTime
        inst.call("setReal", vin, [0.0] * 10)
        assert inst.status("doStep", H, H) == OK
    finally:
        inst.close()


def test_a_refused_set_sets_none_of_its_values(native):
    """One bad parameter value in a multi-value set: nothing of the call is set (the
    good value was stored before), and doStep is refused until it is set validly."""
    from fdf_fmu.masters.fmpy_host import DISCARD, ERROR, OK
    inst = _instance(native)
    try:
        vrs = [inst.vr["threshold_scale"], inst.vr["min_purity"]]
        before = inst.call("getReal", vrs)
        assert inst.status("setReal", vrs, [2.5, 5.0]) == ERROR
        assert inst.call("getReal", vrs) == before
        assert "min_purity" in inst.log_text() and "nothing of this call" in inst.log_text()
        assert inst.status("doStep", 0.0, H) == DISCARD
        inst.call("setReal", vrs, [2.5, 0.9])
        assert inst.call("getReal", vrs) == [2.5, 0.9]
        assert inst.status("doStep", H, H) == OK
    finally:
        inst.close()


def test_debug_logging_follows_its_categories(native):
    """fmi2SetDebugLogging (FMI 2.0, 2.1.5): on with categories, only those (fmi2Error
    messages always); on without, all; an unknown category is refused by name."""
    from fdf_fmu.masters.fmpy_host import ERROR, WARNING
    inst = _instance(native)
    try:
        vin = [inst.vr[f"u[{j}]"] for j in range(1, 6)] + [inst.vr[f"y[{j}]"] for j in range(1, 6)]
        nan = [0.0] * 9 + [float("nan")]
        inst.call("setDebugLogging", True, ["logStatusError"])
        inst.call("setReal", vin, nan)
        n = len(inst.messages)
        assert inst.status("doStep", 0.0, H) == WARNING
        assert len(inst.messages) == n  # the warning not logged
        assert "y[5]" in inst.get_string("error_message")  # but still said
        inst.call("setDebugLogging", True, [])
        assert inst.status("doStep", H, H) == WARNING
        assert inst.messages[-1][1] == "logStatusWarning"
        assert inst.status("setDebugLogging", True, ["logEverything"]) == ERROR
        assert inst.messages[-1][1] == "logStatusError" and "'logEverything'" in inst.messages[-1][2]
    finally:
        inst.close()


def test_a_state_of_another_fmu_is_refused_in_memory_too(native, fmus):
    """An in-memory state carries the build's header: another FMU's state handed to
    fmi2SetFMUstate is refused by its header (a plant state read past the end before)."""
    from fdf_fmu.masters.fmpy_host import ERROR, FmuInstance
    inst = _instance(native)
    plant = FmuInstance(fmus.plant, "plant")
    try:
        plant.initialize(0.0)
        foreign = plant.call("getFMUstate")
        assert inst.status("setFMUstate", foreign) == ERROR
        assert "bad header" in inst.log_text() or "another build" in inst.log_text()
    finally:
        plant.close()
        inst.close()


@pytest.mark.parametrize("detector_file", ["transport_lat4.detector.json",
                                           "transport_lat4_2s.detector.json"])
def test_near_collinear_surfaces_agree_in_the_c(host, tmp_path, detector_file):
    """The C against the kernel on a transport whose inner and outer ailerons have B
    columns at |cos| 0.9998 (models/transport_lat4.json, from an independent user
    trial), with the 6 s diagnosis windows a new detector chooses for it and with the
    packaged detectors' 2 s: double and single faults, decisions equal, reals within
    1e-9."""
    from fdf_fmu.detector import load_detector
    from fdf_fmu.flight.scenario import Scenario
    models = Path(__file__).resolve().parent.parent / "models"
    det = load_detector(models / "transport_lat4.json", path=models / detector_file)
    built = _built_linux64(det, tmp_path)
    scenarios = [Scenario(manoeuvre="schroeder", duration=15.0, fault_surface="inner_aileron",
                          fault_degree=0.3, fault_onset=3.0, noise=1.0, uncertainty=0.005,
                          seed=s, extra_faults=(("outer_aileron", 0.3, 3.0),) if s < 3 else ())
                 for s in (1, 2, 3)]
    refs = _agree(host, built, det, scenarios)
    assert all(int(np.asarray(r.signals["diagnosis"])[-1]) > 0 for r in refs)  # faults named


def test_a_repeated_communication_point_is_refused_at_a_rig_clock_time(native):
    """At t0 = 1.7e9 s a relative tolerance of 1e-9 was 1.7 s: a repeated or backwards
    communication point was filtered as the next sample."""
    assert_continuity_at_clock_time(native["fmu"], H)


def test_a_foreign_state_handed_back_for_reuse_is_not_written_into(native, fmus):
    """fmi2GetFMUstate and fmi2DeSerializeFMUstate reuse a state of this build handed
    back to them (fmpy offers it), but another FMU's state, smaller than this one's, is
    left as it is and a new state is allocated (before, 128 KB were written into the
    plant's 6 KB one)."""
    import ctypes
    from fdf_fmu.masters.fmpy_host import OK, FmuInstance
    from fmpy.fmi2 import fmi2FMUstate
    inst = _instance(native)
    plant = FmuInstance(fmus.plant, "plant")
    try:
        plant.initialize(0.0)
        foreign = plant.call("getFMUstate")
        size = ctypes.c_size_t()
        plant.fmu.fmi2SerializedFMUstateSize(plant.fmu.component, foreign, ctypes.byref(size))
        before = ctypes.string_at(foreign, size.value)
        blob = bytes(inst.call("serializeFMUstate", inst.call("getFMUstate")))
        own = inst.call("getFMUstate")
        for call, args in (("fmi2GetFMUstate", ()),
                           ("fmi2DeSerializeFMUstate", (ctypes.create_string_buffer(
                               blob, len(blob)), ctypes.c_size_t(len(blob))))):
            held = fmi2FMUstate(foreign.value)
            fn = getattr(inst.fmu, call)
            assert fn(inst.fmu.component, *args, ctypes.byref(held)) == OK, inst.log_text()
            assert held.value not in (None, foreign.value)
            assert ctypes.string_at(foreign, size.value) == before
            again = fmi2FMUstate(own.value)  # this build's own: reused in place
            assert fn(inst.fmu.component, *args, ctypes.byref(again)) == OK
            assert again.value == own.value
            inst.call("freeFMUstate", held)
        assert plant.status("setFMUstate", foreign) == OK
    finally:
        plant.close()
        inst.close()


def test_leaving_initialisation_with_a_refused_fixed_parameter_is_refused(native):
    """A fixed parameter refused in initialisation mode can never be set again after it:
    fmi2ExitInitializationMode is refused naming it (before, it returned fmi2OK and every
    later step was refused "until it is set to a valid value", which could not be done).
    After fmi2Reset a valid value flies."""
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst = _initializing(native)
    try:
        assert inst.status("setReal", [inst.vr["diagnosis_window"]], [3.0]) == ERROR
        assert inst.status("exitInitializationMode") == ERROR
        text = inst.log_text()
        assert "fmi2ExitInitializationMode refused" in text and "diagnosis_window = 3" in text
        assert "fixed after initialisation" in text
        assert inst.status("doStep", 0.0, H) == ERROR
        assert inst.status("reset") == OK
        inst.initialize(0.0)
        assert inst.status("doStep", 0.0, H) == OK
    finally:
        inst.close()
    # a tunable one can still be set after initialisation: leaving it is allowed
    inst = _initializing(native)
    try:
        assert inst.status("setReal", [inst.vr["threshold_scale"]], [0.0]) == ERROR
        assert inst.status("exitInitializationMode") == OK
        assert inst.status("setReal", [inst.vr["threshold_scale"]], [1.0]) == OK
        assert inst.status("doStep", 0.0, H) == OK
    finally:
        inst.close()


def test_the_refused_sample_counter_stays_at_the_integer_range(native):
    """A state whose rejected_samples is 2^31 - 1 (resealed) is restored; one more refused
    sample leaves the count there (converting 2^31 to an fmi2Integer would be undefined
    behaviour), and a state holding 2^31 is refused naming the field."""
    import math
    from fdf_fmu.masters.fmpy_host import ERROR, OK
    inst = _instance(native)
    try:
        vin = [inst.vr[f"y[{j}]"] for j in range(1, 6)]
        refused = 13
        for k in range(refused):
            inst.call("setReal", vin, [math.nan] * 5)
            inst.status("doStep", k * H, H)
        counter = inst.variables["rejected_samples"]
        assert inst.read({"Integer": [counter]})["rejected_samples"] == refused
        blob = bytes(inst.call("serializeFMUstate", inst.call("getFMUstate")))
        at = blob.find(struct.pack("<d", float(refused)))
        assert at > 0 and blob.find(struct.pack("<d", float(refused)), at + 1) < 0
        forged = lambda v: resealed(blob[:at] + struct.pack("<d", v) + blob[at + 8:])  # noqa: E731
        top = 2.0 ** 31 - 1
        assert inst.status("setFMUstate", inst.call("deSerializeFMUstate", forged(top))) == OK
        inst.status("doStep", refused * H, H)  # y still NaN: one more refused
        assert inst.read({"Integer": [counter]})["rejected_samples"] == 2 ** 31 - 1
        assert inst.status("deSerializeFMUstate", forged(top + 1)) == ERROR
        assert "rejected_samples is 2147483648, not a Integer" in inst.log_text()
    finally:
        inst.close()


def test_outputs_current_says_whether_the_outputs_are_this_samples(native):
    assert_outputs_current_follows_the_samples(native["fmu"], H)
