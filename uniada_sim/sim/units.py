"""A scenario's action units: what one normalised unit of the victim's outputs is in degrees and m/s²."""
from __future__ import annotations

from uniada_sim.metrics import Units
from uniada_sim.sim.config import load_scenario


def scenario_units(scenario: str) -> Units:
    """Steering degrees and m/s² per normalised action unit, from the scenario's action ranges."""
    sc = load_scenario(scenario)
    return Units.from_ranges(sc["action"]["acceleration_range"], sc["action"]["steering_range"])
