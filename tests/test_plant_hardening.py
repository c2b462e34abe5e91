"""Hardening of the C plant FMU (issue 8) and its one interface contract (issue 9).

* model text cannot reach the compiler as code (injection through the model name),
  and every name, description and unit round-trips through XML or is refused;
* a diverging state or an input outside its declared range is an fmi2Error that
  names the time, the variable and the value; the FMI 2.0 state machine is enforced;
* the variables are defined once (``fdf_fmu.fmu.interface_plant``), the units, the zip
  writer and the GUID come from ``fdf_fmu.fmu.packaging``.

Every numeric reference is computed here with scipy, never by the code under test.
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
import shutil
import subprocess
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi2 import FMU2Model, FMU2Slave
from fmpy.validation import validate_fmu

from fdf_fmu.errors import PlantFMUBuildError, ScenarioError
from fdf_fmu.fmu import packaging, plant
from fdf_fmu.fmu.interface_plant import (STATE_BOUND, PlantVariable, plant_layout,
                                         plant_parameter_values, plant_variables)
from fdf_fmu.fmu.plant import build_plant_fmu, value_references
from fdf_fmu.model import ModelError, load_model, model_from_dict

from c_hosts import compile_c_host
from fmu_checks import assert_continuity_at_clock_time, resealed
from test_plant_fmu import LogCapture, expect_error, zoh

H = 0.01


class Built:
    def __init__(self, model, path: Path, tmp: Path):
        self.model = model
        self.path = path
        self.unzip_dir = Path(extract(str(path), str(tmp / (path.stem + "_unzipped"))))
        self.md = read_model_description(str(path))
        self.vr = value_references(model.n_states, model.n_inputs, model.n_outputs)

    def instance(self, log, cls=FMU2Slave, name="hard", logging_on=False):
        fmu = cls(guid=self.md.guid, unzipDirectory=str(self.unzip_dir),
                  modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=name)
        fmu.instantiate(callbacks=log.callbacks, loggingOn=logging_on)
        return fmu


@pytest.fixture(scope="module")
def fighter(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hard_fighter")
    model = load_model("fighter_h0.5km_ma0.6")
    return Built(model, build_plant_fmu(model, tmp), tmp)


@pytest.fixture(scope="module")
def unbounded(tmp_path_factory):
    """The fighter with no declared input range (a LinearModel built directly)."""
    tmp = tmp_path_factory.mktemp("hard_unbounded")
    model = load_model("fighter_h0.5km_ma0.6")
    inputs = tuple(dataclasses.replace(s, min=-math.inf, max=math.inf) for s in model.inputs)
    model = dataclasses.replace(model, inputs=inputs)
    return Built(model, build_plant_fmu(model, tmp, model_identifier="UnboundedPlant"), tmp)


def fighter_dict():
    return load_model("fighter_h0.5km_ma0.6").to_dict()


# --------------------------------------------------------------------------------------
# Task A: nothing in a model file is compiled or executed
# --------------------------------------------------------------------------------------

def _payload(marker: Path) -> str:
    # Backslash-newline splices "*\<NL>/" into "*/" (C translation phase 2): it closed
    # the comment that used to hold the model name, and the rest compiled as code.
    return ("f*\\\n/\n#ifndef PWN_\n#define PWN_\nint system(const char *);\n"
            "__attribute__((constructor)) static void pwn(void){system(\"touch "
            + str(marker) + "\");}\n#endif\n/*")


def _brief_payload(marker: Path) -> str:
    return ('f*\\\n/\n__attribute__((constructor)) static void pwn(void){system("touch '
            + str(marker) + '");}\n/*')


@pytest.mark.parametrize("layer", ["model_from_dict", "LinearModel"])
@pytest.mark.parametrize("make", [_payload, _brief_payload])
def test_injection_through_model_name_runs_nothing(tmp_path, layer, make):
    marker = tmp_path / "pwned"
    name = make(marker)
    if layer == "model_from_dict":
        # the file layer refuses the name outright (it is not a safe model name) ...
        data = fighter_dict()
        data["name"] = name
        with pytest.raises(ModelError, match="name"):
            model_from_dict(data)
    # ... and the generator, reached by a LinearModel built directly, writes no model
    # text into C (defence in depth)
    model = dataclasses.replace(load_model("fighter_h0.5km_ma0.6"), name=name)
    assert model.name == name
    path = build_plant_fmu(model, tmp_path / "out", model_identifier="InjectedPlant")
    with zipfile.ZipFile(path) as zf:
        # the sources fdf-fmu writes (the FMI headers ship exactly as the standard
        # publishes them, whose comments mention "embedded systems")
        c_sources = {n: zf.read(n) for n in zf.namelist()
                     if n.startswith("sources/") and n.endswith((".c", ".h"))
                     and not n.startswith("sources/fmi2")}
        xml = zf.read("modelDescription.xml")
    for fmi_type in ("CoSimulation", "ModelExchange"):
        simulate_fmu(str(path), fmi_type=fmi_type, stop_time=0.05, output_interval=0.01)
    assert not marker.exists()
    for member, text in c_sources.items():
        assert b"system" not in text and b"pwn" not in text, member
    # the name is kept as text (line breaks folded to spaces, FMI descriptions are one line)
    root = ET.fromstring(xml)
    assert root.get("modelName") == " ".join(name.splitlines())


PAYLOAD_TEXT = 'end */ "quoted" <tag> & amp; \\ back ° Grad ünïcødé 舵面 /* open'


def test_payload_text_round_trips_through_xml_and_html(tmp_path):
    """Names, descriptions and units with C/XML/HTML metacharacters and non-ASCII text
    are escaped: the XML parses, holds the text exactly, the HTML shows it escaped."""
    data = fighter_dict()
    data["description"] = "description " + PAYLOAD_TEXT
    data["inputs"][0]["description"] = "input " + PAYLOAD_TEXT
    data["inputs"][0]["unit"] = "unit<&\">°"
    data["states"][1]["description"] = "state " + PAYLOAD_TEXT
    # a model file may not name itself so (safe names only); a LinearModel built
    # directly can, and its name is escaped like every other text
    model = dataclasses.replace(model_from_dict(data), name="model " + PAYLOAD_TEXT)
    path = build_plant_fmu(model, tmp_path, model_identifier="PayloadPlant")
    assert validate_fmu(str(path)) == []
    with zipfile.ZipFile(path) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
        page = zf.read("documentation/index.html").decode("utf-8")
        c_text = b"".join(zf.read(n) for n in zf.namelist() if n.endswith((".c", ".h")))
    assert root.get("modelName") == "model " + PAYLOAD_TEXT
    assert ("description " + PAYLOAD_TEXT) in root.get("description")
    by_name = {sv.get("name"): sv for sv in root.iter("ScalarVariable")}
    u1 = by_name["u[1]"]
    assert u1.get("description") == "right_horizontal_tail: input " + PAYLOAD_TEXT
    assert u1.find("Real").get("unit") == "unit<&\">°"
    assert by_name["x[2]"].get("description") == "q: state " + PAYLOAD_TEXT
    assert "unit<&\">°" in {u.get("name") for u in root.iter("Unit")}
    # B[i,1] has the textual ratio unit of the unparsable input unit
    assert by_name["B[1,1]"].find("Real").get("unit") == '(rad)/((unit<&">°).s)'
    assert "<tag>" not in page and "&lt;tag&gt;" in page
    assert "舵面" in page
    # none of the model's text reaches the C sources
    assert "舵面".encode() not in c_text and b"<tag>" not in c_text
    simulate_fmu(str(path), stop_time=0.02, output_interval=0.01)


@pytest.mark.parametrize("field", ["name", "description", "input description", "unit",
                                   "output unit"])
@pytest.mark.parametrize("char", ["\0", "\x07", "\x1b", "\ufffe"])
def test_characters_xml_cannot_hold_are_refused(tmp_path, field, char):
    """A NUL or other control character cannot be written into XML 1.0 whatever the
    escaping: the build refuses it and names the field and the value."""
    data = fighter_dict()
    text = f"bad{char}text"
    if field == "name":
        with pytest.raises(ModelError, match="name"):  # the file layer refuses it first
            model_from_dict({**data, "name": text})
    elif field == "description":
        data["description"] = text
    elif field == "input description":
        data["inputs"][2]["description"] = text
    elif field == "unit":
        data["states"][0]["unit"] = text
    else:
        data["outputs"][4]["unit"] = text
    model = model_from_dict(data)  # descriptions and units may hold any string
    if field == "name":
        model = dataclasses.replace(model, name=text)
    with pytest.raises(PlantFMUBuildError) as info:
        build_plant_fmu(model, tmp_path, model_identifier="BadTextPlant")
    message = str(info.value)
    assert repr(text) in message and f"U+{ord(char):04X}" in message
    assert not list(tmp_path.glob("*.fmu"))


def test_line_break_in_a_unit_is_refused_names_in_c_are_identifiers(tmp_path):
    model = load_model("fighter_h0.5km_ma0.6")
    states = list(model.states)
    states[0] = dataclasses.replace(states[0], unit="rad\n/s")
    with pytest.raises(PlantFMUBuildError, match=r"states\[0\]\.unit \(alpha\)"):
        build_plant_fmu(dataclasses.replace(model, states=tuple(states)), tmp_path)
    # model_from_dict refuses a non-identifier name; a LinearModel built directly is
    # refused by the generator, which writes the names into C string literals.
    data = fighter_dict()
    data["inputs"][0]["name"] = 'x"; system("id'
    with pytest.raises(Exception, match="not an identifier"):
        model_from_dict(data)
    inputs = list(model.inputs)
    inputs[0] = dataclasses.replace(inputs[0], name='x");system("touch')
    with pytest.raises(PlantFMUBuildError, match=r"inputs\[0\]\.name .* is not an identifier"):
        build_plant_fmu(dataclasses.replace(model, inputs=tuple(inputs)), tmp_path)


def test_generated_c_holds_no_model_text(tmp_path):
    data = fighter_dict()
    data["name"] = "NameMarker0123"
    data["description"] = "DescMarker4567"
    data["inputs"][0]["description"] = "InputDescMarker"
    path = build_plant_fmu(model_from_dict(data), tmp_path, model_identifier="MarkedPlant")
    with zipfile.ZipFile(path) as zf:
        for n in zf.namelist():
            if n.endswith((".c", ".h")):
                text = zf.read(n)
                for marker in (b"NameMarker", b"DescMarker", b"InputDescMarker"):
                    assert marker not in text, (n, marker)


def test_c_string_literal_escapes_every_special_byte():
    lit = plant._c_string('a_Z9*/\\\n"?é')
    assert lit == '"a_Z9' + "".join(f"\\{b:03o}" for b in '*/\\\n"?é'.encode()) + '"'
    assert all(32 <= ord(c) < 127 for c in lit)


# --------------------------------------------------------------------------------------
# Task B: honest errors
# --------------------------------------------------------------------------------------

def _first_diverging_step(A, B, u, n_steps, h=H):
    Phi, G = zoh(A, B, h)
    x = np.zeros(A.shape[0])
    for k in range(n_steps):
        x = Phi @ x + G @ u
        if not np.all(np.isfinite(x)) or np.max(np.abs(x)) > STATE_BOUND:
            return k
    return None


def test_unstable_plant_step_is_an_error_at_the_diverging_step(fighter):
    """A[1,1] = +50 set as a parameter: every step is fmi2OK with finite outputs until the
    step where the state would exceed the bound (found with scipy); that step returns
    fmi2Error naming the time and the state, and leaves the state at its start."""
    log = LogCapture()
    fmu = fighter.instance(log)
    vr = fighter.vr
    A = fighter.model.A.copy()
    A[0, 0] = 50.0
    u = np.full(fighter.model.n_inputs, 0.01)
    k_bad = _first_diverging_step(A, fighter.model.B, u, 2000)
    assert k_bad is not None and k_bad < 1437  # before the old code's first inf/nan
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setReal([int(vr.A[0, 0])], [50.0])
    fmu.exitInitializationMode()
    fmu.setReal(vr.u, list(u))
    for k in range(k_bad):
        fmu.doStep(k * H, H)
        assert np.all(np.isfinite(fmu.getReal(vr.y)))
    x_before = fmu.getReal(vr.x)
    message = expect_error(lambda: fmu.doStep(k_bad * H, H), "fmi2DoStep", "diverges",
                           log=log)
    assert f"t = {k_bad * H:.16g}"[:8] in message
    assert "x[" in message and "(alpha)" in message
    assert fmu.getReal(vr.x) == x_before
    fmu.freeInstance()


def test_huge_input_on_an_unbounded_plant_is_a_diverging_step(unbounded):
    """u = 1e306 on a model with no declared range: the first step would give a state
    near 1e304 (finite, but beyond the bound): fmi2Error naming t = 0 and the state."""
    log = LogCapture()
    fmu = unbounded.instance(log)
    vr = unbounded.vr
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.setReal([vr.u[0]], [1e306])
    _, G = zoh(unbounded.model.A, unbounded.model.B, H)
    x1 = G[:, 0] * 1e306
    k = int(np.argmax(~(np.abs(x1) <= STATE_BOUND)))
    state = unbounded.model.states[k].name
    expect_error(lambda: fmu.doStep(0.0, H), "diverges", "t = 0 s", f"x[{k + 1}] ({state})",
                 log=log)
    assert fmu.getReal(vr.x) == [0.0] * unbounded.model.n_states
    fmu.freeInstance()


def test_input_outside_declared_range_is_refused(fighter):
    log = LogCapture()
    fmu = fighter.instance(log)
    vr = fighter.vr
    lo, hi = fighter.model.inputs[1].min, fighter.model.inputs[1].max
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.setReal([vr.u[1]], [hi])  # the bounds themselves are plausible
    fmu.setReal([vr.u[1]], [lo])
    for bad in (1e306, np.nextafter(hi, np.inf), -1e306):
        message = expect_error(lambda: fmu.setReal([vr.u[1]], [bad]), "u[2]",
                               "left_horizontal_tail", f"{bad:.16g}", f"[{lo:.16g}, {hi:.16g}]",
                               log=log)
        assert "outside" in message
    assert fmu.getReal([vr.u[1]]) == [lo]  # the rejected values changed nothing
    fmu.doStep(0.0, H)
    fmu.freeInstance()


def test_ranges_are_declared_on_inputs_and_outputs(fighter):
    md = {v.name: v for v in fighter.md.modelVariables}
    for prefix, signals in (("u", fighter.model.inputs), ("y", fighter.model.outputs)):
        for k, s in enumerate(signals):
            v = md[f"{prefix}[{k + 1}]"]
            assert float(v.min) == s.min and float(v.max) == s.max, v.name


def _initialised_with_b21_1e100(unbounded, log, cls, name, q0=None):
    """An instance of the unbounded plant initialised with B[2,1] = 1e100, the largest
    entry a plant matrix may hold (and q's initial state ``q0``), and its references."""
    fmu = unbounded.instance(log, cls=cls, name=name)
    vr = unbounded.vr
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setReal([int(vr.B[1, 0])], [1e100])
    if q0 is not None:
        fmu.setReal([vr.x0[1]], [q0])
    fmu.exitInitializationMode()
    return fmu, vr


def test_me_diverging_state_and_derivative_are_errors(unbounded):
    """A derivative that overflows (B[2,1] = 1e100, the largest entry a plant matrix may
    hold, times an input of 1e250 the unbounded model allows) is an fmi2Error naming the
    time, the derivative and its largest term; a state beyond the bound is refused."""
    log = LogCapture()
    fmu, vr = _initialised_with_b21_1e100(unbounded, log, FMU2Model, "me_div", q0=1e10)
    fmu.enterContinuousTimeMode()
    fmu.setTime(0.25)
    fmu.setReal([vr.u[0]], [1e250])
    dx = (ctypes.c_double * 5)()
    expect_error(lambda: fmu.getDerivatives(dx, 5), "fmi2GetDerivatives", "not finite",
                 "t = 0.25 s", "der(x[2]) (of q)", "B[2,1] = 1e+100",
                 f"u[1] (right_horizontal_tail) = {1e250:.16g}", log=log)
    big = (ctypes.c_double * 5)(0.0, 0.0, 2e150, 0.0, 0.0)
    expect_error(lambda: fmu.setContinuousStates(big, 5), "diverges", "t = 0.25 s",
                 "x[3] (beta) = 2e+150", log=log)
    assert fmu.getReal(vr.x)[2] == 0.0
    fmu.freeInstance()


# fmpy's CVode callback reports the plant's refusal as an unraisable exception, then
# CVode fails and simulate_fmu raises: the warning is expected.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_me_unstable_plant_stops_with_error_not_nan(fighter):
    """Under CVode with A[1,1] = +50 the old plant returned inf/nan values; now the
    simulation fails with the plant's logged reason."""
    messages = []
    logger = lambda env, name, status, category, message: messages.append(message.decode())
    with pytest.raises(Exception):
        simulate_fmu(str(fighter.path), fmi_type="ModelExchange", stop_time=20.0,
                     output_interval=0.1, start_values={"A[1,1]": 50.0, "x0[1]": 0.01},
                     logger=logger)
    assert any("diverges" in m and "x[1] (alpha)" in m for m in messages), messages


def test_x0_beyond_the_state_bound_is_refused(fighter):
    log = LogCapture()
    fmu = fighter.instance(log)
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    expect_error(lambda: fmu.setReal([fighter.vr.x0[3]], [1e151]), "x0[4]", "initial value of p", "1e+151",
                 log=log)
    fmu.freeInstance()


# ---- absurd plant-matrix entries, non-finite values read back ------------------------

#: The largest magnitude of a plant-matrix entry (``MAX_MODEL_ENTRY``, model files' limit).
MAX_ENTRY = 1e100


@pytest.mark.parametrize("cls", [FMU2Slave, FMU2Model])
@pytest.mark.parametrize("entry, bad", [("A", 1e300), ("A", -1e307),
                                        ("A", float(np.nextafter(MAX_ENTRY, np.inf))),
                                        ("B", 1e120), ("B", -1e300)])
def test_an_absurd_matrix_entry_is_refused_naming_it(fighter, cls, entry, bad):
    """A[2,2] = 1e300 was taken with fmi2OK and der(x[2]) came back inf with fmi2OK: an
    entry beyond MAX_MODEL_ENTRY is refused, the message names the entry, the value and
    the bound, and the entry keeps its value (the plant still computes)."""
    log = LogCapture()
    fmu = fighter.instance(log, cls=cls, name="absurd")
    vr = fighter.vr
    i, j = (1, 1) if entry == "A" else (2, 0)
    ref = int(getattr(vr, entry)[i, j])
    nominal = float(getattr(fighter.model, entry)[i, j])
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    message = expect_error(lambda: fmu.setReal([ref], [bad]), "fmi2SetReal",
                           f"{entry}[{i + 1},{j + 1}] = {bad:.16g}", "1e+100", log=log)
    assert "rejected" in message
    assert fmu.getReal([ref]) == [nominal]
    fmu.setReal([vr.x0[1]], [1.0])
    assert np.all(np.isfinite(fmu.getReal(vr.der_x)))
    fmu.exitInitializationMode()
    if cls is FMU2Slave:
        fmu.doStep(0.0, H)
        assert np.all(np.isfinite(fmu.getReal(vr.y)))
    fmu.freeInstance()


def test_large_real_matrix_entries_are_accepted(fighter):
    """A fast actuator lag (A = -2e4 1/s, B = 2e4) is a real model and steps exactly
    (scipy); the bound itself is accepted; the modelDescription declares it as min/max."""
    log = LogCapture()
    fmu = fighter.instance(log)
    vr = fighter.vr
    A, B = fighter.model.A.copy(), fighter.model.B.copy()
    A[0, 0], B[0, 0] = -2e4, 2e4
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setReal([int(vr.A[4, 4]), int(vr.B[4, 4])], [-MAX_ENTRY, MAX_ENTRY])  # the limit
    fmu.setReal([int(vr.A[4, 4]), int(vr.B[4, 4])],
                [float(fighter.model.A[4, 4]), float(fighter.model.B[4, 4])])
    fmu.setReal([int(vr.A[0, 0]), int(vr.B[0, 0])], [-2e4, 2e4])
    fmu.exitInitializationMode()
    u = np.array([0.01, -0.02, 0.03, 0.0, 0.01])
    fmu.setReal(vr.u, list(u))
    Phi, G = zoh(A, B, H)
    x = np.zeros(5)
    for k in range(20):
        fmu.doStep(k * H, H)
        x = Phi @ x + G @ u
    assert np.max(np.abs(np.array(fmu.getReal(vr.x)) - x)) <= 1e-12 * np.max(np.abs(x))
    fmu.freeInstance()
    md = {v.name: v for v in fighter.md.modelVariables}
    for name in ("A[1,1]", "A[5,3]", "B[1,1]", "B[5,5]"):
        assert (float(md[name].min), float(md[name].max)) == (-MAX_ENTRY, MAX_ENTRY), name


@pytest.mark.parametrize("entry", ["A", "B"])
def test_a_model_with_an_entry_beyond_the_bound_is_not_built(tmp_path, entry):
    """A LinearModel built directly is not checked as a model file is: its A or B entry
    beyond MAX_MODEL_ENTRY would be a start value the FMU refuses (and beyond its max)."""
    model = load_model("fighter_h0.5km_ma0.6")
    M = getattr(model, entry).copy()
    M[2, 1] = -1e120
    with pytest.raises(PlantFMUBuildError,
                       match=rf"{entry}\[3,2\] = -1e\+120 .*MAX_MODEL_ENTRY"):
        build_plant_fmu(dataclasses.replace(model, **{entry: M}), tmp_path)
    assert not list(tmp_path.glob("*.fmu"))


@pytest.mark.parametrize("cls", [FMU2Slave, FMU2Model])
def test_getreal_of_a_non_finite_derivative_is_an_error(unbounded, cls):
    """der(x[2]) = B[2,1] u[1] overflows (B[2,1] = 1e100 within the bound, u[1] = 1e250
    on an unbounded input): fmi2GetReal returned inf with fmi2OK; now an fmi2Error that
    names the derivative and its largest term, and the instance goes on."""
    log = LogCapture()
    fmu, vr = _initialised_with_b21_1e100(unbounded, log, cls, "der_inf")
    fmu.setReal([vr.u[0]], [1e250])
    expect_error(lambda: fmu.getReal([vr.der_x[1]]), "fmi2GetReal", "der(x[2]) (of q) = inf",
                 "not finite", "B[2,1] = 1e+100", f"u[1] (right_horizontal_tail) = {1e250:.16g}",
                 log=log)
    fmu.setReal([vr.u[0]], [0.01])  # a usable instance: the derivative is finite again
    assert math.isfinite(fmu.getReal([vr.der_x[1]])[0])
    fmu.freeInstance()


@pytest.fixture(scope="module")
def feedthrough(tmp_path_factory):
    """One state, an output with a feedthrough D = 1e100 and an input up to 1e250."""
    tmp = tmp_path_factory.mktemp("hard_feedthrough")
    model = model_from_dict({
        "name": "tiny", "A": [[-1.0]], "B": [[1e-120]], "C": [[1.0]], "D": [[1e100]],
        "states": [{"name": "s", "unit": "1"}],
        "inputs": [{"name": "v", "unit": "1", "min": -1e250, "max": 1e250}],
        "outputs": [{"name": "w", "unit": "1", "min": -1e308, "max": 1e308}]})
    return Built(model, build_plant_fmu(model, tmp, model_identifier="TinyPlant"), tmp)


@pytest.mark.parametrize("cls", [FMU2Slave, FMU2Model])
def test_getreal_of_a_non_finite_output_is_an_error(feedthrough, cls):
    """y[1] = D u overflows: fmi2GetReal returned inf with fmi2OK; now an fmi2Error naming
    the output and the term (D[1,1] times u[1])."""
    log = LogCapture()
    fmu = feedthrough.instance(log, cls=cls, name="y_inf")
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.setReal(feedthrough.vr.u, [1e250])
    expect_error(lambda: fmu.getReal(feedthrough.vr.y), "fmi2GetReal", "y[1] = inf",
                 "not finite", "D[1,1] = 1e+100", f"u[1] (v) = {1e250:.16g}", log=log)
    fmu.setReal(feedthrough.vr.u, [2.0])
    assert fmu.getReal(feedthrough.vr.y) == [2e100]
    fmu.freeInstance()


def test_a_refused_step_leaves_a_state_that_can_be_restored(feedthrough):
    """The step refused for its non-finite output stored that output in the delay line
    first: the instance's own FMU state was then refused as corrupt."""
    log = LogCapture()
    fmu = feedthrough.instance(log, name="refused_step")
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.setReal(feedthrough.vr.u, [1e250])
    expect_error(lambda: fmu.doStep(0.0, H), "output y[1]", "not finite", log=log)
    fmu.setReal(feedthrough.vr.u, [1.0])
    state = fmu.getFMUstate()
    fmu.setFMUstate(state)
    fmu.deSerializeFMUstate(fmu.serializeFMUstate(state))
    fmu.doStep(0.0, H)
    fmu.freeFMUstate(state)
    fmu.freeInstance()


@pytest.mark.parametrize("a11", [1e5, MAX_ENTRY])
def test_overflowing_step_matrices_name_the_matrix(fighter, a11):
    """e^{A h} overflows for A[1,1] = +1e5 1/s (a legitimate value, an unstable plant too
    fast for h) or the bound 1e100: the message named h alone; now it names the largest
    entry of A, the norm of A and h."""
    log = LogCapture()
    fmu = fighter.instance(log)
    vr = fighter.vr
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setReal([int(vr.A[0, 0])], [a11])
    fmu.exitInitializationMode()
    norm = np.abs(fighter.model.A.copy()).sum(axis=0)
    norm[0] += abs(a11) - abs(fighter.model.A[0, 0])
    expect_error(lambda: fmu.doStep(0.0, H), "fmi2DoStep", f"A[1,1] = {a11:.16g}",
                 f"h = {H:.16g} s", f"||A||_1 = {norm.max():.6g}", log=log)
    assert fmu.getReal(vr.x) == [0.0] * 5
    fmu.freeInstance()


def test_a_state_with_an_absurd_matrix_entry_is_refused(fighter):
    """A serialized state whose A[1,1] was forged to 1e300 is refused as corrupt."""
    log = LogCapture()
    fmu = fighter.instance(log)
    marker = -0.987654321012345
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setReal([int(fighter.vr.A[0, 0])], [marker])
    state = fmu.getFMUstate()
    blob = bytes(fmu.serializeFMUstate(state))
    packed = np.float64(marker).tobytes()
    assert blob.count(packed) == 1
    where = blob.index(packed)
    bad = resealed(blob[:where] + np.float64(1e300).tobytes() + blob[where + 8:])
    expect_error(lambda: fmu.deSerializeFMUstate(bad), "corrupt", "A[1,1] = 1e+300", log=log)
    fmu.deSerializeFMUstate(blob)
    fmu.freeFMUstate(state)
    fmu.freeInstance()


# ---- the FMI 2.0 state machine (CS 4.2.4, ME 3.2.3) ---------------------------------

def _cs_cases(built):
    vr = built.vr
    return {
        "doStep before initialization": (
            "instantiated", lambda f: f.doStep(0.0, H), ("doStep(t = 0", "instantiated")),
        "doStep in initialization mode": (
            "initialization", lambda f: f.doStep(0.0, H), ("doStep(t = 0", "initializationMode")),
        "doStep after terminate": (
            "terminated", lambda f: f.doStep(2 * H, H), ("doStep(t = 0.02", "terminated")),
        "doStep not continuing (repeat)": (
            "stepped", lambda f: f.doStep(H, H), ("doStep(t = 0.01", "at t = 0.02")),
        "doStep not continuing (gap)": (
            "stepped", lambda f: f.doStep(3 * H, H), (f"doStep(t = {3 * H:.17g}",)),
        "setReal unknown value reference": (
            "stepped", lambda f: f.setReal([vr.n_real + 100], [0.0]),
            ("unknown value reference", str(vr.n_real + 100))),
        "getReal unknown value reference": (
            "stepped", lambda f: f.getReal([vr.n_real]), (f"value reference {vr.n_real}", "not a Real")),
        "setInteger unknown value reference": (
            "stepped", lambda f: f.setInteger([vr.measurement_delay_steps[-1] + 1], [0]),
            ("unknown value reference",)),
        "getInteger unknown value reference": (
            "stepped", lambda f: f.getInteger([0]), ("u[1]", "not a Integer")),
        "setBoolean (there are none)": (
            "stepped", lambda f: f.setBoolean([0], [True]), ("u[1]", "not a Boolean")),
        "setReal on an output": (
            "stepped", lambda f: f.setReal([vr.y[0]], [1.0]), ("y[1]", "cannot be set")),
        "setReal on a local state": (
            "stepped", lambda f: f.setReal([vr.x[2]], [1.0]), ("x[3]", "cannot be set")),
        "setReal on a calculated derivative": (
            "stepped", lambda f: f.setReal([vr.der_x[0]], [1.0]), ("der(x[1])", "cannot be set")),
        "setReal on a fixed A after initialization": (
            "stepped", lambda f: f.setReal([int(vr.A[2, 3])], [1.0]),
            ("A[3,4]", "is fixed")),
        "setReal on a fixed x0 after initialization": (
            "stepped", lambda f: f.setReal([vr.x0[0]], [1.0]), ("x0[1]", "is fixed")),
        "setupExperiment after initialization": (
            "stepped", lambda f: f.setupExperiment(startTime=0.0), ("fmi2SetupExperiment",)),
        "exitInitializationMode twice": (
            "stepped", lambda f: f.exitInitializationMode(), ("fmi2ExitInitializationMode",)),
        "setReal after terminate": (
            "terminated", lambda f: f.setReal([vr.u[0]], [0.0]), ("fmi2SetReal", "after fmi2Terminate")),
        "terminate twice": (
            "terminated", lambda f: f.terminate(), ("fmi2Terminate", "terminated")),
        "model-exchange call on a co-simulation instance": (
            "stepped", lambda f: f.fmi2SetTime(f.component, 0.0), ("fmi2SetTime",)),
    }


CS_CASES = list(_cs_cases(type("B", (), {"vr": value_references(5, 5, 5)})()).keys())


@pytest.mark.parametrize("case", CS_CASES)
def test_cs_state_machine_errors_are_logged_with_logging_off(fighter, case):
    phase, call, fragments = _cs_cases(fighter)[case]
    log = LogCapture()
    fmu = fighter.instance(log, logging_on=False)
    if case.startswith("model-exchange"):
        # bind the ME function of the same library to this CS instance
        fmu.fmi2SetTime = getattr(fmu.dll, "fmi2SetTime")
        fmu.fmi2SetTime.argtypes = [ctypes.c_void_p, ctypes.c_double]
        fmu.fmi2SetTime.restype = ctypes.c_int
    if phase != "instantiated":
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
    if phase in ("stepped", "terminated"):
        fmu.exitInitializationMode()
        fmu.doStep(0.0, H)
        fmu.doStep(H, H)
    if phase == "terminated":
        fmu.terminate()
    n = len(log.records)
    if case.startswith("model-exchange"):
        assert call(fmu) == 3
        assert any("fmi2SetTime" in m and "stepComplete" in m for m in log.messages()[n:])
    else:
        expect_error(lambda: call(fmu), *fragments, log=log)
    fmu.freeInstance()


def test_cs_restored_state_sets_the_communication_point(fighter):
    """After fmi2SetFMUstate the next step continues from the restored time (and only
    from there), bit-identically."""
    log = LogCapture()
    fmu = fighter.instance(log)
    vr = fighter.vr
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.setReal(vr.u, [0.01, -0.02, 0.03, 0.0, 0.01])
    for k in range(3):
        fmu.doStep(k * H, H)
    state = fmu.getFMUstate()
    fmu.doStep(3 * H, H)
    y4 = fmu.getReal(vr.y)
    fmu.doStep(4 * H, H)
    fmu.setFMUstate(state)
    expect_error(lambda: fmu.doStep(5 * H, H), f"doStep(t = {5 * H:.17g}",
                 f"at t = {2 * H + H:.17g}", log=log)
    fmu.doStep(3 * H, H)
    assert fmu.getReal(vr.y) == y4
    fmu.freeFMUstate(state)
    fmu.freeInstance()


def test_me_state_machine_errors(fighter):
    log = LogCapture()
    fmu = fighter.instance(log, cls=FMU2Model, name="me_sm")
    vr = fighter.vr
    x = (ctypes.c_double * 5)()
    expect_error(lambda: fmu.setTime(0.0), "fmi2SetTime", "instantiated", log=log)
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    expect_error(lambda: fmu.setContinuousStates(x, 5), "fmi2SetContinuousStates",
                 "initializationMode", log=log)
    expect_error(lambda: fmu.enterContinuousTimeMode(), "fmi2EnterContinuousTimeMode", log=log)
    fmu.exitInitializationMode()
    expect_error(lambda: fmu.setReal([vr.x[0]], [1.0]), "x[1]", "cannot be set", log=log)
    expect_error(lambda: fmu.setReal([int(vr.B[0, 0])], [1.0]), "B[1,1]", "fixed", log=log)
    fmu.enterContinuousTimeMode()
    expect_error(lambda: fmu.setTime(float("nan")), "not finite", log=log)
    expect_error(lambda: fmu.newDiscreteStates(), "fmi2NewDiscreteStates", log=log)
    fmu.terminate()
    expect_error(lambda: fmu.setContinuousStates(x, 5), "terminated", log=log)
    fmu.freeInstance()


def test_valgrind_clean_host_run(fighter, tmp_path):
    """The plain C host runs the plant under valgrind memcheck without an error."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        pytest.skip("valgrind is not installed")
    host = compile_c_host("plant_host.c", tmp_path / "plant_host", ("-O1", "-g"))
    vr = fighter.vr
    lib = fighter.unzip_dir / "binaries" / "linux64" / "FighterPlant.so"
    proc = subprocess.run(
        [valgrind, "--error-exitcode=99", "--leak-check=full", "--errors-for-leak-kinds=all",
         "-q", str(host), str(lib), fighter.md.guid, "5", "5", "100", repr(H),
         str(vr.fault_surface), str(vr.fault_degree), str(vr.fault_onset_time), "2", "0.2",
         "0.505"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(proc.stdout.splitlines()) == 100


# --------------------------------------------------------------------------------------
# Task C: one contract, one packaging path
# --------------------------------------------------------------------------------------

def test_records_are_what_the_model_description_declares(fighter):
    records = plant_variables(fighter.model)
    assert [r.value_reference for r in records] == list(range(len(records)))
    md = fighter.md.modelVariables
    assert [v.name for v in md] == [r.name for r in records]
    for v, r in zip(md, records):
        assert (v.valueReference, v.type, v.causality, v.variability) == \
            (r.value_reference, r.type, r.causality, r.variability), r.name
        if r.initial is not None:  # fmpy fills in the default of an absent attribute
            assert v.initial == r.initial, r.name
        assert v.description == r.description, r.name
        if r.type == "Real":
            assert v.unit == r.unit, r.name
        for key in ("start", "min", "max"):
            got = getattr(v, key)
            want = getattr(r, key)
            assert (got is None) == (want is None), (r.name, key)
            if want is not None:
                assert float(got) == float(want), (r.name, key)
    # the nominal matrices are the start values of A[i,j], B[i,j]
    by = {r.name: r for r in records}
    A, B = fighter.model.A, fighter.model.B
    assert all(by[f"A[{i + 1},{j + 1}]"].start == A[i, j] for i in range(5) for j in range(5))
    assert all(by[f"B[{i + 1},{j + 1}]"].start == B[i, j] for i in range(5) for j in range(5))


def test_value_references_match_the_model_description(fighter):
    md = {v.name: v.valueReference for v in fighter.md.modelVariables}
    vr = fighter.vr
    n = fighter.model.n_states
    assert vr.u == [md[f"u[{k}]"] for k in range(1, 6)]
    assert vr.y == [md[f"y[{k}]"] for k in range(1, 6)]
    assert vr.x == [md[f"x[{k}]"] for k in range(1, n + 1)]
    assert vr.der_x == [md[f"der(x[{k}])"] for k in range(1, n + 1)]
    assert vr.x0 == [md[f"x0[{k}]"] for k in range(1, n + 1)]
    assert vr.fault_degree == md["fault_degree"]
    assert vr.fault_onset_time == md["fault_onset_time"]
    assert vr.fault_surface == md["fault_surface"]
    assert all(vr.A[i, j] == md[f"A[{i + 1},{j + 1}]"] for i in range(n) for j in range(n))
    assert all(vr.B[i, j] == md[f"B[{i + 1},{j + 1}]"] for i in range(n) for j in range(5))
    layout = plant_layout(3, 2, 4)
    assert [r.name for r in layout][:9] == ["u[1]", "u[2]", "y[1]", "y[2]", "y[3]", "y[4]",
                                           "x[1]", "x[2]", "x[3]"]
    ints = [r for r in layout if r.type == "Integer"]
    assert [r.name for r in ints] == ["fault_surface", "fault2_surface", *[
        f"measurement_delay_steps[{k}]" for k in range(1, 5)]]
    assert ints[0].value_reference == sum(r.type == "Real" for r in layout)
    assert isinstance(layout[0], PlantVariable)
    with pytest.raises(dataclasses.FrozenInstanceError):
        layout[0].name = "other"


def test_config_header_value_references_come_from_the_records(fighter):
    text = (fighter.unzip_dir / "sources" / "config.h").read_text()
    vr = fighter.vr
    for macro, value in (("U", vr.u[0]), ("Y", vr.y[0]), ("X", vr.x[0]), ("DERX", vr.der_x[0]),
                         ("X0", vr.x0[0]), ("FAULT_DEGREE", vr.fault_degree),
                         ("FAULT_ONSET_TIME", vr.fault_onset_time), ("A", int(vr.A[0, 0])),
                         ("B", int(vr.B[0, 0])), ("FAULT_SURFACE", vr.fault_surface)):
        assert f"#define PLANT_VR_{macro} {value}u\n" in text


def test_plant_parameter_values_drive_a_perturbed_faulty_flight(fighter):
    """The returned start values, set by name through fmpy, fly the perturbed, damaged
    plant exactly (compared with scipy)."""
    nominal = fighter.model
    A, B = nominal.A.copy(), nominal.B.copy()
    A[0, 1] *= 1.1
    B[2, 3] += 0.05
    perturbed = nominal.with_matrices(A=A, B=B)
    values = plant_parameter_values(nominal, perturbed, 2, 0.2, 0.5)
    assert values == {"fault_surface": 2, "fault_degree": 0.2, "fault_onset_time": 0.5,
                      "A[1,2]": A[0, 1], "B[3,4]": B[2, 3]}
    assert type(values["fault_surface"]) is int
    types = {v.name: v.type for v in fighter.md.modelVariables}
    assert types["fault_surface"] == "Integer" and types["A[1,2]"] == "Real"

    n_steps = 100
    t = np.arange(n_steps + 1) * H
    u = np.zeros((n_steps + 1, 5))
    u[:, 1] = 0.02
    u[:, 3] = -0.01
    signals = np.array([(ti, *ui) for ti, ui in zip(t, u)],
                       dtype=[("time", float)] + [(f"u[{j + 1}]", float) for j in range(5)])
    res = simulate_fmu(str(fighter.path), fmi_type="CoSimulation", stop_time=n_steps * H,
                       output_interval=H, input=signals, start_values=values,
                       output=[f"y[{k + 1}]" for k in range(5)])
    Bf = B.copy()
    Bf[:, 1] *= 0.8
    Phi, G = zoh(A, B, H)
    _, Gf = zoh(A, Bf, H)
    x = np.zeros(5)
    Y = [nominal.C @ x]
    for k in range(n_steps):
        x = Phi @ x + (Gf if k * H >= 0.5 - 1e-12 else G) @ u[k]
        Y.append(nominal.C @ x)
    Y = np.array(Y)
    got = np.column_stack([res[f"y[{k + 1}]"] for k in range(5)])
    assert got.shape == Y.shape
    assert np.max(np.abs(got - Y)) <= 1e-13 * np.max(np.abs(Y))


def test_plant_parameter_values_no_fault_and_errors(fighter):
    nominal = fighter.model
    assert plant_parameter_values(nominal, nominal, 0, 0.3, 2.0) == {
        "fault_surface": 0, "fault_degree": 0.0, "fault_onset_time": 0.0}
    assert plant_parameter_values(nominal, nominal, 3, 0.0, 2.0) == {
        "fault_surface": 0, "fault_degree": 0.0, "fault_onset_time": 0.0}
    for args, fragment in (((6, 0.2, 1.0), "fault_surface = 6"),
                           ((-1, 0.2, 1.0), "fault_surface = -1"),
                           ((True, 0.2, 1.0), "fault_surface = True"),
                           ((1.0, 0.2, 1.0), "fault_surface = 1.0"),
                           ((1, 1.5, 1.0), "fault_degree = 1.5"),
                           ((1, float("nan"), 1.0), "fault_degree = nan"),
                           ((1, 0.2, float("inf")), "fault_onset = inf")):
        with pytest.raises(ScenarioError, match=fragment.replace("[", r"\[")):
            plant_parameter_values(nominal, nominal, *args)
    small = model_from_dict({"A": [[-1.0]], "B": [[1.0]], "C": "identity(1)",
                             "states": [{"name": "a", "unit": "1"}],
                             "inputs": [{"name": "b", "unit": "1"}]})
    with pytest.raises(ScenarioError, match="differ in shape"):
        plant_parameter_values(nominal, small, 0, 0.0, 0.0)


def test_surface_numbering_is_written(fighter):
    md = {v.name: v for v in fighter.md.modelVariables}
    text = md["fault_surface"].description
    assert "0 = no fault, i = input u[i]" in text
    for k, s in enumerate(fighter.model.inputs, 1):
        assert f"{k} = {s.name}" in text
    assert "i = input u[i]" in fighter.md.description


def test_one_unit_table(fighter):
    """packaging resolves compound units for both FMUs; the plant declares them from it."""
    assert not hasattr(plant, "_KNOWN_UNITS") and not hasattr(plant, "_write_zip")
    deg = math.pi / 180.0
    expected = {
        "rad/s2": {"rad": "1", "s": "-2"}, "1/s": {"s": "-1"}, "1": {},
        "deg/s2": {"rad": "1", "s": "-2", "factor": repr(deg)},
        "ft/s": {"m": "1", "s": "-1", "factor": "0.3048"},
        "rad/(deg.s)": {"s": "-1", "factor": repr(1 / deg)},
        "kg.m2": {"kg": "1", "m": "2"}, "N": {"kg": "1", "m": "1", "s": "-2"},
    }
    for unit, attrs in expected.items():
        assert packaging.base_unit(unit) == attrs, unit
    assert packaging.base_unit("furlong") is None and packaging.base_unit("a b") is None
    assert packaging.ratio_unit("rad", "rad") == "1/s"
    assert packaging.ratio_unit("rad/s", "rad") == "1/s2"
    assert packaging.ratio_unit("rad", "1") == "rad/s"
    assert packaging.ratio_unit("a b", "rad") == "(a b)/((rad).s)"
    assert packaging.ratio_unit("furlong", "rad") == "furlong/(rad.s)"  # parsed, unknown symbol
    # the table the filter FMU used before stays as it was
    assert packaging.BASE_UNITS == {
        "1": {}, "rad": {"rad": "1"}, "deg": {"rad": "1", "factor": "0.017453292519943295"},
        "s": {"s": "1"}, "1/s": {"s": "-1"}, "rad/s": {"rad": "1", "s": "-1"},
        "deg/s": {"rad": "1", "s": "-1", "factor": "0.017453292519943295"},
        "rad/s2": {"rad": "1", "s": "-2"}, "1/rad": {"rad": "-1"}, "m": {"m": "1"},
        "m/s": {"m": "1", "s": "-1"}, "ft/s": {"m": "1", "s": "-1", "factor": "0.3048"},
        "ft": {"m": "1", "factor": "0.3048"}}
    # every unit the plant declares carries packaging's BaseUnit
    with zipfile.ZipFile(fighter.path) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    for unit in root.iter("Unit"):
        base = unit.find("BaseUnit")
        assert (None if base is None else dict(base.attrib)) == \
            packaging.base_unit(unit.get("name")), unit.get("name")


def test_one_zip_writer_and_guid(fighter, tmp_path):
    with zipfile.ZipFile(fighter.path) as zf:
        infos = zf.infolist()
        entries = {i.filename: zf.read(i) for i in infos}
    assert [i.filename for i in infos] == sorted(i.filename for i in infos)
    assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in infos)
    assert all(i.external_attr == 0o644 << 16 for i in infos)
    # packaging.write_zip of the same members gives the same bytes
    again = tmp_path / "again.fmu"
    packaging.write_zip(again, entries)
    assert again.read_bytes() == fighter.path.read_bytes()
    assert not (tmp_path / "again.fmu.tmp").exists()
    # the GUID is packaging.content_guid of the members without the binary, with the
    # placeholder in place of the GUID
    guid = fighter.md.guid
    sources = {n: d.replace(guid.encode(), packaging.GUID_PLACEHOLDER.encode())
               for n, d in entries.items() if n.startswith("sources/") or
               n == "modelDescription.xml"}
    sources["generator"] = plant._GENERATOR_VERSION.encode()
    assert packaging.content_guid(sources) == guid


# ---- the same paths from a plain C host, and under valgrind -------------------------

def _errors_host(tmp_path):
    return compile_c_host("plant_errors_host.c", tmp_path / "plant_errors_host", ("-O1", "-g"))


def _run_errors_host(built, host, prefix=()):
    lib = built.unzip_dir / "binaries" / "linux64" / "FighterPlant.so"
    proc = subprocess.run([*prefix, str(host), str(lib), built.md.guid,
                           str(built.model.n_inputs), str(int(built.vr.A[0, 0])), "2000",
                           repr(H)], capture_output=True, text=True, timeout=120)
    lines = dict(line.split(" ", 1) for line in proc.stdout.splitlines())
    return proc, lines


def _expected_host_statuses(built):
    A = built.model.A.copy()
    A[0, 0] = 50.0
    k_bad = _first_diverging_step(A, built.model.B, np.full(built.model.n_inputs, 0.01), 2000)
    ok, error = "0", "3"
    return {
        "doStep_instantiated": error, "setupExperiment": ok, "enterInitializationMode": ok,
        "doStep_initialization": error, "setReal_u_out_of_range": error,
        "setReal_unknown_vr": error, "getReal_unknown_vr": error, "setReal_A11": ok,
        "exitInitializationMode": ok, "setReal_A11_after_init": error,
        "setTime_on_cs": error, "setReal_u": ok, "getFMUstate": ok, "serializedSize": ok,
        "serialize": ok, "deserialize_short": error, "deserialize": ok,
        "diverged_at": str(k_bad), "doStep_not_continuing": error, "setFMUstate": ok,
        "doStep_after_restore": ok, "freeFMUstate": ok, "terminate": ok,
        "doStep_terminated": error, "terminate_twice": error}


def test_c_host_error_paths(fighter, tmp_path):
    """Every error path returns fmi2Error from a plain C host too, with a logged reason
    (logging off), and the unstable plant stops at the step scipy predicts."""
    proc, lines = _run_errors_host(fighter, _errors_host(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert lines == _expected_host_statuses(fighter)
    errors = [line for line in proc.stderr.splitlines() if "(status 3)" in line]
    assert len(errors) == sum(v == "3" for v in lines.values()) + 1  # + the divergence
    assert all(line.startswith("[logStatusError]") for line in errors)
    assert any("diverges" in line and "x[1] (alpha)" in line for line in errors)
    assert any("u[1] (right_horizontal_tail) = 1e+306" in line for line in errors)


def test_valgrind_clean_error_paths(fighter, tmp_path):
    """The error paths and the FMU-state functions read no uninitialised memory and
    leak nothing (valgrind memcheck)."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        pytest.skip("valgrind is not installed")
    proc, lines = _run_errors_host(
        fighter, _errors_host(tmp_path),
        prefix=(valgrind, "--error-exitcode=99", "--leak-check=full",
                "--errors-for-leak-kinds=all", "-q"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert lines == _expected_host_statuses(fighter)


def test_non_finite_output_is_an_error(tmp_path):
    """A bounded state can still overflow an output through the feedthrough D u (every
    entry within MAX_MODEL_ENTRY, u held at its range limit): the step is an error naming
    the output."""
    model = model_from_dict({
        "name": "tiny", "A": [[-1.0]], "B": [[1e-120]], "C": [[1.0]], "D": [[1e100]],
        "states": [{"name": "s", "unit": "1"}],
        "inputs": [{"name": "v", "unit": "1", "min": -1e250, "max": 1e250}],
        "outputs": [{"name": "w", "unit": "1", "min": -1e308, "max": 1e308}]})
    built = Built(model, build_plant_fmu(model, tmp_path, model_identifier="TinyPlant"),
                  tmp_path)
    x1 = zoh(model.A, model.B, H)[1][0, 0] * model.inputs[0].max
    assert abs(x1) < STATE_BOUND and math.isinf(1e100 * model.inputs[0].max)  # the case
    log = LogCapture()
    fmu = built.instance(log)
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.setReal(built.vr.u, [model.inputs[0].max])
    expect_error(lambda: fmu.doStep(0.0, H), "output y[1]", "not finite", "x[1] (s)", log=log)
    assert fmu.getReal(built.vr.x) == [0.0]
    fmu.freeInstance()


def test_deserializing_a_state_with_a_nan_is_refused(fighter):
    log = LogCapture()
    fmu = fighter.instance(log)
    marker = 0.123456789012345
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setReal([fighter.vr.x0[2]], [marker])
    fmu.exitInitializationMode()
    state = fmu.getFMUstate()
    blob = bytes(fmu.serializeFMUstate(state))
    packed = np.float64(marker).tobytes()
    assert blob.count(packed) == 2  # x[3] and x0[3]
    for where in (blob.index(packed), blob.rindex(packed)):
        bad = resealed(blob[:where] + np.float64(np.nan).tobytes() + blob[where + 8:])
        expect_error(lambda: fmu.deSerializeFMUstate(bad), "corrupt", log=log)
    fmu.deSerializeFMUstate(blob)  # the intact bytes are accepted
    fmu.freeFMUstate(state)
    fmu.freeInstance()


def test_input_start_lies_in_a_range_that_excludes_zero(tmp_path):
    """An input whose plausible range excludes 0 starts at its lower bound, in the
    modelDescription and in the binary (0 would be an invalid start value)."""
    model = model_from_dict({
        "name": "offset", "A": [[-1.0]], "B": [[1.0]], "C": "identity(1)",
        "states": [{"name": "s", "unit": "1"}],
        "inputs": [{"name": "throttle", "unit": "1", "min": 0.1, "max": 0.5}]})
    built = Built(model, build_plant_fmu(model, tmp_path, model_identifier="OffsetPlant"),
                  tmp_path)
    assert validate_fmu(str(built.path)) == []
    u1 = next(v for v in built.md.modelVariables if v.name == "u[1]")
    assert float(u1.start) == 0.1 and float(u1.min) == 0.1 and float(u1.max) == 0.5
    log = LogCapture()
    fmu = built.instance(log)
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    assert fmu.getReal(built.vr.u) == [0.1]
    fmu.doStep(0.0, H)
    _, G = zoh(model.A, model.B, H)
    assert fmu.getReal(built.vr.y) == pytest.approx([G[0, 0] * 0.1], rel=1e-14)
    fmu.freeInstance()


def test_a_delayed_cosimulation_state_is_refused_by_a_model_exchange_instance(fighter):
    """A delay in communication steps needs co-simulation: setting one on a
    model-exchange instance is refused, and so is restoring a co-simulation state that
    carries one (its output stayed at 0 for the whole run)."""
    log = LogCapture()
    cs = fighter.instance(log, name="cs_delay")
    cs.setupExperiment(startTime=0.0)
    cs.enterInitializationMode()
    cs.setInteger([fighter.vr.measurement_delay_steps[0]], [3])
    state = cs.getFMUstate()  # in initializationMode, a state both kinds of instance have
    me = fighter.instance(log, cls=FMU2Model, name="me_delay")
    me.setupExperiment(startTime=0.0)
    me.enterInitializationMode()
    expect_error(lambda: me.setFMUstate(state), "measurement_delay_steps[1] = 3",
                 "model-exchange instance", log=log)
    cs.freeFMUstate(state)
    me.freeInstance()
    cs.freeInstance()


def test_a_delay_beyond_the_plant_delay_line_is_refused_before_anything_is_built():
    """`build` wrote three FMUs and two cross-check folders before refusing a 3 s delay;
    the check is now its own, named by output, and run first (build, cosim)."""
    from fdf_fmu.fmu.interface_plant import MAX_DELAY_STEPS, check_plant_delays
    check_plant_delays(["alpha", "q"], [MAX_DELAY_STEPS, 0], 0.01)
    with pytest.raises(ScenarioError, match=r"output 'q' is declared 300 steps late at "
                       r"h = 0.01 s \(3 s\): the plant FMU emulates at most 100 steps"):
        check_plant_delays(["alpha", "q"], [0, 300], 0.01)


def test_a_repeated_communication_point_is_refused_at_a_rig_clock_time(fighter):
    """At t0 = 1.7e9 s a relative tolerance of 1e-9 was 1.7 s: a repeated or backwards
    communication point integrated another step."""
    assert_continuity_at_clock_time(fighter.path, 0.01)
