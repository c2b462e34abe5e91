"""The connected system as an SSP 1.0 package, simulated by ``fmpy.ssp``.

``write_ssp(fmus, detector, scenario, out_path)`` writes ``<name>.ssp``: a zip with
``SystemStructure.ssd``, the plant FMU, the filter FMU and a third, tiny pythonfmu
FMU ``ScenarioSource`` in ``resources/``, plus the plant's parameter values
(``resources/plant.ssv``: fault, perturbed A and B) and ``resources/fdf_fmu_ssp.json``
(what the SSP was made from, and how its result lines up with :func:`run_cosim`).

Why a source FMU.  ``fmpy.ssp.simulation.simulate_ssp`` (fmpy 0.3.32, read from its
source) has no tables or signal generators: its ``input=`` argument only feeds
*top-level system* connectors from Python functions, and a sensor-noise sum needs a
block anyway.  So the commands and the noise come from ``ScenarioSource``, which
replays the scenario's ``u_k`` and ``noise_k`` from a JSON table in its resources:

* ``u[j]`` — the command on the FMI clock: after ``doStep(t, h)`` the value at
  ``t + h`` (at initialisation the value at the start time; zero before the table,
  the last row after it).
* ``u_sampled[j]``, ``y[k]`` — a data-acquisition stage: at ``doStep(t, h)`` it
  samples its input ``y_true[k]`` (wired to ``plant.y[k]``), adds ``noise(t)`` and
  publishes ``y = y_true + noise`` together with the command ``u(t)`` of the same
  instant.  It is only wired in when the scenario has noise.

fmpy's SSP master, read from ``fmpy/ssp/simulation.py``, and what it implies:

1. every connector starts at 0.0 and the FMUs' initial outputs are never read;
2. each step it sets every component's inputs from the connector values, calls
   ``doStep`` on every component, reads their outputs, and only then copies outputs
   to inputs along the connections — a Jacobi scheme: what a component receives in a
   step is what its source published at the end of the previous one;
3. parameter bindings in the SSD are parsed but not applied; only the
   ``parameter_set=`` argument is (by ``"<component>.<variable>"`` name), so
   :func:`simulate_ssp_scenario` collects the SSD's bindings and passes them;
4. time advances by repeated ``time += step_size``.

Because of (1) the system starts one step early, at ``t = -h``: that step is a rest
step (commands zero, plant at rest), after which the source's ``u`` at the end of
each step is exactly the command the plant must hold over the next one, and the
plant's output at the end of a step is the measurement at the next sample time
(a plant FMU output after ``doStep`` to ``t_{k+1}`` is ``y(t_{k+1})``).  So:

* **noise-free scenario** (layout ``"direct"``): ``plant.y -> filter.y`` and
  ``source.u -> plant.u, filter.u``.  In the step at ``t_k`` the filter gets
  ``(u_k, y_k)``, exactly what :func:`fdf_fmu.masters.fmpy_master.run_cosim` gives it; it has seen
  one extra all-zero sample at ``t = -h`` first (the kernel starts from zero, so a
  zero sample leaves it at zero) and reports times on the master's clock, so its
  outputs at ``t_k`` are run_cosim's outputs at ``t_k``.  No lag.
* **noisy scenario** (layout ``"daq"``): ``plant.y -> source.y_true``,
  ``source.y -> filter.y``, ``source.u_sampled -> filter.u``, ``source.u ->
  plant.u``.  The noise sum is a block between the plant and the filter, and under
  a Jacobi master every block in a path adds one communication step: the filter
  processes sample ``k`` in the step at ``t_{k+1}``.  Its outputs after that step
  equal run_cosim's outputs of step ``k``, and the times it reports (detection,
  isolation, residual time) are run_cosim's plus ``h``.  A Gauss-Seidel master
  stepping source, plant and filter in that order would not have this lag; fmpy's
  has it for any component order.

The plant's fault onset is compared with fmpy's accumulated time (4), which can
differ from ``k h`` by a few ulps; an onset on a grid point then falls a few
femtoseconds inside a step and the plant FMU splits that step exactly, which
changes the result at round-off level (~1e-14 relative) only.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..detector import Detector
from ..errors import BundleError, SSPError
from ..flight import FlightResult, Scenario, scenario_setup
from ..fmu.build import run_pythonfmu_builder
from .fmpy_master import FMUPaths
from .record import flight_result, plant_start_values

__all__ = ["write_ssp", "simulate_ssp_scenario", "run_ssp", "build_source_fmu", "SSPError",
           "SOURCE_TABLE", "SSP_INFO"]

SOURCE_TABLE = "scenario_table.json"
"""Name of the source FMU's table in its ``resources``."""

SSP_INFO = "resources/fdf_fmu_ssp.json"
"""What the SSP was built from and how its result aligns with run_cosim."""


_NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
}



# ---------------------------------------------------------------- source FMU

_SOURCE_SLAVE = '''\
"""pythonfmu slave of ScenarioSource: replays surface commands and sensor noise.

Generated by fdf_fmu.masters.ssp.  The table (resources/{table}) holds the start time t0,
the step h, the commands u[k][j] and the noise n[k][i] of the samples t_k = t0 + k h.
Outputs: u[j] is the command at the current communication point (after doStep(t, h):
at t + h); u_sampled[j] and y[i] are a data-acquisition stage: at doStep(t, h) they
take the command u(t) and y_true[i] + n(t) (y_true held over the step).  Zero before
the table, the last row after it.  No numpy: the table is plain lists.
"""

import json
from pathlib import Path

from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real


class ScenarioSource(Fmi2Slave):
    author = "fdf-fmu"
    description = "Replays a scenario's surface commands and sensor noise (table in resources)"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        table = json.loads((Path(self.resources) / "{table}").read_text(encoding="utf-8"))
        self._t0 = float(table["t0"])
        self._h = float(table["h"])
        self._u = table["u"]
        self._n = table["noise"]
        self._m = len(self._u[0])
        self._p = len(self._n[0])
        self._vals = [0.0] * (2 * self._m + 2 * self._p)
        m, p = self._m, self._p
        self._o_u, self._o_us, self._o_yt, self._o_y = 0, m, 2 * m, 2 * m + p

        def reg(name, offset, causality, description):
            if causality == "input":
                kw = dict(causality=Fmi2Causality.input, variability=Fmi2Variability.continuous)
            else:
                kw = dict(causality=Fmi2Causality.output, variability=Fmi2Variability.discrete,
                          initial=Fmi2Initial.exact)
            self.register_variable(Real(name, description=description,
                                        getter=lambda i=offset: self._vals[i],
                                        setter=lambda x, i=offset: self._set(i, x), **kw),
                                   nested=False)

        for j in range(m):
            reg(f"u[{{j + 1}}]", self._o_u + j, "output",
                f"Surface command {{j + 1}} at the current communication point")
        for j in range(m):
            reg(f"u_sampled[{{j + 1}}]", self._o_us + j, "output",
                f"Surface command {{j + 1}} sampled with y at the start of the last step")
        for i in range(p):
            reg(f"y_true[{{i + 1}}]", self._o_yt + i, "input",
                f"Noise-free measurement {{i + 1}} (the plant output)")
        for i in range(p):
            reg(f"y[{{i + 1}}]", self._o_y + i, "output",
                f"Measurement {{i + 1}}: y_true + sensor noise, sampled at the start of the last step")

    def _set(self, i, x):
        self._vals[i] = float(x)

    def _row(self, table, t, width):
        k = round((t - self._t0) / self._h)
        if k < 0:
            return [0.0] * width
        return table[min(k, len(table) - 1)]

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._vals[0:self._m] = self._row(self._u, float(start_time), self._m)

    def do_step(self, current_time, step_size):
        t = float(current_time)
        m, p, v = self._m, self._p, self._vals
        v[self._o_us:self._o_us + m] = self._row(self._u, t, m)
        noise = self._row(self._n, t, p)
        v[self._o_y:self._o_y + p] = [v[self._o_yt + i] + noise[i] for i in range(p)]
        v[self._o_u:self._o_u + m] = self._row(self._u, t + float(step_size), m)
        return True
'''


def build_source_fmu(t0: float, h: float, U, noise, out_dir) -> Path:
    """Build ``ScenarioSource.fmu`` replaying commands ``U`` (N, m) and noise (N, p).

    The slave script gets a module name derived from its content and table (two
    pythonfmu FMUs whose scripts share a name share one module in a process).

    Returns
    -------
    Path
    """
    U = np.asarray(U, float)
    noise = np.asarray(noise, float)
    if U.ndim != 2 or noise.ndim != 2 or len(U) != len(noise) or len(U) == 0:
        raise SSPError(f"U {U.shape} and noise {noise.shape} must be (N, m), (N, p), N >= 1")
    table = json.dumps({"t0": float(t0), "h": float(h), "u": U.tolist(), "noise": noise.tolist()})
    source = _SOURCE_SLAVE.format(table=SOURCE_TABLE)
    tag = hashlib.sha256(source.encode() + b"\0" + table.encode()).hexdigest()[:16]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="fdf_fmu_source_") as tmp:
        tmp = Path(tmp)
        (tmp / "res").mkdir()
        (tmp / "res" / SOURCE_TABLE).write_text(table, encoding="utf-8")
        script = tmp / "script" / f"fdf_scenario_source_{tag}.py"
        script.parent.mkdir()
        script.write_text(source, encoding="utf-8")
        try:
            built = run_pythonfmu_builder(script, [tmp / "res" / SOURCE_TABLE], tmp / "out",
                                          canHandleVariableCommunicationStepSize=True)
        except BundleError as exc:
            raise SSPError(str(exc)) from None
        target = out_dir / "ScenarioSource.fmu"
        shutil.copyfile(built, target)
    return target


# ---------------------------------------------------------------- SSD writing

def _model_variables(fmu: Path):
    from fmpy import read_model_description
    return read_model_description(str(fmu), validate=False).modelVariables


def _connector(name: str, kind: str, vtype: str) -> str:
    return (f'        <ssd:Connector name={quoteattr(name)} kind="{kind}">'
            f'<ssc:{vtype}/></ssd:Connector>')


def _component(name: str, source: str, connectors: list[str], bindings: str = "") -> str:
    return (f'    <ssd:Component name="{name}" type="application/x-fmu-sharedlibrary" '
            f'source="{source}">\n      <ssd:Connectors>\n' + "\n".join(connectors)
            + "\n      </ssd:Connectors>\n" + bindings + "    </ssd:Component>")


def _ssv(name: str, params: list[tuple[str, str, object]]) -> str:
    lines = []
    for pname, ptype, value in params:
        text = repr(float(value)) if ptype == "Real" else str(int(value))
        lines.append(f'    <ssv:Parameter name={quoteattr(pname)}><ssv:{ptype} value="{text}"/>'
                     f'</ssv:Parameter>')
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<ssv:ParameterSet xmlns:ssv="{_NS["ssv"]}" xmlns:ssc="{_NS["ssc"]}" '
            f'version="1.0" name="{name}">\n  <ssv:Parameters>\n' + "\n".join(lines)
            + "\n  </ssv:Parameters>\n</ssv:ParameterSet>\n")


def write_ssp(fmus: FMUPaths, detector: Detector, scenario: Scenario, out_path) -> Path:
    """Write the connected system (source, plant, filter) as an SSP 1.0 package.

    Parameters
    ----------
    fmus : FMUPaths
        The plant and filter FMUs, built for ``scenario.step_size`` from ``detector``.
    detector : Detector
    scenario : Scenario
        Its commands and noise are replayed by the source FMU; its fault and model
        perturbation become the plant's parameter values.
    out_path : path-like
        The ``.ssp`` file (parent folders are created).

    Returns
    -------
    Path
        ``out_path``.  Layout ``"direct"`` (noise-free) or ``"daq"`` (noisy): see the
        module docstring.
    """
    h = scenario.step_size
    t, U, noise, plant_model = scenario_setup(scenario, detector)
    model = detector.model
    m, p, N = model.n_inputs, model.n_outputs, len(t)
    noisy = bool(np.any(noise != 0))
    layout = "daq" if noisy else "direct"
    lag = 1 if noisy else 0
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory(prefix="fdf_fmu_ssp_") as tmp:
        source_fmu = build_source_fmu(0.0, h, U, noise, tmp)
        entries = {"resources/ScenarioSource.fmu": source_fmu.read_bytes()}
    plant_name = f"resources/{Path(fmus.plant).name}"
    filter_name = f"resources/{Path(fmus.filter).name}"
    if plant_name == filter_name:
        raise SSPError("plant and filter FMUs have the same file name")
    entries[plant_name] = Path(fmus.plant).read_bytes()
    entries[filter_name] = Path(fmus.filter).read_bytes()
    reals, integers = plant_start_values(scenario, plant_model, model)
    params = [(n, "Real", v) for n, v in reals.items()] + \
        [(n, "Integer", v) for n, v in integers.items()]
    entries["resources/plant.ssv"] = _ssv("plant", params).encode()

    # filter outputs: every Real/Integer/Boolean output becomes a connector (recorded)
    filter_out = [(v.name, v.type) for v in _model_variables(fmus.filter)
                  if v.causality == "output" and v.type in ("Real", "Integer", "Boolean")]
    src, plant_c, filt_c, conns = [], [], [], []

    def connect(a, ca, b, cb):
        conns.append(f'    <ssd:Connection startElement="{a}" startConnector="{ca}" '
                     f'endElement="{b}" endConnector="{cb}"/>')

    for j in range(1, m + 1):
        src.append(_connector(f"u[{j}]", "output", "Real"))
        plant_c.append(_connector(f"u[{j}]", "input", "Real"))
        filt_c.append(_connector(f"u[{j}]", "input", "Real"))
        connect("source", f"u[{j}]", "plant", f"u[{j}]")
        if noisy:
            src.append(_connector(f"u_sampled[{j}]", "output", "Real"))
            connect("source", f"u_sampled[{j}]", "filter", f"u[{j}]")
        else:
            connect("source", f"u[{j}]", "filter", f"u[{j}]")
    for i in range(1, p + 1):
        plant_c.append(_connector(f"y[{i}]", "output", "Real"))
        filt_c.append(_connector(f"y[{i}]", "input", "Real"))
        if noisy:
            src.append(_connector(f"y_true[{i}]", "input", "Real"))
            src.append(_connector(f"y[{i}]", "output", "Real"))
            connect("plant", f"y[{i}]", "source", f"y_true[{i}]")
            connect("source", f"y[{i}]", "filter", f"y[{i}]")
        else:
            connect("plant", f"y[{i}]", "filter", f"y[{i}]")
    filt_c += [_connector(n, "output", vt) for n, vt in filter_out]

    bindings = ('      <ssd:ParameterBindings>\n        <ssd:ParameterBinding '
                'source="resources/plant.ssv"/>\n      </ssd:ParameterBindings>\n')
    desc = (f"Beard-Jones fault detection filter on the {model.name} plant, scenario "
            f"{scenario.name!r}: commands and sensor noise replayed by ScenarioSource; "
            f"layout {layout!r}. Starts one rest step early (t = -h), see "
            f"{SSP_INFO}.")
    ssd = ('<?xml version="1.0" encoding="UTF-8"?>\n'
           f'<ssd:SystemStructureDescription xmlns:ssd="{_NS["ssd"]}" xmlns:ssc="{_NS["ssc"]}" '
           f'xmlns:ssv="{_NS["ssv"]}" version="1.0" name={quoteattr(out_path.stem)}>\n'
           f'  <ssd:System name="FaultDetectionLoop" description={quoteattr(desc)}>\n'
           '   <ssd:Elements>\n'
           + _component("source", "resources/ScenarioSource.fmu", src) + "\n"
           + _component("plant", plant_name, plant_c, bindings) + "\n"
           + _component("filter", filter_name, filt_c) + "\n"
           + '   </ssd:Elements>\n   <ssd:Connections>\n' + "\n".join(conns)
           + '\n   </ssd:Connections>\n  </ssd:System>\n'
           f'  <ssd:DefaultExperiment startTime="{-h!r}" stopTime="{(N + lag) * h!r}"/>\n'
           '</ssd:SystemStructureDescription>\n')
    entries["SystemStructure.ssd"] = ssd.encode()
    info = {"scenario": scenario.to_dict(), "model": model.name, "step_size": h, "steps": N,
            "start_time": -h, "layout": layout, "filter_lag_steps": lag,
            "filter_outputs": [n for n, _ in filter_out],
            "surfaces": list(detector.bank.surfaces),
            "note": "filter outputs after the fmpy.ssp step at t_(k+lag) are run_cosim's "
                    "outputs of step k; times the filter reports are run_cosim's + lag*h"}
    entries[SSP_INFO] = (json.dumps(info, indent=1) + "\n").encode()

    with zipfile.ZipFile(out_path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in ["SystemStructure.ssd"] + sorted(k for k in entries if k != "SystemStructure.ssd"):
            zi = zipfile.ZipInfo(name, date_time=(2000, 1, 1, 0, 0, 0))
            zi.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(zi, entries[name])
    return out_path


# ---------------------------------------------------------------- simulation

def _bound_parameters(ssd):
    """The SSD's parameter bindings as one fmpy ParameterSet with full names."""
    from fmpy.ssp.ssd import Component, ParameterSet, System

    merged = ParameterSet(name="bindings")

    def walk(element, path):
        for child in element.elements:
            name = path + child.name
            for binding in child.parameterBindings:
                prefix = binding.prefix or ""
                for pset in binding.parameterValues:
                    for par in pset.parameters:
                        if not par.name.startswith(prefix):
                            continue  # SSP: names without the binding's prefix are ignored
                        par.name = f"{name}.{par.name[len(prefix):]}"
                        merged.parameters.append(par)
            if isinstance(child, System):
                walk(child, name + ".")
            elif not isinstance(child, Component):
                continue

    walk(ssd.system, "")
    return merged


def run_ssp(ssp_path):
    """Simulate an SSP from :func:`write_ssp` with plain ``fmpy.ssp``: its raw rows
    (one per fmpy step, the rest step and the lag included) and the package's info."""
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import read_ssd

    ssp_path = Path(ssp_path)
    with zipfile.ZipFile(ssp_path) as zf:
        info = json.loads(zf.read(SSP_INFO))
    h, N, lag, t0 = info["step_size"], info["steps"], info["filter_lag_steps"], info["start_time"]
    ssd = read_ssd(str(ssp_path))  # validates SystemStructure.ssd against SSP 1.0
    steps = N + 1 + lag  # the rest step, the N samples, the lag
    raw = simulate_ssp(str(ssp_path), start_time=t0, stop_time=t0 + (steps - 0.5) * h,
                       step_size=h, parameter_set=_bound_parameters(ssd))
    if len(raw) != steps:
        raise SSPError(f"fmpy.ssp ran {len(raw)} steps, expected {steps}")
    return raw, info


def simulate_ssp_scenario(ssp_path, detector: Detector) -> FlightResult:
    """Simulate an SSP from :func:`write_ssp` with ``fmpy.ssp``: the flight's result.

    The rest step and the layout's lag are dropped, so that step ``k`` of the result is
    the filter's output for sample ``t_k = k h`` (what
    :func:`fdf_fmu.masters.fmpy_master.run_cosim` records in step ``k``); the times the
    filter reports are on fmpy's clock (``lag`` steps later in the ``daq`` layout).

    Parameters
    ----------
    ssp_path : path-like
    detector : Detector
        The detector the SSP's filter FMU was built from.

    Returns
    -------
    FlightResult
    """
    raw, info = run_ssp(ssp_path)
    rows = raw[1 + info["filter_lag_steps"]:]
    values = {name[len("filter."):]: np.asarray(rows[name])
              for name in raw.dtype.names if name.startswith("filter.")}
    sc = Scenario(**info["scenario"])
    t, U, noise, _ = scenario_setup(sc, detector)
    return flight_result(sc, detector, t, U, np.full((len(t), detector.model.n_outputs), np.nan),
                         values)
