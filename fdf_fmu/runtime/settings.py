"""Settings of the residual evaluation, the adaptive threshold and the fault-degree
estimator, with their validation.  Pure data: the kernel interprets them."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from ..errors import KernelInputError

__all__ = ["DetectorSettings", "KernelInputError", "TUNABLE", "CALIBRATED"]



# name: (description, unit, type, min, max, min_exclusive)
TUNABLE = {
    "threshold_mode": ("0 = adaptive threshold T0 + k·ū (seed section 3), 1 = fixed threshold",
                       "", "Integer", 0, 1, False),
    "threshold_scale": ("multiplier applied to every threshold (1 = as calibrated)", "",
                        "Real", 0.0, None, True),
    "window_time": ("time constant of the exponential moving-RMS residual evaluation", "s",
                    "Real", 0.0, None, True),
    "input_time_constant": ("time constant of the moving-RMS input measure ū of the adaptive "
                            "threshold", "s", "Real", 0.0, None, True),
    "state_weight": ("weight of the measured outputs beside the inputs in ū (0 = inputs only, "
                     "as in the seed)", "", "Real", 0.0, None, False),
    "persistence_time": ("a residual must exceed its threshold this long to raise an alarm",
                         "s", "Real", 0.0, None, False),
    "isolation_confirm_time": ("the same surface must be the best directional fit this long to be "
                       "isolated", "s", "Real", 0.0, None, False),
    "min_purity": ("fraction of the filter's windowed residual energy that the isolated "
                   "surface's direction must explain", "", "Real", 0.0, 1.0, False),
    "purity_margin": ("the isolated surface's purity must exceed the best purity in every "
                      "other filter by this much (else the residual is ambiguous: wait)", "",
                      "Real", 0.0, 1.0, False),
    "degree_std_gate": ("the fault-degree estimate is reported valid once its standard "
                        "error is below this", "", "Real", 0.0, None, True),
    "degree_std_inflation": ("factor on the least-squares standard error of the degree (the "
                             "residual noise is coloured by the filter, so the white-noise "
                             "formula is too small; calibrated for coverage)", "", "Real", 0.0,
                             None, True),
    "degree_min_time": ("least estimation time after isolation before the estimate may be "
                        "valid", "s", "Real", 0.0, None, False),
}


_VECTORS = ("noise_threshold", "input_gain", "fixed_threshold", "output_noise_std",
            "noise_power_direction", "noise_power_filter")


#: Settings the calibrated thresholds depend on: changing them voids the calibration, so
#: the FMU declares them fixed (settable before initialisation only).
CALIBRATED = ("window_time", "input_time_constant", "state_weight")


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
    """

    noise_threshold: tuple = ()
    input_gain: tuple = ()
    fixed_threshold: tuple = ()
    output_noise_std: tuple = ()
    noise_power_direction: tuple = ()
    noise_power_filter: tuple = ()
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
    calibration: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in _VECTORS:
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DetectorSettings":
        if not isinstance(d, dict):
            raise KernelInputError(f"detector settings must be an object, got {d!r:.80}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise KernelInputError(f"unknown detector setting(s) {unknown}; known: {sorted(names)}")
        d = dict(d)
        for k in _VECTORS:
            if k in d:
                d[k] = tuple(float(x) for x in d[k])
        s = cls(**d)
        s.validate()
        return s

    def with_value(self, name: str, value) -> "DetectorSettings":
        """A copy with one tunable setting changed (validated)."""
        if name not in TUNABLE:
            raise KernelInputError(f"{name!r} is not a tunable detector setting; tunable: "
                                   f"{sorted(TUNABLE)}")
        typ = TUNABLE[name][2]
        if typ == "Integer":
            if isinstance(value, bool) or not float(value).is_integer():
                raise KernelInputError(f"{name} must be an integer, got {value!r}")
            value = int(value)
        else:
            value = float(value)
        s = replace(self, **{name: value})
        s.validate()
        return s

    def validate(self, n_surfaces: int | None = None, n_outputs: int | None = None):
        """Raise :class:`KernelInputError` naming the first invalid setting."""
        for name, (_, _, typ, lo, hi, lo_excl) in TUNABLE.items():
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise KernelInputError(f"{name} must be a finite number, got {v!r}")
            if lo is not None and (v < lo or (lo_excl and v == lo)):
                rel = ">" if lo_excl else ">="
                raise KernelInputError(f"{name} must be {rel} {lo}, got {v!r}")
            if hi is not None and v > hi:
                raise KernelInputError(f"{name} must be <= {hi}, got {v!r}")
        for k in ("noise_threshold", "input_gain", "fixed_threshold"):
            vals = getattr(self, k)
            if n_surfaces is not None and len(vals) != n_surfaces:
                raise KernelInputError(f"{k} has {len(vals)} values, expected one per monitored "
                                       f"surface ({n_surfaces})")
            bad = [v for v in vals if not (math.isfinite(v) and v >= 0)]
            if bad:
                raise KernelInputError(f"{k} must hold finite values >= 0, got {bad[0]!r}")
        for k in ("noise_power_direction", "noise_power_filter"):
            bad = [v for v in getattr(self, k) if not (math.isfinite(v) and v >= 0)]
            if bad:
                raise KernelInputError(f"{k} must hold finite values >= 0, got {bad[0]!r}")
        if n_surfaces is not None and len(self.noise_power_direction) not in (0, n_surfaces):
            raise KernelInputError(f"noise_power_direction has {len(self.noise_power_direction)} "
                                   f"values, expected one per monitored surface ({n_surfaces})")
        if n_outputs is not None and len(self.output_noise_std) not in (0, n_outputs):
            raise KernelInputError(f"output_noise_std has {len(self.output_noise_std)} values, "
                                   f"expected {n_outputs}")
        bad = [v for v in self.output_noise_std if not (math.isfinite(v) and v > 0)]
        if bad:
            raise KernelInputError(f"output_noise_std must hold finite values > 0, got {bad[0]!r}")
