"""Which item of the calibration budget dominates, per surface (issue 11: "it reports
which one dominates for each surface").

The diagnosis is calibrated to ride out a stated budget on the aircraft it is for (the
model's declared latency flown): the sensor noise, the model uncertainty, an actuator
model error (±20 % in τ or ω, per actuator), one sample of undeclared latency, biases
at their declared bound and turbulence up to 2°/s rms.  :func:`budget_breakdown`
flies the calibration's fault-free flights once per item, the noise with that item alone
(the model uncertainty with the noise), and reads every evaluated diagnosis window: the
largest admissible single-surface evidence ``Λ_i / (1 + κ² E)``, what the decision
compares with ``diagnosis_threshold``.  The item with the largest evidence on a surface
is the one that dominates it.  Turbulence is ridden out only when the detector declares
it (``turbulence_rms``); an undeclared one shows as far above the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .calibration import (CALIBRATION_SEEDS, DIAGNOSIS_AMPLITUDES, admissible_window_fits,
                          calibration_manoeuvres, thresholds_out_of_reach)
from .detector import Detector
from .errors import ScenarioError
from .flight import Scenario, flight_data
from .flight.scenario import turbulence_states
from .runtime.diagnosis import model_error_scale

__all__ = ["BUDGET_ITEMS", "BudgetBreakdown", "budget_breakdown"]

#: The budget items, in report order.
BUDGET_ITEMS = ("noise", "model uncertainty", "actuator model error", "latency error",
                "sensor bias", "turbulence")

#: Turbulence of the budget (rad/s rms on the derivatives of alpha and beta): 2°/s.
BUDGET_TURBULENCE = float(np.radians(2.0))

#: Relative difference of evidence below which two items tie (the earlier one is named).
TIE = 1e-3

#: Actuator model error of the budget: each truth actuator's time scale × one of these
#: (±20 %), drawn per actuator and flight (seeded), so errors of both signs meet.
BUDGET_ACTUATOR_SCALES = (1.2, 0.8)


@dataclass(frozen=True, eq=False)
class BudgetBreakdown:
    """What each budget item does to each surface's diagnosis windows.

    Attributes
    ----------
    surfaces : tuple of str
        The monitored surfaces (bank order).
    items : tuple of str
        The items flown (from :data:`BUDGET_ITEMS`).
    evidence : ndarray, (items, q)
        Largest admissible single-surface evidence over every evaluated window of the
        item's flights (0: none admissible).
    threshold : float
        The detector's ``diagnosis_threshold``: an evidence above it would be a fault.
    not_applicable : dict
        Item -> why it was not flown (e.g. no actuators to be wrong).
    flights : dict
        What was flown: manoeuvres, amplitudes, seeds, duration, uncertainty.
    """

    surfaces: tuple
    items: tuple
    evidence: np.ndarray
    threshold: float
    not_applicable: dict = field(default_factory=dict)
    flights: dict = field(default_factory=dict)

    @property
    def dominant(self) -> tuple:
        """Per surface, the item with the largest evidence; of items within
        :data:`TIE` of it, the first in :data:`BUDGET_ITEMS` order (a bias, a nuisance,
        ties with the noise)."""
        return tuple(self._first_largest(self.evidence[:, j], range(len(self.items)))
                     for j in range(len(self.surfaces)))

    @property
    def dominant_within_budget(self) -> tuple:
        """Per surface, :attr:`dominant` among the items that stay at or below the
        threshold on every surface (those the detector rides out); None if none does."""
        inside = [i for i in range(len(self.items)) if self.evidence[i].max() <= self.threshold]
        return tuple(self._first_largest(self.evidence[:, j], inside) if inside else None
                     for j in range(len(self.surfaces)))

    def _first_largest(self, ev, rows):
        rows = list(rows)
        top = max(ev[i] for i in rows)
        return next(self.items[i] for i in rows if ev[i] >= top * (1.0 - TIE))

    def to_dict(self) -> dict:
        return {"surfaces": list(self.surfaces), "items": list(self.items),
                "evidence": self.evidence.tolist(),
                "dominant": list(self.dominant),
                "dominant_within_budget": list(self.dominant_within_budget),
                "threshold": self.threshold,
                "not_applicable": dict(self.not_applicable), "flights": dict(self.flights)}


def _item_changes(item, det, sc: Scenario, uncertainty: float):
    """The scenario fields of a budget item's flight."""
    model = det.model
    if item == "model uncertainty":
        return {"uncertainty": uncertainty}
    if item == "actuator model error":
        pick = np.random.default_rng([sc.seed, 11]).choice(BUDGET_ACTUATOR_SCALES,
                                                            model.n_inputs)
        return {"actuator_scale": tuple(float(c) for c in pick)}
    if item == "latency error":  # one sample more than declared
        return {"measurement_delay": tuple(d + sc.step_size for d in model.measurement_delays)}
    if item == "sensor bias":
        signs = np.random.default_rng([sc.seed, 7]).choice([-1.0, 1.0], model.n_outputs)
        return {"sensor_bias": tuple(float(b) for b in signs * np.asarray(model.sensor_bias_bound))}
    if item == "turbulence":
        return {"turbulence_rms": BUDGET_TURBULENCE}
    return {}


def _not_applicable(det: Detector) -> dict:
    out = {}
    if det.model.inputs_are != "commands":
        out["actuator model error"] = "the inputs are surface positions: no actuator to be wrong"
    if not turbulence_states(det.model):
        out["turbulence"] = "the model has no state named alpha or beta"
    return out


def _worst(det, flights, h):
    """Largest admissible evidence per surface over the flights' evaluated windows."""
    t, U, _, Y, _ = flight_data(flights, thresholds_out_of_reach(det))
    evidence = np.zeros(len(det.bank.surfaces))
    for lam, E, admissible in admissible_window_fits(det, h, t, U, Y):
        ev = lam / model_error_scale(det.settings, E)[..., None]
        evidence = np.maximum(evidence, np.max(np.where(admissible & np.isfinite(ev), ev, 0.0),
                                               axis=(0, 1)))
    return evidence


def budget_breakdown(detector: Detector, *, h=0.01, uncertainty=0.005, seeds=CALIBRATION_SEEDS,
                     manoeuvres=None, amplitudes=DIAGNOSIS_AMPLITUDES,
                     duration=20.0, items=BUDGET_ITEMS) -> BudgetBreakdown:
    """Fly the calibration's fault-free flights once per budget item and report what each
    item does to each surface's diagnosis windows.

    Parameters
    ----------
    detector : Detector
        Calibrated (its ``model_error_level``, ``degree_floor`` and threshold are read).
    h : float
        Step (s).
    uncertainty : float
        Level of the model-uncertainty item.
    seeds, manoeuvres, amplitudes, duration
        The flights, as :func:`~fdf_fmu.calibration.calibrate_diagnosis` flies them
        (manoeuvres default to :func:`~fdf_fmu.calibration.calibration_manoeuvres`).
    items : sequence of str
        The items to fly (default all of :data:`BUDGET_ITEMS`; those that do not apply
        to the model are left out and named in ``not_applicable``).

    Returns
    -------
    BudgetBreakdown
    """
    seeds = list(seeds)
    usable = calibration_manoeuvres(detector.model, manoeuvres)
    unknown = [i for i in items if i not in BUDGET_ITEMS]
    if unknown:
        raise ScenarioError(f"unknown budget item {unknown[0]!r}; the items are "
                            f"{', '.join(BUDGET_ITEMS)}")
    skip = {i: why for i, why in _not_applicable(detector).items() if i in items}
    items = tuple(i for i in BUDGET_ITEMS if i in items and i not in skip)
    ev = []
    for item in items:
        base = [Scenario(manoeuvre=mv, amplitude=a, duration=duration, step_size=h, seed=s,
                         name=f"budget-{item}-{mv}",
                         measurement_delay=detector.model.measurement_delays)
                for mv in usable for a in amplitudes for s in seeds]
        flights = [replace(sc, **_item_changes(item, detector, sc, uncertainty)) for sc in base]
        ev.append(_worst(detector, flights, h))
    return BudgetBreakdown(
        tuple(detector.bank.surfaces), items, np.array(ev),
        float(detector.settings.diagnosis_threshold), skip,
        {"manoeuvres": usable, "amplitudes": list(amplitudes), "seeds": seeds,
         "duration": duration, "step_size": h, "uncertainty": uncertainty,
         "turbulence_rms": BUDGET_TURBULENCE,
         "actuator_scales": list(BUDGET_ACTUATOR_SCALES)})
