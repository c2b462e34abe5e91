"""The plant as a C source FMU (FMI 2.0, model exchange and co-simulation).

:func:`build_plant_fmu` turns a :class:`~fdf_fmu.model.LinearModel` into an FMU
that runs in any FMI 2.0 tool without Python:

* ``x' = A x + B_eff(t) u``, ``y = C x + D u``; from ``t >= fault_onset_time`` the
  column ``b_i`` of ``B`` (``i = fault_surface``, the model's ``i``-th input ``u[i]``)
  is ``(1 - Z) b_i`` with ``Z = fault_degree`` (seed eq. 17, ``mu_i = -Z u_i``);
* co-simulation integrates exactly under a zero-order hold of the inputs
  (``Phi = e^{A h}``, ``Gamma = int_0^h e^{A s} ds B`` from the exponential of the
  augmented matrix, Pade(13) scaling and squaring in C), splitting a step at a
  fault onset inside it; model exchange announces the onset as a time event;
* the plant matrices ``A[i,j]``, ``B[i,j]`` are parameters (start = model values),
  so a master can run a perturbed plant.

The variables are defined once, in :mod:`fdf_fmu.fmu.interface_plant`; this module
writes the modelDescription, the documentation and the value-reference blocks of the
generated ``config.h`` from those records.

Honesty of the FMU (what the generated C refuses, each with ``fmi2Error``):

* an input outside its declared plausible range (``min``/``max`` of the model's
  signal, written on ``u[k]`` and ``y[k]`` in the modelDescription), naming the input,
  the value and the range;
* a plant-matrix entry ``A[i,j]``, ``B[i,j]`` beyond
  :data:`~fdf_fmu.model.MAX_MODEL_ENTRY` in magnitude (the limit of a model file's
  entries, declared as their ``min``/``max``), naming the entry and the value; a
  co-simulation step whose ``e^{A h}`` overflows, naming the largest entry of ``A``,
  ``||A||_1`` and ``h``;
* reading (``fmi2GetReal``) a derivative or an output that is not finite (``B u`` or
  ``D u`` overflowing for a huge input of an unbounded range), naming it and its
  largest term;
* a co-simulation step or a model-exchange state whose state is not finite or exceeds
  :data:`~fdf_fmu.fmu.interface_plant.STATE_BOUND` in magnitude (diverging), naming the
  time and the state; the rejected step leaves the state where it was;
* every call outside the FMI 2.0 state machine (standard sections 4.2.4 for
  co-simulation, 3.2.3 for model exchange), a ``currentCommunicationPoint`` that does
  not continue from the last step (or from a state restored by ``fmi2SetFMUstate``),
  an unknown value reference, and setting an output, a local variable or, after
  initialization, a fixed parameter.

Errors are always passed to the logger callback (category ``logStatusError``), also
when the instance was created with ``loggingOn = fmi2False``: FMI 2.0 says the FMU
calls the logger on an error, and ``loggingOn`` only controls debug messages.

Security: nothing from the model file is compiled as free text.  The generated C
(``config.h``, ``model.c``) holds numbers, the validated model identifier, the GUID
and the signal names, which are validated C identifiers and written as string
literals with every byte outside ``[A-Za-z0-9_]`` escaped.  Names, descriptions and
units reach the modelDescription and the documentation only checked to be
representable in XML 1.0 (a NUL or other control character is refused) and escaped
by the writer.

The C code is the generic FMI glue ``fdf_fmu/fmu/c/fmi2_glue.{h,c}`` that the native
filter FMU uses too (state machines, value references, logging, FMU state; its
model-exchange part switched on), under the plant's model part ``plant_model.c`` (the
physics) and its data contract ``model_interface.h``; per model this module writes only
data: ``glue_config.h`` (identifier, GUID, sizes), ``config.h`` (dimensions,
value-reference blocks) and ``model.c`` (matrices, ranges, names, the glue's variable
table from the records of :mod:`~fdf_fmu.fmu.interface_plant`).

Binaries and sources: ``binaries/linux64/<id>.so`` is compiled with the system's gcc,
``binaries/win64/<id>.dll`` with the mingw-w64 cross compiler
(:data:`WIN64_COMPILER`, ``-static-libgcc``, so the DLL needs only ``msvcrt.dll`` and
``KERNEL32.dll``; no timestamp in its header, so a rebuild gives the same bytes).  By
default (:func:`default_platforms`) the win64 binary is built when the cross compiler
is on ``PATH``; a requested win64 binary without it is left out with a
:class:`PlantFMUBuildWarning`.  ``sources/`` holds every C file, the FMI 2.0 headers and
``buildDescription.xml``, so ``cc -shared -fPIC -I. *.c -lm`` inside it rebuilds the
binary with no other include path.

See :func:`value_references` for the value references.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..errors import PlantFMUBuildError
from ..model import MAX_MODEL_ENTRY, LinearModel
from . import packaging
from .interface import GLUE_LOG_CATEGORIES
from .interface_plant import (MAX_DELAY_STEPS, STATE_BOUND, SURFACE_NUMBERING, PlantVariable,
                              plant_layout, plant_variables)

__all__ = ["build_plant_fmu", "default_model_identifier", "default_platforms",
           "value_references", "PlantFMUBuildError", "PlantFMUBuildWarning",
           "PlantValueReferences", "PLANT_SOURCE_DIR", "WIN64_COMPILER", "FMI2_HEADERS"]

#: Folder of the C sources (the shared glue, the plant's model part and its contract).
PLANT_SOURCE_DIR = Path(__file__).resolve().parent / "c"
#: The C files copied as they are into ``sources/``: the glue shared with the native
#: filter FMU, the plant's model part and its data contract.
_GLUE = ("fmi2_glue.c", "fmi2_glue.h", "plant_model.c", "model_interface.h")
_GENERATOR_VERSION = "3"
_CAUSALITY = {"input": "GLUE_INPUT", "output": "GLUE_OUTPUT", "parameter": "GLUE_PARAMETER",
              "local": "GLUE_LOCAL"}
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


# --------------------------------------------------------------------------------------
# Value references: read off the interface records
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlantValueReferences:
    """Value references of the plant FMU's variables (see ``interface_plant``).

    Attributes
    ----------
    u, y, x, der_x, x0 : list of int
        Real value references of the inputs, outputs, states, state derivatives and
        initial states, in model order.
    fault_degree, fault_onset_time : int
        Real value references of the damage degree and onset time.
    A, B : ndarray of int
        Real value references of the plant-matrix parameters, shaped like ``A``, ``B``.
    fault_surface : int
        Integer value reference of the damaged-surface index.
    sensor_bias : list of int
        Real value references of the per-output biases.
    fault2_degree, fault2_onset_time, fault2_surface : int
        Value references of the second fault (Real, Real, Integer).
    measurement_delay_steps : list of int
        Integer value references of the per-output delays.
    n_real : int
        Number of Real variables (their value references are ``0 .. n_real-1``).
    """

    u: list
    y: list
    x: list
    der_x: list
    x0: list
    fault_degree: int
    fault_onset_time: int
    A: np.ndarray
    B: np.ndarray
    fault_surface: int
    n_real: int
    sensor_bias: list = ()
    fault2_degree: int = -1
    fault2_onset_time: int = -1
    fault2_surface: int = -1
    measurement_delay_steps: list = ()


def _references(variables) -> PlantValueReferences:
    groups: dict[str, list[PlantVariable]] = {}
    for v in variables:
        groups.setdefault(v.group, []).append(v)
    vec = lambda g: [v.value_reference for v in groups[g]]
    nx, nu = len(groups["x"]), len(groups["u"])
    return PlantValueReferences(
        u=vec("u"), y=vec("y"), x=vec("x"), der_x=vec("der_x"), x0=vec("x0"),
        fault_degree=groups["fault_degree"][0].value_reference,
        fault_onset_time=groups["fault_onset_time"][0].value_reference,
        A=np.array(vec("A")).reshape(nx, nx), B=np.array(vec("B")).reshape(nx, nu),
        fault_surface=groups["fault_surface"][0].value_reference,
        n_real=sum(v.type == "Real" for v in variables),
        sensor_bias=vec("sensor_bias"), fault2_degree=groups["fault2_degree"][0].value_reference,
        fault2_onset_time=groups["fault2_onset_time"][0].value_reference,
        fault2_surface=groups["fault2_surface"][0].value_reference,
        measurement_delay_steps=vec("measurement_delay_steps"))


def value_references(n_states: int, n_inputs: int, n_outputs: int) -> PlantValueReferences:
    """The value-reference layout of a plant FMU with the given dimensions.

    Parameters
    ----------
    n_states, n_inputs, n_outputs : int
        ``n``, ``m_u`` and ``m_y`` of the model.

    Returns
    -------
    PlantValueReferences
        Read off :func:`fdf_fmu.fmu.interface_plant.plant_layout`.
    """
    return _references(plant_layout(n_states, n_inputs, n_outputs))


# --------------------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------------------

def default_model_identifier(model_name: str) -> str:
    """A C identifier for the FMU derived from the model name.

    The first word of the name and the purely alphabetic words after it, in CamelCase,
    plus ``Plant``: ``fighter_h0.5km_ma0.6`` -> ``FighterPlant``,
    ``f16_lateral_502fts`` -> ``F16LateralPlant``.  Only ASCII letters and digits of the
    name are kept, so the result is always an identifier.
    """
    words = [w for w in re.split(r"[^A-Za-z0-9]+", str(model_name)) if w]
    kept = words[:1]
    for w in words[1:]:
        if not w.isalpha():
            break
        kept.append(w)
    ident = "".join(w[:1].upper() + w[1:] for w in kept) + "Plant"
    if not re.match(r"[A-Za-z_]", ident):
        ident = "P" + ident
    return ident


def _c_double(v: float) -> str:
    v = float(v)
    if v != v:
        raise PlantFMUBuildError("a NaN cannot be written into the plant's C data")
    if v in (float("inf"), float("-inf")):
        return "HUGE_VAL" if v > 0 else "(-HUGE_VAL)"
    # repr is the shortest string that reads back as the same double.
    r = repr(v)
    return r if ("." in r or "e" in r) else r + ".0"


def _c_array(name: str, values, size_macro: str) -> str:
    rows = [", ".join(_c_double(v) for v in row) for row in np.atleast_2d(values)]
    body = ",\n    ".join(rows)
    return f"const double {name}[{size_macro}] = {{\n    {body}\n}};\n"


def _c_string(text: str) -> str:
    """A C string literal of ``text``: letters, digits and ``_`` as they are, every other
    byte (of its UTF-8 encoding) as a three-digit octal escape, so no byte can end the
    literal, start a comment or splice a line."""
    out = []
    for b in text.encode("utf-8"):
        c = chr(b)
        out.append(c if (c.isascii() and (c.isalnum() or c == "_")) else f"\\{b:03o}")
    return '"' + "".join(out) + '"'


def _c_names(name: str, names, size_macro: str) -> str:
    return (f"const char *const {name}[{size_macro}] = {{"
            + ", ".join(_c_string(n) for n in names) + "};\n")


def _model_c(model: LinearModel, variables) -> str:
    # Only numbers and validated identifiers (as escaped string literals): no text
    # from the model file reaches the compiler otherwise.
    inputs = [v for v in variables if v.group == "u"]
    lo = [-np.inf if v.min is None else v.min for v in inputs]
    hi = [np.inf if v.max is None else v.max for v in inputs]
    return ("/* Generated by fdf_fmu.fmu.plant: the glue's variable table, nominal matrices,\n"
            " * row-major, the inputs' plausible ranges and start values, the signal names\n"
            " * (see fmi2_glue.h and model_interface.h). */\n"
            "#include <math.h>\n"
            '#include "fmi2_glue.h"\n'
            '#include "model_interface.h"\n\n'
            + _variable_table(variables) + "\n"
            + _c_array("plant_A", model.A, "PLANT_NX * PLANT_NX") + "\n"
            + _c_array("plant_B", model.B, "PLANT_NX * PLANT_NU") + "\n"
            + _c_array("plant_C", model.C, "PLANT_NY * PLANT_NX") + "\n"
            + _c_array("plant_D", model.D, "PLANT_NY * PLANT_NU") + "\n"
            + _c_array("plant_u_min", [lo], "PLANT_NU") + "\n"
            + _c_array("plant_u_max", [hi], "PLANT_NU") + "\n"
            + _c_array("plant_u_start", [[v.start for v in inputs]], "PLANT_NU") + "\n"
            + _fault_start_c(variables)
            + _c_names("plant_state_names", model.state_names, "PLANT_NX")
            + _c_names("plant_input_names", model.input_names, "PLANT_NU"))


def _variable_table(variables) -> str:
    """``glue_variables[]``: name, type, causality and fixedness of every record, in
    value-reference order (names as escaped literals)."""
    rows = []
    for v in variables:
        if v.type not in ("Real", "Integer"):
            raise PlantFMUBuildError(f"variable {v.name!r}: type {v.type!r} is not one the "
                                     "plant's C stores")
        rows.append(f"  {{{_c_string(v.name)}, GLUE_{v.type.upper()}, {_CAUSALITY[v.causality]}, "
                    f"{int(v.variability == 'fixed')}}}")
    return ("const GlueVariable glue_variables[GLUE_N_VARIABLES] = {\n" + ",\n".join(rows)
            + "\n};\n")


def _fault_start_c(variables) -> str:
    """The faults' and the measurement delays' start values, from the same records as
    modelDescription.xml."""
    start = {v.name: v.start for v in variables}
    delays = [int(v.start) for v in variables if v.group == "measurement_delay_steps"]
    return (f"const int plant_fault_surface_start = {int(start['fault_surface'])};\n"
            f"const double plant_fault_degree_start = {_c_double(start['fault_degree'])};\n"
            f"const double plant_fault_onset_start = {_c_double(start['fault_onset_time'])};\n"
            f"const int plant_fault2_surface_start = {int(start['fault2_surface'])};\n"
            f"const double plant_fault2_degree_start = {_c_double(start['fault2_degree'])};\n"
            f"const double plant_fault2_onset_start = {_c_double(start['fault2_onset_time'])};\n"
            "const int plant_delay_steps_start[PLANT_NY] = {"
            + ", ".join(str(d) for d in delays) + "};\n\n")


def _glue_config_h(model: LinearModel, identifier: str, guid: str, variables) -> str:
    """What the shared glue needs (fmi2_glue.h): a model-exchange FMU too, whose refused
    calls change nothing (no FMI error state), whose values can be read before
    initialisation and are vetted before they are returned (no inf as a value)."""
    if not _IDENTIFIER.fullmatch(identifier):  # re-checked: it is pasted into C
        raise PlantFMUBuildError(f"model_identifier {identifier!r} is not a C identifier")
    if not re.fullmatch(r"\{[0-9a-f-]{36}\}", guid):
        raise PlantFMUBuildError(f"GUID {guid!r} is not of the form {{8-4-4-4-12 hex}}")
    return ("/* Generated by fdf_fmu.fmu.plant: what the glue needs (fmi2_glue.h). */\n"
            "#ifndef FDF_GLUE_CONFIG_H\n#define FDF_GLUE_CONFIG_H\n"
            f'#define GLUE_MODEL_IDENTIFIER "{identifier}"\n'
            f'#define GLUE_GUID "{guid}"\n'
            f"#define GLUE_N_VARIABLES {len(variables)}\n"
            "#define GLUE_MESSAGE_SIZE 1024\n"
            "#define GLUE_MODEL_EXCHANGE 1\n"
            f"#define GLUE_N_STATES {model.n_states}\n"
            "#define GLUE_ERROR_STATE 0\n"
            "#define GLUE_GET_WHEN_INSTANTIATED 1\n"
            "#define GLUE_CHECKED_GET 1\n#endif\n")


def _config_h(model: LinearModel, variables) -> str:
    first = {}
    for v in variables:
        first.setdefault(v.group, v.value_reference)
    vr_macros = "".join(
        f"#define PLANT_VR_{macro} {first[group]}u\n" for macro, group in (
            ("U", "u"), ("Y", "y"), ("X", "x"), ("DERX", "der_x"), ("X0", "x0"),
            ("FAULT_DEGREE", "fault_degree"), ("FAULT_ONSET_TIME", "fault_onset_time"),
            ("A", "A"), ("B", "B"), ("SENSOR_BIAS", "sensor_bias"),
            ("FAULT2_DEGREE", "fault2_degree"), ("FAULT2_ONSET_TIME", "fault2_onset_time"),
            ("FAULT_SURFACE", "fault_surface"), ("FAULT2_SURFACE", "fault2_surface"),
            ("DELAY_STEPS", "measurement_delay_steps")))
    return ("/* Generated by fdf_fmu.fmu.plant: dimensions and the first value reference of\n"
            " * each block (from fdf_fmu.fmu.interface_plant). */\n"
            "#ifndef FDF_PLANT_CONFIG_H\n#define FDF_PLANT_CONFIG_H\n"
            f"#define PLANT_NX {model.n_states}\n"
            f"#define PLANT_NU {model.n_inputs}\n"
            f"#define PLANT_NY {model.n_outputs}\n"
            f"#define PLANT_STATE_BOUND {STATE_BOUND!r}\n"
            f"#define PLANT_MAX_MATRIX_ENTRY {MAX_MODEL_ENTRY!r}\n"
            f"#define PLANT_MAX_DELAY_STEPS {MAX_DELAY_STEPS}\n"
            + vr_macros + "#endif\n")


def _num(v, type_: str) -> str:
    return str(int(v)) if type_ == "Integer" else repr(float(v))


def _scalar_variable(v: PlantVariable, derivative_index: int | None) -> str:
    attrs = (f'name={quoteattr(v.name)} valueReference="{v.value_reference}" '
             f'description={quoteattr(v.description)} causality="{v.causality}" '
             f'variability="{v.variability}"')
    if v.initial:
        attrs += f' initial="{v.initial}"'
    typed = f'unit={quoteattr(v.unit)}' if v.unit is not None else ""
    for key, value in (("start", v.start), ("min", v.min), ("max", v.max)):
        if value is not None:
            typed += f' {key}="{_num(value, v.type)}"'
    if derivative_index is not None:
        typed += f' derivative="{derivative_index}"'
    return (f"    <ScalarVariable {attrs}>\n      <{v.type} {typed.strip()}/>\n"
            "    </ScalarVariable>")


def _unit_definition(name: str) -> str:
    base = packaging.base_unit(name)
    if base is None:
        return f'    <Unit name={quoteattr(name)}/>'
    attrs = "".join(f" {k}={quoteattr(v)}" for k, v in base.items())
    return f'    <Unit name={quoteattr(name)}>\n      <BaseUnit{attrs}/>\n    </Unit>'


def _xml_attr(text: str):
    """``text`` as a quoted XML attribute value (:func:`xml.sax.saxutils.quoteattr`),
    marked safe for the autoescaping template."""
    from markupsafe import Markup
    return Markup(quoteattr(text))


def _lines(lines):
    """Lines of XML this module escaped itself, one block for the template."""
    from markupsafe import Markup
    return Markup("\n".join(lines))


def _group_indices(variables) -> dict[str, list[int]]:
    """The 1-based ``<ModelVariables>`` indices of the variables, by group, in model order."""
    out: dict[str, list[int]] = {}
    for k, v in enumerate(variables, 1):
        out.setdefault(v.group, []).append(k)
    return out


def _dependencies(indices) -> str:
    if not indices:
        return 'dependencies=""'
    return (f'dependencies="{" ".join(map(str, indices))}" '
            f'dependenciesKind="{" ".join(["dependent"] * len(indices))}"')


def _output_unknowns(model: LinearModel, idx: dict[str, list[int]]) -> list[str]:
    # y = C x + D u, C and D constants, so the sparsity is exact.
    out = []
    for k in range(model.n_outputs):
        d = [idx["x"][j] for j in range(model.n_states) if model.C[k, j] != 0.0]
        d += [idx["u"][j] for j in range(model.n_inputs) if model.D[k, j] != 0.0]
        out.append(f'      <Unknown index="{idx["y"][k]}" {_dependencies(sorted(d))}/>')
    return out


def _derivative_unknowns(idx: dict[str, list[int]]) -> list[str]:
    # A and B are parameters a master may change, so der(x) may depend on every state
    # and input (and B_eff switches at the fault onset).
    deps = _dependencies(idx["x"] + idx["u"])
    return [f'      <Unknown index="{i}" {deps}/>' for i in idx["der_x"]]


def _initial_unknowns(idx: dict[str, list[int]]) -> list[str]:
    # No dependencies attribute = may depend on every known (x0, A, B, the fault
    # parameters, the inputs).
    return [f'      <Unknown index="{i}"/>' for i in sorted(idx["y"] + idx["x"] + idx["der_x"])]


def _scalar_variables(variables, idx: dict[str, list[int]]) -> list[str]:
    """Every ``<ScalarVariable>``; ``der(x[k])`` names the index of ``x[k]``."""
    return [_scalar_variable(v, idx["x"][v.index[0]] if v.group == "der_x" else None)
            for v in variables]


def _unit_definitions(variables) -> list[str]:
    return [_unit_definition(u) for u in sorted({v.unit for v in variables
                                                 if v.unit is not None})]


def _fmu_description(model_name: str, description: str) -> str:
    return (f"Linear plant with control-surface damage: "
            f"{(description or model_name).rstrip('.')}. "
            f"fault_surface: {SURFACE_NUMBERING}.")


def _model_description(model: LinearModel, variables, identifier: str, guid: str,
                       source_files: list[str], model_name: str, description: str) -> str:
    """``modelDescription.xml``: the template ``plant_model_description.xml.j2`` with
    the blocks generated from the variable records (escaped here, by ``quoteattr``)."""
    idx = _group_indices(variables)
    return packaging.render(
        "plant_model_description.xml.j2", attr=_xml_attr, model_name=model_name,
        guid=guid, description=_fmu_description(model_name, description),
        generator_version=_GENERATOR_VERSION, identifier=identifier,
        source_files=source_files,
        unit_definitions=_lines(_unit_definitions(variables)),
        scalar_variables=_lines(_scalar_variables(variables, idx)),
        outputs=_lines(_output_unknowns(model, idx)),
        derivatives=_lines(_derivative_unknowns(idx)),
        initial_unknowns=_lines(_initial_unknowns(idx)), log_categories=GLUE_LOG_CATEGORIES)


def _documentation(model: LinearModel, variables, identifier: str, model_name: str,
                   description: str) -> bytes:
    esc = __import__("html").escape
    vr = _references(variables)
    surfaces = "".join(f"<li>{k}: <code>u[{k}]</code> = {esc(s.name)}</li>"
                       for k, s in enumerate(model.inputs, 1))
    sections = [
        ("Equations", f"""<p><i>x</i>' = <i>A x</i> + <i>B</i><sub>eff</sub>(<i>t</i>) <i>u</i>,
<i>y</i> = <i>C x</i> + <i>D u</i>. From <code>t &gt;= fault_onset_time</code> the column of
<i>B</i> of input <code>u[fault_surface]</code> is scaled by (1 - <code>fault_degree</code>)
(surface damage of degree Z, seed paper eq. 17). <code>fault_degree</code> outside [0, 1] is
rejected with fmi2Error, never clipped.</p>
<p>Surface numbering (<code>fault_surface</code>): {esc(SURFACE_NUMBERING)}.</p>
<ul>{surfaces}</ul>"""),
        ("Integration", """<p>Co-simulation: exact zero-order-hold integration,
x(t+h) = e<sup>Ah</sup> x + &int;<sub>0</sub><sup>h</sup>e<sup>As</sup>ds B<sub>eff</sub> u,
from the exponential of [[A, B], [0, 0]] h (Pade(13), scaling and squaring); a step containing
the fault onset is split at the onset. Model exchange: the onset is a time event. The plant
matrices <code>A[i,j]</code>, <code>B[i,j]</code> are parameters (fixed) for perturbed-plant
studies; <code>x0[k]</code> is the initial state. No noise is added.</p>"""),
        ("Errors", f"""<p>Every error returns <code>fmi2Error</code> and is passed to the
logger (category <code>logStatusError</code>) whatever <code>loggingOn</code>; a rejected call
changes nothing. Refused: an input outside its [min, max] (the plausible range of the model
signal); an entry of <code>A</code> or <code>B</code> beyond {MAX_MODEL_ENTRY:g} in magnitude
(their min/max); reading a derivative or an output that is not finite; a state that is not finite or exceeds {STATE_BOUND:g} in magnitude (diverging plant:
the step is rejected, the message names the time and the state); calls outside the FMI 2.0
state machine; a <code>doStep</code> whose <code>currentCommunicationPoint</code> does not
continue from the last step or a restored FMU state; unknown value references; setting an
output, a local variable, or a fixed parameter after initialization.</p>"""),
        ("Value references", f"""<p>Real: u {vr.u[0]}..{vr.u[-1]}, y {vr.y[0]}..{vr.y[-1]},
x {vr.x[0]}..{vr.x[-1]}, der(x) {vr.der_x[0]}..{vr.der_x[-1]}, x0 {vr.x0[0]}..{vr.x0[-1]},
fault_degree {vr.fault_degree}, fault_onset_time {vr.fault_onset_time},
A {vr.A.flat[0]}..{vr.A.flat[-1]} (row-major), B {vr.B.flat[0]}..{vr.B.flat[-1]} (row-major);
sensor_bias {vr.sensor_bias[0]}..{vr.sensor_bias[-1]}, fault2_degree {vr.fault2_degree},
fault2_onset_time {vr.fault2_onset_time};
Integer fault_surface {vr.fault_surface}, fault2_surface {vr.fault2_surface},
measurement_delay_steps {vr.measurement_delay_steps[0]}..{vr.measurement_delay_steps[-1]}.</p>"""),
        ("Measurement effects", f"""<p>A second fault (<code>fault2_surface</code>,
<code>fault2_degree</code>, <code>fault2_onset_time</code>, another surface than
<code>fault_surface</code>) flies a double fault. The measured output <code>y[j]</code> is
the output of the communication point <code>measurement_delay_steps[j]</code> steps back
(0 before the first point: the plant at rest; at most {MAX_DELAY_STEPS} steps; co-simulation
only: a model-exchange instance refuses a nonzero delay) plus <code>sensor_bias[j]</code>.
The delay line is part of the FMU state.</p>"""),
    ]
    return packaging.documentation_html(
        f"{identifier}: linear plant with control-surface damage",
        f"Model {model_name}. {description}", sections, variables)


#: Cross compiler of the win64 binary (Debian package ``gcc-mingw-w64-x86-64``).
WIN64_COMPILER = "x86_64-w64-mingw32-gcc"
#: The FMI 2.0 headers shipped in ``sources/`` (from fmpy's ``c-code`` folder).
FMI2_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
_PLATFORMS = ("linux64", "win64")


class PlantFMUBuildWarning(UserWarning):
    """A requested platform binary was left out of the plant FMU (the message says why)."""


def default_platforms() -> tuple[str, ...]:
    """The platforms :func:`build_plant_fmu` builds when none are given.

    Returns
    -------
    tuple of str
        ``("linux64",)``, plus ``"win64"`` when :data:`WIN64_COMPILER` is on ``PATH``.
    """
    return ("linux64", "win64") if shutil.which(WIN64_COMPILER) else ("linux64",)


def _check_linux64_host():
    import platform
    if sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64"):
        return
    raise PlantFMUBuildError(
        f"building the plant FMU is supported on 64-bit x86 Linux only (this is "
        f"{sys.platform}/{platform.machine()}); the C sources in the FMU's sources/ folder "
        "can be compiled by an FMI tool on other platforms")


def _fmi2_headers() -> Path:
    try:
        import fmpy
    except ImportError:  # pragma: no cover - fmpy is a dependency
        raise PlantFMUBuildError("fmpy is not installed: its c-code folder provides the "
                                 "FMI 2.0 headers needed to compile the plant FMU") from None
    folder = Path(os.path.dirname(fmpy.__file__)) / "c-code"
    missing = [h for h in FMI2_HEADERS if not (folder / h).is_file()]
    if missing:
        raise PlantFMUBuildError(f"FMI 2.0 headers {', '.join(missing)} not found in {folder}")
    return folder


def _compile_command(platform_folder: str, exe: str, sources: list[str],
                     output: str) -> list[str]:
    # Relative file names and one include directory (the sources folder itself): the
    # same command an integrator runs in sources/, and no build path in the binary.
    common = ["-shared", "-O2", "-std=c99", "-Wall", "-Wextra", "-Wno-format-truncation", "-I.",
              *sources]
    if platform_folder == "linux64":
        return [exe, "-fPIC", *common, "-lm", "-o", output]
    # win64: libgcc linked statically and no timestamp in the PE header, so the DLL
    # needs only the C runtime (msvcrt, which holds libm) and KERNEL32, and the same
    # sources give the same bytes; -s drops the COFF symbol table (exports stay).
    return [exe, *common, "-static-libgcc", "-s", "-Wl,--no-insert-timestamp", "-lm",
            "-o", output]


def _compile(compiler: str, platform_folder: str, workdir: Path, sources: list[str],
             output: str):
    exe = shutil.which(compiler)
    if exe is None:
        raise PlantFMUBuildError(
            f"C compiler {compiler!r} not found on PATH: the plant FMU is a C source FMU and "
            "needs gcc to build its binary (install it, e.g. 'apt-get install gcc')")
    cmd = _compile_command(platform_folder, exe, sources, output)
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=workdir)
    if proc.returncode != 0:
        raise PlantFMUBuildError(f"compiling the plant FMU for {platform_folder} failed "
                                 f"(in {workdir}: {' '.join(cmd)}):\n{proc.stderr.strip()}")


def _platform_binaries(platforms, compiler: str, win64_compiler: str, identifier: str,
                       sources: dict[str, bytes]) -> dict[str, bytes]:
    """Compile ``sources`` (names relative to ``sources/``) for every platform that can
    be built here; a win64 binary without its cross compiler is left out with a
    :class:`PlantFMUBuildWarning`."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="plant_fmu_") as tmp:
        tmp = Path(tmp)
        for name, data in sources.items():
            (tmp / name).write_bytes(data)
        c_files = sorted(n for n in sources if n.endswith(".c"))
        for folder in platforms:
            if folder == "linux64":
                _check_linux64_host()
                binary = f"{identifier}.so"
                _compile(compiler, folder, tmp, c_files, binary)
            else:
                if shutil.which(win64_compiler) is None:
                    warnings.warn(
                        f"the win64 binary of {identifier} is skipped: the cross compiler "
                        f"{win64_compiler!r} is not on PATH (Debian/Ubuntu: apt-get install "
                        "gcc-mingw-w64-x86-64); the FMU holds the other binaries and the "
                        "sources", PlantFMUBuildWarning, stacklevel=3)
                    continue
                binary = f"{identifier}.dll"
                _compile(win64_compiler, folder, tmp, c_files, binary)
            out[f"binaries/{folder}/{binary}"] = (tmp / binary).read_bytes()
    return out


def _checked_identifier(identifier) -> str:
    if not isinstance(identifier, str) or not _IDENTIFIER.fullmatch(identifier):
        raise PlantFMUBuildError(f"model_identifier {identifier!r} is not a C identifier "
                                 "(letters, digits, underscore, not starting with a digit)")
    return identifier


def _xml_names(model: LinearModel) -> tuple[str, str]:
    """The model's name and description, checked to be representable in XML 1.0."""
    model_name = packaging.xml_text(model.name, "model name", error=PlantFMUBuildError)
    description = packaging.xml_text(model.description, "model description",
                                     error=PlantFMUBuildError)
    return model_name, description


def _checked_platforms(platforms) -> tuple[str, ...]:
    """``platforms`` as a tuple (a string is one platform; default
    :func:`default_platforms`), refused when empty or naming an unknown platform."""
    if isinstance(platforms, str):
        platforms = (platforms,)
    platforms = default_platforms() if platforms is None else tuple(platforms)
    unknown = [p for p in platforms if p not in _PLATFORMS]
    if unknown or not platforms:
        raise PlantFMUBuildError(f"platforms {list(platforms)!r}: choose one or more of "
                                 f"{', '.join(_PLATFORMS)}")
    return platforms


def _generic_sources(headers: Path) -> tuple[dict[str, bytes], dict[str, bytes]]:
    """The C files shipped as they are (:data:`_GLUE`) and the FMI 2.0 headers (as
    published)."""
    glue = {name: (PLANT_SOURCE_DIR / name).read_bytes() for name in _GLUE}
    fmi_headers = {h: (headers / h).read_bytes() for h in FMI2_HEADERS}
    return glue, fmi_headers


@dataclass(frozen=True)
class _GeneratedSources:
    """What the generated archive members (all but the binaries and the documentation)
    are made of; :meth:`members` writes them for one GUID."""

    model: LinearModel
    variables: list
    identifier: str
    model_name: str
    description: str
    glue: dict
    fmi_headers: dict

    def members(self, guid: str) -> dict[str, bytes]:
        """``sources/*`` and ``modelDescription.xml`` with ``guid``."""
        source_files = sorted([*(n for n in _GLUE if n.endswith(".c")), "model.c"])
        text = {"model.c": _model_c(self.model, self.variables),
                "glue_config.h": _glue_config_h(self.model, self.identifier, guid,
                                                self.variables),
                "config.h": _config_h(self.model, self.variables),
                "buildDescription.xml": packaging.build_description(self.identifier,
                                                                      source_files)}
        files = {f"sources/{name}": t.encode("utf-8") for name, t in text.items()}
        files.update({f"sources/{name}": data for name, data in self.glue.items()})
        files.update({f"sources/{h}": self.fmi_headers[h] for h in FMI2_HEADERS})
        files["modelDescription.xml"] = _model_description(
            self.model, self.variables, self.identifier, guid, source_files,
            self.model_name, self.description).encode("utf-8")
        return files


def _members_with_guid(generated: _GeneratedSources) -> dict[str, bytes]:
    # The GUID is compiled into the binary, so it is the hash of everything except the
    # binary (with the GUID itself left out); generator version and identifier are in it.
    placeholder = packaging.GUID_PLACEHOLDER
    guid = packaging.content_guid({**generated.members(placeholder),
                                   "generator": _GENERATOR_VERSION.encode()})
    return generated.members(guid)


def _compiled_sources(files: dict[str, bytes]) -> dict[str, bytes]:
    """The C files and headers of ``sources/``, named relative to it."""
    return {n[len("sources/"):]: d for n, d in files.items()
            if n.startswith("sources/") and n.endswith((".c", ".h"))}


def _generated_files(model: LinearModel, model_identifier, fault_start):
    """The identifier and every member of the plant FMU but its binaries: the generated
    sources, ``modelDescription.xml`` with its content GUID, and the documentation."""
    identifier = _checked_identifier(model_identifier or default_model_identifier(model.name))
    variables = plant_variables(model, fault_start)
    model_name, description = _xml_names(model)
    generated = _GeneratedSources(model, variables, identifier, model_name, description,
                                  *_generic_sources(_fmi2_headers()))
    files = _members_with_guid(generated)
    files["documentation/index.html"] = _documentation(model, variables, identifier,
                                                       model_name, description)
    return identifier, files


def plant_fmu_is_current(model: LinearModel, path, *, model_identifier: str | None = None,
                         platforms=None, fault_start=None) -> bool:
    """Whether the FMU at ``path`` is what :func:`build_plant_fmu` would build: the same
    generated sources, ``modelDescription.xml`` (so the same GUID) and documentation,
    and a binary for every platform of ``platforms`` (default: those this host builds).
    The binaries are not compared: a new compiler or new flags alone keep the old ones.
    False for a missing or unreadable file."""
    platforms = _checked_platforms(platforms)
    identifier, files = _generated_files(model, model_identifier, fault_start)
    try:
        entries = packaging.read_fmu(Path(path))
    except (OSError, zipfile.BadZipFile):
        return False
    suffix = {"linux64": ".so", "win64": ".dll"}
    need = [f"binaries/{p}/{identifier}{suffix[p]}" for p in platforms]
    return all(entries.get(k) == v for k, v in files.items()) and all(k in entries for k in need)


def build_plant_fmu(model: LinearModel, out_dir, *, model_identifier: str | None = None,
                    compiler: str = "gcc", platforms=None,
                    win64_compiler: str = WIN64_COMPILER, fault_start=None) -> Path:
    """Generate, compile and pack the plant FMU of a linear model.

    Parameters
    ----------
    model : LinearModel
        The plant; its ``A`` and ``B`` become the start values of the parameters
        ``A[i,j]``, ``B[i,j]``, its ``C`` and ``D`` constants of the FMU.
    out_dir : str or Path
        Folder for ``<model_identifier>.fmu`` (created if missing).
    model_identifier : str, optional
        C identifier of the FMU (name of the shared library and the ``.fmu`` file).
        Default: :func:`default_model_identifier` of the model name, e.g.
        ``FighterPlant``.
    compiler : str, optional
        The C compiler of the linux64 binary (gcc-compatible command line), default
        ``"gcc"``.
    platforms : str or sequence of str, optional
        Binaries to build, from ``"linux64"`` and ``"win64"``.  Default:
        :func:`default_platforms`, i.e. linux64, plus win64 when the cross compiler
        is on ``PATH``.
    win64_compiler : str, optional
        The cross compiler of the win64 binary, default :data:`WIN64_COMPILER`.  When
        it is not on ``PATH`` the win64 binary is left out with a
        :class:`PlantFMUBuildWarning` (the FMU keeps its sources).
    fault_start : dict, optional
        Start values of the fault parameters (``fault_surface``, ``fault_degree``,
        ``fault_onset_time``), compiled in and declared: an FMU that flies one scenario
        with no master setting its parameters (default: no fault).

    Returns
    -------
    pathlib.Path
        The ``.fmu`` file.

    Raises
    ------
    PlantFMUBuildError
        No compiler for linux64, no FMI headers, an unsupported or unknown platform,
        no binary at all, an invalid identifier,
        a signal name that is not an identifier, a name, description or unit holding a
        character XML 1.0 cannot hold (the message names the field and the value), or
        a compilation error (with the compiler's message).

    Notes
    -----
    The GUID is :func:`fdf_fmu.fmu.packaging.content_guid` of the generated sources and
    ``modelDescription.xml`` (with the GUID placeholder), so the same model and
    identifier give a byte-identical ``modelDescription.xml`` (and ``.fmu`` archive,
    given the same compiler).  ``sources/`` holds every C file, the FMI 2.0 headers
    and ``buildDescription.xml``: ``cc -shared -fPIC -I. *.c -lm`` in that folder
    rebuilds the binary.
    """
    platforms = _checked_platforms(platforms)
    identifier, files = _generated_files(model, model_identifier, fault_start)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    binaries = _platform_binaries(platforms, compiler, win64_compiler, identifier,
                                  _compiled_sources(files))
    if not binaries:
        raise PlantFMUBuildError(f"no binary could be built for platforms {list(platforms)!r}")
    files.update(binaries)
    fmu_path = out_dir / f"{identifier}.fmu"
    packaging.write_zip(fmu_path, files)
    return fmu_path
