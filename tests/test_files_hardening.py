"""Issue 8, hardening of what users hand to fdf-fmu: model, detector, bank and campaign
files, the resume fingerprint, the calibrated step, numerical failures, bounded sizes,
one-line errors in the CLI and no stray files after an interrupted write.

Every test feeds a bad (or borderline) input and checks the observable behaviour: the
error class, the value and the key named in the message, the exit code, the files."""

from __future__ import annotations

import json
import shutil
import warnings
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

import fdf_fmu
from fdf_fmu.bank import bank_from_dict, load_bank
from fdf_fmu.cli import main
from fdf_fmu.detector import load_detector
from fdf_fmu.errors import (CampaignError, CampaignOutputError, DesignError, FdfError,
                            KernelInputError, ModelError,
                            ScenarioError)
from fdf_fmu.model import load_model, model_from_dict, models_dir

FIGHTER = "fighter_h0.5km_ma0.6"


def _model_dict():
    return json.loads((models_dir() / f"{FIGHTER}.json").read_text(encoding="utf-8"))


def _detector_dict():
    return json.loads((models_dir() / f"{FIGHTER}.detector.json").read_text(encoding="utf-8"))


def _write_json(path, data):
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def _assert_refused(load, path, error, needles):
    """Loading ``path`` raises ``error`` whose message names the file and every needle."""
    with pytest.raises(error) as exc:
        load(path)
    msg = str(exc.value)
    assert str(path) in msg
    for n in needles:
        assert n in msg, (n, msg)


# ---------------------------------------------------------------- 1. model files
@pytest.mark.parametrize("edit, needles", [
    (lambda d: d["A"][0].__setitem__(0, "1.5"), ["'A'", "[0][0]", "'1.5'", "not a number"]),
    (lambda d: d["B"][1].__setitem__(2, True), ["'B'", "[1][2]", "True", "not a number"]),
    (lambda d: d.__setitem__("C", [[1, 0, 0, 0, False]] + [[0] * 5] * 4), ["'C'", "[0][4]", "False"]),
    (lambda d: d.__setitem__("outpts", []), ["'outpts'", "did you mean 'outputs'"]),
    (lambda d: d.__setitem__("Provenance", {}), ["'Provenance'", "did you mean 'provenance'"]),
    (lambda d: d["states"][0].__setitem__("unti", "rad"), ["states[0]", "'unti'", "did you mean 'unit'"]),
    (lambda d: d["inputs"][2].__setitem__("maximum", 1.0), ["inputs[2]", "'maximum'", "'max'"]),
    (lambda d: d["states"][1].__setitem__("description", 3), ["states[1].description", "3"]),
    (lambda d: d.__setitem__("name", "../../etc/evil"), ["'name'", "'../../etc/evil'", "safe model name"]),
    (lambda d: d.__setitem__("name", "fighter; rm -rf"), ["'fighter; rm -rf'"]),
    (lambda d: d.__setitem__("name", ".hidden"), ["'.hidden'"]),
    (lambda d: d.__setitem__("name", 42), ["'name'", "42"]),
    (lambda d: d.__setitem__("outputs", 5), ["'outputs'", "5"]),
    (lambda d: d.__setitem__("description", ["a"]), ["'description'", "['a']"]),
    (lambda d: d.__setitem__("A", [1.0] * 5), ["'A'", "2-D"]),
    # the shape is read from the text before anything is allocated (this one is 72 TB)
    (lambda d: d.__setitem__("C", "identity(3000000)"), ["'C'", "(3000000, 3000000)", "expected"]),
    (lambda d: d.__setitem__("D", "zeros(5,4)"), ["'D'", "(5, 4)"]),
    (lambda d: d["B"][0].__setitem__(1, 1e200), ["'B'", "[0][1]", "1e+200", "MAX_MODEL_ENTRY"]),
    # a known unit spelled otherwise would get none of its defaults (range, bias, noise)
    (lambda d: d["states"][3].__setitem__("unit", "rad/sec"), ["states[3]", "'rad/sec'", "'rad/s'"]),
    (lambda d: d["inputs"][0].__setitem__("unit", "Degrees"), ["inputs[0]", "'Degrees'", "'deg'"]),
    (lambda d: d["states"][0].__setitem__("unit", "RAD"), ["'RAD'", "written 'rad'"]),
    # an angle word over a second word is a rate spelled otherwise too
    (lambda d: d["states"][1].__setitem__("unit", "degree/sec"), ["states[1] (q)",
                                                                  "'degree/sec'", "'deg/s'"]),
    (lambda d: d["states"][3].__setitem__("unit", "Radians per second"), ["'rad/s'"]),
    (lambda d: d["states"][4].__setitem__("unit", "°/sec"), ["'°/sec'", "written 'deg/s'"]),
])
def test_model_file_strictness_names_file_key_and_value(tmp_path, edit, needles):
    d = _model_dict()
    edit(d)
    _assert_refused(load_model, _write_json(tmp_path / "bad.json", d), ModelError, needles)


def test_a_key_named_twice_in_a_json_file_is_refused(tmp_path):
    """json keeps the last of two equal keys silently: a model pasted with a second A
    was designed on it.  Model, bank, detector and campaign files refuse it by name."""
    from fdf_fmu.campaign.config import load_campaign
    text = json.dumps(_model_dict())
    twice = text.replace('"A": ', '"A": [[1.0]], "A": ', 1)
    (tmp_path / "twice.json").write_text(twice, encoding="utf-8")
    _assert_refused(load_model, tmp_path / "twice.json", ModelError,
                    ["key 'A' appears twice"])
    (tmp_path / "bank.json").write_text('{"name": "b", "name": "c", "filters": []}',
                                        encoding="utf-8")
    _assert_refused(load_bank, tmp_path / "bank.json", DesignError, ["key 'name' appears twice"])
    det = json.dumps(_detector_dict()).replace('"settings": {', '"settings": {"min_purity": 0.5, ', 1)
    (tmp_path / "d.detector.json").write_text(det, encoding="utf-8")
    _assert_refused(lambda p: load_detector(FIGHTER, path=p), tmp_path / "d.detector.json",
                    ModelError, ["key 'min_purity' appears twice"])
    (tmp_path / "c.json").write_text('{"name": "c", "name": "d"}', encoding="utf-8")
    _assert_refused(load_campaign, tmp_path / "c.json", CampaignError,
                    ["key 'name' appears twice"])


def test_model_file_reserved_keys_and_descriptive_outputs_are_accepted(tmp_path):
    d = _model_dict()
    assert isinstance(d["outputs"], str)  # the packaged file describes its outputs in words
    d["sign_conventions"] = {"anything": [1, "two"]}  # the one key still reserved
    d["name"] = "my-fighter_v2.1"
    m = load_model(_write_json(tmp_path / "m.json", d))
    assert m.name == "my-fighter_v2.1"
    assert m.output_names == m.state_names
    assert m.to_dict() == load_model(_write_json(tmp_path / "m2.json", m.to_dict())).to_dict()


def test_model_envelope_is_read_and_checked(tmp_path):
    d = _model_dict()
    d["envelope"] = {"alpha": 0.05, "p": 0.4}
    m = load_model(_write_json(tmp_path / "m.json", d))
    assert m.envelope == {"alpha": 0.05, "p": 0.4}
    assert load_model(_write_json(tmp_path / "m2.json", m.to_dict())).envelope == m.envelope
    for bad, words in (({"alpah": 0.05}, ["alpah", "did you mean 'alpha'"]),
                       ({"alpha": -1.0}, ["alpha", "-1.0"]), ({"alpha": "5"}, ["'5'"]),
                       ([0.05], ["envelope", "[0.05]"])):
        d["envelope"] = bad
        with pytest.raises(ModelError) as info:
            load_model(_write_json(tmp_path / "bad.json", d))
        for w in words:
            assert w in str(info.value), (w, str(info.value))


def test_model_name_from_an_unsafe_file_stem_is_made_safe(tmp_path):
    d = _model_dict()
    del d["name"]
    m = load_model(_write_json(tmp_path / "my model (copy).json", d))
    assert m.name == "my_model__copy_"


def test_model_and_bank_names_from_a_stem_follow_one_rule(tmp_path):
    """A stem that starts with '-' (or '.') gets a '_' in front, for a model and a bank
    alike, so the derived name passes the same pattern a name field must."""
    d = _model_dict()
    del d["name"]
    assert load_model(_write_json(tmp_path / "-lateral v2.json", d)).name == "_-lateral_v2"
    bank = {"filters": [{"name": "f0", "faults": ["left_horizontal_tail"]}]}
    assert load_bank(_write_json(tmp_path / "-my bank.json", bank)).name == "_-my_bank"


def test_signal_range_from_the_file_must_be_a_number():
    d = _model_dict()
    d["states"][0]["min"] = "-1"
    with pytest.raises(ModelError, match=r"'min' must be a finite number, got '-1'"):
        model_from_dict(d)


# ---------------------------------------------------------------- 2. detector and bank files
@pytest.mark.parametrize("edit, cls, needles", [
    (lambda d: d.__setitem__("setings", d.pop("settings")), ModelError, ["'setings'", "did you mean 'settings'"]),
    (lambda d: d.__setitem__("bnk", {}), ModelError, ["'bnk'", "did you mean 'bank'"]),
    (lambda d: d.__setitem__("bank", ["tail_rudder"]), DesignError, ["'bank'", "object"]),
    (lambda d: d.__setitem__("settings", "calibrated"), ModelError, ["'settings'", "'calibrated'"]),
    (lambda d: d.__setitem__("settings", None), ModelError, ["'settings'", "None"]),
    (lambda d: d.__setitem__("model", 7), ModelError, ["'model'", "7"]),
    (lambda d: d["settings"].__setitem__("noise_threshold", ["a"] * 5), FdfError, ["settings"]),
    (lambda d: d["settings"].__setitem__("input_gain", 3.0), FdfError, ["settings"]),
])
def test_detector_file_strictness(tmp_path, edit, cls, needles):
    d = _detector_dict()
    edit(d)
    _assert_refused(lambda p: load_detector(path=p),
                    _write_json(tmp_path / "bad.detector.json", d), cls, needles)


def _bank():
    return json.loads(json.dumps(_detector_dict()["bank"]))


@pytest.mark.parametrize("edit, needles", [
    (lambda b: b.__setitem__("filter", b.pop("filters")), ["'filter'", "did you mean 'filters'"]),
    (lambda b: b["filters"][0].__setitem__("fualts", b["filters"][0].pop("faults")),
     ["filters[0]", "'fualts'", "did you mean 'faults'"]),
    (lambda b: b["filters"][1].__setitem__("spectrum", []), ["filters[1]", "'spectrum'", "'spectra'"]),
    (lambda b: b["filters"][0]["spectra"][1].__setitem__(0, "-3"), ["spectra[1]", "'-3'", "string"]),
    (lambda b: b["filters"][0]["spectra"][0].__setitem__(1, True), ["spectra[0]", "True"]),
    (lambda b: b["filters"][0]["spectra"][0].__setitem__(1, float("nan")), ["spectra[0]", "nan"]),
    (lambda b: b["filters"][0]["spectra"].__setitem__(2, -3.0), ["spectra", "eigenvalue lists"]),
    (lambda b: b["filters"][0].__setitem__("name", 3), ["filters[0].name", "3"]),
    (lambda b: b["filters"][0].__setitem__("faults", ["rudder", 5]), ["filters[0].faults", "5"]),
    (lambda b: b["filters"][0].__setitem__("faults", ["rudder", "left tail"]), ["'left tail'"]),
    (lambda b: b.__setitem__("name", "../x"), ["'name'", "'../x'"]),
    (lambda b: b["filters"][1].__setitem__("name", b["filters"][0].get("name", "filter1")),
     ["filters[1].name", "earlier filter"]),
])
def test_bank_file_strictness(tmp_path, edit, needles):
    b = _bank()
    edit(b)
    _assert_refused(load_bank, _write_json(tmp_path / "bad_bank.json", b), DesignError, needles)


def test_bank_file_complex_pairs_and_toml_are_still_read(tmp_path):
    p = tmp_path / "b.toml"
    p.write_text('name = "pairs"\n[[filters]]\nname = "ail"\nfaults = ["right_aileron", '
                 '"left_aileron"]\nspectra = [[-3.0, [-2.0, 1.0], [-2.0, -1.0]], [-3], [-3]]\n',
                 encoding="utf-8")
    bank = load_bank(p)
    assert bank.name == "pairs" and bank.filters[0].spectra[0][1] == complex(-2, 1)
    # the command line still spells complex eigenvalues as strings
    assert bank_from_dict(_bank()).surfaces[:2] == ["right_horizontal_tail", "left_horizontal_tail"]


# ---------------------------------------------------------------- campaigns on a small cluster
TINY = """
name = "tiny"
seed = 1
first_seed = 60000
chunk_size = 2
thresholds = ["adaptive"]
zero_false_alarm = false
{extra}
[defaults]
duration = 2.0
step_size = {h}
noise = {noise}
uncertainty = 0.0
fault_onset = 0.5
manoeuvre = "hard"
[[group]]
name = "fault-free"
runs = 2
fault_surface = "none"
[[group]]
name = "faults"
runs = 2
fault_surface = "left_horizontal_tail"
fault_degree = 0.3
"""


def _tiny(tmp_path, *, h=0.01, noise=1.0, extra="", name="tiny.toml"):
    p = tmp_path / name
    p.write_text(TINY.format(h=h, noise=noise, extra=extra), encoding="utf-8")
    return p


@pytest.fixture(scope="module")
def cluster():
    from dask.distributed import Client, LocalCluster
    c = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0",
                     silence_logs=40)
    client = Client(c)
    yield c, client
    client.close()
    c.close()


def _run(campaign_file, out, client):
    from fdf_fmu.campaign import load_campaign
    from fdf_fmu.campaign.engine import run_campaign
    return run_campaign(load_campaign(campaign_file), out, client=client, progress=False,
                        log=lambda *a: None)


# ---------------------------------------------------------------- 3. resume fingerprint
def test_resume_refuses_an_edited_detector_model_or_version(tmp_path, cluster, monkeypatch):
    from fdf_fmu.campaign.engine import load_runs
    _, client = cluster
    det_file = tmp_path / "det.json"
    shutil.copy(models_dir() / f"{FIGHTER}.detector.json", det_file)
    model_file = tmp_path / "plane.json"
    shutil.copy(models_dir() / f"{FIGHTER}.json", model_file)
    f = _tiny(tmp_path, extra=f'model = "{model_file.name}"\ndetector = "{det_file.name}"')
    out = tmp_path / "out"
    _run(f, out, client)
    rows = load_runs(out)
    assert len(rows) == 4 and set(rows["threshold_scale"]) == {1.0}
    # an unchanged resume is accepted and computes nothing
    info = _run(f, out, client)
    assert info["stages"]["calibrated"]["computed"] == 0

    d = json.loads(det_file.read_text(encoding="utf-8"))
    d["settings"]["threshold_scale"] = 0.3  # same path, other content
    det_file.write_text(json.dumps(d), encoding="utf-8")
    with pytest.raises(CampaignOutputError, match="detector file's content"):
        _run(f, out, client)
    shutil.copy(models_dir() / f"{FIGHTER}.detector.json", det_file)

    m = json.loads(model_file.read_text(encoding="utf-8"))
    m["description"] += " (edited)"
    model_file.write_text(json.dumps(m), encoding="utf-8")
    with pytest.raises(CampaignOutputError, match="model file's content") as exc:
        _run(f, out, client)
    assert "detector" not in str(exc.value).split("changed:")[1]  # only what changed is named
    shutil.copy(models_dir() / f"{FIGHTER}.json", model_file)

    monkeypatch.setattr(fdf_fmu, "__version__", "999.0")
    with pytest.raises(CampaignOutputError, match="fdf-fmu version"):
        _run(f, out, client)
    monkeypatch.undo()
    assert _run(f, out, client)["stages"]["calibrated"]["computed"] == 0
    assert len(load_runs(out)) == 4  # nothing mixed in


# ---------------------------------------------------------------- 4. calibrated step
def test_campaign_with_an_uncalibrated_step_is_refused(tmp_path):
    from fdf_fmu.campaign import load_campaign
    with pytest.raises(CampaignError) as exc:
        load_campaign(_tiny(tmp_path, h=0.02))
    msg = str(exc.value)
    assert "0.02" in msg and "0.01" in msg and "calibrat" in msg


def test_simulate_with_an_uncalibrated_step_warns(tmp_path, capsys):
    from fdf_fmu.cli import StepSizeWarning
    with pytest.warns(StepSizeWarning, match=r"0\.02 s .*calibrated for \(0\.01 s\)"):
        rc = main(["simulate", "--step", "0.02", "--duration", "1", "--at", "0.5",
                   "--out", str(tmp_path), "--json"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "warning" in err and "0.02" in err and "0.01" in err


def test_simulate_at_the_calibrated_step_does_not_warn(tmp_path, capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["simulate", "--duration", "1", "--at", "0.5", "--out", str(tmp_path),
                     "--json"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_build_and_cosim_with_an_uncalibrated_step_warn(tmp_path, capsys, monkeypatch):
    from fdf_fmu.cli import StepSizeWarning
    from fdf_fmu.masters import fmpy_master

    def no_build(*a, **k):  # the warning must come before any FMU is built
        raise OSError("stopped after the step check")
    monkeypatch.setattr(fmpy_master, "build_fmus", no_build)
    for argv in (["build", "--step", "0.05", "--out", str(tmp_path)],
                 ["cosim", "--step", "0.05", "--duration", "1", "--at", "0.5",
                  "--out", str(tmp_path), "--fmu-dir", str(tmp_path)]):
        with pytest.warns(StepSizeWarning, match="0.05"):
            assert main(argv) == 2
        assert "0.05" in capsys.readouterr().err


# ---------------------------------------------------------------- 5. numerical failure
def test_flight_summary_counts_non_finite_and_refused_steps():
    from fdf_fmu.flight import FlightSummary, Scenario
    scs = [Scenario(duration=0.03, fault_surface=None), Scenario(duration=0.03, fault_surface=None)]
    t = np.arange(3) * 0.01
    U = np.zeros((2, 3, 5))
    acc = FlightSummary(scs, ["a", "b"], U, t, ["a", "b", "c", "d", "e"])

    def out(measure, thr, rejected=None):
        o = SimpleNamespace(residual_measure=np.array(measure, float), threshold=np.array(thr, float),
                            alarm=np.zeros((2, 2), bool), isolated_surface=np.zeros(2, int),
                            isolation_time=np.full(2, np.nan), detection_time=np.full(2, np.nan),
                            fault_degree=np.full((2, 2), np.nan), fault_degree_std=np.full((2, 2), np.nan),
                            fault_degree_paper=np.full((2, 2), np.nan),
                            fault_degree_status=np.zeros((2, 2), int), diagnosis=np.zeros(2, int),
                            damaged=np.zeros((2, 2), bool), candidate=np.zeros((2, 2), bool))
        if rejected is not None:
            o.rejected = np.array(rejected)
        return o
    acc.update(0, out([[0.1, 0.1], [0.1, 0.1]], [[1, 1], [1, 1]]))                  # old kernel
    acc.update(1, out([[0.1, np.inf], [0.1, 0.1]], [[1, 1], [1, 1]], [False, True]))
    acc.update(2, out([[0.1, 0.1], [0.1, 0.1]], [[np.nan, 1], [1, 1]], [False, False]))
    a, b = acc.summary(0), acc.summary(1)
    assert a["numerical_failure"] and a["invalid_samples"] == 2
    assert b["numerical_failure"] and b["invalid_samples"] == 1


def test_commands_outside_their_ranges_are_the_manoeuvre_s_fault_exit_2(tmp_path, capsys):
    """Not a numerical failure: the commands leave their inputs' declared ranges, so the
    error names the input, the value, the time and the range."""
    rc = main(["simulate", "--amplitude", "1e300", "--duration", "2", "--at", "1",
               "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "input 'right_horizontal_tail'" in err and "outside its range" in err
    assert "amplitude 1e+300" in err


def test_simulate_numerical_failure_exits_3_with_one_line(tmp_path, capsys):
    # measurements no sensor gives: every sample is refused, so there is no verdict
    rc = main(["simulate", "--noise", "1e300", "--duration", "2", "--at", "1",
               "--out", str(tmp_path), "--json"])
    cap = capsys.readouterr()
    assert rc == 3
    s = json.loads(cap.out)
    assert s["numerical_failure"] is True and s["invalid_samples"] > 0
    assert s["first_invalid_time"] == 0.0
    lines = [ln for ln in cap.err.strip().splitlines() if not ln.startswith("detector ")]
    assert len(lines) == 1 and "numerical failure" in lines[0] and "1e+300" in lines[0]
    # the line names the first refused sample: when, which signal, its value and range
    assert "the first at t = 0 s" in lines[0] and "y[1] (alpha) is" in lines[0]
    assert "outside its plausible range" in lines[0]


def test_simulate_help_states_exit_code_3(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert "3 numerical failure" in " ".join(capsys.readouterr().out.split())


def test_campaign_numerical_failures_are_their_own_verdict(tmp_path, cluster, capsys):
    from fdf_fmu.campaign import load_campaign
    from fdf_fmu.campaign import metrics as M
    from fdf_fmu.campaign.cli import main as campaign_main
    from fdf_fmu.campaign.engine import load_runs
    c, client = cluster
    f = _tiny(tmp_path, noise=1e200)
    out = tmp_path / "out"
    _run(f, out, client)
    df = load_runs(out)
    assert len(df) == 4 and df["numerical_failure"].all() and (df["invalid_samples"] > 0).all()
    fa = M.false_alarm_table(df).iloc[0]
    assert fa["numerical_failures"] == 4 and fa["false_alarms"] == 0 and fa["fault_free_runs"] == 0
    det = M.detection_table(df).iloc[0]
    assert det["numerical_failures"] == 2 and det["missed"] == 0 and det["excited_runs"] == 0
    # the command's verdict line and the report name them
    rc = campaign_main([str(f), "--out", str(out), "--scheduler", c.scheduler_address,
                        "--no-worst-case", "--fmu-sample", "0"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "numerical failures 4/4" in err
    assert "adaptive 4/4 over all levels" in (out / "report.md").read_text(encoding="utf-8")
    # a sane campaign has none
    assert load_campaign(_tiny(tmp_path, name="ok.toml")).runs == 4


# ---------------------------------------------------------------- 6. bounded sizes
def test_scenario_refuses_too_many_steps(fighter):
    from fdf_fmu.flight import Scenario
    from fdf_fmu.flight.scenario import MAX_STEPS
    with pytest.raises(ScenarioError, match=str(MAX_STEPS)):
        Scenario(duration=1e9).validate(fighter)
    Scenario(duration=100.0).validate(fighter)


def test_simulate_refuses_a_flight_too_large_for_memory(tmp_path, capsys):
    for duration in ("1e9", "1e5"):
        assert main(["simulate", "--duration", duration, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "limit" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_campaign_refuses_a_duration_beyond_the_limits(tmp_path):
    from fdf_fmu.campaign import load_campaign
    long = tmp_path / "long.toml"
    long.write_text(TINY.format(h=0.01, noise=1.0, extra="").replace("duration = 2.0", "duration = 1e7"),
                    encoding="utf-8")
    with pytest.raises(CampaignError, match="10000000 steps"):
        load_campaign(long)
    p = tmp_path / "mem.toml"
    p.write_text(TINY.format(h=0.01, noise=1.0, extra="").replace("duration = 2.0", "duration = 20000.0")
                 .replace("chunk_size = 2", "chunk_size = 200").replace("runs = 2", "runs = 100"),
                 encoding="utf-8")
    with pytest.raises(CampaignError, match="GiB") as exc:
        load_campaign(p)
    assert "chunk_size" in str(exc.value)


# ---------------------------------------------------------------- 7. one error root in the CLI
@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--model", "no_such_aircraft"], "no_such_aircraft"),
    (["simulate", "--detector", "/nowhere/d.json"], "/nowhere/d.json"),
    (["simulate", "--degree", "2", "--duration", "1"], "2"),
    (["simulate", "--fault", "left_wing", "--duration", "1"], "left_wing"),
    (["simulate", "--manoeuvre", "/nowhere/m.csv", "--duration", "1", "--at", "0.5"],
     "/nowhere/m.csv"),
    (["simulate", "--step", "-0.01", "--duration", "1"], "-0.01"),
    (["design", "--bank", "/nowhere/bank.toml"], "/nowhere/bank.toml"),
    (["design", "--faults", "rudder", "--spectra", "-3,abc"], "abc"),
    (["design", "--faults", "rudder,rudder"], "monitored twice"),
    (["design", "--faults", "rudder,2wing"], "'2wing' is not an input name"),
    (["calibrate", "--model", "f16_lateral_502fts", "--faults", "aileron,rudder",
      "--noise-std", "0.1,x"], "0.1,x"),
    (["campaign", "/nowhere/c.toml"], "/nowhere/c.toml"),
    (["build", "--step", "nan"], "nan"),
    # a custom scenario is fault-free: naming a surface without a degree would fly no damage
    (["simulate", "--scenario", "custom", "--fault", "rudder", "--duration", "1"], "--degree"),
    # and no fault with a degree would drop it silently
    (["simulate", "--fault", "none", "--degree", "0.3", "--duration", "1"], "--fault none"),
    (["analyse", "--degree", "2"], "2"),
    (["analyse", "--degree", "0"], "0"),
    # a second fault: complete, beside a first one, on another surface
    (["simulate", "--fault2", "rudder", "--duration", "1"], "--degree2"),
    (["simulate", "--degree2", "0.2", "--duration", "1"], "--fault2"),
    (["simulate", "--scenario", "custom", "--fault2", "rudder", "--degree2", "0.2",
      "--duration", "1"], "no first one"),
    (["simulate", "--fault2", "left_horizontal_tail", "--degree2", "0.2"], "first fault's"),
    (["simulate", "--fault2", "left_wing", "--degree2", "0.2", "--duration", "6"], "left_wing"),
    (["simulate", "--fault2", "rudder", "--degree2", "1.5", "--duration", "6"],
     "degree 1.5 must be in [0, 1]"),
    (["simulate", "--fault2", "rudder", "--degree2", "0.2", "--at2", "-1", "--duration", "6"],
     "onset -1.0 s must be >= 0"),
])
def test_cli_user_errors_are_one_line_exit_2(tmp_path, capsys, argv, needle):
    rc = main(argv + (["--out", str(tmp_path)] if argv[0] in ("simulate", "build", "campaign") else []))
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and needle in lines[0] and lines[0].startswith(f"fdf-fmu {argv[0]}")


def test_analyse_of_a_mode_no_step_can_follow_is_one_line_naming_the_entry(tmp_path, capsys):
    """An A entry of 1e12 (a slip of the exponent) made analyse print numpy's overflow
    warnings and "SVD did not converge"; it is refused before any flight, naming the
    entry, its value and why no step resolves the mode it makes."""
    d = _model_dict()
    d["A"][3][2] = 1e12
    p = _write_json(tmp_path / "huge.json", d)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = main(["analyse", "--model", str(p), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and not caught, (err, caught)
    assert f"{p}: A[3][2] = 1e+12 (dp/dt per beta)" in err and "h = 0.01 s" in err
    assert "oscillates at" in err and "SVD" not in err and not (tmp_path / "o").exists()


def test_cli_bad_model_file_is_one_line(tmp_path, capsys):
    d = _model_dict()
    d["outpts"] = d.pop("outputs")
    p = _write_json(tmp_path / "typo.json", d)
    assert main(["design", "--model", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'outpts'" in err and "did you mean 'outputs'" in err


# ---------------------------------------------------------------- 8. no stray files
def test_interrupted_chunk_write_leaves_no_tmp_file(tmp_path, monkeypatch):
    from fdf_fmu.campaign import engine

    def interrupted(self, path, *a, **k):
        with open(path, "wb") as fh:  # half a file, then Ctrl-C
            fh.write(b"PAR1 partial")
        raise KeyboardInterrupt
    monkeypatch.setattr(pd.DataFrame, "to_parquet", interrupted)
    target = tmp_path / "calibrated-00000.parquet"
    with pytest.raises(KeyboardInterrupt):
        engine._write_atomic_parquet(pd.DataFrame({"a": [1]}), target)
    assert list(tmp_path.iterdir()) == []


def test_cli_runtime_errors_of_the_project_are_one_line_too(tmp_path, capsys, monkeypatch):
    """An FdfError that is a RuntimeError (a failed FMU build), with a multi-line reason
    from the compiler, is still one line and exit code 2."""
    from fdf_fmu.errors import PlantFMUBuildError
    from fdf_fmu.masters import fmpy_master

    def failing_build(*a, **k):
        raise PlantFMUBuildError("gcc failed on model.c:\nmodel.c:3: error: expected ';'")
    monkeypatch.setattr(fmpy_master, "build_fmus", failing_build)
    assert main(["build", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "gcc failed" in err and "expected ';'" in err


def test_a_flight_the_kernel_refuses_is_a_numerical_failure_row(monkeypatch, tmp_path):
    """A batch whose kernel refuses a sample (here: forced for one seed) does not end the
    chunk: that flight becomes a numerical-failure row, the others keep their verdicts."""
    from fdf_fmu.campaign import engine, load_campaign
    from fdf_fmu.errors import KernelInputError
    c = load_campaign(_tiny(tmp_path))
    runs = c.scenarios()
    bad_seed = runs[1][2].seed
    real = engine.run_batch

    def refusing(scs, det, **k):
        if any(s.seed == bad_seed for s in scs):
            raise KernelInputError("U and Y must be finite (NaN or inf found)")
        return real(scs, det, **k)
    monkeypatch.setattr(engine, "run_batch", refusing)
    task = engine.chunk_tasks(c, "calibrated", {"adaptive": 1.0}, runs)[0]
    df = engine.evaluate_chunk(task).set_index("seed")
    assert bool(df.loc[bad_seed, "numerical_failure"]) and df.loc[bad_seed, "invalid_samples"] == 200
    assert not df.drop(bad_seed)["numerical_failure"].any()


def test_simulate_kernel_refusal_exits_3(tmp_path, capsys, monkeypatch):
    from fdf_fmu.errors import KernelInputError
    from fdf_fmu.masters import inprocess

    def refusing(sc, det):
        raise KernelInputError("U and Y must be finite (NaN or inf found)")
    monkeypatch.setattr(inprocess, "run_scenario", refusing)
    assert main(["simulate", "--duration", "1", "--at", "0.5", "--out", str(tmp_path)]) == 3
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "numerical failure" in err and "must be finite" in err


@pytest.mark.parametrize("changes, message", [
    ({"duration": 0.01}, "1 step(s): a flight needs at least 2"),
    ({"fault_onset": 15.0}, "onset 15.0 s is not inside the flight (duration 15.0 s)"),
    ({"extra_faults": (("rudder", 0.2, 20.0),)}, "'rudder': onset 20.0 s is not inside"),
    ({"measurement_delay": 15.0}, "is not shorter than the flight"),
])
def test_a_scenario_that_cannot_be_the_flight_it_says_is_refused(changes, message):
    """A fault that never happens reads as a missed detection, a delay as long as the
    flight leaves an output without any measurement, and one step is no flight."""
    from fdf_fmu.errors import ScenarioError
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.model import load_model
    with pytest.raises(ScenarioError, match=message.replace("(", r"\(").replace(")", r"\)")):
        paper_scenario(**changes).validate(load_model())


def test_a_model_file_latency_beyond_any_sensor_is_refused():
    from fdf_fmu.model import MAX_MEASUREMENT_DELAY, load_model, model_from_dict
    d = load_model().to_dict()
    with pytest.raises(ModelError, match=r"measurement_delay\['alpha'\].*longer than 10 s"):
        model_from_dict({**d, "measurement_delay": {"alpha": 1e5}})
    assert MAX_MEASUREMENT_DELAY == 10.0
    model_from_dict({**d, "measurement_delay": {"alpha": 0.04}})


@pytest.mark.parametrize("settings, message", [
    ({"diagnosis_min_window": 3.0}, "diagnosis_min_window = 3.0 s is longer than diagnosis_window"),
    ({"diagnosis_window_spacing": 1e300}, "diagnosis_window_spacing must be <= 3600"),
    ({"noise_power_filter": (1e-6,)}, "noise_power_filter has 1 values, expected one per filter"),
    ({"diagnosis_window": 100.0, "diagnosis_window_spacing": 0.01},
     "2000 windows, over 1000"),  # the spacing rounds up to whole 0.05 s blocks
])
def test_diagnosis_settings_that_could_never_decide_are_refused(detector, settings, message):
    """Windows that are never evaluated (every flight nominal), sizes that overflow, and
    one noise power per filter."""
    from fdf_fmu.errors import KernelInputError
    with pytest.raises(KernelInputError, match=message):
        detector.with_settings(**settings).kernel(0.01)


def test_a_detector_loaded_with_another_model_names_both_models():
    """The caller's model wins over the file's, so a refusal must say the two differ."""
    with pytest.raises(KernelInputError) as exc:
        load_detector("f16_lateral_502fts", path=models_dir() / f"{FIGHTER}.detector.json")
    msg = str(exc.value)
    assert "output_noise_std has 5 values, expected 3" in msg
    assert f"calibrated for model {FIGHTER!r}" in msg and "model 'f16_lateral_502fts'" in msg


def test_unusable_output_paths_are_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """An output folder that is a file, or a detector file that is a folder, is refused by
    name before the flight, build or calibration runs (calibrating took 38 s and then
    ended in '[Errno 21] Is a directory')."""
    import fdf_fmu.calibration as calibration
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder", encoding="utf-8")

    def never(*args, **kwargs):
        raise AssertionError("the work ran before its output path was checked")

    monkeypatch.setattr(calibration, "calibrate", never)
    cases = [
        (["simulate", "--duration", "1", "--at", "0.5", "--out", str(a_file)], "is a file"),
        (["simulate", "--duration", "1", "--at", "0.5", "--out", str(a_file / "sub")],
         "is a file"),
        (["build", "--out", str(a_file)], "is a file"),
        (["cosim", "--duration", "1", "--at", "0.5", "--out", str(tmp_path / "o"),
          "--fmu-dir", str(a_file)], "is a file"),
        (["calibrate", "--output", str(tmp_path)], "is a folder"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[-1] and str(a_file if needle == "is a file"
                                                          else tmp_path) in err[-1], (argv, err)
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_calibration_too_short_for_its_manoeuvres_says_so_before_flying(tmp_path, capsys):
    """A generated pulse manoeuvre has its own length: calibration flights shorter than
    it were refused naming a 't' and a 'width' the user has no option for."""
    out = tmp_path / "f16.detector.json"
    rc = main(["calibrate", "--model", "f16_lateral_502fts", "--duration", "3",
               "--output", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert "calibration flights of 3 s (--duration) are too short for the 3211" in err
    assert "give a longer duration" in err and "width" not in err
    # every manoeuvre that does not fit at once, and a duration that fits them all
    from fdf_fmu.manoeuvres import pulse_manoeuvre_end
    from fdf_fmu.model import load_model, models_dir
    slow = models_dir() / "transport_lat4.json"
    rc = main(["calibrate", "--model", str(slow), "--duration", "5", "--output", str(out)])
    err = capsys.readouterr().err
    ends = [pulse_manoeuvre_end(load_model(slow), mv, 0.01) for mv in ("doublet", "3211")]
    assert rc == 2 and min(ends) > 5 and "doublet manoeuvre" in err and "3211 manoeuvre" in err
    need = float(err.split("at least ")[1].split(" s")[0])
    assert need >= max(ends)
    assert main(["calibrate", "--model", str(slow), "--duration", f"{need:g}", "--seeds", "1",
                 "--tail-flights", "25", "--output", str(out)]) == 0



def test_a_detector_finds_its_moved_model_and_notices_an_edited_one(tmp_path):
    """A detector file records its model's absolute path: a folder moved with both still
    loads (the model beside it); a model edited after the calibration is said, since the
    thresholds were made for the other one."""
    from fdf_fmu.detector import DetectorWarning
    from fdf_fmu.model import model_digest
    model = _model_dict()
    d = _detector_dict()
    folder = tmp_path / "moved"
    folder.mkdir()
    _write_json(folder / "plane.json", {**model, "name": "plane"})
    d["model"] = str(tmp_path / "gone" / "plane.json")  # where it was calibrated
    d["settings"]["calibration"]["model_digest"] = model_digest(load_model(folder / "plane.json"))
    _write_json(folder / "plane.detector.json", d)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        det = load_detector(path=folder / "plane.detector.json")
    assert det.model.name == "plane"
    model["A"][0][0] *= 1.1  # edited after the calibration
    _write_json(folder / "plane.json", {**model, "name": "plane"})
    with pytest.warns(DetectorWarning, match="calibrated for another version of model 'plane'"):
        load_detector(path=folder / "plane.detector.json")
    # its descriptive text is not what the calibration computed with
    _write_json(folder / "plane.json", {**_model_dict(), "name": "plane", "description": "renamed"})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_detector(path=folder / "plane.detector.json")


def test_calibrating_an_unstable_model_says_why_its_manoeuvres_are_small(monkeypatch):
    """On an unstable model the generated manoeuvres are scaled to keep the linear states in
    the envelope to the end of the flight, so they come out tiny and no diagnosis window is
    clear; the calibration said only "fly a stronger manoeuvre".  It names the mode."""
    from fdf_fmu import calibration, diagnosis_window
    d = _model_dict()
    d["A"][0][0] = 1.5  # alpha diverges: the short period becomes unstable
    model = model_from_dict(d)
    lam = np.linalg.eigvals(model.A)
    fast = lam[np.argmax(lam.real)]
    assert fast.real > 0

    def unclear(model, surfaces, noise, **kw):
        return SimpleNamespace(reached=False, window=2.0, to_dict=lambda: {"window": 2.0})

    monkeypatch.setattr(diagnosis_window, "choose_diagnosis_window", unclear)
    det = SimpleNamespace(model=model, bank=SimpleNamespace(surfaces=model.input_names),
                          settings=SimpleNamespace(output_noise_std=[0.001] * 5),
                          with_settings=lambda **kw: kw)
    with pytest.warns(calibration.UnstableModelWarning) as caught:
        calibration._with_diagnosis_window(det, "auto", h=0.01, duration=10.0,
                                           uncertainty=0.005, noise=1.0)
    msg = str(caught[0].message)
    assert f"λ = {fast.real:.4g}" in msg and f"doubles every {np.log(2) / fast.real:.3g} s" in msg
    assert "doublet" in msg and "3211" in msg and "--duration" in msg
    # a stable model: nothing to say
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        calibration._with_diagnosis_window(
            SimpleNamespace(**{**vars(det), "model": load_model(FIGHTER)}), "auto", h=0.01,
            duration=10.0, uncertainty=0.005, noise=1.0)
