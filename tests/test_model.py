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
