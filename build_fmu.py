#!/usr/bin/env python3
"""Build the FMUs: ``dist/FaultDetectionFilter.fmu`` (pythonfmu, co-simulation) and the
plant FMU (C, model exchange + co-simulation, e.g. ``dist/FighterPlant.fmu``), plus the
SSP of the connected system flying the paper's scenario.

    python build_fmu.py [--model NAME_OR_JSON] [--bank BANK.json|toml] [--detector FILE]
                        [--step 0.01] [--out dist/]

The same as ``fdf-fmu build``.  The design (gains, spectra, directions, thresholds) is
computed here and shipped inside the filter FMU as ``resources/detector.json``.
Rebuilding with the same inputs gives byte-identical FMUs (content-derived GUIDs, fixed
archive time stamps).
"""

import sys

from fdf_fmu.cli import main

if __name__ == "__main__":
    sys.exit(main(["build", *sys.argv[1:]]))
