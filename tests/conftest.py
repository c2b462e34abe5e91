"""Shared fixtures: the default model and detector, loaded once."""

import os

# One BLAS thread per test process, set before numpy loads OpenBLAS: the kernel's
# matrices are tiny, and with one pytest-xdist worker per core the extra threads only
# spin against the other workers (benchmarks/bench_blas_threads.py measures it).  The
# subprocesses the tests start inherit it.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from fdf_fmu.detector import load_detector  # noqa: E402
from fdf_fmu.model import load_model  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _isolated_user_detectors(tmp_path_factory):
    """Detectors a developer calibrated into the user folder must not replace the packaged
    ones in the tests: the user folder is a fresh temporary one."""
    import os
    old = os.environ.get("FDF_FMU_HOME")
    os.environ["FDF_FMU_HOME"] = str(tmp_path_factory.mktemp("fdf_fmu_home"))
    yield
    if old is None:
        os.environ.pop("FDF_FMU_HOME", None)
    else:
        os.environ["FDF_FMU_HOME"] = old


@pytest.fixture(scope="session")
def fighter():
    return load_model()


@pytest.fixture(scope="session")
def detector():
    return load_detector()


@pytest.fixture(scope="session")
def fmus(detector, tmp_path_factory):
    """The plant and filter FMUs of the default detector at h = 0.01, built once."""
    pytest.importorskip("fmpy")
    pytest.importorskip("pythonfmu")
    from fdf_fmu.masters.fmpy_master import build_fmus
    return build_fmus(detector, 0.01, tmp_path_factory.mktemp("dist"))


def angle_to_subspace(v, S):
    """Angle (rad) between vector v and the column space of S."""
    Q = np.linalg.qr(np.atleast_2d(S.T).T)[0]
    nv = np.linalg.norm(v)
    if nv == 0:
        return 0.0
    inside = np.linalg.norm(Q.T @ v)
    return float(np.arctan2(np.linalg.norm(v - Q @ (Q.T @ v)), inside))
