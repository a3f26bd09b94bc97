"""Offline attack metrics, as the UniAda paper defines them (Evaluation Metrics).

For objective i with attack direction d_i (+1 / -1) over N frames:

    ME_i = mean_n  d_i * (m_i(x_n + tau) - m_i(x_n))
    SR_i = mean_n  [d_i * (m_i(x_n + tau) - m_i(x_n)) > delta_i]

Both are signed, so an attack that pushes the wrong way scores negative.

Units. Model outputs are normalised actions in [-1, 1]; they are converted
with the scenario's ranges: steering in degrees (normalised x steering range,
45 deg for the shipped scenarios) and acceleration in m/s^2 (normalised x
acceleration range, 5 m/s^2). The paper reports acceleration errors in km/h
(the authors' code multiplies CARLA throttle by 46); the analogous figure here
is the speed change the acceleration error causes in one second:
``km/h-style = delta a [m/s^2] x 1 s x 3.6``.

Threshold ladder. The paper's steering thresholds 3.5, 14, 21, 28 deg are
0.05, 0.2, 0.3, 0.4 of CILRS's +/-70 deg range, and its acceleration thresholds
4.6, 13.8, 23.0, 32.2 km/h are 0.1, 0.3, 0.5, 0.7 of the 46 km/h throttle
scale. The same fractions of this simulator's ranges give, for +/-45 deg and
+/-5 m/s^2: steering 2.25, 9, 13.5, 18 deg; acceleration 0.5, 1.5, 2.5, 3.5 m/s^2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

OBJECTIVES = {"acc": 0, "steer": 1}  # model output column of each objective
STEER_FRACTIONS = (0.05, 0.2, 0.3, 0.4)
ACC_FRACTIONS = (0.1, 0.3, 0.5, 0.7)
KMH_PER_MS2 = 3.6  # speed change over 1 s, in km/h, per m/s^2 of acceleration error


@dataclass(frozen=True)
class Units:
    """Scales from normalised model outputs to reported units."""
    steer_deg: float = 45.0      # degrees per normalised steering unit
    acc_ms2: float = 5.0         # m/s^2 per normalised acceleration unit
    #: explicit SR thresholds in reported units (deg; m/s^2) instead of the fractions of the range,
    #: for victims whose paper ladder is not a fraction of their output scale (MotionTransformer)
    steer_ladder: tuple | None = None
    acc_ladder: tuple | None = None
    note: str = ""               # how to read the figures, for victims whose outputs differ from (acc, steer)

    @classmethod
    def from_ranges(cls, acceleration_range, steering_range) -> "Units":
        return cls(steer_deg=math.degrees((steering_range[1] - steering_range[0]) / 2),
                   acc_ms2=(acceleration_range[1] - acceleration_range[0]) / 2)

    def thresholds(self) -> dict[str, tuple[float, ...]]:
        """SR thresholds in reported units: degrees for steer, m/s^2 for acc."""
        return {"steer": tuple(self.steer_ladder or (round(f * self.steer_deg, 4) for f in STEER_FRACTIONS)),
                "acc": tuple(self.acc_ladder or (round(f * self.acc_ms2, 4) for f in ACC_FRACTIONS))}

    def scale(self, objective: str) -> float:
        return self.steer_deg if objective == "steer" else self.acc_ms2


def signed_errors(clean: np.ndarray, adv: np.ndarray, directions: dict[str, int], units: Units) -> dict[str, np.ndarray]:
    """Per-frame d_i * (m_i(x + tau) - m_i(x)) in reported units (deg, m/s^2)."""
    clean, adv = np.asarray(clean, dtype=np.float64), np.asarray(adv, dtype=np.float64)
    if clean.shape != adv.shape or clean.ndim != 2 or clean.shape[1] != 2:
        raise ValueError(f"predictions must both be (N, 2); got {clean.shape} and {adv.shape}")
    if not (np.isfinite(clean).all() and np.isfinite(adv).all()):
        raise ValueError("model predictions contain NaN or inf")
    out = {}
    for obj, d in directions.items():
        if d not in (1, -1):
            raise ValueError(f"direction for {obj!r} is {d!r}: expected +1 or -1")
        col = OBJECTIVES[obj]
        out[obj] = d * (adv[:, col] - clean[:, col]) * units.scale(obj)
    return out


def attack_metrics(clean, adv, directions: dict[str, int], units: Units = Units()) -> dict:
    """ME and SR per objective (steer in deg, acc in m/s^2 and km/h-style), SR at the threshold ladder."""
    errs = signed_errors(clean, adv, directions, units)
    ladder = units.thresholds()
    out = {}
    for obj, e in errs.items():
        row = {"ME": float(e.mean()), "SR": {f"{t:g}": float((e > t).mean()) for t in ladder[obj]}}
        if obj == "acc":
            row["ME_kmh"] = float(e.mean() * KMH_PER_MS2)
        out[obj] = row
    return out
