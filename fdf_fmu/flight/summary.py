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
             "fault_degree_std", "fault_degree_status", "fault_degree_paper", "diagnosis",
             "damaged", "candidate", "detectable_degree")

#: A fault named: single, double or ambiguous (``diagnosis`` 1-3); 4 is model mismatch.
_NAMED = (1, 2, 3)


def true_damage(s: Scenario) -> dict:
    """``{surface: (degree, onset)}`` of every fault of a scenario with a degree > 0."""
    out = {}
    if s.fault_surface is not None and s.fault_degree > 0:
        out[s.fault_surface] = (s.fault_degree, s.fault_onset)
    for surface, degree, onset in getattr(s, "extra_faults", ()):
        if degree > 0:
            out[surface] = (degree, onset)
    return out

class FlightSummary:
    """Per-flight metrics accumulated online (so campaigns need not store signals).

    The verdicts come from the diagnosis (``diagnosis``, ``damaged``, ``candidate``): a
    false alarm is a fault named (diagnosis 1-3) before the first onset or in a fault-free
    flight, a false mismatch is model mismatch (4) there; the detection is the first fault
    named after the onset.  The seed's alarm statistics stay as ``seed_*`` diagnostics.

    A flight is a **numerical failure** when at some step its ``residual_measure`` or
    ``threshold`` is not finite, or the kernel refused its sample (``StepOutput.rejected``,
    read when the kernel provides it).  Its verdicts then say nothing about the detector:
    :meth:`summary` gives ``numerical_failure`` (bool), ``invalid_samples`` (the number
    of such steps) and ``first_invalid_time``, and callers must count the flight as
    neither detected nor missed, neither a false alarm nor a clean run.
    """

    def __init__(self, scenarios, surfaces, U, t, input_names, *, diagnosis_window=0.0):
        B = len(scenarios)
        self.sc, self.surfaces, self.t = scenarios, surfaces, t
        self.input_names = list(input_names)
        self.damage = [true_damage(s) for s in scenarios]
        self.onset = np.array([min([o for _, o in d.values()], default=np.inf)
                               for d in self.damage])
        self.named_pre = np.full(B, np.nan)
        self.named_post = np.full(B, np.nan)
        self.mismatch_pre = np.full(B, np.nan)
        self.mismatch_post = np.full(B, np.nan)
        self.code = np.zeros(B, int)
        self.damaged = np.zeros((B, len(surfaces)), bool)
        self.candidate = np.zeros((B, len(surfaces)), bool)
        self.degrees = np.full((B, len(surfaces)), np.nan)
        self.degree_stds = np.full((B, len(surfaces)), np.nan)
        self.statuses = np.zeros((B, len(surfaces)), int)
        self.wrong_valid_ever = np.zeros(B, bool)
        # the smallest detectable degree of every surface from a diagnosis window after
        # the first onset on, when every window began after it (the whole flight when
        # fault-free): what damage the flight could have revealed (a window reaching back
        # before the onset counts excitation the fault never saw)
        self.detectable = np.full((B, len(surfaces)), np.inf)
        self.detectable_from = self.onset + diagnosis_window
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
        self.first_invalid = np.full(B, np.nan)
        # first significant deflection of the damaged surface after onset (Theorem 1)
        self.excitation = np.full(B, np.nan)
        self.wrong = np.array([[nm not in d for nm in surfaces] for d in self.damage], bool)
        for b, s in enumerate(scenarios):
            if s.fault_surface in surfaces and s.fault_surface in self.damage[b]:
                col = U[b][:, input_names.index(s.fault_surface)]
                idx = np.flatnonzero((t >= s.fault_onset - 1e-12) & (np.abs(col) >= SIGNIFICANT_DEFLECTION))
                if idx.size:
                    self.excitation[b] = t[idx[0]]

    def _update_diagnosis(self, tk, pre, o):
        """The diagnosis verdicts of the step."""
        code = np.asarray(o.diagnosis)
        named, mismatch = np.isin(code, _NAMED), code == 4
        first = lambda prev, now: np.where(now & np.isnan(prev), tk, prev)
        self.named_pre = np.where(pre, first(self.named_pre, named), self.named_pre)
        self.named_post = np.where(~pre, first(self.named_post, named), self.named_post)
        self.mismatch_pre = np.where(pre, first(self.mismatch_pre, mismatch), self.mismatch_pre)
        self.mismatch_post = np.where(~pre, first(self.mismatch_post, mismatch),
                                      self.mismatch_post)
        self.code, self.damaged, self.candidate = code, o.damaged, o.candidate
        self.degrees, self.degree_stds = o.fault_degree, o.fault_degree_std
        self.statuses = o.fault_degree_status
        self.wrong_valid_ever |= (o.damaged & self.wrong & (o.fault_degree_status == 2)).any(axis=1)
        d = getattr(o, "detectable_degree", None)  # None from a kernel without it (a stand-in)
        if d is not None:
            after = (tk >= self.detectable_from - 1e-9) | ~np.isfinite(self.onset)
            self.detectable = np.where(after[:, None], np.fmin(self.detectable, d),
                                       self.detectable)

    def update(self, k, o):
        tk = self.t[k]
        pre = tk < self.onset
        self._update_diagnosis(tk, pre, o)
        bad = ~(np.isfinite(o.residual_measure).all(axis=1) & np.isfinite(o.threshold).all(axis=1))
        rejected = getattr(o, "rejected", None)  # a newer kernel's refused-sample flags
        if rejected is not None:
            bad |= np.asarray(rejected, bool).reshape(bad.shape)
        self.invalid += bad
        self.first_invalid = np.where(bad & np.isnan(self.first_invalid), tk, self.first_invalid)
        with np.errstate(invalid="ignore", over="ignore"):
            ratio = np.max(o.residual_measure / np.maximum(o.threshold, 1e-300), axis=1)
        self.max_ratio_pre = np.where(pre, np.maximum(self.max_ratio_pre, ratio), self.max_ratio_pre)
        self.max_ratio_post = np.where(~pre, np.maximum(self.max_ratio_post, ratio), self.max_ratio_post)
        al = o.alarm.any(axis=1)
        self.first_alarm_pre = np.where(pre & al & np.isnan(self.first_alarm_pre), tk, self.first_alarm_pre)
        self.first_alarm_post = np.where(~pre & al & np.isnan(self.first_alarm_post), tk,
                                         self.first_alarm_post)
        self.iso, self.iso_time, self.det_time = o.isolated_surface, o.isolation_time, o.detection_time
        seed = getattr(o, "seed_isolated_surface", None)  # the kernel's diagnostic only
        self.seed_iso = None if seed is None else np.asarray(seed)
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
        damage = self.damage[b]
        faulty = bool(damage)
        det_t = self.named_post[b] if faulty else np.nan
        invalid = int(self.invalid[b])
        # fmin ignores a nan (not yet): the first of the two times, nan if neither
        named_free = self.named_pre[b] if faulty else np.fmin(self.named_pre[b],
                                                              self.named_post[b])
        mismatch_free = self.mismatch_pre[b] if faulty else np.fmin(self.mismatch_pre[b],
                                                                    self.mismatch_post[b])
        seed_pre, seed_post = self.first_alarm_pre[b], self.first_alarm_post[b]
        seed_false = bool(np.isfinite(seed_pre) or (not faulty and np.isfinite(seed_post)))
        names = lambda mask: [self.surfaces[i] for i in np.flatnonzero(mask)]
        damaged = names(self.damaged[b])
        out = {
            "numerical_failure": invalid > 0,
            "invalid_samples": invalid,
            "first_invalid_time": f(self.first_invalid[b]),
            "scenario": s.name,
            "fault_surface": s.fault_surface if faulty else None,
            "fault_degree": s.fault_degree if faulty else 0.0,
            "fault_onset": s.fault_onset if faulty else None,
            "true_damage": {k: v[0] for k, v in damage.items()},
            "false_alarm": bool(np.isfinite(named_free)),
            "first_false_alarm_time": f(named_free),
            "false_mismatch": bool(np.isfinite(mismatch_free)),
            "seed_false_alarm": seed_false,
            "seed_detection_time": f(seed_post) if faulty else None,
            "seed_first_false_alarm_time": f(seed_pre) if faulty else f(np.fmin(seed_pre,
                                                                               seed_post)),
            "max_ratio_fault_free": float(self.max_ratio_pre[b] if faulty
                                          else max(self.max_ratio_pre[b], self.max_ratio_post[b])),
            "detected": bool(faulty and np.isfinite(det_t)),
            "detection_time": f(det_t),
            "detection_delay": f(det_t - self.onset[b]) if faulty else None,
            "excitation_time": f(self.excitation[b]),
            "delay_from_excitation": f(det_t - self.excitation[b]) if faulty else None,
            "diagnosis": int(self.code[b]),
            "damaged": damaged,
            "candidates": names(self.candidate[b]),
            "degrees": {nm: f(self.degrees[b, self.surfaces.index(nm)]) for nm in damaged},
            "degree_stds": {nm: f(self.degree_stds[b, self.surfaces.index(nm)]) for nm in damaged},
            "degree_statuses": {nm: int(self.statuses[b, self.surfaces.index(nm)])
                                for nm in damaged},
            # every input, as the FMU masters record them (an unmonitored one: None)
            "detectable_degrees": {nm: f(self.detectable[b, self.surfaces.index(nm)])
                                   if nm in self.surfaces else None
                                   for nm in self.input_names},
            "all_damage_named": bool(faulty and set(damaged) == set(damage)),
            "wrong_surface_valid": bool(self.wrong_valid_ever[b]),
            "isolated_surface": self.surfaces[iso - 1] if iso else None,
            "seed_isolated_surface": self._seed_isolated(b),
            "isolation_time": f(self.iso_time[b]),
            "correctly_isolated": bool(faulty and iso and self.surfaces[iso - 1] == s.fault_surface),
        }
        out.update(self._degree_summary(b))
        return out

    def _seed_isolated(self, b):
        """The seed's latched isolation (in-process kernel only; None otherwise)."""
        seed = getattr(self, "seed_iso", None)
        if seed is None or not int(seed[b]):
            return None
        return self.surfaces[int(seed[b]) - 1]

    def _degree_summary(self, b) -> dict:
        f = lambda v: None if not np.isfinite(v) else float(v)
        return {
            "fault_degree_estimate": f(self.z_end[b]),
            "fault_degree_std": f(self.z_std_end[b]),
            "fault_degree_status": int(self.status_end[b]),
            "fault_degree_paper_eq20": f(self.zp_end[b]),
            "fault_degree_estimate_3s": f(self.z_at3[b]),
            "fault_degree_std_3s": f(self.z_std_at3[b]),
            "fault_degree_status_3s": int(self.status_at3[b]),
            "fault_degree_paper_eq20_3s": f(self.zp_at3[b]),
        }
