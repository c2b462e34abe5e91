"""Command line: design report, simulate summary, paper main job, errors."""

import json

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
    assert main(["simulate", "--out", str(tmp_path), "--json", "--duration", "10"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["isolated_surface"] == "left_horizontal_tail" and s["detected"]
    assert (tmp_path / "paper.png").stat().st_size > 10_000
    assert (tmp_path / "paper.npz").is_file() and (tmp_path / "paper.csv").is_file()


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
                 "--spectra", "-2,-2.5;-3;-4", "--output", str(det)]) == 0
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
