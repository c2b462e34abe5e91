"""The native filter FMU: the runtime kernel as generated C99, no Python in the host.

:func:`build_native_fmu` writes ``FaultDetectionFilterNative.fmu`` (FMI 2.0
co-simulation) from a detector spec and the FMU interface contract
(:func:`fdf_fmu.fmu.interface.filter_interface`): the same variable names, value
references, types, units and descriptions as the pythonfmu FMU.

The C is the generic FMI glue ``c/fmi2_glue.{h,c}`` (state machine, value references,
logging, error state, FMU state; the plant FMU ships the same files) over the filter's
model part ``c/fdf_*.c`` (one file
per kernel stage: bank and evaluation, the seed's isolation and estimator, the
hypothesis-tested diagnosis with the delay and actuator lines, the u/y pairing check,
and the model glue).  Per detector this module writes only data:

* ``glue_config.h``: identifier, GUID, the number of variables;
* ``filter_config.h``: the dimensions, the first value reference of every block of
  the contract (checked contiguous here), the parameter indices;
* ``filter_data.c``: the variable table and start values, and for every shipped step
  size the kernel's own step constants (its ``Discretisation`` for that step: the
  product matrix, the closed loops, the fault directions and detection spaces, the
  pairing check's product), the settings vectors, ranges and names.
  For the diagnosis: the kernel's ``DiagnosisModel`` of every step (the predictor gain
  from its Riccati solution, ``G``, the whitening and ``W C``, the signature drives, the
  hypothesis tables; the block's free-response rows ``W C Π_j`` are a running product in
  the state, as the kernel's), its numerical constants (ridge, energy floor), the delay
  line's lags and the actuator line's matrices.  The C solves only the small nuisance systems (the
  kernel's equilibrated block and ridge, LU with partial pivoting; the kernel calls
  LAPACK gesv).

The settings that size those tables (:data:`~fdf_fmu.runtime.settings.DIAGNOSIS_STRUCTURE`:
the diagnosis windows, nuisances and observer) are fixed at build: any other value is
refused with fmi2Error naming the built one.

Step sizes: the designs of the steps given at build are shipped; any other step is
refused with ``fmi2Error`` naming the allowed ones, and
``canHandleVariableCommunicationStepSize`` is true only when more than one step is
shipped.  Nothing read from a file becomes code: numbers are written with ``repr``
(exact round trip), names as C string literals with every byte outside
``[A-Za-z0-9_]`` escaped, descriptions only into XML (escaped by the renderer).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FdfError, KernelInputError
from . import packaging
from ..runtime.settings import DIAGNOSIS_STRUCTURE
from .interface import GLUE_LOG_CATEGORIES, NO_ESTIMATE, NOT_DETECTED, filter_interface

__all__ = ["build_native_fmu", "native_fmu_is_current", "native_fmu_steps", "ships_step",
           "NativeBuildError",
           "NATIVE_IDENTIFIER", "NATIVE_SOURCES", "native_platforms"]

NATIVE_IDENTIFIER = "FaultDetectionFilterNative"
#: The generic C files, in ``fdf_fmu/fmu/c``.
NATIVE_SOURCES = ("fmi2_glue.h", "fmi2_glue.c", "fdf_filter.h", "fdf_bank.c",
                  "fdf_isolation.c", "fdf_estimator.c", "fdf_diagnosis.c", "fdf_alignment.c",
                  "fdf_model.c")
_C_DIR = Path(__file__).resolve().parent / "c"
_GENERATOR_VERSION = "2"
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
#: The parameters the C knows by name (fdf_filter.h uses FDF_P_<NAME>).
_C_PARAMETERS = ("threshold_mode", "threshold_scale", "window_time", "input_time_constant",
                 "state_weight", "persistence_time", "isolation_confirm_time", "min_purity",
                 "purity_margin", "degree_std_gate", "degree_std_inflation",
                 "diagnosis_threshold", "diagnosis_penalty", "pair_relative_penalty",
                 "diagnosis_margin", "degree_floor", "model_error_level", "degree_model_error_level",
                 "degree_model_uncertainty", "consistency_budget", "consistency_budget_exponent",
                 "diagnosis_window",
                 "diagnosis_window_spacing", "diagnosis_min_window", "diagnosis_interval",
                 "lag_nuisances", "lag_nuisance_std", "actuator_nuisance_std",
                 "turbulence_rms", "turbulence_time", "degree_min_time")
_TYPES = {"Real": "GLUE_REAL", "Integer": "GLUE_INTEGER", "Boolean": "GLUE_BOOLEAN",
          "String": "GLUE_STRING"}
_CAUSALITY = {"input": "GLUE_INPUT", "output": "GLUE_OUTPUT", "parameter": "GLUE_PARAMETER",
              "calculatedParameter": "GLUE_CALCULATED_PARAMETER"}


class NativeBuildError(FdfError):
    """The native filter FMU cannot be built (the message says why)."""


def native_platforms() -> tuple[str, ...]:
    """linux64, plus win64 when the mingw-w64 cross compiler is on ``PATH``."""
    from .plant import WIN64_COMPILER
    return ("linux64", "win64") if shutil.which(WIN64_COMPILER) else ("linux64",)


# ----------------------------------------------------------------- C text helpers

def _c_double(v) -> str:
    v = float(v)
    if v != v:
        raise NativeBuildError("a NaN cannot be written into the filter's C data")
    if v in (float("inf"), float("-inf")):
        return "HUGE_VAL" if v > 0 else "(-HUGE_VAL)"
    r = repr(v)  # the shortest string that reads back as the same double
    return r if ("." in r or "e" in r or "n" in r) else r + ".0"


def _c_string(text: str) -> str:
    """A C string literal: letters, digits and ``_`` as they are, every other byte as an
    octal escape, so no byte of a name can end the literal or start a comment."""
    out = []
    for b in str(text).encode("utf-8"):
        c = chr(b)
        out.append(c if (c.isascii() and (c.isalnum() or c == "_")) else f"\\{b:03o}")
    return '"' + "".join(out) + '"'


def _array(ctype: str, name: str, dims: str, values) -> str:
    """A C array definition; ``dims`` like ``[FDF_NSTEPS][FDF_Q][FDF_N * FDF_N]`` (the
    values are nested to the number of bracket pairs, the last one flat)."""
    depth = dims.count("[")
    a = np.asarray(values, dtype=float if ctype == "double" else int)
    fmt = _c_double if ctype == "double" else (lambda x: str(int(x)))

    def flat(x):
        x = np.ravel(x)
        return ",\n  ".join(", ".join(fmt(v) for v in x[i:i + 6]) for i in range(0, x.size, 6))

    def nested(x, level):
        if level == depth - 1:
            return "{" + flat(x) + "}"
        return "{" + ",\n ".join(nested(x[i], level + 1) for i in range(x.shape[0])) + "}"

    a = a.reshape(a.shape[:depth - 1] + (-1,)) if depth > 1 else a.ravel()
    return f"const {ctype} {name}{dims} = " + nested(a, 0) + ";\n"


# ----------------------------------------------------------------- the design data

@dataclass(frozen=True)
class _Design:
    """What the C needs of a kernel for the shipped step sizes."""

    kernel: object
    steps: tuple
    discretisations: tuple
    alignment: tuple  # (K, beta) per step
    variables: tuple
    diagnoses: tuple  # the kernel's DiagnosisModel per step
    delay: object     # the kernel's DelayLine
    actuators: tuple  # the kernel's ActuatorLine per step (empty: the inputs are positions)

    @property
    def d0(self):
        return self.discretisations[0]


def _design(spec: dict, steps) -> _Design:
    from ..runtime import DetectorKernel
    from ..runtime.alignment import AlignmentMonitor
    kernel = DetectorKernel.from_spec(json.loads(json.dumps(spec)))
    steps = tuple(float(h) for h in (steps or [kernel.step_size]))
    for h in steps:
        if not (np.isfinite(h) and h > 0):
            raise NativeBuildError(f"step size {h!r} must be a positive finite number")
    if len(set(steps)) != len(steps):
        raise NativeBuildError(f"step sizes {list(steps)} are not distinct")
    # the kernel's own constants for each step (what its step() would use there); a step
    # it refuses (another than the design step under a declared delay) is not shipped
    try:
        contexts = [kernel._context(h) for h in steps]  # noqa: SLF001 - read only
    except KernelInputError as exc:
        raise NativeBuildError(f"cannot ship step size(s) {list(steps)}: {exc}") from None
    discs = tuple(c.d for c in contexts)
    if any(not np.array_equal(d.orders, discs[0].orders) for d in discs):
        raise NativeBuildError("the shipped step sizes give different sampled-data detection "
                               f"orders ({[d.orders.tolist() for d in discs]}); ship one at a "
                               "time")
    # the pairing check runs beside the bank: on the airframe, fed what the bank is fed
    # (the modelled positions when the inputs are commands, the aligned sample)
    bank_model = kernel.bank_model
    monitor = AlignmentMonitor(bank_model.C, bank_model.D, kernel.output_whitening,
                               kernel.settings.window_time)
    align = tuple(monitor._product(h, kernel.observer_matrices)[:2] for h in steps)  # noqa: SLF001
    names = [p["name"] for p in kernel.parameter_info]
    if tuple(names) != _C_PARAMETERS:
        raise NativeBuildError(f"the kernel's parameters {names} are not those the native "
                               f"C implements {list(_C_PARAMETERS)}: extend fdf_filter.h")
    actuators = tuple(c.act for c in contexts) if contexts[0].act is not None else ()
    return _Design(kernel, steps, discs, align, filter_interface(kernel).variables,
                   tuple(c.dm for c in contexts), kernel._delay, actuators)  # noqa: SLF001


def _first_vrs(variables) -> dict:
    """The first value reference of every block (``u[1..]``, ``alarm[1..]``, ``isolated_
    surface``, ...), checked contiguous: the C addresses a block as first + k."""
    blocks: dict[str, list[int]] = {}
    for vr, v in enumerate(variables):
        key = v.name.split("[")[0] if v.role != "parameter" else "parameters"
        blocks.setdefault(key, []).append(vr)
    for key, vrs in blocks.items():
        if vrs != list(range(vrs[0], vrs[0] + len(vrs))):
            raise NativeBuildError(f"the contract's {key} variables are not consecutive "
                                   f"value references ({vrs}); the C needs blocks")
    return {k: v[0] for k, v in blocks.items()}


def _filter_config(des: _Design) -> str:
    d = des.d0
    first = _first_vrs(des.variables)
    from ..runtime import alignment, diagnosis
    from ..runtime.kernel import DEGREE_SIGNIFICANCE, MAX_STATE_AGE
    lines = ["/* Generated by fdf_fmu.fmu.native: dimensions, value-reference blocks and",
             " * parameter indices of this detector (see fdf_filter.h). */",
             "#ifndef FDF_FILTER_CONFIG_H", "#define FDF_FILTER_CONFIG_H"]
    dims = {"N": d.n, "MU": d.mu, "MY": d.my, "NF": d.nf, "Q": d.q, "V": d.vmax,
            "NSTEPS": len(des.steps), "NPARAM": len(_C_PARAMETERS),
            "DOF_POSITIVE": int(d.dof_positive)}
    dm = des.diagnoses[0]
    dims.update({"NA": dm.na, "NW": dm.n_windows, "DG_NSIG": dm.n_sig_nuisance + dm.q,
                 "DG_NSN": dm.n_sig_nuisance, "DG_NLAG_IN": dm.n_lag_in,
                 "DG_NLAG_OUT": dm.n_lag_out, "DG_NACT_SCALE": dm.n_act, "DG_NUNC": dm.n_unc,
                 "DG_NN": dm.n_nuisance, "DG_P1": dm.width, "DG_H": len(dm.hyps),
                 "DG_NPAIR": len(dm.pairs), "DG_WINDOW_STEPS": dm.window_steps,
                 "DG_SPACING_STEPS": dm.spacing_steps, "DG_L": dm.interval_steps,
                 "DG_START_STEPS": dm.start_steps,
                 "DLEN": des.delay.length, "NACT": des.actuators[0].n if des.actuators else 0,
                 "ACTUATED": int(bool(des.actuators))})
    lines += [f"#define FDF_{key} {value}" for key, value in dims.items()]
    for name, vr in first.items():
        lines.append(f"#define FDF_VR_{name.upper()} {vr}")
    lines += [f"#define FDF_P_{name.upper()} {i}" for i, name in enumerate(_C_PARAMETERS)]
    lines += [f"#define FDF_NO_ESTIMATE ({_c_double(NO_ESTIMATE)})",
              # the kernel counts the diagnosis windows in steps of its design step
              f"#define FDF_DESIGN_STEP {_c_double(des.kernel.step_size)}",
              f"#define FDF_NOT_DETECTED ({_c_double(NOT_DETECTED)})",
              # the diagnosis' numerical constants, the kernel's own
              f"#define FDF_DG_NUISANCE_RIDGE {_c_double(diagnosis.NUISANCE_RIDGE)}",
              f"#define FDF_DG_ENERGY_FLOOR {_c_double(diagnosis.ENERGY_FLOOR)}",
              f"#define FDF_DG_PAIR_COLLINEARITY {_c_double(diagnosis.PAIR_COLLINEARITY)}",
              f"#define FDF_DG_TIE_TOLERANCE {_c_double(diagnosis.TIE_TOLERANCE)}",
              f"#define FDF_DEGREE_SIGNIFICANCE {_c_double(DEGREE_SIGNIFICANCE)}",
              f"#define FDF_DG_MAX_AGE {int(MAX_STATE_AGE)}",
              f"#define FDF_DG_CONSISTENCY_Z {_c_double(diagnosis.CONSISTENCY_Z)}",
              f"#define FDF_DG_SECOND_SURFACE_Z {_c_double(diagnosis.SECOND_SURFACE_Z)}",
              "#define FDF_DG_MISMATCH_CONFIRM_FACTOR "
              f"{_c_double(diagnosis.MISMATCH_CONFIRM_FACTOR)}",
              f"#define FDF_ALIGN_RATIO {_c_double(alignment.RATIO)}",
              f"#define FDF_ALIGN_FLOOR {_c_double(alignment.FLOOR)}",
              f"#define FDF_ALIGN_HOLD {_c_double(alignment.HOLD)}",
              f"#define FDF_SKEW_EARLY {_c_string(alignment.SKEW_TEXT[1])}",
              f"#define FDF_SKEW_LATE {_c_string(alignment.SKEW_TEXT[-1])}",
              "extern const double fdf_start_values[];",
              "extern const double fdf_mid_outputs[];",
              "extern const int fdf_columns[];",
              "extern const int fdf_codes[];", "#endif", ""]
    return "\n".join(lines)


def _glue_config(identifier: str, guid: str, des: _Design) -> str:
    return ("/* Generated by fdf_fmu.fmu.native: what the glue needs (fmi2_glue.h). */\n"
            "#ifndef FDF_GLUE_CONFIG_H\n#define FDF_GLUE_CONFIG_H\n"
            f"#define GLUE_MODEL_IDENTIFIER {_c_string(identifier)}\n"
            f"#define GLUE_GUID {_c_string(guid)}\n"
            f"#define GLUE_N_VARIABLES {len(des.variables)}\n"
            "#define GLUE_MESSAGE_SIZE 1024\n#endif\n")


def _variable_table(des: _Design) -> str:
    rows, starts = [], []
    for v in des.variables:
        rows.append(f"  {{{_c_string(v.name)}, {_TYPES[v.type]}, {_CAUSALITY[v.causality]}, "
                    f"{int(v.variability == 'fixed')}}}")
        start = des.kernel.step_size if v.role == "design_step_size" else v.start
        starts.append(0.0 if v.type == "String" else float(start))
    return ("const GlueVariable glue_variables[GLUE_N_VARIABLES] = {\n" + ",\n".join(rows)
            + "\n};\n" + _array("double", "fdf_start_values", "[GLUE_N_VARIABLES]", starts))


def _parameter_table(des: _Design) -> str:
    rows = []
    for p in des.kernel.parameter_info:
        lo = -np.inf if p["min"] is None else p["min"]
        hi = np.inf if p["max"] is None else p["max"]
        from ..runtime.settings import TUNABLE
        rows.append(f"  {{{_c_string(p['name'])}, {_c_double(p['value'])}, {_c_double(lo)}, "
                    f"{_c_double(hi)}, {int(p['type'] == 'Integer')}, "
                    f"{int(TUNABLE[p['name']].min_exclusive)}, "
                    f"{int(p['name'] in DIAGNOSIS_STRUCTURE)}}}")
    return "const FdfParameter fdf_parameters[FDF_NPARAM] = {\n" + ",\n".join(rows) + "\n};\n"


def _step_data(des: _Design) -> str:
    ds = des.discretisations
    nrow = ds[0].M.shape[0]
    out = [_array("double", "fdf_steps", "[FDF_NSTEPS]", des.steps),
           _array("double", "fdf_M", "[FDF_NSTEPS][FDF_NROW * FDF_NCOL]",
                  [d.M[:nrow] for d in ds]),
           _array("double", "fdf_Phi", "[FDF_NSTEPS][FDF_N * FDF_N]", [d.Phi for d in ds]),
           _array("double", "fdf_Gam", "[FDF_NSTEPS][FDF_N * FDF_MU]", [d.Gam for d in ds]),
           _array("double", "fdf_G", "[FDF_NSTEPS][FDF_Q][FDF_N * FDF_N]", [d.G for d in ds]),
           _array("double", "fdf_gamma", "[FDF_NSTEPS][FDF_Q][FDF_N]", [d.gamma for d in ds]),
           _array("double", "fdf_T", "[FDF_NSTEPS][FDF_Q][FDF_N * FDF_V]", [d.T for d in ds]),
           _array("double", "fdf_align_K", "[FDF_NSTEPS][FDF_AROWS * FDF_ACOLS]",
                  [K for K, _ in des.alignment]),
           _array("double", "fdf_align_beta", "[FDF_NSTEPS]", [b for _, b in des.alignment])]
    dms = des.diagnoses
    for name, dims, values in (
            ("Phi", "[FDF_NA * FDF_NA]", [dm.Phi for dm in dms]),
            ("Gam", "[FDF_NA * FDF_MU]", [dm.Gam for dm in dms]),
            ("K", "[FDF_NA * FDF_MY]", [dm.K for dm in dms]),
            ("G", "[FDF_NA * FDF_NA]", [dm.G for dm in dms]),
            ("W", "[FDF_MY * FDF_MY]", [dm.W for dm in dms]),
            # the kernel's W @ C, the product it forms first (W @ C @ psi)
            ("WC", "[FDF_MY * FDF_NA]", [dm.WC for dm in dms]),
            ("bias", "[FDF_NA * FDF_MY]", [dm.bias_drive for dm in dms]),
            ("sgam", "[FDF_NA * FDF_Q]", [dm.surface_gamma for dm in dms]),
            # the input-lag drive Phi B (the continuous B: not per step, but Phi is)
            ("lag_in", "[FDF_NA * FDF_MU]", [dm.lag_in_drive for dm in dms]),
            # the actuators' time-scale drives (at least one, zero, when there are none)
            ("act", "[FDF_DG_NACT_SCALE_ALLOC * FDF_NA * FDF_NA]",
             [dm.act_drive if dm.n_act else np.zeros((1, dm.na, dm.na)) for dm in dms]),
            # the uncertain airframe entries' drives (at least one, zero, when none)
            ("unc_x", "[FDF_DG_NUNC_ALLOC * FDF_NA * FDF_NA]",
             [dm.unc_state_drive if dm.n_unc else np.zeros((1, dm.na, dm.na)) for dm in dms]),
            ("unc_u", "[FDF_DG_NUNC_ALLOC * FDF_NA * FDF_MU]",
             [dm.unc_input_drive if dm.n_unc else np.zeros((1, dm.na, dm.Gam.shape[1]))
              for dm in dms])):
        out.append(_array("double", f"fdf_dg_{name}", "[FDF_NSTEPS]" + dims, values))
    na = des.actuators[0].n if des.actuators else 0
    mu = des.d0.mu

    def pad(a, rows, cols):  # the C arrays hold at least one column and row
        b = np.zeros((max(rows, 1), max(cols, 1)))
        b[:a.shape[0], :a.shape[1]] = a
        return b
    acts = des.actuators or tuple(None for _ in des.steps)
    for name, dims, get in (
            ("Phi", "[FDF_NACT_ALLOC * FDF_NACT_ALLOC]", lambda a: pad(a.Phi, na, na)),
            ("Gam", "[FDF_NACT_ALLOC * FDF_MU]", lambda a: pad(a.Gam, na, mu)[:max(na, 1), :mu]),
            ("C", "[FDF_MU * FDF_NACT_ALLOC]", lambda a: pad(a.C, mu, na)),
            ("D", "[FDF_MU * FDF_MU]", lambda a: a.D),
            ("Ex", "[FDF_N * FDF_NACT_ALLOC]", lambda a: pad(a.Ex, des.d0.n, na)),
            ("Eu", "[FDF_N * FDF_MU]", lambda a: a.Eu)):
        sizes = {"FDF_NACT_ALLOC": 1, "FDF_MU": mu, "FDF_N": des.d0.n}
        values = [get(a) if a is not None else np.zeros(np.prod(
            [sizes[x] for x in dims[1:-1].split(" * ")])) for a in acts]
        out.append(_array("double", f"fdf_act_{name}", "[FDF_NSTEPS]" + dims, values))
    return "".join(out)


def _diagnosis_data(des: _Design) -> str:
    """The step-independent tables of the diagnosis: output matrices, hypotheses (the
    kernel's own tables, none first), the delay line's lags."""
    dm = des.diagnoses[0]
    for other in des.diagnoses[1:]:
        if not all(np.array_equal(getattr(other, k), getattr(dm, k))
                   for k in ("C", "D", "Ac", "Bc", "nuisance_prior")):
            raise NativeBuildError("the diagnosis output matrices differ between the "
                                   "shipped step sizes")
    return "".join([
        _array("double", "fdf_dg_C", "[FDF_MY * FDF_NA]", dm.C),
        _array("double", "fdf_dg_D", "[FDF_MY * FDF_MU]", dm.D),
        # the continuous model (the latency signatures' predicted output derivative)
        _array("double", "fdf_dg_Ac", "[FDF_NA * FDF_NA]", dm.Ac),
        _array("double", "fdf_dg_Bc", "[FDF_NA * FDF_MU]", dm.Bc),
        # the lags' prior precision on the nuisance diagonal (0: none)
        _array("double", "fdf_dg_prior", "[FDF_DG_NN]", dm.nuisance_prior),
        _array("int", "fdf_dg_input_index", "[FDF_Q]", dm.input_index),
        _array("int", "fdf_dg_pairs", "[2 * FDF_DG_NPAIR + 1]",
               np.append(np.ravel(dm.pairs), -1)),
        _array("int", "fdf_dg_members", "[FDF_DG_H * FDF_Q]", dm.members.astype(int)),
        _array("int", "fdf_dg_slots", "[2 * FDF_DG_H]", dm.slots),
        _array("int", "fdf_dg_size", "[FDF_DG_H - 1]", dm.size),
        _array("int", "fdf_delay_lag", "[FDF_MU + FDF_MY]", des.delay.lag)])


def _constant_data(des: _Design) -> str:
    k, d = des.kernel, des.d0
    arrays = k._arrays  # noqa: SLF001 - the settings vectors as the kernel uses them
    lo, hi = k._lo, k._hi  # noqa: SLF001 - the plausible ranges of [u, y]
    my_lo, my_hi = lo[d.mu:], hi[d.mu:]
    mid = np.clip(0.0, my_lo, my_hi)
    from ..runtime.diagnosis import degree_error_weights
    from .interface import SurfaceOrder
    order = SurfaceOrder(k.surface_names, k.input_names)
    columns = [int(c) if c < d.q else -1 for c in order.columns]
    return "".join([
        _array("double", "fdf_C", "[FDF_MY * FDF_N]", d.C),
        _array("int", "fdf_surface_filter", "[FDF_Q]", d.surface_filter),
        _array("int", "fdf_input_index", "[FDF_Q]", d.input_index),
        _array("int", "fdf_orders", "[FDF_Q]", d.orders),
        _array("double", "fdf_lo", "[FDF_MU + FDF_MY]", lo),
        _array("double", "fdf_hi", "[FDF_MU + FDF_MY]", hi),
        _array("double", "fdf_mid_outputs", "[FDF_MY]", mid),
        _array("double", "fdf_T0", "[FDF_Q]", arrays.T0),
        _array("double", "fdf_k", "[FDF_Q]", arrays.k),
        _array("double", "fdf_fixed", "[FDF_Q]", arrays.fixed),
        _array("double", "fdf_dg_degree_weight", "[FDF_Q]",
               degree_error_weights(k.settings, d.q)),
        _array("double", "fdf_whiten", "[FDF_MY]", arrays.whiten),
        _array("double", "fdf_align_whiten", "[FDF_MY]", k.output_whitening),
        _array("double", "fdf_noise_p", "[FDF_Q]", arrays.noise_p),
        _array("double", "fdf_noise_r", "[FDF_Q]", arrays.noise_r),
        _array("int", "fdf_columns", "[FDF_MU]", columns),
        _array("int", "fdf_codes", "[FDF_Q + 1]", order.codes),
        "const char *const fdf_input_names[FDF_MU] = {"
        + ", ".join(_c_string(n) for n in k.input_names) + "};\n",
        "const char *const fdf_output_names[FDF_MY] = {"
        + ", ".join(_c_string(n) for n in k.output_names) + "};\n"])


def _filter_data(des: _Design) -> str:
    return ("/* Generated by fdf_fmu.fmu.native: the detector as C data (numbers and escaped\n"
            " * names only) -- the kernel's step constants for every shipped step size. */\n"
            "#include <math.h>\n#include \"fmi2_glue.h\"\n#include \"fdf_filter.h\"\n\n"
            + _variable_table(des) + _parameter_table(des) + _step_data(des)
            + _constant_data(des) + _diagnosis_data(des))


# ----------------------------------------------------------------- XML and docs

def _native_text(v, des: _Design) -> str:
    """A variable's description as this FMU behaves: it refuses another step size or
    another value of a setting that sizes its tables (the pythonfmu FMU takes both)."""
    if v.role == "design_step_size":
        steps = ", ".join(f"{h!r}" for h in des.steps)
        return (f"Communication step the filter was built for (the first of {steps} s); "
                "another step size is refused with fmi2Error naming the built ones")
    if v.role == "parameter" and v.name in DIAGNOSIS_STRUCTURE:
        return (f"{v.description}; fixed when this FMU was built: another value is refused "
                "with fmi2Error (rebuild to change it)")
    return v.description


def _model_description(des: _Design, identifier: str, guid: str, sources) -> bytes:
    rows = []
    for v in des.variables:
        start = None
        if v.role == "design_step_size":
            start = None
        elif v.causality in ("input", "parameter") or v.initial == "exact":
            start = ("true" if v.start else "false") if v.type == "Boolean" else \
                str(v.start) if v.type in ("Integer", "String") else repr(float(v.start))
        rows.append({**v.__dict__, "start_text": start, "description": _native_text(v, des)})
    outputs = [i for i, v in enumerate(des.variables, 1) if v.causality == "output"]
    xml = packaging.render(
        "native_model_description.xml.j2", identifier=identifier, guid=guid,
        description="Beard-Jones fault detection filter bank for aircraft control-surface "
                    "damage (Hu & Liu 2001), generated C99 (no Python needed): detects, "
                    "isolates and estimates the damage degree of a surface from surface "
                    "commands u and measurements y",
        version=packaging.package_version(), generator_version=_GENERATOR_VERSION,
        variable_step="true" if len(des.steps) > 1 else "false",
        source_files=[s for s in sources if s.endswith(".c")], step=repr(des.steps[0]),
        variables=rows, outputs=outputs, log_categories=GLUE_LOG_CATEGORIES)
    final = packaging.finalize_model_description(xml.encode("utf-8"), des.variables)
    return final.replace(packaging.GUID_PLACEHOLDER.encode(), guid.encode())


def _documentation(des: _Design, identifier: str) -> bytes:
    steps = ", ".join(f"{h:g}" for h in des.steps)
    sections = [
        ("Delivery", "<p>This FMU needs no Python: any FMI 2.0 co-simulation importer "
         "(FMI Library, fmpy, libcosim, a plain C host) on linux64 or win64 loads it. It is "
         "generated from the same detector spec and interface contract as the pythonfmu FMU "
         "<code>FaultDetectionFilter</code> and is tested back to back against the kernel.</p>"),
        ("Step sizes", f"<p>Designs shipped for h = {steps} s. Any other step returns "
         "fmi2Error naming these.</p>"),
        ("Errors", "<p>A sample that cannot be used (an input not finite or outside its "
         "[min, max], a step that would make the state non-finite) returns fmi2Warning: "
         "the step is done without it (the filter predicts over it) and the master goes "
         "on; after a refused parameter value doStep returns fmi2Discard, the sample not "
         "used in the same way, until the parameter is set validly; "
         "<code>rejected_samples</code> counts them and <code>error_message</code> says why. "
         "Every other refused call (wrong state, unknown value reference, a value that may "
         "not be set, a parameter out of range, another step size, a communication point "
         "that does not continue, a bad FMU state) returns fmi2Error with a logged message "
         "and puts the instance in the FMI error state until fmi2SetFMUstate or fmi2Reset."
         "</p>"),
        ("Diagnosis", "<p>The hypothesis-tested diagnosis runs as in the kernel. Its "
         "windows, blocks and observer are generated tables: "
         + ", ".join(DIAGNOSIS_STRUCTURE[:-1]) + " and " + DIAGNOSIS_STRUCTURE[-1] +
         " keep their built values (another value is refused with fmi2Error; rebuild to "
         "change them). With a declared measurement delay a sample that cannot be used "
         "is fmi2Error (the delay line cannot skip it).</p>"),
    ]
    return packaging.documentation_html(f"{identifier}: fault detection filter FMU (native C)",
                                        "Beard-Jones fault detection filter bank, generated C99.",
                                        sections, des.variables)


# ----------------------------------------------------------------- compiling

def _compile(platform: str, workdir: Path, identifier: str) -> bytes:
    from .plant import WIN64_COMPILER
    c_files = sorted(p.name for p in workdir.glob("*.c"))
    common = ["-shared", "-O2", "-std=c99", "-Wall", "-Wextra", "-Wno-format-truncation", "-I.",
              *c_files]
    if platform == "linux64":
        out = f"{identifier}.so"
        cmd = ["gcc", "-fPIC", *common, "-lm", "-o", out]
    else:
        out = f"{identifier}.dll"
        cmd = [WIN64_COMPILER, *common, "-static-libgcc", "-s", "-Wl,--no-insert-timestamp",
               "-lm", "-o", out]
    if shutil.which(cmd[0]) is None:
        raise NativeBuildError(f"C compiler {cmd[0]!r} not found on PATH (the {platform} "
                               "binary of the native filter FMU needs it)")
    proc = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True)
    if proc.returncode != 0 or "warning" in proc.stderr:
        raise NativeBuildError(f"compiling the native filter FMU for {platform} failed "
                               f"({' '.join(cmd)}):\n{proc.stderr.strip()}")
    return (workdir / out).read_bytes()


def _sources(des: _Design, identifier: str, guid: str) -> dict[str, bytes]:
    from .plant import FMI2_HEADERS, _fmi2_headers
    headers = _fmi2_headers()
    files = {name: (_C_DIR / name).read_bytes() for name in NATIVE_SOURCES}
    files.update({h: (headers / h).read_bytes() for h in FMI2_HEADERS})
    files["glue_config.h"] = _glue_config(identifier, guid, des).encode()
    files["filter_config.h"] = _filter_config(des).encode()
    files["filter_data.c"] = _filter_data(des).encode()
    return files


#: The build's own record in the FMU: the shipped step sizes (what a reuse must know).
BUILD_RECORD = "resources/native_build.json"


def _source_names() -> list[str]:
    return sorted([*NATIVE_SOURCES, "glue_config.h", "filter_config.h", "filter_data.c"])


def _guid(des: _Design, model_identifier: str) -> str:
    """The GUID: a digest of the sources and the model description with the GUID left
    out, and of the generator's version (what the FMU does, not when it was built)."""
    placeholder, names = packaging.GUID_PLACEHOLDER, _source_names()
    draft = {f"sources/{n}": b for n, b in _sources(des, model_identifier, placeholder).items()}
    draft["modelDescription.xml"] = _model_description(des, model_identifier, placeholder, names)
    return packaging.content_guid({**draft, "generator": _GENERATOR_VERSION.encode()})


def native_fmu_is_current(spec_at, path, *,
                          model_identifier: str = NATIVE_IDENTIFIER) -> bool:
    """Whether the native FMU at ``path`` is what :func:`build_native_fmu` builds for the
    steps it ships (read from its build record), with this platform's binary.
    ``spec_at(h)`` is the JSON-ready spec designed at step ``h`` (the build's is at its
    first step).  False for a missing, unreadable or foreign file."""
    from fmpy import read_model_description
    steps = native_fmu_steps(path, model_identifier)
    if not steps:
        return False
    try:
        guid = read_model_description(str(path)).guid
        return _guid(_design(spec_at(steps[0]), steps), model_identifier) == guid
    except (OSError, ValueError, NativeBuildError, KernelInputError):
        return False


def ships_step(steps, step_size: float) -> bool:
    """Whether ``step_size`` is one of the shipped ``steps`` (to round-off)."""
    return any(np.isclose(h, step_size, rtol=1e-12) for h in steps)


def native_fmu_steps(path, model_identifier: str = NATIVE_IDENTIFIER) -> tuple[float, ...]:
    """The step sizes the native FMU at ``path`` ships (its build record), () for a
    missing, unreadable or foreign file, or one without this platform's binary."""
    try:
        with zipfile.ZipFile(path) as zf:
            steps = json.loads(zf.read(BUILD_RECORD))["steps"]
            has_binary = f"binaries/linux64/{model_identifier}.so" in zf.namelist()
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile):
        return ()
    ok = isinstance(steps, list) and steps and all(
        isinstance(h, (int, float)) and not isinstance(h, bool) and np.isfinite(h) and h > 0
        for h in steps)
    return tuple(float(h) for h in steps) if ok and has_binary else ()


def build_native_fmu(spec: dict, out_dir, *, steps=None, model_identifier: str = NATIVE_IDENTIFIER,
                     platforms=None) -> Path:
    """Generate, compile and pack the native filter FMU.

    Parameters
    ----------
    spec : dict
        JSON-ready detector spec (:func:`fdf_fmu.runtime.build_spec`).
    out_dir : path-like
        Folder for ``<model_identifier>.fmu``.
    steps : sequence of float, optional
        Step sizes to ship designs for (default: the spec's step).
    model_identifier : str
    platforms : sequence of str, optional
        From ``linux64`` and ``win64``; default :func:`native_platforms`.

    Returns
    -------
    Path

    Raises
    ------
    NativeBuildError
        A bad identifier or step list, a contract the C cannot address, or a compiler
        missing or failing (its message quoted).
    """
    if not (isinstance(model_identifier, str) and _IDENTIFIER.fullmatch(model_identifier)):
        raise NativeBuildError(f"model_identifier {model_identifier!r} is not a C identifier")
    platforms = tuple(platforms or native_platforms())
    unknown = [p for p in platforms if p not in ("linux64", "win64")]
    if unknown:
        raise NativeBuildError(f"platforms {unknown}: choose from linux64, win64")
    des = _design(spec, steps)
    names = _source_names()
    guid = _guid(des, model_identifier)
    sources = _sources(des, model_identifier, guid)
    files = {f"sources/{n}": b for n, b in sources.items()}
    files["sources/buildDescription.xml"] = packaging.build_description(
        model_identifier, names).encode()
    files["modelDescription.xml"] = _model_description(des, model_identifier, guid, names)
    files["documentation/index.html"] = _documentation(des, model_identifier)
    files[BUILD_RECORD] = json.dumps({"steps": list(des.steps)}).encode()
    with tempfile.TemporaryDirectory(prefix="fdf_native_") as tmp:
        for name, data in sources.items():
            (Path(tmp) / name).write_bytes(data)
        for platform in platforms:
            ext = "so" if platform == "linux64" else "dll"
            files[f"binaries/{platform}/{model_identifier}.{ext}"] = _compile(
                platform, Path(tmp), model_identifier)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{model_identifier}.fmu"
    packaging.write_zip(target, files)
    return target
