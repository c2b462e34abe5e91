"""Runtime kernel and in-process simulation: exactness, Theorem 1, the paper's scenario,
isolation of every surface, adaptive vs fixed threshold, estimator, state, bad input."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg as sla

from fdf_fmu.model import zoh
from fdf_fmu.runtime import DetectorKernel, KernelInputError, build_spec
from fdf_fmu.flight import Scenario, ScenarioError, flight_data, paper_scenario, simulate_plant
from fdf_fmu.masters.inprocess import run_batch, run_scenario

DOC_UNCERTAINTY = 0.005  # the documented model uncertainty the thresholds are calibrated for


def test_zoh_matches_scipy(fighter):
    from scipy.signal import cont2discrete
    Phi, Gam = zoh(fighter.A, fighter.B, 0.01)
    Pd, Gd, *_ = cont2discrete((fighter.A, fighter.B, fighter.C, fighter.D), 0.01, method="zoh")
    assert np.allclose(Phi, Pd, rtol=0, atol=1e-15) and np.allclose(Gam, Gd, rtol=0, atol=1e-15)


def test_fault_free_residual_is_round_off(detector):
    """Exact sampled data: no O(h) error, residual ≤ 1e-10 × that of a 5 % fault."""
    clean = run_scenario(Scenario(manoeuvre="hard", amplitude=1.25, noise=0.0), detector)
    fault = run_scenario(Scenario(manoeuvre="hard", amplitude=1.25, noise=0.0,
                                  fault_surface="left_horizontal_tail", fault_degree=0.05),
                         detector)
    r0 = np.abs(clean.signals["residual"]).max()
    r5 = np.abs(fault.signals["residual"]).max()
    assert r5 > 1e-3
    assert r0 <= 1e-10 * r5, (r0, r5)
    assert not clean.signals["alarm"].any()


def test_plant_simulation_matches_expm(fighter):
    """The reference plant with a fault onset inside a step, against scipy expm."""
    h, N = 0.01, 300
    rng = np.random.default_rng(3)
    U = rng.normal(size=(N, 5)) * 0.05
    X, _ = simulate_plant(fighter, U, h, "rudder", 0.3, 1.2345)
    b = fighter.B.copy()
    bd = b.copy()
    bd[:, 4] *= 0.7
    x = np.zeros(5)
    for k in range(N - 1):
        t0, t1 = k * h, (k + 1) * h
        for a, c, B in ((t0, min(t1, max(t0, 1.2345)), b), (max(t0, 1.2345), t1, bd)):
            if c > a:
                E = sla.expm(np.block([[fighter.A, B], [np.zeros((5, 10))]]) * (c - a))
                x = E[:5, :5] @ x + E[:5, 5:] @ U[k]
        assert np.allclose(X[k + 1], x, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("what", ["degree", "input"])
def test_theorem_1_residual_linear_in_degree_and_input(detector, what):
    """With e(0) = 0 the residual is proportional to Z and to u (seed Theorem 1)."""
    base = Scenario(manoeuvre="hard", noise=0.0, fault_surface="right_aileron",
                    fault_degree=0.1, fault_onset=2.0, duration=8.0)
    double = replace(base, fault_degree=0.2) if what == "degree" else replace(base, amplitude=2.0)
    r1 = run_scenario(base, detector).signals["residual"]
    r2 = run_scenario(double, detector).signals["residual"]
    assert np.abs(r1).max() > 1e-3
    assert np.abs(r2 - 2 * r1).max() <= 1e-9 * np.abs(r2).max()


def test_paper_scenario(detector):
    """Left horizontal tail loses 20 % at 5 s: detected within 1 s, isolated, Z ± 0.02 by
    3 s after detection (and from then on), its status valid by 4 s after detection (the
    standard error, with the declared model error of a degree, falls below the 0.02 gate
    at 3.6 s)."""
    res = run_scenario(paper_scenario(), detector)
    s = res.summary
    assert not s["false_alarm"]
    assert s["detected"] and s["detection_delay"] <= 1.0
    assert s["isolated_surface"] == "left_horizontal_tail"
    i = detector.bank.surfaces.index("left_horizontal_tail")
    after = res.t >= s["detection_time"] + 3.0 - 1e-9
    z = res.signals["fault_degree"][after, i]
    assert np.all(np.abs(z - 0.2) <= 0.02), np.abs(z - 0.2).max()
    valid = res.t >= s["detection_time"] + 4.0 - 1e-9
    assert np.all(res.signals["fault_degree_status"][valid, i] == 2)
    assert s["fault_degree_paper_eq20_3s"] is not None  # the baseline is reported beside it


def test_corrected_estimator_exact_without_noise_where_eq20_is_not(detector):
    """Noise-free, model-matched: the corrected estimate is Z to round-off; the seed's
    eq. 20 (no free response) is not."""
    for surface, Z in (("left_horizontal_tail", 0.2), ("rudder", 0.35), ("right_aileron", 0.1)):
        s = run_scenario(paper_scenario(noise=0.0, fault_surface=surface, fault_degree=Z,
                                        amplitude=1.0), detector).summary
        assert s["isolated_surface"] == surface
        assert abs(s["fault_degree_estimate"] - Z) <= 1e-9, (surface, s["fault_degree_estimate"])
        assert abs(s["fault_degree_paper_eq20"] - Z) > 0.01


@pytest.fixture(scope="module")
def hard_grid(detector):
    surfaces = detector.bank.surfaces
    cases = [(s, Z) for s in surfaces for Z in (0.1, 0.2, 0.5)]
    scs = [Scenario(manoeuvre="hard", fault_surface=s, fault_degree=Z, uncertainty=DOC_UNCERTAINTY,
                    seed=100 + i, name=f"{s}-{Z}") for i, (s, Z) in enumerate(cases)]
    free = [Scenario(manoeuvre="hard", uncertainty=DOC_UNCERTAINTY, seed=200 + k, name="free")
            for k in range(8)]
    return run_batch(scs + free, detector), len(scs)


def test_every_surface_isolated_in_hard_manoeuvre(hard_grid):
    res, n = hard_grid
    for r in res[:n]:
        s = r.summary
        assert not s["false_alarm"], r.scenario.name
        assert s["isolated_surface"] == r.scenario.fault_surface, (r.scenario.name, s)
        # the diagnosis names a fault once its evidence beats the model error the
        # excitation itself produces: a weak one takes longer
        limit = 1.0 if r.scenario.fault_degree >= 0.2 else 2.0
        assert s["delay_from_excitation"] <= limit, r.scenario.name


def test_no_false_alarm_fault_free_hard_manoeuvre(hard_grid):
    res, n = hard_grid
    for r in res[n:]:
        assert not r.summary["false_alarm"]
        assert r.summary["isolated_surface"] is None


def test_fixed_threshold_false_alarms_where_adaptive_does_not(detector):
    """The fixed threshold tuned to small faults in gentle flight (= the noise floor T0)
    detects Z = 0.1 there, but false-alarms in the fault-free hard manoeuvre."""
    from fdf_fmu.calibration import _seed_kernel  # the calibration's kernel, diagnosis off
    fixed = detector.with_settings(threshold_mode=1)
    gentle = [Scenario(manoeuvre="gentle", fault_surface=s, fault_degree=0.1, duration=20.0,
                       uncertainty=DOC_UNCERTAINTY, seed=300 + i)
              for i, s in enumerate(["right_horizontal_tail", "left_horizontal_tail",
                                     "right_aileron", "left_aileron"])]
    # the seed's alarms: the diagnosis does not read the thresholds, and is left off
    # (test_diagnosis checks that switching it off changes none of the seed's outputs)
    assert all(r.summary["seed_detection_time"] is not None and not r.summary["seed_false_alarm"]
               for r in run_batch(gentle, fixed, kernel=_seed_kernel(fixed, 0.01, gentle)))
    hard = [Scenario(manoeuvre="hard", uncertainty=DOC_UNCERTAINTY, seed=400 + k) for k in range(6)]
    fixed_fa = [r.summary["seed_false_alarm"]
                for r in run_batch(hard, fixed, kernel=_seed_kernel(fixed, 0.01, hard))]
    adaptive_fa = [r.summary["seed_false_alarm"]
                   for r in run_batch(hard, detector, kernel=_seed_kernel(detector, 0.01, hard))]
    assert sum(fixed_fa) >= 2, fixed_fa
    assert not any(adaptive_fa), adaptive_fa


def test_batch_equals_single_runs(detector):
    scs = [paper_scenario(seed=5), Scenario(manoeuvre="roll_doublet", fault_surface="left_aileron",
                                            fault_degree=0.3, seed=6, duration=15.0),
           Scenario(manoeuvre="hard", seed=7)]
    batch = run_batch(scs, detector, record=True)
    for sc, b in zip(scs, batch):
        one = run_scenario(sc, detector)
        for k, v in one.signals.items():
            scale = max(float(np.max(np.abs(np.nan_to_num(np.asarray(v, float))))), 1e-300)
            # purity subtracts noise powers: cancellation amplifies the reordering round-off
            np.testing.assert_allclose(b.signals[k], v, rtol=0, atol=1e-9 * scale, err_msg=k)
        for key, v in one.summary.items():  # batched BLAS may reorder sums: round-off only
            w = b.summary[key]
            pairs = [(v, w)] if not isinstance(v, dict) else \
                [(v[k], w[k]) for k in v] if set(v) == set(w) else [(v, w)]
            for x, z in pairs:
                if isinstance(x, float):
                    assert abs(z - x) <= 1e-10 * max(1.0, abs(x)), key
                else:
                    assert z == x, key


def test_state_save_restore_is_exact(detector):
    sc = paper_scenario()
    t, U, X, Y, _ = flight_data([sc], detector)
    k = detector.kernel(0.01)
    for i in range(600):
        k.step(U[0, i], Y[0, i], 0.01)
    saved = k.get_state()
    first = [k.step(U[0, i], Y[0, i], 0.01) for i in range(600, 900)]
    k.set_state(saved)
    again = [k.step(U[0, i], Y[0, i], 0.01) for i in range(600, 900)]
    for a, b in zip(first, again):
        for f in ("residual", "residual_measure", "threshold", "fault_degree", "fault_degree_std"):
            assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
        assert a.isolated_surface == b.isolated_surface
    with pytest.raises(KernelInputError, match="not a kernel state"):
        k.set_state(b"garbage")


def test_a_state_is_checked_against_the_settings_it_was_saved_with(detector):
    """A state carries its settings, which set_state adopts: its windows' ages are
    checked against the windows of those settings, not of the kernel's before.  A state
    of 4 s windows 0.2 s apart (20 windows, as the default 2 s and 0.1 s) was refused by a
    default kernel ("'dg_age' holds 350: window 0's age must be in 0..199"), and one whose
    ages no step under its own settings could give was taken by a 4 s kernel."""
    sc = paper_scenario()
    t, U, X, Y, _ = flight_data([sc], detector)
    long = detector.with_settings(diagnosis_window=4.0, diagnosis_window_spacing=0.2)
    a = long.kernel(0.01)
    for i in range(350):
        a.step(U[0, i], Y[0, i], 0.01)
    saved = a.get_state()
    first = [a.step(U[0, i], Y[0, i], 0.01) for i in range(350, 500)]
    b = detector.kernel(0.01)
    b.set_state(saved)
    assert b.settings.diagnosis_window == 4.0
    again = [b.step(U[0, i], Y[0, i], 0.01) for i in range(350, 500)]
    for x, y in zip(first, again):
        assert np.array_equal(x.fault_degree, y.fault_degree, equal_nan=True)
        assert x.diagnosis == y.diagnosis
    # the default kernel's state with a forged age of 350 (its windows live 200 steps)
    from fdf_fmu.runtime.state import dump_state, load_state
    c = detector.kernel(0.01)
    fields, settings = load_state(c.get_state(), c._field_specs())
    fields["dg_age"] = np.full_like(fields["dg_age"], 350)
    forged = dump_state(fields, settings)
    d = long.kernel(0.01)
    with pytest.raises(KernelInputError, match=r"'dg_age' holds 350: window 0's age must be "
                                               r"in 0\.\.199"):
        d.set_state(forged)
    assert d.settings.diagnosis_window == 4.0  # unchanged


def test_a_state_of_another_structure_is_refused_naming_the_setting(detector):
    """A state saved under another value of a setting that shapes the diagnosis's state
    (here the propagated model uncertainty switched off: no sensitivity states) is
    refused, naming the field and that setting with both values; the kernel keeps its
    state and settings."""
    off = detector.with_settings(degree_model_uncertainty=0.0).kernel(0.01)
    saved = off.get_state()
    k = detector.kernel(0.01)
    assert k.settings.degree_model_uncertainty > 0
    before = k.get_state()
    with pytest.raises(KernelInputError, match=r"'dg_usig'.*saved with degree_model_uncertainty"
                                               r" = 0\.0 \(this kernel: 0\.005\)"):
        k.set_state(saved)
    assert k.get_state() == before
    # a field those settings do not shape (the batch's) is not blamed on them
    long = detector.with_settings(diagnosis_window=4.0).kernel(0.01)
    with pytest.raises(KernelInputError, match=r"'t' has shape") as err:
        detector.kernel(0.01, batch=2).set_state(long.get_state())
    assert "saved with" not in str(err.value)


def test_step_size_change_re_discretises_exactly(fighter, detector):
    """Mixed step sizes, exact ZOH plant: the fault-free residual stays at round-off."""
    steps = [0.01] * 200 + [0.02] * 100 + [0.005] * 200
    k = detector.kernel(0.01)
    x = np.zeros(5)
    t = 0.0
    worst = 0.0
    for h in steps:
        u = 0.05 * np.sin([t, 1.3 * t, 0.7 * t, 2 * t, 0.4 * t])
        out = k.step(u, fighter.C @ x, h)
        worst = max(worst, np.abs(out.residual).max())
        Phi, Gam = zoh(fighter.A, fighter.B, h)
        x = Phi @ x + Gam @ u
        t += h
    assert worst <= 1e-12
    assert set(k._cache) == {0.01, 0.02, 0.005}


def test_spec_carries_the_design_exactly(detector):
    """The spec (the design as data, through JSON) holds the sampled-data design bit for
    bit: its gains equal those of an independent design_bank call, and a kernel read from
    it runs a fault-free, noise-free flight at round-off."""
    import json
    from fdf_fmu.bank import design_bank
    spec = json.loads(json.dumps(build_spec(detector.model, detector.bank, detector.settings,
                                            0.01)))
    designs = design_bank(detector.model, detector.bank, h=0.01)
    for f, d in zip(spec["discretisation"]["filters"], designs):
        assert np.array_equal(np.array(f["L"]), d.L) and np.array_equal(np.array(f["Phi"]), d.A)
    kernel = DetectorKernel.from_spec(spec)
    _, U, _, Y, _ = flight_data([Scenario(manoeuvre="hard", noise=0.0, duration=5.0)], detector)
    worst = max(np.abs(kernel.step(U[0, k], Y[0, k], 0.01).residual).max() for k in range(500))
    assert worst <= 1e-12, worst


@pytest.mark.parametrize("call, message", [
    (lambda k: k.step([0.0] * 4, [0.0] * 5, 0.01), "u has 4 values, expected 5"),
    (lambda k: k.step([0.0] * 5, [0, 0, np.nan, 0, 0], 0.01), r"y\[3\] \(beta\) is nan"),
    (lambda k: k.step([0.0, np.inf, 0, 0, 0], [0.0] * 5, 0.01), r"u\[2\] \(left_horizontal_tail\) is inf"),
    (lambda k: k.step([0.0] * 5, [0.0] * 5, 0.0), "step size h must be a positive finite number, got 0.0"),
    (lambda k: k.step([0.0] * 5, [0.0] * 5, -1), "got -1"),
    (lambda k: k.set_parameter("threshold_scale", -2.0), "threshold_scale must be > 0.0, got -2.0"),
    (lambda k: k.set_parameter("threshold_mode", 2), "threshold_mode must be <= 1, got 2"),
    (lambda k: k.set_parameter("min_purity", float("nan")), "min_purity must be a finite number"),
    (lambda k: k.set_parameter("gains", 1.0), "'gains' is not a tunable detector setting"),
])
def test_bad_input_messages(detector, call, message):
    k = detector.kernel(0.01)
    with pytest.raises(KernelInputError, match=message):
        call(k)


def test_bad_scenarios_and_spec(detector):
    with pytest.raises(ScenarioError, match=r"fault_degree Z must be in \[0, 1\], got 1.5"):
        run_scenario(paper_scenario(fault_degree=1.5), detector)
    with pytest.raises(ScenarioError, match="not a whole number of steps"):
        run_scenario(paper_scenario(duration=1.005, step_size=0.01), detector)
    with pytest.raises(ValueError, match="has no input 'elevator'"):
        run_scenario(paper_scenario(fault_surface="elevator"), detector)
    with pytest.raises(KernelInputError, match="not a detector spec"):
        DetectorKernel({"format": "something else"})


def test_manoeuvre_csv_and_unknown_name(detector, tmp_path):
    from fdf_fmu.manoeuvres import ManoeuvreError, manoeuvre
    t = np.arange(0, 10, 0.01)
    U = manoeuvre("hard", t, detector.model.input_names)
    p = tmp_path / "m.csv"
    header = "time," + ",".join(detector.model.input_names)
    np.savetxt(p, np.column_stack([t, U]), delimiter=",", header=header, comments="")
    from_csv = run_scenario(Scenario(manoeuvre=str(p), duration=10.0, noise=0.0), detector)
    named = run_scenario(Scenario(manoeuvre="hard", duration=10.0, noise=0.0), detector)
    assert np.allclose(from_csv.u, named.u, rtol=0, atol=1e-15)
    with pytest.raises(ManoeuvreError, match="unknown manoeuvre 'loop'"):
        run_scenario(Scenario(manoeuvre="loop"), detector)
    bad = tmp_path / "bad.csv"
    bad.write_text("time,rudder\n0,0\n1,0\n")
    with pytest.raises(ManoeuvreError, match="lacks column"):
        run_scenario(Scenario(manoeuvre=str(bad), duration=1.0), detector)


def test_zero_persistence_alarms_only_above_threshold(detector):
    """With persistence_time 0 the alarm is exactly "measure above threshold", step by
    step, through a flight whose fault takes the measures across their thresholds."""
    k = detector.kernel(0.01)
    k.set_parameter("persistence_time", 0.0)
    _, U, _, Y, _ = flight_data([paper_scenario()], detector)
    above_seen = below_seen = False
    for i in range(U.shape[1]):
        out = k.step(U[0, i], Y[0, i], 0.01)
        above = out.residual_measure > out.threshold
        assert np.array_equal(out.alarm, above), i
        above_seen |= bool(above.any())
        below_seen |= bool((~above).any())
    assert above_seen and below_seen


def test_isolation_not_captured_by_the_other_filters_first_alarm(fighter, detector):
    """Noise-free, exact model, small sinusoidal commands: a coordinate of the aileron
    filter alarms before the damaged tail's own measure has persisted; the tail must
    still be the one isolated (found in review: the first alarm used to be latched)."""
    h, N = 0.01, 1000
    t = np.arange(N) * h
    U = 0.05 * np.sin(np.outer(t, [1.0, 1.3, 0.7, 2.0, 0.4]))
    _, Y = simulate_plant(fighter, U, h, "left_horizontal_tail", 0.2, 3.0)
    k = detector.kernel(h)
    outs = [k.step(U[i], Y[i], h) for i in range(N)]
    iso = [o.seed_isolated_surface for o in outs]  # the seed's latch-once isolation
    assert max(iso) > 0
    assert set(iso) - {0} == {detector.bank.surfaces.index("left_horizontal_tail") + 1}


def test_unusable_step_size_is_a_kernel_error(detector):
    k = detector.kernel(0.01)
    with pytest.raises(KernelInputError, match="cannot re-discretise the filter bank for step size"):
        k.step(np.zeros(5), np.zeros(5), 1e-17)


def _degree_z_scores(detector, uncertainty):
    """``(Ẑ - Z) / σ̂`` of flights on seeds the calibration did not see."""
    scs = [paper_scenario(seed=2000 + i, uncertainty=uncertainty) for i in range(24)]
    scs += [Scenario(manoeuvre="hard", fault_surface=s, fault_degree=Z,
                     uncertainty=uncertainty, seed=3000 + 7 * i + j)
            for i, s in enumerate(detector.bank.surfaces) for j, Z in enumerate((0.1, 0.3))]
    z = []
    for r in run_batch(scs, detector):
        s = r.summary
        assert s["correctly_isolated"], r.scenario
        z.append((s["fault_degree_estimate"] - r.scenario.fault_degree) / s["fault_degree_std"])
    return np.abs(np.array(z))


def test_degree_standard_error_is_the_noise_models_on_the_matched_model(detector):
    """With no model error declared and the matched model, the standard error is the GLS
    one of the known noise model: ±2σ covers Z in at least 92 % of flights, and the error
    bar is not absurdly wide either."""
    z = _degree_z_scores(detector.with_settings(degree_model_error_level=0.0,
                                                degree_model_uncertainty=0.0), 0.0)
    assert np.mean(z <= 2.0) >= 0.92, z
    assert np.mean(z <= 0.5) < 0.9, z


def test_degree_standard_error_covers_the_truth_with_model_uncertainty(detector):
    """With the documented 0.5 % model uncertainty, on seeds the calibration did not see,
    ±2σ (the declared uncertainty propagated into it) covers Z in 85 % of flights or more
    (issue target 92-98 %, measured in the campaign), and is not absurdly wide."""
    z = _degree_z_scores(detector, DOC_UNCERTAINTY)
    assert np.mean(z <= 2.0) >= 0.85, z
    assert np.mean(z <= 0.5) < 0.9, z


@pytest.mark.parametrize("surface, seed", [("left_horizontal_tail", 910002),
                                           ("right_horizontal_tail", 910007)])
def test_ambiguous_early_residual_waits_instead_of_guessing(detector, surface, seed):
    """Cases found by the worst-case search: right after onset, with 0.5 % model error,
    the aileron filter's best fit (purity 0.94) beat the damaged tail's own (0.93).
    With the purity margin the filter waits and isolates the tail."""
    sc = Scenario(manoeuvre="hard", fault_surface=surface, fault_degree=0.1,
                  uncertainty=DOC_UNCERTAINTY, seed=seed, fault_onset=5.0)
    s = run_scenario(sc, detector).summary
    assert s["isolated_surface"] == surface  # the diagnosis
    assert s["seed_isolated_surface"] == surface  # and the seed's isolation
    loose = detector.with_settings(purity_margin=0.0)
    assert run_scenario(sc, loose).summary["seed_isolated_surface"] != surface  # the case is real


def test_parameter_info_declares_every_scalar_setting(detector):
    """The FMU builds its parameters from parameter_info: one dict per scalar setting,
    the calibrated ones not tunable, each value valid under its own declared bounds."""
    from fdf_fmu.runtime.settings import CALIBRATED, TUNABLE
    k = detector.kernel(0.01)
    info = k.parameter_info
    assert [p["name"] for p in info] == list(TUNABLE)
    assert {p["name"] for p in info if not p["tunable"]} == set(CALIBRATED) != set()
    for p in info:
        assert set(p) == {"name", "value", "description", "unit", "type", "min", "max", "tunable"}
        assert p["type"] in ("Real", "Integer")
        v = p["value"]
        assert (p["min"] is None or v >= p["min"]) and (p["max"] is None or v <= p["max"])
        k.set_parameter(p["name"], v)  # its own value is accepted back


def test_a_structural_setting_restarts_the_diagnosis_before_the_first_step_only():
    """lag_nuisances, actuator_nuisance_std or turbulence_rms fix the diagnosis's
    nuisances and observer.  Set before the first step, the kernel is the one built with
    them; a new value after is refused naming the setting and the built value, and the
    flight goes on as if never asked."""
    from fdf_fmu.detector import load_detector
    fbw = load_detector("fighter_h0.5km_ma0.6_fbw")
    sc = Scenario(manoeuvre="roll_doublet", amplitude=1.0, duration=2.0, step_size=0.01,
                  seed=3, fault_surface="left_aileron", fault_degree=0.3, fault_onset=0.5,
                  measurement_delay=fbw.model.measurement_delays)
    t, U, _, Y, _ = flight_data([sc], fbw)

    def fly(k, steps=range(len(t))):
        return [k.step(U[0, i], Y[0, i], 0.01) for i in steps]

    late = fbw.kernel(0.01)
    late.set_parameter("lag_nuisances", 0)
    late.set_parameter("actuator_nuisance_std", 0.0)
    built = fbw.with_settings(lag_nuisances=0, actuator_nuisance_std=0.0).kernel(0.01)
    for a, b in zip(fly(late), fly(built)):
        assert a.diagnosis == b.diagnosis and np.array_equal(a.fault_degree, b.fault_degree,
                                                             equal_nan=True)
    assert int(a.diagnosis) == 1  # the fault was named: the comparison saw decisions
    asked, never = fbw.kernel(0.01), fbw.kernel(0.01)
    first = fly(asked, range(50))
    fly(never, range(50))
    with pytest.raises(KernelInputError, match="actuator_nuisance_std = 0.0 changes the diagnosis"):
        asked.set_parameter("actuator_nuisance_std", 0.0)
    # the same shapes, another observer: refused too
    with pytest.raises(KernelInputError, match=r"turbulence_rms = 0.02 changes .*\(built with 0.0349"):
        asked.set_parameter("turbulence_rms", 0.02)
    # another block length mid-block would never complete a block again: refused
    with pytest.raises(KernelInputError, match="diagnosis_interval = 0.02 changes"):
        asked.set_parameter("diagnosis_interval", 0.02)
    asked.set_parameter("turbulence_rms", fbw.settings.turbulence_rms)  # no change: fine
    asked.set_parameter("diagnosis_threshold", fbw.settings.diagnosis_threshold)  # not structural
    assert asked.settings.actuator_nuisance_std == 0.2 and first
    for a, b in zip(fly(asked, range(50, len(t))), fly(never, range(50, len(t)))):
        assert np.array_equal(a.fault_degree, b.fault_degree, equal_nan=True)
        assert a.diagnosis == b.diagnosis


def test_what_the_bank_took_is_reported_in_arrays_of_its_own_even_beside_a_rejected_flight():
    from fdf_fmu.detector import load_detector
    k = load_detector().kernel(0.01, batch=2)
    U = np.full((2, 5), 0.01)
    Y = np.zeros((2, 5))
    Y[1, 0] = 1e9  # outside the plausible range: flight 1 is rejected, flight 0 goes on
    o = k.step_batch(U, Y, 0.01)
    assert o.rejected.tolist() == [False, True]
    np.testing.assert_array_equal(o.bank_input[0], U[0])  # inputs are positions here
    np.testing.assert_array_equal(o.bank_output[0], Y[0])
    assert np.isnan(o.bank_input[1]).all() and np.isnan(o.bank_output[1]).all()
    U[0, 0] = 7.0  # the caller's array moves on; the step's record does not
    assert o.bank_input[0, 0] == 0.01


def test_the_pairing_check_is_exact_on_a_commands_flight():
    """The u/y pairing check runs beside the bank, on what the bank takes, with the same
    exact input term: on a noise-free, matched, correctly paired fly-by-wire flight its
    aligned observer's residual is round-off and no skew is reported; without the
    input-term correction its mean square reached 11.5 whitened units (a false 'one step
    early' on a noisy flight), and on data shifted one step early the check still
    reports it."""
    from fdf_fmu.detector import load_detector
    from fdf_fmu.runtime.alignment import AlignmentMonitor
    fbw = load_detector("fighter_h0.5km_ma0.6_fbw")
    sc = paper_scenario(noise=0.0, amplitude=0.5, duration=5.0, fault_surface=None,
                        measurement_delay=fbw.model.measurement_delays)
    t, U, _, Y, _ = flight_data([sc], fbw)
    k = fbw.kernel(0.01)
    bm = k.bank_model

    def monitor():
        return AlignmentMonitor(bm.C, bm.D, k.output_whitening, fbw.settings.window_time)
    exact, held, early, late = monitor(), monitor(), monitor(), monitor()
    worst, held_worst, skews, shifted = 0.0, 0.0, set(), {"early": [], "late": []}
    outs = [k.step(U[0, i], Y[0, i], 0.01) for i in range(len(t))]
    for i, o in enumerate(outs):
        skews.add(exact.step(o.bank_input, o.bank_output, 0.01, k.observer_matrices,
                             o.bank_correction))
        held.step(o.bank_input, o.bank_output, 0.01, k.observer_matrices)
        worst, held_worst = max(worst, exact.E[0]), max(held_worst, held.E[0])
        if i + 1 < len(outs):  # y one step early: y(t_k+1) with u_k
            shifted["early"].append(early.step(o.bank_input, outs[i + 1].bank_output, 0.01,
                                               k.observer_matrices, o.bank_correction))
        if i > 0:  # y one step late: y(t_k-1) with u_k; the late pairing is then exact
            shifted["late"].append(late.step(o.bank_input, outs[i - 1].bank_output, 0.01,
                                             k.observer_matrices, o.bank_correction))
            assert late.E[2] < 1e-20, (i, late.E[2])
        if i + 1 < len(outs):
            assert early.E[1] < 1e-20, (i, early.E[1])
    assert skews == {0} and worst < 1e-20, worst
    assert held_worst > 1.0  # the held position alone is not the airframe's input
    assert shifted["early"][-1] == 1 and shifted["late"][-1] == -1
    assert set(shifted["early"]) == {0, 1} and set(shifted["late"]) == {0, -1}


def test_a_declared_delay_fixes_the_step_size():
    """The delay line counts samples of the design step: another step, even one the
    delays are multiples of, would change the delays, so it is refused naming them and
    nothing changes; the design step (to round-off) goes on."""
    from fdf_fmu.detector import load_detector
    k = load_detector("fighter_h0.5km_ma0.6_fbw").kernel(0.01)
    u, y = np.zeros(5), np.zeros(5)
    k.step(u, y, 0.01)
    for h in (0.02, 0.005, 0.0125):
        with pytest.raises(KernelInputError, match=rf"h = {h}.*beta 0.03 s.*design step h = 0.01"):
            k.step(u, y, h)
    assert float(k._state.t[0]) == pytest.approx(0.01)  # the clock did not move
    k.step(u, y, 0.01 * (1 + 1e-12))
    k2 = load_detector("fighter_h0.5km_ma0.6").kernel(0.01)  # no delay: any step
    k2.step(u, y, 0.02)
