"""The filter FMU's interface contract: every variable defined once, as data.

Everything that touches the filter FMU's variables reads this module: the pythonfmu
slave registers them from :func:`filter_interface`, the build writes units, bounds and
the documentation table from it, and every master decodes the outputs with
:func:`decode_outputs` into one :class:`FilterOutputs`.  The plant FMU's variables are
defined once in :mod:`fdf_fmu.fmu.interface_plant`.

**One surface numbering.**  Surface ``k`` (1-based) is input ``u[k]`` of the model, in
both FMUs: the plant's ``fault_surface``, the filter's ``isolated_surface`` and every
per-surface output array ``name[k]``.  A surface the filter bank does not monitor keeps
its per-surface outputs at their start values.

**Values that are not numbers** cross the FMI boundary as documented sentinels:
``fault_degree*[k]`` is :data:`NO_ESTIMATE` where there is no estimate and
``detection_time``/``isolation_time`` are :data:`NOT_DETECTED` before the event;
:func:`decode_outputs` maps them back to NaN.

This module is shipped inside the filter FMU (it imports only the standard library and
numpy) so the slave and the masters share one definition.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping, Optional, Sequence

import numpy as np

__all__ = ["InterfaceVariable", "FilterInterface", "FilterOutputs", "SurfaceOrder",
           "filter_interface", "decode_outputs", "output_variable_names", "NO_ESTIMATE",
           "NOT_DETECTED", "SURFACE_OUTPUTS", "SENTINEL_OUTPUTS", "SCALAR_OUTPUTS",
           "LOG_CATEGORIES", "GLUE_LOG_CATEGORIES"]

NO_ESTIMATE = -1.0
"""Value of ``fault_degree[k]``, ``fault_degree_std[k]`` and ``fault_degree_paper[k]``
when there is no estimate (NaN inside the kernel)."""
NOT_DETECTED = -1.0
"""Value of ``detection_time`` and ``isolation_time`` before the event (NaN inside)."""

#: The C FMUs' log categories (the native filter and the plant; ``fmi2_glue.c`` logs every
#: message under the one of its status, fmi2OK messages under ``logEvents``, and always
#: logs fmi2Error messages).
GLUE_LOG_CATEGORIES = {
    "logEvents": "fmi2OK messages (with loggingOn)",
    "logStatusWarning": "fmi2Warning: a warning, such as a u/y pairing skew, or (native "
                        "filter) a doStep whose sample was not used",
    "logStatusDiscard": "fmi2Discard: a doStep refused while a parameter value is refused "
                        "(the pythonfmu filter: every doStep whose sample was not used), "
                        "or a status this FMU does not provide",
    "logStatusError": "fmi2Error: a refused call (always logged)",
}
#: The pythonfmu filter FMU's: the same, and pythonfmu's own fatal category.
LOG_CATEGORIES = {
    **GLUE_LOG_CATEGORIES,
    "logStatusError": "fmi2Error: a refused call (the pythonfmu FMU returns fmi2OK, see "
                      "its documentation)",
    "logStatusFatal": "fmi2Fatal: an exception of the pythonfmu runtime",
}


@dataclass(frozen=True)
class InterfaceVariable:
    """One FMI scalar variable, as declared and documented.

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
        What the slave does with it: ``'u'``, ``'y'``, ``'parameter'``,
        ``'design_step_size'`` or ``'output'``.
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


# ------------------------------------------------------------------ the outputs

#: Per-surface outputs ``name[1..m_u]`` in value-reference order: (name, type, start,
#: unit, description with ``{surface}``).
SURFACE_OUTPUTS = (
    # the measure is a coordinate along a unit direction in output space, whose outputs
    # may carry different units (rad, rad/s): no single unit applies, so "1"
    ("residual_measure", "Real", 0.0, "1",
     "Residual measure (moving RMS of the residual coordinate along the unit output "
     "direction of '{surface}', in the outputs' mixed units) at residual_time"),
    ("threshold", "Real", 0.0, "1",
     "Adaptive (input-dependent) threshold for '{surface}' at residual_time, same units "
     "as residual_measure"),
    ("alarm", "Boolean", False, None,
     "True when residual_measure exceeds threshold for '{surface}' for persistence_time"),
    ("fault_degree", "Real", NO_ESTIMATE, "1",
     "Estimated damage degree Z of '{surface}' while the diagnosis names it damaged (0 "
     f"intact, 1 surface lost); {NO_ESTIMATE:g} otherwise (see fault_degree_status)"),
    ("fault_degree_status", "Integer", 0, None,
     "Damage estimate status of '{surface}': 0 not estimating, 1 estimating (not enough "
     "data yet, or the damage not yet 2 standard errors above 0), 2 valid, 3 estimate "
     "outside [0, 1]"),
    ("fault_degree_std", "Real", NO_ESTIMATE, "1",
     "Standard error of fault_degree for '{surface}' from the known noise model; "
     f"{NO_ESTIMATE:g} when there is no estimate"),
    ("fault_degree_paper", "Real", NO_ESTIMATE, "1",
     "Damage degree of '{surface}' by the seed paper's eq. 20 after the seed's own "
     "isolation (kept for comparison; it ignores the free response); "
     f"{NO_ESTIMATE:g} when undefined"),
    ("purity", "Real", 0.0, "1",
     "Fraction of its filter's windowed residual energy that the direction of "
     "'{surface}' explains (1 = exact fit; a diagnostic of the seed's isolation)"),
    ("damaged", "Boolean", False, None,
     "True while the diagnosis names '{surface}' damaged (diagnosis 1 or 2)"),
    ("candidate", "Boolean", False, None,
     "True while '{surface}' is among the surfaces an ambiguous diagnosis (3) cannot "
     "tell apart"),
    ("detectable_degree", "Real", NO_ESTIMATE, "1",
     "Smallest damage degree of '{surface}' that the data of the diagnosis windows "
     "would reveal: the degree whose noise-free evidence in the best window reaches the "
     "diagnosis threshold (smaller damage is seldom named); a nominal diagnosis says "
     "nothing of smaller damage; "
     f"{NO_ESTIMATE:g} while no evaluated window has moved the surface"),
)

#: ``diagnosis`` values.
DIAGNOSIS_MEANING = ("nominal", "single fault", "double fault", "ambiguous",
                     "model mismatch")

#: Outputs whose sentinel is mapped to NaN by :func:`decode_outputs`.
SENTINEL_OUTPUTS = {"fault_degree": NO_ESTIMATE, "fault_degree_std": NO_ESTIMATE,
                    "fault_degree_paper": NO_ESTIMATE, "detectable_degree": NO_ESTIMATE,
                    "detection_time": NOT_DETECTED,
                    "isolation_time": NOT_DETECTED}

#: Scalar outputs recorded by the masters (``error_message`` is not recorded).
SCALAR_OUTPUTS = ("input_measure", "isolation_time", "fault_detected", "isolated_surface",
                  "detection_time", "residual_time", "rejected_samples", "diagnosis")


def _unit(unit: str) -> str:
    # FMI units are names; an empty unit means "dimensionless", declared as "1".
    return unit if unit else "1"


def _finite_or_none(x):
    return float(x) if x is not None and np.isfinite(x) else None


def _signals(names, units, signals):
    """(name, unit, min, max) of the model's inputs or outputs."""
    out = []
    for k, (name, unit) in enumerate(zip(names, units)):
        s = signals[k] if signals is not None else None
        out.append((name, unit, _finite_or_none(getattr(s, "min", None)),
                    _finite_or_none(getattr(s, "max", None))))
    return out


def _input_variables(kernel) -> list[InterfaceVariable]:
    model = getattr(kernel, "model", None)
    v = []
    for i, (name, unit, lo, hi) in enumerate(_signals(
            kernel.input_names, kernel.input_units, getattr(model, "inputs", None)), 1):
        v.append(InterfaceVariable(
            f"u[{i}]", "Real", "input", "continuous", None,
            f"Surface {i} '{name}': command or measured position, held constant over the "
            "communication step; a value outside [min, max] is refused as invalid input",
            _unit(unit), 0.0, lo, hi, role="u"))
    for j, (name, unit, lo, hi) in enumerate(_signals(
            kernel.output_names, kernel.output_units, getattr(model, "outputs", None)), 1):
        v.append(InterfaceVariable(
            f"y[{j}]", "Real", "input", "continuous", None,
            f"Measurement '{name}' at the start of the communication step; a value outside "
            "[min, max] is refused as invalid input", _unit(unit), 0.0, lo, hi, role="y"))
    return v


def _parameter_variables(kernel) -> list[InterfaceVariable]:
    v = []
    for p in kernel.parameter_info:
        tunable = p.get("tunable", True)
        ptype = p["type"]
        start = {"Boolean": bool, "Integer": int}.get(ptype, float)(p["value"])
        bounded = ptype != "Boolean"
        v.append(InterfaceVariable(
            p["name"], ptype, "parameter", "tunable" if tunable else "fixed", "exact",
            p["description"], _unit(p.get("unit", "")) if ptype == "Real" else None, start,
            p.get("min") if bounded else None, p.get("max") if bounded else None,
            role="parameter"))
    v.append(InterfaceVariable(
        "design_step_size", "Real", "calculatedParameter", "fixed", "calculated",
        "Communication step the filter was discretised for; other step sizes are "
        "re-discretised exactly (zero-order hold) on first use", "s", None,
        role="design_step_size"))
    return v


def _output_variables(kernel, surfaces: Sequence[str], monitored: set) -> list[InterfaceVariable]:
    v = []
    for prefix, vtype, start, unit, description in SURFACE_OUTPUTS:
        for k, s in enumerate(surfaces, 1):
            text = description.format(surface=s)
            if s not in monitored:
                text = f"Surface '{s}' is not monitored by this filter bank: always {start!r}"
            v.append(InterfaceVariable(f"{prefix}[{k}]", vtype, "output", "discrete", "exact",
                                       text, unit, start))
    meaning = ", ".join(f"{k} = {s}" for k, s in enumerate(surfaces, 1))
    scalars = [
        ("input_measure", "Real", "1", 0.0, "Excitation measure the adaptive threshold "
         "follows (moving RMS of the inputs and weighted measurements)"),
        ("isolation_time", "Real", "s", NOT_DETECTED, "Time the standing single-fault "
         f"diagnosis was adopted; {NOT_DETECTED:g} while diagnosis is not 1"),
        ("fault_detected", "Boolean", None, False,
         "True once the diagnosis has named a fault (diagnosis 1, 2 or 3; latched)"),
        ("isolated_surface", "Integer", None, 0, "The damaged surface while diagnosis is 1 "
         "(single fault), numbered as the inputs u[k] (and the plant's fault_surface): "
         f"0 = none, {meaning}"),
        ("detection_time", "Real", "s", NOT_DETECTED, "Time at which a fault was first "
         f"named; {NOT_DETECTED:g} before"),
        ("diagnosis", "Integer", None, 0, "Hypothesis-tested diagnosis: " + ", ".join(
            f"{k} {m}" for k, m in enumerate(DIAGNOSIS_MEANING))),
        ("residual_time", "Real", "s", 0.0, "Time the outputs refer to: the start t_k of "
         "the last completed step (outputs lag one communication step)"),
    ]
    for name, vtype, unit, start, text in scalars:
        bounds = {"isolated_surface": (0, len(surfaces)),
                  "diagnosis": (0, len(DIAGNOSIS_MEANING) - 1)}.get(name, (None, None))
        v.append(InterfaceVariable(name, vtype, "output", "discrete", "exact", text, unit,
                                   start, *bounds))
    for i, (name, unit) in enumerate(zip(kernel.residual_names, kernel.residual_units), 1):
        v.append(InterfaceVariable(
            f"residual[{i}]", "Real", "output", "discrete", "exact",
            f"Raw residual component '{name}' at residual_time", _unit(unit), 0.0))
    v.append(InterfaceVariable(
        "error_message", "String", "output", "discrete", "exact",
        "Last error the filter reported (empty if none); the same text goes to the FMI "
        "logger", None, ""))
    v.append(InterfaceVariable(
        "rejected_samples", "Integer", "output", "discrete", "exact",
        "Number of doStep calls refused so far (invalid input, numerical failure, wrong "
        "call): such a sample is not used (the filter predicts over the step without it, "
        "or, when it cannot, stays where it was)", None, 0, 0, None))
    v.append(InterfaceVariable(
        "outputs_current", "Boolean", "output", "discrete", "exact",
        "True when the outputs were computed from the last doStep's sample; false before "
        "the first step, while a refused sample holds them and in the error state (a held "
        "diagnosis is not a current one)", None, False))
    return v


# --------------------------------------------------------------- numbering

class SurfaceOrder:
    """Maps the kernel's surfaces (bank order) to the contract's numbering (model inputs).

    Parameters
    ----------
    bank_surfaces : sequence of str
        The surfaces the kernel monitors, in its (bank) order.
    input_names : sequence of str
        The model's inputs: surface ``k`` is ``input_names[k - 1]``.
    """

    def __init__(self, bank_surfaces: Sequence[str], input_names: Sequence[str]):
        self.bank_surfaces = tuple(bank_surfaces)
        self.surfaces = tuple(input_names)
        q = len(self.bank_surfaces)
        # column of the kernel's arrays for each surface, q (a fill column) if unmonitored
        self.columns = np.array([self.bank_surfaces.index(s) if s in self.bank_surfaces
                                 else q for s in self.surfaces], dtype=np.intp)
        self.complete = bool(q == len(self.surfaces) and np.all(self.columns < q))
        # isolated_surface: kernel code (0 none, 1..q bank) -> contract code (0, 1..m_u)
        self.codes = np.array([0] + [self.surfaces.index(s) + 1 for s in self.bank_surfaces])

    def take(self, a, fill):
        """``a`` (..., q) in bank order -> (..., m_u) in input order, ``fill`` where a
        surface is not monitored."""
        a = np.asarray(a)
        if not self.complete:
            pad = np.full(a.shape[:-1] + (1,), fill, dtype=np.result_type(a, type(fill)))
            a = np.concatenate((a, pad), axis=-1)
        return a.take(self.columns, axis=-1)

    def surface_code(self, isolated):
        """Kernel ``isolated_surface`` (bank numbering) -> input numbering."""
        return self.codes[np.asarray(isolated, dtype=np.intp)]


# --------------------------------------------------------------- the contract

@dataclass(frozen=True, eq=False)
class FilterInterface:
    """The filter FMU's variables in value-reference order (value reference = position).

    Attributes
    ----------
    variables : tuple of InterfaceVariable
    order : SurfaceOrder
        The surface numbering of the per-surface outputs.
    """

    variables: tuple
    order: SurfaceOrder

    @property
    def surfaces(self) -> tuple:
        return self.order.surfaces

    def vr(self, name: str) -> int:
        """Value reference of variable ``name`` (KeyError names it if unknown)."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"the filter FMU has no variable {name!r}") from None

    def vrs(self, prefix: str) -> list[int]:
        """Value references of ``prefix[1]``, ``prefix[2]``, ... (consecutive)."""
        out, k = [], 1
        while f"{prefix}[{k}]" in self._index:
            out.append(self._index[f"{prefix}[{k}]"])
            k += 1
        return out

    @property
    def _index(self) -> dict:
        idx = self.__dict__.get("_by_name")
        if idx is None:
            idx = {v.name: vr for vr, v in enumerate(self.variables)}
            object.__setattr__(self, "_by_name", idx)
        return idx


def filter_interface(kernel) -> FilterInterface:
    """The filter FMU's variables for a kernel, in value-reference order.

    Each group of per-surface outputs (``residual_measure[1..m_u]``, ...) occupies
    consecutive value references, so the slave publishes a kernel result with slice
    assignments.

    Parameters
    ----------
    kernel : DetectorKernel
        The runtime kernel (or an object with its protocol: ``input_names``,
        ``input_units``, ``output_names``, ``output_units``, ``surface_names``,
        ``residual_names``, ``residual_units``, ``parameter_info``, optionally ``model``
        for the signals' plausible ranges).

    Returns
    -------
    FilterInterface
    """
    order = SurfaceOrder(kernel.surface_names, kernel.input_names)
    variables = (_input_variables(kernel) + _parameter_variables(kernel)
                 + _output_variables(kernel, order.surfaces, set(kernel.surface_names)))
    return FilterInterface(tuple(variables), order)


def output_variable_names(n_surfaces: int, n_residuals: int) -> list[str]:
    """Names of the outputs a master records, for ``n_surfaces`` model inputs and
    ``n_residuals`` raw residual components (the contract's layout)."""
    names = [f"{p}[{k}]" for p, *_ in SURFACE_OUTPUTS for k in range(1, n_surfaces + 1)]
    return names + list(SCALAR_OUTPUTS) + [f"residual[{i}]" for i in range(1, n_residuals + 1)]


# --------------------------------------------------------------- decoding

@dataclass(frozen=True, eq=False)
class FilterOutputs:
    """The filter's outputs over a flight, decoded (sentinels -> NaN, typed arrays).

    The attribute names are the kernel's :class:`~fdf_fmu.runtime.StepOutput` names, so
    a flight summary reads either.  Arrays have time on axis 0; per-surface arrays are
    (N, m_u) in the contract's numbering.
    """

    time: np.ndarray
    residual: np.ndarray
    residual_measure: np.ndarray
    threshold: np.ndarray
    alarm: np.ndarray
    purity: np.ndarray
    input_measure: np.ndarray
    fault_detected: np.ndarray
    detection_time: np.ndarray
    isolated_surface: np.ndarray
    isolation_time: np.ndarray
    fault_degree: np.ndarray
    fault_degree_std: np.ndarray
    fault_degree_status: np.ndarray
    fault_degree_paper: np.ndarray
    damaged: np.ndarray
    candidate: np.ndarray
    diagnosis: np.ndarray
    rejected_samples: np.ndarray
    detectable_degree: np.ndarray

    def step(self, k: int) -> "FilterOutputs":
        """Step ``k`` with a leading batch axis of one (what a flight summary reads)."""
        return FilterOutputs(**{f.name: getattr(self, f.name)[k:k + 1] for f in fields(self)})

    def signals(self) -> dict:
        """The recorded signals of a :class:`~fdf_fmu.flight.FlightResult`."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "time"}


_TYPES = {"alarm": bool, "fault_detected": bool, "isolated_surface": int,
          "fault_degree_status": int, "rejected_samples": int, "damaged": bool,
          "candidate": bool, "diagnosis": int}


def decode_outputs(values: Mapping[str, Any]) -> FilterOutputs:
    """Decode the filter FMU's outputs, read by any master, into :class:`FilterOutputs`.

    Parameters
    ----------
    values : mapping of str to array-like
        Output name (``residual_measure[2]``, ``isolated_surface``, ...) to its value
        at every recorded step, shape (N,).  Every output of
        :func:`output_variable_names` must be present.

    Returns
    -------
    FilterOutputs
        :data:`NO_ESTIMATE` and :data:`NOT_DETECTED` mapped to NaN.

    Raises
    ------
    KeyError
        An output is missing (the message names it).
    """
    def column(name):
        try:
            return np.asarray(values[name])
        except KeyError:
            raise KeyError(f"filter output {name!r} missing from the recorded values") from None

    def group(prefix):
        cols, k = [], 1
        while f"{prefix}[{k}]" in values:
            cols.append(column(f"{prefix}[{k}]"))
            k += 1
        if not cols:
            raise KeyError(f"filter output {prefix}[1] missing from the recorded values")
        return np.stack(cols, axis=-1)

    out = {}
    for prefix, *_ in SURFACE_OUTPUTS:
        out[prefix] = group(prefix)
    out["residual"] = group("residual")
    for name in SCALAR_OUTPUTS:
        out[name] = column(name)
    for name, sentinel in SENTINEL_OUTPUTS.items():
        a = out[name].astype(float)
        out[name] = np.where(a == sentinel, np.nan, a)
    for name, typ in _TYPES.items():
        out[name] = out[name].astype(typ)
    for name in ("residual", "residual_measure", "threshold", "purity", "input_measure"):
        out[name] = out[name].astype(float)
    out["time"] = out.pop("residual_time").astype(float)
    return FilterOutputs(**out)
