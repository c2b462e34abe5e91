"""The package's layering, as contracts that fail when broken: the import-linter
contracts in pyproject.toml, no import cycles between modules, and the runtime bundle
that the filter FMU ships importing in a clean interpreter with nothing else around."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_import_linter_contracts_are_kept(capsys):
    pytest.importorskip("importlinter", reason="import-linter (test extra) is not installed")
    from importlinter.cli import lint_imports
    config = ROOT / "pyproject.toml"
    if not config.is_file():
        pytest.skip("pyproject.toml is not beside the tests (installed test run)")
    code = lint_imports(config_filename=str(config), no_cache=True)
    report = capsys.readouterr().out
    assert code == 0, report[-3000:]
    assert "0 broken" in report and "3 kept" in report


def _cycles(graph, modules):
    """Every strongly connected component of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.find_modules_directly_imported_by(v):
            if w not in modules:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for m in sorted(modules):
        if m not in index:
            visit(m)
    return out


def test_no_import_cycles():
    grimp = pytest.importorskip("grimp", reason="grimp (import-linter's graph) is not installed")
    graph = grimp.build_graph("fdf_fmu", cache_dir=None)  # no cache folder left behind
    modules = {m for m in graph.modules if m.startswith("fdf_fmu")}
    assert _cycles(graph, modules) == []


_CLEAN_IMPORT = textwrap.dedent("""
    import json
    import sys

    class Block:
        def find_spec(self, name, path=None, target=None):
            if name == "fdf_fmu" or name.startswith("fdf_fmu."):
                raise ModuleNotFoundError(f"{name} is blocked")
            return None

    sys.meta_path.insert(0, Block())
    sys.path.insert(0, sys.argv[1])
    runtime = __import__(sys.argv[2] + ".runtime", fromlist=["DetectorKernel"])
    assert hasattr(runtime, "DetectorKernel") and hasattr(runtime, "KernelInputError")
    print(json.dumps(sorted(m for m in sys.modules if m.startswith(sys.argv[2]))))
""")


def test_runtime_bundle_imports_in_a_clean_interpreter(tmp_path):
    from fdf_fmu.fmu.build import collect_bundle
    import fdf_fmu
    name, files = collect_bundle(Path(fdf_fmu.__file__).parent, "runtime")
    for rel, data in files.items():
        target = tmp_path / name / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
    (tmp_path / "check.py").write_text(_CLEAN_IMPORT)
    run = subprocess.run([sys.executable, "-I", str(tmp_path / "check.py"), str(tmp_path), name],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    loaded = json.loads(run.stdout.strip().splitlines()[-1])
    # the bundle holds the runtime and what it truly needs, not the CLI, masters or plots
    assert not any(m.split(".")[1:2] in (["cli"], ["masters"], ["campaign"], ["plots"])
                   for m in loaded), loaded
