"""Threshold calibration from fault-free flights (seed section 3).

The adaptive threshold is ``T_i(t) = T0_i + k_i ū(t)``:

* ``T0_i`` = ``safety`` × the largest residual measure of surface ``i`` over fault-free
  flights *without input*, with the documented sensor noise: what noise alone produces;
* ``k_i`` = ``safety`` × the largest ``m_i(t) / ū(t)`` over fault-free, noise-free
  *manoeuvres* with the documented model uncertainty: how much residual model error
  produces per unit of excitation (Theorem 1: residual ∝ input).

The moving RMS is a weighted 2-norm over the window, so by Minkowski's inequality the
measure of noise plus model error never exceeds the sum of the two measures: a threshold
that covers each term separately covers them together, with no cross term to guess.

The mean noise powers along each direction and in each filter's residual are measured in
the same noise-only flights; isolation subtracts them from the energies it compares.

The diagnosis's threshold is set for a stated per-flight false-alarm probability, from
the tail of fault-free flights that each fly their own model draw
(:mod:`fdf_fmu.false_alarm`).

The fixed threshold for comparison is ``T0_i``: the most sensitive constant threshold
that noise alone does not cross, i.e. one tuned to small faults in gentle flight.

Calibration flights use their own seeds (``seeds``), distinct from the ones the tests and
campaigns evaluate, so the verdicts are not on the training data.  They fly the model's
declared measurement latency: the aircraft the detector is for.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .detector import Detector
from .errors import ModelError, ScenarioError
from .false_alarm import confirmable_scores, false_alarm_threshold, tail_fit
from .flight import Scenario, flight_data
from .manoeuvres import default_manoeuvres, manoeuvre_problem
from .masters.inprocess import run_batch
from .runtime.diagnosis import chi2_bound
from .model import model_digest

__all__ = ["CONSISTENCY_EXPONENTS", "FALSE_ALARM_PROBABILITY", "admissible_window_fits",
           "calibrate", "calibrate_diagnosis", "calibration_manoeuvres", "calibration_seeds",
           "confirmable_flight_scores", "consistency_budget_shape",
           "default_noise_std",
           "false_alarm_probability_option", "tail_flights_option",
           "thresholds_out_of_reach", "UnstableModelWarning", "unstable_manoeuvre_note",
           "noise_std_option", "seconds_option", "uncertainty_option"]

#: Seeds of the calibration flights (noise and model-perturbation streams); no test,
#: campaign or example flight uses them.
CALIBRATION_SEEDS = range(1000, 1008)

#: The diagnosis window :data:`CALIBRATION_SEEDS` are enough for (the packaged one, s).
SEEDS_WINDOW = 2.0

#: Documented sensor noise: 0.05 deg for angles, 0.05 deg/s for rates (white, per sample).
NOISE_DEG = 0.05
_UNIT_FACTOR = {"rad": np.pi / 180, "rad/s": np.pi / 180, "deg": 1.0, "deg/s": 1.0}


def default_noise_std(model) -> tuple:
    """The documented sensor noise in each output's unit (rad, rad/s, deg or deg/s)."""
    bad = [o.name for o in model.outputs if o.unit not in _UNIT_FACTOR]
    if bad:
        raise ModelError(f"no documented sensor noise for outputs {bad} (units "
                         f"{[o.unit for o in model.outputs if o.name in bad]}): give --noise-std")
    return tuple(NOISE_DEG * _UNIT_FACTOR[o.unit] for o in model.outputs)


def noise_std_option(model, text: str | None) -> tuple:
    """The sensor-noise std per output from a ``--noise-std`` text (comma-separated, in the
    outputs' units), or the documented noise (:func:`default_noise_std`) when it is empty.

    Raises
    ------
    ScenarioError
        A value is not a positive finite number, or there is not one per output.
    """
    if not text:
        return default_noise_std(model)
    try:
        std = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ScenarioError(f"--noise-std must be comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) and v > 0 for v in std):
        raise ScenarioError(f"--noise-std must be positive finite numbers, got {text!r}")
    if len(std) != model.n_outputs:
        raise ScenarioError(f"--noise-std has {len(std)} value(s) but model {model.name!r} has "
                            f"{model.n_outputs} outputs ({', '.join(model.output_names)})")
    return std


def seconds_option(option: str, value: float) -> float:
    """A positive finite number of seconds for ``option`` (:class:`ScenarioError` naming
    the option and the value otherwise)."""
    if not (math.isfinite(value) and value > 0):
        raise ScenarioError(f"{option} must be a positive finite number of seconds, "
                            f"got {value!r}")
    return value


def uncertainty_option(value: float) -> float:
    """An ``--uncertainty`` value: a relative model-uncertainty level in ``[0, 1)``
    (:class:`ScenarioError` naming the option and the value otherwise)."""
    if not (math.isfinite(value) and 0 <= value < 1):
        raise ScenarioError(f"--uncertainty must be a relative level in [0, 1), got {value!r}")
    return value


def calibration_manoeuvres(model, manoeuvres=None) -> list:
    """The calibration's manoeuvres for ``model``: those of ``manoeuvres`` that fit it; by
    default :func:`~fdf_fmu.manoeuvres.default_manoeuvres` (the fighter's own,
    :data:`fdf_fmu.manoeuvres.MANOEUVRES`, on a model with its surfaces, else manoeuvres
    generated from the model and scaled to its envelope: the fighter's amplitudes may
    leave another aircraft's envelope many times over)."""
    if manoeuvres is None:
        manoeuvres = default_manoeuvres(model.input_names)
    # the fighter's role-based profiles do not fit every model; the generated ones fit any
    return [mv for mv in manoeuvres if manoeuvre_problem(mv, model.input_names) is None]


def calibration_seeds(diagnosis_window: float) -> range:
    """The default calibration seeds of a detector whose diagnosis windows live
    ``diagnosis_window`` seconds: :data:`CALIBRATION_SEEDS` per :data:`SEEDS_WINDOW` of
    window, begun.  A longer window sums more of a flight's model error into each
    evidence, so the far tail of the model draws sets its false alarms, and a few draws
    miss that tail (docs/theory.md §13)."""
    k = max(1, math.ceil(diagnosis_window / SEEDS_WINDOW - 1e-9))
    return range(CALIBRATION_SEEDS.start, CALIBRATION_SEEDS.start + k * len(CALIBRATION_SEEDS))


def calibrate(detector: Detector, *, h=0.01, uncertainty=0.005, noise=1.0, seeds=None,
              manoeuvres=None, amplitudes=(0.5, 1.0, 1.25), duration=20.0,
              safety=1.25, diagnosis=True, diagnosis_window=None,
              false_alarm_probability=None, tail_flights=None) -> Detector:
    """Calibrate ``noise_threshold``, ``input_gain`` and ``fixed_threshold``, then the
    diagnosis (:func:`calibrate_diagnosis`).

    Parameters
    ----------
    detector : Detector
        Model, bank and the other settings (window, persistence, noise std, …).
    h : float
        Communication step.
    uncertainty, noise : float
        Model-uncertainty level and noise multiple the thresholds must tolerate.
    seeds : iterable of int, optional
        Calibration seeds (noise and perturbation streams); default
        :func:`calibration_seeds` of the diagnosis window.
    manoeuvres, amplitudes : sequences
        Fault-free manoeuvres (and amplitude scales) for the input gain; default
        :func:`calibration_manoeuvres` of the model.
    duration : float
        Seconds per calibration flight.
    safety : float
        Margin factor on both terms of the adaptive threshold, and on the diagnosis's
        model-error level and consistency budget.
    diagnosis : bool
        Also calibrate the diagnosis (most of the cost).  False keeps the detector's
        diagnosis settings and its record of them.
    diagnosis_window : None, "auto" or float
        The diagnosis windows' life: None keeps the detector's; ``"auto"`` chooses it from
        the model's information (:func:`~fdf_fmu.diagnosis_window.choose_diagnosis_window`);
        seconds set it.  The
        windows then start every ``1/WINDOWS_PER_LIFE`` of it; the record says how.
    false_alarm_probability : float, optional
        The stated probability that a fault-free flight names a fault, which sets the
        diagnosis threshold (default :data:`FALSE_ALARM_PROBABILITY`).
    tail_flights : int, optional
        Fault-free flights per manoeuvre, each with its own model draw, that threshold is
        fitted on (default :data:`TAIL_FLIGHTS`).

    Returns
    -------
    Detector
        With the calibrated settings and a ``calibration`` record of how they were made.
    """
    usable = calibration_manoeuvres(detector.model, manoeuvres)
    _check_duration(detector.model, usable, h, duration)
    _check_diagnosis_options(diagnosis, diagnosis_window, false_alarm_probability,
                             tail_flights)
    detector, window = _with_diagnosis_window(detector, diagnosis_window, h=h,
                                              duration=duration, uncertainty=uncertainty,
                                              noise=noise)
    seeds = list(calibration_seeds(detector.settings.diagnosis_window) if seeds is None
                 else seeds)
    thresholds = _seed_thresholds(detector, h, noise, uncertainty, seeds, usable, amplitudes,
                                  duration, safety)
    if diagnosis:
        thresholds = calibrate_diagnosis(thresholds, h=h, uncertainty=uncertainty, noise=noise,
                                         seeds=seeds, manoeuvres=usable, duration=duration,
                                         safety=safety,
                                         false_alarm_probability=false_alarm_probability,
                                         tail_flights=tail_flights)
    record = {
        "method": "fdf_fmu.calibration.calibrate",
        "model_digest": model_digest(detector.model),
        "step_size": h, "uncertainty": uncertainty, "noise": noise, "seeds": seeds,
        "manoeuvres": usable, "amplitudes": list(amplitudes), "duration": duration,
        "safety": safety,
        "degree_std_inflation": "not calibrated (1): it scales the seed estimator's standard "
                                "error, which is not an output; the reported one is the "
                                "diagnosis's (degree_model_error_level)",
    }
    record["diagnosis"] = (thresholds.settings.calibration or {}).get(
        "diagnosis", "not calibrated: the settings' diagnosis values are kept")
    if window is not None:
        record["diagnosis_window"] = window
    return thresholds.with_settings(calibration=record)


def _check_diagnosis_options(diagnosis, window, probability, tail_flights) -> None:
    """The diagnosis's options, before any flight (:class:`ScenarioError` naming them)."""
    if window is not None and not diagnosis:
        raise ScenarioError("a diagnosis window changes the diagnosis, which diagnosis=False "
                            "(--thresholds-only) keeps: give one or the other")
    if diagnosis:
        false_alarm_probability_option(probability)
        tail_flights_option(tail_flights)


def _seed_thresholds(detector, h, noise, uncertainty, seeds, usable, amplitudes, duration,
                     safety) -> Detector:
    """The detector with the seed's adaptive threshold (``T0``, ``k``, the fixed one) and
    the noise powers calibrated (the module docstring)."""
    q = len(detector.bank.surfaces)
    open_det = detector.with_settings(noise_threshold=(1.0,) * q, input_gain=(0.0,) * q,
                                      fixed_threshold=(1.0,) * q, threshold_mode=0)
    T0, power_p, power_r = _noise_floor(open_det, h, noise, seeds, duration)
    T0 = safety * T0
    k = safety * _input_gain(open_det, h, uncertainty, seeds, usable, amplitudes, duration)
    return detector.with_settings(noise_threshold=tuple(T0.tolist()),
                                  input_gain=tuple(k.tolist()),
                                  fixed_threshold=tuple(T0.tolist()),
                                  noise_power_direction=tuple(power_p.tolist()),
                                  noise_power_filter=tuple(power_r.tolist()),
                                  degree_std_inflation=1.0)


def _with_diagnosis_window(detector, window, *, h, duration, uncertainty, noise):
    """The detector with the diagnosis window ``window`` (see :func:`calibrate`), and the
    record of how it was set (None kept: the detector's record, if any)."""
    from .diagnosis_window import PULSE_MANOEUVRES, WINDOWS_PER_LIFE, choose_diagnosis_window
    from .flight.information import window_fits
    if window is None:  # the window is kept, and so is how it was set
        return detector, (detector.settings.calibration or {}).get("diagnosis_window")
    if isinstance(window, str) and window == "auto":
        _check_duration(detector.model, PULSE_MANOEUVRES, h, duration)
        choice = choose_diagnosis_window(
            detector.model, detector.bank.surfaces,
            [noise * v for v in detector.settings.output_noise_std], h=h, duration=duration,
            uncertainty=uncertainty)
        record = choice.to_dict()
        window = choice.window
        note = None if choice.reached else unstable_manoeuvre_note(
            detector.model, PULSE_MANOEUVRES, h, duration)
        if note:  # why no window is clear: the manoeuvres, not the window
            warnings.warn(note, UnstableModelWarning, stacklevel=3)
    elif (isinstance(window, bool) or not isinstance(window, (int, float))
          or not (math.isfinite(window) and window > 0)):
        raise ScenarioError(f"diagnosis_window must be None, 'auto' or a positive number of "
                            f"seconds, got {window!r}")
    elif not window_fits(window, h, max(1, int(round(duration / h)))):
        raise ScenarioError(f"a diagnosis window of {window!r} s does not fit in the "
                            f"calibration flights ({duration:g} s, --duration): no window "
                            "would be calibrated whole")
    elif window < detector.settings.diagnosis_min_window:
        raise ScenarioError(f"a diagnosis window of {window!r} s is shorter than "
                            f"diagnosis_min_window ({detector.settings.diagnosis_min_window:g} "
                            "s): no window would ever be evaluated")
    else:
        record = {"method": "given", "window": float(window)}
    spacing = float(window) / WINDOWS_PER_LIFE
    record["spacing"] = spacing
    return detector.with_settings(diagnosis_window=float(window),
                                  diagnosis_window_spacing=spacing), record


class UnstableModelWarning(UserWarning):
    """The model is unstable, so the manoeuvres generated from it are tiny and so is every
    SNR calibrated on them."""


def unstable_manoeuvre_note(model, manoeuvres, h, duration) -> str | None:
    """Why the generated ``manoeuvres`` of ``duration``-second flights are small on an
    unstable ``model`` (None for a stable one): :func:`~fdf_fmu.manoeuvres.model_manoeuvre`
    keeps the linear states inside the envelope to the end of the flight, which the
    unstable mode grows by ``e^(Re λ T)``."""
    from .manoeuvres import manoeuvre_commands
    A = model.aircraft_model().A
    lam = np.linalg.eigvals(A) if A.size else np.zeros(0)
    tol = 1e-9 * max(1.0, float(np.linalg.norm(A, 2)) if A.size else 1.0)
    if not np.any(lam.real > tol):
        return None
    z = lam[int(np.argmax(lam.real))]
    t = np.arange(max(3, int(round(duration / h)))) * h
    peaks = [f"{mv} {np.max(np.abs(manoeuvre_commands(model, mv, t)[0])):.3g}"
             for mv in manoeuvres]
    mode = f"{z.real:.4g}" + (f"±{abs(z.imag):.4g}j" if z.imag else "")
    grow = z.real * duration
    return (f"model {model.name!r} is unstable: its mode λ = {mode} 1/s doubles every "
            f"{math.log(2) / z.real:.3g} s. The manoeuvres generated from it keep the linear "
            f"states inside the envelope to the end of the {duration:g} s flights, which that "
            f"mode grows by up to e^({z.real:.3g} x {duration:g}) = "
            f"{math.exp(grow) if grow < 700 else math.inf:.3g}, so they are tiny (peak "
            f"commands, in the inputs' units: {', '.join(peaks)}) and so is every SNR "
            "calibrated on them: the weak surfaces are the unstable model's, not the "
            "aircraft's. Calibrate on shorter flights (--duration) or on a model with its "
            "flight-control loop closed (stable)")


def _check_duration(model, manoeuvres, h, duration) -> None:
    """Every calibration manoeuvre fits in flights of ``duration``, before any flight:
    a generated pulse manoeuvre has a length of its own."""
    from .errors import ManoeuvreError
    from .manoeuvres import manoeuvre_commands, pulse_manoeuvre_end
    t = np.arange(max(1, int(round(duration / h)))) * h
    ends = {mv: pulse_manoeuvre_end(model, mv, h) for mv in manoeuvres}
    late = {mv: end for mv, end in ends.items() if end is not None and end > t[-1] + 1e-9}
    if late:  # every one at once, and the duration that fits them all
        names = " and the ".join(f"{mv} manoeuvre (it ends at {end:.4g} s)"
                                 for mv, end in late.items())
        need = math.ceil(max(late.values()) + 1.0)
        raise ScenarioError(f"calibration flights of {duration:g} s (--duration) are too "
                            f"short for the {names}; give a longer duration, at least "
                            f"{need:g} s (the default is 20 s)")
    for mv in manoeuvres:
        try:
            manoeuvre_commands(model, mv, t)
        except ManoeuvreError as exc:
            raise ScenarioError(f"calibration flights of {duration:g} s (--duration) cannot "
                                f"fly the {mv} manoeuvre: {exc}") from None


#: What the calibration record says of the degree's error-bar settings.
_DEGREE_NOTES = {
    "degree_model_error_weights": "per surface, its own such level over that one (1 where "
                                  "the surface never moved)",
    "degree_model_uncertainty": "the model uncertainty of these flights, propagated to first "
                                "order into every degree's standard error in place of "
                                "degree_model_error_level (which serves with 0 only)"}


def calibrate_diagnosis(detector: Detector, *, h=0.01, uncertainty=0.005, noise=1.0,
                        seeds=CALIBRATION_SEEDS, manoeuvres=None,
                        amplitudes=None, duration=20.0, safety=1.25,
                        false_alarm_probability=None, tail_flights=None) -> Detector:
    """Calibrate the diagnosis's ``model_error_level``, ``diagnosis_threshold``,
    ``consistency_budget`` and ``consistency_budget_exponent`` from fault-free flights with
    the noise and the model uncertainty (:func:`_diagnosis_budget`); the other settings are
    kept.  The budget's curve over a window's life bounds the excess of every window's
    residual over the χ² bound (:func:`consistency_budget_shape`), on the seeds' flights
    with ``safety`` and on the tail's as they are, and is at least the tail's quantile at
    ``false_alarm_probability`` (:func:`_consistency_budget`).  The threshold is the one
    that a fault-free calibration flight crosses with
    ``false_alarm_probability`` (default :data:`FALSE_ALARM_PROBABILITY`), fitted on
    ``tail_flights`` (default :data:`TAIL_FLIGHTS`) flights per manoeuvre, each with its own
    model draw (:func:`_tail_flights`), which the model-error level covers too.
    ``degree_model_uncertainty`` is set to ``uncertainty``: the degrees' standard errors
    propagate it (``degree_model_error_level`` is fitted too, for a detector set to 0).

    Returns
    -------
    Detector
        With these settings and a ``calibration["diagnosis"]`` record.
    """
    seeds = list(seeds)
    amplitudes = DIAGNOSIS_AMPLITUDES if amplitudes is None else tuple(amplitudes)
    usable = calibration_manoeuvres(detector.model, manoeuvres)
    probability = false_alarm_probability_option(false_alarm_probability)
    count = tail_flights_option(tail_flights)
    tail = _tail_flights(detector, h, noise, uncertainty, usable, amplitudes, duration, count)
    level, score, fit, degree_level, weights, excess = _diagnosis_budget(
        detector, h, noise, uncertainty, seeds, usable, amplitudes, duration, safety, tail)
    tail_excess = [{} for _ in tail]
    threshold = _false_alarm_threshold(detector.with_settings(model_error_level=level), h,
                                       tail, probability, tail_excess)
    budget, exponent, lives, budget_tail = _consistency_budget(excess, tail_excess, safety,
                                                               probability)
    record = {
        "method": "fdf_fmu.calibration.calibrate_diagnosis", "step_size": h,
        "uncertainty": uncertainty, "noise": noise, "seeds": seeds, "manoeuvres": usable,
        "amplitudes": list(amplitudes), "duration": duration, "safety": safety,
        "degree_floor": detector.settings.degree_floor,
        "model_error_level": "the larger of safety x the smallest level that keeps every "
                             "admissible single-surface evidence at or below "
                             f"{MIN_DIAGNOSIS_THRESHOLD:g} on these flights, and that level "
                             "on the false-alarm tail's",
        "diagnosis_threshold": f"the larger of {MIN_DIAGNOSIS_THRESHOLD:g} and the confirmable "
                               "score a fault-free flight exceeds with the stated "
                               "false-alarm probability: the exponential tail of "
                               f"{count} flights per manoeuvre, each with its own "
                               f"model draw (seeds from {TAIL_SEEDS.start}), the level "
                               "declared (fdf_fmu.false_alarm)",
        "false_alarm": threshold.to_dict(),
        "tail_seeds": [TAIL_SEEDS.start, TAIL_SEEDS.start + count * len(usable)],
        "consistency_budget": "with consistency_budget_exponent, the curve budget x "
                              "life^exponent over a window's life (exponent from "
                              f"{list(CONSISTENCY_EXPONENTS)}: the lowest that bounds the "
                              "excess of the windows' normalised residual of no fault "
                              "over the chi-square bound, safety x the seeds' flights' and "
                              "the tail flights'); budget: the larger of that curve's and "
                              "the tail flights' exponential tail at the false-alarm "
                              "probability (a fault-free flight is model mismatch with "
                              "it at most)",
        "degree_model_error_level": "the level at which ±2σ covers the apparent degree of "
                                    f"{DEGREE_COVERAGE:.0%} of (flight, surface, whole-second) "
                                    "estimation windows of the same flights",
        **_DEGREE_NOTES,
        "measured": {"largest_score": score, "largest_fit": fit,
                     "residual_excess": {"lives": lives, "seeds": _envelope(excess, lives),
                                         "tail": _envelope(tail_excess, lives)},
                     "consistency_tail": budget_tail.to_dict()},
    }
    calibration = dict(detector.settings.calibration, diagnosis=record)
    return detector.with_settings(model_error_level=level, degree_model_error_level=degree_level,
                                  degree_model_error_weights=weights,
                                  degree_model_uncertainty=uncertainty,
                                  diagnosis_threshold=threshold.threshold,
                                  consistency_budget=budget,
                                  consistency_budget_exponent=exponent,
                                  calibration=calibration)


#: Coverage of ±2σ the degree's model-error level is calibrated for.
DEGREE_COVERAGE = 0.95

#: Amplitudes of the diagnosis's calibration flights: the whole range the campaigns fly.
DIAGNOSIS_AMPLITUDES = (0.25, 0.75, 1.5)

#: The diagnosis threshold never goes below this (chi-square, 1 dof, far tail), whatever
#: the calibration flights gave.
MIN_DIAGNOSIS_THRESHOLD = 25.0

#: The stated probability that a fault-free flight names a fault, by default: a flight of
#: the calibration's kind (``duration`` seconds, one manoeuvre, any amplitude of the range).
FALSE_ALARM_PROBABILITY = 1e-4

#: Fault-free flights per manoeuvre that the false-alarm tail is fitted on, and their
#: seeds: one model draw each, and no test, campaign or example flies them.
TAIL_FLIGHTS = 150
MIN_TAIL_FLIGHTS = 25
TAIL_SEEDS = range(1_000_000, 2_000_000)


def false_alarm_probability_option(value=None) -> float:
    """A false-alarm probability per flight in ``(0, TAIL_SHARE)``, or
    :data:`FALSE_ALARM_PROBABILITY` for None (:class:`ScenarioError` naming the value
    otherwise: beyond the fitted tail's share it is not extrapolated)."""
    from .false_alarm import TAIL_SHARE
    if value is None:
        return FALSE_ALARM_PROBABILITY
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                       and 0 < value < TAIL_SHARE):
        raise ScenarioError(f"the false-alarm probability per flight must be in "
                            f"(0, {TAIL_SHARE:g}), got {value!r}")
    return float(value)


def tail_flights_option(count=None) -> int:
    """A number of false-alarm tail flights per manoeuvre: an integer of at least
    :data:`MIN_TAIL_FLIGHTS`, or :data:`TAIL_FLIGHTS` for None (:class:`ScenarioError`
    naming the value otherwise)."""
    if count is None:
        return TAIL_FLIGHTS
    if isinstance(count, bool) or not isinstance(count, int) or count < MIN_TAIL_FLIGHTS:
        raise ScenarioError(f"the false-alarm tail needs at least {MIN_TAIL_FLIGHTS} flights "
                            f"per manoeuvre, got {count!r}")
    return count


def _tail_flights(det, h, noise, uncertainty, usable, amplitudes, duration, count) -> list:
    """The false-alarm tail's fault-free flights, ``(manoeuvre, t, U, Y)`` per manoeuvre:
    ``count`` each, amplitudes spread over the range of ``amplitudes``, each with its own
    seed, so its own model draw (the other calibration flights share the seeds' few)."""
    spread = np.linspace(min(amplitudes), max(amplitudes), count)
    out = []
    for i, mv in enumerate(usable):
        flights = [Scenario(manoeuvre=mv, amplitude=float(a), duration=duration, step_size=h,
                            noise=noise, uncertainty=uncertainty,
                            seed=TAIL_SEEDS.start + i * count + j, name=f"cal-tail-{mv}",
                            measurement_delay=det.model.measurement_delays)
                   for j, a in enumerate(spread)]
        t, U, _, Y, _ = flight_data(flights, det)
        out.append((mv, t, U, Y))
    return out


def thresholds_out_of_reach(det: Detector) -> Detector:
    """``det`` with a diagnosis threshold and a consistency budget nothing reaches: flown
    so, nothing is adopted, and what a calibration measures is not changed by it."""
    return det.with_settings(diagnosis_threshold=1e300, consistency_budget=1e300)


def _evaluations(det, h, t, U, Y):
    """Flights ``U``, ``Y`` (flights, steps, ·) flown through ``det`` with its thresholds
    out of reach: ``(t_k, step output, kernel)`` at each step the diagnosis evaluates."""
    kernel = thresholds_out_of_reach(det).kernel(h, batch=U.shape[0])
    for k in range(len(t)):
        o = kernel.step_batch(U[:, k], Y[:, k], h)
        if np.isfinite(o.diagnosis_score).any():
            yield t[k], o, kernel


def admissible_window_fits(det: Detector, h, t, U, Y):
    """At each evaluation of flights ``U``, ``Y`` through ``det`` (thresholds out of
    reach): every window's single-surface ``Λ`` (B, M, q), its output energy ``E``
    (B, M), and which degrees are admissible (B, M, q): the window evaluated and the degree
    in ``[degree_floor, 1]``."""
    floor = det.settings.degree_floor
    for _, _, kernel in _evaluations(det, h, t, U, Y):
        w = kernel.window_evidence
        yield w.evidence, w.energy, w.evaluated[..., None] & (w.degree >= floor) & (w.degree <= 1.0)


def _model_error_need(det, h, t, U, Y) -> np.ndarray:
    """Per flight, the largest ``κ²`` that an admissible single-surface evidence of an
    evaluated window needs to stay at or below :data:`MIN_DIAGNOSIS_THRESHOLD` (0 where
    none does), ``det`` without a model-error level."""
    need = np.zeros(U.shape[0])
    for lam, E, admissible in admissible_window_fits(det, h, t, U, Y):
        with np.errstate(divide="ignore", invalid="ignore"):
            k2 = (lam / MIN_DIAGNOSIS_THRESHOLD - 1.0) / E[..., None]
        need = np.maximum(need, np.max(np.where(admissible & np.isfinite(k2), k2, 0.0),
                                       axis=(1, 2)))
    return need


def _false_alarm_threshold(det, h, tail, probability, excess=None):
    """The :class:`~fdf_fmu.false_alarm.FalseAlarmThreshold` of ``det`` (its model-error
    level declared) from the ``tail`` flights (:func:`_tail_flights`), flown with the
    threshold out of reach: their confirmable scores, every manoeuvre together (and their
    windows' residual excess into ``excess``, one dict per manoeuvre, if given)."""
    excess = excess or [None] * len(tail)
    scores = {mv: _confirmable(det, h, t, U, Y, e) for (mv, t, U, Y), e in zip(tail, excess)}
    return false_alarm_threshold(scores, probability, MIN_DIAGNOSIS_THRESHOLD)


def confirmable_flight_scores(det: Detector, scenarios) -> np.ndarray:
    """Per flight, the largest diagnosis threshold at which ``det`` would name a fault in
    it (:func:`~fdf_fmu.false_alarm.confirmable_scores`, flown with the threshold out of
    reach): what a flight's false alarm needs, or its fault's margin.  The flights must
    share a step and a duration."""
    h = scenarios[0].step_size
    t, U, _, Y, _ = flight_data(list(scenarios), det)
    return _confirmable(det, h, t, U, Y)


def _confirmable(det, h, t, U, Y, excess=None) -> np.ndarray:
    """The confirmable scores of flights ``U``, ``Y`` (flights, steps, ·) for ``det``
    (and their windows' residual excess into the dict ``excess``, if given:
    :func:`_add_residual_excess`)."""
    times, evaluated = [], []
    for tk, o, kernel in _evaluations(det, h, t, U, Y):
        times.append(tk)
        evaluated.append(np.array(o.diagnosis_score, float))
        if excess is not None:
            _add_residual_excess(excess, kernel)
    if not times:
        return np.zeros(U.shape[0])
    return confirmable_scores(evaluated, times, det.settings.isolation_confirm_time)


def _diagnosis_budget(det, h, noise, uncertainty, seeds, usable, amplitudes, duration,
                      safety, tail):
    """``(model_error_level, score, fit, degree_model_error_level, weights)`` from
    fault-free flights with the noise and the model uncertainty.  First the level ``κ``: the
    smallest that keeps every admissible single-surface evidence ``Λ / (1 + κ² E)`` of
    every evaluated window at or below :data:`MIN_DIAGNOSIS_THRESHOLD`, times ``safety``
    on these flights, and at least that level on the ``tail`` flights
    (:func:`_tail_flights`), whose own model draws reach further into that tail than the
    seeds' few; then, with it declared, the
    largest score and normalised residual, and the degree's level ``κ_d``: the
    :data:`DEGREE_COVERAGE` quantile of ``(Λ_i / 4 - 1) / E`` over the estimation windows
    (then the whole flight so far) every whole second, so that ``Λ_i <= 4 (1 + κ_d² E)``
    (the apparent degree within 2σ) there, over every surface, and each surface's own
    quantile over it (``degree_model_error_weights``).  The thresholds are out of reach
    meanwhile, so nothing is adopted that would change what is measured."""
    open_det = thresholds_out_of_reach(det)
    flights = [Scenario(manoeuvre=mv, amplitude=a, duration=duration, step_size=h, noise=noise,
                        uncertainty=uncertainty, seed=s, name=f"cal-diagnosis-{mv}",
                        measurement_delay=det.model.measurement_delays)
               for mv in usable for a in amplitudes for s in seeds]
    t, U, X, Y, _ = flight_data(flights, open_det)
    unlevelled = open_det.with_settings(model_error_level=0.0)
    need = float(_model_error_need(unlevelled, h, t, U, Y).max(initial=0.0))
    tail_need = max((float(_model_error_need(unlevelled, h, *f[1:]).max(initial=0.0))
                     for f in tail), default=0.0)
    # the seeds' few draws need the margin; the tail flights' own draws are hundreds, and
    # the threshold fitted on them with this level states the rate
    level = max(safety * math.sqrt(need), math.sqrt(tail_need))
    kernel = open_det.with_settings(model_error_level=level).kernel(h, batch=len(flights))
    score, fit, need_d, excess = 0.0, 1.0, [], {}
    second = max(1, int(round(1.0 / h)))
    for k in range(len(t)):
        o = kernel.step_batch(U[:, k], Y[:, k], h)
        if np.isfinite(o.diagnosis_score).any():
            score = max(score, float(np.nanmax(o.diagnosis_score)))
            if np.isfinite(o.diagnosis_fit).any():
                fit = max(fit, float(np.nanmax(o.diagnosis_fit)))
            _add_residual_excess(excess, kernel)
        if (k + 1) % second == 0:
            need_d.append(_degree_level_need(kernel))
    degree_level, weights = _degree_levels(np.array(need_d))
    return level, score, fit, degree_level, weights, excess


def _add_residual_excess(excess: dict, kernel) -> None:
    """Into ``excess`` (window life -> per flight, the largest so far): the excess of every
    evaluated window's normalised residual of no fault over its χ² bound without a budget
    (:func:`~fdf_fmu.runtime.diagnosis.consistency_bound`)."""
    w = kernel.window_evidence
    life, evaluated = w.life, w.evaluated
    e = np.where(evaluated, w.residual - chi2_bound(w.dof), -np.inf)
    e = np.where(np.isnan(e), -np.inf, e)
    for f in np.unique(life[evaluated]).tolist():
        top = np.max(np.where(life == f, e, -np.inf), axis=1)
        excess[f] = np.maximum(excess[f], top) if f in excess else top


def _envelope(excess, lives) -> list:
    """The largest excess of each of ``lives`` over every flight of ``excess`` (a dict of
    :func:`_add_residual_excess`, or a list of them); None where none was evaluated."""
    parts = excess if isinstance(excess, list) else [excess]
    out = []
    for f in lives:
        v = [float(np.max(d[f])) for d in parts if f in d]
        out.append(max(v) if v else None)
    return out


def _consistency_budget(seeds: dict, tail: list, safety, probability):
    """``(budget, exponent, lives, tail fit)``: the shape bounds the seeds' excess with
    ``safety`` and the tail flights' as they are (:func:`consistency_budget_shape`); the
    budget is at least each tail flight's own need under that shape, and at least its
    exponential tail's quantile at ``probability``
    (:func:`~fdf_fmu.false_alarm.tail_fit`): the same rate as the threshold's."""
    lives = sorted(set(seeds).union(*tail))
    floor = -np.inf
    seed_env = np.array([safety * v if v is not None else floor
                         for v in _envelope(seeds, lives)])
    tail_env = np.array([v if v is not None else floor for v in _envelope(tail, lives)])
    budget, exponent = consistency_budget_shape(lives, np.maximum(seed_env, tail_env))
    scale = np.array(lives) ** exponent
    need = np.concatenate([np.max([d[f] / s for f, s in zip(lives, scale) if f in d], axis=0)
                           for d in tail])
    finite = np.isfinite(need)
    if not finite.any():
        raise ScenarioError("no false-alarm tail flight lived to an evaluated diagnosis "
                            "window: the calibration flights are too short")
    fit = tail_fit(np.where(finite, need, np.min(need[finite])), probability)
    return max(budget, fit.quantile, 0.0), exponent, lives, fit


#: The exponents the consistency budget's growth over a window's life is chosen from.
CONSISTENCY_EXPONENTS = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0)


def consistency_budget_shape(lives, excess) -> tuple[float, float]:
    """``(consistency_budget, consistency_budget_exponent)``: the curve ``b f^p`` over a
    window's life ``f`` in ``(0, 1]`` that bounds every ``excess`` (of the normalised
    residual over its χ² bound, at ``lives``), with ``p`` from
    :data:`CONSISTENCY_EXPONENTS`: the one whose curve is lowest on average over the
    lives (the first of equal ones).  No positive excess gives ``(0, 0)``."""
    lives = np.asarray(lives, float)
    excess = np.maximum(np.asarray(excess, float), 0.0)
    if not np.all((lives > 0) & (lives <= 1)):
        raise ValueError(f"window lives must be in (0, 1], got {lives}")
    if not excess.any():
        return 0.0, 0.0
    best = None
    for p in CONSISTENCY_EXPONENTS:
        b = float(np.max(excess / lives ** p))
        area = float(np.mean(b * lives ** p))
        if best is None or area < best[0]:
            best = (area, b, p)
    return best[1], best[2]


def _degree_levels(need) -> tuple:
    """``(κ_d, weights)`` from ``need`` (seconds, flights, surfaces): the
    :data:`DEGREE_COVERAGE` quantile over every finite value, and each surface's own over
    it (1 for a surface with no value, or when ``κ_d`` is 0)."""
    def level(v):
        v = v[np.isfinite(v)]
        return math.sqrt(max(float(np.quantile(v, DEGREE_COVERAGE)), 0.0)) if v.size else None
    pooled = level(need) or 0.0
    own = [level(need[..., j]) for j in range(need.shape[-1])]
    return pooled, tuple(1.0 if o is None or pooled == 0.0 else o / pooled for o in own)


def _degree_level_need(kernel) -> np.ndarray:
    """``(Λ_i / 4 - 1) / E`` (flights, surfaces) of every flight's estimation window (nan
    where a surface has not moved)."""
    lam, E = kernel.estimation_window_fits()
    with np.errstate(divide="ignore", invalid="ignore"):
        need = (lam / 4.0 - 1.0) / E[:, None]
    return np.where(np.isfinite(need), need, np.nan)
def _bank_columns(det) -> list[int]:
    """The recorded signals number the surfaces as the model's inputs; the settings hold
    one value per surface of the bank, in its order: these columns, in bank order."""
    return [det.model.input_index(s) for s in det.bank.surfaces]


def _noise_floor(open_det, h, noise, seeds, duration):
    """Largest residual measure of noise-only flights per surface (bank order), and the
    mean windowed noise powers along each direction and in each filter."""
    q, nf, my = len(open_det.bank.surfaces), len(open_det.bank.filters), open_det.model.n_outputs
    quiet = [Scenario(manoeuvre="gentle", amplitude=0.0, duration=duration, step_size=h,
                      noise=noise, uncertainty=0.0, seed=s, name="noise",
                      measurement_delay=open_det.model.measurement_delays) for s in seeds]
    dirs, surface_filter = open_det.kernel(h).output_directions()
    cols = _bank_columns(open_det)
    T0, power_p, power_r, count = np.zeros(q), np.zeros(q), np.zeros(nf), 0
    for r in run_batch(quiet, open_det, record=True, kernel=_seed_kernel(open_det, h, quiet)):
        T0 = np.maximum(T0, r.signals["residual_measure"][:, cols].max(axis=0))
        res = r.signals["residual"].reshape(-1, nf, my)
        p = np.einsum("km,tkm->tk", dirs, res[:, surface_filter])
        power_p += (p * p).sum(axis=0)
        power_r += (res * res).sum(axis=(0, 2))
        count += res.shape[0]
    return T0, power_p / count, power_r / count


def _seed_kernel(det, h, flights):
    """A kernel for the flights with the diagnosis off: the seed's residual measures do
    not depend on it, and it is most of a step's cost."""
    kernel = det.kernel(h, batch=len(flights))
    kernel.diagnosis_enabled = False
    return kernel


def _input_gain(open_det, h, uncertainty, seeds, usable, amplitudes, duration):
    """Largest residual measure per unit input measure of noise-free fault-free flights
    with model uncertainty, per surface (bank order)."""
    flights = [Scenario(manoeuvre=mv, amplitude=a, duration=duration, step_size=h, noise=0.0,
                        uncertainty=uncertainty, seed=s, name=f"cal-{mv}",
                        measurement_delay=open_det.model.measurement_delays)
               for mv in usable for a in amplitudes for s in seeds]
    cols = _bank_columns(open_det)
    k = np.zeros(len(cols))
    for r in run_batch(flights, open_det, record=True,
                       kernel=_seed_kernel(open_det, h, flights)):
        m = r.signals["residual_measure"][:, cols]
        ub = r.signals["input_measure"]
        good = ub > 1e-6
        ratio = m[good] / ub[good, None]
        if ratio.size:
            k = np.maximum(k, ratio.max(axis=0))
    return k
