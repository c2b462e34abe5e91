"""Actuators in the model file: transfer functions, the augmented model (inputs are
commands), its exactness against an independent scipy cascade, and the model keys
measurement_delay and sensor_bias_bound."""

import json
import math

import numpy as np
import pytest
import scipy.signal

from fdf_fmu.actuators import actuator_from_spec
from fdf_fmu.flight import perturbed_model, simulate_plant
from fdf_fmu.model import ModelError, load_model, model_from_dict

H = 0.01


def _fighter_dict(**keys):
    return {**load_model().to_dict(), **keys}


def _commands_model(actuators=None, **keys):
    acts = actuators or {"default": {"time_constant": 0.04},
                         "rudder": {"natural_frequency": 40.0, "damping": 0.7}}
    return model_from_dict(_fighter_dict(inputs_are="commands", actuators=acts, **keys))


@pytest.mark.parametrize("entry, num, den", [
    ({"time_constant": 0.05}, [20.0], [1.0, 20.0]),
    ({"natural_frequency": 30.0, "damping": 0.5}, [900.0], [1.0, 30.0, 900.0]),
    ({"num": [0.0, 80.0], "den": [2.0, 80.0]}, [40.0], [1.0, 40.0]),
    ({"num": [1.0, 600.0], "den": [1.0, 30.0, 600.0]}, [1.0, 600.0], [1.0, 30.0, 600.0]),
    ({"num": [2.0, 5.0], "den": [1.0, 5.0]}, [2.0, 5.0], [1.0, 5.0]),  # biproper
])
def test_actuator_realisation_is_its_transfer_function(entry, num, den):
    act = actuator_from_spec(entry, "test")
    assert np.allclose(act.num, num, rtol=1e-15) and np.allclose(act.den, den, rtol=1e-15)
    A, b, c, d = act.realisation()
    n_tf, d_tf = scipy.signal.ss2tf(A, b, c, d)
    pad = np.zeros(len(den))
    pad[len(den) - len(num):] = num
    assert np.allclose(d_tf, den, rtol=1e-12) and np.allclose(n_tf[0], pad, rtol=1e-12, atol=1e-12)
    # the first state is the position of a strictly proper actuator
    if len(num) < len(den):
        assert c.tolist() == [[1.0] + [0.0] * (len(den) - 2)] and d[0, 0] == 0


def test_an_actuator_that_does_not_end_at_its_command_is_said():
    """A transfer function with a steady-state gain other than 1 is legitimate but rarely
    meant (the trial's {num: [200], den: [1, 100]} ends at twice the command): a warning
    names the gain; the servo forms are 1 by construction."""
    from fdf_fmu.actuators import ActuatorWarning
    with pytest.warns(ActuatorWarning, match=r"steady-state gain of 2: a constant command"):
        act = actuator_from_spec({"num": [200.0], "den": [1.0, 100.0]}, "rudder")
    assert act.dc_gain == 2.0
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for entry in ({"time_constant": 0.03}, {"natural_frequency": 40.0, "damping": 0.6},
                      {"num": [900.0], "den": [1.0, 42.0, 900.0]}):
            assert math.isclose(actuator_from_spec(entry, "rudder").dc_gain, 1.0, rel_tol=1e-12)


def test_time_scaled_actuator_moves_its_poles():
    act = actuator_from_spec({"natural_frequency": 30.0, "damping": 0.5}, "test")
    slow = act.time_scaled(1.25)
    p, q = np.sort_complex(np.roots(act.den)), np.sort_complex(np.roots(slow.den))
    assert np.allclose(q, p / 1.25, rtol=1e-12)
    assert math.isclose(slow.dc_gain, act.dc_gain, rel_tol=1e-12)
    first = actuator_from_spec({"time_constant": 0.02}, "test").time_scaled(1.5)
    assert np.allclose(np.roots(first.den), [-1 / 0.03], rtol=1e-12)


@pytest.mark.parametrize("entry, message", [
    ({"time_constant": -0.02}, r"'time_constant' must be a positive finite number, got -0.02"),
    ({"time_constant": "0.02"}, r"'time_constant' must be a positive finite number, got '0.02'"),
    ({"time_constant": float("inf")}, "positive finite"),
    ({"natural_frequency": 30.0, "damping": 0.0}, r"'damping' must be a positive .* got 0.0"),
    ({"natural_frequency": 30.0}, r"keys \['natural_frequency'\] are not an actuator"),
    ({"tau": 0.02}, r"keys \['tau'\] are not an actuator"),
    ({"num": [1.0, 2.0, 3.0], "den": [1.0, 2.0]}, "is improper"),
    ({"num": [1.0], "den": [1.0, -3.0]}, r"not stable: pole\(s\) 3"),
    ({"num": [1.0], "den": [1.0, 0.0]}, "not stable"),
    ({"num": [1.0], "den": [2.0]}, "has no pole"),
    ({"num": [1.0, float("nan")], "den": [1.0, 2.0]}, r"num\[1\] = nan is not a finite number"),
    ({"num": [0.0], "den": [1.0, 2.0]}, "zero polynomial"),
    (0.02, "an actuator must be an object"),
    # extremes that overflowed or lost every digit in sampling (exit 3 or an unnamed error)
    ({"time_constant": 1e-310}, r"overflows: .* den \[1.0, inf\]"),
    ({"natural_frequency": 1e200, "damping": 0.7}, "overflows"),
    ({"time_constant": 1e-200}, r"pole\(s\) -1e\+200.* outside 0.0001-1e\+06 rad/s"),
    ({"num": [1.0], "den": [1e-300, 1.0]}, r"pole\(s\) -1e\+300"),
    ({"time_constant": 1e5}, r"pole\(s\) -1e-05.* outside"),
])
def test_bad_actuators_are_refused_naming_input_and_value(entry, message):
    d = _fighter_dict(inputs_are="commands", actuators={"rudder": entry})
    with pytest.raises(ModelError, match=message) as exc:
        model_from_dict(d)
    assert "rudder" in str(exc.value)


def test_unknown_input_and_bad_keys_are_named():
    with pytest.raises(ModelError, match=r"actuators.*unknown input 'ruder'; did you mean 'rudder'"):
        model_from_dict(_fighter_dict(inputs_are="commands",
                                      actuators={"ruder": {"time_constant": 0.02}}))
    with pytest.raises(ModelError, match=r"'inputs_are' = 'command' must be one of"):
        model_from_dict(_fighter_dict(inputs_are="command"))
    with pytest.raises(ModelError, match="'commands' but no input has an actuator"):
        model_from_dict(_fighter_dict(inputs_are="commands"))
    with pytest.raises(ModelError, match=r"measurement_delay\['beta'\] \(output beta\) must be "
                                         r"a finite number >= 0 \(s\), got -0.01"):
        model_from_dict(_fighter_dict(measurement_delay={"beta": -0.01}))
    with pytest.raises(ModelError, match=r"unknown output 'bta'; did you mean 'beta'"):
        model_from_dict(_fighter_dict(sensor_bias_bound={"bta": 0.01}))
    with pytest.raises(ModelError, match=r"sensor_bias_bound\['default'\] must be a finite"):
        model_from_dict(_fighter_dict(sensor_bias_bound={"default": True}))


def test_actuated_input_with_feedthrough_is_refused():
    d = _fighter_dict(inputs_are="commands", actuators={"rudder": {"time_constant": 0.02}})
    D = np.zeros((5, 5))
    D[2, 4] = 0.1
    d["D"] = D.tolist()
    with pytest.raises(ModelError, match=r"input 'rudder' has an actuator .* column of D is not zero"):
        model_from_dict(d)
    d["actuators"] = {"left_aileron": {"time_constant": 0.02}}  # rudder unactuated: fine
    assert model_from_dict(d).n_states == 6


def test_augmented_model_layout():
    m = _commands_model()
    air = load_model()
    assert m.inputs_are == "commands" and m.n_inputs == 5 and m.n_outputs == 5
    assert m.inputs == air.inputs and m.outputs == air.outputs
    assert m.state_names[:5] == air.state_names
    assert m.state_names[5:] == ["right_horizontal_tail_actuator1", "left_horizontal_tail_actuator1",
                                 "right_aileron_actuator1", "left_aileron_actuator1",
                                 "rudder_actuator1", "rudder_actuator2"]
    assert m.states[5].unit == "rad" and m.states[10].unit == "rad/s"
    ac = m.aircraft_model()
    assert ac.inputs_are == "positions" and np.array_equal(ac.A, air.A)
    assert np.array_equal(ac.B, air.B) and ac.n_states == 5
    # the damage direction of an actuated surface is its command column, which reaches
    # the airframe only through the actuator
    assert np.all(m.B[:5] == 0)


def _cascade_reference(air, acts, U, h, damage):
    """Independent construction: scipy's controllable canonical form of every actuator
    (tf2ss), stacked under the airframe, whose column b_i is scaled by (1 - Z_i) (the
    damage on the surface's aerodynamic effect), discretised by scipy and run by dlsim."""
    n, m = air.n_states, air.n_inputs
    parts = [scipy.signal.tf2ss(a.num, a.den) if a is not None else None for a in acts]
    N = n + sum(p[0].shape[0] for p in parts if p is not None)
    A = np.zeros((N, N))
    B = np.zeros((N, m))
    Bd = air.B * (1 - np.asarray(damage))[None, :]
    A[:n, :n] = air.A
    row = n
    for i, p in enumerate(parts):
        if p is None:
            B[:n, i] = Bd[:, i]
            continue
        Aa, ba, ca, da = p
        k = Aa.shape[0]
        A[:n, row:row + k] = np.outer(Bd[:, i], ca[0])
        B[:n, i] = Bd[:, i] * da[0, 0]
        A[row:row + k, row:row + k] = Aa
        B[row:row + k, i] = ba[:, 0]
        row += k
    C = np.hstack([air.C, np.zeros((air.n_outputs, N - n))])
    sysd = scipy.signal.cont2discrete((A, B, C, np.zeros((air.n_outputs, m))), h, method="zoh")
    _, Y, _ = scipy.signal.dlsim(sysd, U)
    return Y


def _commands(m, steps, seed=3):
    rng = np.random.default_rng(seed)
    U = np.repeat(rng.uniform(-0.05, 0.05, (steps // 25, m.n_inputs)), 25, axis=0)
    return U


@pytest.mark.parametrize("surface, Z", [(None, 0.0), ("left_horizontal_tail", 0.3),
                                        ("rudder", 0.5)])
def test_damaged_command_equals_damaged_surface_effect_from_rest(surface, Z):
    """With the fault acting from rest, scaling the command into the actuator (the
    project's convention) equals scaling b_i delta_i (the physics), to round-off."""
    m = _commands_model()
    U = _commands(m, 600)
    damage = np.zeros(5)
    if surface:
        damage[m.input_index(surface)] = Z
    _, Y = simulate_plant(m, U, H, surface, Z, 0.0)
    Yref = _cascade_reference(m.aircraft_model(), m.actuators, U, H, damage)
    assert np.max(np.abs(Y - Yref)) <= 1e-12 * np.max(np.abs(Yref))


def test_fault_onset_after_rest_is_exact_in_motion_it_is_an_actuator_transient():
    m = _commands_model()
    U = _commands(m, 800)
    U[:300] = 0.0  # at rest until the onset at 3 s
    i = m.input_index("left_horizontal_tail")
    _, Y = simulate_plant(m, U, H, "left_horizontal_tail", 0.4, 3.0)
    damage = np.zeros(5)
    damage[i] = 0.4
    Yref = _cascade_reference(m.aircraft_model(), m.actuators, U, H, damage)
    assert np.max(np.abs(Y - Yref)) <= 1e-12 * np.max(np.abs(Yref))


def test_round_trip_through_to_dict_is_exact():
    m = _commands_model(measurement_delay={"default": 0.02, "p": 0.0},
                        sensor_bias_bound={"beta": 0.001})
    d = json.loads(json.dumps(m.to_dict()))
    assert d["inputs_are"] == "commands" and d["actuators"]["rudder"] == {
        "natural_frequency": 40.0, "damping": 0.7}
    assert len(d["A"]) == 5  # the file form: airframe matrices plus the keys
    m2 = model_from_dict(d)
    for k in "ABCD":
        assert np.array_equal(getattr(m, k), getattr(m2, k))
    assert m2.states == m.states and m2.actuators == m.actuators
    assert m2.measurement_delays == (0.02, 0.02, 0.02, 0.0, 0.02)
    assert m2.sensor_bias_bound == m.sensor_bias_bound
    assert m2.to_dict() == d


def test_positions_with_actuators_records_them_only():
    m = model_from_dict(_fighter_dict(actuators={"default": {"time_constant": 0.03}}))
    air = load_model()
    assert m.inputs_are == "positions" and m.n_states == 5
    assert np.array_equal(m.A, air.A) and np.array_equal(m.B, air.B)
    assert m.to_dict()["actuators"]["rudder"] == {"time_constant": 0.03}
    assert model_from_dict(m.to_dict()).actuators == m.actuators


def test_measurement_delay_steps():
    m = model_from_dict(_fighter_dict(measurement_delay={"alpha": 0.03, "beta": 0.04}))
    assert m.measurement_delay_steps(0.01) == (3, 0, 4, 0, 0)
    with pytest.raises(ModelError, match=r"measurement_delay of output 'alpha' = 0.03 s is not a "
                                         r"multiple of the step h = 0.02 s \(1.5 steps\)"):
        m.measurement_delay_steps(0.02)
    assert load_model().measurement_delay_steps(0.01) == (0,) * 5


def test_sensor_bias_bound_defaults_by_unit():
    m = load_model()
    assert m.sensor_bias_bound == (math.radians(0.5),) * 5  # angles in rad and rates in rad/s
    toy = model_from_dict({"states": [{"name": "x1", "unit": "m"}, {"name": "a", "unit": "deg"}],
                           "inputs": [{"name": "u", "unit": "N"}],
                           "A": [[-1, 0], [0, -2]], "B": [[1], [1]], "C": "identity(2)"})
    assert toy.sensor_bias_bound == (0.0, 0.5)
    given = model_from_dict(_fighter_dict(sensor_bias_bound={"default": 0.002, "p": 0.01}))
    assert given.sensor_bias_bound == (0.002, 0.002, 0.002, 0.01, 0.002)


def test_perturbed_model_perturbs_the_airframe_only():
    m = _commands_model()
    pm = perturbed_model(m, 0.05, seed=7)
    pa = perturbed_model(m.aircraft_model(), 0.05, seed=7)
    assert np.array_equal(pm.aircraft_model().A, pa.A) and np.array_equal(pm.A[:5, :5], pa.A)
    assert np.array_equal(pm.A[5:, 5:], m.A[5:, 5:]) and np.array_equal(pm.B[5:], m.B[5:])
    assert pm.state_names == m.state_names and not np.array_equal(pm.A, m.A)
    with pytest.raises(ModelError, match="augmented with actuators"):
        m.with_matrices(A=m.A)


def test_bank_of_a_commands_model_is_designed_on_its_airframe():
    """The actuators are run open loop beside the bank: the automatic search and the design
    of a commands model are those of its airframe (on the augmented model every detection
    order becomes 2 and the search found no admissible bank)."""
    from fdf_fmu.autobank import choose_bank
    from fdf_fmu.bank import design_bank
    m = model_from_dict({**load_model("f16_lateral_502fts").to_dict(), "inputs_are": "commands",
                         "actuators": {"default": {"time_constant": 0.05}}})
    assert m.n_states > m.aircraft_model().n_states
    chosen = choose_bank(m, h=H)
    assert chosen.bank == choose_bank(m.aircraft_model(), h=H).bank
    for d, d_air in zip(design_bank(m, chosen.bank, h=H),
                        design_bank(m.aircraft_model(), chosen.bank, h=H)):
        assert d.A.shape == (m.aircraft_model().n_states,) * 2
        np.testing.assert_array_equal(d.L, d_air.L)


def test_a_commands_models_fault_free_residual_is_exact():
    """The bank runs on the airframe beside the actuators; over a step the airframe sees
    the surface's continuous motion, not its sample, so every filter's prediction takes
    the augmented model's exact input term: on a noise-free, matched, fault-free hard
    manoeuvre the seed's residuals are round-off (4.7e-3 with the held position), for a
    first-order, a second-order and a biproper actuator."""
    from dataclasses import replace
    from fdf_fmu.detector import load_detector
    from fdf_fmu.flight.plant import flight_data
    from fdf_fmu.flight.scenario import Scenario
    acts = {"default": {"time_constant": 0.04},
            "rudder": {"natural_frequency": 40.0, "damping": 0.7},
            "left_aileron": {"num": [2.0, 5.0], "den": [1.0, 5.0]}}
    det = replace(load_detector(), model=_commands_model(acts))
    sc = Scenario(manoeuvre="hard", amplitude=1.0, duration=6.0, step_size=H, seed=1,
                  noise=0.0, uncertainty=0.0)
    t, U, _, Y, _ = flight_data([sc], det)
    k = det.kernel(H, batch=1)
    worst = 0.0
    for i in range(len(t)):
        if i == 300:  # a skipped sample predicts with the same exact input term
            k.skip(U[0, i], H)
            continue
        worst = max(worst, float(np.abs(k.step(U[0, i], Y[0, i], H).residual).max()))
    assert np.abs(Y).max() > 0.5  # a hard manoeuvre: the outputs move by radians
    assert worst < 1e-12, worst


def test_replacing_every_actuator_by_none_is_refused():
    """A model whose inputs are commands needs an actuator (as a model file without one is
    refused); with_actuators says so instead of failing later in the kernel."""
    m = _commands_model()
    with pytest.raises(ModelError, match="at least one of them an actuator"):
        m.with_actuators([None] * m.n_inputs)
    with pytest.raises(ModelError, match="one entry per input"):
        m.with_actuators(m.actuators[:2])
    assert m.with_actuators([None] * (m.n_inputs - 1) + [m.actuators[-1]]).n_states == \
        m.aircraft_model().n_states + m.actuators[-1].order
