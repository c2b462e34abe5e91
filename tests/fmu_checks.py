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


# the C glue's serialised state (fmi2_glue.c): magic, version (2 × uint32), payload size,
# FNV-1a digest of the payload (2 × uint64), GUID (64 bytes), then the payload
_DIGEST_AT, _PAYLOAD_AT = 16, 88


def fnv1a64(data: bytes) -> int:
    """FNV-1a, 64 bits, written here from its definition (not from the C)."""
    d = 0xcbf29ce484222325
    for b in data:
        d = ((d ^ b) * 0x100000001b3) & 0xFFFFFFFFFFFFFFFF
    return d


def resealed(blob: bytes) -> bytes:
    """A C FMU's serialised state with its digest recomputed: what a deliberate forger
    would send, so that the checks behind the digest are the ones under test."""
    blob = bytes(blob)
    digest = fnv1a64(blob[_PAYLOAD_AT:]).to_bytes(8, "little")
    return blob[:_DIGEST_AT] + digest + blob[_DIGEST_AT + 8:]


#: a rig's clock time (a Unix epoch in seconds) as a start time
CLOCK_TIME = 1.7e9


def assert_continuity_at_clock_time(path, step: float) -> None:
    """From :data:`CLOCK_TIME` on, communication points computed as ``t0 + k h`` (a few
    ulps from the FMU's own ``t + h``) step; a repeated one, or one a second back, is
    refused naming where the last step ended, and nothing is stepped by it."""
    from fdf_fmu.masters.fmpy_host import OK, FmuInstance
    for wrong in (0.0, -1.0):
        inst = FmuInstance(path, "clock")
        try:
            inst.initialize(CLOCK_TIME)
            for k in range(300):
                assert inst.status("doStep", CLOCK_TIME + k * step, step) == OK, inst.log_text()
            end = CLOCK_TIME + 299 * step + step
            assert inst.status("doStep", CLOCK_TIME + 299 * step + wrong, step) != OK
            assert "continue from the last step" in inst.log_text(), inst.log_text()
            assert repr(end) in inst.log_text() or f"{end:.17g}" in inst.log_text()
        finally:
            inst.close()


def assert_outputs_current_follows_the_samples(path, step: float, unzipped=None) -> None:
    """``outputs_current``: false before the first step, true after a sample was used,
    false while a refused sample (NaN) or a refused step (a communication point that does
    not continue) holds the outputs, true again after the next sample, and false once
    the instance is in the error state, whatever call put it there (an unknown value
    reference read)."""
    import math
    from fdf_fmu.masters.fmpy_host import FmuInstance
    inst = FmuInstance(path, "current", unzipped=unzipped)
    try:
        inst.initialize(0.0)
        flag = {"Boolean": [inst.variables["outputs_current"]]}
        current = lambda: bool(inst.read(flag)["outputs_current"])  # noqa: E731
        y = [inst.vr[v.name] for v in inst.md.modelVariables if v.name.startswith("y[")]
        assert current() is False
        seen = []
        for k, sample in enumerate((0.0, math.nan, 0.0, 0.0)):
            inst.call("setReal", y, [sample] * len(y))
            inst.status("doStep", k * step, step)
            seen.append(current())
        assert seen == [True, False, True, True], seen
        inst.status("doStep", 100.0, step)  # refused: the error state (native) or held
        assert current() is False
    finally:
        inst.close()
    inst = FmuInstance(path, "current", unzipped=unzipped)
    try:
        inst.initialize(0.0)
        flag = {"Boolean": [inst.variables["outputs_current"]]}
        inst.status("doStep", 0.0, step)
        assert bool(inst.read(flag)["outputs_current"]) is True
        inst.status("getReal", [4294967216])  # refused: the error state
        assert bool(inst.read(flag)["outputs_current"]) is False
    finally:
        inst.close()
