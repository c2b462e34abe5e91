"""pythonfmu slave of the fault detection filter FMU: a thin FMI wrapper over the kernel.

This file is copied into the FMU's ``resources`` under a content-derived module name
(pythonfmu loads the slave by module name, and two FMUs whose scripts share a name
share one module).  At instantiation it loads, by file path, the runtime package
bundled beside it (``resources/<bundle>/``), reads the detector spec
(``resources/detector.json``) and builds the kernel.  It never imports an installed
``fdf_fmu``, so the FMU runs in any Python host that has numpy and scipy.

What the wrapper adds to the kernel, and nothing more:

* FMI variables (inputs ``u[i]``, ``y[j]``; per-surface and overall outputs; the
  kernel's parameters) with a fixed value-reference layout (:func:`filter_interface`);
* the mapping of values the FMI importer cannot be expected to read (NaN) to
  documented sentinels: ``fault_degree[k]`` = :data:`NO_ESTIMATE` where the kernel has no
  estimate, ``detection_time`` = :data:`NOT_DETECTED` before detection; a NaN in the
  residual, residual measure or threshold (a numerical failure, never expected) is
  published as NaN and the step returns ``fmi2Discard`` with an error message;
* error reporting: a refused input, parameter or step size makes ``fmi2DoStep``
  return ``fmi2Discard`` with a message through the FMI logger (visible when the
  importer turned logging on) and in the ``error_message`` output;
* complete FMU state (kernel bytes + every variable value) for get/set/serialise.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import operator
import struct
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
from pythonfmu import Boolean, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

__all__ = ["FaultDetectionFilterSlave", "InterfaceVariable", "filter_interface", "NO_ESTIMATE",
           "NOT_DETECTED", "BUILD_INFO_FILE", "SPEC_FILE", "STATE_MAGIC"]

BUILD_INFO_FILE = "fdf_fmu_build.json"
"""Name of the build-information file in ``resources`` (bundle name, kernel module, ...)."""
SPEC_FILE = "detector.json"
"""Name of the detector spec in ``resources``."""

NO_ESTIMATE = -1.0
"""Value of ``fault_degree[k]`` when the kernel has no estimate (kernel NaN)."""
NOT_DETECTED = -1.0
"""Value of ``detection_time`` before a fault is detected (kernel NaN)."""

STATE_MAGIC = b"FDF-FMU-STATE\x01"
"""First bytes of a serialised FMU state (the trailing byte is the format version)."""


@dataclass(frozen=True)
class InterfaceVariable:
    """One FMI scalar variable of the filter FMU, as documented and declared.

    Attributes
    ----------
    name : str
        Structured FMI name, e.g. ``u[1]`` or ``residual_measure[2]``.
    type : str
        ``'Real'``, ``'Integer'``, ``'Boolean'`` or ``'String'``.
    causality, variability : str
        FMI 2.0 attribute values.
    initial : str or None
        FMI 2.0 ``initial`` attribute, None to leave it to the default.
    description : str
    unit : str or None
        Unit of a Real (``'1'`` for dimensionless); None for other types.
    start : object
        Start value (also the value before the first ``doStep``).
    min, max : float or None
        Bounds declared in modelDescription.xml, None if unbounded.
    role : str
        What the wrapper does with it: ``'u'``, ``'y'``, ``'parameter'``, ``'output'``.
    """

    name: str
    type: str
    causality: str
    variability: str
    initial: Optional[str]
    description: str
    unit: Optional[str]
    start: Any
    min: Optional[float] = None
    max: Optional[float] = None
    role: str = "output"


def _unit(unit: str) -> str:
    # FMI units are names; an empty unit means "dimensionless", declared as "1".
    return unit if unit else "1"


def filter_interface(kernel) -> list[InterfaceVariable]:
    """The FMI variables of the filter FMU for a kernel, in value-reference order.

    Value references are the list positions.  Each group of outputs
    (``residual_measure[1..q]``, ...) occupies consecutive value references, so the
    wrapper publishes a kernel result with slice assignments.

    Parameters
    ----------
    kernel : DetectorKernel
        The runtime kernel (or an object with the same protocol).

    Returns
    -------
    list of InterfaceVariable
    """
    v: list[InterfaceVariable] = []
    for i, (name, unit) in enumerate(zip(kernel.input_names, kernel.input_units), 1):
        v.append(InterfaceVariable(
            f"u[{i}]", "Real", "input", "continuous", None,
            f"Command of surface '{name}', held constant over the communication step",
            _unit(unit), 0.0, role="u"))
    for j, (name, unit) in enumerate(zip(kernel.output_names, kernel.output_units), 1):
        v.append(InterfaceVariable(
            f"y[{j}]", "Real", "input", "continuous", None,
            f"Measurement '{name}' at the start of the communication step",
            _unit(unit), 0.0, role="y"))
    for p in kernel.parameter_info:
        tunable = p.get("tunable", True)
        ptype = p["type"]
        start = (bool(p["value"]) if ptype == "Boolean" else
                 int(p["value"]) if ptype == "Integer" else float(p["value"]))
        v.append(InterfaceVariable(
            p["name"], ptype, "parameter", "tunable" if tunable else "fixed", "exact",
            p["description"], _unit(p.get("unit", "")) if ptype == "Real" else None, start,
            p.get("min") if ptype != "Boolean" else None,
            p.get("max") if ptype != "Boolean" else None, role="parameter"))
    v.append(InterfaceVariable(
        "design_step_size", "Real", "calculatedParameter", "fixed", "calculated",
        "Communication step the filter was discretised for; other step sizes are "
        "re-discretised exactly (zero-order hold) on first use", "s", None,
        role="design_step_size"))
    surfaces = list(kernel.surface_names)
    q = len(surfaces)

    def per_surface(prefix, vtype, description, unit, start):
        for k, s in enumerate(surfaces, 1):
            v.append(InterfaceVariable(
                f"{prefix}[{k}]", vtype, "output", "discrete", "exact",
                description.format(surface=s), unit, start))

    # the measure is a coordinate along a unit direction in output space, whose outputs
    # may carry different units (rad, rad/s): no single unit applies, so "1"
    per_surface("residual_measure", "Real",
                "Residual measure (moving RMS of the residual coordinate along the unit "
                "output direction of '{surface}', in the outputs' mixed units) at residual_time",
                "1", 0.0)
    per_surface("threshold", "Real",
                "Adaptive (input-dependent) threshold for '{surface}' at residual_time, same "
                "units as residual_measure", "1", 0.0)
    per_surface("alarm", "Boolean",
                "True when residual_measure exceeds threshold for '{surface}'", None, False)
    per_surface("fault_degree", "Real",
                "Estimated damage degree Z of '{surface}' (0 intact, 1 surface lost); "
                f"{NO_ESTIMATE:g} when there is no estimate (see fault_degree_status)", "1",
                NO_ESTIMATE)
    per_surface("fault_degree_status", "Integer",
                "Damage estimate status of '{surface}': 0 not estimating, 1 estimating "
                "(not enough excitation yet), 2 valid, 3 estimate outside [0, 1]", None, 0)
    per_surface("fault_degree_std", "Real",
                "Standard error of fault_degree for '{surface}'; "
                f"{NO_ESTIMATE:g} when there is no estimate", "1", NO_ESTIMATE)
    per_surface("fault_degree_paper", "Real",
                "Damage degree of '{surface}' by the seed paper's eq. 20 (kept for comparison; "
                f"it ignores the free response); {NO_ESTIMATE:g} when undefined", "1", NO_ESTIMATE)
    per_surface("purity", "Real",
                "Fraction of its filter's windowed residual energy that the direction of "
                "'{surface}' explains (1 = exact fit; isolation needs min_purity)", "1", 0.0)
    v.append(InterfaceVariable(
        "input_measure", "Real", "output", "discrete", "exact",
        "Excitation measure the adaptive threshold follows (moving RMS of the inputs and "
        "weighted measurements)", "1", 0.0))
    v.append(InterfaceVariable(
        "isolation_time", "Real", "output", "discrete", "exact",
        f"Time the damaged surface was isolated and the estimator started; {NOT_DETECTED:g} before",
        "s", NOT_DETECTED))
    v.append(InterfaceVariable(
        "fault_detected", "Boolean", "output", "discrete", "exact",
        "True when the filter bank has detected a surface fault", None, False))
    meaning = ", ".join(f"{k} = {s}" for k, s in enumerate(surfaces, 1))
    v.append(InterfaceVariable(
        "isolated_surface", "Integer", "output", "discrete", "exact",
        f"Isolated damaged surface: 0 = none, {meaning}", None, 0, 0, q))
    v.append(InterfaceVariable(
        "detection_time", "Real", "output", "discrete", "exact",
        f"Time at which the fault was detected; {NOT_DETECTED:g} before detection", "s",
        NOT_DETECTED))
    v.append(InterfaceVariable(
        "residual_time", "Real", "output", "discrete", "exact",
        "Time the outputs refer to: the start t_k of the last completed step "
        "(outputs lag one communication step)", "s", 0.0))
    for i, (name, unit) in enumerate(zip(kernel.residual_names, kernel.residual_units), 1):
        v.append(InterfaceVariable(
            f"residual[{i}]", "Real", "output", "discrete", "exact",
            f"Raw residual component '{name}' at residual_time", _unit(unit), 0.0))
    v.append(InterfaceVariable(
        "error_message", "String", "output", "discrete", "exact",
        "Last error the filter reported (empty if none); the same text goes to the FMI "
        "logger when logging is on", None, ""))
    return v


def _load_bundled_package(resources: Path, package: str):
    """Import the runtime package bundled in ``resources/<package>`` by file path.

    The package name is content-derived, so an entry already in ``sys.modules``
    holds identical code (from another instance or FMU of the same build).
    """
    if package in sys.modules:
        return sys.modules[package]
    root = resources / package
    spec = importlib.util.spec_from_file_location(
        package, root / "__init__.py", submodule_search_locations=[str(root)])
    if spec is None or spec.loader is None:
        raise ImportError(f"bundled runtime package not found in {root}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[package] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[package]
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
        info = json.loads((resources / BUILD_INFO_FILE).read_text(encoding="utf-8"))
        package = _load_bundled_package(resources, info["bundle_package"])
        runtime = importlib.import_module(f"{package.__name__}.{info['kernel_module']}")
        spec_text = (resources / SPEC_FILE).read_text(encoding="utf-8")
        self._kernel = runtime.DetectorKernel.from_spec(json.loads(spec_text))
        self._kernel_error = runtime.KernelInputError
        self._build_id = info["build_id"]

        self.modelName = info["model_identifier"]
        self.description = info["description"]
        self.version = info["version"]
        self.default_experiment = DefaultExperiment(start_time=0.0,
                                                    step_size=self._kernel.step_size)

        self.interface = filter_interface(self._kernel)
        self._values: list[Any] = []
        self._types: list[str] = []
        self._param_names: dict[int, str] = {}
        self._fixed_params: set[int] = set()
        for vr, var in enumerate(self.interface):
            start = self._kernel.step_size if var.role == "design_step_size" else var.start
            self._values.append(start)
            self._types.append(var.type)
            if var.role == "parameter":
                self._param_names[vr] = var.name
                if var.variability == "fixed":
                    self._fixed_params.add(vr)
            self.register_variable(_PYFMU_TYPE[var.type](
                var.name, causality=_PYFMU_CAUSALITY[var.causality],
                variability=_PYFMU_VARIABILITY[var.variability],
                initial=_PYFMU_INITIAL[var.initial], description=var.description,
                getter=(lambda vr=vr: self._values[vr]),
                setter=(lambda x, vr=vr: self._set_value(vr, x))), nested=False)

        names = [var.name for var in self.interface]
        self._u_vrs = [vr for vr, var in enumerate(self.interface) if var.role == "u"]
        self._y_vrs = [vr for vr, var in enumerate(self.interface) if var.role == "y"]
        q = len(self._kernel.surface_names)
        self._q = q
        self._vr = {key: names.index(f"{key}[1]") for key in (
            "residual_measure", "threshold", "alarm", "fault_degree", "fault_degree_status",
            "fault_degree_std", "fault_degree_paper", "purity")}
        for key in ("fault_detected", "isolated_surface", "detection_time", "residual_time",
                    "error_message", "input_measure", "isolation_time"):
            self._vr[key] = names.index(key)
        self._vr["residual"] = names.index("residual[1]") if self._kernel.residual_names \
            else len(names)
        self._n_residuals = len(self._kernel.residual_names)
        # u and y as list slices of the values when their references are consecutive
        self._u_slice = _as_slice(self._u_vrs)
        self._y_slice = _as_slice(self._y_vrs)
        # _publish: the Real outputs it fills from one float vector, as (vr, start, stop)
        # of that vector, and where the fault-degree triple (NaN -> NO_ESTIMATE) lies in it
        vr, q, n = self._vr, q, self._n_residuals
        self._real_groups = [(vr["residual_measure"], 0, q), (vr["threshold"], q, 2 * q),
                             (vr["fault_degree"], 2 * q, 3 * q),
                             (vr["fault_degree_std"], 3 * q, 4 * q),
                             (vr["fault_degree_paper"], 4 * q, 5 * q),
                             (vr["purity"], 5 * q, 6 * q), (vr["residual"], 6 * q, 6 * q + n)]
        merged = []  # groups adjacent both in the values and in the vector: one slice each
        for g in sorted(self._real_groups):
            if merged and merged[-1][0] + merged[-1][2] - merged[-1][1] == g[0] \
                    and merged[-1][2] == g[1]:
                merged[-1] = (merged[-1][0], merged[-1][1], g[2])
            else:
                merged.append(g)
        self._real_groups = merged
        # value-reference lists already checked by get_*/set_* (the importer repeats them)
        self._getters: dict = {}
        self._setters: dict = {}

        self._start_time = 0.0
        self._initialized = False
        # Parameters the kernel refused: doStep is refused until they are set to a
        # value the kernel accepts, so a run never continues on a value nobody chose.
        self._rejected: dict[str, str] = {}

    # ----------------------------------------------------------------- reporting

    def _report(self, message: str, status: Fmi2Status = Fmi2Status.error) -> None:
        """Send a message to the importer: FMI logger and ``error_message``."""
        if status >= Fmi2Status.warning:
            self._values[self._vr["error_message"]] = message
        # The FMI logger's message is a printf format: a literal % must be doubled.
        self.log(f"[{self.instance_name}] {message}".replace("%", "%%"), status=status)

    # --------------------------------------------------------------- variables

    def _set_value(self, vr: int, value: Any) -> None:
        var = self.interface[vr]
        if var.role in ("u", "y"):
            self._values[vr] = value
        elif var.role == "parameter":
            self._set_parameter(vr, value)
        else:
            self._report(f"variable {var.name} ({var.causality}) cannot be set; ignored")

    def _set_parameter(self, vr: int, value: Any) -> None:
        name = self._param_names[vr]
        if self._initialized and vr in self._fixed_params:
            self._report(f"parameter {name} is fixed and cannot be changed after "
                         "initialisation; ignored")
            return
        try:
            self._kernel.set_parameter(name, value)
        except self._kernel_error as exc:
            self._rejected[name] = f"parameter {name} = {value!r} rejected: {exc}"
            self._report(self._rejected[name] + "; doStep is refused until it is set "
                         "to a valid value")
            return
        self._rejected.pop(name, None)
        self._values[vr] = value

    def _set_typed(self, vtype: str, vrs, values) -> None:
        key = (vtype, tuple(vrs))
        inputs = self._setters.get(key)
        if inputs is None:
            # only inputs u, y of the right type: a plain store (the common case)
            roles = [self.interface[vr].role if 0 <= vr < len(self._types) else None for vr in key[1]]
            inputs = all(r in ("u", "y") for r in roles) and \
                all(self._types[vr] == vtype for vr in key[1])
            if len(self._setters) < 256:
                self._setters[key] = inputs
        if inputs:
            stored = self._values
            for vr, value in zip(key[1], values):
                stored[vr] = value
            return
        types = self._types
        for vr, value in zip(vrs, values):
            if types[vr] != vtype:
                self._report(f"value reference {vr} ({self.interface[vr].name}) is not "
                             f"of type {vtype}; ignored")
            else:
                self._set_value(vr, value)

    def _get_typed(self, vtype: str, vrs) -> list:
        key = (vtype, tuple(vrs))
        getter = self._getters.get(key)
        if getter is None:
            types = self._types
            for vr in vrs:
                if types[vr] != vtype:
                    raise TypeError(f"Variable with valueReference={vr} is not of type {vtype}!")
            n = len(key[1])
            getter = (operator.itemgetter(*key[1]) if n > 1 else
                      (lambda values, vr=key[1][0]: (values[vr],)) if n else (lambda values: ()))
            if len(self._getters) < 256:
                self._getters[key] = getter
        return list(getter(self._values))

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
        # The kernel counts time from 0; the FMU reports it on the importer's clock.
        self._start_time = float(start_time)
        self._values[self._vr["residual_time"]] = self._start_time

    def exit_initialization_mode(self):
        self._initialized = True

    def do_step(self, current_time: float, step_size: float) -> bool:
        """Run one kernel step; False (``fmi2Discard``) when the kernel refuses it."""
        if self._rejected:
            self._report("doStep refused: " + "; ".join(self._rejected.values()))
            return False
        values = self._values
        su, sy = self._u_slice, self._y_slice
        u = values[su] if su is not None else [values[vr] for vr in self._u_vrs]
        y = values[sy] if sy is not None else [values[vr] for vr in self._y_vrs]
        try:
            out = self._kernel.step(u, y, step_size)
        except self._kernel_error as exc:
            self._report(f"doStep(t = {current_time!r}, h = {step_size!r}) refused: {exc}")
            return False
        self._publish(out)
        a, b = self._vr["residual_measure"], self._vr["threshold"] + self._q
        r = self._vr["residual"]
        checksum = sum(values[a:b]) + sum(values[r:r + self._n_residuals])
        if checksum != checksum:  # NaN somewhere: a numerical failure of the kernel
            self._report(f"doStep(t = {current_time!r}, h = {step_size!r}): the filter "
                         "produced NaN in residual, residual_measure or threshold (numerical "
                         "failure); the outputs show it as NaN")
            return False
        if not math.isclose(values[self._vr["residual_time"]], current_time,
                            rel_tol=1e-9, abs_tol=1e-9):
            self._report(f"doStep at t = {current_time!r} but the filter's clock is at "
                         f"{values[self._vr['residual_time']]!r} (steps skipped or repeated "
                         "without setFMUstate?)", Fmi2Status.warning)
        return True

    def _publish(self, out) -> None:
        """Copy a kernel result into the output variables (NaN rule: module docstring)."""
        values, vr, q, t0 = self._values, self._vr, self._q, self._start_time
        # every per-surface Real and the residuals in one vector, one conversion to floats
        reals = np.concatenate((out.residual_measure, out.threshold, out.fault_degree,
                                out.fault_degree_std, out.fault_degree_paper, out.purity,
                                out.residual), dtype=float)
        degrees = reals[2 * q:5 * q]
        degrees[np.isnan(degrees)] = NO_ESTIMATE
        reals = reals.tolist()
        for a, i, j in self._real_groups:
            values[a:a + j - i] = reals[i:j]
        a = vr["alarm"]
        values[a:a + q] = np.asarray(out.alarm, dtype=bool).tolist()
        a = vr["fault_degree_status"]
        values[a:a + q] = np.asarray(out.fault_degree_status, dtype=int).tolist()
        values[vr["input_measure"]] = float(out.input_measure)
        ti = float(out.isolation_time)
        values[vr["isolation_time"]] = NOT_DETECTED if ti != ti else t0 + ti
        values[vr["fault_detected"]] = bool(out.fault_detected)
        values[vr["isolated_surface"]] = int(out.isolated_surface)
        td = float(out.detection_time)
        values[vr["detection_time"]] = NOT_DETECTED if td != td else t0 + td
        values[vr["residual_time"]] = t0 + float(out.time)

    # --------------------------------------------------------------- FMU state
    # pythonfmu's default hooks save only registered variables; the filter's state
    # lives in the kernel.  The state object handed to the C layer is already the
    # serialised bytes, so serialise/deserialise are the identity.

    def _get_fmu_state(self) -> bytes:
        header = json.dumps({
            "build_id": self._build_id, "values": self._values,
            "start_time": self._start_time, "initialized": self._initialized,
            "rejected": self._rejected}, allow_nan=True).encode("utf-8")
        return STATE_MAGIC + struct.pack("<Q", len(header)) + header + self._kernel.get_state()

    def _set_fmu_state(self, state: bytes) -> None:
        state = bytes(state)
        n = len(STATE_MAGIC)
        if state[:n] != STATE_MAGIC or len(state) < n + 8:
            raise ValueError("not an FMU state of this filter FMU (bad header)")
        (length,) = struct.unpack("<Q", state[n:n + 8])
        header = json.loads(state[n + 8:n + 8 + length].decode("utf-8"))
        if header["build_id"] != self._build_id:
            raise ValueError("FMU state comes from a different filter FMU build "
                             f"({header['build_id']} != {self._build_id})")
        if len(header["values"]) != len(self._values):
            raise ValueError("FMU state has the wrong number of variables")
        self._kernel.set_state(state[n + 8 + length:])
        self._values = header["values"]
        self._start_time = header["start_time"]
        self._initialized = header["initialized"]
        self._rejected = header["rejected"]

    @staticmethod
    def _fmu_state_to_bytes(state: bytes) -> bytes:
        return state

    @staticmethod
    def _fmu_state_from_bytes(state: bytes) -> bytes:
        return bytes(state)
