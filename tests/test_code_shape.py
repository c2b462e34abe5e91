"""Shape of the code the redesign promised: no function over 80 lines (docstring included),
one error root for every error class the package defines."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import fdf_fmu
from fdf_fmu.errors import FdfError

PACKAGE = Path(fdf_fmu.__file__).resolve().parent
LIMIT = 80


def test_no_function_over_80_lines():
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > LIMIT:
                    long.append(f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name} ({n} lines)")
    assert long == [], long


def test_every_error_class_has_one_root():
    import importlib
    import pkgutil
    bad = []
    for info in pkgutil.walk_packages(fdf_fmu.__path__, "fdf_fmu."):
        if info.name.endswith(("filter_slave", "passthrough_slave")):
            continue  # shipped inside FMUs: they import pythonfmu, not the package
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if inspect.isclass(obj) and issubclass(obj, Exception) \
                    and not issubclass(obj, Warning) and \
                    obj.__module__.startswith("fdf_fmu") and not issubclass(obj, FdfError):
                bad.append(f"{obj.__module__}.{name}")
    assert bad == [], bad
