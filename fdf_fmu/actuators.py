"""Surface actuators: the transfer function from a surface command to its position.

A model file's key ``"actuators"`` maps an input name, or ``"default"``, to one of

* ``{"time_constant": τ}``: first order, ``1 / (τ s + 1)``;
* ``{"natural_frequency": ω, "damping": ζ}``: second order, ``ω² / (s² + 2 ζ ω s + ω²)``;
* ``{"num": [...], "den": [...]}``: a proper transfer function, coefficients in
  decreasing powers of ``s``.

Each is read into a frozen :class:`Actuator` holding the normalised transfer function
(``den[0] = 1``, no leading zeros) and the form it was given in, so that a model written
back (``LinearModel.to_dict``) reads the same.  An actuator must be proper, stable (every
pole in the open left half-plane) and finite; anything else is refused, naming the
input, the key and the value.  :meth:`Actuator.realisation` gives the observable
canonical state space whose first state is the surface position (for a strictly proper
actuator), which :mod:`fdf_fmu.model` stacks under the airframe.

This module sits below :mod:`fdf_fmu.model` in the layers and imports only numpy.
"""

from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass

import numpy as np

from .errors import ModelError

__all__ = ["Actuator", "actuator_from_spec", "ACTUATOR_FORMS", "ActuatorWarning"]

#: The keys of each accepted form of an actuator entry.
ACTUATOR_FORMS = {"first_order": ("time_constant",),
                  "second_order": ("natural_frequency", "damping"),
                  "transfer_function": ("num", "den")}


@dataclass(frozen=True)
class Actuator:
    """One surface actuator, ``position(s) = G(s) command(s)``.

    Attributes
    ----------
    num, den : tuple of float
        ``G(s) = num(s) / den(s)``, decreasing powers of ``s``; ``den[0] == 1`` and
        ``len(num) <= len(den)`` (proper).
    given : dict
        The entry as the model file gave it (e.g. ``{"time_constant": 0.05}``), written
        back by ``LinearModel.to_dict``.
    """

    num: tuple
    den: tuple
    given: dict

    @property
    def order(self) -> int:
        """Number of actuator states (degree of ``den``)."""
        return len(self.den) - 1

    @property
    def dc_gain(self) -> float:
        """``G(0)``: position per unit of a constant command."""
        return self.num[-1] / self.den[-1]

    def realisation(self):
        """``(A_a, b_a, c_a, d_a)`` of the observable canonical form.

        ``x_1`` is the position minus ``d_a`` times the command, so for a strictly
        proper actuator the first state is the surface position (in the input's unit).
        """
        n = self.order
        a = np.asarray(self.den[1:], float)
        b = np.zeros(n + 1)
        b[n + 1 - len(self.num):] = self.num
        A = np.zeros((n, n))
        A[:, 0] = -a
        A[:n - 1, 1:] = np.eye(n - 1)
        d = b[0]
        B = (b[1:] - a * d).reshape(n, 1)
        C = np.zeros((1, n))
        C[0, 0] = 1.0
        return A, B, C, np.array([[d]])

    def time_scaled(self, scale: float) -> "Actuator":
        """The actuator ``scale`` times slower: ``G(scale · s)`` (time constants times
        ``scale``, natural frequencies divided by it)."""
        if not (math.isfinite(scale) and scale > 0):
            raise ModelError(f"an actuator time scale must be a positive finite number, "
                             f"got {scale!r}")
        n = self.order
        den = [c * scale ** (n - k) for k, c in enumerate(self.den)]
        m = len(self.num) - 1
        num = [c * scale ** (m - k) for k, c in enumerate(self.num)]
        return Actuator(tuple(v / den[0] for v in num), tuple(v / den[0] for v in den),
                        {"num": [v / den[0] for v in num], "den": [v / den[0] for v in den]})


#: Pole magnitudes an actuator may have (rad/s): time scales from 1 µs to 10^4 s.
MIN_ACTUATOR_POLE, MAX_ACTUATOR_POLE = 1e-4, 1e6


def _positive(entry: dict, key: str, where: str) -> float:
    v = entry[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ModelError(f"{where}: {key!r} must be a positive finite number, got {v!r}")
    return float(v)


def _coefficients(entry: dict, key: str, where: str) -> list[float]:
    v = entry[key]
    if not isinstance(v, list) or not v:
        raise ModelError(f"{where}: {key!r} must be a non-empty list of numbers, got {v!r:.100}")
    for k, c in enumerate(v):
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
            raise ModelError(f"{where}: {key}[{k}] = {c!r:.60} is not a finite number")
    out = [float(c) for c in v]
    while out and out[0] == 0.0:  # leading zeros do not change the polynomial
        out.pop(0)
    if not out:
        raise ModelError(f"{where}: {key!r} = {v!r} is the zero polynomial")
    return out


def _form(entry, where: str) -> str:
    if not isinstance(entry, dict):
        raise ModelError(f"{where}: an actuator must be an object such as "
                         f"{{\"time_constant\": 0.05}}, got {entry!r:.100}")
    keys = set(entry)
    for form, names in ACTUATOR_FORMS.items():
        if keys == set(names):
            return form
    forms = "; ".join("{" + ", ".join(repr(k) for k in v) + "}" for v in ACTUATOR_FORMS.values())
    raise ModelError(f"{where}: keys {sorted(keys)} are not an actuator; give one of {forms}")


def actuator_from_spec(entry, where: str) -> Actuator:
    """Read one entry of the ``"actuators"`` key.

    Parameters
    ----------
    entry : dict
        ``{"time_constant": τ}``, ``{"natural_frequency": ω, "damping": ζ}`` or
        ``{"num": [...], "den": [...]}``.
    where : str
        Names the file and the input in messages.

    Returns
    -------
    Actuator

    Raises
    ------
    ModelError
        Unknown or missing keys, a non-finite or non-positive parameter, a negative
        damping, an improper or unstable transfer function; the message names the key
        and the value.
    """
    form = _form(entry, where)
    if form == "first_order":
        tau = _positive(entry, "time_constant", where)
        num, den = [1.0 / tau], [1.0, 1.0 / tau]
    elif form == "second_order":
        w = _positive(entry, "natural_frequency", where)
        z = entry["damping"]
        if isinstance(z, bool) or not isinstance(z, (int, float)) or not math.isfinite(z) \
                or z <= 0:
            raise ModelError(f"{where}: 'damping' must be a positive finite number (a "
                             f"stable actuator), got {z!r}")
        num, den = [w * w], [1.0, 2.0 * float(z) * w, w * w]
    else:
        num, den = _coefficients(entry, "num", where), _coefficients(entry, "den", where)
        if len(num) > len(den):
            raise ModelError(f"{where}: the actuator num {entry['num']} / den {entry['den']} "
                             f"is improper (degree {len(num) - 1} over {len(den) - 1}): a "
                             "physical actuator has no more zeros than poles")
        if len(den) < 2:
            raise ModelError(f"{where}: the actuator den {entry['den']} has no pole; a static "
                             "gain is not an actuator (give the inputs as positions instead)")
        num = [c / den[0] for c in num]
        den = [c / den[0] for c in den]
    if not all(math.isfinite(c) for c in (*num, *den)):  # tau 1e-310, omega 1e200, den[0] 1e-300
        raise ModelError(f"{where}: the actuator {dict(entry)} overflows: its normalised "
                         f"coefficients are num {num}, den {den}")
    poles = np.roots(den)
    unstable = [p for p in poles if not p.real < 0]
    if unstable:
        raise ModelError(f"{where}: the actuator {dict(entry)} is not stable: pole(s) "
                         f"{', '.join(f'{complex(p):.6g}' for p in unstable)} not in the open "
                         "left half-plane")
    odd = [p for p in poles if not MIN_ACTUATOR_POLE <= abs(p) <= MAX_ACTUATOR_POLE]
    if odd:
        raise ModelError(f"{where}: the actuator {dict(entry)} has pole(s) "
                         f"{', '.join(f'{complex(p):.6g}' for p in odd)} outside "
                         f"{MIN_ACTUATOR_POLE:g}-{MAX_ACTUATOR_POLE:g} rad/s in magnitude "
                         "(MIN_ACTUATOR_POLE, MAX_ACTUATOR_POLE): no servo is that slow or "
                         "that fast, and sampling it loses every digit")
    act = Actuator(tuple(num), tuple(den), copy.deepcopy(dict(entry)))
    if not math.isclose(act.dc_gain, 1.0, rel_tol=1e-9):
        warnings.warn(ActuatorWarning(
            f"{where}: the actuator {dict(entry)} has a steady-state gain of "
            f"{act.dc_gain:.6g}: a constant command ends at {act.dc_gain:.6g} times its value "
            "(a servo ends at the commanded position, gain 1; a gearing belongs in B)"),
            stacklevel=2)
    return act


class ActuatorWarning(UserWarning):
    """An actuator whose steady-state gain is not 1 (legitimate, but rarely meant)."""
