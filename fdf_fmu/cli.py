"""Command line: ``fdf-fmu design | simulate | calibrate | build | cosim | paper | campaign
| analyse | verify``.

Each sub-command mirrors a library function (:func:`fdf_fmu.bank.design_bank`,
:func:`fdf_fmu.masters.inprocess.run_scenario`, :func:`fdf_fmu.calibration.calibrate`,
:func:`fdf_fmu.masters.fmpy_master.build_fmus`, :func:`fdf_fmu.masters.fmpy_master.run_cosim`,
:func:`fdf_fmu.fmu.crosscheck.verify`).

Exit codes: 0 success; 2 invalid input (one line on stderr naming the problem and the
value, no traceback; set ``FDF_FMU_DEBUG=1`` for the traceback); 3 numerical failure of
a flight (``simulate``, ``cosim``, ``paper``: the residual or threshold went non-finite
or samples were refused, so the verdicts mean nothing); 1 for ``verify`` when the replay
differs from the reference (the columns are printed).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings
from dataclasses import replace
from pathlib import Path

from .errors import DesignError, FdfError, ScenarioError
from .model import DEFAULT_MODEL

__all__ = ["main", "parse_spectra", "EXIT_OK", "EXIT_MISMATCH", "EXIT_USER_ERROR",
           "EXIT_NUMERICAL_FAILURE", "StepSizeWarning"]

#: Exit codes of :func:`main`.
EXIT_OK = 0
EXIT_MISMATCH = 1
EXIT_USER_ERROR = 2
EXIT_NUMERICAL_FAILURE = 3


class StepSizeWarning(UserWarning):
    """The step size differs from the one the detector's thresholds were calibrated for."""


def _check_step(det, h, command) -> None:
    """Warn (Python warning and a printed line) when ``h`` is not the detector's
    calibration step: the thresholds then do not hold (typically false alarms)."""
    cal_h = det.settings.calibration_step
    if cal_h is not None and not math.isclose(h, cal_h, rel_tol=1e-9, abs_tol=1e-15):
        msg = (f"step size {h:g} s is not the step the detector was calibrated for "
               f"({cal_h:g} s); its thresholds do not hold at this step (expect false alarms). "
               f"Recalibrate with 'fdf-fmu calibrate --step {h:g}'")
        warnings.warn(msg, StepSizeWarning, stacklevel=2)
        print(f"fdf-fmu {command}: warning: {msg}", file=sys.stderr)


class EnvelopeWarning(UserWarning):
    """The flight leaves the model's envelope, or uses a manoeuvre made for another model."""


def _check_flight(det, sc, command, res) -> None:
    """Warn (Python warning and a printed line) when a flight's linear states left the
    model's envelope, or a manoeuvre written for the fighter flew another model.  A
    numerical failure has said all there is to say: nothing more then."""
    from .flight import envelope_excess
    from .manoeuvres import MANOEUVRES
    if res is None or res.summary.get("numerical_failure"):
        return
    problems = []
    if sc.manoeuvre in MANOEUVRES and det.model.name != DEFAULT_MODEL:
        problems.append(f"manoeuvre {sc.manoeuvre!r} is the fighter's (its amplitudes and "
                        "sign conventions); use doublet, 3211 or schroeder[:surfaces], "
                        "generated from this model and scaled to its envelope")
    excess = envelope_excess(sc, det)
    if excess:
        problems.append("the linear states leave the model's envelope (" + "; ".join(excess)
                        + "): the linearisation says nothing about such a flight")
    for text in problems:
        msg = f"flight {sc.name!r}: {text}"
        warnings.warn(msg, EnvelopeWarning, stacklevel=2)
        print(f"fdf-fmu {command}: warning: {msg}", file=sys.stderr)


def parse_spectra(text: str):
    """``"-2,-3; -3; -3; -3"`` → ``[[-2, -3], [-3], [-3], [-3]]`` (complex as ``-1+2j``;
    an empty set, for ``Λ_0`` when ``v_0 = 0``, is written as nothing between semicolons)."""
    from .bank import parse_eigenvalue
    return [[parse_eigenvalue(tok, "--spectra") for tok in filter(None, (x.strip() for x in part.split(",")))]
            for part in text.split(";")]


def _bank_from_args(args, model):
    from .bank import FilterBank, bank_from_dict, load_bank, paper_bank
    if args.bank:
        return load_bank(args.bank)
    if args.faults:
        faults = [f.strip() for f in args.faults.split(",") if f.strip()]
        # the bank file's checks (a surface twice, a bad name) on the one filter
        spec = bank_from_dict({"name": "command_line", "filters": [
            {"name": "filter1", "faults": faults}]}, source="--faults").filters[0]
        spectra = parse_spectra(args.spectra) if args.spectra else None
        return FilterBank((replace(spec, spectra=spectra),), name="command-line")
    if args.spectra:
        raise DesignError("--spectra needs --faults (which faults the spectra are for)")
    if model.name == DEFAULT_MODEL and not getattr(args, "auto_bank", False):
        return paper_bank()
    return _chosen_bank(model, args)


def _chosen_bank(model, args):
    """The automatic bank (:func:`fdf_fmu.autobank.choose_bank`), with why it was chosen."""
    from .autobank import choose_bank, format_bank_choice
    choice = choose_bank(model, h=getattr(args, "step", None))
    _info(args, format_bank_choice(choice))
    return choice.bank


def _cmd_design(args) -> int:
    from .bank import design_bank
    from .design_report import design_report, format_design_report
    from .model import load_model
    from .model_checks import check_time_scales
    model = load_model(args.model)
    # a mode the step (the commands' default without one) cannot follow: refused up front
    check_time_scales(model, args.step or 0.01)
    bank = _bank_from_args(args, model)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        designs = design_bank(model, bank, h=args.step)
    from .model_checks import check_model
    model_warnings = [f.message for f in check_model(model).warnings]
    if args.json:
        rep = design_report(model, bank, designs)
        rep["warnings"] = model_warnings + [str(w.message) for w in caught]
        print(json.dumps(rep, indent=2))
    else:
        print(format_design_report(model, bank, designs))
        for text in model_warnings + [str(w.message) for w in caught]:
            print(f"warning: {text}", file=sys.stderr)
    return 0


def _scenario_from_args(args, model):
    from .flight import Scenario, paper_scenario
    base = paper_scenario() if args.scenario == "paper" else Scenario(name="custom")
    changes = {}
    for arg, field in (("fault", "fault_surface"), ("degree", "fault_degree"), ("at", "fault_onset"),
                       ("manoeuvre", "manoeuvre"), ("amplitude", "amplitude"),
                       ("duration", "duration"), ("step", "step_size"), ("noise", "noise"),
                       ("uncertainty", "uncertainty"), ("seed", "seed")):
        v = getattr(args, arg)
        if v is not None:
            changes[field] = v
    if changes.get("fault_surface") == "none":
        changes["fault_surface"] = None
        if args.degree is not None or args.at is not None:  # not silently dropped
            raise ScenarioError("--fault none flies no damage: --degree and --at describe "
                                "a fault (give --fault SURFACE)")
    if any(model.measurement_delays):  # the aircraft flies the latency its model declares
        changes["measurement_delay"] = model.measurement_delays
    sc = replace(base, **changes)
    sc = _second_fault(args, sc)
    if sc.fault_surface is not None and sc.fault_degree == 0 and args.degree is None:
        raise ScenarioError(f"--fault {sc.fault_surface} needs --degree: the {args.scenario} "
                            "scenario's degree is 0, no damage at all")
    if sc != base:  # a changed paper scenario is no longer the paper's: say so in every label
        sc = replace(sc, name="custom")
    if args.scenario == "paper" and sc.fault_surface not in (None, *model.input_names):
        raise ScenarioError(f"the paper scenario damages the fighter's {sc.fault_surface!r}, "
                            f"which model {model.name!r} does not have (its inputs: "
                            f"{', '.join(model.input_names)}): give --scenario custom "
                            "--fault SURFACE --degree Z and a --manoeuvre of this model "
                            "(doublet, 3211 or schroeder)")
    sc.validate(model)
    from .flight.scenario import check_flight_memory
    check_flight_memory(model, sc.steps, 1, record=True, what=f"flight {sc.name!r}")
    return sc


def _second_fault(args, sc):
    """``sc`` with the double fault of ``--fault2``/``--degree2``/``--at2`` (refused by
    name when incomplete, or beside no first fault)."""
    fault2, degree2, at2 = (getattr(args, k, None) for k in ("fault2", "degree2", "at2"))
    if fault2 is None:
        if degree2 is not None or at2 is not None:
            raise ScenarioError("--degree2 and --at2 describe a second fault: give --fault2")
        return sc
    if degree2 is None:
        raise ScenarioError(f"--fault2 {fault2} needs --degree2")
    if sc.fault_surface is None or sc.fault_degree <= 0:
        raise ScenarioError(f"--fault2 {fault2} is a second fault: the flight has no "
                            "first one (give --fault and --degree)")
    if fault2 == sc.fault_surface:
        raise ScenarioError(f"--fault2 {fault2} is the first fault's surface; a double "
                            "fault damages two surfaces")
    onset = sc.fault_onset if at2 is None else at2
    return replace(sc, extra_faults=((fault2, degree2, onset),))


def _info(args, text):
    """A progress line: on stdout, or on stderr when stdout carries JSON."""
    print(text, file=sys.stderr if getattr(args, "json", False) else sys.stdout)


def _detector_from_args(args):
    """The detector of ``--detector``, else the first found on
    :func:`fdf_fmu.detector.detector_search_path` for ``--model``; prints which file
    and which settings the command runs with."""
    from .detector import load_detector, settings_line
    det = load_detector(args.model, path=args.detector)
    if args.threshold == "fixed":
        det = det.with_settings(threshold_mode=1)
    _info(args, settings_line(det))
    return det


def _flight_files(args, stem, *, compare=False):
    """Every file a flight command writes for ``stem`` (refused if present without --force)."""
    from .results import result_files
    out = Path(args.out)
    files = result_files(out, stem) + [out / f"{stem}.png"]
    if getattr(args, "animate", False):
        files.append(out / f"{stem}.gif")
    if compare:
        files.append(out / f"{stem}_thresholds.png")
    return files


def _check_output_folder(path, option: str) -> None:
    """Refuse, before any work, an output folder that is an existing file (or lies in one)."""
    for folder in (Path(path), *Path(path).parents):
        if folder.exists():
            if not folder.is_dir():
                raise ScenarioError(f"{option} {path}: {folder} is a file, not a folder")
            return


def _check_output_file(path, option: str) -> None:
    """Refuse, before any work, an output file that is an existing folder (or lies in a file)."""
    if Path(path).is_dir():
        raise ScenarioError(f"{option} {path} is a folder; give a file name")
    _check_output_folder(Path(path).parent, option)


def _claim_outputs(args, stem, *, compare=False):
    from .results import check_overwrite
    _check_output_folder(args.out, "--out")
    check_overwrite(_flight_files(args, stem, compare=compare), getattr(args, "force", False))


def _add_bounds(res, det) -> None:
    """The Cramér-Rao bound beside the flight's degree estimate, in its summary
    (:func:`~fdf_fmu.flight.information.estimate_bounds`): ``fault_degree_bound`` and
    ``fault_degree_bound_from_isolation`` where they say something of the degree, else
    None with why in ``<key>_why_none`` (the text prints the same); the reported std over
    the latter only beside a bound."""
    from .flight.information import (efficiency_columns, estimate_bounds, why_no_bound,
                                     why_not_a_bound)
    s, sc = res.summary, res.scenario
    try:
        b = estimate_bounds(sc, det, s.get("isolation_time"))
        unbounded = why_no_bound(sc, det) if s.get("fault_surface") else "no fault"
    except ScenarioError as exc:  # the flight's results are written whatever the bound
        b = {"bound": math.nan, "bound_from_isolation": math.nan}
        unbounded = " ".join(str(exc).split())
    unbounded = unbounded or "none computed"
    reason = lambda v, missing: why_not_a_bound(v) or (missing if math.isnan(v)  # noqa: E731
                                                       else None)
    why = {"bound": reason(b["bound"], unbounded),
           "bound_from_isolation": reason(b["bound_from_isolation"], unbounded
                                          if math.isnan(b["bound"])
                                          else "not isolated before the last sample")}
    kept = {k: (math.nan if why[k] else v) for k, v in b.items()}
    for k, v in efficiency_columns(kept, s.get("fault_degree_std")).items():
        s[k] = v if math.isfinite(v) else None
    for k in ("bound", "bound_from_isolation"):
        s[f"fault_degree_{k}_why_none"] = why[k]


def _detectable_list(d: dict) -> str:
    """Each surface's detectable degree, one line (– for a surface no window moved)."""
    return (", ".join(f"{k} {'–' if v is None else format(v, '.3g')}" for k, v in d.items())
            + " (–: no window moved it)")


def _print_detectable(s) -> None:
    """The flight's smallest detectable degree per surface, and a note when a fault
    was below its own: no diagnosis could have named it from these data."""
    d = s.get("detectable_degrees") or {}
    if not d:
        return
    since = "from a diagnosis window after the onset" if s["fault_surface"] else "over the flight"
    print(f"  detectable degree {since}: {_detectable_list(d)}")
    for k, z in s["true_damage"].items():
        if d.get(k) is not None and z < d[k]:
            print(f"  note: {k}'s damage Z = {z:g} is below its detectable degree {d[k]:.3g} "
                  "on this flight: the sensor biases and the free response explain its "
                  "signature as well (a surface held at a constant deflection gives a "
                  "constant offset, as a bias does); no diagnosis can name it from these data")


def _report_flight(res, args, stem, det, *, extra_figures=None):
    from .fmu.interface import DIAGNOSIS_MEANING
    from .plots import animate_flight, plot_flight
    from .results import write_results
    _add_bounds(res, det)
    out = Path(args.out)
    paths = write_results(res, out, stem, output_names=det.model.output_names)
    fig = plot_flight(res, out / f"{stem}.png")
    written = [paths["npz"], paths["csv"], paths["summary"], fig]
    if getattr(args, "animate", False):
        written.append(animate_flight(res, out / f"{stem}.gif"))
    written += extra_figures or []
    failed = bool(res.summary.get("numerical_failure"))
    if args.json:
        print(json.dumps(res.summary, indent=2))
    else:
        s = res.summary
        if failed:
            print(f"scenario {res.scenario.name}: NUMERICAL FAILURE in "
                  f"{s['invalid_samples']} step(s): the verdicts below mean nothing")
        g = lambda v, fmt=".3f": "–" if v is None else format(v, fmt)  # noqa: E731
        second = "".join(f" + {f} Z = {z:g} at {t0:g} s"
                         for f, z, t0 in res.scenario.extra_faults if z > 0)
        print(f"scenario {res.scenario.name}: fault {s['fault_surface'] or 'none'} "
              f"Z = {s['fault_degree']:g}{second}")
        print(f"  detected: {s['detected']}  delay from onset: {g(s['detection_delay'])} s  "
              f"false alarm: {s['false_alarm']}")
        if s["fault_surface"] and s["fault_degree"] > 0 and s["excitation_time"] is None:
            from .flight.scenario import DEG, SIGNIFICANT_DEFLECTION
            print(f"  note: {s['fault_surface']} never moved by {SIGNIFICANT_DEFLECTION / DEG:g} "
                  "deg or more after the onset: its damage scales a command that was not "
                  "given, so y carries no trace of it; fly a manoeuvre that moves it")
        print(f"  diagnosis: {DIAGNOSIS_MEANING[s['diagnosis']]}"
              + (f", damaged {', '.join(s['damaged'])}" if s["damaged"] else "")
              + (f", candidates {', '.join(s['candidates'])}" if s["candidates"] else "")
              + ("".join(f"; {k} Z = {g(v, '.4f')} ± {g(s['degree_stds'][k], '.4f')}"
                         for k, v in s["degrees"].items())))
        print(f"  isolated: {s['isolated_surface'] or 'none'} at {g(s['isolation_time'])} s")
        _print_detectable(s)
        print(f"  degree at the end: {g(s['fault_degree_estimate'], '.4f')} ± "
              f"{g(s['fault_degree_std'], '.4f')} (status {s['fault_degree_status']}); paper "
              f"eq. 20: {_eq20_text(s['fault_degree_paper_eq20'])}")
        _print_bound(s)
        print(f"  degree 3 s after isolation: {g(s['fault_degree_estimate_3s'], '.4f')} ± "
              f"{g(s['fault_degree_std_3s'], '.4f')}; paper eq. 20: "
              f"{_eq20_text(s['fault_degree_paper_eq20_3s'])}")
        for p in written:
            print(f"  wrote {p}")
    if failed:
        s = res.summary
        print(f"fdf-fmu {args.command}: numerical failure: the residual or threshold went "
              f"non-finite or samples were refused in {s['invalid_samples']} of "
              f"{res.scenario.steps} steps, the first at t = {s['first_invalid_time']:g} s "
              f"({_why_invalid(res, det)}; amplitude {res.scenario.amplitude:g}, noise "
              f"{res.scenario.noise:g}); no verdict", file=sys.stderr)
        return EXIT_NUMERICAL_FAILURE
    return 0


def _eq20_text(v) -> str:
    """The paper's eq. 20 degree: four decimals as the estimate beside it, four
    significant digits once it is absurd (it divides by a quantity that goes to 0)."""
    if v is None:
        return "–"
    return format(v, ".4f") if abs(v) < 1e3 else format(v, ".4g")


def _print_bound(s) -> None:
    """The Cramér-Rao line of a faulty flight: each bound, or none with why (as the
    summary's ``*_why_none``), and the reported std over the bound from the isolation
    only when there is one."""
    if not s["fault_surface"]:
        return
    text = lambda k: (f"none ({s[f'fault_degree_{k}_why_none']})"  # noqa: E731
                      if s[f"fault_degree_{k}"] is None else format(s[f"fault_degree_{k}"],
                                                                    ".3g"))
    ratio = s["fault_degree_std_over_bound"]
    print("  Cramér-Rao bound (matched model, documented noise, biases known): "
          f"{text('bound')} from the onset, {text('bound_from_isolation')} from the isolation"
          + ("" if ratio is None else f"; reported std {ratio:.1f} × the latter"))


def _why_invalid(res, det) -> str:
    """Why the flight's first invalid step was: the kernel's refusal of its sample, or a
    non-finite residual or threshold from a sample it accepted."""
    from .errors import KernelInputError
    k = int(round(res.summary["first_invalid_time"] / res.scenario.step_size))
    try:
        det.kernel(res.scenario.step_size, batch=1).check_sample(res.u[k], res.y[k])
    except KernelInputError as exc:
        return " ".join(str(exc).split())
    return "the sample was within range; the residual or threshold went non-finite"


def _fly(run, sc, det, args, **kw):
    """``run(sc, det)``; None (and one line on stderr) when the kernel refuses a sample
    of the validated flight: its numbers broke during the flight (e.g. the plant
    overflowed), a numerical failure rather than a user error."""
    from .errors import KernelInputError
    try:
        return run(sc, det, **kw)
    except KernelInputError as exc:
        print(f"fdf-fmu {args.command}: numerical failure: the kernel refused a sample of the "
              f"flight ({' '.join(str(exc).split())}; amplitude {sc.amplitude:g}, noise "
              f"{sc.noise:g}); no verdict", file=sys.stderr)
        return None


def _cmd_simulate(args) -> int:
    from .masters.inprocess import run_scenario
    from .results import flight_stem
    det = _detector_from_args(args)
    sc = _scenario_from_args(args, det.model)
    _check_step(det, sc.step_size, "simulate")
    stem = flight_stem(sc)
    _claim_outputs(args, stem, compare=args.compare)
    res = _fly(run_scenario, sc, det, args)
    if res is None:
        return EXIT_NUMERICAL_FAILURE
    _check_flight(det, sc, "simulate", res)
    extra = []
    if args.compare:
        from .plots import plot_threshold_comparison
        adaptive = run_scenario(sc, det.with_settings(threshold_mode=0))
        fixed = run_scenario(sc, det.with_settings(threshold_mode=1))
        Path(args.out).mkdir(parents=True, exist_ok=True)
        extra.append(plot_threshold_comparison(
            adaptive, fixed, Path(args.out) / f"{stem}_thresholds.png",
            title=f"{sc.manoeuvre} ×{sc.amplitude:g}"))  # the verdicts are added below it
    return _report_flight(res, args, stem, det, extra_figures=extra)


def _cmd_cosim(args) -> int:
    from .masters.fmpy_master import FMUPaths, build_fmus, run_cosim
    from .results import flight_stem
    det = _detector_from_args(args)
    sc = _scenario_from_args(args, det.model)
    _check_step(det, sc.step_size, "cosim")
    from .fmu.interface_plant import check_plant_delays
    check_plant_delays(det.model.output_names, sc.delay_steps(det.model), sc.step_size)
    stem = f"{flight_stem(sc)}_cosim"
    _claim_outputs(args, stem)
    _check_output_folder(args.fmu_dir, "--fmu-dir")
    fmus = build_fmus(det, sc.step_size, args.fmu_dir, reuse=True,
                      log=lambda msg: _info(args, msg), native=args.filter == "native")
    res = run_cosim(sc, det, fmus=FMUPaths(fmus.plant, fmus.filter),
                    plant_interface="ModelExchange" if args.plant == "me" else "CoSimulation")
    _check_flight(det, sc, "cosim", res)
    return _report_flight(res, args, stem, det)


def _native_fmu(det, steps, out):
    """The native filter FMU of ``det`` with the designs of ``steps`` (one or a list)."""
    import json
    from .fmu.build import build_native_filter_fmu
    from .runtime import build_spec
    steps = [steps] if isinstance(steps, float) else list(steps)
    spec = json.loads(json.dumps(build_spec(det.model, det.bank, det.settings, steps[0])))
    return build_native_filter_fmu(spec, out, steps)


def _relative_difference(res, ref) -> float:
    """Largest difference of any recorded signal relative to that signal's scale."""
    import numpy as np
    from .masters.fmpy_master import signal_differences
    worst = 0.0
    for k, d in signal_differences(res, ref).items():
        scale = max(float(np.max(np.abs(np.nan_to_num(np.asarray(ref.signals[k], float))))), 1e-300)
        worst = max(worst, d / scale)
    return worst


def _cmd_paper(args) -> int:
    """Build both FMUs, run the paper's scenario through them with fmpy, compare with the
    in-process kernel, write the figure and the results."""
    from .masters.fmpy_master import build_fmus, run_cosim
    from .flight import paper_scenario
    from .masters.inprocess import run_scenario
    det = _detector_from_args(args)
    sc = paper_scenario()
    _claim_outputs(args, "paper")
    _check_output_folder(args.fmu_dir, "--fmu-dir")
    fmus = build_fmus(det, sc.step_size, args.fmu_dir)
    print(f"built {fmus.plant} and {fmus.filter}", file=sys.stderr if args.json else sys.stdout)
    from .masters.fmpy_master import FMUPaths
    native = _native_fmu(det, sc.step_size, args.fmu_dir)
    print(f"built {native}", file=sys.stderr if args.json else sys.stdout)
    res = run_cosim(sc, det, fmus=fmus)
    res_native = run_cosim(sc, det, fmus=FMUPaths(fmus.plant, native))
    ref = run_scenario(sc, det)
    worst = _relative_difference(res, ref)
    worst_native = _relative_difference(res_native, ref)
    between = _relative_difference(res_native, res)
    keys = ("detection_time", "isolated_surface", "isolation_time", "fault_degree_status")
    same = all(res.summary[k] == res_native.summary[k] for k in keys)
    res.summary["max_relative_difference_fmu_vs_kernel"] = worst
    res.summary["max_relative_difference_native_vs_kernel"] = worst_native
    res.summary["max_relative_difference_native_vs_pythonfmu"] = between
    res.summary["native_decisions_identical"] = same
    if not args.json:
        print(f"FMU co-simulation vs in-process kernel: largest relative difference {worst:.2e}")
        print(f"native FMU vs in-process kernel: {worst_native:.2e}; native vs pythonfmu FMU: "
              f"{between:.2e}; decisions {'identical' if same else 'DIFFER'}")
    return _report_flight(res, args, "paper", det, extra_figures=None)


def _cmd_calibrate(args) -> int:
    from .calibration import calibrate, noise_std_option
    from .diagnosis_window import format_window_choice
    from .false_alarm import format_false_alarm
    from .detector import detector_write_path, load_detector, new_detector, save_detector, settings_line
    from .model import load_model
    from .model_checks import check_time_scales
    seeds = _check_calibrate_options(args)  # before any work (a bank search, a detector)
    if args.bank or args.faults or args.auto_bank or _needs_new_detector(args):
        # a new detector: bank from the options (or chosen automatically), default settings
        model = load_model(args.model or DEFAULT_MODEL)
        check_time_scales(model, args.step)  # a mode the step cannot follow: refused up front
        bank = _bank_from_args(args, model)
        det = new_detector(model, bank, noise_std_option(model, args.noise_std))
        new = True
    else:
        det, new = load_detector(args.model, path=args.detector), False
        if args.noise_std:
            det = det.with_settings(output_noise_std=noise_std_option(det.model,
                                                                      args.noise_std))
    out = Path(args.output) if args.output else detector_write_path(det.model)
    _check_output_file(out, "--output")
    if args.thresholds_only and "diagnosis" not in (det.settings.calibration or {}):
        raise ScenarioError("--thresholds-only keeps the detector's calibrated diagnosis, and "
                            "this detector has none: calibrate without --thresholds-only")
    choose = _diagnosis_window_option(args.diagnosis_window, new)
    cal = calibrate(det, h=args.step, uncertainty=args.uncertainty, noise=args.noise,
                    seeds=seeds, duration=args.duration, diagnosis=not args.thresholds_only,
                    diagnosis_window=choose, false_alarm_probability=args.false_alarm_probability,
                    tail_flights=args.tail_flights)
    if choose == "auto":  # chosen now (a kept record is not this run's)
        print(format_window_choice(cal.settings.calibration["diagnosis_window"]))
    if not args.thresholds_only:
        print(format_false_alarm(cal.settings.calibration["diagnosis"]["false_alarm"]))
        print(f"consistency budget {cal.settings.consistency_budget:.4g} x (window life)^"
              f"{cal.settings.consistency_budget_exponent:g}, beyond the chi-square bound")
    save_detector(cal, out)
    cal = replace(cal, source=str(out))
    s = cal.settings
    for name, t0, k in zip(cal.bank.surfaces, s.noise_threshold, s.input_gain):
        print(f"  {name:24s} T0 = {t0:.4e}  k = {k:.4e}")
    print(settings_line(cal))
    found = args.output is None or _found_without_option(cal.model, out)
    print(f"wrote {out}" + ("" if found else f" (not on the search path: pass --detector {out})"))
    return 0


def _check_calibrate_options(args) -> range | None:
    """Every ``calibrate`` option that can be checked without the model, before any work
    (:class:`ScenarioError` naming the option and value); the calibration seeds."""
    from .calibration import false_alarm_probability_option, tail_flights_option
    seeds = _calibration_seeds(args)
    if args.output:
        _check_output_file(args.output, "--output")
    if args.thresholds_only and args.diagnosis_window is not None:
        raise ScenarioError("--diagnosis-window changes the diagnosis, which --thresholds-only "
                            "keeps: give one or the other")
    _diagnosis_window_option(args.diagnosis_window, False)  # its value
    for option, value in (("--false-alarm-probability", args.false_alarm_probability),
                          ("--tail-flights", args.tail_flights)):
        if args.thresholds_only and value is not None:
            raise ScenarioError(f"{option} sets the diagnosis threshold, which "
                                "--thresholds-only keeps: give one or the other")
    for option, value, check in (("--false-alarm-probability", args.false_alarm_probability,
                                  false_alarm_probability_option),
                                 ("--tail-flights", args.tail_flights, tail_flights_option)):
        if value is None:
            continue
        try:
            check(value)
        except ScenarioError as exc:
            raise ScenarioError(f"{option}: {exc}") from None
    return seeds


def _diagnosis_window_option(text, new: bool):
    """``--diagnosis-window``: ``auto`` (a new detector's default), seconds, or None (an
    existing detector keeps its window)."""
    if text is None:
        return "auto" if new else None
    if text == "auto":
        return text
    try:
        window = float(text)
    except ValueError:
        window = math.nan
    if not (math.isfinite(window) and window > 0):
        raise ScenarioError(f"--diagnosis-window must be 'auto' or a positive number of "
                            f"seconds, got {text!r}")
    return window


def _calibration_seeds(args) -> range | None:
    """The calibration flights' seeds from ``--seeds`` (None: the detector's default,
    :func:`fdf_fmu.calibration.calibration_seeds`), once ``--step``, ``--seeds`` and
    ``--duration`` are checked (:class:`ScenarioError` naming the option and value)."""
    from .calibration import CALIBRATION_SEEDS, seconds_option
    seconds_option("--step", args.step)
    if args.seeds is not None and args.seeds < 1:
        raise ScenarioError(f"--seeds must be at least 1, got {args.seeds!r}")
    seconds_option("--duration", args.duration)
    if args.seeds is None:
        return None
    return range(CALIBRATION_SEEDS.start, CALIBRATION_SEEDS.start + args.seeds)


def _cmd_budget(args) -> int:
    from .budget import budget_breakdown
    from .detector import load_detector, settings_line
    from .calibration import calibration_seeds, uncertainty_option
    det = load_detector(args.model, path=args.detector)
    seeds = _calibration_seeds(args) or calibration_seeds(det.settings.diagnosis_window)
    uncertainty_option(args.uncertainty)
    _info(args, settings_line(det))
    b = budget_breakdown(det, h=args.step, uncertainty=args.uncertainty, seeds=seeds,
                         duration=args.duration)
    if args.json:
        print(json.dumps(b.to_dict(), indent=2))
        return 0
    print(f"largest admissible evidence per surface (threshold {b.threshold:.2f}; "
          f"model_error_level {det.settings.model_error_level:.3g}, turbulence declared "
          f"{det.settings.turbulence_rms:g} rad/s):")
    print(f"  {'surface':24s}" + "".join(f"{i:>22s}" for i in b.items)
          + "  dominant (within the budget)")
    for j, name in enumerate(b.surfaces):
        print(f"  {name:24s}" + "".join(f"{b.evidence[i, j]:22.2f}" for i in range(len(b.items)))
              + f"  {b.dominant[j]} ({b.dominant_within_budget[j]})")
    over = [i for i, item in enumerate(b.items) if b.evidence[i].max() > b.threshold]
    for i in over:
        print(f"  {b.items[i]}: above the threshold, outside this detector's budget"
              + (" (declare turbulence_rms to ride it out)" if b.items[i] == "turbulence" else ""))
    for item, why in b.not_applicable.items():
        print(f"  not flown: {item}: {why}")
    return 0


def _needs_new_detector(args) -> bool:
    """A model with no detector anywhere on the search path gets a new one (automatic
    bank) instead of an error."""
    from .detector import detector_search_path
    from .model import load_model
    if args.detector:
        return False
    model = load_model(args.model or DEFAULT_MODEL)
    return not any(p.is_file() for p in detector_search_path(model))


def _found_without_option(model, out) -> bool:
    """Whether the commands find ``out`` for ``model`` without ``--detector``."""
    from .detector import detector_search_path
    try:
        return Path(out).resolve() == next(
            p for p in detector_search_path(model) if p.is_file()).resolve()
    except StopIteration:
        return False


def _cmd_build(args) -> int:
    """Both FMUs for step h, plus the SSP of the connected system flying the paper's
    scenario.  A bank monitoring other surfaces than the detector file gets its
    thresholds calibrated first."""
    from .calibration import calibrate
    from .masters.fmpy_master import build_fmus
    from .detector import Detector
    from .masters.ssp import write_ssp
    _check_output_folder(args.out, "--out")
    det = _detector_from_args(args)
    steps = _step_list(args.step)
    args.step = steps[0]
    _check_step(det, args.step, "build")
    from .fmu.interface_plant import check_plant_delays
    for h in steps:
        check_plant_delays(det.model.output_names, det.model.measurement_delay_steps(h), h)
    if args.bank:
        from .bank import load_bank
        bank = load_bank(args.bank)
        if bank.surfaces == det.bank.surfaces:
            det = Detector(det.model, bank, det.settings)
        else:
            print(f"bank {args.bank} monitors other surfaces than the detector: calibrating "
                  "its thresholds (fault-free flights, a few minutes)")
            det = calibrate(Detector(det.model, bank,
                                     det.settings.for_surfaces(len(bank.surfaces))),
                            h=args.step)
    fmus = build_fmus(det, args.step, args.out)
    print(f"wrote {fmus.filter}\nwrote {fmus.plant}")
    native = _native_fmu(det, steps, args.out)
    print(f"wrote {native} (designs for h = {', '.join(f'{h:g}' for h in steps)} s)")
    sc, what = _build_scenario(det, args.step)
    if sc is None:
        print(f"no cross-check or SSP written: {what}")
        return 0
    from .fmu.build import write_filter_cross_check
    from .masters.inprocess import run_scenario
    flight = run_scenario(sc, det)
    for fmu in (native, fmus.filter):
        folder = write_filter_cross_check(fmu, args.out, flight.t, flight.u, flight.y,
                                          description=what)
        print(f"wrote {folder}/")
    ssp = write_ssp(fmus, det, sc, Path(args.out) / f"{det.model.name}_{sc.name}.ssp")
    print(f"wrote {ssp} ({what})")
    return 0


def _build_scenario(det, h) -> tuple:
    """``(scenario, description)`` the build's cross-checks and SSP fly, with the model's
    declared latency: the paper's flight where the bank monitors its damaged surface,
    else a Schroeder multisine generated from the model (half the size its envelope and
    its inputs' ranges allow: :func:`~fdf_fmu.manoeuvres.model_manoeuvre`) with the
    bank's first surface losing 20 % at 5 s; ``(None, why)`` when that multisine cannot
    move the surface."""
    import numpy as np
    from .flight import Scenario, paper_scenario
    from .flight.scenario import scenario_inputs
    delay = det.model.measurement_delays
    sc = paper_scenario(step_size=h, measurement_delay=delay)
    if sc.fault_surface in det.bank.surfaces:
        return sc, "the paper's flight"
    surface = det.bank.surfaces[0]
    sc = Scenario(manoeuvre="schroeder", amplitude=0.5, duration=10.0, step_size=h,
                  fault_surface=surface, fault_degree=0.2, fault_onset=5.0,
                  measurement_delay=delay, name="multisine")
    _, U = scenario_inputs(sc, det.model)
    if not np.any(U[:, det.model.input_index(surface)]):
        # the generated manoeuvre keeps every input inside its range: one that ends at 0
        # leaves a two-sided multisine no room
        return None, (f"the multisine generated from model {det.model.name!r} does not move "
                      f"{surface!r} (an input range ending at 0 leaves a two-sided manoeuvre "
                      "no room); fly your own scenario through the FMUs (fdf-fmu cosim)")
    return sc, f"a multisine, {surface} losing 20 % at 5 s"


def _step_list(text) -> list:
    """``--step`` of build: one step or a comma-separated list (s), each positive, finite
    and distinct."""
    try:
        steps = [float(x) for x in str(text).split(",")]
    except ValueError:
        raise ScenarioError(f"--step must be step sizes in seconds separated by commas, got "
                            f"{text!r}") from None
    for h in steps:
        if not (math.isfinite(h) and h > 0):
            raise ScenarioError(f"--step must be positive finite numbers of seconds, got {h!r}")
    if len(set(steps)) != len(steps):
        raise ScenarioError(f"--step lists a step twice: {text!r}")
    return steps


def _cmd_verify(args) -> int:
    """Replay a cross-check folder through an FMU (default: the one in the folder) and
    compare with its reference, column by column."""
    from .fmu.crosscheck import CrossCheckError, verify
    folder = Path(args.folder)
    if not folder.is_dir():
        raise CrossCheckError(f"cross-check folder {str(folder)!r} does not exist")
    fmu = Path(args.fmu) if args.fmu else None
    if fmu is None:
        found = sorted(folder.glob("*.fmu"))
        if len(found) != 1:
            raise CrossCheckError(f"{folder}: expected one .fmu to verify, found "
                                  f"{len(found)}; pass --fmu")
        fmu = found[0]
    if args.tolerance is not None and not (math.isfinite(args.tolerance)
                                           and args.tolerance >= 0):
        raise CrossCheckError(f"--tolerance must be a finite number >= 0, got {args.tolerance!r}")
    result = verify(fmu, folder, name=args.name, tolerance=args.tolerance)
    print(f"{fmu.name} against {folder}: {result}")
    return EXIT_OK if result.passed else EXIT_MISMATCH


_DETECTOR_HELP = ("detector file (default: the first of: next to the model file, "
                  "$FDF_FMU_HOME/detectors or ~/.local/share/fdf-fmu/detectors, the packaged one)")


def _add_common(p, *, out_default="results"):
    p.add_argument("--model", default=None,
                   help="model name or JSON file (default: the detector file's, else the fighter)")
    p.add_argument("--detector", default=None, help=_DETECTOR_HELP)
    p.add_argument("--threshold", choices=("adaptive", "fixed"), default="adaptive",
                   help="adaptive threshold T0 + k·ū (default) or the fixed one, for comparison")
    p.add_argument("--out", default=out_default,
                   help=f"output folder for the results files (default: {out_default})")
    p.add_argument("--force", action="store_true",
                   help="overwrite results files of the same name (default: refuse)")
    p.add_argument("--json", action="store_true",
                   help="print the summary as JSON on stdout (progress lines go to stderr)")


def _add_scenario(p):
    p.add_argument("--scenario", choices=("paper", "custom"), default="paper",
                   help="start from the paper's scenario (default) or a fault-free hard manoeuvre; "
                        "the options below change it")
    p.add_argument("--fault", help="damaged surface (an input name of the model) or 'none'")
    p.add_argument("--degree", type=float, help="damage degree Z in [0, 1] (fraction of the surface gone)")
    p.add_argument("--at", type=float, help="fault onset time (s)")
    p.add_argument("--fault2", help="a second damaged surface (a double fault; needs --degree2)")
    p.add_argument("--degree2", type=float, help="the second surface's damage degree Z in [0, 1]")
    p.add_argument("--at2", type=float,
                   help="the second fault's onset time (s; default: the first fault's)")
    p.add_argument("--manoeuvre", help="manoeuvre name (gentle, pitch_doublet, roll_doublet, "
                                       "rudder_doublet, hard, multisine) or CSV file")
    p.add_argument("--amplitude", type=float, help="scale of the manoeuvre (1 = nominal)")
    p.add_argument("--duration", type=float, help="flight duration (s)")
    p.add_argument("--step", type=float,
                   help="communication step h (s); the detector's thresholds hold at its "
                        "calibration step only (a warning says so)")
    p.add_argument("--noise", type=float, help="sensor noise as a multiple of the documented level")
    p.add_argument("--uncertainty", type=float,
                   help="relative model uncertainty on every entry of A and B (e.g. 0.005)")
    p.add_argument("--seed", type=int, help="seed of the noise and of the model perturbation")


_EXIT_HELP = ("exit status: 0 done; 2 invalid input (one line on stderr naming the problem); "
              "3 numerical failure (the residual or threshold went non-finite or samples were "
              "refused: no verdict)")


def plain_help(text: str) -> str:
    """Docstring text for a terminal: RST roles and literals (``:func:`x```, double
    back-quotes) become plain words."""
    import re
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", text)
    return text.replace("``", "")


def _add_design_parser(sub) -> None:
    """The ``design`` sub-command: design filters and print the report."""
    p = sub.add_parser("design", help="design detection filters and print the report",
                       description="Design detection filters (left-eigenvector assignment) and "
                                   "print the design report.")
    p.add_argument("--model", default=DEFAULT_MODEL, help="model name or JSON file (default: the fighter)")
    p.add_argument("--faults", help="comma-separated input names isolated by one filter")
    p.add_argument("--spectra", help="'Λ0; Λ1; …' e.g. \"-2,-3; -3; -3; -3\" (complex as -1+2j)")
    p.add_argument("--bank", help="bank file (JSON or TOML) with several filters")
    p.add_argument("--auto-bank", action="store_true",
                   help="choose the bank automatically (the default for a model other than "
                        "the fighter when no --faults or --bank is given): prints why")
    p.add_argument("--step", type=float, default=None,
                   help="also discretise: the exact sampled-data design for step h (s)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_cmd_design)


def _add_simulate_parser(sub) -> None:
    """The ``simulate`` sub-command: a scenario through the runtime kernel in process."""
    p = sub.add_parser("simulate", help="run a scenario in process (runtime kernel)",
                       description="Fly a scenario through the runtime kernel in process and "
                                   "write results/<flight>.{npz,csv,png} and <flight>_summary.json.",
                       epilog=_EXIT_HELP)
    _add_common(p)
    _add_scenario(p)
    p.add_argument("--animate", action="store_true", help="also write a GIF animation")
    p.add_argument("--compare", action="store_true",
                   help="also plot adaptive vs fixed threshold on the same flight")
    p.set_defaults(func=_cmd_simulate)


def _add_diagnose_parser(sub) -> None:
    """The ``diagnose`` sub-command: a recorded flight through the runtime kernel."""
    p = sub.add_parser("diagnose", help="diagnose a recorded flight (u and y in a CSV)",
                       description="Feed a recorded flight to the detector: a CSV with a 'time' "
                                   "column (s, equally spaced) and one column per model input "
                                   "and output, named and in units as the model's signals, as "
                                   "deviations from trim. A missing sample, a nan or an empty "
                                   "cell (the missing value pandas and spreadsheets write), is "
                                   "not used, as a value the kernel refuses: the filter "
                                   "predicts over it, and it counts against --max-not-used. "
                                   "Without --model the packaged fighter is used. Writes "
                                   "<out>/<name>_diagnosis.{npz,csv} and "
                                   "<name>_diagnosis_summary.json.",
                       epilog=_EXIT_HELP)
    p.add_argument("recording", help="the recording CSV")
    p.add_argument("--max-not-used", type=_fraction, default=0.01, metavar="FRACTION",
                   help="the largest share of samples not used (refused by the kernel, or "
                        "missing: a nan or an empty cell) for the diagnosis to count as a "
                        "verdict (default 0.01); more exits 3: a signal in the wrong units is "
                        "refused for most of a flight. A recording too short for any "
                        "diagnosis window to be evaluated (diagnosis_min_window) exits 3 too")
    _add_common(p)
    p.set_defaults(func=_cmd_diagnose)


def _fraction(text: str) -> float:
    """A number in [0, 1] (argparse type)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text!r}")
    return v


def _cmd_diagnose(args) -> int:
    from .masters.recording import diagnose_recording
    from .results import result_files, check_overwrite, write_results
    det = _detector_from_args(args)
    if args.threshold == "fixed":
        det = det.with_settings(threshold_mode=1)
    rec = _load_recording(args, det)
    stem = f"{rec.path.stem}_diagnosis"
    _check_output_folder(args.out, "--out")
    check_overwrite(result_files(Path(args.out), stem), args.force)
    _check_step(det, rec.step_size, "diagnose")
    res = diagnose_recording(rec, det)
    s = res.summary
    _recording_verdict(s, args.max_not_used)
    source = {"recording": str(rec.path), "model": det.model.name,
              "detector": args.detector or "(the model's)"}
    paths = write_results(res, args.out, stem, source=source,
                          output_names=det.model.output_names)
    for text in s["warnings"]:
        print(f"fdf-fmu diagnose: warning: {text}", file=sys.stderr)
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        _print_recording_summary(rec, s, paths)
    if not s["verdict"]:
        print(f"fdf-fmu diagnose: no verdict: {s['no_verdict_reason']}", file=sys.stderr)
        return EXIT_NUMERICAL_FAILURE
    return EXIT_OK


def _load_recording(args, det):
    """The recording of ``diagnose`` for ``det``'s model; a recording lacking the
    model's columns when no model was given says the packaged one was used."""
    from .masters.recording import RecordingError, load_recording
    try:
        return load_recording(args.recording, det.model)
    except RecordingError as exc:
        if getattr(exc, "missing", None) and args.model is None and args.detector is None:
            raise RecordingError(f"{exc}; no --model was given: the packaged model "
                                 f"{det.model.name!r} was used; give --model MODEL (a model "
                                 "name or your aircraft's JSON file) for the aircraft the "
                                 "recording is of") from None
        raise


def _recording_verdict(s: dict, max_not_used: float) -> None:
    """Whether a recording's summary ``s`` is a verdict (``verdict``, and why not in
    ``no_verdict_reason``): no diagnosis window evaluated (too short a recording) is
    none, nor are too many samples refused (what is left says something, but a signal
    in the wrong units is refused for most of a flight)."""
    s["samples_not_used_share"] = s["samples_not_used"] / s["samples"]
    s["max_not_used"] = max_not_used
    reason = s["no_verdict_kind"] = None
    # refused samples first: they may be why no window was evaluated in a long recording
    if s["samples_not_used_share"] > max_not_used:
        long_enough = s["samples"] >= s["samples_needed"]
        reason = (f"{s['samples_not_used']} of {s['samples']} samples "
                  f"({s['samples_not_used_share']:.1%}) were not used, more than "
                  f"--max-not-used {max_not_used:g} (are the signals in the model's units?)"
                  + ("" if s["windows_evaluated"] else
                     ", so no diagnosis window was evaluated" if long_enough else
                     f"; the recording is also shorter than a diagnosis window needs "
                     f"({s['samples_needed']} samples): record a longer flight"))
        s["no_verdict_kind"] = "too many samples not used"
    elif not s["windows_evaluated"]:
        h = s["step_size"]
        reason = (f"no diagnosis window was evaluated: the recording has {s['samples']} "
                  f"samples ({s['samples'] * h:.6g} s, {s['samples'] - s['samples_not_used']} "
                  f"used), and a window is judged once it is diagnosis_min_window = "
                  f"{s['diagnosis_min_window']:g} s old ({s['samples_needed']} samples of "
                  f"{h:.6g} s): record a longer flight")
        s["no_verdict_kind"] = "too short"
    s["verdict"], s["no_verdict_reason"] = reason is None, reason


def _print_recording_summary(rec, s, paths) -> None:
    """What ``diagnose`` prints of a recording's summary ``s``."""
    g = lambda v, fmt=".4f": "–" if v is None else format(v, fmt)  # noqa: E731
    print(f"recording {rec.path}: {s['samples']} samples of {s['step_size']:g} s, "
          f"{s['samples_not_used']} not used"
          + (f" (first at t = {s['first_not_used']['time']:g} s: "
             f"{s['first_not_used']['reason']})" if s["first_not_used"] else ""))
    why = "" if s["verdict"] else f" (no verdict: {s['no_verdict_kind']})"
    print(f"  diagnosis at the end{why}: "
          f"{s['diagnosis_meaning']}"
          + (f", damaged {', '.join(s['damaged'])}" if s["damaged"] else "")
          + (f", candidates {', '.join(s['candidates'])}" if s["candidates"] else "")
          + "".join(f"; {k} Z = {g(v)} ± {g(s['degree_stds'][k])} (status "
                    f"{s['degree_statuses'][k]})" for k, v in s["degrees"].items()))
    print(f"  a fault first named at {g(s['first_fault_named_time'], '.2f')} s; model "
          f"mismatch first at {g(s['first_mismatch_time'], '.2f')} s")
    print("  detectable degree (smallest over the recording): "
          f"{_detectable_list(s['detectable_degrees'])}; a nominal answer says nothing of "
          "smaller damage")
    for text in s["warnings"]:
        print(f"  warning: {text}")
    for p in paths.values():
        print(f"  wrote {p}")


def _add_cosim_parser(sub) -> None:
    """The ``cosim`` sub-command: a scenario through the FMUs with fmpy."""
    p = sub.add_parser("cosim", help="run a scenario through the FMUs with fmpy",
                       description="Fly a scenario through the plant and filter FMUs with fmpy.",
                       epilog=_EXIT_HELP)
    _add_common(p)
    _add_scenario(p)
    p.add_argument("--plant", choices=("cs", "me"), default="cs",
                   help="plant FMU interface: co-simulation (exact) or model exchange (CVode)")
    p.add_argument("--fmu-dir", default="dist", help="where to build the FMUs (default: dist)")
    p.add_argument("--filter", choices=("python", "native"), default="python",
                   help="filter FMU: the pythonfmu one (default) or the native C one")
    p.add_argument("--animate", action="store_true", help="also write a GIF animation")
    p.set_defaults(func=_cmd_cosim)


def _add_paper_parser(sub) -> None:
    """The ``paper`` sub-command: build the FMUs and fly the paper's scenario."""
    p = sub.add_parser("paper", help="build the FMUs and run the paper's scenario through them",
                       description="Build both FMUs, fly the paper's scenario through them, "
                                   "compare with the in-process kernel, write results/paper.*.",
                       epilog=_EXIT_HELP)
    _add_common(p)
    p.add_argument("--fmu-dir", default="dist", help="where to build the FMUs (default: dist)")
    p.add_argument("--animate", action="store_true", help="also write a GIF animation")
    p.set_defaults(func=_cmd_paper)


def _add_calibration_flights(p) -> None:
    """``--seeds`` and ``--duration`` of the calibration's flights (calibrate, budget;
    checked by :func:`_calibration_seeds`)."""
    p.add_argument("--seeds", type=int, default=None,
                   help="number of calibration seeds (default: 8 per 2 s of diagnosis window, "
                        "begun: 8 for the packaged detectors' 2 s; fewer is quicker and less "
                        "conservative)")
    p.add_argument("--duration", type=float, default=20.0,
                   help="seconds per calibration flight (default: 20)")


def _add_calibrate_parser(sub) -> None:
    """The ``calibrate`` sub-command: thresholds from fault-free flights."""
    p = sub.add_parser("calibrate", help="calibrate the thresholds from fault-free flights",
                       description="Calibrate thresholds, noise powers and the degree's error bar "
                                   "from flights on calibration seeds. The detector is written "
                                   "where every command looks for it: next to the model file "
                                   "(when it is a file in a writable folder), else "
                                   "$FDF_FMU_HOME/detectors or ~/.local/share/fdf-fmu/detectors.")
    p.add_argument("--model", default=None, help="model name or JSON file (default: the fighter)")
    p.add_argument("--detector", default=None, help="recalibrate this detector file")
    p.add_argument("--faults", help="a new detector with one filter isolating these inputs (comma-separated)")
    p.add_argument("--spectra", help="its spectra, as for 'design'")
    p.add_argument("--bank", help="a new detector with this bank file (JSON or TOML)")
    p.add_argument("--auto-bank", action="store_true",
                   help="a new detector with the automatic bank (also used when the model has "
                        "no detector yet)")
    p.add_argument("--noise-std", help="sensor-noise std per output, comma-separated, in the "
                   "outputs' units (default: 0.05 deg and 0.05 deg/s; an output of another "
                   "unit, an airspeed or a load factor, has no default: give all of them)")
    p.add_argument("--step", type=float, default=0.01,
                   help="communication step h (s) the thresholds are calibrated for (default: 0.01)")
    p.add_argument("--uncertainty", type=float, default=0.005,
                   help="relative model uncertainty of the calibration flights (default: 0.005)")
    p.add_argument("--noise", type=float, default=1.0,
                   help="sensor noise of the calibration flights, as a multiple of --noise-std "
                        "(default: 1)")
    _add_calibration_flights(p)
    p.add_argument("--diagnosis-window", metavar="auto|SECONDS",
                   help="life of the diagnosis windows: 'auto' chooses it from the model's "
                        "information (the default for a new detector; an existing one keeps "
                        "its own), or seconds; windows start every 1/20 of it")
    p.add_argument("--false-alarm-probability", type=float, default=None, metavar="P",
                   help="probability that a fault-free flight names a fault, which sets the "
                        "diagnosis threshold (default: 1e-4)")
    p.add_argument("--tail-flights", type=int, default=None, metavar="N",
                   help="fault-free flights per manoeuvre, each with its own model draw, that "
                        "the false-alarm tail is fitted on (default: 150, at least 25)")
    p.add_argument("--thresholds-only", action="store_true",
                   help="calibrate the seed's thresholds only and keep the detector's diagnosis "
                        "settings (the diagnosis is most of the cost)")
    p.add_argument("--output", help="detector file to write (default: where every command looks, "
                                    "see above)")
    p.set_defaults(func=_cmd_calibrate)


def _add_build_parser(sub) -> None:
    """The ``build`` sub-command: the plant and filter FMUs and the paper SSP."""
    p = sub.add_parser("build", help="build the plant and filter FMUs (and the paper SSP)",
                       description="Build the filter FMU and the plant FMU for step h, and the SSP "
                                   "of the connected system flying the paper's scenario.")
    p.add_argument("--model", default=None,
                   help="model name or JSON file (default: the detector file's, else the fighter)")
    p.add_argument("--bank", help="filter-bank file (default: the detector's bank); another set of "
                                  "surfaces is calibrated first")
    p.add_argument("--detector", default=None, help=_DETECTOR_HELP)
    p.add_argument("--threshold", choices=("adaptive", "fixed"), default="adaptive",
                   help="threshold mode the filter FMU starts in (a tunable parameter)")
    p.add_argument("--step", default="0.01",
                   help="communication step h (s) of the FMUs (default: 0.01); a comma-separated "
                        "list ships the native filter FMU with a design for each (the first is "
                        "the pythonfmu FMU's)")
    p.add_argument("--out", default="dist", help="output folder (default: dist)")
    p.set_defaults(func=_cmd_build)


def _add_verify_parser(sub) -> None:
    """``fdf-fmu verify``."""
    p = sub.add_parser(
        "verify", help="replay a cross-check folder through an FMU and compare",
        description=plain_help(
            "Replay <name>_in.csv of a cross-check folder (as written by "
            ":func:`fdf_fmu.fmu.crosscheck.write_cross_check`) through an FMU with fmpy and "
            "compare every output column with <name>_ref.csv: max |y - ref| / max |ref| "
            "against RelTol of <name>_ref.opt."),
        epilog="exit status: 0 every column agrees; 1 a column differs (printed); "
               "2 invalid input (a missing file or folder)")
    p.add_argument("folder", help="the cross-check folder")
    p.add_argument("--fmu", default=None,
                   help="FMU to replay (default: the only .fmu in the folder)")
    p.add_argument("--name", default=None,
                   help="base name of the files (default: the only *_ref.csv)")
    p.add_argument("--tolerance", type=float, default=None,
                   help="largest relative difference per column (default: RelTol of the .opt)")
    p.set_defaults(func=_cmd_verify)


def _add_budget_parser(sub) -> None:
    """The ``budget`` sub-command: which calibration budget item dominates, per surface."""
    p = sub.add_parser("budget", help="which item of the calibration budget dominates, per surface",
                       description="Fly the calibration's fault-free flights once per budget "
                                   "item (noise, model uncertainty, actuator model error of "
                                   "±20 %, one undeclared sample of latency, biases at their "
                                   "bound, turbulence of 2 deg/s) and print, per surface, the "
                                   "largest admissible evidence each gives against the "
                                   "diagnosis threshold and the item that dominates.",
                       epilog=_EXIT_HELP)
    p.add_argument("--model", default=None, help="model name or JSON file (default: the fighter)")
    p.add_argument("--detector", default=None, help="detector file (default: the model's)")
    p.add_argument("--step", type=float, default=0.01, help="step h (s) (default: 0.01)")
    p.add_argument("--uncertainty", type=float, default=0.005,
                   help="level of the model-uncertainty item (default: 0.005)")
    _add_calibration_flights(p)
    p.add_argument("--json", action="store_true", help="print the breakdown as JSON")
    p.set_defaults(func=_cmd_budget)


def _add_campaign_parser(sub) -> None:
    """The ``campaign`` sub-command, when the campaign package imports."""
    try:
        from .campaign.cli import add_parser as add_campaign
    except ImportError:  # campaigns are optional at import time only
        add_campaign = None
    if add_campaign is not None:
        add_campaign(sub)


def build_parser() -> argparse.ArgumentParser:
    """The ``fdf-fmu`` argument parser with every sub-command.

    Returns
    -------
    argparse.ArgumentParser
        ``design``, ``simulate``, ``cosim``, ``paper``, ``calibrate``, ``budget``, ``build``,
        ``analyse``, ``verify`` and (when its dependencies import) ``campaign``; each
        sets ``func``.
    """
    ap = argparse.ArgumentParser(prog="fdf-fmu", description=plain_help(__doc__.splitlines()[0]),
                                 epilog=_EXIT_HELP)
    sub = ap.add_subparsers(dest="command", required=True)
    _add_design_parser(sub)
    _add_simulate_parser(sub)
    _add_diagnose_parser(sub)
    _add_cosim_parser(sub)
    _add_paper_parser(sub)
    _add_calibrate_parser(sub)
    _add_budget_parser(sub)
    _add_build_parser(sub)

    from .analyse_cli import add_parser as add_analyse
    add_analyse(sub)
    _add_verify_parser(sub)
    _add_campaign_parser(sub)
    return ap


def _join_negative_values(argv):
    """``--spectra -2,-3`` → ``--spectra=-2,-3``: argparse would read a value that starts
    with '-' as an option."""
    out, it = [], iter(argv)
    for a in it:
        if a in ("--spectra",):
            nxt = next(it, None)
            out.append(a if nxt is None else f"{a}={nxt}")
        else:
            out.append(a)
    return out


def _one_line(exc: BaseException) -> str:
    """The error as one line: its message (or its type when it has none), no newlines."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, OSError) and exc.filename is not None and str(exc.filename) not in text:
        text = f"{text}: {exc.filename}"
    return text


def main(argv=None) -> int:
    """Run the command line; returns the exit code (see the module docstring).

    Every error a user can cause (an :class:`~fdf_fmu.errors.FdfError`, a missing or
    unreadable file, a bad value) is printed as one line naming the problem and the value
    on stderr, with exit code 2; ``FDF_FMU_DEBUG=1`` re-raises it with its traceback.
    """
    ap = build_parser()
    args = ap.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    try:
        if __name__ == "__main__" or argv is None:
            # a user at the command line: each warning is printed once, as our own line
            warnings.filterwarnings("ignore", category=StepSizeWarning)
            warnings.filterwarnings("ignore", category=EnvelopeWarning)
            # the others (a detector file from another model version, ...) as one line
            # too, not with the source line that raised them
            warnings.formatwarning = lambda message, category, *_a, **_k: (
                f"fdf-fmu {args.command}: warning: {' '.join(str(message).split())} "
                f"({category.__name__})\n")
        return int(args.func(args) or 0)
    except (FdfError, OSError, ValueError) as exc:
        # ValueError: numpy/scipy refusing a user value (e.g. a step size) that no check
        # of ours caught first; FdfError is the project's own root
        if os.environ.get("FDF_FMU_DEBUG", "") not in ("", "0"):  # "0" means off
            raise
        print(f"fdf-fmu {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
