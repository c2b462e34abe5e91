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

import atexit
import hashlib
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..detector import Detector
from ..errors import CosimError
from ..flight import FlightResult, Scenario, scenario_setup
from ..flight.plant import delayed_outputs
from .fmpy_host import FmuInstance
from .record import FMU_SIGNALS, OutputTable, flight_result, plant_start_values, signal_differences

__all__ = ["FMUPaths", "build_fmus", "run_cosim", "CosimError", "FMU_SIGNALS",
           "signal_differences"]


@dataclass(frozen=True)
class FMUPaths:
    plant: Path
    filter: Path


def build_fmus(detector: Detector, h: float, out_dir, *, plant_identifier=None,
               filter_identifier="FaultDetectionFilter", reuse=False, log=None,
               native=False) -> FMUPaths:
    """Build the plant FMU (C, ME + CS) and the filter FMU (pythonfmu, CS; with
    ``native``, the generated-C one) for step ``h``.

    With ``reuse``, an FMU already in ``out_dir`` that a build would reproduce
    (:func:`~fdf_fmu.fmu.plant.plant_fmu_is_current`,
    :func:`~fdf_fmu.fmu.build.filter_fmu_is_current`,
    :func:`~fdf_fmu.fmu.native.native_fmu_is_current`: a native build for more steps,
    ``h`` among them, serves) is kept as it is.  ``log`` is told, per FMU, whether it
    was built or kept."""
    from ..fmu import build_filter_fmu
    from ..fmu.build import filter_fmu_is_current
    from ..fmu.plant import build_plant_fmu, default_model_identifier, plant_fmu_is_current
    from ..runtime import build_spec
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda _msg: None)
    def spec_at(step):
        return json.loads(json.dumps(build_spec(detector.model, detector.bank,
                                                detector.settings, step)))
    if native:
        filt = _native_filter(spec_at, h, out, reuse, say)
    else:
        spec = spec_at(h)
        filt = out / f"{filter_identifier}.fmu"
        if reuse and filter_fmu_is_current(spec, filt, model_identifier=filter_identifier):
            say(f"using {filt} (up to date)")
        else:
            say(f"building {filt}")
            filt = build_filter_fmu(spec, out, model_identifier=filter_identifier)
    plant = out / f"{plant_identifier or default_model_identifier(detector.model.name)}.fmu"
    if reuse and plant_fmu_is_current(detector.model, plant, model_identifier=plant_identifier):
        say(f"using {plant} (up to date)")
    else:
        say(f"building {plant}")
        plant = build_plant_fmu(detector.model, out, model_identifier=plant_identifier)
    return FMUPaths(Path(plant), Path(filt))


def _native_filter(spec_at, h, out, reuse, say) -> Path:
    """The native filter FMU in ``out`` for step ``h``: kept when current and shipping
    ``h``; a current one for other steps is rebuilt with ``h`` added (a user's build for
    several steps is extended, never cut to one); else built for ``h``."""
    from ..fmu.native import (NATIVE_IDENTIFIER, NativeBuildError, build_native_fmu,
                              native_fmu_is_current, native_fmu_steps, ships_step)
    filt = out / f"{NATIVE_IDENTIFIER}.fmu"
    shipped = native_fmu_steps(filt) if reuse else ()
    # one regeneration of its sources says whether it is current, for whichever steps
    current = bool(shipped) and native_fmu_is_current(spec_at, filt)
    if current and ships_step(shipped, h):
        say(f"using {filt} (up to date)")
        return filt
    if current:
        say(f"building {filt} (its steps {', '.join(f'{s:g}' for s in shipped)} s and {h:g} s)")
        try:
            return build_native_fmu(spec_at(shipped[0]), out, steps=[*shipped, h])
        except NativeBuildError:  # a step the design refuses beside the others (a delay)
            pass
    say(f"building {filt}")
    return build_native_fmu(spec_at(h), out, steps=[h])


_BUILT: dict = {}


def _cached_fmus(detector: Detector, h: float) -> FMUPaths:
    """FMUs built once per (detector, h) in a temporary folder of this process."""
    # the spec is a function of these, so they key the cache without designing twice
    inputs = {"model": detector.model.to_dict(), "bank": detector.bank.to_dict(),
              "settings": detector.settings.to_dict(), "h": float(h)}
    key = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()
    if key not in _BUILT or not _BUILT[key].filter.is_file():
        d = Path(tempfile.mkdtemp(prefix="fdf_fmu_cosim_"))
        atexit.register(shutil.rmtree, d, ignore_errors=True)  # no stray folder left
        _BUILT[key] = build_fmus(detector, h, d)
    return _BUILT[key]


def _plant_outputs_me(path: Path, sc: Scenario, t, U, reals, integers, model, rtol):
    """Plant outputs at the grid times from the model-exchange plant under CVode.

    A measurement delay in communication steps is the co-simulation plant's parameter;
    under model exchange the master applies it as that plant does: output ``j`` of the
    point ``s_j`` steps back (0 before the first: the plant at rest), then its bias."""
    from fmpy import simulate_fmu
    m, p = model.n_inputs, model.n_outputs
    h = sc.step_size
    names = [f"measurement_delay_steps[{j + 1}]" for j in range(p)]
    delay = [int(integers.get(n, 0)) for n in names]
    integers = {k: v for k, v in integers.items() if k not in names}
    bias = np.array([float(reals.get(f"sensor_bias[{j + 1}]", 0.0)) for j in range(p)])
    rows = []
    t_end = np.append(t, len(t) * h)
    for k in range(len(t)):  # piecewise constant: both ends of every hold interval
        rows.append((t_end[k], *U[k]))
        rows.append((t_end[k + 1], *U[k]))
    sig = np.array(rows, dtype=[("time", float)] + [(f"u[{j + 1}]", float) for j in range(m)])
    res = simulate_fmu(str(path), fmi_type="ModelExchange", solver="CVode",
                       relative_tolerance=rtol, stop_time=float(t[-1] + h), output_interval=h,
                       input=sig, start_values={**reals, **integers},
                       output=[f"y[{k + 1}]" for k in range(model.n_outputs)])
    Y = np.column_stack([res[f"y[{k + 1}]"] for k in range(model.n_outputs)])
    out = np.empty((len(t), Y.shape[1]))
    for k, tk in enumerate(t):  # at a switching instant take the row after the switch
        idx = np.flatnonzero(np.isclose(res["time"], tk, rtol=0, atol=1e-9 * max(1, h)))
        out[k] = Y[idx[-1]]
    if any(delay):
        out = delayed_outputs(out - bias, delay) + bias
    return out


def run_cosim(sc: Scenario, detector: Detector, *, fmu_dir=None, fmus: FMUPaths | None = None,
              plant_interface: str = "CoSimulation", rtol: float = 1e-8) -> FlightResult:
    """Run one flight through the plant FMU and the filter FMU with fmpy.

    Parameters
    ----------
    sc : Scenario
    detector : Detector
    fmu_dir : path, optional
        Build the FMUs there (default: a per-process cache in a temporary folder,
        removed at exit).
    fmus : FMUPaths, optional
        Use these FMUs (built for ``sc.step_size`` from ``detector``).
    plant_interface : {"CoSimulation", "ModelExchange"}
        The plant's FMI interface; ModelExchange runs under fmpy's CVode with ``rtol``.

    Returns
    -------
    FlightResult
        Same summary keys as :func:`fdf_fmu.masters.inprocess.run_scenario`; ``signals``
        holds what the filter FMU exposes, surfaces numbered as the model's inputs, and
        ``x`` is NaN (the plant state stays inside the plant FMU).

    Raises
    ------
    CosimError
        An FMU refused a call; the message quotes the FMU's own log.
    """
    if plant_interface not in ("CoSimulation", "ModelExchange"):
        raise CosimError(f"plant_interface must be 'CoSimulation' or 'ModelExchange', "
                         f"got {plant_interface!r}")
    h = sc.step_size
    t, U, noise, plant_model = scenario_setup(sc, detector)
    if fmus is None:
        fmus = build_fmus(detector, h, fmu_dir) if fmu_dir is not None else _cached_fmus(detector, h)
    model = detector.model
    reals, integers = plant_start_values(sc, plant_model, model)
    plant = None
    with FmuInstance(fmus.filter, "filter") as filt:
        try:
            if plant_interface == "ModelExchange":
                Y_clean = _plant_outputs_me(fmus.plant, sc, t, U, reals, integers, model, rtol)
            else:
                plant = FmuInstance(fmus.plant, "plant")
                plant.initialize(0.0, reals, integers)
            filt.initialize(0.0)
            Y, table = _loop(filt, plant, U, noise, Y_clean if plant is None else None, h)
        finally:
            if plant is not None:
                plant.close()
    return flight_result(sc, detector, t, U, Y, table.columns())


def _loop(filt: FmuInstance, plant, U, noise, Y_clean, h):
    """The master loop (module docstring); returns the measurements and the outputs."""
    N, m = U.shape
    p = noise.shape[1]
    fu = [filt.vr[f"u[{j + 1}]"] for j in range(m)]
    fy = [filt.vr[f"y[{k + 1}]"] for k in range(p)]
    outputs = filt.outputs_by_type()
    table = OutputTable([v.name for vs in outputs.values() for v in vs])
    if plant is not None:
        vr_pu = [plant.vr[f"u[{j + 1}]"] for j in range(m)]
        vr_py = [plant.vr[f"y[{k + 1}]"] for k in range(p)]
    Y = np.empty((N, p))
    for k in range(N):
        tk = k * h
        if plant is not None:
            plant.call("setReal", vr_pu, list(U[k]))
            Y[k] = np.array(plant.call("getReal", vr_py)) + noise[k]
        else:
            Y[k] = Y_clean[k] + noise[k]
        filt.call("setReal", fu + fy, list(U[k]) + list(Y[k]))
        filt.call("doStep", tk, h)
        table.append(filt.read(outputs))
        if plant is not None:
            plant.call("doStep", tk, h)
    return Y, table
