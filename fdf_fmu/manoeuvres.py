"""Surface-command profiles (manoeuvres), amplitude-scalable, or read from CSV.

All angles are radians.  The fighter's named profiles act on its surfaces by role
(tails symmetric = pitch, ailerons antisymmetric = roll, rudder = yaw); ``gentle``,
``hard`` and ``multisine`` work for any model (one sine family per input).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from .errors import ManoeuvreError

__all__ = ["MANOEUVRES", "manoeuvre", "load_manoeuvre_csv", "ManoeuvreError"]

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
                             f"{missing} (use 'gentle', 'hard', 'multisine' or a CSV)")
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


def load_manoeuvre_csv(path, t, input_names) -> np.ndarray:
    """Surface commands from a CSV with a ``time`` column and one column per input name
    (radians), linearly interpolated onto ``t`` (held at the ends)."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ManoeuvreError(f"{p}: cannot read manoeuvre CSV: {exc}") from None
    if not rows:
        raise ManoeuvreError(f"{p}: manoeuvre CSV has no data rows")
    cols = set(rows[0])
    missing = [c for c in ["time", *input_names] if c not in cols]
    if missing:
        raise ManoeuvreError(f"{p}: manoeuvre CSV lacks column(s) {missing}; it needs 'time' and "
                             f"{list(input_names)}")
    try:
        data = {c: np.array([float(r[c]) for r in rows]) for c in ["time", *input_names]}
    except ValueError as exc:
        raise ManoeuvreError(f"{p}: non-numeric value in manoeuvre CSV: {exc}") from None
    tt = data["time"]
    if np.any(np.diff(tt) <= 0) or not np.all(np.isfinite(tt)):
        raise ManoeuvreError(f"{p}: the 'time' column must be finite and strictly increasing")
    for c in input_names:
        if not np.all(np.isfinite(data[c])):
            raise ManoeuvreError(f"{p}: column {c!r} has a non-finite value")
    return np.column_stack([np.interp(t, tt, data[c]) for c in input_names])
