"""The action mapping: normalised [-1, 1]^2 <-> physical (acceleration, steering).

Index 0 is acceleration, index 1 is steering, as in highway-env's
ContinuousAction. Value -1 maps to the low end of the scenario's range and +1
to the high end, linearly: ``physical = low + (a + 1) / 2 * (high - low)``.
Acceleration is in m/s^2, steering is the front-wheel angle in rad (positive
steers towards +y of the world, i.e. to the right of the heading in the
rendered frame, whose y axis points down).
"""
from __future__ import annotations

import math

import numpy as np

ACC, STEER = 0, 1


def to_physical(action, acceleration_range, steering_range) -> np.ndarray:
    """Normalised actions (..., 2) -> physical (..., 2) as [m/s^2, rad]."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    lo = np.array([acceleration_range[0], steering_range[0]])
    hi = np.array([acceleration_range[1], steering_range[1]])
    return lo + (a + 1.0) / 2.0 * (hi - lo)


def to_normalised(physical, acceleration_range, steering_range) -> np.ndarray:
    """Physical (..., 2) as [m/s^2, rad] -> normalised (..., 2), clipped to [-1, 1]."""
    p = np.asarray(physical, dtype=np.float64)
    lo = np.array([acceleration_range[0], steering_range[0]])
    hi = np.array([acceleration_range[1], steering_range[1]])
    return np.clip(2.0 * (p - lo) / (hi - lo) - 1.0, -1.0, 1.0)


def steering_scale_deg(steering_range) -> float:
    """Degrees per unit of normalised steering (for a symmetric range)."""
    return math.degrees((steering_range[1] - steering_range[0]) / 2.0)


def acceleration_scale(acceleration_range) -> float:
    """m/s^2 per unit of normalised acceleration (for a symmetric range)."""
    return (acceleration_range[1] - acceleration_range[0]) / 2.0
