"""pythonfmu slave of the pass-through FMU: inputs copied to outputs, nothing else.

A speed floor for benchmarks: it uses pythonfmu's own per-variable getters and
setters (no overrides), so comparing it with the filter FMU at equal variable counts
separates what pythonfmu costs from what the filter costs.  The script is copied into
the FMU under a content-derived module name, like the filter slave.
"""

from __future__ import annotations

import json
from pathlib import Path

from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real

__all__ = ["PassThroughSlave", "passthrough_interface", "CONFIG_FILE"]

CONFIG_FILE = "passthrough.json"
"""Name of the configuration file in ``resources`` (n_in, n_out, model identifier)."""


def passthrough_interface(n_in: int, n_out: int) -> list:
    """The pass-through FMU's variables in value-reference order (build host only).

    Parameters
    ----------
    n_in, n_out : int

    Returns
    -------
    list of fdf_fmu.fmu.interface.InterfaceVariable
    """
    from fdf_fmu.fmu.interface import InterfaceVariable

    return ([InterfaceVariable(f"in[{i}]", "Real", "input", "continuous", None,
                               f"Input {i}", "1", 0.0, role="u") for i in range(1, n_in + 1)]
            + [InterfaceVariable(f"out[{j}]", "Real", "output", "discrete", "exact",
                                 f"Copy of in[{(j - 1) % n_in + 1}] at the last doStep", "1", 0.0)
               for j in range(1, n_out + 1)])


class PassThroughSlave(Fmi2Slave):
    """Copies ``in[(j - 1) mod n_in + 1]`` to ``out[j]`` at each doStep."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        config = json.loads((Path(self.resources) / CONFIG_FILE).read_text(encoding="utf-8"))
        self.modelName = config["model_identifier"]
        self.description = "Pass-through FMU (speed reference)"
        n_in, n_out = config["n_in"], config["n_out"]
        self._in_names = [f"in[{i}]" for i in range(1, n_in + 1)]
        self._out_names = [f"out[{j}]" for j in range(1, n_out + 1)]
        self._sources = [self._in_names[(j - 1) % n_in] for j in range(1, n_out + 1)]
        for name in self._in_names:
            setattr(self, name, 0.0)
            self.register_variable(Real(name, causality=Fmi2Causality.input,
                                        variability=Fmi2Variability.continuous,
                                        description=f"Input {name}"))
        for name, source in zip(self._out_names, self._sources):
            setattr(self, name, 0.0)
            self.register_variable(Real(name, causality=Fmi2Causality.output,
                                        variability=Fmi2Variability.discrete,
                                        initial=Fmi2Initial.exact,
                                        description=f"Copy of {source} at the last doStep"))

    def do_step(self, current_time: float, step_size: float) -> bool:
        for name, source in zip(self._out_names, self._sources):
            setattr(self, name, getattr(self, source))
        return True
