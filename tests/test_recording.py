"""A recorded flight (u and y in a CSV) through the kernel: the same answer as the
simulated flight it records, bad samples skipped as the FMUs skip them, bad files refused
naming what is wrong (fdf_fmu.masters.recording, ``fdf-fmu diagnose``)."""

import csv
import json

import numpy as np
import pytest

from fdf_fmu.cli import EXIT_NUMERICAL_FAILURE, EXIT_OK, EXIT_USER_ERROR, main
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
    assert s["measurement_skew"] is None and s["warnings"] == [] and s["windows_evaluated"]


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
    # the step in a few digits (it was 0.009999999999999787 s), the times too
    (lambda text: "\n".join(ln if k == 0 else repr(1000.0 + float(ln.split(",")[0])) + ","
                            + ln.split(",", 1)[1] for k, ln in enumerate(text.splitlines())
                            if not 20 <= k < 30),
     "one row per communication step of 0.01 s): data rows 19 and 20 are at 1000.18 and "
     "1000.29 s"),
    # a clock that jitters by a few % of the step: said so, and how to fix it
    (lambda text: "\n".join(ln if k in (0, 1, 50) else
                            repr(float(ln.split(",")[0]) + 3e-4 * (-1) ** k) + ","
                            + ln.split(",", 1)[1] for k, ln in enumerate(text.splitlines())),
     "its spacing jitters by up to 6% of the mean step 0.01 s (0.0094 to 0.0106 s): "
     "resample the recording onto a uniform grid"),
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


def test_a_recording_with_no_usable_sample_names_the_file_and_why(detector, paper,
                                                                    tmp_path, capsys):
    """A column refused at every sample (here the roll rate in millidegrees, or all its
    cells empty) leaves no sample to diagnose on: the error names the recording, how many
    samples were refused and the first one's reason (it said only 'no sample of the
    recording could be used')."""
    _, t, U, Y = paper
    p = 1 + detector.model.n_inputs + detector.model.output_names.index("p")
    for name, cell, why in (("huge.csv", "1e10", "y[4] (p) is 10000000000.0, outside"),
                            ("empty.csv", "", "y[4] (p) is nan")):
        path = _write(tmp_path / name, detector.model, t[:50], U[:50], Y[:50],
                      lambda k, row: row[:p] + [cell] + row[p + 1:])
        with pytest.raises(RecordingError) as exc:
            diagnose_recording(load_recording(path, detector.model), detector)
        text = str(exc.value)
        assert name in text and "all 50 samples were refused" in text, text
        assert "first at t = 0 s" in text and why in text, text
        assert main(["diagnose", str(path), "--out", str(tmp_path / name)]) == EXIT_USER_ERROR
        assert name in capsys.readouterr().err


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


def test_an_empty_cell_is_a_missing_sample_like_nan(detector, paper, tmp_path, capsys):
    """An empty cell, a missing value as pandas and spreadsheets write it, is a sample
    not used exactly as a literal nan (it stopped diagnose with "'' is not a number"),
    counted against --max-not-used; the help says so."""
    sc, t, U, Y = paper
    cells = {300: 1 + len(U[0]) + 4, 700: 1}  # y[5] at 3 s, u[1] at 7 s

    def edit(text):
        return lambda k, row: [text if (k in cells and j == cells[k]) else v
                               for j, v in enumerate(row)]

    empty = _write(tmp_path / "empty.csv", detector.model, t, U, Y, edit(""))
    nan = _write(tmp_path / "nan.csv", detector.model, t, U, Y, edit("nan"))
    a = diagnose_recording(load_recording(empty, detector.model), detector)
    b = diagnose_recording(load_recording(nan, detector.model), detector)
    assert a.summary["samples_not_used"] == b.summary["samples_not_used"] == 2
    assert a.summary["first_not_used"] == b.summary["first_not_used"]
    for k, v in b.signals.items():
        assert np.array_equal(np.asarray(a.signals[k]), np.asarray(v), equal_nan=True), k
    # counted against --max-not-used as nan is
    assert main(["diagnose", str(empty), "--out", str(tmp_path / "o"),
                 "--max-not-used", "0.001"]) == EXIT_NUMERICAL_FAILURE
    assert "2 of 1500 samples" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["diagnose", "--help"])
    assert "an empty cell" in " ".join(capsys.readouterr().out.split())


def test_measurements_one_step_late_are_warned_of(detector, paper, tmp_path, capsys):
    """y one step behind u (an undeclared latency of a sample): the FMUs' alignment
    monitor says so, and diagnose now says it too, in the summary and as a warning
    (before: a plain diagnosis, no word of it)."""
    _, t, U, Y = paper
    late = np.vstack([Y[:1], Y[:-1]])
    path = _write(tmp_path / "late.csv", detector.model, t, U, late)
    s = diagnose_recording(load_recording(path, detector.model), detector).summary
    assert s["measurement_skew"]["skew"] == -1
    assert 0 < s["measurement_skew"]["first_time"] < 1.0
    assert len(s["warnings"]) == 1 and "one step late" in s["warnings"][0]
    assert main(["diagnose", str(path), "--out", str(tmp_path / "o")]) == EXIT_OK
    out = capsys.readouterr()
    assert "fdf-fmu diagnose: warning: model mismatch: the measurements arrive one step " \
           "late" in out.err
    assert "warning: model mismatch" in out.out  # in the printed summary too
    written = json.loads(next((tmp_path / "o").glob("*_summary.json")).read_text())
    assert written["summary"]["measurement_skew"]["skew"] == -1


@pytest.mark.parametrize("rows", [3, 15])
def test_a_recording_too_short_for_any_window_is_no_verdict(detector, paper, tmp_path,
                                                             capsys, rows):
    """Three rows (or fewer than diagnosis_min_window's samples) evaluate no diagnosis
    window: 'nominal' there means nothing, so it is no verdict (exit 3), naming the
    recording's length and what is needed (it was nominal, exit 0)."""
    _, t, U, Y = paper
    path = _write(tmp_path / "short.csv", detector.model, t[:rows], U[:rows], Y[:rows])
    s = diagnose_recording(load_recording(path, detector.model), detector).summary
    assert s["windows_evaluated"] is False
    assert main(["diagnose", str(path), "--out", str(tmp_path / "o")]) == \
        EXIT_NUMERICAL_FAILURE
    out = capsys.readouterr()
    need = round(detector.settings.diagnosis_min_window / 0.01)
    assert f"{rows} samples" in out.err and "no verdict" in out.err
    assert "diagnosis_min_window" in out.err and f"{need} samples" in out.err
    assert "no verdict" in out.out
    assert main(["diagnose", str(path), "--out", str(tmp_path / "j"), "--json"]) == \
        EXIT_NUMERICAL_FAILURE
    j = json.loads(capsys.readouterr().out)
    assert j["verdict"] is False and "diagnosis_min_window" in j["no_verdict_reason"]


def test_a_long_recording_mostly_refused_says_so_not_that_it_is_too_short(detector, paper,
                                                                         tmp_path, capsys):
    """A recording whose outputs are in the wrong units from its 16th sample on: the
    samples refused are why no diagnosis window was evaluated, and the no-verdict reason
    says so (it said the recording was too short and to record a longer flight)."""
    _, t, U, Y = paper
    n = 400
    Y = np.array(Y[:n], float)
    Y[15:] *= 1e3  # far outside every output's plausible range
    path = _write(tmp_path / "units.csv", detector.model, t[:n], U[:n], Y)
    assert main(["diagnose", str(path), "--out", str(tmp_path / "j"), "--json"]) == \
        EXIT_NUMERICAL_FAILURE
    j = json.loads(capsys.readouterr().out)
    assert j["verdict"] is False and j["windows_evaluated"] is False
    assert f"{n - 15} of {n} samples" in j["no_verdict_reason"]
    assert "units" in j["no_verdict_reason"] and "longer" not in j["no_verdict_reason"]
    assert main(["diagnose", str(path), "--out", str(tmp_path / "o")]) == EXIT_NUMERICAL_FAILURE
    assert "(no verdict: too many samples not used)" in capsys.readouterr().out


def test_a_short_recording_with_a_refused_sample_names_both_causes(detector, paper, tmp_path,
                                                                   capsys):
    """15 samples (20 needed for a window) with one refused: the refused share is above
    --max-not-used, but a longer flight is needed anyway, and the reason says both."""
    _, t, U, Y = paper
    Y = np.array(Y[:15], float)
    Y[10] *= 1e3
    path = _write(tmp_path / "short_glitch.csv", detector.model, t[:15], U[:15], Y)
    assert main(["diagnose", str(path), "--out", str(tmp_path / "j"), "--json"]) == \
        EXIT_NUMERICAL_FAILURE
    j = json.loads(capsys.readouterr().out)
    assert "1 of 15 samples" in j["no_verdict_reason"]
    assert "record a longer flight" in j["no_verdict_reason"]


def test_an_output_in_the_wrong_unit_is_named(detector, tmp_path, capsys):
    """The roll rate recorded 57.3 times too small (rad against deg), on a model drawn
    with 0.5 % uncertainty: diagnose warns that 'p' is 57.3 times smaller than the
    model's response to the recorded inputs and names the deg/rad factor; no other
    output is named."""
    from fdf_fmu.flight.scenario import Scenario
    sc = Scenario(manoeuvre="hard", duration=10.0, noise=1.0, uncertainty=0.005, seed=4)
    t, U, _, Y, _ = flight_data([sc], detector)
    Y = Y[0].copy()
    Y[:, detector.model.output_names.index("p")] /= np.rad2deg(1.0)
    path = _write(tmp_path / "p_rad.csv", detector.model, t, U[0], Y)
    main(["diagnose", str(path), "--out", str(tmp_path / "o"), "--json"])
    j = json.loads(capsys.readouterr().out)
    assert [f["output"] for f in j["output_scale"]] == ["p"]
    f = j["output_scale"][0]
    assert f["scale"] == pytest.approx(1 / np.rad2deg(1.0), rel=0.1) and f["fit"] > 0.9
    assert any("'p' is 57" in w and "times smaller" in w and "deg against rad" in w
               for w in j["warnings"]), j["warnings"]


def test_damage_and_model_error_are_not_taken_for_a_unit(detector):
    """A double fault of half of the rudder and the right aileron on a model drawn with
    2 % uncertainty (four times the declared), and the paper's flight: no output's scale
    is flagged (damage shrinks a response by a fraction, never by a factor of 5).  A
    model with a growing mode is not checked at all."""
    from fdf_fmu.flight.scenario import Scenario
    from fdf_fmu.masters.signal_scale import output_scale_findings
    flights = [Scenario(manoeuvre=m, duration=10.0, noise=1.0, uncertainty=0.02, seed=s,
                        fault_surface="rudder", fault_degree=0.5, fault_onset=2.0,
                        extra_faults=(("right_aileron", 0.5, 2.0),))
               for s, m in ((1, "hard"), (2, "gentle"), (3, "multisine"))]
    h = flights[0].step_size
    for batch in (flights, [paper_scenario()]):
        t, U, _, Y, _ = flight_data(batch, detector)
        used = np.ones(U.shape[1], bool)
        for b in range(len(batch)):
            assert output_scale_findings(detector.model, U[b], Y[b], used, h) == []
    m = detector.model
    # a reversed yaw-rate sensor is named as a sign, not a unit
    Yr = Y[0].copy()
    Yr[:, m.output_names.index("r")] *= -1.0
    (f,) = output_scale_findings(m, U[0], Yr, used, h)
    assert f["output"] == "r" and f["scale"] < 0 and "the negative of" in f["message"]
    assert "sign" in f["message"]
    growing = m.with_matrices(A=m.A + 1.5 * np.eye(m.n_states))  # every mode grows
    Y = Y[0] / 57.3
    assert output_scale_findings(m, U[0], Y, used, h) != []
    assert output_scale_findings(growing, U[0], Y, used, h) == []


def test_a_recording_of_another_aircraft_without_model_says_which_model_was_used(
        paper, tmp_path, capsys):
    """Without --model the packaged fighter is used: a recording of another aircraft
    then lacks the fighter's columns; the error says the default model was used and to
    give --model (it only listed the fighter's columns)."""
    from fdf_fmu.model import DEFAULT_MODEL, load_model
    other = load_model("f16_lateral_502fts")
    t = paper[1][:50]
    path = _write(tmp_path / "f16.csv", other, t, np.zeros((50, other.n_inputs)),
                  np.zeros((50, other.n_outputs)))
    assert main(["diagnose", str(path), "--out", str(tmp_path / "o")]) == EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert "lacks column(s)" in err and f"no --model was given: the packaged model " \
        f"{DEFAULT_MODEL!r} was used" in err and "give --model" in err
    # with the model given, the columns match (and no such note)
    main(["diagnose", str(path), "--model", "f16_lateral_502fts", "--out", str(tmp_path / "o")])
    assert "no --model" not in capsys.readouterr().err


def test_the_results_csv_has_each_degrees_std_and_status(detector, paper, tmp_path):
    """The diagnosis CSV carries fault_degree_std[k] and fault_degree_status[k] beside
    fault_degree[k] (the FMU's outputs): when a degree is valid shows there."""
    _, t, U, Y = paper
    path = _write(tmp_path / "flight.csv", detector.model, t, U, Y)
    assert main(["diagnose", str(path), "--out", str(tmp_path / "o")]) == EXIT_OK
    with open(tmp_path / "o" / "flight_diagnosis.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    res = diagnose_recording(load_recording(path, detector.model), detector)
    for j, name in enumerate(detector.model.input_names):
        std = np.array([float(r[f"fault_degree_std[{name}]"]) for r in rows])
        status = np.array([float(r[f"fault_degree_status[{name}]"]) for r in rows])
        assert np.array_equal(std, np.asarray(res.signals["fault_degree_std"])[:, j],
                              equal_nan=True)
        assert np.array_equal(status, np.asarray(res.signals["fault_degree_status"])[:, j])
    assert float(rows[-1]["fault_degree_status[left_horizontal_tail]"]) == 2
