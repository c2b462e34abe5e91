"""The FMU checker of fmu-manipulation-toolbox (``fmutool -check``), run in a subprocess
of this interpreter, so it is found whether or not the venv's bin is on PATH."""

from __future__ import annotations

import subprocess
import sys

import pytest


def fmutool_check(path) -> str:
    """Run ``fmutool -input path -check``; skip when the toolbox is not installed, fail
    unless it exits 0 and finds the FMU compliant with no semantic error.  Returns its
    output."""
    pytest.importorskip("fmu_manipulation_toolbox",
                        reason="fmu-manipulation-toolbox (fmutool) is not installed")
    proc = subprocess.run(
        [sys.executable, "-c",
         "import sys; from fmu_manipulation_toolbox.cli.fmutool import fmutool; "
         "sys.exit(fmutool())", "-input", str(path), "-check"],
        capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "compliant with FMI-2.0" in out and "No semantic error" in out, out
    assert "ERROR" not in out, out
    return out
