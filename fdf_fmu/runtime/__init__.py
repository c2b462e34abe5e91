"""The runtime kernel (knows nothing of FMI): see :mod:`fdf_fmu.runtime.kernel`."""

from .kernel import (DEGREE_ESTIMATING, DEGREE_NONE, DEGREE_OUT_OF_RANGE, DEGREE_VALID,
                     DetectorKernel, StepOutput, build_spec)
from .settings import TUNABLE, DetectorSettings, KernelInputError

__all__ = ["DetectorKernel", "StepOutput", "build_spec", "DetectorSettings", "KernelInputError",
           "TUNABLE", "DEGREE_NONE", "DEGREE_ESTIMATING", "DEGREE_VALID", "DEGREE_OUT_OF_RANGE",
           "spec_for_default_bank"]


def spec_for_default_bank(h: float = 0.01, model=None) -> dict:
    """Detector spec of the packaged default detector (the paper's bank with the
    calibrated thresholds) for step ``h``."""
    from ..detector import load_detector
    det = load_detector(model)
    return build_spec(det.model, det.bank, det.settings, h)
