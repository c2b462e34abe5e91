"""The diagnosis threshold for a stated false-alarm probability.

A fault-free flight names a fault when its diagnosis score stays above the threshold for
``isolation_confirm_time`` (docs/theory.md §13).  So each fault-free calibration flight,
flown with the threshold out of reach, gives one number: its *confirmable score*, the
largest threshold it would still cross for that long (:func:`confirmable_scores`).  The
threshold for a per-flight false-alarm probability ``p`` is the ``1 - p`` quantile of those
numbers over the calibration's flights, every manoeuvre together.  That far tail lies
beyond any affordable sample, so it is extrapolated by peaks over threshold: the excesses
of the largest :data:`TAIL_SHARE` of the flights over their smallest are fitted by an
exponential (a generalised Pareto of shape 0, the extreme-value domain of chi-square-like
statistics such as the GLR's), whose scale is their mean.  Each manoeuvre's own share of
the tail is reported beside it: which manoeuvres carry the false alarms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = ["TAIL_SHARE", "FalseAlarmThreshold", "TailFit", "confirmable_scores",
           "false_alarm_threshold", "format_false_alarm", "tail_fit"]

#: The share of a manoeuvre's flights, its largest scores, whose excesses are fitted.
TAIL_SHARE = 0.2

#: Bootstrap resamples of each fit (for the interval of its quantile) and their seed.
RESAMPLES = 400
_BOOTSTRAP_SEED = 2027


@dataclass(frozen=True)
class TailFit:
    """The exponential tail of fault-free flights' confirmable scores.

    Attributes
    ----------
    flights : int
        Flights fitted.
    onset : float
        The score the tail is fitted above (the ``1 - TAIL_SHARE`` sample quantile).
    share : float
        The fraction of the flights above ``onset``.
    scale : float
        Mean excess over ``onset`` of the scores above it: the exponential's scale.
    largest : float
        The largest score of the flights.
    quantile : float
        The score exceeded with the stated probability: ``onset + scale ln(share / p)``.
    interval : tuple of float
        The 5 % and 95 % bootstrap quantiles of ``quantile`` (flights resampled).
    """
    flights: int
    onset: float
    share: float
    scale: float
    largest: float
    quantile: float
    interval: tuple

    def to_dict(self) -> dict:
        """A JSON-ready record."""
        return {"flights": self.flights, "onset": self.onset, "share": self.share,
                "scale": self.scale, "largest": self.largest, "quantile": self.quantile,
                "interval": list(self.interval)}

    def exceedance(self, threshold: float) -> float:
        """The fitted probability that a flight crosses ``threshold``."""
        if threshold <= self.onset:
            return float("nan")  # below the fitted tail: not modelled
        return self.share * math.exp(-(threshold - self.onset) / self.scale)


@dataclass(frozen=True)
class FalseAlarmThreshold:
    """The diagnosis threshold for a stated per-flight false-alarm probability.

    Attributes
    ----------
    probability : float
        The stated probability that a fault-free flight of the calibration's kind names a
        fault.
    threshold : float
        The larger of ``floor`` and the fitted tail's quantile.
    floor : float
    governed_by : str
        ``"tail"`` or ``"floor"``.
    fit : TailFit
        The tail of every manoeuvre's flights together.
    manoeuvres : tuple of (str, int, float, float)
        Per manoeuvre: its flights, its largest score, and its own probability at the
        threshold with the fit's scale (its share above the fit's onset, extrapolated):
        which manoeuvres carry the tail.
    """
    probability: float
    threshold: float
    floor: float
    governed_by: str
    fit: TailFit
    manoeuvres: tuple

    def to_dict(self) -> dict:
        """A JSON-ready record (the calibration's)."""
        return {"probability": self.probability, "threshold": self.threshold,
                "floor": self.floor, "governed_by": self.governed_by,
                "tail": dict(self.fit.to_dict(),
                             fitted_probability=self.fit.exceedance(self.threshold)),
                "manoeuvres": [{"manoeuvre": mv, "flights": n, "largest": top,
                                "fitted_probability": p}
                               for mv, n, top, p in self.manoeuvres]}


def confirmable_scores(scores, times, wait: float) -> np.ndarray:
    """Per flight, the largest threshold its score exceeds at every evaluation of a span
    of at least ``wait`` seconds: what it would confirm.

    Parameters
    ----------
    scores : array_like, (evaluations, flights)
        Diagnosis scores at the evaluations, with the threshold out of reach (nan: nothing
        evaluated, which counts as no fault).
    times : array_like, (evaluations,)
        Their times, increasing.
    wait : float
        ``isolation_confirm_time``.

    Returns
    -------
    ndarray, (flights,)
        0 where no span of the flight lasts ``wait``.
    """
    s = np.asarray(scores, float)
    times = np.asarray(times, float)
    if s.ndim != 2 or times.shape != (s.shape[0],):
        raise ValueError(f"scores must be (evaluations, flights) with one time per evaluation, "
                         f"got shapes {s.shape} and {times.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError("evaluation times must increase")
    s = np.where(np.isfinite(s), np.maximum(s, 0.0), 0.0)
    best = np.zeros(s.shape[1])
    tol = 1e-9 * max(1.0, float(np.abs(times).max(initial=0.0)))
    # the span that ends at evaluation e starts at the latest evaluation wait before it
    start = np.searchsorted(times, times - wait + tol, side="right") - 1
    for e in np.flatnonzero(start >= 0):
        best = np.maximum(best, s[start[e]:e + 1].min(axis=0))
    return best


def tail_fit(scores, probability: float) -> TailFit:
    """Fit the exponential tail of fault-free flights' confirmable ``scores`` and its
    ``1 - probability`` quantile (see the module docstring).

    Raises
    ------
    ValueError
        Fewer flights than give five tail excesses, or ``probability`` not below the
        tail's share.
    """
    x = np.asarray(scores, float)
    if not 0 < probability < TAIL_SHARE:
        raise ValueError(f"the false-alarm probability must be in (0, {TAIL_SHARE:g}), "
                         f"got {probability!r}")
    need = math.ceil(5 / TAIL_SHARE)
    if x.ndim != 1 or x.size < need or not np.all(np.isfinite(x)):
        raise ValueError(f"a false-alarm tail needs at least {need} finite flight scores, "
                         f"got {x.size}")
    onset, share, scale, quantile = _exponential_tail(x, probability)
    rng = np.random.default_rng(_BOOTSTRAP_SEED)
    again = [_exponential_tail(rng.choice(x, x.size), probability)[3]
             for _ in range(RESAMPLES)]
    lo, hi = np.quantile(again, [0.05, 0.95])
    return TailFit(int(x.size), onset, share, scale, float(x.max()), quantile,
                   (float(lo), float(hi)))


def _exponential_tail(x, probability):
    """``(onset, share, scale, quantile)`` of the excesses of the top ``TAIL_SHARE`` of ``x``;
    the exponential's maximum-likelihood scale is their mean (scipy's fit, location 0)."""
    k = max(1, int(round(TAIL_SHARE * x.size)))
    top = np.sort(x)[-k - 1:]
    onset = float(top[0])
    _, scale = stats.expon.fit(top[1:] - onset, floc=0.0)
    scale = max(float(scale), 1e-12)  # every tail score equal: a step, no spread
    share = k / x.size
    return onset, share, scale, onset + scale * math.log(share / probability)


def false_alarm_threshold(scores_by_manoeuvre: dict, probability: float,
                          floor: float) -> FalseAlarmThreshold:
    """The threshold that a fault-free flight crosses with ``probability``, fitted on the
    tail of every manoeuvre's flights together, and at least ``floor``.

    Parameters
    ----------
    scores_by_manoeuvre : dict of str to array_like
        Each manoeuvre's confirmable scores (:func:`confirmable_scores`), one per
        fault-free flight.
    probability : float
        The stated per-flight false-alarm probability.
    floor : float
        The least threshold, whatever the flights gave.
    """
    if not scores_by_manoeuvre:
        raise ValueError("no calibration manoeuvre to fit a false-alarm tail on")
    groups = {mv: np.asarray(x, float) for mv, x in scores_by_manoeuvre.items()}
    fit = tail_fit(np.concatenate(list(groups.values())), probability)
    threshold, governed = ((fit.quantile, "tail") if fit.quantile > floor
                           else (float(floor), "floor"))
    # a manoeuvre's share above the common onset, carried out with the common scale
    decay = math.exp(-(threshold - fit.onset) / fit.scale)
    per = tuple((mv, int(x.size), float(x.max(initial=0.0)),
                 float(np.mean(x > fit.onset)) * decay if x.size else float("nan"))
                for mv, x in groups.items())
    return FalseAlarmThreshold(probability, float(threshold), floor, governed, fit, per)


def format_false_alarm(record: dict) -> str:
    """What a calibration's false-alarm record (:meth:`FalseAlarmThreshold.to_dict`) says,
    for the command line."""
    tail = record["tail"]
    lo, hi = tail["interval"]
    how = (f"the tail's quantile (90 % interval {lo:.4g}-{hi:.4g})"
           if record["governed_by"] == "tail" else
           f"the floor; the tail's quantile is {tail['quantile']:.4g}")
    lines = [f"diagnosis threshold {record['threshold']:.4g}: a fault-free flight names a "
             f"fault with probability {record['probability']:.3g}, {how}; exponential tail "
             f"of {tail['flights']} flights (scale {tail['scale']:.3g} above "
             f"{tail['onset']:.4g}, largest {tail['largest']:.4g})"]
    for m in record["manoeuvres"]:
        lines.append(f"  {m['manoeuvre']:16s} {m['flights']:4d} flights, largest "
                     f"{m['largest']:.4g}, probability {m['fitted_probability']:.2g}")
    return "\n".join(lines)
