"""Command line: design report, simulate summary, paper main job, errors."""

import json
import zipfile

import numpy as np

import pytest

from fdf_fmu.cli import main, parse_spectra


def test_design_default_prints_both_paper_filters(capsys):
    assert main(["design"]) == 0
    out = capsys.readouterr().out
    assert "Filter 1 'tail_rudder'" in out and "Filter 2 'ailerons'" in out
    assert "-2.1302" in out  # the paper's printed L2, first entry, in the paper convention


def test_design_json_and_custom_faults(capsys):
    assert main(["design", "--model", "f16_lateral_502fts", "--faults", "aileron,rudder",
                 "--spectra", "-2,-2.5; -3; -4", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    f = rep["filters"][0]
    got = sorted(f["closed_loop_eigenvalues"])
    assert max(abs(a - b) for a, b in zip(got, [-4, -3, -2.5, -2])) < 1e-8
    assert set(f["invariance_errors"]) == {"aileron", "rudder"}


def test_design_error_is_a_clear_message(capsys):
    assert main(["design", "--faults", "right_aileron,left_aileron", "--spectra", "-3,-3,1; -3; -3"]) == 2
    assert "unstable" in capsys.readouterr().err


def test_spectra_without_spaces_start_with_minus(capsys):
    assert main(["design", "--model", "f16_lateral_502fts", "--faults", "aileron,rudder",
                 "--spectra", "-2,-2.5;-3;-4"]) == 0
    assert "Λ0 = {-2, -2.5}" in capsys.readouterr().out


def test_parse_spectra():
    assert parse_spectra("-2,-3; -3") == [[-2, -3], [-3]]
    assert parse_spectra("; -1+2j, -1-2j") == [[], [complex(-1, 2), complex(-1, -2)]]


def test_simulate_json_summary(tmp_path, capsys):
    # a flight that differs from the paper's (here: its duration) is named after itself
    assert main(["simulate", "--out", str(tmp_path), "--json", "--duration", "10"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["isolated_surface"] == "left_horizontal_tail" and s["detected"]
    stem = "left_horizontal_tail_Z0.2_hard_a0.5_seed1"
    assert (tmp_path / f"{stem}.png").stat().st_size > 10_000
    assert (tmp_path / f"{stem}.npz").is_file() and (tmp_path / f"{stem}.csv").is_file()
    assert not list(tmp_path.glob("paper*"))


def test_simulate_flies_the_declared_latency_and_reports_the_bound(tmp_path, capsys):
    """The fly-by-wire model declares 30 ms and 10 ms of latency: the flight flies it
    (the aircraft the model describes), so the matched bound describes its data."""
    from fdf_fmu.model import load_model
    declared = load_model("fighter_h0.5km_ma0.6_fbw").measurement_delays
    assert any(declared)
    assert main(["simulate", "--model", "fighter_h0.5km_ma0.6_fbw", "--out", str(tmp_path),
                 "--json", "--duration", "8"]) == 0
    s = json.loads(capsys.readouterr().out)
    written = json.loads(next(tmp_path.glob("*_summary.json")).read_text(encoding="utf-8"))
    assert tuple(np.atleast_1d(written["scenario"]["measurement_delay"])) == declared
    assert s["fault_degree_bound"] is not None and s["fault_degree_bound"] > 0


#: A calibration on 2 seeds of 10 s flights (the default is 8 of 20 s): where the test
#: checks where the detector goes and that it then isolates, not the thresholds' values.
QUICK_CALIBRATION = ("--seeds", "2", "--duration", "10", "--tail-flights", "25")


def test_paper_main_job(tmp_path, capsys):
    assert main(["paper", "--out", str(tmp_path / "results"), "--fmu-dir", str(tmp_path / "dist"),
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["max_relative_difference_fmu_vs_kernel"] <= 1e-9
    assert s["isolated_surface"] == "left_horizontal_tail"
    assert (tmp_path / "dist" / "FaultDetectionFilter.fmu").is_file()
    assert (tmp_path / "results" / "paper.png").is_file()


def test_new_model_calibrated_and_flown_end_to_end(tmp_path, capsys):
    """The F-16 lateral model (3 outputs, bank angle unmeasured, inputs in degrees):
    calibrate a detector for it, then isolate an aileron fault with it."""
    det = tmp_path / "f16.detector.json"
    assert main(["calibrate", "--model", "f16_lateral_502fts", "--faults", "aileron,rudder",
                 "--spectra", "-2,-2.5;-3;-4", "--output", str(det), *QUICK_CALIBRATION]) == 0
    capsys.readouterr()
    assert main(["simulate", "--detector", str(det), "--scenario", "custom", "--manoeuvre",
                 "hard", "--fault", "aileron", "--degree", "0.2", "--uncertainty", "0.005",
                 "--out", str(tmp_path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["isolated_surface"] == "aileron" and not s["false_alarm"]
    assert abs(s["fault_degree_estimate"] - 0.2) < 0.02


def test_missing_detector_names_the_fix(capsys):
    assert main(["simulate", "--model", "fighter_h0.5km_ma0.6", "--detector", "nope.json"]) == 2
    assert "fdf-fmu calibrate --model MODEL" in capsys.readouterr().err


def test_build_writes_both_fmus_and_the_ssp(tmp_path, capsys):
    import subprocess
    import sys
    from pathlib import Path
    script = Path(__file__).resolve().parent.parent / "build_fmu.py"
    run = subprocess.run([sys.executable, str(script), "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    names = {p.name for p in tmp_path.iterdir()}
    assert {"FaultDetectionFilter.fmu", "FighterPlant.fmu",
            "fighter_h0.5km_ma0.6_paper.ssp"} <= names


# ---------------------------------------------------------------- issue 10: one path for the detector
def test_calibrate_writes_where_every_command_looks(tmp_path, capsys, monkeypatch):
    """calibrate --model FILE writes next to the model file; simulate then finds it
    without --detector and prints which file and settings it used."""
    import shutil
    from fdf_fmu.model import models_dir
    monkeypatch.setenv("FDF_FMU_HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    plane = tmp_path / "plane" / "f16copy.json"
    plane.parent.mkdir()
    shutil.copy(models_dir() / "f16_lateral_502fts.json", plane)
    assert main(["calibrate", "--model", str(plane), "--faults", "aileron,rudder",
                 "--spectra", "-2,-2.5;-3;-4", *QUICK_CALIBRATION]) == 0
    out = capsys.readouterr().out
    written = plane.with_name("f16copy.detector.json")
    assert written.is_file() and f"wrote {written}" in out
    assert not list(tmp_path.glob("*.detector.json"))  # nothing in the working directory
    assert main(["simulate", "--model", str(plane), "--scenario", "custom", "--fault", "aileron",
                 "--degree", "0.2", "--duration", "8", "--out", str(tmp_path / "r"), "--json"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["isolated_surface"] == "aileron"
    assert f"detector {written}" in cap.err and "window_time 0.4 s" in cap.err


def test_calibrate_of_a_packaged_model_goes_to_the_user_folder(tmp_path, capsys, monkeypatch):
    from fdf_fmu.detector import detector_search_path, load_detector
    monkeypatch.setenv("FDF_FMU_HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    assert main(["calibrate", "--model", "f16_lateral_502fts", "--faults", "aileron,rudder",
                 "--spectra", "-2,-2.5;-3;-4", *QUICK_CALIBRATION]) == 0
    target = tmp_path / "home" / "detectors" / "f16_lateral_502fts.detector.json"
    assert target.is_file() and str(target) in capsys.readouterr().out
    assert detector_search_path("f16_lateral_502fts")[0] == target
    loaded = load_detector("f16_lateral_502fts")
    assert loaded.source == str(target)
    # the quick calibration's seeds and flight length are on record, for both stages
    record = loaded.settings.calibration
    assert record["seeds"] == [1000, 1001] and record["duration"] == 10.0
    assert record["diagnosis"]["seeds"] == [1000, 1001] and record["diagnosis"]["duration"] == 10.0


@pytest.mark.parametrize("options, message", [
    (["--seeds", "0"], "--seeds must be at least 1, got 0"),
    (["--duration", "-1"], "--duration must be a positive finite number of seconds, got -1.0"),
    (["--duration", "nan"], "got nan"),
    (["--faults", "aileron,rudder", "--spectra", "-2,-2.5;-3;-4", "--thresholds-only"],
     "this detector has none"),
    (["--false-alarm-probability", "0.5"],
     "--false-alarm-probability: the false-alarm probability per flight must be in (0, 0.2), "
     "got 0.5"),
    (["--false-alarm-probability", "nan"], "got nan"),
    (["--tail-flights", "3"], "--tail-flights: the false-alarm tail needs at least 25 flights "
                              "per manoeuvre, got 3"),
    (["--tail-flights", "25", "--thresholds-only"],
     "--tail-flights sets the diagnosis threshold, which --thresholds-only keeps"),
])
def test_calibrate_refuses_bad_options_naming_them(tmp_path, capsys, monkeypatch, options,
                                                   message):
    monkeypatch.setenv("FDF_FMU_HOME", str(tmp_path / "home"))
    assert main(["calibrate", "--model", "f16_lateral_502fts", *options,
                 "--output", str(tmp_path / "d.json")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "d.json").exists()


def test_new_detector_default_window_is_the_packaged_detectors(fighter):
    """The settings a new detector gets come from one place and match the packaged
    default detector (the file, read here independently)."""
    from fdf_fmu.bank import paper_bank
    from fdf_fmu.detector import new_detector
    from fdf_fmu.model import models_dir
    packaged = json.loads((models_dir() / "fighter_h0.5km_ma0.6.detector.json").read_text())
    det = new_detector(fighter, paper_bank(), (0.001,) * 5)
    assert det.settings.window_time == packaged["settings"]["window_time"]


def test_no_detector_found_lists_the_places(tmp_path, capsys, monkeypatch):
    import shutil
    from fdf_fmu.model import models_dir
    monkeypatch.setenv("FDF_FMU_HOME", str(tmp_path / "home"))
    plane = tmp_path / "lonely.json"
    shutil.copy(models_dir() / "f16_lateral_502fts.json", plane)
    assert main(["simulate", "--model", str(plane), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "lonely.detector.json") in err and str(tmp_path / "home") in err
    assert "fdf-fmu calibrate" in err


# ---------------------------------------------------------------- issue 10: results files and help
def test_results_are_named_after_the_flight_and_not_overwritten(tmp_path, capsys):
    args = ["simulate", "--scenario", "custom", "--fault", "rudder", "--degree", "0.3",
            "--manoeuvre", "rudder_doublet", "--seed", "4", "--duration", "2", "--at", "1",
            "--out", str(tmp_path), "--json"]
    assert main(args) == 0
    stem = "rudder_Z0.3_rudder_doublet_a1_seed4"
    assert {p.name for p in tmp_path.iterdir()} == {f"{stem}.npz", f"{stem}.csv",
                                                   f"{stem}_summary.json", f"{stem}.png"}
    capsys.readouterr()
    before = (tmp_path / f"{stem}.csv").stat().st_mtime_ns
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{stem}" in err and "--force" in err
    assert (tmp_path / f"{stem}.csv").stat().st_mtime_ns == before
    assert main(args + ["--force"]) == 0


def _all_actions(parser):
    import argparse
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                yield from ((name, b) for b in sp._actions)
        else:
            yield "fdf-fmu", a


def test_every_option_has_help_without_rst():
    from fdf_fmu.cli import build_parser
    ap = build_parser()
    missing = [(cmd, a.option_strings or a.dest) for cmd, a in _all_actions(ap)
               if not a.help and a.dest != "help"]
    assert missing == []
    texts = [ap.format_help()] + [sp.format_help() for a in ap._actions
                                  if hasattr(a, "choices") and isinstance(a.choices, dict)
                                  for sp in a.choices.values()]
    assert all("``" not in t and ":func:" not in t for t in texts)


# ------------------------------------------------------------ a new aircraft (issue 10)

def _lateral_model_file(folder):
    """A model the project has never seen: the fighter's lateral axes (beta, p, r) with
    its two ailerons and the rudder."""
    import json
    from fdf_fmu.model import models_dir
    m = json.loads((models_dir() / "fighter_h0.5km_ma0.6.json").read_text())
    st, inp = [2, 3, 4], [2, 3, 4]
    new = {"name": "lateral_test", "description": "lateral axes of the fighter",
           "states": [m["states"][i] for i in st], "inputs": [m["inputs"][i] for i in inp],
           "A": [[m["A"][i][j] for j in st] for i in st],
           "B": [[m["B"][i][j] for j in inp] for i in st], "C": "identity(3)",
           "envelope": {"beta": 0.05, "p": 0.5, "r": 0.3}}
    path = folder / "lateral_test.json"
    path.write_text(json.dumps(new), encoding="utf-8")
    return path


def test_new_model_from_design_to_cosim_without_bank_or_detector(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FDF_FMU_HOME", str(tmp_path / "home"))
    model = str(_lateral_model_file(tmp_path))
    assert main(["design", "--model", model]) == 0
    out = capsys.readouterr().out
    assert "bank 'auto'" in out and "alternatives" in out  # it says why it chose the bank
    assert main(["calibrate", "--model", model, *QUICK_CALIBRATION]) == 0
    assert (tmp_path / "lateral_test.detector.json").is_file()  # next to the model file
    capsys.readouterr()
    flight = ["--model", model, "--scenario", "custom", "--fault", "rudder", "--degree", "0.3",
              "--manoeuvre", "schroeder", "--at", "2", "--duration", "8"]
    assert main(["simulate", *flight, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["isolated_surface"] == "rudder" and not summary["false_alarm"]
    assert abs(summary["fault_degree_estimate"] - 0.3) < 0.03
    assert main(["build", "--model", model, "--out", "dist"]) == 0
    assert sorted(p.name for p in (tmp_path / "dist").glob("*.fmu")) == [
        "FaultDetectionFilter.fmu", "FaultDetectionFilterNative.fmu", "LateralTestPlant.fmu"]
    # no left horizontal tail for the paper's flight: the cross-checks and the SSP fly a
    # multisine generated from the model with the bank's first surface damaged, and each
    # replays exactly
    assert (tmp_path / "dist" / "lateral_test_multisine.ssp").is_file()
    for fmu in ("FaultDetectionFilter", "FaultDetectionFilterNative"):
        assert main(["verify", str(tmp_path / "dist" / "cross-check" / fmu)]) == 0
    capsys.readouterr()
    assert main(["cosim", *flight, "--json", "--fmu-dir", "dist"]) == 0
    fmu = json.loads(capsys.readouterr().out)
    assert fmu["isolated_surface"] == "rudder"
    assert fmu["fault_degree_estimate"] == pytest.approx(summary["fault_degree_estimate"],
                                                         rel=1e-9)


def test_generated_manoeuvres_stay_inside_the_model_envelope(tmp_path):
    from fdf_fmu.flight import Scenario, scenario_inputs, simulate_plant
    from fdf_fmu.model import load_model
    model = load_model(_lateral_model_file(tmp_path))
    for name in ("doublet", "3211", "schroeder", "doublet:right_aileron+left_aileron"):
        sc = Scenario(manoeuvre=name, duration=10.0)
        t, U = scenario_inputs(sc, model)
        X, _ = simulate_plant(model, U, sc.step_size)
        peak = np.abs(X).max(axis=0)
        limits = np.array([model.envelope[s] for s in model.state_names])
        assert np.all(peak <= limits * (1 + 1e-9)), (name, peak, limits)
        assert np.max(peak / limits) > 0.9, name  # scaled up to the envelope, not timid


def test_analyse_gives_checks_and_the_isolability_matrix(tmp_path, capsys):
    assert main(["analyse", "--manoeuvre", "hard", "--degree", "0.05", "--out",
                 str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "singular values" in out and "isolability at Z = 0.05" in out
    assert "CRB std(Z)" in out
    assert list(tmp_path.glob("isolability_*.png")) and list(tmp_path.glob("isolability_*.json"))
    assert main(["analyse", "--json", "--manoeuvre", "schroeder", "--out", str(tmp_path)]) == 0
    data = json.loads(capsys.readouterr().out)
    snr = np.array(data["isolability"]["snr"])
    assert snr.shape == (5,) and np.all(snr > 0)


def test_recalibrating_the_fighter_reproduces_its_packaged_thresholds(tmp_path, capsys):
    """The fighter's bank lists the surfaces in another order than its inputs (the paper's
    filters: tails and rudder, then ailerons), so a calibration that mixed the two
    numberings would give one surface another's thresholds.  Recalibrated on the same seeds
    it must reproduce the packaged detector's T0 and k, surface by surface."""
    from fdf_fmu.detector import load_detector
    from fdf_fmu.model import models_dir
    packaged = load_detector()
    assert list(packaged.bank.surfaces) != packaged.model.input_names
    out = tmp_path / "recal.detector.json"
    assert main(["calibrate", "--model", str(models_dir() / "fighter_h0.5km_ma0.6.json"),
                 "--thresholds-only", "--output", str(out)]) == 0
    again = json.loads(out.read_text())["settings"]
    for key in ("noise_threshold", "input_gain", "fixed_threshold"):
        assert np.allclose(again[key], getattr(packaged.settings, key), rtol=1e-9, atol=0), key
    # --thresholds-only keeps the diagnosis's settings and their record as they were
    for key in ("model_error_level", "degree_model_error_level", "diagnosis_threshold",
                "consistency_budget"):
        assert again[key] == getattr(packaged.settings, key), key
    assert again["calibration"]["diagnosis"] == packaged.settings.calibration["diagnosis"]


def test_a_changed_paper_scenario_is_not_labelled_paper(tmp_path, capsys):
    """Changing any field of the default (paper) scenario gives a 'custom' flight in the
    report, the summary file and the figure's title; the paper's own stays 'paper'."""
    assert main(["simulate", "--fault", "rudder", "--degree", "0.3", "--manoeuvre",
                 "rudder_doublet", "--duration", "2", "--at", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "scenario custom:" in out and "scenario paper" not in out
    (summary_file,) = tmp_path.glob("rudder_Z0.3_rudder_doublet_a*_summary.json")
    summary = json.loads(summary_file.read_text())
    assert summary["scenario"]["name"] == "custom" and summary["summary"]["scenario"] == "custom"
    from fdf_fmu.cli import _scenario_from_args, build_parser
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.model import load_model
    # an option that repeats the paper's own value changes nothing
    same = build_parser().parse_args(["simulate", "--fault", "left_horizontal_tail"])
    assert _scenario_from_args(same, load_model()) == paper_scenario()


def test_analyse_takes_the_sensor_noise_per_output(tmp_path, capsys):
    """``--noise-std`` sets the noise the isolability matrix refers to: the distances are
    in noise standard deviations, so twice the noise halves every SNR; a list of the wrong
    length is refused, naming the outputs."""
    from fdf_fmu.calibration import default_noise_std
    from fdf_fmu.model import load_model
    base = ["analyse", "--json", "--manoeuvre", "schroeder", "--duration", "4",
            "--out", str(tmp_path)]
    assert main(base) == 0
    snr = np.array(json.loads(capsys.readouterr().out)["isolability"]["snr"])
    doubled = ",".join(repr(2 * s) for s in default_noise_std(load_model()))
    assert main(base + ["--noise-std", doubled]) == 0
    snr2 = np.array(json.loads(capsys.readouterr().out)["isolability"]["snr"])
    assert np.allclose(snr2, snr / 2, rtol=1e-9)
    assert main(base + ["--noise-std", "0.001,0.001"]) == 2
    err = capsys.readouterr().err
    assert "--noise-std has 2 value(s)" in err and "5 outputs" in err


def test_a_fault_on_a_surface_that_never_moves_is_explained(tmp_path, capsys):
    """Damage scales the surface's command (B_i u_i), so a flight that never moves the
    damaged surface cannot show it: the report says so instead of a bare 'not detected'."""
    args = ["simulate", "--scenario", "custom", "--fault", "rudder", "--degree", "0.5",
            "--manoeuvre", "pitch_doublet", "--duration", "4", "--at", "1", "--out",
            str(tmp_path)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "detected: False" in out
    assert "note: rudder never moved by 0.25 deg or more after the onset" in out
    (summary_file,) = tmp_path.glob("*_summary.json")
    assert json.loads(summary_file.read_text())["summary"]["excitation_time"] is None
    # a flight that moves it carries no such note
    assert main(args[:8] + ["rudder_doublet"] + args[9:] + ["--force"]) == 0
    assert "never moved" not in capsys.readouterr().out



def test_build_with_a_bank_of_other_surfaces_recalibrates_every_per_surface_setting(tmp_path):
    # the packaged F-16 detector's per-surface settings (thresholds, noise powers, degree
    # weights) are for its two surfaces; a bank of one (without spectra: the design's
    # defaults) starts them afresh, is calibrated and ships in all three FMUs
    import fmpy
    from fdf_fmu.detector import load_detector
    det = load_detector("f16_lateral_502fts")
    assert len(det.settings.degree_model_error_weights) == 2
    s = det.settings.for_surfaces(1)
    assert (s.noise_threshold, s.input_gain, s.fixed_threshold) == ((1.0,), (0.0,), (1.0,))
    assert s.noise_power_direction == s.noise_power_filter == s.degree_model_error_weights == ()
    assert (s.output_noise_std, s.diagnosis_threshold) == (det.settings.output_noise_std,
                                                          det.settings.diagnosis_threshold)
    bank = tmp_path / "aileron.json"
    bank.write_text(json.dumps({"name": "aileron_only",
                                "filters": [{"name": "aileron", "faults": ["aileron"]}]}))
    out = tmp_path / "out"
    assert main(["build", "--model", "f16_lateral_502fts", "--bank", str(bank),
                 "--out", str(out)]) == 0
    for fmu in ("FaultDetectionFilter.fmu", "F16LateralPlant.fmu",
                "FaultDetectionFilterNative.fmu"):
        md = fmpy.read_model_description(str(out / fmu))
    # the contract numbers the surfaces as the model's inputs; the native build monitors one
    assert {"fault_degree[1]", "fault_degree[2]"} <= {v.name for v in md.modelVariables}
    with zipfile.ZipFile(out / "FaultDetectionFilterNative.fmu") as zf:
        assert "#define FDF_Q 1\n" in zf.read("sources/filter_config.h").decode()


def test_simulate_flies_a_double_fault(tmp_path, capsys):
    """--fault2/--degree2/--at2 add a second damaged surface: the diagnosis names both,
    each degree near its truth, and the files carry both in their name."""
    argv = ["simulate", "--fault", "left_aileron", "--degree", "0.3", "--at", "3",
            "--fault2", "rudder", "--degree2", "0.25", "--at2", "4", "--duration", "10",
            "--out", str(tmp_path), "--json"]
    assert main(argv) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["diagnosis"] == 2
    assert s["degrees"]["left_aileron"] == pytest.approx(0.3, abs=0.02)
    assert s["degrees"]["rudder"] == pytest.approx(0.25, abs=0.02)
    assert [p.name for p in tmp_path.glob("*_summary.json")] == [
        "left_aileron_Z0.3_rudder_Z0.25_hard_a0.5_seed1_summary.json"]


def test_a_matched_and_an_uncertain_flight_are_named_apart():
    """The noise and the model uncertainty name a flight where they are not the defaults:
    the same flight with and without uncertainty collided (refused, or overwritten)."""
    from fdf_fmu.flight import Scenario
    from fdf_fmu.results import flight_stem
    base = Scenario(fault_surface="rudder", fault_degree=0.3, manoeuvre="hard", seed=2)
    names = {flight_stem(base), flight_stem(Scenario(**{**base.__dict__, "uncertainty": 0.005})),
             flight_stem(Scenario(**{**base.__dict__, "noise": 2.0}))}
    assert names == {"rudder_Z0.3_hard_a1_seed2", "rudder_Z0.3_hard_a1_seed2_u0.005",
                     "rudder_Z0.3_hard_a1_seed2_n2"}


def test_cosim_keeps_the_fmus_a_build_would_reproduce(tmp_path, capsys):
    """``cosim --fmu-dir D`` builds what D lacks and keeps what a build would reproduce
    (the file untouched); another step needs another filter FMU, not another plant."""
    fmu_dir = tmp_path / "d"
    base = ["cosim", "--fault", "rudder", "--degree", "0.3", "--manoeuvre", "rudder_doublet",
            "--duration", "2", "--at", "1", "--fmu-dir", str(fmu_dir), "--force"]
    assert main(base + ["--out", str(tmp_path / "a")]) == 0
    first = capsys.readouterr().out
    filt, plant = fmu_dir / "FaultDetectionFilter.fmu", fmu_dir / "FighterPlant.fmu"
    assert f"building {filt}" in first and f"building {plant}" in first
    stamps = {p: p.stat().st_mtime_ns for p in (filt, plant)}
    assert main(base + ["--out", str(tmp_path / "b")]) == 0
    again = capsys.readouterr().out
    assert f"using {filt} (up to date)" in again and f"using {plant} (up to date)" in again
    assert {p: p.stat().st_mtime_ns for p in (filt, plant)} == stamps
    assert main(base + ["--out", str(tmp_path / "c"), "--step", "0.02"]) == 0
    other = capsys.readouterr().out
    assert f"building {filt}" in other and f"using {plant} (up to date)" in other


def test_cosim_keeps_a_native_build_for_more_steps(tmp_path, capsys):
    """``cosim --filter native`` keeps a native FMU that ships its step among others
    (``build --step 0.01,0.02``: a user's build, never downgraded to one step), builds
    no pythonfmu filter it does not use, and extends one that lacks the step."""
    fmu_dir = tmp_path / "d"
    assert main(["build", "--step", "0.01,0.02", "--out", str(fmu_dir)]) == 0
    native = fmu_dir / "FaultDetectionFilterNative.fmu"
    stamp = native.stat().st_mtime_ns
    capsys.readouterr()
    base = ["cosim", "--filter", "native", "--fault", "rudder", "--degree", "0.3",
            "--manoeuvre", "rudder_doublet", "--duration", "2", "--at", "1",
            "--fmu-dir", str(fmu_dir), "--force"]
    assert main(base + ["--out", str(tmp_path / "a"), "--step", "0.02"]) == 0
    out = capsys.readouterr().out
    assert f"using {native} (up to date)" in out and native.stat().st_mtime_ns == stamp
    assert "FaultDetectionFilter.fmu" not in out
    assert main(base + ["--out", str(tmp_path / "b"), "--step", "0.005"]) == 0
    assert f"building {native} (its steps 0.01, 0.02 s and 0.005 s)" in capsys.readouterr().out
    from fdf_fmu.fmu.native import native_fmu_steps
    assert native_fmu_steps(native) == (0.01, 0.02, 0.005)  # extended, never cut to one


def test_the_paper_scenario_on_another_aircraft_says_what_to_give(capsys):
    """The paper scenario damages the fighter's left tail: on a model without it the
    error says so and names what to give (it said only that the model had no such
    input)."""
    from fdf_fmu.cli import EXIT_USER_ERROR
    assert main(["simulate", "--model", "f16_lateral_502fts"]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert "paper scenario damages the fighter's 'left_horizontal_tail'" in err
    assert "--scenario custom --fault SURFACE" in err and "aileron" in err


def test_a_bound_the_data_do_not_give_is_none_in_the_text_and_the_json(tmp_path, capsys):
    """The right aileron losing 10 % in the fighter's doublet (over at 3.41 s) is isolated
    at about 6 s: from there the data hold nothing of Z beyond the unknown state, so there
    is no bound from the isolation: null in the JSON (it was 3.8e12, std_over_bound
    4e-15), 'none (why)' in the text with no 'reported std 0.0 ×'; the paper's eq. 20
    (3.7e10 here) in four significant digits, not sixteen."""
    import re
    args = ["simulate", "--scenario", "custom", "--fault", "right_aileron", "--degree", "0.1",
            "--manoeuvre", "doublet", "--duration", "8", "--at", "0.5", "--out", str(tmp_path)]
    assert main(args + ["--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["isolation_time"] is not None and s["isolation_time"] > 3.41
    assert 0 < s["fault_degree_bound"] < 1 and s["fault_degree_bound_why_none"] is None
    assert s["fault_degree_bound_from_isolation"] is None
    assert s["fault_degree_std_over_bound"] is None
    assert "not excited" in s["fault_degree_bound_from_isolation_why_none"]
    assert main(args + ["--force"]) == 0
    text = capsys.readouterr().out
    (line,) = [ln for ln in text.splitlines() if "Cramér-Rao" in ln]
    assert "none (not excited" in line and "from the isolation" in line
    assert "×" not in line and "reported std" not in text
    eq20 = re.findall(r"paper eq\. 20: ([^\s;]+)", text)
    assert len(eq20) == 2 and all(len(v) <= 10 for v in eq20), eq20


def test_calibrate_checks_its_options_before_any_work(tmp_path, capsys, monkeypatch):
    """A bad --tail-flights (or another bad value) is refused before the bank search
    or any detector is made (it was refused once the search had printed)."""
    import fdf_fmu.autobank
    import fdf_fmu.detector

    def no_work(*args, **kwargs):
        raise AssertionError("work began before the options were checked")

    for module, name in ((fdf_fmu.autobank, "choose_bank"), (fdf_fmu.detector, "new_detector"),
                         (fdf_fmu.detector, "load_detector")):
        monkeypatch.setattr(module, name, no_work)
    monkeypatch.setenv("FDF_FMU_HOME", str(tmp_path / "home"))
    for options, message in ((["--tail-flights", "20"], "--tail-flights: the false-alarm tail"),
                             (["--false-alarm-probability", "0.5"], "--false-alarm-probability"),
                             (["--seeds", "0"], "--seeds must be at least 1"),
                             (["--diagnosis-window", "soon"], "--diagnosis-window must be"),
                             (["--thresholds-only", "--tail-flights", "25"],
                              "--thresholds-only keeps")):
        assert main(["calibrate", "--model", "f16_lateral_502fts", "--auto-bank", *options,
                     "--output", str(tmp_path / "d.json")]) == 2, options
        out = capsys.readouterr()
        assert message in out.err and out.out == "", (options, out)


@pytest.mark.parametrize("command", [["design"], ["calibrate", "--seeds", "1"]])
def test_design_and_calibrate_refuse_a_mode_no_step_can_follow_up_front(command, tmp_path,
                                                                       capsys):
    """An exponent slip in A (1e12) is refused before any design or flight, naming the
    entry, as ``analyse`` refuses it (before, design printed numpy overflow warnings and
    "SVD did not converge")."""
    import warnings
    from fdf_fmu.model import load_model
    from pathlib import Path
    d = json.loads(Path(load_model("fighter_h0.5km_ma0.6").source).read_text())
    d["A"][3][2] = 1e12
    path = tmp_path / "slip.json"
    path.write_text(json.dumps(d))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(command + ["--model", str(path), "--output", str(tmp_path / "d.json")]
                    if command[0] == "calibrate" else command + ["--model", str(path)]) == 2
    err = capsys.readouterr().err
    assert "A[3][2] = 1e+12" in err and "No aircraft mode is that fast" in err, err
