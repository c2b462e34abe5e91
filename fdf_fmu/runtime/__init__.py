"""The runtime kernel (knows nothing of FMI, nor of the design code's callers).

:mod:`.kernel` steps it (:class:`DetectorKernel`); :mod:`.spec` holds the design as data
(:func:`build_spec`) and its matrices per step size; :mod:`.evaluation` the measures,
threshold, alarms and isolation; :mod:`.estimator` the fault-degree estimate;
:mod:`.state` the state bytes; :mod:`.settings` the settings and their validation.
"""

from ..errors import KernelInputError
from .kernel import (DEGREE_ESTIMATING, DEGREE_NONE, DEGREE_OUT_OF_RANGE, DEGREE_VALID,
                     DetectorKernel, StepOutput, build_spec)
from .settings import CALIBRATED, TUNABLE, DetectorSettings, Parameter

__all__ = ["DetectorKernel", "StepOutput", "build_spec", "DetectorSettings", "KernelInputError",
           "TUNABLE", "CALIBRATED", "Parameter", "DEGREE_NONE", "DEGREE_ESTIMATING",
           "DEGREE_VALID", "DEGREE_OUT_OF_RANGE"]
