"""The runtime kernel: exact sampled-data filter bank, residual evaluation, adaptive
threshold, isolation and fault-degree estimation, vectorised over a batch of flights.

One kernel serves the FMU (batch of 1), the in-process reference simulation and the
Monte-Carlo batch engine; it knows nothing of FMI.  The pieces: :mod:`.spec` (the design
as data, and its matrices per step size), :mod:`.evaluation` (measures, threshold,
alarms, isolation), :mod:`.estimator` (fault degree), :mod:`.state` (state bytes).

Timing: ``step(u_k, y_k, h)`` consumes the inputs held over ``[t_k, t_k + h)`` and the
measurement ``y_k = y(t_k)``, computes the residual ``r_k = y_k - C xh_k - D u_k`` of
every filter, evaluates it, and propagates the filters to ``t_{k+1}`` with the exact
zero-order-hold model.  The outputs therefore refer to ``t_k`` (``StepOutput.time``).

Invalid samples: a ``u`` or ``y`` value outside its signal's plausible range (the model's
``min``/``max``), and a step whose new state would not be finite, are never used.
:meth:`DetectorKernel.step` raises :class:`KernelInputError` and leaves the state (and
the clock) unchanged; :meth:`DetectorKernel.step_batch` keeps the previous state of that
flight and flags it in ``StepOutput.rejected``.
"""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..bank import FilterBank, bank_from_dict, design_bank
from ..errors import KernelInputError
from ..model import zoh, LinearModel, model_from_dict
from . import evaluation as evl
from .estimator import (DEGREE_ESTIMATING, DEGREE_NONE, DEGREE_OUT_OF_RANGE, DEGREE_VALID,
                        EstimatorLayout, EstimatorState, estimate, step_matrices, predict_regressors)
from . import diagnosis as dgn
from .latency import ActuatorLine, DelayLine
from .settings import DIAGNOSIS_STRUCTURE, TUNABLE, DetectorSettings
from .spec import SPEC_FORMAT, Discretisation, build_spec, read_spec
from .state import FieldSpec, dump_state, load_state

__all__ = ["DetectorKernel", "StepOutput", "build_spec", "SPEC_FORMAT", "CACHE_SIZE",
           "DEGREE_NONE", "DEGREE_ESTIMATING", "DEGREE_VALID", "DEGREE_OUT_OF_RANGE"]

#: Step sizes whose discretisation (and step constants) a kernel keeps; the design step
#: is always kept.  A master that changes ``h`` every step pays one bank design per new
#: step size; memory stays bounded.
CACHE_SIZE = 8

#: A step within this relative distance of a known one is that step (see
#: :meth:`DetectorKernel._discretisation`).
SNAP_TOLERANCE = 1e-9
#: A new step within this relative distance of a designed one keeps that design's gains
#: over the exact model of the new step (see ``DetectorKernel._discretisation``).
REUSE_TOLERANCE = 0.02
#: Most samples a restored state's diagnosis windows may count (2^30: 124 days at 10 ms;
#: the native FMU counts them in a C int).
MAX_STATE_AGE = 2 ** 30


@dataclass(eq=False, slots=True)
class StepOutput:
    """Everything the kernel decides at one step (a new object every step; the kernel
    never reads one back, so changing it changes nothing in the kernel).

    In :meth:`DetectorKernel.step_batch` every field has a leading batch axis (``(B,)``
    for the per-flight scalars); in :meth:`DetectorKernel.step` there is none and the
    per-flight scalars are numpy scalars.

    Attributes
    ----------
    time : float
        ``t_k``, the time the residual refers to.
    residual : ndarray, (R,)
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
        The diagnosis has named a fault (single, double or ambiguous) at least once
        (latched).
    detection_time : float
        When it first did; nan before.
    isolated_surface : int
        0 = none, ``k`` = ``surface_names[k-1]``: the damaged surface while ``diagnosis``
        is a single fault, else 0.
    isolation_time : float
        When the standing diagnosis was adopted, while it is a single fault; nan otherwise.
    diagnosis : int
        0 nominal, 1 single fault, 2 double fault, 3 ambiguous, 4 model mismatch
        (:mod:`.diagnosis`).
    damaged : ndarray of bool, (q,)
        The surfaces of a single or double fault.
    candidate : ndarray of bool, (q,)
        The surfaces of the hypotheses that an ambiguous diagnosis cannot tell apart.
    fault_degree : ndarray, (q,)
        Generalised least-squares estimate of ``Z`` for every damaged surface (nan
        elsewhere); never clipped.
    fault_degree_std : ndarray, (q,)
        Its standard error from the known noise model.
    fault_degree_status : ndarray of int, (q,)
        0 not estimating, 1 estimating (not enough data yet), 2 valid, 3 valid
        but outside [0, 1] (the data contradict the damage model).
    detectable_degree : ndarray, (q,)
        The smallest damage of each surface that the diagnosis windows' data would reveal
        (:func:`~.diagnosis.detectable_degrees`), held between evaluations; nan while no
        evaluated window has moved the surface.  A nominal diagnosis says nothing of a
        surface's damage below it.
    fault_degree_paper : ndarray, (q,)
        The seed's eq. 20, ``‖r(t) - r(t_df)‖ / ‖r_ref(t)‖``, for the surface the seed's
        latched isolation chose (see ``seed_isolated_surface``), for comparison.
    seed_isolated_surface : int
        The seed's latch-once isolation by residual direction and purity (diagnostic).
    diagnosis_score, diagnosis_fit : float
        The diagnosis's best admissible score and the normalised residual of its outcome
        at a step that evaluates the windows (nan at the others): what the thresholds
        ``diagnosis_threshold`` and ``consistency_budget`` are compared with.
    bank_input, bank_output, bank_correction : ndarray, (m_u,), (m_y,), (n,) (from
        :meth:`DetectorKernel.step_batch` (B, ...))
        What the bank took this step: the modelled surface positions (the inputs when
        they are positions), the measurements aligned for the declared latency, and what
        the airframe's exact input term adds to ``Γ δ`` (actuators; 0 otherwise): what
        checks beside the bank, such as the u/y pairing check, are fed (their own
        arrays, never the caller's; nan for a rejected flight).
    rejected : bool
        :meth:`DetectorKernel.step_batch` only: the flight's sample was out of its
        plausible range or its step would have made the state non-finite, so its state
        was kept.  Its evaluated signals (residuals, measures, threshold, purity,
        ``input_measure``, fault degree) are nan, its alarms False, status 0, and its
        latched decisions those before the step.  Always False from :meth:`step`, which
        raises instead.
    """

    time: float | np.ndarray
    residual: np.ndarray
    residual_coordinate: np.ndarray
    residual_measure: np.ndarray
    threshold: np.ndarray
    alarm: np.ndarray
    purity: np.ndarray
    input_measure: float | np.ndarray
    fault_detected: bool | np.ndarray
    detection_time: float | np.ndarray
    isolated_surface: int | np.ndarray
    isolation_time: float | np.ndarray
    fault_degree: np.ndarray
    fault_degree_std: np.ndarray
    fault_degree_status: np.ndarray
    fault_degree_paper: np.ndarray
    diagnosis: int | np.ndarray = 0
    damaged: np.ndarray | None = None
    candidate: np.ndarray | None = None
    seed_isolated_surface: int | np.ndarray = 0
    diagnosis_score: float | np.ndarray = np.nan
    diagnosis_fit: float | np.ndarray = np.nan
    detectable_degree: np.ndarray | None = None
    bank_input: np.ndarray | None = None
    bank_output: np.ndarray | None = None
    bank_correction: np.ndarray | None = None
    rejected: bool | np.ndarray = False


class KernelState:
    """The state of a batch between steps (arrays with a leading batch axis).

    Attributes
    ----------
    t, t_comp : ndarray, (B,)
        Clock (a compensated sum of the steps) and its Kahan compensation.
    z : ndarray, (B, nf n)
        Filter states, all filters stacked.
    S : ndarray, (B, 2q+nf+1)
        Moving mean squares ``[Sa, Su, Sp, Sr]`` (:class:`~.evaluation.Evaluation`).
    alarm_time : ndarray, (B, q)
    detected : ndarray of bool, (B,)
    detection_time : ndarray, (B,)
    cand, isolated : ndarray of int, (B,)
    cand_time, isolation_time : ndarray, (B,)
    est : EstimatorState
    dg : DiagnosisState
    delay : ndarray, (B, L, m_u + m_y)
        The delay line aligning ``u`` and ``y`` (:class:`~.latency.DelayLine`).
    act : ndarray, (B, n_a)
        The actuators' states when the inputs are commands (:class:`~.latency.ActuatorLine`).
    """

    __slots__ = ("t", "t_comp", "z", "S", "alarm_time", "detected", "detection_time", "cand",
                 "cand_time", "isolated", "isolation_time", "est", "dg", "delay", "act")

    def __init__(self, t, t_comp, z, S, alarm_time, detected, detection_time, cand,
                 cand_time, isolated, isolation_time, est, dg, delay, act):
        self.t, self.t_comp, self.z, self.S = t, t_comp, z, S
        self.alarm_time, self.detected, self.detection_time = alarm_time, detected, detection_time
        self.cand, self.cand_time = cand, cand_time
        self.isolated, self.isolation_time, self.est = isolated, isolation_time, est
        self.dg, self.delay, self.act = dg, delay, act


#: State fields of :meth:`DetectorKernel.get_state` kept as they are in :class:`KernelState`.
_PLAIN_FIELDS = ("t", "t_comp", "z", "alarm_time", "detected", "detection_time", "cand",
                 "cand_time", "isolated", "isolation_time", "delay", "act")
#: Every documented state field, in the order of the state bytes.
_STATE_FIELDS = ("t", "t_comp", "z", "Sa", "Sp", "Sr", "Su", "alarm_time", "detected",
                 "detection_time", "cand", "cand_time", "isolated", "isolation_time", "e_ref",
                 "Q", "H", "g", "rr", "N", "r_df", "est_time", "delay", "act") + tuple(
                     f"dg_{k}" for k in dgn.DiagnosisState.__slots__)


class _Context:
    """Constants of a step for one step size and the current settings."""

    __slots__ = ("h", "d", "lay", "ev", "dm", "act", "_Mk", "_whiten")

    def __init__(self, h: float, d: Discretisation, lay: EstimatorLayout, ev: evl.Evaluation,
                 whiten, dm: dgn.DiagnosisModel, act: ActuatorLine | None):
        self.h, self.d, self.lay, self.ev, self._Mk, self._whiten = h, d, lay, ev, None, whiten
        self.dm, self.act = dm, act

    @property
    def Mk(self):
        """The estimator's step matrices (built on first use: most steps never need them)."""
        if self._Mk is None:
            self._Mk = step_matrices(self.d, self._whiten, self.lay)
        return self._Mk


class _LRU(OrderedDict):
    """A mapping that keeps its ``capacity`` most recently used entries and its pinned
    key (the design step)."""

    def __init__(self, capacity: int, pinned=None):
        super().__init__()
        self.capacity, self.pinned = capacity, pinned

    def get(self, key, default=None):
        value = super().get(key, default)
        if value is not default:
            self.move_to_end(key)
        return value

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > self.capacity:
            oldest = next(k for k in self if k != self.pinned)
            del self[oldest]


class _Step:
    """A step's result before it is committed: the new state, one finiteness checksum
    per flight (the sum of its new state values: not finite means a numerical failure),
    and the values of :class:`StepOutput`."""

    __slots__ = ("state", "checksum", "t", "r", "a", "m", "det", "iso", "degree", "status",
                 "dg", "settings", "bank_u", "bank_y", "bank_c")

    def __init__(self, state, checksum, t, r, a, m, det, iso, degree, status, dg, settings,
                 bank_u, bank_y, bank_c):
        self.state, self.checksum, self.t, self.r, self.a = state, checksum, t, r, a
        self.m, self.det, self.iso, self.degree, self.status = m, det, iso, degree, status
        self.dg, self.settings, self.bank_u, self.bank_y = dg, settings, bank_u, bank_y
        self.bank_c = bank_c

    def output(self, b=..., rejected=False) -> StepOutput:
        """The :class:`StepOutput` of flight ``b`` (``...``: the whole batch)."""
        m, iso, paper, g = self.m, self.iso, self.degree[2], self.dg
        st = g.state
        single = g.code == dgn.DIAGNOSIS_SINGLE
        isolated = np.where(single, st.hyp, 0)  # hypotheses 1..q are the single surfaces
        return StepOutput(
            time=self.t[b], residual=self.r[b], residual_coordinate=self.a[b],
            residual_measure=m.measure[b], threshold=m.threshold[b], alarm=m.alarm[b],
            purity=m.purity[b], input_measure=m.input_measure[b],
            fault_detected=st.detected[b], detection_time=st.detection_time[b],
            isolated_surface=isolated[b],
            isolation_time=np.where(single, st.decided_time, np.nan)[b],
            fault_degree=g.degree[b], fault_degree_std=g.std[b],
            fault_degree_status=_degree_status(g, self.settings)[b],
            fault_degree_paper=paper[b], diagnosis=g.code[b], damaged=g.damaged[b],
            candidate=g.candidate[b], seed_isolated_surface=iso.isolated[b],
            diagnosis_score=_or_nan(g.score, g.code)[b], diagnosis_fit=_or_nan(g.fit, g.code)[b],
            detectable_degree=g.detectable[b],
            bank_input=self.bank_u[b], bank_output=self.bank_y[b],
            bank_correction=self.bank_c[b], rejected=rejected)


def _or_nan(a, like):
    return np.full(like.shape, np.nan) if a is None else a


#: A damaged surface's degree is valid only once it is this many standard errors above 0:
#: an estimate consistent with no damage (a revision's first moments) is not a valid one.
DEGREE_SIGNIFICANCE = 2.0


def _degree_status(g, s):
    """``fault_degree_status`` of every surface from the diagnosis step ``g``: valid once
    the standard error is below the gate and the damage is established (the degree at
    least :data:`DEGREE_SIGNIFICANCE` standard errors above 0); outside [0, 1] with that
    precision, out of range; estimating otherwise."""
    precise = (g.std <= s.degree_std_gate) & (g.est_time >= s.degree_min_time)[:, None]
    inside = (g.degree >= 0) & (g.degree <= 1)
    established = g.degree >= DEGREE_SIGNIFICANCE * g.std
    status = np.where(precise, np.where(inside, np.where(established, DEGREE_VALID,
                                                         DEGREE_ESTIMATING),
                                        DEGREE_OUT_OF_RANGE), DEGREE_ESTIMATING)
    return np.where(g.damaged, status, DEGREE_NONE)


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
        h, Phis, Ls = read_spec(spec)
        self.spec = spec
        self.model = model_from_dict(spec["model"])
        self.bank = bank_from_dict(spec["bank"])
        self.settings = DetectorSettings.from_dict(spec["settings"])
        self.settings.validate(len(self.bank.surfaces), self.model.n_outputs,
                               len(self.bank.filters))
        # the bank is designed on the airframe; with commands the actuators run open loop
        self._bank_model = self.model.aircraft_model()
        self._actuated = self._bank_model is not self.model
        if not (isinstance(batch, int) and not isinstance(batch, bool) and batch >= 1):
            raise KernelInputError(f"batch must be a positive integer, got {batch!r}")
        self.batch = batch
        self.step_size = h
        #: False skips the hypothesis-tested diagnosis (its outputs stay nominal): for runs
        #: that read only the seed's residuals, measures and thresholds (the threshold
        #: calibration), which do not depend on it.
        self.diagnosis_enabled = True
        self._cache = _LRU(CACHE_SIZE, pinned=h)  # step size -> Discretisation
        self._cache[h] = d = Discretisation(self._bank_model, self.bank, h, Phis, Ls)
        m = self.model
        self.input_names, self.input_units = m.input_names, [s.unit for s in m.inputs]
        self.output_names, self.output_units = m.output_names, [s.unit for s in m.outputs]
        self.surface_names = self.bank.surfaces
        self.residual_names = [f"{f.name}.{o}" for f in self.bank.filters for o in m.output_names]
        self.residual_units = [s.unit for _ in self.bank.filters for s in m.outputs]
        signals = list(m.inputs) + list(m.outputs)
        self._lo = np.array([s.min for s in signals], float)  # plausible range of [u, y]
        self._hi = np.array([s.max for s in signals], float)
        self._lo_uy = np.split(self._lo, [m.n_inputs])
        self._hi_uy = np.split(self._hi, [m.n_inputs])
        self._surface_filter = d.surface_filter
        self._layout = EstimatorLayout(self._bank_model.n_states, m.n_inputs, d.R, m.n_outputs,
                                       d.vmax)
        self._delay = DelayLine(_delay_steps(m, h), m.n_inputs)
        self._S = evl.MeanSquareLayout(d.q, d.nf)
        self._constants()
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
        h = _step_size(h)  # named as the kernel's input, before any design work
        return cls(json.loads(json.dumps(build_spec(model, bank, settings, h))), batch)

    def _constants(self):
        """Read-only per-batch constants: output templates and the values of the
        isolation state on steps without a search (never written to)."""
        B, q = self.batch, len(self.surface_names)
        self._rows = np.arange(B)
        self._nan_degree = np.full((3, B, q), np.nan)
        self._zero_status = np.zeros((B, q), dtype=int)
        self._zero_int = np.zeros(B, dtype=int)
        self._zero_float = np.zeros(B)
        self._no_flight = np.zeros(B, dtype=bool)
        for a in (self._nan_degree, self._zero_status, self._zero_int, self._zero_float,
                  self._no_flight):
            a.setflags(write=False)

    def _set_arrays(self):
        """The settings as arrays; drops the step constants built for the old ones."""
        m = self.model
        self._arrays = evl.SettingsArrays(self.settings, self._surface_filter,
                                          len(self.bank.filters), m.n_outputs)
        self._contexts = _LRU(CACHE_SIZE)  # step size -> _Context
        self._last_context = None

    # ----------------------------------------------------------------- parameters
    @property
    def parameter_info(self) -> list[dict]:
        """Every scalar setting as the FMU declares it: dicts with keys ``name, value,
        description, unit, type, min, max, tunable``."""
        out = []
        for name, p in TUNABLE.items():
            desc = p.description
            if p.calibrated:
                desc += (" (the thresholds were calibrated for its value: change it only "
                         "before initialisation and recalibrate)")
            out.append({"name": name, "value": getattr(self.settings, name),
                        "description": desc, "unit": p.unit, "type": p.type, "min": p.min,
                        "max": p.max, "tunable": p.tunable})
        return out

    def set_parameter(self, name: str, value) -> None:
        """Change a scalar setting (see :data:`~fdf_fmu.runtime.settings.TUNABLE`).

        A setting of :data:`~fdf_fmu.runtime.settings.DIAGNOSIS_STRUCTURE` (the
        diagnosis's windows, nuisances or observer) starts the diagnosis afresh before
        the first step (and after :meth:`reset`); later a new value is refused with
        :class:`KernelInputError` and nothing changes."""
        old = self.settings
        new = old.with_value(name, value)
        structural = name in DIAGNOSIS_STRUCTURE and getattr(new, name) != getattr(old, name)
        if structural and np.any(self._state.t != 0):
            raise KernelInputError(f"{name} = {value!r} changes the diagnosis's windows, "
                                   f"nuisances or observer (built with {getattr(old, name)!r}): "
                                   "set it before the first step or after reset(); the setting "
                                   "is unchanged")
        self.settings = new
        self._set_arrays()
        if not structural:
            return
        try:
            fresh = dgn.DiagnosisState.zeros(self.batch, self._context(self.step_size).dm)
        except KernelInputError:
            self.settings = old
            self._set_arrays()
            raise
        st = self._state
        self._state = KernelState(**{k: getattr(st, k) for k in KernelState.__slots__
                                     if k != "dg"}, dg=fresh)

    # ----------------------------------------------------------------- state
    def reset(self) -> None:
        """Back to ``t = 0`` with zero filter states and no decision."""
        self._window_evidence = None
        B, q = self.batch, len(self.surface_names)
        d = self._cache[self.step_size]
        nan = np.full(B, np.nan)
        self._state = KernelState(
            t=np.zeros(B), t_comp=np.zeros(B), z=np.zeros((B, d.nf * d.n)),
            S=np.zeros((B, self._S.width)), alarm_time=np.zeros((B, q)),
            detected=np.zeros(B, bool), detection_time=nan.copy(), cand=np.zeros(B, int),
            cand_time=np.zeros(B), isolated=np.zeros(B, int), isolation_time=nan.copy(),
            est=EstimatorState.zeros(B, self._layout),
            dg=dgn.DiagnosisState.zeros(B, self._context(self.step_size).dm),
            delay=self._delay.zeros(B, self.model.n_inputs + self.model.n_outputs),
            act=np.zeros((B, self.model.n_states - self._bank_model.n_states)))

    def _fields(self) -> dict:
        """The documented state fields (contiguous copies)."""
        st, lay = self._state, self._S
        out = {k: getattr(st, k) for k in _PLAIN_FIELDS}
        S = st.S
        out.update(Sa=S[:, lay.Sa], Su=S[:, lay.Su], Sp=S[:, lay.Sp], Sr=S[:, lay.Sr])
        out.update(st.est.fields(self._layout, self.model.n_outputs))
        out.update(st.dg.fields())
        return {k: np.array(out[k], order="C") for k in _STATE_FIELDS}

    def _field_specs(self) -> dict:
        """dtype and shape of every state field for this kernel."""
        return {k: FieldSpec(a.dtype, a.shape) for k, a in self._fields().items()}

    def get_state(self) -> bytes:
        """The complete internal state (and the settings) as bytes (npz, no pickle)."""
        return dump_state(self._fields(), self.settings.to_dict())

    def set_state(self, state: bytes) -> None:
        """Restore a state from :meth:`get_state` exactly.

        Raises
        ------
        KernelInputError
            The bytes are not a state of this kernel, or a field is out of its range (the
            message names the field and the value); the current state is then kept.
        """
        fields, settings = load_state(state, self._field_specs(), self._structure_differences)
        settings = DetectorSettings.from_dict(settings)
        settings.validate(len(self.surface_names), self.model.n_outputs, len(self.bank.filters))
        _check_fields(fields, len(self.surface_names))
        old = self.settings
        self.settings = settings  # the windows the state's ages count in are its settings'
        self._set_arrays()
        try:
            _check_window_ages(fields["dg_age"], self._context(self.step_size).dm)
            S = np.zeros((self.batch, self._S.width))
            lay = self._S
            S[:, lay.Sa], S[:, lay.Su], S[:, lay.Sp], S[:, lay.Sr] = (
                fields["Sa"], fields["Su"], fields["Sp"], fields["Sr"])
            self._state = KernelState(S=S, est=EstimatorState.from_fields(
                fields, self._layout, self.model.n_outputs),
                dg=dgn.DiagnosisState.from_fields(fields),
                **{k: fields[k] for k in _PLAIN_FIELDS})
        except KernelInputError:
            self.settings = old
            self._set_arrays()
            raise
        self._window_evidence = None

    def _structure_differences(self, saved: dict, field: str) -> str:
        """The settings of :data:`~fdf_fmu.runtime.settings.DIAGNOSIS_STRUCTURE` in which
        a state's ``saved`` settings differ from this kernel's (they fix the diagnosis
        fields' shapes), as a sentence to append to the message of ``field``; '' when
        none does or the field is not the diagnosis's."""
        if not isinstance(saved, dict) or not field.startswith("dg_"):
            return ""
        diff = [f"{k} = {saved[k]!r:.40} (this kernel: {getattr(self.settings, k)!r})"
                for k in DIAGNOSIS_STRUCTURE
                if k in saved and saved[k] != getattr(self.settings, k)]
        if not diff:
            return ""
        return ("; the state was saved with " + ", ".join(diff) + ", which shape the "
                "diagnosis's state: set them so before restoring it")

    # ----------------------------------------------------------------- step sizes
    def observer_matrices(self, h: float):
        """``(Φ, Γ, L)`` for step ``h``: the sampled model and the first filter's gain
        (a stable observer of the plant, for checks beside the bank such as
        :class:`~fdf_fmu.runtime.alignment.AlignmentMonitor`)."""
        d = self._context(_step_size(h)).d
        return d.Phi, d.Gam, d.Ls[0]

    @property
    def window_evidence(self) -> "dgn.WindowEvidence | None":
        """Every diagnosis window as the last evaluation saw it, the windows it then
        restarted included (:class:`~.diagnosis.WindowEvidence`, bank order; None before
        the first evaluation, after :meth:`reset` or a restored state; for
        calibration)."""
        return self._window_evidence

    def estimation_window_fits(self):
        """The estimation window's single-surface likelihood ratios and output energy
        (:func:`~.diagnosis.estimation_window_fits`, bank order; for calibration)."""
        return dgn.estimation_window_fits(self._context(self.step_size).dm, self._state.dg)

    @property
    def can_skip(self) -> bool:
        """Whether :meth:`skip` can predict over a sample: not with a declared
        measurement delay (the delay line would lose its alignment)."""
        return not self._delay.active

    @property
    def bank_model(self) -> LinearModel:
        """The model the bank runs on: the airframe (inputs are surface positions), which
        is the kernel's model unless its inputs are commands."""
        return self._bank_model

    @property
    def output_whitening(self):
        """``1 / noise std`` per output (ones when the settings give no noise)."""
        return self._arrays.whiten.copy()

    def output_directions(self, h: float | None = None):
        """Unit output directions ``d̂_i`` (q, m_y) of the surfaces and the filter of each,
        for step ``h`` (default: the design step)."""
        d = self._discretisation(self.step_size if h is None else _step_size(h))
        return d.directions.copy(), d.surface_filter.copy()

    def _discretisation(self, h: float) -> Discretisation:
        """The matrices for step ``h``: cached (:data:`CACHE_SIZE`), else built.

        A step within :data:`SNAP_TOLERANCE` (relative) of a known one is that step:
        importers that count time in integer nanoseconds hand over ``h ± 1 ulp``, and
        using ``Φ(h)`` for ``Φ(h ± δ)`` changes the result by ``‖A‖ δ``, round-off,
        whereas a fresh design would not (the left-eigenvector choice of a non-unique
        design is not continuous in ``h``).  A step within :data:`REUSE_TOLERANCE` of a
        designed one keeps its gains ``L`` over the exact discretisation ``Φ(h), Γ(h)``
        of the new step: the filters are still exact observers of the sampled plant
        (a fault-free residual stays at round-off), only their eigenstructure moves by
        O(Δh), and it costs a matrix exponential instead of a design.  Any other new
        step is designed exactly.
        """
        d = self._cache.get(h)
        if d is not None:
            return d
        known = list(self._cache.items())
        for hk, dk in known:
            if abs(h - hk) <= SNAP_TOLERANCE * hk:
                self._cache[h] = dk
                return dk
        # the nearest step whose gains were designed for it (reused gains are never
        # reused again from the step that borrowed them: no drift along a chain)
        near = min((dk for _, dk in known), key=lambda dk: abs(h - dk.design_h))
        try:
            if abs(h - near.design_h) <= REUSE_TOLERANCE * near.design_h:
                bm = self._bank_model
                Phi = zoh(bm.A, bm.B, h)[0]
                d = Discretisation(bm, self.bank, h, [Phi] * len(near.Ls), near.Ls)
                d.design_h = near.design_h
            else:
                designs = design_bank(self._bank_model, self.bank, h=h)
                d = Discretisation(self._bank_model, self.bank, h, [x.A for x in designs],
                                   [x.L for x in designs])
        except (ValueError, np.linalg.LinAlgError) as exc:  # DesignError is a ValueError
            raise KernelInputError(f"cannot re-discretise the filter bank for step size "
                                   f"h = {h!r}: {exc}") from None
        if d.vmax != self._cache[self.step_size].vmax:
            raise KernelInputError(f"step size {h!r} changes the sampled-data detection orders; "
                                   "it cannot continue this run")
        self._cache[h] = d
        return d

    def _context(self, h: float) -> _Context:
        """The step constants for ``h`` (the last one used is kept at hand: a master with
        a fixed step asks for the same every step)."""
        last = self._last_context
        if last is not None and last.h == h:
            return last
        ctx = self._contexts.get(h)
        if ctx is None:
            self._check_delay_step(h)
            d = self._discretisation(h)
            ev = evl.Evaluation(self.settings, self._arrays, d, h, self.batch)
            act = ActuatorLine(self.model, h) if self._actuated else None
            ctx = self._contexts[h] = _Context(h, d, self._layout, ev, self._arrays.whiten,
                                               self._diagnosis_model(h), act)
        self._last_context = ctx
        return ctx

    def _check_delay_step(self, h: float) -> None:
        """A declared measurement delay is a number of samples of the design step in the
        delay line: another step would silently change it into another delay."""
        h0 = self.step_size
        if not self._delay.active or abs(h - h0) <= SNAP_TOLERANCE * h0:
            return
        delays = ", ".join(f"{s.name} {d!r} s" for s, d in
                           zip(self.model.outputs, self.model.measurement_delays) if d > 0)
        raise KernelInputError(
            f"step size h = {h!r} s: with a declared measurement delay ({delays}) the "
            f"step must be the design step h = {h0!r} s (the delay line counts its "
            "samples; another step would change the delays)")

    def _diagnosis_model(self, h: float) -> dgn.DiagnosisModel:
        """The diagnosis constants for step ``h``.  Its windows are counted in steps of
        the design step (the state's shape must not change with ``h``)."""
        s, h0 = self.settings, self.step_size
        steps = lambda x: max(1, int(round(x / h0)))
        idx = [self.model.input_index(nm) for nm in self.surface_names]
        try:
            dm = dgn.DiagnosisModel(self.model, idx, h, 1.0 / self._arrays.whiten,
                                      s.turbulence_rms, s.turbulence_time,
                                      steps(s.diagnosis_window),
                                      steps(s.diagnosis_window_spacing),
                                      steps(s.diagnosis_min_window),
                                      steps(s.diagnosis_interval),
                                      bool(s.lag_nuisances), s.lag_nuisance_std,
                                      self._delay.D, s.actuator_nuisance_std,
                                      s.degree_model_uncertainty)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise KernelInputError(f"cannot build the diagnosis observer for step size "
                                   f"h = {h!r}: {exc}") from None
        if dm.window_steps < dm.min_steps:
            raise KernelInputError(
                f"diagnosis_window = {s.diagnosis_window!r} s is {dm.window_steps} step(s) of "
                f"{h0!r} s in whole blocks of diagnosis_interval, fewer than "
                f"diagnosis_min_window = {s.diagnosis_min_window!r} s ({dm.min_steps} steps): "
                "no window would ever be evaluated")
        if dm.n_windows > dgn.MAX_WINDOWS:
            raise KernelInputError(
                f"diagnosis_window / diagnosis_window_spacing = {s.diagnosis_window!r} / "
                f"{s.diagnosis_window_spacing!r} s gives {dm.n_windows} windows, over "
                f"{dgn.MAX_WINDOWS} (each holds a Gram matrix)")
        return dm

    # ----------------------------------------------------------------- stepping
    def _note_evidence(self, res: "_Step", rejected=None) -> None:
        """The windows' evidence of ``res`` (an evaluation step's) becomes the last one,
        without the ``rejected`` flights."""
        w = res.dg.windows
        if w is not None:
            self._window_evidence = w if rejected is None else w.without(rejected)

    def step(self, u, y, h) -> StepOutput:
        """One communication step of a single flight (batch of 1); see the module doc.

        Raises
        ------
        KernelInputError
            ``u`` or ``y`` has the wrong length, a non-finite value or a value outside its
            signal's plausible range; ``h`` is not a positive finite number; or the step
            would make the state non-finite (numerical failure).  The state, the clock
            included, is then unchanged.
        """
        if self.batch != 1:
            raise KernelInputError(f"step() is for batch 1; this kernel has batch {self.batch}, "
                                   "use step_batch()")
        x = self._sample(u, y)
        h = _step_size(h)
        nu = self.model.n_inputs
        res = self._advance(x[:, :nu], x[:, nu:], h)
        if not math.isfinite(res.checksum[0]):
            raise KernelInputError(f"numerical failure at t = {float(self._state.t[0])!r}: the "
                                   "step would make the filter state non-finite (u and y "
                                   "within range); the state is unchanged")
        self._state = res.state
        self._note_evidence(res)
        return res.output(0)

    def check_step(self, h) -> float:
        """``h`` as a step size this kernel can take, its constants prepared.

        Raises
        ------
        KernelInputError
            ``h`` is not a positive finite number, is another step than the design one
            under a declared measurement delay, or the bank cannot be re-discretised for
            it; nothing changes (a master may retry the step with another ``h``).
        """
        h = _step_size(h)
        self._context(h)
        return h

    def skip(self, u, h) -> None:
        """Advance over a step whose sample is not used (e.g. refused by :meth:`step`).

        The filters predict over the step without the measurement (zero innovation:
        ``xh' = Φ xh + Γ u``), the estimator's regressors take the same open-loop step
        (``e' = Φ e - γ_i Z u_i`` holds exactly for the error then), and the moving
        measures, alarm timers and decisions hold.  The next used sample therefore meets
        filters that are exactly where the plant is, as if the sample had never been
        taken, and the clock goes on with the master's.

        Parameters
        ----------
        u : array_like, (m_u,)
            The commands held over the step (finite, within their ranges): the caller's
            best knowledge, e.g. the last valid ones when the step's own are not.
        h : float

        Raises
        ------
        KernelInputError
            ``u`` or ``h`` is invalid, or the prediction would not be finite; nothing changes.
        """
        if self.batch != 1:
            raise KernelInputError("skip() is for batch 1")
        if self._delay.active:
            raise KernelInputError("a sample cannot be skipped with a declared measurement "
                                   "delay (the delay line would lose its alignment); the state "
                                   "is unchanged")
        u = _vector(u, self.model.n_inputs, "u", self.input_names)
        _check_finite(u, "u", self.input_names)
        self._check_range(np.concatenate((u, self._lo[u.size:])))  # u's ranges only
        ctx = self._context(_step_size(h))
        d, st = ctx.d, self._state
        ub, act = u, st.act  # the bank's inputs: positions
        if ctx.act is not None:
            pos, act = ctx.act.positions(st.act, u[None])
            ub = pos[0]
        z = st.z.reshape(d.nf, d.n) @ d.Phi.T + ub @ d.Gam.T
        if ctx.act is not None:  # the airframe's exact input term (ActuatorLine)
            z = z + ctx.act.correction(st.act, u[None])
        est = st.est
        if st.isolated[0]:
            est = predict_regressors(ctx, est, int(st.isolated[0]) - 1, ub)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(est.Z))):
            raise KernelInputError(f"numerical failure at t = {float(st.t[0])!r}: the "
                                   "prediction over the step is not finite; the state is "
                                   "unchanged")
        dt = h - st.t_comp
        t_next = st.t + dt
        self._state = KernelState(t_next, (t_next - st.t) - dt, z.reshape(1, -1), st.S,
                                  st.alarm_time, st.detected, st.detection_time, st.cand,
                                  st.cand_time, st.isolated, st.isolation_time, est,
                                  dgn.predict(ctx.dm, st.dg, u[None]), st.delay, act)

    def check_sample(self, u, y) -> None:
        """Check one sample as :meth:`step` would, stepping nothing.

        Raises
        ------
        KernelInputError
            Naming the first bad element: a wrong length, a non-finite value or a value
            outside its plausible range.
        """
        self._sample(u, y)

    def _sample(self, u, y):
        """``[u, y]`` as a (1, m_u + m_y) float array, checked: lengths, then finite,
        then within range (the message names the first bad element)."""
        nu = self.model.n_inputs
        # fast paths for what the FMU (lists) and the simulations (float arrays) pass
        if type(u) is list and type(y) is list and len(u) == nu:
            x = np.array(u + y)
        elif type(u) is np.ndarray and type(y) is np.ndarray and u.shape == (nu,) \
                and u.dtype == y.dtype == np.float64:
            x = np.concatenate((u, y))
        else:
            x = None
        if x is not None and x.dtype == np.float64 and x.shape == self._lo.shape:
            inside = (x >= self._lo) & (x <= self._hi)  # False for nan
            if np.count_nonzero(inside) == inside.size:
                return x[None]
        u = _vector(u, nu, "u", self.input_names)
        try:
            y = _vector(y, self.model.n_outputs, "y", self.output_names)
        except KernelInputError:  # u is checked first, as a whole
            _check_finite(u, "u", self.input_names)
            raise
        x = np.concatenate((u, y))[None]
        inside = (x >= self._lo) & (x <= self._hi)  # False for nan
        if np.count_nonzero(inside) != inside.size:
            _check_finite(u, "u", self.input_names)
            _check_finite(y, "y", self.output_names)
            self._check_range(x[0])
        return x

    def _check_range(self, x):
        """Raise naming the first element of ``x = [u, y]`` outside its plausible range."""
        nu = self.model.n_inputs
        for i in np.flatnonzero((x < self._lo) | (x > self._hi)):
            name, k = ("u", i) if i < nu else ("y", i - nu)
            names = self.input_names if i < nu else self.output_names
            raise KernelInputError(
                f"{name}[{k + 1}] ({names[k]}) is {float(x[i])!r}, outside its plausible "
                f"range [{float(self._lo[i])!r}, {float(self._hi[i])!r}]: the sample is "
                "refused, the state is "
                "unchanged")

    def step_batch(self, U, Y, h) -> StepOutput:
        """One step of ``batch`` flights: ``U`` (batch, m_u), ``Y`` (batch, m_y).

        A flight whose sample is outside its plausible range, or whose step would make its
        state non-finite, keeps its previous state and is flagged in
        ``StepOutput.rejected`` (the other flights step normally).

        Raises
        ------
        KernelInputError
            Wrong shapes, a NaN or inf anywhere, or a bad ``h`` (nothing is stepped).
        """
        h = _step_size(h)
        U = np.asarray(U, float)
        Y = np.asarray(Y, float)
        want_u, want_y = (self.batch, self.model.n_inputs), (self.batch, self.model.n_outputs)
        if U.shape != want_u or Y.shape != want_y:
            raise KernelInputError(f"U must be {want_u} and Y {want_y}, got {U.shape}, {Y.shape}")
        (lo_u, lo_y), (hi_u, hi_y) = self._lo_uy, self._hi_uy
        inside_u = (U >= lo_u) & (U <= hi_u)  # False for nan and inf
        inside_y = (Y >= lo_y) & (Y <= hi_y)
        outside = self._no_flight
        if np.count_nonzero(inside_u) + np.count_nonzero(inside_y) != U.size + Y.size:
            if not (np.all(np.isfinite(U)) and np.all(np.isfinite(Y))):
                raise KernelInputError("U and Y must be finite (NaN or inf found)")
            outside = ~(np.logical_and.reduce(inside_u, axis=1)
                        & np.logical_and.reduce(inside_y, axis=1))
            # never used: zeros keep the step's arithmetic finite
            U = np.where(outside[:, None], 0.0, U)
            Y = np.where(outside[:, None], 0.0, Y)
        res = self._advance(U, Y, h)
        rejected = outside | ~np.isfinite(res.checksum)
        self._note_evidence(res, rejected)
        if not rejected.any():
            self._state = res.state
            return res.output(rejected=rejected)
        prev = self._state
        self._state = _kept(prev, res.state, rejected)
        return _rejected_output(res, prev, rejected, self._context(h).dm.members)

    def _advance(self, U, Y, h) -> _Step:
        """The step on checked ``U``, ``Y``, ``h``; nothing is committed."""
        ctx = self._context(h)
        d, ev, st = ctx.d, ctx.ev, self._state
        delay = st.delay
        if self._delay.active:
            x, delay = self._delay.push(st.delay, np.concatenate((U, Y), axis=1))
            U, Y = x[:, :self.model.n_inputs], x[:, self.model.n_inputs:]
        Ub, act = U, st.act  # the bank's inputs: positions
        if ctx.act is not None:
            Ub, act = ctx.act.positions(st.act, U)
        lay = d.layout
        # [z', r, a, p, u, y] = [z, u, y] @ M^T; then every moving mean square at once
        out = np.concatenate((st.z, Ub, Y), axis=1) @ d.MTx
        corr = np.zeros((len(U), d.n))
        if ctx.act is not None:  # every filter's prediction: the airframe's exact input term
            corr = ctx.act.correction(st.act, U)
            out[:, lay.z] += np.tile(corr, d.nf)
        r = out[:, lay.r]
        m = evl.measures(ev, st.S, out[:, lay.tail], st.alarm_time, h)
        t = st.t
        det = evl.detect(m.alarm, st.detected, st.detection_time, t)
        searching = det.detected & (st.isolated == 0)
        if np.count_nonzero(searching):
            iso = evl.isolate(ev, m, searching, st, t, h)
        else:  # nothing detected yet, or already isolated (latched): no search
            iso = evl.Isolation(self._zero_int, self._zero_float, st.isolated,
                                st.isolation_time, self._no_flight)
        # finite iff z', r, a, p and S are (a sum that overflows counts as a failure too)
        checksum = np.add.reduce(out, axis=1)
        checksum += np.add.reduce(m.S, axis=1)
        degree, status, est = self._nan_degree, self._zero_status, st.est
        n_isolated = np.count_nonzero(iso.isolated)
        if n_isolated:
            e = estimate(ctx, st.est, iso.isolated, n_isolated, iso.new, r, Ub)
            degree, status = degree.copy(), status.copy()
            if isinstance(e.act, slice):  # every flight
                rows = self._rows
                checksum += e.checksum
            else:
                rows = e.act
                checksum[rows] += e.checksum
            degree[:, rows, e.surf] = (e.degree, e.std, e.paper)
            status[rows, e.surf] = e.status
            est = e.state
        dg = dgn.diagnose(ctx.dm, self.settings, st.dg, U, Y, t) if self.diagnosis_enabled \
            else dgn.idle(ctx.dm, st.dg)
        checksum += dg.checksum
        # the clock is a compensated (Kahan) sum of the steps, so t_k = k h stays exact to
        # round-off instead of drifting by an ulp per step (5.31 not 5.309999999999931)
        dt = h - st.t_comp
        t_next = t + dt
        new = KernelState(t_next, (t_next - t) - dt, out[:, lay.z], m.S, m.alarm_time,
                          det.detected, det.detection_time, iso.cand, iso.cand_time,
                          iso.isolated, iso.isolation_time, est, dg.state, delay, act)
        # what the bank took, in arrays of its own (without latency or actuators U and Y
        # are the caller's)
        return _Step(new, checksum, t, r, out[:, lay.a], m, det, iso, degree, status, dg,
                     self.settings, np.array(Ub), np.array(Y), corr)


def _kept(prev: KernelState, new: KernelState, keep) -> KernelState:
    """``new`` with the flights ``keep`` back at their ``prev`` state."""
    def pick(a, b):
        k = keep.reshape((-1,) + (1,) * (a.ndim - 1))
        return np.where(k, a, b)
    fields = {k: pick(getattr(prev, k), getattr(new, k))
              for k in KernelState.__slots__ if k not in ("est", "dg")}
    pe, ne = prev.est, new.est
    est = EstimatorState(pick(pe.Z, ne.Z), pick(pe.Haug, ne.Haug), pick(pe.cnt, ne.cnt))
    return KernelState(est=est, dg=prev.dg.kept(new.dg, keep), **fields)


def _rejected_output(res: _Step, prev: KernelState, rejected, members) -> StepOutput:
    """The batch's output with the rejected flights' evaluated signals nan, alarms off,
    and their decisions as before the step."""
    o = res.output(rejected=rejected)
    col = rejected[:, None]
    pd = prev.dg
    prev_single = pd.code == dgn.DIAGNOSIS_SINGLE
    fault = (pd.code == dgn.DIAGNOSIS_SINGLE) | (pd.code == dgn.DIAGNOSIS_DOUBLE)
    pd_damaged = members[pd.hyp] & fault[:, None]
    nan_rows = lambda a: np.where(col if a.ndim == 2 else rejected, np.nan, a)
    return StepOutput(
        time=o.time, residual=nan_rows(o.residual),
        residual_coordinate=nan_rows(o.residual_coordinate),
        residual_measure=nan_rows(o.residual_measure), threshold=nan_rows(o.threshold),
        alarm=o.alarm & ~col, purity=nan_rows(o.purity),
        input_measure=nan_rows(o.input_measure),
        fault_detected=np.where(rejected, pd.detected, o.fault_detected),
        detection_time=np.where(rejected, pd.detection_time, o.detection_time),
        isolated_surface=np.where(rejected, np.where(prev_single, pd.hyp, 0),
                                  o.isolated_surface),
        isolation_time=np.where(rejected, np.where(prev_single, pd.decided_time, np.nan),
                                o.isolation_time),
        fault_degree=nan_rows(o.fault_degree), fault_degree_std=nan_rows(o.fault_degree_std),
        fault_degree_status=np.where(col, DEGREE_NONE, o.fault_degree_status),
        fault_degree_paper=nan_rows(o.fault_degree_paper),
        diagnosis=np.where(rejected, pd.code, o.diagnosis),
        damaged=np.where(col, pd_damaged, o.damaged),
        candidate=np.where(col, pd.candidate, o.candidate),
        seed_isolated_surface=np.where(rejected, prev.isolated, o.seed_isolated_surface),
        diagnosis_score=nan_rows(np.asarray(o.diagnosis_score, float)),
        diagnosis_fit=nan_rows(np.asarray(o.diagnosis_fit, float)),
        detectable_degree=np.where(col, pd.detectable, o.detectable_degree),
        bank_input=nan_rows(o.bank_input), bank_output=nan_rows(o.bank_output),
        bank_correction=nan_rows(o.bank_correction), rejected=rejected)


def _check_fields(f: dict, q: int) -> None:
    """Refuse a state whose values no step could have produced (named field and value)."""
    def bad(name, value, what):
        value = value.item() if isinstance(value, np.generic) else value
        raise KernelInputError(f"kernel state field {name!r} holds {value!r}: {what}")
    for k in ("t_comp", "z", "e_ref", "Q", "H", "g", "r_df"):
        if not np.all(np.isfinite(f[k])):
            bad(k, f[k][~np.isfinite(f[k])][0], "must be finite")
    for k in ("t", "Sa", "Sp", "Sr", "Su", "alarm_time", "cand_time", "rr", "est_time"):
        a = f[k]
        ok = np.isfinite(a) & (a >= 0)
        if not np.all(ok):
            bad(k, a[~ok][0], "must be finite and >= 0")
    for k in ("cand", "isolated"):
        ok = (f[k] >= 0) & (f[k] <= q)
        if not np.all(ok):
            bad(k, int(f[k][~ok][0]), f"must be a surface number in 0..{q}")
    _check_diagnosis_fields(f, q, bad)
    if np.any(f["N"] < 0):
        bad("N", int(f["N"][f["N"] < 0][0]), "must be >= 0")
    for k, latched in (("detection_time", f["detected"]), ("isolation_time", f["isolated"] > 0)):
        a = f[k]
        # nan means "not yet": it must be nan exactly when the decision is not latched
        ok = np.where(latched, np.isfinite(a) & (a >= 0), np.isnan(a))
        if not np.all(ok):
            bad(k, float(a[~ok][0]), "must be finite and >= 0 once latched, nan before")
    if np.any((f["isolated"] > 0) & ~f["detected"]):
        bad("isolated", int(f["isolated"][(f["isolated"] > 0) & ~f["detected"]][0]),
            "a surface can only be isolated after detection")


def _check_diagnosis_fields(f: dict, q: int, bad) -> None:
    """The diagnosis part of :func:`_check_fields`."""
    for k in ("dg_xh", "dg_sig", "dg_psi", "dg_gram", "dg_est_gram", "dg_est_psi", "dg_blk_fx",
              "dg_blk_xx", "dg_prev_u", "dg_energy", "dg_est_energy", "dg_blk_energy", "dg_blk_ff",
              "dg_blk_pi", "dg_usig", "dg_unc", "dg_est_unc", "dg_blk_unc", "delay",
              "act"):
        if not np.all(np.isfinite(f[k])):
            bad(k, f[k][~np.isfinite(f[k])][0], "must be finite")
    n_hyp = len(dgn.hypotheses(q))
    for k, hi in (("dg_hyp", n_hyp - 1), ("dg_pend_hyp", n_hyp - 1), ("dg_code", 4),
                  ("dg_pend_code", 4)):
        ok = (f[k] >= 0) & (f[k] <= hi)
        if not np.all(ok):
            bad(k, int(f[k][~ok][0]), f"must be in 0..{hi}")
    for code, hyp in (("dg_code", "dg_hyp"), ("dg_pend_code", "dg_pend_hyp")):
        _check_hypothesis(f[code], f[hyp], code, hyp, q, n_hyp, bad)
    age = f["dg_est_age"]
    if np.any((age < 0) | (age > MAX_STATE_AGE)):
        bad("dg_est_age", int(age[(age < 0) | (age > MAX_STATE_AGE)][0]),
            "must be a sample count in 0..2^30")
    t, detected = f["dg_detection_time"], f["dg_detected"].astype(bool)
    if np.any(detected == np.isnan(t)):
        bad("dg_detection_time", float(t[detected == np.isnan(t)][0]),
            "must be nan exactly while no fault was adopted (dg_detected 0)")
    for k in ("dg_decided_time", "dg_pend_time", "dg_detection_time"):
        a = f[k]
        ok = np.isnan(a) | (np.isfinite(a) & (a >= 0))
        if not np.all(ok):
            bad(k, float(a[~ok][0]), "must be nan or finite and >= 0")
    a = f["dg_detectable"]
    ok = np.isnan(a) | (np.isfinite(a) & (a > 0))
    if not np.all(ok):
        bad("dg_detectable", float(a[~ok][0]), "must be nan or finite and > 0")


def _check_hypothesis(code, hyp, code_name, hyp_name, q, n_hyp, bad) -> None:
    """An adopted (or pending) hypothesis fits its code: nominal and model mismatch carry
    none, a single fault a surface, a double fault a pair, an ambiguous outcome any (the
    first at the top)."""
    lo = np.select([code == dgn.DIAGNOSIS_SINGLE, code == dgn.DIAGNOSIS_DOUBLE,
                    code == dgn.DIAGNOSIS_AMBIGUOUS], [1, q + 1, 1], 0)
    hi = np.select([code == dgn.DIAGNOSIS_SINGLE, (code == dgn.DIAGNOSIS_DOUBLE)
                    | (code == dgn.DIAGNOSIS_AMBIGUOUS)], [q, n_hyp - 1], 0)
    wrong = (hyp < lo) | (hyp > hi)
    if np.any(wrong):
        k = np.flatnonzero(wrong)[0]
        bad(hyp_name, int(hyp[k]), f"with {code_name} {int(code[k])} it must be in "
            f"{int(lo[k])}..{int(hi[k])}")


def _check_window_ages(age, dm) -> None:
    """Every window's age within its life: a window not started counts down to its
    start, a started one restarts when it has lived ``window_steps``."""
    first = dm.first_age
    wrong = (age < first) | (age >= dm.window_steps)
    if np.any(wrong):
        b, w = np.argwhere(wrong)[0]
        raise KernelInputError(
            f"kernel state field 'dg_age' holds {int(age[b, w])!r}: window {w}'s age must be "
            f"in {int(first[w])}..{dm.window_steps - 1}")


def _vector(v, n, name, names):
    if np.iscomplexobj(v):  # a float conversion would drop the imaginary part
        raise KernelInputError(f"{name} must be real, got complex values {v!r:.80}")
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise KernelInputError(f"{name} must be numeric, got {v!r:.80}") from None
    if a.ndim != 1:  # one sample of one flight; a (1, n, 1) array is a caller's mix-up
        raise KernelInputError(f"{name} must be one sample, a vector of {n} values "
                               f"({', '.join(names)}), got an array of shape {a.shape}")
    if a.size != n:
        raise KernelInputError(f"{name} has {a.size} values, expected {n} ({', '.join(names)})")
    return a


def _check_finite(a, name, names):
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        i = bad[0]
        raise KernelInputError(f"{name}[{i + 1}] ({names[i]}) is {a[i]}: inputs must be finite")


def _delay_steps(model: LinearModel, h: float):
    """The declared latency of every output in steps of ``h`` (the model's key
    ``measurement_delay``; a delay that is not a multiple of ``h`` is a ModelError)."""
    return model.measurement_delay_steps(h)


def _step_size(h) -> float:
    if not isinstance(h, (int, float, np.floating)) or isinstance(h, bool) \
            or not math.isfinite(h) or h <= 0:
        raise KernelInputError(f"step size h must be a positive finite number, got {h!r}")
    return float(h)
