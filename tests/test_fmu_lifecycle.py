"""The filter FMU and the FMI 2.0 co-simulation state machine (standard, section 4.2.4),
bad value references, values that may not be set, and forged FMU states.

pythonfmu 0.7 cannot return fmi2Error from Python (``fdf_fmu.fmu.filter_slave``): a
refused doStep returns fmi2Discard; any other refused call is logged, written to
``error_message`` and puts the instance in the error state, where every doStep is
refused until a state is restored.  Each case checks that the failure is visible with
the reason, and that the filter did not move.
"""

from __future__ import annotations

import json
import math
import struct

import pytest

pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")

from fdf_fmu.masters.fmpy_host import DISCARD, ERROR, OK, FmuInstance  # noqa: E402

H = 0.01


@pytest.fixture()
def inst(fmus):
    i = FmuInstance(fmus.filter, "life")
    yield i
    i.close()


def _errors(inst):
    """The refusals logged (doStep's as fmi2Discard, the others as fmi2Error)."""
    return [m for s, _, m in inst.messages if s in (DISCARD, ERROR)]


def _io(inst):
    names = [v.name for v in inst.md.modelVariables]
    return [inst.vr[n] for n in names if n.startswith(("u[", "y["))]


def _initialised(inst, start=0.0):
    inst.initialize(start)
    return inst


def _step(inst, t, h=H):
    inst.call("setReal", _io(inst), [0.0] * len(_io(inst)))
    return inst.status("doStep", t, h)


def test_do_step_before_initialization_is_refused(inst):
    assert _step(inst, 0.0) == DISCARD
    assert "not allowed in state instantiated" in _errors(inst)[-1]
    inst.call("setupExperiment", None, 0.0)
    inst.call("enterInitializationMode")
    assert _step(inst, 0.0) == DISCARD
    assert "not allowed in state initializationMode" in _errors(inst)[-1]
    inst.call("exitInitializationMode")
    assert _step(inst, 0.0) == OK
    assert inst.read({"Integer": [inst.variables["rejected_samples"]]}) == {"rejected_samples": 2}


def test_do_step_after_terminate_is_refused(inst):
    _initialised(inst)
    assert _step(inst, 0.0) == OK
    inst.call("terminate")
    assert _step(inst, H) == DISCARD
    assert "not allowed in state terminated" in _errors(inst)[-1]


def test_wrong_order_of_the_initialisation_calls_is_an_error(inst):
    inst.call("setupExperiment", None, 0.0)
    inst.call("exitInitializationMode")  # not in initialization mode
    assert "fmi2ExitInitializationMode is not allowed in state instantiated" in _errors(inst)[-1]
    inst.call("enterInitializationMode")
    inst.call("exitInitializationMode")
    # the earlier wrong call left the instance in the error state
    assert _step(inst, 0.0) == DISCARD
    assert "error state" in _errors(inst)[-1] and "fmi2ExitInitializationMode" in _errors(inst)[-1]
    assert "fmi2ExitInitializationMode" in inst.get_string("error_message")


def test_communication_point_must_continue(inst):
    _initialised(inst, start=2.0)
    assert _step(inst, 2.0) == OK
    for wrong in (2.0, 2.0 + 2 * H, 500.0, math.inf):  # repeated, skipped, jumped, inf
        assert _step(inst, wrong) == DISCARD
        assert "refused" in _errors(inst)[-1]
    assert _step(inst, 2.0 + H) == OK
    # after restoring a state, the point continues from the restored one
    state = inst.call("getFMUstate")
    assert _step(inst, 2.0 + 2 * H) == OK
    inst.call("setFMUstate", state)
    inst.call("freeFMUstate", state)
    assert _step(inst, 2.0 + 2 * H) == OK


@pytest.mark.parametrize("call", ["getReal", "setReal", "getInteger", "getBoolean"])
def test_unknown_value_reference_is_an_error(inst, call):
    _initialised(inst)
    bad = 4294967216
    args = ([bad], [1.0]) if call.startswith("set") else ([bad],)
    inst.call(call, *args)
    assert f"unknown value reference {bad}" in _errors(inst)[-1]
    # nothing was written to u[1] (the old implementation aliased it)
    assert inst.read({"Real": [inst.variables["u[1]"]]}) == {"u[1]": 0.0}
    assert _step(inst, 0.0) == DISCARD
    assert "error state" in _errors(inst)[-1]


def test_value_reference_of_the_wrong_type_is_an_error(inst):
    _initialised(inst)
    inst.call("getReal", [inst.vr["isolated_surface"]])  # an Integer
    assert "is a Integer, not a Real" in _errors(inst)[-1]
    assert _step(inst, 0.0) == DISCARD


def test_fixed_parameter_after_initialisation_is_an_error(inst):
    fixed = [v for v in inst.md.modelVariables
             if v.causality == "parameter" and v.variability == "fixed"]
    assert fixed  # the settings the thresholds were calibrated for
    _initialised(inst)
    v = fixed[0]
    before = inst.read({"Real": [v]})
    inst.call("setReal", [v.valueReference], [float(before[v.name]) * 2])
    assert f"parameter {v.name} is fixed" in _errors(inst)[-1]
    assert inst.read({"Real": [v]}) == before
    assert _step(inst, 0.0) == DISCARD


def test_fixed_parameter_before_initialisation_is_accepted(inst):
    v = next(v for v in inst.md.modelVariables
             if v.causality == "parameter" and v.variability == "fixed")
    inst.call("setupExperiment", None, 0.0)
    inst.call("enterInitializationMode")
    old = inst.read({"Real": [v]})[v.name]
    inst.call("setReal", [v.valueReference], [old * 1.5])
    inst.call("exitInitializationMode")
    assert inst.read({"Real": [v]})[v.name] == old * 1.5
    assert _step(inst, 0.0) == OK and not _errors(inst)


_VRS: dict = {}


def _vr_of(blob, name):
    return _VRS[name]


def _forged(blob: bytes, change) -> bytes:
    """The serialised state with its JSON header changed by ``change(header)``."""
    magic = blob[:14]
    (n,) = struct.unpack("<Q", blob[14:22])
    header = json.loads(blob[22:22 + n])
    change(header)
    new = json.dumps(header).encode()
    return magic + struct.pack("<Q", len(new)) + new + blob[22 + n:]


@pytest.mark.parametrize("forge", [
    lambda b: b"garbage" + b[7:],                                        # bad magic
    lambda b: b[:14] + struct.pack("<Q", 1 << 40) + b[22:],              # impossible length
    lambda b: _forged(b, lambda h: h.update(build_id="0" * 16)),         # another build
    lambda b: _forged(b, lambda h: h.update(start_time=float("nan"))),   # non-finite time
    lambda b: _forged(b, lambda h: h.update(state="flying")),            # no such FMI state
    lambda b: _forged(b, lambda h: h["values"].pop()),                   # missing a value
    lambda b: _forged(b, lambda h: h["values"].__setitem__(0, "x")),     # a string for u[1]
    lambda b: _forged(b, lambda h: h.update(extra=1)),                   # unknown field
    lambda b: b[:-40],                                                   # truncated kernel
    # a parameter in the header that is not the one the kernel bytes run with
    lambda b: _forged(b, lambda h: h["values"].__setitem__(_vr_of(b, "threshold_scale"), 0.5)),
])
def test_forged_state_is_refused_and_nothing_changes(inst, forge):
    _VRS.update(inst.vr)
    _initialised(inst)
    assert _step(inst, 0.0) == OK
    state = inst.call("getFMUstate")
    blob = inst.call("serializeFMUstate", state)
    inst.call("freeFMUstate", state)
    before = inst.read(inst.outputs_by_type())
    forged = inst.call("deSerializeFMUstate", bytes(forge(bytes(blob))))
    inst.call("setFMUstate", forged)
    inst.call("freeFMUstate", forged)
    assert "fmi2SetFMUstate refused" in _errors(inst)[-1]
    after = inst.read(inst.outputs_by_type())
    # nothing restored; the error state makes the outputs no longer current
    assert after == {**before, "outputs_current": False}
    assert _step(inst, H) == DISCARD  # the error state, until a good state is restored
    good = inst.call("deSerializeFMUstate", blob)
    inst.call("setFMUstate", good)
    inst.call("freeFMUstate", good)
    assert _step(inst, H) == OK


def test_a_stop_time_before_the_start_time_is_refused(inst):
    """As in the native FMU: logged, ignored, and the instance is in the error state."""
    inst.call("setupExperiment", None, 1.0, 0.5)  # tolerance, startTime, stopTime
    assert "stopTime 0.5 is before startTime 1.0" in _errors(inst)[-1]
    inst.call("enterInitializationMode")
    inst.call("exitInitializationMode")
    assert _step(inst, 0.0) == DISCARD
    assert "error state since: fmi2SetupExperiment" in _errors(inst)[-1]
