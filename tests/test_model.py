"""Model files: loading, shorthand matrices, validation with messages that name the problem."""

import json

import numpy as np
import pytest

from fdf_fmu.model import ModelError, available_models, load_model, model_from_dict, models_dir


def _base():
    return json.loads((models_dir() / "fighter_h0.5km_ma0.6.json").read_text())


def test_packaged_models_load():
    assert {"fighter_h0.5km_ma0.6", "f16_lateral_502fts"} <= set(available_models())
    m = load_model()
    assert m.A.shape == (5, 5) and m.B.shape == (5, 5)
    assert np.array_equal(m.C, np.eye(5)) and np.array_equal(m.D, np.zeros((5, 5)))
    assert m.input_names[1] == "left_horizontal_tail"
    assert m.output_names == m.state_names  # C = identity: outputs named after states
    assert "A" in m.provenance and not m.A.flags.writeable
    f16 = load_model("f16_lateral_502fts")
    assert f16.output_names == ["beta", "p", "r"]  # rows of C that pick one state


def test_round_trip_through_dict():
    m = load_model()
    m2 = model_from_dict(json.loads(json.dumps(m.to_dict())))
    for k in "ABCD":
        assert np.array_equal(getattr(m, k), getattr(m2, k))
    assert m2.states == m.states and m2.outputs == m.outputs


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("A"), "missing field 'A'"),
    (lambda d: d.__setitem__("A", [[1.0, 2.0]]), r"field 'A' has shape \(1, 2\), expected \(5, 5\)"),
    (lambda d: d["B"][2].__setitem__(1, float("nan")), r"field 'B' has a non-finite entry \[2\]\[1\] = nan"),
    (lambda d: d.__setitem__("C", "identity(4)"), r"field 'C' has shape \(4, 4\), expected \(4, 5\)"),
    (lambda d: d.__setitem__("C", "eye(5)"), "field 'C' = 'eye\\(5\\)' is not a matrix"),
    (lambda d: d["inputs"][1].__setitem__("name", "right_horizontal_tail"), "repeats the name"),
    (lambda d: d["states"][0].__setitem__("unit", ""), r"states\[0\].unit must be a non-empty string"),
    (lambda d: d["states"][0].__setitem__("name", "alpha rate"), "is not an identifier"),
    (lambda d: d.__setitem__("A", "import os"), "is not a matrix"),
])
def test_bad_model_files_are_rejected(tmp_path, edit, message):
    d = _base()
    edit(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ModelError, match=message) as exc:
        load_model(p)
    assert str(p) in str(exc.value)  # the file is named


def test_unknown_model_and_unreadable_file(tmp_path):
    with pytest.raises(ModelError, match="neither a file nor a packaged model"):
        load_model("no_such_aircraft")
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(ModelError, match="cannot read model file"):
        load_model(p)


def test_user_model_file_with_custom_outputs(tmp_path):
    d = {"name": "toy", "states": [{"name": "x1", "unit": "m"}, {"name": "x2", "unit": "m/s"}],
         "inputs": [{"name": "force", "unit": "N"}],
         "outputs": [{"name": "pos", "unit": "m", "description": "position"}],
         "A": [[0, 1], [-2, -3]], "B": [[0], [1]], "C": [[1, 0]]}
    p = tmp_path / "toy.json"
    p.write_text(json.dumps(d))
    m = load_model(p)
    assert m.output_names == ["pos"] and m.D.shape == (1, 1) and m.D[0, 0] == 0


def test_a_step_outside_the_model_time_scales_is_refused_by_name():
    """A communication step that overflows e^(A h), or so small that e^(A h) is the
    identity to round-off (the design then failed with 'a fault direction is the zero
    vector' or a NaN in A), is refused naming h; the zero-order hold itself stays exact
    for any small step (the sub-steps between an off-grid onset and a sample are such,
    and an onset of 0.1 + 0.2 s made one of 5.6e-17 s), a pure integrator has no time
    scale at all, and a normal step agrees with scipy's zero-order hold."""
    import scipy.signal
    from fdf_fmu.bank import design_bank
    from fdf_fmu.errors import DesignError
    from fdf_fmu.model import communication_zoh, zoh
    m = load_model("fighter_h0.5km_ma0.6")
    for h, needle in ((1e300, "overflows"), (1e-300, "far below"), (1e-20, "far below")):
        with pytest.raises(ModelError, match=needle) as exc:
            communication_zoh(m.A, m.B, h)
        assert repr(h) in str(exc.value)
        with pytest.raises(ModelError, match=needle):
            design_bank(m, h=h)
    with pytest.raises(ModelError, match="overflows"):
        zoh(m.A, m.B, 1e300)
    dt = 5.551115123125783e-17
    Phi, Gam = zoh(m.A, m.B, dt)  # I + A dt to two ulps of 1, and B dt (entries to 4e-16)
    assert np.allclose(Phi, np.eye(len(m.A)) + m.A * dt, rtol=0, atol=2 * np.finfo(float).eps)
    assert np.allclose(Gam, m.B * dt, rtol=0, atol=1e-31)
    Phi, Gam = communication_zoh(np.zeros((2, 2)), np.eye(2), 1e-20)
    assert np.array_equal(Phi, np.eye(2)) and np.array_equal(Gam, 1e-20 * np.eye(2))
    ref = scipy.signal.cont2discrete((m.A, m.B, m.C, m.D), 0.01, method="zoh")
    Phi, Gam = zoh(m.A, m.B, 0.01)
    assert np.allclose(Phi, ref[0], rtol=1e-12, atol=1e-15)
    assert np.allclose(Gam, ref[1], rtol=1e-12, atol=1e-15)
    # a surface whose column of B is zero moves nothing: the bank names it
    d = json.loads((models_dir() / "fighter_h0.5km_ma0.6.json").read_text(encoding="utf-8"))
    for row in d["B"]:
        row[4] = 0.0
    with pytest.raises(DesignError, match="surface 'rudder' has a zero column of B"):
        design_bank(model_from_dict(d), h=0.01)


def test_an_onset_off_the_grid_by_round_off_flies():
    """An onset of 0.1 + 0.2 s leaves a sub-step of 5.6e-17 s before the next sample: the
    flight is simulated exactly, not refused as a step far below the time scales."""
    from fdf_fmu.flight import paper_scenario
    from fdf_fmu.flight.plant import flight_data
    from fdf_fmu.detector import load_detector
    det = load_detector()
    on, off = (paper_scenario(duration=1.0, fault_onset=t0, noise=0.0) for t0 in (0.3, 0.1 + 0.2))
    Y_on, Y_off = flight_data([on], det)[3], flight_data([off], det)[3]
    assert np.allclose(Y_on, Y_off, rtol=0, atol=1e-12 * np.max(np.abs(Y_on)))
