"""The runtime kernel: exact sampled-data filter bank, residual evaluation, adaptive
threshold, isolation and fault-degree estimation, vectorised over a batch of flights.

One kernel serves the FMU (batch of 1), the in-process reference simulation and the
Monte-Carlo batch engine; it knows nothing of FMI.

Timing: ``step(u_k, y_k, h)`` consumes the inputs held over ``[t_k, t_k + h)`` and the
measurement ``y_k = y(t_k)``, computes the residual ``r_k = y_k - C xh_k - D u_k`` of
every filter, evaluates it, and propagates the filters to ``t_{k+1}`` with the exact
zero-order-hold model.  The outputs therefore refer to ``t_k`` (``StepOutput.time``).
"""

from __future__ import annotations

import functools
import io
import json
import math
from dataclasses import dataclass

import numpy as np

from ..analysis import analyse_faults
from ..bank import FilterBank, bank_from_dict, design_bank
from ..model import LinearModel, model_from_dict
from .settings import CALIBRATED, TUNABLE, DetectorSettings, KernelInputError

__all__ = ["DetectorKernel", "StepOutput", "build_spec", "SPEC_FORMAT",
           "DEGREE_NONE", "DEGREE_ESTIMATING", "DEGREE_VALID", "DEGREE_OUT_OF_RANGE"]

SPEC_FORMAT = "fdf-fmu detector spec"
SPEC_VERSION = 1

#: ``fault_degree_status`` values.
DEGREE_NONE, DEGREE_ESTIMATING, DEGREE_VALID, DEGREE_OUT_OF_RANGE = 0, 1, 2, 3


@dataclass(frozen=True, eq=False)
class StepOutput:
    """Everything the kernel decides at one step; arrays have a leading batch axis in
    :meth:`DetectorKernel.step_batch`, none in :meth:`DetectorKernel.step`.

    Attributes
    ----------
    time : float
        ``t_k``, the time the residual refers to.
    residual : ndarray
        Raw residuals of all filters stacked, ``y - C xh - D u`` (filter by filter).
    residual_coordinate : ndarray, (q,)
        Signed coordinate of each surface's residual along its own output direction
        (oblique projection along the other directions of its filter).
    residual_measure : ndarray, (q,)
        Moving RMS of ``residual_coordinate``: compared with ``threshold``.
    threshold : ndarray, (q,)
    alarm : ndarray of bool, (q,)
        Residual above threshold for at least ``persistence_time``.
    purity : ndarray, (q,)
        Fraction of the windowed residual energy of the surface's filter that its
        direction explains (1 = the residual fits this surface exactly).
    input_measure : float
        ``ū``, the moving RMS of ``‖u‖`` that the adaptive threshold follows.
    fault_detected : bool
    detection_time : float
        First alarm; nan before.
    isolated_surface : int
        0 = none, ``k`` = ``surface_names[k-1]``.
    isolation_time : float
        ``t_df``: when isolation was declared and the estimator started; nan before.
    fault_degree : ndarray, (q,)
        Corrected least-squares estimate of ``Z`` for the isolated surface (nan elsewhere
        and before enough data); never clipped.
    fault_degree_std : ndarray, (q,)
        Its standard error.
    fault_degree_status : ndarray of int, (q,)
        0 not estimating, 1 estimating (not enough excitation yet), 2 valid, 3 valid
        but outside [0, 1] (the data contradict the damage model).
    fault_degree_paper : ndarray, (q,)
        The seed's eq. 20, ``‖r(t) - r(t_df)‖ / ‖r_ref(t)‖``, for comparison.
    """

    time: object
    residual: np.ndarray
    residual_coordinate: np.ndarray
    residual_measure: np.ndarray
    threshold: np.ndarray
    alarm: np.ndarray
    purity: np.ndarray
    input_measure: object
    fault_detected: object
    detection_time: object
    isolated_surface: object
    isolation_time: object
    fault_degree: np.ndarray
    fault_degree_std: np.ndarray
    fault_degree_status: np.ndarray
    fault_degree_paper: np.ndarray


def build_spec(model: LinearModel, bank: FilterBank, settings: DetectorSettings, h: float) -> dict:
    """The JSON-ready detector spec: model, bank, settings and the sampled-data design
    for step ``h`` (gains as data).  :meth:`DetectorKernel.from_spec` reads it back; a
    JSON round trip keeps every float exactly."""
    designs = design_bank(model, bank, h=h)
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
    settings.validate(len(bank.surfaces), model.n_outputs)
    return {"format": SPEC_FORMAT, "version": SPEC_VERSION, "step_size": float(h),
            "model": model.to_dict(), "bank": bank.to_dict(), "settings": settings.to_dict(),
            "discretisation": {"h": float(h), "filters": filters}}


class _Discretisation:
    """Everything the kernel needs for one step size, precomputed.

    The linear part of a step for all filters at once is one matrix product
    ``[z', r, a, p] = M [z; u; y]`` (``z``: stacked filter states, ``r``: residuals,
    ``a``: oblique surface coordinates, ``p``: ``d̂_i^T r``)."""

    def __init__(self, model: LinearModel, bank: FilterBank, h: float, Phis, Ls):
        from ..model import zoh
        n, mu, my = model.n_states, model.n_inputs, model.n_outputs
        C, D = model.C, model.D
        _, Gam = zoh(model.A, model.B, h)
        nf = len(bank.filters)
        surfaces = bank.surfaces
        q = len(surfaces)
        self.h = h
        Nz, R = nf * n, nf * my
        K = Nz + mu + my
        Mz = np.zeros((Nz, K))
        Mr = np.zeros((R, K))
        Ma = np.zeros((q, K))
        Mp = np.zeros((q, K))
        self.surface_filter = np.zeros(q, dtype=int)
        self.G = np.zeros((q, n, n))
        self.gamma = np.zeros((q, n))
        orders = []
        self.input_index = np.array([model.input_index(s) for s in surfaces])
        self.directions = np.zeros((q, my))  # unit output direction of every surface
        spaces = []
        k = 0
        for j, (spec, Phi, L) in enumerate(zip(bank.filters, Phis, Ls)):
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
            cols = [model.input_index(name) for name in spec.faults]
            # detection spaces and output directions of the sampled fault directions: the
            # design's own analysis (one place for the detection-order rule)
            an = analyse_faults(Phi, C, Gam[:, cols], require_solvable=False)
            for i, col in enumerate(cols):
                d = an.output_directions[:, i]
                dirs.append(d / np.linalg.norm(d))
                spaces.append(an.detection_spaces[i])
                orders.append(an.detection_orders[i])
                self.G[k], self.gamma[k] = G, Gam[:, col]
                self.surface_filter[k] = j
                k += 1
            Dn = np.column_stack(dirs)
            # oblique coordinates: first rows of [Dn, N]^{-1}, N = complement of range(Dn)
            U = np.linalg.svd(Dn, full_matrices=True)[0]
            Pfull = np.linalg.inv(np.column_stack([Dn, U[:, Dn.shape[1]:]]))
            k0 = k - len(spec.faults)
            Ma[k0:k] = Pfull[:len(spec.faults)] @ Mr[rs]
            Mp[k0:k] = Dn.T @ Mr[rs]
            self.directions[k0:k] = Dn.T
        self.M = np.vstack([Mz, Mr, Ma, Mp])
        # The step's product also copies u and y out (identity rows), so that one square
        # of the tail [r, a, p, u, y] feeds every moving mean square (see ``_Fused``).
        Mx = np.zeros((mu + my, K))
        Mx[:, Nz:] = np.eye(mu + my)
        self.MTx = np.ascontiguousarray(np.vstack([self.M, Mx]).T)
        self.slices = (slice(0, Nz), slice(Nz, Nz + R), slice(Nz + R, Nz + R + q),
                       slice(Nz + R + q, Nz + R + 2 * q))
        self.vmax = max(orders)
        self.orders = np.array(orders)
        self.mixed_orders = bool(np.any(self.orders != self.vmax))
        self.T = np.zeros((q, n, self.vmax))
        for i, T in enumerate(spaces):
            self.T[i, :, :T.shape[1]] = T
        self.C = C
        self.my = my
        self.n, self.mu, self.R, self.nf, self.q = n, mu, R, nf, q
        # padded columns of Q (lower detection orders) get a unit diagonal in H
        v = self.vmax
        self.pad = np.zeros((q, v + 1, v + 1))
        for i, o in enumerate(orders):
            self.pad[i, range(o, v), range(o, v)] = 1.0
        self.p_eff = self.orders + 1
        # the estimator's dof = N m_y - p > 0 holds from its first sample on when m_y > p
        self.dof_positive = bool(my > self.p_eff.max())

    def estimator_matrices(self, w):
        """Per-surface matrix of one estimator step (whitening ``w``), see ``_estimate``.

        The estimator works on ``Z``: rows ``[e (n), u (m_u), r (R), r_df (m_y)]``, columns
        ``[Q (vmax), e_ref, r, 0]``; the u and r rows are written by the step before the
        product, ``r_df`` (column ``r``) is kept.  ``Mk[i] @ Z`` stacks the whitened
        regressors and residual ``[w C Q, w C e_ref, w r_own, 0]`` (m_y rows, even rows), the
        unwhitened ``[., C e_ref, r_own - r_df, .]`` (m_y rows, odd rows) and the propagated
        e rows of ``Z``, ``[G Q, G e_ref - γ_i u_i, 0, 0]`` (the other rows stay)."""
        n, mu, my, R, q = self.n, self.mu, self.my, self.R, self.q
        rows = n + mu + R + my
        df = n + mu + R
        Mk = np.zeros((q, 2 * my + n, rows))
        for i in range(q):
            j = self.surface_filter[i]
            own = slice(n + mu + j * my, n + mu + (j + 1) * my)
            # whitened and unwhitened rows interleaved: P[:, :2 m_y] read as (m_y, 2 c)
            # puts the two blocks side by side without a copy
            Mk[i, 0:2 * my:2, :n] = w[:, None] * self.C
            Mk[i, 0:2 * my:2, own] = np.diag(w)
            Mk[i, 1:2 * my:2, :n] = self.C
            Mk[i, 1:2 * my:2, own] = np.eye(my)
            Mk[i, 1:2 * my:2, df:] = -np.eye(my)
            Mk[i, 2 * my:2 * my + n, :n] = self.G[i]
            Mk[i, 2 * my:2 * my + n, n + self.input_index[i]] = -self.gamma[i]
        return Mk


class _Fused:
    """What one step needs for a step size and the current settings, precomputed.

    The moving mean squares ``S = [Sa (q), Su (1), Sp (q), Sr (nf)]`` are updated as
    ``S' = β S + (sq @ A)`` where ``sq`` is the elementwise square of the tail
    ``[r, a, p, u, y]`` of the step's product and ``A`` sums and weights it with the
    factors ``1 - β`` folded in."""

    def __init__(self, kernel, d: _Discretisation, h: float):
        s = kernel.settings
        q, nf, mu, my, R = d.q, d.nf, d.mu, d.my, d.R
        bw = math.exp(-h / s.window_time)
        bu = math.exp(-h / s.input_time_constant)
        na = q + 1 + q + nf
        A = np.zeros((R + 2 * q + mu + my, na))
        for j in range(nf):  # r^2 -> Sr of its filter
            A[j * my:(j + 1) * my, 2 * q + 1 + j] = 1 - bw
        A[R:R + q, :q] = (1 - bw) * np.eye(q)  # a^2 -> Sa
        A[R + q:R + 2 * q, q + 1:2 * q + 1] = (1 - bw) * np.eye(q)  # p^2 -> Sp
        A[R + 2 * q:R + 2 * q + mu, q] = 1 - bu  # u^2 -> Su
        A[R + 2 * q + mu:, q] = (1 - bu) * s.state_weight  # y^2 -> Su
        self.A = A
        self.beta = np.array([bw] * q + [bu] + [bw] * (q + nf))
        # purity: [Sp, Sr of each surface's filter] - noise, floored at [0, 1e-300]
        self.pidx = np.concatenate([np.arange(q + 1, 2 * q + 1), 2 * q + 1 + d.surface_filter])
        self.noise = np.concatenate([kernel._noise_p, kernel._noise_r])
        self.floor = np.array([0.0] * q + [1e-300] * q)
        tol = 1e-9 * h
        self.alarm_after = s.persistence_time - tol
        # a positive candidate has cand_time >= h: comparing with max(., h/2) also says cand > 0
        self.isolate_after = max(s.isolation_confirm_time - tol, 0.5 * h)
        self.valid_after = s.degree_min_time - 1e-9 * h
        self.count_step = np.array([float(my), h])
        self.fixed = (np.broadcast_to(s.threshold_scale * kernel._fixed, (kernel.batch, q))
                      if s.threshold_mode != 0 else None)
        # isolation looks at every surface whose measure is above what noise alone gives
        self.noise_floor = s.threshold_scale * kernel._T0
        nf = len(kernel.bank.filters)
        # surfaces are in bank order, filter by filter: each filter's block starts here
        self.filter_groups = (np.flatnonzero(np.diff(d.surface_filter, prepend=-1))
                              if nf > 1 else None)
        self.other_filters = ~np.eye(nf, dtype=bool)  # row j: the filters other than j
        self.std_factor = s.degree_std_inflation


_STATE_FIELDS = ("t", "t_comp", "z", "Sa", "Sp", "Sr", "Su", "alarm_time", "detected", "detection_time",
                 "cand", "cand_time", "isolated", "isolation_time", "e_ref", "Q", "H", "g",
                 "rr", "N", "r_df", "est_time")


class DetectorKernel:
    """Detection filter bank + adaptive threshold + isolation + fault-degree estimator.

    Build with :meth:`from_spec` (what the FMU does) or :meth:`design`.

    Parameters
    ----------
    spec : dict
        See :func:`build_spec`.
    batch : int
        Number of independent flights evaluated together (:meth:`step_batch`).
    """

    def __init__(self, spec: dict, batch: int = 1):
        if not isinstance(spec, dict) or spec.get("format") != SPEC_FORMAT:
            raise KernelInputError(f"not a detector spec (expected format {SPEC_FORMAT!r})")
        if spec.get("version") != SPEC_VERSION:
            raise KernelInputError(f"detector spec version {spec.get('version')!r} is not "
                                   f"supported (this kernel reads version {SPEC_VERSION})")
        self.spec = spec
        self.model = model_from_dict(spec["model"])
        self.bank = bank_from_dict(spec["bank"])
        self.settings = DetectorSettings.from_dict(spec["settings"])
        self.settings.validate(len(self.bank.surfaces), self.model.n_outputs)
        if not (isinstance(batch, int) and batch >= 1):
            raise KernelInputError(f"batch must be a positive integer, got {batch!r}")
        self.batch = batch
        disc = spec["discretisation"]
        h = float(disc["h"])
        self.step_size = h
        self._cache = {h: _Discretisation(
            self.model, self.bank, h,
            [np.array(f["Phi"], float) for f in disc["filters"]],
            [np.array(f["L"], float) for f in disc["filters"]])}
        m = self.model
        self.input_names, self.input_units = m.input_names, [s.unit for s in m.inputs]
        self.output_names, self.output_units = m.output_names, [s.unit for s in m.outputs]
        self.surface_names = self.bank.surfaces
        self.residual_names = [f"{f.name}.{o}" for f in self.bank.filters for o in m.output_names]
        self.residual_units = [s.unit for _ in self.bank.filters for s in m.outputs]
        self._surface_filter = self._cache[h].surface_filter
        self._set_arrays()
        self.reset()

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_spec(cls, spec: dict, batch: int = 1) -> "DetectorKernel":
        return cls(spec, batch)

    @classmethod
    def design(cls, model: LinearModel, bank: FilterBank, settings: DetectorSettings, h: float,
               batch: int = 1) -> "DetectorKernel":
        """Design the sampled-data bank for step ``h`` and build the kernel."""
        return cls(json.loads(json.dumps(build_spec(model, bank, settings, h))), batch)

    def _set_arrays(self):
        s = self.settings
        self._T0 = np.array(s.noise_threshold, float)
        self._k = np.array(s.input_gain, float)
        self._fixed = np.array(s.fixed_threshold, float)
        w = np.array(s.output_noise_std, float) if s.output_noise_std else np.ones(self.model.n_outputs)
        self._whiten = 1.0 / w
        q, nf = len(self.bank.surfaces), len(self.bank.filters)
        self._noise_p = np.array(s.noise_power_direction or np.zeros(q), float)
        npf = np.array(s.noise_power_filter or np.zeros(nf), float)
        self._noise_r = npf[self._surface_filter]
        # precomputed per step size for these settings (see _Fused, _estimator_matrices)
        self._fused_cache: dict = {}
        self._mk_cache: dict = {}

    # ----------------------------------------------------------------- parameters
    @property
    def parameter_info(self) -> list[dict]:
        out = []
        for name, (desc, unit, typ, lo, hi, _) in TUNABLE.items():
            fixed = name in CALIBRATED
            if fixed:
                desc = desc + " (the thresholds were calibrated for its value: change it only " \
                    "before initialisation and recalibrate)"
            out.append({"name": name, "value": getattr(self.settings, name),
                        "description": desc, "unit": unit, "type": typ, "min": lo, "max": hi,
                        "tunable": not fixed})
        return out

    def set_parameter(self, name: str, value) -> None:
        """Change a tunable setting (see :data:`~fdf_fmu.runtime.settings.TUNABLE`)."""
        try:
            self.settings = self.settings.with_value(name, value)
        except (TypeError, ValueError) as exc:
            raise KernelInputError(str(exc) if isinstance(exc, KernelInputError)
                                   else f"{name}: invalid value {value!r}: {exc}") from None
        self._set_arrays()

    # ----------------------------------------------------------------- state
    # Internally the state is packed for the step (fewer numpy calls):
    #   S    (B, 2q+nf+1)        moving mean squares [Sa, Su, Sp, Sr]
    #   Z    (B, n+m_u+R+m_y, v+3)  estimator: rows [e, u, r, r_df], columns [Q (v), e_ref, r, 0]
    #                            (u and r rows are scratch, written before each use)
    #   Haug (B, v+2, v+3)       [[H, g, e_last], [., rr, 0]]: normal equations augmented with
    #                            the residual energy, and the unit column solved beside g
    #   cnt  (B, 2)              [N m_y (residual samples), est_time]
    # get_state / set_state read and write the documented fields (_STATE_FIELDS).
    def reset(self) -> None:
        """Back to ``t = 0`` with zero filter states and no decision."""
        B, q = self.batch, len(self.surface_names)
        d = self._cache[self.step_size]
        n, nf, my = self.model.n_states, len(self.bank.filters), self.model.n_outputs
        v = d.vmax
        nan = np.full(B, np.nan)
        haug = np.zeros((B, v + 2, v + 3))
        haug[:, v, v + 2] = 1.0
        self._s = {
            "t": np.zeros(B), "t_comp": np.zeros(B), "z": np.zeros((B, nf * n)), "S": np.zeros((B, 2 * q + nf + 1)),
            "alarm_time": np.zeros((B, q)), "detected": np.zeros(B, bool),
            "detection_time": nan.copy(), "cand": np.zeros(B, int), "cand_time": np.zeros(B),
            "isolated": np.zeros(B, int), "isolation_time": nan.copy(),
            "Z": np.zeros((B, n + d.mu + d.R + my, v + 3)), "Haug": haug,
            "cnt": np.zeros((B, 2)),
        }
        self._fixed_out()

    def _fixed_out(self):
        """Preallocated templates of the estimator outputs (copied every step)."""
        B, q = self.batch, len(self.surface_names)
        self._est_template = np.full((3, B, q), np.nan)
        self._status_template = np.zeros((B, q), dtype=int)
        self._rows = np.arange(B)
        # read-only constants for steps without an isolation search (never written to)
        self._zero_int = np.zeros(B, dtype=int)
        self._zero_float = np.zeros(B)
        self._no_flight = np.zeros(B, dtype=bool)
        for a in (self._zero_int, self._zero_float, self._no_flight):
            a.setflags(write=False)

    def _unpacked(self) -> dict:
        st, q = self._s, len(self.surface_names)
        v = self._cache[self.step_size].vmax
        n = self.model.n_states
        S, Z, Hg = st["S"], st["Z"], st["Haug"]
        df = n + self.model.n_inputs + len(self.residual_names)
        out = {k: st[k] for k in ("t", "t_comp", "z", "alarm_time", "detected", "detection_time", "cand",
                                  "cand_time", "isolated", "isolation_time")}
        my = self.model.n_outputs
        out.update(N=(st["cnt"][:, 0] / my).astype(int), est_time=st["cnt"][:, 1])
        out.update(Sa=S[:, :q], Su=S[:, q], Sp=S[:, q + 1:2 * q + 1], Sr=S[:, 2 * q + 1:],
                   e_ref=Z[:, :n, v], Q=Z[:, :n, :v], H=Hg[:, :v + 1, :v + 1],
                   g=Hg[:, :v + 1, v + 1], rr=Hg[:, v + 1, v + 1], r_df=Z[:, df:, v + 1])
        return {k: np.ascontiguousarray(out[k]) for k in _STATE_FIELDS}

    def _pack(self, f: dict) -> dict:
        B, q = self.batch, len(self.surface_names)
        d = self._cache[self.step_size]
        v, n = d.vmax, self.model.n_states
        S = np.concatenate([f["Sa"], f["Su"][:, None], f["Sp"], f["Sr"]], axis=1)
        Z = np.zeros((B, n + d.mu + d.R + self.model.n_outputs, v + 3))
        Z[:, :n, :v] = f["Q"]
        Z[:, :n, v] = f["e_ref"]
        Z[:, n + d.mu + d.R:, v + 1] = f["r_df"]
        Hg = np.zeros((B, v + 2, v + 3))
        Hg[:, :v + 1, :v + 1] = f["H"]
        Hg[:, :v + 1, v + 1] = f["g"]
        Hg[:, v + 1, :v + 1] = f["g"]  # (never read)
        Hg[:, v + 1, v + 1] = f["rr"]
        Hg[:, v, v + 2] = 1.0
        st = {k: f[k] for k in ("t", "t_comp", "z", "alarm_time", "detected", "detection_time", "cand",
                                "cand_time", "isolated", "isolation_time")}
        cnt = np.stack([f["N"] * float(self.model.n_outputs), f["est_time"]], axis=1)
        st.update(S=S, Z=Z, Haug=Hg, cnt=cnt)
        return st

    def get_state(self) -> bytes:
        """The complete internal state (and tunable settings) as bytes (npz, no pickle)."""
        buf = io.BytesIO()
        arrays = self._unpacked()
        arrays["settings_json"] = np.frombuffer(json.dumps(self.settings.to_dict()).encode(), np.uint8)
        np.savez(buf, **arrays)
        return buf.getvalue()

    def set_state(self, state: bytes) -> None:
        """Restore a state from :meth:`get_state` exactly."""
        try:
            with np.load(io.BytesIO(bytes(state)), allow_pickle=False) as f:
                new = {k: f[k].copy() for k in _STATE_FIELDS}
                settings = DetectorSettings.from_dict(json.loads(f["settings_json"].tobytes()))
        except Exception as exc:  # any malformed blob is the caller's error
            raise KernelInputError(f"not a kernel state: {exc}") from None
        current = self._unpacked()
        for k in _STATE_FIELDS:
            if new[k].shape != current[k].shape:
                raise KernelInputError(f"kernel state field {k!r} has shape {new[k].shape}, this "
                                       f"kernel needs {current[k].shape}")
        self._s = self._pack(new)
        self.settings = settings
        self._set_arrays()

    # ----------------------------------------------------------------- stepping
    def output_directions(self, h: float | None = None):
        """Unit output directions ``d̂_i`` (q, m_y) of the surfaces and the filter of each,
        for step ``h`` (default: the design step)."""
        d = self._discretisation(self.step_size if h is None else h)
        return d.directions.copy(), d.surface_filter.copy()

    def _discretisation(self, h: float) -> _Discretisation:
        d = self._cache.get(h)
        if d is None:
            # A step within 1e-9 (relative) of a known one is that step: importers that count
            # time in integer nanoseconds hand over h ± 1 ulp, and using Φ(h) for Φ(h ± δ)
            # changes the result by ‖A‖ δ, round-off, whereas a fresh design would not
            # (the left-eigenvector choice of a non-unique design is not continuous in h).
            for known, dk in self._cache.items():
                if abs(h - known) <= 1e-9 * known:
                    self._cache[h] = dk
                    return dk
            try:
                designs = design_bank(self.model, self.bank, h=h)
                d = _Discretisation(self.model, self.bank, h, [x.A for x in designs],
                                    [x.L for x in designs])
            except (ValueError, np.linalg.LinAlgError) as exc:  # DesignError is a ValueError
                raise KernelInputError(f"cannot re-discretise the filter bank for step size "
                                       f"h = {h!r}: {exc}") from None
            if d.vmax != self._cache[self.step_size].vmax:
                raise KernelInputError(f"step size {h!r} changes the sampled-data detection orders; "
                                       "it cannot continue this run")
            self._cache[h] = d
        return d

    def step(self, u, y, h) -> StepOutput:
        """One communication step of a single flight (batch of 1); see the module doc.

        Raises
        ------
        KernelInputError
            ``u`` or ``y`` has the wrong length or a non-finite value, or ``h`` is not a
            positive finite number.
        """
        if self.batch != 1:
            raise KernelInputError(f"step() is for batch 1; this kernel has batch {self.batch}, "
                                   "use step_batch()")
        nu = self.model.n_inputs
        u = self._vector(u, nu, "u", self.input_names)
        try:
            y = self._vector(y, self.model.n_outputs, "y", self.output_names)
        except KernelInputError:  # u is checked first, as a whole
            self._finite(u, "u", self.input_names)
            raise
        x = np.concatenate((u, y))[None]
        finite = np.isfinite(x)
        if np.count_nonzero(finite) != finite.size:
            self._finite(u, "u", self.input_names)
            self._finite(y, "y", self.output_names)
        return _output([v[0] for v in self._advance(x[:, :nu], x[:, nu:], _step_size(h))])

    @staticmethod
    def _vector(v, n, name, names):
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise KernelInputError(f"{name} must be numeric, got {v!r:.80}") from None
        if a.ndim != 1:
            a = a.reshape(-1)
        if a.size != n:
            raise KernelInputError(f"{name} has {a.size} values, expected {n} ({', '.join(names)})")
        return a

    @staticmethod
    def _finite(a, name, names):
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            i = bad[0]
            raise KernelInputError(f"{name}[{i + 1}] ({names[i]}) is {a[i]}: inputs must be finite")

    def step_batch(self, U, Y, h) -> StepOutput:
        """One step of ``batch`` flights: ``U`` (batch, m_u), ``Y`` (batch, m_y)."""
        h = _step_size(h)
        U = np.asarray(U, float)
        Y = np.asarray(Y, float)
        if U.shape != (self.batch, self.model.n_inputs) or Y.shape != (self.batch, self.model.n_outputs):
            raise KernelInputError(f"U must be {(self.batch, self.model.n_inputs)} and Y "
                                   f"{(self.batch, self.model.n_outputs)}, got {U.shape}, {Y.shape}")
        if not (np.all(np.isfinite(U)) and np.all(np.isfinite(Y))):
            raise KernelInputError("U and Y must be finite (NaN or inf found)")
        return _output(self._advance(U, Y, h))

    def _fused(self, d: _Discretisation, h: float) -> _Fused:
        f = self._fused_cache.get(h)
        if f is None:
            if len(self._fused_cache) >= 64:  # a master varying h every step
                self._fused_cache.clear()
            f = self._fused_cache[h] = _Fused(self, d, h)
        return f

    def _advance(self, U, Y, h) -> tuple:
        """The step on checked ``U``, ``Y``, ``h``: the StepOutput fields, in order."""
        d = self._discretisation(h)
        f = self._fused(d, h)
        s, st = self.settings, self._s
        q = d.q
        nz = d.slices[0].stop
        # [z', r, a, p, u, y] = [z, u, y] @ M^T; then every moving mean square at once
        out = np.concatenate((st["z"], U, Y), axis=1) @ d.MTx
        r, a = out[:, d.slices[1]], out[:, d.slices[2]]
        S = st["S"] * f.beta + np.square(out[:, nz:]) @ f.A
        root = np.sqrt(S[:, :q + 1])
        measure = root[:, :q]
        ubar = root[:, q]
        if f.fixed is None:
            thr = root[:, q:q + 1] * self._k
            thr += self._T0
            if s.threshold_scale != 1.0:
                thr *= s.threshold_scale
        else:
            thr = f.fixed
        above = measure > thr
        alarm_time = np.where(above, st["alarm_time"] + h, 0.0)
        alarm = above & (alarm_time >= f.alarm_after)  # `above`: persistence_time may be 0
        t = st["t"]
        detected = st["detected"] | np.logical_or.reduce(alarm, axis=1)
        detection_time = np.where(detected ^ st["detected"], t, st["detection_time"])
        # purity: windowed energy along the surface's direction over the filter's energy,
        # with the sensor-noise share of each removed (noise spreads over all m outputs
        # and would otherwise hold purity below 1 for a small fault in gentle flight);
        # along = max(Sp - noise, 0), purity = along / max(Sr - noise, along, 1e-300)
        ar = np.maximum(S.take(f.pidx, axis=1) - f.noise, f.floor)
        along = ar[:, :q]
        purity = along / np.maximum(ar[:, q:], along)  # in [0, 1]
        # Once a fault is detected, the candidate is the surface whose direction best
        # explains its filter's residual, among all surfaces above their noise floor, not
        # only the alarming ones: a fault outside a filter's subset can make a coordinate
        # of that filter alarm first, while the true surface, already clearly above noise
        # and with purity 1 in its own filter, has not yet persisted above its threshold.
        # Purity saturates at 1 once the noise share is removed, so several surfaces can tie
        # there; the tie goes to the strongest evidence (measure over its noise floor),
        # added at a weight (1e-9) far below any meaningful purity difference.
        searching = detected & (st["isolated"] == 0)
        if np.count_nonzero(searching):
            strength = measure / f.noise_floor
            score = np.where(searching[:, None] & (strength > 1.0),
                             purity + 1e-9 * np.minimum(strength, 1e3), -1.0)
            best = score.argmax(axis=1)
            best_purity = purity[self._rows, best]
            pos = (best_purity >= s.min_purity) & (score[self._rows, best] >= 0.0)
            if f.filter_groups is not None:
                # ambiguity: another filter's best surface explains its residual nearly as
                # well (on this airframe a tail's column lies 99.6 % inside the aileron
                # span): wait
                fbest = np.maximum.reduceat(score, f.filter_groups, axis=1)  # per filter
                rival = np.where(f.other_filters[d.surface_filter[best]], fbest, -1.0).max(axis=1)
                pos &= best_purity - rival >= s.purity_margin
            cand = np.where(pos, best + 1, 0)
            cand_time = np.where(pos, np.where(cand == st["cand"], st["cand_time"] + h, h), 0.0)
            new_iso = (cand_time >= f.isolate_after) & searching
            isolated = np.where(new_iso, cand, st["isolated"])
            isolation_time = np.where(new_iso, t, st["isolation_time"])
        else:  # nothing detected yet, or already isolated (latched): no search
            cand, cand_time = self._zero_int, self._zero_float
            new_iso = self._no_flight
            isolated, isolation_time = st["isolated"], st["isolation_time"]

        degree, degree_std, paper = est = self._est_template.copy()
        status = self._status_template.copy()
        new = dict(st)
        # the clock is a compensated (Kahan) sum of the steps, so t_k = k h stays exact to
        # round-off instead of drifting by an ulp per step (5.31 not 5.309999999999931)
        dt = h - st["t_comp"]
        t_next = t + dt
        new.update(t=t_next, t_comp=(t_next - t) - dt, z=out[:, :nz], S=S, alarm_time=alarm_time, detected=detected,
                   detection_time=detection_time, cand=cand, cand_time=cand_time,
                   isolated=isolated, isolation_time=isolation_time)
        n_active = np.count_nonzero(isolated)
        if n_active:
            self._estimate(d, f, new, n_active, new_iso, r, U, h, est, status)
        self._s = new
        return (t, r, a, measure, thr, alarm, purity, ubar, detected, detection_time,
                isolated, isolation_time, degree, degree_std, status, paper)

    def _estimate(self, d, f, st, n_active, new_iso, r, U, h, est, status):
        """Corrected fault-degree estimator (seed section 4, with the free response).

        After isolation at ``t_df`` the error of the isolated surface's filter is
        ``e_k = G^(k-k_df) e_df + Z e_ref,k`` with the reference system
        ``e_ref,k+1 = G e_ref,k - γ_i u_i,k``, ``e_ref,df = 0`` (seed eq. 19, sign chosen so
        that ``Z`` enters positively), and ``e_df ∈ T_i`` (the fault's detection space).
        So ``r_k = C G^(k-k_df) T_i a + Z C e_ref,k``: linear in the unknowns ``(a, Z)``,
        solved by whitened least squares over the growing window since ``t_df``.  The seed
        drops the free response ``C G^(k-k_df) e_df``; its eq. 20 is reported beside it.

        Packed state (see ``reset``): one product ``Mk[i] @ Z`` gives the whitened rows
        ``[φ, w r]`` of the step, the terms of eq. 20 and the propagated ``Z``; the
        normal equations ``[H, g; ., rr]`` grow by ``[φ, w r]^T [φ, w r]``.
        """
        s = self.settings
        v, n, mu, my = d.vmax, d.n, d.mu, d.my
        whole = n_active == self.batch  # always so for the FMU once isolated
        fields = ("Z", "Haug", "cnt")
        if whole:  # Z is updated in place (see the end), Haug and cnt replaced
            act = self._rows
            Z, Hg, cnt = st["Z"], st["Haug"], st["cnt"]
            surf = st["isolated"] - 1
            fresh, Ua, ra = new_iso, U, r
        else:
            act = np.flatnonzero(st["isolated"])
            Z, Hg, cnt = (st[k][act] for k in fields)
            surf = st["isolated"][act] - 1
            fresh, Ua, ra = new_iso[act], U[act], r[act]
        if np.count_nonzero(fresh):
            Hg, cnt = Hg.copy(), cnt.copy()
            sf = surf[fresh]
            Z[fresh] = 0.0
            Z[fresh, :n, :v] = d.T[sf]
            Z[fresh, n + mu + d.R:, v + 1] = ra.reshape(ra.shape[0], -1, my)[fresh, d.surface_filter[sf]]
            Hg[fresh] = 0.0
            Hg[fresh, v, v + 2] = 1.0
            cnt[fresh] = 0.0
        Z[:, n:n + mu, v] = Ua
        Z[:, n + mu:n + mu + d.R, v + 1] = ra
        P = self._estimator_matrices(d).take(surf, axis=0) @ Z
        # Gram products of the whitened block (normal equations) and of the unwhitened
        # one (eq. 20 norms) in one matmul: [Pw, Pu]^T [Pw, Pu] (blocks side by side)
        c = v + 3
        top = P[:, :2 * my].reshape(P.shape[0], my, 2 * c)
        gram = top.transpose(0, 2, 1) @ top
        Hg = Hg + gram[:, :v + 2, :c]
        cnt = cnt + f.count_step  # [N m_y, est_time] + [m_y, h]
        # paper eq. 20: ‖r(t) - r(t_df)‖ / ‖C e_ref‖ (the sign is lost in the norm)
        ref_norm, diff_norm = np.sqrt(gram.diagonal(axis1=1, axis2=2)[:, c + v:c + v + 2]).T
        Hs = Hg[:, :v + 1, :v + 1]
        if d.mixed_orders:
            Hs = Hs + d.pad[surf]
            dof = cnt[:, 0] - d.p_eff[surf]
        else:
            dof = cnt[:, 0] - (v + 1)
        # well posed when the regressors are not collinear: det(H) / Π diag(H) measures it
        with np.errstate(divide="ignore", invalid="ignore"):
            zp = np.where(ref_norm > 0, diff_norm / ref_norm, np.nan)
            colin = _det(Hs) / np.multiply.reduce(Hs.diagonal(axis1=1, axis2=2), axis=1)
        # dof = N m_y - p > 0 holds from the first sample on when m_y > p
        ok = colin > 1e-10 if d.dof_positive else (dof > 0) & (colin > 1e-10)
        n_ok = np.count_nonzero(ok)
        # X = H⁻¹ [g, e_last] in one solve (Hg holds [g, e_last] beside H), then
        # [g, e_last]^T X = [[g·θ, .], [θ_last, (H⁻¹)_last,last]]
        if n_ok == ok.size:
            Hs_ok, ge, rr, nu = Hs, Hg[:, :v + 1, v + 1:], Hg[:, v + 1, v + 1], dof
        else:
            Hs_ok, ge, rr, nu = Hs[ok], Hg[ok, :v + 1, v + 1:], Hg[ok, v + 1, v + 1], dof[ok]
        if n_ok:
            W = ge.transpose(0, 2, 1) @ _solve(Hs_ok, ge)
            sigma2 = np.maximum(rr - W[:, 0, 0], 0.0) / nu
            theta_last, var_last = W[:, 1, 0], sigma2 * W[:, 1, 1]
        if n_ok:  # the residual noise is coloured by the filter: calibrated inflation
            var_last = var_last * (f.std_factor * f.std_factor)
        if n_ok == ok.size:
            zhat, zstd = theta_last, np.sqrt(var_last)
        else:
            zhat = np.full(act.size, np.nan)
            zstd = np.full(act.size, np.nan)
            if n_ok:
                zhat[ok] = theta_last
                zstd[ok] = np.sqrt(var_last)
        # zstd is NaN where there is no estimate, so the gate also says ok
        valid = (zstd <= s.degree_std_gate) & (cnt[:, 1] >= f.valid_after)
        stat = np.where(valid, np.where((zhat >= 0) & (zhat <= 1), DEGREE_VALID,
                                        DEGREE_OUT_OF_RANGE), DEGREE_ESTIMATING)
        est[:, act, surf] = (zhat, zstd, zp)
        status[act, surf] = stat
        # commit (nothing above writes the state but Z's scratch rows and fresh rows, so
        # a failed step leaves it usable): the estimator arrays are not handed out, the
        # previous state is dropped, so they are updated in place
        Z[:, :n] = P[:, 2 * my:]  # propagated e rows (u, r scratch and r_df rows stay)
        if whole:
            st["Haug"], st["cnt"] = Hg, cnt
        else:
            for k, val in zip(fields, (Z, Hg, cnt)):
                st[k][act] = val

    def _estimator_matrices(self, d: _Discretisation):
        Mk = self._mk_cache.get(d)
        if Mk is None:
            Mk = self._mk_cache[d] = d.estimator_matrices(self._whiten)
        return Mk


_OUTPUT_FIELDS = tuple(StepOutput.__dataclass_fields__)


def _linalg_gufuncs():
    """``np.linalg.det`` and ``np.linalg.solve`` without their Python wrappers.

    For the estimator's 2x2 systems the wrappers (argument checks, type resolution, an
    error-state context) cost several times the LAPACK call; the gufuncs underneath are
    the same code, so the numbers are the same.  The estimator only calls them on float64
    stacks of square matrices it has checked to be nonsingular (``colin > 1e-10``), so
    the wrappers' checks and LinAlgError have nothing to do there.  If numpy's private
    module is missing or does not give the public functions' results on a probe, the
    public functions are used."""
    try:
        from numpy.linalg import _umath_linalg as ul
        det = functools.partial(ul.det, signature="d->d")
        solve = functools.partial(ul.solve, signature="dd->d")
        a = np.array([[[2.0, 0.5], [0.5, 3.0]], [[1.0, 2.0], [3.0, 1.0]]])
        b = np.array([[[1.0, 0.0], [2.0, 1.0]], [[0.5, 0.0], [-1.0, 1.0]]])
        if np.array_equal(det(a), np.linalg.det(a)) and \
                np.array_equal(solve(a, b), np.linalg.solve(a, b)):
            return det, solve
    except Exception:  # noqa: BLE001 - any trouble: the public API
        pass
    return np.linalg.det, np.linalg.solve


_det, _solve = _linalg_gufuncs()


def _step_size(h) -> float:
    if not isinstance(h, (int, float, np.floating)) or isinstance(h, bool) \
            or not math.isfinite(h) or h <= 0:
        raise KernelInputError(f"step size h must be a positive finite number, got {h!r}")
    return float(h)


def _output(values) -> StepOutput:
    """A StepOutput from its field values in order (the frozen dataclass's __init__ sets
    them one by one through object.__setattr__; this is the same object, built faster)."""
    o = object.__new__(StepOutput)
    o.__dict__.update(zip(_OUTPUT_FIELDS, values))
    return o
