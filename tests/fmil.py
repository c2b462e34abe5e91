"""FMI Library (FMIL) for the importer tests: built once per machine from the bundled
source in ``<repo>/../shared/third_party`` with its ``build-fmil.sh``.

The install goes to ``<system temp dir>/fdf-fmu-fmil-<first 16 hex digits of the
tarball's SHA-256>``: keyed by the tarball, so a new snapshot builds afresh and every
test session (and every worktree) on the machine reuses a finished build.  A lock file
beside it serialises concurrent sessions; the build goes to a scratch folder that is
renamed into place only when complete, so a killed build is never mistaken for one.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

#: ``<repo>/../shared/third_party`` (CI puts a copy of ``shared`` beside the clone).
THIRD_PARTY = Path(__file__).resolve().parents[1].parent / "shared" / "third_party"


class Unavailable(Exception):
    """FMIL cannot be built here; the message is the skip reason."""


def _tarball() -> Path:
    script = THIRD_PARTY / "build-fmil.sh"
    tarballs = sorted(THIRD_PARTY.glob("fmi-library-*.tar.gz"))
    if not script.is_file() or not tarballs:
        raise Unavailable(f"the FMI Library sources are not at {THIRD_PARTY} "
                          "(../shared/third_party beside the repository)")
    return tarballs[-1]


def install_prefix() -> Path:
    """Where FMIL is (or will be) installed for the bundled tarball."""
    digest = hashlib.sha256(_tarball().read_bytes()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"fdf-fmu-fmil-{digest}"


def _complete(prefix: Path) -> bool:
    return ((prefix / "lib" / "libfmilib_shared.so").is_file()
            and (prefix / "include" / "fmilib.h").is_file())


def fmil_install(timeout: float = 900.0) -> Path:
    """Build FMIL unless a finished build exists; return its install prefix.

    Raises
    ------
    Unavailable
        No sources beside the repository, no cmake/make/C compiler, or the build failed
        (with its message).
    """
    prefix = install_prefix()
    if _complete(prefix):
        return prefix
    for tool in ("cmake", "make", "cc"):
        if shutil.which(tool) is None:
            raise Unavailable(f"{tool} is not installed: building the FMI Library needs "
                              "cmake, make and a C compiler (apt-get install cmake)")
    with open(str(prefix) + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if _complete(prefix):  # another session finished it while we waited
            return prefix
        scratch = Path(f"{prefix}.build-{os.getpid()}")
        shutil.rmtree(scratch, ignore_errors=True)
        proc = subprocess.run(["bash", str(THIRD_PARTY / "build-fmil.sh"), str(scratch)],
                              capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0 or not _complete(scratch):
            shutil.rmtree(scratch, ignore_errors=True)
            raise Unavailable(f"building the FMI Library failed: {proc.stderr.strip()[-2000:]}")
        shutil.rmtree(prefix, ignore_errors=True)
        os.rename(scratch, prefix)
    return prefix


def compile_host(source: Path, output: Path, prefix: Path) -> Path:
    """Compile a C host against FMIL (rpath to its lib folder); return the executable."""
    subprocess.run(["cc", "-std=c99", "-O2", "-Wall", "-Wextra",
                    f"-isystem{prefix / 'include'}", str(source), f"-L{prefix / 'lib'}",
                    "-lfmilib_shared", "-ldl", f"-Wl,-rpath,{prefix / 'lib'}", "-o",
                    str(output)], check=True, capture_output=True, text=True)
    return output
