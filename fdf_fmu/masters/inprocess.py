"""In-process master: the truth simulation driven through the runtime kernel, for one
flight or a batch.  The FMU masters (:mod:`fdf_fmu.masters.fmpy_master`, ...) run the same
scenario through the FMUs with the same inputs, noise and perturbed plant, so their
:class:`~fdf_fmu.flight.FlightResult` can be compared signal by signal."""

from __future__ import annotations

import numpy as np

from ..detector import Detector
from ..flight import RECORDED_SIGNALS, FlightResult, FlightSummary, Scenario, flight_data
from ..fmu.interface import SurfaceOrder

__all__ = ["run_scenario", "run_batch", "contract_order"]

def run_scenario(sc: Scenario, detector: Detector) -> FlightResult:
    """Simulate one flight through the runtime kernel; see :func:`run_batch`."""
    return run_batch([sc], detector, record=True)[0]


#: Fill value of each recorded per-surface signal for a surface the bank does not
#: monitor (the contract's start values).
_FILL = {"residual_coordinate": 0.0, "residual_measure": 0.0, "threshold": 0.0,
         "alarm": False, "purity": 0.0, "fault_degree": np.nan, "fault_degree_std": np.nan,
         "fault_degree_status": 0, "fault_degree_paper": np.nan, "damaged": False,
         "candidate": False, "detectable_degree": np.nan}


def run_batch(scenarios, detector: Detector, *, record: bool = False, kernel=None):
    """Simulate flights through one batched runtime kernel.

    Parameters
    ----------
    scenarios : list of Scenario
        Must share ``step_size`` and ``duration``.
    detector : Detector
    record : bool
        Keep every signal (memory ∝ batch × steps); otherwise only the summaries.
    kernel : DetectorKernel, optional
        A kernel of the right batch size to reuse (it is reset).

    Returns
    -------
    list of FlightResult
        Recorded signals in the FMU contract's numbering (surface k = model input k),
        like every other master's.
    """
    t, U, X, Y, _ = flight_data(scenarios, detector)
    B, N = U.shape[:2]
    h = scenarios[0].step_size
    if kernel is None:
        kernel = detector.kernel(h, batch=B)
    kernel.reset()
    rec = {k: [] for k in RECORDED_SIGNALS} if record else None
    acc = FlightSummary(scenarios, kernel.surface_names, U, t, detector.model.input_names,
                        diagnosis_window=detector.settings.diagnosis_window)
    for k in range(N):
        o = kernel.step_batch(U[:, k], Y[:, k], h)
        acc.update(k, o)
        if record:
            for name in RECORDED_SIGNALS:
                rec[name].append(getattr(o, name))
    signals = contract_order(rec, kernel, detector.model.input_names) if record else None
    results = []
    for b, sc in enumerate(scenarios):
        sig = {name: v[:, b] for name, v in signals.items()} if record else {}
        results.append(FlightResult(sc, list(detector.model.input_names), t, U[b], X[b], Y[b],
                                    sig, acc.summary(b)))
    return results


def contract_order(rec: dict, kernel, input_names) -> dict:
    """Recorded kernel signals (N, B, ...) with the surfaces renumbered as the inputs."""
    order = SurfaceOrder(kernel.surface_names, input_names)
    out = {}
    for name, values in rec.items():
        a = np.array(values)
        if name in _FILL:
            a = order.take(a, _FILL[name])
        elif name == "isolated_surface":
            a = order.surface_code(a)
        out[name] = a
    return out
