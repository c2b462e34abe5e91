"""FMU co-simulation: the plant FMU and the filter FMU connected by an fmpy master.

The master loop for one communication step ``[t_k, t_k + h)``::

    plant.u   <- u_k                      (held over the step: zero-order hold)
    y_k       <- plant.y + noise_k        (measurement at t_k, seeded noise added here)
    filter.u  <- u_k ; filter.y <- y_k ; filter.doStep(t_k, h)   -> outputs refer to t_k
    plant.doStep(t_k, h)

which is exactly what the in-process simulation does, so the two agree to round-off
with the co-simulation plant.  With the model-exchange plant, fmpy's CVode integrates
the plant first (inputs piecewise constant, an event at every step) and the filter FMU
then runs on its sampled outputs; the agreement is then the solver's tolerance.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..detector import Detector
from ..runtime import build_spec
from ..flight import FlightSummary, Scenario, FlightResult, scenario_setup
from ..errors import CosimError

__all__ = ["FMUPaths", "build_fmus", "run_cosim", "CosimError", "FMU_SIGNALS",
           "signal_differences"]

#: Signals the filter FMU exposes (the others of the kernel stay inside it).
FMU_SIGNALS = ("residual", "residual_measure", "threshold", "alarm", "purity", "input_measure",
               "fault_detected", "isolated_surface", "fault_degree", "fault_degree_std",
               "fault_degree_status", "fault_degree_paper")


def signal_differences(a: FlightResult, b: FlightResult) -> dict:
    """Largest absolute difference per :data:`FMU_SIGNALS` between two results of the
    same flight (NaN on both sides counts as equal, on one side only as ``inf``)."""
    out = {}
    for name in FMU_SIGNALS:
        x = np.asarray(a.signals[name], float)
        y = np.asarray(b.signals[name], float)
        d = np.where(np.isnan(x) & np.isnan(y), 0.0, np.abs(x - y))
        d = np.where(np.isnan(d), np.inf, d)
        out[name] = float(d.max()) if d.size else 0.0
    return out



@dataclass(frozen=True)
class FMUPaths:
    plant: Path
    filter: Path


def build_fmus(detector: Detector, h: float, out_dir, *, plant_identifier=None,
               filter_identifier="FaultDetectionFilter") -> FMUPaths:
    """Build the plant FMU (C, ME + CS) and the filter FMU (pythonfmu, CS) for step ``h``."""
    from ..fmu import build_filter_fmu
    from ..fmu.plant import build_plant_fmu
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = build_spec(detector.model, detector.bank, detector.settings, h)
    filt = build_filter_fmu(json.loads(json.dumps(spec)), out, model_identifier=filter_identifier)
    plant = build_plant_fmu(detector.model, out, model_identifier=plant_identifier)
    return FMUPaths(Path(plant), Path(filt))


_BUILT: dict = {}


def _cached_fmus(detector: Detector, h: float) -> FMUPaths:
    """FMUs built once per (detector, h) in a temporary folder of this process."""
    # the spec is a function of these, so they key the cache without designing twice
    inputs = {"model": detector.model.to_dict(), "bank": detector.bank.to_dict(),
              "settings": detector.settings.to_dict(), "h": float(h)}
    key = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()
    if key not in _BUILT or not _BUILT[key].filter.is_file():
        d = Path(tempfile.mkdtemp(prefix="fdf_fmu_cosim_"))
        _BUILT[key] = build_fmus(detector, h, d)
    return _BUILT[key]


class _Instance:
    """An fmpy FMU2Slave with its variables by name and a logger that keeps the FMU's
    messages (so an error can be reported with the FMU's own reason)."""

    def __init__(self, path: Path, name: str):
        import fmpy
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackLoggerTYPE)
        self.md = read_model_description(str(path))
        self.dir = extract(str(path))
        self.messages: list[str] = []

        def logger(component, instance, status, category, message):
            self.messages.append(f"[{(category or b'').decode(errors='replace')}] "
                                 f"{(message or b'').decode(errors='replace')}")

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
        self._callbacks = cb  # the ctypes callbacks must outlive the instance
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.dir,
                             modelIdentifier=self.md.coSimulation.modelIdentifier,
                             instanceName=name)
        self.fmu.instantiate(callbacks=cb, loggingOn=True)

    def call(self, what, *args):
        from fmpy.fmi1 import FMICallException
        try:
            return getattr(self.fmu, what)(*args)
        except FMICallException as exc:
            raise CosimError(f"{self.md.modelName}.{what} failed ({exc}); FMU log: "
                             + " | ".join(self.messages[-5:])) from None

    def close(self):
        try:
            self.fmu.terminate()
        except Exception:  # a failed FMU may refuse terminate; free it regardless
            pass
        self.fmu.freeInstance()
        shutil.rmtree(self.dir, ignore_errors=True)


def _plant_parameters(sc: Scenario, plant_model, detector: Detector):
    model = detector.model
    names, values = [], []
    for i in range(model.n_states):
        for j in range(model.n_states):
            names.append(f"A[{i + 1},{j + 1}]")
            values.append(plant_model.A[i, j])
        for j in range(model.n_inputs):
            names.append(f"B[{i + 1},{j + 1}]")
            values.append(plant_model.B[i, j])
    faulty = sc.fault_surface is not None and sc.fault_degree > 0
    names += ["fault_degree", "fault_onset_time"]
    values += [sc.fault_degree if faulty else 0.0, sc.fault_onset if faulty else 0.0]
    return names, values, (model.input_index(sc.fault_surface) + 1 if faulty else 0)


def _plant_outputs_me(path: Path, sc: Scenario, t, U, plant_model, detector, rtol):
    """Plant outputs at the grid times from the model-exchange plant under CVode."""
    from fmpy import simulate_fmu
    m = detector.model.n_inputs
    h = sc.step_size
    rows = []
    t_end = np.append(t, len(t) * h)
    for k in range(len(t)):  # piecewise constant: both ends of every hold interval
        rows.append((t_end[k], *U[k]))
        rows.append((t_end[k + 1], *U[k]))
    sig = np.array(rows, dtype=[("time", float)] + [(f"u[{j + 1}]", float) for j in range(m)])
    names, values, surface = _plant_parameters(sc, plant_model, detector)
    start = dict(zip(names, values))
    start["fault_surface"] = surface
    res = simulate_fmu(str(path), fmi_type="ModelExchange", solver="CVode",
                       relative_tolerance=rtol, stop_time=float(t[-1] + h), output_interval=h,
                       input=sig, start_values=start,
                       output=[f"y[{k + 1}]" for k in range(detector.model.n_outputs)])
    Y = np.column_stack([res[f"y[{k + 1}]"] for k in range(detector.model.n_outputs)])
    out = np.empty((len(t), Y.shape[1]))
    for k, tk in enumerate(t):  # at a switching instant take the row after the switch
        idx = np.flatnonzero(np.isclose(res["time"], tk, rtol=0, atol=1e-9 * max(1, h)))
        out[k] = Y[idx[-1]]
    return out


def run_cosim(sc: Scenario, detector: Detector, *, fmu_dir=None, fmus: FMUPaths | None = None,
              plant_interface: str = "CoSimulation", rtol: float = 1e-8) -> FlightResult:
    """Run one flight through the plant FMU and the filter FMU with fmpy.

    Parameters
    ----------
    sc : Scenario
    detector : Detector
    fmu_dir : path, optional
        Build the FMUs there (default: a per-process cache in a temporary folder).
    fmus : FMUPaths, optional
        Use these FMUs (built for ``sc.step_size`` from ``detector``).
    plant_interface : {"CoSimulation", "ModelExchange"}
        The plant's FMI interface; ModelExchange runs under fmpy's CVode with ``rtol``.

    Returns
    -------
    FlightResult
        Same summary keys as :func:`fdf_fmu.masters.inprocess.run_scenario`; ``signals`` holds
        :data:`FMU_SIGNALS` (what the filter FMU exposes) and ``x`` is NaN (the plant
        state stays inside the plant FMU).

    Raises
    ------
    CosimError
        An FMU call failed; the message includes the FMU's log.
    """
    if plant_interface not in ("CoSimulation", "ModelExchange"):
        raise ValueError(f"plant_interface must be 'CoSimulation' or 'ModelExchange', "
                         f"got {plant_interface!r}")
    h = sc.step_size
    t, U, noise, plant_model = scenario_setup(sc, detector)
    if fmus is None:
        fmus = build_fmus(detector, h, fmu_dir) if fmu_dir is not None else _cached_fmus(detector, h)
    model = detector.model
    N = len(t)
    filt = _Instance(fmus.filter, "filter")
    plant = None
    try:
        if plant_interface == "ModelExchange":
            Y_clean = _plant_outputs_me(fmus.plant, sc, t, U, plant_model, detector, rtol)
        else:
            plant = _Instance(fmus.plant, "plant")
            names, values, surface = _plant_parameters(sc, plant_model, detector)
            plant.call("setupExperiment", None, 0.0)
            plant.call("enterInitializationMode")
            plant.call("setReal", [plant.vr[n] for n in names], values)
            plant.call("setInteger", [plant.vr["fault_surface"]], [surface])
            plant.call("exitInitializationMode")
            vr_pu = [plant.vr[f"u[{j + 1}]"] for j in range(model.n_inputs)]
            vr_py = [plant.vr[f"y[{k + 1}]"] for k in range(model.n_outputs)]
        filt.call("setupExperiment", None, 0.0)
        filt.call("enterInitializationMode")
        filt.call("exitInitializationMode")
        vr = filt.vr
        q = len(detector.bank.surfaces)
        nres = len(detector.bank.filters) * model.n_outputs
        fu = [vr[f"u[{j + 1}]"] for j in range(model.n_inputs)]
        fy = [vr[f"y[{k + 1}]"] for k in range(model.n_outputs)]
        per = lambda name: [vr[f"{name}[{i + 1}]"] for i in range(q)]
        real_groups = {"residual": [vr[f"residual[{i + 1}]"] for i in range(nres)],
                       "residual_measure": per("residual_measure"), "threshold": per("threshold"),
                       "purity": per("purity"), "fault_degree": per("fault_degree"),
                       "fault_degree_std": per("fault_degree_std"),
                       "fault_degree_paper": per("fault_degree_paper"),
                       "scalars": [vr["input_measure"], vr["detection_time"], vr["isolation_time"],
                                   vr["residual_time"]]}
        real_vrs = [x for g in real_groups.values() for x in g]
        int_vrs = per("fault_degree_status") + [vr["isolated_surface"]]
        bool_vrs = per("alarm") + [vr["fault_detected"]]
        rec = {k: np.empty((N,) + ((nres,) if k == "residual" else (q,) if k not in
                                   ("input_measure", "fault_detected", "isolated_surface") else ()))
               for k in FMU_SIGNALS}
        Y = np.empty((N, model.n_outputs))
        summ = FlightSummary([sc], detector.bank.surfaces, U[None], t, model.input_names)
        for k in range(N):
            tk = k * h
            if plant is not None:
                plant.call("setReal", vr_pu, list(U[k]))
                yk = np.array(plant.call("getReal", vr_py)) + noise[k]
            else:
                yk = Y_clean[k] + noise[k]
            Y[k] = yk
            filt.call("setReal", fu + fy, list(U[k]) + list(yk))
            status = filt.fmu.fmi2DoStep(filt.fmu.component, tk, h, 1)
            if status != 0:
                raise CosimError(f"filter doStep(t = {tk}) returned status {status}; FMU log: "
                                 + " | ".join(filt.messages[-5:]))
            rv = np.array(filt.call("getReal", real_vrs))
            iv = filt.call("getInteger", int_vrs)
            bv = filt.call("getBoolean", bool_vrs)
            pos = 0
            for name, g in real_groups.items():
                val = rv[pos:pos + len(g)]
                pos += len(g)
                if name == "scalars":
                    rec["input_measure"][k] = val[0]
                    det_t, iso_t = val[1], val[2]
                else:
                    if name in ("fault_degree", "fault_degree_std", "fault_degree_paper"):
                        val = np.where(val == -1.0, np.nan, val)  # the FMU's "no estimate"
                    rec[name][k] = val
            rec["fault_degree_status"][k] = iv[:q]
            rec["isolated_surface"][k] = iv[q]
            rec["alarm"][k] = bv[:q]
            rec["fault_detected"][k] = bv[q]
            o = SimpleNamespace(
                residual_measure=rec["residual_measure"][k][None], threshold=rec["threshold"][k][None],
                alarm=np.array(bv[:q], bool)[None], isolated_surface=np.array([iv[q]]),
                isolation_time=np.array([np.nan if iso_t == -1.0 else iso_t]),
                detection_time=np.array([np.nan if det_t == -1.0 else det_t]),
                fault_degree=rec["fault_degree"][k][None], fault_degree_std=rec["fault_degree_std"][k][None],
                fault_degree_paper=rec["fault_degree_paper"][k][None],
                fault_degree_status=np.array(iv[:q])[None])
            summ.update(k, o)
            if plant is not None:
                plant.call("doStep", tk, h)
    finally:
        filt.close()
        if plant is not None:
            plant.close()
    rec["alarm"] = rec["alarm"].astype(bool)
    rec["fault_detected"] = rec["fault_detected"].astype(bool)
    rec["isolated_surface"] = rec["isolated_surface"].astype(int)
    rec["fault_degree_status"] = rec["fault_degree_status"].astype(int)
    return FlightResult(sc, detector.bank.surfaces, t, U, np.full((N, model.n_states), np.nan),
                            Y, rec, summ.summary(0))
