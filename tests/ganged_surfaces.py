"""A plant with a surface that two others can impersonate: the F-16 lateral model with a
spoiler whose effectiveness is the mean of the aileron's and the rudder's, all three
driven by one stick signal (ganged, as spoilers mixed with ailerons are).  Its
signature is then exactly half the sum of theirs, so "aileron 0.3 + rudder 0.3" and
"spoiler 0.6" give the same outputs: no data can tell them apart."""

import json

import numpy as np

from fdf_fmu.autobank import choose_bank
from fdf_fmu.detector import Detector, load_detector
from fdf_fmu.flight import Scenario
from fdf_fmu.model import model_from_dict, models_dir

#: The flight: ganged commands until MOTION_END, then none until DURATION.
DURATION, MOTION_END, ONSET, H = 12.0, 8.0, 3.0, 0.01


def ganged_detector() -> Detector:
    """The spoiler variant with the automatic bank and the F-16 detector's diagnosis
    settings (its calibration of the same airframe and sensors)."""
    data = json.loads((models_dir() / "f16_lateral_502fts.json").read_text(encoding="utf-8"))
    B = np.array(data["B"])
    data["B"] = np.column_stack([B, 0.5 * (B[:, 0] + B[:, 1])]).tolist()
    data["inputs"].append({"name": "spoiler", "description": "spoiler (ganged)", "unit": "deg"})
    data["D"] = "zeros(3,3)"
    data["name"] = "f16_ganged_spoiler"
    model = model_from_dict(data)
    f16 = load_detector("f16_lateral_502fts")
    return Detector(model, choose_bank(model).bank, f16.settings.for_surfaces(3))


def ganged_manoeuvre(folder) -> str:
    """A CSV commanding aileron, rudder and spoiler with one two-tone signal (deg)."""
    t = np.arange(0.0, DURATION + H / 2, H)
    stick = (4 * np.sin(2 * np.pi * 0.4 * t) + 3 * np.sin(2 * np.pi * 1.1 * t + 1)) \
        * (t < MOTION_END)
    path = folder / "ganged.csv"
    path.write_text("time,aileron,rudder,spoiler\n" + "".join(
        f"{tk!r},{s!r},{s!r},{s!r}\n" for tk, s in zip(t.tolist(), stick.tolist())),
        encoding="utf-8")
    return str(path)


def ganged_scenario(csv, faults, seed=1) -> Scenario:
    """``faults``: ((surface, Z), ...), at most two, from ONSET."""
    (first, z1), *rest = faults or ((None, 0.0),)
    return Scenario(manoeuvre=csv, duration=DURATION, step_size=H, fault_surface=first,
                    fault_degree=z1, fault_onset=ONSET,
                    extra_faults=tuple((s, z, ONSET) for s, z in rest), noise=1.0,
                    uncertainty=0.0, seed=seed, name=f"ganged{seed}")
