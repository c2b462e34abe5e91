"""Hardening of the runtime kernel (issue 8): invalid samples and numerical failures are
refused without touching the state, bounded caches for variable step sizes, validated
state bytes, strict settings types."""

import io
import json
import tracemalloc
import zipfile

import numpy as np
import pytest

from fdf_fmu.flight import flight_data, paper_scenario
from fdf_fmu.model import zoh
from fdf_fmu.runtime import DetectorKernel, DetectorSettings, KernelInputError, build_spec
from fdf_fmu.runtime.kernel import CACHE_SIZE

H = 0.01


@pytest.fixture(scope="module")
def paper_data(detector):
    t, U, X, Y, _ = flight_data([paper_scenario()], detector)
    return t, U[0], Y[0]


@pytest.fixture(scope="module")
def wide_spec(detector):
    """The detector's spec with every signal's plausible range opened to ±1e300, so that
    finite samples large enough to overflow the filter's squares are in range."""
    spec = json.loads(json.dumps(build_spec(detector.model, detector.bank, detector.settings, H)))
    for group in ("inputs", "outputs"):
        for s in spec["model"][group]:
            s["min"], s["max"] = -1e300, 1e300
    return spec


def _run(k, U, Y, n):
    return [k.step(U[i], Y[i], H) for i in range(n)]


# ----------------------------------------------------------------- invalid samples
@pytest.mark.parametrize("which, index, value", [("y", 2, 1e154), ("y", 0, 1e3), ("u", 4, -7.0)])
def test_out_of_range_sample_is_refused_and_changes_nothing(detector, paper_data, which, index,
                                                            value):
    """A finite sample outside its signal's plausible range: KernelInputError naming the
    element, its name, the value and the range; the state (clock included) is as before,
    so the next valid sample gives exactly what it gives without the refused one."""
    _, U, Y = paper_data
    k, twin = detector.kernel(H), detector.kernel(H)
    _run(k, U, Y, 300)
    _run(twin, U, Y, 300)
    before = k.get_state()
    u, y = U[300].copy(), Y[300].copy()
    (u if which == "u" else y)[index] = value
    names = detector.model.input_names if which == "u" else detector.model.output_names
    sig = (detector.model.inputs if which == "u" else detector.model.outputs)[index]
    with pytest.raises(KernelInputError) as err:
        k.step(u, y, H)
    msg = str(err.value)
    assert f"{which}[{index + 1}] ({names[index]})" in msg and repr(value) in msg
    assert repr(sig.min) in msg and repr(sig.max) in msg
    assert k.get_state() == before
    for i in range(300, 320):
        a, b = k.step(U[i], Y[i], H), twin.step(U[i], Y[i], H)
        assert a.time == b.time == i * H
        assert np.array_equal(a.residual, b.residual)


@pytest.mark.parametrize("u, message", [
    (np.zeros((1, 5, 1)), r"one sample, a vector of 5 values .* shape \(1, 5, 1\)"),
    (np.zeros(5) + 0j, "must be real, got complex"),  # float() would drop the imaginary part
    ([0j] * 5, "must be real, got complex"),
])
def test_a_sample_of_the_wrong_kind_is_refused_and_changes_nothing(detector, u, message):
    k = detector.kernel(H)
    before = k.get_state()
    with pytest.raises(KernelInputError, match=message):
        k.step(u, np.zeros(5), H)
    assert k.get_state() == before


@pytest.mark.parametrize("h", [float("nan"), "0.01", True, -0.01])
def test_a_kernel_for_a_bad_step_is_refused_by_name(detector, h):
    with pytest.raises(KernelInputError, match="step size h must be a positive finite number"):
        detector.kernel(h)


def test_range_is_inclusive_and_from_the_model(detector):
    """A sample exactly at its bound is valid; one ulp beyond is not."""
    k = detector.kernel(H)
    hi = detector.model.outputs[0].max
    y = np.zeros(5)
    y[0] = hi
    k.step(np.zeros(5), y, H)
    y[0] = np.nextafter(hi, np.inf)
    with pytest.raises(KernelInputError, match="outside its plausible range"):
        k.step(np.zeros(5), y, H)


def test_numerical_failure_is_refused_and_changes_nothing(wide_spec, paper_data):
    """In range but so large that the residual's square overflows: the step is not
    committed (KernelInputError 'numerical failure ... state is unchanged')."""
    _, U, Y = paper_data
    k, twin = DetectorKernel.from_spec(wide_spec), DetectorKernel.from_spec(wide_spec)
    _run(k, U, Y, 100)
    _run(twin, U, Y, 100)
    before = k.get_state()
    y = Y[100].copy()
    y[1] = 1e200
    with np.errstate(over="ignore", invalid="ignore"), \
            pytest.raises(KernelInputError, match="numerical failure.*state is unchanged"):
        k.step(U[100], y, H)
    assert k.get_state() == before
    for i in range(100, 110):
        assert np.array_equal(k.step(U[i], Y[i], H).residual_measure,
                              twin.step(U[i], Y[i], H).residual_measure)


def test_numerical_failure_after_isolation_is_refused(wide_spec, paper_data):
    """Same once the estimator runs (its arrays are part of the state)."""
    _, U, Y = paper_data
    k = DetectorKernel.from_spec(wide_spec)
    outs = _run(k, U, Y, 900)
    assert outs[-1].isolated_surface > 0
    before = k.get_state()
    y = Y[900].copy()
    y[0] = 1e180
    with np.errstate(over="ignore", invalid="ignore"), \
            pytest.raises(KernelInputError, match="numerical failure"):
        k.step(U[900], y, H)
    assert k.get_state() == before
    assert np.isfinite(k.step(U[900], Y[900], H).fault_degree).any()


@pytest.mark.parametrize("spike", [1e100, 1e3])
def test_one_spike_does_not_latch_a_detection(detector, paper_data, spike):
    """Paper flight with one spike on q at t = 3.04 s (before the 5 s onset): the spike
    is refused, nothing is detected before the onset, and the real fault is still
    detected and isolated after it.  The caller skips the refused sample (as the FMU
    does)."""
    t, U, Y = paper_data
    Y = Y.copy()
    ks = int(round(3.04 / H))
    Y[ks, 1] = spike
    k = detector.kernel(H)
    refused, first_detection, isolated = [], None, 0
    for i in range(len(t)):
        try:
            o = k.step(U[i], Y[i], H)
        except KernelInputError:
            refused.append(i)
            continue
        if o.fault_detected and first_detection is None:
            first_detection = t[i]
        isolated = int(o.isolated_surface)
    assert refused == [ks]
    assert first_detection is not None and first_detection >= 5.0
    assert detector.bank.surfaces[isolated - 1] == "left_horizontal_tail"


def test_batch_flags_and_keeps_rejected_flights(detector, wide_spec, paper_data):
    """step_batch never raises for a finite but invalid sample: that flight keeps its
    state and is flagged, the others step as if alone."""
    _, U, Y = paper_data
    B = 3
    k = detector.kernel(H, batch=B)
    singles = [detector.kernel(H) for _ in range(B)]
    bad_step = 200
    for i in range(400):
        UU, YY = np.repeat(U[i][None], B, 0), np.repeat(Y[i][None], B, 0)
        if i == bad_step:
            YY[1, 3] = 50.0  # p = 50 rad/s: outside the rad/s range
        o = k.step_batch(UU, YY, H)
        assert list(o.rejected) == [False, i == bad_step, False]
        for b, s in enumerate(singles):
            if i == bad_step and b == 1:
                assert np.isnan(o.residual_measure[1]).all() and not o.alarm[1].any()
                continue  # the single kernel of that flight skips the sample too
            ref = s.step(U[i], Y[i], H)
            np.testing.assert_allclose(o.residual_measure[b], ref.residual_measure,
                                       rtol=1e-12, atol=1e-15)
            assert o.fault_detected[b] == ref.fault_detected
    with pytest.raises(KernelInputError, match="finite"):  # NaN still refused as a whole
        k.step_batch(np.full((B, 5), np.nan), np.zeros((B, 5)), H)
    wide = DetectorKernel.from_spec(wide_spec, batch=2)
    YY = np.zeros((2, 5))
    YY[0, 0] = 1e200
    with np.errstate(over="ignore", invalid="ignore"):
        o = wide.step_batch(np.zeros((2, 5)), YY, H)
    assert list(o.rejected) == [True, False]
    o = wide.step_batch(np.zeros((2, 5)), np.zeros((2, 5)), H)  # flight 0's clock stayed
    assert o.time.tolist() == [0.0, H] and np.isfinite(o.residual_measure).all()


def test_step_output_rejected_is_false_from_step(detector):
    o = detector.kernel(H).step(np.zeros(5), np.zeros(5), H)
    assert o.rejected is False


# ----------------------------------------------------------------- variable step sizes
def test_variable_step_cache_is_bounded_and_stays_exact(fighter, detector):
    """A master changing h every step: at most CACHE_SIZE designs are kept (the design
    step among them), and the fault-free residual of the exact ZOH plant stays at
    round-off (every new h is designed, not approximated)."""
    rng = np.random.default_rng(8)
    k = detector.kernel(H)
    x = np.zeros(5)
    t, worst = 0.0, 0.0
    for i in range(60):
        h = float(rng.uniform(0.0099, 0.0101))
        u = 0.05 * np.sin([t, 1.3 * t, 0.7 * t, 2 * t, 0.4 * t])
        worst = max(worst, np.abs(k.step(u, fighter.C @ x, h).residual).max())
        Phi, Gam = zoh(fighter.A, fighter.B, h)
        x = Phi @ x + Gam @ u
        t += h
        assert len(k._cache) <= CACHE_SIZE and len(k._contexts) <= CACHE_SIZE
    assert H in k._cache
    assert worst <= 1e-12


# ----------------------------------------------------------------- state bytes
def _forged(state: bytes, **changes) -> bytes:
    with np.load(io.BytesIO(state)) as f:
        arrays = {k: f[k] for k in f.files}
    arrays.update(changes)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@pytest.fixture(scope="module")
def isolated_state(detector, paper_data):
    _, U, Y = paper_data
    k = detector.kernel(H)
    assert _run(k, U, Y, 900)[-1].isolated_surface > 0
    return k.get_state()


def test_state_round_trip_is_bit_identical(detector, paper_data, isolated_state):
    _, U, Y = paper_data
    k = detector.kernel(H)
    k.set_state(isolated_state)
    assert k.get_state() == isolated_state
    fresh = detector.kernel(H)
    _run(fresh, U, Y, 900)
    for i in range(900, 950):
        a, b = k.step(U[i], Y[i], H), fresh.step(U[i], Y[i], H)
        assert np.array_equal(a.fault_degree, b.fault_degree, equal_nan=True)


@pytest.mark.parametrize("field, value, message", [
    ("isolated", np.array([99]), r"'isolated' holds 99.*0\.\.5"),
    ("cand", np.array([-1]), r"'cand' holds -1"),
    ("t", np.array([-1.0]), r"'t' holds -1.0.*>= 0"),
    ("t", np.array([np.nan]), r"'t' holds nan"),
    ("isolation_time", np.array([np.nan]), r"'isolation_time' holds nan.*nan before"),
    ("detection_time", np.array([-3.0]), r"'detection_time' holds -3.0"),
    ("Sa", np.full((1, 5), -1.0), r"'Sa' holds -1.0"),
    ("z", np.full((1, 10), np.inf), r"'z' holds inf"),
    ("N", np.array([-4]), r"'N' holds -4"),
    ("isolated", np.array([2.0]), r"'isolated' has dtype float64, expected int64"),
    ("detected", np.array([1]), r"'detected' has dtype int64, expected bool"),
    ("z", np.zeros((1, 11)), r"'z' has shape \(1, 11\)"),
    ("format_version", np.array(1), r"format_version 1 is not supported"),
    ("settings_json", np.frombuffer(b'{"window_time": "0.4"}', np.uint8),
     r"window_time must be a number"),
    # the diagnosis: a hypothesis its code cannot carry (the state names a single fault),
    # a window age no step reaches, a count beyond the native FMU's C int, a detection
    # without its time
    ("dg_hyp", np.array([7]), r"'dg_hyp' holds 7: with dg_code 1 it must be in 1\.\.5"),
    ("dg_pend_hyp", np.array([0]), r"'dg_pend_hyp' holds 0: with dg_pend_code 1"),
    ("dg_age", np.full((1, 20), 2 ** 31 - 1), r"'dg_age' holds 2147483647: window 0's age"),
    ("dg_est_age", np.array([2 ** 31]), r"'dg_est_age' holds 2147483648"),
    ("dg_detection_time", np.array([np.nan]), r"'dg_detection_time' holds nan"),
])
def test_forged_state_fields_are_refused(detector, isolated_state, field, value, message):
    k = detector.kernel(H)
    before = k.get_state()
    with pytest.raises(KernelInputError, match=message):
        k.set_state(_forged(isolated_state, **{field: value}))
    assert k.get_state() == before  # refused: nothing changed
    k.step(np.zeros(5), np.zeros(5), H)


def test_state_without_version_or_with_extra_members_is_refused(detector, isolated_state):
    k = detector.kernel(H)
    with np.load(io.BytesIO(isolated_state)) as f:
        arrays = {n: f[n] for n in f.files if n != "format_version"}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with pytest.raises(KernelInputError, match="no format_version"):
        k.set_state(buf.getvalue())
    with pytest.raises(KernelInputError, match=r"unknown fields \['payload'\]"):
        k.set_state(_forged(isolated_state, payload=np.zeros(3)))
    with pytest.raises(KernelInputError, match="not a kernel state"):
        k.set_state(b"garbage")


def test_compressed_bomb_state_is_refused_before_decompressing(detector, isolated_state):
    """A small state whose member 'z' inflates to 400 MB: refused from the zip directory,
    with far less memory allocated than the member would take."""
    big = 50_000_000  # float64 values: 400 MB
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        with np.load(io.BytesIO(isolated_state)) as f:
            for n in f.files:
                if n != "z":
                    zf.writestr(n + ".npy", _npy(f[n]))
        with zf.open("z.npy", "w", force_zip64=True) as out:
            header = io.BytesIO()
            np.lib.format.write_array_header_1_0(
                header, {"descr": "<f8", "fortran_order": False, "shape": (1, big)})
            out.write(header.getvalue())
            chunk = bytes(1 << 20)
            n_chunks, rest = divmod(big * 8, len(chunk))
            for _ in range(n_chunks):
                out.write(chunk)
            out.write(bytes(rest))
    blob = buf.getvalue()
    assert len(blob) < 2_000_000
    k = detector.kernel(H)
    tracemalloc.start()
    try:
        with pytest.raises(KernelInputError, match="'z' holds .* bytes, more than its shape"):
            k.set_state(blob)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20_000_000, peak


def _npy(a) -> bytes:
    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()


# ----------------------------------------------------------------- settings types
@pytest.mark.parametrize("change, message", [
    ({"fixed_threshold": "99999"}, r"fixed_threshold must be a list of numbers, got '99999'"),
    ({"input_gain": 0.01}, r"input_gain must be a list of numbers, got 0.01"),
    ({"noise_threshold": [0.1, 0.1, True, 0.1, 0.1]}, r"noise_threshold\[2\] must be a number"),
    ({"output_noise_std": ["1e-3"] * 5}, r"output_noise_std\[0\] must be a number"),
    ({"window_tme": 0.4}, r"unknown detector setting 'window_tme'; did you mean 'window_time'"),
    ({"threshold_mode": 0.5}, r"threshold_mode must be an integer, got 0.5"),
    ({"threshold_mode": True}, r"threshold_mode must be a number, got True"),
    ({"threshold_scale": "2"}, r"threshold_scale must be a number, got '2'"),
    ({"min_purity": [0.9]}, r"min_purity must be a number, got \[0.9\]"),
    ({"calibration": "none"}, r"calibration must be an object"),
])
def test_settings_types_are_strict(detector, change, message):
    d = detector.settings.to_dict()
    d.update(change)
    with pytest.raises(KernelInputError, match=message):
        DetectorSettings.from_dict(d)


def test_settings_accept_integral_and_json_numbers(detector):
    d = detector.settings.to_dict()
    d.update(threshold_mode=1.0, threshold_scale=2, noise_threshold=[1, 2, 3, 4, 5])
    s = DetectorSettings.from_dict(d)
    assert s.threshold_mode == 1 and isinstance(s.threshold_mode, int)
    assert s.threshold_scale == 2.0 and s.noise_threshold == (1.0, 2.0, 3.0, 4.0, 5.0)
    assert DetectorSettings.from_dict(detector.settings.to_dict()) == detector.settings


def test_set_parameter_refuses_strings(detector):
    k = detector.kernel(H)
    with pytest.raises(KernelInputError, match="persistence_time must be a number"):
        k.set_parameter("persistence_time", "0.1")


# --------------------------------------------------------------- skipping a sample

def _flight(detector, **kw):
    from fdf_fmu.flight import Scenario, flight_data
    sc = Scenario(manoeuvre="hard", amplitude=1.0, duration=10.0, noise=0.0, **kw)
    t, U, X, Y, _ = flight_data([sc], detector)
    return U[0], Y[0]


def test_skipped_samples_keep_the_filter_exactly_on_the_plant(detector):
    """A refused sample skipped with :meth:`skip` (prediction without the measurement)
    leaves a fault-free, noise-free residual at round-off: the filter is where the plant
    is.  Holding the state instead (the step not taken) shifts it by h ẋ."""
    U, Y = _flight(detector)
    h = 0.01
    skipped = set(range(150, 900, 37))
    k_skip, k_hold = detector.kernel(h), detector.kernel(h)
    worst_skip = worst_hold = 0.0
    for k in range(len(U)):
        if k in skipped:
            k_skip.skip(U[k], h)
            continue  # k_hold: the step is simply not taken
        worst_skip = max(worst_skip, float(np.abs(k_skip.step(U[k], Y[k], h).residual).max()))
        worst_hold = max(worst_hold, float(np.abs(k_hold.step(U[k], Y[k], h).residual).max()))
    assert worst_skip <= 1e-10, worst_skip
    assert worst_hold > 1e-4, worst_hold  # the alternative is visibly wrong


def test_skipped_samples_keep_the_degree_estimate_exact(detector):
    """After isolation the estimator's regression model stays exact across skipped
    samples: noise-free, the corrected estimate is the true Z to round-off."""
    U, Y = _flight(detector, fault_surface="rudder", fault_degree=0.3, fault_onset=2.0)
    h, kern = 0.01, detector.kernel(0.01)
    out, skipped = None, 0
    for k in range(len(U)):
        if out is not None and out.isolated_surface and k % 23 == 0:
            kern.skip(U[k], h)
            skipped += 1
            continue
        out = kern.step(U[k], Y[k], h)
    i = out.isolated_surface - 1
    assert skipped > 10 and kern.surface_names[i] == "rudder"
    assert abs(out.fault_degree[i] - 0.3) <= 1e-8, out.fault_degree[i]


def test_skip_refuses_bad_commands_and_steps_and_changes_nothing(detector):
    kern = detector.kernel(0.01)
    kern.step(np.full(5, 0.01), np.zeros(5), 0.01)
    before = kern.get_state()
    for u, h, words in ((np.full(5, np.nan), 0.01, "u[1]"), (np.full(5, 9.0), 0.01, "u[1]"),
                        (np.zeros(5), -0.01, "step size"), (np.zeros(4), 0.01, "u has 4")):
        with pytest.raises(KernelInputError, match=words.replace("[", r"\[")):
            kern.skip(u, h)
        assert kern.get_state() == before


def test_variable_steps_near_the_design_reuse_its_gains_and_stay_exact(detector, monkeypatch):
    """h uniform in [0.0099, 0.0101] every step: no new design (the gains of the 0.01 s
    design over the exact model of each step), the fault-free residual stays at round-off,
    and a 20 % left-tail fault is detected, isolated and estimated as at a fixed step."""
    import fdf_fmu.runtime.kernel as kmod
    from fdf_fmu.model import zoh
    calls = []
    real = kmod.design_bank
    monkeypatch.setattr(kmod, "design_bank", lambda *a, **k: calls.append(k) or real(*a, **k))
    rng = np.random.default_rng(3)
    N = 1200
    hs = rng.uniform(0.0099, 0.0101, N)
    t = np.concatenate([[0.0], np.cumsum(hs)[:-1]])
    from fdf_fmu.manoeuvres import manoeuvre
    model = detector.model
    U = manoeuvre("hard", t, model.input_names, 0.5, [s.unit for s in model.inputs])
    x, Y = np.zeros(model.n_states), np.zeros((N, model.n_outputs))
    for k in range(N):  # the exact sampled plant at each step, the fault from 5 s
        Y[k] = model.C @ x
        B = model.B.copy()
        if t[k] >= 5.0:
            B[:, model.input_index("left_horizontal_tail")] *= 0.8
        Phi, Gam = zoh(model.A, B, hs[k])
        x = Phi @ x + Gam @ U[k]
    kern = detector.kernel(0.01)
    calls.clear()
    worst = 0.0
    for k in range(N):
        out = kern.step(U[k], Y[k], hs[k])
        if t[k] < 5.0:
            worst = max(worst, float(np.abs(out.residual).max()))
    assert calls == []  # no design after the first: the cost per step is predictable
    assert worst <= 1e-12, worst
    i = list(kern.surface_names).index("left_horizontal_tail")
    assert out.isolated_surface == i + 1 and 5.0 <= out.detection_time <= 5.3
    assert abs(out.fault_degree[i] - 0.2) <= 1e-6  # noise-free: exact to the model


@pytest.mark.parametrize("name, value, message", [
    ("diagnosis_min_window", 3600.0, "no window would ever be evaluated"),
    ("diagnosis_interval", 3.0, "evaluated less often than they restart")])
def test_settings_that_would_silence_the_diagnosis_are_refused_by_name(name, value, message):
    """A minimum window or an evaluation interval longer than the diagnosis window
    would leave every flight nominal (a user found the interval accepted at its
    declared maximum): refused naming the setting and its value."""
    from dataclasses import replace
    s = replace(DetectorSettings(), **{name: value})
    with pytest.raises(KernelInputError, match=f"{name} = {value!r} s.*{message}"):
        s.validate()
