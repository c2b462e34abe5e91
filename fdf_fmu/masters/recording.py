"""A recorded flight through the runtime kernel: the surface commands or positions ``u``
and the measurements ``y`` of a flight test or a nonlinear simulation, in a CSV, with no
truth to compare against.

The CSV has a ``time`` column (seconds, equally spaced: one row per communication step)
and one column per model input and output, named as the model's signals and in its units,
as deviations from the trim the model was linearised at.  A sample the kernel refuses (a
``nan``, an ``inf``, a value outside its signal's plausible range) is not used, as in the
FMUs: the filter predicts over its step (:meth:`~fdf_fmu.runtime.DetectorKernel.skip`) and
every output holds its last value there; the summary counts such samples.

:func:`diagnose_recording` returns a :class:`~fdf_fmu.flight.FlightResult` whose signals
are those of every other master (the surfaces numbered as the model's inputs) and whose
summary holds what the data say, without a truth: the diagnosis at the end and when it was
first a fault, the damaged surfaces' degrees, each surface's smallest detectable degree,
and the samples not used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FdfError, KernelInputError
from ..flight import FlightResult, RECORDED_SIGNALS, Scenario
from ..flight.scenario import check_flight_memory
from ..manoeuvres import read_csv_columns
from ..runtime.diagnosis import (DIAGNOSIS_AMBIGUOUS, DIAGNOSIS_DOUBLE, DIAGNOSIS_MISMATCH,
                                 DIAGNOSIS_SINGLE)
from .inprocess import contract_order

__all__ = ["Recording", "RecordingError", "load_recording", "diagnose_recording"]

#: Relative tolerance on the spacing of a recording's time column.
STEP_TOLERANCE = 1e-6


class RecordingError(FdfError, ValueError):
    """A recording the kernel cannot be fed (the message names the file, row and value)."""


@dataclass(frozen=True, eq=False)
class Recording:
    """A recorded flight: times ``t`` (N,), inputs ``U`` (N, m_u), measurements ``Y``
    (N, m_y) in the model's signal order, and the step ``step_size`` (s)."""

    path: Path
    t: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    step_size: float


def load_recording(path, model) -> Recording:
    """Read a recording CSV for ``model`` (module docstring).

    Raises
    ------
    RecordingError
        The file cannot be read, lacks a column, has a cell that is not a number, fewer
        than two rows, or a time column that is not finite, increasing and equally
        spaced (the rows named).
    """
    p = Path(path)
    names = ["time", *model.input_names, *model.output_names]
    data = read_csv_columns(p, names, what="recording", error=RecordingError)
    t = data["time"]
    if len(t) < 2:
        raise RecordingError(f"{p}: a recording needs at least two rows, it has {len(t)}")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise RecordingError(f"{p}: data row {int(bad[0]) + 1}: time {float(t[bad[0]])!r} "
                             "is not finite")
    d = np.diff(t)
    step = float(np.median(d))  # the rows' own step: a gap or a jump does not move it
    off = np.flatnonzero(~(np.abs(d - step) <= STEP_TOLERANCE * abs(step)))
    if not step > 0 or off.size:
        k = int(off[0]) if off.size else 0
        raise RecordingError(f"{p}: the time column must be equally spaced (one row per "
                             f"communication step of {step!r} s): data rows {k + 1} and "
                             f"{k + 2} are at {float(t[k])!r} and {float(t[k + 1])!r} s"
                             + (f" ({off.size} such step(s))" if off.size > 1 else ""))
    # the step to use: the mean, exact for equally spaced rows (the median only found them)
    h = float((t[-1] - t[0]) / (len(t) - 1))
    # an oscillation needs two samples a period (a real pole none: the hold is exact)
    omega = float(np.max(np.abs(np.linalg.eigvals(model.aircraft_model().A).imag),
                         initial=0.0))
    if h * omega > math.pi:
        raise RecordingError(
            f"{p}: the step {h!r} s cannot resolve the aircraft's fastest oscillation "
            f"({omega:.3g} rad/s: at most {math.pi / omega:.3g} s per sample); is the time "
            "column in seconds?")
    U = np.column_stack([data[n] for n in model.input_names])
    Y = np.column_stack([data[n] for n in model.output_names])
    return Recording(p, t, U, Y, h)


def diagnose_recording(rec: Recording, detector) -> FlightResult:
    """Feed a recording to the detector's kernel, sample by sample (module docstring).

    Raises
    ------
    RecordingError
        A refused sample that cannot be skipped either (with a declared measurement
        delay the delay line cannot skip one): named with its time and the kernel's reason.
    """
    h = _step_size(detector, rec.step_size)
    n = len(rec.t)
    check_flight_memory(detector.model, n, 1, record=True, what=f"recording {rec.path}")
    kernel = detector.kernel(h, batch=1)
    used, reasons, table = np.ones(n, bool), [], _SignalTable(n)
    last_u = None
    for k in range(n):
        try:
            table.put(k, kernel.step(rec.U[k], rec.Y[k], h))
            last_u = rec.U[k]
        except KernelInputError as exc:
            used[k] = False
            reasons.append((float(rec.t[k]), str(exc)))
            _skip(kernel, rec, k, h, last_u, exc)
            table.hold(k)
    signals = {k: v[:, 0] for k, v in contract_order(
        table.arrays(), kernel, detector.model.input_names).items()}
    sc = Scenario(manoeuvre=str(rec.path), amplitude=1.0, duration=float(len(rec.t) * h),
                  step_size=h, fault_surface=None, fault_degree=0.0, noise=0.0,
                  uncertainty=0.0, seed=0, name=rec.path.stem)
    res = FlightResult(sc, list(detector.model.input_names), rec.t, rec.U,
                       np.zeros((len(rec.t), 0)), rec.Y, signals, {})
    res.summary = recording_summary(res, used, reasons)
    return res


def _step_size(detector, h: float) -> float:
    """The recording's step, or the detector's calibration step when they differ only by
    the rounding of the recorded times (the thresholds hold at that one)."""
    cal = detector.settings.calibration_step
    return cal if cal is not None and abs(h - cal) <= STEP_TOLERANCE * cal else h


def _skip(kernel, rec, k, h, last_u, exc) -> None:
    """Predict over sample ``k`` with its own commands, else the last used ones."""
    reason = "no valid commands before it"
    for u in (rec.U[k], last_u):
        if u is None:
            continue
        try:
            kernel.skip(u, h)
            return
        except KernelInputError as why:
            reason = str(why)
    raise RecordingError(f"{rec.path}: the sample at t = {float(rec.t[k])!r} s is refused "
                         f"({exc}) and cannot be skipped either ({reason}): fix or cut the "
                         "recording there")


class _SignalTable:
    """The recorded signals of ``n`` steps, filled row by row (one array per signal, not
    one object per step: an hour at 100 Hz is a few hundred MB, not gigabytes).  A row
    held repeats the previous one; rows before the first used sample stay at the
    signals' start (nan, 0 or False)."""

    def __init__(self, n: int):
        self.n, self.data, self.first = n, None, None

    def put(self, k: int, out) -> None:
        if self.data is None:
            self.data = {}
            for name in RECORDED_SIGNALS:
                ref = np.asarray(getattr(out, name))
                fill = 0 if ref.dtype.kind in "biu" else np.nan
                self.data[name] = np.full((self.n,) + ref.shape, fill, dtype=ref.dtype)
            self.first = k
        for name, a in self.data.items():
            a[k] = getattr(out, name)

    def hold(self, k: int) -> None:
        if self.data is not None and k > 0:
            for a in self.data.values():
                a[k] = a[k - 1]

    def arrays(self) -> dict:
        """``{signal: (n, 1, ...)}``, the layout of a batch of one."""
        if self.data is None:
            raise RecordingError("no sample of the recording could be used")
        return {name: a[:, None] for name, a in self.data.items()}


def recording_summary(res: FlightResult, used, reasons) -> dict:
    """What a recording's signals say, without a truth (module docstring)."""
    from ..fmu.interface import DIAGNOSIS_MEANING
    sig, t, names = res.signals, res.t, res.surface_names
    code = np.asarray(sig["diagnosis"]).ravel()
    named = np.flatnonzero(np.isin(code, (DIAGNOSIS_SINGLE, DIAGNOSIS_DOUBLE,
                                          DIAGNOSIS_AMBIGUOUS)))
    mismatch = np.flatnonzero(code == DIAGNOSIS_MISMATCH)
    end = -1
    damaged = [n for n, d in zip(names, np.asarray(sig["damaged"])[end]) if d]
    f = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
    col = {n: i for i, n in enumerate(names)}
    det = np.asarray(sig["detectable_degree"], float)
    smallest = np.fmin.reduce(det, axis=0)  # nan only where no sample gave one
    return {
        "recording": str(res.scenario.manoeuvre), "step_size": res.scenario.step_size,
        "samples": int(len(t)), "samples_not_used": int(np.count_nonzero(~used)),
        "first_not_used": ({"time": reasons[0][0], "reason": reasons[0][1]} if reasons
                           else None),
        "diagnosis": int(code[end]), "diagnosis_meaning": DIAGNOSIS_MEANING[int(code[end])],
        "damaged": damaged,
        "candidates": [n for n, c in zip(names, np.asarray(sig["candidate"])[end]) if c],
        "degrees": {n: f(sig["fault_degree"][end][col[n]]) for n in damaged},
        "degree_stds": {n: f(sig["fault_degree_std"][end][col[n]]) for n in damaged},
        "degree_statuses": {n: int(sig["fault_degree_status"][end][col[n]]) for n in damaged},
        "first_fault_named_time": f(t[named[0]]) if named.size else None,
        "first_mismatch_time": f(t[mismatch[0]]) if mismatch.size else None,
        "detectable_degrees": {n: f(smallest[i]) for i, n in enumerate(names)},
    }
