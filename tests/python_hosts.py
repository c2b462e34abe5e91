"""A Python FMI host script run in its own process, as the pythonfmu FMU's users run it.

The script prints one JSON line as its last act, after ``fmi2FreeInstance``.  A process
that then dies of glibc's heap-corruption abort during interpreter teardown has given its
answer: that is pythonfmu's known exit crash (NTNU-IHB/PythonFMU #228, "free(): corrupted
unsorted chunks" after a finished simulation; the README states it).  It is rare here (0 in
about 300 runs on an idle machine, once in a CI run of the suite's 25 such processes), so
the tests check the answer and then report the crash as an expected failure, never as a
pass; any other death fails the test.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
from dataclasses import dataclass

import pytest

_GLIBC_HEAP_ABORT = re.compile(r"corrupted|free\(\): |double free")


@dataclass(frozen=True)
class HostRun:
    result: dict
    exit_crash: str | None  # pythonfmu's teardown abort, when it happened


def run_python_host(cmd, **kwargs) -> HostRun:
    """Run ``cmd`` (a Python host script); its last stdout line is its JSON result."""
    run = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    lines = run.stdout.strip().splitlines()
    answered = bool(lines) and lines[-1].startswith("{")
    if run.returncode == 0:
        assert answered, f"the host printed no result: {run.stdout[-2000:]} {run.stderr[-2000:]}"
        return HostRun(json.loads(lines[-1]), None)
    at_exit = (answered and run.returncode == -signal.SIGABRT
               and _GLIBC_HEAP_ABORT.search(run.stderr) is not None)
    assert at_exit, f"the host process died ({run.returncode}): {run.stderr[-3000:]}"
    return HostRun(json.loads(lines[-1]), run.stderr.strip()[-300:])


def report_exit_crash(run: HostRun) -> None:
    """Call after every check of ``run.result`` has passed."""
    if run.exit_crash is not None:
        pytest.xfail("the answer was right, then the host aborted at exit (pythonfmu #228): "
                     + run.exit_crash)
