"""Automatic bank: checked against independent numpy computations and planted answers."""

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from fdf_fmu.autobank import (base_rate, choose_bank, format_bank_choice, set_partitions,
                              spectra_rule)
from fdf_fmu.bank import bank_from_dict, design_bank, paper_bank
from fdf_fmu.design import check_spectra
from fdf_fmu.errors import DesignError
from fdf_fmu.model import load_model, model_from_dict, models_dir

ROOT = Path(__file__).resolve().parent.parent


def _margin(cols):
    """Normalised output-separability margin of output directions, computed here."""
    D = np.asarray(cols, float)
    return np.linalg.svd(D / np.linalg.norm(D, axis=0), compute_uv=False)[-1]


def _sig(p, k):
    return [{"name": f"{p}{i}", "unit": "1"} for i in range(k)]


def _model(A, B, C):
    return model_from_dict({"A": np.asarray(A).tolist(), "B": np.asarray(B).tolist(),
                            "C": np.asarray(C).tolist(), "states": _sig("x", A.shape[0]),
                            "inputs": _sig("u", B.shape[1]), "outputs": _sig("y", C.shape[0])})


def _twins(seed, theta=0.08, n=6, my=4):
    """Seeded random stable plant whose six surfaces form two orthonormal triples of
    output directions (C B = [Q, R Q], R a rotation by at most theta): surface k of the
    second triple is a near twin of surface k of the first (|cos| >= cos(theta))."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A -= (np.max(np.linalg.eigvals(A).real) + 1.0) * np.eye(n)
    C = rng.normal(size=(my, n))
    Q = np.linalg.qr(rng.normal(size=(my, 3)))[0]
    S = rng.normal(size=(my, my))
    S = S - S.T
    R = sla.expm(theta * S / np.linalg.norm(S, 2))
    B = np.linalg.pinv(C) @ np.hstack([Q, R @ Q]) + sla.null_space(C) @ rng.normal(size=(n - my, 6))
    return _model(A, B, C)


@pytest.fixture(scope="module")
def fighter_choice(fighter):
    return choose_bank(fighter)


def test_set_partitions_are_bell_many_and_distinct():
    for m, bell in [(1, 1), (3, 5), (5, 52), (6, 203)]:
        parts = list(set_partitions(range(m)))
        assert len(parts) == bell
        keys = {frozenset(frozenset(b) for b in p) for p in parts}
        assert len(keys) == bell
        assert all(sorted(x for b in p for x in b) == list(range(m)) for p in parts)


def test_spectra_rule_gives_the_papers_sets_on_the_fighter(fighter):
    # fastest fighter mode: the Dutch roll, |λ| = 1.905 rad/s -> 1.5 ω = 2.86 -> a = 3
    assert np.max(np.abs(np.linalg.eigvals(fighter.A))) == pytest.approx(1.905, abs=1e-3)
    a = base_rate(fighter.A)
    assert a == 3.0
    assert spectra_rule((1, 1, 1), 5, a) == ((-2.0, -3.0), (-3.0,), (-3.0,), (-3.0,))
    # every set holds distinct, stable values and passes the design's own validation
    for orders in [(1,), (2, 1), (1, 1, 1, 1)]:
        s = spectra_rule(orders, 6, 1.5)
        check_spectra(s, orders, 6 - sum(orders))
        assert all(len(set(x)) == len(x) for x in s)


def test_fighter_bank_against_the_paper(fighter, fighter_choice):
    c = fighter_choice
    # same number of filters as the paper: one filter for all five is not separable
    assert len(c.bank.filters) == len(paper_bank().filters) == 2
    assert _margin(fighter.B) < 0.05  # C = I, v_i = 1: the output directions are B's columns
    assert sorted(c.bank.surfaces) == sorted(fighter.input_names)
    # the chosen worst margin is the best worst margin over every 2-filter partition,
    # computed here from B alone
    names = fighter.input_names
    best = 0.0
    for p in set_partitions(range(5)):
        if len(p) == 2 and all(len(b) <= 3 for b in p):
            best = max(best, min(_margin(fighter.B[:, b]) for b in p))
    chosen = min(_margin(fighter.B[:, [names.index(s) for s in f.faults]]) for f in c.bank.filters)
    assert chosen == pytest.approx(best, rel=1e-9)
    # the paper's partition is admissible, ranked behind, with its margin computed here
    k = c.rank_of([f.faults for f in paper_bank().filters])
    alt = c.alternatives[k - 1]
    assert alt.admissible and alt.n_filters == 2 and k > 1
    paper_margin = min(_margin(fighter.B[:, [names.index(s) for s in f.faults]])
                       for f in paper_bank().filters)
    assert alt.worst_margin == pytest.approx(paper_margin, rel=1e-9)
    assert alt.score < c.score
    text = format_bank_choice(c)
    assert f"score {c.score:.4f}" in text and f"{alt.score:.4f}" in text
    back = json.loads(json.dumps(c.to_dict()))
    assert bank_from_dict(back["bank"]).surfaces == c.bank.surfaces
    assert len(back["alternatives"]) == 52  # Bell(5): every partition was evaluated


def test_chosen_bank_designs_and_its_numbers_are_the_designs(fighter, fighter_choice):
    designs = design_bank(fighter, fighter_choice.bank)
    for d, f in zip(designs, fighter_choice.filters):
        assert d.condition_number == pytest.approx(f.condition_number, rel=1e-12)
        assert d.singular_values_V[-1] == pytest.approx(f.sigma_min_V, rel=1e-12)
        assert f.score == pytest.approx(f.margin / f.condition_number, rel=1e-12)
    assert fighter_choice.score == min(f.score for f in fighter_choice.filters)
    assert len(design_bank(fighter, fighter_choice.bank, h=0.01)) == 2
    c = choose_bank(fighter, h=0.01)
    assert c.h == 0.01 and len(c.bank.filters) == 2


def test_f16_one_filter_for_aileron_and_rudder():
    f16 = load_model("f16_lateral_502fts")
    c = choose_bank(f16)
    # two surfaces, three outputs, separable: one filter isolates both (fewest filters)
    assert c.partition == (("aileron", "rudder"),)
    assert c.rank_of([("aileron",), ("rudder",)]) == 2
    assert "2 filters" in c.alternatives[1].verdict
    design_bank(f16, c.bank, h=0.01)


@pytest.mark.parametrize("seed", [0, 1])
def test_planted_twins_are_split_and_reported(seed):
    m = _twins(seed)
    c = choose_bank(m)
    D = m.C @ m.B
    Dn = D / np.linalg.norm(D, axis=0)
    cos = np.abs(Dn.T @ Dn)
    twins = {frozenset((f"u{k}", f"u{k + 3}")) for k in range(3)}
    # six surfaces, four outputs and q < m_y per filter: two filters at least, and two found
    assert len(c.bank.filters) == 2
    assert sorted(c.bank.surfaces) == [f"u{k}" for k in range(6)]
    for f in c.bank.filters:
        for pair in itertools.combinations(f.faults, 2):
            assert frozenset(pair) not in twins
    assert {frozenset(p[:2]) for p in c.collinear_pairs} == twins
    for a, b, v in c.collinear_pairs:
        assert v == pytest.approx(cos[int(a[1]), int(b[1])], rel=1e-12)
        assert v >= np.cos(0.08) - 1e-12


def test_collinear_copy_of_a_surface_never_shares_its_filter(fighter):
    B = np.column_stack([fighter.B, 1.001 * fighter.B[:, 1] + 1e-3 * fighter.B[:, 4]])
    m = _model(fighter.A, B, fighter.C)
    c = choose_bank(m, collinear_cos=0.999)
    assert ("u1", "u5") in [p[:2] for p in c.collinear_pairs]
    assert not any({"u1", "u5"} <= set(f.faults) for f in c.bank.filters)
    assert "not isolable from each other: u1 and u5" in format_bank_choice(c)


def test_undetectable_surface_is_excluded(fighter):
    B = np.column_stack([fighter.B, np.zeros(5)])
    c = choose_bank(_model(fighter.A, B, fighter.C))
    assert [e[0] for e in c.excluded] == ["u5"]
    assert "u5" not in c.bank.surfaces and len(c.bank.surfaces) == 5


def test_beam_search_matches_exhaustive_on_seven_surfaces(fighter):
    rng = np.random.default_rng(7)
    B = np.column_stack([fighter.B, rng.normal(size=(5, 2))])
    m = _model(fighter.A, B, fighter.C)
    ex = choose_bank(m, exhaustive_max=7)
    beam = choose_bank(m, exhaustive_max=6)
    assert ex.search == "exhaustive" and beam.search == "beam"
    assert len(ex.alternatives) == 877  # Bell(7)
    assert len(beam.bank.filters) == len(ex.bank.filters)
    assert beam.score <= ex.score * (1 + 1e-12)
    assert beam.score >= 0.5 * ex.score


def test_no_admissible_bank_is_an_error(fighter):
    with pytest.raises(DesignError, match="no admissible filter bank"):
        choose_bank(fighter, min_margin=1.5)


def test_no_bank_for_a_duplicated_surface_names_the_pair_and_the_reasons(fighter):
    """A surface whose B column is another's: no partition is admissible, and the error
    gives more than the first candidate's reason: the pair no bank can tell apart, the
    distinct reasons, and what to change."""
    B = np.column_stack([fighter.B, fighter.B[:, 1]])
    m = _model(fighter.A, B, fighter.C)
    with pytest.raises(DesignError) as err:
        choose_bank(m, surfaces=[m.input_names[i] for i in (0, 1, 5)], min_margin=1.5)
    text = str(err.value)
    assert f"{m.input_names[1]} and {m.input_names[5]} (|cos| 1.0000) are nearly collinear" \
        in text
    assert "partitions fail" in text and text.count("]: filter {") >= 2
    assert "--faults" in text


# ------------------------------------------------------------------------- bank schema

def _schema():
    return json.loads((ROOT / "docs" / "bank.schema.json").read_text())


def test_bank_files_validate_against_the_schema(fighter_choice):
    jsonschema = pytest.importorskip("jsonschema")
    schema = _schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    v = jsonschema.Draft202012Validator(schema)
    files = sorted(models_dir().glob("*.detector.json"))
    assert files
    for p in files:
        bank = json.loads(p.read_text())["bank"]
        v.validate(bank)
        bank_from_dict(bank)
    auto = fighter_choice.bank.to_dict()
    v.validate(auto)
    assert bank_from_dict(auto).surfaces == fighter_choice.bank.surfaces
    v.validate(paper_bank().to_dict())
    v.validate({"filters": [{"faults": ["a"], "spectra": [["-2+1j", "-2-1j"], [[-3, 0]]]}]})


@pytest.mark.parametrize("bad", [{}, {"filters": []}, {"filters": [{"faults": []}]},
                                 {"filters": [{"faults": ["a", "a"]}]},
                                 {"filters": [{"faults": ["a"], "spectra": [[True]]}]},
                                 {"filters": [{"faults": ["a"], "spectra": [["minus two"]]}]}])
def test_schema_rejects_what_the_loader_rejects(bad):
    jsonschema = pytest.importorskip("jsonschema")
    assert not jsonschema.Draft202012Validator(_schema()).is_valid(bad)
    with pytest.raises(DesignError):
        bank = bank_from_dict(bad)
        design_bank(load_model(), bank)


def test_subset_and_sampled_data_margins(fighter):
    c = choose_bank(fighter, surfaces=["right_aileron", "left_aileron"])
    assert c.partition == (("right_aileron", "left_aileron"),)
    assert c.filters[0].margin == pytest.approx(_margin(fighter.B[:, [2, 3]]), rel=1e-9)
    # at step h the fault directions are the columns of Γ = ∫_0^h e^{As} ds B (C = I)
    h = 0.05
    E = sla.expm(np.block([[fighter.A, fighter.B], [np.zeros((5, 10))]]) * h)
    Gam = E[:5, 5:]
    d = choose_bank(fighter, surfaces=["right_aileron", "left_aileron"], h=h)
    assert d.filters[0].margin == pytest.approx(_margin(Gam[:, [2, 3]]), rel=1e-9)
    assert d.filters[0].margin != pytest.approx(c.filters[0].margin, rel=1e-6)
