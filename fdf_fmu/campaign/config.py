"""Campaign files: what a Monte-Carlo evaluation campaign flies, and its validation.

A campaign file (TOML or JSON) names the detector (model, optional detector file and
settings overrides), the threshold modes to compare, and one or more *groups* of runs.
Each group draws its scenarios from *factors*:

``fault_surface``
    A surface name of the model, or ``"none"`` for a fault-free flight.
``fault_degree``
    ``Z`` in [0, 1] (ignored, and recorded as 0, for fault-free flights).
``fault_onset``
    Seconds.
``manoeuvre``, ``amplitude``
    A fighter manoeuvre of :data:`fdf_fmu.manoeuvres.MANOEUVRES` or a generated one
    (:data:`fdf_fmu.manoeuvres.GENERATED_MANOEUVRES`, optionally ``name:surface+surface``)
    and its scale.
``noise``
    Sensor noise as a multiple of the detector's documented noise.
``uncertainty``
    Relative model-uncertainty level on every entry of A and B.
``duration``, ``step_size``
    Seconds (discrete values only).

Realism effects (off by default but the model's declared latency, which a campaign flies
unless it names ``measurement_delay``; a model without latency flies the same flights as
before they existed):

``second_fault_surface``, ``second_fault_degree``, ``second_fault_onset``
    A second damaged surface (a double fault): a surface name, ``"none"`` or
    ``"any_other"`` (a seeded uniform choice among the surfaces other than the first);
    its ``Z``; its onset in seconds or ``"same"`` (the first fault's, the default).
``actuator_lag``
    An unmodelled first-order lag (s) between the recorded command and the plant.
``actuator_scale``
    Truth actuators slower (> 1) than the model's (models whose inputs are commands).
``actuator_scale_error``
    A relative time-scale error ``e`` in [0, 1) of every truth actuator with a seeded
    random sign per input (``numpy.random.default_rng([scenario seed, 13])``): actuator
    ``i``'s scale is ``actuator_scale × (1 ± e)``, so errors of both signs meet in one
    flight.
``measurement_delay``
    Seconds (every output), ``{output = seconds, ...}`` (the others 0) or
    ``"declared"`` (the model's declared latency, the default); multiples of the step.
``sensor_bias``
    A fraction of the model's ``sensor_bias_bound``, with a seeded random sign per
    output (``numpy.random.default_rng([scenario seed, 11])``).
``turbulence_rms``
    Gauss-Markov turbulence on the derivatives of alpha and beta, rad/s rms.

A factor is given as

* a scalar (``noise = 1.0``): every run uses it;
* a list (``fault_degree = [0.05, 0.1]``): a uniform random choice per run, or a grid
  axis when the group lists the factor in ``grid``;
* ``{uniform = [lo, hi]}``: uniform on the interval (continuous factors only);
* ``{values = [...], weights = [...]}``: a weighted random choice.

Grid axes form a full factorial; run ``j`` of a group flies cell ``j mod n_cells`` of a
*stratified* order of the cells (:func:`stratified_cells`): any run of consecutive cells
gives every value of every axis its share, so a group smaller than its grid (e.g. a
campaign scaled down with ``--runs``) still covers every surface, degree and manoeuvre
as evenly as its size allows, and a group of any size covers the grid evenly.  When a
group is too small to hold every value of an axis, :meth:`Campaign.with_runs` warns
(:class:`CampaignWarning`) naming the empty strata.  Random
factors are drawn with ``numpy.random.default_rng([seed, group index])``.  Run ``k`` of
the campaign (over all groups) flies with scenario seed ``first_seed + k``; the seeds may
not overlap the detector's calibration seeds.

Example::

    name = "small"
    seed = 7
    first_seed = 50000
    thresholds = ["adaptive", "fixed"]
    [defaults]
    duration = 15.0
    noise = 1.0
    uncertainty = 0.005
    [[group]]
    name = "fault-free"
    runs = 20
    fault_surface = "none"
    manoeuvre = ["gentle", "hard"]
    grid = ["manoeuvre"]
    [[group]]
    name = "faults"
    runs = 40
    fault_surface = ["left_horizontal_tail", "right_aileron"]
    fault_degree = [0.1, 0.3]
    fault_onset = {uniform = [3.0, 8.0]}
    manoeuvre = "hard"
    grid = ["fault_surface", "fault_degree"]
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..flight import Scenario
from ..flight.scenario import MAX_STEPS, check_flight_memory
from ..manoeuvres import default_manoeuvres, manoeuvre_problem
from ..model import did_you_mean, json_loads_unique
from ..errors import CampaignError, ScenarioError
from ..runtime.settings import DetectorSettings

__all__ = ["CampaignError", "Campaign", "Group", "load_campaign", "campaign_from_dict",
           "default_campaign_path", "THRESHOLD_MODES", "FACTORS", "NO_FAULT",
           "stratified_cells", "empty_strata", "CampaignWarning", "ANY_OTHER", "SAME_ONSET",
           "DECLARED", "ModelFacts"]


class CampaignWarning(UserWarning):
    """A campaign runs, but not as its file suggests (e.g. a grid value gets no run)."""


#: Above this many cells the greedy order costs too much; a closed-form order is used.
_GREEDY_CELLS = 5000


def stratified_cells(axes) -> list[tuple]:
    """Every cell of the full factorial of ``axes`` (lists of values), ordered so that
    any prefix of the order gives each value of each axis about its share.

    Greedy: the next cell is the unused one whose values have been used least (first the
    largest count over its axes, then their sum, then the factorial order), so in every
    prefix the counts of an axis's values stay within a small spread.  Large grids use
    a closed form instead: cell ``j`` with mixed-radix digits ``e_1 = j mod s_1``,
    ``e_2 = (j // s_1) mod s_2``, … takes value ``(e_1 + … + e_i) mod s_i`` on axis ``i``.
    Both are permutations of the factorial, and deterministic.
    """
    import itertools
    sizes = [len(a) for a in axes]
    n = math.prod(sizes) if sizes else 1
    if not sizes:
        return [()]
    if n <= _GREEDY_CELLS:
        D = np.array(list(itertools.product(*[range(k) for k in sizes])), dtype=np.int64)
        counts = [np.zeros(k, np.int64) for k in sizes]
        used = np.zeros(n, bool)
        order = []
        for _ in range(n):
            per_axis = np.stack([counts[i][D[:, i]] for i in range(len(sizes))])
            score = (per_axis.max(axis=0) * (n * len(sizes) + 1) + per_axis.sum(axis=0)).astype(float)
            score[used] = np.inf
            k = int(np.argmin(score))  # argmin takes the first: ties go in factorial order
            used[k] = True
            order.append(D[k])
            for i in range(len(sizes)):
                counts[i][D[k, i]] += 1
        return [tuple(a[int(d)] for a, d in zip(axes, row)) for row in order]
    out = []
    for j in range(n):
        digits, rest, acc = [], j, 0
        for size in sizes:
            e = rest % size
            rest //= size
            acc += e
            digits.append(acc % size)
        out.append(tuple(a[d] for a, d in zip(axes, digits)))
    return out


def empty_strata(group: "Group") -> dict:
    """Grid values of ``group`` that none of its runs flies: ``{axis: [values]}``."""
    if not group.grid:
        return {}
    cells = stratified_cells([group.factors[a]["values"] for a in group.grid])
    used = cells[:group.runs]
    out = {}
    for i, axis in enumerate(group.grid):
        missing = [v for v in group.factors[axis]["values"] if v not in {c[i] for c in used}]
        if missing:
            out[axis] = missing
    return out

#: Threshold modes a campaign can evaluate, and the kernel's ``threshold_mode`` value.
THRESHOLD_MODES = {"adaptive": 0, "fixed": 1}

#: The fault-free "surface".
NO_FAULT = "none"
#: ``second_fault_surface``: a seeded choice among the surfaces other than the first.
ANY_OTHER = "any_other"
#: ``second_fault_onset``: the first fault's onset.
SAME_ONSET = "same"
#: ``measurement_delay``: the latency the model file declares.
DECLARED = "declared"

#: factor name: (kind, scenario default)
FACTORS = {
    "fault_surface": ("surface", NO_FAULT),
    "fault_degree": ("real", 0.0),
    "fault_onset": ("real", 5.0),
    "manoeuvre": ("manoeuvre", "hard"),
    "amplitude": ("real", 1.0),
    "noise": ("real", 1.0),
    "uncertainty": ("real", 0.005),
    "duration": ("discrete", 15.0),
    "step_size": ("discrete", 0.01),
    # the realism effects; appended, constant by default: they draw nothing from the
    # group's generator, so files that do not name them give the same flights
    "second_fault_surface": ("second_surface", NO_FAULT),
    "second_fault_degree": ("real", 0.0),
    "second_fault_onset": ("onset", SAME_ONSET),
    "actuator_lag": ("real", 0.0),
    "actuator_scale": ("real", 1.0),
    # the plant the model declares: a model with latency is flown with it unless a
    # campaign says otherwise
    "measurement_delay": ("delay", DECLARED),
    "sensor_bias": ("real", 0.0),
    "turbulence_rms": ("real", 0.0),
    "actuator_scale_error": ("real", 0.0),
}

_TOP_KEYS = {"name", "description", "model", "detector", "settings", "thresholds", "seed",
             "first_seed", "chunk_size", "defaults", "group", "zero_false_alarm", "reference",
             "fmu_sample", "worst_case"}
_GROUP_KEYS = {"name", "runs", "grid", *FACTORS}
_WORST_KEYS = {"enabled", "manoeuvres", "amplitude", "seeds", "degree_range", "degree_points",
               "isolation_seeds", "isolation_manoeuvre", "isolation_amplitude", "onset",
               "refine_steps"}



def default_campaign_path() -> Path:
    """The packaged default campaign, ``models/campaigns/default.toml``."""
    from ..model import models_dir
    return models_dir() / "campaigns" / "default.toml"


@dataclass(frozen=True)
class ModelFacts:
    """What the scenarios of a campaign need to know of its model.

    Attributes
    ----------
    surfaces, outputs : tuple of str
        Input and output names.
    bias_bound : tuple of float
        The model's ``sensor_bias_bound`` per output (output's unit).
    declared_delay : tuple of float
        The model's declared measurement delay per output (s).
    """

    surfaces: tuple
    outputs: tuple
    bias_bound: tuple
    declared_delay: tuple

    @classmethod
    def of(cls, model) -> "ModelFacts":
        return cls(tuple(model.input_names), tuple(model.output_names),
                   tuple(float(b) for b in model.sensor_bias_bound),
                   tuple(float(d) for d in model.measurement_delays))


@dataclass(frozen=True)
class Group:
    """One group of runs: a size, grid axes and a specification per factor."""

    name: str
    runs: int
    grid: tuple
    factors: dict


@dataclass(frozen=True)
class Campaign:
    """A validated campaign.

    Attributes
    ----------
    name, description : str
    model : str or None
        Model name or path (None = the default fighter).
    detector : str or None
        Detector file (None = the model's packaged detector).
    settings : dict
        Detector settings overrides (:meth:`fdf_fmu.detector.Detector.with_settings`).
    thresholds : tuple of str
        Threshold modes evaluated on the same runs (keys of :data:`THRESHOLD_MODES`).
    seed : int
        Seed of the factor draws.
    first_seed : int
        Scenario seed of run 0; run ``k`` uses ``first_seed + k``.
    chunk_size : int
        Runs per dask task (and per result file).
    groups : tuple of Group
    zero_false_alarm : bool
        Also evaluate every threshold mode at its zero-false-alarm operating point.
    reference : dict
        ``noise`` and ``uncertainty`` levels that the verdicts (zero false alarms, the
        operating point) refer to: the documented levels by default.
    fmu_sample : int
        Runs re-flown through the FMUs to check agreement with the batch engine.
    worst_case : dict
        Settings of the worst-case search (:mod:`fdf_fmu.campaign.worst_case`).
    source : str
        Where the campaign came from (for messages).
    """

    name: str
    description: str
    model: str | None
    detector: str | None
    settings: dict
    thresholds: tuple
    seed: int
    first_seed: int
    chunk_size: int
    groups: tuple
    zero_false_alarm: bool = True
    reference: dict = field(default_factory=lambda: {"noise": 1.0, "uncertainty": 0.005})
    fmu_sample: int = 0
    worst_case: dict = field(default_factory=dict)
    source: str = "<dict>"
    raw: dict = field(default_factory=dict, repr=False, compare=False)
    #: Digests of what the campaign's results depend on besides its own fields: the
    #: content of the model file and of the detector file, and the package version.
    inputs: dict = field(default_factory=dict, repr=False, compare=False)
    #: The model's names, bias bounds and declared delays (None: no realism factor
    #: can be resolved, as for a campaign built by hand without a model).
    facts: ModelFacts | None = field(default=None, repr=False, compare=False)

    @property
    def runs(self) -> int:
        """Total number of runs (flights); each is evaluated once per threshold mode."""
        return sum(g.runs for g in self.groups)

    def with_runs(self, runs: int) -> "Campaign":
        """The same campaign scaled to ``runs`` flights, split over the groups in
        proportion to their sizes (largest remainder, at least one run per group).

        Scaled down, the worst-case search is scaled with it: its ``seeds`` and
        ``isolation_seeds`` ranges shrink in the same proportion (at least 2 seeds)."""
        if isinstance(runs, bool) or not isinstance(runs, int) or runs < len(self.groups):
            raise CampaignError(f"{self.source}: --runs must be an integer >= the number of "
                                f"groups ({len(self.groups)}), got {runs!r}")
        total = self.runs
        exact = [runs * g.runs / total for g in self.groups]
        sizes = [max(1, math.floor(x)) for x in exact]
        order = sorted(range(len(exact)), key=lambda i: exact[i] - math.floor(exact[i]), reverse=True)
        i = 0
        while sum(sizes) < runs:
            sizes[order[i % len(order)]] += 1
            i += 1
        while sum(sizes) > runs:  # only when the "at least one" floor overshot
            j = max(range(len(sizes)), key=lambda k: sizes[k])
            sizes[j] -= 1
        groups = tuple(Group(g.name, n, g.grid, g.factors) for g, n in zip(self.groups, sizes))
        raw = copy.deepcopy(self.raw)
        for gr, n in zip(raw.get("group", []), sizes):
            gr["runs"] = n
        worst = dict(self.worst_case)
        if runs < total:  # the search is sized to the campaign: fewer seeds when scaled down
            for key in ("seeds", "isolation_seeds"):
                if key in worst:
                    first, stop = worst[key]
                    n = max(2, math.ceil((stop - first) * runs / total))
                    worst[key] = [first, min(stop, first + n)]
            worst["scaled_to_runs"] = runs
        for g in groups:
            empty = empty_strata(g)
            if empty:
                import warnings
                warnings.warn(
                    f"{self.source}: --runs {runs} gives group {g.name!r} {g.runs} run(s), too "
                    "few for its grid; no run for " + "; ".join(
                        f"{axis} = {', '.join(map(str, vals))}" for axis, vals in empty.items()),
                    CampaignWarning, stacklevel=2)
        return _replace(self, groups=groups, raw=raw, worst_case=worst)

    def fingerprint_parts(self) -> dict:
        """Digests of each thing that decides the runs and their results: ``campaign``
        (the campaign as run, including ``--runs`` and ``--chunk-size``), ``model`` and
        ``detector`` (the *content* of their files, not their paths) and ``version``
        (``fdf_fmu.__version__``)."""
        text = json.dumps(self.raw, sort_keys=True, default=str)
        return {"campaign": hashlib.sha256(text.encode()).hexdigest()[:16],
                "model": self.inputs.get("model"), "detector": self.inputs.get("detector"),
                "version": self.inputs.get("version")}

    def fingerprint(self) -> str:
        """A hash of everything that decides the runs and their results
        (:meth:`fingerprint_parts`)."""
        text = json.dumps(self.fingerprint_parts(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def scenarios(self) -> list[tuple[int, str, Scenario]]:
        """Every run of the campaign: ``(run_id, group name, Scenario)``, run ids 0…N-1."""
        out = []
        k = 0
        for gi, g in enumerate(self.groups):
            rng = np.random.default_rng([self.seed, gi])
            # its own stream, so that drawing second surfaces changes no other draw
            other_rng = np.random.default_rng([self.seed, gi, 1])
            grid_axes = [g.factors[a]["values"] for a in g.grid]
            cells = stratified_cells(grid_axes) if g.grid else [()]
            drawn = {name: _draw(spec, g.runs, rng) for name, spec in g.factors.items()
                     if name not in g.grid}
            for j in range(g.runs):
                cell = cells[j % len(cells)]
                values = {name: drawn[name][j] for name in drawn}
                values.update(dict(zip(g.grid, cell)))
                surface = values["fault_surface"]
                faulty = surface != NO_FAULT
                effects = _effects(values, self.facts, int(self.first_seed + k), other_rng)
                sc = Scenario(
                    manoeuvre=str(values["manoeuvre"]), amplitude=float(values["amplitude"]),
                    duration=float(values["duration"]), step_size=float(values["step_size"]),
                    fault_surface=str(surface) if faulty else None,
                    fault_degree=float(values["fault_degree"]) if faulty else 0.0,
                    fault_onset=float(values["fault_onset"]), noise=float(values["noise"]),
                    uncertainty=float(values["uncertainty"]), seed=int(self.first_seed + k),
                    name=f"{self.name}/{g.name}/{k}", **effects)
                out.append((k, g.name, sc))
                k += 1
        return out


def _effects(values: dict, facts: ModelFacts | None, seed: int, other_rng) -> dict:
    """The realism fields of one run's :class:`Scenario` (only those that are on)."""
    out = {}
    first = values["fault_surface"]
    second = values["second_fault_surface"]
    if second == ANY_OTHER:
        others = [s for s in facts.surfaces if s != first]
        second = others[int(other_rng.integers(len(others)))]
    if first != NO_FAULT and second != NO_FAULT and values["second_fault_degree"] > 0:
        onset = values["second_fault_onset"]
        onset = float(values["fault_onset"]) if onset == SAME_ONSET else float(onset)
        out["extra_faults"] = ((str(second), float(values["second_fault_degree"]), onset),)
    for name in ("actuator_lag", "turbulence_rms"):
        if values[name] > 0:
            out[name] = float(values[name])
    if values["actuator_scale_error"] > 0:
        sign = np.random.default_rng([seed, 13]).choice([-1.0, 1.0], len(facts.surfaces))
        out["actuator_scale"] = tuple(float(values["actuator_scale"]
                                            * (1.0 + g * values["actuator_scale_error"]))
                                      for g in sign)
    elif values["actuator_scale"] != 1.0:
        out["actuator_scale"] = float(values["actuator_scale"])
    delay = values["measurement_delay"]
    if delay == DECLARED:
        delay = facts.declared_delay
    if isinstance(delay, tuple) and len(set(delay)) == 1:
        delay = delay[0]
    if delay != 0:
        out["measurement_delay"] = delay if isinstance(delay, float) else tuple(delay)
    if values["sensor_bias"] > 0:
        # a seeded sign per output: the bias's direction matters (the filter amplifies
        # some directions more), so flights see many of them
        sign = np.random.default_rng([seed, 11]).choice([-1.0, 1.0], len(facts.outputs))
        out["sensor_bias"] = tuple(float(values["sensor_bias"] * b * g)
                                   for b, g in zip(facts.bias_bound, sign))
    return out


def _replace(c: Campaign, **changes) -> Campaign:
    from dataclasses import replace
    return replace(c, **changes)


def _draw(spec: dict, n: int, rng) -> list:
    kind = spec["kind"]
    if kind == "constant":
        return [spec["value"]] * n
    if kind == "uniform":
        lo, hi = spec["range"]
        return rng.uniform(lo, hi, n).tolist()
    vals = spec["values"]
    idx = rng.choice(len(vals), size=n, p=spec.get("weights"))
    return [vals[i] for i in idx]


# ---------------------------------------------------------------- loading and validation
def load_campaign(path=None, *, model=None) -> Campaign:
    """Read and validate a campaign file.

    Parameters
    ----------
    path : str or Path, optional
        A ``.toml`` or ``.json`` file; the packaged default campaign when omitted.
    model : LinearModel, optional
        Validate surface names against this model instead of loading the campaign's.

    Raises
    ------
    CampaignError
        Unreadable file, syntax error, or an invalid field (the message names it).
    """
    p = Path(path) if path is not None else default_campaign_path()
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CampaignError(f"{p}: cannot read campaign file: {exc.strerror or exc}") from None
    if p.suffix.lower() == ".json":
        try:
            data = json_loads_unique(text)
        except ValueError as exc:
            raise CampaignError(f"{p}: not valid JSON: {exc}") from None
    elif p.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise CampaignError(f"{p}: not valid TOML: {exc}") from None
    else:
        raise CampaignError(f"{p}: a campaign file must end in .toml or .json, got {p.suffix!r}")
    base = p.parent
    if isinstance(data, dict):
        for key in ("model", "detector"):  # paths relative to the campaign file
            v = data.get(key)
            if isinstance(v, str) and (v.endswith(".json")) and not Path(v).is_absolute() \
                    and (base / v).is_file():
                data[key] = str((base / v).resolve())
    return campaign_from_dict(data, source=str(p), model=model)


def check_campaign_size(groups, chunk_size, model, source="<campaign>") -> None:
    """Refuse a campaign whose chunk (a batch of up to ``chunk_size`` flights simulated
    at once) would not fit in :data:`fdf_fmu.flight.scenario.MAX_FLIGHT_MEMORY`.

    Raises
    ------
    CampaignError
        Naming the group, the duration, the step, the batch and the limit.
    """
    total = sum(g.runs for g in groups)
    batch = max(1, min(int(chunk_size), total))
    for g in groups:
        for d in g.factors["duration"]["values"]:
            for h in g.factors["step_size"]["values"]:
                try:
                    check_flight_memory(model, int(round(d / h)), batch,
                                        what=f"a chunk of {batch} runs of {d!r} s at {h!r} s")
                except ScenarioError as exc:
                    _err(source, f"group {g.name!r} duration", f"{exc}; or lower chunk_size")


def src_of(g, defaults, name, where):
    """Where a group's factor comes from, for messages."""
    return where if name in g else ("defaults" if name in defaults else "default")


def _err(source, where, msg):
    raise CampaignError(f"{source}: {where}: {msg}")


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _check_value(source, where, kind, v, facts: ModelFacts):
    surfaces = facts.surfaces
    if kind == "surface":
        if not isinstance(v, str) or (v != NO_FAULT and v not in surfaces):
            _err(source, where, f"unknown surface {v!r}; known: {', '.join([NO_FAULT, *surfaces])}")
        return v
    if kind == "second_surface":
        if not isinstance(v, str) or (v not in (NO_FAULT, ANY_OTHER) and v not in surfaces):
            _err(source, where, f"unknown surface {v!r}; known: "
                                f"{', '.join([NO_FAULT, ANY_OTHER, *surfaces])}")
        return v
    if kind == "manoeuvre":
        why = manoeuvre_problem(v, facts.surfaces)
        if why is not None and not why.startswith("unknown"):
            why = f"{v!r} does not fit the campaign's model: {why}"
        if why is not None:
            _err(source, where, why)
        return v
    if kind == "onset" and v == SAME_ONSET:
        return v
    if kind == "delay":
        return _check_delay(source, where, v, facts)
    if not _is_number(v):
        what = f"a finite number or {SAME_ONSET!r}" if kind == "onset" else "a finite number"
        _err(source, where, f"must be {what}, got {v!r}")
    return float(v)


def _check_delay(source, where, v, facts: ModelFacts):
    """A ``measurement_delay`` value: seconds, ``"declared"`` or ``{output = seconds}``,
    as a float, ``"declared"`` or a tuple per output (hashable, for grid cells)."""
    if v == DECLARED:
        return v
    if isinstance(v, dict):
        bad = sorted(set(v) - set(facts.outputs))
        if bad:
            _err(source, where, f"unknown output {bad[0]!r}; outputs: {', '.join(facts.outputs)}")
        for name, d in v.items():
            if not _is_number(d) or d < 0:
                _err(source, f"{where}.{name}", f"must be a number of seconds >= 0, got {d!r}")
        return tuple(float(v.get(name, 0.0)) for name in facts.outputs)
    if not _is_number(v) or v < 0:
        _err(source, where, f"must be seconds >= 0, {DECLARED!r} or a table {{output = "
                            f"seconds}}, got {v!r}")
    return float(v)


def _factor_spec(source, where, name, raw, facts: ModelFacts):
    kind = FACTORS[name][0]
    if kind == "delay" and isinstance(raw, dict) and set(raw) - {"uniform", "values", "weights"}:
        raw = [raw]  # a per-output table is one value, not a factor table
        v = _check_value(source, where, kind, raw[0], facts)
        return {"kind": "constant", "value": v, "values": [v]}
    if isinstance(raw, list):
        if not raw:
            _err(source, where, "an empty list gives nothing to choose from")
        vals = [_check_value(source, f"{where}[{i}]", kind, v, facts) for i, v in enumerate(raw)]
        spec = {"kind": "choice", "values": vals}
    elif isinstance(raw, dict):
        keys = set(raw)
        if keys == {"uniform"}:
            if kind not in ("real", "onset"):
                _err(source, where, f"{{uniform = ...}} needs a continuous factor; {name} takes "
                                    "discrete values (give a list)")
            r = raw["uniform"]
            if not (isinstance(r, list) and len(r) == 2 and all(_is_number(x) for x in r)
                    and r[0] <= r[1]):
                _err(source, where, f"uniform must be [lo, hi] with finite lo <= hi, got {r!r}")
            spec = {"kind": "uniform", "range": [float(r[0]), float(r[1])], "values": None}
        elif keys == {"values", "weights"}:
            vals, w = raw["values"], raw["weights"]
            if not isinstance(vals, list) or not vals:
                _err(source, f"{where}.values", f"must be a non-empty list, got {vals!r}")
            vals = [_check_value(source, f"{where}.values[{i}]", kind, v, facts)
                    for i, v in enumerate(vals)]
            if not (isinstance(w, list) and len(w) == len(vals) and all(_is_number(x) and x >= 0 for x in w)
                    and sum(w) > 0):
                _err(source, f"{where}.weights", f"must be {len(vals)} numbers >= 0 with a "
                                                 f"positive sum, got {w!r}")
            spec = {"kind": "choice", "values": vals, "weights": [x / sum(w) for x in w]}
        else:
            _err(source, where, f"a factor table must be {{uniform = [lo, hi]}} or {{values = [...], "
                                f"weights = [...]}}, got keys {sorted(keys)}")
    else:
        v = _check_value(source, where, kind, raw, facts)
        spec = {"kind": "constant", "value": v, "values": [v]}
    # ranges
    vals = spec["range"] if spec["kind"] == "uniform" else spec["values"]
    vals = [v for v in vals if not isinstance(v, str)]  # "same"
    if kind in ("real", "discrete", "onset") and vals:
        lo, hi = min(vals), max(vals)
        if name in ("fault_degree", "second_fault_degree") and not (0 <= lo and hi <= 1):
            _err(source, where, f"fault degree Z must lie in [0, 1], got {hi if hi > 1 else lo!r}")
        if name == "uncertainty" and not (0 <= lo and hi < 1):
            _err(source, where, f"uncertainty is a relative level in [0, 1), got {hi if hi >= 1 else lo!r}")
        if name in ("amplitude", "noise", "fault_onset", "second_fault_onset", "actuator_lag",
                    "sensor_bias", "turbulence_rms") and lo < 0:
            _err(source, where, f"must be >= 0, got {lo!r}")
        if name == "actuator_scale" and lo <= 0:
            _err(source, where, f"must be > 0 (1 = the modelled actuators), got {lo!r}")
        if name == "actuator_scale_error" and not (0 <= lo and hi < 1):
            _err(source, where, f"a relative error in [0, 1), got {hi if hi >= 1 else lo!r}")
        if name in ("duration", "step_size") and lo <= 0:
            _err(source, where, f"must be > 0, got {lo!r}")
    return spec


@dataclass(frozen=True)
class _Header:
    """The campaign's top-level identity: name, description, model, detector and
    detector-settings overrides, as checked."""

    name: str
    description: str
    model: str | None
    detector: str | None
    settings: dict


def _header(data: dict, source: str) -> _Header:
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        _err(source, f"field {unknown[0]!r}", f"unknown field; known fields: {', '.join(sorted(_TOP_KEYS))}")
    name = data.get("name", Path(source).stem if source != "<dict>" else "campaign")
    if not isinstance(name, str) or not name or any(c in name for c in "/\\"):
        _err(source, "name", f"must be a non-empty string without slashes, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        _err(source, "description", f"must be a string, got {description!r}")
    model_name = data.get("model")
    det_path = data.get("detector")
    for key, v in (("model", model_name), ("detector", det_path)):
        if v is not None and not isinstance(v, str):
            _err(source, key, f"must be a string (name or path), got {v!r}")
    settings = data.get("settings", {})
    if not isinstance(settings, dict):
        _err(source, "settings", f"must be a table of detector settings, got {settings!r}")
    known = [f.name for f in fields(DetectorSettings)]
    for key in settings:
        if key not in known:
            _err(source, f"settings.{key}", "is not a detector setting" + did_you_mean(key, known))
    if "threshold_mode" in settings:
        _err(source, "settings.threshold_mode", "choose threshold modes with 'thresholds' "
                                                "(e.g. [\"adaptive\", \"fixed\"]), not in settings")
    return _Header(name, description, model_name, det_path, _with_window_spacing(settings, source))


def _with_window_spacing(settings: dict, source: str) -> dict:
    """``settings`` with ``diagnosis_window_spacing`` derived where only the window is
    given, as calibrate sets it (a long window would otherwise keep the packaged spacing,
    and many times the windows alive), and a warning that says so."""
    window = settings.get("diagnosis_window")
    if ("diagnosis_window_spacing" in settings or isinstance(window, bool)
            or not isinstance(window, (int, float)) or not window > 0):
        return settings  # nothing to derive (a bad window is refused by its check)
    from ..diagnosis_window import WINDOWS_PER_LIFE
    import warnings
    spacing = window / WINDOWS_PER_LIFE
    warnings.warn(f"{source}: settings.diagnosis_window = {window!r} without "
                  f"diagnosis_window_spacing: windows start every {window!r} / "
                  f"{WINDOWS_PER_LIFE} = {spacing:g} s, as calibrate sets them (give "
                  "diagnosis_window_spacing to choose)", CampaignWarning, stacklevel=4)
    return dict(settings, diagnosis_window_spacing=spacing)


def _header_detector(head: _Header, source: str, model):
    """The detector the campaign evaluates, with its settings overrides applied."""
    from ..detector import load_detector
    from ..model import ModelError
    try:
        det = load_detector(model if model is not None else head.model, path=head.detector)
    except (ModelError, ValueError) as exc:
        _err(source, "model" if head.detector is None else "detector", f"cannot load the detector: {exc}")
    try:
        return det.with_settings(**head.settings)
    except TypeError as exc:
        _err(source, "settings", f"unknown detector setting ({exc})")
    except ValueError as exc:
        _err(source, "settings", str(exc))


def _thresholds(data: dict, source: str) -> list:
    thresholds = data.get("thresholds", ["adaptive", "fixed"])
    if isinstance(thresholds, str):
        thresholds = [thresholds]
    if not isinstance(thresholds, list) or not thresholds:
        _err(source, "thresholds", f"must be a non-empty list of {list(THRESHOLD_MODES)}, got {thresholds!r}")
    for t in thresholds:
        if t not in THRESHOLD_MODES:
            _err(source, "thresholds", f"unknown threshold mode {t!r}; known: {', '.join(THRESHOLD_MODES)}")
    if len(set(thresholds)) != len(thresholds):
        _err(source, "thresholds", f"lists a mode twice: {thresholds!r}")
    return thresholds


def _integers(data: dict, source: str) -> dict:
    """``seed``, ``first_seed``, ``chunk_size`` and ``fmu_sample``, by name."""
    ints = {}
    for key, default, lo in (("seed", 0, 0), ("first_seed", 100_000, 0), ("chunk_size", 200, 1),
                             ("fmu_sample", 0, 0)):
        v = data.get(key, default)
        if not _is_int(v) or v < lo:
            _err(source, key, f"must be an integer >= {lo}, got {v!r}")
        ints[key] = v
    return ints


def _zero_false_alarm(data: dict, source: str) -> bool:
    zfa = data.get("zero_false_alarm", True)
    if not isinstance(zfa, bool):
        _err(source, "zero_false_alarm", f"must be true or false, got {zfa!r}")
    return zfa


def _reference(data: dict, source: str, cal: dict) -> dict:
    """The reference levels: the detector's calibration levels, overridden by the file."""
    reference = {"noise": float(cal.get("noise", 1.0)), "uncertainty": float(cal.get("uncertainty", 0.005))}
    ref_in = data.get("reference", {})
    if not isinstance(ref_in, dict) or set(ref_in) - {"noise", "uncertainty"}:
        _err(source, "reference", f"must be a table with 'noise' and/or 'uncertainty', got {ref_in!r}")
    for k, v in ref_in.items():
        if not _is_number(v) or v < 0:
            _err(source, f"reference.{k}", f"must be a number >= 0, got {v!r}")
        reference[k] = float(v)
    return reference


def _factor_defaults(data: dict, source: str) -> dict:
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        _err(source, "defaults", f"must be a table of factors, got {defaults!r}")
    bad = sorted(set(defaults) - set(FACTORS))
    if bad:
        _err(source, f"defaults.{bad[0]}", f"unknown factor; factors: {', '.join(FACTORS)}")
    return defaults


def _group_factors(source, where, g: dict, defaults: dict, facts: ModelFacts) -> dict:
    """Every factor's specification: the group's, else the defaults', else the built-in."""
    factors = {}
    for fname, (_, dflt) in FACTORS.items():
        rawv = g.get(fname, defaults.get(fname, dflt))
        src = where if fname in g else ("defaults" if fname in defaults else "default")
        factors[fname] = _factor_spec(source, f"{src} {fname}", fname, rawv, facts)
    return factors


def _group_grid(source, where, g: dict, factors: dict) -> list:
    grid = g.get("grid", [])
    if not isinstance(grid, list) or not all(isinstance(a, str) for a in grid):
        _err(source, f"{where} grid", f"must be a list of factor names, got {grid!r}")
    for a in grid:
        if a not in FACTORS:
            _err(source, f"{where} grid", f"unknown factor {a!r}; factors: {', '.join(FACTORS)}")
        if factors[a]["kind"] == "uniform":
            _err(source, f"{where} grid", f"factor {a!r} is {{uniform = ...}}; a grid axis needs "
                                          "a list of values")
    if len(set(grid)) != len(grid):
        _err(source, f"{where} grid", f"lists a factor twice: {grid!r}")
    return grid


def _check_group_flight(source, where, g: dict, defaults: dict, factors: dict, det) -> None:
    """The group's step sizes, durations and onsets fit the detector and the flight."""
    # the thresholds were calibrated for one step: another step gives false alarms
    # (the moving-RMS windows and the discretised filter change), so refuse it here
    cal_h = det.settings.calibration_step
    if cal_h is not None:
        for h in factors["step_size"]["values"]:
            if not math.isclose(h, cal_h, rel_tol=1e-9, abs_tol=1e-15):
                _err(source, f"{src_of(g, defaults, 'step_size', where)} step_size",
                     f"{h!r} s is not the step the detector was calibrated for "
                     f"({cal_h!r} s, settings.calibration.step_size of {det.source}); "
                     f"use step_size = {cal_h!r} or recalibrate with "
                     f"'fdf-fmu calibrate --step {h!r}'")
    # whole number of steps, and a size that fits in memory (checked before any run)
    for d in factors["duration"]["values"]:
        for h in factors["step_size"]["values"]:
            steps = d / h
            if steps > MAX_STEPS:
                _err(source, f"{where} duration", f"{d!r} s at step {h!r} s is {steps:.3g} "
                                                  f"steps, over the limit of {MAX_STEPS} steps")
            if abs(d / h - round(d / h)) > 1e-6:
                _err(source, f"{where} duration", f"{d} s is not a whole number of steps of {h} s")
    onsets = factors["fault_onset"]
    hi_onset = onsets["range"][1] if onsets["kind"] == "uniform" else max(onsets["values"])
    # every flight: the draws pair any onset with any duration
    shortest = min(factors["duration"]["values"])
    if hi_onset >= shortest and any(s != NO_FAULT for s in factors["fault_surface"]["values"]):
        _err(source, f"{where} fault_onset", f"onset up to {hi_onset} s is not inside the "
                                             f"flight ({shortest} s, the shortest duration)")


def _check_group_effects(source, where, factors: dict, det) -> None:
    """The realism factors fit each other, the first fault and the model."""
    from ..flight.scenario import turbulence_states
    model = det.model
    firsts = factors["fault_surface"]["values"]
    seconds = [s for s in factors["second_fault_surface"]["values"] if s != NO_FAULT]
    if seconds and NO_FAULT in firsts:
        _err(source, f"{where} second_fault_surface", f"{seconds[0]!r} needs a first fault, but "
                                                      "fault_surface includes 'none'")
    if seconds and not any(v > 0 for v in _spec_numbers(factors["second_fault_degree"])):
        _err(source, f"{where} second_fault_degree", f"second_fault_surface {seconds[0]!r} is "
                                                     "damaged by nothing: give a degree > 0")
    both = sorted(set(seconds) & set(firsts))
    if both:
        _err(source, f"{where} second_fault_surface", f"{both[0]!r} can also be the first fault "
                                                      f"(fault_surface); use {ANY_OTHER!r} or "
                                                      "disjoint lists")
    onsets = factors["second_fault_onset"]
    hi = onsets["range"][1] if onsets["kind"] == "uniform" else max(
        [v for v in onsets["values"] if v != SAME_ONSET], default=-1.0)
    if seconds and hi >= max(factors["duration"]["values"]):
        _err(source, f"{where} second_fault_onset", f"onset up to {hi} s is not inside the "
                                                    f"flight ({max(factors['duration']['values'])} s)")
    for key, off in (("actuator_scale", 1.0), ("actuator_scale_error", 0.0)):
        if any(v != off for v in _spec_numbers(factors[key])) and \
                model.inputs_are != "commands":
            _err(source, f"{where} {key}", f"needs a model whose inputs are commands through "
                                           f"actuators; model {model.name!r} has inputs_are = "
                                           f"{model.inputs_are!r}")
    if any(v > 0 for v in _spec_numbers(factors["turbulence_rms"])):
        try:
            turbulence_states(model)
        except ScenarioError as exc:
            _err(source, f"{where} turbulence_rms", str(exc))
    for d in factors["measurement_delay"]["values"]:
        per = model.measurement_delays if d == DECLARED else (d if isinstance(d, tuple) else (d,))
        for h in factors["step_size"]["values"]:
            for j, dj in enumerate(per):
                if abs(dj / h - round(dj / h)) > 1e-9 * max(dj / h, 1.0):
                    out = model.output_names[j] if len(per) > 1 else "every output"
                    _err(source, f"{where} measurement_delay", f"{dj!r} s ({out}) is not a "
                                                               f"multiple of the step {h!r} s")


def _spec_numbers(spec: dict) -> list:
    """The numbers a factor specification can give (both ends of a uniform range)."""
    return list(spec["range"]) if spec["kind"] == "uniform" else list(spec["values"])


def _group(source, gi: int, g: dict, names: set, defaults: dict, det, facts) -> Group:
    """Group ``gi`` of the file, checked; its name is added to ``names``."""
    gname = g.get("name", f"group{gi}")
    where = f"group {gname!r}"
    if not isinstance(gname, str) or not gname or gname in names:
        _err(source, f"group[{gi}].name", f"must be a unique non-empty string, got {gname!r}")
    names.add(gname)
    bad = sorted(set(g) - _GROUP_KEYS)
    if bad:
        _err(source, f"{where} field {bad[0]!r}", f"unknown field; group fields: "
                                                f"name, runs, grid, {', '.join(FACTORS)}")
    runs = g.get("runs")
    if not _is_int(runs) or not 1 <= runs <= MAX_RUNS:
        _err(source, f"{where} runs", f"must be an integer from 1 to {MAX_RUNS} (MAX_RUNS), "
                                      f"got {runs!r}")
    factors = _group_factors(source, where, g, defaults, facts)
    grid = _group_grid(source, where, g, factors)
    _check_group_flight(source, where, g, defaults, factors, det)
    _check_group_effects(source, where, factors, det)
    return Group(gname, int(runs), tuple(grid), factors)


def _groups(data: dict, source: str, defaults: dict, det, facts) -> list:
    groups_raw = data.get("group")
    if not isinstance(groups_raw, list) or not groups_raw or not all(isinstance(g, dict) for g in groups_raw):
        _err(source, "group", "needs at least one [[group]] table (a list of objects in JSON)")
    names = set()
    return [_group(source, gi, g, names, defaults, det, facts) for gi, g in enumerate(groups_raw)]


#: Most runs of one group: a campaign holds every run's scenario in memory.
MAX_RUNS = 10_000_000


def _check_seed_clash(source, ints: dict, total: int, cal_seeds: set) -> None:
    """The runs' scenario seeds stay clear of the detector's calibration seeds."""
    first = ints["first_seed"]
    clash = sorted(c for c in cal_seeds if first <= c < first + total)  # no set of every run
    if clash:
        _err(source, "first_seed", f"runs would use scenario seeds {ints['first_seed']}…"
                                   f"{ints['first_seed'] + total - 1}, which include the detector's "
                                   f"calibration seeds {clash[0]}…{clash[-1]}; evaluate on other seeds")


def _tail_seeds(cal: dict) -> set:
    """The seeds of the calibration's false-alarm tail flights ([first, stop) in its
    diagnosis record; none in a detector calibrated before them)."""
    diagnosis = cal.get("diagnosis")
    tail = diagnosis.get("tail_seeds") if isinstance(diagnosis, dict) else None
    if not (isinstance(tail, list) and len(tail) == 2 and all(_is_int(x) for x in tail)):
        return set()
    return set(range(int(tail[0]), int(tail[1])))


def _worst_case_of(data: dict, source: str, surfaces, cal_seeds: set) -> dict:
    wc = data.get("worst_case", {})
    if not isinstance(wc, dict):
        _err(source, "worst_case", f"must be a table, got {wc!r}")
    bad = sorted(set(wc) - _WORST_KEYS)
    if bad:
        _err(source, f"worst_case.{bad[0]}", f"unknown field; known: {', '.join(sorted(_WORST_KEYS))}")
    return _worst_case_settings(source, wc, surfaces, cal_seeds)


def campaign_from_dict(data, source: str = "<dict>", model=None) -> Campaign:
    """Validate a campaign given as a dict (the parsed TOML/JSON); see :func:`load_campaign`.

    Parameters
    ----------
    data : dict
        The parsed campaign file.
    source : str
        Where it came from (named in every message; its stem is the default name).
    model : str, optional
        Model name or file overriding the file's ``model``.

    Returns
    -------
    Campaign

    Raises
    ------
    CampaignError
        Naming the source, the field and the value, on the first problem found.
    """
    if not isinstance(data, dict):
        raise CampaignError(f"{source}: a campaign must be a table/object, got {type(data).__name__}")
    raw = copy.deepcopy(data)
    head = _header(data, source)
    det = _header_detector(head, source, model)
    surfaces = list(det.model.input_names)
    thresholds = _thresholds(data, source)
    ints = _integers(data, source)
    zfa = _zero_false_alarm(data, source)
    cal = det.settings.calibration or {}
    reference = _reference(data, source, cal)
    defaults = _factor_defaults(data, source)
    facts = ModelFacts.of(det.model)
    groups = _groups(data, source, defaults, det, facts)

    total = sum(g.runs for g in groups)
    check_campaign_size(groups, ints["chunk_size"], det.model, source)
    cal_seeds = set(int(s) for s in cal.get("seeds", [])) | _tail_seeds(cal)
    _check_seed_clash(source, ints, total, cal_seeds)
    worst = _worst_case_of(data, source, surfaces, cal_seeds)

    return Campaign(name=head.name, description=head.description, model=head.model,
                    detector=head.detector, settings=dict(head.settings),
                    thresholds=tuple(thresholds), seed=ints["seed"],
                    first_seed=ints["first_seed"], chunk_size=ints["chunk_size"],
                    groups=tuple(groups), zero_false_alarm=zfa, reference=reference,
                    fmu_sample=ints["fmu_sample"], worst_case=worst, source=source, raw=raw,
                    inputs=input_digests(det), facts=facts)


def _digest_file(path, fallback) -> str:
    """SHA-256 (16 hex digits) of a file's bytes, or of ``fallback`` (JSON) when the
    thing was not read from a file."""
    try:
        data = Path(path).read_bytes()
    except (OSError, TypeError, ValueError):
        data = json.dumps(fallback, sort_keys=True, default=str).encode()
    return hashlib.sha256(data).hexdigest()[:16]


def input_digests(det) -> dict:
    """Digests of a detector's model file and detector file contents and the package
    version: what a campaign's results depend on besides the campaign itself."""
    from .. import __version__
    return {"model": _digest_file(det.model.source, det.model.to_dict()),
            "model_file": det.model.source,
            "detector": _digest_file(det.source, {"bank": det.bank.to_dict(),
                                                  "settings": det.settings.to_dict()}),
            "detector_file": det.source, "version": __version__}


def _worst_case_settings(source, wc, surfaces, cal_seeds) -> dict:
    """The worst-case search's settings; ``surfaces``: the model's input names (the
    default manoeuvres are those that can drive it)."""
    usable = list(default_manoeuvres(surfaces))
    out = {"enabled": True, "manoeuvres": usable, "amplitude": [0.25, 1.5],
           "seeds": [900_000, 900_016], "onset": 5.0, "degree_range": [0.002, 0.3],
           "degree_points": 16, "isolation_seeds": [910_000, 910_008],
           "isolation_manoeuvre": "hard" if "hard" in usable else usable[0],
           "isolation_amplitude": 1.0, "refine_steps": 5}
    out.update(wc)
    if not isinstance(out["enabled"], bool):
        _err(source, "worst_case.enabled", f"must be true or false, got {out['enabled']!r}")
    if not isinstance(out["manoeuvres"], list) or not out["manoeuvres"]:
        _err(source, "worst_case.manoeuvres",
             f"must be a non-empty list of manoeuvres, got {out['manoeuvres']!r}")
    for key, names in (("manoeuvres", out["manoeuvres"]),
                       ("isolation_manoeuvre", [out["isolation_manoeuvre"]])):
        for m in names:
            why = manoeuvre_problem(m, surfaces)
            if why is not None:
                _err(source, f"worst_case.{key}", f"{m!r} cannot drive this model: {why}")
    for key in ("amplitude", "degree_range"):
        r = out[key]
        if not (isinstance(r, list) and len(r) == 2 and all(_is_number(x) and x >= 0 for x in r) and r[0] < r[1]):
            _err(source, f"worst_case.{key}", f"must be [lo, hi] with 0 <= lo < hi, got {r!r}")
    if out["degree_range"][1] > 1 or out["degree_range"][0] <= 0:
        _err(source, "worst_case.degree_range", f"Z must lie in (0, 1] (the search steps "
                                                f"geometrically), got {out['degree_range']!r}")
    for key in ("seeds", "isolation_seeds"):
        r = out[key]
        if not (isinstance(r, list) and len(r) == 2 and all(_is_int(x) and x >= 0 for x in r) and r[0] < r[1]):
            _err(source, f"worst_case.{key}", f"must be [first, stop) integer seeds, got {r!r}")
        clash = {c for c in cal_seeds if r[0] <= c < r[1]}
        if clash:
            _err(source, f"worst_case.{key}", f"seeds {r!r} include calibration seeds {sorted(clash)}")
    for key, lo in (("degree_points", 2), ("refine_steps", 0)):
        if not _is_int(out[key]) or out[key] < lo:
            _err(source, f"worst_case.{key}", f"must be an integer >= {lo}, got {out[key]!r}")
    for key in ("onset", "isolation_amplitude"):
        if not _is_number(out[key]) or out[key] < 0:
            _err(source, f"worst_case.{key}", f"must be a number >= 0, got {out[key]!r}")
    return out
