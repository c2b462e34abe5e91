"""A second, independent FMI importer: libcosim (Open Simulation Platform) via ``libcosimpy``.

``run_libcosim(scenario, detector, fmus)`` runs the plant FMU and the filter FMU in a
libcosim execution (libcosim's own fixed-step master, FMU loading through FMI Library,
slaves stepped on worker threads) with

* the connections ``plant.y[k] -> filter.y[k]`` (``cosim_execution_connect_real_variables``)
  when the scenario is noise-free;
* the surface commands ``u_k`` given to ``plant.u`` and ``filter.u`` before every step
  through libcosim's override manipulator;
* with sensor noise, the noisy measurement given to ``filter.y`` by the same override
  manipulator: libcosim's C API has no additive modifier (an override replaces a
  value), so Python is the sensor, as in :func:`fdf_fmu.masters.fmpy_master.run_cosim`: it reads
  ``plant.y`` with a last-value observer and overrides ``filter.y`` with
  ``y_k + noise_k``; ``plant.y -> filter.y`` is then not connected (an override
  would replace the connected value anyway).

libcosim's master, and the alignment.  Times are integer nanoseconds (``h = 0.01``
is ``10_000_000``; a float ``1e-3`` given as a step would become 0).  libcosim
propagates the FMUs' initial outputs along the connections during initialisation,
then per step: the manipulators act (``step_commencing``: the override values are
set), every slave does ``doStep(t_k, h)`` (Jacobi, in parallel), and only then are
outputs copied along the connections.  The filter therefore gets in the step at
``t_k`` the plant output published at the end of the previous step (at
initialisation for ``k = 0``), i.e. ``y(t_k)``: the same pair ``(u_k, y_k)`` that
run_cosim's Gauss-Seidel-like order gives it, with **no** lag.  The last-value
observer read after ``step()`` returns the filter's outputs of that step.

Measured limit of the agreement (not libcosim's fault, not fixable here): libcosim
passes each ``doStep`` a step size converted from integer nanoseconds, which is 0.01
only up to an ulp (0.009999999999999998, 0.010000000000000002, ...).  The filter
kernel then redesigns its bank for that ``h`` (``runtime/kernel.py``
``_discretisation`` -> ``design_bank``), and the design at ``h = 0.01 +- 1 ulp`` has a
first-filter gain 3.6 % away from the shipped ``h = 0.01`` design.  The change lies in
the design freedom that only shapes the noise response: residual measures, thresholds,
alarms, detection, isolation and the degree estimate agree with fmpy to ~1e-13, while
in a noisy run the raw residual vector differs by ~0.75 % (the eq. 20 estimate by
7e-6, purities of the first filter's surfaces by up to 0.1).  Noise-free, everything
agrees to ~1e-13.
"""

from __future__ import annotations

import numpy as np

from .fmpy_master import FMU_SIGNALS, FMUPaths
from ..detector import Detector
from ..flight import Scenario, scenario_setup
from ..errors import LibcosimError

__all__ = ["run_libcosim", "libcosim_available", "LibcosimError", "NANOSECONDS"]

NANOSECONDS = 1_000_000_000

NO_ESTIMATE = -1.0
NOT_DETECTED = -1.0



def libcosim_available() -> tuple[bool, str]:
    """(True, "") if libcosimpy imports and its native library loads, else (False, why)."""
    try:
        from libcosimpy.CosimExecution import CosimExecution
        ex = CosimExecution.from_step_size(step_size=1_000_000)
        del ex
    except Exception as exc:  # ImportError, OSError from the native library
        return False, f"{type(exc).__name__}: {exc}"
    return True, ""


def _to_ns(seconds: float) -> int:
    ns = int(round(seconds * NANOSECONDS))
    if ns <= 0 or abs(ns / NANOSECONDS - seconds) > 1e-12 * max(1.0, seconds):
        raise LibcosimError(f"step {seconds!r} s is not a positive whole number of nanoseconds")
    return ns


def _plant_start_values(sc: Scenario, plant_model, detector: Detector):
    model = detector.model
    real = {}
    for i in range(model.n_states):
        for j in range(model.n_states):
            real[f"A[{i + 1},{j + 1}]"] = float(plant_model.A[i, j])
        for j in range(model.n_inputs):
            real[f"B[{i + 1},{j + 1}]"] = float(plant_model.B[i, j])
    faulty = sc.fault_surface is not None and sc.fault_degree > 0
    real["fault_degree"] = float(sc.fault_degree) if faulty else 0.0
    real["fault_onset_time"] = float(sc.fault_onset) if faulty else 0.0
    surface = model.input_index(sc.fault_surface) + 1 if faulty else 0
    return real, {"fault_surface": surface}


def run_libcosim(scenario: Scenario, detector: Detector, fmus: FMUPaths, *,
                 connect_measurements: bool | None = None, log_level: str = "warning") -> dict:
    """Run one flight through the plant FMU and the filter FMU in libcosim.

    Parameters
    ----------
    scenario : Scenario
    detector : Detector
    fmus : FMUPaths
        Built for ``scenario.step_size`` from ``detector``.
    connect_measurements : bool, optional
        Connect ``plant.y -> filter.y`` in libcosim (default: when the scenario is
        noise-free).  With noise this must be False: the noisy value is set by override.

    Returns
    -------
    dict
        ``time`` (N,), ``y`` (the plant outputs libcosim's observer saw at ``t_k``,
        noise-free), and the filter outputs under the :data:`FMU_SIGNALS` names
        (``fault_degree*`` -1 -> NaN, ``alarm``/``fault_detected`` bool), plus
        ``detection_time``, ``isolation_time``, ``residual_time`` per step as the
        filter reports them.

    Raises
    ------
    LibcosimError
        libcosim refused to load an FMU, set a value or step.
    """
    from fmpy import read_model_description
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

    log_output_level(getattr(CosimLogLevel, log_level.upper()))
    h = scenario.step_size
    h_ns = _to_ns(h)
    t, U, noise, plant_model = scenario_setup(scenario, detector)
    model = detector.model
    m, p, N = model.n_inputs, model.n_outputs, len(t)
    noisy = bool(np.any(noise != 0))
    if connect_measurements is None:
        connect_measurements = not noisy
    if connect_measurements and noisy:
        raise LibcosimError("a connection plant.y -> filter.y cannot add sensor noise; "
                            "use connect_measurements=False for a noisy scenario")

    pvr = {v.name: v for v in read_model_description(str(fmus.plant), validate=False).modelVariables}
    fvars = read_model_description(str(fmus.filter), validate=False).modelVariables
    fvr = {v.name: v for v in fvars}

    ex = CosimExecution.from_step_size(step_size=h_ns)
    plant = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(fmus.plant),
                                                           instance_name="plant"))
    filt = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(fmus.filter),
                                                          instance_name="filter"))
    if plant < 0 or filt < 0:
        raise LibcosimError(f"libcosim could not load the FMUs (slave indices {plant}, {filt})")
    real, integer = _plant_start_values(scenario, plant_model, detector)
    for name, value in real.items():
        if not ex.real_initial_value(plant, pvr[name].valueReference, value):
            raise LibcosimError(f"libcosim refused the plant's initial value {name} = {value}")
    for name, value in integer.items():
        if not ex.integer_initial_value(plant, pvr[name].valueReference, int(value)):
            raise LibcosimError(f"libcosim refused the plant's initial value {name} = {value}")

    py = [pvr[f"y[{k + 1}]"].valueReference for k in range(p)]
    pu = [pvr[f"u[{j + 1}]"].valueReference for j in range(m)]
    fu = [fvr[f"u[{j + 1}]"].valueReference for j in range(m)]
    fy = [fvr[f"y[{k + 1}]"].valueReference for k in range(p)]
    if connect_measurements:
        for a, b in zip(py, fy):
            if ex.connect_real_variables(plant, a, filt, b) is False:
                raise LibcosimError("libcosim refused the connection plant.y -> filter.y")

    manip = CosimManipulator.create_override()
    ex.add_manipulator(manipulator=manip)
    obs = CosimObserver.create_last_value()
    ex.add_observer(observer=obs)

    q = len(detector.bank.surfaces)
    groups = {}
    for key in FMU_SIGNALS:
        names = [f"{key}[{i + 1}]" for i in range(q if key != "residual" else 10 ** 6)]
        if key in fvr:
            groups[key] = [fvr[key]]
        else:
            vs = []
            for n in names:
                if n not in fvr:
                    break
                vs.append(fvr[n])
            if vs:
                groups[key] = vs
    for key in ("detection_time", "isolation_time", "residual_time"):
        groups[key] = [fvr[key]]
    by_type: dict[str, list[int]] = {"Real": [], "Integer": [], "Boolean": []}
    for vs in groups.values():
        for v in vs:
            by_type[v.type].append(v.valueReference)
    rec = {key: np.empty((N, len(vs))) for key, vs in groups.items()}
    Y = np.empty((N, p))
    pos = {}
    for key, vs in groups.items():
        pos[key] = [(v.type, by_type[v.type].index(v.valueReference)) for v in vs]

    for k in range(N):
        ok = manip.slave_real_values(plant, pu, list(U[k])) and \
            manip.slave_real_values(filt, fu, list(U[k]))
        if k == 0:
            # libcosim initialises the slaves inside the first step(), so there is no
            # observed value yet: the plant FMU starts at rest (x0 = 0), y_0 = D u_0
            yk = model.D @ U[0]
        else:
            yk = np.array(obs.last_real_values(plant, py))
        Y[k] = yk
        if not connect_measurements:
            ok = ok and manip.slave_real_values(filt, fy, list(yk + noise[k]))
        if not ok:
            raise LibcosimError(f"libcosim refused an override before step {k}")
        if not ex.step():
            st = ex.status()
            raise LibcosimError(f"libcosim step {k} (t = {k * h}) failed: {st}")
        vals = {"Real": obs.last_real_values(filt, by_type["Real"]) if by_type["Real"] else [],
                "Integer": obs.last_integer_values(filt, by_type["Integer"]) if by_type["Integer"] else [],
                "Boolean": obs.last_boolean_values(filt, by_type["Boolean"]) if by_type["Boolean"] else []}
        for key, where in pos.items():
            rec[key][k] = [vals[vt][i] for vt, i in where]
    del manip, obs, ex

    out = {"time": t, "y": Y}
    for key, arr in rec.items():
        if arr.shape[1] == 1 and key in ("input_measure", "fault_detected", "isolated_surface",
                                           "detection_time", "isolation_time", "residual_time"):
            arr = arr[:, 0]
        out[key] = arr
    for key in ("fault_degree", "fault_degree_std", "fault_degree_paper"):
        if key in out:
            out[key] = np.where(out[key] == NO_ESTIMATE, np.nan, out[key])
    for key in ("detection_time", "isolation_time"):
        out[key] = np.where(out[key] == NOT_DETECTED, np.nan, out[key])
    for key in ("alarm", "fault_detected"):
        if key in out:
            out[key] = out[key].astype(bool)
    for key in ("isolated_surface", "fault_degree_status"):
        if key in out:
            out[key] = out[key].astype(int)
    return out
