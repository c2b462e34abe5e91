"""The plant FMU's interface, defined once as data.

Every variable of the plant FMU (``fdf_fmu.fmu.plant``) is one frozen
:class:`PlantVariable` record.  The generator writes ``modelDescription.xml``, the
documentation table, the value-reference blocks of the generated C header and
:func:`fdf_fmu.fmu.plant.value_references` from these records, and a co-simulation
master takes the start values of a flight from :func:`plant_parameter_values`, so no
name, value reference or numbering is written twice.

The surface numbering is the project's one numbering: ``fault_surface = i`` damages
the model's input ``i`` (1-based), which is the FMU input ``u[i]``; 0 means no fault.

Variables, in value-reference order (Real value references first, contiguous; the one
Integer after them):

==========================  ==========================================  =================
name                        meaning                                     causality
==========================  ==========================================  =================
``u[1..m_u]``               inputs (surface deflections), min/max       input
``y[1..m_y]``               outputs ``C x + D u``, min/max              output
``x[1..n]``                 states                                      local
``der(x[1..n])``            state derivatives                           local
``x0[1..n]``                initial state (start 0)                     parameter, fixed
``fault_degree``            damage degree ``Z`` in [0, 1]               parameter, tunable
``fault_onset_time``        onset of the damage, s                      parameter, tunable
``A[i,j]``, ``B[i,j]``      plant matrices, row-major                   parameter, fixed
``sensor_bias[1..m_y]``     constant added to each output               parameter, fixed
``fault2_degree``           damage degree of a second surface           parameter, tunable
``fault2_onset_time``       its onset, s                                parameter, tunable
``fault_surface`` (Integer) 0 = no fault, ``i`` = input ``u[i]`` damaged  parameter, tunable
``fault2_surface`` (Int.)   the second damaged surface (0 = none)       parameter, tunable
``measurement_delay_steps   per output, its delay in communication      parameter, fixed
[1..m_y]`` (Integer)        steps (co-simulation only; at most
                            :data:`MAX_DELAY_STEPS`)
==========================  ==========================================  =================

The measured output is ``y_j(t_k) = (C x + D u)_j`` of the communication point
``t_{k - s_j}`` (``s_j = measurement_delay_steps[j]``; 0 before the first point: the
plant at rest) plus ``sensor_bias[j]``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import PlantFMUBuildError, ScenarioError
from ..model import MAX_MODEL_ENTRY, LinearModel, Signal
from .packaging import ratio_unit, xml_text

__all__ = ["PlantVariable", "plant_variables", "plant_layout", "plant_parameter_values",
           "SURFACE_NUMBERING", "STATE_BOUND", "MAX_DELAY_STEPS", "check_plant_delays"]

#: Largest ``measurement_delay_steps[j]`` of the plant FMU (its ring buffer's length).
MAX_DELAY_STEPS = 100

#: How ``fault_surface`` numbers the surfaces; written into both modelDescriptions.
SURFACE_NUMBERING = "0 = no fault, i = input u[i] (the i-th input of the model)"

#: A state whose magnitude exceeds this bound (or is not finite) is diverging: the plant
#: FMU returns fmi2Error instead of a value.  Far above any physical value in any unit,
#: yet the square of a state, and a sum of a few hundred such squares, still fits in a
#: double, so norms of the state stay finite below it.
STATE_BOUND = 1e150

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")

#: ``min``/``max`` of every ``A[i,j]``, ``B[i,j]``: the limit of a model file's entries
#: (:data:`~fdf_fmu.model.MAX_MODEL_ENTRY`), which the plant FMU enforces on fmi2SetReal.
#: Far beyond any aircraft's coefficient (fast actuator poles are ~1e4 1/s), and with it
#: ``A x`` stays finite for every state within :data:`STATE_BOUND`.
_ENTRY_RANGE = {"minimum": -MAX_MODEL_ENTRY, "maximum": MAX_MODEL_ENTRY}


@dataclass(frozen=True)
class PlantVariable:
    """One FMI 2.0 scalar variable of the plant FMU.

    Attributes
    ----------
    name : str
        Structured FMI name, e.g. ``u[1]``, ``der(x[2])``, ``A[1,3]``.
    value_reference : int
    type : str
        ``'Real'`` or ``'Integer'``.
    causality, variability : str
        FMI 2.0 attribute values.
    initial : str or None
        FMI 2.0 ``initial`` attribute, None to leave it to the default.
    unit : str or None
        Unit of a Real (``'1'`` for dimensionless); None for the Integer.
    description : str
        One line, checked to be writable into XML (escaping is the writer's job).
    start : float or int or None
        Start value, None for calculated variables.
    min, max : float or int or None
        Bounds declared in modelDescription.xml, None if unbounded.
    group : str
        The block of the layout: ``'u'``, ``'y'``, ``'x'``, ``'der_x'``, ``'x0'``,
        ``'fault_degree'``, ``'fault_onset_time'``, ``'A'``, ``'B'``, ``'fault_surface'``.
    index : tuple of int
        0-based position inside the group: ``(k,)`` for vectors, ``(i, j)`` for the
        matrices, ``()`` for scalars.
    signal : str or None
        Name of the model signal (state, input or output) the variable belongs to.
    """

    name: str
    value_reference: int
    type: str
    causality: str
    variability: str
    initial: str | None
    unit: str | None
    description: str
    start: float | int | None
    min: float | int | None
    max: float | int | None
    group: str
    index: tuple = ()
    signal: str | None = None


def _bound(v: float) -> float | None:
    # An infinite bound is no bound: FMI 2.0 has no syntax for it, so leave it out.
    return float(v) if math.isfinite(v) else None


def _input_start(s: Signal) -> float:
    # The inputs start at 0 (no deflection) unless the declared range excludes 0.
    return float(min(max(0.0, s.min), s.max))


def _records(nx: int, nu: int, ny: int, states: Sequence[Signal], inputs: Sequence[Signal],
             outputs: Sequence[Signal], A: np.ndarray, B: np.ndarray,
             starts=None) -> tuple[PlantVariable, ...]:
    out: list[PlantVariable] = []
    starts = starts or {}
    surface, degree, onset = (starts.get(k, 0) for k in ("fault_surface", "fault_degree",
                                                          "fault_onset_time"))

    def add(name, group, index, description, unit, causality, variability, *, initial=None,
            start=None, minimum=None, maximum=None, signal=None, type_="Real"):
        out.append(PlantVariable(name, len(out), type_, causality, variability, initial, unit,
                                 description, start, minimum, maximum, group, index, signal))

    def label(s: Signal) -> str:
        return f"{s.name}: {s.description}".rstrip(": ")

    for k, s in enumerate(inputs):
        add(f"u[{k + 1}]", "u", (k,), label(s), s.unit, "input", "continuous",
            start=_input_start(s), minimum=_bound(s.min), maximum=_bound(s.max), signal=s.name)
    for k, s in enumerate(outputs):
        add(f"y[{k + 1}]", "y", (k,), label(s), s.unit, "output", "continuous",
            initial="calculated", minimum=_bound(s.min), maximum=_bound(s.max), signal=s.name)
    for k, s in enumerate(states):
        add(f"x[{k + 1}]", "x", (k,), label(s), s.unit, "local", "continuous",
            initial="calculated", signal=s.name)
    for k, s in enumerate(states):
        add(f"der(x[{k + 1}])", "der_x", (k,), f"time derivative of {s.name}",
            ratio_unit(s.unit, "1"), "local", "continuous", initial="calculated",
            signal=s.name)
    for k, s in enumerate(states):
        add(f"x0[{k + 1}]", "x0", (k,), f"initial value of {s.name}", s.unit, "parameter",
            "fixed", initial="exact", start=0.0, signal=s.name)
    add("fault_degree", "fault_degree", (), "damage degree Z of the faulty surface: its column "
        "of B becomes (1 - Z) times the intact one (0 = intact, 1 = surface gone)", "1",
        "parameter", "tunable", initial="exact", start=degree, minimum=0.0, maximum=1.0)
    add("fault_onset_time", "fault_onset_time", (), "time from which the damage acts", "s",
        "parameter", "tunable", initial="exact", start=onset)
    for i in range(nx):
        for j in range(nx):
            add(f"A[{i + 1},{j + 1}]", "A", (i, j),
                f"plant matrix A: effect of {states[j].name} on der({states[i].name})",
                ratio_unit(states[i].unit, states[j].unit), "parameter", "fixed",
                initial="exact", start=float(A[i, j]), **_ENTRY_RANGE)
    for i in range(nx):
        for j in range(nu):
            add(f"B[{i + 1},{j + 1}]", "B", (i, j),
                f"plant matrix B: effect of {inputs[j].name} on der({states[i].name})",
                ratio_unit(states[i].unit, inputs[j].unit), "parameter", "fixed",
                initial="exact", start=float(B[i, j]), **_ENTRY_RANGE)
    for k, s in enumerate(outputs):
        add(f"sensor_bias[{k + 1}]", "sensor_bias", (k,), f"constant bias added to the "
            f"measured {s.name}", s.unit, "parameter", "fixed", initial="exact", start=0.0,
            signal=s.name)
    add("fault2_degree", "fault2_degree", (), "damage degree Z of the second faulty surface "
        "(fault2_surface), as fault_degree", "1", "parameter", "tunable", initial="exact",
        start=float(starts.get("fault2_degree", 0.0)), minimum=0.0, maximum=1.0)
    add("fault2_onset_time", "fault2_onset_time", (), "time from which the second damage acts",
        "s", "parameter", "tunable", initial="exact",
        start=float(starts.get("fault2_onset_time", 0.0)))
    names = ", ".join(f"{k + 1} = {s.name}" for k, s in enumerate(inputs))
    add("fault_surface", "fault_surface", (), f"damaged surface: {SURFACE_NUMBERING}: {names}",
        None, "parameter", "tunable", initial="exact", start=surface, minimum=0, maximum=nu,
        type_="Integer")
    add("fault2_surface", "fault2_surface", (), "a second damaged surface (double fault), "
        "not fault_surface: same numbering", None, "parameter", "tunable", initial="exact",
        start=int(starts.get("fault2_surface", 0)), minimum=0, maximum=nu, type_="Integer")
    for k, s in enumerate(outputs):
        add(f"measurement_delay_steps[{k + 1}]", "measurement_delay_steps", (k,),
            f"delay of the measured {s.name} in communication steps (co-simulation)", None,
            "parameter", "fixed", initial="exact",
            start=int(starts.get(f"measurement_delay_steps[{k + 1}]", 0)), minimum=0,
            maximum=MAX_DELAY_STEPS, signal=s.name, type_="Integer")
    return tuple(out)


def _checked_signals(seq: Sequence[Signal], field: str) -> tuple[Signal, ...]:
    out = []
    for k, s in enumerate(seq):
        where = f"{field}[{k}]"
        if not isinstance(s.name, str) or not _IDENTIFIER.fullmatch(s.name):
            # Names reach the generated C (as string literals in log messages) and every
            # description: only identifiers, as model files require.
            raise PlantFMUBuildError(f"{where}.name = {s.name!r} is not an identifier "
                                     "(letters, digits, underscore, not starting with a digit)")
        unit = xml_text(s.unit, f"{where}.unit ({s.name})", fold_whitespace=False,
                        error=PlantFMUBuildError)
        if not unit.strip():
            raise PlantFMUBuildError(f"{where}.unit ({s.name}) is empty")
        desc = xml_text(s.description, f"{where}.description ({s.name})",
                        error=PlantFMUBuildError)
        for key in ("min", "max"):
            v = getattr(s, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise PlantFMUBuildError(f"{where}.{key} ({s.name}) = {v!r} is not a number")
        if not s.min < s.max:
            raise PlantFMUBuildError(f"{where} ({s.name}): min = {s.min!r} is not below "
                                     f"max = {s.max!r}")
        out.append(Signal(s.name, desc, unit, float(s.min), float(s.max)))
    return tuple(out)


def _check_matrix_entries(model: LinearModel):
    """A and B within their declared range (a LinearModel built directly is not checked
    as a model file is): the FMU would refuse its own start values."""
    for name, M in (("A", model.A), ("B", model.B)):
        bad = np.argwhere(~(np.abs(np.asarray(M, float)) <= MAX_MODEL_ENTRY))
        if bad.size:
            i, j = bad[0]
            raise PlantFMUBuildError(f"{name}[{i + 1},{j + 1}] = {float(M[i, j])!r} is not a "
                                     f"finite number within +-{MAX_MODEL_ENTRY:g} "
                                     "(MAX_MODEL_ENTRY), the range of the plant FMU's matrix "
                                     "entries")


def plant_variables(model: LinearModel, fault_start=None) -> tuple[PlantVariable, ...]:
    """The plant FMU's variables for a model, in value-reference order.

    Parameters
    ----------
    model : LinearModel
    fault_start : dict, optional
        Start values of ``fault_surface``, ``fault_degree``, ``fault_onset_time`` and
        optionally ``fault2_surface``, ``fault2_degree``, ``fault2_onset_time`` and
        ``measurement_delay_steps[j]`` (as :func:`plant_parameter_values` gives them;
        default: no fault, no delay), for an FMU that flies one scenario without a master
        setting parameters (the SSP's plant).

    Returns
    -------
    tuple of PlantVariable
        ``record.value_reference`` equals its position.

    Raises
    ------
    PlantFMUBuildError
        A signal name is not an identifier, a unit or description holds a character
        that XML 1.0 cannot hold (descriptions: line breaks and tabs become spaces;
        units: refused), a range is not ``min < max``, or an entry of ``A`` or ``B``
        is not finite or beyond :data:`~fdf_fmu.model.MAX_MODEL_ENTRY`.  The message
        names the signal or the entry and the value.
    """
    _check_matrix_entries(model)
    states = _checked_signals(model.states, "states")
    inputs = _checked_signals(model.inputs, "inputs")
    outputs = _checked_signals(model.outputs, "outputs")
    starts = {}
    if fault_start:
        f = dict(fault_start)
        second = (f["fault2_surface"], f.get("fault2_degree", 0.0),
                  f.get("fault2_onset_time", 0.0)) if f.get("fault2_surface") else None
        keys = [f"measurement_delay_steps[{j + 1}]" for j in range(model.n_outputs)]
        delays = [f.get(k, 0) for k in keys] if any(k in f for k in keys) else None
        starts = plant_parameter_values(model, model, f.get("fault_surface", 0),
                                        f.get("fault_degree", 0.0),
                                        f.get("fault_onset_time", 0.0), second_fault=second,
                                        measurement_delay_steps=delays)
    return _records(model.n_states, model.n_inputs, model.n_outputs, states, inputs, outputs,
                    model.A, model.B, starts)


def plant_layout(n_states: int, n_inputs: int, n_outputs: int) -> tuple[PlantVariable, ...]:
    """The variables of a plant of these dimensions with generic signal names.

    Names, value references, types, causalities and groups are those of
    :func:`plant_variables` for any model of these dimensions (only text, units, start
    values and bounds differ): use it when only the layout matters.
    """
    if min(n_states, n_inputs, n_outputs) < 1:
        raise PlantFMUBuildError(f"a plant needs at least one state, input and output, got "
                                 f"{n_states}, {n_inputs}, {n_outputs}")
    sig = lambda p, n: [Signal(f"{p}{k + 1}", "", "1") for k in range(n)]
    return _records(n_states, n_inputs, n_outputs, sig("x", n_states), sig("u", n_inputs),
                    sig("y", n_outputs), np.zeros((n_states, n_states)),
                    np.zeros((n_states, n_inputs)))


def plant_parameter_values(nominal: LinearModel, plant: LinearModel, fault_surface: int,
                           fault_degree: float, fault_onset: float, *, second_fault=None,
                           measurement_delay_steps=None,
                           sensor_bias=None) -> dict[str, float | int]:
    """The start values a master sets on the plant FMU for one flight.

    Parameters
    ----------
    nominal : LinearModel
        The model the plant FMU was built from (its ``A``, ``B`` are the FMU's
        start values).
    plant : LinearModel
        The plant to fly (e.g. a perturbed copy of ``nominal``), same dimensions.
    fault_surface : int
        1-based index of the damaged input in the model's inputs (the FMU input
        ``u[fault_surface]``); 0 = no fault.  The project's one surface numbering:
        with a surface name, pass ``model.input_index(name) + 1``.
    fault_degree : float
        Damage degree Z in [0, 1].
    fault_onset : float
        Time from which the damage acts, s (finite).
    second_fault : tuple, optional
        ``(surface, degree, onset)`` of a second damaged surface (1-based index, not
        ``fault_surface``): sets ``fault2_surface``, ``fault2_degree``,
        ``fault2_onset_time``.
    measurement_delay_steps : sequence of int, optional
        Per output, ``measurement_delay_steps[j]`` (0..:data:`MAX_DELAY_STEPS`).
    sensor_bias : sequence of float, optional
        Per output, ``sensor_bias[j]`` (output's unit).

    Returns
    -------
    dict of str to float or int
        ``"fault_surface"`` (int), ``"fault_degree"``, ``"fault_onset_time"`` and every
        ``"A[i,j]"`` / ``"B[i,j]"`` (1-based) whose value in ``plant`` differs from
        ``nominal``.  With no fault (``fault_surface == 0`` or ``fault_degree == 0``)
        all three fault values are 0, as the masters set them.

    Raises
    ------
    ScenarioError
        ``fault_surface`` is not an integer in ``0..m_u``, ``fault_degree`` is not in
        [0, 1], ``fault_onset`` is not finite, or the plant's dimensions or matrices
        differ in shape from the nominal model's.
    """
    nu = nominal.n_inputs
    if isinstance(fault_surface, bool) or not isinstance(fault_surface, (int, np.integer)) \
            or not 0 <= int(fault_surface) <= nu:
        raise ScenarioError(f"fault_surface = {fault_surface!r} must be an integer in 0..{nu} "
                            f"({SURFACE_NUMBERING}; inputs of {nominal.name!r}: "
                            f"{', '.join(f'{k + 1} = {n}' for k, n in enumerate(nominal.input_names))})")
    try:
        degree, onset = float(fault_degree), float(fault_onset)
    except (TypeError, ValueError):
        raise ScenarioError(f"fault_degree = {fault_degree!r} and fault_onset = "
                            f"{fault_onset!r} must be numbers") from None
    if not 0.0 <= degree <= 1.0:
        raise ScenarioError(f"fault_degree = {fault_degree!r} must be in [0, 1] "
                            "(0 = intact, 1 = surface gone)")
    if not math.isfinite(onset):
        raise ScenarioError(f"fault_onset = {fault_onset!r} must be a finite time in s")
    if plant.A.shape != nominal.A.shape or plant.B.shape != nominal.B.shape:
        raise ScenarioError(f"the plant's A {plant.A.shape} and B {plant.B.shape} differ in "
                            f"shape from the nominal model's {nominal.A.shape}, "
                            f"{nominal.B.shape}")
    faulty = int(fault_surface) > 0 and degree > 0.0
    values: dict[str, float | int] = {
        "fault_surface": int(fault_surface) if faulty else 0,
        "fault_degree": degree if faulty else 0.0,
        "fault_onset_time": onset if faulty else 0.0,
    }
    for label, P, N in (("A", plant.A, nominal.A), ("B", plant.B, nominal.B)):
        # Exact comparison on purpose: any difference is a different plant.
        for i, j in zip(*np.nonzero(np.asarray(P) != np.asarray(N))):
            values[f"{label}[{i + 1},{j + 1}]"] = float(P[i, j])
    values.update(_effect_values(nominal, values, second_fault, measurement_delay_steps,
                                 sensor_bias))
    return values


def check_plant_delays(output_names, delay_steps, h: float) -> None:
    """Measurement delays (per output, in steps of ``h``) that fit the plant FMU's delay
    line (:data:`MAX_DELAY_STEPS` communication steps), or ScenarioError naming the
    output: checked before a build or a co-simulation writes anything."""
    for name, steps in zip(output_names, delay_steps):
        if steps > MAX_DELAY_STEPS:
            raise ScenarioError(
                f"output {name!r} is declared {steps} steps late at h = {h:g} s "
                f"({steps * h:g} s): the plant FMU emulates at most {MAX_DELAY_STEPS} steps "
                f"of measurement delay ({MAX_DELAY_STEPS * h:g} s at this step)")


def _effect_values(nominal, values, second_fault, delay_steps, bias) -> dict:
    """The second fault, the delays and the biases as FMU start values (only those set)."""
    out: dict[str, float | int] = {}
    if second_fault is not None:
        s2 = plant_parameter_values(nominal, nominal, *second_fault)
        if s2["fault_surface"] and s2["fault_surface"] == values["fault_surface"]:
            raise ScenarioError(f"second_fault surface {s2['fault_surface']} is fault_surface: "
                                "a double fault needs two surfaces")
        out.update({"fault2_surface": s2["fault_surface"], "fault2_degree": s2["fault_degree"],
                    "fault2_onset_time": s2["fault_onset_time"]})
    ny = nominal.n_outputs
    for key, seq, ok in (("measurement_delay_steps", delay_steps,
                          lambda v: isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                          and 0 <= v <= MAX_DELAY_STEPS),
                         ("sensor_bias", bias,
                          lambda v: isinstance(v, (int, float, np.floating)) and
                          not isinstance(v, bool) and math.isfinite(v))):
        if seq is None:
            continue
        if len(seq) != ny:
            raise ScenarioError(f"{key} has {len(seq)} values for {ny} outputs")
        for j, v in enumerate(seq):
            if not ok(v):
                raise ScenarioError(f"{key}[{j + 1}] = {v!r} must be "
                                    + (f"an integer in 0..{MAX_DELAY_STEPS}" if key[0] == "m"
                                       else "a finite number"))
            out[f"{key}[{j + 1}]"] = int(v) if key[0] == "m" else float(v)
    return out
