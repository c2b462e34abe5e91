"""Detector configuration files: a model, its filter bank and the calibrated threshold
and estimator settings (``models/<model>.detector.json``).

A detector file is a JSON object with the keys of :data:`DETECTOR_KEYS`: ``model`` (a
model name or path, a string), ``bank`` (an object, see :func:`fdf_fmu.bank.bank_from_dict`),
``settings`` (an object, see :class:`~fdf_fmu.runtime.DetectorSettings`) and an optional
``description`` (a string).  Any other key is refused with a "did you mean" suggestion.

Where detector files are looked for (:func:`detector_search_path`, the same ordered
places for every command), and where ``fdf-fmu calibrate`` writes one
(:func:`detector_write_path`):

1. next to the model file, ``<folder>/<stem>.detector.json``, when the model is a file;
2. the user's detector folder :func:`user_detector_dir`: ``$FDF_FMU_HOME/detectors`` if
   ``FDF_FMU_HOME`` is set, else ``$XDG_DATA_HOME/fdf-fmu/detectors`` (default
   ``~/.local/share/fdf-fmu/detectors``), file ``<model name>.detector.json``;
3. the packaged ``models/<model name>.detector.json``, for a packaged model given by name.

``calibrate`` writes to place 1 when the model is a file in a writable folder, else to
place 2; so what it writes is what the other commands find, without ``--detector``.
"""

from __future__ import annotations

import json
import warnings
import os
from dataclasses import dataclass, replace
from pathlib import Path

from .analysis import DesignError
from .bank import FilterBank, bank_from_dict
from .model import (DEFAULT_MODEL, LinearModel, ModelError, check_keys, json_loads_unique,
                    load_model, model_digest, models_dir)
from .runtime.settings import DetectorSettings, KernelInputError

__all__ = ["Detector", "load_detector", "detector_path", "save_detector", "DETECTOR_KEYS",
           "resolve_detector_path", "detector_search_path", "detector_write_path",
           "user_detector_dir", "NEW_DETECTOR_SETTINGS", "new_detector", "settings_line",
           "DetectorWarning"]

#: Settings of a newly made detector (``fdf-fmu calibrate --faults/--bank``) that differ
#: from the :class:`DetectorSettings` defaults, so that a new detector evaluates its
#: residual as the packaged default detector does (the one place these live).
NEW_DETECTOR_SETTINGS = {"window_time": 0.4}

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
        s.validate(len(self.bank.surfaces), self.model.n_outputs, len(self.bank.filters))
        return replace(self, settings=s)

    def kernel(self, h: float, batch: int = 1):
        from .runtime import DetectorKernel
        return DetectorKernel.design(self.model, self.bank, self.settings, h, batch=batch)


def detector_path(model_name: str) -> Path:
    """The packaged detector file of a packaged model."""
    return models_dir() / f"{model_name}.detector.json"


def user_detector_dir() -> Path:
    """The user's detector folder: ``$FDF_FMU_HOME/detectors``, else
    ``$XDG_DATA_HOME/fdf-fmu/detectors`` (default ``~/.local/share/fdf-fmu/detectors``)."""
    home = os.environ.get("FDF_FMU_HOME")
    if home:
        return Path(home).expanduser() / "detectors"
    data = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data).expanduser() / "fdf-fmu" / "detectors"


def _model_file(model) -> Path | None:
    """The model's file when ``model`` is (or was read from) a file, else None."""
    if isinstance(model, LinearModel):
        p = Path(model.source) if model.source != "<dict>" else None
    elif model is not None:
        p = Path(str(model))
    else:
        return None
    if p is None or not p.is_file() or p.resolve().parent == models_dir().resolve():
        return None  # a packaged model is looked up by its name
    return p


def _model_name(model) -> str:
    if isinstance(model, LinearModel):
        return model.name
    if model is None:
        return DEFAULT_MODEL
    if Path(str(model)).is_file():
        return load_model(model).name
    return str(model)


def detector_search_path(model=None) -> list[Path]:
    """The ordered places where a detector for ``model`` is looked for (see the module
    docstring); the first existing file wins.

    Parameters
    ----------
    model : str, Path or LinearModel, optional
        A packaged model name, a model file, or a loaded model (default: the fighter).
    """
    mf = _model_file(model)
    name = _model_name(model)
    places = []
    if mf is not None:  # models/x.json -> models/x.detector.json
        places.append(mf.with_name(mf.name.removesuffix(".json") + ".detector.json"))
    places.append(user_detector_dir() / f"{name}.detector.json")
    if mf is None:
        places.append(detector_path(name))
    return places


def detector_write_path(model=None) -> Path:
    """Where ``fdf-fmu calibrate`` writes the detector of ``model``: next to the model file
    when it is a file in a writable folder, else the user's detector folder.  Either is
    on :func:`detector_search_path`, ahead of the packaged detector."""
    mf = _model_file(model)
    if mf is not None and os.access(mf.parent, os.W_OK):
        return mf.with_name(mf.name.removesuffix(".json") + ".detector.json")
    return user_detector_dir() / f"{_model_name(model)}.detector.json"


def resolve_detector_path(model=None, path=None) -> Path:
    """The detector file :func:`load_detector` reads for ``model`` and ``path``: ``path``
    if given, else the first existing place of :func:`detector_search_path`.

    Raises
    ------
    ModelError
        No detector in any of the places (they are listed, with the way to make one).
    """
    if path is not None:
        return Path(path)
    places = detector_search_path(model)
    for p in places:
        if p.is_file():
            return p
    raise ModelError(f"no detector for model {_model_name(model)!r}: looked in "
                     f"{', '.join(str(p) for p in places)}; calibrate one with 'fdf-fmu "
                     "calibrate --model MODEL --faults a,b --spectra \"…\"' (or --bank FILE), "
                     "which writes it where every command looks, or pass --detector FILE")


def new_detector(model: LinearModel, bank: FilterBank, output_noise_std, **settings) -> "Detector":
    """An uncalibrated detector for ``model`` and ``bank``: placeholder thresholds, the
    given sensor noise, :data:`NEW_DETECTOR_SETTINGS` and ``settings`` on top."""
    q = len(bank.surfaces)
    s = DetectorSettings(noise_threshold=(1.0,) * q, input_gain=(0.0,) * q,
                         fixed_threshold=(1.0,) * q, output_noise_std=tuple(output_noise_std),
                         **{**NEW_DETECTOR_SETTINGS, **settings})
    s.validate(q, model.n_outputs)
    return Detector(model, bank, s)


def settings_line(det: "Detector") -> str:
    """One line naming the detector file and the settings a command runs with."""
    s = det.settings
    cal = s.calibration_step
    mode = {0: "adaptive", 1: "fixed"}.get(s.threshold_mode, s.threshold_mode)
    return (f"detector {det.source}: {mode} threshold ×{s.threshold_scale:g}, window_time "
            f"{s.window_time:g} s, input_time_constant {s.input_time_constant:g} s, "
            f"persistence_time {s.persistence_time:g} s, min_purity {s.min_purity:g}, "
            f"diagnosis_window {s.diagnosis_window:g} s, "
            + (f"calibrated at step {cal:g} s" if cal is not None else "not calibrated"))


def load_detector(model=None, path=None) -> Detector:
    """Load a detector configuration.

    Parameters
    ----------
    model : str, Path or LinearModel, optional
        The model (default: the fighter).  Unless ``path`` is given, its detector is the
        first file found on :func:`detector_search_path`.
    path : str or Path, optional
        A detector file ``{"model": name, "bank": {...}, "settings": {...}}``.

    Raises
    ------
    ModelError, DesignError, KernelInputError
        Missing file, unknown model, or invalid bank or settings (the message names it).
    """
    if path is None and model is not None and not isinstance(model, LinearModel):
        model = load_model(model)  # an unknown model is named as such, not as a missing detector
    p = resolve_detector_path(model, path)
    try:
        data = json_loads_unique(p.read_text(encoding="utf-8"))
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
    elif model is not None:  # the model the caller names wins over the one recorded
        lm = load_model(model)
    else:
        lm = load_model(_beside(data.get("model", DEFAULT_MODEL), p))
    recorded = data.get("model")
    # the file was written for another model than the one it is loaded with: say so in
    # every refusal, which otherwise names only a count or an input
    other = (f" (the file was calibrated for model {recorded!r}; it is loaded here with "
             f"model {lm.name!r})" if recorded is not None
             and lm.name not in (recorded, Path(recorded).stem) else "")
    bank = bank_from_dict(data["bank"], source=str(p))
    raw = dict(data["settings"])
    if "lag_nuisances" in raw and "lag_nuisance_std" not in raw:
        # a file from before the lag prior: it was calibrated with the lags unbounded
        raw["lag_nuisance_std"] = 0.0
    calibrated = isinstance(raw.get("calibration"), dict) and \
        isinstance(raw["calibration"].get("diagnosis"), dict)
    if calibrated and "actuator_nuisance_std" not in raw:
        # the diagnosis was calibrated before the actuator time-scale nuisance: without it
        raw["actuator_nuisance_std"] = 0.0
    try:
        settings = DetectorSettings.from_dict(raw)
        settings.validate(len(bank.surfaces), lm.n_outputs, len(bank.filters))
    except KernelInputError as exc:
        raise KernelInputError(f"{p}: settings: {exc}{other}") from None
    except (TypeError, ValueError) as exc:  # a value of the wrong type inside 'settings'
        raise KernelInputError(f"{p}: invalid detector settings: {exc}") from None
    for s in bank.surfaces:
        try:
            lm.input_index(s)
        except ModelError as exc:
            raise DesignError(f"{p}: {exc}{other}") from None
    _check_model_digest(p, settings, lm)
    return Detector(lm, bank, settings, source=str(p))


def _check_model_digest(p, settings, lm) -> None:
    """Warn when the detector file ``p`` was calibrated on another version of ``lm``."""
    digest = (settings.calibration or {}).get("model_digest")
    if digest is not None and digest != model_digest(lm):
        warnings.warn(DetectorWarning(
            f"{p} was calibrated for another version of model {lm.name!r} (digest {digest}, "
            f"the model loaded now has {model_digest(lm)}): its thresholds and diagnosis "
            "settings were made for the other one; recalibrate (fdf-fmu calibrate "
            f"--detector {p})"), stacklevel=3)


def _beside(recorded: str, detector_path: Path):
    """A recorded model path that no longer exists, found beside the detector file: the
    folder holding both was moved."""
    r = Path(recorded)
    if r.is_absolute() and not r.is_file() and (detector_path.parent / r.name).is_file():
        return detector_path.parent / r.name
    return recorded


class DetectorWarning(UserWarning):
    """A detector file loaded with a model that differs from the one it was calibrated on."""


def save_detector(det: Detector, path) -> Path:
    """Write ``det`` as a detector file (creating the folder); a model read from a file
    outside the packaged models is recorded by its path, so the file alone finds it."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    mf = _model_file(det.model)
    model_ref = str(mf.resolve()) if mf is not None else det.model.name
    p.write_text(json.dumps({"model": model_ref, "bank": det.bank.to_dict(),
                             "settings": det.settings.to_dict()}, indent=2) + "\n",
                 encoding="utf-8")
    return p
