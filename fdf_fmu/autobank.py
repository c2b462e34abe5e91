"""Automatic filter bank: which surfaces share a detection filter, and with which spectra.

The objective, in order (documented because it decides the answer):

1. **Admissible filters only.**  Every filter's faults are mutually detectable
   (:func:`~fdf_fmu.analysis.analyse_faults`: output separable, ``C T_i`` independent,
   ``Σ v_i <= n``, at most one fault per output), its normalised separability margin is at
   least ``min_margin``, the design succeeds with ``cond(V) <= max_condition``, and it
   holds no pair of surfaces whose output directions ``C A^(v-1) b_i`` are nearly
   collinear (``|cos| >= collinear_cos``): such a pair could only be told apart inside one
   filter through a tiny margin, i.e. a huge noise gain.
2. **Fewest filters.**  Inside a filter, isolation is structural: the invariant detection
   spaces keep each fault's residual in its own direction for all time.  Between filters
   it rests on the purity of a response the design does not constrain.  So a bank with
   fewer filters isolates more pairs by construction (and costs fewer observers).
3. **Best worst filter.**  A filter's quality is ``margin × σ_min(V)/σ_max(V)`` (its
   normalised output-separability margin times the inverse condition number of its
   assigned left eigenvectors, both in (0, 1]); the bank's score is its worst filter's.

Set partitions are enumerated exhaustively up to ``exhaustive_max`` surfaces (Bell(6) =
203; the designs are cached per block, at most ``2^m - 1``), and searched by a beam over
surfaces beyond (a block that fails the monotone tests, margin, collinearity, ``q`` and
``Σ v_i``, never becomes admissible by adding surfaces, so partial partitions holding one
are dropped).

Spectra rule (:func:`spectra_rule`): with ``ω = max |λ(A)|`` (the model's fastest mode,
1 rad/s if ``A`` has none above 1e-6), the base rate ``a`` is ``1.5 ω`` rounded to one
significant digit; ``Λ_i = {-a, -7a/6, -8a/6, …}`` (``v_i`` values) and ``Λ_0 = {-2a/3,
-a, -4a/3, …}`` (``v_0`` values).  On the fighter (ω = 1.9 rad/s) this gives ``a = 3``,
``Λ_i = {-3}`` and, for ``v_0 = 2``, the paper's ``Λ_0 = {-2, -3}``.  If the design fails
there (an eigenvalue on an invariant zero, dependent eigenvectors), the whole set is
scaled by 1.1, 1.2, … (up to 4 tries) and the spectra used are recorded.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from .analysis import analyse_faults, detection_order
from .bank import FilterBank, FilterSpec
from .design import DesignWarning, check_spectra, design_filter
from .errors import DesignError
from .model import LinearModel, zoh

__all__ = ["choose_bank", "BankChoice", "FilterScore", "Alternative", "spectra_rule",
           "base_rate", "output_direction_cosines", "set_partitions", "format_bank_choice"]


@dataclass(frozen=True)
class FilterScore:
    """One candidate filter (a block of the partition) and why it is or is not admissible.

    Attributes
    ----------
    faults : tuple of str
    admissible : bool
    reason : str
        Empty when admissible, else what fails, with the number.
    detection_orders : tuple of int
    margin : float
        Normalised output-separability margin (σ_min of the unit output directions).
    condition_number : float
        ``cond(V)`` of the design (``inf`` if it failed).
    sigma_min_V : float
    score : float
        ``margin / condition_number`` (0 when not admissible).
    spectra : tuple of tuple of float
        ``[Λ_0, Λ_1, …]`` used (continuous time, 1/s).
    """

    faults: tuple
    admissible: bool
    reason: str
    detection_orders: tuple = ()
    margin: float = 0.0
    condition_number: float = math.inf
    sigma_min_V: float = 0.0
    score: float = 0.0
    spectra: tuple = ()


@dataclass(frozen=True)
class Alternative:
    """A partition considered: its filters, score and the verdict."""

    partition: tuple
    n_filters: int
    score: float
    worst_margin: float
    worst_condition: float
    admissible: bool
    verdict: str

    def to_dict(self):
        return {"partition": [list(b) for b in self.partition], "n_filters": self.n_filters,
                "score": self.score, "worst_margin": self.worst_margin,
                "worst_condition": _finite(self.worst_condition), "admissible": self.admissible,
                "verdict": self.verdict}


@dataclass(frozen=True)
class BankChoice:
    """Result of :func:`choose_bank`.

    Attributes
    ----------
    bank : FilterBank
        The chosen bank (spectra in continuous time).
    score : float
        The chosen bank's score (its worst filter's ``margin / cond(V)``).
    filters : tuple of FilterScore
        The chosen filters, in bank order.
    alternatives : tuple of Alternative
        Every partition evaluated, best first; each verdict says why it lost.
    collinear_pairs : tuple of (str, str, float)
        Surface pairs with ``|cos| >= collinear_cos`` between their output directions:
        never in one filter, and poorly isolable from each other in any bank.
    excluded : tuple of (str, str)
        Surfaces left out of every filter and why (undetectable).
    base_rate : float
        ``a`` of :func:`spectra_rule` (1/s).
    search : str
        ``"exhaustive"`` or ``"beam"``.
    h : float or None
        The step the filters were assessed for (``None``: continuous).
    """

    bank: FilterBank
    score: float
    filters: tuple
    alternatives: tuple
    collinear_pairs: tuple
    excluded: tuple
    base_rate: float
    search: str
    h: float | None

    @property
    def partition(self) -> tuple:
        return tuple(tuple(s.faults) for s in self.bank.filters)

    def rank_of(self, partition) -> int | None:
        """1-based rank of ``partition`` (blocks in any order) among the alternatives."""
        key = _canonical(partition)
        for k, alt in enumerate(self.alternatives, 1):
            if _canonical(alt.partition) == key:
                return k
        return None

    def to_dict(self):
        return {"bank": self.bank.to_dict(), "score": self.score,
                "filters": [{"faults": list(f.faults), "margin": f.margin,
                             "condition_number": _finite(f.condition_number),
                             "sigma_min_V": f.sigma_min_V, "score": f.score,
                             "detection_orders": list(f.detection_orders)}
                            for f in self.filters],
                "alternatives": [a.to_dict() for a in self.alternatives],
                "collinear_pairs": [list(p) for p in self.collinear_pairs],
                "excluded": [list(e) for e in self.excluded], "base_rate": self.base_rate,
                "search": self.search, "h": self.h}


def _finite(x):
    return x if math.isfinite(x) else None


def _canonical(partition):
    return frozenset(frozenset(b) for b in partition)


# ------------------------------------------------------------------------- spectra rule

def base_rate(A) -> float:
    """``a`` = ``1.5 max |λ(A)|`` rounded to one significant digit (1.5 if ``A`` has no
    eigenvalue above 1e-6 in magnitude): faster than every open-loop mode."""
    w = float(np.max(np.abs(np.linalg.eigvals(np.asarray(A, float)))))
    x = 1.5 * (w if w > 1e-6 else 1.0)
    e = math.floor(math.log10(x))
    return float(round(x / 10 ** e) * 10 ** e)


def spectra_rule(orders, n, a) -> tuple:
    """``[Λ_0, Λ_1, …]`` of the module's rule for detection orders ``orders``, state
    dimension ``n`` and base rate ``a`` (1/s): distinct real values within each set."""
    v0 = n - sum(orders)
    lam0 = tuple(-a * (2 + k) / 3 for k in range(v0))
    return (lam0, *(tuple(-a * (6 + k) / 6 for k in range(v)) for v in orders))


# -------------------------------------------------------------------- pairwise geometry

def output_direction_cosines(A, C, F, *, rtol=1e-9) -> np.ndarray:
    """``|cos|`` of the angle between the output directions ``C A^(v_i - 1) f_i`` of every
    pair of columns of ``F`` (``nan`` for an undetectable column)."""
    A, C, F = (np.asarray(M, float) for M in (A, C, F))
    q = F.shape[1]
    dirs = np.full((C.shape[0], q), np.nan)
    for i in range(q):
        try:
            v = detection_order(A, C, F[:, i], rtol=rtol)
        except DesignError:
            continue
        d = C @ np.linalg.matrix_power(A, v - 1) @ F[:, i]
        dirs[:, i] = d / np.linalg.norm(d)
    return np.abs(dirs.T @ dirs)


def set_partitions(items):
    """Every set partition of ``items`` (lists of lists; Bell(len(items)) of them)."""
    items = list(items)
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for p in set_partitions(rest):
        for i in range(len(p)):
            yield p[:i] + [[first] + p[i]] + p[i + 1:]
        yield [[first]] + p


# ---------------------------------------------------------------------- block scoring

class _Scorer:
    """Scores blocks of surfaces (cached): the monotone tests, then the design."""

    def __init__(self, model, h, a, min_margin, max_condition, collinear_cos, cos):
        self.model, self.h, self.a = model, h, a
        self.min_margin, self.max_condition, self.collinear_cos = min_margin, max_condition, collinear_cos
        self.cos = cos
        if h is None:
            self.A, self.F = model.A, model.B
        else:
            self.A, self.F = zoh(model.A, model.B, h)
        self.cache, self.margins = {}, {}

    def direction(self, i):
        """Unit output direction ``C A^(v-1) f_i`` of surface ``i``."""
        f = self.F[:, i]
        v = detection_order(self.A, self.model.C, f)
        d = self.model.C @ np.linalg.matrix_power(self.A, v - 1) @ f
        return d / np.linalg.norm(d)

    def monotone_failure(self, idx) -> str:
        """Why a block fails a test that no superset can pass ('' if none does)."""
        names = self.model.input_names
        if len(idx) > self.model.n_outputs:
            return f"{len(idx)} faults for {self.model.n_outputs} outputs"
        for x in range(len(idx)):
            for y in range(x + 1, len(idx)):
                c = self.cos[idx[x], idx[y]]
                if c >= self.collinear_cos:
                    return (f"{names[idx[x]]} and {names[idx[y]]} nearly collinear in the "
                            f"outputs (|cos| = {c:.4f} >= {self.collinear_cos:g})")
        return ""

    def score(self, idx) -> FilterScore:
        key = tuple(sorted(idx))
        if key not in self.cache:
            self.cache[key] = self._score(key)
        return self.cache[key]

    def _score(self, idx) -> FilterScore:
        names = tuple(self.model.input_names[i] for i in idx)
        why = self.monotone_failure(idx)
        if why:
            return FilterScore(names, False, why)
        an = analyse_faults(self.A, self.model.C, self.F[:, list(idx)], require_solvable=False)
        if an.v0 < 0:
            return FilterScore(names, False, f"Σ v_i = {sum(an.detection_orders)} > n = "
                               f"{self.model.n_states}", an.detection_orders)
        if not an.mutually_detectable:
            return FilterScore(names, False, "not mutually detectable (margin "
                               f"{an.separability_margin_normalised:.2e} or dependent C T_i)",
                               an.detection_orders, an.separability_margin_normalised)
        if an.separability_margin_normalised < self.min_margin:
            return FilterScore(names, False, f"separability margin "
                               f"{an.separability_margin_normalised:.4f} < {self.min_margin:g}",
                               an.detection_orders, an.separability_margin_normalised)
        return self._design(names, idx, an)

    def _design(self, names, idx, an) -> FilterScore:
        base = spectra_rule(an.detection_orders, self.model.n_states, self.a)
        last = ""
        for k in range(5):
            spectra = tuple(tuple(x * (1 + 0.1 * k) for x in s) for s in base)
            try:
                d = self._design_one(idx, spectra)
            except DesignError as exc:
                last = str(exc)
                continue
            cond = d.condition_number
            margin = an.separability_margin_normalised
            if cond > self.max_condition:
                return FilterScore(names, False, f"cond(V) = {cond:.3g} > {self.max_condition:g}",
                                   an.detection_orders, margin, cond,
                                   float(d.singular_values_V[-1]), 0.0, spectra)
            return FilterScore(names, True, "", an.detection_orders, margin, cond,
                               float(d.singular_values_V[-1]), margin / cond, spectra)
        return FilterScore(names, False, f"design failed: {last}", an.detection_orders,
                           an.separability_margin_normalised)

    def _design_one(self, idx, spectra):
        check_spectra(spectra, [len(s) for s in spectra[1:]], len(spectra[0]))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DesignWarning)  # judged by max_condition instead
            if self.h is None:
                return design_filter(self.A, self.model.C, self.F[:, list(idx)], spectra)
            zs = [np.exp(np.asarray(s, complex) * self.h) for s in spectra]
            return design_filter(self.A, self.model.C, self.F[:, list(idx)], zs,
                                 domain="discrete")


# ------------------------------------------------------------------------------ search

def _evaluate(scorer, partition):
    """(admissible, score, worst margin, worst cond, first failure) of one partition."""
    blocks = [scorer.score(b) for b in partition]
    bad = [b for b in blocks if not b.admissible]
    margin = min(b.margin for b in blocks)
    cond = max(b.condition_number for b in blocks)
    if bad:
        return False, 0.0, margin, cond, f"filter {{{', '.join(bad[0].faults)}}}: {bad[0].reason}"
    return True, min(b.score for b in blocks), margin, cond, ""


def _exhaustive(scorer, idx):
    return [tuple(tuple(b) for b in p) for p in set_partitions(idx)]


def _beam(scorer, idx, width):
    """Partial partitions grown one surface at a time; a partial one whose block fails a
    monotone test is dropped, the rest are ranked by (filters, worst block margin)."""
    beam = [()]
    for s in idx:
        grown = []
        for p in beam:
            for k in range(len(p) + 1):
                blocks = [list(b) for b in p] + [[]]
                blocks[k].append(s)
                blocks = [tuple(b) for b in blocks if b]
                if scorer.monotone_failure(blocks[k] if k < len(p) else (s,)):
                    continue
                grown.append(tuple(blocks))
        rank = lambda p: (len(p), -min(_partial_margin(scorer, b) for b in p))  # noqa: E731
        beam = sorted(grown, key=rank)[:width]
    return beam


def _partial_margin(scorer, block):
    """σ_min of the block's unit output directions (cached): the margin without the
    invariant zeros that analyse_faults also computes."""
    key = tuple(sorted(block))
    if key not in scorer.margins:
        D = np.column_stack([scorer.direction(i) for i in key])
        scorer.margins[key] = float(np.linalg.svd(D, compute_uv=False)[-1]) \
            if len(key) <= D.shape[0] else 0.0
    return scorer.margins[key]


def _no_bank_message(ranked, names, idx, cos, collinear_cos, min_margin, max_condition,
                     shown=3) -> str:
    """Why no partition is admissible: the distinct reasons of the first candidates (fewest
    filters first), the collinear pairs that no bank can separate, and what to change."""
    reasons, seen = [], set()
    for p, (_ok, _s, _m, _c, why) in ranked:
        key = why.split(": ", 1)[-1]  # the reason without the failing filter's name
        if key not in seen:
            seen.add(key)
            part = " | ".join(", ".join(names[i] for i in b) for b in p)
            reasons.append(f"[{part}]: {why}")
        if len(reasons) == shown:
            break
    pairs = [f"{names[i]} and {names[j]} (|cos| {cos[i, j]:.4f})"
             for x, i in enumerate(idx) for j in idx[x + 1:] if cos[i, j] >= collinear_cos]
    alike = (f"; {'; '.join(pairs)} are nearly collinear in the outputs: no bank tells them "
             "apart from these outputs, so monitor one of each such pair or measure more"
             if pairs else "")
    return (f"no admissible filter bank for {[names[i] for i in idx]} (margin >= "
            f"{min_margin:g}, cond(V) <= {max_condition:g}): {len(ranked)} partitions fail, "
            f"the first with distinct reasons: {'; '.join(reasons)}{alike}; monitor fewer "
            "surfaces (--faults), or relax min_margin / max_condition "
            "(fdf_fmu.autobank.choose_bank)")


def _rank(evaluated):
    """Admissible first, then fewest filters, then best score."""
    return sorted(evaluated, key=lambda e: (not e[1][0], len(e[0]), -e[1][1], -e[1][2]))


def _verdicts(ranked, names):
    best_p, (_, best_s, *_rest) = ranked[0]
    out = []
    for k, (p, (ok, score, margin, cond, why)) in enumerate(ranked):
        part = tuple(tuple(names[i] for i in b) for b in p)
        if k == 0:
            verdict = "chosen" if ok else f"no admissible bank: {why}"
        elif not ok:
            verdict = f"rejected: {why}"
        elif len(p) > len(best_p):
            verdict = f"rejected: {len(p)} filters, the chosen bank needs {len(best_p)}"
        elif abs(score - best_s) <= 1e-9 * best_s:
            verdict = "ties with the chosen (e.g. its mirror image); the first found is kept"
        else:
            pct = 100 * (1 - score / best_s) if best_s > 0 else 0.0
            verdict = f"rejected: score {score:.4f}, {pct:.1f} % below the chosen {best_s:.4f}"
        out.append(Alternative(part, len(p), score, margin, cond, ok, verdict))
    return tuple(out)


def choose_bank(model: LinearModel, surfaces=None, *, h=None, min_margin=0.05,
                max_condition=1e4, collinear_cos=0.99, exhaustive_max=6, beam_width=40,
                name="auto") -> BankChoice:
    """Choose the partition of ``surfaces`` into detection filters, and their spectra.

    Parameters
    ----------
    model : LinearModel
    surfaces : sequence of str, optional
        Surfaces to monitor (default: every input of ``model``).
    h : float, optional
        Assess the exact sampled-data design for step ``h`` (Φ, Γ columns, ``e^{λh}``)
        instead of the continuous one.  The bank's spectra stay continuous.
    min_margin : float
        Least normalised output-separability margin of a filter.
    max_condition : float
        Largest ``cond(V)`` of a filter.
    collinear_cos : float
        Two surfaces with ``|cos| >=`` this between their output directions never share
        a filter (and are reported in ``collinear_pairs``).
    exhaustive_max : int
        Enumerate every set partition up to this many surfaces; beam search beyond.
    beam_width : int
        Partial partitions kept per step of the beam search.
    name : str
        Name of the bank.

    Returns
    -------
    BankChoice

    Raises
    ------
    DesignError
        No partition is admissible (the message gives the best candidate's failure), a
        surface is unknown, or every surface is undetectable.

    Notes
    -----
    The objective and the spectra rule are in the module docstring.  A model with
    actuators is searched on its airframe (:meth:`LinearModel.aircraft_model`): the
    runtime runs the actuators open loop beside the bank.
    """
    model = model.aircraft_model()
    names = list(model.input_names if surfaces is None else surfaces)
    all_idx = [model.input_index(s) for s in names]
    a = base_rate(model.A)
    probe = _Scorer(model, h, a, min_margin, max_condition, collinear_cos, None)
    cos = np.full((model.n_inputs, model.n_inputs), np.nan)
    cos[np.ix_(all_idx, all_idx)] = output_direction_cosines(probe.A, model.C, probe.F[:, all_idx])
    excluded = tuple((model.input_names[i], "undetectable: C A^k b = 0 for every k")
                     for i in all_idx if np.isnan(cos[i, i]))
    idx = [i for i in all_idx if not np.isnan(cos[i, i])]
    if not idx:
        raise DesignError("no requested surface reaches the outputs: nothing to monitor")
    scorer = _Scorer(model, h, a, min_margin, max_condition, collinear_cos, cos)
    search = "exhaustive" if len(idx) <= exhaustive_max else "beam"
    cands = _exhaustive(scorer, idx) if search == "exhaustive" else _beam(scorer, idx, beam_width)
    ranked = _rank([(p, _evaluate(scorer, p)) for p in cands])
    alts = _verdicts(ranked, model.input_names)
    best, (ok, score, *_r, why) = ranked[0]
    if not ok:
        raise DesignError(_no_bank_message(ranked, model.input_names, idx, cos, collinear_cos,
                                           min_margin, max_condition))
    filters = tuple(scorer.score(b) for b in best)
    bank = FilterBank(tuple(FilterSpec(f"filter{k + 1}", tuple(model.input_names[i] for i in b),
                                       f.spectra) for k, (b, f) in enumerate(zip(best, filters))),
                      name=name)
    pairs = tuple((model.input_names[i], model.input_names[j], float(cos[i, j]))
                  for x, i in enumerate(idx) for j in idx[x + 1:] if cos[i, j] >= collinear_cos)
    return BankChoice(bank, score, filters, alts, pairs, excluded, a, search, h)


def format_bank_choice(choice: BankChoice, max_alternatives=12) -> str:
    """Why the bank was chosen: its filters with margins and conditioning, the surfaces
    that are poorly isolable, and the best alternatives with the reason each lost."""
    lines = [f"bank {choice.bank.name!r}: {len(choice.filters)} filter(s), score "
             f"{choice.score:.4f} (worst filter's margin / cond(V)); {choice.search} search, "
             f"{len(choice.alternatives)} partition(s), base rate a = {choice.base_rate:g} 1/s"
             + ("" if choice.h is None else f", assessed at h = {choice.h:g} s"),
             "  objective: admissible filters only, then the fewest filters, then the best "
             "worst filter (margin × σ_min(V)/σ_max(V))"]
    for spec, f in zip(choice.bank.filters, choice.filters):
        spectra = "; ".join("{" + ", ".join(f"{x:g}" for x in s) + "}" for s in f.spectra)
        lines.append(f"  {spec.name}: {', '.join(f.faults)}  margin {f.margin:.4f}  cond(V) "
                     f"{f.condition_number:.3g}  σ_min(V) {f.sigma_min_V:.3f}  Λ = {spectra}")
    for a, b, c in choice.collinear_pairs:
        lines.append(f"  not isolable from each other: {a} and {b} (|cos| = {c:.4f} between "
                     "their output directions)")
    for s, why in choice.excluded:
        lines.append(f"  excluded: {s}: {why}")
    lines.append("  alternatives (best first):")
    for alt in choice.alternatives[1:max_alternatives + 1]:
        part = " | ".join(", ".join(b) for b in alt.partition)
        lines.append(f"    [{part}]  margin {alt.worst_margin:.4f}  cond {alt.worst_condition:.3g}"
                     f"  -> {alt.verdict}")
    if len(choice.alternatives) > max_alternatives + 1:
        lines.append(f"    … {len(choice.alternatives) - max_alternatives - 1} more")
    return "\n".join(lines)
