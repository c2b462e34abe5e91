"""In-process reference simulation: the damaged plant (exact ZOH), seeded sensor noise
and model uncertainty, driven through the runtime kernel, for one flight or a batch.

The FMU co-simulation (:mod:`fdf_fmu.cosim`) runs the same scenario through the FMUs
with the same inputs, noise and perturbed plant, so the two can be compared signal by
signal.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .bank import zoh
from .detector import Detector
from .manoeuvres import DEG, MANOEUVRES, ManoeuvreError, load_manoeuvre_csv, manoeuvre
from .model import LinearModel

__all__ = ["Scenario", "SimulationResult", "ScenarioError", "run_scenario", "run_batch",
           "scenario_setup", "flight_data", "FlightSummary", "RECORDED_SIGNALS",
           "paper_scenario", "perturbed_model", "sensor_noise", "scenario_inputs",
           "simulate_plant", "SIGNIFICANT_DEFLECTION"]

#: A surface deflection counts as "significant" for the excitation-based delay above this.
SIGNIFICANT_DEFLECTION = 0.25 * DEG


class ScenarioError(ValueError):
    """A scenario value is invalid; the message names it."""


@dataclass(frozen=True)
class Scenario:
    """One flight.

    Attributes
    ----------
    manoeuvre : str
        A name from :data:`fdf_fmu.manoeuvres.MANOEUVRES` or a CSV path.
    amplitude : float
        Scale of the manoeuvre.
    duration, step_size : float
        Seconds; the communication step ``h`` of the sampled-data filter.
    fault_surface : str or None
        Damaged surface (an input name), or None for a fault-free flight.
    fault_degree : float
        ``Z`` in [0, 1]: the fraction of the surface that is gone.
    fault_onset : float
        Seconds.
    noise : float
        Sensor noise as a multiple of the detector's documented ``output_noise_std``.
    uncertainty : float
        Model uncertainty: every entry of the plant's A and B is multiplied by
        ``1 + uncertainty·ε``, ``ε`` uniform in [-1, 1] (seeded).
    seed : int
        Seeds the noise and the perturbation (independent streams).
    """

    manoeuvre: str = "hard"
    amplitude: float = 1.0
    duration: float = 15.0
    step_size: float = 0.01
    fault_surface: str | None = None
    fault_degree: float = 0.0
    fault_onset: float = 5.0
    noise: float = 1.0
    uncertainty: float = 0.0
    seed: int = 0
    name: str = "custom"

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.step_size))

    def validate(self, model: LinearModel):
        for k in ("amplitude", "duration", "step_size", "fault_degree", "fault_onset", "noise",
                  "uncertainty"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
                raise ScenarioError(f"scenario {k} must be a finite number, got {v!r}")
        if self.step_size <= 0 or self.duration <= 0:
            raise ScenarioError(f"duration and step_size must be > 0, got {self.duration!r}, "
                                f"{self.step_size!r}")
        if abs(self.duration / self.step_size - self.steps) > 1e-6:
            raise ScenarioError(f"duration {self.duration} is not a whole number of steps of "
                                f"{self.step_size}")
        if not 0.0 <= self.fault_degree <= 1.0:
            raise ScenarioError(f"fault_degree Z must be in [0, 1], got {self.fault_degree!r}")
        for k in ("amplitude", "noise", "uncertainty", "fault_onset"):
            if getattr(self, k) < 0:
                raise ScenarioError(f"scenario {k} must be >= 0, got {getattr(self, k)!r}")
        if self.uncertainty >= 1:
            raise ScenarioError(f"uncertainty must be < 1 (a relative level), got {self.uncertainty!r}")
        if self.fault_surface is not None:
            model.input_index(self.fault_surface)
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ScenarioError(f"seed must be an integer >= 0, got {self.seed!r}")

    def to_dict(self):
        return asdict(self)


def paper_scenario(**changes) -> Scenario:
    """The seed's section 5 study: the left horizontal tail loses 20 % at t = 5 s, in a
    moderate combined manoeuvre (the hard manoeuvre at half amplitude), documented noise,
    no model uncertainty."""
    base = Scenario(manoeuvre="hard", amplitude=0.5, duration=15.0, step_size=0.01,
                    fault_surface="left_horizontal_tail", fault_degree=0.2, fault_onset=5.0,
                    noise=1.0, uncertainty=0.0, seed=1, name="paper")
    return replace(base, **changes)


def scenario_inputs(sc: Scenario, model: LinearModel) -> tuple[np.ndarray, np.ndarray]:
    """Times ``t_k = k h`` and surface commands ``u_k`` (steps, m_u)."""
    t = np.arange(sc.steps) * sc.step_size
    if sc.manoeuvre in MANOEUVRES:
        U = manoeuvre(sc.manoeuvre, t, model.input_names, sc.amplitude,
                      [s.unit for s in model.inputs])
    elif not Path(sc.manoeuvre).is_file():
        raise ManoeuvreError(f"unknown manoeuvre {sc.manoeuvre!r}: neither a name ("
                             f"{', '.join(MANOEUVRES)}) nor a CSV file")
    else:
        U = sc.amplitude * load_manoeuvre_csv(sc.manoeuvre, t, model.input_names)
    return t, U


def perturbed_model(model: LinearModel, level: float, seed: int) -> LinearModel:
    """The model with every entry of A and B scaled by ``1 + level·ε``, ``ε ~ U[-1, 1]``."""
    if level == 0:
        return model
    rng = np.random.default_rng([seed, 2])
    eA = rng.uniform(-1, 1, model.A.shape)
    eB = rng.uniform(-1, 1, model.B.shape)
    return model.with_matrices(A=model.A * (1 + level * eA), B=model.B * (1 + level * eB))


def sensor_noise(sc: Scenario, std) -> np.ndarray:
    """Seeded Gaussian sensor noise (steps, m_y): ``sc.noise · std`` per output."""
    std = np.asarray(std, float)
    rng = np.random.default_rng([sc.seed, 1])
    return sc.noise * std * rng.standard_normal((sc.steps, std.size))


def simulate_plant(model: LinearModel, U, h, fault_surface=None, fault_degree=0.0,
                   fault_onset=np.inf, x0=None):
    """Exact ZOH simulation of the plant with surface damage.

    From ``t >= fault_onset`` the damaged column is ``(1 - Z) b_i``; an onset strictly
    inside a step splits that step exactly.  Returns states ``X`` (steps, n) at
    ``t_k = k h`` and noise-free outputs ``Y = C x + D u`` (steps, m_y).
    """
    X, Y = _simulate_plants([model], U[None], h, [(fault_surface, fault_degree, fault_onset)],
                            None if x0 is None else np.asarray(x0, float)[None])
    return X[0], Y[0]


def _step_matrices(model, h, fault):
    """(Φ, Γ_before, Γ_after, onset step, Γ_split) for one plant."""
    Phi, Gam = zoh(model.A, model.B, h)
    surface, Z, onset = fault
    if surface is None or Z == 0 or not np.isfinite(onset):
        return Phi, Gam, Gam, np.inf, Gam
    i = model.input_index(surface)
    Gd = Gam.copy()
    Gd[:, i] *= 1 - Z
    k = int(np.floor(onset / h))
    # same comparison as the plant FMU: step k is damaged once t_k >= onset
    if k * h >= onset:
        k_full, split = k, None
    elif (k + 1) * h <= onset:
        k_full, split = k + 1, None
    else:
        k_full, split = k + 1, onset - k * h
    if split is None:
        return Phi, Gam, Gd, k_full, Gam
    P1, G1 = zoh(model.A, model.B, split)
    P2, G2 = zoh(model.A, model.B, h - split)
    G2[:, i] *= 1 - Z
    return Phi, Gam, Gd, k_full, P2 @ G1 + G2


def _simulate_plants(models, U, h, faults, X0=None):
    B, N, _ = U.shape
    n = models[0].n_states
    mats = [_step_matrices(m, h, f) for m, f in zip(models, faults)]
    Phi = np.array([m[0] for m in mats])
    Gb = np.array([m[1] for m in mats])
    Ga = np.array([m[2] for m in mats])
    kf = np.array([m[3] for m in mats])
    Gs = np.array([m[4] for m in mats])
    C, D = models[0].C, models[0].D
    X = np.zeros((B, N, n))
    x = np.zeros((B, n)) if X0 is None else X0.copy()
    for k in range(N):
        X[:, k] = x
        if k < N - 1:
            Gk = np.where((k >= kf)[:, None, None], Ga, Gb)
            Gk = np.where((k == kf - 1)[:, None, None], Gs, Gk)
            x = np.einsum("bij,bj->bi", Phi, x) + np.einsum("bij,bj->bi", Gk, U[:, k])
    Y = X @ C.T + U @ D.T
    return X, Y


@dataclass(eq=False)
class SimulationResult:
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


def run_scenario(sc: Scenario, detector: Detector) -> SimulationResult:
    """Simulate one flight through the runtime kernel; see :func:`run_batch`."""
    return run_batch([sc], detector, record=True)[0]


def scenario_setup(sc: Scenario, detector: Detector):
    """What a flight is made of, shared by the in-process and the FMU co-simulation:
    times ``t`` (N,), commands ``U`` (N, m_u), sensor noise (N, m_y) and the (perturbed)
    plant model."""
    model = detector.model
    sc.validate(model)
    t, U = scenario_inputs(sc, model)
    std = np.array(detector.settings.output_noise_std or np.zeros(model.n_outputs))
    return t, U, sensor_noise(sc, std), perturbed_model(model, sc.uncertainty, sc.seed)


def flight_data(scenarios, detector: Detector):
    """Inputs, true states and noisy measurements of flights sharing step and duration:
    ``t`` (N,), ``U`` (B, N, m_u), ``X`` (B, N, n), ``Y`` (B, N, m_y), and the perturbed
    plant models."""
    h, N = scenarios[0].step_size, scenarios[0].steps
    if any(s.step_size != h or s.steps != N for s in scenarios):
        raise ScenarioError("a batch must share step_size and duration")
    setups = [scenario_setup(s, detector) for s in scenarios]
    t = setups[0][0]
    U = np.array([x[1] for x in setups])
    noise = np.array([x[2] for x in setups])
    plants = [x[3] for x in setups]
    faults = [(s.fault_surface, s.fault_degree, s.fault_onset if s.fault_surface else np.inf)
              for s in scenarios]
    X, Yc = _simulate_plants(plants, U, h, faults)
    return t, U, X, Yc + noise, plants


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
    list of SimulationResult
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
        results.append(SimulationResult(sc, kernel.surface_names, t, U[b], X[b], Y[b], sig,
                                        acc.summary(b)))
    return results


class FlightSummary:
    """Per-flight metrics accumulated online (so campaigns need not store signals)."""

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
        return {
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
