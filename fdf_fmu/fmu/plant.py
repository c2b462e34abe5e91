"""The plant as a C source FMU (FMI 2.0, model exchange and co-simulation).

:func:`build_plant_fmu` turns a :class:`~fdf_fmu.model.LinearModel` into an FMU
that runs in any FMI 2.0 tool without Python:

* ``x' = A x + B_eff(t) u``, ``y = C x + D u``; from ``t >= fault_onset_time`` the
  column ``b_i`` of ``B`` (``i = fault_surface``) is ``(1 - Z) b_i`` with
  ``Z = fault_degree`` (seed eq. 17, ``mu_i = -Z u_i``);
* co-simulation integrates exactly under a zero-order hold of the inputs
  (``Phi = e^{A h}``, ``Gamma = int_0^h e^{A s} ds B`` from the exponential of the
  augmented matrix, Pade(13) scaling and squaring in C), splitting a step at a
  fault onset inside it; model exchange announces the onset as a time event;
* the plant matrices ``A[i,j]``, ``B[i,j]`` are parameters (start = model values),
  so a master can run a perturbed plant.

The C code is the generic glue ``fdf_fmu/fmu/c/fmi2_linear_plant.c`` and the
contract ``model_interface.h``; per model this module writes only ``config.h``
(dimensions, identifier, GUID) and ``model.c`` (the matrices).  Names,
descriptions and units are only in ``modelDescription.xml``.

Variables and value references (Real unless noted; value reference = index - 1):

==========================  ==========================================  =============
name                        meaning                                     causality
==========================  ==========================================  =============
``u[1..m_u]``               inputs (surface deflections)                input
``y[1..m_y]``               outputs ``C x + D u``                       output
``x[1..n]``                 states                                      local
``der(x[1..n])``            state derivatives                           local
``x0[1..n]``                initial state (start 0)                     parameter, fixed
``fault_degree``            damage degree ``Z`` in [0, 1]               parameter, tunable
``fault_onset_time``        onset of the damage, s                      parameter, tunable
``A[i,j]``, ``B[i,j]``      plant matrices, row-major                   parameter, fixed
``fault_surface`` (Integer) 0 = no fault, ``i`` = input ``u[i]`` damaged  parameter, tunable
==========================  ==========================================  =============

See :func:`value_references` for the numbers.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from ..model import LinearModel
from ..errors import PlantFMUBuildError

__all__ = ["build_plant_fmu", "default_model_identifier", "value_references",
           "PlantFMUBuildError", "PlantValueReferences", "PLANT_SOURCE_DIR"]

#: Folder of the generic C sources (the glue and the glue/model contract), beside the
#: packaged model files (``models/`` in the repository, ``fdf_fmu/models`` in a wheel).
PLANT_SOURCE_DIR = Path(__file__).resolve().parent / "c"
_GLUE = "fmi2_linear_plant.c"
_INTERFACE = "model_interface.h"
_GENERATOR_VERSION = "1"



# --------------------------------------------------------------------------------------
# Value references: the Python mirror of the layout in model_interface.h
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlantValueReferences:
    """Value references of the plant FMU's variables (see ``model_interface.h``).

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


def value_references(n_states: int, n_inputs: int, n_outputs: int) -> PlantValueReferences:
    """The value-reference layout of a plant FMU with the given dimensions.

    Parameters
    ----------
    n_states, n_inputs, n_outputs : int
        ``n``, ``m_u`` and ``m_y`` of the model.

    Returns
    -------
    PlantValueReferences
    """
    nx, nu, ny = n_states, n_inputs, n_outputs
    vr_u = 0
    vr_y = vr_u + nu
    vr_x = vr_y + ny
    vr_dx = vr_x + nx
    vr_x0 = vr_dx + nx
    vr_z = vr_x0 + nx
    vr_tf = vr_z + 1
    vr_a = vr_tf + 1
    vr_b = vr_a + nx * nx
    end = vr_b + nx * nu
    return PlantValueReferences(
        u=list(range(vr_u, vr_y)), y=list(range(vr_y, vr_x)), x=list(range(vr_x, vr_dx)),
        der_x=list(range(vr_dx, vr_x0)), x0=list(range(vr_x0, vr_z)), fault_degree=vr_z,
        fault_onset_time=vr_tf, A=np.arange(vr_a, vr_b).reshape(nx, nx),
        B=np.arange(vr_b, end).reshape(nx, nu), fault_surface=end, n_real=end)


# --------------------------------------------------------------------------------------
# Units
# --------------------------------------------------------------------------------------

# SI base-unit exponents and factor of the unit symbols we can resolve (FMI 2.0
# BaseUnit: value_SI = factor * value + offset).  Others are declared by name only.
_KNOWN_UNITS = {
    "1": ({}, 1.0), "rad": ({"rad": 1}, 1.0), "deg": ({"rad": 1}, math.pi / 180.0),
    "s": ({"s": 1}, 1.0), "min": ({"s": 1}, 60.0), "h": ({"s": 1}, 3600.0),
    "m": ({"m": 1}, 1.0), "km": ({"m": 1}, 1000.0), "ft": ({"m": 1}, 0.3048),
    "kg": ({"kg": 1}, 1.0), "N": ({"kg": 1, "m": 1, "s": -2}, 1.0),
    "K": ({"K": 1}, 1.0), "A": ({"A": 1}, 1.0), "g": ({"kg": 1}, 1e-3),
    "W": ({"kg": 1, "m": 2, "s": -3}, 1.0), "Pa": ({"kg": 1, "m": -1, "s": -2}, 1.0),
}
_FACTOR = re.compile(r"^([A-Za-z]+)(-?\d+)?$")


def _parse_unit(text: str) -> dict | None:
    """``"rad/s"``, ``"m/s2"``, ``"kg.m2"``, ``"rad/(deg.s)"``, ``"1"`` -> {symbol:
    exponent}; None if the string is not in this simple Modelica-like form."""
    text = text.strip()
    parts = text.split("/", 1)
    out: dict[str, int] = {}
    for k, part in enumerate(parts):
        part = part.strip()
        if part.startswith("(") and part.endswith(")"):
            part = part[1:-1]
        sign = 1 if k == 0 else -1
        if part == "1":
            continue
        for factor in re.split(r"[.*]", part):
            m = _FACTOR.match(factor.strip())
            if not m:
                return None
            out[m.group(1)] = out.get(m.group(1), 0) + sign * int(m.group(2) or 1)
    return {s: e for s, e in out.items() if e != 0}


def _format_unit(exps: dict) -> str:
    num = [(s, e) for s, e in sorted(exps.items()) if e > 0]
    den = [(s, -e) for s, e in sorted(exps.items()) if e < 0]
    fmt = lambda items: ".".join(s if e == 1 else f"{s}{e}" for s, e in items)
    top = fmt(num) or "1"
    if not den:
        return top
    bottom = fmt(den)
    return f"{top}/({bottom})" if len(den) > 1 else f"{top}/{bottom}"


def _ratio_unit(numerator: str, denominator: str) -> str:
    """Unit of ``numerator / (denominator * s)``: of an entry of A or B."""
    a, b = _parse_unit(numerator), _parse_unit(denominator)
    if a is None or b is None:
        return f"({numerator})/(({denominator}).s)"
    exps = dict(a)
    for s, e in b.items():
        exps[s] = exps.get(s, 0) - e
    exps["s"] = exps.get("s", 0) - 1
    return _format_unit({s: e for s, e in exps.items() if e != 0})


def _per_second(unit: str) -> str:
    return _ratio_unit(unit, "1")


def _unit_definition(name: str) -> str:
    exps = _parse_unit(name)
    if exps is None:
        return f'    <Unit name={quoteattr(name)}/>'
    si: dict[str, int] = {}
    factor = 1.0
    for sym, e in exps.items():
        if sym not in _KNOWN_UNITS:
            return f'    <Unit name={quoteattr(name)}/>'
        base, f = _KNOWN_UNITS[sym]
        factor *= f ** e
        for b, be in base.items():
            si[b] = si.get(b, 0) + be * e
    attrs = "".join(f' {b}="{e}"' for b, e in sorted(si.items()) if e != 0)
    if factor != 1.0:
        attrs += f' factor="{factor!r}"'
    return f'    <Unit name={quoteattr(name)}>\n      <BaseUnit{attrs}/>\n    </Unit>'


# --------------------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------------------

def default_model_identifier(model_name: str) -> str:
    """A C identifier for the FMU derived from the model name.

    The first word of the name and the purely alphabetic words after it, in CamelCase,
    plus ``Plant``: ``fighter_h0.5km_ma0.6`` -> ``FighterPlant``,
    ``f16_lateral_502fts`` -> ``F16LateralPlant``.
    """
    words = [w for w in re.split(r"[^A-Za-z0-9]+", model_name) if w]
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
    # repr is the shortest string that reads back as the same double.
    r = repr(float(v))
    return r if ("." in r or "e" in r or "n" in r) else r + ".0"


def _c_array(name: str, M: np.ndarray, size_macro: str) -> str:
    rows = [", ".join(_c_double(v) for v in row) for row in np.atleast_2d(M)]
    body = ",\n    ".join(rows)
    return f"const double {name}[{size_macro}] = {{\n    {body}\n}};\n"


def _model_c(model: LinearModel) -> str:
    return ("/* Generated by fdf_fmu.fmu.plant from model " + _c_comment(model.name) + ".\n"
            " * Nominal matrices, row-major (see model_interface.h). */\n"
            '#include "model_interface.h"\n\n'
            + _c_array("plant_A", model.A, "PLANT_NX * PLANT_NX") + "\n"
            + _c_array("plant_B", model.B, "PLANT_NX * PLANT_NU") + "\n"
            + _c_array("plant_C", model.C, "PLANT_NY * PLANT_NX") + "\n"
            + _c_array("plant_D", model.D, "PLANT_NY * PLANT_NU"))


def _c_comment(text: str) -> str:
    return text.replace("*/", "* /")


def _config_h(model: LinearModel, identifier: str, guid: str) -> str:
    return ("/* Generated by fdf_fmu.fmu.plant from model " + _c_comment(model.name) + ". */\n"
            "#ifndef FDF_PLANT_CONFIG_H\n#define FDF_PLANT_CONFIG_H\n"
            f'#define PLANT_MODEL_IDENTIFIER "{identifier}"\n'
            f'#define PLANT_GUID "{guid}"\n'
            f"#define PLANT_NX {model.n_states}\n"
            f"#define PLANT_NU {model.n_inputs}\n"
            f"#define PLANT_NY {model.n_outputs}\n"
            "#endif\n")


def _attr(text: str) -> str:
    # Descriptions must not hold line breaks or tabs (fmpy validation).
    return quoteattr(re.sub(r"[\r\n\t]+", " ", text))


def _real(name, vr, description, unit, causality, variability, *, initial=None, start=None,
          derivative=None, minimum=None, maximum=None):
    attrs = (f'name={_attr(name)} valueReference="{vr}" description={_attr(description)} '
             f'causality="{causality}" variability="{variability}"')
    if initial:
        attrs += f' initial="{initial}"'
    real = f'unit={_attr(unit)}'
    if start is not None:
        real += f' start="{float(start)!r}"'
    if minimum is not None:
        real += f' min="{minimum!r}"'
    if maximum is not None:
        real += f' max="{maximum!r}"'
    if derivative is not None:
        real += f' derivative="{derivative}"'
    return f"    <ScalarVariable {attrs}>\n      <Real {real}/>\n    </ScalarVariable>"


def _model_description(model: LinearModel, identifier: str, guid: str,
                       source_files: list[str]) -> str:
    nx, nu, ny = model.n_states, model.n_inputs, model.n_outputs
    vr = value_references(nx, nu, ny)
    st, inp, out = model.states, model.inputs, model.outputs
    variables: list[str] = []
    units: set[str] = set()

    def add(name, vr_, description, unit, *args, **kw):
        units.add(unit)
        variables.append(_real(name, vr_, description, unit, *args, **kw))
        return len(variables)  # 1-based index in <ModelVariables>

    idx_u = [add(f"u[{k + 1}]", vr.u[k], f"{s.name}: {s.description}".rstrip(": "), s.unit,
                 "input", "continuous", start=0.0) for k, s in enumerate(inp)]
    idx_y = [add(f"y[{k + 1}]", vr.y[k], f"{s.name}: {s.description}".rstrip(": "), s.unit,
                 "output", "continuous", initial="calculated") for k, s in enumerate(out)]
    idx_x = [add(f"x[{k + 1}]", vr.x[k], f"{s.name}: {s.description}".rstrip(": "), s.unit,
                 "local", "continuous", initial="calculated") for k, s in enumerate(st)]
    idx_dx = [add(f"der(x[{k + 1}])", vr.der_x[k], f"time derivative of {s.name}",
                  _per_second(s.unit), "local", "continuous", initial="calculated",
                  derivative=idx_x[k]) for k, s in enumerate(st)]
    for k, s in enumerate(st):
        add(f"x0[{k + 1}]", vr.x0[k], f"initial value of {s.name}", s.unit, "parameter",
            "fixed", initial="exact", start=0.0)
    add("fault_degree", vr.fault_degree, "damage degree Z of the faulty surface: its column "
        "of B becomes (1 - Z) times the intact one (0 = intact, 1 = surface gone)", "1",
        "parameter", "tunable", initial="exact", start=0.0, minimum=0.0, maximum=1.0)
    add("fault_onset_time", vr.fault_onset_time, "time from which the damage acts", "s",
        "parameter", "tunable", initial="exact", start=0.0)
    for i in range(nx):
        for j in range(nx):
            add(f"A[{i + 1},{j + 1}]", int(vr.A[i, j]),
                f"plant matrix A: effect of {st[j].name} on der({st[i].name})",
                _ratio_unit(st[i].unit, st[j].unit), "parameter", "fixed", initial="exact",
                start=model.A[i, j])
    for i in range(nx):
        for j in range(nu):
            add(f"B[{i + 1},{j + 1}]", int(vr.B[i, j]),
                f"plant matrix B: effect of {inp[j].name} on der({st[i].name})",
                _ratio_unit(st[i].unit, inp[j].unit), "parameter", "fixed", initial="exact",
                start=model.B[i, j])
    variables.append(
        f'    <ScalarVariable name="fault_surface" valueReference="{vr.fault_surface}" '
        f'description={_attr("damaged surface: 0 = no fault, i = input u[i] (" + ", ".join(f"{k + 1} = {s.name}" for k, s in enumerate(inp)) + ")")} '
        f'causality="parameter" variability="tunable" initial="exact">\n'
        f'      <Integer start="0" min="0" max="{nu}"/>\n    </ScalarVariable>')

    # Outputs: y = C x + D u, C and D constants, so the sparsity is exact.
    def deps(indices, kinds=None):
        if not indices:
            return 'dependencies=""'
        kind = kinds or "dependent"
        return (f'dependencies="{" ".join(map(str, indices))}" '
                f'dependenciesKind="{" ".join([kind] * len(indices))}"')

    outputs = []
    for k in range(ny):
        d = [idx_x[j] for j in range(nx) if model.C[k, j] != 0.0]
        d += [idx_u[j] for j in range(nu) if model.D[k, j] != 0.0]
        outputs.append(f'      <Unknown index="{idx_y[k]}" {deps(sorted(d))}/>')
    # Derivatives: A and B are parameters a master may change, so der(x) may depend
    # on every state and input (and B_eff switches at the fault onset).
    derivatives = [f'      <Unknown index="{idx_dx[k]}" {deps(idx_x + idx_u)}/>'
                   for k in range(nx)]
    # Initial unknowns: no dependencies attribute = may depend on every known
    # (x0, A, B, the fault parameters, the inputs).
    initial = [f'      <Unknown index="{i}"/>' for i in sorted(idx_y + idx_x + idx_dx)]

    files = "".join(f'\n        <File name="{f}"/>' for f in source_files)
    src = f"\n      <SourceFiles>{files}\n      </SourceFiles>\n    "
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName={_attr(model.name)}
  guid="{guid}"
  description={_attr("Linear plant with control-surface damage: " + (model.description or model.name))}
  generationTool="fdf_fmu.fmu.plant {_GENERATOR_VERSION}"
  variableNamingConvention="structured"
  numberOfEventIndicators="0">
  <ModelExchange
    modelIdentifier="{identifier}"
    needsExecutionTool="false"
    completedIntegratorStepNotNeeded="true"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    providesDirectionalDerivative="false">{src}</ModelExchange>
  <CoSimulation
    modelIdentifier="{identifier}"
    needsExecutionTool="false"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    providesDirectionalDerivative="false">{src}</CoSimulation>
  <UnitDefinitions>
{chr(10).join(_unit_definition(u) for u in sorted(units))}
  </UnitDefinitions>
  <LogCategories>
    <Category name="logEvents" description="fault onset and time events"/>
    <Category name="logStatusWarning" description="calls that return fmi2Warning or fmi2Discard"/>
    <Category name="logStatusError" description="calls that return fmi2Error (always logged)"/>
    <Category name="logAll" description="everything, including step-matrix computations"/>
  </LogCategories>
  <DefaultExperiment startTime="0.0" stopTime="10.0" stepSize="0.01"/>
  <ModelVariables>
{chr(10).join(variables)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{chr(10).join(outputs)}
    </Outputs>
    <Derivatives>
{chr(10).join(derivatives)}
    </Derivatives>
    <InitialUnknowns>
{chr(10).join(initial)}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def _build_description(identifier: str, sources: list[str]) -> str:
    files = "\n".join(f'      <SourceFile name="{s}"/>' for s in sources)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <!-- FMI 3.0 build-description format, used here to document how to rebuild
       the FMI 2.0 binary: gcc -shared -fPIC -O2 -I. -I<FMI 2.0 headers> *.c -lm -->
  <BuildConfiguration modelIdentifier="{identifier}">
    <SourceFileSet language="C99">
{files}
    </SourceFileSet>
    <Library name="m"/>
  </BuildConfiguration>
</fmiBuildDescription>
"""


def _documentation(model: LinearModel, identifier: str, vr: PlantValueReferences) -> str:
    rows = "".join(f"<tr><td>u[{k + 1}]</td><td>{escape(s.name)}</td><td>{escape(s.unit)}</td>"
                   f"<td>{escape(s.description)}</td></tr>" for k, s in enumerate(model.inputs))
    rows += "".join(f"<tr><td>y[{k + 1}]</td><td>{escape(s.name)}</td><td>{escape(s.unit)}</td>"
                    f"<td>{escape(s.description)}</td></tr>" for k, s in enumerate(model.outputs))
    rows += "".join(f"<tr><td>x[{k + 1}]</td><td>{escape(s.name)}</td><td>{escape(s.unit)}</td>"
                    f"<td>{escape(s.description)}</td></tr>" for k, s in enumerate(model.states))
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{escape(identifier)}</title></head>
<body>
<h1>{escape(identifier)}: linear plant with control-surface damage</h1>
<p>Model <code>{escape(model.name)}</code>. {escape(model.description)}</p>
<p><i>x</i>' = <i>A x</i> + <i>B</i><sub>eff</sub>(<i>t</i>) <i>u</i>, <i>y</i> = <i>C x</i> + <i>D u</i>.
From <code>t &gt;= fault_onset_time</code> the column of <i>B</i> of input
<code>u[fault_surface]</code> is scaled by (1 - <code>fault_degree</code>)
(surface damage of degree Z, seed paper eq. 17). <code>fault_surface</code> = 0 means no fault;
<code>fault_degree</code> outside [0, 1] is rejected with fmi2Error, never clipped.</p>
<p>Co-simulation: exact zero-order-hold integration, x(t+h) = e<sup>Ah</sup> x + &int;<sub>0</sub><sup>h</sup>e<sup>As</sup>ds B<sub>eff</sub> u,
from the exponential of [[A, B], [0, 0]] h (Pade(13), scaling and squaring; error at round-off level);
a step containing the fault onset is split at the onset. Model exchange: the onset is a time event.
The plant matrices <code>A[i,j]</code>, <code>B[i,j]</code> are parameters (fixed) for perturbed-plant studies;
<code>x0[k]</code> is the initial state. No noise is added.</p>
<table border="1"><tr><th>variable</th><th>signal</th><th>unit</th><th>description</th></tr>{rows}</table>
<p>Real value references: u {vr.u[0]}..{vr.u[-1]}, y {vr.y[0]}..{vr.y[-1]}, x {vr.x[0]}..{vr.x[-1]},
der(x) {vr.der_x[0]}..{vr.der_x[-1]}, x0 {vr.x0[0]}..{vr.x0[-1]}, fault_degree {vr.fault_degree},
fault_onset_time {vr.fault_onset_time}, A {vr.A.flat[0]}..{vr.A.flat[-1]} (row-major),
B {vr.B.flat[0]}..{vr.B.flat[-1]} (row-major); Integer fault_surface {vr.fault_surface}.</p>
</body></html>
"""


def _platform_folder() -> tuple[str, str]:
    import platform
    if sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64"):
        return "linux64", ".so"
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
    if not (folder / "fmi2Functions.h").is_file():
        raise PlantFMUBuildError(f"FMI 2.0 headers not found in {folder}")
    return folder


def _compile(compiler: str, sources: list[Path], include_dirs: list[Path], output: Path):
    exe = shutil.which(compiler)
    if exe is None:
        raise PlantFMUBuildError(
            f"C compiler {compiler!r} not found on PATH: the plant FMU is a C source FMU and "
            "needs gcc to build its binary (install it, e.g. 'apt-get install gcc')")
    cmd = [exe, "-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-Wextra",
           *[f"-I{d}" for d in include_dirs], *map(str, sources), "-lm", "-o", str(output)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise PlantFMUBuildError(f"compiling the plant FMU failed ({' '.join(cmd)}):\n"
                                 f"{proc.stderr.strip()}")


def _write_zip(path: Path, files: dict[str, bytes]):
    # Fixed timestamps and order: the same inputs give a byte-identical archive.
    tmp = path.with_suffix(path.suffix + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(files):
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, files[name])
    os.replace(tmp, path)


def build_plant_fmu(model: LinearModel, out_dir, *, model_identifier: str | None = None,
                    compiler: str = "gcc") -> Path:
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
        The C compiler to call (gcc-compatible command line), default ``"gcc"``.

    Returns
    -------
    pathlib.Path
        The ``.fmu`` file.

    Raises
    ------
    PlantFMUBuildError
        No compiler, no FMI headers, an unsupported platform, an invalid identifier
        or a compilation error (with the compiler's message).

    Notes
    -----
    The GUID is a hash of the generated sources and ``modelDescription.xml``, so the
    same model and identifier give a byte-identical ``modelDescription.xml`` (and
    ``.fmu`` archive, given the same compiler).
    """
    identifier = model_identifier or default_model_identifier(model.name)
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", identifier):
        raise PlantFMUBuildError(f"model_identifier {identifier!r} is not a C identifier "
                                 "(letters, digits, underscore, not starting with a digit)")
    platform_folder, suffix = _platform_folder()
    headers = _fmi2_headers()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    glue = (PLANT_SOURCE_DIR / _GLUE).read_text(encoding="utf-8")
    interface = (PLANT_SOURCE_DIR / _INTERFACE).read_text(encoding="utf-8")
    model_c = _model_c(model)
    source_files = [_GLUE, "model.c"]

    # GUID = hash of everything that defines the binary and its interface, with the
    # GUID itself left out.
    placeholder = "{00000000-0000-0000-0000-000000000000}"
    digest = hashlib.sha256()
    for part in (_GENERATOR_VERSION, identifier, glue, interface, model_c,
                 _config_h(model, identifier, placeholder),
                 _model_description(model, identifier, placeholder, source_files)):
        digest.update(part.encode("utf-8"))
        digest.update(b"\0")
    guid = "{" + str(uuid.UUID(bytes=digest.digest()[:16], version=5)) + "}"
    config_h = _config_h(model, identifier, guid)
    xml = _model_description(model, identifier, guid, source_files)

    sources = {_GLUE: glue, _INTERFACE: interface, "model.c": model_c, "config.h": config_h,
               "buildDescription.xml": _build_description(identifier, source_files)}
    with tempfile.TemporaryDirectory(prefix="plant_fmu_") as tmp:
        tmp = Path(tmp)
        for name, text in sources.items():
            (tmp / name).write_text(text, encoding="utf-8")
        binary = tmp / f"{identifier}{suffix}"
        _compile(compiler, [tmp / _GLUE, tmp / "model.c"], [tmp, headers], binary)
        files = {f"sources/{name}": text.encode("utf-8") for name, text in sources.items()}
        files["modelDescription.xml"] = xml.encode("utf-8")
        files[f"binaries/{platform_folder}/{identifier}{suffix}"] = binary.read_bytes()
        files["documentation/index.html"] = _documentation(
            model, identifier, value_references(model.n_states, model.n_inputs,
                                                model.n_outputs)).encode("utf-8")
        fmu_path = out_dir / f"{identifier}.fmu"
        _write_zip(fmu_path, files)
    return fmu_path
