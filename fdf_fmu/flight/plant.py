"""The truth simulation: the damaged plant under a zero-order hold, integrated exactly,
for one flight or a batch, with the scenario's noise and perturbed plant."""

from __future__ import annotations

import numpy as np

from ..errors import ScenarioError
from ..model import LinearModel, zoh
from .scenario import Scenario, perturbed_model, scenario_inputs, sensor_noise

__all__ = ["simulate_plant", "simulate_plants", "scenario_setup", "flight_data",
           "envelope_excess"]

def simulate_plant(model: LinearModel, U, h, fault_surface=None, fault_degree=0.0,
                   fault_onset=np.inf, x0=None):
    """Exact ZOH simulation of the plant with surface damage.

    From ``t >= fault_onset`` the damaged column is ``(1 - Z) b_i``; an onset strictly
    inside a step splits that step exactly.  Returns states ``X`` (steps, n) at
    ``t_k = k h`` and noise-free outputs ``Y = C x + D u`` (steps, m_y).
    """
    X, Y = simulate_plants([model], U[None], h, [(fault_surface, fault_degree, fault_onset)],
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

def simulate_plants(models, U, h, faults, X0=None):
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

def scenario_setup(sc: Scenario, detector):
    """What a flight is made of, shared by the in-process and the FMU co-simulation:
    times ``t`` (N,), commands ``U`` (N, m_u), sensor noise (N, m_y) and the (perturbed)
    plant model."""
    model = detector.model
    sc.validate(model)
    t, U = scenario_inputs(sc, model)
    std = np.array(detector.settings.output_noise_std or np.zeros(model.n_outputs))
    return t, U, sensor_noise(sc, std), perturbed_model(model, sc.uncertainty, sc.seed)

def flight_data(scenarios, detector):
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
    X, Yc = simulate_plants(plants, U, h, faults)
    return t, U, X, Yc + noise, plants


def envelope_excess(sc: Scenario, detector) -> list[str]:
    """Where the flight's linear states leave the model's envelope (its file key
    ``"envelope"``, else the defaults of :func:`fdf_fmu.manoeuvres.default_envelope`):
    one line per state, with its peak and limit.  A linear model far outside its
    envelope says nothing about the aircraft."""
    from ..manoeuvres import resolve_envelope
    model = detector.model
    try:
        env = resolve_envelope(model, model.envelope or None)
    except ValueError:  # no angle or rate state: nothing bounds the flight
        return []
    _, _, X, _, _ = flight_data([sc], detector)
    peak = np.abs(X[0]).max(axis=0)
    return [f"{name}: peak {peak[i]:.4g} > {env[name]:.4g} ({model.states[i].unit})"
            for i, name in enumerate(model.state_names)
            if name in env and peak[i] > env[name] * (1 + 1e-9)]
