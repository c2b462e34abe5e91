"""A new detector's diagnosis window, chosen from the information of the model's flights.

The bound in one window is checked against :func:`fault_degree_bound`, the same
Cramér-Rao bound one window at a time (the two share the information kernel, so this
checks the windows' slicing, starts and search; the kernel has its own tests against
scipy and simulation in test_information.py); the choice against the physics it rests
on: nested windows hold more information, a slow airframe needs a
longer window than a fast one, and the packaged detectors' 2 s window (chosen by hand and
validated by the campaigns) is what the rule gives their fast airframes.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fdf_fmu.calibration import calibrate
from fdf_fmu.cli import main
from fdf_fmu.detector import load_detector
from fdf_fmu.diagnosis_window import (NEARLY_ALL, WINDOW_LADDER, WINDOWS_PER_LIFE,
                                      choose_diagnosis_window, format_window_choice)
from fdf_fmu.errors import ScenarioError
from fdf_fmu.flight.information import best_window_information, fault_degree_bound
from fdf_fmu.manoeuvres import manoeuvre_commands

MODELS = Path(__file__).resolve().parent.parent / "models"
H = 0.01


@pytest.fixture(scope="module")
def transport():
    """A slow transport (lateral modes 0.02-1.06 rad/s; an independent trial's model) with
    the packaged detectors' 2 s window."""
    return load_detector(MODELS / "transport_lat4.json",
                         path=MODELS / "transport_lat4_2s.detector.json")


def _choice(det, **kw):
    return choose_diagnosis_window(det.model, det.bank.surfaces, det.settings.output_noise_std,
                                   **kw)


def test_the_best_window_bound_is_the_bound_of_that_window(transport):
    """Each surface's information in its best window equals the bound of that window
    computed alone, and no other window start has more."""
    m, std = transport.model, np.asarray(transport.settings.output_noise_std)
    t = np.arange(1500) * H
    U, _ = manoeuvre_commands(m, "doublet", t)
    w = best_window_information(m, U, H, transport.bank.surfaces, std, 4.0, stride=0.5,
                                model_uncertainty=0.005)
    info, start = w.information, w.start
    for name, F, t0 in zip(transport.bank.surfaces, info, start):
        kw = dict(nuisances=("initial_state", "sensor_bias"), model_uncertainty=0.005)
        b = fault_degree_bound(m, U, H, {name: 0.0}, std, t_start=t0, t_end=t0 + 4.0, **kw)
        assert b.std[0] == pytest.approx(1 / np.sqrt(F), rel=1e-9)
        for other in (0.0, 3.0, 7.5, 11.0):
            o = fault_degree_bound(m, U, H, {name: 0.0}, std, t_start=other,
                                   t_end=other + 4.0, **kw)
            assert o.std[0] >= b.std[0] * (1 - 1e-9)


def test_longer_windows_hold_more_information(transport):
    """A window contains every shorter one that starts with it, so the best window's
    information cannot fall as the window grows (the prior on the model is the same)."""
    c = _choice(transport)
    assert np.all(np.diff(c.degree_snr, axis=0) >= -1e-9 * c.degree_snr[1:])


def test_a_slow_airframe_gets_a_longer_window(transport):
    """The transport's ailerons show a fault far less in 2 s than the fighter's surfaces
    do, so it gets a longer window; the fighter keeps its packaged 2 s."""
    fighter = load_detector()
    fast, slow = _choice(fighter), _choice(transport)
    assert fast.reached and fast.window == WINDOW_LADDER[0] == fighter.settings.diagnosis_window
    assert slow.window > fast.window
    assert slow.spacing == pytest.approx(slow.window / WINDOWS_PER_LIFE)
    # the rule: the first rung where every surface's best SNR reaches the requirement,
    # else the first that holds NEARLY_ALL of the longest's for the weakest surface
    best = slow.best_snr()
    rung = slow.ladder.index(slow.window)
    weakest = best.min(axis=1)
    assert not slow.reached and (weakest < slow.snr).all()  # the inner aileron is weak
    assert weakest[rung] >= NEARLY_ALL * weakest[-1] > weakest[rung - 1]
    # the table against the bound computed for the shortest rung alone
    j = int(np.argmin(best[0]))
    mv = slow.manoeuvres[int(np.argmax(slow.degree_snr[0, j]))]
    U, _ = manoeuvre_commands(transport.model, mv, np.arange(2000) * H)
    info = best_window_information(transport.model, U, H, [slow.surfaces[j]],
                                   transport.settings.output_noise_std, 2.0,
                                   model_uncertainty=0.005).information
    assert best[0, j] == pytest.approx(slow.degree * np.sqrt(info[0]), rel=1e-9)


def test_the_snr_scales_with_the_noise_and_more_noise_never_shortens_the_window():
    """Without model uncertainty the bound is the noise's alone: twice the sensor noise
    halves every window's SNR exactly, and the window chosen can only grow."""
    f16 = load_detector("f16_lateral_502fts")
    std = np.asarray(f16.settings.output_noise_std)
    args = (f16.model, f16.bank.surfaces)
    one = choose_diagnosis_window(*args, std, uncertainty=0.0)
    two = choose_diagnosis_window(*args, 2 * std, uncertainty=0.0)
    assert np.allclose(two.degree_snr, one.degree_snr / 2, rtol=1e-9)
    many = choose_diagnosis_window(*args, 12 * std, uncertainty=0.0)
    assert one.window <= two.window <= many.window and many.window > one.window


def test_where_no_window_is_enough_the_shortfall_is_said(transport):
    """With 100x the sensor noise no rung reaches the requirement: the window is the
    shortest that holds NEARLY_ALL of the longest's SNR for the weakest surface, and the
    text names the surfaces that fall short."""
    noisy = choose_diagnosis_window(transport.model, transport.bank.surfaces,
                                    100 * np.asarray(transport.settings.output_noise_std))
    assert not noisy.reached
    weakest = noisy.best_snr().min(axis=1)
    rung = noisy.ladder.index(noisy.window)
    assert weakest[rung] >= NEARLY_ALL * weakest[-1]
    assert rung == 0 or weakest[rung - 1] < NEARLY_ALL * weakest[-1]
    text = format_window_choice(noisy.to_dict())
    assert "warning:" in text and all(s in text for s in transport.bank.surfaces)


@pytest.mark.parametrize("kw, message", [
    (dict(degree=0.0), "degree must be a positive number, got 0.0"),
    (dict(snr=float("nan")), "snr must be a positive number, got nan"),
    (dict(duration=1.5), "a ladder of windows"),
])
def test_bad_requirements_are_refused_by_name(transport, kw, message):
    with pytest.raises(ScenarioError, match=message):
        _choice(transport, **kw)


def test_calibrate_refuses_a_window_it_would_not_use(transport):
    """A window with diagnosis=False (which keeps the diagnosis) and a window that is no
    time are refused before any flight."""
    with pytest.raises(ScenarioError, match="give one or the other"):
        calibrate(transport, diagnosis=False, diagnosis_window=4.0)
    with pytest.raises(ScenarioError, match="got -3"):
        calibrate(transport, diagnosis_window=-3)
    with pytest.raises(ScenarioError, match="does not fit in the calibration flights"):
        calibrate(transport, diagnosis_window=19.996, duration=20.0)  # 2001 samples of 2000
    with pytest.raises(ScenarioError, match="shorter than diagnosis_min_window"):
        calibrate(transport, diagnosis_window=0.001)


def test_calibrating_a_new_slow_model_chooses_and_records_its_window(tmp_path, capsys):
    """``fdf-fmu calibrate`` of a model with no detector chooses the window, prints the
    table and records it; ``--diagnosis-window SECONDS`` sets it; a bad value is named."""
    model = tmp_path / "transport_lat4.json"
    shutil.copy(MODELS / "transport_lat4.json", model)
    quick = ["--seeds", "1", "--duration", "10", "--tail-flights", "25"]
    assert main(["calibrate", "--model", str(model), *quick]) == 0
    out = capsys.readouterr().out
    s = json.loads(model.with_name("transport_lat4.detector.json").read_text())["settings"]
    record = s["calibration"]["diagnosis_window"]
    assert s["diagnosis_window"] == record["window"] > WINDOW_LADDER[0]
    assert s["diagnosis_window_spacing"] == pytest.approx(record["window"] / WINDOWS_PER_LIFE)
    assert f"diagnosis window {record['window']:g} s" in out and "inner_aileron" in out
    given = tmp_path / "given.detector.json"
    assert main(["calibrate", "--model", str(model), "--diagnosis-window", "3", *quick,
                 "--output", str(given)]) == 0
    s = json.loads(given.read_text())["settings"]
    assert (s["diagnosis_window"], s["diagnosis_window_spacing"]) == (3.0, 0.15)
    assert s["calibration"]["diagnosis_window"]["method"] == "given"
    capsys.readouterr()
    assert main(["calibrate", "--model", str(model), "--diagnosis-window", "long", *quick,
                 "--output", str(tmp_path / "bad.json")]) == 2
    assert "--diagnosis-window must be 'auto' or a positive number of seconds, got 'long'" in \
        capsys.readouterr().err


def test_analyse_reports_the_bound_in_one_diagnosis_window(tmp_path, capsys):
    """``analyse`` gives, beside the whole flight's bound, the bound in the best window
    the diagnosis decides on, with calibrate's model-uncertainty prior; it is the window's
    own bound, and weaker than the flight's (matched model)."""
    model = MODELS / "transport_lat4.json"
    assert main(["analyse", "--model", str(model), "--manoeuvre", "3211", "--duration", "10",
                 "--window", "2", "--json", "--out", str(tmp_path)]) == 0
    data = json.loads(capsys.readouterr().out)
    wb = data["diagnosis_window"]
    det = load_detector(model)
    U, _ = manoeuvre_commands(det.model, "3211", np.arange(1000) * H)
    for k, (name, r) in enumerate(wb["surfaces"].items()):
        b = fault_degree_bound(det.model, U, H, {name: 0.0}, det.settings.output_noise_std,
                               t_start=r["start"], t_end=r["start"] + 2.0,
                               nuisances=("initial_state", "sensor_bias"),
                               model_uncertainty=0.005)  # calibrate's prior, the default
        assert r["crb_std"] == pytest.approx(b.std[0], rel=1e-9)
        assert r["crb_std"] > data["isolability"]["crb_std"][k]
    for bad in ("nan", "0", "-1", "0.001", "inf"):  # a window must hold a step at least
        assert main(["analyse", "--model", str(model), "--window", bad, "--out",
                     str(tmp_path)]) == 2
        assert "--window must be a number of seconds of at least one step" in \
            capsys.readouterr().err
    for option, bad, message in (("--duration", "nan", "--duration must be a number of "
                                  "seconds of at least one step (--step 0.01), got nan"),
                                 ("--duration", "0.001", "got 0.001"),
                                 ("--duration", "-1", "got -1.0"),
                                 ("--step", "0", "--step must be a positive finite number "
                                  "of seconds, got 0.0")):
        assert main(["analyse", "--model", str(model), option, bad, "--out",
                     str(tmp_path)]) == 2
        assert message in capsys.readouterr().err, (option, bad)


def test_recalibrating_keeps_the_window_and_how_it_was_set(transport, tmp_path, capsys):
    """A detector recalibrated with its own window keeps the record of how the window was
    set; the CLI refuses a window beside --thresholds-only by the options' names."""
    old = transport.settings.calibration["diagnosis_window"]
    again = calibrate(transport, seeds=[1000], duration=10.0, tail_flights=25)
    assert again.settings.diagnosis_window == transport.settings.diagnosis_window
    assert again.settings.calibration["diagnosis_window"] == old
    out = tmp_path / "x.json"
    assert main(["calibrate", "--model", str(MODELS / "transport_lat4.json"), "--detector",
                 str(MODELS / "transport_lat4_2s.detector.json"), "--thresholds-only",
                 "--diagnosis-window", "4", "--output", str(out)]) == 2
    assert ("--diagnosis-window changes the diagnosis, which --thresholds-only keeps"
            in capsys.readouterr().err) and not out.exists()


def test_the_pair_information_is_the_bound_with_both_degrees_unknown(transport):
    """``separated[i, j]``: the largest over the windows of the information on Z_i with
    Z_j unknown too, so at least the two-fault bound's in any one window, at most the
    single's; the transport's split surfaces, moved alike by the doublet, keep almost
    none of it, and the choice names exactly those pairs."""
    m, std = transport.model, np.asarray(transport.settings.output_noise_std)
    U, _ = manoeuvre_commands(m, "doublet", np.arange(1500) * H)
    names = transport.bank.surfaces
    w = best_window_information(m, U, H, names, std, 4.0, stride=0.5)
    kw = dict(nuisances=("initial_state", "sensor_bias"))
    for a, i in enumerate(names):
        for b, j in enumerate(names):
            if a == b:
                continue
            assert w.separated[a, b] <= w.information[a] * (1 + 1e-9)
            for t0 in (0.0, 2.5, 6.0):
                both = fault_degree_bound(m, U, H, {i: 0.0, j: 0.0}, std, t_start=t0,
                                          t_end=t0 + 4.0, **kw)
                assert w.separated[a, b] >= (1 - 1e-9) / both.std[0] ** 2
    alike = {frozenset((names[i], names[j])) for i, j in _choice(transport).alike_pairs()}
    assert alike == {frozenset(("inner_aileron", "outer_aileron")),
                     frozenset(("upper_rudder", "lower_rudder"))}
