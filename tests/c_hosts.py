"""Compiling the plain-C test masters of ``tests/c_host`` (one place for the compiler
command the plant, importer and hardening tests share)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import fmpy

from fdf_fmu.fmu.plant import WIN64_COMPILER

C_HOST = Path(__file__).resolve().parent / "c_host"
#: fmpy's copy of the FMI 2.0 headers, which the masters include.
FMPY_C = Path(os.path.dirname(fmpy.__file__)) / "c-code"


def compile_c_host(source: str, out: Path, flags=("-O2",), *, win64: bool = False) -> Path:
    """Compile ``tests/c_host/<source>`` to ``out`` with gcc (or the mingw-w64 gcc for
    win64) at C99 with warnings on; raises CalledProcessError when it does not build."""
    compiler, link = (WIN64_COMPILER, "-static-libgcc") if win64 else ("gcc", "-ldl")
    subprocess.run([compiler, "-std=c99", "-Wall", f"-I{FMPY_C}", *flags,
                    str(C_HOST / source), link, "-o", str(out)],
                   check=True, capture_output=True, text=True)
    return out
