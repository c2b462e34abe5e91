"""A stand-in detector kernel with the protocol of ``fdf_fmu.runtime.DetectorKernel``.

It exists so that the FMU machinery (``fdf_fmu.fmu``) can be developed and tested
without the real kernel: a plain Luenberger observer on a zero-order-hold model,
an input-proportional threshold and a crude "largest residual component" isolation.
Nothing here is the seed paper's method; only the interface matters.

The module imports only numpy and scipy so that it can be bundled into an FMU
exactly like the real runtime.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

__all__ = ["DetectorKernel", "KernelInputError", "StepResult", "stand_in_spec"]


class KernelInputError(ValueError):
    """An input, parameter or step size the kernel refuses."""


@dataclass(frozen=True)
class StepResult:
    """What one kernel step reports (same fields as the real kernel's result)."""

    time: float
    residual: np.ndarray
    residual_measure: np.ndarray
    threshold: np.ndarray
    alarm: np.ndarray
    fault_degree: np.ndarray
    fault_degree_status: np.ndarray
    fault_detected: bool
    isolated_surface: int
    detection_time: float
    fault_degree_std: np.ndarray
    fault_degree_paper: np.ndarray
    purity: np.ndarray
    input_measure: float
    isolation_time: float
    diagnosis: int = 0
    damaged: np.ndarray | None = None
    candidate: np.ndarray | None = None
    detectable_degree: np.ndarray | None = None


def stand_in_spec(step_size: float = 0.01) -> dict:
    """A JSON-ready spec for a 2-state, 2-input, 2-output stand-in observer.

    Parameters
    ----------
    step_size : float
        Communication step the spec is discretised for.

    Returns
    -------
    dict
    """
    return {
        "format": "fdf-fmu stand-in detector 1",
        "step_size": step_size,
        "A": [[-1.0, 0.5], [-0.3, -2.0]],
        "B": [[1.0, 0.2], [0.1, 0.8]],
        "C": [[1.0, 0.0], [0.0, 1.0]],
        "L": [[2.0, 0.0], [0.0, 1.5]],
        "inputs": [["right_horizontal_tail", "rad"], ["left_horizontal_tail", "rad"]],
        "outputs": [["alpha", "rad"], ["q", "rad/s"]],
        "surfaces": ["right_horizontal_tail", "left_horizontal_tail"],
    }


_PARAMETERS = (
    {"name": "threshold_floor", "value": 1e-3, "unit": "", "type": "Real", "min": 0.0,
     "max": None, "description": "Threshold at zero input"},
    {"name": "threshold_gain", "value": 0.05, "unit": "1/rad", "type": "Real", "min": 0.0,
     "max": None, "description": "Threshold growth per rad of surface command"},
    {"name": "confirmation_steps", "value": 3, "unit": "", "type": "Integer", "min": 1,
     "max": 1000, "description": "Consecutive alarm steps before detection is declared"},
    {"name": "estimate_fault_degree", "value": True, "unit": "", "type": "Boolean",
     "min": None, "max": None, "description": "Whether the (dummy) estimator runs"},
)


class DetectorKernel:
    """Stand-in kernel: observer, threshold, isolation; no FMI knowledge."""

    def __init__(self, spec: dict):
        self._spec = spec
        self.step_size = float(spec["step_size"])
        self._A = np.asarray(spec["A"], float)
        self._B = np.asarray(spec["B"], float)
        self._C = np.asarray(spec["C"], float)
        self._L = np.asarray(spec["L"], float)
        self.input_names = [n for n, _ in spec["inputs"]]
        self.input_units = [u for _, u in spec["inputs"]]
        self.output_names = [n for n, _ in spec["outputs"]]
        self.output_units = [u for _, u in spec["outputs"]]
        self.surface_names = list(spec["surfaces"])
        self.residual_names = [f"r_{n}" for n in self.output_names]
        self.residual_units = list(self.output_units)
        self._params = {p["name"]: p["value"] for p in _PARAMETERS}
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self.reset()

    @classmethod
    def from_spec(cls, spec: dict) -> "DetectorKernel":
        """Build the kernel from its JSON-ready spec."""
        return cls(spec)

    @property
    def parameter_info(self) -> list[dict]:
        """Tunable parameters with their current values."""
        return [dict(p, value=self._params[p["name"]]) for p in _PARAMETERS]

    def set_parameter(self, name: str, value) -> None:
        """Set one parameter; raise KernelInputError on a bad name or value."""
        info = {p["name"]: p for p in _PARAMETERS}.get(name)
        if info is None:
            raise KernelInputError(f"unknown parameter {name!r}")
        if info["type"] == "Boolean":
            self._params[name] = bool(value)
            return
        v = float(value)
        if not math.isfinite(v) or (info["min"] is not None and v < info["min"]) or (
                info["max"] is not None and v > info["max"]):
            raise KernelInputError(f"parameter {name} = {value!r} is outside "
                                   f"[{info['min']}, {info['max']}] or not finite")
        self._params[name] = int(v) if info["type"] == "Integer" else v

    def reset(self) -> None:
        """Back to t = 0 with a zero observer state."""
        self._t = 0.0
        self._xh = np.zeros(self._A.shape[0])
        self._alarm_run = np.zeros(len(self.surface_names), dtype=np.int64)
        self._detected = False
        self._isolated = 0
        self._t_detect = math.nan

    def _discrete(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        # ZOH: expm of the augmented matrix gives Phi and Gamma together.
        if h not in self._cache:
            n, m = self._B.shape
            M = np.zeros((n + m, n + m))
            M[:n, :n], M[:n, n:] = self._A * h, self._B * h
            E = expm(M)
            self._cache[h] = (E[:n, :n], E[:n, n:])
        return self._cache[h]

    def step(self, u, y, h) -> StepResult:
        """Consume u(t_k), y(t_k); report the residual of t_k and advance to t_k + h."""
        u = np.asarray(u, float)
        y = np.asarray(y, float)
        h = float(h)
        if u.shape != (len(self.input_names),) or y.shape != (len(self.output_names),):
            raise KernelInputError(f"u must have {len(self.input_names)} and y "
                                   f"{len(self.output_names)} entries")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            raise KernelInputError("u or y contains NaN or inf")
        if not (math.isfinite(h) and h > 0):
            raise KernelInputError(f"step size h = {h!r} must be finite and > 0")
        Phi, Gam = self._discrete(h)
        r = y - self._C @ self._xh
        self._xh = Phi @ self._xh + Gam @ u + self._L * h @ r
        q = len(self.surface_names)
        measure = np.full(q, float(np.linalg.norm(r)))
        thr = np.full(q, self._params["threshold_floor"]
                      + self._params["threshold_gain"] * float(np.linalg.norm(u)))
        alarm = measure > thr
        self._alarm_run = np.where(alarm, self._alarm_run + 1, 0)
        t = self._t
        if not self._detected and np.any(self._alarm_run >= self._params["confirmation_steps"]):
            self._detected = True
            self._isolated = int(np.argmax(np.abs(r[:q]))) + 1
            self._t_detect = t
        degree = np.full(q, math.nan)
        status = np.zeros(q, dtype=np.int64)
        if self._detected and self._params["estimate_fault_degree"]:
            k = self._isolated - 1
            degree[k] = min(1.0, float(measure[k]))
            status[k] = 2
        self._t = t + h
        damaged = np.arange(1, q + 1) == self._isolated  # a single fault, when isolated
        return StepResult(t, r, measure, thr, alarm, degree, status, self._detected,
                          self._isolated, self._t_detect, np.full(q, math.nan), degree.copy(),
                          np.ones(q), float(np.linalg.norm(u)), self._t_detect,
                          int(self._isolated > 0), damaged, np.zeros(q, bool),
                          np.full(q, math.nan))

    def get_state(self) -> bytes:
        """Complete internal state as bytes (JSON; floats round-trip exactly)."""
        return json.dumps({"t": self._t, "xh": self._xh.tolist(),
                           "run": self._alarm_run.tolist(), "det": self._detected,
                           "iso": self._isolated, "td": self._t_detect,
                           "params": self._params}).encode()

    def set_state(self, state: bytes) -> None:
        """Restore a state from :meth:`get_state`."""
        s = json.loads(state)
        self._t, self._xh = s["t"], np.asarray(s["xh"], float)
        self._alarm_run = np.asarray(s["run"], dtype=np.int64)
        self._detected, self._isolated, self._t_detect = s["det"], s["iso"], s["td"]
        self._params = s["params"]
