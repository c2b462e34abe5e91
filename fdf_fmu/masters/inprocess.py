"""In-process master: the truth simulation driven through the runtime kernel, for one
flight or a batch.  The FMU masters (:mod:`fdf_fmu.masters.fmpy_master`, ...) run the same
scenario through the FMUs with the same inputs, noise and perturbed plant, so their
:class:`~fdf_fmu.flight.FlightResult` can be compared signal by signal."""

from __future__ import annotations

import numpy as np

from ..detector import Detector
from ..flight import FlightResult, FlightSummary, RECORDED_SIGNALS, Scenario, flight_data

__all__ = ["run_scenario", "run_batch"]

def run_scenario(sc: Scenario, detector: Detector) -> FlightResult:
    """Simulate one flight through the runtime kernel; see :func:`run_batch`."""
    return run_batch([sc], detector, record=True)[0]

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
    """
    t, U, X, Y, _ = flight_data(scenarios, detector)
    B, N = U.shape[:2]
    h = scenarios[0].step_size
    if kernel is None:
        kernel = detector.kernel(h, batch=B)
    kernel.reset()
    q = len(kernel.surface_names)
    rec = {k: [] for k in RECORDED_SIGNALS} if record else None
    acc = FlightSummary(scenarios, kernel.surface_names, U, t, detector.model.input_names)
    for k in range(N):
        o = kernel.step_batch(U[:, k], Y[:, k], h)
        acc.update(k, o)
        if record:
            for name in RECORDED_SIGNALS:
                rec[name].append(getattr(o, name))
    results = []
    for b, sc in enumerate(scenarios):
        sig = {name: np.array([v[b] for v in rec[name]]) for name in RECORDED_SIGNALS} if record else {}
        results.append(FlightResult(sc, kernel.surface_names, t, U[b], X[b], Y[b], sig,
                                        acc.summary(b)))
    return results
