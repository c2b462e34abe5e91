"""Residual evaluation: moving mean squares, adaptive threshold, alarms, detection and
isolation (seed section 3), vectorised over a batch of flights.

Every function takes the previous values of the decision state it updates and returns
new arrays (it never writes its arguments), so the kernel can drop a step's result.
"""

from __future__ import annotations

import math

import numpy as np

from .settings import DetectorSettings
from .spec import Discretisation

__all__ = ["MeanSquareLayout", "SettingsArrays", "Evaluation", "Measures", "Detection", "Isolation",
           "measures", "detect", "isolate"]


class MeanSquareLayout:
    """Columns of the moving mean squares ``S = [Sa (q), Su (1), Sp (q), Sr (nf)]``.

    ``Sa``: each surface's coordinate ``a``; ``Su``: the input measure's ``‖u‖²`` (and
    weighted ``‖y‖²``); ``Sp``: ``d̂_i^T r``; ``Sr``: each filter's ``‖r‖²``.  ``Sa`` and
    ``Su`` are adjacent so that one square root gives the measures and ``ū``
    (``root``).
    """

    def __init__(self, q: int, nf: int):
        self.Sa = slice(0, q)
        self.Su = q
        self.Sp = slice(q + 1, 2 * q + 1)
        self.Sr = slice(2 * q + 1, 2 * q + 1 + nf)
        self.root = slice(0, q + 1)
        self.width = 2 * q + 1 + nf


class SettingsArrays:
    """The vector settings as float arrays, in the order the step uses them.

    Parameters
    ----------
    s : DetectorSettings
    surface_filter : ndarray of int, (q,)
        Filter of each surface.
    n_filters, n_outputs : int
    """

    def __init__(self, s: DetectorSettings, surface_filter, n_filters: int, n_outputs: int):
        q = len(surface_filter)
        self.T0 = np.array(s.noise_threshold, float)
        self.k = np.array(s.input_gain, float)
        self.fixed = np.array(s.fixed_threshold, float)
        w = np.array(s.output_noise_std, float) if s.output_noise_std else np.ones(n_outputs)
        self.whiten = 1.0 / w  # estimator weights per output
        self.noise_p = np.array(s.noise_power_direction or np.zeros(q), float)
        npf = np.array(s.noise_power_filter or np.zeros(n_filters), float)
        self.noise_r = npf[surface_filter]  # noise power of each surface's filter


class Evaluation:
    """What the evaluation of one step needs for a step size and the current settings.

    The moving mean squares ``S = [Sa (q), Su (1), Sp (q), Sr (nf)]`` are updated as
    ``S' = β S + (sq @ A)`` where ``sq`` is the elementwise square of the tail
    ``[r, a, p, u, y]`` of the step's product and ``A`` sums and weights it with the
    factors ``1 - β`` folded in.
    """

    def __init__(self, s: DetectorSettings, arrays: SettingsArrays, d: Discretisation,
                 h: float, batch: int):
        self.settings, self.arrays = s, arrays
        self.q = q = d.q
        self.S = S = MeanSquareLayout(q, d.nf)
        self._set_mean_squares(s, d, h)
        # purity: [Sp, Sr of each surface's filter] - noise, floored at [0, 1e-300]
        self.pidx = np.concatenate([np.arange(S.Sp.start, S.Sp.stop),
                                    S.Sr.start + d.surface_filter])
        self.noise = np.concatenate([arrays.noise_p, arrays.noise_r])
        self.floor = np.array([0.0] * q + [1e-300] * q)
        tol = 1e-9 * h
        self.alarm_after = s.persistence_time - tol
        # a positive candidate has cand_time >= h: comparing with max(., h/2) also says cand > 0
        self.isolate_after = max(s.isolation_confirm_time - tol, 0.5 * h)
        self.valid_after = s.degree_min_time - 1e-9 * h
        self.count_step = np.array([float(d.my), h])  # estimator counters [N m_y, time]
        self.fixed = (np.broadcast_to(s.threshold_scale * arrays.fixed, (batch, q))
                      if s.threshold_mode != 0 else None)
        # isolation looks at every surface whose measure is above what noise alone gives
        self.noise_floor = s.threshold_scale * arrays.T0
        # surfaces are in bank order, filter by filter: each filter's block starts here
        self.filter_groups = (np.flatnonzero(np.diff(d.surface_filter, prepend=-1))
                              if d.nf > 1 else None)
        self.other_filters = ~np.eye(d.nf, dtype=bool)  # row j: the filters other than j
        self.surface_filter = d.surface_filter
        self.std_factor = s.degree_std_inflation
        self.rows = np.arange(batch)

    def _set_mean_squares(self, s: DetectorSettings, d: Discretisation, h: float):
        q, nf, mu, my, R, S = d.q, d.nf, d.mu, d.my, d.R, self.S
        bw = math.exp(-h / s.window_time)
        bu = math.exp(-h / s.input_time_constant)
        # rows: the squared tail [r (R), a (q), p (q), u (mu), y (my)] of the product
        A = np.zeros((R + 2 * q + mu + my, S.width))
        for j in range(nf):  # r^2 -> Sr of its filter
            A[j * my:(j + 1) * my, S.Sr.start + j] = 1 - bw
        A[R:R + q, S.Sa] = (1 - bw) * np.eye(q)  # a^2 -> Sa
        A[R + q:R + 2 * q, S.Sp] = (1 - bw) * np.eye(q)  # p^2 -> Sp
        A[R + 2 * q:R + 2 * q + mu, S.Su] = 1 - bu  # u^2 -> Su
        A[R + 2 * q + mu:, S.Su] = (1 - bu) * s.state_weight  # y^2 -> Su
        self.A = A
        self.beta = np.array([bw] * q + [bu] + [bw] * (q + nf))


class Measures:
    """Measures, threshold and alarms of one step (arrays with a batch axis).

    Attributes
    ----------
    S : ndarray, (B, 2q+nf+1)
        Updated moving mean squares ``[Sa, Su, Sp, Sr]``.
    measure, threshold : ndarray, (B, q)
    input_measure : ndarray, (B,)
        ``ū``.
    alarm_time : ndarray, (B, q)
        How long each measure has been above its threshold.
    alarm : ndarray of bool, (B, q)
    purity : ndarray, (B, q)
    """

    __slots__ = ("S", "measure", "threshold", "input_measure", "alarm_time", "alarm", "purity")

    def __init__(self, S, measure, threshold, input_measure, alarm_time, alarm, purity):
        self.S, self.measure, self.threshold = S, measure, threshold
        self.input_measure, self.alarm_time, self.alarm = input_measure, alarm_time, alarm
        self.purity = purity


def measures(ev: Evaluation, S_prev, tail, alarm_time_prev, h: float) -> Measures:
    """Moving RMS measures, the threshold, alarms and purity from the squared tail of the
    step's product."""
    q, s, c = ev.q, ev.settings, ev.arrays
    S = S_prev * ev.beta + np.square(tail) @ ev.A
    root = np.sqrt(S[:, ev.S.root])  # [measures, ū]
    measure = root[:, :q]
    if ev.fixed is None:  # adaptive: s (T0 + k ū)
        thr = root[:, q:q + 1] * c.k
        thr += c.T0
        if s.threshold_scale != 1.0:
            thr *= s.threshold_scale
    else:
        thr = ev.fixed
    above = measure > thr
    alarm_time = np.where(above, alarm_time_prev + h, 0.0)
    alarm = above & (alarm_time >= ev.alarm_after)  # `above`: persistence_time may be 0
    # purity: windowed energy along the surface's direction over the filter's energy,
    # with the sensor-noise share of each removed (noise spreads over all m outputs
    # and would otherwise hold purity below 1 for a small fault in gentle flight);
    # along = max(Sp - noise, 0), purity = along / max(Sr - noise, along, 1e-300)
    ar = np.maximum(S.take(ev.pidx, axis=1) - ev.noise, ev.floor)
    along = ar[:, :q]
    purity = along / np.maximum(ar[:, q:], along)  # in [0, 1]
    return Measures(S, measure, thr, root[:, q], alarm_time, alarm, purity)


class Detection:
    """The latched detection: ``detected`` (B,) bool and its ``detection_time`` (nan
    before)."""

    __slots__ = ("detected", "detection_time")

    def __init__(self, detected, detection_time):
        self.detected, self.detection_time = detected, detection_time


def detect(alarm, detected_prev, detection_time_prev, t) -> Detection:
    """A flight is detected from its first alarm on (latched); the time is ``t``."""
    detected = detected_prev | np.logical_or.reduce(alarm, axis=1)
    return Detection(detected, np.where(detected ^ detected_prev, t, detection_time_prev))


class Isolation:
    """The isolation search of one step.

    Attributes
    ----------
    cand : ndarray of int, (B,)
        Current candidate surface (1-based, 0 = none) and ``cand_time``, how long it has
        been the candidate.
    cand_time : ndarray, (B,)
    isolated : ndarray of int, (B,)
        Latched isolated surface (1-based, 0 = none) and ``isolation_time`` (nan before).
    isolation_time : ndarray, (B,)
    new : ndarray of bool, (B,)
        Isolated at this step (the estimator starts).
    """

    __slots__ = ("cand", "cand_time", "isolated", "isolation_time", "new")

    def __init__(self, cand, cand_time, isolated, isolation_time, new):
        self.cand, self.cand_time, self.isolated = cand, cand_time, isolated
        self.isolation_time, self.new = isolation_time, new


def isolate(ev: Evaluation, m: Measures, searching, prev, t, h: float) -> Isolation:
    """The candidate surface and the latched isolation for the flights ``searching``
    (detected, not yet isolated); ``prev`` is the previous :class:`Isolation` state.

    Once a fault is detected, the candidate is the surface whose direction best explains
    its filter's residual, among all surfaces above their noise floor, not only the
    alarming ones: a fault outside a filter's subset can make a coordinate of that filter
    alarm first, while the true surface, already clearly above noise and with purity 1 in
    its own filter, has not yet persisted above its threshold.  Purity saturates at 1 once
    the noise share is removed, so several surfaces can tie there; the tie goes to the
    strongest evidence (measure over its noise floor), added at a weight (1e-9) far below
    any meaningful purity difference.
    """
    s, purity, rows = ev.settings, m.purity, ev.rows
    strength = m.measure / ev.noise_floor
    score = np.where(searching[:, None] & (strength > 1.0),
                     purity + 1e-9 * np.minimum(strength, 1e3), -1.0)
    best = score.argmax(axis=1)
    best_purity = purity[rows, best]
    pos = (best_purity >= s.min_purity) & (score[rows, best] >= 0.0)
    if ev.filter_groups is not None:
        # ambiguity: another filter's best surface explains its residual nearly as well
        # (on this airframe a tail's column lies 99.6 % inside the aileron span): wait
        fbest = np.maximum.reduceat(score, ev.filter_groups, axis=1)  # per filter
        rival = np.where(ev.other_filters[ev.surface_filter[best]], fbest, -1.0).max(axis=1)
        pos &= best_purity - rival >= s.purity_margin
    cand = np.where(pos, best + 1, 0)
    cand_time = np.where(pos, np.where(cand == prev.cand, prev.cand_time + h, h), 0.0)
    new = (cand_time >= ev.isolate_after) & searching
    return Isolation(cand, cand_time, np.where(new, cand, prev.isolated),
                     np.where(new, t, prev.isolation_time), new)
