"""Readable and JSON design reports of a filter bank (``fdf-fmu design``)."""

from __future__ import annotations

import numpy as np

from .bank import FilterBank
from .design import FilterDesign
from .model import LinearModel

__all__ = ["design_report", "format_design_report"]


def _cplx(z):
    z = complex(z)
    # round-off imaginary parts of real eigenvalues are noise, not data
    return z.real if abs(z.imag) <= 1e-9 * max(1.0, abs(z)) else [z.real, z.imag]


def design_report(model: LinearModel, bank: FilterBank, designs: list[FilterDesign]) -> dict:
    """JSON-ready report: per filter the analysis, spectra, achieved eigenvalues,
    conditioning, invariance errors and the gain in both sign conventions."""
    filters = []
    for spec, d in zip(bank.filters, designs):
        an = d.analysis
        filters.append({
            "name": spec.name,
            "faults": list(spec.faults),
            "domain": d.domain,
            "detection_orders": dict(zip(spec.faults, map(int, d.detection_orders))),
            "v0": int(an.v0),
            "separability_margin": an.separability_margin,
            "separability_margin_normalised": an.separability_margin_normalised,
            "invariant_zeros": {("F0" if i == 0 else f"F{i}"): [_cplx(z) for z in zs]
                                for i, zs in enumerate(an.invariant_zeros)},
            "spectra": [[_cplx(z) for z in s] for s in d.spectra],
            "closed_loop_eigenvalues": [_cplx(z) for z in d.closed_loop_eigenvalues],
            "singular_values_V": d.singular_values_V.tolist(),
            "condition_number": d.condition_number,
            "invariance_errors": dict(zip(spec.faults, d.invariance_errors.tolist())),
            "output_directions": d.output_directions.tolist(),
            "L": d.L.tolist(),
            "paper_gain": d.paper_gain.tolist(),
        })
    return {"model": model.name, "states": model.state_names, "outputs": model.output_names,
            "convention": "G = A - L C; paper_gain = -L (the paper's A + L C)",
            "filters": filters}


def _mat(M, names_rows=None, names_cols=None, width=9):
    M = np.asarray(M, float)
    lines = []
    if names_cols:
        lines.append(" " * 10 + "".join(f"{c[:width - 1]:>{width}}" for c in names_cols))
    for i, row in enumerate(M):
        lab = f"{names_rows[i][:9]:<10}" if names_rows else " " * 10
        lines.append(lab + "".join(f"{round(v, 4) + 0.0:>{width}.4f}" for v in row))
    return "\n".join(lines)


def _set(zs):
    out = []
    for z in zs:
        z = complex(z)
        out.append(f"{z.real:.4g}" if abs(z.imag) < 1e-12 else f"{z.real:.4g}{z.imag:+.4g}j")
    return "{" + ", ".join(out) + "}"


def format_design_report(model: LinearModel, bank: FilterBank, designs: list[FilterDesign]) -> str:
    """The text report printed by ``fdf-fmu design``."""
    out = [f"Model {model.name}: {model.n_states} states ({', '.join(model.state_names)}), "
           f"{model.n_outputs} outputs ({', '.join(model.output_names)})",
           "Convention: G = A - L C (observer form); the paper's gain is -L (its A + L C).", ""]
    for k, (spec, d) in enumerate(zip(bank.filters, designs), 1):
        an = d.analysis
        out.append(f"Filter {k} '{spec.name}' ({d.domain}): isolates {', '.join(spec.faults)}")
        out.append("  detection orders: " + ", ".join(f"{f} v={v}" for f, v in
                                                      zip(spec.faults, d.detection_orders))
                   + f"; v0 = {an.v0}")
        out.append(f"  output separability margin σ_min[C A^(v-1) f] = {an.separability_margin:.4g}"
                   f" (normalised {an.separability_margin_normalised:.4g})")
        zs = "; ".join(f"F̂{i}: {_set(z) if len(z) else 'none'}" for i, z in enumerate(an.invariant_zeros))
        out.append(f"  invariant zeros of (C, A, F̂_i): {zs}")
        out.append("  requested spectra: " + ", ".join(f"Λ{i} = {_set(s)}" for i, s in enumerate(d.spectra)))
        out.append(f"  achieved eigenvalues of G: {_set(d.closed_loop_eigenvalues)}")
        out.append("  singular values of V: " + ", ".join(f"{s:.4f}" for s in d.singular_values_V)
                   + f"  (cond {d.condition_number:.3g}, {d.sweeps} conditioning sweep(s))")
        out.append("  invariance ‖(I-P_T) G T‖/‖G‖: " + ", ".join(
            f"{f} {e:.1e}" for f, e in zip(spec.faults, d.invariance_errors)))
        out.append("  L (G = A - L C):")
        out.append(_mat(d.L, model.state_names, model.output_names))
        out.append("  paper convention (-L):")
        out.append(_mat(d.paper_gain, model.state_names, model.output_names))
        out.append("")
    return "\n".join(out)
