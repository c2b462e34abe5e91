"""Build the filter FMU (and a bare pass-through FMU) with pythonfmu.

``build_filter_fmu(spec, out_dir)`` stages, in a temporary folder,

* the slave script :mod:`fdf_fmu.fmu.filter_slave` under a content-derived module
  name (pythonfmu imports the slave by module name; equal names share a module);
* the runtime package and the ``fdf_fmu`` modules it imports (found by reading the
  imports, see :func:`collect_bundle`) under a content-derived package name, with
  absolute ``fdf_fmu`` imports rewritten, so the FMU neither needs nor sees an
  installed ``fdf_fmu``;
* ``detector.json`` (the spec), ``fdf_fmu_build.json`` and ``requirements.txt``
  (``pythonfmu deploy`` installs from it),

runs pythonfmu's ``FmuBuilder`` and rewrites the archive with
:mod:`fdf_fmu.fmu.packaging` (units, ModelStructure, content GUID, documentation).
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import importlib.util
import json
import re
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Iterable

from . import packaging
from .filter_slave import BUILD_INFO_FILE, SPEC_FILE
from .interface import NO_ESTIMATE, NOT_DETECTED
from ..errors import BundleError

__all__ = ["build_filter_fmu", "build_passthrough_fmu", "collect_bundle", "BundleError",
           "ALLOWED_THIRD_PARTY", "build_native_filter_fmu", "write_filter_cross_check"]

ALLOWED_THIRD_PARTY = frozenset({"numpy", "scipy"})
"""Third-party packages bundled code may import: the FMU's host must provide them."""

REQUIREMENTS = "numpy>=1.24\nscipy>=1.10\n"

_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_HERE = Path(__file__).resolve().parent
_PACKAGE_DIR = _HERE.parent  # fdf_fmu/



# ----------------------------------------------------------------------- bundling

def _module_file(package_dir: Path, dotted: str) -> Path | None:
    """File of module ``dotted`` (relative to the package root), or None."""
    base = package_dir.joinpath(*dotted.split(".")) if dotted else package_dir
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def _dotted_of(package_dir: Path, path: Path) -> tuple[str, bool]:
    """(dotted name relative to the package root, is-a-package) of a module file."""
    rel = path.relative_to(package_dir).with_suffix("")
    parts = list(rel.parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts.pop()
    return ".".join(parts), is_package


def _module_level_imports(tree: ast.Module):
    """Import nodes executed when the module is imported (not inside functions).

    Imports guarded by ``try: ... except ImportError`` are optional and skipped.
    """
    def walk(nodes, optional):
        for node in nodes:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                yield node, optional
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            elif isinstance(node, ast.Try):
                guarded = any(
                    h.type is None or "ImportError" in ast.unparse(h.type)
                    or "ModuleNotFoundError" in ast.unparse(h.type) for h in node.handlers)
                yield from walk(node.body, optional or guarded)
                for h in node.handlers:
                    yield from walk(h.body, optional)
                yield from walk(node.orelse + node.finalbody, optional)
            else:
                yield from walk(list(ast.iter_child_nodes(node)), optional)
    yield from walk(tree.body, False)


def collect_bundle(package_dir: Path, entry: str) -> tuple[str, dict[str, bytes]]:
    """The files to ship for module ``entry`` of the package in ``package_dir``.

    Starting from ``entry`` (all of it, if it is a sub-package), follows every
    module-level import of a module of the same package (relative, or absolute by
    the package's name) and checks that all other imports are the standard library
    or :data:`ALLOWED_THIRD_PARTY`.  The package's own ``__init__.py`` is shipped
    only if some module imports names from it; otherwise a stub replaces it, so
    that the package's unrelated heavy imports (plots, CLI) stay out of the FMU.

    Parameters
    ----------
    package_dir : Path
        Folder of the top-level package (e.g. ``.../fdf_fmu``).
    entry : str
        Dotted module name relative to the package, e.g. ``'runtime'``.

    Returns
    -------
    bundle_name : str
        ``fdf_fmu_bundle_<12 hex digits>``, a digest of the bundled sources.
    files : dict of str to bytes
        Path inside the bundle -> source with absolute imports rewritten.

    Raises
    ------
    BundleError
        On an import the FMU host cannot satisfy.
    """
    walk = _ImportWalk(Path(package_dir).resolve())
    walk.run(entry)
    return walk.bundle()


class _ImportWalk:
    """The module-level imports of a package's modules, followed from an entry module."""

    def __init__(self, package_dir: Path):
        self.package_dir = package_dir
        self.top = package_dir.name
        self.todo: list[Path] = []
        self.seen: set[Path] = set()
        self.needs_real_init = False  # some module imports a name of the package's __init__
        self.problems: list[str] = []

    def run(self, entry: str) -> None:
        entry_file = _module_file(self.package_dir, entry)
        if entry_file is None:
            raise BundleError(f"module {self.top}.{entry} not found in {self.package_dir}")
        self.todo = [entry_file]
        if entry_file.name == "__init__.py":
            self.todo += sorted(p for p in entry_file.parent.rglob("*.py")
                                if "__pycache__" not in p.parts)
        while self.todo:
            path = self.todo.pop()
            if path not in self.seen:
                self.seen.add(path)
                self._visit(path)
        if self.problems:
            raise BundleError("cannot bundle the runtime:\n  "
                              + "\n  ".join(sorted(set(self.problems))))

    def _visit(self, path: Path) -> None:
        dotted, is_package = _dotted_of(self.package_dir, path)
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        here = dotted.split(".") if dotted else []
        if not is_package and here:
            here = here[:-1]
        for node, optional in _module_level_imports(tree):
            for target, is_from in self._targets(node, here, path):
                self._follow(node, target, is_from, optional, path)

    def _targets(self, node, here, path):
        """(dotted target, is a from-import) of an import node; relative ones resolved."""
        if isinstance(node, ast.ImportFrom) and node.level:
            if node.level - 1 > len(here):
                self.problems.append(f"{path}: relative import beyond the package")
                return []
            base = here[:len(here) - node.level + 1] if node.level > 1 else here
            return [(".".join(base + ([node.module] if node.module else [])), True)]
        if isinstance(node, ast.ImportFrom):
            return [(node.module, True)]
        return [(a.name, False) for a in node.names]

    def _follow(self, node, target, is_from, optional, path) -> None:
        level, top = getattr(node, "level", 0), self.top
        first = target.split(".")[0] if target else ""
        if level == 0 and first != top:
            if first not in sys.stdlib_module_names and first not in ALLOWED_THIRD_PARTY \
                    and not optional:
                self.problems.append(f"{path.name} imports {target!r}, which the FMU host "
                                     "may not have")
            return
        if level == 0:
            if not is_from and not any(a.asname for a in node.names):
                self.problems.append(f"{path.name}: 'import {target}' without 'as' cannot "
                                     "be rebased; use 'from ... import'")
            target = target[len(top) + 1:] if target != top else ""
        module_file = _module_file(self.package_dir, target)
        if module_file is None:
            self.problems.append(f"{path.name} imports {top}.{target}, not found")
        elif target == "":
            # 'from fdf_fmu import X' / 'from .. import X': X is a sub-module or a name
            # of the package's __init__
            for alias in node.names if is_from else []:
                sub = _module_file(self.package_dir, alias.name)
                if sub is not None:
                    self.todo.append(sub)
                else:
                    self.needs_real_init = True
        else:
            self.todo.append(module_file)
            for alias in node.names if is_from else []:
                sub = _module_file(self.package_dir, f"{target}.{alias.name}")
                if sub is not None:
                    self.todo.append(sub)
            parts = target.split(".")  # importing a.b.c runs the __init__ of a and a.b
            for k in range(1, len(parts)):
                init = _module_file(self.package_dir, ".".join(parts[:k]))
                if init is not None:
                    self.todo.append(init)

    def bundle(self) -> tuple[str, dict[str, bytes]]:
        """The bundle's name and its files, absolute imports rebased onto that name."""
        top, top_init = self.top, self.package_dir / "__init__.py"
        files: dict[str, str] = {}
        for path in sorted(self.seen):
            if path == top_init and not self.needs_real_init:
                continue
            files[path.relative_to(self.package_dir).as_posix()] = path.read_text(encoding="utf-8")
        if "__init__.py" not in files:
            files["__init__.py"] = (f'"""Bundled copy of the {top} modules the FMU needs '
                                    '(generated at FMU build)."""\n')
        digest = hashlib.sha256()
        for name in sorted(files):
            digest.update(name.encode() + b"\0" + files[name].encode() + b"\0")
        bundle_name = f"fdf_fmu_bundle_{digest.hexdigest()[:12]}"
        absolute = re.compile(rf"^(\s*)(from|import)(\s+){re.escape(top)}(?=[\s.])", re.M)
        return bundle_name, {name: absolute.sub(rf"\1\2\3{bundle_name}", text).encode("utf-8")
                             for name, text in files.items()}


# ---------------------------------------------------------------------- building

def _write_tree(root: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        target = root / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)


def _pythonfmu_ok(module) -> bool:
    here = Path(getattr(module, "__file__", "") or "").parent
    return (here / "resources" / "binaries").is_dir()


def _installed_pythonfmu() -> dict:
    """Make ``import pythonfmu`` give the installed package for a build.

    Measured pitfall: when the first ``import pythonfmu`` of a process happens inside
    a pythonfmu FMU (an fmpy run of a filter FMU before any build), ``pythonfmu`` is
    the copy bundled in that FMU's unzipped ``resources``; once the importer deletes
    that folder, ``FmuBuilder`` silently writes FMUs without ``binaries/``.  The modules
    found then are set aside and returned (to be put back by :func:`_restore_modules`).
    """
    mod = sys.modules.get("pythonfmu")
    if mod is None or _pythonfmu_ok(mod):
        return {}
    saved = {k: sys.modules.pop(k) for k in [k for k in sys.modules
                                             if k == "pythonfmu" or k.startswith("pythonfmu.")]}
    fresh = importlib.import_module("pythonfmu")
    if not _pythonfmu_ok(fresh):
        _restore_modules(saved)
        raise BundleError(f"no usable pythonfmu installation (found {fresh.__file__}, which "
                          "has no resources/binaries)")
    return saved


def _restore_modules(saved: dict) -> None:
    if saved:
        for k in [k for k in sys.modules if k == "pythonfmu" or k.startswith("pythonfmu.")]:
            del sys.modules[k]
        sys.modules.update(saved)


def run_pythonfmu_builder(script: Path, project_files: Iterable[Path], dest: Path,
                          extra_modules: Iterable[str] = (), **capabilities) -> Path:
    """Run pythonfmu's FmuBuilder with the installed pythonfmu, check that the FMU has
    binaries, and undo the builder's process side effects (sys.path, sys.modules)."""
    path_before = list(sys.path)
    saved = _installed_pythonfmu()
    try:
        from pythonfmu import FmuBuilder
        built = FmuBuilder.build_FMU(script, dest=dest, project_files=list(project_files),
                                     **capabilities)
    finally:
        sys.path[:] = path_before
        for name in [script.stem, *extra_modules]:
            for key in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
                del sys.modules[key]
        _restore_modules(saved)
    with zipfile.ZipFile(built) as zf:
        if not any(n.startswith("binaries/") for n in zf.namelist()):
            raise BundleError(f"pythonfmu built {Path(built).name} without binaries/")
    return Path(built)


def _run_pythonfmu(script: Path, project_files: Iterable[Path], dest: Path,
                   extra_modules: Iterable[str] = ()) -> Path:
    return run_pythonfmu_builder(
        script, project_files, dest, extra_modules,
        canHandleVariableCommunicationStepSize=True, canGetAndSetFMUstate=True,
        canSerializeFMUstate=True, needsExecutionTool=True)


def _load_staged_slave(script: Path, resources: Path, class_name: str):
    """Instantiate the staged slave in-process to read its interface (build time only)."""
    spec = importlib.util.spec_from_file_location(script.stem, script)
    module = importlib.util.module_from_spec(spec)
    sys.modules[script.stem] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
        return getattr(module, class_name)(instance_name="build", resources=str(resources))
    finally:
        del sys.modules[script.stem]


# The script pythonfmu loads.  pythonfmu 0.7 runs this module again at every
# fmi2Instantiate and keeps the class it defines alive after fmi2FreeInstance
# (benchmarks/bench_memory.py), so it holds nothing but a class whose construction
# returns the implementation's slave, loaded once per process from resources.
# pythonfmu finds the class by the pattern 'class X(Fmi2Slave):'.
_ENTRY_SCRIPT = '''"""pythonfmu entry point of the {identifier} FMU (generated by fdf-fmu): the
slave is {module}.FaultDetectionFilterSlave in resources/, loaded once per process."""

import importlib.util
import sys
from pathlib import Path

from pythonfmu import Fmi2Slave


def _implementation(resources):
    name = "{module}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(resources) / (name + ".py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[name]
            raise
    return sys.modules[name].FaultDetectionFilterSlave


class FaultDetectionFilterSlave(Fmi2Slave):
    def __new__(cls, **kwargs):
        return _implementation(kwargs["resources"])(**kwargs)

    def do_step(self, current_time, step_size):  # never called: instances are the above
        return False

    # pythonfmu calls these two on the class it loaded: the state is already bytes
    @staticmethod
    def _fmu_state_to_bytes(state):
        return state

    @staticmethod
    def _fmu_state_from_bytes(state):
        return bytes(state)
'''


def _entry_script(identifier: str, module: str) -> str:
    # both are validated identifiers (the model identifier, a hex-derived module name)
    for name in (identifier, module):
        if not _IDENTIFIER.match(name):
            raise BundleError(f"{name!r} is not an identifier")
    return _ENTRY_SCRIPT.format(identifier=identifier, module=module)


def _builder_digest() -> str:
    """A digest of what turns the staged sources into the archive: this module and
    ``packaging`` (entry script, requirements, model description, documentation) and the
    pythonfmu version (its wrapper binaries)."""
    import importlib.metadata
    parts = [(_HERE / "build.py").read_bytes(), (_HERE / "packaging.py").read_bytes(),
             importlib.metadata.version("pythonfmu").encode()]
    return hashlib.sha256(b"\0".join(parts)).hexdigest()[:16]


def _staged_filter(spec, model_identifier, kernel_package, kernel_module) -> "_FilterSources":
    if not _IDENTIFIER.match(model_identifier):
        raise ValueError(f"model_identifier {model_identifier!r} is not a C identifier")
    spec_bytes = (json.dumps(spec, indent=1, sort_keys=True, allow_nan=False) + "\n").encode()
    package_dir = Path(kernel_package) if kernel_package is not None else _PACKAGE_DIR
    return _FilterSources(spec_bytes, model_identifier, kernel_module,
                          *collect_bundle(package_dir, kernel_module))


def filter_fmu_is_current(spec: dict, path, *, model_identifier: str = "FaultDetectionFilter",
                          kernel_package: Path | str | None = None,
                          kernel_module: str = "runtime") -> bool:
    """Whether the FMU at ``path`` is what :func:`build_filter_fmu` would build from these
    inputs: its build record (the version, a digest of the spec, the bundled kernel, the
    slave and the identifier, and one of the builder: this module, ``packaging`` and the
    pythonfmu version) is this build's, and it holds a model description and binaries.
    False for a missing or unreadable file."""
    staged = _staged_filter(spec, model_identifier, kernel_package, kernel_module)
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            record = zf.read(f"resources/{BUILD_INFO_FILE}")
    except (OSError, KeyError, zipfile.BadZipFile):
        return False
    whole = "modelDescription.xml" in names and any(n.startswith("binaries/") and
                                                    not n.endswith("/") for n in names)
    return whole and record == staged.info_bytes()


def build_filter_fmu(spec: dict, out_dir, *, model_identifier: str = "FaultDetectionFilter",
                     kernel_package: Path | str | None = None,
                     kernel_module: str = "runtime") -> Path:
    """Build the fault detection filter FMU (FMI 2.0 co-simulation, pythonfmu).

    Parameters
    ----------
    spec : dict
        JSON-ready detector spec (``DetectorKernel.from_spec`` input); shipped as
        ``resources/detector.json``.
    out_dir : path-like
        Folder for ``<model_identifier>.fmu`` (created if missing).
    model_identifier : str
        FMI model identifier: the FMU's file and binary name.
    kernel_package : path-like, optional
        Folder of the package holding the kernel; default: the ``fdf_fmu`` package.
        (Tests point it at a stand-in.)
    kernel_module : str
        Module of ``kernel_package`` defining ``DetectorKernel`` and
        ``KernelInputError``.

    Returns
    -------
    Path
        The FMU.  The same inputs give a byte-identical file.

    Raises
    ------
    ValueError
        On an invalid ``model_identifier`` or a spec that is not JSON.
    BundleError
        If the kernel imports something the FMU host may not have.
    """
    staged = _staged_filter(spec, model_identifier, kernel_package, kernel_module)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="fdf_fmu_build_") as tmp:
        built, variables, kernel = staged.build(Path(tmp))
        entries = packaging.read_fmu(built)
    entries["modelDescription.xml"] = packaging.finalize_model_description(
        entries["modelDescription.xml"], variables)
    entries["documentation/index.html"] = _filter_documentation(staged.info, kernel, variables)
    target = out_dir / f"{model_identifier}.fmu"
    packaging.write_fmu(target, entries)
    return target


class _FilterSources:
    """What goes into the filter FMU's resources, with content-derived module names."""

    def __init__(self, spec_bytes: bytes, model_identifier: str, kernel_module: str,
                 bundle_name: str, bundle: dict):
        self.spec_bytes, self.bundle_name, self.bundle = spec_bytes, bundle_name, bundle
        self.model_identifier = model_identifier
        self.slave_source = (_HERE / "filter_slave.py").read_bytes()
        self.slave_module = f"fdf_filter_impl_{hashlib.sha256(self.slave_source).hexdigest()[:12]}"
        self.interface_source = (_HERE / "interface.py").read_bytes()
        self.interface_module = ("fdf_fmu_interface_"
                                 f"{hashlib.sha256(self.interface_source).hexdigest()[:12]}")
        build_id = hashlib.sha256(b"\0".join([
            self.slave_source, self.interface_source, bundle_name.encode(), spec_bytes,
            model_identifier.encode(), kernel_module.encode()])).hexdigest()[:16]
        self.script_name = f"fdf_filter_slave_{build_id}"
        self.info = {
            "model_identifier": model_identifier, "bundle_package": bundle_name,
            "kernel_module": kernel_module, "interface_module": self.interface_module,
            "build_id": build_id, "version": packaging.package_version(),
            "builder": _builder_digest(),
            "description": "Beard-Jones fault detection filter bank for aircraft control-"
                           "surface damage (Hu & Liu 2001): detects, isolates and estimates "
                           "the damage degree of a surface from surface commands u and "
                           "measurements y",
        }

    def info_bytes(self) -> bytes:
        """The build record shipped as ``resources/BUILD_INFO_FILE``."""
        return (json.dumps(self.info, indent=1, sort_keys=True) + "\n").encode()

    def _stage(self, tmp: Path) -> tuple[Path, Path]:
        res = tmp / "res"
        _write_tree(res / self.bundle_name, self.bundle)
        (res / SPEC_FILE).write_bytes(self.spec_bytes)
        (res / f"{self.interface_module}.py").write_bytes(self.interface_source)
        (res / f"{self.slave_module}.py").write_bytes(self.slave_source)
        (res / BUILD_INFO_FILE).write_bytes(self.info_bytes())
        (res / "requirements.txt").write_text(REQUIREMENTS)
        script = tmp / "script" / f"{self.script_name}.py"
        script.parent.mkdir()
        script.write_text(_entry_script(self.model_identifier, self.slave_module),
                          encoding="utf-8")
        return res, script

    def build(self, tmp: Path):
        """pythonfmu's archive, and the staged slave's variables and kernel."""
        res, script = self._stage(tmp)
        modules = [self.bundle_name, self.interface_module, self.slave_module]
        built = _run_pythonfmu(script, sorted(res.iterdir()), tmp / "out" / "raw.fmu",
                               extra_modules=modules)
        try:
            slave = _load_staged_slave(script, res, "FaultDetectionFilterSlave")
            return built, slave.interface.variables, slave._kernel
        finally:
            for key in [k for k in sys.modules
                        if k in modules or k.startswith(self.bundle_name + ".")]:
                del sys.modules[key]


def _filter_documentation(info: dict, kernel, variables) -> bytes:
    monitored = set(kernel.surface_names)
    sections = packaging.rendered_sections(
        "filter_sections.html.j2", step=f"{kernel.step_size:g}",
        surfaces=[(k, s, s in monitored) for k, s in enumerate(kernel.input_names, 1)],
        no_estimate=f"{NO_ESTIMATE:g}", not_detected=f"{NOT_DETECTED:g}")
    return packaging.documentation_html(
        f"{info['model_identifier']}: fault detection filter FMU",
        info["description"] + f". fdf-fmu {info['version']}, build {info['build_id']}.",
        sections, variables)


# -------------------------------------------------------------- pass-through FMU

def build_passthrough_fmu(n_in: int, n_out: int, out_dir, *,
                          model_identifier: str = "PassThrough") -> Path:
    """Build a bare pythonfmu FMU copying inputs to outputs: the speed floor.

    It has ``n_in`` Real inputs ``in[i]`` and ``n_out`` Real outputs ``out[j]``
    (``out[j] = in[(j - 1) mod n_in + 1]``) and uses pythonfmu's own variable
    machinery, so a benchmark against the filter FMU with the same variable counts
    measures what the filter adds over pythonfmu itself.

    Parameters
    ----------
    n_in, n_out : int
        Number of inputs (>= 1) and outputs (>= 0).
    out_dir : path-like
    model_identifier : str

    Returns
    -------
    Path
    """
    if n_in < 1 or n_out < 0:
        raise ValueError("need n_in >= 1 and n_out >= 0")
    if not _IDENTIFIER.match(model_identifier):
        raise ValueError(f"model_identifier {model_identifier!r} is not a C identifier")
    from .passthrough_slave import CONFIG_FILE, passthrough_interface

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    source = (_HERE / "passthrough_slave.py").read_bytes()
    config = {"n_in": int(n_in), "n_out": int(n_out), "model_identifier": model_identifier}
    config_bytes = (json.dumps(config, sort_keys=True) + "\n").encode()
    tag = hashlib.sha256(source + b"\0" + config_bytes).hexdigest()[:16]
    with tempfile.TemporaryDirectory(prefix="fdf_fmu_build_") as tmp:
        tmp = Path(tmp)
        res = tmp / "res"
        res.mkdir()
        (res / CONFIG_FILE).write_bytes(config_bytes)
        script = tmp / "script" / f"fdf_passthrough_slave_{tag}.py"
        script.parent.mkdir()
        script.write_bytes(source)
        built = _run_pythonfmu(script, [res / CONFIG_FILE], tmp / "out" / "raw.fmu")
        entries = packaging.read_fmu(built)
    variables = passthrough_interface(n_in, n_out)
    entries["modelDescription.xml"] = packaging.finalize_model_description(
        entries["modelDescription.xml"], variables)
    entries["documentation/index.html"] = packaging.documentation_html(
        f"{model_identifier}: pass-through FMU", "Bare pythonfmu FMU copying its inputs to "
        "its outputs at every doStep; a speed reference for the filter FMU.", [], variables)
    target = out_dir / f"{model_identifier}.fmu"
    packaging.write_fmu(target, entries)
    return target


# ------------------------------------------------------------------ native FMU

def build_native_filter_fmu(spec: dict, out_dir, steps=None) -> Path:
    """``<out_dir>/FaultDetectionFilterNative.fmu``, the generated-C filter FMU with the
    designs of ``steps`` (default: the spec's step); see :mod:`fdf_fmu.fmu.native`."""
    from .native import build_native_fmu
    return build_native_fmu(spec, out_dir, steps=steps)


def write_filter_cross_check(fmu_path, out_dir, t, U, Y, *, description: str = "") -> Path:
    """The FMI cross-check artefacts of a flight through an FMU, in
    ``<out_dir>/cross-check/<FMU>/`` (:func:`fdf_fmu.fmu.crosscheck.write_cross_check`):
    ``U`` and ``Y`` (N, m) are the filter's inputs ``u[k]``, ``y[k]`` at the times ``t``."""
    import numpy as np
    from .crosscheck import write_cross_check
    names = [f"u[{j + 1}]" for j in range(U.shape[1])] + [f"y[{j + 1}]" for j in range(Y.shape[1])]
    rows = np.zeros(len(t), dtype=[("time", float)] + [(n, float) for n in names])
    rows["time"] = t
    for j, n in enumerate(names):
        rows[n] = U[:, j] if j < U.shape[1] else Y[:, j - U.shape[1]]
    from fmpy import read_model_description
    outputs = [v.name for v in read_model_description(str(fmu_path)).modelVariables
               if v.causality == "output" and v.type != "String"]  # error_message is text
    return write_cross_check(fmu_path, Path(out_dir) / "cross-check", rows, outputs=outputs,
                             description=description, rel_tol=FILTER_REL_TOL)


#: ``RelTol`` of a filter FMU's cross-check: the two filter FMUs agree to round-off, except
#: the degrees of a young estimation window (status 1), whose regression's condition number
#: reaches 1e10: they agree to 2e-8 relative there (README, the native FMU).
FILTER_REL_TOL = 1e-7
