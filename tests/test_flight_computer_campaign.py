"""The fly-by-wire fighter and its flight-computer campaign: the packaged files load,
the model's actuators and latency are what the file says, the detector is the packaged
fighter's bank calibrated for it with turbulence declared, and the campaign flies what
its header says on seeds clear of the calibration's and of the other campaigns'."""

import json
from pathlib import Path

import numpy as np
import pytest

from fdf_fmu.calibration import CALIBRATION_SEEDS
from fdf_fmu.campaign.config import load_campaign
from fdf_fmu.campaign.engine import campaign_detector
from fdf_fmu.detector import load_detector
from fdf_fmu.model import load_model

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "models" / "fighter_h0.5km_ma0.6_fbw.json"
DETECTOR = ROOT / "models" / "fighter_h0.5km_ma0.6_fbw.detector.json"
CAMPAIGN = ROOT / "models" / "campaigns" / "flight_computer.toml"
TURBULENCE = 0.0349066  # rad/s: 2 deg/s


def test_fbw_model_is_the_fighter_behind_the_declared_actuators_and_latency():
    m = load_model(MODEL)
    air = load_model()  # the packaged fighter
    assert m.name == "fighter_h0.5km_ma0.6_fbw" and m.inputs_are == "commands"
    ac = m.aircraft_model()
    assert np.array_equal(ac.A, air.A) and np.array_equal(ac.B, air.B)
    assert np.array_equal(ac.C, air.C) and np.array_equal(ac.D, air.D)
    taus = {i.name: a.given["time_constant"] for i, a in zip(m.inputs, m.actuators)}
    assert taus == {"right_horizontal_tail": 0.05, "left_horizontal_tail": 0.05,
                    "right_aileron": 0.03, "left_aileron": 0.03, "rudder": 0.04}
    assert all(0.02 <= t <= 0.06 for t in taus.values())
    # one first-order actuator state per surface, its pole at -1/tau
    assert m.n_states == air.n_states + 5
    poles = np.sort(np.linalg.eigvals(m.A[5:, 5:]).real)
    assert np.allclose(poles, np.sort([-1 / t for t in taus.values()]), rtol=1e-12)
    assert dict(zip(m.output_names, m.measurement_delays)) == {
        "alpha": 0.03, "q": 0.01, "beta": 0.03, "p": 0.01, "r": 0.01}
    assert max(m.measurement_delays) <= 0.04
    assert m.measurement_delay_steps(0.01) == (3, 1, 3, 1, 1)
    assert m.sensor_bias_bound == air.sensor_bias_bound  # the defaults
    assert "ASSUMED" in json.loads(MODEL.read_text())["provenance"]["actuators"]


def test_fbw_detector_is_the_paper_bank_calibrated_with_turbulence_declared():
    det = load_detector(MODEL, path=DETECTOR)
    fighter = load_detector()
    assert det.model.name == "fighter_h0.5km_ma0.6_fbw"
    assert det.bank.to_dict() == fighter.bank.to_dict()
    s = det.settings
    assert s.turbulence_rms == pytest.approx(TURBULENCE)
    assert s.calibration["seeds"] == list(CALIBRATION_SEEDS)
    assert "diagnosis" in s.calibration and s.model_error_level > 0


def test_flight_computer_campaign_flies_what_its_header_says():
    c = load_campaign(CAMPAIGN)
    det = campaign_detector(c)
    assert Path(c.detector).resolve() == DETECTOR.resolve()
    assert det.model.name == "fighter_h0.5km_ma0.6_fbw"
    # the campaign declares the turbulence the detector was calibrated with: no override
    assert det.settings.turbulence_rms == pytest.approx(TURBULENCE)
    assert det.settings.to_dict() == load_detector(MODEL, path=DETECTOR).settings.to_dict()
    groups = {g.name: g.runs for g in c.groups}
    assert groups["fault-free"] >= 800 and {"single", "double"} <= set(groups)
    runs = c.scenarios()
    seeds = [sc.seed for _, _, sc in runs]
    assert len(set(seeds)) == len(seeds) and min(seeds) == 340000
    # clear of the calibration (1000-1007) and of default/realism/turbulence (100000+,
    # 300000+, 320000+, each far below 20000 flights)
    assert not set(seeds) & set(CALIBRATION_SEEDS)
    assert max(seeds) < 360000
    m = load_model(MODEL)
    delays, bound = m.measurement_delays, np.asarray(m.sensor_bias_bound)
    for _, group, sc in runs:
        assert sc.measurement_delay == delays and sc.actuator_scale == 1.0
        assert sc.actuator_lag == 0.0
        assert 0.0 <= sc.turbulence_rms <= TURBULENCE
        assert np.all(np.abs(sc.sensor_bias) <= bound)
        assert (sc.fault_surface is None) == (group == "fault-free")
        if group == "fault-free":
            assert 0.25 <= sc.amplitude <= 1.5
        if group == "double":
            assert len(sc.extra_faults) == 1
