"""A recorded flight through the runtime kernel: the surface commands or positions ``u``
and the measurements ``y`` of a flight test or a nonlinear simulation, in a CSV, with no
truth to compare against.

The CSV has a ``time`` column (seconds, equally spaced: one row per communication step)
and one column per model input and output, named as the model's signals and in its units,
as deviations from the trim the model was linearised at.  A sample the kernel refuses (a
``nan`` or an empty cell, the missing value of pandas and spreadsheets, an ``inf``, a
value outside its signal's plausible range) is not used, as in the FMUs: the filter
predicts over its step (:meth:`~fdf_fmu.runtime.DetectorKernel.skip`) and every output
holds its last value there; the summary counts such samples.

Beside the kernel runs the FMUs' check of the ``u``/``y`` pairing
(:class:`~fdf_fmu.runtime.alignment.AlignmentMonitor`): measurements one step early or
late are model mismatch, named in the summary's ``measurement_skew`` and ``warnings``; so
is an output whose scale is not the model's (a unit slip: ``output_scale``,
:mod:`~fdf_fmu.masters.signal_scale`).
The summary also says whether any diagnosis window was evaluated (``windows_evaluated``;
a recording shorter than ``diagnosis_min_window`` evaluates none, and its answer means
nothing).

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
from .signal_scale import output_scale_findings

__all__ = ["Recording", "RecordingError", "load_recording", "diagnose_recording"]

#: Relative tolerance on the spacing of a recording's time column.
STEP_TOLERANCE = 1e-6
#: Spacing within this fraction of the mean step everywhere (but not within
#: :data:`STEP_TOLERANCE`) is a jittering clock: resampling onto a uniform grid fixes it.
JITTER_FRACTION = 0.25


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
        The file cannot be read, lacks a column (the error's ``missing`` lists them), has
        a cell that is not a number (an empty cell is a missing sample, a nan), fewer
        than two rows, or a time column that is not finite, increasing and equally
        spaced (the rows named; a jittering clock said to be one).
    """
    p = Path(path)
    names = ["time", *model.input_names, *model.output_names]
    data = read_csv_columns(p, names, what="recording", error=RecordingError,
                            empty_is_missing=True)
    t = data["time"]
    if len(t) < 2:
        raise RecordingError(f"{p}: a recording needs at least two rows, it has {len(t)}")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise RecordingError(f"{p}: data row {int(bad[0]) + 1}: time {float(t[bad[0]])!r} "
                             "is not finite (every row needs its time)")
    _check_spacing(p, t)
    # the step to use: the mean, exact for equally spaced rows (the median only found them)
    h = float((t[-1] - t[0]) / (len(t) - 1))
    # an oscillation needs two samples a period (a real pole none: the hold is exact)
    omega = float(np.max(np.abs(np.linalg.eigvals(model.aircraft_model().A).imag),
                         initial=0.0))
    if h * omega > math.pi:
        raise RecordingError(
            f"{p}: the step {h:.6g} s cannot resolve the aircraft's fastest oscillation "
            f"({omega:.3g} rad/s: at most {math.pi / omega:.3g} s per sample); is the time "
            "column in seconds?")
    U = np.column_stack([data[n] for n in model.input_names])
    Y = np.column_stack([data[n] for n in model.output_names])
    return Recording(p, t, U, Y, h)


def _check_spacing(p: Path, t: np.ndarray) -> None:
    """Refuse a time column that is not equally spaced: naming the first rows off the
    rows' own step (the median: a gap or a jump does not move it), or, when every step is
    within :data:`JITTER_FRACTION` of the mean, saying the clock jitters and to resample."""
    d = np.diff(t)
    step = float(np.median(d))
    off = np.flatnonzero(~(np.abs(d - step) <= STEP_TOLERANCE * abs(step)))
    if step > 0 and not off.size:
        return
    mean = float((t[-1] - t[0]) / (len(t) - 1))
    spread = float(np.max(np.abs(d - mean))) / mean if mean > 0 else math.inf
    if spread <= JITTER_FRACTION and np.all(d > 0):
        raise RecordingError(
            f"{p}: the time column must be equally spaced (one row per communication "
            f"step): its spacing jitters by up to {100 * spread:.2g}% of the mean step "
            f"{mean:.4g} s ({float(d.min()):.4g} to {float(d.max()):.4g} s): resample the "
            f"recording onto a uniform grid of {mean:.4g} s (interpolate u and y at time = "
            f"t0 + k h; {off.size} of {len(d)} steps are off by more than "
            f"{STEP_TOLERANCE:g} of the step)")
    k = int(off[0]) if off.size else 0
    raise RecordingError(f"{p}: the time column must be equally spaced (one row per "
                         f"communication step of {step:.6g} s): data rows {k + 1} and "
                         f"{k + 2} are at {float(t[k]):.10g} and {float(t[k + 1]):.10g} s"
                         + (f" ({off.size} such step(s))" if off.size > 1 else ""))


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
    watch, evaluated = _AlignmentWatch(kernel), False
    last_u = None
    for k in range(n):
        try:
            out = kernel.step(rec.U[k], rec.Y[k], h)
        except KernelInputError as exc:
            used[k] = False
            reasons.append((float(rec.t[k]), str(exc)))
            _skip(kernel, rec, k, h, last_u, exc)
            table.hold(k)
            continue
        table.put(k, out)
        last_u = rec.U[k]
        watch.step(float(rec.t[k]), out, h)
        evaluated = evaluated or _evaluated(kernel)
    if not used.any():
        raise RecordingError(f"{rec.path}: no sample of the recording could be used: all {n} "
                             f"samples were refused (the first at t = {reasons[0][0]:g} s: "
                             f"{reasons[0][1]})")
    signals = {k: v[:, 0] for k, v in contract_order(
        table.arrays(), kernel, detector.model.input_names).items()}
    sc = Scenario(manoeuvre=str(rec.path), amplitude=1.0, duration=float(len(rec.t) * h),
                  step_size=h, fault_surface=None, fault_degree=0.0, noise=0.0,
                  uncertainty=0.0, seed=0, name=rec.path.stem)
    res = FlightResult(sc, list(detector.model.input_names), rec.t, rec.U,
                       np.zeros((len(rec.t), 0)), rec.Y, signals, {})
    res.summary = recording_summary(res, used, reasons)
    s = res.summary
    s["windows_evaluated"] = bool(evaluated)
    s["diagnosis_min_window"] = float(detector.settings.diagnosis_min_window)
    s["samples_needed"] = max(1, int(round(detector.settings.diagnosis_min_window / h)))
    s["measurement_skew"] = watch.summary()
    s["warnings"] = [] if s["measurement_skew"] is None else [s["measurement_skew"]["message"]]
    s["output_scale"] = output_scale_findings(detector.model, rec.U, rec.Y, used, h)
    s["warnings"] += [f["message"] for f in s["output_scale"]]
    return res


def _evaluated(kernel) -> bool:
    """Whether the kernel's last evaluation judged a diagnosis window (one at least
    ``diagnosis_min_window`` old)."""
    w = kernel.window_evidence
    return w is not None and bool(np.any(w.evaluated))


class _AlignmentWatch:
    """The FMUs' check of the u/y pairing (:mod:`fdf_fmu.runtime.alignment`) beside the
    kernel, fed what the bank took at each used sample, as the filter FMUs feed it."""

    def __init__(self, kernel):
        from ..runtime.alignment import SKEW_TEXT, AlignmentMonitor
        m = kernel.bank_model
        self.kernel, self.text = kernel, SKEW_TEXT
        self.monitor = AlignmentMonitor(m.C, m.D, kernel.output_whitening,
                                        kernel.settings.window_time)
        self.first, self.samples, self.used = None, 0, 0

    def step(self, tk: float, out, h: float) -> None:
        if getattr(out, "bank_input", None) is None:  # a kernel without it
            return
        self.used += 1
        skew = self.monitor.step(np.ravel(out.bank_input), np.ravel(out.bank_output), h,
                                 self.kernel.observer_matrices,
                                 None if out.bank_correction is None
                                 else np.ravel(out.bank_correction))
        if skew:
            self.samples += 1
            if self.first is None:
                self.first = (tk, int(skew))

    def summary(self) -> dict | None:
        """``{"skew", "first_time", "samples", "message"}`` of the first skew the
        monitor reported (+1 early, -1 late), or None."""
        if self.first is None:
            return None
        t0, skew = self.first
        return {"skew": skew, "first_time": t0, "samples": self.samples,
                "message": f"model mismatch: {self.text[skew]} (reported from t = {t0:g} s, "
                           f"in {self.samples} of {self.used} used samples)"}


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
