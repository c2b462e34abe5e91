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

import io
import json
import math
from dataclasses import dataclass

import numpy as np

from ..bank import FilterBank, bank_from_dict, design_bank
from ..model import LinearModel, model_from_dict
from .settings import TUNABLE, DetectorSettings, KernelInputError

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
        from ..bank import zoh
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
        self.r_group = np.zeros((R, nf))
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
            self.r_group[rs, j] = 1.0
            G = Phi - L @ C
            dirs = []
            for name in spec.faults:
                g = Gam[:, model.input_index(name)]
                T = [g]
                while np.linalg.norm(C @ T[-1]) <= 1e-9 * np.linalg.norm(C, 2) * np.linalg.norm(T[-1]) \
                        and len(T) < n:
                    T.append(Phi @ T[-1])
                d = C @ T[-1]
                dirs.append(d / np.linalg.norm(d))
                spaces.append(np.column_stack(T))
                orders.append(len(T))
                self.G[k], self.gamma[k] = G, g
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
        self.MT = np.ascontiguousarray(self.M.T)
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


_STATE_FIELDS = ("t", "z", "Sa", "Sp", "Sr", "Su", "alarm_time", "detected", "detection_time",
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

    def to_spec(self) -> dict:
        spec = dict(self.spec)
        spec["settings"] = self.settings.to_dict()
        return spec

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

    # ----------------------------------------------------------------- parameters
    @property
    def parameter_info(self) -> list[dict]:
        out = []
        for name, (desc, unit, typ, lo, hi, _) in TUNABLE.items():
            out.append({"name": name, "value": getattr(self.settings, name),
                        "description": desc, "unit": unit, "type": typ, "min": lo, "max": hi})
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
    def reset(self) -> None:
        """Back to ``t = 0`` with zero filter states and no decision."""
        B, q = self.batch, len(self.surface_names)
        d = self._cache[self.step_size]
        n, nf, my = self.model.n_states, len(self.bank.filters), self.model.n_outputs
        p = d.vmax + 1
        nan = np.full(B, np.nan)
        self._s = {
            "t": np.zeros(B), "z": np.zeros((B, nf * n)), "Sa": np.zeros((B, q)),
            "Sp": np.zeros((B, q)), "Sr": np.zeros((B, nf)), "Su": np.zeros(B),
            "alarm_time": np.zeros((B, q)), "detected": np.zeros(B, bool),
            "detection_time": nan.copy(), "cand": np.zeros(B, int), "cand_time": np.zeros(B),
            "isolated": np.zeros(B, int), "isolation_time": nan.copy(),
            "e_ref": np.zeros((B, n)), "Q": np.zeros((B, n, d.vmax)), "H": np.zeros((B, p, p)),
            "g": np.zeros((B, p)), "rr": np.zeros(B), "N": np.zeros(B, int),
            "r_df": np.zeros((B, my)), "est_time": np.zeros(B),
        }

    def get_state(self) -> bytes:
        """The complete internal state (and tunable settings) as bytes (npz, no pickle)."""
        buf = io.BytesIO()
        arrays = {k: self._s[k] for k in _STATE_FIELDS}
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
        for k in _STATE_FIELDS:
            if new[k].shape != self._s[k].shape:
                raise KernelInputError(f"kernel state field {k!r} has shape {new[k].shape}, this "
                                       f"kernel needs {self._s[k].shape}")
        self._s = new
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
            designs = design_bank(self.model, self.bank, h=h)
            d = _Discretisation(self.model, self.bank, h, [x.A for x in designs],
                                [x.L for x in designs])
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
        u = self._vector(u, self.model.n_inputs, "u", self.input_names)
        y = self._vector(y, self.model.n_outputs, "y", self.output_names)
        o = self.step_batch(u[None], y[None], h, _checked=True)
        return StepOutput(*(v[0] for v in (o.time, o.residual, o.residual_coordinate,
                                           o.residual_measure, o.threshold, o.alarm, o.purity,
                                           o.input_measure, o.fault_detected, o.detection_time,
                                           o.isolated_surface, o.isolation_time,
                                           o.fault_degree, o.fault_degree_std,
                                           o.fault_degree_status, o.fault_degree_paper)))

    @staticmethod
    def _vector(v, n, name, names):
        try:
            a = np.asarray(v, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise KernelInputError(f"{name} must be numeric, got {v!r:.80}") from None
        if a.size != n:
            raise KernelInputError(f"{name} has {a.size} values, expected {n} ({', '.join(names)})")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            i = bad[0]
            raise KernelInputError(f"{name}[{i + 1}] ({names[i]}) is {a[i]}: inputs must be finite")
        return a

    def step_batch(self, U, Y, h, *, _checked=False) -> StepOutput:
        """One step of ``batch`` flights: ``U`` (batch, m_u), ``Y`` (batch, m_y)."""
        if not isinstance(h, (int, float, np.floating)) or isinstance(h, bool) \
                or not math.isfinite(h) or h <= 0:
            raise KernelInputError(f"step size h must be a positive finite number, got {h!r}")
        h = float(h)
        if not _checked:
            U = np.asarray(U, float)
            Y = np.asarray(Y, float)
            if U.shape != (self.batch, self.model.n_inputs) or Y.shape != (self.batch, self.model.n_outputs):
                raise KernelInputError(f"U must be {(self.batch, self.model.n_inputs)} and Y "
                                       f"{(self.batch, self.model.n_outputs)}, got {U.shape}, {Y.shape}")
            if not (np.all(np.isfinite(U)) and np.all(np.isfinite(Y))):
                raise KernelInputError("U and Y must be finite (NaN or inf found)")
        d = self._discretisation(h)
        s, st = self.settings, self._s
        sz, sr, sa, sp = d.slices
        out = np.concatenate([st["z"], U, Y], axis=1) @ d.MT
        r, a, p = out[:, sr], out[:, sa], out[:, sp]
        bw = math.exp(-h / s.window_time)
        bu = math.exp(-h / s.input_time_constant)
        # moving (exponentially weighted) mean squares
        Sa = bw * st["Sa"] + (1 - bw) * a * a
        Sp = bw * st["Sp"] + (1 - bw) * p * p
        Sr = bw * st["Sr"] + (1 - bw) * ((r * r) @ d.r_group)
        # excitation measure: inputs and (weighted) measured response, which is what
        # drives the residual of model error (ΔA x + ΔB u)
        Su = bu * st["Su"] + (1 - bu) * (np.einsum("bi,bi->b", U, U)
                                         + s.state_weight * np.einsum("bi,bi->b", Y, Y))
        measure = np.sqrt(Sa)
        ubar = np.sqrt(Su)
        if s.threshold_mode == 0:
            thr = s.threshold_scale * (self._T0 + self._k * ubar[:, None])
        else:
            thr = np.broadcast_to(s.threshold_scale * self._fixed, measure.shape)
        tol = 1e-9 * h
        alarm_time = np.where(measure > thr, st["alarm_time"] + h, 0.0)
        alarm = alarm_time >= s.persistence_time - tol
        t = st["t"]
        any_alarm = alarm.any(axis=1)
        new_det = any_alarm & ~st["detected"]
        detected = st["detected"] | any_alarm
        detection_time = np.where(new_det, t, st["detection_time"])
        # purity: windowed energy along the surface's direction over the filter's energy,
        # with the sensor-noise share of each removed (noise spreads over all m outputs
        # and would otherwise hold purity below 1 for a small fault in gentle flight)
        along = np.maximum(Sp - self._noise_p, 0.0)
        purity = along / np.maximum(np.maximum(Sr[:, d.surface_filter] - self._noise_r, along),
                                    1e-300)  # in [0, 1]
        score = np.where(alarm, purity, -1.0)
        best = np.argmax(score, axis=1)
        best_score = score[np.arange(self.batch), best]
        cand = np.where(best_score >= s.min_purity, best + 1, 0)
        cand_time = np.where(cand > 0, np.where(cand == st["cand"], st["cand_time"] + h, h), 0.0)
        new_iso = (st["isolated"] == 0) & (cand > 0) & (cand_time >= s.isolation_confirm_time - tol)
        isolated = np.where(new_iso, cand, st["isolated"])
        isolation_time = np.where(new_iso, t, st["isolation_time"])

        q = len(self.surface_names)
        degree = np.full((self.batch, q), np.nan)
        degree_std = np.full((self.batch, q), np.nan)
        status = np.zeros((self.batch, q), dtype=int)
        paper = np.full((self.batch, q), np.nan)
        new = dict(st)
        new.update(t=t + h, z=out[:, sz], Sa=Sa, Sp=Sp, Sr=Sr, Su=Su, alarm_time=alarm_time,
                   detected=detected, detection_time=detection_time, cand=cand,
                   cand_time=cand_time, isolated=isolated, isolation_time=isolation_time)
        active = np.flatnonzero(isolated > 0)
        if active.size:
            self._estimate(d, new, active, new_iso, r, U, h, degree, degree_std, status, paper)
        self._s = new
        return StepOutput(t, r, a, measure, thr, alarm, purity, ubar, detected, detection_time,
                          isolated, isolation_time, degree, degree_std, status, paper)

    def _estimate(self, d, st, act, new_iso, r, U, h, degree, degree_std, status, paper):
        """Corrected fault-degree estimator (seed section 4, with the free response).

        After isolation at ``t_df`` the error of the isolated surface's filter is
        ``e_k = G^(k-k_df) e_df + Z e_ref,k`` with the reference system
        ``e_ref,k+1 = G e_ref,k - γ_i u_i,k``, ``e_ref,df = 0`` (seed eq. 19, sign chosen so
        that ``Z`` enters positively), and ``e_df ∈ T_i`` (the fault's detection space).
        So ``r_k = C G^(k-k_df) T_i a + Z C e_ref,k``: linear in the unknowns ``(a, Z)``,
        solved by whitened least squares over the growing window since ``t_df``.  The seed
        drops the free response ``C G^(k-k_df) e_df``; its eq. 20 is reported beside it.
        """
        s = self.settings
        # whole batch active (always so for the FMU once isolated): work on views in place
        idx = slice(None) if act.size == self.batch else act
        surf = st["isolated"][idx] - 1
        fresh = new_iso[idx]
        jf = d.surface_filter[surf]
        my = d.my
        r_own = r.reshape(r.shape[0], -1, my)[act, jf]  # (A, my)
        arrays = {k: st[k][idx] if act.size == self.batch else st[k][act]
                  for k in ("e_ref", "Q", "H", "g", "rr", "N", "r_df", "est_time")}
        if act.size == self.batch:  # views: copy once so the previous state stays intact
            arrays = {k: v.copy() for k, v in arrays.items()}
        e_ref, Q, H, g = arrays["e_ref"], arrays["Q"], arrays["H"], arrays["g"]
        rr, N, r_df, est_time = arrays["rr"], arrays["N"], arrays["r_df"], arrays["est_time"]
        if fresh.any():
            e_ref[fresh] = 0.0
            Q[fresh] = d.T[surf[fresh]]
            H[fresh], g[fresh], rr[fresh], N[fresh] = 0.0, 0.0, 0.0, 0
            r_df[fresh] = r_own[fresh]
            est_time[fresh] = 0.0
        w = self._whiten
        C = d.C
        ref = e_ref @ C.T  # (A, my)
        phi = np.concatenate([C @ Q, ref[:, :, None]], axis=2) * w[None, :, None]
        rw = r_own * w
        phiT = phi.transpose(0, 2, 1)
        H += phiT @ phi
        g += (phiT @ rw[:, :, None])[:, :, 0]
        rr += (rw * rw).sum(axis=1)
        N += 1
        # paper eq. 20 (reference residual ‖C e_ref‖; the sign is lost in the norm)
        ref_norm = np.sqrt((ref * ref).sum(axis=1))
        diff = r_own - r_df
        with np.errstate(divide="ignore", invalid="ignore"):
            zp = np.where(ref_norm > 0, np.sqrt((diff * diff).sum(axis=1)) / ref_norm, np.nan)
        # propagate reference and free response to the next step
        G = d.G[surf]
        e_ref[:] = (G @ e_ref[:, :, None])[:, :, 0] - d.gamma[surf] * U[act, d.input_index[surf]][:, None]
        Q[:] = G @ Q
        # normal equations; padded columns of Q (lower detection orders) get a unit diagonal
        Hs = H
        if d.mixed_orders:
            Hs = H.copy()
            pad = np.arange(d.vmax)[None] >= d.orders[surf][:, None]
            k = np.arange(d.vmax)
            Hs[:, k, k] += pad
            p_eff = d.orders[surf] + 1
        else:
            p_eff = d.vmax + 1
        dof = N * my - p_eff
        # well posed when the regressors are not collinear: det(H) / Π diag(H) measures it
        diag = np.diagonal(Hs, axis1=1, axis2=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            colin = np.linalg.det(Hs) / np.prod(diag, axis=1)
        ok = (dof > 0) & (colin > 1e-10)
        zhat = np.full(surf.size, np.nan)
        zstd = np.full(surf.size, np.nan)
        if ok.any():
            Hinv = np.linalg.inv(Hs[ok])
            theta = (Hinv @ g[ok][:, :, None])[:, :, 0]
            sigma2 = np.maximum(rr[ok] - (theta * g[ok]).sum(axis=1), 0.0) / dof[ok]
            zhat[ok] = theta[:, -1]
            zstd[ok] = np.sqrt(sigma2 * Hinv[:, -1, -1])
        est_time += h
        stat = np.full(surf.size, DEGREE_ESTIMATING)
        valid = ok & (est_time >= s.degree_min_time - 1e-9 * h) & (zstd <= s.degree_std_gate)
        stat[valid] = np.where((zhat[valid] >= 0) & (zhat[valid] <= 1), DEGREE_VALID,
                               DEGREE_OUT_OF_RANGE)
        degree[act, surf] = zhat
        degree_std[act, surf] = zstd
        status[act, surf] = stat
        paper[act, surf] = zp
        for k, v in arrays.items():
            if act.size == self.batch:
                st[k] = v
            else:
                full = st[k].copy()
                full[act] = v
                st[k] = full
