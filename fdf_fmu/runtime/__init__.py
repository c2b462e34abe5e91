"""The runtime kernel (knows nothing of FMI, nor of the design code's callers): see
:mod:`fdf_fmu.runtime.kernel`."""

from ..errors import KernelInputError
from .kernel import (DEGREE_ESTIMATING, DEGREE_NONE, DEGREE_OUT_OF_RANGE, DEGREE_VALID,
                     DetectorKernel, StepOutput, build_spec)
from .settings import TUNABLE, DetectorSettings

__all__ = ["DetectorKernel", "StepOutput", "build_spec", "DetectorSettings", "KernelInputError",
           "TUNABLE", "DEGREE_NONE", "DEGREE_ESTIMATING", "DEGREE_VALID", "DEGREE_OUT_OF_RANGE"]
