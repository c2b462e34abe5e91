"""One fmpy host for every FMU this project runs: an ``FMU2Slave`` with its variables by
name, a logger that keeps the FMU's own messages, and errors that carry them.

fmpy raises ``FMICallException`` for any status above ``fmi2Warning`` (Discard, Error,
Fatal), with only the status in its text; :meth:`FmuInstance.call` turns that into a
:class:`~fdf_fmu.errors.CosimError` that names the call and quotes what the FMU logged.
"""

from __future__ import annotations

import shutil
import tempfile

from ..errors import CosimError
from .record import recorded_outputs

__all__ = ["FmuInstance", "OK", "WARNING", "DISCARD", "ERROR", "FATAL"]

OK, WARNING, DISCARD, ERROR, FATAL = range(5)


class FmuInstance:
    """An FMU instance in this process (co-simulation), its log collected.

    Parameters
    ----------
    path : path-like
        The ``.fmu``.
    name : str
        Instance name (it prefixes the FMU's log messages).
    logging_on : bool
        ``loggingOn`` of ``fmi2Instantiate``.
    unzipped : path-like, optional
        An already extracted copy to use (not deleted by :meth:`close`); default: extract
        into a temporary folder that :meth:`close` removes.
    """

    def __init__(self, path, name: str, *, logging_on: bool = True, unzipped=None):
        import fmpy
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackLoggerTYPE)
        self.md = read_model_description(str(path))
        self._owns_dir = unzipped is None
        self.dir = str(unzipped) if unzipped is not None else extract(
            str(path), tempfile.mkdtemp(prefix="fdf_fmu_unzip_"))
        self.messages: list[tuple[int, str, str]] = []  # (status, category, message)

        def logger(component, instance, status, category, message):
            self.messages.append((status, (category or b"").decode(errors="replace"),
                                  (message or b"").decode(errors="replace")))

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
        self._callbacks = cb  # the ctypes callbacks must outlive the instance
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.dir,
                             modelIdentifier=self.md.coSimulation.modelIdentifier,
                             instanceName=name)
        self._freed = False
        try:
            self.fmu.instantiate(callbacks=cb, loggingOn=logging_on)
        except Exception:
            self._cleanup_dir()
            raise CosimError(f"{self.md.modelName}: fmi2Instantiate failed; FMU log: "
                             + self.log_text()) from None

    def log_text(self, last: int = 5) -> str:
        """The FMU's last ``last`` log messages, one line."""
        return " | ".join(m for _, _, m in self.messages[-last:]) or "(nothing logged)"

    def call(self, what: str, *args):
        """Call ``FMU2Slave.<what>``; a failing status raises CosimError with the log."""
        from fmpy.fmi1 import FMICallException
        try:
            return getattr(self.fmu, what)(*args)
        except FMICallException as exc:
            raise CosimError(f"{self.md.modelName}.{what} failed ({exc}); FMU log: "
                             + self.log_text()) from None

    def status(self, what: str, *args) -> int:
        """Call ``FMU2Slave.<what>`` and return its FMI status instead of raising
        (``doStep`` through fmpy's raw ``fmi2DoStep``: its wrapper drops a warning)."""
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi2 import fmi2True
        try:
            if what == "doStep":
                return int(self.fmu.fmi2DoStep(self.fmu.component, *args, fmi2True))
            getattr(self.fmu, what)(*args)
            return OK
        except FMICallException as exc:
            return exc.status

    def initialize(self, start_time: float = 0.0, reals=None, integers=None) -> None:
        """setupExperiment, enterInitializationMode, the start values, exitInitializationMode."""
        self.call("setupExperiment", None, start_time)
        self.call("enterInitializationMode")
        if reals:
            self.call("setReal", [self.vr[n] for n in reals], list(reals.values()))
        if integers:
            self.call("setInteger", [self.vr[n] for n in integers], list(integers.values()))
        self.call("exitInitializationMode")

    def outputs_by_type(self):
        """The output variables grouped by type: ``{"Real": [...], ...}`` (no Strings)."""
        return recorded_outputs(self.md.modelVariables)

    def read(self, variables_by_type) -> dict:
        """Current values of the given variables, by name."""
        getters = {"Real": "getReal", "Integer": "getInteger", "Boolean": "getBoolean"}
        res = {}
        for vtype, vs in variables_by_type.items():
            if vs:
                values = self.call(getters[vtype], [v.valueReference for v in vs])
                res.update({v.name: x for v, x in zip(vs, values)})
        return res

    def get_string(self, name: str) -> str:
        return self.call("getString", [self.vr[name]])[0].decode(errors="replace")

    def close(self) -> None:
        """Terminate (if it can) and free the instance; remove its extracted copy."""
        if not self._freed:
            self._freed = True
            try:
                self.fmu.terminate()
            except Exception:  # a failed FMU may refuse terminate; free it regardless
                pass
            self.fmu.freeInstance()
        self._cleanup_dir()

    def _cleanup_dir(self):
        if self._owns_dir:
            shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
