"""Results files of a flight: every signal (npz), the main ones as CSV, the summary (JSON)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from .flight import FlightResult

__all__ = ["write_results", "read_results"]


def write_results(res: FlightResult, out_dir, stem: str) -> dict:
    """Write ``<stem>.npz`` (all signals), ``<stem>.csv`` (time, commands, measurements,
    per-surface measure/threshold/alarm/degree, decision) and ``<stem>_summary.json``.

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
    js.write_text(json.dumps({"scenario": res.scenario.to_dict(), "summary": res.summary},
                             indent=2) + "\n", encoding="utf-8")
    cs = out / f"{stem}.csv"
    sig = res.signals
    cols = ["time"] + [f"u{j + 1}" for j in range(res.u.shape[1])] + \
        [f"y{j + 1}" for j in range(res.y.shape[1])]
    blocks = [res.t[:, None], res.u, res.y]
    for name in ("residual_measure", "threshold", "alarm", "fault_degree"):
        if name in sig:
            cols += [f"{name}[{s}]" for s in res.surface_names]
            blocks.append(np.asarray(sig[name], float))
    for name in ("fault_detected", "isolated_surface"):
        if name in sig:
            cols.append(name)
            blocks.append(np.asarray(sig[name], float)[:, None])
    table = np.hstack(blocks)
    with cs.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        w.writerows(table.tolist())
    return {"npz": npz, "csv": cs, "summary": js}


def read_results(npz_path) -> dict:
    """Arrays of a results file written by :func:`write_results`."""
    with np.load(npz_path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}
