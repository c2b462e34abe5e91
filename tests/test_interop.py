"""Interoperability: the connected system as an SSP simulated by fmpy.ssp, and a second
importer (libcosim via libcosimpy), both against fmpy's master ``run_cosim``.

What is compared: the filter FMU's outputs step by step (residual, residual measure,
threshold, degree estimate, input measure, purity, alarms, isolated surface,
detection flag), after aligning for each master's documented ordering
(``fdf_fmu.masters.ssp``, ``fdf_fmu.masters.libcosim`` docstrings).  Independent properties are also
checked: the paper's fault is isolated, after its onset, with a degree near 0.2, and
the plant outputs seen inside libcosim equal the exact ZOH simulation of the plant.
"""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")

from agreement import degree_difference  # noqa: E402
from fdf_fmu.flight import paper_scenario, scenario_setup, simulate_plant  # noqa: E402
from fdf_fmu.masters.fmpy_master import run_cosim  # noqa: E402
from fdf_fmu.masters.ssp import SSP_INFO, run_ssp, simulate_ssp_scenario, write_ssp  # noqa: E402

H = 0.01
REAL = ("residual", "residual_measure", "threshold", "fault_degree", "fault_degree_std",
        "fault_degree_paper", "input_measure")
EXACT = ("alarm", "isolated_surface", "fault_detected", "fault_degree_status")


@pytest.fixture(scope="module")
def scenarios():
    # the paper's flight to 6 s after its onset: detection, isolation and 2 s of a valid
    # degree are all there; the remaining 4 s would only repeat steps already compared
    return {"noisy": paper_scenario(duration=11.0),
            "clean": paper_scenario(noise=0.0, duration=11.0)}


@pytest.fixture(scope="module")
def reference(detector, fmus, scenarios):
    return {k: run_cosim(sc, detector, fmus=fmus) for k, sc in scenarios.items()}


def _rel(a, b):
    """Max |a - b| / max |b| over entries where both are defined (NaN pattern must agree)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert np.array_equal(np.isnan(a), np.isnan(b)), "undefined entries differ"
    ok = ~np.isnan(b)
    if not ok.any():
        return 0.0
    return float(np.max(np.abs(a[ok] - b[ok])) / max(np.max(np.abs(b[ok])), 1e-300))


def _real_difference(r, c, key):
    """:func:`_rel`, with the degrees compared as :func:`agreement.degree_difference`
    does: valid steps relative to the scale, estimating ones (``≤ 1e-6``) to the std."""
    if key not in ("fault_degree", "fault_degree_std"):
        return _rel(r[key], c[key])
    valid, estimating = degree_difference(r[key], c[key], c["fault_degree_status"],
                                          c["fault_degree_std"])
    assert estimating <= 1e-6, (key, estimating)
    return valid


def _first(mask):
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _check_paper_properties(sig, detector):
    """The seed's study: left horizontal tail isolated after the 5 s onset, Z near 0.2
    (surfaces numbered as the model's inputs, the contract of both FMUs)."""
    i = detector.model.input_names.index("left_horizontal_tail")
    k_det = _first(sig["fault_detected"])
    assert k_det is not None and k_det * H >= 5.0
    assert sig["isolated_surface"][-1] == i + 1
    assert abs(sig["fault_degree"][-1, i] - 0.2) < 0.05


# ----------------------------------------------------------------------------- SSP

@pytest.fixture(scope="module")
def ssp_files(detector, fmus, scenarios, tmp_path_factory):
    d = tmp_path_factory.mktemp("ssp")
    return {k: write_ssp(fmus, detector, sc, d / f"paper_{k}.ssp") for k, sc in scenarios.items()}


@pytest.fixture(scope="module")
def ssp_results(ssp_files, detector):
    return {k: simulate_ssp_scenario(p, detector) for k, p in ssp_files.items()}


def test_ssp_package_describes_the_connected_system(ssp_files):
    from fmpy.ssp.ssd import get_connections, read_ssd
    from fmpy.validation import validate_fmu

    for kind, path in ssp_files.items():
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            assert "SystemStructure.ssd" in names and SSP_INFO in names
            fmu_names = {n for n in names if n.startswith("resources/") and n.endswith(".fmu")}
            assert len(fmu_names) == 3
            src = zf.extract("resources/ScenarioSource.fmu", path.parent / f"x_{kind}")
        assert validate_fmu(src) == []
        ssd = read_ssd(str(path))  # validates against the SSP 1.0 schema
        pairs = {(a.parent.name + "." + a.name, b.parent.name + "." + b.name)
                 for a, b in get_connections(ssd.system)}
        for j in range(1, 6):
            assert (f"source.u[{j}]", f"plant.u[{j}]") in pairs
            if kind == "clean":  # plant.y -> filter.y, u to both
                assert (f"plant.y[{j}]", f"filter.y[{j}]") in pairs
                assert (f"source.u[{j}]", f"filter.u[{j}]") in pairs
            else:  # through the noise-adding acquisition stage
                assert (f"plant.y[{j}]", f"source.y_true[{j}]") in pairs
                assert (f"source.y[{j}]", f"filter.y[{j}]") in pairs
                assert (f"source.u_sampled[{j}]", f"filter.u[{j}]") in pairs


#: Outputs of the hypothesis-tested diagnosis (decided per block of samples, over windows
#: that start every diagnosis_window_spacing) and the degrees it estimates.
DIAGNOSED = ("fault_degree", "fault_degree_std", "fault_detected", "isolated_surface",
             "fault_degree_status")


@pytest.mark.parametrize("kind", ["noisy", "clean"])
def test_fmpy_ssp_matches_run_cosim(kind, ssp_results, reference, detector):
    """Aligned for fmpy.ssp's Jacobi master (lag 1 with the noise stage, 0 without),
    every per-step filter output equals run_cosim's bit for bit (tolerance 1e-12
    relative).  The diagnosis's blocks count the filter's own samples, and this master
    gives it 1 + lag rest samples first: its windows are other windows of the same data,
    so its outputs agree statistically, not to round-off."""
    res, c = ssp_results[kind], reference[kind]
    r = res.signals
    lag = 1 if kind == "noisy" else 0
    assert len(res.t) == len(c.t)
    for key in REAL + ("purity",) + EXACT:
        if key in DIAGNOSED:
            continue
        if key in REAL + ("purity",):
            assert _rel(r[key], c.signals[key]) <= 1e-12, key
        else:
            assert np.array_equal(r[key], c.signals[key]), key
    _check_diagnosis_consistent(r, c.signals, c.summary, res.summary, (1 + lag) * H, detector)
    _check_paper_properties(r, detector)
    assert res.summary["isolated_surface"] == c.summary["isolated_surface"]


def _check_diagnosis_consistent(r, c, c_summary, r_summary, shift, detector):
    """Same verdict, detection within one block, and degrees within their standard error
    wherever both are valid."""
    block = detector.settings.diagnosis_interval
    assert abs(r_summary["detection_time"] - shift - c_summary["detection_time"]) <= block + 1e-9
    assert r["isolated_surface"][-1] == c["isolated_surface"][-1]
    both = (np.asarray(r["fault_degree_status"]) == 2) & (np.asarray(c["fault_degree_status"]) == 2)
    assert both.sum() >= 100
    d = np.abs(r["fault_degree"] - c["fault_degree"])[both] / c["fault_degree_std"][both]
    assert np.max(d) <= 1.0, np.max(d)  # measured 0.78 (noisy: shifted by 2 samples)


@pytest.mark.parametrize("kind", ["noisy", "clean"])
def test_plain_fmpy_ssp_gives_the_right_answer(kind, ssp_files, detector):
    """``fmpy.ssp.simulate_ssp(ssp, stop_time=15, step_size=0.01)`` and nothing else: no
    parameter set, no start time.  The fault is detected after its onset, the left
    horizontal tail isolated and Z estimated near 0.2; nothing alarms before the onset."""
    from fmpy.ssp.simulation import simulate_ssp
    rows = simulate_ssp(str(ssp_files[kind]), stop_time=15.0, step_size=H)
    detected = np.asarray(rows["filter.fault_detected"], bool)
    k = _first(detected)
    assert k is not None and rows["time"][k] >= 5.0
    lht = detector.model.input_names.index("left_horizontal_tail") + 1
    assert rows["filter.isolated_surface"][-1] == lht
    assert abs(rows[f"filter.fault_degree[{lht}]"][-1] - 0.2) < 0.02


def test_fmpy_ssp_raw_rows_show_the_lag(ssp_files, reference):
    """Unaligned, the first alarm comes 1 + lag rows later (rest step + lag).  (The
    alarm is decided every step; the diagnosis only at the end of its blocks of samples.)"""
    for kind, path in ssp_files.items():
        raw, info = run_ssp(path)
        assert info["filter_lag_steps"] == (1 if kind == "noisy" else 0)
        alarm = [raw[n] for n in raw.dtype.names if n.startswith("filter.alarm[")]
        k_raw = _first(np.any(alarm, axis=0))
        k_ref = _first(np.any(reference[kind].signals["alarm"], axis=1))
        assert k_raw == k_ref + 1 + info["filter_lag_steps"]


# ------------------------------------------------------------------------ libcosim

@pytest.fixture(scope="module")
def libcosim_results(detector, fmus, scenarios):
    pytest.importorskip("libcosimpy", reason="libcosimpy (libcosim's Python binding) cannot "
                                              "be imported here; the second-importer check "
                                              "needs it")
    from fdf_fmu.masters.libcosim import run_libcosim
    return {k: run_libcosim(sc, detector, fmus) for k, sc in scenarios.items()}


# libcosim hands the FMUs step sizes converted from integer nanoseconds, 1 ulp off 0.01
# (0.009999999999999998, 0.010000000000000002, ...); the kernel treats a step within 1e-9
# of a known one as that step, so nothing is redesigned and the runs agree to round-off.


@pytest.mark.parametrize("kind", ["noisy", "clean"])
def test_libcosim_matches_run_cosim(kind, libcosim_results, reference, detector):
    """No lag: libcosim propagates the initial outputs, then steps Jacobi, so the filter
    gets (u_k, y_k) in step k as with run_cosim.  Every signal agrees to 1e-11 relative
    (purity, a ratio, to 1e-9 absolute where the residual is above round-off; the degree's
    standard error to 1e-9 relative or 1e-6 absolute); alarms,
    detection step, isolated surface and degree status are identical."""
    res, c = libcosim_results[kind], reference[kind]
    r = res.signals
    for key in ("residual", "residual_measure", "threshold", "fault_degree", "input_measure",
                "fault_degree_paper"):
        assert _real_difference(r, c.signals, key) <= 1e-11, key
    a, b = r["fault_degree_std"], c.signals["fault_degree_std"]
    assert np.array_equal(np.isnan(a), np.isnan(b))
    # a standard deviation in units of Z: noise-free it is itself round-off (~1e-8), so
    # the bound is absolute there
    assert np.nanmax(np.abs(a - b)) <= max(1e-9 * np.nanmax(b), 1e-6)
    # purity is a ratio of residual energies; meaningless where the residual is at
    # round-off level (a noise-free run's unexcited channels): compare where it is not
    big = c.signals["residual_measure"] > 1e-9 * np.max(c.signals["residual_measure"])
    assert big.any()
    surfaces = detector.model.input_names
    for i in range(len(surfaces)):
        pa, pb = r["purity"][big[:, i], i], c.signals["purity"][big[:, i], i]
        assert np.all(np.abs(pa - pb) <= 1e-9), surfaces[i]
    for key in EXACT:
        assert np.array_equal(r[key], c.signals[key]), key
    assert _first(r["fault_detected"]) == _first(c.signals["fault_detected"])
    _check_paper_properties(r, detector)
    assert res.summary["detection_time"] == pytest.approx(c.summary["detection_time"], abs=1e-9)
    assert set(res.summary) == set(c.summary)
    for key, want in c.summary.items():  # verdicts identical, numbers to round-off
        if isinstance(want, float):  # a noise-free standard error is itself round-off
            tol = 1e-6 if "std" in key else 1e-12
            assert res.summary[key] == pytest.approx(want, rel=1e-9, abs=tol), key
        elif isinstance(want, dict) and want and all(isinstance(v, float) for v in want.values()):
            assert res.summary[key] == pytest.approx(want, rel=1e-9), key
        else:
            assert res.summary[key] == want, key


def test_libcosim_plant_is_the_exact_zoh_plant(libcosim_results, scenarios, detector):
    """The plant FMU's outputs as libcosim's observer saw them equal the in-process
    exact sampled-data simulation of the damaged plant (scipy expm)."""
    sc = scenarios["noisy"]
    t, U, noise, plant_model = scenario_setup(sc, detector)
    _, Y = simulate_plant(plant_model, U, sc.step_size, sc.fault_surface, sc.fault_degree,
                          sc.fault_onset)
    assert _rel(libcosim_results["noisy"].y - noise, Y) <= 1e-11


def test_libcosim_loads_the_ssp(ssp_files):
    """libcosim's own SSP loader accepts the package (three slaves)."""
    pytest.importorskip("libcosimpy", reason="libcosimpy cannot be imported here")
    from libcosimpy.CosimExecution import CosimExecution
    ex = CosimExecution.from_ssp_file(str(ssp_files["clean"]), step_size=10_000_000)
    assert ex.num_slaves() == 3


def test_the_ssp_flies_the_declared_latency_and_a_second_fault(tmp_path):
    """The fly-by-wire model declares 30 ms and 10 ms of latency: the SSP's plant FMU has
    them compiled in as start values, with a second damaged surface, so plain fmpy.ssp
    flies the flight run_cosim flies (noise-free: no acquisition stage, lag 0).  The
    plant's start values held the first fault only, and the SSP's residual was that of
    a flight without latency."""
    from fdf_fmu.detector import load_detector
    from fdf_fmu.masters.fmpy_master import build_fmus
    fbw = load_detector("fighter_h0.5km_ma0.6_fbw")
    fmus = build_fmus(fbw, H, tmp_path)
    sc = paper_scenario(noise=0.0, duration=8.0, measurement_delay=fbw.model.measurement_delays,
                        extra_faults=(("right_aileron", 0.3, 6.0),))
    res = simulate_ssp_scenario(write_ssp(fmus, fbw, sc, tmp_path / "fbw.ssp"), fbw)
    ref = run_cosim(sc, fbw, fmus=fmus)
    assert _rel(res.signals["residual"], ref.signals["residual"]) <= 1e-12
