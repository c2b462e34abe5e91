"""Cross-check artefacts of an FMU, laid out as the FMI cross-check rules ask.

:func:`write_cross_check` runs an FMU (co-simulation, with fmpy) on given inputs and
start values and writes, in ``<out_dir>/<name>/``:

* ``<name>.fmu``, a copy of the FMU;
* ``<name>_in.csv``, the inputs (``time`` first, then one column per input, named as in
  ``modelDescription.xml``); the row at ``t_k`` is held over ``[t_k, t_k + StepSize]``;
* ``<name>_ref.csv``, the reference result: ``time`` and every output at every
  communication point;
* ``<name>_ref.opt``, ``StartTime``, ``StopTime``, ``StepSize`` and ``RelTol``;
* ``<name>_start.csv``, the start values (``name,value``) the reference was computed
  with.  The cross-check rules have no place for start values (a cross-check FMU runs
  with its defaults); this file is this project's addition, so that a fault scenario
  can be replayed.  They are listed in ``ReadMe.txt`` too;
* ``ReadMe.txt``, how the files were made and how they are compared.

:func:`verify` replays ``<name>_in.csv`` through an FMU with fmpy and compares the result
with ``<name>_ref.csv``, column by column: the difference of a column is
``max_k |y_k - ref_k| / max_k |ref_k|`` (absolute when the reference column is all zero),
and the column passes when it is at most the tolerance (``RelTol`` of the ``.opt`` file
unless given).  The time grids must be the same.

Numbers are written with 17 significant digits, so a value reads back as the same double.
"""

from __future__ import annotations

import csv
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from ..errors import FdfError

__all__ = ["write_cross_check", "verify", "VerifyResult", "CrossCheckError", "read_csv",
           "DEFAULT_REL_TOL"]


class CrossCheckError(FdfError, ValueError):
    """Invalid cross-check inputs or an incomplete cross-check folder (the message says
    which)."""

#: Default ``RelTol`` of the ``.opt`` file.  The plant integrates exactly, so a replay
#: through any correct importer differs from the reference by round-off only.
DEFAULT_REL_TOL = 1e-9


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of :func:`verify`.

    Attributes
    ----------
    passed : bool
        Every column is within the tolerance and the time grids agree.
    tolerance : float
        The tolerance the columns were held to.
    max_rel_diff : dict of str to float
        Per output column, ``max |y - ref| / max |ref|`` (absolute difference for an
        all-zero reference column); ``time`` holds the largest difference of the grids.
    failed_columns : list of str
        The columns above the tolerance, in file order (``time`` when the grids differ).
    rows : int
        Number of rows compared.
    """

    passed: bool
    tolerance: float
    max_rel_diff: dict = field(default_factory=dict)
    failed_columns: list = field(default_factory=list)
    rows: int = 0

    def __str__(self) -> str:
        worst = max(self.max_rel_diff.items(), key=lambda kv: kv[1], default=("-", 0.0))
        if self.passed:
            return (f"passed: {self.rows} rows, largest relative difference {worst[1]:.3g} "
                    f"({worst[0]}) <= {self.tolerance:g}")
        cols = ", ".join(f"{c} ({self.max_rel_diff[c]:.3g})" for c in self.failed_columns)
        return f"failed: {cols} above the tolerance {self.tolerance:g} ({self.rows} rows)"


def _fmt(v: float) -> str:
    return f"{float(v):.17g}"


def _write_csv(path: Path, names, rows) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(names)
        for row in rows:
            w.writerow([_fmt(v) for v in row])


def read_csv(path) -> np.ndarray:
    """Read a cross-check CSV file into a structured array.

    Parameters
    ----------
    path : str or Path
        A file with a header row of column names (``time`` first) and rows of numbers.

    Returns
    -------
    numpy.ndarray
        Structured array of float fields named exactly as in the header (``u[1]``
        stays ``u[1]``, unlike ``numpy.genfromtxt``).
    """
    rows = _csv_rows(path)
    if not rows:
        raise CrossCheckError(f"{path}: empty file; a cross-check CSV needs a header row")
    names = [n.strip() for n in rows[0]]
    twice = sorted({n for n in names if names.count(n) > 1})
    if names[0] != "time" or twice or "" in names:
        raise CrossCheckError(f"{path}: the header must start with 'time' and name every "
                              f"column once, got {names!r:.200}")
    if len(rows) < 2:
        raise CrossCheckError(f"{path}: no data rows")
    data = np.empty((len(rows) - 1, len(names)))
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(names):
            raise CrossCheckError(f"{path}: row {i} has {len(r)} values, the header "
                                  f"{len(names)} columns")
        for j, v in enumerate(r):
            try:
                data[i - 2, j] = float(v)
            except ValueError:
                raise CrossCheckError(f"{path}: row {i}, column {names[j]!r}: {v!r:.40} is "
                                      "not a number") from None
            if not math.isfinite(data[i - 2, j]):
                raise CrossCheckError(f"{path}: row {i}, column {names[j]!r}: {v!r} is not "
                                      "finite")
    out = np.empty(len(data), dtype=[(n, float) for n in names])
    for j, n in enumerate(names):
        out[n] = data[:, j]
    return out


def _csv_rows(path) -> list:
    """The non-empty rows of a UTF-8 CSV file (a read error names the file)."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            return [r for r in csv.reader(f) if r]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise CrossCheckError(f"{path}: cannot read: {exc}") from None


def _read_opt(path: Path) -> dict[str, float]:
    opts = {}
    for key, *value in _csv_rows(path):
        try:
            opts[key.strip()] = float(",".join(value))
        except ValueError:
            raise CrossCheckError(f"{path}: {key.strip()!r} = {','.join(value)!r:.40} is not "
                                  "a number") from None
    return opts


def _read_start(path: Path) -> dict[str, float | int]:
    if not path.is_file():
        return {}
    out = {}
    for i, row in enumerate(_csv_rows(path)[1:], start=2):
        try:
            name, value = (v.strip() for v in row)
            out[name] = int(value) if value.lstrip("-").isdigit() else float(value)
        except ValueError:
            raise CrossCheckError(f"{path}: row {i} must be 'name,number', got "
                                  f"{','.join(row)!r:.60}") from None
    return out


def _check_columns(md, fmu_path: Path, folder: Path, name: str, inputs, ref) -> None:
    """The input columns must be the FMU's inputs (``md``: its model description), the
    reference's its outputs (a missing input would silently be held at its start value)."""
    causal = {c: {v.name for v in md.modelVariables if v.causality == c}
              for c in ("input", "output")}
    for table, suffix, kind in ((inputs, "_in.csv", "input"), (ref, "_ref.csv", "output")):
        names = set(table.dtype.names[1:])
        stray = sorted(names - causal[kind])
        if stray:
            raise CrossCheckError(f"{folder / (name + suffix)}: column(s) {stray[:5]} are no "
                                  f"{kind} of {fmu_path.name}")
    absent = sorted(causal["input"] - set(inputs.dtype.names))
    if absent:
        raise CrossCheckError(f"{folder / (name + '_in.csv')}: no column for input(s) "
                              f"{absent[:5]} of {fmu_path.name}")


def _check_input_times(path: Path, times, opts) -> None:
    """The input rows are the communication points of ``opts``: never decreasing
    (a repeated time is an event, as FMI cross-check files allow), the distinct times
    ``StepSize`` apart (the format holds each row over its step, so a coarser grid would
    be replayed interpolated), from ``StartTime`` to the last point before ``StopTime``:
    else the replay would differ for no reason the comparison could name."""
    t = np.asarray(times, float)
    step, start, stop = (float(opts[k]) for k in ("StepSize", "StartTime", "StopTime"))
    tol = 1e-9 * max(1.0, abs(stop))
    d = np.diff(t)  # finite: read_csv refuses a value that is not
    if np.any(d < 0):
        k = int(np.argmax(d < 0))
        raise CrossCheckError(f"{path}: 'time' must never decrease: row {k + 2} has "
                              f"{t[k + 1]!r} after {t[k]!r}")
    d = np.diff(np.unique(t))
    off = np.flatnonzero(np.abs(d - step) > tol + 1e-9 * step)
    if off.size:
        k, u = int(off[0]), np.unique(t)
        raise CrossCheckError(f"{path}: the rows at t = {u[k]!r} and {u[k + 1]!r} s are "
                              f"{d[k]!r} s apart, not the StepSize {step!r} s of the _ref.opt "
                              "(one row per communication point)")
    if abs(t[0] - start) > tol or t[-1] < stop - step - tol:
        raise CrossCheckError(f"{path}: the rows cover t = {t[0]!r} to {t[-1]!r} s, the "
                              f"replay StartTime {start!r} to StopTime {stop!r} s")


def _structured_inputs(inputs) -> np.ndarray:
    arr = np.asarray(inputs)
    if arr.dtype.names is None or arr.dtype.names[0] != "time":
        raise CrossCheckError("inputs must be a structured array whose first field is 'time' "
                         "and whose other fields are named like the FMU's inputs")
    return arr


def _simulate(fmu_path: Path, md, inputs: np.ndarray, start_values, start: float,
              stop: float, step: float, outputs=None) -> np.ndarray:
    """The FMU (``md``: its model description, read once) over the inputs' grid."""
    from fmpy import simulate_fmu
    return simulate_fmu(str(fmu_path), fmi_type="CoSimulation", start_time=start,
                        stop_time=stop, output_interval=step, step_size=step, input=inputs,
                        start_values=dict(start_values), output=outputs,
                        model_description=md)


def _step_of(times: np.ndarray) -> float:
    steps = np.diff(times)
    if len(steps) == 0 or not np.all(steps > 0):
        raise CrossCheckError("the inputs need at least two rows with increasing time")
    if np.max(np.abs(steps - steps[0])) > 1e-9 * max(1.0, abs(steps[0])):
        raise CrossCheckError("the input rows must be equally spaced (one row per communication "
                         "point)")
    return float(steps[0])


class _Grid(NamedTuple):
    """The communication points of a cross-check: StartTime, StopTime, StepSize."""

    start: float
    stop: float
    step: float


def _grid_of(inputs: np.ndarray) -> _Grid:
    times = np.asarray(inputs["time"], float)
    step = _step_of(times)
    return _Grid(float(times[0]), float(times[-1]), step)


def _write_columns(path: Path, table: np.ndarray, names) -> None:
    """The fields ``names`` of the structured array ``table`` as a CSV file."""
    _write_csv(path, names, zip(*(np.asarray(table[n], float) for n in names)))


def _write_opt(path: Path, grid: _Grid, rel_tol: float) -> None:
    path.write_text(
        f"StartTime, {_fmt(grid.start)}\nStopTime, {_fmt(grid.stop)}\n"
        f"StepSize, {_fmt(grid.step)}\nRelTol, {_fmt(rel_tol)}\n", encoding="utf-8")


def _start_text(value) -> str:
    """An integer start value as an integer, any other with 17 significant digits."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    return _fmt(value)


def _write_start(path: Path, start_values: Mapping) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["name", "value"])
        for key, value in start_values.items():
            w.writerow([key, _start_text(value)])


def _readme(fmu_name: str, md, fmpy_version: str, name: str, grid: _Grid,
            rel_tol: float, start_values: Mapping, description: str) -> str:
    """``ReadMe.txt``: where the reference comes from and how it is compared."""
    start, stop, step = grid
    starts = "".join(f"  {k} = {v}\n" for k, v in start_values.items()) or "  (none)\n"
    return (
        f"Cross-check of {fmu_name} (model {md.modelName}, GUID {md.guid},\n"
        f"generated by {md.generationTool}).\n"
        + (f"\n{description.strip()}\n" if description.strip() else "") +
        f"\nReference: co-simulation with fmpy {fmpy_version}, StartTime {start:g} s, "
        f"StopTime {stop:g} s,\ncommunication step {step:g} s. The inputs of each row of "
        f"{name}_in.csv are\nheld over the following communication step. Start values "
        f"({name}_start.csv, an\naddition to the cross-check layout):\n{starts}"
        f"\nComparison: per output column, max |result - reference| / max |reference|\n"
        f"(absolute difference for an all-zero column) must not exceed RelTol = "
        f"{rel_tol:g},\nand the time grids must agree. Replay with "
        f"fdf_fmu.fmu.crosscheck.verify(fmu, folder).\n")


def write_cross_check(fmu_path, out_dir, inputs, start_values: Mapping | None = None, *,
                      name: str | None = None, rel_tol: float = DEFAULT_REL_TOL,
                      outputs=None, description: str = "", copy_fmu: bool = True) -> Path:
    """Run an FMU on the inputs and write its cross-check folder.

    Parameters
    ----------
    fmu_path : str or Path
        The FMU (co-simulation).
    out_dir : str or Path
        Parent folder, e.g. ``dist/cross-check``; the files go to ``out_dir/<name>``.
    inputs : numpy structured array
        Field ``time`` (equally spaced communication points, the first is StartTime,
        the last StopTime), then one float field per input variable of the FMU.
    start_values : mapping of str to float or int, optional
        Start values (parameters) by variable name.
    name : str, optional
        Base name of the files; default: the FMU file's stem (its model identifier).
    rel_tol : float, optional
        ``RelTol`` written to the ``.opt`` file, the tolerance :func:`verify` uses.
    outputs : list of str, optional
        Variables written to ``_ref.csv``; default: every output of the FMU.
    description : str, optional
        A sentence on the scenario, written to ``ReadMe.txt``.
    copy_fmu : bool, optional
        Copy the FMU into the folder (the cross-check layout), default True.

    Returns
    -------
    pathlib.Path
        The folder ``out_dir/<name>``.

    Raises
    ------
    CrossCheckError
        The inputs are not a structured array with ``time`` first, or their rows are
        not equally spaced and increasing.
    """
    import fmpy
    from fmpy import read_model_description

    fmu_path = Path(fmu_path)
    name = name or fmu_path.stem
    start_values = dict(start_values or {})
    inputs = _structured_inputs(inputs)
    grid = _grid_of(inputs)
    md = read_model_description(str(fmu_path))
    if outputs is None:
        outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    result = _simulate(fmu_path, md, inputs, start_values, grid.start, grid.stop, grid.step,
                       outputs)

    folder = Path(out_dir) / name
    folder.mkdir(parents=True, exist_ok=True)
    _write_columns(folder / f"{name}_in.csv", inputs, list(inputs.dtype.names))
    _write_columns(folder / f"{name}_ref.csv", result, ["time", *outputs])
    _write_opt(folder / f"{name}_ref.opt", grid, rel_tol)
    _write_start(folder / f"{name}_start.csv", start_values)
    (folder / "ReadMe.txt").write_text(
        _readme(fmu_path.name, md, fmpy.__version__, name, grid, rel_tol, start_values,
                description), encoding="utf-8")
    if copy_fmu and fmu_path.resolve() != (folder / f"{name}.fmu").resolve():
        shutil.copyfile(fmu_path, folder / f"{name}.fmu")
    return folder


def verify(fmu_path, folder, *, name: str | None = None,
           tolerance: float | None = None) -> VerifyResult:
    """Replay a cross-check folder's inputs through an FMU and compare with its reference.

    Parameters
    ----------
    fmu_path : str or Path
        The FMU to check (e.g. the one in the folder, or a rebuilt one).
    folder : str or Path
        A folder written by :func:`write_cross_check` (or by hand in that layout).
    name : str, optional
        Base name of the files; default: the only ``*_ref.csv`` in the folder.
    tolerance : float, optional
        Largest allowed relative difference per column; default: ``RelTol`` of the
        ``.opt`` file.

    Returns
    -------
    VerifyResult
        Per-column differences and the verdict.

    Raises
    ------
    CrossCheckError
        The FMU is missing or no zip archive, a file of the folder is missing or malformed,
        or the ``.opt`` file lacks a time entry.
    """
    import zipfile
    fmu_path = Path(fmu_path)
    if not fmu_path.is_file():
        raise CrossCheckError(f"FMU {str(fmu_path)!r} does not exist")
    if not zipfile.is_zipfile(fmu_path):
        raise CrossCheckError(f"FMU {str(fmu_path)!r} is not an FMU (not a zip archive)")
    folder = Path(folder)
    if name is None:
        refs = sorted(folder.glob("*_ref.csv"))
        if len(refs) != 1:
            raise CrossCheckError(f"{folder}: expected one *_ref.csv, found {len(refs)}; "
                             "pass name=")
        name = refs[0].name[:-len("_ref.csv")]
    for suffix in ("_in.csv", "_ref.opt"):
        if not (folder / f"{name}{suffix}").is_file():
            raise CrossCheckError(f"{folder}: {name}{suffix} is missing")
    opts = _read_opt(folder / f"{name}_ref.opt")
    missing = [k for k in ("StartTime", "StopTime", "StepSize") if k not in opts]
    if missing:
        raise CrossCheckError(f"{folder / (name + '_ref.opt')}: no {', '.join(missing)}")
    tol = float(opts.get("RelTol", DEFAULT_REL_TOL) if tolerance is None else tolerance)
    inputs = read_csv(folder / f"{name}_in.csv")
    ref = read_csv(folder / f"{name}_ref.csv")
    start_values = _read_start(folder / f"{name}_start.csv")
    from fmpy import read_model_description
    md = read_model_description(str(fmu_path))
    _check_columns(md, fmu_path, folder, name, inputs, ref)
    _check_input_times(folder / f"{name}_in.csv", inputs["time"], opts)
    outputs = [n for n in ref.dtype.names if n != "time"]
    res = _simulate(fmu_path, md, inputs, start_values, opts["StartTime"],
                    opts["StopTime"], opts["StepSize"], outputs)

    diffs: dict[str, float] = {}
    failed: list[str] = []
    if len(res) != len(ref):
        diffs["time"] = math.inf
    else:
        diffs["time"] = float(np.max(np.abs(res["time"] - ref["time"])))
    if diffs["time"] > 1e-9 * max(1.0, abs(opts["StopTime"])):
        failed.append("time")
    else:
        for col in outputs:
            r, y = np.asarray(ref[col], float), np.asarray(res[col], float)
            scale = float(np.max(np.abs(r)))
            err = float(np.max(np.abs(y - r)))
            diffs[col] = err / scale if scale > 0 else err
            if not diffs[col] <= tol:  # a NaN fails too
                failed.append(col)
    return VerifyResult(passed=not failed, tolerance=tol, max_rel_diff=diffs,
                        failed_columns=failed, rows=len(ref))
