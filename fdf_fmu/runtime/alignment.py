"""Is ``y`` one step off ``u``?  A check of the pairing a co-simulation master delivers.

The filter needs, at ``doStep(t_k, h)``, the command held over ``[t_k, t_k + h)`` with the
measurement at ``t_k``.  A master that steps the plant before the filter hands over
``y(t_k+1)`` with ``u_k`` instead (``y`` one step early); one that delays the measurements
hands over ``y(t_k-1)`` (one step late).  Either is model mismatch, not damage, and shows
as a false alarm.

Three observers of the sampled plant run side by side on the pairings ``(u_k, y_k)``,
``(u_k, y_{k-1})`` (what the truth is if ``y`` comes one step early) and
``(u_{k-1}, y_k)`` (one step late), with the gain of the bank's first filter.  Each
whitened residual feeds a moving mean square with the filter's window.  When the aligned
pairing's residual is well above the noise and a shifted pairing explains the data far
better (its mean square at least :data:`RATIO` times smaller) for :data:`HOLD` seconds,
:meth:`AlignmentMonitor.step` reports the skew.  A real fault does not: it is in the data
whatever the pairing, and a shifted pairing adds its own error on top.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["AlignmentMonitor", "RATIO", "FLOOR", "HOLD", "SKEW_TEXT"]

#: How much better (in mean square) a shifted pairing must explain the residual.
RATIO = 3.0
#: The aligned whitened mean square must exceed this many times m_y (the whitened noise
#: gives about 1.2 m_y through the observer) before a skew can be told from noise.
FLOOR = 3.0
#: How long (s) the shifted pairing must stay better before the skew is reported.
HOLD = 0.2

#: What a skew means, by its sign (+1: y one step early, -1: one step late).
SKEW_TEXT = {
    1: "the measurements arrive one step early: the residual fits y(t_k+1) paired with "
       "u_k far better than y(t_k) (a master that steps the plant before the filter); "
       "feed y(t_k) with the u held over [t_k, t_k + h)",
    -1: "the measurements arrive one step late: the residual fits y(t_k-1) paired with u_k "
        "far better than y(t_k) (an undeclared latency of one step); align u and y",
}


class AlignmentMonitor:
    """Shadow observers of the three pairings, for one flight.

    The three observer states, the previous sample and the input-term corrections are one
    vector ``s = [z_aligned, z_early, z_late, u_prev, y_prev, c_prev, c]``; a step is one
    product ``[s'; r] = K(h) [s; u; y]`` (``K`` cached per step size), ``r`` the three
    residuals.  ``c`` is what the airframe's exact input term over the step adds to
    ``Γ u`` when the inputs are modelled positions of actuators (the bank's
    :meth:`~fdf_fmu.runtime.latency.ActuatorLine.correction`; 0 otherwise): the pairings
    on ``u_k`` take this step's, the late one on ``u_(k-1)`` the previous step's.

    Parameters
    ----------
    C, D : ndarray
        Output matrices of the model.
    whiten : ndarray, (m_y,)
        ``1 / noise std`` per output.
    window_time : float
        Time constant of the moving mean squares (the filter's ``window_time``).
    """

    def __init__(self, C, D, whiten, window_time: float):
        self.C, self.D = np.asarray(C, float), np.asarray(D, float)
        self.whiten = np.asarray(whiten, float)
        self.window_time = float(window_time)
        n, (my, mu) = self.C.shape[1], self.D.shape
        self.n, self.mu, self.my = n, mu, my
        self.s = np.zeros(5 * n + mu + my)
        self.E = np.zeros(3)
        self.held = 0.0  # how long the current candidate has held
        self.candidate = 0
        self.skew = 0  # reported: 0, +1 early, -1 late
        self._K: dict = {}
        self._w2 = np.tile(self.whiten ** 2, 3)

    def _product(self, h, matrices):
        """``K(h)`` and the window factor for step ``h`` (``matrices(h)`` gives
        ``Φ, Γ, L``; called only when ``h`` is new)."""
        K = self._K.get(h)
        if K is not None:
            return K
        Phi, Gam, L = matrices(h)
        n, mu, my, C, D = self.n, self.mu, self.my, self.C, self.D
        S = 5 * n + mu + my
        z = [slice(k * n, (k + 1) * n) for k in range(3)]
        up, yp = slice(3 * n, 3 * n + mu), slice(3 * n + mu, 3 * n + mu + my)
        cp, cn = slice(S - 2 * n, S - n), slice(S - n, S)
        xu, xy = slice(S, S + mu), slice(S + mu, S + mu + my)
        R = np.zeros((3 * my, S + mu + my))  # the residuals of the three pairings
        for k, (us, ys) in enumerate(((xu, xy), (xu, yp), (up, xy))):
            rows = slice(k * my, (k + 1) * my)
            R[rows, z[k]] = -C
            R[rows, us] = -D
            R[rows, ys] += np.eye(my)
        M = np.zeros((S, S + mu + my))  # the new state
        for k, (us, cs) in enumerate(((xu, cn), (xu, cn), (up, cp))):
            M[z[k], z[k]] = Phi
            M[z[k], us] += Gam
            M[z[k], cs] += np.eye(n)
            M[z[k]] += L @ R[k * my:(k + 1) * my]
        M[up, xu] = np.eye(mu)
        M[yp, xy] = np.eye(my)
        M[cp, cn] = np.eye(n)
        K = (np.vstack((M, R)), math.exp(-h / self.window_time), S)
        if len(self._K) < 8:
            self._K[h] = K
        return K

    def step(self, u, y, h: float, matrices, correction=None) -> int:
        """One used sample (``u`` held over the step, ``y`` at its start); ``matrices(h)``
        gives the sampled model ``Φ, Γ`` and an observer gain ``L`` for ``h``
        (:meth:`fdf_fmu.runtime.DetectorKernel.observer_matrices`); ``correction``: this
        step's input-term correction (None: 0).  The skew now."""
        K, beta, S = self._product(h, matrices)
        self.s[S - self.n:] = 0.0 if correction is None else correction
        v = K @ np.concatenate((self.s, u, y))
        self.s = v[:S]
        r2 = (v[S:] ** 2 * self._w2).reshape(3, -1).sum(axis=1)
        self.E = beta * self.E + (1.0 - beta) * r2
        e_aligned, e_early, e_late = self.E.tolist()
        cand = 0
        if e_aligned > FLOOR * self.my:
            if e_early * RATIO < e_aligned:
                cand = 1
            elif e_late * RATIO < e_aligned:
                cand = -1
        self.held = self.held + h if cand and cand == self.candidate else (h if cand else 0.0)
        self.candidate = cand
        self.skew = cand if self.held >= HOLD - 1e-9 * h else 0
        return self.skew

    def get_state(self) -> dict:
        """The monitor's state as JSON-ready lists (exact: floats round-trip in JSON)."""
        return {"s": self.s.tolist(), "E": self.E.tolist(), "held": self.held,
                "candidate": self.candidate, "skew": self.skew}

    def set_state(self, state: dict) -> None:
        """Restore :meth:`get_state`; ``ValueError`` naming the field if it does not fit."""
        def arr(key, shape):
            a = np.asarray(state[key], float)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(f"alignment state {key!r} must be {shape} finite numbers")
            return a
        s, E = arr("s", self.s.shape), arr("E", self.E.shape)
        held, cand, skew = state["held"], state["candidate"], state["skew"]
        if not (isinstance(held, (int, float)) and math.isfinite(held) and held >= 0) or \
                cand not in (-1, 0, 1) or skew not in (-1, 0, 1) or np.any(E < 0):
            raise ValueError("alignment state out of range")
        self.s, self.E = s, E
        self.held, self.candidate, self.skew = float(held), int(cand), int(skew)
