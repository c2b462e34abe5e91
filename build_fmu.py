#!/usr/bin/env python3
"""Build the FMUs: ``dist/FaultDetectionFilter.fmu`` (pythonfmu, co-simulation) and the
plant FMU (C, model exchange + co-simulation, e.g. ``dist/FighterPlant.fmu``), plus the
SSP of the connected system when available.

    python build_fmu.py [--model NAME_OR_JSON] [--bank BANK.json|toml] [--detector FILE]
                        [--step 0.01] [--out dist/]

The design (gains, spectra, directions, thresholds) is computed here and shipped inside
the filter FMU as ``resources/detector.json``.  Rebuilding with the same inputs gives
byte-identical FMUs (content-derived GUIDs, fixed archive time stamps).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace


def main(argv=None) -> int:
    from fdf_fmu.analysis import DesignError
    from fdf_fmu.bank import load_bank
    from fdf_fmu.cosim import build_fmus
    from fdf_fmu.detector import Detector, load_detector
    from fdf_fmu.model import DEFAULT_MODEL, ModelError, load_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=DEFAULT_MODEL, help="model name or JSON file")
    ap.add_argument("--bank", help="filter-bank file (default: the detector's bank)")
    ap.add_argument("--detector", help="detector file with bank and calibrated settings")
    ap.add_argument("--step", type=float, default=0.01, help="communication step h (s)")
    ap.add_argument("--out", default="dist", help="output folder")
    args = ap.parse_args(argv)
    try:
        model = load_model(args.model)
        det = load_detector(model, path=args.detector)
        if args.bank:
            bank = load_bank(args.bank)
            if bank.surfaces == det.bank.surfaces:
                det = Detector(model, bank, det.settings)
            else:  # other surfaces: thresholds must be calibrated for this bank
                from fdf_fmu.calibration import calibrate
                print(f"bank {args.bank} monitors other surfaces than the detector file: "
                      "calibrating its thresholds (fault-free flights, ~5 s)")
                q = len(bank.surfaces)
                open_settings = replace(det.settings, noise_threshold=(1.0,) * q,
                                        input_gain=(0.0,) * q, fixed_threshold=(1.0,) * q)
                det = calibrate(Detector(model, bank, open_settings), h=args.step)
        fmus = build_fmus(det, args.step, args.out)
    except (ModelError, DesignError, ValueError, OSError) as exc:
        print(f"build_fmu.py: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {fmus.filter}")
    print(f"wrote {fmus.plant}")
    try:
        from fdf_fmu.ssp import write_ssp
        from fdf_fmu.simulation import paper_scenario
    except ImportError:
        return 0
    ssp = write_ssp(fmus, det, paper_scenario(step_size=args.step), fmus.filter.parent /
                    f"{model.name}_paper.ssp")
    print(f"wrote {ssp}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
