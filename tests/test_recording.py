"""A recorded flight (u and y in a CSV) through the kernel: the same answer as the
simulated flight it records, bad samples skipped as the FMUs skip them, bad files refused
naming what is wrong (fdf_fmu.masters.recording, ``fdf-fmu diagnose``)."""

import csv
import json

import numpy as np
import pytest

from fdf_fmu.cli import EXIT_OK, EXIT_USER_ERROR, main
from fdf_fmu.detector import load_detector
from fdf_fmu.flight import flight_data, paper_scenario
from fdf_fmu.masters.inprocess import run_scenario
from fdf_fmu.masters.recording import RecordingError, diagnose_recording, load_recording


@pytest.fixture(scope="module")
def detector():
    return load_detector()


def _write(path, model, t, U, Y, edit=None):
    """A recording CSV (times and values written exactly); ``edit(k, row)`` may change
    row ``k`` (the cells as text, time first)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time", *model.input_names, *model.output_names])
        for k in range(len(t)):
            row = [repr(float(v)) for v in (t[k], *U[k], *Y[k])]
            w.writerow(edit(k, row) if edit else row)
    return path


@pytest.fixture(scope="module")
def paper(detector):
    sc = paper_scenario()
    t, U, _, Y, _ = flight_data([sc], detector)
    return sc, t, U[0], Y[0]


def test_a_recorded_flight_gives_the_simulated_flights_answer(detector, paper, tmp_path):
    """The paper flight written to a CSV and read back: every signal as the in-process
    run of the same flight (one kernel, batch 1 there too), decisions identical."""
    sc, t, U, Y = paper
    rec = load_recording(_write(tmp_path / "paper.csv", detector.model, t, U, Y),
                         detector.model)
    assert rec.step_size == pytest.approx(0.01, rel=1e-12)
    got, ref = diagnose_recording(rec, detector), run_scenario(sc, detector)
    for k, r in ref.signals.items():
        r, g = np.asarray(r, float), np.asarray(got.signals[k], float)
        assert np.array_equal(np.isnan(r), np.isnan(g)), k
        scale = max(float(np.nanmax(np.abs(r))), 1e-300)
        assert float(np.nanmax(np.abs(r - g))) <= 1e-12 * scale, k
    s = got.summary
    assert s["diagnosis"] == 1 and s["damaged"] == ["left_horizontal_tail"]
    assert s["degrees"] == ref.summary["degrees"] and s["samples_not_used"] == 0
    assert s["first_fault_named_time"] == pytest.approx(ref.summary["detection_time"])
    assert set(s["detectable_degrees"]) == set(detector.model.input_names)


def test_bad_samples_are_skipped_counted_and_named(detector, paper, tmp_path):
    """A NaN measurement and an out-of-range command are not used (the filter predicts
    over them, as the FMUs do), every output holds its value there, the summary counts
    them and names the first; the fault is still named."""
    sc, t, U, Y = paper
    bad = {300: ("y", 4, "nan"), 700: ("u", 0, "4.0")}  # u[1] outside [-pi, pi]

    def edit(k, row):
        if k in bad:
            kind, j, text = bad[k]
            row[1 + j + (len(U[k]) if kind == "y" else 0)] = text
        return row

    path = _write(tmp_path / "bad.csv", detector.model, t, U, Y, edit)
    res = diagnose_recording(load_recording(path, detector.model), detector)
    s = res.summary
    assert s["samples_not_used"] == 2
    assert s["first_not_used"]["time"] == pytest.approx(3.0)
    assert "y[5]" in s["first_not_used"]["reason"] and "finite" in s["first_not_used"]["reason"]
    for k in bad:
        for name in ("residual_measure", "threshold", "diagnosis", "detectable_degree"):
            a = np.asarray(res.signals[name])
            assert np.array_equal(a[k], a[k - 1], equal_nan=True), (name, k)
    assert s["diagnosis"] == 1 and s["damaged"] == ["left_horizontal_tail"]
    assert abs(s["degrees"]["left_horizontal_tail"] - 0.2) <= 2 * s["degree_stds"][
        "left_horizontal_tail"]


@pytest.mark.parametrize("edit, message", [
    (lambda text: text.replace("rudder,", "rudr,", 1), "lacks column(s) ['rudder']"),
    (lambda text: text.replace(",", ";"), "holding ';': the file must be comma-separated"),
    (lambda text: "\n".join(ln if k != 6 else "0.055," + ln.split(",", 1)[1]
                            for k, ln in enumerate(text.splitlines())),
     "equally spaced"),
    (lambda text: "\n".join(text.splitlines()[:2]), "at least two rows"),
    # a gap of ten rows: the rows around it named, not the first two
    (lambda text: "\n".join(ln for k, ln in enumerate(text.splitlines()) if not 20 <= k < 30),
     "data rows 19 and 20 are at 0.18 and 0.29 s"),
    # a time column in milliseconds: 10 "s" per row cannot resolve the aircraft
    (lambda text: "\n".join(ln if k == 0 else
                            str(round(float(ln.split(",")[0]) * 1000.0, 6)) + "," + ln.split(",", 1)[1]
                            for k, ln in enumerate(text.splitlines())),
     "is the time column in seconds?"),
    (lambda text: "\n".join(ln if k != 3 else ln.replace(ln.split(",")[2], "abc", 1)
                            for k, ln in enumerate(text.splitlines())),
     "data row 3, column 'left_horizontal_tail': 'abc' is not a number"),
])
def test_a_bad_recording_is_refused_naming_what_is_wrong(detector, paper, tmp_path, edit,
                                                         message):
    _, t, U, Y = paper
    path = _write(tmp_path / "r.csv", detector.model, t[:50], U[:50], Y[:50])
    path.write_text(edit(path.read_text()) + "\n")
    with pytest.raises(RecordingError) as exc:
        load_recording(path, detector.model)
    assert message in str(exc.value) and "r.csv" in str(exc.value), str(exc.value)


def test_a_sample_that_cannot_be_skipped_is_an_error_naming_its_time(tmp_path):
    """With a declared measurement delay the delay line cannot skip a sample: the
    recording is refused there, with the time and both reasons, never diagnosed on."""
    det = load_detector("fighter_h0.5km_ma0.6_fbw")
    assert any(det.model.measurement_delays)
    n, m = 300, det.model
    t = np.arange(n) * 0.01
    path = _write(tmp_path / "gap.csv", m, t, np.zeros((n, m.n_inputs)),
                  np.zeros((n, m.n_outputs)),
                  lambda k, row: row if k != 120 else row[:-1] + ["nan"])
    with pytest.raises(RecordingError, match=r"t = 1.2 s is refused .*cannot be skipped"):
        diagnose_recording(load_recording(path, m), det)


def test_diagnose_command_writes_the_results_and_says_what_it_found(detector, paper,
                                                                  tmp_path, capsys):
    _, t, U, Y = paper
    path = _write(tmp_path / "flight.csv", detector.model, t, U, Y)
    out = tmp_path / "out"
    assert main(["diagnose", str(path), "--out", str(out)]) == EXIT_OK
    text = capsys.readouterr().out
    assert "diagnosis at the end: single fault, damaged left_horizontal_tail" in text
    assert "detectable degree" in text and "0 not used" in text
    summary = json.loads((out / "flight_diagnosis_summary.json").read_text())
    assert summary["recording"] == str(path) and summary["summary"]["diagnosis"] == 1
    assert (out / "flight_diagnosis.npz").is_file() and (out / "flight_diagnosis.csv").is_file()
    assert main(["diagnose", str(path), "--out", str(out)]) == EXIT_USER_ERROR  # no --force
    assert "exists" in capsys.readouterr().err
    assert main(["diagnose", str(tmp_path / "absent.csv"), "--out", str(out)]) == \
        EXIT_USER_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "absent.csv" in err[0]


def test_a_recording_mostly_refused_is_no_verdict(detector, paper, tmp_path, capsys):
    """A roll rate recorded in degrees per second is outside its plausible range for
    much of a manoeuvre: what is left says nominal, so the command exits 3 (no verdict)
    naming the share, unless --max-not-used allows it."""
    from fdf_fmu.cli import EXIT_NUMERICAL_FAILURE
    _, t, U, Y = paper
    Y = Y.copy()
    p = detector.model.output_names.index("p")
    Y[:, p] = np.rad2deg(Y[:, p])
    path = _write(tmp_path / "deg.csv", detector.model, t, U, Y)
    res = diagnose_recording(load_recording(path, detector.model), detector)
    share = res.summary["samples_not_used"] / res.summary["samples"]
    assert share > 0.01, share
    assert main(["diagnose", str(path), "--out", str(tmp_path / "a")]) == EXIT_NUMERICAL_FAILURE
    out = capsys.readouterr()
    assert "no verdict" in out.err and f"{share:.1%}" in out.err and "--max-not-used" in out.err
    assert "diagnosis at the end (no verdict" in out.out
    written = json.loads(next((tmp_path / "a").glob("*_summary.json")).read_text())["summary"]
    assert written["verdict"] is False and written["samples_not_used_share"] == share
    assert main(["diagnose", str(path), "--out", str(tmp_path / "j"), "--json"]) == \
        EXIT_NUMERICAL_FAILURE  # the JSON output too
    assert json.loads(capsys.readouterr().out)["verdict"] is False
    assert main(["diagnose", str(path), "--out", str(tmp_path / "b"),
                 "--max-not-used", f"{min(1.0, share + 0.01):g}"]) == EXIT_OK
    with pytest.raises(SystemExit) as exc:  # argparse's own exit for a bad option
        main(["diagnose", str(path), "--max-not-used", "2"])
    assert exc.value.code == EXIT_USER_ERROR
    assert "must be in [0, 1], got '2'" in capsys.readouterr().err


def test_a_simulated_flights_csv_is_a_recording_diagnose_reads_back(tmp_path, capsys):
    """simulate's CSV names the commands and measurements as the model does: fed back to
    diagnose it is the same flight, with the same diagnosis (before, its u1.../y1...
    columns were refused)."""
    out = tmp_path / "sim"
    assert main(["simulate", "--out", str(out), "--duration", "8"]) == EXIT_OK
    csv = next(out.glob("*.csv"))
    sim = json.loads(next(out.glob("*_summary.json")).read_text())["summary"]
    capsys.readouterr()
    assert main(["diagnose", str(csv), "--out", str(tmp_path / "diag")]) == EXIT_OK
    text = capsys.readouterr().out
    assert "diagnosis at the end: single fault, damaged left_horizontal_tail" in text
    again = json.loads(next((tmp_path / "diag").glob("*_summary.json")).read_text())["summary"]
    assert again["diagnosis"] == sim["diagnosis"] == 1
    assert again["degrees"]["left_horizontal_tail"] == pytest.approx(
        sim["degrees"]["left_horizontal_tail"], abs=1e-9)
