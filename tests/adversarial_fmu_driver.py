"""Run one adversarial case against a built FMU in this (separate) process and print the
outcome as JSON: the FMI statuses seen, the FMU's last logged messages, the error_message
output and the outputs after the case.  A crash of the host shows as the process dying,
which the calling test sees in the exit status.

    python adversarial_fmu_driver.py FILTER.fmu CASE
"""

from __future__ import annotations

import json
import math
import struct
import sys

from fdf_fmu.masters.fmpy_host import OK, FmuInstance

H = 0.01


def _io(inst):
    names = [v.name for v in inst.md.modelVariables]
    return ([inst.vr[n] for n in names if n.startswith("u[")],
            [inst.vr[n] for n in names if n.startswith("y[")])


MESSAGES: list = []  # error_message after every doStep (what a host without logging sees)


def _step(inst, t, u, y, h=H):
    uv, yv = _io(inst)
    inst.call("setReal", uv + yv, list(u) + list(y))
    status = inst.status("doStep", t, h)
    MESSAGES.append(inst.get_string("error_message"))
    return status


def _flight(inst, samples, h=H):
    """Feed (u, y) samples, one doStep each; the statuses."""
    return [_step(inst, k * h, u, y, h) for k, (u, y) in enumerate(samples)]


def _quiet(n, m=5, p=5, u=0.0):  # at rest: y = 0 is what the plant gives
    return [([u] * m, [0.0] * p) for _ in range(n)]


def case_nan_y(inst):
    s = _quiet(3)
    s[1] = (s[1][0], [math.nan] + s[1][1][1:])
    return _flight(inst, s)


def case_inf_u(inst):
    s = _quiet(3)
    s[1] = ([math.inf] + s[1][0][1:], s[1][1])
    return _flight(inst, s)


def case_huge_finite_y(inst):  # 1e154 squared overflows: refused, never NaN inside
    s = _quiet(20)
    s[5] = (s[5][0], [1e154] * 5)
    return _flight(inst, s)


def case_max_float_u(inst):
    s = _quiet(5)
    s[2] = ([1.7976931348623157e308] * 5, s[2][1])
    return _flight(inst, s)


def case_spike_then_valid(inst):
    s = _quiet(60)
    s[10] = (s[10][0], [1e100] + [0.0] * 4)
    return _flight(inst, s)


def case_out_of_range_u(inst):
    s = _quiet(5)
    s[2] = ([4.0] + [0.0] * 4, s[2][1])  # 4 rad > pi
    return _flight(inst, s)


def case_negative_step(inst):
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5, -H)]


def case_zero_step(inst):
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5, 0.0)]


def case_nan_step(inst):
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5, math.nan)]


def case_tiny_step(inst):
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5, 1e-300)]


def case_time_jump(inst):
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5), _step(inst, 100.0, [0.0] * 5, [0.0] * 5)]


def case_repeated_time(inst):
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5), _step(inst, 0.0, [0.0] * 5, [0.0] * 5)]


def case_bad_vr_get(inst):
    inst.call("getReal", [4294967216])
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5)]


def case_bad_vr_set(inst):
    inst.call("setReal", [4294967216, 123456], [1.0, 2.0])
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5)]


def case_set_output(inst):
    inst.call("setReal", [inst.vr["threshold[1]"]], [0.0])
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5)]


def case_set_string_output(inst):
    inst.call("setString", [inst.vr["error_message"]], ["forged"])
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5)]


def case_parameter_nan(inst):
    inst.call("setReal", [inst.vr["threshold_scale"]], [math.nan])
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5)]


def case_parameter_negative(inst):
    inst.call("setReal", [inst.vr["persistence_time"]], [-1.0])
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5)]


def case_integer_parameter_out_of_range(inst):
    inst.call("setInteger", [inst.vr["threshold_mode"]], [7])
    return [_step(inst, 0.0, [0.0] * 5, [0.0] * 5)]


def case_random_state_bytes(inst):
    _step(inst, 0.0, [0.0] * 5, [0.0] * 5)
    st = inst.call("deSerializeFMUstate", bytes(range(256)) * 4)
    inst.call("setFMUstate", st)
    inst.call("freeFMUstate", st)
    return [_step(inst, H, [0.0] * 5, [0.0] * 5)]


def case_state_header_length_bomb(inst):
    _step(inst, 0.0, [0.0] * 5, [0.0] * 5)
    st = inst.call("getFMUstate")
    blob = bytes(inst.call("serializeFMUstate", st))
    inst.call("freeFMUstate", st)
    forged = blob[:14] + struct.pack("<Q", 2 ** 63) + blob[22:]
    st = inst.call("deSerializeFMUstate", forged)
    inst.call("setFMUstate", st)
    inst.call("freeFMUstate", st)
    return [_step(inst, H, [0.0] * 5, [0.0] * 5)]


def case_variable_steps(inst):
    t, out = 0.0, []
    for k in range(30):
        h = H * (1 + 0.01 * ((k % 7) - 3))
        out.append(_step(inst, t, [0.01] * 5, [0.0] * 5, h))
        t += h
    return out


CASES = {name[5:]: fn for name, fn in globals().items() if name.startswith("case_")}


def main() -> int:
    fmu, case = sys.argv[1], sys.argv[2]
    inst = FmuInstance(fmu, "adversary", logging_on=True)
    inst.initialize(0.0)
    statuses = CASES[case](inst)
    outputs = inst.read(inst.outputs_by_type())
    result = {"statuses": statuses, "messages": [m for _, _, m in inst.messages[-6:]],
              "error_message": inst.get_string("error_message"),
              "step_messages": MESSAGES,
              "outputs": {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                          for k, v in outputs.items()},
              "finite": all(math.isfinite(v) for v in outputs.values()
                            if isinstance(v, float)),
              "ok": OK}
    inst.close()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
