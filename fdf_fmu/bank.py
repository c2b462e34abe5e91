"""Filter banks: which faults each detection filter isolates and with which spectra,
read from a file (JSON or TOML), designed continuous (the paper's view) or for a
sampled-data step ``h`` (what runs).

The discrete design of a continuous filter spec for communication step ``h``:
the plant held by a zero-order hold is exactly ``x_{k+1} = Φ x_k + Γ u_k`` with
``Φ = e^{A h}``, ``Γ = ∫_0^h e^{A s} ds B`` (:func:`zoh`); surface damage enters as
``γ_i μ_{i,k}`` with ``γ_i`` the column of ``Γ``.  The same left-eigenvector assignment
is applied to ``(Φ, C, [γ_i])`` with the eigenvalues mapped by ``z = e^{λ h}``.  The
discrete filter therefore has exactly the modes the continuous design would have if
sampled, keeps the *discrete* fault directions invariant, and gives a fault-free
residual at round-off level against an exact ZOH plant, with no ``O(h)`` error.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .analysis import DesignError
from .design import FilterDesign, design_filter
from .model import (MODEL_NAME_PATTERN, LinearModel, ModelError, check_keys, communication_zoh,
                    json_loads_unique,
                    name_from_stem, zoh)

__all__ = ["FilterSpec", "FilterBank", "paper_bank", "load_bank", "bank_from_dict",
           "design_bank", "zoh", "default_spectra", "parse_eigenvalue", "BANK_KEYS",
           "FILTER_KEYS"]


@dataclass(frozen=True)
class FilterSpec:
    """One detection filter of a bank: the surfaces it isolates and its spectra
    ``[Λ_0, Λ_1, …, Λ_q]`` in continuous time (1/s)."""

    name: str
    faults: tuple
    spectra: tuple

    def to_dict(self):
        """The bank-file form; without spectra (the design's defaults) the key is left out,
        as a bank file may."""
        enc = lambda z: [c.real if c.imag == 0 else [c.real, c.imag] for c in map(complex, z)]
        d = {"name": self.name, "faults": list(self.faults)}
        if self.spectra is not None:
            d["spectra"] = [enc(s) for s in self.spectra]
        return d


@dataclass(frozen=True)
class FilterBank:
    """Detection filters that together cover the monitored surfaces."""

    filters: tuple
    name: str = "bank"

    @property
    def surfaces(self) -> list[str]:
        """Monitored surfaces in bank order (filter by filter)."""
        return [f for spec in self.filters for f in spec.faults]

    def to_dict(self):
        return {"name": self.name, "filters": [f.to_dict() for f in self.filters]}


def paper_bank() -> FilterBank:
    """The seed paper's bank (section 5): filter 1 isolates right/left horizontal tail
    and rudder with ``Λ_0 = {-2, -3}``, ``Λ_i = {-3}``; filter 2 isolates right/left
    aileron with every eigenvalue at -3 (which reproduces the printed ``L2``)."""
    return FilterBank((
        FilterSpec("tail_rudder", ("right_horizontal_tail", "left_horizontal_tail", "rudder"),
                   ((-2.0, -3.0), (-3.0,), (-3.0,), (-3.0,))),
        FilterSpec("ailerons", ("right_aileron", "left_aileron"),
                   ((-3.0, -3.0, -3.0), (-3.0,), (-3.0,))),
    ), name="paper")


def default_spectra(orders, n):
    """Distinct real spectra for a fault set without given spectra: ``Λ_0`` from -2
    downwards, ``Λ_i`` from -3 downwards, in steps of 0.5 (1/s)."""
    v0 = n - sum(orders)
    out = [tuple(-2.0 - 0.5 * k for k in range(v0))]
    for v in orders:
        out.append(tuple(-3.0 - 0.5 * k for k in range(v)))
    return tuple(out)


def parse_eigenvalue(x, where):
    """One eigenvalue from a number, ``[re, im]`` or a string such as ``'-1+2j'``
    (strings are for the command line; :func:`bank_from_dict` refuses them in files)."""
    if isinstance(x, bool):
        raise DesignError(f"{where}: eigenvalue {x!r} is not a number")
    if isinstance(x, (int, float)):
        if not math.isfinite(x):
            raise DesignError(f"{where}: eigenvalue {x!r} is not finite")
        return complex(x)
    if isinstance(x, (list, tuple)) and len(x) == 2 and all(
            isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in x):
        return complex(x[0], x[1])
    if isinstance(x, str):
        try:
            z = complex(x.replace(" ", "").replace("i", "j"))
        except ValueError:
            pass
        else:
            if math.isfinite(z.real) and math.isfinite(z.imag):
                return z
    raise DesignError(f"{where}: cannot read eigenvalue {x!r}; write a number, "
                      "[re, im] or a string such as '-2+1j'")


#: Keys of a bank file and of one of its filters.
BANK_KEYS = frozenset({"name", "description", "filters"})
FILTER_KEYS = frozenset({"name", "faults", "spectra"})
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
#: A bank's name obeys the model-name rule: it becomes part of file names.
_BANK_NAME = MODEL_NAME_PATTERN


def _file_eigenvalue(x, where):
    """An eigenvalue in a bank file: a JSON/TOML number or ``[re, im]``.  A string is
    refused there (a quoted number is a typo, not a spelling of a number)."""
    if isinstance(x, str):
        raise DesignError(f"{where}: eigenvalue {x!r} is a string; write a number, or "
                          "[re, im] for a complex eigenvalue")
    return parse_eigenvalue(x, where)


def bank_from_dict(data, source="<dict>") -> FilterBank:
    """Build a :class:`FilterBank` from ``{"name": …, "filters": [{"name", "faults",
    "spectra"}, …]}``.

    Strict: the keys are those of :data:`BANK_KEYS` and :data:`FILTER_KEYS` (others are
    refused with a "did you mean"); names are strings (the bank name a safe file name,
    filter names and faults identifiers); ``spectra`` is a list of eigenvalue lists whose
    entries are finite numbers or ``[re, im]`` pairs (no strings, no booleans).

    Raises
    ------
    DesignError
        Naming the file, the entry and the value.
    """
    if not isinstance(data, dict):
        raise DesignError(f"{source}: a bank must be an object with a list 'filters', got "
                          f"{type(data).__name__}")
    check_keys(data, BANK_KEYS, source, error=DesignError, what="field")
    if not isinstance(data.get("filters"), list) or not data["filters"]:
        raise DesignError(f"{source}: a bank file needs a non-empty list 'filters'")
    filters = []
    seen = set()
    for k, f in enumerate(data["filters"]):
        where = f"{source}: filters[{k}]"
        if not isinstance(f, dict):
            raise DesignError(f"{where} must be an object with 'faults' and 'spectra'")
        check_keys(f, FILTER_KEYS, where, error=DesignError, what="field")
        name = f.get("name", f"filter{k + 1}")
        if not isinstance(name, str) or not _IDENT.fullmatch(name):
            raise DesignError(f"{where}.name must be an identifier (letters, digits, "
                              f"underscore), got {name!r:.60}")
        if any(g.name == name for g in filters):  # names label the residuals in the results
            raise DesignError(f"{where}.name {name!r} is the name of an earlier filter; each "
                              "filter needs its own name")
        faults = f.get("faults")
        if not isinstance(faults, list) or not faults or not all(isinstance(x, str) for x in faults):
            raise DesignError(f"{where}.faults must be a non-empty list of input names, got {faults!r}")
        for x in faults:
            if not _IDENT.fullmatch(x):
                raise DesignError(f"{where}.faults: {x!r} is not an input name (an identifier)")
        dup = seen.intersection(faults)
        if dup or len(set(faults)) != len(faults):
            raise DesignError(f"{where}.faults: surface(s) {sorted(dup) or faults} monitored twice; "
                              "each surface belongs to exactly one filter")
        seen.update(faults)
        spectra = f.get("spectra")
        if spectra is not None:
            if not isinstance(spectra, list) or not all(isinstance(x, list) for x in spectra):
                raise DesignError(f"{where}.spectra must be a list of eigenvalue lists, got "
                                  f"{spectra!r:.80}")
            spectra = tuple(tuple(_file_eigenvalue(x, f"{where}.spectra[{i}]") for x in s)
                            for i, s in enumerate(spectra))
        filters.append(FilterSpec(name, tuple(faults), spectra))
    if "description" in data and not isinstance(data["description"], str):
        raise DesignError(f"{source}: field 'description' must be a string, got "
                          f"{data['description']!r:.60}")
    if "name" in data:
        bname = data["name"]
        if not isinstance(bname, str) or not _BANK_NAME.fullmatch(bname):
            raise DesignError(f"{source}: field 'name' = {bname!r:.60} is not a safe bank name "
                              "(letters, digits, '_', '.', '-')")
    else:
        bname = name_from_stem(Path(source).stem) if source != "<dict>" else "bank"
    return FilterBank(tuple(filters), name=bname)


def load_bank(path) -> FilterBank:
    """Read a bank file (``.json`` or ``.toml``); see :func:`bank_from_dict`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
        data = tomllib.loads(text) if p.suffix.lower() == ".toml" else json_loads_unique(text)
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # TOMLDecodeError is a ValueError
        raise DesignError(f"{p}: cannot read bank file: {exc}") from None
    return bank_from_dict(data, source=str(p))


def design_bank(model: LinearModel, bank: FilterBank | None = None, *, h: float | None = None,
                **kw) -> list[FilterDesign]:
    """Design every filter of ``bank`` on ``model``.

    Parameters
    ----------
    model : LinearModel
    bank : FilterBank, optional
        Defaults to :func:`paper_bank` for the fighter model; for another model, one filter
        per input would rarely be separable, so a bank must then be given.
    h : float, optional
        Communication step.  ``None``: the continuous design (the paper's); otherwise the
        exact sampled-data design for step ``h`` (see the module docstring).
    **kw
        Passed to :func:`~fdf_fmu.design.design_filter`.

    Raises
    ------
    DesignError
        With the filter's name prefixed to the reason.

    Notes
    -----
    A model with actuators is designed on its airframe
    (:meth:`LinearModel.aircraft_model`): the runtime runs the actuators open loop.
    """
    model = model.aircraft_model()
    bank = bank or paper_bank()
    out = []
    for spec in bank.filters:
        try:
            F = model.fault_directions(spec.faults)
        except ModelError as exc:
            raise DesignError(f"filter {spec.name!r}: {exc}") from None
        still = [nm for nm, col in zip(spec.faults, F.T) if not np.any(col)]
        if still:
            raise DesignError(f"filter {spec.name!r}: surface {still[0]!r} has a zero column "
                              "of B: it moves nothing, so its damage cannot be detected; "
                              "leave it out of the bank")
        spectra = spec.spectra
        try:
            if spectra is None:
                from .analysis import analyse_faults
                spectra = default_spectra(analyse_faults(model.A, model.C, F).detection_orders,
                                          model.n_states)
            if h is None:
                out.append(design_filter(model.A, model.C, F, spectra, **kw))
            else:
                Phi, Gam = communication_zoh(model.A, model.B, h)
                Fd = Gam[:, [model.input_index(nm) for nm in spec.faults]]
                zs = [np.exp(np.asarray(s, dtype=complex) * h) for s in spectra]
                out.append(design_filter(Phi, model.C, Fd, zs, domain="discrete", **kw))
        except DesignError as exc:
            raise DesignError(f"filter {spec.name!r}: {exc}") from None
    return out
