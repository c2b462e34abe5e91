"""Settings of the residual evaluation, the adaptive threshold and the fault-degree
estimator, with their validation.  Pure data: the kernel interprets them."""

from __future__ import annotations

import difflib
import math
import numbers
from dataclasses import asdict, dataclass, field, fields, replace
from ..errors import KernelInputError

__all__ = ["DetectorSettings", "KernelInputError", "Parameter", "TUNABLE", "CALIBRATED"]



@dataclass(frozen=True)
class Parameter:
    """One scalar detector setting as the FMU exposes it.

    Attributes
    ----------
    name : str
        The :class:`DetectorSettings` field.
    description, unit : str
    type : {"Real", "Integer"}
        FMI type; an Integer setting must hold an integral value.
    min, max : float or None
        Bounds (None: unbounded); ``min`` is excluded when ``min_exclusive``.
    min_exclusive : bool
    calibrated : bool
        The calibrated thresholds depend on it: the FMU declares it fixed (settable before
        initialisation only), and changing it voids the calibration.
    """

    name: str
    description: str
    unit: str
    type: str
    min: float | None
    max: float | None
    min_exclusive: bool = False
    calibrated: bool = False

    @property
    def tunable(self) -> bool:
        """Settable during the simulation (not ``calibrated``)."""
        return not self.calibrated

    def check(self, value):
        """``value`` as this parameter's Python type, or :class:`KernelInputError` naming
        the parameter and the value (wrong type, not integral, not finite, out of bounds)."""
        if isinstance(value, (bool, str, bytes)) or not isinstance(value, numbers.Real):
            raise KernelInputError(f"{self.name} must be a number, got {value!r:.80}")
        if not math.isfinite(value):
            raise KernelInputError(f"{self.name} must be a finite number, got {value!r}")
        if self.type == "Integer":
            if not float(value).is_integer():
                raise KernelInputError(f"{self.name} must be an integer, got {value!r}")
            value = int(value)
        else:
            value = float(value)
        lo, hi = self.min, self.max
        if lo is not None and (value < lo or (self.min_exclusive and value == lo)):
            rel = ">" if self.min_exclusive else ">="
            raise KernelInputError(f"{self.name} must be {rel} {lo}, got {value!r}")
        if hi is not None and value > hi:
            raise KernelInputError(f"{self.name} must be <= {hi}, got {value!r}")
        return value


#: Least nonzero ``lag_nuisance_std`` (s) and ``actuator_nuisance_std``: a microsecond of lag (a
#: millionth of a time scale) is none on any aircraft,
#: and a smaller prior's precision overflows.
MIN_LAG_STD = 1e-6

#: Longest diagnosis window, spacing or interval (s): the windows are counted in steps,
#: and an hour is beyond any flight manoeuvre's decision.
MAX_DIAGNOSIS_TIME = 3600.0


def _parameters(*items: Parameter) -> dict:
    return {p.name: p for p in items}


#: Every scalar setting, by name (the FMU's parameters, in this order).  The name is kept
#: from when it held the tunable settings only: see :attr:`Parameter.calibrated`.
TUNABLE = _parameters(
    Parameter("threshold_mode", "0 = adaptive threshold T0 + k·ū (seed section 3), 1 = fixed "
              "threshold", "", "Integer", 0, 1),
    Parameter("threshold_scale", "multiplier applied to every threshold (1 = as calibrated)", "",
              "Real", 0.0, None, min_exclusive=True),
    Parameter("window_time", "time constant of the exponential moving-RMS residual evaluation",
              "s", "Real", 0.0, None, min_exclusive=True, calibrated=True),
    Parameter("input_time_constant", "time constant of the moving-RMS input measure ū of the "
              "adaptive threshold", "s", "Real", 0.0, None, min_exclusive=True, calibrated=True),
    Parameter("state_weight", "weight of the measured outputs beside the inputs in ū (0 = inputs "
              "only, as in the seed)", "", "Real", 0.0, None, calibrated=True),
    Parameter("persistence_time", "a residual must exceed its threshold this long to raise an "
              "alarm", "s", "Real", 0.0, None),
    Parameter("isolation_confirm_time", "the same surface must be the best directional fit this "
              "long to be isolated", "s", "Real", 0.0, None),
    Parameter("min_purity", "fraction of the filter's windowed residual energy that the isolated "
              "surface's direction must explain", "", "Real", 0.0, 1.0),
    Parameter("purity_margin", "the isolated surface's purity must exceed the best purity in "
              "every other filter by this much (else the residual is ambiguous: wait)", "",
              "Real", 0.0, 1.0),
    Parameter("degree_std_gate", "the fault-degree estimate is reported valid once its standard "
              "error is below this", "", "Real", 0.0, None, min_exclusive=True),
    Parameter("degree_std_inflation", "factor on the seed estimator's least-squares standard "
              "error (that estimator's degree is not an output; 1 from calibrate)", "", "Real",
              0.0, None, min_exclusive=True),
    Parameter("diagnosis_threshold", "score (twice the log-likelihood ratio against no fault, "
              "less the pair penalty) above which a fault hypothesis is declared", "", "Real",
              0.0, None, min_exclusive=True),
    Parameter("diagnosis_penalty", "extra score a double-fault hypothesis needs per added "
              "surface", "", "Real", 0.0, None),
    Parameter("pair_relative_penalty", "a double-fault hypothesis must also explain this "
              "fraction of the best single fault's likelihood ratio more", "", "Real", 0.0, 1.0),
    Parameter("diagnosis_margin", "two hypotheses scoring within this of each other are "
              "ambiguous; a standing diagnosis is revised by one that beats it by this", "",
              "Real", 0.0, None),
    Parameter("degree_floor", "smallest damage degree a fault hypothesis may hold (smaller "
              "cannot be told from the model uncertainty)", "", "Real", 0.0, 1.0),
    Parameter("model_error_level", "relative model error the diagnosis allows for: a window's "
              "evidence is divided by 1 + level² × the whitened energy of its predicted "
              "outputs (calibrated)", "", "Real", 0.0, None),
    Parameter("degree_model_error_level", "relative model error the degree's standard error "
              "allows for: the noise's GLS variance times 1 + level² × the whitened energy of "
              "the estimation window's predicted outputs (calibrated for 95 % coverage)", "",
              "Real", 0.0, None),
    Parameter("degree_model_uncertainty", "declared relative uncertainty of every airframe "
              "entry of A and B (each uniform within ± this): propagated to first order into "
              "each degree's standard error, in place of degree_model_error_level (0: not "
              "propagated)", "", "Real", 0.0, 1.0, calibrated=True),
    Parameter("consistency_budget", "allowed excess of the normalised residual RSS/dof over "
              "1 (model uncertainty, actuator and latency errors) before model mismatch", "",
              "Real", 0.0, None),
    Parameter("consistency_budget_exponent", "the budget of a window that has lived the "
              "fraction f of diagnosis_window is consistency_budget × f^exponent (0: the "
              "same at every age)", "", "Real", 0.0, None),
    Parameter("diagnosis_window", "life of a diagnosis window", "s", "Real", 0.0,
              MAX_DIAGNOSIS_TIME, min_exclusive=True, calibrated=True),
    Parameter("diagnosis_window_spacing", "time between diagnosis window starts", "s", "Real",
              0.0, MAX_DIAGNOSIS_TIME, min_exclusive=True, calibrated=True),
    Parameter("diagnosis_min_window", "least length of a diagnosis window before it is "
              "evaluated", "s", "Real", 0.0, MAX_DIAGNOSIS_TIME, calibrated=True),
    Parameter("diagnosis_interval", "the diagnosis windows are evaluated this often (they "
              "take every sample)", "s", "Real", 0.0, MAX_DIAGNOSIS_TIME, min_exclusive=True,
              calibrated=True),
    Parameter("lag_nuisances", "1 = the diagnosis also estimates a small lag of every input "
              "and a small latency of every output as nuisances (unmodelled actuator lag, "
              "latency), 0 = not", "", "Integer", 0, 1, calibrated=True),
    Parameter("lag_nuisance_std", "prior standard deviation of those lags and latencies: the "
              "unmodelled lag the diagnosis allows for (0: unbounded)", "s", "Real", 0.0, None,
              calibrated=True),
    Parameter("actuator_nuisance_std", "prior standard deviation of the relative error of "
              "every modelled actuator's time scale (time constant, 1/natural frequency), "
              "which the diagnosis estimates as a nuisance when the inputs are commands "
              "(0: not estimated)", "", "Real", 0.0, None, calibrated=True),
    Parameter("turbulence_rms", "rms of the Gauss-Markov turbulence on the derivatives of alpha "
              "and beta in the diagnosis observer's noise model (0: none)", "rad/s", "Real",
              0.0, None, calibrated=True),
    Parameter("turbulence_time", "correlation time of that turbulence", "s", "Real", 0.0, None,
              min_exclusive=True, calibrated=True),
    Parameter("degree_min_time", "least estimation time after isolation before the estimate may "
              "be valid", "s", "Real", 0.0, None),
)

#: Settings the calibrated thresholds depend on: changing them voids the calibration, so
#: the FMU declares them fixed (settable before initialisation only).
CALIBRATED = tuple(name for name, p in TUNABLE.items() if p.calibrated)

#: Settings that fix the diagnosis's structure (its windows and blocks, nuisances and
#: observer): its state means something only under the values it was built with, so the
#: kernel takes a change before the first step only, and the native FMU fixes them at
#: build.
DIAGNOSIS_STRUCTURE = ("diagnosis_window", "diagnosis_window_spacing", "diagnosis_interval",
                       "lag_nuisances", "lag_nuisance_std", "actuator_nuisance_std",
                       "turbulence_rms", "turbulence_time", "degree_model_uncertainty")

#: Settings that hold one real number per surface, output or filter (lengths: ``validate``).
_VECTORS = ("noise_threshold", "input_gain", "fixed_threshold", "output_noise_std",
            "noise_power_direction", "noise_power_filter", "degree_model_error_weights")


def _real_vector(name: str, value) -> tuple:
    """``value`` (a list or tuple of real numbers) as a tuple of floats, or
    :class:`KernelInputError` naming the setting: a string is refused rather than read one
    character per value, a scalar rather than failing later with a TypeError."""
    if not isinstance(value, (list, tuple)):
        raise KernelInputError(f"{name} must be a list of numbers, got {value!r:.80}")
    for i, x in enumerate(value):
        if isinstance(x, (bool, str, bytes)) or not isinstance(x, numbers.Real):
            raise KernelInputError(f"{name}[{i}] must be a number, got {x!r:.80}")
    return tuple(float(x) for x in value)


@dataclass(frozen=True)
class DetectorSettings:
    """Residual evaluation, threshold and estimator settings of a detector.

    The adaptive threshold of surface ``i`` is ``T_i(t) = s · (T0_i + k_i ū(t))``
    (``s`` = ``threshold_scale``), where ``ū`` is the exponential moving RMS of
    ``‖u‖`` with time constant ``input_time_constant``: by Theorem 1 a fault's residual
    grows with the input, and so does the residual of model error, which a fixed
    threshold cannot follow.  ``T0_i`` covers sensor noise (calibrated from fault-free
    runs without input), ``k_i`` model error per unit input (calibrated from fault-free
    manoeuvres with model uncertainty); see :mod:`fdf_fmu.calibration`.  The fixed
    threshold is ``s · fixed_threshold_i``.

    Attributes
    ----------
    noise_threshold, input_gain, fixed_threshold : tuple of float
        ``T0_i``, ``k_i`` and the fixed threshold, one per monitored surface (bank order),
        in the units of the residual coordinate (the normalised output direction).
    output_noise_std : tuple of float
        Sensor-noise standard deviation per output, used to whiten the estimator's
        least squares (any positive values work; equal values mean no weighting).
    noise_power_direction, noise_power_filter : tuple of float
        Mean windowed noise power along each surface's direction and in each filter's
        residual (calibrated); subtracted in the purity used for isolation.  Empty: none.
    degree_model_error_weights : tuple of float
        Per monitored surface (bank order), the factor on ``degree_model_error_level``
        that surface's standard error uses (calibrated: each surface's own coverage).
        Empty: 1 for every surface.

    """

    noise_threshold: tuple = ()
    input_gain: tuple = ()
    fixed_threshold: tuple = ()
    output_noise_std: tuple = ()
    noise_power_direction: tuple = ()
    noise_power_filter: tuple = ()
    degree_model_error_weights: tuple = ()
    threshold_mode: int = 0
    threshold_scale: float = 1.0
    window_time: float = 0.2
    input_time_constant: float = 0.5
    state_weight: float = 1.0
    persistence_time: float = 0.05
    isolation_confirm_time: float = 0.1
    min_purity: float = 0.9
    purity_margin: float = 0.06
    degree_std_gate: float = 0.02
    degree_min_time: float = 0.5
    degree_std_inflation: float = 1.0
    diagnosis_threshold: float = 30.0
    diagnosis_penalty: float = 10.0
    pair_relative_penalty: float = 0.02
    diagnosis_margin: float = 8.0
    degree_floor: float = 0.02
    model_error_level: float = 0.0
    degree_model_error_level: float = 0.0
    degree_model_uncertainty: float = 0.0
    consistency_budget: float = 1.0
    consistency_budget_exponent: float = 0.0
    diagnosis_window: float = 2.0
    diagnosis_window_spacing: float = 0.1
    diagnosis_min_window: float = 0.2
    diagnosis_interval: float = 0.05
    lag_nuisances: int = 1
    lag_nuisance_std: float = 0.01
    actuator_nuisance_std: float = 0.2
    turbulence_rms: float = 0.0
    turbulence_time: float = 0.5
    calibration: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in _VECTORS:
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DetectorSettings":
        """Settings from a JSON-ready dict (:meth:`to_dict`), strictly typed.

        Raises
        ------
        KernelInputError
            ``d`` is not a dict, a key is unknown (the message suggests the closest known
            one), a vector is not a list of real numbers, a scalar is not a number of its
            type, or a value is out of range; the message names the key and the value.
        """
        if not isinstance(d, dict):
            raise KernelInputError(f"detector settings must be an object, got {d!r:.80}")
        names = [f.name for f in fields(cls)]
        for key in d:
            if key not in names:
                near = difflib.get_close_matches(str(key), names, n=1)
                hint = f"; did you mean {near[0]!r}?" if near else f"; known: {sorted(names)}"
                raise KernelInputError(f"unknown detector setting {key!r}{hint}")
        d = dict(d)
        for k in _VECTORS:
            if k in d:
                d[k] = _real_vector(k, d[k])
        for k in TUNABLE:
            if k in d:
                d[k] = TUNABLE[k].check(d[k])
        if "calibration" in d and not isinstance(d["calibration"], dict):
            raise KernelInputError(f"calibration must be an object, got {d['calibration']!r:.80}")
        s = cls(**d)
        s.validate()
        return s

    @property
    def calibration_step(self) -> float | None:
        """The step size (s) the thresholds were calibrated for, from the calibration
        record; None when there is none (or it holds no finite number)."""
        h = (self.calibration or {}).get("step_size")
        ok = isinstance(h, (int, float)) and not isinstance(h, bool) and math.isfinite(h)
        return float(h) if ok else None

    def for_surfaces(self, q: int) -> "DetectorSettings":
        """These settings for a bank of ``q`` other surfaces: every per-surface value back
        to its uncalibrated start (placeholder thresholds, no noise powers, weight 1), the
        rest kept, for :func:`fdf_fmu.calibration.calibrate` to set again."""
        return replace(self, noise_threshold=(1.0,) * q, input_gain=(0.0,) * q,
                       fixed_threshold=(1.0,) * q, noise_power_direction=(),
                       noise_power_filter=(), degree_model_error_weights=())

    def with_value(self, name: str, value) -> "DetectorSettings":
        """A copy with one scalar setting (:data:`TUNABLE`) changed, validated."""
        if name not in TUNABLE:
            raise KernelInputError(f"{name!r} is not a tunable detector setting; tunable: "
                                   f"{sorted(TUNABLE)}")
        s = replace(self, **{name: TUNABLE[name].check(value)})
        s.validate()
        return s

    def validate(self, n_surfaces: int | None = None, n_outputs: int | None = None,
                 n_filters: int | None = None):
        """Raise :class:`KernelInputError` naming the first invalid setting."""
        for name, p in TUNABLE.items():
            p.check(getattr(self, name))
        if self.diagnosis_min_window > self.diagnosis_window:
            raise KernelInputError(
                f"diagnosis_min_window = {self.diagnosis_min_window!r} s is longer than "
                f"diagnosis_window = {self.diagnosis_window!r} s: no window would ever be "
                "evaluated (every flight would stay nominal)")
        if self.diagnosis_interval > self.diagnosis_window:
            raise KernelInputError(
                f"diagnosis_interval = {self.diagnosis_interval!r} s is longer than "
                f"diagnosis_window = {self.diagnosis_window!r} s: the windows would be "
                "evaluated less often than they restart, and the diagnosis would stay where "
                "it is between evaluations")
        n = len(self.noise_power_filter)
        if n_filters is not None and n not in (0, n_filters):
            raise KernelInputError(f"noise_power_filter has {n} values, expected one per "
                                   f"filter of the bank ({n_filters})")
        for k in _VECTORS:
            _real_vector(k, getattr(self, k))
        if 0 < self.lag_nuisance_std < MIN_LAG_STD:
            raise KernelInputError(f"lag_nuisance_std = {self.lag_nuisance_std!r} s: use 0 "
                                   f"(unbounded) or at least {MIN_LAG_STD:g} s (a smaller "
                                   f"prior pins the lags at zero and its precision overflows)")
        if 0 < self.actuator_nuisance_std < MIN_LAG_STD:
            raise KernelInputError(f"actuator_nuisance_std = {self.actuator_nuisance_std!r}: "
                                   f"use 0 (not estimated) or at least {MIN_LAG_STD:g} (a "
                                   f"smaller prior pins the error at zero and its precision "
                                   f"overflows)")
        if not isinstance(self.calibration, dict):
            raise KernelInputError(f"calibration must be an object, got {self.calibration!r:.80}")
        for k in ("noise_threshold", "input_gain", "fixed_threshold"):
            vals = getattr(self, k)
            if n_surfaces is not None and len(vals) != n_surfaces:
                raise KernelInputError(f"{k} has {len(vals)} values, expected one per monitored "
                                       f"surface ({n_surfaces})")
            bad = [v for v in vals if not (math.isfinite(v) and v >= 0)]
            if bad:
                raise KernelInputError(f"{k} must hold finite values >= 0, got {bad[0]!r}")
        for k in ("noise_power_direction", "noise_power_filter", "degree_model_error_weights"):
            bad = [v for v in getattr(self, k) if not (math.isfinite(v) and v >= 0)]
            if bad:
                raise KernelInputError(f"{k} must hold finite values >= 0, got {bad[0]!r}")
        for k in ("noise_power_direction", "degree_model_error_weights"):  # empty: none, 1
            n = len(getattr(self, k))
            if n_surfaces is not None and n not in (0, n_surfaces):
                raise KernelInputError(f"{k} has {n} values, expected one per monitored "
                                       f"surface ({n_surfaces})")
        if n_outputs is not None and len(self.output_noise_std) not in (0, n_outputs):
            raise KernelInputError(f"output_noise_std has {len(self.output_noise_std)} values, "
                                   f"expected {n_outputs}")
        bad = [v for v in self.output_noise_std if not (math.isfinite(v) and v > 0)]
        if bad:
            raise KernelInputError(f"output_noise_std must hold finite values > 0, got {bad[0]!r}")
