"""Does each recorded output have the scale the model gives it?  A check of a recording's
units, beside the diagnosis.

A signal in the wrong unit (a rate in rad/s for a model in deg/s) is a model error the
diagnosis sees as damage of the surfaces that move it, or as model mismatch; neither says
"units".  The model's own response to the recorded inputs does: simulated open loop from
the trim (exact zero-order hold), each output's least-squares scale against the recording,
with a constant for the sensor bias and the initial condition's drift left aside.  A
damaged surface shrinks the response by its share of the output, a fraction; a unit error
scales the whole output by a large factor and the shape still fits.
"""

from __future__ import annotations

import numpy as np

from ..model import zoh

#: A scale beyond this factor either way, with the fit below, is reported.
FACTOR = 5.0
#: The scaled response must explain this share of the output's variance.
MIN_FIT = 0.8
#: Common unit slips, to name the likely one.
KNOWN_FACTORS = {180.0 / np.pi: "deg against rad", 1000.0: "milli", 60.0: "per minute"}


def output_scale_findings(model, U, Y, used, h: float) -> list[dict]:
    """Outputs whose recording is the model's response scaled by more than
    :data:`FACTOR` either way, or by a negative factor (a reversed sign), the scaled
    response explaining at least :data:`MIN_FIT` of their variance.

    Parameters
    ----------
    model : LinearModel
        The detector's model (with its actuators when the inputs are commands).
    U, Y : (N, m_u), (N, m_y) arrays
        The recording's inputs and outputs (deviations from trim).
    used : (N,) bool
        The samples the kernel used; the others are left out of the fit (their inputs
        held at the last used value).
    h : float
        The recording's step.

    Returns
    -------
    list of dict
        ``output``, ``unit``, ``scale`` (recorded over modelled), ``fit`` (R² of the
        scaled response) and ``message``; empty for a model with a mode that grows
        (its open-loop response from a wrong initial state says nothing of scale).
    """
    lam = np.linalg.eigvals(model.A)
    if np.max(lam.real) > 1e-9 * max(1.0, float(np.max(np.abs(lam)))):
        return []
    predicted = _open_loop_response(model, U, used, h)
    findings = []
    for k, sig in enumerate(model.outputs):
        ok = used & np.isfinite(Y[:, k])
        if np.count_nonzero(ok) < 10:
            continue
        scale, fit = _scale_fit(predicted[ok, k], Y[ok, k])
        if not (fit >= MIN_FIT and (scale > FACTOR or scale < 1.0 / FACTOR)):
            continue
        findings.append({"output": sig.name, "unit": sig.unit, "scale": scale, "fit": fit,
                         "message": _message(sig, scale, fit)})
    return findings


def _open_loop_response(model, U, used, h):
    """The model's outputs from the trim for inputs ``U`` (refused samples' inputs held)."""
    Phi, Gam = zoh(model.A, model.B, h)
    U = np.array(U, float)
    last = np.zeros(U.shape[1])
    x = np.zeros(model.n_states)
    out = np.empty((len(U), model.n_outputs))
    for i in range(len(U)):
        if used[i] and np.all(np.isfinite(U[i])):
            last = U[i]
        out[i] = model.C @ x + model.D @ last
        x = Phi @ x + Gam @ last
    return out


def _scale_fit(p, y):
    """Least-squares ``y ≈ s p + c``: ``(s, R²)``; (1, 0) when ``p`` does not vary."""
    p, y = p - p.mean(), y - y.mean()
    pp = float(p @ p)
    if not pp > 1e-30 * max(float(y @ y), 1e-300):
        return 1.0, 0.0
    s = float(p @ y) / pp
    yy = float(y @ y)
    return s, (1.0 - float(((y - s * p) ** 2).sum()) / yy) if yy > 0 else 0.0


def _message(sig, scale, fit):
    """What a finding says: the factor (named when it is a common slip), and the sign
    when the recording is the negative of the response (a reversed sensor)."""
    size = abs(scale)
    big = max(size, 1.0 / size)
    name = next((what for f, what in KNOWN_FACTORS.items() if abs(big / f - 1.0) < 0.2), None)
    if 1.0 / FACTOR <= size <= FACTOR:  # only the sign is off
        how, ask = "the negative of", f"is its sign the model's (unit {sig.unit})?"
    else:
        how = f"{big:.3g} times {'larger' if size > 1 else 'smaller'} than"
        ask = f"is it in the model's unit ({sig.unit})?"
        if scale < 0:
            how, ask = f"{how}, and of the opposite sign to,", \
                f"is it in the model's unit ({sig.unit}), and its sign the model's?"
    return (f"output {sig.name!r} is {how} the model's response to the recorded inputs "
            f"(the scaled response explains {fit:.0%} of it): {ask}"
            + (f" The factor is that of {name}." if name else ""))
