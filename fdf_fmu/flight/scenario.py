"""What a flight is: the scenario (manoeuvre, fault, noise, uncertainty, seed) and the
signals it is made of (commands, sensor noise, the perturbed plant)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from ..errors import ManoeuvreError, ScenarioError
from ..manoeuvres import DEG, manoeuvre_commands
from ..model import LinearModel

__all__ = ["Scenario", "ScenarioError", "paper_scenario", "scenario_inputs", "perturbed_model",
           "sensor_noise", "SIGNIFICANT_DEFLECTION", "MAX_STEPS", "MAX_FLIGHT_MEMORY",
           "flight_memory_bytes", "check_flight_memory", "turbulence_states",
           "truth_plant"]

#: A surface deflection counts as "significant" for the excitation-based delay above this.
SIGNIFICANT_DEFLECTION = 0.25 * DEG

#: Most steps one flight may have (``duration / step_size``).  Every master keeps the
#: flight's commands and measurements in memory, so a typo such as ``duration = 1e9``
#: must be refused before any array is allocated, not end in a MemoryError.
MAX_STEPS = 10_000_000
#: Most memory (bytes) the arrays of one simulation call (a batch of flights, or one
#: recorded flight) may take; see :func:`flight_memory_bytes`.
MAX_FLIGHT_MEMORY = 2 * 1024 ** 3
# Python-object cost of one recorded signal value per step (a small numpy array): the
# recording keeps one per signal and step, which dominates a recorded flight's memory.
_RECORDED_OBJECT_BYTES = 128


def flight_memory_bytes(model: LinearModel, steps: int, batch: int = 1, *,
                        record: bool = False, n_surfaces: int | None = None) -> int:
    """An upper estimate of the memory a simulation of ``batch`` flights of ``steps``
    steps takes: times, commands, states, outputs and noise per flight (float64), and
    with ``record`` every recorded kernel signal per step."""
    n, m_u, m_y = model.n_states, model.n_inputs, model.n_outputs
    per_step = 8 * (1 + 2 * m_u + 2 * n + 3 * m_y)  # t, U (+ copy), X, Y, noise, clean Y
    if record:
        q = n_surfaces if n_surfaces is not None else m_u
        values = 2 * m_y * q + 8 * q + 4  # residuals, per-surface signals, scalars
        per_step += 13 * _RECORDED_OBJECT_BYTES + 8 * values
    return int(per_step) * int(steps) * int(batch)


def check_flight_memory(model: LinearModel, steps: int, batch: int = 1, *, record=False,
                        n_surfaces=None, what="flight", limit=None) -> None:
    """Refuse a simulation whose arrays would exceed :data:`MAX_FLIGHT_MEMORY`.

    Raises
    ------
    ScenarioError
        Naming the number of steps, the batch, the estimate and the limit.
    """
    limit = MAX_FLIGHT_MEMORY if limit is None else limit
    need = flight_memory_bytes(model, steps, batch, record=record, n_surfaces=n_surfaces)
    if need > limit:
        raise ScenarioError(
            f"{what}: {batch} flight(s) × {steps} steps need about {need / 1024 ** 3:.1f} GiB, "
            f"over the limit of {limit / 1024 ** 3:.1f} GiB (MAX_FLIGHT_MEMORY); "
            "shorten the flight, use a larger step or a smaller batch")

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
        Seeds the noise, the perturbation and the turbulence (independent streams).
    extra_faults : tuple of (str, float, float)
        More damaged surfaces ``(surface, degree, onset)`` (double faults); every
        surface damaged at most once.
    actuator_lag : float
        An unmodelled first-order lag ``τ`` (s) between the recorded ``u`` and the
        plant (0 = none).
    actuator_scale : float or tuple of float
        Truth actuators slower (> 1) or faster (< 1) than modelled: time constants
        times it, natural frequencies divided by it (models whose inputs are commands);
        one number for every actuator or one per input (:meth:`actuator_scales`).
    measurement_delay : float or tuple of float
        Per output (or one for all), seconds, a multiple of the step:
        ``y_k = y(t_k - d_j)``, the output at rest (0) before ``t = 0``.
    sensor_bias : float or tuple of float
        Per output (or one for all), in the output's unit, added to the measured ``y``.
    turbulence_rms, turbulence_time : float
        A first-order Gauss-Markov disturbance of stationary rms ``turbulence_rms``
        (rad/s) and correlation time ``turbulence_time`` (s) added to the derivatives
        of the states named alpha and beta (0 = none).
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
    extra_faults: tuple = ()
    actuator_lag: float = 0.0
    actuator_scale: float | tuple = 1.0
    measurement_delay: float | tuple = 0.0
    sensor_bias: float | tuple = 0.0
    turbulence_rms: float = 0.0
    turbulence_time: float = 0.5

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
        ratio = self.duration / self.step_size
        if not ratio <= MAX_STEPS + 0.5:  # checked before `steps` rounds a huge float
            raise ScenarioError(f"duration {self.duration!r} s at step {self.step_size!r} s is "
                                f"{ratio:.3g} steps, over the limit of {MAX_STEPS} steps "
                                "(MAX_STEPS)")
        if abs(self.duration / self.step_size - self.steps) > 1e-6:
            raise ScenarioError(f"duration {self.duration} is not a whole number of steps of "
                                f"{self.step_size}")
        if self.steps < 2:
            raise ScenarioError(f"duration {self.duration!r} s at step {self.step_size!r} s is "
                                f"{self.steps} step(s): a flight needs at least 2")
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
        self._validate_effects(model)

    def _validate_effects(self, model: LinearModel):
        """The truth-plant effects (all off by default)."""
        faults = self.faults(model)
        for k, lo, strict in (("actuator_lag", 0.0, False), ("turbulence_rms", 0.0, False),
                              ("turbulence_time", 0.0, True)):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) \
                    or v < lo or (strict and v == lo):
                raise ScenarioError(f"scenario {k} must be a finite number "
                                    f"{'>' if strict else '>='} {lo}, got {v!r}")
        self.actuator_scales(model)
        if self.actuator_error and model.inputs_are != "commands":
            raise ScenarioError(f"scenario actuator_scale = {self.actuator_scale!r} needs a model "
                                f"whose inputs are commands through actuators; model "
                                f"{model.name!r} has inputs_are = {model.inputs_are!r}")
        for surface, _, onset in faults:
            if onset >= self.duration:
                raise ScenarioError(f"scenario fault on {surface!r}: onset {onset!r} s is not "
                                    f"inside the flight (duration {self.duration!r} s)")
        delays = self.delay_steps(model)
        if delays.size and delays.max() >= self.steps:
            j = int(np.argmax(delays))
            raise ScenarioError(f"scenario measurement_delay of output "
                                f"{model.output_names[j]!r} ({delays[j] * self.step_size:g} s) is "
                                f"not shorter than the flight ({self.duration!r} s): that "
                                "output would hold no measurement")
        self.biases(model)
        if self.turbulence_rms > 0:
            turbulence_states(model)

    def faults(self, model: LinearModel) -> list[tuple]:
        """Every damaged surface of the flight, ``[(surface, degree, onset), ...]``
        (the main fault first); surfaces with ``degree == 0`` are left out."""
        main = [(self.fault_surface, self.fault_degree, self.fault_onset)] \
            if self.fault_surface is not None else []
        if not isinstance(self.extra_faults, (tuple, list)):
            raise ScenarioError(f"scenario extra_faults must be a tuple of (surface, degree, "
                                f"onset), got {self.extra_faults!r:.100}")
        out, seen = [], set()
        for k, f in enumerate([*main, *self.extra_faults]):
            where = "fault" if k < len(main) else f"extra_faults[{k - len(main)}]"
            if not isinstance(f, (tuple, list)) or len(f) != 3:
                raise ScenarioError(f"scenario {where} must be (surface, degree, onset), got {f!r:.100}")
            surface, degree, onset = f
            try:
                model.input_index(surface)
            except ValueError as exc:
                raise ScenarioError(f"scenario {where}: {exc}") from None
            for nm, v in (("degree", degree), ("onset", onset)):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise ScenarioError(f"scenario {where} {nm} must be a finite number, got {v!r}")
            if not 0.0 <= degree <= 1.0:
                raise ScenarioError(f"scenario {where} on {surface!r}: degree {degree!r} must be "
                                    "in [0, 1]")
            if onset < 0:
                raise ScenarioError(f"scenario {where} on {surface!r}: onset {onset!r} s must be "
                                    ">= 0")
            if surface in seen:
                raise ScenarioError(f"scenario {where}: surface {surface!r} is damaged twice; "
                                    "each surface has one fault")
            seen.add(surface)
            if degree > 0:
                out.append((surface, float(degree), float(onset)))
        return out

    def _per_signal(self, key: str, names, kind: str, ok=np.isfinite,
                    need: str = "finite") -> np.ndarray:
        """Field ``key`` as one value per signal ``names`` (``kind``: "output" or
        "input"): one number for all or one each; a value failing ``ok`` is refused as
        not ``need``, naming the signal and the value."""
        v, n = getattr(self, key), len(names)
        vals = np.full(n, v, float) if isinstance(v, (int, float)) and \
            not isinstance(v, bool) else None
        if vals is None:
            if not isinstance(v, (tuple, list)) or len(v) != n or \
                    any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
                raise ScenarioError(f"scenario {key} must be one number or one per {kind} "
                                    f"({n}: {', '.join(names)}), got {v!r:.100}")
            vals = np.array(v, float)
        bad = np.flatnonzero(~ok(vals))
        if bad.size:
            raise ScenarioError(f"scenario {key} of {kind} {names[bad[0]]!r} must be "
                                f"{need}, got {float(vals[bad[0]])!r}")
        return vals

    def _per_output(self, key: str, model: LinearModel) -> np.ndarray:
        return self._per_signal(key, model.output_names, "output")

    def biases(self, model: LinearModel) -> np.ndarray:
        """The sensor bias per output (output's unit)."""
        return self._per_output("sensor_bias", model)

    @property
    def actuator_error(self) -> bool:
        """Whether any truth actuator's time scale differs from the model's."""
        return bool(np.any(np.asarray(self.actuator_scale, float) != 1.0))

    def actuator_scales(self, model: LinearModel) -> np.ndarray:
        """The truth actuators' time scale per input (relative to the model's).

        Raises
        ------
        ScenarioError
            Not one number or one per input, or a scale that is not finite and > 0,
            naming the input and the value.
        """
        return self._per_signal("actuator_scale", model.input_names, "input",
                                lambda v: np.isfinite(v) & (v > 0), "a finite number > 0")

    def delay_steps(self, model: LinearModel) -> np.ndarray:
        """The measurement delay per output, in steps.

        Raises
        ------
        ScenarioError
            A delay is negative or not a multiple of the step (relative tolerance
            1e-9), naming the output, the delay and the step.
        """
        d = self._per_output("measurement_delay", model)
        h = self.step_size
        steps = np.rint(d / h).astype(int)
        for j, (dj, kj) in enumerate(zip(d, steps)):
            if dj < 0 or abs(dj - kj * h) > 1e-9 * max(dj, h):
                raise ScenarioError(f"scenario measurement_delay of output "
                                    f"{model.output_names[j]!r} = {float(dj)!r} s must be >= 0 and a "
                                    f"multiple of the step {h!r} s")
        return steps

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
    """Times ``t_k = k h`` and surface commands ``u_k`` (steps, m_u).

    ``sc.manoeuvre`` is a fighter manoeuvre of :data:`~fdf_fmu.manoeuvres.MANOEUVRES`, a
    generated one of :data:`~fdf_fmu.manoeuvres.GENERATED_MANOEUVRES` (amplitude 1 = the largest that keeps
    the linear states inside the model's envelope), or a CSV file.
    """
    t = np.arange(sc.steps) * sc.step_size
    U, _ = manoeuvre_commands(model, sc.manoeuvre, t, sc.amplitude)
    _check_input_ranges(sc, model, t, U)
    return t, U


def _check_input_ranges(sc, model, t, U) -> None:
    """The commands inside their inputs' declared ranges: the filter would refuse every
    sample outside, which is the manoeuvre's problem, not a numerical failure."""
    lo = np.array([s.min for s in model.inputs], float)
    hi = np.array([s.max for s in model.inputs], float)
    out = (U < lo) | (U > hi)
    if out.any():
        k, i = np.argwhere(out)[0]
        s = model.inputs[i]
        raise ManoeuvreError(
            f"manoeuvre {sc.manoeuvre!r} at amplitude {sc.amplitude!r}: input {s.name!r} is "
            f"{U[k, i]:.6g} {s.unit} at t = {t[k]:g} s, outside its range [{s.min:g}, "
            f"{s.max:g}] ({int(out[:, i].sum())} sample(s)); lower the amplitude")

def perturbed_model(model: LinearModel, level: float, seed: int) -> LinearModel:
    """The model with every entry of the airframe's A and B scaled by ``1 + level·ε``,
    ``ε ~ U[-1, 1]``; the actuators of a model whose inputs are commands are kept."""
    if level == 0:
        return model
    air = model.aircraft_model()
    rng = np.random.default_rng([seed, 2])
    eA = rng.uniform(-1, 1, air.A.shape)
    eB = rng.uniform(-1, 1, air.B.shape)
    return model.with_aircraft(air.with_matrices(A=air.A * (1 + level * eA),
                                                 B=air.B * (1 + level * eB)))

def turbulence_states(model: LinearModel) -> list[int]:
    """Indices of the states named alpha and beta (case-insensitive), which turbulence
    drives; :class:`ScenarioError` if there is neither or one is not an angle."""
    idx = [i for i, s in enumerate(model.states) if s.name.lower() in ("alpha", "beta")]
    if not idx:
        raise ScenarioError(f"scenario turbulence_rms needs a state named alpha or beta; model "
                            f"{model.name!r} has {', '.join(model.state_names)}")
    for i in idx:
        if model.states[i].unit not in ("rad", "deg"):
            raise ScenarioError(f"scenario turbulence: state {model.states[i].name!r} has unit "
                                f"{model.states[i].unit!r}, not rad or deg")
    return idx


def truth_plant(model: LinearModel, sc: Scenario) -> LinearModel:
    """The plant a flight flies: the perturbed model, its actuators time-scaled by
    ``sc.actuator_scales`` (same states as the model)."""
    plant = perturbed_model(model, sc.uncertainty, sc.seed)
    if sc.actuator_error:
        plant = plant.with_actuators([None if a is None else a.time_scaled(float(c))
                                      for a, c in zip(plant.actuators,
                                                      sc.actuator_scales(model))])
    return plant


def sensor_noise(sc: Scenario, std) -> np.ndarray:
    """Seeded Gaussian sensor noise (steps, m_y): ``sc.noise · std`` per output."""
    std = np.asarray(std, float)
    rng = np.random.default_rng([sc.seed, 1])
    return sc.noise * std * rng.standard_normal((sc.steps, std.size))
