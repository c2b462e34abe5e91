"""The one path from FMU outputs to a :class:`~fdf_fmu.flight.FlightResult`, and the one
place that says what the plant FMU is given for a flight.

Every FMU master (fmpy, SSP, libcosim) records the filter FMU's outputs by name over
the flight, then calls :func:`flight_result`: the outputs are decoded by the interface
contract (:func:`~fdf_fmu.fmu.interface.decode_outputs`) and summarised by the same
:class:`~fdf_fmu.flight.FlightSummary` as the in-process run.
"""

from __future__ import annotations

import numpy as np

from ..flight import FlightResult, FlightSummary, Scenario
from ..fmu.interface import FilterOutputs, decode_outputs
from ..fmu.interface_plant import plant_parameter_values

__all__ = ["FMU_SIGNALS", "RECORDED_TYPES", "recorded_outputs", "flight_result",
           "plant_start_values", "signal_differences", "OutputTable"]

#: Signals every master records and the comparisons check.
FMU_SIGNALS = ("residual", "residual_measure", "threshold", "alarm", "purity", "input_measure",
               "fault_detected", "isolated_surface", "fault_degree", "fault_degree_std",
               "fault_degree_status", "fault_degree_paper", "diagnosis", "damaged", "candidate",
               "detectable_degree")


#: The output types a master records every step; ``error_message`` (a String) is read
#: when a step fails.
RECORDED_TYPES = ("Real", "Integer", "Boolean")


def recorded_outputs(model_variables) -> dict[str, list]:
    """The output variables a master records, grouped by type in :data:`RECORDED_TYPES`
    order, each group in file order: ``{"Real": [...], "Integer": [...], "Boolean": [...]}``."""
    out = {t: [] for t in RECORDED_TYPES}
    for v in model_variables:
        if v.causality == "output" and v.type in out:
            out[v.type].append(v)
    return out


def plant_start_values(sc: Scenario, plant_model, nominal) -> tuple[dict, dict]:
    """The plant FMU's start values for a flight, ``(reals, integers)`` by name, from the
    plant contract (:func:`~fdf_fmu.fmu.interface_plant.plant_parameter_values`):
    ``fault_surface`` numbered as the model's inputs, the perturbed matrix entries of
    ``plant_model`` that differ from ``nominal`` (the FMU's own start values), a second
    fault and the measurement delay per output.  The sensor bias is not set here: it
    is part of the measurement noise every master adds to the plant's outputs
    (:func:`~fdf_fmu.flight.plant.scenario_setup`).

    Raises
    ------
    ScenarioError
        The flight has an effect the plant FMU cannot fly (an unmodelled actuator lag,
        turbulence, more than two damaged surfaces), naming it and its value.
    """
    from ..errors import ScenarioError
    for name in ("actuator_lag", "turbulence_rms"):
        if getattr(sc, name) > 0:
            raise ScenarioError(f"the plant FMU cannot fly scenario {name} = "
                                f"{getattr(sc, name)!r} (it has no such states); fly it in "
                                "process (fdf_fmu.masters.inprocess)")
    faults = sc.faults(nominal)
    if len(faults) > 2:
        raise ScenarioError(f"the plant FMU flies at most two damaged surfaces, the scenario "
                            f"has {len(faults)}: {', '.join(f[0] for f in faults)}")
    main = faults[0] if faults else (None, 0.0, 0.0)
    second = (nominal.input_index(faults[1][0]) + 1, faults[1][1], faults[1][2]) \
        if len(faults) == 2 else None
    delay = sc.delay_steps(nominal)
    # every fault and delay value explicitly, zeros included: a plant FMU may carry other
    # start values (the SSP's plant has its scenario's compiled in)
    values = plant_parameter_values(
        nominal, plant_model, nominal.input_index(main[0]) + 1 if main[0] else 0,
        main[1], main[2], second_fault=second,
        measurement_delay_steps=[int(d) for d in delay])
    for k, v in (("fault2_surface", 0), ("fault2_degree", 0.0), ("fault2_onset_time", 0.0)):
        values.setdefault(k, v)
    integers = {k: values.pop(k) for k in [k for k, v in values.items()
                                           if isinstance(v, (int, np.integer))]}
    return values, integers


class OutputTable:
    """Rows of named output values, one per step, turned into columns at the end."""

    def __init__(self, names):
        self.names = list(names)
        self.rows: list[list] = []

    def append(self, values_by_name: dict) -> None:
        self.rows.append([values_by_name[n] for n in self.names])

    def columns(self) -> dict:
        data = np.array(self.rows, dtype=float).reshape(len(self.rows), len(self.names))
        return {n: data[:, i] for i, n in enumerate(self.names)}


def flight_result(sc: Scenario, detector, t, U, Y, values, *, x=None) -> FlightResult:
    """A flight's result from the filter FMU's outputs recorded by name.

    Parameters
    ----------
    sc : Scenario
    detector : Detector
    t, U, Y : ndarray
        Sample times, the commands and the measurements the filter was given.
    values : mapping of str to ndarray, or FilterOutputs
        Every recorded filter output over the flight (see :func:`decode_outputs`).
    x : ndarray, optional
        True plant states, if the master knows them (else NaN).

    Returns
    -------
    FlightResult
        Surfaces numbered as the model's inputs (the contract).
    """
    out = values if isinstance(values, FilterOutputs) else decode_outputs(values)
    model = detector.model
    N = len(t)
    summary = FlightSummary([sc], model.input_names, np.asarray(U)[None], t, model.input_names,
                            diagnosis_window=detector.settings.diagnosis_window)
    for k in range(N):
        summary.update(k, out.step(k))
    X = np.full((N, model.n_states), np.nan) if x is None else x
    return FlightResult(sc, list(model.input_names), t, U, X, Y, out.signals(),
                        summary.summary(0))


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
