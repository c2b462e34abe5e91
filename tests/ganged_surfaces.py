"""Plants with a surface that others can impersonate: the F-16 lateral model with a third
input whose effectiveness is a combination of the aileron's and the rudder's, driven by
the same signal as the surfaces it combines (ganged, as spoilers mixed with ailerons or
split rudders are).  Its signature is then that combination of theirs, so different
damage cases fly the same outputs and no data can tell them apart:

* ``spoiler``: half the aileron plus half the rudder, all three on one stick signal;
  "aileron 0.3 + rudder 0.3" and "spoiler 0.6" are the same flight;
* ``lower_rudder``: 0.3 of the rudder, on the rudder's pedal signal (the aileron has its
  own); "rudder 0.3 + lower rudder 0.4" and "rudder 0.42" are the same flight, and the
  lower rudder alone would need Z = 1.4.
"""

import json

import numpy as np

from fdf_fmu.autobank import choose_bank
from fdf_fmu.detector import Detector, load_detector
from fdf_fmu.flight import Scenario
from fdf_fmu.model import model_from_dict, models_dir

#: The flight: ganged commands until MOTION_END, then none until DURATION.
DURATION, MOTION_END, ONSET, H = 12.0, 8.0, 3.0, 0.01

#: extra input: its B column from the F-16's (aileron, rudder) columns, and whether the
#: aileron shares its signal
_EXTRA = {"spoiler": ((0.5, 0.5), True), "lower_rudder": ((0.0, 0.3), False)}


def ganged_detector(extra="spoiler") -> Detector:
    """The variant with the automatic bank and the F-16 detector's diagnosis settings
    (its calibration of the same airframe and sensors)."""
    data = json.loads((models_dir() / "f16_lateral_502fts.json").read_text(encoding="utf-8"))
    B = np.array(data["B"])
    (wa, wr), _ = _EXTRA[extra]
    data["B"] = np.column_stack([B, wa * B[:, 0] + wr * B[:, 1]]).tolist()
    data["inputs"].append({"name": extra, "description": f"{extra} (ganged)", "unit": "deg"})
    data["D"] = "zeros(3,3)"
    data["name"] = f"f16_ganged_{extra}"
    model = model_from_dict(data)
    f16 = load_detector("f16_lateral_502fts")
    return Detector(model, choose_bank(model).bank, f16.settings.for_surfaces(3))


def ganged_manoeuvre(folder, extra="spoiler") -> str:
    """A CSV commanding the rudder and the extra input with one two-tone signal (deg),
    and the aileron with it too or with its own."""
    t = np.arange(0.0, DURATION + H / 2, H)
    on = t < MOTION_END
    pedal = (4 * np.sin(2 * np.pi * 0.4 * t) + 3 * np.sin(2 * np.pi * 1.1 * t + 1)) * on
    stick = pedal if _EXTRA[extra][1] else 3 * np.sin(2 * np.pi * 0.7 * t + 2) * on
    path = folder / f"ganged_{extra}.csv"
    path.write_text(f"time,aileron,rudder,{extra}\n" + "".join(
        f"{tk!r},{a!r},{r!r},{r!r}\n"
        for tk, a, r in zip(t.tolist(), stick.tolist(), pedal.tolist())), encoding="utf-8")
    return str(path)


def ganged_scenario(csv, faults, seed=1) -> Scenario:
    """``faults``: ((surface, Z), ...), at most two, from ONSET."""
    (first, z1), *rest = faults or ((None, 0.0),)
    return Scenario(manoeuvre=csv, duration=DURATION, step_size=H, fault_surface=first,
                    fault_degree=z1, fault_onset=ONSET,
                    extra_faults=tuple((s, z, ONSET) for s, z in rest), noise=1.0,
                    uncertainty=0.0, seed=seed, name=f"ganged{seed}")
