"""Surface-command profiles (manoeuvres), amplitude-scalable, or read from CSV.

All angles are radians.  The fighter's named profiles act on its surfaces by role
(tails symmetric = pitch, ailerons antisymmetric = roll, rudder = yaw); ``gentle``,
``hard`` and ``multisine`` work for any model (one sine family per input).

:func:`model_manoeuvre` generates flight-test inputs for any model instead: doublets,
3-2-1-1s and Schroeder-phased orthogonal multisines on a group of surfaces, with signs
taken from the model's ``B`` and the size from an envelope on the states
(:func:`default_envelope`).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from .errors import ManoeuvreError
from .model import zoh

__all__ = ["MANOEUVRES", "manoeuvre", "load_manoeuvre_csv", "ManoeuvreError",
           "GENERATED_MANOEUVRES", "manoeuvre_problem", "default_manoeuvres", "manoeuvre_commands",
           "MODEL_MANOEUVRES", "model_manoeuvre", "ManoeuvreInfo", "format_manoeuvre_info",
           "default_envelope", "resolve_envelope", "pulse_train", "schroeder_multisine",
           "crest_factor"]

DEG = np.pi / 180.0



def _doublet(t, start, width, period):
    """+1 for ``width`` s, -1 for ``width`` s, repeated every ``period`` s from ``start``."""
    tau = np.mod(t - start, period)
    on = t >= start
    return np.where(on & (tau < width), 1.0, np.where(on & (tau < 2 * width), -1.0, 0.0))


def _sines(t, k, amp, freqs):
    phase = 0.7 * k + 0.3
    return amp * sum(np.sin(2 * np.pi * f * t + phase * (j + 1)) for j, f in enumerate(freqs)) / len(freqs)


_ROLES = {"rht": "right_horizontal_tail", "lht": "left_horizontal_tail",
          "rail": "right_aileron", "lail": "left_aileron", "rud": "rudder"}


def _fighter(names, t, parts):
    missing = [v for v in _ROLES.values() if v not in names]
    if missing:
        raise ManoeuvreError(f"this manoeuvre drives the fighter's surfaces; the model lacks "
                             f"{missing} (use doublet, 3211 or schroeder, generated from the "
                             "model and scaled to its envelope, or a CSV)")
    U = np.zeros((t.size, len(names)))
    for role, sig in parts.items():
        U[:, names.index(_ROLES[role])] = sig
    return U


def _pitch_doublet(t, names):
    s = 4 * DEG * _doublet(t, 1.0, 1.0, 5.0)
    return _fighter(names, t, {"rht": s, "lht": s})


def _roll_doublet(t, names):
    s = 4 * DEG * _doublet(t, 1.0, 1.0, 5.0)
    return _fighter(names, t, {"rail": s, "lail": -s})


def _rudder_doublet(t, names):
    return _fighter(names, t, {"rud": 4 * DEG * _doublet(t, 1.0, 1.0, 5.0)})


def _gentle(t, names):
    return np.column_stack([_sines(t, k, 1.0 * DEG, (0.2 + 0.05 * k,)) for k in range(len(names))])


def _multisine(t, names, amp=3 * DEG):
    return np.column_stack([_sines(t, k, amp, (0.23 + 0.11 * k, 0.61 + 0.17 * k, 1.13 + 0.07 * k))
                            for k in range(len(names))])


def _hard(t, names):
    """Combined hard manoeuvre: large pitch, roll and yaw activity together, every surface
    moving all the time (so every damage is observable, Theorem 1)."""
    if not all(v in names for v in _ROLES.values()):
        return _multisine(t, names, amp=8 * DEG)
    pitch = 6 * DEG * np.sin(2 * np.pi * 0.35 * t) + 2 * DEG * np.sin(2 * np.pi * 1.1 * t + 1.0)
    diff = 2 * DEG * np.sin(2 * np.pi * 0.8 * t + 0.4)
    roll = 6 * DEG * np.sin(2 * np.pi * 0.5 * t + 0.9) + 1.5 * DEG * np.sin(2 * np.pi * 1.4 * t)
    droop = 1.5 * DEG * np.sin(2 * np.pi * 0.27 * t + 2.0)
    yaw = 5 * DEG * np.sin(2 * np.pi * 0.42 * t + 2.5) + 1.5 * DEG * np.sin(2 * np.pi * 1.25 * t)
    return _fighter(names, t, {"rht": pitch + diff, "lht": pitch - diff, "rail": roll + droop,
                               "lail": -roll + droop, "rud": yaw})


MANOEUVRES = {
    "gentle": (_gentle, "gentle flight: 1° slow sines on every surface"),
    "pitch_doublet": (_pitch_doublet, "4° symmetric horizontal-tail doublet every 5 s"),
    "roll_doublet": (_roll_doublet, "4° antisymmetric aileron doublet every 5 s"),
    "rudder_doublet": (_rudder_doublet, "4° rudder doublet every 5 s"),
    "hard": (_hard, "combined hard manoeuvre: pitch, roll and yaw together, up to ~10°"),
    "multisine": (_multisine, "3° three-tone multisine on every surface"),
}


def manoeuvre(name: str, t, input_names, amplitude: float = 1.0, input_units=None) -> np.ndarray:
    """Surface commands of a named manoeuvre.

    Parameters
    ----------
    name : str
        One of :data:`MANOEUVRES`.
    t : (N,) array_like
        Times (s).
    input_names : sequence of str
        The model's input names (profiles act by surface name).
    amplitude : float
        Scale factor (1 = the documented amplitude).
    input_units : sequence of str, optional
        The inputs' units: profiles are defined in radians, an input in ``deg`` gets
        degrees.

    Returns
    -------
    (N, m_u) ndarray, in the inputs' units (radians by default).
    """
    if name not in MANOEUVRES:
        raise ManoeuvreError(f"unknown manoeuvre {name!r}; known: {', '.join(MANOEUVRES)}")
    if not (np.isfinite(amplitude) and amplitude >= 0):
        raise ManoeuvreError(f"amplitude must be a finite number >= 0, got {amplitude!r}")
    t = np.asarray(t, float)
    U = amplitude * MANOEUVRES[name][0](t, list(input_names))
    if input_units is not None:
        U = U * np.array([1.0 / DEG if u == "deg" else 1.0 for u in input_units])
    return U


#: A manoeuvre CSV that lasts this many times the flight, of whose rows the flight spans
#: fewer than 3, is refused: its time is in other units, or it is another recording.
MAX_CSV_SPAN_RATIO = 10.0


def read_csv_columns(path, columns, what: str = "manoeuvre CSV",
                     error=ManoeuvreError, *, empty_is_missing: bool = False
                     ) -> dict[str, np.ndarray]:
    """The named numeric ``columns`` of a CSV with a header row (other columns ignored),
    as float arrays; ``error`` (named ``what``) for an unreadable file, no data rows, a
    column named twice or missing (the error's ``missing`` attribute lists the missing
    columns), or a cell that is not a number (its row and column named).  ``nan`` and
    ``inf`` cells are numbers: the caller says whether they may be; with
    ``empty_is_missing`` an empty cell (pandas' and spreadsheets' missing value) is a
    ``nan`` too (a short row is still refused)."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:  # a BOM is no part of a name
            reader = csv.DictReader(fh)
            rows = list(reader)
            header = reader.fieldnames or []
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise error(f"{p}: cannot read {what}: {exc}") from None
    if not rows:
        raise error(f"{p}: {what} has no data rows")
    twice = sorted({c for c in header if header.count(c) > 1})
    if twice:
        raise error(f"{p}: {what} names column(s) {twice} more than once")
    missing = [c for c in columns if c not in header]
    if missing:
        sep = next((c for c in (";", "\t", "|") if len(header) == 1 and c in header[0]), None)
        hint = (f"; its header is one column holding {sep!r}: the file must be comma-separated"
                if sep else "")
        exc = error(f"{p}: {what} lacks column(s) {missing}; it needs {list(columns)} "
                    f"(it has {header[:12]}){hint}")
        exc.missing = missing
        raise exc
    data = {}
    for c in columns:
        col = []
        for k, r in enumerate(rows, 1):
            try:
                col.append(math.nan if empty_is_missing and r[c] is not None
                           and not r[c].strip() else float(r[c]))
            except (TypeError, ValueError):
                raise error(f"{p}: data row {k}, column {c!r}: {r[c]!r} is not a number"
                            + (" (the row is short)" if r[c] is None else "")) from None
        data[c] = np.array(col)
    return data


def load_manoeuvre_csv(path, t, input_names) -> np.ndarray:
    """Surface commands from a CSV with a ``time`` column and one column per input name
    (the inputs' units), linearly interpolated onto ``t``.  The CSV must cover ``t``:
    nothing is extrapolated or held."""
    p = Path(path)
    data = read_csv_columns(p, ["time", *input_names])
    tt = data["time"]
    if np.any(np.diff(tt) <= 0) or not np.all(np.isfinite(tt)):
        raise ManoeuvreError(f"{p}: the 'time' column must be finite and strictly increasing")
    for c in input_names:
        bad = np.flatnonzero(~np.isfinite(data[c]))
        if bad.size:
            k = int(bad[0])
            raise ManoeuvreError(f"{p}: column {c!r} has a non-finite value {float(data[c][k])!r} at "
                                 f"time {float(tt[k])!r} (data row {k + 1}; {bad.size} such row(s))")
    t = np.asarray(t, float)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(t))))
    if tt[0] > t[0] + tol or tt[-1] < t[-1] - tol:
        raise ManoeuvreError(f"{p}: the CSV covers t = {tt[0]:g} to {tt[-1]:g} s, the flight "
                             f"{t[0]:g} to {t[-1]:g} s: nothing is extrapolated (give a "
                             "--duration the CSV covers)")
    inside = int(np.count_nonzero((tt >= t[0] - tol) & (tt <= t[-1] + tol)))
    span = max(float(t[-1] - t[0]), tol)
    if inside < 3 and (tt[-1] - tt[0]) > MAX_CSV_SPAN_RATIO * span:
        # a recording in milliseconds, say: the flight would fly a line between two rows
        raise ManoeuvreError(f"{p}: the flight ({t[0]:g} to {t[-1]:g} s) spans only {inside} "
                             f"of the CSV's {len(tt)} rows, which last {tt[-1] - tt[0]:g} "
                             f"(from {tt[0]:g}): is its 'time' column in seconds? (cut the "
                             "CSV to the flight, or give a --duration that spans it)")
    return np.column_stack([np.interp(t, tt, data[c]) for c in input_names])


# ------------------------------------------------------------ manoeuvres from the model
#
# Flight-test inputs generated from the model (any aircraft): a doublet, a 3-2-1-1 or an
# orthogonal multisine on a group of surfaces, scaled so that the linear response stays
# inside a declared envelope.  See :func:`model_manoeuvre`.

#: Default envelope by state name (angles) and unit; see :func:`default_envelope`.
DEFAULT_ANGLE_LIMITS_DEG = {"alpha": 5.0, "aoa": 5.0, "beta": 3.0, "sideslip": 3.0}
DEFAULT_OTHER_ANGLE_DEG = 5.0
DEFAULT_RATE_DEG_S = 30.0
_ANGLE_UNITS = {"rad": DEG, "deg": 1.0}
_RATE_UNITS = {"rad/s": DEG, "deg/s": 1.0}
MODEL_MANOEUVRES = ("doublet", "3211", "multisine")


def default_envelope(model) -> dict:
    """The default envelope of ``model``'s states, in the states' units.

    A state in ``rad`` or ``deg`` is an angle: ±5° if its name is ``alpha`` or ``aoa``,
    ±3° if ``beta`` or ``sideslip``, otherwise ±5°.  A state in ``rad/s`` or ``deg/s`` is a
    rate: ±30°/s.  A state in any other unit has no default limit (it is not constrained
    unless the envelope names it).  A model whose inputs are commands bounds its airframe's
    states only: the actuators' states are surface positions and rates, which the
    inputs' ranges bound, not the linearisation.
    """
    env = {}
    for s in model.aircraft_model().states:
        if s.unit in _ANGLE_UNITS:
            env[s.name] = DEFAULT_ANGLE_LIMITS_DEG.get(s.name.lower(), DEFAULT_OTHER_ANGLE_DEG) \
                * _ANGLE_UNITS[s.unit]
        elif s.unit in _RATE_UNITS:
            env[s.name] = DEFAULT_RATE_DEG_S * _RATE_UNITS[s.unit]
    return env


def resolve_envelope(model, envelope=None) -> dict:
    """:func:`default_envelope` overridden by ``envelope`` (a model file's ``"envelope"``:
    ``{state name: limit}`` in the state's unit, limit > 0)."""
    env = default_envelope(model)
    for name, lim in (envelope or {}).items():
        if name not in model.state_names:
            raise ManoeuvreError(f"envelope names {name!r}, which is not a state of model "
                                 f"{model.name!r} (states: {', '.join(model.state_names)})")
        if isinstance(lim, bool) or not isinstance(lim, (int, float)) or not (np.isfinite(lim) and lim > 0):
            raise ManoeuvreError(f"envelope[{name!r}] must be a positive number, got {lim!r}")
        env[name] = float(lim)
    if not env:
        raise ManoeuvreError(f"model {model.name!r} has no state with an angle or rate unit and "
                             "no envelope was given: nothing bounds the manoeuvre")
    return env


def _uniform_step(t):
    t = np.asarray(t, float)
    if t.ndim != 1 or t.size < 3:
        raise ManoeuvreError("t must be a 1-D array of at least 3 times")
    h = t[1] - t[0]
    if not (h > 0 and np.allclose(np.diff(t), h, rtol=1e-9, atol=1e-12)):
        raise ManoeuvreError("t must be uniformly spaced and increasing (one sample per step)")
    return t, float(h)


def _fastest_mode(A) -> float:
    """Largest natural frequency |λ| of ``A`` (rad/s), 1 rad/s if there is none."""
    w = float(np.max(np.abs(np.linalg.eigvals(A))))
    return w if w > 1e-6 else 1.0


def pulse_train(t, start, widths, signs) -> np.ndarray:
    """Consecutive rectangular pulses from ``start``: pulse ``k`` lasts ``widths[k]`` whole
    samples at level ``signs[k]``; zero elsewhere."""
    t, h = _uniform_step(t)
    out = np.zeros(t.size)
    k = int(np.ceil((start - t[0]) / h - 1e-9))
    for w, s in zip(widths, signs):
        out[max(k, 0):max(k + w, 0)] = s
        k += w
    return out


def schroeder_multisine(t, harmonics, period, *, phases="schroeder") -> np.ndarray:
    """``Σ_k cos(2π k t / period + φ_k)`` over the given harmonic numbers, scaled to unit
    peak.  Schroeder phases (Schroeder 1970, for a flat amplitude spectrum) are
    ``φ_j = -π j (j - 1) / M`` for the ``j``-th of the ``M`` harmonics; ``phases="zero"``
    gives the worst case, all cosines in phase at ``t = 0``."""
    k = np.asarray(harmonics, float)
    M = k.size
    j = np.arange(1, M + 1)
    phi = -np.pi * j * (j - 1) / M if phases == "schroeder" else np.zeros(M)
    u = np.cos(2 * np.pi * np.outer(np.asarray(t, float), k) / period + phi).sum(axis=1)
    return u / np.max(np.abs(u))


def crest_factor(u) -> float:
    """``max |u| / rms(u)``."""
    u = np.asarray(u, float)
    return float(np.max(np.abs(u)) / np.sqrt(np.mean(u ** 2)))


def _measured_states(model):
    out = []
    for row in model.C:
        nz = np.flatnonzero(row)
        if nz.size == 1:
            out.append(int(nz[0]))
    return sorted(set(out)) or list(range(model.n_states))


def _step_response_at(model, T):
    """States at time ``T`` after a unit step of each input from rest: ``∫_0^T e^{As} ds B``."""
    return zoh(model.A, model.B, T)[1]


def _resolve_group(model, group, target, env, T, sign_conventions):
    if group is None:
        surfaces = list(model.input_names)
    elif isinstance(group, str):
        surfaces = [group]
    elif isinstance(group, dict):
        surfaces = list(group.get("surfaces", ()))
        target = group.get("target", target)
    else:
        surfaces = list(group)
    if not surfaces:
        raise ManoeuvreError("the surface group is empty")
    idx = [model.input_index(s) for s in surfaces]
    X = _step_response_at(model, T)[:, idx]
    if target is None:
        cand = [k for k in _measured_states(model) if model.state_names[k] in env]
        if not cand:
            raise ManoeuvreError("no measured state has an envelope limit to aim the group at")
        weight = [np.sum(np.abs(X[k])) / env[model.state_names[k]] for k in cand]
        ti = cand[int(np.argmax(weight))]
    else:
        if target not in model.state_names:
            raise ManoeuvreError(f"target {target!r} is not a state of model {model.name!r}")
        ti = model.state_names.index(target)
    signs = {}
    for s, x in zip(surfaces, X[ti]):
        if sign_conventions and s in sign_conventions:
            sg = float(sign_conventions[s])
            if sg not in (-1.0, 1.0):
                raise ManoeuvreError(f"sign_conventions[{s!r}] must be +1 or -1, got {sg!r}")
            signs[s] = sg
        else:
            # B decides: a positive command of this sign pushes the target state positive
            signs[s] = 1.0 if x >= 0 else -1.0
    return surfaces, idx, model.state_names[ti], signs


@dataclass(frozen=True)
class ManoeuvreInfo:
    """What :func:`model_manoeuvre` generated and why it has that size.

    Attributes
    ----------
    kind : str
    surfaces : tuple of str
        The group moved.
    target : str
        The state the group aims at (positive response).
    signs : dict
        Surface -> +1/-1 applied to the unit profile.
    scale : float
        Peak command (inputs' units) of the scaled manoeuvre.
    limiting : str
        What stopped the scale: a state name (it touches its envelope limit), or
        ``"input <name> range"``.
    peaks : dict
        State -> largest ``|x|`` over the manoeuvre (states' units), after scaling.
    envelope : dict
        State -> limit used.
    pulse_samples : tuple of int
        Widths of the pulses in samples (doublet, 3211); empty for a multisine.
    harmonics : dict
        Surface -> harmonic numbers of the multisine (distinct across surfaces).
    period : float
        Multisine base period (s); 0 for pulses.
    """

    kind: str
    surfaces: tuple
    target: str
    signs: dict
    scale: float
    limiting: str
    peaks: dict
    envelope: dict
    pulse_samples: tuple = ()
    harmonics: dict = field(default_factory=dict)
    period: float = 0.0

    def to_dict(self):
        return {"kind": self.kind, "surfaces": list(self.surfaces), "target": self.target,
                "signs": dict(self.signs), "scale": self.scale, "limiting": self.limiting,
                "peaks": dict(self.peaks), "envelope": dict(self.envelope),
                "pulse_samples": list(self.pulse_samples),
                "harmonics": {k: list(v) for k, v in self.harmonics.items()},
                "period": self.period}


def _pulses(kind, h, omega, width):
    if kind == "doublet":
        base = width if width is not None else 2.3 / omega
        w = max(2, int(round(base / h)))
        return (w, w), (1.0, -1.0)
    base = width if width is not None else 1.1 / omega
    w = max(1, int(round(base / h)))
    return (3 * w, 2 * w, w, w), (1.0, -1.0, 1.0, -1.0)


def _harmonics(n_surfaces, period, omega, per_surface=None):
    """Interleaved harmonic numbers covering 0.1 ω … 2 ω: surface ``j`` takes every
    ``n``-th harmonic from the ``j``-th, so no two surfaces share a frequency (Morelli's
    orthogonal multisines), at least ``per_surface`` (default 3) each."""
    f0 = 1.0 / period
    k_lo = max(1, int(np.ceil(0.1 * omega / (2 * np.pi) / f0)))
    k_hi = max(k_lo, int(np.floor(2.0 * omega / (2 * np.pi) / f0)))
    need = (per_surface or 3) * n_surfaces
    ks = list(range(k_lo, max(k_hi, k_lo + need - 1) + 1))
    return [tuple(ks[j::n_surfaces]) for j in range(n_surfaces)]


def _linear_peaks(model, U, h):
    Phi, Gam = zoh(model.A, model.B, h)
    x = np.zeros(model.n_states)
    peak = np.zeros(model.n_states)
    for u in U:
        peak = np.maximum(peak, np.abs(x))
        x = Phi @ x + Gam @ u
    return peak


def _scale(model, U1, h, env):
    """Largest factor keeping every enveloped state (at the samples) and every input's
    declared range; and what limits it."""
    peak = _linear_peaks(model, U1, h)
    best, why = np.inf, ""
    for k, name in enumerate(model.state_names):
        if name in env and peak[k] > 0 and env[name] / peak[k] < best:
            best, why = env[name] / peak[k], name
    for i, s in enumerate(model.inputs):
        p = np.max(np.abs(U1[:, i]))
        lim = min(abs(s.min), abs(s.max))
        if p > 0 and lim / p < best:
            best, why = lim / p, f"input {s.name} range"
    if not np.isfinite(best):
        raise ManoeuvreError("the manoeuvre moves no enveloped state: cannot scale it")
    return best, why, peak * best


def model_manoeuvre(model, kind, t, *, group=None, target=None, envelope=None,
                    sign_conventions=None, start=1.0, width=None):
    """A flight-test input for a group of surfaces, generated from the model and scaled
    to the largest size that keeps the linear states inside the envelope.

    Parameters
    ----------
    model : LinearModel
    kind : {"doublet", "3211", "multisine"}
        ``doublet``: +1 then -1, each ``T`` long (default ``T = 2.3/ω``); ``3211``: pulses
        of 3, 2, 1, 1 units of ``Δt`` with alternating sign (default ``Δt = 1.1/ω``);
        ``multisine``: Schroeder-phased sums of harmonics of ``1/duration``, distinct per
        surface, covering ``0.1 ω`` to ``2 ω``.  ``ω`` is the model's fastest mode
        ``max |λ(A)|``; widths are whole samples.
    t : (N,) array_like
        Uniform sample times (s); the step is ``t[1] - t[0]``.
    group : str, sequence of str or dict, optional
        The surfaces moved together (default: every input); a dict may carry
        ``{"surfaces": [...], "target": "p"}``.
    target : str, optional
        The state the group aims at.  Default: the measured state (a row of ``C`` that
        picks one state) with an envelope limit whose response at ``T`` to unit steps of
        the group, relative to its limit, is largest.
    envelope : dict, optional
        ``{state: limit}`` in the states' units (a model file's ``"envelope"``); states
        not named keep :func:`default_envelope`.
    sign_conventions : dict, optional
        ``{surface: +1 | -1}`` kept as given.  Otherwise each surface's sign is that of its
        target-state response at ``T`` to a unit step (from ``B``, through ``A``), so the
        whole group pushes the target positive.
    start : float
        Start of the pulses (s).
    width : float, optional
        ``T`` (doublet) or ``Δt`` (3211) in seconds.

    Returns
    -------
    U : (N, m_u) ndarray
        Commands in the inputs' units; zero for surfaces outside the group.
    info : ManoeuvreInfo
        Scale, limiting state, peaks, signs, pulse widths or harmonics.

    Notes
    -----
    The envelope is met at the sample times of a simulation of the linear model from
    rest with the exact zero-order hold; one state touches its limit (or a command its
    declared range).
    """
    if kind not in MODEL_MANOEUVRES:
        raise ManoeuvreError(f"unknown model manoeuvre {kind!r}; known: {', '.join(MODEL_MANOEUVRES)}")
    t, h = _uniform_step(t)
    env = resolve_envelope(model, envelope)
    omega = _fastest_mode(model.aircraft_model().A)  # the aircraft's, not its actuators'
    T_aim = width if width is not None else (2.3 if kind == "doublet" else 1.1) / omega
    surfaces, idx, tgt, signs = _resolve_group(model, group, target, env, T_aim, sign_conventions)
    U1 = np.zeros((t.size, model.n_inputs))
    widths, harmonics, period = (), {}, 0.0
    if kind == "multisine":
        period = t.size * h
        for s, i, ks in zip(surfaces, idx, _harmonics(len(idx), period, omega)):
            U1[:, i] = signs[s] * schroeder_multisine(t - t[0], ks, period)
            harmonics[s] = ks
    else:
        widths, levels = _pulses(kind, h, omega, width)
        if start + sum(widths) * h > t[-1] + 1e-9:
            raise ManoeuvreError(f"the {kind} ({sum(widths) * h:g} s from {start:g} s, to "
                                 f"{start + sum(widths) * h:g} s) does not fit in times to "
                                 f"{t[-1]:g} s")
        p = pulse_train(t, start, widths, levels)
        for s, i in zip(surfaces, idx):
            U1[:, i] = signs[s] * p
    scale, why, peaks = _scale(model, U1, h, env)
    info = ManoeuvreInfo(kind, tuple(surfaces), tgt, signs, float(scale), why,
                         dict(zip(model.state_names, map(float, peaks))), env, tuple(widths),
                         harmonics, float(period))
    return scale * U1, info


def pulse_manoeuvre_end(model, name: str, h: float, start: float = 1.0) -> float | None:
    """When the generated pulse manoeuvre ``name`` (``doublet`` or ``3211``, optionally
    ``:group``) of :func:`model_manoeuvre` ends on ``model`` at step ``h`` (s); None for
    any other manoeuvre (a multisine fills the flight)."""
    kind = GENERATED_MANOEUVRES.get(str(name).partition(":")[0])
    if kind not in ("doublet", "3211"):
        return None
    widths, _ = _pulses(kind, h, _fastest_mode(model.aircraft_model().A), None)
    return start + sum(widths) * h


def format_manoeuvre_info(info: ManoeuvreInfo) -> str:
    """One paragraph: what moves, how much, and which state limits it."""
    lines = [f"{info.kind} on {', '.join(f'{s} ({info.signs[s]:+g})' for s in info.surfaces)}"
             f" aimed at {info.target}: peak command {info.scale:.4g}, limited by {info.limiting}"]
    lines.append("  peaks: " + ", ".join(
        f"{k} {v:.4g}" + (f"/{info.envelope[k]:.4g}" if k in info.envelope else "")
        for k, v in info.peaks.items()))
    if info.pulse_samples:
        lines.append(f"  pulse widths (samples): {list(info.pulse_samples)}")
    for s, ks in info.harmonics.items():
        lines.append(f"  {s}: harmonics {list(ks)} of 1/{info.period:g} s")
    return "\n".join(lines)


# ------------------------------------------------------------ a manoeuvre by its name
#
# One place for what a manoeuvre name means, whichever command reads it: a fighter
# profile, a manoeuvre generated from the model (optionally on one group of surfaces), or
# a CSV file.

#: Manoeuvres generated from the model (:func:`model_manoeuvre`), scaled to the model's
#: envelope: ``name`` or ``name:surface+surface`` for one group.
GENERATED_MANOEUVRES = {"doublet": "doublet", "3211": "3211", "schroeder": "multisine"}


def manoeuvre_problem(name, input_names) -> str | None:
    """Why the manoeuvre ``name`` cannot drive a model with these inputs (None if it
    can): a fighter manoeuvre needs the fighter's surfaces, a generated one's group
    must name inputs; any other name is unknown (CSV files are not checked here)."""
    if not isinstance(name, str):
        return f"a manoeuvre is a name, got {name!r}"
    kind, _, group = name.partition(":")
    if name in MANOEUVRES:
        try:
            manoeuvre(name, np.zeros(1), input_names)
        except ManoeuvreError as exc:
            return str(exc)
        return None
    if kind in GENERATED_MANOEUVRES:
        missing = [s for s in group.split("+") if s not in input_names] if group else []
        return (f"its group names {missing}, which are not inputs of the model "
                f"({', '.join(input_names)})" if missing else None)
    return (f"unknown manoeuvre {name!r}; known: {', '.join(MANOEUVRES)} (the fighter's) and "
            f"{', '.join(GENERATED_MANOEUVRES)}[:surface+surface] (generated from the model)")


def default_manoeuvres(input_names) -> tuple:
    """The manoeuvres a model is calibrated and searched with: the fighter's named ones
    when the model has the fighter's surfaces (every one fits), else the generated ones,
    scaled to the model's envelope (the fighter's amplitudes mean nothing elsewhere)."""
    if all(manoeuvre_problem(m, input_names) is None for m in MANOEUVRES):
        return tuple(MANOEUVRES)
    return ("schroeder", "doublet", "3211")


def manoeuvre_commands(model, name: str, t, amplitude: float = 1.0) -> tuple[np.ndarray, str]:
    """The commands ``(N, m_u)`` of the manoeuvre ``name`` at the times ``t`` on ``model``,
    and a note of where they come from.

    ``name`` is a fighter manoeuvre of :data:`MANOEUVRES`, a generated one of
    :data:`GENERATED_MANOEUVRES` (``name`` or ``name:surface+surface``; amplitude 1 = the
    largest that keeps the linear states inside the model's envelope), or a CSV file
    (:func:`load_manoeuvre_csv`); every one is scaled by ``amplitude``.
    """
    kind, _, group = name.partition(":")
    if name in MANOEUVRES:
        U = manoeuvre(name, t, model.input_names, amplitude, [s.unit for s in model.inputs])
        return U, f"{name} x{amplitude:g}"
    if kind in GENERATED_MANOEUVRES:
        U, info = model_manoeuvre(model, GENERATED_MANOEUVRES[kind], t,
                                  group=group.split("+") if group else None,
                                  envelope=model.envelope or None)
        return (amplitude * U, f"{name} generated from the model, scaled x{info.scale:.3g} to "
                f"the envelope, x{amplitude:g}")
    if not Path(name).is_file():
        raise ManoeuvreError(f"unknown manoeuvre {name!r}: neither a name ("
                             f"{', '.join([*MANOEUVRES, *GENERATED_MANOEUVRES])}, the generated "
                             "ones optionally as name:surface+surface) nor a CSV file")
    return amplitude * load_manoeuvre_csv(name, t, model.input_names), f"{name} (CSV) x{amplitude:g}"
