"""The flight vocabulary every master shares: scenarios, the truth plant, results."""

from .plant import envelope_excess, flight_data, scenario_setup, simulate_plant, simulate_plants
from .scenario import (SIGNIFICANT_DEFLECTION, Scenario, ScenarioError, paper_scenario,
                       perturbed_model, scenario_inputs, sensor_noise)
from .summary import RECORDED_SIGNALS, FlightResult, FlightSummary

__all__ = ["Scenario", "ScenarioError", "paper_scenario", "scenario_inputs", "perturbed_model",
           "sensor_noise", "SIGNIFICANT_DEFLECTION", "simulate_plant", "simulate_plants",
           "scenario_setup", "flight_data", "envelope_excess", "FlightResult", "FlightSummary",
           "RECORDED_SIGNALS"]
