"""The filter FMU (pythonfmu) driven by fmpy: interface, packaging, state, errors, hosts.

The FMUs are built once per session.  The detector is the real runtime kernel
(``fdf_fmu.runtime``) when it can build a spec, else the stand-in of
``tests/fmu_stand_in.py``; the stand-in FMU is always built as the "second, different
FMU" in the one-process test.
"""

from __future__ import annotations

import json
import math
import struct
import sys
import textwrap
import uuid
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")

from fmpy import extract, read_model_description  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from fdf_fmu.fmu import build_filter_fmu, build_passthrough_fmu  # noqa: E402
from fdf_fmu.fmu.interface import NO_ESTIMATE, NOT_DETECTED  # noqa: E402
from fdf_fmu.masters.fmpy_host import DISCARD, ERROR, OK, WARNING, FmuInstance  # noqa: E402

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))
import fmu_stand_in  # noqa: E402
from fmu_checks import (assert_continuity_at_clock_time, assert_outputs_current_follows_the_samples,  # noqa: E402
                        fmutool_check)
from python_hosts import report_exit_crash, run_python_host  # noqa: E402

H = 0.01


# ------------------------------------------------------------------- detectors

def _real_spec(h: float):
    """The packaged default detector's spec (the real runtime kernel; no fallback)."""
    from fdf_fmu.detector import load_detector
    from fdf_fmu.runtime import build_spec
    det = load_detector()
    return json.loads(json.dumps(build_spec(det.model, det.bank, det.settings, h)))


class Detector:
    """A spec plus the in-process kernel class it is run with."""

    def __init__(self, spec, kernel_cls, build_kwargs):
        self.spec, self.kernel_cls, self.build_kwargs = spec, kernel_cls, build_kwargs

    def kernel(self):
        return self.kernel_cls.from_spec(json.loads(json.dumps(self.spec)))


def _stand_in_detector(h=H):
    return Detector(fmu_stand_in.stand_in_spec(h), fmu_stand_in.DetectorKernel,
                    {"kernel_package": TESTS, "kernel_module": "fmu_stand_in"})


@pytest.fixture(scope="session")
def detector():
    from fdf_fmu.runtime import DetectorKernel
    return Detector(_real_spec(H), DetectorKernel, {})


@pytest.fixture(scope="session")
def fmus(tmp_path_factory, detector):
    root = tmp_path_factory.mktemp("fmus")
    paths = {"filter": build_filter_fmu(detector.spec, root / "a", **detector.build_kwargs)}
    paths["filter_again"] = build_filter_fmu(detector.spec, root / "b", **detector.build_kwargs)
    stand_in = _stand_in_detector()
    paths["other"] = build_filter_fmu(stand_in.spec, root / "c", model_identifier="OtherFilter",
                                      **stand_in.build_kwargs)
    md = read_model_description(str(paths["filter"]))
    n_in = sum(v.causality == "input" for v in md.modelVariables)
    n_out = sum(v.causality == "output" for v in md.modelVariables)
    paths["passthrough"] = build_passthrough_fmu(n_in, n_out, root / "p")
    unzipped = {k: Path(extract(str(p), str(root / f"x_{k}"))) for k, p in paths.items()}
    return paths, unzipped


# ----------------------------------------------------------------- fmpy host

class Instance(FmuInstance):
    """The project's fmpy host (``fdf_fmu.masters.fmpy_host``), initialised, with the
    test's shorthands: ``step`` returns the FMI status, ``outputs`` reads every output."""

    def __init__(self, fmu: Path, unzipped: Path, name: str, *, logging_on=True, start=0.0):
        super().__init__(fmu, name, logging_on=logging_on, unzipped=unzipped)
        self.slave = self.fmu
        self.initialize(start)
        names = [v.name for v in self.md.modelVariables]
        self.u_vrs = [self.vr[n] for n in names if n.startswith("u[")]
        self.y_vrs = [self.vr[n] for n in names if n.startswith("y[")]
        self.out = self.outputs_by_type()

    def step(self, t, h, u=None, y=None) -> int:
        if u is not None:
            self.slave.setReal(self.u_vrs + self.y_vrs, list(u) + list(y))
        return self.status("doStep", t, h)

    def outputs(self) -> dict:
        return self.read(self.out)

    def error_message(self) -> str:
        return self.get_string("error_message")


def _bits(outputs: dict) -> bytes:
    """Outputs as bytes, so that equality is bit equality (NaN included)."""
    return b"".join(struct.pack("<d", float(outputs[k])) for k in sorted(outputs))


def _scenario(kernel, n_steps, seed, h=H, damage=0.2):
    """Deterministic u/y of the kernel's model with one surface partly lost at step n/4.

    For the stand-in (no model), random u/y.  numpy.random is used here, in the test
    process, never inside the slave.
    """
    rng = np.random.default_rng(seed)
    m_u, m_y = len(kernel.input_names), len(kernel.output_names)
    t = np.arange(n_steps) * h
    u = 0.02 * np.sin(np.outer(t, 2.0 + np.arange(m_u))) + 0.002 * rng.standard_normal((n_steps, m_u))
    model = getattr(kernel, "model", None)
    if model is None:
        return u, 0.01 * rng.standard_normal((n_steps, m_y))
    from fdf_fmu.model import zoh
    Phi, Gam = zoh(model.A, model.B, h)
    faulty = Gam.copy()
    faulty[:, 1] *= 1.0 - damage
    x = np.zeros(model.A.shape[0])
    y = np.empty((n_steps, m_y))
    for k in range(n_steps):
        y[k] = model.C @ x + model.D @ u[k] + 1e-5 * rng.standard_normal(m_y)
        x = Phi @ x + (Gam if k < n_steps // 4 else faulty) @ u[k]
    return u, y


def _expected(kernel, out, t0=0.0) -> dict:
    """What the FMU must report for a kernel result: the documented sentinels, and the
    contract's numbering (surface k is the model's input k; the kernel's arrays are in
    bank order, an input the bank does not monitor keeps its start values)."""
    e = {}
    bank = list(kernel.surface_names)
    for k, name in enumerate(kernel.input_names, 1):
        j = bank.index(name) if name in bank else None
        get = (lambda a, fill: fill) if j is None else (lambda a, fill: a[j])
        e[f"residual_measure[{k}]"] = float(get(out.residual_measure, 0.0))
        e[f"threshold[{k}]"] = float(get(out.threshold, 0.0))
        e[f"alarm[{k}]"] = bool(get(out.alarm, False))
        e[f"fault_degree_status[{k}]"] = int(get(out.fault_degree_status, 0))
        for field in ("fault_degree", "fault_degree_std", "fault_degree_paper",
                      "detectable_degree"):
            d = float(get(getattr(out, field), math.nan))
            e[f"{field}[{k}]"] = NO_ESTIMATE if math.isnan(d) else d
        e[f"purity[{k}]"] = float(get(out.purity, 0.0))
        e[f"damaged[{k}]"] = bool(get(out.damaged, False))
        e[f"candidate[{k}]"] = bool(get(out.candidate, False))
    e["input_measure"] = float(out.input_measure)
    e["diagnosis"] = int(out.diagnosis)
    ti = float(out.isolation_time)
    e["isolation_time"] = NOT_DETECTED if math.isnan(ti) else t0 + ti
    e["fault_detected"] = bool(out.fault_detected)
    iso = int(out.isolated_surface)
    e["isolated_surface"] = kernel.input_names.index(bank[iso - 1]) + 1 if iso else 0
    td = float(out.detection_time)
    e["detection_time"] = NOT_DETECTED if math.isnan(td) else t0 + td
    e["residual_time"] = t0 + float(out.time)
    e["outputs_current"] = True  # computed from this step's sample
    for i, r in enumerate(out.residual):
        e[f"residual[{i + 1}]"] = float(r)
    return e


def _assert_same(got: dict, want: dict, where=""):
    assert set(got) - {"rejected_samples"} == set(want), where
    for name in want:
        g, w = got[name], want[name]
        if isinstance(w, float):
            assert abs(g - w) <= 1e-12 * max(1.0, abs(w)), f"{where} {name}: {g!r} != {w!r}"
        else:
            assert g == w, f"{where} {name}: {g!r} != {w!r}"


# --------------------------------------------------------------------- tests

def test_validation_and_fmutool(fmus):
    paths, _ = fmus
    for key in ("filter", "other", "passthrough"):
        assert validate_fmu(str(paths[key])) == [], key
        fmutool_check(paths[key])


def test_interface_names_units_descriptions(fmus, detector):
    paths, _ = fmus
    kernel = detector.kernel()
    with zipfile.ZipFile(paths["filter"]) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
        names = set(zf.namelist())
        doc = zf.read("documentation/index.html").decode()
        assert json.loads(zf.read("resources/detector.json")) == detector.spec
        assert zf.read("resources/requirements.txt").decode().split() == ["numpy>=1.24",
                                                                           "scipy>=1.10"]
    assert "documentation/index.html" in names
    declared = {u.get("name") for u in root.find("UnitDefinitions")}
    svs = root.find("ModelVariables").findall("ScalarVariable")
    by_name = {sv.get("name"): sv for sv in svs}
    for sv in svs:
        assert sv.get("description"), sv.get("name")
        real = sv.find("Real")
        if real is not None:
            assert real.get("unit") in declared, sv.get("name")
        if sv.get("causality") == "output":
            assert sv.get("initial") == "exact", sv.get("name")
        assert sv.get("name") in doc
    q, m_u, m_y = len(kernel.surface_names), len(kernel.input_names), len(kernel.output_names)
    expected = ([f"u[{i}]" for i in range(1, m_u + 1)] + [f"y[{j}]" for j in range(1, m_y + 1)]
                + [f"{p}[{k}]" for p in ("residual_measure", "threshold", "alarm", "fault_degree",
                                         "fault_degree_status") for k in range(1, q + 1)]
                + ["fault_detected", "isolated_surface", "detection_time", "residual_time"]
                + [f"residual[{i}]" for i in range(1, len(kernel.residual_names) + 1)]
                + [p["name"] for p in kernel.parameter_info])
    assert set(expected) <= set(by_name)
    for i, (name, unit) in enumerate(zip(kernel.input_names, kernel.input_units), 1):
        assert name in by_name[f"u[{i}]"].get("description")
        assert by_name[f"u[{i}]"].find("Real").get("unit") == (unit or "1")
    for p in kernel.parameter_info:
        sv = by_name[p["name"]]
        # the settings the thresholds were calibrated for are fixed, the others tunable
        want = "tunable" if p.get("tunable", True) else "fixed"
        assert (sv.get("causality"), sv.get("variability")) == ("parameter", want), p["name"]
        assert sv.find(p["type"]) is not None
    assert by_name["alarm[1]"].find("Boolean") is not None
    assert by_name["fault_degree_status[1]"].find("Integer") is not None
    assert by_name["detection_time"].find("Real").get("unit") == "s"
    iso = by_name["isolated_surface"].get("description")
    # one numbering in both FMUs: surface k is input u[k] of the model
    assert "0 = none" in iso and all(f"{k} = {s}" in iso
                                     for k, s in enumerate(kernel.input_names, 1))
    for i, s in enumerate(kernel.input_names, 1):
        assert f"'{s}'" in by_name[f"residual_measure[{i}]"].get("description")
    # the plausible ranges of the model's signals are declared
    for i, sig in enumerate(kernel.model.inputs, 1):
        real = by_name[f"u[{i}]"].find("Real")
        assert (float(real.get("min")), float(real.get("max"))) == (sig.min, sig.max)
    assert by_name["design_step_size"].find("Real").get("unit") == "s"


def test_stable_guid_and_reproducible_build(fmus, detector, tmp_path):
    paths, _ = fmus
    a, b = paths["filter"].read_bytes(), paths["filter_again"].read_bytes()
    assert a == b  # the whole archive, not only modelDescription.xml
    md = read_model_description(str(paths["filter"]))
    assert uuid.UUID(md.guid).version == 5  # content-derived, not pythonfmu's uuid1
    spec = json.loads(json.dumps(detector.spec))
    spec["step_size"] = 0.02 if spec["step_size"] != 0.02 else 0.01
    other = build_filter_fmu(spec, tmp_path, **detector.build_kwargs)
    assert read_model_description(str(other)).guid != md.guid


def test_a_filter_fmu_is_current_exactly_when_a_build_would_reproduce_it(fmus, detector,
                                                                        tmp_path):
    """``filter_fmu_is_current`` (what ``cosim --fmu-dir`` reuses): the built FMU is, for
    its own spec; another step's spec, another identifier, another FMU and a file that
    is no archive are not."""
    from fdf_fmu.fmu.build import filter_fmu_is_current
    paths, _ = fmus
    spec = json.loads(json.dumps(detector.spec))
    assert filter_fmu_is_current(spec, paths["filter"], **detector.build_kwargs)
    other_step = dict(spec, step_size=0.02 if spec["step_size"] != 0.02 else 0.01)
    assert not filter_fmu_is_current(other_step, paths["filter"], **detector.build_kwargs)
    assert not filter_fmu_is_current(spec, paths["filter"], model_identifier="OtherFilter",
                                     **detector.build_kwargs)
    assert not filter_fmu_is_current(spec, paths["passthrough"], **detector.build_kwargs)
    junk = tmp_path / "junk.fmu"
    junk.write_text("not a zip")
    assert not filter_fmu_is_current(spec, junk, **detector.build_kwargs)


def test_matches_in_process_kernel_with_step_size_change(fmus, detector):
    paths, unzipped = fmus
    kernel = detector.kernel()
    hs = [H] * 120 + [2 * H] * 40 + [H / 2] * 40 + [H] * 60
    u, y = _scenario(kernel, len(hs), seed=1)
    inst = Instance(paths["filter"], unzipped["filter"], "match", start=0.0)
    t = 0.0
    try:
        for k, h in enumerate(hs):
            assert inst.step(t, h, u[k], y[k]) == OK, inst.messages
            _assert_same(inst.outputs(), _expected(kernel, kernel.step(u[k], y[k], h)), f"step {k}")
            t += h
    finally:
        inst.close()
    # exact at every step, but the thresholds are calibrated for one: a warning, once
    # for each other step size, naming it
    warned = [m for m in inst.messages if m[0] >= WARNING]
    assert kernel.settings.calibration["step_size"] == H and len(warned) == 2, warned
    for m, h in zip(warned, (2 * H, H / 2)):
        assert m[0] == WARNING and f"step size {h!r} s is not the step" in m[2]


def test_start_time_offset(fmus, detector):
    paths, unzipped = fmus
    kernel = detector.kernel()
    u, y = _scenario(kernel, 60, seed=2)
    inst = Instance(paths["filter"], unzipped["filter"], "offset", start=100.0)
    try:
        for k in range(60):
            assert inst.step(100.0 + k * H, H, u[k], y[k]) == OK
            _assert_same(inst.outputs(), _expected(kernel, kernel.step(u[k], y[k], H), 100.0))
        # A master that jumps in time without setFMUstate is refused; the filter stays.
        before = inst.outputs()
        assert inst.step(500.0, H, u[0], y[0]) == DISCARD
        assert "continue from the last step at t = 100.6" in _errors(inst)[-1]
        assert inst.outputs() == {**before, "rejected_samples": 1, "outputs_current": False}
        assert inst.step(100.0 + 60 * H, H, u[0], y[0]) == OK
    finally:
        inst.close()


def test_state_rollback_is_bit_identical(fmus, detector):
    paths, unzipped = fmus
    kernel = detector.kernel()
    n, k0 = 160, 70
    u, y = _scenario(kernel, n, seed=3)
    a = Instance(paths["filter"], unzipped["filter"], "rollback")
    b = Instance(paths["filter"], unzipped["filter"], "restored")
    try:
        for k in range(k0):
            a.step(k * H, H, u[k], y[k])
        state = a.slave.getFMUstate()
        blob = a.slave.serializeFMUstate(state)
        first = []
        for k in range(k0, n):
            assert a.step(k * H, H, u[k], y[k]) == OK
            first.append(_bits(a.outputs()))
        a.slave.setFMUstate(state)
        again = []
        for k in range(k0, n):
            a.step(k * H, H, u[k], y[k])
            again.append(_bits(a.outputs()))
        assert again == first
        a.slave.freeFMUstate(state)
        # Deserialised into another instance, which never saw the first k0 steps.
        restored = b.slave.deSerializeFMUstate(blob)
        b.slave.setFMUstate(restored)
        b.slave.freeFMUstate(restored)
        third = []
        for k in range(k0, n):
            b.step(k * H, H, u[k], y[k])
            third.append(_bits(b.outputs()))
        assert third == first
    finally:
        a.close()
        b.close()


def test_parameter_change_is_rolled_back(fmus, detector):
    paths, unzipped = fmus
    kernel = detector.kernel()
    real = next(p for p in kernel.parameter_info if p["type"] == "Real")
    inst = Instance(paths["filter"], unzipped["filter"], "param")
    try:
        vr = inst.vr[real["name"]]
        state = inst.slave.getFMUstate()
        inst.slave.setReal([vr], [real["value"] * 2 + 0.5])
        assert inst.slave.getReal([vr]) == [real["value"] * 2 + 0.5]
        inst.slave.setFMUstate(state)
        inst.slave.freeFMUstate(state)
        assert inst.slave.getReal([vr]) == [real["value"]]
    finally:
        inst.close()


def _errors(inst):
    """The refusals logged: doStep's as fmi2Discard, others as fmi2Error, each under the
    category of its status."""
    return [m for s, c, m in inst.messages
            if (s, c) in ((ERROR, "logStatusError"), (DISCARD, "logStatusDiscard"))]


def test_error_paths_return_discard_with_logged_message(fmus, detector):
    paths, unzipped = fmus
    kernel = detector.kernel()
    m_u, m_y = len(kernel.input_names), len(kernel.output_names)
    u0, y0 = [0.01] * m_u, [0.0] * m_y
    inst = Instance(paths["filter"], unzipped["filter"], "errors")
    try:
        assert inst.step(0.0, H, u0, y0) == OK
        # NaN measurement: refused, not used; the filter predicts over the step and the
        # master goes on with the next sample
        assert inst.step(H, H, u0, [math.nan] + y0[1:]) == DISCARD
        assert "refused" in _errors(inst)[-1] and "nan" in _errors(inst)[-1].lower()
        assert "not used" in _errors(inst)[-1]
        assert "[errors]" in _errors(inst)[-1]  # the instance is named
        assert inst.error_message() in _errors(inst)[-1]
        # infinite command: predicted with the last valid commands
        assert inst.step(2 * H, H, [math.inf] + u0[1:], y0) == DISCARD
        assert "inf" in _errors(inst)[-1].lower() and "last valid" in _errors(inst)[-1]
        # h <= 0: nothing to predict over; the communication point stays
        for h in (0.0, -H):
            assert inst.step(3 * H, h, u0, y0) == DISCARD
            assert f"h = {h!r}" in _errors(inst)[-1]
        assert inst.step(3 * H, H, u0, y0) == OK
        assert inst.outputs()["residual_time"] == 3 * H
        assert inst.outputs()["rejected_samples"] == 4
        # a parameter the kernel rejects: logged at once, every doStep refused until fixed
        p = next(p for p in kernel.parameter_info if p["type"] == "Real" and p["min"] is not None)
        vr = inst.vr[p["name"]]
        inst.slave.setReal([vr], [p["min"] - 1.0])
        assert p["name"] in _errors(inst)[-1] and "rejected" in _errors(inst)[-1]
        assert inst.slave.getReal([vr]) == [p["value"]]  # the old value is kept
        assert inst.step(4 * H, H, u0, y0) == DISCARD
        assert "refused" in _errors(inst)[-1] and p["name"] in _errors(inst)[-1]
        assert "not used" in _errors(inst)[-1]  # predicted over: the master goes on
        inst.slave.setReal([vr], [float(p["value"])])
        assert inst.step(5 * H, H, u0, y0) == OK
        assert inst.error_message() == ""  # emptied by the step that went through
        # setting an output is refused: logged, ignored, and the instance is in the FMI
        # error state (pythonfmu cannot return fmi2Error from setReal): every later
        # doStep is Discard, naming the failure, until a state is restored
        state = inst.slave.getFMUstate()
        inst.slave.setReal([inst.vr["residual_time"]], [9.0])
        assert "cannot be set" in _errors(inst)[-1] and "residual_time" in _errors(inst)[-1]
        assert inst.outputs()["residual_time"] == 5 * H
        assert inst.step(6 * H, H, u0, y0) == DISCARD
        assert "error state" in _errors(inst)[-1] and "residual_time" in _errors(inst)[-1]
        inst.slave.setFMUstate(state)
        inst.slave.freeFMUstate(state)
        assert inst.step(6 * H, H, u0, y0) == OK
    finally:
        inst.close()


def test_errors_without_logging_still_reach_error_message(fmus, detector):
    paths, unzipped = fmus
    kernel = detector.kernel()
    m_u, m_y = len(kernel.input_names), len(kernel.output_names)
    inst = Instance(paths["filter"], unzipped["filter"], "quiet", logging_on=False)
    try:
        assert inst.step(0.0, H, [0.0] * m_u, [math.nan] * m_y) == DISCARD
        assert inst.messages == []  # pythonfmu drops every message when logging is off
        assert "refused" in inst.error_message()
    finally:
        inst.close()


def test_two_instances_and_two_fmus_in_one_process(fmus, detector):
    paths, unzipped = fmus
    other = _stand_in_detector()
    ka, kb, ko = detector.kernel(), detector.kernel(), other.kernel()
    before = {m for m in sys.modules if m.startswith("fdf_filter_slave_")}
    n = 80
    ua, ya = _scenario(ka, n, seed=4)
    ub, yb = _scenario(kb, n, seed=5, damage=0.5)
    uo, yo = _scenario(ko, n, seed=6)
    a = Instance(paths["filter"], unzipped["filter"], "a")
    b = Instance(paths["filter_again"], unzipped["filter_again"], "b")
    o = Instance(paths["other"], unzipped["other"], "o")
    p = Instance(paths["passthrough"], unzipped["passthrough"], "p")
    p_in = [v.valueReference for v in p.md.modelVariables if v.causality == "input"]
    p_out = [v.valueReference for v in p.md.modelVariables if v.causality == "output"]
    assert len(p_in) == len(a.u_vrs + a.y_vrs) and len(p_out) == sum(map(len, a.out.values())) + 1
    try:
        for k in range(n):
            t = k * H
            assert a.step(t, H, ua[k], ya[k]) == OK
            assert b.step(t, H, ub[k], yb[k]) == OK
            assert o.step(t, H, uo[k], yo[k]) == OK
            values = [float(k + i) for i in range(len(p_in))]
            p.slave.setReal(p_in, values)
            p.slave.doStep(t, H)
            got = p.slave.getReal(p_out)
            assert got == [values[j % len(p_in)] for j in range(len(p_out))]
            _assert_same(a.outputs(), _expected(ka, ka.step(ua[k], ya[k], H)), "a")
            _assert_same(b.outputs(), _expected(kb, kb.step(ub[k], yb[k], H)), "b")
            _assert_same(o.outputs(), _expected(ko, ko.step(uo[k], yo[k], H)), "o")
    finally:
        for inst in (a, b, o, p):
            inst.close()
    # one slave module per distinct FMU build, shared by its instances (other tests of
    # the session may have loaded FMUs of their own: look only at these two builds)
    def module_of(key):
        info = json.loads((Path(unzipped[key]) / "resources" / "fdf_fmu_build.json").read_text())
        return f"fdf_filter_slave_{info['build_id']}"
    mods = {module_of("filter"), module_of("other")}
    assert len(mods) == 2 and mods <= set(sys.modules)
    assert len({m for m in sys.modules if m.startswith("fdf_filter_slave_")} - before) <= 2


_ISOLATED_HOST = textwrap.dedent("""
    import json, sys
    from pathlib import Path

    class BlockFdfFmu:
        # The host must not find fdf_fmu: it may be installed (even editable) here.
        def find_spec(self, name, path=None, target=None):
            if name == "fdf_fmu" or name.startswith("fdf_fmu."):
                raise ModuleNotFoundError(f"{name} is blocked in this host")
            return None

    sys.meta_path.insert(0, BlockFdfFmu())
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave

    fmu, unzipped, data = sys.argv[1], sys.argv[2], json.loads(Path(sys.argv[3]).read_text())
    md = read_model_description(fmu)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    names = [v.name for v in md.modelVariables]
    ins = [vr[n] for n in names if n.startswith("u[")] + [vr[n] for n in names if n.startswith("y[")]
    outs = [v for v in md.modelVariables if v.causality == "output" and v.type == "Real"]
    s = FMU2Slave(guid=md.guid, unzipDirectory=unzipped,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="isolated")
    s.instantiate(loggingOn=True)
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    rows, t = [], 0.0
    for u, y, h in zip(data["u"], data["y"], data["h"]):
        s.setReal(ins, u + y)
        s.doStep(t, h)
        t += h
        rows.append(dict(zip([v.name for v in outs], s.getReal([v.valueReference for v in outs]))))
    s.terminate()
    s.freeInstance()
    bundled = sorted({m.__file__ for n, m in sys.modules.items()
                      if n.startswith("fdf_fmu_bundle_") and getattr(m, "__file__", None)})
    leaked = sorted(n for n in sys.modules if n == "fdf_fmu" or n.startswith("fdf_fmu."))
    print(json.dumps({"rows": rows, "bundled": bundled, "leaked": leaked}))
""")


def test_runs_in_a_host_without_fdf_fmu(fmus, detector, tmp_path):
    paths, unzipped = fmus
    kernel = detector.kernel()
    n = 50
    u, y = _scenario(kernel, n, seed=7)
    hs = [H] * 30 + [2 * H] * 20
    (tmp_path / "data.json").write_text(json.dumps({"u": u.tolist(), "y": y.tolist(), "h": hs}))
    (tmp_path / "host.py").write_text(_ISOLATED_HOST)
    # -I: no PYTHONPATH, no user site, no script/cwd on sys.path; the finder blocks the rest.
    run = run_python_host([sys.executable, "-I", str(tmp_path / "host.py"), str(paths["filter"]),
                           str(unzipped["filter"]), str(tmp_path / "data.json")],
                          cwd=tmp_path, timeout=120)
    result = run.result
    assert result["leaked"] == []
    assert result["bundled"] and all(f.startswith(str(unzipped["filter"] / "resources"))
                                     for f in result["bundled"])
    for k, row in enumerate(result["rows"]):
        want = {k2: v for k2, v in _expected(kernel, kernel.step(u[k], y[k], hs[k])).items()
                if k2 in row}
        _assert_same(row, want, f"step {k}")
    report_exit_crash(run)


def test_kernel_nan_is_reported_not_leaked_silently(fmus, monkeypatch):
    # The slave object in-process (as pythonfmu's C layer would create it), with a
    # kernel whose result carries a NaN residual measure.
    _, unzipped = fmus
    resources = unzipped["filter"] / "resources"
    module_name = (resources / "slavemodule.txt").read_text().strip()
    monkeypatch.syspath_prepend(str(resources))
    module = __import__(module_name)
    slave = module.FaultDetectionFilterSlave(instance_name="nan", resources=str(resources))
    real_step = slave._kernel.step

    def step_with_nan(u, y, h):
        out = real_step(u, y, h)
        measure = np.array(out.residual_measure, dtype=float)
        measure[0] = math.nan
        return type(out)(**{**{f: getattr(out, f) for f in out.__dataclass_fields__},
                            "residual_measure": measure})

    monkeypatch.setattr(slave._kernel, "step", step_with_nan)
    slave.setup_experiment(0.0)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    assert slave.do_step(0.0, H) is False
    assert "NaN" in slave.log_queue[-1].msg and slave.log_queue[-1].status == DISCARD
    vr = slave.interface.vr("residual_measure[1]")
    assert math.isnan(slave.get_real([vr])[0])


def test_a_repeated_communication_point_is_refused_at_a_rig_clock_time(fmus):
    """At t0 = 1.7e9 s a relative tolerance of 1e-9 was 1.7 s: a repeated or backwards
    communication point was filtered as the next sample."""
    assert_continuity_at_clock_time(fmus[0]["filter"], H)


def test_leaving_initialisation_with_a_refused_fixed_parameter_is_refused(fmus):
    """A fixed parameter refused in initialisation mode can never be set again after it:
    fmi2ExitInitializationMode is refused naming it (the error state: pythonfmu returns
    fmi2OK, the next doStep names it), not every step refused "until it is set"."""
    from fdf_fmu.masters.fmpy_host import FmuInstance
    inst = FmuInstance(fmus[0]["filter"], "fixed", unzipped=fmus[1]["filter"])
    try:
        inst.call("setupExperiment", None, 0.0)
        inst.call("enterInitializationMode")
        inst.call("setReal", [inst.vr["diagnosis_window"]], [-1.0])
        inst.call("exitInitializationMode")
        assert inst.status("doStep", 0.0, H) == DISCARD  # still in initialisation mode
        text = inst.log_text()
        assert "fmi2ExitInitializationMode refused: parameter diagnosis_window = -1.0" in text
        assert "fixed after initialisation" in text and "initializationMode" in text
    finally:
        inst.close()


def test_outputs_current_says_whether_the_outputs_are_this_samples(fmus):
    assert_outputs_current_follows_the_samples(fmus[0]["filter"], H, fmus[1]["filter"])
