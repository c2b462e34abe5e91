"""Adversarial inputs against the built filter FMU, each in a separate host process (a crash
shows as the process dying).  Every case ends in one of two accepted outcomes:

* **clear error** — a non-OK FMI status on the offending call or the next doStep, and a
  logged message (also in ``error_message``) that names the problem and the value;
* **handled** — every call OK, every output finite, and the filter's decisions unaffected.

Never a silent wrong answer, never a crash.  The other rooms' adversarial cases live beside
the code they guard: ``test_runtime_hardening.py`` (kernel), ``test_plant_hardening.py``
(plant FMU), ``test_files_hardening.py`` (files, CLI, campaign), ``test_fmu_lifecycle.py``
(the FMI state machine).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")

from python_hosts import report_exit_crash, run_python_host  # noqa: E402

DRIVER = Path(__file__).resolve().parent / "adversarial_fmu_driver.py"
OK, DISCARD = 0, 2

#: case -> (outcome, words the first error message must contain)
CASES = {
    "nan_y": ("clear error", ["y[1]", "nan"]),
    "inf_u": ("clear error", ["u[1]", "inf"]),
    "huge_finite_y": ("clear error", ["y[1]", "1e+154"]),
    "max_float_u": ("clear error", ["u[1]", "1.79"]),
    "spike_then_valid": ("clear error", ["y[1]", "1e+100"]),
    "out_of_range_u": ("clear error", ["u[1]", "4.0"]),
    "negative_step": ("clear error", ["h = -0.01"]),
    "zero_step": ("clear error", ["h = 0.0"]),
    "nan_step": ("clear error", ["finite"]),
    "tiny_step": ("clear error", ["1e-300"]),
    "time_jump": ("clear error", ["continue from the last step"]),
    "repeated_time": ("clear error", ["continue from the last step"]),
    "bad_vr_get": ("clear error", ["unknown value reference 4294967216"]),
    "bad_vr_set": ("clear error", ["unknown value reference 4294967216"]),
    "set_output": ("clear error", ["threshold[1]", "cannot be set"]),
    "set_string_output": ("clear error", ["error_message", "cannot be set"]),
    "parameter_nan": ("clear error", ["threshold_scale", "nan"]),
    "parameter_negative": ("clear error", ["persistence_time", "-1.0"]),
    "integer_parameter_out_of_range": ("clear error", ["threshold_mode", "7"]),
    "random_state_bytes": ("clear error", ["fmi2SetFMUstate refused"]),
    "state_header_length_bomb": ("clear error", ["fmi2SetFMUstate refused", "length"]),
    "variable_steps": ("handled", []),
}


@pytest.fixture(scope="module")
def outcomes(fmus):
    out = {}
    for case in CASES:
        try:
            out[case] = run_python_host([sys.executable, str(DRIVER), str(fmus.filter), case],
                                        timeout=300)
        except AssertionError as exc:  # fails that case's test, not every case's
            out[case] = exc
    return out


def _outcome(outcomes, case):
    run = outcomes[case]
    if isinstance(run, AssertionError):
        raise run
    return run


@pytest.mark.parametrize("case", sorted(CASES))
def test_adversarial_fmu_case(case, outcomes):
    run = _outcome(outcomes, case)
    res = run.result
    expected, words = CASES[case]
    statuses = res["statuses"]
    assert res["finite"], res["outputs"]  # no NaN/inf output, whatever happened
    if expected == "handled":
        assert all(s == OK for s in statuses), (statuses, res["messages"])
        assert res["error_message"] == "" and not any(res["step_messages"])
        report_exit_crash(run)
        return
    assert any(s != OK for s in statuses), (statuses, res["messages"])
    first = next(m for m in res["messages"] if "refused" in m or "cannot" in m or "unknown" in m)
    seen = res["step_messages"][-len(statuses):]  # the case's own steps (the last ones)
    refused = [seen[k] for k, s in enumerate(statuses) if s != OK]
    for w in words:
        assert w.lower() in (first + " " + refused[0]).lower(), (w, res["messages"], refused)
    # hosts without logging see every refusal in error_message, right after the call
    assert all(refused), "hosts without logging must see the failure too"
    # a refused step is counted and is never a detection by itself
    assert not res["outputs"]["fault_detected"]
    assert res["outputs"]["rejected_samples"] >= 1
    report_exit_crash(run)


def test_refused_samples_do_not_stop_the_filter(outcomes):
    """After a refused spike, the next valid samples are used (statuses OK again)."""
    run = _outcome(outcomes, "spike_then_valid")
    res = run.result
    st = res["statuses"]
    assert st[10] == DISCARD and all(s == OK for k, s in enumerate(st) if k != 10)
    assert res["outputs"]["rejected_samples"] == 1
    report_exit_crash(run)


def test_spikes_in_the_paper_flight_change_no_decision(fmus, detector):
    """The paper's flight through the filter FMU with invalid samples injected (a y spike
    of 1e100 at 3.04 s, before the onset, and later ones): each is refused and skipped,
    nothing is detected before the onset, and the real fault is detected, isolated and
    estimated as in the clean flight."""
    from fdf_fmu.flight import flight_data, paper_scenario
    from fdf_fmu.masters.fmpy_host import FmuInstance
    sc = paper_scenario()
    t, U, _, Y, _ = flight_data([sc], detector)
    U, Y = U[0], Y[0]
    bad = {304, 700, 903, 1201}

    def fly(spikes):
        with FmuInstance(fmus.filter, "spikes") as inst:
            inst.initialize(0.0)
            io = [inst.vr[f"u[{j}]"] for j in range(1, 6)] + [inst.vr[f"y[{j}]"] for j in range(1, 6)]
            outs = inst.outputs_by_type()
            statuses, first_detection = [], None
            for k in range(len(t)):
                y = list(Y[k])
                if k in spikes:
                    y[0] = 1e100
                inst.call("setReal", io, list(U[k]) + y)
                statuses.append(inst.status("doStep", k * sc.step_size, sc.step_size))
                o = inst.read(outs)
                if first_detection is None and o["fault_detected"]:
                    first_detection = o["detection_time"]
            return statuses, first_detection, o

    clean, spiky = fly(set()), fly(bad)
    assert all(s == 0 for s in clean[0])
    assert [k for k, s in enumerate(spiky[0]) if s != 0] == sorted(bad)
    assert spiky[1] is not None and spiky[1] >= sc.fault_onset  # no detection before onset
    assert spiky[2]["isolated_surface"] == clean[2]["isolated_surface"] == 2  # left tail
    assert spiky[2]["rejected_samples"] == len(bad)
    assert abs(spiky[2]["fault_degree[2]"] - 0.2) < 0.02


@pytest.mark.parametrize("shift, words", [(1, "one step early"), (-1, "one step late"),
                                          (0, None)])
@pytest.mark.parametrize("fault", [None, "left_horizontal_tail"])
def test_a_one_step_skew_of_y_against_u_is_reported_as_model_mismatch(fmus, detector, shift,
                                                                      words, fault):
    """A master that hands over y(t_k+1) (or y(t_k-1)) with u_k: the filter says, in the
    log and in error_message, that the pairing is off by one step and which way; an
    aligned flight, with or without a fault, never gets that message."""
    from fdf_fmu.flight import flight_data, paper_scenario
    from fdf_fmu.masters.fmpy_host import FmuInstance
    sc = paper_scenario(fault_surface=fault, duration=8.0)
    t, U, _, Y, _ = flight_data([sc], detector)
    U, Y = U[0], Y[0]
    with FmuInstance(fmus.filter, "skew") as inst:
        inst.initialize(0.0)
        io = [inst.vr[f"u[{j}]"] for j in range(1, 6)] + [inst.vr[f"y[{j}]"] for j in range(1, 6)]
        seen = []
        for k in range(len(t)):
            j = min(max(k + shift, 0), len(t) - 1)
            inst.call("setReal", io, list(U[k]) + list(Y[j]))
            inst.call("doStep", k * sc.step_size, sc.step_size)
            seen.append(inst.get_string("error_message"))
        logged = [m for s, _, m in inst.messages if s == 1]  # fmi2Warning
    if words is None:
        assert not any("model mismatch" in m for m in seen + logged)
        return
    first = next(k for k, m in enumerate(seen) if m)
    assert "model mismatch" in seen[first] and words in seen[first]
    assert first * sc.step_size < 2.0  # within 2 s of the first motion
    assert any(words in m for m in logged)


_ABORT = "(sys.stderr.write('corrupted double-linked list\\n'), os.abort())"
_ANSWER = "print('{\"a\": 1}'); sys.stdout.flush(); "


@pytest.mark.parametrize("script, outcome", [
    # the first run aborts at exit, the second is clean: the crash is reported
    (f"m = pathlib.Path(sys.argv[1]); first = not m.exists(); m.touch(); {_ANSWER}"
     f"first and {_ABORT}", "crash"),
    (_ANSWER + _ABORT, "repeated"),  # a crash that repeats is a real corruption
    (_ANSWER + "os.kill(os.getpid(), signal.SIGSEGV)", "died"),
    (_ANSWER + "os.abort()", "died"),  # an abort without glibc's message
    (_ABORT, "died"),  # no answer before the abort
    (_ANSWER, "clean"),
])
def test_only_pythonfmus_exit_crash_is_told_apart(script, outcome, tmp_path):
    """The helper that runs the hosts tells pythonfmu's teardown abort (an answer, then
    glibc's heap message and SIGABRT, once) from every other death, which fails."""
    cmd = [sys.executable, "-c", "import os, pathlib, signal, sys; " + script,
           str(tmp_path / "marker")]
    if outcome in ("repeated", "died"):
        with pytest.raises(AssertionError, match=outcome):
            run_python_host(cmd, timeout=60)
        return
    run = run_python_host(cmd, timeout=60)
    assert run.result == {"a": 1} and (run.exit_crash is not None) == (outcome == "crash")
