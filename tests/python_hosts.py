"""A Python FMI host script run in its own process, as the pythonfmu FMU's users run it.

The script prints one JSON line as its last act, after ``fmi2FreeInstance``.  A process
that then dies of glibc's heap-corruption abort during interpreter teardown has given its
answer: that is pythonfmu's known exit crash (NTNU-IHB/PythonFMU #228, "free(): corrupted
unsorted chunks" after a finished simulation; the README states it).  It is rare (0 in 312
runs of one host on an idle machine; once in each of two loaded runs of the suite's 25 such
processes).  So
such a run is flown once more: a clean second run is the answer, checked as any other, and
the crash is then reported as an expected failure, never as a pass.  A crash that repeats
(a real corruption), another message or any other death fails the test.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
from dataclasses import dataclass

import pytest

#: glibc's two messages of pythonfmu #228's teardown abort.
_EXIT_CRASH = re.compile(r"corrupted unsorted chunks|corrupted double-linked list")


@dataclass(frozen=True)
class HostRun:
    result: dict
    exit_crash: str | None  # pythonfmu's teardown abort of a first run, when it happened


def _answer(run) -> dict | None:
    lines = run.stdout.strip().splitlines()
    return json.loads(lines[-1]) if lines and lines[-1].startswith("{") else None


def _died(run) -> str:
    return f"the host process died ({run.returncode}): {run.stderr[-3000:]}"


def run_python_host(cmd, **kwargs) -> HostRun:
    """Run ``cmd`` (a Python host script); its last stdout line is its JSON result."""
    run = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if run.returncode == 0:
        answer = _answer(run)
        assert answer is not None, f"the host printed no result: {run.stdout[-2000:]}"
        return HostRun(answer, None)
    at_exit = (_answer(run) is not None and run.returncode == -signal.SIGABRT
               and _EXIT_CRASH.search(run.stderr) is not None)
    assert at_exit, _died(run)
    again = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    assert again.returncode == 0 and _answer(again) is not None, \
        "the exit crash repeated: " + _died(again)
    return HostRun(_answer(again), run.stderr.strip()[-300:])


def report_exit_crash(run: HostRun) -> None:
    """Call after every check of ``run.result`` has passed."""
    if run.exit_crash is not None:
        pytest.xfail("the answer was right, but the first run aborted at exit "
                     "(pythonfmu #228): " + run.exit_crash)
