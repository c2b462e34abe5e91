"""Tests of the evaluation campaigns: files and their validation, metrics on a table
computed by hand, a small campaign on a local dask cluster, resume after a kill, batch
engine vs FMUs, worst-case search."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("distributed", reason="dask.distributed is not installed")

from fdf_fmu.campaign import CampaignError, load_campaign
from fdf_fmu.campaign import metrics as M
from fdf_fmu.campaign.cli import main as campaign_main
from fdf_fmu.campaign.config import default_campaign_path
from fdf_fmu.campaign.engine import campaign_detector, fmu_agreement, load_runs, open_client, run_campaign
from fdf_fmu.masters.inprocess import run_batch

SURFACES = ["right_horizontal_tail", "left_horizontal_tail", "rudder", "right_aileron", "left_aileron"]

SMALL = """
name = "small"
seed = 3
first_seed = 70000
chunk_size = 9
thresholds = ["adaptive", "fixed"]
[defaults]
duration = 3.0
step_size = 0.01
noise = 1.0
uncertainty = 0.005
fault_onset = {uniform = [1.0, 1.5]}
amplitude = {uniform = [0.5, 1.0]}
[[group]]
name = "fault-free"
runs = 9
duration = 2.0
fault_surface = "none"
manoeuvre = ["gentle", "hard", "multisine"]
grid = ["manoeuvre"]
[[group]]
name = "faults"
runs = 24
fault_surface = ["left_horizontal_tail", "right_aileron", "rudder"]
fault_degree = [0.1, 0.4]
manoeuvre = ["hard", "roll_doublet"]
grid = ["fault_surface", "fault_degree", "manoeuvre"]
[worst_case]
manoeuvres = ["gentle", "hard"]
amplitude = [0.5, 1.5]
seeds = [900000, 900002]
isolation_seeds = [910000, 910002]
degree_range = [0.01, 0.3]
degree_points = 4
refine_steps = 1
onset = 0.5
"""
# Short flights keep the tests quick: 3 s with a fault, whose onset (1…1.5 s) leaves 1.5 s in
# which an excited fault of Z = 0.4 is detected and isolated (test_small_campaign_on_the_local_cluster
# checks it); 2 s without (the worst-case search flies the first group's duration, its faults
# from 0.5 s); 4 chunks, so that a kill can land between them


def _write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# ---------------------------------------------------------------- files and validation
def test_default_campaign_is_packaged_and_large_enough():
    c = load_campaign(default_campaign_path())
    assert default_campaign_path().name == "default.toml"
    assert c.runs >= 2000
    runs = c.scenarios()
    free = sum(sc.fault_surface is None for _, _, sc in runs)
    assert free >= 500  # enough fault-free flights to state a false-alarm rate
    assert {"adaptive", "fixed"} == set(c.thresholds)
    assert "hard" in {sc.manoeuvre for _, _, sc in runs}
    assert {0.05, 0.1, 0.2, 0.3, 0.5} <= {sc.fault_degree for _, _, sc in runs}
    seeds = [sc.seed for _, _, sc in runs]
    assert len(set(seeds)) == len(seeds) and not set(range(1000, 1008)) & set(seeds)
    tail = range(*campaign_detector(c).settings.calibration["diagnosis"]["tail_seeds"])
    assert len(tail) == 900 and not set(tail) & set(seeds)


def test_runs_on_the_false_alarm_tails_seeds_are_refused(tmp_path):
    """The calibration's false-alarm tail flew its own seeds (1 000 000 on): a campaign
    there would evaluate the threshold on the flights that set it."""
    with pytest.raises(CampaignError, match="include the detector's calibration seeds 1000899"):
        load_campaign(_write(tmp_path, 'first_seed = 1000899\n[[group]]\nruns = 2\n'))
    load_campaign(_write(tmp_path, 'first_seed = 1000900\n[[group]]\nruns = 2\n'))


def test_a_window_set_alone_gets_the_calibrations_spacing(tmp_path):
    """settings.diagnosis_window without a spacing: the windows start every 1/20 of it,
    as calibrate sets them, and the campaign says so; a given spacing is kept."""
    from fdf_fmu.campaign.config import CampaignWarning
    with pytest.warns(CampaignWarning, match="every 4.0 / 20 = 0.2 s"):
        c = load_campaign(_write(tmp_path, '[settings]\ndiagnosis_window = 4.0\n'
                                           '[[group]]\nruns = 2\n'))
    assert campaign_detector(c).settings.diagnosis_window_spacing == pytest.approx(0.2)
    c = load_campaign(_write(tmp_path, '[settings]\ndiagnosis_window = 4.0\n'
                                       'diagnosis_window_spacing = 0.5\n[[group]]\nruns = 2\n'))
    assert campaign_detector(c).settings.diagnosis_window_spacing == 0.5


def test_grid_is_covered_evenly_and_scaling_keeps_the_total(tmp_path):
    c = load_campaign(_write(tmp_path, SMALL))
    runs = c.scenarios()
    assert [r[0] for r in runs] == list(range(33))
    faults = [sc for _, g, sc in runs if g == "faults"]
    cells = pd.Series([(s.fault_surface, s.fault_degree, s.manoeuvre) for s in faults]).value_counts()
    assert len(cells) == 12 and set(cells) == {2}
    assert all(1.0 <= s.fault_onset <= 1.5 for s in faults)
    assert c.scenarios() == runs  # seeded: the same draws every time
    big = c.with_runs(100)
    assert big.runs == 100 and [g.runs for g in big.groups] == [27, 73]


BAD = [
    ('fault_surface = "elevator"', "unknown surface 'elevator'"),
    ("fault_degree = [0.1, 1.5]", "fault degree Z must lie in [0, 1], got 1.5"),
    ("uncertainty = 1.2", "uncertainty is a relative level in [0, 1), got 1.2"),
    ('manoeuvre = "loop"', "unknown manoeuvre 'loop'"),
    ("amplitude = {normal = [1, 2]}", "a factor table must be {uniform = [lo, hi]}"),
    ("colour = 3", "field 'colour': unknown field"),
    ('grid = ["fault_onset"]\nfault_onset = {uniform = [1.0, 2.0]}', "a grid axis needs a list of values"),
]


@pytest.mark.parametrize("line,message", BAD)
def test_bad_group_fields_are_rejected_with_the_field_named(tmp_path, line, message):
    text = f"""
name = "bad"
first_seed = 5000
[[group]]
name = "g"
runs = 4
{line}
{'' if line.startswith('fault_surface') else 'fault_surface = "rudder"'}
"""
    with pytest.raises(CampaignError) as exc:
        load_campaign(_write(tmp_path, text))
    assert message in str(exc.value)
    assert "group 'g'" in str(exc.value) and "c.toml" in str(exc.value)


def test_bad_top_level_values_are_rejected(tmp_path):
    cases = [
        ('first_seed = 999\n[[group]]\nruns = 20\n', "include the detector's calibration seeds 1000…1007"),
        ('thresholds = ["adaptive", "smart"]\n[[group]]\nruns = 2\n', "unknown threshold mode 'smart'"),
        ('chunk_size = 0\n[[group]]\nruns = 2\n', "chunk_size: must be an integer >= 1, got 0"),
        ('[settings]\nwindow_time = -1\n[[group]]\nruns = 2\n', "window_time must be > 0"),
        ('[settings]\ndiagnosis_treshold = 30\n[[group]]\nruns = 2\n',
         "settings.diagnosis_treshold: is not a detector setting; did you mean "
         "'diagnosis_threshold'?"),
        ('name = "x"\n', "needs at least one [[group]] table"),
        ('[[group]]\nruns = 0\n', "runs: must be an integer from 1 to 10000000 (MAX_RUNS), got 0"),
        ('[[group]]\nruns = 2\nduration = 10.005\n', "is not a whole number of steps"),
        ('[[group]]\nruns = 2\nfault_surface = "rudder"\nfault_onset = 20.0\n', "is not inside the flight"),
        # an onset inside the longest flight but after the shortest
        ('[[group]]\nruns = 2\nfault_surface = "rudder"\nduration = [2.0, 4.0]\n'
         'fault_onset = {uniform = [2.5, 3.5]}\n', "2.0 s, the shortest duration"),
        ("name = [", "not valid TOML"),
    ]
    for text, message in cases:
        with pytest.raises(CampaignError) as exc:
            load_campaign(_write(tmp_path, text))
        assert message in str(exc.value), (text, str(exc.value))
    with pytest.raises(CampaignError, match="must end in .toml or .json"):
        load_campaign(_write(tmp_path, "{}", "c.yaml"))
    with pytest.raises(CampaignError, match="cannot read campaign file"):
        load_campaign(tmp_path / "missing.toml")
    with pytest.raises(CampaignError, match="not valid JSON"):
        load_campaign(_write(tmp_path, "{", "c.json"))


def test_cli_reports_a_bad_file_and_exits_2(tmp_path, capsys):
    p = _write(tmp_path, '[[group]]\nruns = 3\nfault_degree = -0.1\nfault_surface = "rudder"\n')
    assert campaign_main([str(p), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "fdf-fmu campaign: error:" in err and "fault_degree" in err and "-0.1" in err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- metrics by hand
def _row(run_id, mode, surface, z, *, fa=False, det=False, iso="none", exc=1.0, delay=None,
         est=None, paper=None, noise=1.0, unc=0.005, ratio=0.5):
    return {"run_id": run_id, "stage": "calibrated", "threshold_mode": mode, "fault_surface": surface,
            "fault_degree": z, "noise": noise, "uncertainty": unc, "false_alarm": fa, "detected": det,
            "isolated_surface": iso, "correctly_isolated": surface != "none" and iso == surface,
            "excitation_time": exc if surface != "none" else np.nan,
            "detection_delay": delay, "delay_from_excitation": None if delay is None else delay - 0.5,
            "max_ratio_fault_free": ratio, "fault_degree_estimate": est, "fault_degree_estimate_3s": est,
            "fault_degree_paper_eq20": paper, "fault_degree_paper_eq20_3s": paper,
            "manoeuvre": "hard", "fault_input_rms": 0.05}


def _hand_table():
    rows = [
        # 4 fault-free runs, one false alarm (adaptive); 2 of them alarmed (fixed)
        _row(0, "adaptive", "none", 0.0), _row(1, "adaptive", "none", 0.0, fa=True, ratio=1.3),
        _row(2, "adaptive", "none", 0.0), _row(3, "adaptive", "none", 0.0),
        _row(0, "fixed", "none", 0.0, fa=True), _row(1, "fixed", "none", 0.0, fa=True),
        _row(2, "fixed", "none", 0.0), _row(3, "fixed", "none", 0.0),
        # rudder Z=0.2: detected+isolated, detected+wrongly isolated, missed, not excited
        _row(4, "adaptive", "rudder", 0.2, det=True, iso="rudder", delay=1.0, est=0.25, paper=0.5),
        _row(5, "adaptive", "rudder", 0.2, det=True, iso="left_aileron", delay=2.0),
        _row(6, "adaptive", "rudder", 0.2),
        _row(7, "adaptive", "rudder", 0.2, exc=np.nan),
        # left aileron Z=0.5: two correct, estimates 0.4 and 0.6 (bias 0)
        _row(8, "adaptive", "left_aileron", 0.5, det=True, iso="left_aileron", delay=0.5, est=0.4, paper=1.5),
        _row(9, "adaptive", "left_aileron", 0.5, det=True, iso="left_aileron", delay=0.3, est=0.6, paper=0.5),
    ]
    df = pd.DataFrame(rows)
    df["isolated_surface"] = df["isolated_surface"].astype(object)
    for k in ("detection_delay", "delay_from_excitation", "fault_degree_estimate", "fault_degree_estimate_3s",
              "fault_degree_paper_eq20", "fault_degree_paper_eq20_3s"):
        df[k] = pd.to_numeric(df[k]).astype(float)
    return df


def test_metrics_match_a_table_counted_by_hand():
    df = _hand_table()
    fa = M.false_alarm_table(df).set_index("threshold_mode")
    assert fa.loc["adaptive", "fault_free_runs"] == 4 and fa.loc["adaptive", "false_alarms"] == 1
    assert fa.loc["adaptive", "false_alarm_rate"] == pytest.approx(0.25)
    assert fa.loc["fixed", "false_alarm_rate"] == pytest.approx(0.5)
    assert fa.loc["adaptive", "max_ratio"] == pytest.approx(1.3)
    # zero events in n trials: the one-sided bound is 1 - 0.05**(1/n)
    assert M.clopper_pearson_upper(0, 100) == pytest.approx(1 - 0.05 ** (1 / 100))

    det = M.detection_table(df[df.threshold_mode == "adaptive"]).set_index("fault_degree")
    assert det.loc[0.2, "excited_runs"] == 3 and det.loc[0.2, "missed"] == 1
    assert det.loc[0.2, "missed_rate"] == pytest.approx(1 / 3) and det.loc[0.2, "not_excited_runs"] == 1
    assert det.loc[0.5, "missed"] == 0 and det.loc[0.5, "isolation_rate"] == 1.0

    a = df[df.threshold_mode == "adaptive"]
    cm = M.confusion_matrix(a, SURFACES)
    assert list(cm.index) == SURFACES + ["none"] and list(cm.columns) == SURFACES + ["none"]
    assert cm.loc["rudder", "rudder"] == 1 and cm.loc["rudder", "left_aileron"] == 1
    assert cm.loc["rudder", "none"] == 2 and cm.loc["left_aileron", "left_aileron"] == 2
    assert cm.loc["none", "none"] == 4
    counts = a["fault_surface"].value_counts()
    for s, n in cm.sum(axis=1).items():
        assert n == counts.get(s, 0)

    acc = M.isolation_accuracy(a, SURFACES).set_index("surface")
    assert acc.loc["rudder", "runs"] == 3 and acc.loc["rudder", "correct"] == 1
    assert acc.loc["rudder", "wrong_surface"] == 1 and acc.loc["rudder", "not_isolated"] == 1
    assert acc.loc["all", "accuracy"] == pytest.approx(3 / 5)

    deg = M.degree_error_table(a, by=("estimator", "when", "fault_degree")).set_index(["estimator", "when", "fault_degree"])
    c05 = deg.loc[("corrected", "end", 0.5)]
    assert c05["bias"] == pytest.approx(0.0) and c05["std"] == pytest.approx(np.std([-0.1, 0.1], ddof=1))
    assert c05["max_abs"] == pytest.approx(0.1)
    p05 = deg.loc[("paper eq. 20", "end", 0.5)]
    assert p05["bias"] == pytest.approx(0.5) and p05["within_0.05"] == 0.5  # errors 1.0 and 0.0
    assert deg.loc[("corrected", "end", 0.2), "bias"] == pytest.approx(0.05)

    dl = M.delay_table(a)
    on = dl[(dl["from"] == "onset") & (dl.fault_degree == 0.2)].iloc[0]
    assert on["n"] == 2 and on["median"] == pytest.approx(1.5) and on["max"] == pytest.approx(2.0)


# ---------------------------------------------------------------- the engine on dask
@pytest.fixture(scope="module")
def client():
    c, cluster = open_client(None, workers=2)
    yield c
    c.close()
    cluster.close()


def _made_once(tmp_path_factory, name, make):
    """A folder ``name`` made by ``make(folder)`` once per test session: the pytest-xdist
    workers share it (the first to get the lock makes it, the others wait and reuse it)."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's folder, above the workers' own
    d = root / name
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (d / "made").exists():
            shutil.rmtree(d, ignore_errors=True)  # a maker that failed half-way
            d.mkdir()
            make(d)
            (d / "made").touch()
    return d


@pytest.fixture(scope="module")
def small(tmp_path_factory, client):
    def make(d):
        (d / "small.toml").write_text(SMALL, encoding="utf-8")
        info = run_campaign(load_campaign(d / "small.toml"), d / "out", client=client,
                            progress=False, log=lambda *a: None)
        (d / "info.json").write_text(json.dumps(info), encoding="utf-8")
    d = _made_once(tmp_path_factory, "small-campaign", make)
    f = d / "small.toml"
    return load_campaign(f), f, d / "out", json.loads((d / "info.json").read_text(encoding="utf-8"))


def test_small_campaign_on_the_local_cluster(small):
    c, _, out, info = small
    df = load_runs(out)
    cal = df[df.stage == "calibrated"]
    assert len(cal) == c.runs * 2 and not cal.duplicated(["run_id", "threshold_mode"]).any()
    assert len(list((out / "runs").glob("calibrated-*.parquet"))) == 4
    # the two modes see the same flights
    a = cal[cal.threshold_mode == "adaptive"].set_index("run_id")
    f = cal[cal.threshold_mode == "fixed"].set_index("run_id")
    for col in ("manoeuvre", "amplitude", "seed", "fault_surface", "fault_degree", "fault_onset",
                "excitation_time", "fault_input_rms"):
        pd.testing.assert_series_equal(a[col], f[col])
    # the rows are what run_batch gives for the same scenarios
    det = campaign_detector(c)
    runs = c.scenarios()[:9]  # the first chunk
    direct = run_batch([sc for _, _, sc in runs], det.with_settings(threshold_mode=1))
    from fdf_fmu.flight.information import scenario_degree_bound
    for (rid, _, sc), r in zip(runs, direct):
        row = f.loc[rid]
        assert bool(row["false_alarm"]) == r.summary["false_alarm"]
        assert row["max_ratio_fault_free"] == r.summary["max_ratio_fault_free"]
        assert row["isolated_surface"] == (r.summary["isolated_surface"] or "none")
        # the Cramér-Rao bound beside the estimate: the flight's own, nan without a fault
        if sc.fault_surface is None:
            assert np.isnan(row["fault_degree_bound"])
        else:
            assert row["fault_degree_bound"] == pytest.approx(
                scenario_degree_bound(sc, det).std[0], rel=1e-12)
            if np.isfinite(row["isolation_time"]) and row["isolation_time"] < sc.duration - sc.step_size:
                assert row["fault_degree_bound_from_isolation"] == pytest.approx(
                    scenario_degree_bound(sc, det, t_start=row["isolation_time"],
                                          nuisances=("initial_state",)).std[0], rel=1e-12)
                assert row["fault_degree_std_over_bound"] == pytest.approx(
                    row["fault_degree_std"] / row["fault_degree_bound_from_isolation"])
    bounded = cal[cal["fault_degree_bound_from_isolation"].notna()]
    assert len(bounded) and (bounded["fault_degree_bound_from_isolation"]
                             >= bounded["fault_degree_bound"]).all()
    # the 3 s flights are long enough: every excited fault of Z = 0.4 is detected and isolated,
    # most of those of Z = 0.1 are detected
    excited = cal[(cal.fault_surface != "none") & cal.excitation_time.notna()]
    big = excited[excited.fault_degree == 0.4]
    assert len(big) >= 12 and big["detected"].all() and big["correctly_isolated"].all()
    assert excited["detected"].mean() >= 0.75
    # confusion rows sum to the run counts of each true surface
    cm = M.confusion_matrix(a.reset_index(), list(det.bank.surfaces))
    assert cm.to_numpy().sum() == c.runs
    assert (cm.sum(axis=1) == a["fault_surface"].value_counts().reindex(cm.index, fill_value=0)).all()
    # zero-false-alarm stage: every fault-free stretch stays below its scaled threshold
    z = df[df.stage == "zero_fa"]
    assert set(z.threshold_mode) == {"adaptive", "fixed"} and not z["false_alarm"].any()
    ops = info["operating_points"]
    for m in ("adaptive", "fixed"):
        worst = cal[cal.threshold_mode == m]["max_ratio_fault_free"].max()
        assert ops[m]["scale"] == pytest.approx(worst * 1.001)
        assert (z[z.threshold_mode == m]["max_ratio_fault_free"] < 1).all()


@pytest.fixture(scope="module")
def small_report(tmp_path_factory, small):
    """The small campaign's report (write_report), written once for the report tests."""
    def make(d):
        from fdf_fmu.campaign.report import write_report
        head = write_report(d, load_runs(out), c, list(campaign_detector(c).bank.surfaces),
                            info=info, ops=info["operating_points"])
        (d / "returned_head.json").write_text(json.dumps(head, default=str), encoding="utf-8")
    c, _, out, info = small
    d = _made_once(tmp_path_factory, "small-report", make)
    return d, json.loads((d / "returned_head.json").read_text(encoding="utf-8"))


def test_report_is_written(small_report):
    d, head = small_report
    text = (d / "report.md").read_text(encoding="utf-8")
    for title in ("False alarms", "Isolation", "paper eq. 20", "zero false alarms"):
        assert title in text
    assert (d / "report.html").stat().st_size > 1000
    pngs = list((d / "figures").glob("*.png"))
    assert len(pngs) >= 6 and all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)
    assert head["modes"]["adaptive"]["fault_free_runs"] == 9


def test_resume_after_kill_gives_the_same_rows(small, client, tmp_path):
    c, f, ref_out, _ = small
    out = tmp_path / "killed"
    # both runs on the module's cluster: the process killed is the campaign's client, the
    # one that writes the chunk files
    args = [str(f), "--out", str(out), "--quiet", "--no-worst-case", "--no-report",
            "--fmu-sample", "0", "--scheduler", client.scheduler.address]
    cmd = [sys.executable, "-m", "fdf_fmu.campaign.cli", *args]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 600  # the first chunk, however loaded the machine
        while time.monotonic() < deadline and proc.poll() is None:
            if list((out / "runs").glob("calibrated-*.parquet")) if (out / "runs").exists() else []:
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"campaign ended before it could be killed: {proc.stderr.read()!r}"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    partial = sorted(p.name for p in (out / "runs").glob("*.parquet"))
    assert 1 <= len(partial) < 4, partial
    def stamp(p):
        st = (out / "runs" / p).stat()  # a chunk rewritten in place gets a new inode and time
        return (out / "runs" / p).read_bytes(), st.st_ino, st.st_mtime_ns
    before = {p: stamp(p) for p in partial}
    assert campaign_main(args) == 0
    # finished chunks were not redone, the result equals the uninterrupted campaign
    assert {p: stamp(p) for p in partial} == before
    stages = json.loads((out / "run_info.json").read_text(encoding="utf-8"))["stages"]
    assert stages["calibrated"]["computed"] == 4 - len(partial) and stages["zero_fa"]["computed"] == 4
    got, want = load_runs(out), load_runs(ref_out)
    assert not got.duplicated(["stage", "run_id", "threshold_mode"]).any()
    pd.testing.assert_frame_equal(got, want)
    # a different campaign may not resume into this folder
    other = _write(tmp_path, SMALL.replace("seed = 3", "seed = 4"), "other.toml")
    assert campaign_main([str(other), *args[1:]]) == 2


def test_batch_engine_agrees_with_the_fmus(small):
    pytest.importorskip("fdf_fmu.masters.fmpy_master")
    c, _, _, _ = small
    res = fmu_agreement(c, 2, log=lambda *a: None)
    assert res["available"], res.get("reason")
    assert res["decision_mismatches"] == []
    assert res["largest_difference"] < 1e-8
    assert res["max_summary_difference"]["detection_time"] in (0.0,) or \
        res["max_summary_difference"]["detection_time"] < 1e-9


def test_worst_case_search(small, client, capsys):
    from fdf_fmu.campaign.worst_case import worst_case_search
    c, _, out, _ = small
    w = worst_case_search(c, client, log=lambda *a: None, progress=True)
    assert "worst case" in capsys.readouterr().err  # the progress bar
    for m in ("adaptive", "fixed"):
        ff = w["fault_free"][m]
        assert ff["grid_points"] == 2 * 6 * 2
        assert ff["refined"]["max_ratio"] >= ff["grid_worst"]["max_ratio"]
        assert 0.5 <= ff["refined"]["amplitude"] <= 1.5
    for s, r in w["smallest_degree"].items():
        grid = r["grid"]
        if r["smallest_z"] is not None:
            assert 0.01 <= r["smallest_z"] <= 0.3
            # every grid degree at or above the answer isolates in every seed
            assert all(g["isolated"] == 1.0 for g in grid if g["z"] >= r["smallest_z"] - 1e-12)
            if r["largest_failing_z"] is not None:
                assert r["largest_failing_z"] < r["smallest_z"]
    # the search finds something: a smallest degree bracketed by a failing one, refined
    # between two grid degrees
    found = [r for r in w["smallest_degree"].values()
             if r["smallest_z"] is not None and r["largest_failing_z"] is not None]
    assert found
    assert any(r["smallest_z"] not in [g["z"] for g in r["grid"]] or
               r["largest_failing_z"] not in [g["z"] for g in r["grid"]] for r in found)


def test_amplitude_refinement_flies_each_amplitude_once(monkeypatch):
    """Bounded Brent on a known peak; the best point is not flown again for its verdict."""
    from types import SimpleNamespace

    from fdf_fmu.campaign import worst_case as W
    from fdf_fmu.campaign.engine import _detector_key
    flown = []

    def fake_run_batch(scs, det):
        flown.extend(sc.amplitude for sc in scs)
        return [SimpleNamespace(summary={"max_ratio_fault_free": 1.2 - (sc.amplitude - 0.8) ** 2,
                                         "false_alarm": sc.amplitude > 0.7}) for sc in scs]
    monkeypatch.setattr(W, "run_batch", fake_run_batch)
    key = _detector_key(load_campaign(default_campaign_path()))
    r = W.refine_amplitude(key, "adaptive", "hard", 900000, [0.5, 1.5], 1.0, 0.005, 1.0, 0.01,
                           {"amplitude": 0.5, "max_ratio": 0.0})
    assert r["amplitude"] == pytest.approx(0.8, abs=2e-3) and r["false_alarm"] is True
    assert len(flown) == len(set(flown)) == r["evaluations"]


# ---------------------------------------------------------------- issue 10: report and --quiet
def test_html_report_renders_the_markdown_emphasis(small_report):
    from fdf_fmu.campaign.report import md_inline_html
    assert md_inline_html("a *false alarm* is **bad** <b>") == \
        "a <em>false alarm</em> is <strong>bad</strong> &lt;b&gt;"
    assert md_inline_html("2 * 3 * 4") == "2 * 3 * 4"  # products are not emphasis
    d, _ = small_report
    assert "*false alarm*" in (d / "report.md").read_text(encoding="utf-8")
    page = (d / "report.html").read_text(encoding="utf-8")
    assert "<em>false alarm</em>" in page and "*false alarm*" not in page


def test_quiet_campaign_still_prints_verdicts_and_report_path(small, client, tmp_path, capsys):
    import shutil
    c, f, out, _ = small
    copy = tmp_path / "resumed"
    shutil.copytree(out, copy)
    rc = campaign_main([str(f), "--out", str(copy), "--quiet", "--no-worst-case", "--fmu-sample", "0",
                        "--scheduler", client.scheduler.address])
    assert rc == 0
    err = capsys.readouterr().err
    assert "adaptive: false alarms" in err and "fixed: false alarms" in err
    assert f"report: {copy / 'report.html'}" in err
    assert "calibrated:" not in err  # no progress chatter


def test_scaled_down_campaign_gives_every_surface_its_share():
    """--runs 40 on the default campaign: the fault grid's surfaces, degrees and
    manoeuvres all get runs (the grid is larger than the group)."""
    c = load_campaign(default_campaign_path()).with_runs(40)
    faults = [sc for _, g, sc in c.scenarios() if g == "faults"]
    per_surface = pd.Series([s.fault_surface for s in faults]).value_counts()
    assert set(per_surface.index) == set(SURFACES)
    assert per_surface.max() - per_surface.min() <= 1
    assert {s.fault_degree for s in faults} == {0.05, 0.1, 0.2, 0.3, 0.5}
    assert len({s.manoeuvre for s in faults}) == 6


def test_stratified_cells_is_a_permutation_with_balanced_prefixes():
    import itertools
    from fdf_fmu.campaign.config import stratified_cells
    axes = [list("abcde"), [1, 2, 3, 4, 5], list("uvwxyz")]
    cells = stratified_cells(axes)
    assert sorted(cells) == sorted(itertools.product(*axes))
    for k in range(1, len(cells) + 1):
        for i, axis in enumerate(axes):
            counts = pd.Series([c[i] for c in cells[:k]]).value_counts().reindex(axis, fill_value=0)
            assert counts.max() - counts.min() <= 2, (k, i, counts.to_dict())


def test_too_few_runs_warn_about_empty_strata(tmp_path, capsys):
    from fdf_fmu.campaign.config import CampaignWarning
    c = load_campaign(_write(tmp_path, SMALL))
    with pytest.warns(CampaignWarning, match=r"group 'faults' 2 run\(s\).*fault_surface = rudder"):
        c.with_runs(3)


def _no_cluster(*args, **kwargs):
    raise AssertionError("a dask cluster or client was opened")


def test_resuming_a_finished_campaign_is_fast_and_reuses_the_checks(client, tmp_path, capsys,
                                                                     monkeypatch):
    """Second run of a finished campaign: no chunk, FMU sample or worst-case search is
    redone (their files are untouched) and no cluster is started."""
    text = SMALL[:SMALL.index("[worst_case]")] + """[worst_case]
manoeuvres = ["hard"]
seeds = [900000, 900001]
isolation_seeds = [910000, 910001]
degree_points = 2
refine_steps = 0
onset = 0.5
"""
    # 2 s flights, one threshold mode; the fault-free runs fly off the reference noise, so
    # the worst-case search starts its (serial, costly) amplitude refinement from its grid alone
    quick = {"runs = 24": "runs = 12", "duration = 3.0": "duration = 2.0", "[1.0, 1.5]": "[0.5, 1.0]",
             "runs = 9": "runs = 12",
             '["adaptive", "fixed"]': '["adaptive"]',
             'fault_surface = "none"': 'fault_surface = "none"\nnoise = 0.5'}
    for old, new in quick.items():
        assert old in text
        text = text.replace(old, new)
    f = _write(tmp_path, text, "quick.toml")
    copy = tmp_path / "finished"
    args = [str(f), "--out", str(copy), "--fmu-sample", "1", "--quiet"]
    assert campaign_main(args + ["--scheduler", client.scheduler.address]) == 0
    files = ["fmu_check.json", "worst_case.json", *(f"runs/{p.name}" for p in (copy / "runs").iterdir())]
    stamps = {n: (copy / n).stat().st_mtime_ns for n in files}
    assert len(stamps) == 2 + 3 + 2  # 3 calibrated and 2 zero_fa chunks
    capsys.readouterr()
    # no --scheduler, and no cluster or client may be opened: nothing is left to compute
    monkeypatch.setattr("fdf_fmu.campaign.engine.open_client", _no_cluster)
    assert campaign_main(args) == 0
    assert {n: (copy / n).stat().st_mtime_ns for n in stamps} == stamps
    err = capsys.readouterr().err
    assert "report:" in err and "adaptive: false alarms" in err
    # without the worst case the report differs: it is rewritten, the search is not redone
    before = (copy / "report.html").read_text(encoding="utf-8")
    assert campaign_main(args + ["--no-worst-case"]) == 0
    assert "Worst case" in before and "Worst case" not in (copy / "report.html").read_text(encoding="utf-8")
    assert (copy / "worst_case.json").stat().st_mtime_ns == stamps["worst_case.json"]


def test_scaled_down_campaign_scales_the_worst_case_search():
    full = load_campaign(default_campaign_path())
    small_c = full.with_runs(290)
    n_full = full.worst_case["seeds"][1] - full.worst_case["seeds"][0]
    n_small = small_c.worst_case["seeds"][1] - small_c.worst_case["seeds"][0]
    assert 2 <= n_small < n_full


# ---------------------------------------------------------------- realism factors (issue 11)
from fdf_fmu.campaign.config import campaign_from_dict  # noqa: E402

_BASE = {"name": "r", "seed": 5, "first_seed": 60000, "thresholds": ["adaptive"],
         "defaults": {"duration": 10.0}}


def _camp(**group):
    return campaign_from_dict({**_BASE, "group": [{"name": "g", "runs": 30, **group}]})


def test_realism_factors_left_off_fly_the_same_scenarios():
    plain = {"fault_surface": SURFACES, "fault_degree": [0.1, 0.3], "amplitude": {"uniform": [0.5, 1.0]},
             "manoeuvre": ["hard", "gentle"], "grid": ["fault_surface"]}
    off = {**plain, "second_fault_surface": "none", "second_fault_degree": 0.0,
           "second_fault_onset": "same", "actuator_lag": 0.0, "actuator_scale": 1.0,
           "measurement_delay": 0.0, "sensor_bias": 0.0, "turbulence_rms": 0.0}
    a, b = _camp(**plain).scenarios(), _camp(**off).scenarios()
    assert a == b
    from fdf_fmu.flight import Scenario
    dflt = Scenario()
    for _, _, sc in a:  # every effect at the Scenario's own "off" value
        for k in ("extra_faults", "actuator_lag", "actuator_scale", "measurement_delay",
                  "sensor_bias", "turbulence_rms"):
            assert getattr(sc, k) == getattr(dflt, k)


def test_second_fault_any_other_is_another_surface_with_the_same_onset():
    c = _camp(fault_surface=SURFACES, fault_degree=0.3, second_fault_surface="any_other",
              second_fault_degree={"uniform": [0.2, 0.5]}, grid=["fault_surface"])
    seconds = set()
    for _, _, sc in c.scenarios():
        (s2, z2, t2), = sc.extra_faults
        assert s2 in SURFACES and s2 != sc.fault_surface
        assert 0.2 <= z2 <= 0.5 and t2 == sc.fault_onset
        seconds.add((sc.fault_surface, s2))
    assert len(seconds) >= 10  # many pairs, not one
    own = _camp(fault_surface="rudder", fault_degree=0.3, second_fault_surface="right_aileron",
                second_fault_degree=0.2, second_fault_onset=7.5)
    assert all(sc.extra_faults == (("right_aileron", 0.2, 7.5),) for _, _, sc in own.scenarios())


def test_sensor_bias_is_a_fraction_of_the_bound_with_seeded_signs():
    c = _camp(fault_surface="none", sensor_bias=0.5)
    model = campaign_detector(c).model
    bound = np.asarray(model.sensor_bias_bound)
    signs = []
    for _, _, sc in c.scenarios():
        b = np.asarray(sc.sensor_bias)
        np.testing.assert_allclose(np.abs(b), 0.5 * bound, rtol=0, atol=0)
        signs.append(np.sign(b))
    signs = np.array(signs)
    assert (signs == 1).any() and (signs == -1).any()  # both signs on every output over runs
    assert ((signs == 1).any(axis=0) & (signs == -1).any(axis=0)).all()
    again = [sc.sensor_bias for _, _, sc in _camp(fault_surface="none", sensor_bias=0.5).scenarios()]
    assert again == [sc.sensor_bias for _, _, sc in c.scenarios()]


def test_actuator_scale_error_has_a_seeded_sign_per_actuator():
    """Each truth actuator's time scale is 1 ± e with its own seeded sign: both signs
    meet in one flight, every actuator sees both over the runs, and the same campaign
    draws the same."""
    c = load_campaign(default_campaign_path().parent / "actuator_error.toml")
    scales = np.array([sc.actuator_scale for _, _, sc in c.scenarios()])
    e = np.abs(scales - 1.0)
    assert scales.shape == (c.runs, 5)
    np.testing.assert_allclose(e, e[:, :1] * np.ones((1, 5)), rtol=0, atol=1e-15)
    assert e.max() <= 0.2 and e.min() >= 0
    up = scales > 1
    assert (up.any(axis=1) & (~up).any(axis=1)).mean() > 0.8  # mixed signs in a flight
    assert (up.any(axis=0) & (~up).any(axis=0)).all()
    again = load_campaign(default_campaign_path().parent / "actuator_error.toml").scenarios()
    assert np.array_equal(np.array([sc.actuator_scale for _, _, sc in again]), scales)
    # a stream of their own: the signs do not follow the biases' (drawn from [seed, 11])
    bias_up = np.array([np.asarray(sc.sensor_bias) > 0 for _, _, sc in c.scenarios()])
    assert abs(np.corrcoef(up.ravel(), bias_up.ravel())[0, 1]) < 0.15
    # the rows record the pattern's extremes and the scale farthest from 1
    from fdf_fmu.campaign.engine import _actuator_scale_columns
    assert _actuator_scale_columns((0.9, 1.1, 1.0)) == {
        "actuator_scale": 0.9, "actuator_scale_min": 0.9, "actuator_scale_max": 1.1}
    assert _actuator_scale_columns(1.0) == {
        "actuator_scale": 1.0, "actuator_scale_min": 1.0, "actuator_scale_max": 1.0}


def test_measurement_delay_per_output_and_effects_reach_the_scenario():
    c = _camp(fault_surface="none", measurement_delay={"alpha": 0.02, "beta": 0.01},
              actuator_lag=0.005, turbulence_rms=0.01)
    model = campaign_detector(c).model
    sc = c.scenarios()[0][2]
    expect = tuple(0.02 if n == "alpha" else 0.01 if n == "beta" else 0.0 for n in model.output_names)
    assert sc.measurement_delay == expect
    assert (sc.actuator_lag, sc.turbulence_rms) == (0.005, 0.01)
    one = _camp(fault_surface="none", measurement_delay=0.01).scenarios()[0][2]
    assert one.measurement_delay == 0.01
    declared = _camp(fault_surface="none", measurement_delay="declared").scenarios()[0][2]
    assert declared.measurement_delay == 0.0  # the packaged fighter declares no latency


@pytest.mark.parametrize("group, message", [
    ({"fault_surface": "rudder", "fault_degree": 0.2, "second_fault_surface": "rudder",
      "second_fault_degree": 0.2}, "can also be the first fault"),
    ({"fault_surface": "none", "second_fault_surface": "rudder", "second_fault_degree": 0.2},
     "needs a first fault"),
    ({"fault_surface": "rudder", "fault_degree": 0.2, "second_fault_surface": "right_aileron"},
     "damaged by nothing"),
    ({"fault_surface": "rudder", "fault_degree": 0.2, "second_fault_surface": "flap",
      "second_fault_degree": 0.2}, "unknown surface 'flap'"),
    ({"fault_surface": "rudder", "fault_degree": 0.2, "second_fault_surface": "right_aileron",
      "second_fault_degree": 1.5}, "must lie in [0, 1]"),
    ({"fault_surface": "rudder", "fault_degree": 0.2, "second_fault_surface": "right_aileron",
      "second_fault_degree": 0.2, "second_fault_onset": 12.0}, "not inside the flight"),
    ({"measurement_delay": 0.015}, "not a multiple of the step"),
    ({"measurement_delay": {"gamma": 0.01}}, "unknown output 'gamma'"),
    ({"measurement_delay": -0.01}, "must be seconds >= 0"),
    ({"actuator_scale": 1.2}, "inputs_are"),
    ({"actuator_scale": 0.0}, "must be > 0"),
    ({"actuator_scale_error": 0.1}, "inputs_are"),
    ({"actuator_scale_error": 1.0}, "a relative error in [0, 1)"),
    ({"sensor_bias": -0.5}, "must be >= 0"),
    ({"actuator_lag": "fast"}, "must be a finite number"),
    ({"second_fault_onset": "later", "fault_surface": "rudder", "fault_degree": 0.2},
     "or 'same'"),
])
def test_bad_realism_factors_are_rejected_naming_factor_and_value(group, message):
    with pytest.raises(CampaignError) as exc:
        _camp(**group)
    assert message in str(exc.value)


def test_packaged_realism_campaigns_load():
    for name in ("realism", "turbulence"):
        c = load_campaign(default_campaign_path().parent / f"{name}.toml")
        assert c.runs >= 200
    t = load_campaign(default_campaign_path().parent / "turbulence.toml")
    assert campaign_detector(t).settings.turbulence_rms > 0


def test_small_fault_campaigns_fly_the_same_flights_with_other_windows():
    folder = default_campaign_path().parent
    two, six = (load_campaign(folder / f) for f in ("small_faults.toml",
                                                   "small_faults_6s_window.toml"))
    a, b = two.scenarios(), six.scenarios()
    assert len(a) == len(b) == 840
    assert [(g, sc.seed, sc.fault_surface, sc.fault_degree, sc.uncertainty) for _, g, sc in a] \
        == [(g, sc.seed, sc.fault_surface, sc.fault_degree, sc.uncertainty) for _, g, sc in b]
    assert {sc.uncertainty for _, g, sc in a if g.endswith("matched")} == {0.0}
    s2, s6 = campaign_detector(two).settings, campaign_detector(six).settings
    assert (s2.diagnosis_window, s6.diagnosis_window) == (2.0, 6.0)
    assert s6.diagnosis_window_spacing == 0.3
    assert s6.diagnosis_threshold == s2.diagnosis_threshold  # the 2 s calibration, as said
    cal_seeds = set(s2.calibration["seeds"])
    assert not cal_seeds & {sc.seed for _, _, sc in a}


def _realism_rows():
    """Hand-made rows: two groups, with every case the tables count."""
    base = dict(stage="calibrated", threshold_mode="adaptive", numerical_failure=False,
                second_fault_surface="none", second_fault_degree=0.0, excitation_time=5.0,
                second_excitation_time=np.nan, false_alarm=False, false_mismatch=False,
                detected=True, correctly_isolated=True, all_damage_named=False,
                wrong_surface_valid=False, diagnosis=1, degree_1=np.nan, degree_std_1=np.nan,
                degree_status_1=0, degree_2=np.nan, degree_std_2=np.nan, degree_status_2=0,
                uncertainty=0.005, manoeuvre="hard", amplitude=1.0, fault_onset=5.0,
                duration=10.0, noise=1.0, isolation_time=5.3, actuator_lag=0.0,
                turbulence_rms=0.0, measurement_delay_max=0.0, sensor_bias_fraction=0.0)
    rows = [
        # group a: 2 fault-free (1 named, 1 mismatch), singles, a double
        dict(group="a", fault_surface="none", fault_degree=0.0, false_alarm=True, diagnosis=1,
             wrong_surface_valid=True, detected=False, correctly_isolated=False),
        dict(group="a", fault_surface="none", fault_degree=0.0, false_mismatch=True, diagnosis=4,
             detected=False, correctly_isolated=False),
        dict(group="a", fault_surface="rudder", fault_degree=0.2, degree_1=0.21, degree_std_1=0.004,
             degree_status_1=2),                                   # not covered: 0.01 > 2σ
        dict(group="a", fault_surface="rudder", fault_degree=0.3, degree_1=0.305, degree_std_1=0.004,
             degree_status_1=2),                                   # covered: 0.005 <= 2σ
        dict(group="a", fault_surface="rudder", fault_degree=0.3, detected=False,
             correctly_isolated=False, diagnosis=0),               # missed at 0.3
        dict(group="a", fault_surface="rudder", fault_degree=0.05, detected=True,
             correctly_isolated=False, diagnosis=3),
        dict(group="a", fault_surface="rudder", fault_degree=0.05, detected=False,
             correctly_isolated=False, diagnosis=0),
        dict(group="a", fault_surface="rudder", fault_degree=0.1, excitation_time=np.nan,
             detected=False, correctly_isolated=False, diagnosis=0),  # not excited
        dict(group="a", fault_surface="left_aileron", fault_degree=0.3, second_fault_surface="rudder",
             second_fault_degree=0.4, second_excitation_time=5.1, all_damage_named=True, diagnosis=2,
             correctly_isolated=False, degree_1=0.32, degree_std_1=0.01, degree_status_1=2,
             degree_2=0.46, degree_std_2=0.01, degree_status_2=2),  # both named, 2nd off by 0.06
        dict(group="a", fault_surface="left_aileron", fault_degree=0.3, second_fault_surface="rudder",
             second_fault_degree=0.4, second_excitation_time=5.1, all_damage_named=True, diagnosis=2,
             correctly_isolated=False, degree_1=0.28, degree_std_1=0.01, degree_status_1=1,
             degree_2=0.39, degree_std_2=0.01, degree_status_2=2),  # both named, both within
        dict(group="a", fault_surface="left_aileron", fault_degree=0.3, second_fault_surface="rudder",
             second_fault_degree=0.4, second_excitation_time=np.nan, diagnosis=1),  # 2nd not excited
        # group b: matched flights of one cell (uncertainty 0), estimates known
        *[dict(group="b", fault_surface="left_horizontal_tail", fault_degree=0.2, uncertainty=0.0,
               degree_1=z, degree_std_1=0.001, degree_status_1=2) for z in (0.199, 0.2, 0.201, 0.2, 0.2)],
        dict(group="b", fault_surface="none", fault_degree=0.0, diagnosis=0, detected=False,
             correctly_isolated=False),
    ]
    return pd.DataFrame([{**base, **r, "run_id": i} for i, r in enumerate(rows)])


def test_group_tables_match_counts_by_hand():
    df = _realism_rows()
    fa = M.group_false_alarm_table(df).set_index("group")
    assert fa.loc["a", ["fault_free_runs", "named", "mismatch"]].tolist() == [2, 1, 1]
    assert fa.loc["b", ["fault_free_runs", "named", "mismatch"]].tolist() == [1, 0, 0]
    single = M.group_single_fault_table(df).set_index("group")
    # a: excited singles with Z >= 0.2: 0.2, 0.3, 0.3 (one missed, not isolated)
    assert single.loc["a", ["runs_z_ge_0.2", "isolated", "runs_z_ge_0.3", "missed",
                            "not_excited"]].tolist() == [3, 2, 2, 1, 1]
    dbl = M.double_fault_table(df).set_index("group")
    assert dbl.loc["a", ["runs", "both_named", "degrees_within", "not_excited"]].tolist() == [2, 2, 1, 1]
    out = M.outcome_table(df).set_index("group")
    assert out.loc["a", ["runs", "wrong_surface_valid", "nominal", "single", "double", "ambiguous",
                         "mismatch"]].tolist() == [11, 1, 3, 4, 2, 1, 1]
    cov = M.coverage_table(df).set_index(["group", "surface"])
    # rudder in a: valid estimates 0.21 (|err| 0.01 > 0.008: not covered), 0.305 (covered),
    # 0.46 as a second fault (0.06 > 0.02: not), 0.39 (covered)
    assert cov.loc[("a", "rudder"), ["valid", "covered"]].tolist() == [4, 2]
    assert cov.loc[("a", "left_aileron"), ["estimates", "valid", "covered"]].tolist() == [2, 1, 0]
    # Clopper-Pearson, 2 of 4: the beta quantiles (scipy.stats.beta: 0.0676, 0.9324);
    # 0 of 1: [0, 1 - 0.025 ** 1] = [0, 0.975]
    np.testing.assert_allclose(cov.loc[("a", "rudder"), ["low95", "high95"]].tolist(),
                               [0.067585986, 0.932414014], rtol=1e-6)
    np.testing.assert_allclose(cov.loc[("a", "left_aileron"), ["low95", "high95"]].tolist(),
                               [0.0, 0.975], rtol=1e-12)
    cells = M.matched_cells(df)
    assert len(cells) == 1 and cells["runs"].iloc[0] == 5
    np.testing.assert_allclose(cells["empirical_std"].iloc[0], np.std([0.199, 0.2, 0.201, 0.2, 0.2], ddof=1))
    small = M.small_fault_table(df).set_index("group")
    assert small.loc["a", ["runs", "detected", "isolated", "false_alarms"]].tolist() == [2, 1, 0, 1]
    smallest = M.smallest_isolated_table(df).set_index(["group", "surface"])
    # rudder in a: 0.3 fails -> nothing from the top down is all isolated
    assert np.isnan(smallest.loc[("a", "rudder"), "smallest_z_isolated_in_all_seeds"])
    assert smallest.loc[("a", "rudder"), "largest_z_failing"] == 0.3
    assert smallest.loc[("b", "left_horizontal_tail"), "smallest_z_isolated_in_all_seeds"] == 0.2


def test_plant_fmu_start_values_carry_the_second_fault_and_delay_and_refuse_a_lag():
    from fdf_fmu.detector import load_detector
    from fdf_fmu.errors import ScenarioError
    from fdf_fmu.flight import Scenario
    from fdf_fmu.masters.record import plant_start_values
    model = load_detector(None).model
    sc = Scenario(fault_surface="rudder", fault_degree=0.3, fault_onset=4.0,
                  extra_faults=(("right_aileron", 0.2, 6.0),), measurement_delay=0.02)
    reals, ints = plant_start_values(sc, model, model)
    assert ints["fault_surface"] == model.input_index("rudder") + 1
    assert ints["fault2_surface"] == model.input_index("right_aileron") + 1
    assert (reals["fault2_degree"], reals["fault2_onset_time"]) == (0.2, 6.0)
    delays = [v for k, v in ints.items() if "delay" in k]
    assert delays == [2] * model.n_outputs
    for effect in ({"actuator_lag": 0.005}, {"turbulence_rms": 0.01}):
        with pytest.raises(ScenarioError, match=next(iter(effect))):
            plant_start_values(Scenario(**effect), model, model)


def test_verdict_line_bins_degrees_drawn_from_a_range():
    """The verdict line names each flown degree of a grid, and bins degrees drawn from a
    range without losing a run: the binned counts add up to the flown ones."""
    from fdf_fmu.campaign.cli import _missed_text
    grid = {0.05: {"missed": 3, "excited": 10}, 0.2: {"missed": 0, "excited": 9}}
    assert _missed_text(grid) == "Z=0.05: 3/10, Z=0.2: 0/9"
    rng = np.random.default_rng(3)
    drawn = {float(z): {"missed": int(rng.integers(0, 2)), "excited": 1}
             for z in np.r_[rng.uniform(0.2, 0.5, 40), 0.05, 1.0]}
    text = _missed_text(drawn)
    parts = re.findall(r": (\d+)/(\d+)", text)
    assert sum(int(m) for m, _ in parts) == sum(v["missed"] for v in drawn.values())
    assert sum(int(n) for _, n in parts) == len(drawn)
    assert text.startswith("Z in [0.05, 0.1): ") and re.search(r"Z in \[0\.5, 1\]: \d/1$", text)


def test_physical_limit_table_compares_each_run_with_its_own_bound():
    """Three Z = 0.05 runs of the small-fault campaign, one of them unexcited: the table
    takes the two excited ones, each bound over its own flight and its own diagnosis
    window from the excitation time, and the shares count the runs whose 4σ is below Z."""
    from fdf_fmu.campaign.engine import campaign_detector
    from fdf_fmu.campaign.report import physical_limit_table
    from fdf_fmu.flight.information import scenario_degree_bound
    c = load_campaign(default_campaign_path().parent / "small_faults.toml")
    det = campaign_detector(c)
    picked = [(rid, g, sc) for rid, g, sc in c.scenarios()
              if g == "single-uncertain" and sc.fault_degree == 0.05
              and sc.manoeuvre in ("gentle", "hard")][:4]
    end = (picked[3][2].steps - 1) * picked[3][2].step_size
    # excited 0.5 s after the onset; never; at the onset; 3 samples before the end (the
    # window clipped there holds almost nothing)
    times = (picked[0][2].fault_onset + 0.5, np.nan, picked[2][2].fault_onset, end - 0.03)
    rows = [dict(run_id=rid, group=g, fault_surface=sc.fault_surface, fault_degree=0.05,
                 second_fault_surface="none", uncertainty=sc.uncertainty, detected=det_,
                 excitation_time=t_exc, numerical_failure=False, diagnosis=1)
            for (rid, g, sc), det_, t_exc in zip(picked, (True, True, False, True), times)]
    tab = physical_limit_table(pd.DataFrame(rows), c).set_index("group").loc["single-uncertain"]
    assert tab["runs"] == 3 and tab["detection_probability"] == pytest.approx(2 / 3)
    win, flt = [], []
    for (_, _, sc), r in zip([picked[0], picked[2], picked[3]], [rows[0], rows[2], rows[3]]):
        t0 = r["excitation_time"]
        b = scenario_degree_bound(sc, det, t_start=t0,
                                  t_end=min(t0 + det.settings.diagnosis_window, end),
                                  nuisances=("initial_state",), model_uncertainty=0.005)
        flight = scenario_degree_bound(sc, det, t_start=0.0, model_uncertainty=0.005)
        win.append(4 * b.std[0])
        flt.append(4 * flight.std[0])
        assert 4 * b.std[0] > 4 * flight.std[0]  # a window knows less than the flight
    assert win[2] > 0.5 and max(win[:2]) < 0.05  # the clipped window sees no Z = 0.05
    assert tab["median_z_min_window_uncertain"] == pytest.approx(np.median(win), rel=1e-12)
    assert tab["median_z_min_flight_uncertain"] == pytest.approx(np.median(flt), rel=1e-12)
    assert tab["limit_window_uncertain"] == pytest.approx(2 / 3)
    assert tab["limit_flight_uncertain"] == 1.0
    assert tab["median_z_min_window_uncertain"] > tab["median_z_min_window_matched"]
    assert tab["median_z_min_flight_uncertain"] > tab["median_z_min_flight_matched"]
    # these flights have no bias: a bias-robust diagnosis gives up the biases' information
    robust = [4 * scenario_degree_bound(
        sc, det, t_start=r["excitation_time"],
        t_end=min(r["excitation_time"] + det.settings.diagnosis_window, end),
        nuisances=("initial_state", "sensor_bias"), model_uncertainty=0.005).std[0]
        for (_, _, sc), r in zip([picked[0], picked[2], picked[3]], [rows[0], rows[2], rows[3]])]
    assert all(b > w for b, w in zip(robust, win))
    assert tab["median_z_min_window_bias_robust"] == pytest.approx(np.median(robust), rel=1e-12)


def test_a_manoeuvre_that_does_not_fit_the_model_is_refused_at_load():
    """The fighter's role-based doublets need its surfaces: on the F-16 lateral model the
    campaign is refused when it is read, naming the manoeuvre and the model, not in a
    worker after the runs began."""
    data = {**_BASE, "group": [{"name": "g", "runs": 10, "fault_surface": "none",
                                "manoeuvre": ["hard", "roll_doublet"]}]}
    with pytest.raises(CampaignError) as exc:
        campaign_from_dict(data, model="f16_lateral_502fts")
    assert "'roll_doublet' does not fit the campaign's model" in str(exc.value)
    assert "right_horizontal_tail" in str(exc.value)
    ok = {**_BASE, "group": [{"name": "g", "runs": 10, "fault_surface": "none",
                              "manoeuvre": ["hard", "gentle"]}]}
    assert campaign_from_dict(ok, model="f16_lateral_502fts").runs == 10


def test_the_worst_case_search_flies_only_manoeuvres_that_fit_the_model():
    """By default it searches the manoeuvres that can drive the model; one named that
    cannot is refused when the campaign is read."""
    data = {**_BASE, "group": [{"name": "g", "runs": 10, "fault_surface": "none",
                                "manoeuvre": "hard"}]}
    c = campaign_from_dict(data, model="f16_lateral_502fts")
    # not the fighter: the manoeuvres generated from the model, scaled to its envelope
    assert c.worst_case["manoeuvres"] == ["schroeder", "doublet", "3211"]
    assert c.worst_case["isolation_manoeuvre"] == "schroeder"
    bad = {**data, "worst_case": {"manoeuvres": ["hard", "pitch_doublet"]}}
    with pytest.raises(CampaignError) as exc:
        campaign_from_dict(bad, model="f16_lateral_502fts")
    assert "worst_case.manoeuvres" in str(exc.value) and "'pitch_doublet'" in str(exc.value)
    from fdf_fmu.manoeuvres import MANOEUVRES
    assert campaign_from_dict(data).worst_case["manoeuvres"] == list(MANOEUVRES)  # fighter


def test_a_campaign_flies_manoeuvres_generated_from_its_model():
    """Another aircraft's campaign names the generated manoeuvres (a group of surfaces
    too); they fly what the model generates, and a group naming no input is refused at
    load, naming it."""
    from fdf_fmu.flight.scenario import scenario_inputs
    from fdf_fmu.manoeuvres import model_manoeuvre
    from fdf_fmu.model import load_model
    f16 = load_model("f16_lateral_502fts")
    data = {**_BASE, "group": [{"name": "g", "runs": 4, "fault_surface": "none",
                                "manoeuvre": ["schroeder", "doublet:aileron"],
                                "amplitude": 0.5, "grid": ["manoeuvre"]}]}
    c = campaign_from_dict(data, model="f16_lateral_502fts")
    seen = set()
    for _, _, sc in c.scenarios():
        t, U = scenario_inputs(sc, f16)
        kind, _, group = sc.manoeuvre.partition(":")
        ref, _ = model_manoeuvre(f16, {"schroeder": "multisine"}.get(kind, kind), t,
                                 group=group or None)
        assert np.array_equal(U, 0.5 * ref)
        seen.add(sc.manoeuvre)
    assert seen == {"schroeder", "doublet:aileron"}
    bad = {**data, "group": [{**data["group"][0], "manoeuvre": "doublet:elevator"}]}
    with pytest.raises(CampaignError, match=r"\['elevator'\], which are not inputs"):
        campaign_from_dict(bad, model="f16_lateral_502fts")


def test_the_f16_campaign_flies_what_its_header_says():
    """models/campaigns/f16.toml: the packaged F-16 and its detector, the generated
    manoeuvres, faults on the Schroeder multisine (the doublet and 3-2-1-1 are over
    when a fault could start), seeds of its own clear of the calibration's."""
    from fdf_fmu.calibration import CALIBRATION_SEEDS
    from fdf_fmu.campaign.engine import campaign_detector
    from fdf_fmu.detector import load_detector
    from fdf_fmu.flight.scenario import scenario_inputs
    from fdf_fmu.model import load_model
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent / "models"
    c = load_campaign(root / "campaigns" / "f16.toml")
    det = campaign_detector(c)
    packaged = load_detector("f16_lateral_502fts")
    assert det.model.name == "f16_lateral_502fts"
    assert det.settings.to_dict() == packaged.settings.to_dict()
    assert {g.name: g.runs for g in c.groups} == {"fault-free": 150, "single": 60, "double": 60}
    runs = c.scenarios()
    seeds = [sc.seed for _, _, sc in runs]
    assert len(set(seeds)) == len(seeds) and min(seeds) == 400000 and max(seeds) < 410000
    assert not set(seeds) & set(CALIBRATION_SEEDS)
    f16 = load_model("f16_lateral_502fts")
    manoeuvres = set()
    for _, group, sc in runs:
        manoeuvres.add((group, sc.manoeuvre))
        assert sc.uncertainty == 0.005 and sc.noise == 1.0 and 0.25 <= sc.amplitude <= 1.0
        if group == "fault-free":
            assert sc.fault_surface is None
            continue
        t, U = scenario_inputs(sc, f16)
        after = t >= sc.fault_onset
        surfaces = [sc.fault_surface] + [f[0] for f in sc.extra_faults]
        for s in surfaces:  # every damaged surface moves after the onset
            assert np.abs(U[after, f16.input_index(s)]).max() > 0.05 * sc.amplitude
        if group == "double":
            assert sorted(surfaces) == ["aileron", "rudder"]
            assert sc.extra_faults[0][2] == sc.fault_onset
            assert all(0.2 <= z <= 0.5 for z in (sc.fault_degree, sc.extra_faults[0][1]))
    assert manoeuvres == {("fault-free", m) for m in ("schroeder", "doublet", "3211")} | {
        ("single", "schroeder"), ("double", "schroeder")}
    # what the header says of the pulses: over by the earliest onset (3 s) but for 0.1 s
    t = np.arange(1500) * 0.01
    from fdf_fmu.manoeuvres import manoeuvre_commands
    for name in ("doublet", "3211"):
        U, _ = manoeuvre_commands(f16, name, t)
        assert not np.any(U[t >= 3.1])


def test_the_f16_sequential_campaign_flies_a_second_fault_after_the_first():
    """models/campaigns/f16_sequential.toml: every flight a double whose second onset is
    3-9 s after the first, on seeds of its own."""
    from pathlib import Path
    c = load_campaign(Path(__file__).resolve().parent.parent / "models" / "campaigns"
                      / "f16_sequential.toml")
    runs = c.scenarios()
    seeds = [sc.seed for _, _, sc in runs]
    assert len(runs) == 60 and min(seeds) == 410000 and max(seeds) < 420000
    for _, group, sc in runs:
        (second, z2, onset2), = sc.extra_faults
        assert group == "double" and {sc.fault_surface, second} == {"aileron", "rudder"}
        assert 3.0 <= onset2 - sc.fault_onset <= 9.0 and 0.2 <= z2 <= 0.5


def test_the_transport_campaigns_fly_the_same_flights_with_two_windows():
    """models/campaigns/transport.toml and transport_2s_window.toml: the same flights on
    the trial's slow transport, with the detector a new detector gets (its window the
    rule's choice, longer than 2 s, and calibration seeds to match) against the packaged
    2 s window; seeds of their own, clear of the calibration's."""
    from dataclasses import replace
    from pathlib import Path
    from fdf_fmu.calibration import calibration_seeds
    from fdf_fmu.diagnosis_window import choose_diagnosis_window
    root = Path(__file__).resolve().parent.parent / "models" / "campaigns"
    chosen, short = (load_campaign(root / f) for f in ("transport.toml",
                                                         "transport_2s_window.toml"))
    flights = lambda c: [(g, replace(sc, name="")) for _, g, sc in c.scenarios()]
    assert flights(chosen) == flights(short)
    assert {g.name: g.runs for g in chosen.groups} == {"fault-free": 240, "single": 144,
                                                       "double": 48}
    seeds = [sc.seed for _, _, sc in chosen.scenarios()]
    assert len(set(seeds)) == len(seeds) and 420000 <= min(seeds) and max(seeds) < 430000
    det, det2 = campaign_detector(chosen), campaign_detector(short)
    choice = choose_diagnosis_window(det.model, det.bank.surfaces, det.settings.output_noise_std)
    assert det.settings.diagnosis_window == choice.window > det2.settings.diagnosis_window == 2.0
    for d in (det, det2):
        cal = d.settings.calibration
        assert cal["seeds"] == list(calibration_seeds(d.settings.diagnosis_window))
        assert not set(seeds) & set(cal["seeds"])
    assert det2.bank.to_dict() == det.bank.to_dict()


def test_the_bias_fraction_of_an_output_without_a_bound_is_not_nan():
    """An output in m/s has no default bias bound (0): no bias on it counts 0, a bias on
    it is beyond its bound (inf); before, 0 / 0 made the column nan with a warning."""
    from fdf_fmu.campaign.engine import sensor_bias_fraction
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert sensor_bias_fraction([0.004, 0.0], [0.0087, 0.0]) == pytest.approx(0.004 / 0.0087)
        assert sensor_bias_fraction([0.0, 0.0], [0.0087, 0.0]) == 0.0
        assert sensor_bias_fraction([0.0, 0.3], [0.0087, 0.0]) == np.inf
        assert sensor_bias_fraction(0.0, [0.0087, 0.0]) == 0.0
