"""Declared measurement latency, handled exactly by alignment.

Output ``j`` arrives ``d_j`` steps late: the sample taken at ``t_k`` is ``y_j(t_k - d_j h)``.
With ``D = max_j d_j``, the kernel evaluates the instant ``t_k - D h``: it pairs the
commands held then, ``u_(k-D)``, with ``y_j(t_(k-D))``, which arrived ``D - d_j`` steps
ago.  Every pairing is then exact, and the decisions come ``D`` steps late.  Before
``t = 0`` the aircraft is at rest (``u = 0``, ``y = 0``), the same assumption as the
filters' zero initial state.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DelayLine"]


class DelayLine:
    """The alignment of one kernel: which sample of ``[u, y]`` each column takes.

    Parameters
    ----------
    delays : sequence of int
        Latency of every output in steps (>= 0).
    n_inputs : int

    Attributes
    ----------
    length : int
        ``D + 1``: samples held per flight (the newest included).
    lag : ndarray of int, (m_u + m_y,)
        How many steps back each column of the aligned ``[u, y]`` is read: ``D`` for the
        inputs, ``D - d_j`` for output ``j``.
    """

    def __init__(self, delays, n_inputs: int):
        d = np.asarray(delays, int)
        D = int(d.max()) if d.size else 0
        self.D = D
        self.length = D + 1
        self.lag = np.concatenate([np.full(n_inputs, D), D - d]).astype(int)
        self.active = D > 0

    def zeros(self, batch: int, width: int) -> np.ndarray:
        return np.zeros((batch, self.length, width))

    def push(self, line: np.ndarray, x: np.ndarray):
        """``(aligned x, new line)`` after the newest samples ``x`` (B, width); the line
        holds the newest sample at index 0 (a new array: the old one is kept)."""
        new = np.concatenate([x[:, None], line[:, :-1]], axis=1)
        cols = np.arange(x.shape[1])
        return new[:, self.lag, cols], new
