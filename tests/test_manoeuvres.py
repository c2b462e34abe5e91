"""Manoeuvres generated from the model: envelope, signs from B, pulse widths, harmonics,
crest factor; checked with the project's independent plant simulation and an FFT."""

import numpy as np
import pytest

from fdf_fmu.errors import ManoeuvreError
from fdf_fmu.flight import simulate_plant
from fdf_fmu.manoeuvres import (MODEL_MANOEUVRES, crest_factor, default_envelope,
                                model_manoeuvre, schroeder_multisine)
from fdf_fmu.model import load_model

DEG = np.pi / 180
T = np.arange(2000) * 0.01


@pytest.fixture(scope="module")
def f16():
    return load_model("f16_lateral_502fts")


def _runs(u):
    """(value, length) of the runs of equal consecutive values of u."""
    edges = np.flatnonzero(np.diff(u) != 0) + 1
    return [(u[a], b - a) for a, b in zip(np.r_[0, edges], np.r_[edges, u.size])]


def test_default_envelope_by_name_and_unit(fighter, f16):
    env = default_envelope(fighter)
    assert env["alpha"] == pytest.approx(5 * DEG) and env["beta"] == pytest.approx(3 * DEG)
    for s in ("q", "p", "r"):
        assert env[s] == pytest.approx(30 * DEG)  # rad/s
    assert default_envelope(f16)["phi"] == pytest.approx(5 * DEG)  # other angle


GROUPS = {"fighter": [None, ["right_aileron", "left_aileron"],
                      ["right_horizontal_tail", "left_horizontal_tail"], "rudder"],
          "f16": [None, "aileron", "rudder"]}


@pytest.mark.parametrize("which", ["fighter", "f16"])
@pytest.mark.parametrize("kind", MODEL_MANOEUVRES)
def test_every_manoeuvre_stays_inside_the_envelope_and_touches_it(which, kind, fighter, f16):
    model = fighter if which == "fighter" else f16
    env = default_envelope(model)
    for g in GROUPS[which]:
        U, info = model_manoeuvre(model, kind, T, group=g)
        X, _ = simulate_plant(model, U, 0.01)  # independent exact ZOH plant
        peak = np.max(np.abs(X), axis=0)
        ratio = {s: peak[k] / env[s] for k, s in enumerate(model.state_names) if s in env}
        assert max(ratio.values()) == pytest.approx(1.0, rel=1e-9)  # the largest factor
        assert ratio[info.limiting] == pytest.approx(1.0, rel=1e-9)
        for k, s in enumerate(model.state_names):
            assert peak[k] == pytest.approx(info.peaks[s], rel=1e-9, abs=1e-15)
        moved = np.flatnonzero(np.any(U != 0, axis=0))
        assert [model.input_names[i] for i in moved] == sorted(
            info.surfaces, key=model.input_names.index)


def test_signs_come_from_B_and_aim_at_the_target(fighter, f16):
    # F-16 roll doublet: the aileron's B entry on p is negative, so the command starts
    # negative and roll rate is positive through the first pulse
    U, info = model_manoeuvre(f16, "doublet", T, group="aileron")
    assert info.target == "p" and info.signs["aileron"] == -1.0
    X, _ = simulate_plant(f16, U, 0.01)
    w = info.pulse_samples[0]
    first = slice(100 + 1, 100 + w + 1)
    assert np.all(X[first, 2] > 0) and np.max(X[:, 2]) > 0.1 * 30 * DEG
    # a user's convention is kept as given: the response flips
    U2, info2 = model_manoeuvre(f16, "doublet", T, group="aileron",
                                sign_conventions={"aileron": 1})
    assert info2.signs["aileron"] == 1.0 and np.allclose(U2, -U)
    # fighter ailerons: antisymmetric, each pushing roll rate positive
    U, info = model_manoeuvre(fighter, "doublet", T, group=["right_aileron", "left_aileron"])
    assert info.target == "p"
    i, j = fighter.input_index("right_aileron"), fighter.input_index("left_aileron")
    assert np.sign(fighter.B[3, i]) == info.signs["right_aileron"] == -info.signs["left_aileron"]
    assert np.sign(fighter.B[3, j]) == info.signs["left_aileron"]
    X, _ = simulate_plant(fighter, U, 0.01)
    assert X[100 + info.pulse_samples[0], 3] > 0
    # pitch group with an explicit target: symmetric tails, positive pitch rate
    U, info = model_manoeuvre(fighter, "doublet", T, group={
        "surfaces": ["right_horizontal_tail", "left_horizontal_tail"], "target": "q"})
    assert info.signs["right_horizontal_tail"] == info.signs["left_horizontal_tail"] == -1.0
    X, _ = simulate_plant(fighter, U, 0.01)
    assert X[100 + info.pulse_samples[0], 1] > 0


def test_3211_pulse_widths(fighter):
    U, info = model_manoeuvre(fighter, "3211", T, group="rudder", width=0.3, start=2.0)
    u = U[:, fighter.input_index("rudder")]
    runs = _runs(u)
    assert runs[0] == (0.0, 200)  # quiet until 2 s
    levels = [np.sign(v) for v, _ in runs[1:5]]
    assert [n for _, n in runs[1:5]] == [90, 60, 30, 30] == list(info.pulse_samples)
    assert levels in ([1, -1, 1, -1], [-1, 1, -1, 1])
    assert len({abs(v) for v, _ in runs[1:5]}) == 1 and runs[5][0] == 0.0


def test_multisine_harmonics_are_distinct_per_input(fighter):
    U, info = model_manoeuvre(fighter, "multisine", T)
    spectrum = np.abs(np.fft.rfft(U, axis=0))
    owned = {}
    for s in fighter.input_names:
        col = spectrum[:, fighter.input_index(s)]
        bins = set(np.flatnonzero(col > 1e-8 * col.max()))
        assert bins == set(info.harmonics[s])  # the whole period holds whole cycles
        owned[s] = bins
    all_bins = [b for v in owned.values() for b in v]
    assert len(all_bins) == len(set(all_bins))


def test_schroeder_phases_lower_the_crest_factor():
    t = np.arange(4000) * 0.005
    ks = np.arange(1, 13)
    zero = schroeder_multisine(t, ks, 20.0, phases="zero")
    schr = schroeder_multisine(t, ks, 20.0)
    # in phase: peak M at t = 0, rms sqrt(M / 2)
    assert crest_factor(zero) == pytest.approx(np.sqrt(2 * ks.size), rel=1e-6)
    assert crest_factor(schr) < 0.5 * crest_factor(zero)


def test_declared_envelope_and_errors(f16):
    U, info = model_manoeuvre(f16, "doublet", T, group="aileron",
                              envelope={"p": 0.1, "phi": 1.0})
    assert info.limiting == "p" and info.peaks["p"] == pytest.approx(0.1, rel=1e-9)
    assert info.envelope["phi"] == 1.0 and info.envelope["beta"] == pytest.approx(3 * DEG)
    with pytest.raises(ManoeuvreError, match="not a state"):
        model_manoeuvre(f16, "doublet", T, envelope={"theta": 0.1})
    with pytest.raises(ManoeuvreError, match="positive"):
        model_manoeuvre(f16, "doublet", T, envelope={"p": -1})
    with pytest.raises(ManoeuvreError, match="does not fit"):
        model_manoeuvre(f16, "3211", T[:150])
    with pytest.raises(ManoeuvreError, match="unknown model manoeuvre"):
        model_manoeuvre(f16, "sweep", T)
    with pytest.raises(ManoeuvreError, match="uniformly"):
        model_manoeuvre(f16, "doublet", T ** 1.1)


def test_a_recorded_flight_with_a_non_finite_command_names_the_value_and_its_time(tmp_path):
    from fdf_fmu.manoeuvres import load_manoeuvre_csv
    p = tmp_path / "flight.csv"
    rows = ["time,a,b"] + [f"{0.1 * k:.1f},0.0,{'inf' if k in (3, 7) else 0.01}"
                           for k in range(10)]
    p.write_text("\n".join(rows) + "\n")
    with pytest.raises(ManoeuvreError) as info:
        load_manoeuvre_csv(p, np.arange(0, 1, 0.01), ["a", "b"])
    msg = str(info.value)
    assert "column 'b'" in msg and "inf at time 0.3" in msg and "2 such row(s)" in msg


def test_a_recording_timed_in_milliseconds_is_refused_not_flown_as_a_line(tmp_path):
    """A user's CSV with its time in ms: a 15 s flight spans 2 of its 1500 rows and would
    fly the straight line between them (it named no fault, silently); refused with the
    spans.  The same rows in seconds, or a coarse CSV of few rows, are flown."""
    from fdf_fmu.manoeuvres import load_manoeuvre_csv
    t = np.arange(0, 15.0, 0.01)
    secs = np.arange(1500) * 0.01
    cmd = 0.01 * np.sin(2 * np.pi * 0.5 * secs)
    for scale, ok in ((1000.0, False), (1.0, True)):
        p = tmp_path / f"x{scale:g}.csv"
        p.write_text("time,a\n" + "".join(f"{scale * a:.17g},{b:.17g}\n"
                                           for a, b in zip(secs, cmd)))
        if ok:
            np.testing.assert_allclose(load_manoeuvre_csv(p, t[:-1], ["a"])[:, 0], cmd[:-1],
                                       atol=1e-15)
            continue
        with pytest.raises(ManoeuvreError, match=r"spans only 2 of the CSV's 1500 rows.*"
                                                 r"in seconds"):
            load_manoeuvre_csv(p, t[:-1], ["a"])
    coarse = tmp_path / "coarse.csv"  # two rows for a ramp: flown
    coarse.write_text("time,a\n0,0\n15,0.03\n")
    assert load_manoeuvre_csv(coarse, t, ["a"])[-1, 0] == pytest.approx(0.03 * t[-1] / 15)
    every_10s = tmp_path / "every_10s.csv"  # 2 of 7 rows, but only 4 times the flight
    every_10s.write_text("time,a\n" + "".join(f"{10 * k},{0.001 * k}\n" for k in range(7)))
    assert load_manoeuvre_csv(every_10s, t, ["a"])[-1, 0] == pytest.approx(0.0001 * t[-1])


@pytest.mark.parametrize("actuator", [{"time_constant": 0.03},
                                      {"natural_frequency": 30.0, "damping": 0.7}])
def test_a_commands_model_is_bounded_and_timed_by_its_airframe(f16, actuator):
    """Behind actuators, the envelope bounds the aircraft's states (an actuator's rate
    state is no flight state: its 30°/s default made a second-order actuator's
    manoeuvres about 100 times too small), and the pulses are timed by the airframe's
    modes (the actuator's 30 rad/s pole made a doublet 0.08 s long).  A fast actuator
    nearly passes the command through, so the manoeuvre is nearly the positions
    model's."""
    from fdf_fmu.model import model_from_dict
    cmd = model_from_dict({**f16.to_dict(), "inputs_are": "commands",
                           "actuators": {"default": actuator}})
    assert set(default_envelope(cmd)) == set(default_envelope(f16))
    for kind in ("doublet", "3211"):
        U0, i0 = model_manoeuvre(f16, kind, T, group="aileron")
        U1, i1 = model_manoeuvre(cmd, kind, T, group="aileron")
        assert i1.pulse_samples == i0.pulse_samples
        assert i1.limiting in f16.state_names or i1.limiting.startswith("input")
        assert 0.8 < i1.scale / i0.scale < 1.25, (i1.scale, i0.scale)
        X = simulate_plant(cmd, U1, 0.01)[0]  # the airframe's states first
        env = default_envelope(f16)
        for k, name in enumerate(f16.state_names):
            if name in env:
                assert np.abs(X[:, k]).max() <= env[name] * (1 + 1e-6), name
