"""Detector configuration files: a model, its filter bank and the calibrated threshold
and estimator settings (``models/<model>.detector.json``).

A detector file is a JSON object with the keys of :data:`DETECTOR_KEYS`: ``model`` (a
model name or path, a string), ``bank`` (an object, see :func:`fdf_fmu.bank.bank_from_dict`),
``settings`` (an object, see :class:`~fdf_fmu.runtime.DetectorSettings`) and an optional
``description`` (a string).  Any other key is refused with a "did you mean" suggestion.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from .analysis import DesignError
from .bank import FilterBank, bank_from_dict
from .model import DEFAULT_MODEL, LinearModel, ModelError, check_keys, load_model, models_dir
from .runtime.settings import DetectorSettings, KernelInputError

__all__ = ["Detector", "load_detector", "detector_path", "save_detector", "DETECTOR_KEYS",
           "resolve_detector_path"]

#: Top-level keys of a detector file.
DETECTOR_KEYS = frozenset({"model", "bank", "settings", "description"})


@dataclass(frozen=True, eq=False)
class Detector:
    """What the runtime kernel needs besides the step size."""

    model: LinearModel
    bank: FilterBank
    settings: DetectorSettings
    source: str = "<dict>"

    def with_settings(self, **changes) -> "Detector":
        s = replace(self.settings, **changes)
        s.validate(len(self.bank.surfaces), self.model.n_outputs)
        return replace(self, settings=s)

    def kernel(self, h: float, batch: int = 1):
        from .runtime import DetectorKernel
        return DetectorKernel.design(self.model, self.bank, self.settings, h, batch=batch)


def detector_path(model_name: str) -> Path:
    return models_dir() / f"{model_name}.detector.json"


def resolve_detector_path(model=None, path=None) -> Path:
    """The detector file :func:`load_detector` reads for ``model`` and ``path``."""
    if path is not None:
        return Path(path)
    if isinstance(model, LinearModel):
        return detector_path(model.name)
    if model is not None and Path(str(model)).is_file():  # models/x.json -> x.detector.json
        mp = Path(str(model))
        return mp.with_name(mp.name.removesuffix(".json") + ".detector.json")
    return detector_path(str(model or DEFAULT_MODEL))


def load_detector(model=None, path=None) -> Detector:
    """Load a detector configuration.

    Parameters
    ----------
    model : str, Path or LinearModel, optional
        The model (default: the fighter).  Its packaged ``<name>.detector.json`` is used
        unless ``path`` is given.
    path : str or Path, optional
        A detector file ``{"model": name, "bank": {...}, "settings": {...}}``.

    Raises
    ------
    ModelError, DesignError, KernelInputError
        Missing file, unknown model, or invalid bank or settings (the message names it).
    """
    p = resolve_detector_path(model, path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModelError(f"{p}: cannot read detector file ({exc}); calibrate one with "
                         "'fdf-fmu calibrate --model MODEL --faults a,b --spectra \"…\"' "
                         "(or --bank FILE) and pass it with --detector") from None
    if not isinstance(data, dict):
        raise ModelError(f"{p}: a detector file must hold a JSON object, got "
                         f"{type(data).__name__}")
    check_keys(data, DETECTOR_KEYS, str(p), what="field")
    missing = [k for k in ("bank", "settings") if k not in data]
    if missing:
        raise ModelError(f"{p}: a detector file needs 'bank' and 'settings' (missing: "
                         f"{', '.join(missing)})")
    if not isinstance(data["bank"], dict):
        raise DesignError(f"{p}: field 'bank' must be an object with 'filters', got "
                          f"{data['bank']!r:.80}")
    if not isinstance(data["settings"], dict):
        raise ModelError(f"{p}: field 'settings' must be an object of detector settings, got "
                         f"{data['settings']!r:.80}")
    for key in ("model", "description"):
        if key in data and not isinstance(data[key], str):
            raise ModelError(f"{p}: field {key!r} must be a string, got {data[key]!r:.80}")
    if isinstance(model, LinearModel):
        lm = model
    else:  # the model the caller names wins over the name recorded in the file
        lm = load_model(model if model is not None else data.get("model", DEFAULT_MODEL))
    bank = bank_from_dict(data["bank"], source=str(p))
    try:
        settings = DetectorSettings.from_dict(data["settings"])
        settings.validate(len(bank.surfaces), lm.n_outputs)
    except KernelInputError as exc:
        raise KernelInputError(f"{p}: {exc}") from None
    except (TypeError, ValueError) as exc:  # a value of the wrong type inside 'settings'
        raise KernelInputError(f"{p}: invalid detector settings: {exc}") from None
    for s in bank.surfaces:
        try:
            lm.input_index(s)
        except ModelError as exc:
            raise DesignError(f"{p}: {exc}") from None
    return Detector(lm, bank, settings, source=str(p))


def save_detector(det: Detector, path) -> Path:
    p = Path(path)
    p.write_text(json.dumps({"model": det.model.name, "bank": det.bank.to_dict(),
                             "settings": det.settings.to_dict()}, indent=2) + "\n",
                 encoding="utf-8")
    return p
