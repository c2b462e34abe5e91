"""Tests of the C plant FMU (fdf_fmu.fmu.plant, fdf_fmu/fmu/c/*.c).

The FMUs are built once per session; every numeric check compares with a scipy
reference built from the exponential of the augmented matrix [[A, B], [0, 0]] h.
"""

from __future__ import annotations

import ctypes
import os
import subprocess
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
import scipy.linalg
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Model, FMU2Slave, fmi2CallbackAllocateMemoryTYPE,
                       fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                       fmi2CallbackLoggerTYPE)
from fmpy.validation import validate_fmu

from fdf_fmu.model import load_model
from fdf_fmu.fmu.plant import PlantFMUBuildError, build_plant_fmu, value_references

from c_hosts import compile_c_host
from fmu_checks import fmutool_check

H = 0.01


# --------------------------------------------------------------------------------------
# Fixtures and helpers
# --------------------------------------------------------------------------------------

class Built:
    """A built plant FMU, unzipped, with its model and layout."""

    def __init__(self, model, path: Path, unzip_dir: Path):
        self.model = model
        self.path = path
        self.unzip_dir = unzip_dir
        self.md = read_model_description(str(path))
        self.vr = value_references(model.n_states, model.n_inputs, model.n_outputs)


@pytest.fixture(scope="session")
def build_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("plant_fmu")


def _build(name, build_dir):
    model = load_model(name)
    path = build_plant_fmu(model, build_dir / name)
    return Built(model, path, Path(extract(str(path), str(build_dir / f"{name}_unzipped"))))


@pytest.fixture(scope="session")
def fighter(build_dir):
    return _build("fighter_h0.5km_ma0.6", build_dir)


@pytest.fixture(scope="session")
def f16(build_dir):
    return _build("f16_lateral_502fts", build_dir)


class LogCapture:
    """fmi2 callbacks whose logger records (status, category, message)."""

    def __init__(self):
        self.records: list[tuple[int, str, str]] = []

        def logger(env, instance, status, category, message):
            self.records.append((status, category.decode(), message.decode()))

        self._logger = fmi2CallbackLoggerTYPE(logger)  # keep the ctypes objects alive
        self._calloc = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
        self._free = fmi2CallbackFreeMemoryTYPE(fmpy.free)
        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = self._logger
        self.callbacks.allocateMemory = self._calloc
        self.callbacks.freeMemory = self._free

    def messages(self):
        return [m for _, _, m in self.records]


def slave(built: Built, name="plant", log: LogCapture | None = None, logging_on=False,
          cls=FMU2Slave):
    fmu = cls(guid=built.md.guid, unzipDirectory=str(built.unzip_dir),
              modelIdentifier=built.md.coSimulation.modelIdentifier, instanceName=name)
    fmu.instantiate(callbacks=log.callbacks if log else None, loggingOn=logging_on)
    return fmu


def start(fmu, built, *, surface=0, degree=0.0, onset=0.0, x0=None, A=None, B=None):
    vr = built.vr
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setInteger([vr.fault_surface], [surface])
    fmu.setReal([vr.fault_degree, vr.fault_onset_time], [degree, onset])
    if x0 is not None:
        fmu.setReal(vr.x0, list(x0))
    if A is not None:
        fmu.setReal([int(v) for v in vr.A.flat], list(np.asarray(A, float).flat))
    if B is not None:
        fmu.setReal([int(v) for v in vr.B.flat], list(np.asarray(B, float).flat))
    fmu.exitInitializationMode()


def run_cs(fmu, built, U, h=H):
    """ZOH loop: u_k set, step [k h, (k+1) h], y read at (k+1) h."""
    Y = np.empty((len(U), built.model.n_outputs))
    for k, u in enumerate(U):
        fmu.setReal(built.vr.u, list(u))
        fmu.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
        Y[k] = fmu.getReal(built.vr.y)
    return Y


def zoh(A, B, h):
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * h, B * h
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


def reference_cs(model, U, h=H, *, surface=0, degree=0.0, onset=0.0, x0=None, A=None, B=None):
    """scipy reference of the ZOH loop, the fault switching B's column at the onset
    (a step holding the onset is split there)."""
    A = model.A if A is None else np.asarray(A, float)
    B = model.B if B is None else np.asarray(B, float)
    Bf = B.copy()
    if surface:
        Bf[:, surface - 1] *= 1.0 - degree
    Phi, G = zoh(A, B, h)
    _, Gf = zoh(A, Bf, h)
    x = np.zeros(model.n_states) if x0 is None else np.asarray(x0, float)
    Y = np.empty((len(U), model.n_outputs))
    for k, u in enumerate(U):
        t0, t1 = k * h, (k + 1) * h
        if surface and t0 + 1e-12 < onset < t1 - 1e-12:
            P1, G1 = zoh(A, B, onset - t0)
            P2, G2 = zoh(A, Bf, t1 - onset)
            x = P2 @ (P1 @ x + G1 @ u) + G2 @ u
        elif surface and t0 >= onset - 1e-12:
            x = Phi @ x + Gf @ u
        else:
            x = Phi @ x + G @ u
        Y[k] = model.C @ x + model.D @ u
    return Y


def rel_err(Y, Yref):
    return float(np.max(np.abs(Y - Yref)) / np.max(np.abs(Yref)))


def inputs(model, n_steps=500, seed=1):
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 0.05, size=(n_steps, model.n_inputs))


def expect_error(call, *fragments, log: LogCapture):
    """The call fails with fmi2Error and the last logged message holds every fragment."""
    n_before = len(log.records)
    with pytest.raises(FMICallException) as info:
        call()
    assert info.value.status == 3  # fmi2Error
    new = log.records[n_before:]
    assert new, "no message was logged"
    status, category, message = new[-1]
    assert status == 3 and category == "logStatusError"
    for frag in fragments:
        assert frag in message, f"{frag!r} not in {message!r}"
    return message


# --------------------------------------------------------------------------------------
# Packaging and model description
# --------------------------------------------------------------------------------------

def test_validate_and_dump(fighter, f16, capsys):
    for built in (fighter, f16):
        assert validate_fmu(str(built.path)) == []
        fmpy.dump(str(built.path))
        md = built.md
        assert md.fmiVersion == "2.0" and md.variableNamingConvention == "structured"
        assert md.modelExchange is not None and md.coSimulation is not None
        assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
        assert not md.coSimulation.providesDirectionalDerivative
        defined = {u.name for u in md.unitDefinitions}
        for v in md.modelVariables:
            assert v.description, v.name
            if v.type == "Real":
                assert v.unit and v.unit in defined, v.name
        n, m, p = built.model.n_states, built.model.n_inputs, built.model.n_outputs
        assert len(md.derivatives) == n and len(md.outputs) == p
        names = {v.name: v for v in md.modelVariables}
        for k, s in enumerate(built.model.inputs):
            assert names[f"u[{k + 1}]"].unit == s.unit and s.name in names[f"u[{k + 1}]"].description
            assert names[f"u[{k + 1}]"].valueReference == built.vr.u[k]
        assert names["fault_surface"].type == "Integer"
        assert float(names[f"A[{n},{n}]"].start) == built.model.A[-1, -1]
        assert float(names[f"B[{n},{m}]"].start) == built.model.B[-1, -1]
    assert "Continuous States" in capsys.readouterr().out


def test_archive_layout_and_identifier(fighter, f16):
    assert fighter.path.name == "FighterPlant.fmu" and f16.path.name == "F16LateralPlant.fmu"
    names = set(zipfile.ZipFile(fighter.path).namelist())
    for f in ("modelDescription.xml", "binaries/linux64/FighterPlant.so",
              "documentation/index.html", "sources/fmi2_glue.c", "sources/fmi2_glue.h",
              "sources/plant_model.c", "sources/model.c", "sources/glue_config.h",
              "sources/config.h", "sources/model_interface.h", "sources/buildDescription.xml"):
        assert f in names
    # Units of the matrix parameters are derived from the signals' units.
    units = {v.name: v.unit for v in fighter.md.modelVariables}
    assert units["A[1,1]"] == "1/s" and units["A[1,2]"] == "1" and units["der(x[2])"] == "rad/s2"
    assert {u.name for u in f16.md.unitDefinitions} >= {"deg", "rad/(deg.s2)"}


def test_sources_rebuild(fighter, tmp_path):
    """The sources/ folder alone (plus the FMI headers) rebuilds the binary."""
    src = fighter.unzip_dir / "sources"
    inc = Path(os.path.dirname(fmpy.__file__)) / "c-code"
    out = tmp_path / "rebuilt.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", f"-I{src}", f"-I{inc}",
                    *(str(src / n) for n in ("fmi2_glue.c", "plant_model.c", "model.c")),
                    "-lm", "-o", str(out)], check=True, capture_output=True)
    assert out.stat().st_size > 0


def test_deterministic_model_description(fighter, tmp_path):
    again = build_plant_fmu(fighter.model, tmp_path)
    xml = lambda p: zipfile.ZipFile(p).read("modelDescription.xml")
    assert xml(again) == xml(fighter.path)
    assert again.read_bytes() == fighter.path.read_bytes()  # the whole archive, too
    other = build_plant_fmu(fighter.model, tmp_path / "other", model_identifier="OtherPlant")
    assert read_model_description(str(other)).guid != fighter.md.guid


def test_a_plant_fmu_is_current_exactly_when_a_build_would_reproduce_it(fighter, tmp_path):
    """``plant_fmu_is_current`` (what ``cosim --fmu-dir`` reuses): the built FMU is; the
    same FMU for another identifier, a changed airframe, a damaged archive, one without
    its binary or a missing file are not."""
    from fdf_fmu.fmu.plant import plant_fmu_is_current
    model = fighter.model
    assert plant_fmu_is_current(model, fighter.path)
    assert not plant_fmu_is_current(model, fighter.path, model_identifier="OtherPlant")
    air = model.aircraft_model()
    moved = model.with_aircraft(air.with_matrices(A=air.A * (1 + 1e-12)))
    assert not plant_fmu_is_current(moved, fighter.path)
    broken = tmp_path / "broken.fmu"
    broken.write_bytes(fighter.path.read_bytes()[:1000])
    assert not plant_fmu_is_current(model, broken)
    assert not plant_fmu_is_current(model, tmp_path / "missing.fmu")
    stripped = tmp_path / "stripped.fmu"
    with zipfile.ZipFile(fighter.path) as zin, zipfile.ZipFile(stripped, "w") as zout:
        for item in zin.infolist():
            if not item.filename.startswith("binaries/linux64/"):
                zout.writestr(item, zin.read(item))
    assert not plant_fmu_is_current(model, stripped, platforms=("linux64",))


def test_missing_compiler_message(fighter, tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no gcc here
    with pytest.raises(PlantFMUBuildError, match="'gcc' not found"):
        build_plant_fmu(fighter.model, tmp_path / "out")
    with pytest.raises(PlantFMUBuildError, match="not a C identifier"):
        build_plant_fmu(fighter.model, tmp_path / "out", model_identifier="1bad-name")


def test_fmutool_check(fighter, f16):
    for built in (fighter, f16):
        fmutool_check(built.path)


# --------------------------------------------------------------------------------------
# Co-simulation: exact ZOH
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("fault", [
    dict(),                                            # intact
    dict(surface=2, degree=0.2, onset=1.0),            # onset on a communication point
    dict(surface=5, degree=0.6, onset=1.2345),         # onset inside a step: split
    dict(surface=1, degree=1.0, onset=-1.0),           # surface gone from the start
])
def test_cs_matches_scipy(fighter, fault):
    U = inputs(fighter.model)
    fmu = slave(fighter)
    start(fmu, fighter, **fault)
    Y = run_cs(fmu, fighter, U)
    fmu.terminate()
    fmu.freeInstance()
    Yref = reference_cs(fighter.model, U, **fault)
    err = rel_err(Y, Yref)
    assert err <= 1e-12, err  # measured about 1e-15 .. 1e-14
    if fault:
        intact = reference_cs(fighter.model, U)
        assert rel_err(intact, Yref) > 1e-3  # the fault really changes the response


def test_cs_variable_step_sizes(fighter):
    """Changing h recomputes the step matrices (no stale cache)."""
    model = fighter.model
    U = inputs(model, 60, seed=3)
    fmu = slave(fighter)
    start(fmu, fighter)
    x = np.zeros(model.n_states)
    t = 0.0
    for k, u in enumerate(U):
        h = [0.01, 0.02, 0.005][k % 3]
        fmu.setReal(fighter.vr.u, list(u))
        fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
        t += h
        Phi, G = zoh(model.A, model.B, h)
        x = Phi @ x + G @ u
        assert np.allclose(fmu.getReal(fighter.vr.x), x, rtol=1e-12, atol=1e-15)
    fmu.freeInstance()


@pytest.mark.parametrize("h", [1e-4, 0.3, 2.5, 40.0])
def test_cs_long_and_short_steps(f16, h):
    """Steps that need scaling and squaring (||[A B] h||_1 > 5.4) stay exact."""
    model = f16.model
    rng = np.random.default_rng(4)
    x0, u = rng.normal(0, 0.1, model.n_states), rng.normal(0, 5.0, model.n_inputs)
    fmu = slave(f16)
    start(fmu, f16, x0=x0)
    Y = run_cs(fmu, f16, [u, u], h=h)
    fmu.freeInstance()
    Yref = reference_cs(model, [u, u], h=h, x0=x0)
    assert rel_err(Y, Yref) <= 1e-12, rel_err(Y, Yref)


def test_perturbed_plant_through_parameters(fighter):
    model = fighter.model
    rng = np.random.default_rng(7)
    A = model.A * (1 + 0.1 * rng.standard_normal(model.A.shape))
    B = model.B * (1 + 0.1 * rng.standard_normal(model.B.shape))
    x0 = rng.normal(0, 0.02, model.n_states)
    U = inputs(model, 300, seed=2)
    fault = dict(surface=4, degree=0.5, onset=0.777)
    fmu = slave(fighter)
    start(fmu, fighter, x0=x0, A=A, B=B, **fault)
    Y = run_cs(fmu, fighter, U)
    fmu.freeInstance()
    Yref = reference_cs(model, U, x0=x0, A=A, B=B, **fault)
    assert rel_err(Y, Yref) <= 1e-12
    assert rel_err(reference_cs(model, U, x0=x0, **fault), Yref) > 1e-3
    # with_matrices gives the same reference
    assert rel_err(reference_cs(model.with_matrices(A=A, B=B), U, x0=x0, **fault), Yref) == 0


def test_f16_partial_measurement(f16):
    model = f16.model
    assert model.n_outputs < model.n_states
    U = inputs(model, 400, seed=5) * 20  # degrees
    for fault in (dict(), dict(surface=1, degree=0.3, onset=2.005)):
        fmu = slave(f16)
        start(fmu, f16, **fault)
        Y = run_cs(fmu, f16, U)
        fmu.freeInstance()
        assert rel_err(Y, reference_cs(model, U, **fault)) <= 1e-12


def test_two_instances_are_independent(fighter):
    U1, U2 = inputs(fighter.model, 200, 11), inputs(fighter.model, 200, 12)
    a, b = slave(fighter, "a"), slave(fighter, "b")
    start(a, fighter)
    start(b, fighter, surface=3, degree=0.4, onset=0.5)
    Ya, Yb = [], []
    for k in range(200):  # interleaved calls
        for fmu, U, Ys in ((a, U1, Ya), (b, U2, Yb)):
            fmu.setReal(fighter.vr.u, list(U[k]))
            fmu.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
            Ys.append(fmu.getReal(fighter.vr.y))
    a.freeInstance()
    b.freeInstance()
    assert rel_err(np.array(Ya), reference_cs(fighter.model, U1)) <= 1e-12
    assert rel_err(np.array(Yb), reference_cs(fighter.model, U2, surface=3, degree=0.4,
                                              onset=0.5)) <= 1e-12


def test_fmu_state_rollback_is_bit_identical(fighter):
    model = fighter.model
    U = inputs(model, 200, seed=9)
    fmu = slave(fighter)
    start(fmu, fighter, surface=2, degree=0.3, onset=1.505)  # onset after the snapshot
    run_cs(fmu, fighter, U[:100])
    state = fmu.getFMUstate()
    blob = fmu.serializeFMUstate(state)
    cont = lambda f: np.array([_step(f, fighter, 100 + k, U[100 + k]) for k in range(100)])
    first = cont(fmu)
    fmu.setFMUstate(state)
    second = cont(fmu)
    assert np.array_equal(first, second)
    fmu.freeFMUstate(state)
    # A fresh instance restored from the serialized bytes continues identically too.
    other = slave(fighter, "restored")
    start(other, fighter)
    restored = other.deSerializeFMUstate(blob)
    other.setFMUstate(restored)
    third = cont(other)
    assert np.array_equal(first, third)
    other.freeFMUstate(restored)
    other.freeInstance()
    fmu.freeInstance()
    assert rel_err(first, reference_cs(model, U, surface=2, degree=0.3, onset=1.505)[100:]) < 1e-12


def _step(fmu, built, k, u):
    fmu.setReal(built.vr.u, list(u))
    fmu.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
    return fmu.getReal(built.vr.y)


# --------------------------------------------------------------------------------------
# Model exchange
# --------------------------------------------------------------------------------------

def _exact_piecewise(model, breaks, levels, times, *, surface=0, degree=0.0, onset=np.inf):
    """Exact x(t) for piecewise-constant inputs (levels[k] on [breaks[k], breaks[k+1]))
    and a fault from `onset`: propagate between all switching times."""
    Bf = model.B.copy()
    if surface:
        Bf[:, surface - 1] *= 1 - degree
    switch = sorted(set(list(breaks) + ([onset] if surface else [])))
    def u_at(t):
        k = np.searchsorted(breaks, t, side="right") - 1
        return levels[max(k, 0)]
    out = []
    for t in times:
        x, tp = np.zeros(model.n_states), 0.0
        for s in [s for s in switch if 0 < s < t] + [t]:
            B = Bf if (surface and tp >= onset) else model.B
            Phi, G = zoh(model.A, B, s - tp)
            x = Phi @ x + G @ u_at(tp)
            tp = s
        out.append(model.C @ x + model.D @ u_at(t))
    return np.array(out)


def test_me_cvode_matches_exact(fighter):
    model = fighter.model
    m = model.n_inputs
    breaks = np.array([0.0, 1.0, 2.0])
    levels = np.array([[0.05, -0.02, 0.03, 0.01, -0.04],
                       [-0.03, 0.04, -0.01, 0.02, 0.03],
                       [0.02, 0.01, 0.02, -0.03, 0.01]])[:, :m]
    rows = [(0.0, *levels[0]), (1.0, *levels[0]), (1.0, *levels[1]), (2.0, *levels[1]),
            (2.0, *levels[2]), (4.0, *levels[2])]
    signals = np.array(rows, dtype=[("time", float)] + [(f"u[{j + 1}]", float) for j in range(m)])
    fault = dict(surface=2, degree=0.25, onset=1.5)
    res = simulate_fmu(str(fighter.path), fmi_type="ModelExchange", solver="CVode",
                       relative_tolerance=1e-8, stop_time=4.0, output_interval=0.05,
                       input=signals, start_values={"fault_surface": 2, "fault_degree": 0.25,
                                                    "fault_onset_time": 1.5},
                       output=[f"y[{k + 1}]" for k in range(model.n_outputs)])
    Y = np.column_stack([res[f"y[{k + 1}]"] for k in range(model.n_outputs)])
    # at input-switching instants both the before and after rows exist; compare away from them
    keep = np.array([not np.any(np.isclose(t, [1.0, 2.0])) for t in res["time"]])
    Yref = _exact_piecewise(model, breaks, levels, res["time"][keep], **fault)
    err = rel_err(Y[keep], Yref)
    print(f"ME CVode rtol 1e-8: max relative error {err:.2e}")
    # measured 1.7e-6 with and without the fault (2e-8 at rtol 1e-10, 8e-5 at 1e-6):
    # the error is CVode's, the onset event adds none
    assert err <= 1e-5, err
    intact = _exact_piecewise(model, breaks, levels, res["time"][keep])
    assert rel_err(intact, Yref) > 1e-3

    # fmpy's own co-simulation master on the same input (breaks on its grid): exact
    res = simulate_fmu(str(fighter.path), fmi_type="CoSimulation", stop_time=4.0,
                       output_interval=0.05, input=signals,
                       start_values={"fault_surface": 2, "fault_degree": 0.25,
                                     "fault_onset_time": 1.5},
                       output=[f"y[{k + 1}]" for k in range(model.n_outputs)])
    Y = np.column_stack([res[f"y[{k + 1}]"] for k in range(model.n_outputs)])
    err_cs = rel_err(Y, _exact_piecewise(model, breaks, levels, res["time"], **fault))
    assert err_cs <= 1e-12, err_cs


def test_me_announces_fault_onset_as_time_event(fighter):
    fmu = slave(fighter, cls=FMU2Model)
    start(fmu, fighter, surface=1, degree=0.5, onset=0.75)
    info = fmu.newDiscreteStates()
    # fmpy returns (newDiscreteStatesNeeded, terminateSimulation, nominalsChanged,
    #               valuesChanged, nextEventTimeDefined, nextEventTime)
    assert info[4] and info[5] == 0.75
    fmu.enterContinuousTimeMode()
    fmu.setReal(fighter.vr.u, [0.1, 0.0, 0.0, 0.0, 0.0])
    dx = (ctypes.c_double * 5)()
    fmu.getDerivatives(dx, 5)
    assert np.allclose(list(dx), fighter.model.B[:, 0] * 0.1, rtol=1e-15)
    fmu.setTime(0.75)
    fmu.getDerivatives(dx, 5)
    assert np.allclose(list(dx), fighter.model.B[:, 0] * 0.05, rtol=1e-15)
    fmu.enterEventMode()
    info = fmu.newDiscreteStates()
    assert not info[4]  # nothing ahead any more
    fmu.freeInstance()


# --------------------------------------------------------------------------------------
# Error paths
# --------------------------------------------------------------------------------------

def test_error_paths_return_error_and_log(fighter):
    vr = fighter.vr
    log = LogCapture()
    fmu = slave(fighter, "errors", log=log)  # logging off: errors are logged anyway
    e = lambda call, *frag: expect_error(call, *frag, log=log)

    e(lambda: fmu.doStep(0.0, H), "doStep(t = 0", "instantiated")
    e(lambda: fmu.setReal([vr.fault_degree], [1.5]), "fault_degree = 1.5", "not clipped")
    e(lambda: fmu.setReal([vr.fault_degree], [-0.1]), "fault_degree = -0.1")
    e(lambda: fmu.setInteger([vr.fault_surface], [6]), "fault_surface = 6", "1..5")
    e(lambda: fmu.setInteger([vr.fault_surface], [-1]), "fault_surface = -1")
    e(lambda: fmu.setReal([vr.u[0]], [float("nan")]), "u[1] = nan", "not a finite")
    e(lambda: fmu.setReal([int(vr.A[0, 1])], [float("inf")]), "A[1,2] = inf")
    e(lambda: fmu.setReal([vr.fault_onset_time], [float("nan")]), "fault_onset_time")
    e(lambda: fmu.setReal([vr.n_real + 7], [1.0]), "unknown value reference")
    e(lambda: fmu.getReal([10 ** 6]), "value reference 1000000")
    e(lambda: fmu.setReal([vr.y[0]], [1.0]), "y[1]", "cannot be set")
    e(lambda: fmu.setInteger([0], [1]), "u[1]", "not a Integer")
    # a rejected value changed nothing
    assert fmu.getReal([vr.fault_degree, vr.u[0], int(vr.A[0, 1])]) == \
        [0.0, 0.0, fighter.model.A[0, 1]]
    assert fmu.getInteger([vr.fault_surface]) == [0]
    # a batch with one bad value is rejected as a whole
    e(lambda: fmu.setReal([vr.u[0], vr.fault_degree], [0.3, 2.0]), "fault_degree = 2")
    assert fmu.getReal([vr.u[0]]) == [0.0]

    start(fmu, fighter)
    e(lambda: fmu.doStep(0.0, 0.0), "communicationStepSize = 0", "positive")
    e(lambda: fmu.doStep(0.0, -H), "communicationStepSize = -0.01")
    e(lambda: fmu.doStep(0.0, float("nan")), "h = nan")
    e(lambda: fmu.doStep(5.0, H), "doStep(t = 5", "at t = 0")
    e(lambda: fmu.setReal([int(vr.A[0, 0])], [1.0]), "A[1,1]", "is fixed")
    e(lambda: fmu.setReal([vr.x0[0]], [1.0]), "x0[1]", "is fixed")
    e(lambda: fmu.enterInitializationMode(), "fmi2EnterInitializationMode")
    e(lambda: fmu.getDirectionalDerivative([vr.y[0]], [vr.u[0]], [1.0]),
      "not provided")
    e(lambda: fmu.deSerializeFMUstate(b"\0" * 16), "fmi2DeSerializeFMUstate")
    state = fmu.getFMUstate()
    blob = bytearray(fmu.serializeFMUstate(state))
    blob[0] ^= 0xFF
    e(lambda: fmu.deSerializeFMUstate(bytes(blob)), "not a state of this FMU")
    fmu.freeFMUstate(state)
    # tunable parameters may change between steps; the plant still works after errors
    fmu.setReal([vr.fault_degree], [0.5])
    fmu.setInteger([vr.fault_surface], [1])
    fmu.doStep(0.0, H)
    fmu.terminate()
    e(lambda: fmu.doStep(H, H), "terminated")
    e(lambda: fmu.setReal([vr.u[0]], [0.0]), "u[1]", "after fmi2Terminate")
    fmu.freeInstance()
    assert all(cat == "logStatusError" for st, cat, _ in log.records if st == 3)


def test_overflowing_step_is_an_error_not_garbage(fighter):
    log = LogCapture()
    fmu = slave(fighter, "unstable", log=log)
    A = fighter.model.A.copy()
    A[0, 0] = 10.0  # an unstable plant: e^{A h} overflows for h = 1000 s
    start(fmu, fighter, A=A, x0=np.full(5, 0.1))
    expect_error(lambda: fmu.doStep(0.0, 1000.0), "overflow", "h = 1000", "A[1,1] = 10",
                 log=log)
    assert fmu.getReal(fighter.vr.x) == [0.1] * 5  # state untouched
    fmu.doStep(0.0, H)  # and a sane step still works
    fmu.freeInstance()


def test_error_paths_model_exchange_and_instantiate(fighter):
    log = LogCapture()
    fmu = slave(fighter, "me", log=log, cls=FMU2Model)
    dx = (ctypes.c_double * 5)()
    expect_error(lambda: fmu.getDerivatives(dx, 5), "fmi2GetDerivatives", "instantiated", log=log)
    start(fmu, fighter)
    expect_error(lambda: fmu.setContinuousStates(dx, 5), "in state eventMode",
                 "allows it in continuousTimeMode", log=log)
    expect_error(lambda: fmu.getDerivatives(dx, 4), "nx = 4", log=log)
    fmu.enterContinuousTimeMode()
    expect_error(lambda: fmu.setReal([fighter.vr.fault_degree], [0.1]), "tunable", log=log)
    expect_error(lambda: fmu.setInteger([fighter.vr.fault_surface], [1]), "tunable", log=log)
    bad = (ctypes.c_double * 5)(0, float("nan"), 0, 0, 0)
    expect_error(lambda: fmu.setContinuousStates(bad, 5), "x[2] = nan", log=log)
    fmu.freeInstance()

    # wrong GUID: no instance, a logged reason
    log2 = LogCapture()
    wrong = FMU2Slave(guid="{not-this-one}", unzipDirectory=str(fighter.unzip_dir),
                      modelIdentifier="FighterPlant", instanceName="wrong")
    with pytest.raises(Exception, match="Failed to instantiate"):
        wrong.instantiate(callbacks=log2.callbacks)
    assert any("GUID" in m and "{not-this-one}" in m for m in log2.messages())
    wrong.freeLibrary()


def test_debug_logging_events(fighter):
    log = LogCapture()
    fmu = slave(fighter, "events", log=log, logging_on=True)
    fmu.setDebugLogging(True, ["logEvents"])
    start(fmu, fighter, surface=1, degree=0.5, onset=0.015)
    fmu.doStep(0.0, H)
    fmu.doStep(H, H)
    fmu.freeInstance()
    assert any("split" in m and "logEvents" == c for _, c, m in log.records)


# --------------------------------------------------------------------------------------
# Plain C host
# --------------------------------------------------------------------------------------

def test_plain_c_host(fighter, tmp_path):
    host = compile_c_host("plant_host.c", tmp_path / "plant_host")
    model, vr = fighter.model, fighter.vr
    n_steps, fault = 200, dict(surface=2, degree=0.2, onset=0.905)
    lib = fighter.unzip_dir / "binaries" / "linux64" / "FighterPlant.so"
    proc = subprocess.run([str(host), str(lib), fighter.md.guid, str(model.n_inputs),
                           str(model.n_outputs), str(n_steps), repr(H), str(vr.fault_surface),
                           str(vr.fault_degree), str(vr.fault_onset_time),
                           str(fault["surface"]), repr(fault["degree"]), repr(fault["onset"])],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    printed = np.array([[float(v) for v in line.split()] for line in proc.stdout.splitlines()])
    assert printed.shape == (n_steps, 1 + model.n_outputs)
    # the host's input: u_j = 0.01 (j + 1) (-1)^(k // 25)
    k = np.arange(n_steps)
    U = 0.01 * np.outer(np.where((k // 25) % 2 == 0, 1.0, -1.0), np.arange(1, model.n_inputs + 1))
    Yref = reference_cs(model, U, **fault)
    assert np.allclose(printed[:, 0], (k + 1) * H, rtol=0, atol=1e-12)
    assert rel_err(printed[:, 1:], Yref) <= 1e-12


# --------------------------------------------------------------------------------------
# Measurement effects and double faults: the C plant equals fdf_fmu.flight
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def actuated(build_dir):
    from fdf_fmu.model import model_from_dict
    d = {**load_model().to_dict(), "inputs_are": "commands",
         "actuators": {"default": {"time_constant": 0.04},
                       "rudder": {"natural_frequency": 40.0, "damping": 0.7}}}
    model = model_from_dict(d)
    path = build_plant_fmu(model, build_dir / "actuated", model_identifier="ActuatedPlant")
    return Built(model, path, Path(extract(str(path), str(build_dir / "actuated_unzipped"))))


def _fly_effects(built, U, delays, bias, faults):
    """CS loop reading y at each communication point before setting u_k (y_k)."""
    vr = built.vr
    fmu = slave(built, "effects")
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    (s1, z1, t1), (s2, z2, t2) = faults
    fmu.setInteger([vr.fault_surface, vr.fault2_surface, *vr.measurement_delay_steps],
                   [s1, s2, *delays])
    fmu.setReal([vr.fault_degree, vr.fault_onset_time, vr.fault2_degree, vr.fault2_onset_time,
                 *vr.sensor_bias], [z1, t1, z2, t2, *bias])
    fmu.exitInitializationMode()
    Y = np.empty((len(U), built.model.n_outputs))
    for k, u in enumerate(U):
        fmu.setReal(vr.u, list(u))
        Y[k] = fmu.getReal(vr.y)
        fmu.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
    fmu.terminate()
    fmu.freeInstance()
    return Y


@pytest.mark.parametrize("which", ["fighter", "actuated"])
def test_cs_effects_equal_the_flight_plant(request, which):
    from fdf_fmu.flight.plant import delayed_outputs, simulate_plant
    built = request.getfixturevalue(which)
    m = built.model
    U = inputs(m, 600)
    delays = [0, 1, 3, 0, 4]
    bias = [0.001, -0.002, 0.0, 0.003, 0.01]
    names = m.input_names
    faults = [(2, 0.3, 2.005), (3, 0.4, 3.0)]
    Y = _fly_effects(built, U, delays, bias, faults)
    _, Yref = simulate_plant(m, U, H, names[1], 0.3, 2.005, extra_faults=[(names[2], 0.4, 3.0)])
    Yref = delayed_outputs(Yref, delays) + np.array(bias)
    assert rel_err(Y, Yref) < 1e-12
    # the effects act: without them the outputs differ
    _, Yplain = simulate_plant(m, U, H, names[1], 0.3, 2.005)
    assert rel_err(Yplain, Yref) > 1e-3


def test_effect_parameters_are_refused_with_a_message(fighter):
    vr = fighter.vr
    log = LogCapture()
    fmu = slave(fighter, "bad", log=log)
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    expect_error(lambda: fmu.setInteger([vr.measurement_delay_steps[2]], [101]),
                 "measurement_delay_steps[3] = 101 is out of range", log=log)
    expect_error(lambda: fmu.setInteger([vr.fault_surface, vr.fault2_surface], [2, 2]),
                 "fault_surface = fault2_surface = 2", log=log)
    expect_error(lambda: fmu.setReal([vr.fault2_degree], [1.5]), "fault2_degree = 1.5", log=log)
    expect_error(lambda: fmu.setReal([vr.sensor_bias[0]], [float("nan")]),
                 "sensor_bias[1] = nan", log=log)
    fmu.exitInitializationMode()
    expect_error(lambda: fmu.setInteger([vr.measurement_delay_steps[0]], [1]),
                 "parameter measurement_delay_steps[1] is fixed", log=log)
    fmu.terminate()
    fmu.freeInstance()
    me = slave(fighter, "me", log=log, cls=FMU2Model)
    me.setupExperiment(startTime=0.0)
    me.enterInitializationMode()
    expect_error(lambda: me.setInteger([vr.measurement_delay_steps[0]], [2]),
                 "needs co-simulation", log=log)
    me.freeInstance()


def test_delay_line_is_part_of_the_fmu_state(fighter):
    vr = fighter.vr
    U = inputs(fighter.model, 60)
    fmu = slave(fighter, "ring")
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setInteger(vr.measurement_delay_steps, [5, 0, 7, 0, 2])
    fmu.exitInitializationMode()
    for k in range(30):
        fmu.setReal(vr.u, list(U[k]))
        fmu.doStep(k * H, H)
    state = fmu.serializeFMUstate(fmu.getFMUstate())
    first = []
    for k in range(30, 60):
        fmu.setReal(vr.u, list(U[k]))
        fmu.doStep(k * H, H)
        first.append(fmu.getReal(vr.y))
    fmu.setFMUstate(fmu.deSerializeFMUstate(state))
    again = []
    for k in range(30, 60):
        fmu.setReal(vr.u, list(U[k]))
        fmu.doStep(k * H, H)
        again.append(fmu.getReal(vr.y))
    fmu.terminate()
    fmu.freeInstance()
    assert np.array_equal(np.array(first), np.array(again))
