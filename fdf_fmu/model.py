"""Linear state-space model files: loading and validation.

A model file is JSON with ``A``, ``B``, ``C``, ``D``, ``states``, ``inputs`` and
(optionally) ``outputs``; see ``models/fighter_h0.5km_ma0.6.json``.  ``C`` and ``D``
may be written as the strings ``"identity(n)"`` and ``"zeros(m,k)"``.  Nothing in
a model file is evaluated as code.

The reading is strict, because a typo must not silently change a model:

* the top-level keys are those of :data:`MODEL_KEYS`; any other key is refused with a
  "did you mean" suggestion.  ``envelope`` (``{state: limit}``) bounds the manoeuvres
  generated from the model.  The keys of :data:`RESERVED_MODEL_KEYS`
  (``sign_conventions``) belong to coming features: they are accepted and **not
  interpreted**;
* ``inputs_are`` is ``"positions"`` (default: ``u`` is the measured surface position)
  or ``"commands"``.  ``actuators`` maps an input name, or ``"default"``, to an actuator
  (:mod:`fdf_fmu.actuators`).  With ``"commands"`` the model read is the **augmented**
  model: its states are the airframe's states followed by the actuator states
  (``<input>_actuator1``, ...), its inputs the commands (same names, units and ranges),
  its outputs unchanged, so the exact ZOH of its ``(A, B, C, D)`` is the sampled cascade.
  Surface ``i``'s damage ``Z`` scales the command entering its actuator, which (the
  actuator being linear and upstream of the airframe) is ``(1 - Z) b_i δ_i`` on the
  airframe for a fault present from rest; an actuated input must have a zero column of
  ``D``.  With ``"positions"`` declared actuators are **recorded only** (written back by
  :meth:`LinearModel.to_dict`) and not used by the filter or the plant;
* ``measurement_delay`` maps an output name, or ``"default"``, to a latency in seconds
  (>= 0; a multiple of the step, see :meth:`LinearModel.measurement_delay_steps`);
* ``sensor_bias_bound`` maps an output name, or ``"default"``, to the largest constant
  sensor bias the diagnosis must tolerate, in the output's unit.  Without an entry:
  0.5 deg for an output in ``rad`` or ``deg``, 0.5 deg/s in ``rad/s`` or ``deg/s``, and
  0 for any other unit (give it explicitly there);
* matrix entries must be JSON numbers: a number written as a string (``"1.5"``) or a
  ``true``/``false`` is refused, naming the entry;
* a signal (entry of ``states``, ``inputs``, ``outputs``) holds only ``name``,
  ``description``, ``unit``, ``min`` and ``max``; names are identifiers;
* the model ``name`` reaches file names and generated code, so it must match
  :data:`MODEL_NAME_PATTERN`;
* ``outputs`` is a list of signals, or a descriptive string (then the outputs are
  derived from ``C``).
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import re
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
from .actuators import Actuator, actuator_from_spec
from .errors import ModelError

__all__ = ["LinearModel", "ModelError", "load_model", "model_from_dict", "models_dir",
           "available_models", "DEFAULT_MODEL", "zoh", "Signal",
           "default_range", "DEFAULT_RANGES", "FALLBACK_RANGE", "MODEL_KEYS",
           "RESERVED_MODEL_KEYS", "SIGNAL_KEYS", "MODEL_NAME_PATTERN", "name_from_stem",
           "did_you_mean", "check_keys", "INPUTS_ARE", "default_sensor_bias_bound",
           "Actuator", "unit_suggestion"]

DEFAULT_MODEL = "fighter_h0.5km_ma0.6"

#: Keys of a model file that the loader reads (or keeps as documentation).
MODEL_KEYS = frozenset({"name", "description", "flight_condition", "axes", "states", "inputs",
                        "outputs", "A", "B", "C", "D", "provenance", "paper_designs",
                        "envelope", "actuators", "inputs_are", "measurement_delay",
                        "sensor_bias_bound"})
#: Keys of coming features: accepted in a model file, not interpreted yet.
RESERVED_MODEL_KEYS = frozenset({"sign_conventions"})
#: What the values of ``u`` are: ``"positions"`` (measured surface positions) or
#: ``"commands"`` (the actuator models turn them into positions).
INPUTS_ARE = ("positions", "commands")
# Default sensor-bias bound by output unit (file key "sensor_bias_bound"): 0.5 deg for
# an angle, 0.5 deg/s for a rate, in the output's unit.
_BIAS_BOUND_DEFAULTS = {"rad": math.radians(0.5), "deg": 0.5,
                        "rad/s": math.radians(0.5), "deg/s": 0.5}
#: Keys of one signal (an entry of ``states``, ``inputs`` or ``outputs``).
SIGNAL_KEYS = frozenset({"name", "description", "unit", "min", "max"})
#: What a model name may look like: it becomes part of file names and generated files.
MODEL_NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def name_from_stem(stem: str) -> str:
    """A file stem made into a name that :data:`MODEL_NAME_PATTERN` accepts: every other
    character becomes ``_``, and a leading ``.`` or ``-`` gets a ``_`` before it."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", stem)
    return name if MODEL_NAME_PATTERN.fullmatch(name) else f"_{name}"


def did_you_mean(word: str, known) -> str:
    """``"; did you mean 'outputs'?"`` for the closest of ``known``, or ``""``."""
    close = difflib.get_close_matches(str(word), sorted(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def check_keys(data: dict, known, where: str, error=None, what="key") -> None:
    """Refuse the first key of ``data`` not in ``known``, naming it, ``where`` it is and
    the closest known key.

    Raises
    ------
    error (default ModelError)
    """
    error = error or ModelError
    for key in data:
        if key not in known:
            raise error(f"{where}: unknown {what} {key!r}{did_you_mean(key, known)} "
                        f"(known: {', '.join(sorted(known))})")



#: Default plausible range of a signal by unit (model units).  A sample outside its range
#: is invalid input, not physics: the runtime refuses it (see :class:`Signal`).
DEFAULT_RANGES = {
    "rad": (-math.pi, math.pi), "deg": (-180.0, 180.0),
    "rad/s": (-10.0, 10.0), "deg/s": (-600.0, 600.0),
}
#: Other spellings of the units of :data:`DEFAULT_RANGES` (compared in lower case; the
#: units themselves in another case too), refused naming the one to write: as written they
#: would get none of its defaults (range, sensor-bias bound, documented noise).
UNIT_SPELLINGS = {
    **dict.fromkeys(("radian", "radians", "rads"), "rad"),
    **dict.fromkeys(("rad/sec", "rad/second", "radian/s", "radians/s", "rad.s-1"), "rad/s"),
    **dict.fromkeys(("degree", "degrees", "degs", "°"), "deg"),
    **dict.fromkeys(("deg/sec", "deg/second", "degree/s", "degrees/s", "deg.s-1", "°/s"),
                    "deg/s"),
}


#: Words for an angle and for a second that a rate unit may be built of: ``degree/sec``,
#: ``degrees per second`` and ``rad / s`` are the units of :data:`DEFAULT_RANGES` too.
_ANGLE_WORDS = {**dict.fromkeys(("rad", "rads", "radian", "radians"), "rad"),
                **dict.fromkeys(("deg", "degs", "degree", "degrees", "°"), "deg")}
_SECOND_WORDS = frozenset({"s", "sec", "secs", "second", "seconds"})
_RATE_SPLIT = re.compile(r"\s*/\s*|\s+per\s+")


def _unit_spelling(unit: str) -> str | None:
    """The unit of :data:`DEFAULT_RANGES` that ``unit`` spells otherwise, or None: one of
    :data:`UNIT_SPELLINGS`, a known unit in another case, or an angle word over a second
    word (``degree/sec``, ``Radians per second``)."""
    low = unit.lower()
    if unit in DEFAULT_RANGES:
        return None
    known = UNIT_SPELLINGS.get(low, low if low in DEFAULT_RANGES else None)
    if known:
        return known
    parts = _RATE_SPLIT.split(low.strip())
    if len(parts) == 2 and parts[0] in _ANGLE_WORDS and parts[1] in _SECOND_WORDS:
        return f"{_ANGLE_WORDS[parts[0]]}/s"
    return None


#: Units near a known one that are other units, not typos of it: a power (``deg/s^2``,
#: ``rad/s2``), a prefix (``mrad``), a temperature (``degC``), another time (``deg/min``).
_OTHER_UNITS = re.compile(r".*(\d|²|³)|[mukµn](rad|deg)(/s)?|deg\s*[cfk]|.*/\s*(min|h|hr|hour|ms)")


def unit_suggestion(unit: str) -> str:
    """``"; did you mean 'deg/s'?"`` for a unit that looks like a typo of one of
    :data:`DEFAULT_RANGES` (as written it gets none of that unit's defaults: range,
    sensor-bias bound, documented noise), or ``""``.  A spelling :func:`load_model`
    refuses, a known unit and a unit of :data:`_OTHER_UNITS` get none."""
    low = unit.strip().lower()
    if unit in DEFAULT_RANGES or _unit_spelling(unit) or _OTHER_UNITS.fullmatch(low):
        return ""
    close = difflib.get_close_matches(low, sorted({*DEFAULT_RANGES, *UNIT_SPELLINGS}), n=1,
                                      cutoff=0.75)
    return f"; did you mean {UNIT_SPELLINGS.get(close[0], close[0])!r}?" if close else ""


#: Range of a signal whose unit has no entry in :data:`DEFAULT_RANGES`.
FALLBACK_RANGE = (-1e6, 1e6)


def default_range(unit: str) -> tuple[float, float]:
    """The plausible ``(min, max)`` of a signal in ``unit`` when its file gives none."""
    return DEFAULT_RANGES.get(unit, FALLBACK_RANGE)


@dataclass(frozen=True)
class Signal:
    """One named state, input or output.

    ``min`` and ``max`` bound its plausible values in its unit (file keys ``"min"`` and
    ``"max"``, default :func:`default_range`); the FMUs declare them in their
    modelDescription and a measured sample outside them is refused as invalid input.
    """

    name: str
    description: str
    unit: str
    min: float = -math.inf
    max: float = math.inf


@dataclass(frozen=True, eq=False)
class LinearModel:
    """``x' = A x + B u``, ``y = C x + D u`` with named, unit-carrying signals.

    Attributes
    ----------
    name : str
    A, B, C, D : ndarray
        Float arrays of shapes (n, n), (n, m_u), (m_y, n), (m_y, m_u); read-only.
    states, inputs, outputs : tuple of Signal
    description : str
    provenance : dict
        Where every number comes from, as given in the file.
    source : str
        The file (or ``"<dict>"``) the model was read from, for error messages.
    envelope : dict
        File key ``"envelope"``: ``{state name: limit}`` (states' units) that generated
        manoeuvres keep ``|x|`` below (:func:`fdf_fmu.manoeuvres.model_manoeuvre`); empty
        for the defaults there.
    inputs_are : str
        File key ``"inputs_are"``: ``"positions"`` or ``"commands"`` (then the model is
        the augmented airframe + actuators, see :meth:`aircraft_model`).
    actuators : tuple
        Per input, None or its :class:`~fdf_fmu.actuators.Actuator`; empty when the file
        declares none.  With ``inputs_are == "positions"`` they are recorded only.
    measurement_delay : tuple of float
        Per output, its latency in seconds; empty = none (see :attr:`measurement_delays`).
    sensor_bias_bound : tuple of float
        Per output, the largest sensor bias to tolerate, in the output's unit; when not
        given, :func:`default_sensor_bias_bound` of each output's unit.
    airframe : LinearModel or None
        The un-augmented model of an augmented one (use :meth:`aircraft_model`).
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    states: tuple[Signal, ...]
    inputs: tuple[Signal, ...]
    outputs: tuple[Signal, ...]
    description: str = ""
    provenance: dict = field(default_factory=dict)
    source: str = "<dict>"
    envelope: dict = field(default_factory=dict)
    inputs_are: str = "positions"
    actuators: tuple = ()
    measurement_delay: tuple = ()
    sensor_bias_bound: tuple = ()
    airframe: "LinearModel | None" = field(default=None, repr=False)

    def __post_init__(self):
        # Direct constructions get the same defaults as a model file.
        if not self.sensor_bias_bound:
            object.__setattr__(self, "sensor_bias_bound", tuple(
                default_sensor_bias_bound(s.unit) for s in self.outputs))
        for key, seq, size in (("actuators", self.actuators, len(self.inputs)),
                               ("measurement_delay", self.measurement_delay, len(self.outputs)),
                               ("sensor_bias_bound", self.sensor_bias_bound, len(self.outputs))):
            if seq and len(seq) != size:
                raise ModelError(f"model {self.name!r}: {key} has {len(seq)} entries for "
                                 f"{size} signals")
        if self.inputs_are not in INPUTS_ARE:
            raise ModelError(f"model {self.name!r}: inputs_are = {self.inputs_are!r}; choose "
                             f"one of {', '.join(INPUTS_ARE)}")

    @property
    def measurement_delays(self) -> tuple[float, ...]:
        """Per output, its measurement delay in seconds (0 when none is declared)."""
        return tuple(self.measurement_delay) or (0.0,) * len(self.outputs)

    def measurement_delay_steps(self, h: float) -> tuple[int, ...]:
        """Per output, its measurement delay in steps of ``h``.

        Raises
        ------
        ModelError
            A delay is not a whole number of steps (relative tolerance 1e-9), naming
            the output, the delay and the step.
        """
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
            raise ModelError(f"model {self.name!r}: the step h must be a positive finite "
                             f"number, got {h!r}")
        out = []
        for s, d in zip(self.outputs, self.measurement_delays):
            k = int(round(d / h))
            if abs(d - k * h) > 1e-9 * max(d, h):
                raise ModelError(f"model {self.name!r}: measurement_delay of output {s.name!r} "
                                 f"= {d!r} s is not a multiple of the step h = {h!r} s "
                                 f"({d / h:.6g} steps)")
            out.append(k)
        return tuple(out)

    def aircraft_model(self) -> "LinearModel":
        """The un-augmented airframe model, whose inputs are surface positions.

        For ``inputs_are == "positions"`` this is the model itself; for ``"commands"``
        the airframe the actuators feed (it keeps the keys, with inputs_are
        ``"positions"``: the actuators there are recorded only).
        """
        return self if self.airframe is None else self.airframe

    def actuator_states(self) -> tuple:
        """Per actuated input of an augmented model (inputs are commands), in input order:
        ``(input index, slice of its actuator states)``, as :func:`_augment` stacks them
        under the airframe; empty when the inputs are positions."""
        if self.airframe is None:
            return ()
        out, row = [], self.airframe.n_states
        for i, act in enumerate(self.actuators):
            if act is not None:
                out.append((i, slice(row, row + act.order)))
                row += act.order
        return tuple(out)

    def with_aircraft(self, aircraft: "LinearModel") -> "LinearModel":
        """The model with its airframe replaced (e.g. a perturbed one) and the same keys:
        re-augmented with the same actuators when the inputs are commands."""
        base = aircraft.aircraft_model()
        if self.inputs_are == "positions":
            return base
        return _augment(base, base.actuators)

    def with_actuators(self, actuators) -> "LinearModel":
        """The model with other actuators (per input: None or an Actuator) on the same
        airframe; only for ``inputs_are == "commands"``."""
        if self.inputs_are != "commands":
            raise ModelError(f"model {self.name!r}: its inputs are positions; there are no "
                             "actuators to replace")
        actuators = tuple(actuators)
        if len(actuators) != self.n_inputs or not any(a is not None for a in actuators):
            # as a model file is refused: commands need at least one actuator
            raise ModelError(f"model {self.name!r}: with_actuators needs one entry per input "
                             f"({self.n_inputs}), at least one of them an actuator, got "
                             f"{[None if a is None else a.given for a in actuators]!r}")
        return _augment(self.aircraft_model(), actuators)

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.C.shape[0]

    @property
    def state_names(self) -> list[str]:
        return [s.name for s in self.states]

    @property
    def input_names(self) -> list[str]:
        return [s.name for s in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [s.name for s in self.outputs]

    def input_index(self, name: str) -> int:
        """Index of the input called ``name``; :class:`ModelError` if there is none."""
        try:
            return self.input_names.index(name)
        except ValueError:
            raise ModelError(
                f"model {self.name!r} has no input {name!r}; its inputs are "
                f"{', '.join(self.input_names)}") from None

    def fault_directions(self, names) -> np.ndarray:
        """Columns of ``B`` for the named inputs: surface-damage directions (seed eq. 17)."""
        return self.B[:, [self.input_index(nm) for nm in names]]

    def with_matrices(self, A=None, B=None) -> "LinearModel":
        """A copy with ``A`` and/or ``B`` replaced (e.g. a perturbed plant).

        Raises
        ------
        ModelError
            On an augmented model (inputs are commands): perturb its airframe,
            ``m.with_aircraft(m.aircraft_model().with_matrices(...))``.
        """
        if self.airframe is not None:
            raise ModelError(f"model {self.name!r} is augmented with actuators: replace the "
                             "airframe's matrices (with_aircraft(aircraft_model()."
                             "with_matrices(...))), not the augmented ones")
        return _freeze(self.name, A if A is not None else self.A, B if B is not None else self.B,
                       self.C, self.D, self.states, self.inputs, self.outputs,
                       self.description, self.provenance, self.source, self.envelope,
                       keys=self._keys())

    def _keys(self) -> dict:
        return {"inputs_are": self.inputs_are, "actuators": self.actuators,
                "measurement_delay": self.measurement_delay,
                "sensor_bias_bound": self.sensor_bias_bound}

    def to_dict(self) -> dict:
        """The model as a JSON-ready dict that :func:`model_from_dict` reads back exactly:
        the airframe's matrices and signals plus the keys (``inputs_are``,
        ``actuators``, ``measurement_delay``, ``sensor_bias_bound``) that differ from
        their defaults."""
        base = self.aircraft_model()
        sig = lambda seq: [{"name": s.name, "description": s.description, "unit": s.unit,
                            "min": s.min, "max": s.max} for s in seq]
        out = {"name": base.name, "description": base.description,
               "states": sig(base.states), "inputs": sig(base.inputs),
               "outputs": sig(base.outputs), "A": base.A.tolist(), "B": base.B.tolist(),
               "C": base.C.tolist(), "D": base.D.tolist(), "provenance": base.provenance,
               **({"envelope": dict(base.envelope)} if base.envelope else {})}
        return {**out, **self._keys_dict()}

    def _keys_dict(self) -> dict:
        """The file keys of the actuators, latency and bias bound, where not default."""
        out = {}
        if self.inputs_are != "positions" or any(self.actuators):
            out["inputs_are"] = self.inputs_are
        if any(self.actuators):
            out["actuators"] = {s.name: json.loads(json.dumps(a.given))
                                for s, a in zip(self.inputs, self.actuators) if a is not None}
        if self.measurement_delay:
            out["measurement_delay"] = {s.name: float(d) for s, d in
                                        zip(self.outputs, self.measurement_delay)}
        defaults = tuple(default_sensor_bias_bound(s.unit) for s in self.outputs)
        if tuple(self.sensor_bias_bound) != defaults:
            out["sensor_bias_bound"] = {s.name: float(b) for s, b in
                                        zip(self.outputs, self.sensor_bias_bound)}
        return out


def models_dir() -> Path:
    """Folder of the packaged model files (``models/`` in the wheel or the repository)."""
    packaged = resources.files("fdf_fmu") / "models"
    if packaged.is_dir():
        return Path(str(packaged))
    return Path(__file__).resolve().parent.parent / "models"


def available_models() -> list[str]:
    """Names of the packaged model files."""
    return sorted(p.stem for p in models_dir().glob("*.json") if not p.name.endswith(".detector.json"))


def load_model(path_or_name: str | Path = DEFAULT_MODEL) -> LinearModel:
    """Load and validate a model file.

    Parameters
    ----------
    path_or_name : str or Path
        A path to a JSON model file, or the name of a packaged model
        (e.g. ``"fighter_h0.5km_ma0.6"``, ``"f16_lateral_502fts"``).

    Returns
    -------
    LinearModel

    Raises
    ------
    ModelError
        The file cannot be found or read, or a field is missing, has the wrong shape,
        holds a non-finite number, or repeats a name.
    """
    p = Path(path_or_name)
    if not p.is_file():
        candidate = models_dir() / f"{path_or_name}.json"
        if candidate.is_file():
            p = candidate
        else:
            raise ModelError(
                f"model {str(path_or_name)!r} is neither a file nor a packaged model "
                f"(packaged: {', '.join(available_models())})")
    try:
        data = json_loads_unique(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ModelError(f"{p}: cannot read model file: {exc}") from None
    return model_from_dict(data, source=str(p))


def model_digest(model: "LinearModel") -> str:
    """A digest of what the model computes with (matrices, signals and their ranges, the
    realism keys, the envelope), not its descriptive text: what a calibration was made
    on, so that a detector loaded with an edited model can say so."""
    d = model.to_dict()
    d.pop("description", None)
    d.pop("provenance", None)
    for key in ("states", "inputs", "outputs"):
        d[key] = [{k: v for k, v in sig.items() if k != "description"} for sig in d[key]]
    text = json.dumps(d, sort_keys=True, default=float)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def json_loads_unique(text: str):
    """``json.loads``, refusing an object that names a key twice (ValueError naming it):
    json keeps the last silently, so a pasted second ``A`` would replace the first."""
    def unique(pairs):
        seen = set()
        for key, _ in pairs:
            if key in seen:
                raise ValueError(f"key {key!r} appears twice in one object")
            seen.add(key)
        return dict(pairs)
    return json.loads(text, object_pairs_hook=unique)


#: Largest magnitude of a model matrix entry: a product of two stays finite.
MAX_MODEL_ENTRY = 1e100

_IDENTITY = re.compile(r"^\s*identity\(\s*(\d+)\s*\)\s*$")
_ZEROS = re.compile(r"^\s*zeros\(\s*(\d+)\s*,\s*(\d+)\s*\)\s*$")


def _matrix(value: Any, field_name: str, shape: tuple[int, int], where: str) -> np.ndarray:
    if isinstance(value, str):
        eye = _IDENTITY.match(value)
        zeros = None if eye else _ZEROS.match(value)
        if eye or zeros:
            size = ((int(eye.group(1)),) * 2 if eye
                    else (int(zeros.group(1)), int(zeros.group(2))))
            if size != shape:  # before allocating: 'identity(3000000)' is 72 TB
                raise ModelError(f"{where}: field {field_name!r} has shape {size}, "
                                 f"expected {shape} ({value!r})")
            out = np.eye(size[0]) if eye else np.zeros(size)
        else:
            raise ModelError(f"{where}: field {field_name!r} = {value!r} is not a matrix; "
                             "write a list of rows, 'identity(n)' or 'zeros(m,k)'")
    else:
        if not isinstance(value, list):
            raise ModelError(f"{where}: field {field_name!r} must be a list of rows, "
                             f"'identity(n)' or 'zeros(m,k)', got {value!r:.100}")
        if value and not any(isinstance(row, list) for row in value):
            raise ModelError(f"{where}: field {field_name!r} must be a 2-D list of rows, "
                             "got 1 dimension(s)")
        for i, row in enumerate(value):
            if not isinstance(row, list):
                raise ModelError(f"{where}: field {field_name!r} row [{i}] must be a list of "
                                 f"numbers, got {row!r:.100}")
            for j, v in enumerate(row):
                # bool is an int in Python, and float("1.5") would parse: both are refused
                # so that a quoted number or a stray true/false is seen, not guessed
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ModelError(f"{where}: field {field_name!r} entry [{i}][{j}] = "
                                     f"{v!r:.60} is not a number (write a JSON number, "
                                     "without quotes)")
        try:
            out = np.array(value, dtype=float)
        except (TypeError, ValueError, OverflowError):
            raise ModelError(f"{where}: field {field_name!r} is not a numeric matrix "
                             f"(rows of numbers of equal length): {value!r:.200}") from None
        if out.ndim == 1 and out.size == 0:
            out = out.reshape(shape[0], 0)
        if out.ndim != 2:
            raise ModelError(f"{where}: field {field_name!r} must be a 2-D list of rows, "
                             f"got {out.ndim} dimension(s)")
    if out.shape != shape:
        raise ModelError(f"{where}: field {field_name!r} has shape {out.shape}, "
                         f"expected {shape}")
    bad = np.argwhere(~np.isfinite(out))
    if bad.size:
        i, j = bad[0]
        raise ModelError(f"{where}: field {field_name!r} has a non-finite entry "
                         f"[{i}][{j}] = {out[i, j]}")
    bad = np.argwhere(np.abs(out) > MAX_MODEL_ENTRY)
    if bad.size:
        i, j = bad[0]
        raise ModelError(f"{where}: field {field_name!r} entry [{i}][{j}] = {float(out[i, j])!r} is "
                         f"beyond {MAX_MODEL_ENTRY:g} (MAX_MODEL_ENTRY): no model coefficient "
                         "is that large, and products of such entries overflow")
    return out


def _signals(value: Any, field_name: str, where: str) -> tuple[Signal, ...]:
    if not isinstance(value, list) or not value:
        raise ModelError(f"{where}: field {field_name!r} must be a non-empty list of "
                         "{name, description, unit} objects")
    out = []
    for k, item in enumerate(value):
        if not isinstance(item, dict):
            raise ModelError(f"{where}: {field_name}[{k}] must be an object, got {item!r}")
        check_keys(item, SIGNAL_KEYS, f"{where}: {field_name}[{k}]")
        for key in ("name", "unit"):
            v = item.get(key)
            if not isinstance(v, str) or not v.strip():
                raise ModelError(f"{where}: {field_name}[{k}].{key} must be a non-empty "
                                 f"string, got {v!r}")
        desc = item.get("description", "")
        if not isinstance(desc, str):
            raise ModelError(f"{where}: {field_name}[{k}].description must be a string, "
                             f"got {desc!r:.60}")
        name = item["name"].strip()
        if not _IDENTIFIER.fullmatch(name):
            raise ModelError(f"{where}: {field_name}[{k}].name = {name!r} is not an "
                             "identifier (letters, digits, underscore)")
        unit = item["unit"].strip()
        if _unit_spelling(unit):  # another spelling would silently lose its defaults
            raise ModelError(f"{where}: {field_name}[{k}] ({name}): unit {unit!r} is written "
                             f"{_unit_spelling(unit)!r} here (the units with a default "
                             f"range, bias bound and noise: {', '.join(DEFAULT_RANGES)})")
        out.append(Signal(name, desc, unit,
                          *_signal_range(item, unit, f"{where}: {field_name}[{k}] ({name})")))
    names = [s.name for s in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ModelError(f"{where}: field {field_name!r} repeats the name(s) {dup}")
    return tuple(out)


def _signal_range(item: dict, unit: str, where: str) -> tuple[float, float]:
    lo, hi = default_range(unit)
    bounds = []
    for key, default in (("min", lo), ("max", hi)):
        v = item.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ModelError(f"{where}: {key!r} must be a finite number, got {v!r}")
        bounds.append(float(v))
    if not bounds[0] < bounds[1]:
        raise ModelError(f"{where}: 'min' ({bounds[0]!r}) must be below 'max' ({bounds[1]!r})")
    return bounds[0], bounds[1]


def _derived_outputs(C: np.ndarray, states: tuple[Signal, ...]) -> tuple[Signal, ...]:
    """Output signals for a file that does not list them: a row of C that picks one
    state takes that state's name and unit, any other row is ``y<k>``."""
    outs = []
    for k, row in enumerate(C):
        nz = np.flatnonzero(row)
        if nz.size == 1 and row[nz[0]] == 1.0:
            s = states[nz[0]]
            outs.append(Signal(s.name, f"measured {s.description}".strip(), s.unit, s.min, s.max))
        else:
            outs.append(Signal(f"y{k + 1}", f"output {k + 1} (row {k} of C)", "1",
                               *default_range("1")))
    return tuple(outs)


def model_from_dict(data: Any, source: str = "<dict>") -> LinearModel:
    """Validate a parsed model file and build a :class:`LinearModel`.

    See :func:`load_model` for the checks and the errors raised.
    """
    if not isinstance(data, dict):
        raise ModelError(f"{source}: a model file must hold a JSON object, got "
                         f"{type(data).__name__}")
    check_keys(data, MODEL_KEYS | RESERVED_MODEL_KEYS, source, what="field")
    for key in ("A", "B", "C", "states", "inputs"):
        if key not in data:
            raise ModelError(f"{source}: missing field {key!r}")
    states = _signals(data["states"], "states", source)
    inputs = _signals(data["inputs"], "inputs", source)
    n, m_u = len(states), len(inputs)
    A = _matrix(data["A"], "A", (n, n), source)
    B = _matrix(data["B"], "B", (n, m_u), source)
    C_raw = data["C"]
    if isinstance(C_raw, list):
        C_rows = len(C_raw)
    elif isinstance(C_raw, str) and _IDENTITY.match(C_raw):
        C_rows = int(_IDENTITY.match(C_raw).group(1))
    elif isinstance(C_raw, str) and _ZEROS.match(C_raw):
        C_rows = int(_ZEROS.match(C_raw).group(1))
    else:
        C_rows = -1
    C = _matrix(C_raw, "C", (C_rows, n), source)
    if C.shape[0] == 0:
        raise ModelError(f"{source}: field 'C' has no rows: the model measures nothing")
    D = _matrix(data.get("D", f"zeros({C.shape[0]},{m_u})"), "D", (C.shape[0], m_u), source)
    outputs_raw = data.get("outputs")
    if isinstance(outputs_raw, list):
        outputs = _signals(outputs_raw, "outputs", source)
        if len(outputs) != C.shape[0]:
            raise ModelError(f"{source}: field 'outputs' lists {len(outputs)} signals but C "
                             f"has {C.shape[0]} rows")
    elif outputs_raw is None or isinstance(outputs_raw, str):  # a string only describes them
        outputs = _derived_outputs(C, states)
    else:
        raise ModelError(f"{source}: field 'outputs' must be a list of signals or a "
                         f"descriptive string, got {outputs_raw!r:.100}")
    if "name" in data:
        name = data["name"]
        if not isinstance(name, str) or not MODEL_NAME_PATTERN.fullmatch(name):
            raise ModelError(f"{source}: field 'name' = {name!r:.100} is not a safe model name "
                             "(letters, digits, '_', '.', '-', not starting with '.' or '-'); "
                             "it becomes part of file names")
    else:  # the file's stem, made safe: it will name generated files
        name = name_from_stem(Path(source).stem) if source != "<dict>" else "model"
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ModelError(f"{source}: field 'description' must be a string, got "
                         f"{description!r:.100}")
    prov = data.get("provenance", {})
    if not isinstance(prov, dict):
        raise ModelError(f"{source}: field 'provenance' must be an object, got {prov!r:.100}")
    envelope = _envelope(data.get("envelope", {}), states, source)
    keys = _model_keys(data, inputs, outputs, source)
    aircraft = _freeze(name, A, B, C, D, states, inputs, outputs, description, prov, source,
                       envelope, keys={**keys, "inputs_are": "positions"})
    if keys["inputs_are"] == "positions":
        return replace(aircraft, inputs_are="positions")
    return _augment(aircraft, keys["actuators"])


def _model_keys(data: dict, inputs, outputs, source) -> dict:
    """The keys ``inputs_are``, ``actuators``, ``measurement_delay`` and
    ``sensor_bias_bound``, validated, as :class:`LinearModel` fields."""
    inputs_are = data.get("inputs_are", "positions")
    if inputs_are not in INPUTS_ARE:
        raise ModelError(f"{source}: field 'inputs_are' = {inputs_are!r:.100} must be one of "
                         f"{', '.join(repr(v) for v in INPUTS_ARE)}")
    actuators = _per_signal(data, "actuators", inputs, source, "input", None,
                            lambda v, where: actuator_from_spec(v, where))
    if inputs_are == "commands" and not any(actuators):
        raise ModelError(f"{source}: field 'inputs_are' is 'commands' but no input has an "
                         "actuator: give 'actuators' ({input or 'default': ...})")
    delay = _per_signal(data, "measurement_delay", outputs, source, "output", 0.0,
                        _delay)
    bounds = _per_signal(data, "sensor_bias_bound", outputs, source, "output", None,
                         lambda v, where: _non_negative(v, where, "the output's unit"))
    bounds = tuple(default_sensor_bias_bound(s.unit) if b is None else b
                   for s, b in zip(outputs, bounds))
    return {"inputs_are": inputs_are, "actuators": actuators if any(actuators) else (),
            "measurement_delay": delay if "measurement_delay" in data else (),
            "sensor_bias_bound": bounds}


#: Longest measurement delay a model file may declare (s): sensor latencies are tens of
#: milliseconds; a longer one is a typo, and the delay line holds every step of it.
MAX_MEASUREMENT_DELAY = 10.0


def _delay(v, where: str) -> float:
    d = _non_negative(v, where, "s")
    if d > MAX_MEASUREMENT_DELAY:
        raise ModelError(f"{where} = {v!r} s is longer than {MAX_MEASUREMENT_DELAY:g} s "
                         "(MAX_MEASUREMENT_DELAY): no sensor latency is that long")
    return d


def _non_negative(v, where: str, unit: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ModelError(f"{where} must be a finite number >= 0 ({unit}), got {v!r:.60}")
    return float(v)


def _per_signal(data, key, signals, source, what, missing, read) -> tuple:
    """A key mapping signal names or ``"default"`` to values: one value per signal
    (its own entry, else ``"default"``, else ``missing``)."""
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ModelError(f"{source}: field {key!r} must be an object {{{what} name or "
                         f"'default': value}}, got {value!r:.100}")
    names = [s.name for s in signals]
    check_keys(value, [*names, "default"], f"{source}: field {key!r}", what=what)
    default = (read(value["default"], f"{source}: {key}['default']")
               if "default" in value else missing)
    return tuple(read(value[nm], f"{source}: {key}[{nm!r}] ({what} {nm})") if nm in value
                 else default for nm in names)


def _envelope(value, states, source) -> dict:
    """The ``envelope`` key: state names to positive finite limits."""
    if not isinstance(value, dict):
        raise ModelError(f"{source}: field 'envelope' must be an object {{state: limit}}, "
                         f"got {value!r:.100}")
    names = [s.name for s in states]
    out = {}
    for key, limit in value.items():
        if key not in names:
            raise ModelError(f"{source}: envelope names {key!r}, which is not a state"
                             f"{did_you_mean(key, names)}; states: {', '.join(names)}")
        if isinstance(limit, bool) or not isinstance(limit, (int, float)) \
                or not (math.isfinite(limit) and limit > 0):
            raise ModelError(f"{source}: envelope[{key!r}] must be a positive finite number "
                             f"in the state's unit, got {limit!r}")
        out[key] = float(limit)
    return out


def _freeze(name, A, B, C, D, states, inputs, outputs, description, provenance, source,
            envelope=None, keys=None, airframe=None):
    arrs = []
    for M in (A, B, C, D):
        M = np.array(M, dtype=float)
        M.setflags(write=False)
        arrs.append(M)
    return LinearModel(name, *arrs, states, inputs, outputs, description, dict(provenance),
                       source, dict(envelope or {}), **(keys or {}), airframe=airframe)


def default_sensor_bias_bound(unit: str) -> float:
    """The sensor-bias bound of an output in ``unit`` when its file gives none: 0.5 deg
    for ``rad``/``deg``, 0.5 deg/s for ``rad/s``/``deg/s`` (in that unit), else 0."""
    return _BIAS_BOUND_DEFAULTS.get(unit, 0.0)


def _actuator_state_unit(unit: str, k: int) -> str:
    # x_1 is the position (input's unit); the observable canonical form's x_k carries
    # the (k-1)-th derivative's unit.
    return unit if k == 1 else f"{unit}/s" if k == 2 else f"{unit}/s^{k - 1}"


def _augment(aircraft: LinearModel, actuators: tuple) -> LinearModel:
    """The airframe with the actuators stacked under it: commands in, outputs unchanged.

    Airframe rows: ``x' = A x + sum_i b_i (c_i z_i + d_i u_i)`` (+ ``b_j u_j`` for an
    input without actuator); actuator rows: ``z_i' = A_i z_i + b_i' u_i``.
    """
    A0, B0, n = aircraft.A, aircraft.B, aircraft.n_states
    blocks, states = [], list(aircraft.states)
    names = set(aircraft.state_names)
    for i, (s, act) in enumerate(zip(aircraft.inputs, actuators)):
        if act is None:
            continue
        if np.any(aircraft.D[:, i] != 0):
            raise ModelError(f"{aircraft.source}: input {s.name!r} has an actuator and inputs "
                             f"are commands, but its column of D is not zero "
                             f"({aircraft.D[:, i].tolist()}): the damage convention (the "
                             "command into the actuator is scaled) needs no feedthrough of "
                             "the surface position to the outputs")
        blocks.append((i, *act.realisation()))
        for k in range(1, act.order + 1):
            nm = f"{s.name}_actuator{k}"
            if nm in names:
                raise ModelError(f"{aircraft.source}: actuator state {nm!r} of input "
                                 f"{s.name!r} repeats a state name")
            names.add(nm)
            states.append(Signal(nm, f"state {k} of the actuator of {s.name}"
                                 + (" (its position)" if k == 1 and act.num and
                                    len(act.num) < len(act.den) else ""),
                                 _actuator_state_unit(s.unit, k),
                                 *default_range(_actuator_state_unit(s.unit, k))))
    N = len(states)
    A = np.zeros((N, N))
    B = np.zeros((N, aircraft.n_inputs))
    A[:n, :n] = A0
    B[:n] = B0
    row = n
    for i, Aa, ba, ca, da in blocks:
        k = Aa.shape[0]
        A[:n, row:row + k] = np.outer(B0[:, i], ca[0])
        B[:n, i] = B0[:, i] * da[0, 0]
        A[row:row + k, row:row + k] = Aa
        B[row:row + k, i] = ba[:, 0]
        row += k
    C = np.hstack([aircraft.C, np.zeros((aircraft.n_outputs, N - n))])
    keys = {**aircraft._keys(), "inputs_are": "commands", "actuators": tuple(actuators)}
    airframe = replace(aircraft, inputs_are="positions", actuators=tuple(actuators))
    return _freeze(aircraft.name, A, B, C, aircraft.D, tuple(states), aircraft.inputs,
                   aircraft.outputs, aircraft.description, aircraft.provenance,
                   aircraft.source, aircraft.envelope, keys=keys, airframe=airframe)


def zoh(A, B, h):
    """Exact zero-order-hold discretisation: ``Φ = e^{A h}``, ``Γ = ∫_0^h e^{A s} ds B``,
    from one exponential of the augmented matrix ``[[A, B], [0, 0]] h``.  Any ``h > 0``,
    however small (the sub-steps between an onset and a sample are); a step whose
    exponential overflows is refused naming it."""
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"step size h must be a positive finite number, got {h!r}")
    A = np.asarray(A, float)
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    with np.errstate(over="ignore", invalid="ignore"):
        E = scipy.linalg.expm(M * h)
    if not np.all(np.isfinite(E)):
        speed = _largest_rate(A)
        raise ModelError(f"step size h = {h!r} s: the sampled model overflows (e^(A h) is not "
                         f"finite; h times the model's largest |eigenvalue| {speed:.3g} 1/s is "
                         f"{h * speed:.3g}): choose a step within the model's time scales")
    return E[:n, :n], E[:n, n:]


#: The least ``h |λ|_max`` a communication step keeps information at: below it
#: ``e^(A h)`` is the identity to round-off and every sampled design degenerates.
MIN_STEP_RATIO = 1e-12


def communication_zoh(A, B, h):
    """:func:`zoh` for a communication step, the one a sampled design runs at: a step so
    far below the model's time scales that the sampled model is the identity to
    round-off (or an input vanishes from it) is refused naming it too."""
    Phi, Gam = zoh(A, B, h)
    B = np.asarray(B, float).reshape(Phi.shape[0], -1)
    speed = _largest_rate(A)
    lost = [j for j in range(B.shape[1])
            if np.linalg.norm(Gam[:, j]) == 0 < np.linalg.norm(B[:, j])]
    if 0 < h * speed < MIN_STEP_RATIO or lost:
        raise ModelError(f"step size h = {h!r} s is far below the model's time scales (h times "
                         f"its largest |eigenvalue| {speed:.3g} 1/s is {h * speed:.3g}, below "
                         f"{MIN_STEP_RATIO:g}): the sampled model is the identity to round-off"
                         + (f" and input(s) {lost} vanish from it" if lost else "")
                         + "; choose a larger step")
    return Phi, Gam


def _largest_rate(A) -> float:
    """The largest eigenvalue magnitude of ``A`` (1/s; 0 for no states)."""
    A = np.asarray(A, float)
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0
