"""What a flight gives: every signal over time and the verdicts (:class:`FlightResult`),
accumulated online so that campaigns need not keep the signals (:class:`FlightSummary`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .scenario import SIGNIFICANT_DEFLECTION, Scenario

__all__ = ["FlightResult", "FlightSummary", "RECORDED_SIGNALS"]

@dataclass(eq=False)
class FlightResult:
    """Every signal of one flight (arrays over time on axis 0) and its summary."""

    scenario: Scenario
    surface_names: list
    t: np.ndarray
    u: np.ndarray
    x: np.ndarray
    y: np.ndarray
    signals: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)

RECORDED_SIGNALS = ("residual", "residual_coordinate", "residual_measure", "threshold", "alarm",
             "purity", "input_measure", "fault_detected", "isolated_surface", "fault_degree",
             "fault_degree_std", "fault_degree_status", "fault_degree_paper")

class FlightSummary:
    """Per-flight metrics accumulated online (so campaigns need not store signals).

    A flight is a **numerical failure** when at some step its ``residual_measure`` or
    ``threshold`` is not finite, or the kernel refused its sample (``StepOutput.rejected``,
    read when the kernel provides it).  Its verdicts then say nothing about the detector:
    :meth:`summary` gives ``numerical_failure`` (bool) and ``invalid_samples`` (the number
    of such steps), and callers must count the flight as neither detected nor missed,
    neither a false alarm nor a clean run.
    """

    def __init__(self, scenarios, surfaces, U, t, input_names):
        B = len(scenarios)
        self.sc, self.surfaces, self.t = scenarios, surfaces, t
        self.onset = np.array([s.fault_onset if s.fault_surface else np.inf for s in scenarios])
        self.true = np.array([surfaces.index(s.fault_surface) + 1 if s.fault_surface in surfaces
                              else 0 for s in scenarios])
        self.first_alarm_pre = np.full(B, np.nan)
        self.first_alarm_post = np.full(B, np.nan)
        self.max_ratio_pre = np.zeros(B)
        self.max_ratio_post = np.zeros(B)
        self.iso = np.zeros(B, int)
        self.iso_time = np.full(B, np.nan)
        self.det_time = np.full(B, np.nan)
        self.z_at3 = np.full(B, np.nan)
        self.zp_at3 = np.full(B, np.nan)
        self.z_std_at3 = np.full(B, np.nan)
        self.status_at3 = np.zeros(B, int)
        self.z_end = np.full(B, np.nan)
        self.z_std_end = np.full(B, np.nan)
        self.zp_end = np.full(B, np.nan)
        self.status_end = np.zeros(B, int)
        self.invalid = np.zeros(B, np.int64)
        # first significant deflection of the damaged surface after onset (Theorem 1)
        self.excitation = np.full(B, np.nan)
        for b, s in enumerate(scenarios):
            if s.fault_surface in surfaces:
                col = U[b][:, input_names.index(s.fault_surface)]
                idx = np.flatnonzero((t >= s.fault_onset - 1e-12) & (np.abs(col) >= SIGNIFICANT_DEFLECTION))
                if idx.size:
                    self.excitation[b] = t[idx[0]]

    def update(self, k, o):
        tk = self.t[k]
        pre = tk < self.onset
        bad = ~(np.isfinite(o.residual_measure).all(axis=1) & np.isfinite(o.threshold).all(axis=1))
        rejected = getattr(o, "rejected", None)  # a newer kernel's refused-sample flags
        if rejected is not None:
            bad |= np.asarray(rejected, bool).reshape(bad.shape)
        self.invalid += bad
        with np.errstate(invalid="ignore", over="ignore"):
            ratio = np.max(o.residual_measure / np.maximum(o.threshold, 1e-300), axis=1)
        self.max_ratio_pre = np.where(pre, np.maximum(self.max_ratio_pre, ratio), self.max_ratio_pre)
        self.max_ratio_post = np.where(~pre, np.maximum(self.max_ratio_post, ratio), self.max_ratio_post)
        al = o.alarm.any(axis=1)
        self.first_alarm_pre = np.where(pre & al & np.isnan(self.first_alarm_pre), tk, self.first_alarm_pre)
        self.first_alarm_post = np.where(~pre & al & np.isnan(self.first_alarm_post), tk,
                                         self.first_alarm_post)
        self.iso, self.iso_time, self.det_time = o.isolated_surface, o.isolation_time, o.detection_time
        B = len(self.sc)
        rows = np.arange(B)
        col = np.maximum(self.iso - 1, 0)
        z = np.where(self.iso > 0, o.fault_degree[rows, col], np.nan)
        zs = np.where(self.iso > 0, o.fault_degree_std[rows, col], np.nan)
        zp = np.where(self.iso > 0, o.fault_degree_paper[rows, col], np.nan)
        st = np.where(self.iso > 0, o.fault_degree_status[rows, col], 0)
        at3 = (self.iso > 0) & (np.abs(tk - (self.iso_time + 3.0)) < 0.5 * (self.t[1] - self.t[0]))
        self.z_at3 = np.where(at3, z, self.z_at3)
        self.zp_at3 = np.where(at3, zp, self.zp_at3)
        self.z_std_at3 = np.where(at3, zs, self.z_std_at3)
        self.status_at3 = np.where(at3, st, self.status_at3)
        self.z_end, self.z_std_end, self.zp_end, self.status_end = z, zs, zp, st

    def summary(self, b) -> dict:
        s = self.sc[b]
        f = lambda v: None if not np.isfinite(v) else float(v)
        iso = int(self.iso[b])
        faulty = s.fault_surface is not None and s.fault_degree > 0
        det_t = self.first_alarm_post[b] if faulty else np.nan
        invalid = int(self.invalid[b])
        return {
            "numerical_failure": invalid > 0,
            "invalid_samples": invalid,
            "scenario": s.name,
            "fault_surface": s.fault_surface if faulty else None,
            "fault_degree": s.fault_degree if faulty else 0.0,
            "fault_onset": s.fault_onset if faulty else None,
            "false_alarm": bool(np.isfinite(self.first_alarm_pre[b]) or
                                (not faulty and np.isfinite(self.first_alarm_post[b]))),
            "first_false_alarm_time": f(self.first_alarm_pre[b]) if faulty else
            f(np.nanmin([self.first_alarm_pre[b], self.first_alarm_post[b]])
              if np.isfinite([self.first_alarm_pre[b], self.first_alarm_post[b]]).any() else np.nan),
            "max_ratio_fault_free": float(self.max_ratio_pre[b] if faulty
                                          else max(self.max_ratio_pre[b], self.max_ratio_post[b])),
            "detected": bool(faulty and np.isfinite(det_t)),
            "detection_time": f(det_t),
            "detection_delay": f(det_t - s.fault_onset) if faulty else None,
            "excitation_time": f(self.excitation[b]),
            "delay_from_excitation": f(det_t - self.excitation[b]) if faulty else None,
            "isolated_surface": self.surfaces[iso - 1] if iso else None,
            "isolation_time": f(self.iso_time[b]),
            "correctly_isolated": bool(faulty and iso and self.surfaces[iso - 1] == s.fault_surface),
            "fault_degree_estimate": f(self.z_end[b]),
            "fault_degree_std": f(self.z_std_end[b]),
            "fault_degree_status": int(self.status_end[b]),
            "fault_degree_paper_eq20": f(self.zp_end[b]),
            "fault_degree_estimate_3s": f(self.z_at3[b]),
            "fault_degree_std_3s": f(self.z_std_at3[b]),
            "fault_degree_status_3s": int(self.status_at3[b]),
            "fault_degree_paper_eq20_3s": f(self.zp_at3[b]),
        }
