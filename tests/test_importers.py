"""The C plant FMU in importers other than fmpy, and its binaries under memory checkers.

* win64: the cross-compiled DLL imports only the C runtime and KERNEL32 and exports
  every FMI 2.0 function; run under wine by the plain C host it prints what the linux64
  binary prints;
* sources: ``sources/`` alone (``-Isources``, no other include path) rebuilds a binary
  that gives the shipped binary's outputs;
* FMI Library: a C master on FMIL (``tests/c_host/fmil_host.c``) gives fmpy's results;
* valgrind memcheck and ASan + UBSan over whole life cycles (``cycles_host.c``);
* cross-check artefacts (``fdf_fmu.fmu.crosscheck``) replay and catch a tampered file.

Every numeric check compares with an independent reference: scipy's ``expm`` of the
augmented matrix (exact zero-order hold), fmpy's run of the same binary, or the other
binary.  Tools that are not installed skip their tests with the reason.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.model_description import read_build_description

from fdf_fmu.fmu.crosscheck import CrossCheckError, read_csv, verify, write_cross_check
from fdf_fmu.fmu.plant import (FMI2_HEADERS, WIN64_COMPILER, PlantFMUBuildWarning,
                               build_plant_fmu, default_platforms, value_references)
from fdf_fmu.model import load_model

import fmil
from c_hosts import C_HOST, FMPY_C, compile_c_host
from test_plant_fmu import zoh

H = 0.01
OBJDUMP = "x86_64-w64-mingw32-objdump"
N_STEPS = 300


# --------------------------------------------------------------------------------------
# The plant and the flight
# --------------------------------------------------------------------------------------

class Plant:
    """The fighter's plant FMU (with a win64 DLL when mingw-w64 is installed), unzipped."""

    def __init__(self, model, path: Path, unzip_dir: Path):
        self.model, self.path, self.unzip_dir = model, path, unzip_dir
        self.md = read_model_description(str(path))
        self.vr = value_references(model.n_states, model.n_inputs, model.n_outputs)
        self.identifier = self.md.coSimulation.modelIdentifier
        self.by_name = {v.name: v for v in self.md.modelVariables}

    def binary(self, platform: str) -> Path:
        suffix = {"linux64": ".so", "win64": ".dll"}[platform]
        return self.unzip_dir / "binaries" / platform / f"{self.identifier}{suffix}"


def _build(model_name: str, tmp_path_factory) -> Plant:
    tmp = tmp_path_factory.mktemp("importers")
    model = load_model(model_name)
    path = build_plant_fmu(model, tmp)
    return Plant(model, path, Path(extract(str(path), str(tmp / "unzipped"))))


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    """The fighter (five states, inputs and outputs)."""
    return _build("fighter_h0.5km_ma0.6", tmp_path_factory)


@pytest.fixture(scope="module")
def f16(tmp_path_factory):
    """The F-16 lateral model: four states, two inputs, three outputs (other sizes than
    the fighter's, so nothing in the hosts assumes five of each)."""
    return _build("f16_lateral_502fts", tmp_path_factory)


@pytest.fixture(params=["fighter", "f16"])
def any_plant(request):
    return request.getfixturevalue("plant" if request.param == "fighter" else "f16")


def _flight(model):
    """A faulty flight of a perturbed plant: every A and B entry off by a few per cent,
    an initial state, and a 30 % damage of surface 2 from inside a step."""
    rng = np.random.default_rng(2024)
    A = model.A * (1 + 0.05 * rng.standard_normal(model.A.shape))
    B = model.B * (1 + 0.05 * rng.standard_normal(model.B.shape))
    x0 = rng.normal(0.0, 0.01, model.n_states)
    U = rng.normal(0.0, 0.05, size=(N_STEPS + 1, model.n_inputs))
    fault = dict(surface=2, degree=0.3, onset=1.2345)
    return A, B, x0, U, fault


def _start_values(model, A, B, x0, fault) -> dict:
    n, m = model.n_states, model.n_inputs
    starts = {"fault_surface": fault["surface"], "fault_degree": fault["degree"],
              "fault_onset_time": fault["onset"]}
    starts.update({f"x0[{i + 1}]": float(x0[i]) for i in range(n)})
    starts.update({f"A[{i + 1},{j + 1}]": float(A[i, j]) for i in range(n) for j in range(n)})
    starts.update({f"B[{i + 1},{j + 1}]": float(B[i, j]) for i in range(n) for j in range(m)})
    return starts


def scipy_reference(model, U, h=H, *, A, B, x0, surface, degree, onset):
    """y at t_0 .. t_N for inputs U[k] held over [t_k, t_k+1] (D u with U[k] at t_k),
    exact ZOH from scipy's expm, the step holding the onset split there."""
    Bf = B.copy()
    Bf[:, surface - 1] *= 1.0 - degree
    Phi, G = zoh(A, B, h)
    _, Gf = zoh(A, Bf, h)
    x = np.array(x0, float)
    Y = [model.C @ x + model.D @ U[0]]
    for k in range(len(U) - 1):
        t0, t1 = k * h, (k + 1) * h
        if t0 < onset < t1:
            P1, G1 = zoh(A, B, onset - t0)
            P2, G2 = zoh(A, Bf, t1 - onset)
            x = P2 @ (P1 @ x + G1 @ U[k]) + G2 @ U[k]
        else:
            x = Phi @ x + (Gf if t0 >= onset else G) @ U[k]
        Y.append(model.C @ x + model.D @ U[k + 1])
    return np.array(Y)


def fmpy_slave_run(plant: Plant, U, starts, h=H, unzip_dir=None):
    """fmpy's FMU2Slave on the same schedule as fmil_host.c: starts in initialization
    mode, U[0] before exitInitializationMode, then doStep(k h, h) and U[k+1]."""
    fmu = FMU2Slave(guid=plant.md.guid, unzipDirectory=str(unzip_dir or plant.unzip_dir),
                    modelIdentifier=plant.identifier, instanceName="fmpy")
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    for name, value in starts.items():
        v = plant.by_name[name]
        if v.type == "Integer":
            fmu.setInteger([v.valueReference], [int(value)])
        else:
            fmu.setReal([v.valueReference], [float(value)])
    fmu.setReal(plant.vr.u, list(U[0]))
    fmu.exitInitializationMode()
    Y = [fmu.getReal(plant.vr.y)]
    for k in range(len(U) - 1):
        fmu.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
        fmu.setReal(plant.vr.u, list(U[k + 1]))
        Y.append(fmu.getReal(plant.vr.y))
    fmu.terminate()
    fmu.freeInstance()
    return np.array(Y)


def rel_err(Y, Yref):
    return float(np.max(np.abs(np.asarray(Y) - Yref)) / np.max(np.abs(Yref)))


def _host_args(plant: Plant, n_steps: int, fault: dict):
    """The command line of plant_host.c / the tail of cycles_host.c's."""
    vr = plant.vr
    return [plant.md.guid, str(plant.model.n_inputs), str(plant.model.n_outputs),
            str(n_steps), repr(H), str(vr.fault_surface), str(vr.fault_degree),
            str(vr.fault_onset_time), str(fault["surface"]), repr(fault["degree"]),
            repr(fault["onset"])]


def _square_wave(model, n_steps):
    """plant_host.c's input: u_j = 0.01 (j + 1) (-1)^(k // 25)."""
    k = np.arange(n_steps)
    return 0.01 * np.outer(np.where((k // 25) % 2 == 0, 1.0, -1.0),
                           np.arange(1, model.n_inputs + 1))


def _host_reference(model, n_steps, fault):
    """scipy's y at t_1 .. t_n of plant_host.c's flight (nominal plant, x0 = 0)."""
    U = _square_wave(model, n_steps)
    U1 = np.vstack([U, U[-1:]])
    return scipy_reference(model, U1, A=model.A, B=model.B, x0=np.zeros(model.n_states),
                           **fault)[1:]


def _parse_host(stdout: str) -> np.ndarray:
    return np.array([[float(v) for v in line.split()] for line in stdout.splitlines()])


def _need(*tools):
    for tool in tools:
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed")


# --------------------------------------------------------------------------------------
# 1. win64 binary
# --------------------------------------------------------------------------------------

def _fmi2_function_names() -> set[str]:
    """Every function fmi2Functions.h declares (the standard's list, not ours)."""
    text = (FMPY_C / "fmi2Functions.h").read_text()
    return set(re.findall(r"FMI2_Export\s+\w+TYPE\s+(fmi2\w+)\s*;", text))


def test_default_platforms_rule(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # neither compiler here
    assert default_platforms() == ("linux64",)
    fake = tmp_path / WIN64_COMPILER
    fake.write_text("#!/bin/sh\nexit 1\n")
    fake.chmod(0o755)
    assert default_platforms() == ("linux64", "win64")


def test_win64_dll_depends_only_on_the_c_runtime(plant):
    _need(WIN64_COMPILER, OBJDUMP)
    dll = plant.binary("win64")
    assert dll.is_file(), "default platforms include win64 when mingw-w64 is installed"
    dump = subprocess.run([OBJDUMP, "-p", str(dll)], capture_output=True, text=True,
                          check=True).stdout
    imports = {m.lower() for m in re.findall(r"DLL Name:\s*(\S+)", dump)}
    # msvcrt holds the C library and libm; KERNEL32 is every Windows process's
    assert imports <= {"kernel32.dll", "msvcrt.dll"}, imports
    assert "msvcrt.dll" in imports
    exported = set(re.findall(r"^\s*\[\s*\d+\]\s+(fmi2\w+)\s*$", dump, flags=re.M))
    expected = _fmi2_function_names()
    assert len(expected) > 40  # the regex really read the header
    assert exported == expected, (expected - exported, exported - expected)


def test_missing_cross_compiler_leaves_win64_out_with_a_warning(plant, tmp_path):
    with pytest.warns(PlantFMUBuildWarning, match=r"win64 binary .* skipped.*"
                      r"'no-such-mingw-gcc' is not on PATH.*gcc-mingw-w64-x86-64"):
        path = build_plant_fmu(plant.model, tmp_path, platforms=("linux64", "win64"),
                               win64_compiler="no-such-mingw-gcc")
    names = zipfile.ZipFile(path).namelist()
    assert "binaries/linux64/FighterPlant.so" in names
    assert not any(n.startswith("binaries/win64/") for n in names)


def test_unknown_platform_is_refused(plant, tmp_path):
    from fdf_fmu.fmu.plant import PlantFMUBuildError
    with pytest.raises(PlantFMUBuildError, match="darwin64.*linux64, win64"):
        build_plant_fmu(plant.model, tmp_path, platforms=("darwin64",))


def test_win64_build_is_reproducible(plant, tmp_path):
    """No timestamp in the PE header: the same sources give the same DLL."""
    _need(WIN64_COMPILER)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = build_plant_fmu(plant.model, tmp_path, platforms=("win64",))
    with zipfile.ZipFile(again) as zf:
        assert zf.read("binaries/win64/FighterPlant.dll") == plant.binary("win64").read_bytes()
        assert not any(n.startswith("binaries/linux64/") for n in zf.namelist())


# --------------------------------------------------------------------------------------
# 2. sources/ rebuilds the binary
# --------------------------------------------------------------------------------------

def test_sources_alone_rebuild_a_binary_with_the_same_outputs(any_plant, tmp_path):
    plant = any_plant
    src = plant.unzip_dir / "sources"
    for h in FMI2_HEADERS:
        assert (src / h).is_file(), h
    # the build description lists exactly the C files and validates against FMI's schema
    (config,) = read_build_description(str(plant.unzip_dir))
    (fileset,) = config.sourceFileSets
    assert sorted(fileset.sourceFiles) == sorted(p.name for p in src.glob("*.c"))
    assert fileset.includeDirectories == ["."]

    # a fresh copy of the FMU with the binary compiled from sources/ alone
    rebuilt = Path(extract(str(plant.path), str(tmp_path / "rebuilt")))
    so = rebuilt / "binaries" / "linux64" / f"{plant.identifier}.so"
    so.unlink()
    cmd = ["gcc", "-shared", "-fPIC", "-O2", "-Isources", *sorted(
        str(p.relative_to(rebuilt)) for p in (rebuilt / "sources").glob("*.c")), "-lm",
        "-o", str(so)]
    proc = subprocess.run(cmd, cwd=rebuilt, capture_output=True, text=True,
                          env={**os.environ, "CPATH": "", "C_INCLUDE_PATH": ""})
    assert proc.returncode == 0, proc.stderr

    model = plant.model
    A, B, x0, U, fault = _flight(model)
    starts = _start_values(model, A, B, x0, fault)
    shipped = fmpy_slave_run(plant, U, starts)
    again = fmpy_slave_run(plant, U, starts, unzip_dir=rebuilt)
    ref = scipy_reference(model, U, A=A, B=B, x0=x0, **fault)
    print(f"rebuilt vs shipped: {rel_err(again, shipped):.3g}, shipped vs scipy: "
          f"{rel_err(shipped, ref):.3g}")
    assert rel_err(again, shipped) <= 1e-14
    assert rel_err(shipped, ref) <= 1e-12
    assert rel_err(scipy_reference(model, U, A=model.A, B=model.B, x0=x0, **fault), ref) > 1e-3


# --------------------------------------------------------------------------------------
# 3. FMI Library
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def fmil_prefix():
    try:
        return fmil.fmil_install()
    except fmil.Unavailable as exc:
        pytest.skip(str(exc))


def _write_inputs_csv(path: Path, model, U, h=H):
    names = ["time"] + [f"u[{j + 1}]" for j in range(model.n_inputs)]
    with open(path, "w") as f:
        f.write(",".join(names) + "\n")
        for k, u in enumerate(U):
            f.write(",".join([repr(k * h)] + [repr(float(v)) for v in u]) + "\n")


def test_fmil_host_equals_fmpy_and_scipy(any_plant, fmil_prefix, tmp_path):
    plant = any_plant
    host = fmil.compile_host(C_HOST / "fmil_host.c", tmp_path / "fmil_host", fmil_prefix)
    model = plant.model
    A, B, x0, U, fault = _flight(model)
    starts = _start_values(model, A, B, x0, fault)
    csv_in = tmp_path / "in.csv"
    _write_inputs_csv(csv_in, model, U)
    proc = subprocess.run([str(host), str(plant.path), str(tmp_path / "fmil_unzip"),
                           str(csv_in), *(f"{k}={v!r}" for k, v in starts.items())],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "time," + ",".join(f"y[{i + 1}]" for i in range(model.n_outputs))
    out = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    assert out.shape == (N_STEPS + 1, 1 + model.n_outputs)
    assert np.allclose(out[:, 0], np.arange(N_STEPS + 1) * H, rtol=0, atol=1e-12)

    Y_fmil = out[:, 1:]
    Y_fmpy = fmpy_slave_run(plant, U, starts)
    ref = scipy_reference(model, U, A=A, B=B, x0=x0, **fault)
    print(f"FMIL vs fmpy FMU2Slave: {rel_err(Y_fmil, Y_fmpy):.3g}, FMIL vs scipy: "
          f"{rel_err(Y_fmil, ref):.3g}")
    # Not bit-identical: the host's step sizes are differences of the CSV's times,
    # (k + 1) h - k h, which differ from h by ulps, so the FMU recomputes its step
    # matrices; what remains is round-off.
    assert rel_err(Y_fmil, Y_fmpy) <= 1e-13
    assert rel_err(Y_fmil, ref) <= 1e-12
    # the start values reached the FMU: without the perturbation the answer differs
    nominal = scipy_reference(model, U, A=model.A, B=model.B, x0=x0, **fault)
    assert rel_err(nominal, ref) > 1e-3


# --------------------------------------------------------------------------------------
# 4. wine
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def wine_env(tmp_path_factory):
    """Environment for wine with one prefix per session (creating the prefix is the
    expensive part of wine's first start); skips unless wine runs a win64 program."""
    _need("wine", WIN64_COMPILER)
    tmp = tmp_path_factory.mktemp("wine")
    env = {**os.environ, "WINEPREFIX": str(tmp / "prefix"), "WINEDEBUG": "-all",
           # no Mono/Gecko install prompts while the prefix is created
           "WINEDLLOVERRIDES": "mscoree=;mshtml=",
           # wine's own temporary folders go under the session's tmp, not /tmp
           "TMPDIR": str(tmp)}
    probe = tmp / "probe.exe"
    compile_c_host("memcheck_canary.c", probe, ("-O0",), win64=True)
    proc = subprocess.run(["wine", str(probe), "none"], capture_output=True, text=True,
                          timeout=300, env=env)
    if proc.returncode != 0:  # e.g. a 32-bit-only wine
        pytest.skip(f"wine cannot run a win64 program here: {proc.stderr.strip()[-500:]}")
    yield env
    if shutil.which("wineserver"):  # the session's wine server goes with the session
        subprocess.run(["wineserver", "-k"], env=env, capture_output=True, timeout=60)


def _windows_path(path: Path) -> str:
    return "Z:" + str(path).replace("/", "\\")  # wine maps Z: to /


def _run_under_wine(argv, env):
    """``wine argv``, which must succeed.  A run that fails with no output at all is
    wine's, not the program's (the host reports every failure of its own on stderr;
    measured once in a loaded CI run, not reproduced alone): it runs once more with
    wine's error channel on, the first failure reported as a warning, and the second
    one's wine errors in the assertion."""
    proc = subprocess.run(["wine", *argv], capture_output=True, text=True, timeout=300,
                          env=env)
    if proc.returncode != 0 and not proc.stdout and not proc.stderr:
        warnings.warn(f"wine exited {proc.returncode} with no output; running it again "
                      "with WINEDEBUG=err+all")
        proc = subprocess.run(["wine", *argv], capture_output=True, text=True, timeout=300,
                              env={**env, "WINEDEBUG": "err+all"})
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-500:], proc.stderr[-3000:])
    return proc


def test_win64_dll_under_wine_equals_linux64(any_plant, wine_env, tmp_path):
    plant = any_plant
    model = plant.model
    n_steps, fault = 200, dict(surface=2, degree=0.2, onset=0.905)
    exe = tmp_path / "plant_host.exe"
    compile_c_host("plant_host.c", exe, win64=True)
    linux = tmp_path / "plant_host"
    compile_c_host("plant_host.c", linux)
    args = _host_args(plant, n_steps, fault)
    win = _run_under_wine([str(exe), _windows_path(plant.binary("win64")), *args], wine_env)
    lin = subprocess.run([str(linux), str(plant.binary("linux64")), *args],
                         capture_output=True, text=True, timeout=60)
    assert lin.returncode == 0, lin.stderr
    Yw, Yl = _parse_host(win.stdout), _parse_host(lin.stdout)
    assert Yw.shape == Yl.shape == (n_steps, 1 + model.n_outputs)
    ref = _host_reference(model, n_steps, fault)
    print(f"win64 (wine) vs linux64: {rel_err(Yw[:, 1:], Yl[:, 1:]):.3g}, "
          f"win64 vs scipy: {rel_err(Yw[:, 1:], ref):.3g}")
    assert np.allclose(Yw[:, 0], Yl[:, 0], rtol=0, atol=1e-12)
    assert rel_err(Yw[:, 1:], Yl[:, 1:]) <= 1e-13
    assert rel_err(Yw[:, 1:], ref) <= 1e-12


# --------------------------------------------------------------------------------------
# 5. valgrind and ASan + UBSan over life cycles
# --------------------------------------------------------------------------------------

N_CYCLES, CYCLE_STEPS = 10, 100
CYCLE_FAULT = dict(surface=2, degree=0.2, onset=0.505)
VALGRIND = ["--error-exitcode=99", "--leak-check=full", "--show-leak-kinds=definite",
            "--errors-for-leak-kinds=definite"]
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=undefined",
            "-fno-omit-frame-pointer", "-g", "-O1"]
SANITIZER_ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0",
                 "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}


def _check_cycles(plant, stdout: str):
    lines = stdout.splitlines()
    assert len(lines) == N_CYCLES, stdout
    ref = _host_reference(plant.model, CYCLE_STEPS, CYCLE_FAULT)[-1]
    for c, line in enumerate(lines):
        head, ys = line.split(" y ")
        assert head == f"cycle {c} rollback_identical 1", line
        assert rel_err(np.array(ys.split(), float), ref) <= 1e-12, line


def _cycles_args(plant, lib: Path):
    guid, nu, ny, _, h, *rest = _host_args(plant, CYCLE_STEPS, CYCLE_FAULT)
    return [str(lib), guid, nu, ny, str(N_CYCLES), str(CYCLE_STEPS), h, *rest]


def test_valgrind_catches_a_leak_with_these_options(tmp_path):
    _need("valgrind")
    canary = compile_c_host("memcheck_canary.c", tmp_path / "canary", ["-O0", "-g"])
    proc = subprocess.run(["valgrind", *VALGRIND, str(canary), "leak"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 99 and "definitely lost: 64 bytes" in proc.stderr, proc.stderr


def test_valgrind_cycles_clean(plant, tmp_path):
    _need("valgrind")
    host = compile_c_host("cycles_host.c", tmp_path / "cycles_host", ["-O1", "-g"])
    proc = subprocess.run(["valgrind", *VALGRIND, str(host),
                           *_cycles_args(plant, plant.binary("linux64"))],
                          capture_output=True, text=True, timeout=300)
    summary = [l for l in proc.stderr.splitlines() if "ERROR SUMMARY" in l or "lost" in l
               or "heap blocks were freed" in l or "in use at exit" in l]
    print("\n".join(summary))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert re.search(r"ERROR SUMMARY: 0 errors from 0 contexts", proc.stderr), proc.stderr
    assert ("All heap blocks were freed" in proc.stderr
            or re.search(r"definitely lost: 0 bytes", proc.stderr)), proc.stderr
    _check_cycles(plant, proc.stdout)


@pytest.fixture(scope="module")
def sanitizers(tmp_path_factory):
    """Skip unless gcc builds and runs an ASan + UBSan program here."""
    tmp = tmp_path_factory.mktemp("sanitizers")
    try:
        canary = compile_c_host("memcheck_canary.c", tmp / "canary", SANITIZE)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"gcc cannot build with -fsanitize=address,undefined: {exc.stderr[-500:]}")
    env = {**os.environ, **SANITIZER_ENV}
    clean = subprocess.run([str(canary), "none"], capture_output=True, text=True, env=env)
    if clean.returncode != 0:
        pytest.skip(f"ASan programs do not run here: {clean.stderr[-500:]}")
    return canary, env


@pytest.mark.parametrize("mode, report", [
    ("leak", "LeakSanitizer: detected memory leaks"),
    ("overflow", "AddressSanitizer: heap-buffer-overflow"),
    ("ub", "runtime error: signed integer overflow"),
])
def test_sanitizers_catch_errors_with_these_options(sanitizers, mode, report):
    canary, env = sanitizers
    proc = subprocess.run([str(canary), mode], capture_output=True, text=True, env=env)
    assert proc.returncode != 0 and report in proc.stderr, proc.stderr


def test_asan_ubsan_cycles_clean(plant, sanitizers, tmp_path):
    _, env = sanitizers
    # The FMU compiled from its own sources/ with the sanitizers, like the host.
    src = plant.unzip_dir / "sources"
    lib = tmp_path / "FighterPlant_asan.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-std=c99", *SANITIZE, "-Isources",
                    *sorted(p.name for p in src.glob("*.c")), "-lm", "-o", str(lib)],
                   cwd=src, check=True, capture_output=True, text=True)
    host = compile_c_host("cycles_host.c", tmp_path / "cycles_asan", SANITIZE)
    proc = subprocess.run([str(host), *_cycles_args(plant, lib)], capture_output=True,
                          text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Sanitizer" not in proc.stderr and "runtime error" not in proc.stderr, proc.stderr
    _check_cycles(plant, proc.stdout)


# --------------------------------------------------------------------------------------
# 7. Cross-check artefacts
# --------------------------------------------------------------------------------------

def _structured_inputs(model, U, h=H):
    arr = np.zeros(len(U), dtype=[("time", float)] + [(f"u[{j + 1}]", float)
                                                     for j in range(model.n_inputs)])
    arr["time"] = np.arange(len(U)) * h
    for j in range(model.n_inputs):
        arr[f"u[{j + 1}]"] = U[:, j]
    return arr


@pytest.fixture(scope="module")
def cross_check(plant, tmp_path_factory):
    model = plant.model
    A, B, x0, U, fault = _flight(model)
    starts = _start_values(model, A, B, x0, fault)
    folder = write_cross_check(plant.path, tmp_path_factory.mktemp("dist") / "cross-check",
                               _structured_inputs(model, U), starts,
                               description="Perturbed fighter, surface 2 damaged by 30 %.")
    return folder, scipy_reference(model, U, A=A, B=B, x0=x0, **fault)


def test_cross_check_layout_and_reference(plant, cross_check):
    folder, ref = cross_check
    name = plant.identifier
    assert folder.name == name
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        [f"{name}.fmu", f"{name}_in.csv", f"{name}_ref.csv", f"{name}_ref.opt",
         f"{name}_start.csv", "ReadMe.txt"])
    opt = (folder / f"{name}_ref.opt").read_text().splitlines()
    assert [line.split(",")[0] for line in opt] == ["StartTime", "StopTime", "StepSize",
                                                    "RelTol"]
    assert float(opt[1].split(",")[1]) == N_STEPS * H and float(opt[2].split(",")[1]) == H
    table = read_csv(folder / f"{name}_ref.csv")
    assert table.dtype.names == ("time", *[f"y[{i + 1}]" for i in range(5)])
    Y = np.column_stack([table[f"y[{i + 1}]"] for i in range(5)])
    # the reference file is the exact ZOH answer (scipy), not only self-consistent
    assert rel_err(Y, ref) <= 1e-12
    readme = (folder / "ReadMe.txt").read_text()
    assert plant.md.guid in readme and "fault_degree = 0.3" in readme


def test_cross_check_replay_passes(plant, cross_check):
    folder, _ = cross_check
    result = verify(plant.path, folder)
    print(result)
    assert result.passed, str(result)
    assert result.failed_columns == [] and result.rows == N_STEPS + 1
    assert set(result.max_rel_diff) == {"time", *[f"y[{i + 1}]" for i in range(5)]}
    assert max(result.max_rel_diff.values()) <= 1e-9


def test_cross_check_tampered_reference_fails_naming_the_column(plant, cross_check, tmp_path):
    folder, _ = cross_check
    tampered = tmp_path / folder.name
    shutil.copytree(folder, tampered)
    ref_csv = tampered / f"{folder.name}_ref.csv"
    lines = ref_csv.read_text().splitlines()
    row = lines[150].split(",")
    row[3] = repr(float(row[3]) * (1 + 1e-6))  # y[3] at one time, by one part per million
    lines[150] = ",".join(row)
    ref_csv.write_text("\n".join(lines) + "\n")
    result = verify(plant.path, tampered)
    assert not result.passed
    assert result.failed_columns == ["y[3]"]
    assert "y[3]" in str(result) and "failed" in str(result)
    assert 1e-9 < result.max_rel_diff["y[3]"] < 1e-5
    # and a looser stated tolerance accepts it
    assert verify(plant.path, tampered, tolerance=1e-5).passed


def test_cross_check_errors(plant, cross_check, tmp_path):
    folder, _ = cross_check
    with pytest.raises(CrossCheckError, match="first field is 'time'"):
        write_cross_check(plant.path, tmp_path, np.zeros((3, 6)))
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(folder / f"{folder.name}_ref.csv", partial)
    with pytest.raises(CrossCheckError, match="_in.csv is missing"):
        verify(plant.path, partial)
    # the library's verify, not only the command, refuses what is no FMU
    text = tmp_path / "notes.fmu"
    text.write_text("not a zip", encoding="utf-8")
    with pytest.raises(CrossCheckError, match="is not an FMU \\(not a zip archive\\)"):
        verify(text, folder)
    with pytest.raises(CrossCheckError, match="does not exist"):
        verify(tmp_path / "absent.fmu", folder)


def _edit_line(path, k, edit):
    lines = path.read_text(encoding="utf-8").splitlines()
    lines[k] = edit(lines[k])
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


@pytest.mark.parametrize("suffix, k, edit, needle", [
    ("_in.csv", 4, lambda ln: ln.rsplit(",", 1)[0], "row 5 has 5 values, the header 6"),
    ("_in.csv", 5, lambda ln: ln.split(",")[0] + ",abc," + ",".join(ln.split(",")[2:]),
     "row 6, column 'u[1]': 'abc' is not a number"),
    ("_in.csv", 6, lambda ln: ln.split(",")[0] + ",nan," + ",".join(ln.split(",")[2:]),
     "row 7, column 'u[1]': 'nan' is not finite"),
    ("_in.csv", 0, lambda ln: ln.replace("u[1]", "u[99]"), "['u[99]'] are no input"),
    ("_in.csv", 0, lambda ln: ln.replace("u[2]", "u[1]"), "name every column once"),
    ("_ref.csv", 0, lambda ln: ln.replace("y[2]", "x[2]"), "['x[2]'] are no output"),
    ("_ref.opt", 1, lambda ln: "StopTime, soon", "'StopTime' = ' soon' is not a number"),
    ("_start.csv", 1, lambda ln: ln + ",extra", "row 2 must be 'name,number'"),
])
def test_a_malformed_cross_check_folder_is_refused_naming_file_row_and_column(
        plant, cross_check, tmp_path, suffix, k, edit, needle):
    """verify refuses a cross-check file it cannot trust, naming the file, row and column
    (it raised numpy's 'inhomogeneous shape' or 'could not convert', held a misnamed
    input at its start value and compared the rest, or passed a NaN to the FMU)."""
    folder, _ = cross_check
    bad = tmp_path / folder.name
    shutil.copytree(folder, bad)
    path = bad / f"{folder.name}{suffix}"
    _edit_line(path, k, edit)
    with pytest.raises(CrossCheckError) as exc:
        verify(plant.path, bad)
    assert needle in str(exc.value) and path.name in str(exc.value), str(exc.value)


def test_a_reference_without_rows_is_refused(plant, cross_check, tmp_path):
    folder, _ = cross_check
    bad = tmp_path / folder.name
    shutil.copytree(folder, bad)
    ref = bad / f"{folder.name}_ref.csv"
    ref.write_text(ref.read_text(encoding="utf-8").splitlines()[0] + "\n", encoding="utf-8")
    with pytest.raises(CrossCheckError, match="_ref.csv: no data rows"):
        verify(plant.path, bad)


def test_verify_command_exit_codes(plant, cross_check, tmp_path, capsys):
    """``fdf-fmu verify``: 0 on the reference folder, 1 naming the column when a value was
    tampered with, 2 with one line when the folder is missing."""
    from fdf_fmu.cli import EXIT_MISMATCH, EXIT_OK, EXIT_USER_ERROR, main
    folder, _ = cross_check
    assert main(["verify", str(folder)]) == EXIT_OK
    assert "passed" in capsys.readouterr().out

    tampered = tmp_path / folder.name
    shutil.copytree(folder, tampered)
    ref_csv = tampered / f"{folder.name}_ref.csv"
    lines = ref_csv.read_text().splitlines()
    row = lines[40].split(",")
    row[1] = repr(float(row[1]) + 1e-3)  # y[1] at one time
    lines[40] = ",".join(row)
    ref_csv.write_text("\n".join(lines) + "\n")
    assert main(["verify", str(tampered), "--fmu", str(plant.path)]) == EXIT_MISMATCH
    out = capsys.readouterr().out
    assert "y[1]" in out and "failed" in out

    assert main(["verify", str(tmp_path / "absent")]) == EXIT_USER_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "absent" in err[0] and "does not exist" in err[0]
    assert main(["verify", str(folder), "--tolerance", "-1"]) == EXIT_USER_ERROR
    assert "--tolerance" in capsys.readouterr().err


@pytest.mark.parametrize("tamper, needle", [
    (lambda rows: rows[:10] + [rows[11], rows[10]] + rows[12:], "never decrease: row 12"),
    (lambda rows: rows[::2], "not the StepSize"),
    (lambda rows: rows[:len(rows) // 5], "the replay StartTime"),
])
def test_input_rows_off_the_replay_grid_are_refused_naming_them(plant, cross_check, tmp_path,
                                                                tamper, needle):
    """verify replays ``_in.csv`` at the ``_ref.opt`` grid: rows swapped, every other row
    or a fifth of them were replayed on held or interpolated inputs and failed only as
    'residual differs' (a user's finding); each is refused naming the rows."""
    folder, _ = cross_check
    bad = tmp_path / folder.name
    shutil.copytree(folder, bad)
    path = bad / f"{folder.name}_in.csv"
    header, *rows = path.read_text(encoding="utf-8").splitlines()
    path.write_text("\n".join([header, *tamper(rows)]) + "\n", encoding="utf-8")
    with pytest.raises(CrossCheckError) as exc:
        verify(plant.path, bad)
    assert needle in str(exc.value) and path.name in str(exc.value), str(exc.value)
