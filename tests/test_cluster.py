"""A campaign on an external dask cluster: a ``dask scheduler`` and two ``dask worker``
processes started here as real, separate processes on localhost, the campaign run with
``--scheduler tcp://127.0.0.1:PORT``, its rows compared with the same campaign on a local
cluster row for row, and the processes shut down cleanly."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("distributed", reason="dask.distributed is not installed")

from fdf_fmu.campaign.cli import main as campaign_main  # noqa: E402
from fdf_fmu.campaign.engine import load_runs  # noqa: E402

TINY = """
name = "tiny"
seed = 5
first_seed = 81000
chunk_size = 4
thresholds = ["adaptive"]
fmu_sample = 0
[defaults]
duration = 3.0
step_size = 0.01
noise = 1.0
uncertainty = 0.005
fault_onset = 1.0
amplitude = 1.0
[[group]]
name = "fault-free"
runs = 4
fault_surface = "none"
manoeuvre = ["gentle", "hard"]
grid = ["manoeuvre"]
[[group]]
name = "faults"
runs = 8
fault_surface = ["left_horizontal_tail", "right_aileron"]
fault_degree = [0.3]
manoeuvre = ["hard", "roll_doublet"]
grid = ["fault_surface", "manoeuvre"]
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_workers(address: str, n: int, timeout: float = 90.0) -> None:
    from dask.distributed import Client
    with Client(address, timeout="30s") as c:
        c.wait_for_workers(n, timeout=timeout)


@pytest.fixture()
def external_cluster(tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    logs = [open(tmp_path / f"{name}.log", "w") for name in ("scheduler", "w1", "w2")]
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"],
                              stdout=logs[0], stderr=subprocess.STDOUT, env=env, cwd=tmp_path)]
    try:
        time.sleep(1.0)
        for k in (1, 2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
                 "--nworkers", "1", "--no-dashboard"],
                stdout=logs[k], stderr=subprocess.STDOUT, env=env, cwd=tmp_path))
        _wait_for_workers(address, 2)
        yield address, procs
    finally:
        for p in reversed(procs):  # workers first, then the scheduler
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in logs:
            f.close()


def test_campaign_on_an_external_cluster_matches_the_local_one(tmp_path, external_cluster):
    address, procs = external_cluster
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY, encoding="utf-8")
    common = [str(spec), "--no-worst-case", "--no-report", "--quiet", "--fmu-sample", "0"]
    assert campaign_main(common + ["--scheduler", address, "--out", str(tmp_path / "ext")]) == 0
    assert campaign_main(common + ["--workers", "2", "--out", str(tmp_path / "loc")]) == 0
    ext, loc = load_runs(tmp_path / "ext"), load_runs(tmp_path / "loc")
    assert len(ext) == len(loc) and (ext.stage == "calibrated").sum() == 12
    timing = [c for c in ext.columns if "seconds" in c or c.endswith("_wall")]
    key = ["run_id", "threshold_mode", "stage"]
    a = ext.drop(columns=timing).sort_values(key).reset_index(drop=True)
    b = loc.drop(columns=timing).sort_values(key).reset_index(drop=True)
    pd.testing.assert_frame_equal(a, b)
    # the external cluster is still whole after the campaign: both workers known to it
    from dask.distributed import Client
    with Client(address, timeout="30s") as c:
        assert len(c.scheduler_info()["workers"]) == 2
    assert all(p.poll() is None for p in procs)
