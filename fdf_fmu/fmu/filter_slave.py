"""pythonfmu slave of the fault detection filter FMU: a thin FMI wrapper over the kernel.

This file is copied into the FMU's ``resources`` under a content-derived module name
(pythonfmu loads the slave by module name, and two FMUs whose scripts share a name
share one module).  At instantiation it loads, by file path, the package bundled beside
it (``resources/<bundle>/``: the runtime kernel and the interface contract
:mod:`fdf_fmu.fmu.interface`), reads the detector spec (``resources/detector.json``)
and builds the kernel.  It never imports an installed ``fdf_fmu``, so the FMU runs in
any Python host that has numpy and scipy.

What the wrapper adds to the kernel, and nothing more:

* the FMI variables of the contract (:func:`~fdf_fmu.fmu.interface.filter_interface`),
  with the contract's surface numbering (the model's inputs) and sentinels;
* the FMI 2.0 co-simulation state machine: every call in a wrong state, a
  communication point that does not continue the last step (unless a state was
  restored), an unknown value reference or a value that may not be set is refused;
* error reporting through the FMI logger, the ``error_message`` output and the
  ``rejected_samples`` counter;
* complete FMU state (kernel bytes + every variable value) for get/set/serialise,
  validated before use.

pythonfmu 0.7 maps a Python slave's results onto FMI statuses in only three ways: a
method that returns normally gives ``fmi2OK``, ``do_step`` returning False gives
``fmi2Discard``, and any exception gives ``fmi2Fatal``.  It cannot return ``fmi2Error``,
and raising is not safe: measured here, a second Python exception in one instance
(e.g. an unknown value reference after a refused ``setReal``) made the host segfault at
the next call.  So the slave never raises.  A refused ``doStep`` returns
``fmi2Discard``: the sample is not used, the filter predicts over the step without it,
and the instance goes on with the next one (a step that cannot even be predicted over,
e.g. h <= 0, leaves the communication point where it was; one whose sample cannot be
skipped, with a declared measurement delay, puts the instance in the error state below,
where the native FMU returns ``fmi2Error``).  Any
other refused call is logged (status ``fmi2Error``, category ``logStatusError``),
written to ``error_message``, and puts the instance in the error state that FMI 2.0
prescribes after ``fmi2Error``: every later ``doStep`` returns ``fmi2Discard`` naming
the first failure, until ``fmi2SetFMUstate`` restores an earlier state or ``fmi2Reset``
starts over.  The call itself returns ``fmi2OK`` (pythonfmu offers nothing else); the
host sees the failure at the next ``doStep`` at the latest.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import operator
import struct
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pythonfmu import Boolean, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

__all__ = ["FaultDetectionFilterSlave", "BUILD_INFO_FILE", "SPEC_FILE", "STATE_MAGIC"]

BUILD_INFO_FILE = "fdf_fmu_build.json"
"""Name of the build-information file in ``resources`` (bundle name, kernel module, ...)."""
SPEC_FILE = "detector.json"
"""Name of the detector spec in ``resources``."""

STATE_MAGIC = b"FDF-FMU-STATE\x02"
"""First bytes of a serialised FMU state (the trailing byte is the format version)."""
STATE_HEADER_LIMIT = 1 << 20
"""Largest JSON header of a serialised FMU state accepted (bytes)."""
INT32_MIN, INT32_MAX = -(2 ** 31), 2 ** 31 - 1
"""The range of an fmi2Integer."""


_BUILD_NAMES = {"bundle_package": r"fdf_fmu_bundle_[0-9a-f]{12}",
                "interface_module": r"fdf_fmu_interface_[0-9a-f]{12}",
                "kernel_module": r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*"}


def _build_info(resources: Path) -> dict:
    """The build information, its module names checked: they become imports and paths,
    so nothing else than what the build writes is accepted."""
    import re
    info = json.loads((resources / BUILD_INFO_FILE).read_text(encoding="utf-8"))
    for key, pattern in _BUILD_NAMES.items():
        if not (isinstance(info.get(key), str) and re.fullmatch(pattern, info[key])):
            raise ImportError(f"{BUILD_INFO_FILE}: {key} = {info.get(key)!r} is not a module "
                              "name this FMU's build writes")
    return info


def _load_bundled_package(resources: Path, package: str):
    """Import the runtime package bundled in ``resources/<package>`` by file path.

    The package name is content-derived, so an entry already in ``sys.modules``
    holds identical code (from another instance or FMU of the same build).
    """
    root = resources / package
    return _load_by_path(package, root / "__init__.py", [str(root)])


def _load_by_path(name: str, path: Path, search=None):
    """Import ``path`` as module ``name`` (content-derived: a loaded one is identical)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path, submodule_search_locations=search)
    if spec is None or spec.loader is None:
        raise ImportError(f"bundled module {name} not found at {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def _as_slice(vrs):
    """``slice(a, b)`` when ``vrs`` is ``a, a+1, ..., b-1`` (non-empty), else None."""
    if vrs and list(vrs) == list(range(vrs[0], vrs[0] + len(vrs))):
        return slice(vrs[0], vrs[0] + len(vrs))
    return None


_PYFMU_CAUSALITY = {"input": Fmi2Causality.input, "output": Fmi2Causality.output,
                    "parameter": Fmi2Causality.parameter,
                    "calculatedParameter": Fmi2Causality.calculatedParameter}
_PYFMU_VARIABILITY = {"continuous": Fmi2Variability.continuous,
                      "discrete": Fmi2Variability.discrete, "fixed": Fmi2Variability.fixed,
                      "tunable": Fmi2Variability.tunable}
_PYFMU_INITIAL = {None: None, "exact": Fmi2Initial.exact, "calculated": Fmi2Initial.calculated}
_PYFMU_TYPE = {"Real": Real, "Integer": Integer, "Boolean": Boolean, "String": String}


# FMI 2.0 co-simulation states (standard, section 4.2.4) this slave distinguishes
INSTANTIATED, INITIALIZATION, STEPPING, TERMINATED = ("instantiated", "initializationMode",
                                                     "stepComplete", "terminated")
_STATES = (INSTANTIATED, INITIALIZATION, STEPPING, TERMINATED)
#: Step sizes other than the calibration step warned about per instance (a master that
#: changes h every step gets a few warnings, not one per step), and how far off (relative)
#: a step must be: a master's jitter of a few percent moves the thresholds by less.
MAX_STEP_WARNINGS = 8
STEP_WARNING_TOLERANCE = 0.1


class _PublishPlan:
    """Where each kernel result goes in the value list, precomputed once.

    The kernel's per-surface arrays are in bank order; the contract numbers surfaces as
    the model's inputs.  The step's Real outputs are gathered from one float vector
    ``[measure, threshold, degree, std, paper, detectable, purity (bank order), residual,
    0, -1]``
    (the last two: fill values of unmonitored surfaces) with one index array, and
    written as slices of consecutive value references."""

    REAL_SOURCES = ("residual_measure", "threshold", "fault_degree", "fault_degree_std",
                    "fault_degree_paper", "detectable_degree", "purity")

    def __init__(self, interface, q: int, n_residuals: int, no_estimate: float):
        order = interface.order
        fill = {"residual_measure": 0.0, "threshold": 0.0, "purity": 0.0}
        base = {name: g * q for g, name in enumerate(self.REAL_SOURCES)}
        n_real = len(self.REAL_SOURCES) * q + n_residuals
        zero, minus_one = n_real, n_real + 1
        targets = []  # (value reference, index into the float vector)
        for name in self.REAL_SOURCES:
            for k, col in enumerate(order.columns, 1):
                src = base[name] + int(col) if col < q else \
                    (zero if fill.get(name) == 0.0 else minus_one)
                targets.append((interface.vr(f"{name}[{k}]"), src))
        for i, vr in enumerate(interface.vrs("residual")):
            targets.append((vr, len(self.REAL_SOURCES) * q + i))
        targets.sort()
        self.index = np.array([src for _, src in targets], dtype=np.intp)
        self.slices = []  # (first value reference, start, stop) in the gathered vector
        for pos, (vr, _) in enumerate(targets):
            if self.slices and self.slices[-1][0] + pos - self.slices[-1][1] == vr:
                self.slices[-1] = (self.slices[-1][0], self.slices[-1][1], pos + 1)
            else:
                self.slices.append((vr, pos, pos + 1))
        self.degrees = slice(2 * q, 6 * q)  # NaN -> no_estimate there
        self.no_estimate = no_estimate
        self.fill = np.array([0.0, -1.0])
        self.codes = order.codes.tolist()  # kernel isolated_surface -> the contract's
        self.alarm = interface.vr("alarm[1]")
        self.damaged = interface.vr("damaged[1]")
        self.candidate = interface.vr("candidate[1]")
        self.status = interface.vr("fault_degree_status[1]")
        self.order = order

    def surface_values(self, a, fill) -> list:
        """A per-surface kernel array (bank order) as the contract's list (input order)."""
        if self.order.complete:
            return a.take(self.order.columns).tolist()
        return self.order.take(a, fill).tolist()

    def reals(self, out) -> tuple[list, bool]:
        """The Real outputs in value-reference order, and whether a measure, threshold or
        residual is NaN (a numerical failure the kernel should have refused)."""
        v = np.concatenate((out.residual_measure, out.threshold, out.fault_degree,
                            out.fault_degree_std, out.fault_degree_paper,
                            out.detectable_degree, out.purity, out.residual, self.fill),
                           dtype=float)
        d = v[self.degrees]
        d[np.isnan(d)] = self.no_estimate
        reals = v[self.index].tolist()
        # with the degrees' NaN mapped, every value is finite unless the kernel failed
        total = sum(reals)
        return reals, total != total


class FaultDetectionFilterSlave(Fmi2Slave):
    """FMI 2.0 co-simulation slave running one ``DetectorKernel``.

    Parameters
    ----------
    **kwargs
        What pythonfmu passes: ``instance_name``, ``resources`` (the unzipped FMU's
        resources folder), ``visible``.
    """

    author = "fdf-fmu"
    license = "MIT"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        resources = Path(self.resources)
        # pythonfmu puts resources/ first on sys.path at every fmi2Instantiate and never
        # takes it out: keep one entry per FMU, not one per instance
        while sys.path.count(str(self.resources)) > 1:
            sys.path.remove(str(self.resources))
        info = _build_info(resources)
        package = _load_bundled_package(resources, info["bundle_package"])
        runtime = importlib.import_module(f"{package.__name__}.{info['kernel_module']}")
        contract = _load_by_path(info["interface_module"],
                                 resources / f"{info['interface_module']}.py")
        spec_text = (resources / SPEC_FILE).read_text(encoding="utf-8")
        self._kernel = runtime.DetectorKernel.from_spec(json.loads(spec_text))
        self._kernel_error = runtime.KernelInputError
        self._align = self._alignment_monitor(package.__name__)
        self._build_id = info["build_id"]
        self.modelName = info["model_identifier"]
        self.description = info["description"]
        self.version = info["version"]
        self.default_experiment = DefaultExperiment(start_time=0.0,
                                                    step_size=self._kernel.step_size)
        self.interface = contract.filter_interface(self._kernel)
        self.log_categories = dict(contract.LOG_CATEGORIES)  # pythonfmu's XML reads them
        self._register(self.interface.variables)
        iface = self.interface
        self._vr = {name: iface.vr(name) for name in (
            "fault_detected", "isolated_surface", "detection_time", "residual_time",
            "error_message", "input_measure", "isolation_time", "rejected_samples",
            "diagnosis", "outputs_current")}
        self._u_slice = _as_slice(iface.vrs("u"))
        self._y_slice = _as_slice(iface.vrs("y"))
        self._plan = _PublishPlan(iface, len(self._kernel.surface_names),
                                  len(self._kernel.residual_names), contract.NO_ESTIMATE)
        self._not_detected = contract.NOT_DETECTED
        self._m = len(iface.surfaces)
        self._start_time = 0.0
        self._state = INSTANTIATED
        self._next_time = None  # the communication point the next doStep must start at
        # Parameters the kernel refused: doStep is refused until they are set to a
        # value the kernel accepts, so a run never continues on a value nobody chose.
        self._rejected: dict[str, str] = {}
        self._failure = ""  # the first refused call: the FMI error state (module docstring)
        self._last_u = [0.0] * len(iface.vrs("u"))  # the commands of the last used sample
        self._warned_steps: set = set()  # step sizes off the calibration step, logged
        self._checked: dict = {}  # (type, value references) validated -> (getter, inputs)

    def _register(self, variables) -> None:
        self._values: list[Any] = []
        self._types: list[str] = []
        self._roles: list[str] = []
        for vr, var in enumerate(variables):
            self._values.append(self._kernel.step_size if var.role == "design_step_size"
                                else var.start)
            self._types.append(var.type)
            self._roles.append(var.role)
            self.register_variable(_PYFMU_TYPE[var.type](
                var.name, causality=_PYFMU_CAUSALITY[var.causality],
                variability=_PYFMU_VARIABILITY[var.variability],
                initial=_PYFMU_INITIAL[var.initial], description=var.description,
                getter=(lambda vr=vr: self._values[vr]),
                setter=(lambda x, vr=vr: self._set_typed(self._types[vr], [vr], [x]))),
                nested=False)
        self._n_vars = len(variables)

    # ----------------------------------------------------------------- reporting

    def _report(self, message: str, status: Fmi2Status = Fmi2Status.error) -> None:
        """Send a message to the importer: FMI logger and ``error_message``."""
        if status >= Fmi2Status.warning:
            self._values[self._vr["error_message"]] = message
        # The FMI logger's message is a printf format: a literal % must be doubled.
        category = (f"logStatus{status.name.capitalize()}" if status >= Fmi2Status.warning
                    else "logEvents")
        self.log(f"[{self.instance_name}] {message}".replace("%", "%%"), status=status,
                 category=category)

    def _refuse(self, message: str) -> None:
        """Log a refused call and enter the error state (see the module docstring): the
        outputs are no longer current."""
        self._report(message)
        if not self._failure:
            self._failure = message
        if hasattr(self, "_vr"):  # (not while the variables are being registered)
            self._values[self._vr["outputs_current"]] = False

    def _allowed(self, call: str, *allowed: str) -> bool:
        if self._state in allowed:
            return True
        self._refuse(f"{call} is not allowed in state {self._state} (FMI 2.0 allows it in "
                     f"{', '.join(allowed)}); ignored")
        return False

    # --------------------------------------------------------------- variables

    def _bad_vr(self, vtype: str, vr) -> str:
        """Why ``vr`` is not a valid value reference of type ``vtype`` ('' if it is)."""
        n = self._n_vars
        if not (isinstance(vr, int) and 0 <= vr < n):
            shown = vr % (1 << 32) if isinstance(vr, int) else vr  # the importer's unsigned value
            return f"unknown value reference {shown!r} (this FMU has 0..{n - 1})"
        if self._types[vr] != vtype:
            return (f"value reference {vr} ({self.interface.variables[vr].name}) is a "
                    f"{self._types[vr]}, not a {vtype}")
        return ""

    def _set_problem(self, vtype: str, vr) -> str:
        """Why ``vr`` cannot be set now ('' if it can)."""
        problem = self._bad_vr(vtype, vr)
        if problem:
            return problem
        var = self.interface.variables[vr]
        if self._state == TERMINATED:
            return f"{var.name} cannot be set after fmi2Terminate"
        if var.role not in ("u", "y", "parameter"):
            return f"variable {var.name} ({var.causality}) cannot be set"
        if var.role == "parameter" and var.variability == "fixed" and self._state == STEPPING:
            return f"parameter {var.name} is fixed and cannot be changed after initialisation"
        return ""

    def _set_value(self, vr: int, value: Any) -> None:
        var = self.interface.variables[vr]
        if var.role == "parameter":
            self._set_parameter(vr, var, value)
        else:
            self._values[vr] = value

    def _set_parameter(self, vr: int, var, value: Any) -> None:
        try:
            self._kernel.set_parameter(var.name, value)
        except self._kernel_error as exc:
            self._rejected[var.name] = f"parameter {var.name} = {value!r} rejected: {exc}"
            self._report(self._rejected[var.name] + "; doStep is refused until it is set "
                         "to a valid value")
            return
        self._rejected.pop(var.name, None)
        self._values[vr] = value

    def _valid(self, vtype: str, vrs):
        """``(getter, inputs_only)`` for ``vrs`` if every value reference exists and has
        type ``vtype``, else None; cached, since the importer repeats the same lists
        every step.  pythonfmu hands references over as C ints, so 4294967216 arrives as
        -80: a negative one must not index from the end."""
        key = (vtype, tuple(vrs))
        entry = self._checked.get(key)
        if entry is None:
            if any(self._bad_vr(vtype, vr) for vr in key[1]):
                return None
            n = len(key[1])
            getter = (operator.itemgetter(*key[1]) if n > 1 else
                      (lambda values, vr=key[1][0]: (values[vr],)) if n else (lambda values: ()))
            entry = (getter, all(self._roles[vr] in ("u", "y") for vr in key[1]))
            if len(self._checked) < 256:
                self._checked[key] = entry
        return entry

    def _set_typed(self, vtype: str, vrs, values) -> None:
        entry = self._valid(vtype, vrs)
        if entry is not None and entry[1] and self._state != TERMINATED:
            stored = self._values
            for vr, value in zip(vrs, values):  # the common case: inputs, a plain store
                stored[vr] = value
            return
        # every reference checked first: a refused call sets nothing (as the native FMU)
        for vr in vrs:
            problem = self._set_problem(vtype, vr)
            if problem:
                self._refuse(f"fmi2Set{vtype}: {problem}; the call is ignored (nothing set)")
                return
        for vr, value in zip(vrs, values):
            self._set_value(vr, value)

    _MISSING = {"Real": math.nan, "Integer": 0, "Boolean": False, "String": ""}

    def _get_typed(self, vtype: str, vrs) -> list:
        values = self._values
        entry = self._valid(vtype, vrs)
        if entry is not None:
            return list(entry[0](values))
        out = []
        for vr in vrs:
            problem = self._bad_vr(vtype, vr)
            if problem:
                self._refuse(f"fmi2Get{vtype}: {problem}; {self._MISSING[vtype]!r} returned")
            out.append(self._MISSING[vtype] if problem else values[vr])
        return out

    # pythonfmu calls these with lists of value references; overriding them avoids a
    # lambda call per variable and per step.
    def get_real(self, vrs):
        return self._get_typed("Real", vrs)

    def get_integer(self, vrs):
        return self._get_typed("Integer", vrs)

    def get_boolean(self, vrs):
        return self._get_typed("Boolean", vrs)

    def get_string(self, vrs):
        return self._get_typed("String", vrs)

    def set_real(self, vrs, values):
        self._set_typed("Real", vrs, values)

    def set_integer(self, vrs, values):
        self._set_typed("Integer", vrs, values)

    def set_boolean(self, vrs, values):
        self._set_typed("Boolean", vrs, values)

    def set_string(self, vrs, values):
        self._set_typed("String", vrs, values)

    # -------------------------------------------------------------- life cycle

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        if not self._allowed("fmi2SetupExperiment", INSTANTIATED):
            return
        if not (isinstance(start_time, (int, float)) and math.isfinite(start_time)):
            self._refuse(f"fmi2SetupExperiment: startTime {start_time!r} is not finite; ignored")
            return
        if stop_time is not None and not stop_time >= start_time:  # as the native FMU
            self._refuse(f"fmi2SetupExperiment: stopTime {stop_time!r} is before startTime "
                         f"{start_time!r}; ignored")
            return
        # The kernel counts time from 0; the FMU reports it on the importer's clock.
        self._start_time = float(start_time)
        self._values[self._vr["residual_time"]] = self._start_time

    def enter_initialization_mode(self):
        if self._allowed("fmi2EnterInitializationMode", INSTANTIATED):
            self._state = INITIALIZATION

    def exit_initialization_mode(self):
        if not self._allowed("fmi2ExitInitializationMode", INITIALIZATION):
            return
        fixed = [why for name, why in self._rejected.items()
                 if self.interface.variables[self.interface.vr(name)].variability == "fixed"]
        if fixed:  # it could never be set again: the error state, every doStep naming it
            self._refuse(f"fmi2ExitInitializationMode refused: {fixed[0]}, and the parameter "
                         "is fixed after initialisation (fmi2Reset, then set a valid one)")
            return
        self._state = STEPPING
        self._next_time = self._start_time

    def terminate(self):
        if self._allowed("fmi2Terminate", STEPPING):
            self._state = TERMINATED

    def do_step(self, current_time: float, step_size: float) -> bool:
        """Run one kernel step; False (``fmi2Discard``) when the step is refused."""
        where = f"doStep(t = {current_time!r}, h = {step_size!r})"
        problem = self._step_problem(current_time, step_size)
        values = self._values
        u, y = values[self._u_slice], values[self._y_slice]
        goes_on = True  # the instance can go on (else: the error state)
        if problem is None and self._rejected:
            # a parameter nobody chose: the sample is not used, the filter predicts over
            # the step so that the master can go on once the parameter is valid
            text, goes_on = self._skip(current_time, u, step_size)
            problem = "refused: " + "; ".join(self._rejected.values()) + text
        elif problem is None:
            try:
                out = self._kernel.step(u, y, step_size)
            except self._kernel_error as exc:
                # a step size the kernel cannot take changes nothing: the master may retry
                # this communication point with another h (checked on refusal only: the
                # kernel's step checks h itself)
                problem = self._step_size_problem(step_size)
                if problem is None:
                    text, goes_on = self._skip(current_time, u, step_size)
                    problem = f"refused: {exc}" + text
            else:
                self._next_time = current_time + step_size
                self._last_u = u
                if self._publish(out):
                    self._check_alignment(where, out, step_size)
                    self._check_calibrated_step(where, step_size)
                    return True
                problem = ("produced NaN in residual, residual_measure or threshold (a "
                           "numerical failure the kernel should have refused); the outputs "
                           "show it as NaN")
                self._failure = self._failure or problem  # the state is not to be trusted
        # counted up to the largest fmi2Integer, where the count stays
        values[self._vr["rejected_samples"]] = min(values[self._vr["rejected_samples"]] + 1,
                                                   INT32_MAX)
        values[self._vr["outputs_current"]] = False
        self._report(f"{where} {problem}", Fmi2Status.discard)  # what doStep returns
        if not goes_on and not getattr(self._kernel, "can_skip", True):
            # with a declared latency the flight cannot go on: the error state (the native
            # FMU's fmi2Error); a bad h leaves the communication point for a retry
            self._failure = self._failure or f"{where} {problem}"
        return False

    def _check_calibrated_step(self, where, step_size) -> None:
        """A warning in the log, once per step size (the first few), when ``h`` is more
        than :data:`STEP_WARNING_TOLERANCE` off the step the detector was calibrated for:
        its thresholds do not hold there (the step itself is exact: the bank is
        discretised for it)."""
        settings = getattr(self._kernel, "settings", None)  # the stand-in kernel has none
        cal_h = getattr(settings, "calibration_step", None)
        if cal_h is None or math.isclose(step_size, cal_h, rel_tol=STEP_WARNING_TOLERANCE) or \
                step_size in self._warned_steps:
            return
        if len(self._warned_steps) < MAX_STEP_WARNINGS:
            self._warned_steps.add(step_size)
            self._report(f"{where}: step size {step_size!r} s is not the step the detector "
                         f"was calibrated for ({cal_h!r} s): its thresholds do not hold at "
                         "this step (expect false alarms or missed faults); recalibrate with "
                         f"'fdf-fmu calibrate --step {step_size:g}'", Fmi2Status.warning)

    def _alignment_monitor(self, package: str):
        """The u/y pairing check of the bundled runtime (None for a kernel without it,
        such as the tests' stand-in)."""
        try:
            alignment = importlib.import_module(f"{package}.runtime.alignment")
        except ImportError:
            return None
        # beside the bank: on the airframe, fed what the bank takes (the modelled
        # positions when the inputs are commands, the sample aligned for the latency)
        model = self._kernel.bank_model
        self._skew_text = alignment.SKEW_TEXT
        return alignment.AlignmentMonitor(model.C, model.D, self._kernel.output_whitening,
                                          self._kernel.settings.window_time)

    def _check_alignment(self, where, out, step_size) -> None:
        """The u/y pairing check (runtime.alignment) on what the bank took this step
        (``out.bank_input``, ``out.bank_output``): a skew is model mismatch, reported
        in the log when it appears and kept in ``error_message`` while it lasts; else the
        message is emptied (the last step went through)."""
        if self._align is None:
            self._values[self._vr["error_message"]] = ""
            return
        before = self._align.skew
        skew = self._align.step(out.bank_input, out.bank_output, step_size,
                                self._kernel.observer_matrices, out.bank_correction)
        text = ""
        if skew:
            text = f"model mismatch: {self._skew_text[skew]}"
            if skew != before:
                self._report(f"{where}: {text}", Fmi2Status.warning)
        self._values[self._vr["error_message"]] = text

    def _skip(self, current_time, u, step_size) -> tuple:
        """After a refused sample: predict over the step without it (the kernel's
        ``skip``) with this step's commands, else the last used ones, so that the next
        sample continues the flight; ``(what happened, for the message; whether it was
        skipped)``."""
        for commands in (u, self._last_u):
            try:
                self._kernel.skip(commands, step_size)
            except self._kernel_error as exc:
                reason = str(exc)
                continue
            self._next_time = current_time + step_size
            held = "" if commands is u else " with the last valid commands"
            return (f"; the sample is not used: the filter predicted over the step{held} and "
                    "goes on with the next one"), True
        return (f"; the step cannot be skipped either ({reason}): the filter stays where it "
                "was"), False

    def _step_size_problem(self, step_size):
        """Why the kernel cannot take a step of this size (None if it can)."""
        check = getattr(self._kernel, "check_step", None)
        if check is None:  # a kernel without it (the tests' stand-in)
            return None
        try:
            check(step_size)
        except self._kernel_error as exc:
            return (f"refused: {exc}; nothing changed: the communication point stays at "
                    f"t = {self._next_time!r}")
        return None

    def _step_problem(self, current_time, step_size):
        """Why this doStep cannot run now, or None."""
        if self._state != STEPPING:
            return (f"refused: doStep is not allowed in state {self._state} (only after "
                    "fmi2ExitInitializationMode and before fmi2Terminate)")
        if self._failure:
            return (f"refused: the instance is in the error state since: {self._failure} "
                    "(restore a state with fmi2SetFMUstate, or fmi2Reset)")
        expected = self._next_time
        if not (math.isfinite(current_time) and math.isfinite(step_size)):
            return "refused: the communication point and step must be finite"
        # a master's round-off (t0 + k h, a few ulps of t) and a millionth of the step;
        # never a fraction of t, which at a rig's clock time (1.7e9 s) is whole steps
        if abs(current_time - expected) > 16 * sys.float_info.epsilon * abs(expected) \
                + 1e-6 * abs(step_size):
            return (f"refused: the communication point must continue from the last step "
                    f"at t = {expected!r} (or restore a state with fmi2SetFMUstate first)")
        return None

    def _publish(self, out) -> bool:
        """Copy a kernel result into the output variables (the contract's numbering);
        False if it holds a NaN where none may be (published as it is)."""
        values, vr, plan, t0 = self._values, self._vr, self._plan, self._start_time
        reals, failed = plan.reals(out)
        for a, i, j in plan.slices:
            values[a:a + j - i] = reals[i:j]
        m = self._m
        a = plan.alarm
        values[a:a + m] = plan.surface_values(out.alarm, False)
        a = plan.status
        values[a:a + m] = plan.surface_values(out.fault_degree_status, 0)
        a = plan.damaged
        values[a:a + m] = plan.surface_values(out.damaged, False)
        a = plan.candidate
        values[a:a + m] = plan.surface_values(out.candidate, False)
        values[vr["diagnosis"]] = int(out.diagnosis)
        values[vr["input_measure"]] = float(out.input_measure)
        ti = float(out.isolation_time)
        values[vr["isolation_time"]] = self._not_detected if ti != ti else t0 + ti
        values[vr["fault_detected"]] = bool(out.fault_detected)
        values[vr["isolated_surface"]] = plan.codes[int(out.isolated_surface)]
        td = float(out.detection_time)
        values[vr["detection_time"]] = self._not_detected if td != td else t0 + td
        values[vr["residual_time"]] = t0 + float(out.time)
        values[vr["outputs_current"]] = True  # a refusal below clears it
        return not failed

    # --------------------------------------------------------------- FMU state
    # pythonfmu's default hooks save only registered variables; the filter's state
    # lives in the kernel.  The state object handed to the C layer is already the
    # serialised bytes (pythonfmu serialises through the entry script's class, whose
    # hooks are the identity: fdf_fmu.fmu.build).

    def _get_fmu_state(self) -> bytes:
        header = json.dumps({
            "build_id": self._build_id, "values": self._values,
            "start_time": self._start_time, "state": self._state,
            "next_time": self._next_time, "rejected": self._rejected,
            "failure": self._failure, "last_u": self._last_u,
            "alignment": self._align.get_state() if self._align else {}},
            allow_nan=True).encode("utf-8")
        return STATE_MAGIC + struct.pack("<Q", len(header)) + header + self._kernel.get_state()

    def _set_fmu_state(self, state: bytes) -> None:
        before = self._kernel.get_state()
        try:
            header, kernel_bytes = self._parse_state(bytes(state))
            self._kernel.set_state(kernel_bytes)
            self._check_parameters(header["values"])
        except (ValueError, TypeError, KeyError, self._kernel_error) as exc:
            self._kernel.set_state(before)  # a refused state changes nothing
            self._refuse(f"fmi2SetFMUstate refused: {exc}")
            return
        if self._align is not None:
            self._align.set_state(header["alignment"])  # checked in _parse_state
        self._values = header["values"]
        self._failure = header["failure"]
        self._last_u = header["last_u"]
        self._start_time = header["start_time"]
        self._state = header["state"]
        self._next_time = header["next_time"]
        self._rejected = header["rejected"]

    def _check_parameters(self, values) -> None:
        """The parameter values of a state's header must be those its kernel bytes run
        with: a forged header could otherwise show settings the filter does not use."""
        actual = {p["name"]: p["value"] for p in self._kernel.parameter_info}
        for vr, var in enumerate(self.interface.variables):
            if var.role == "parameter" and values[vr] != actual[var.name]:
                raise ValueError(f"the state's {var.name} = {values[vr]!r} is not the value "
                                 f"its filter state runs with ({actual[var.name]!r})")

    def _parse_state(self, state: bytes):
        """(header, kernel bytes) of a serialised state, every field checked."""
        n = len(STATE_MAGIC)
        if state[:n] != STATE_MAGIC or len(state) < n + 8:
            raise ValueError("not an FMU state of this filter FMU version (bad header)")
        (length,) = struct.unpack("<Q", state[n:n + 8])
        if length > min(STATE_HEADER_LIMIT, len(state) - n - 8):
            raise ValueError(f"state header length {length} is impossible")
        header = json.loads(state[n + 8:n + 8 + length].decode("utf-8"))
        if not isinstance(header, dict) or set(header) != {
                "build_id", "values", "start_time", "state", "next_time", "rejected",
                "failure", "last_u", "alignment"}:
            raise ValueError("state header has the wrong fields")
        if header["build_id"] != self._build_id:
            raise ValueError("the state comes from a different filter FMU build "
                             f"({header['build_id']!r} != {self._build_id!r})")
        self._check_values(header["values"])
        t0, nt = header["start_time"], header["next_time"]
        if not (isinstance(t0, (int, float)) and math.isfinite(t0)):
            raise ValueError(f"state start_time {t0!r} is not finite")
        if header["state"] not in _STATES:
            raise ValueError(f"state {header['state']!r} is not an FMI state")
        if nt is not None and not (isinstance(nt, (int, float)) and math.isfinite(nt)):
            raise ValueError(f"state next_time {nt!r} is not finite")
        if not isinstance(header["failure"], str):
            raise ValueError("state 'failure' must be a message")
        if not isinstance(header["alignment"], dict):
            raise ValueError("state 'alignment' must be an object")
        if self._align is not None:  # checked on a copy: nothing changes if refused
            probe = type(self._align)(self._align.C, self._align.D, self._align.whiten,
                                      self._align.window_time)
            try:
                probe.set_state(header["alignment"])
            except (KeyError, TypeError) as exc:
                raise ValueError(f"state 'alignment' is not one ({exc})") from None
        last = header["last_u"]
        if not (isinstance(last, list) and len(last) == len(self._last_u) and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in last)):
            raise ValueError(f"state 'last_u' must be {len(self._last_u)} finite numbers")
        rej = header["rejected"]
        if not (isinstance(rej, dict) and all(isinstance(k, str) and isinstance(v, str)
                                              for k, v in rej.items())):
            raise ValueError("state 'rejected' must map parameter names to messages")
        return header, state[n + 8 + length:]

    def _check_values(self, values) -> None:
        if not isinstance(values, list) or len(values) != self._n_vars:
            raise ValueError(f"the state must hold {self._n_vars} variable values")
        kinds = {"Real": (int, float), "Integer": (int,), "Boolean": (bool,), "String": (str,)}
        for vr, (value, vtype) in enumerate(zip(values, self._types)):
            ok = isinstance(value, kinds[vtype]) and (vtype == "Boolean" or not isinstance(value, bool))
            ok = ok and (vtype != "Integer" or INT32_MIN <= value <= INT32_MAX)
            if not ok:
                raise ValueError(f"state value of {self.interface.variables[vr].name} is "
                                 f"{value!r}, not a {vtype}")
