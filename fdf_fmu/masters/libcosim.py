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

libcosim hands each ``doStep`` a step size converted from integer nanoseconds, 0.01
only up to an ulp; the kernel treats a step within 1e-9 of a known one as that step
(:mod:`fdf_fmu.runtime`), so both importers run the same design.
"""

from __future__ import annotations

import numpy as np

from ..detector import Detector
from ..errors import LibcosimError
from ..flight import FlightResult, Scenario, scenario_setup
from .fmpy_master import FMUPaths
from .record import OutputTable, flight_result, plant_start_values, recorded_outputs

__all__ = ["run_libcosim", "LibcosimError", "NANOSECONDS"]

NANOSECONDS = 1_000_000_000


def _to_ns(seconds: float) -> int:
    ns = int(round(seconds * NANOSECONDS))
    if ns <= 0 or abs(ns / NANOSECONDS - seconds) > 1e-12 * max(1.0, seconds):
        raise LibcosimError(f"step {seconds!r} s is not a positive whole number of nanoseconds")
    return ns


def run_libcosim(scenario: Scenario, detector: Detector, fmus: FMUPaths, *,
                 connect_measurements: bool | None = None,
                 log_level: str = "warning") -> FlightResult:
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
    FlightResult
        As every master's; ``y`` holds the measurements the filter was given (the plant
        outputs libcosim's observer saw at ``t_k``, plus the noise).

    Raises
    ------
    LibcosimError
        libcosim refused to load an FMU, set a value or step.
    """
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    log_output_level(getattr(CosimLogLevel, log_level.upper()))
    t, U, noise, plant_model = scenario_setup(scenario, detector)
    noisy = bool(np.any(noise != 0))
    if connect_measurements is None:
        connect_measurements = not noisy
    if connect_measurements and noisy:
        raise LibcosimError("a connection plant.y -> filter.y cannot add sensor noise; "
                            "use connect_measurements=False for a noisy scenario")
    run = _Execution(fmus, _to_ns(scenario.step_size))
    run.start_values(*plant_start_values(scenario, plant_model, detector.model))
    if connect_measurements:
        run.connect_measurements()
    Y, table = run.fly(U, noise, detector.model, override_y=not connect_measurements)
    return flight_result(scenario, detector, t, U, Y, table.columns())


class _Execution:
    """A libcosim execution of the plant and the filter, with an override manipulator
    and a last-value observer."""

    def __init__(self, fmus: FMUPaths, h_ns: int):
        from fmpy import read_model_description
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimManipulator import CosimManipulator
        from libcosimpy.CosimObserver import CosimObserver
        from libcosimpy.CosimSlave import CosimLocalSlave
        self.pvr = {v.name: v for v in read_model_description(str(fmus.plant),
                                                              validate=False).modelVariables}
        self.fvars = read_model_description(str(fmus.filter), validate=False).modelVariables
        self.fvr = {v.name: v for v in self.fvars}
        self.ex = CosimExecution.from_step_size(step_size=h_ns)
        self.h = h_ns / NANOSECONDS
        self.plant = self.ex.add_local_slave(local_slave=CosimLocalSlave(
            fmu_path=str(fmus.plant), instance_name="plant"))
        self.filt = self.ex.add_local_slave(local_slave=CosimLocalSlave(
            fmu_path=str(fmus.filter), instance_name="filter"))
        if self.plant < 0 or self.filt < 0:
            raise LibcosimError(f"libcosim could not load the FMUs (slave indices "
                                f"{self.plant}, {self.filt})")
        self.manip = CosimManipulator.create_override()
        self.ex.add_manipulator(manipulator=self.manip)
        self.obs = CosimObserver.create_last_value()
        self.ex.add_observer(observer=self.obs)

    def start_values(self, reals: dict, integers: dict) -> None:
        for name, value in reals.items():
            if not self.ex.real_initial_value(self.plant, self.pvr[name].valueReference, value):
                raise LibcosimError(f"libcosim refused the plant's initial value {name} = {value}")
        for name, value in integers.items():
            if not self.ex.integer_initial_value(self.plant, self.pvr[name].valueReference,
                                                 int(value)):
                raise LibcosimError(f"libcosim refused the plant's initial value {name} = {value}")

    def _vrs(self, table, prefix, n):
        return [table[f"{prefix}[{k + 1}]"].valueReference for k in range(n)]

    def connect_measurements(self) -> None:
        p = sum(1 for n in self.pvr if n.startswith("y["))
        for a, b in zip(self._vrs(self.pvr, "y", p), self._vrs(self.fvr, "y", p)):
            if self.ex.connect_real_variables(self.plant, a, self.filt, b) is False:
                raise LibcosimError("libcosim refused the connection plant.y -> filter.y")

    def fly(self, U, noise, model, *, override_y: bool):
        """Step the execution over the flight; the measurements and the filter outputs."""
        N, m = U.shape
        p = model.n_outputs
        pu, py = self._vrs(self.pvr, "u", m), self._vrs(self.pvr, "y", p)
        fu, fy = self._vrs(self.fvr, "u", m), self._vrs(self.fvr, "y", p)
        outputs = recorded_outputs(self.fvars)
        table = OutputTable([v.name for vs in outputs.values() for v in vs])
        Y = np.empty((N, p))
        for k in range(N):
            ok = self.manip.slave_real_values(self.plant, pu, list(U[k])) and \
                self.manip.slave_real_values(self.filt, fu, list(U[k]))
            # libcosim initialises the slaves inside the first step(), so there is no
            # observed value yet: the plant FMU starts at rest (x0 = 0), y_0 = D u_0
            yk = model.D @ U[0] if k == 0 else np.array(self.obs.last_real_values(self.plant, py))
            Y[k] = yk + noise[k]
            if override_y:
                ok = ok and self.manip.slave_real_values(self.filt, fy, list(Y[k]))
            if not ok:
                raise LibcosimError(f"libcosim refused an override before step {k}")
            if not self.ex.step():
                raise LibcosimError(f"libcosim step {k} (t = {k * self.h}) failed: "
                                    f"{self.ex.status()}")
            table.append(self._read(outputs))
        return Y, table

    def _read(self, outputs) -> dict:
        read = {"Real": self.obs.last_real_values, "Integer": self.obs.last_integer_values,
                "Boolean": self.obs.last_boolean_values}
        values = {}
        for vtype, vs in outputs.items():
            if vs:
                got = read[vtype](self.filt, [v.valueReference for v in vs])
                values.update({v.name: x for v, x in zip(vs, got)})
        return values
