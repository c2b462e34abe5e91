"""What the kernel does to the samples before the filters: the declared measurement
latency (:class:`DelayLine`) and the modelled actuators (:class:`ActuatorLine`).

Declared measurement latency is handled exactly by alignment.

Output ``j`` arrives ``d_j`` steps late: the sample taken at ``t_k`` is ``y_j(t_k - d_j h)``.
With ``D = max_j d_j``, the kernel evaluates the instant ``t_k - D h``: it pairs the
commands held then, ``u_(k-D)``, with ``y_j(t_(k-D))``, which arrived ``D - d_j`` steps
ago.  Every pairing is then exact, and the decisions come ``D`` steps late.  Before
``t = 0`` the aircraft is at rest (``u = 0``, ``y = 0``), the same assumption as the
filters' zero initial state.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ..model import zoh

__all__ = ["DelayLine", "ActuatorLine"]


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


class ActuatorLine:
    """The modelled surface positions of a model whose inputs are commands.

    The filter bank is designed on the airframe (inputs: positions); the actuators run
    open loop on the commands beside it, exactly under the zero-order hold:
    ``x_a' = Φ_a x_a + Γ_a u``, ``δ = C_a x_a + D_a u``.  Over a step the airframe sees
    the continuous position, not its sample ``δ_k``: its exact input term is the
    augmented model's ``Φ_xa x_a + Γ_x u``, not ``Γ δ_k``.  :meth:`correction` is the
    difference, which every filter's prediction adds, so a fault-free residual is exact
    (round-off without noise).  The estimator's reference signal and the input measure
    use ``δ_k``, the modelled position; a damage's effect then leaves the detection
    space by ``O(h δ̇)`` only.  The diagnosis runs on the augmented model and is exact.

    Parameters
    ----------
    model : LinearModel
        ``model.inputs_are == "commands"``.
    h : float
    """

    def __init__(self, model, h: float):
        blocks = []
        for act in model.actuators or (None,) * model.n_inputs:
            if act is None:
                blocks.append((np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)),
                               np.ones((1, 1))))
            else:
                blocks.append(act.realisation())
        A = scipy.linalg.block_diag(*[b[0] for b in blocks]) if blocks else np.zeros((0, 0))
        nu = len(blocks)
        B = np.zeros((A.shape[0], nu))
        C = np.zeros((nu, A.shape[0]))
        D = np.zeros((nu, nu))
        k = 0
        for i, (_, b, c, d) in enumerate(blocks):
            n = b.shape[0]
            B[k:k + n, i] = b[:, 0]
            C[i, k:k + n] = c[0]
            D[i, i] = d[0, 0]
            k += n
        self.Phi, self.Gam = zoh(A, B, h)
        self.C, self.D = C, D
        self.n = A.shape[0]
        # the airframe rows of the augmented model's exact step, less what Γ δ_k gives
        n = model.aircraft_model().n_states
        Phi_aug, Gam_aug = zoh(model.A, model.B, h)
        Gam0 = zoh(model.aircraft_model().A, model.aircraft_model().B, h)[1]
        self.Ex = Phi_aug[:n, n:] - Gam0 @ C
        self.Eu = Gam_aug[:n] - Gam0 @ D

    def positions(self, xa, U):
        """``(δ, x_a')``: the positions held over the step and the next actuator state."""
        return xa @ self.C.T + U @ self.D.T, xa @ self.Phi.T + U @ self.Gam.T

    def correction(self, xa, U):
        """``(B, n)``: what the airframe's exact input term over the step adds to
        ``Γ δ_k``: ``(Φ_xa - Γ C_a) x_a + (Γ_x - Γ D_a) u``."""
        return xa @ self.Ex.T + U @ self.Eu.T
