"""``fdf-fmu analyse``: what a model can detect and isolate, before flying it.

* model checks with numbers (:func:`fdf_fmu.model_checks.check_model`): the rank and
  singular values of B, the collinearity of the surfaces in the output space,
  observability and stability;
* the quantitative isolability matrix of a manoeuvre (:func:`fdf_fmu.isolability.isolability`):
  the Fisher information of the damage degrees from y given u, as the signal-to-noise of
  each surface against no fault and its distance to every other surface, at a given Z,
  as a table and a heat map.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

__all__ = ["add_parser", "run"]

_DESCRIPTION = """What a model can detect and isolate, before flying it:

* model checks with numbers: the rank and singular values of B, the collinearity of the
  surfaces in the output space, observability and stability;
* the isolability matrix of a manoeuvre: from the Fisher information of the damage
  degrees from y given u, the signal-to-noise of each surface against no fault, its
  distance to every other surface at a given Z, and the Cramer-Rao bound on std(Z);
  as a table, a heat map and JSON."""


def add_parser(subparsers):
    """Register the ``analyse`` sub-command on an argparse sub-parser set."""
    p = subparsers.add_parser(
        "analyse", help="model checks and the isolability matrix of a manoeuvre",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None, help="model name or file (default: the fighter)")
    p.add_argument("--manoeuvre", default="multisine",
                   help="a named manoeuvre (gentle, hard, multisine, ...), a model-generated "
                        "one (doublet, 3211, schroeder: scaled to the envelope), or a CSV")
    p.add_argument("--amplitude", type=float, default=1.0, help="scale of a named manoeuvre")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of data after the onset")
    p.add_argument("--step", type=float, default=0.01, help="sample time h (s)")
    p.add_argument("--degree", type=float, default=0.05,
                   help="damage degree Z the distances refer to (default 0.05)")
    p.add_argument("--noise-std", help="sensor-noise std per output, comma-separated, in the "
                   "outputs' units (default: 0.05 deg and 0.05 deg/s)")
    p.add_argument("--noise", type=float, default=1.0,
                   help="sensor noise as a multiple of --noise-std (default: 1)")
    p.add_argument("--window", type=float, default=None,
                   help="diagnosis window (s) for the per-window bound (default: the model's "
                        "detector's, else 2 s)")
    p.add_argument("--uncertainty", type=float, default=0.005,
                   help="relative model uncertainty, a prior in the per-window bound, as "
                        "calibrate's (default: 0.005; 0 for the matched model)")
    p.add_argument("--out", default="results", help="folder for the heat map and the JSON")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=run)
    return p


def _noise_std(model, text: str | None, k: float):
    """Sensor noise per output: ``--noise-std`` when given, else the documented 0.05 deg
    for angles and 0.05 deg/s for rates; times ``k``."""
    from .calibration import noise_std_option
    return k * np.asarray(noise_std_option(model, text), float)


def _samples(duration, step) -> int:
    """The flight's samples from ``--duration`` and ``--step`` (:class:`ScenarioError`
    naming the option and the value unless both are finite and the flight holds a step)."""
    from .calibration import seconds_option
    from .errors import ScenarioError
    seconds_option("--step", step)
    if not (np.isfinite(duration) and duration >= step):
        raise ScenarioError(f"--duration must be a number of seconds of at least one step "
                            f"(--step {step:g}), got {duration!r}")
    return int(round(duration / step))


def _diagnosis_window(model, seconds, step):
    """The window the diagnosis decides on: ``seconds`` (at least a ``step``), else the
    model's detector's, else the settings' default."""
    from .detector import load_detector
    from .errors import FdfError
    from .runtime.settings import DetectorSettings
    if seconds is not None:
        if not (np.isfinite(seconds) and seconds >= step):
            from .errors import ScenarioError
            raise ScenarioError(f"--window must be a number of seconds of at least one step "
                                f"(--step {step:g}), got {seconds!r}")
        return seconds
    try:
        return load_detector(model).settings.diagnosis_window
    except FdfError:  # no detector for this model yet
        return DetectorSettings().diagnosis_window


def _window_bound(model, U, h, surfaces, noise_std, window, degree, uncertainty) -> dict:
    """Per surface, the bound on std(Z) and the SNR of ``degree`` in the best diagnosis
    window of the flight, the state and sensor biases unknown as the diagnosis has them,
    the model ``uncertainty`` a prior (as :func:`fdf_fmu.diagnosis_window.
    choose_diagnosis_window` has it)."""
    from .flight.information import best_window_information
    w = best_window_information(model, U, h, surfaces, noise_std, window,
                                model_uncertainty=uncertainty)
    info, start = w.information, w.start
    seen = info > 0  # a surface the manoeuvre never moves: no bound (null), SNR 0
    std = np.where(seen, 1 / np.sqrt(np.where(seen, info, 1.0)), np.inf)
    return {"window": window, "model_uncertainty": uncertainty, "surfaces": {
        s: {"crb_std": float(v) if ok else None, "snr": float(degree / v),
            "start": float(t0)}
        for s, v, ok, t0 in zip(surfaces, std, seen, start)}}


def _format_window_bound(wb, degree) -> str:
    prior = (f"model uncertainty {wb['model_uncertainty']:g} a prior"
             if wb["model_uncertainty"] else "matched model")
    lines = [f"in the best {wb['window']:g} s diagnosis window (the diagnosis's evidence: "
             f"state and sensor biases unknown, {prior})"]
    for name, r in wb["surfaces"].items():
        std = "-" if r["crb_std"] is None else f"{r['crb_std']:.3g}"
        lines.append(f"  {name:24s} CRB std(Z) {std:>9s}   SNR at Z = {degree:g}: "
                     f"{r['snr']:7.1f}   (window from {r['start']:g} s)")
    return "\n".join(lines)


def run(args) -> int:
    """Run the ``analyse`` command; 0 on success (errors are FdfError, reported by the CLI)."""
    from .isolability import format_isolability, isolability, plot_isolability
    from .manoeuvres import manoeuvre_commands
    from .model import DEFAULT_MODEL, load_model
    from .model_checks import check_model, check_time_scales, format_model_report
    model = load_model(args.model or DEFAULT_MODEL)
    n = _samples(args.duration, args.step)
    check_time_scales(model, args.step)  # before any flight: a mode the step cannot follow
    report = check_model(model)
    t = np.arange(n) * args.step
    U, where = manoeuvre_commands(model, args.manoeuvre, t, args.amplitude)
    noise = _noise_std(model, args.noise_std, args.noise)
    iso = isolability(model, U, args.step, noise, Z=args.degree)
    window = _diagnosis_window(model, args.window, args.step)
    from .calibration import uncertainty_option
    uncertainty_option(args.uncertainty)
    from .flight.information import window_fits
    wb = (_window_bound(model, U, args.step, iso.surfaces, noise, window, args.degree,
                        args.uncertainty) if window_fits(window, args.step, n) else None)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"isolability_{model.name}_{Path(args.manoeuvre).stem}"
    figure = plot_isolability(iso, out / f"{stem}.png",
                              title=f"{model.name}: {where}, Z = {args.degree:g}")
    (out / f"{stem}.json").write_text(json.dumps(
        {"model": report.to_dict(), "manoeuvre": where, "isolability": iso.to_dict(),
         "diagnosis_window": wb},
        indent=2, default=float) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps({"model": report.to_dict(), "isolability": iso.to_dict(),
                          "diagnosis_window": wb, "figure": str(figure)}, indent=2,
                         default=float))
        return 0
    print(format_model_report(report))
    print()
    print(f"Manoeuvre: {where}; {n} samples of h = {args.step:g} s after the onset")
    print(format_isolability(iso))
    print(_format_window_bound(wb, args.degree) if wb else
          f"(no diagnosis-window bound: the {window:g} s window does not fit in --duration "
          f"{args.duration:g} s)")
    print(f"heat map: {figure}")
    return 0
