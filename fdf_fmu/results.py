"""Results files of a flight: every signal (npz), the main ones as CSV, the summary (JSON)."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np

from .errors import FdfError
from .flight import FlightResult, Scenario, paper_scenario

__all__ = ["write_results", "flight_stem", "result_files", "check_overwrite",
           "OutputExistsError"]


class OutputExistsError(FdfError, FileExistsError):
    """A results file of the same name exists and overwriting was not asked for."""


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text).strip("._") or "x"


def flight_stem(sc: Scenario) -> str:
    """The file stem of a flight's results: ``paper`` for the paper's scenario exactly,
    else ``<fault>_Z<degree>_<manoeuvre>_a<amplitude>_seed<k>`` (``nofault`` for a
    fault-free flight, ``+<fault>_Z<degree>`` for a second fault; a CSV manoeuvre by its
    file name), then ``_n<noise>`` and ``_u<uncertainty>`` where they are not the
    scenario's defaults (1 and 0): a matched and an uncertain flight do not collide."""
    if sc == paper_scenario():
        return "paper"
    fault = sc.fault_surface if sc.fault_surface and sc.fault_degree > 0 else None
    man = Path(sc.manoeuvre).stem if sc.manoeuvre.lower().endswith(".csv") else sc.manoeuvre
    head = f"{fault}_Z{sc.fault_degree:g}" if fault else "nofault"
    head += "".join(f"+{s}_Z{z:g}" for s, z, _ in sc.extra_faults if z > 0)
    tail = (f"_n{sc.noise:g}" if sc.noise != 1.0 else "") + (
        f"_u{sc.uncertainty:g}" if sc.uncertainty != 0.0 else "")
    return _safe(f"{head}_{man}_a{sc.amplitude:g}_seed{sc.seed}{tail}")


def result_files(out_dir, stem: str) -> list[Path]:
    """The files :func:`write_results` writes for ``stem``."""
    out = Path(out_dir)
    return [out / f"{stem}.npz", out / f"{stem}.csv", out / f"{stem}_summary.json"]


def check_overwrite(paths, force: bool) -> None:
    """Refuse to overwrite existing files unless ``force``.

    Raises
    ------
    OutputExistsError
        Naming the first existing file.
    """
    if force:
        return
    existing = [Path(p) for p in paths if Path(p).exists()]
    if existing:
        raise OutputExistsError(f"{existing[0]} exists (and {len(existing) - 1} more results "
                                "file(s) of this flight); pass --force to overwrite, or --out DIR"
                                if len(existing) > 1 else
                                f"{existing[0]} exists; pass --force to overwrite, or --out DIR")


def write_results(res: FlightResult, out_dir, stem: str, *, source: dict | None = None,
                  output_names=None) -> dict:
    """Write ``<stem>.npz`` (all signals), ``<stem>.csv`` (time, commands, measurements,
    per-surface measure/threshold/alarm/degree with its std and status (the FMU's
    ``fault_degree_std[k]``, ``fault_degree_status[k]``: 2 where the degree is valid)/
    damaged/candidate/detectable degree, decision) and
    ``<stem>_summary.json`` (the summary beside the scenario, or beside ``source`` for a
    flight no scenario describes, such as a recording).

    The CSV names the commands by the model's inputs (``res.surface_names``) and the
    measurements by ``output_names`` (``y1, y2, ...`` without them): so named, it is a
    recording ``fdf-fmu diagnose`` reads back.

    Returns
    -------
    dict
        Paths written, by kind.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays = {"t": res.t, "u": res.u, "x": res.x, "y": res.y,
              "surface_names": np.array(res.surface_names)}
    arrays.update({f"signal_{k}": np.asarray(v) for k, v in res.signals.items()})
    npz = out / f"{stem}.npz"
    np.savez_compressed(npz, **arrays)
    js = out / f"{stem}_summary.json"
    head = {"scenario": res.scenario.to_dict()} if source is None else dict(source)
    js.write_text(json.dumps({**head, "summary": res.summary}, indent=2) + "\n",
                  encoding="utf-8")
    cs = out / f"{stem}.csv"
    sig = res.signals
    outputs = list(output_names) if output_names is not None else \
        [f"y{j + 1}" for j in range(res.y.shape[1])]
    cols = ["time"] + list(res.surface_names) + outputs
    blocks = [res.t[:, None], res.u, res.y]
    for name in ("residual_measure", "threshold", "alarm", "fault_degree", "fault_degree_std",
                 "fault_degree_status", "damaged", "candidate", "detectable_degree"):
        if name in sig:
            cols += [f"{name}[{s}]" for s in res.surface_names]
            blocks.append(np.asarray(sig[name], float))
    for name in ("fault_detected", "isolated_surface", "diagnosis"):
        if name in sig:
            cols.append(name)
            blocks.append(np.asarray(sig[name], float)[:, None])
    table = np.hstack(blocks)
    with cs.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        w.writerows(table.tolist())
    return {"npz": npz, "csv": cs, "summary": js}


