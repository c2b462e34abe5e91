"""The delivered FMUs under the fmpy master: agreement with the in-process kernel,
the paper's verdicts, the model-exchange plant, error reporting."""

import zipfile

import numpy as np
import pytest

from fdf_fmu.flight import paper_scenario
from agreement import degree_difference
from fdf_fmu.masters.fmpy_master import FMU_SIGNALS, CosimError, build_fmus, run_cosim
from fdf_fmu.masters.inprocess import run_scenario


def _rel_diff(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    scale = max(np.nanmax(np.abs(b)), 1e-300)
    return float(np.nanmax(np.abs(np.where(np.isnan(b), 0, a - b))) / scale)


@pytest.mark.parametrize("scenario", [
    paper_scenario(),
    paper_scenario(uncertainty=0.005, seed=9, fault_onset=5.004, fault_surface="right_aileron",
                   duration=10.0),  # onset inside a step, perturbed plant
])
def test_fmu_cosim_equals_kernel(detector, fmus, scenario):
    fmu = run_cosim(scenario, detector, fmus=fmus)
    ref = run_scenario(scenario, detector)
    assert _rel_diff(fmu.y, ref.y) <= 1e-9
    for name in FMU_SIGNALS:
        if name in ("fault_degree", "fault_degree_std"):
            valid, estimating = degree_difference(fmu.signals[name], ref.signals[name],
                                                  ref.signals["fault_degree_status"],
                                                  ref.signals["fault_degree_std"])
            assert valid <= 1e-9 and estimating <= 1e-6, (name, valid, estimating)
        else:
            assert _rel_diff(fmu.signals[name], ref.signals[name]) <= 1e-9, name
    assert fmu.summary["isolated_surface"] == ref.summary["isolated_surface"] == scenario.fault_surface
    assert fmu.summary["detection_time"] == ref.summary["detection_time"]


def test_paper_scenario_through_fmus(detector, fmus):
    s = run_cosim(paper_scenario(), detector, fmus=fmus).summary
    assert s["detected"] and s["detection_delay"] <= 1.0 and not s["false_alarm"]
    assert s["isolated_surface"] == "left_horizontal_tail"
    assert abs(s["fault_degree_estimate_3s"] - 0.2) <= 0.02


def test_model_exchange_plant_agrees_to_solver_tolerance(detector, fmus):
    sc = paper_scenario(noise=0.0, duration=8.0)
    ref = run_scenario(sc, detector)
    # measured: 2e-5 at rtol 1e-8 and 2.4e-7 at 1e-10: CVode restarts at every step's
    # input switch (800 events here), so the global error is a few thousand times rtol
    me = run_cosim(sc, detector, fmus=fmus, plant_interface="ModelExchange", rtol=1e-10)
    err = _rel_diff(me.y, ref.y)
    assert err <= 1e-6, err
    assert me.summary["isolated_surface"] == "left_horizontal_tail"
    assert abs(me.summary["fault_degree_estimate"] - ref.summary["fault_degree_estimate"]) <= 1e-3


def test_model_exchange_plant_flies_a_measurement_delay_as_the_cosimulation_one(detector,
                                                                              fmus):
    """The plant FMU's delay in communication steps is a co-simulation parameter (its
    model-exchange instance refuses it): under model exchange the master delays the
    outputs itself, the same way (`cosim --plant me` failed with a traceback)."""
    delay = (0.02, 0.0, 0.03, 0.0, 0.01)
    bias = (0.001, 0.0, -0.002, 0.0, 0.0005)
    sc = paper_scenario(noise=0.0, duration=6.0, measurement_delay=delay, sensor_bias=bias)
    ref = run_scenario(sc, detector)
    me = run_cosim(sc, detector, fmus=fmus, plant_interface="ModelExchange", rtol=1e-10)
    assert _rel_diff(me.y, ref.y) <= 1e-6
    assert np.array_equal(me.y[:2, 0], [bias[0]] * 2)  # 2 steps late: the plant at rest


def test_rebuild_gives_identical_model_descriptions(detector, fmus, tmp_path):
    again = build_fmus(detector, 0.01, tmp_path)
    for a, b in ((fmus.plant, again.plant), (fmus.filter, again.filter)):
        with zipfile.ZipFile(a) as za, zipfile.ZipFile(b) as zb:
            assert za.read("modelDescription.xml") == zb.read("modelDescription.xml")


def test_plant_error_reaches_the_master_with_its_reason(fmus):
    # a degree outside [0, 1] cannot come from a validated scenario (plant_start_values
    # refuses it first); set it directly to check that the FMU itself refuses it and the
    # master's error quotes the FMU's own message
    from fdf_fmu.masters.fmpy_host import FmuInstance
    with FmuInstance(fmus.plant, "plant") as plant:
        with pytest.raises(CosimError, match=r"fmi2Error|status 3") as err:
            plant.initialize(0.0, {"fault_degree": 1.5}, {"fault_surface": 2})
        assert "1.5" in str(err.value)


def test_filter_refusal_reaches_the_master_with_its_reason(detector, fmus, monkeypatch):
    # commands of 1e300 rad (a scenario refuses them before any FMU, so they are put
    # into the master's loop directly): an FMU refuses the sample as outside u's declared
    # range, and run_cosim's error carries the FMU's reason (fmpy alone says "status 2")
    import fdf_fmu.masters.fmpy_master as master
    setup = master.scenario_setup

    def huge_commands(sc, det):
        t, U, noise, plant_model = setup(sc, det)
        return t, U * 1e300, noise, plant_model

    monkeypatch.setattr(master, "scenario_setup", huge_commands)
    sc = paper_scenario(duration=1.0, fault_surface=None, fault_degree=0.0)
    with pytest.raises(CosimError) as err:
        run_cosim(sc, detector, fmus=fmus)
    text = str(err.value)
    assert "FMU log" in text and ("u[" in text or "range" in text), text


def test_a_cosim_process_leaves_no_temporary_files(tmp_path):
    """run_cosim builds its FMUs in a temporary folder and extracts each instance into
    another: after the process, nothing of it is left in the temporary directory."""
    import os
    import subprocess
    import sys
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    code = ("from fdf_fmu.detector import load_detector\n"
            "from fdf_fmu.flight import paper_scenario\n"
            "from fdf_fmu.masters.fmpy_master import run_cosim\n"
            "r = run_cosim(paper_scenario(duration=1.0, fault_onset=0.5), load_detector())\n"
            "print(r.summary['false_alarm'])\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "TMPDIR": str(scratch)}, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "False"
    assert sorted(p.name for p in scratch.iterdir()) == []


@pytest.fixture(scope="module")
def fbw_fmus(tmp_path_factory):
    from fdf_fmu.detector import load_detector
    fbw = load_detector("fighter_h0.5km_ma0.6_fbw")
    return fbw, build_fmus(fbw, 0.01, tmp_path_factory.mktemp("fbw_fmus"))


def test_a_commands_model_with_declared_latency_through_the_fmus_equals_the_kernel(fbw_fmus):
    """The fly-by-wire detector (commands through actuators, declared latency) in the
    pythonfmu filter FMU: its u/y pairing check runs beside the bank on what the bank
    takes (the modelled positions, the aligned sample).  It ran on the augmented model
    with the raw commands, and the first doStep failed fatally (shape (5,5) into
    (10,10)); with a declared latency alone the raw pairing is the latency itself."""
    fbw, fmus = fbw_fmus
    sc = paper_scenario(duration=8.0, fault_surface="right_aileron", fault_degree=0.3,
                        measurement_delay=fbw.model.measurement_delays, manoeuvre="hard")
    fmu = run_cosim(sc, fbw, fmus=fmus)
    ref = run_scenario(sc, fbw)
    assert _rel_diff(fmu.y, ref.y) <= 1e-9
    for name in ("residual", "diagnosis", "isolated_surface", "fault_detected"):
        assert _rel_diff(fmu.signals[name], ref.signals[name]) <= 1e-9, name
    assert fmu.summary["isolated_surface"] == ref.summary["isolated_surface"] == "right_aileron"


def _filter_after_one_step(fmus):
    """The fly-by-wire filter FMU initialised and stepped once from zero inputs; its
    input references (u then y)."""
    from fdf_fmu.masters.fmpy_host import OK, FmuInstance
    inst = FmuInstance(fmus.filter, "filter")
    inst.initialize(0.0)
    vin = [inst.vr[f"u[{j}]"] for j in range(1, 6)] + [inst.vr[f"y[{j}]"] for j in range(1, 6)]
    inst.call("setReal", vin, [0.0] * 10)
    assert inst.status("doStep", 0.0, 0.01) == OK
    return inst, vin


def test_with_declared_latency_a_refused_sample_puts_the_filter_in_the_error_state(fbw_fmus):
    """The delay line cannot skip a sample: the pythonfmu FMU cannot return fmi2Error, so
    it discards the step and enters the error state (every later doStep is refused naming
    why), where the native FMU returns fmi2Error.  It used to discard and stay at the same
    communication point, refusing every later step as out of order."""
    from fdf_fmu.masters.fmpy_host import DISCARD
    inst, vin = _filter_after_one_step(fbw_fmus[1])
    try:
        inst.call("setReal", vin, [0.0] * 5 + [1e9] + [0.0] * 4)  # outside alpha's range
        assert inst.status("doStep", 0.01, 0.01) == DISCARD
        inst.call("setReal", vin, [0.0] * 10)
        assert inst.status("doStep", 0.02, 0.01) == DISCARD
        text = inst.log_text()
        assert "cannot be skipped" in text and "error state since" in text
        assert "must continue from" not in text
    finally:
        inst.close()


def test_with_declared_latency_a_bad_step_size_is_refused_and_can_be_retried(fbw_fmus):
    """A step other than the design one would change the delay line's delays (30 ms on
    alpha are 3 samples of 10 ms, 1.5 of 20 ms): the step is refused naming why, nothing
    changes, and the master may retry the same communication point with the design step
    (no error state: the sample was never the problem)."""
    from fdf_fmu.masters.fmpy_host import DISCARD, OK
    inst, vin = _filter_after_one_step(fbw_fmus[1])
    try:
        for h in (0.02, 0.005, 0.0):
            assert inst.status("doStep", 0.01, h) == DISCARD
        text = inst.log_text()
        assert "must be the design step h = 0.01" in text and "alpha 0.03 s" in text
        assert "positive finite" in text and "error state" not in text
        assert inst.status("doStep", 0.01, 0.01) == OK
    finally:
        inst.close()
