"""The truth simulation: the damaged plant under a zero-order hold, integrated exactly,
for one flight or a batch, with the scenario's noise, perturbed plant and truth-plant
effects (double faults, an unmodelled actuator lag, time-scaled actuators, measurement
delay, sensor bias, turbulence)."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ..errors import ScenarioError
from ..model import LinearModel, Signal, zoh
from .scenario import (Scenario, perturbed_model, scenario_inputs, sensor_noise, truth_plant,
                       turbulence_states)

__all__ = ["simulate_plant", "simulate_plants", "scenario_setup", "flight_data",
           "envelope_excess", "lagged_plant", "delayed_outputs", "turbulence_response",
           "perturbed_model"]

def simulate_plant(model: LinearModel, U, h, fault_surface=None, fault_degree=0.0,
                   fault_onset=np.inf, x0=None, extra_faults=()):
    """Exact ZOH simulation of the plant with surface damage.

    From ``t >= fault_onset`` the damaged column is ``(1 - Z) b_i``; an onset strictly
    inside a step splits that step exactly.  ``extra_faults`` are more
    ``(surface, degree, onset)`` on other surfaces.  Returns states ``X`` (steps, n) at
    ``t_k = k h`` and noise-free outputs ``Y = C x + D u`` (steps, m_y).
    """
    main = (fault_surface, fault_degree, fault_onset)
    faults = [main, *extra_faults] if extra_faults else main
    X, Y = simulate_plants([model], U[None], h, [faults],
                           None if x0 is None else np.asarray(x0, float)[None])
    return X[0], Y[0]

def onset_step(onset, h):
    """``(k_full, split)``: the first fully damaged step, and the undamaged part of the
    step before it when the onset falls strictly inside that step (else None)."""
    k = int(np.floor(onset / h))
    # same comparison as the plant FMU: step k is damaged once t_k >= onset
    if k * h >= onset:
        return k, None
    if (k + 1) * h <= onset:
        return k + 1, None
    return k + 1, onset - k * h

def _step_matrices(model, h, fault):
    """(Φ, Γ_before, Γ_after, onset step, Γ_split) for one plant."""
    Phi, Gam = zoh(model.A, model.B, h)
    surface, Z, onset = fault
    if surface is None or Z == 0 or not np.isfinite(onset):
        return Phi, Gam, Gam, np.inf, Gam
    i = model.input_index(surface)
    Gd = Gam.copy()
    Gd[:, i] *= 1 - Z
    k_full, split = onset_step(onset, h)
    if split is None:
        return Phi, Gam, Gd, k_full, Gam
    P1, G1 = zoh(model.A, model.B, split)
    P2, G2 = zoh(model.A, model.B, h - split)
    G2[:, i] *= 1 - Z
    return Phi, Gam, Gd, k_full, P2 @ G1 + G2

def _schedule(model, h, faults):
    """Φ and the input matrices of a flight with several faults: ``(Φ, steps, mats)``,
    ``mats[j]`` acting from step ``steps[j]`` (a step holding an onset gets its own
    exactly split matrix)."""
    Phi, Gam = zoh(model.A, model.B, h)
    acts = [(model.input_index(s), Z, *onset_step(t, h)) for s, Z, t in faults
            if s is not None and Z != 0 and np.isfinite(t)]
    events = sorted({k - (split is not None) for *_, k, split in acts} |
                    {k for *_, k, _ in acts})

    def scaled(G, t_in_step, k):
        G = G.copy()
        for i, Z, kf, split in acts:  # damaged over the sub-interval after t_in_step
            if k >= kf or (split is not None and k == kf - 1 and t_in_step >= split):
                G[:, i] *= 1 - Z
        return G

    steps, mats = [0], [Gam]
    for k in events:
        cuts = sorted({split for *_, kf, split in acts if split is not None and kf - 1 == k})
        if not cuts:
            M = scaled(Gam, 0.0, k)
        else:  # sub-steps between the onsets inside this step, composed exactly
            edges = [0.0, *cuts, h]
            M = None
            for a, b in zip(edges[:-1], edges[1:]):
                P, G = zoh(model.A, model.B, b - a)
                G = scaled(G, a, k)
                M = G if M is None else P @ M + G
        steps.append(k)
        mats.append(M)
    return Phi, np.array(steps), np.array(mats)

def _single_fault(f):
    return len(f) == 3 and (f[0] is None or isinstance(f[0], str))

def simulate_plants(models, U, h, faults, X0=None):
    """Exact ZOH simulation of a batch of plants sharing dimensions.

    ``faults[b]`` is one ``(surface, degree, onset)`` or a list of them (on distinct
    surfaces).  Returns ``X`` (B, N, n) and ``Y`` (B, N, m_y).
    """
    if all(_single_fault(f) for f in faults):
        return _simulate_single(models, U, h, faults, X0)
    faults = [[f] if _single_fault(f) else list(f) for f in faults]
    B, N, _ = U.shape
    n = models[0].n_states
    scheds = [_schedule(m, h, f) for m, f in zip(models, faults)]
    L = max(len(s[1]) for s in scheds)
    Phi = np.array([s[0] for s in scheds])
    steps = np.full((B, L), np.iinfo(np.int64).max)
    mats = np.zeros((B, L, n, models[0].n_inputs))
    for b, (_, st, ms) in enumerate(scheds):
        steps[b, :len(st)] = st
        mats[b, :len(st)] = ms
        mats[b, len(st):] = ms[-1]
    rows = np.arange(B)
    X = np.zeros((B, N, n))
    x = np.zeros((B, n)) if X0 is None else X0.copy()
    for k in range(N):
        X[:, k] = x
        if k < N - 1:
            Gk = mats[rows, np.sum(steps <= k, axis=1) - 1]
            x = np.einsum("bij,bj->bi", Phi, x) + np.einsum("bij,bj->bi", Gk, U[:, k])
    return X, X @ models[0].C.T + U @ models[0].D.T

def _simulate_single(models, U, h, faults, X0=None):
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

def lagged_plant(model: LinearModel, tau: float) -> LinearModel:
    """The plant behind an unmodelled first-order lag ``τ`` on every input:
    ``ℓ' = (u - ℓ) / τ``, ``x' = A x + B ℓ``, ``y = C x + D ℓ``; the lag states
    (``<input>_lag``) follow the model's states.  A damage scales the input entering
    the lag (as it scales the command entering a modelled actuator)."""
    n, m = model.n_states, model.n_inputs
    A = np.zeros((n + m, n + m))
    A[:n, :n], A[:n, n:] = model.A, model.B
    A[n:, n:] = -np.eye(m) / tau
    B = np.vstack([np.zeros((n, m)), np.eye(m) / tau])
    C = np.hstack([model.C, model.D])
    lag = tuple(Signal(f"{s.name}_lag", f"lagged {s.name}", s.unit) for s in model.inputs)
    return LinearModel(model.name, A, B, C, np.zeros_like(model.D), model.states + lag,
                       model.inputs, model.outputs)

def delayed_outputs(Y, steps) -> np.ndarray:
    """``Y`` (..., N, m_y) with output ``j`` delayed by ``steps[j]`` samples; the output
    at rest (0) before the first sample."""
    out = np.zeros_like(Y)
    N = Y.shape[-2]
    for j, s in enumerate(steps):
        if s < N:
            out[..., s:, j] = Y[..., :N - s, j]
    return out

def turbulence_response(model: LinearModel, sc: Scenario) -> np.ndarray:
    """States (N, n) driven by the scenario's turbulence alone.

    ``w' = -w / T + sqrt(2 / T) σ ξ`` (stationary rms σ, rad/s converted to the state's
    unit/s, started stationary) for each of alpha and beta, added to their derivatives.
    The joint system ``[x; w]`` is discretised exactly (Van Loan: ``Φ`` and the
    covariance ``Q`` of the noise over one step), seeded by the stream ``[seed, 3]``.
    """
    idx = turbulence_states(model)
    n, q, h, T = model.n_states, len(idx), sc.step_size, sc.turbulence_time
    scale = np.array([1.0 if model.states[i].unit == "rad" else 180.0 / np.pi for i in idx])
    sigma = sc.turbulence_rms * scale
    F = np.zeros((n + q, n + q))
    F[:n, :n] = model.A
    for k, i in enumerate(idx):
        F[i, n + k] = 1.0
    F[n:, n:] = -np.eye(q) / T
    G = np.vstack([np.zeros((n, q)), np.diag(np.sqrt(2.0 / T) * sigma)])
    M = np.block([[-F, G @ G.T], [np.zeros_like(F), F.T]]) * h
    E = scipy.linalg.expm(M)
    Phi = E[n + q:, n + q:].T
    Q = Phi @ E[:n + q, n + q:]
    Q = 0.5 * (Q + Q.T)
    w, V = np.linalg.eigh(Q)
    S = V * np.sqrt(np.clip(w, 0.0, None))  # Q may be singular to round-off: no Cholesky
    rng = np.random.default_rng([sc.seed, 3])
    z = np.zeros(n + q)
    z[n:] = sigma * rng.standard_normal(q)
    xi = rng.standard_normal((sc.steps, n + q))
    X = np.zeros((sc.steps, n))
    for k in range(sc.steps):
        X[k] = z[:n]
        z = Phi @ z + S @ xi[k]
    return X

def scenario_setup(sc: Scenario, detector):
    """What a flight is made of, shared by the in-process and the FMU co-simulation:
    times ``t`` (N,), commands ``U`` (N, m_u), sensor noise (N, m_y) plus the sensor
    bias, and the plant model (perturbed, actuators time-scaled).  Measurement delay,
    double faults, actuator lag and turbulence are applied by :func:`flight_data`; an
    FMU master sets the first two as plant-FMU parameters."""
    model = detector.model
    sc.validate(model)
    t, U = scenario_inputs(sc, model)
    std = np.array(detector.settings.output_noise_std or np.zeros(model.n_outputs))
    noise = sensor_noise(sc, std)
    bias = sc.biases(model)
    if np.any(bias != 0):
        noise = noise + bias
    plant = truth_plant(model, sc) if sc.actuator_error else \
        perturbed_model(model, sc.uncertainty, sc.seed)
    return t, U, noise, plant

def _has_effects(sc: Scenario, model: LinearModel) -> bool:
    return bool(sc.extra_faults or sc.actuator_lag > 0 or sc.turbulence_rms > 0
                or np.any(sc.delay_steps(model) != 0))

def flight_data(scenarios, detector):
    """Inputs, true states and noisy measurements of flights sharing step and duration:
    ``t`` (N,), ``U`` (B, N, m_u), ``X`` (B, N, n), ``Y`` (B, N, m_y), and the perturbed
    plant models.  ``X`` holds the model's states (a truth lag's states are left out)."""
    h, N = scenarios[0].step_size, scenarios[0].steps
    if any(s.step_size != h or s.steps != N for s in scenarios):
        raise ScenarioError("a batch must share step_size and duration")
    setups = [scenario_setup(s, detector) for s in scenarios]
    t = setups[0][0]
    U = np.array([x[1] for x in setups])
    noise = np.array([x[2] for x in setups])
    plants = [x[3] for x in setups]
    model = detector.model
    if not any(_has_effects(s, model) for s in scenarios):
        faults = [(s.fault_surface, s.fault_degree, s.fault_onset if s.fault_surface else np.inf)
                  for s in scenarios]
        X, Yc = simulate_plants(plants, U, h, faults)
        return t, U, X, Yc + noise, plants
    X = np.zeros((len(scenarios), N, model.n_states))
    Yc = np.zeros((len(scenarios), N, model.n_outputs))
    for b, (s, plant) in enumerate(zip(scenarios, plants)):
        X[b], Yc[b] = _effect_flight(s, plant, U[b], model)
    return t, U, X, Yc + noise, plants

def _effect_flight(sc: Scenario, plant: LinearModel, U, model: LinearModel):
    """States and noise-free measured outputs of one flight with truth-plant effects."""
    truth = lagged_plant(plant, sc.actuator_lag) if sc.actuator_lag > 0 else plant
    Xt, _ = simulate_plants([truth], U[None], sc.step_size, [sc.faults(model)])
    Xt = Xt[0]
    if sc.turbulence_rms > 0:
        Xt = Xt + turbulence_response(truth, sc)
    Y = Xt @ truth.C.T + U @ truth.D.T
    return Xt[:, :model.n_states], delayed_outputs(Y, sc.delay_steps(model))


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
