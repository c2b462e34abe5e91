"""The detector spec (the design as data) and its sampled-data form for one step size.

:func:`build_spec` writes the JSON-ready spec that the FMU ships and
:meth:`~fdf_fmu.runtime.DetectorKernel.from_spec` reads back; :func:`read_spec` checks
its envelope.  :class:`Discretisation` turns a spec's gains for a step size ``h`` into the
matrices one kernel step multiplies by (every filter of the bank at once).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..analysis import detection_order
from ..bank import FilterBank, design_bank
from ..errors import KernelInputError
from ..model import LinearModel, zoh
from .settings import DetectorSettings

__all__ = ["SPEC_FORMAT", "SPEC_VERSION", "build_spec", "read_spec", "Discretisation",
           "ProductLayout"]

SPEC_FORMAT = "fdf-fmu detector spec"
SPEC_VERSION = 1


def build_spec(model: LinearModel, bank: FilterBank, settings: DetectorSettings, h: float) -> dict:
    """The JSON-ready detector spec: model, bank, settings and the sampled-data design
    for step ``h`` (gains as data).

    :meth:`~fdf_fmu.runtime.DetectorKernel.from_spec` reads it back; a JSON round trip
    keeps every float exactly.
    """
    # the bank is designed on the airframe (inputs: positions); actuators run open loop
    designs = design_bank(model.aircraft_model(), bank, h=h)
    filters = []
    for spec, d in zip(bank.filters, designs):
        filters.append({
            "name": spec.name,
            "faults": list(spec.faults),
            "detection_orders": list(d.detection_orders),
            "Phi": d.A.tolist(),
            "L": d.L.tolist(),
            "closed_loop_eigenvalues": [[z.real, z.imag] for z in d.closed_loop_eigenvalues],
            "condition_number": d.condition_number,
        })
    settings.validate(len(bank.surfaces), model.n_outputs, len(bank.filters))
    return {"format": SPEC_FORMAT, "version": SPEC_VERSION, "step_size": float(h),
            "model": model.to_dict(), "bank": bank.to_dict(), "settings": settings.to_dict(),
            "discretisation": {"h": float(h), "filters": filters}}


def read_spec(spec) -> tuple[float, list[np.ndarray], list[np.ndarray]]:
    """Check a spec's format and version; return its design step ``h`` and the sampled
    gains ``Phi`` and ``L`` of every filter.

    Raises
    ------
    KernelInputError
        Not a spec, another version, or a malformed discretisation.
    """
    if not isinstance(spec, dict) or spec.get("format") != SPEC_FORMAT:
        raise KernelInputError(f"not a detector spec (expected format {SPEC_FORMAT!r})")
    if spec.get("version") != SPEC_VERSION:
        raise KernelInputError(f"detector spec version {spec.get('version')!r} is not "
                               f"supported (this kernel reads version {SPEC_VERSION})")
    try:
        disc = spec["discretisation"]
        h = float(disc["h"])
        Phis = [np.array(f["Phi"], float) for f in disc["filters"]]
        Ls = [np.array(f["L"], float) for f in disc["filters"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise KernelInputError(f"detector spec: malformed discretisation ({exc})") from None
    return h, Phis, Ls


@dataclass(frozen=True)
class ProductLayout:
    """Column blocks of the step's product ``[z', r, a, p, u, y] = [z, u, y] @ MTx``.

    Attributes
    ----------
    z : slice
        Propagated filter states, all filters stacked.
    r : slice
        Residuals ``y - C z - D u`` of all filters stacked.
    a : slice
        Oblique coordinate of each surface along its own output direction.
    p : slice
        ``d̂_i^T r`` of each surface (its filter's residual along its direction).
    tail : slice
        ``[r, a, p, u, y]``: what the moving mean squares square.
    """

    z: slice
    r: slice
    a: slice
    p: slice
    tail: slice


def _fault_geometry(Phi, C, f):
    """Detection order ``v`` (the design's rule, :func:`~fdf_fmu.analysis.detection_order`),
    detection space ``T = [f, Φ f, ..., Φ^(v-1) f]`` and output direction ``C Φ^(v-1) f``
    of a sampled fault direction ``f``: what :func:`~fdf_fmu.analysis.analyse_faults`
    builds, without the invariant zeros it also computes, which the kernel does not need
    and which cost most of a re-discretisation."""
    v = detection_order(Phi, C, f)
    T = np.empty((Phi.shape[0], v))
    g = f.copy()
    for k in range(v):
        T[:, k] = g
        g = Phi @ g
    return v, T, C @ T[:, -1]


class Discretisation:
    """Everything the kernel needs for one step size, precomputed.

    The linear part of a step for all filters at once is one matrix product
    ``[z', r, a, p, u, y] = [z, u, y] @ MTx`` (blocks: :class:`ProductLayout`).

    Parameters
    ----------
    model : LinearModel
    bank : FilterBank
    h : float
        Step size.
    Phis, Ls : list of ndarray
        Sampled state matrix and gain of every filter for ``h``.
    """

    def __init__(self, model: LinearModel, bank: FilterBank, h: float, Phis, Ls):
        n, mu, my = model.n_states, model.n_inputs, model.n_outputs
        nf, q = len(bank.filters), len(bank.surfaces)
        self.h = h
        self.n, self.mu, self.my, self.nf, self.q = n, mu, my, nf, q
        self.R = nf * my
        self.C = model.C
        self.input_index = np.array([model.input_index(s) for s in bank.surfaces])
        self.surface_filter = np.zeros(q, dtype=int)  # filter of each surface
        self.G = np.zeros((q, n, n))  # closed loop Phi - L C of each surface's filter
        self.gamma = np.zeros((q, n))  # sampled fault direction of each surface
        self.directions = np.zeros((q, my))  # unit output direction of every surface
        Phi0, Gam = zoh(model.A, model.B, h)
        # the open-loop step of every filter (a step whose measurement is not used)
        self.Phi, self.Gam = Phi0, Gam
        self.Ls = [np.asarray(L, float) for L in Ls]  # the gains, for a nearby step
        self.design_h = h  # the step the gains were designed for (the kernel may reuse them)
        Nz = nf * n
        K = Nz + mu + my
        blocks = {"z": np.zeros((Nz, K)), "r": np.zeros((self.R, K)),
                  "a": np.zeros((q, K)), "p": np.zeros((q, K))}
        spaces, orders = [], []
        k = 0
        for j, (spec, Phi, L) in enumerate(zip(bank.filters, Phis, Ls)):
            k = self._add_filter(model, j, spec.faults, Phi, L, Gam, blocks, k, spaces, orders)
        self._set_product(blocks)
        self._set_detection_spaces(spaces, orders)

    def _add_filter(self, model, j, faults, Phi, L, Gam, blocks, k, spaces, orders) -> int:
        """Write filter ``j``'s rows of the product and its surfaces' geometry (surfaces
        ``k, k+1, ...``); return the index of the next surface."""
        n, mu, my = self.n, self.mu, self.my
        Nz = self.nf * n
        C, D = model.C, model.D
        Mz, Mr = blocks["z"], blocks["r"]
        zs, rs = slice(j * n, (j + 1) * n), slice(j * my, (j + 1) * my)
        # r = y - C z - D u ;  z' = Phi z + Gam u + L r
        Mr[rs, zs] = -C
        Mr[rs, Nz:Nz + mu] = -D
        Mr[rs, Nz + mu:] = np.eye(my)
        Mz[zs] = L @ Mr[rs]
        Mz[zs, zs] += Phi
        Mz[zs, Nz:Nz + mu] += Gam
        G = Phi - L @ C
        dirs = []
        cols = [model.input_index(name) for name in faults]
        for col in cols:
            order, T, d = _fault_geometry(Phi, C, Gam[:, col])
            dirs.append(d / np.linalg.norm(d))
            spaces.append(T)
            orders.append(order)
            self.G[k], self.gamma[k] = G, Gam[:, col]
            self.surface_filter[k] = j
            k += 1
        Dn = np.column_stack(dirs)
        # oblique coordinates: first rows of [Dn, N]^{-1}, N = complement of range(Dn)
        U = np.linalg.svd(Dn, full_matrices=True)[0]
        Pfull = np.linalg.inv(np.column_stack([Dn, U[:, Dn.shape[1]:]]))
        k0 = k - len(faults)
        blocks["a"][k0:k] = Pfull[:len(faults)] @ Mr[rs]
        blocks["p"][k0:k] = Dn.T @ Mr[rs]
        self.directions[k0:k] = Dn.T
        return k

    def _set_product(self, blocks):
        """``M = [Mz; Mr; Ma; Mp]`` and ``MTx``, the transposed product with identity
        rows that copy ``u`` and ``y`` out, so that one square of the tail
        ``[r, a, p, u, y]`` feeds every moving mean square."""
        mu, my = self.mu, self.my
        Nz, R, q = self.nf * self.n, self.R, self.q
        self.M = np.vstack([blocks["z"], blocks["r"], blocks["a"], blocks["p"]])
        Mx = np.zeros((mu + my, Nz + mu + my))
        Mx[:, Nz:] = np.eye(mu + my)
        self.MTx = np.ascontiguousarray(np.vstack([self.M, Mx]).T)
        self.layout = ProductLayout(z=slice(0, Nz), r=slice(Nz, Nz + R),
                                    a=slice(Nz + R, Nz + R + q),
                                    p=slice(Nz + R + q, Nz + R + 2 * q), tail=slice(Nz, None))

    def _set_detection_spaces(self, spaces, orders):
        """Detection spaces ``T_i`` padded to the largest order ``vmax``, and what the
        estimator needs to handle surfaces of lower order in the same arrays."""
        q, v = self.q, max(orders)
        self.vmax = v
        self.orders = np.array(orders)
        self.mixed_orders = bool(np.any(self.orders != v))
        self.T = np.zeros((q, self.n, v))
        for i, T in enumerate(spaces):
            self.T[i, :, :T.shape[1]] = T
        # padded columns of Q (lower detection orders) get a unit diagonal in H
        self.pad = np.zeros((q, v + 1, v + 1))
        for i, o in enumerate(orders):
            self.pad[i, range(o, v), range(o, v)] = 1.0
        self.p_eff = self.orders + 1
        # the estimator's dof = N m_y - p > 0 holds from its first sample on when m_y > p
        self.dof_positive = bool(self.my > self.p_eff.max())
