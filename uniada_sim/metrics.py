"""Offline attack metrics, as the UniAda paper defines them (Evaluation Metrics).

For objective i with attack direction d_i (+1 / -1) over N frames:

    ME_i = mean_n  d_i * (m_i(x_n + tau) - m_i(x_n))
    SR_i = mean_n  [d_i * (m_i(x_n + tau) - m_i(x_n)) > delta_i]

Both are signed, so an attack that pushes the wrong way scores negative.

Units. Model outputs are normalised actions in [-1, 1]; each victim's :class:`Units` converts
them into the unit the output really is, and every table, CSV column and axis names that unit:

* the simulator's agents: steering in degrees (normalised x steering range, 45 deg for the
  shipped scenarios), acceleration in m/s^2 (normalised x acceleration range, 5 m/s^2);
* CoIL victims: steer x 70 = degrees and (throttle - brake) x 46 = km/h, the UniAda authors'
  reporting scale (their ME_A is delta throttle x 46); no physical acceleration exists there;
* MotionTransformer: angle x 70 and a predicted *speed* in km/h (see ``motion_transformer.py``).

Threshold ladder. The paper's steering thresholds 3.5, 14, 21, 28 deg are 0.05, 0.2, 0.3, 0.4 of
CILRS's +/-70 deg range, and its acceleration thresholds 4.6, 13.8, 23.0, 32.2 km/h are 0.1, 0.3,
0.5, 0.7 of the 46 km/h throttle scale: CoIL victims get exactly the paper's ladder. The same
fractions of this simulator's ranges give, for +/-45 deg and +/-5 m/s^2: steering 2.25, 9, 13.5,
18 deg; acceleration 0.5, 1.5, 2.5, 3.5 m/s^2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: model output column of each objective. Every victim gives (acc, steer); CoIL victims in the authors'
#: three-objective mode (``cilrs:...?objectives=3``) also give throttle and brake, each in [0, 1].
OBJECTIVES = {"acc": 0, "steer": 1, "throttle": 2, "brake": 3}
STEER_FRACTIONS = (0.05, 0.2, 0.3, 0.4)
ACC_FRACTIONS = (0.1, 0.3, 0.5, 0.7)


@dataclass(frozen=True)
class Units:
    """Scales from normalised model outputs to reported units."""
    steer_deg: float = 45.0      # degrees per normalised steering unit
    acc_scale: float = 5.0       # reported units (``acc_unit``) per normalised acceleration-objective unit
    acc_unit: str = "m/s²"       # "m/s²" (simulator agents) or "km/h" (CoIL, MotionTransformer)
    #: explicit SR thresholds in reported units (deg; acc_unit) instead of the fractions of the range,
    #: for victims whose paper ladder is not a fraction of their output scale (MotionTransformer)
    steer_ladder: tuple | None = None
    acc_ladder: tuple | None = None
    note: str = ""               # how to read the figures, for victims whose outputs differ from (acc, steer)

    @classmethod
    def from_ranges(cls, acceleration_range, steering_range) -> "Units":
        return cls(steer_deg=math.degrees((steering_range[1] - steering_range[0]) / 2),
                   acc_scale=(acceleration_range[1] - acceleration_range[0]) / 2)

    @property
    def acc_slug(self) -> str:
        """The acceleration unit in column names: ms2 or kmh."""
        return {"m/s²": "ms2", "km/h": "kmh"}.get(self.acc_unit, self.acc_unit.replace("/", "").replace("²", "2").replace(" ", "_"))

    def unit(self, objective: str) -> str:
        return "deg" if objective == "steer" else self.acc_unit

    def slug(self, objective: str) -> str:
        return "deg" if objective == "steer" else self.acc_slug

    def thresholds(self) -> dict[str, tuple[float, ...]]:
        """SR thresholds in reported units: degrees for steer, ``acc_unit`` for acc / throttle / brake."""
        acc = tuple(self.acc_ladder or (_short(f * self.acc_scale) for f in ACC_FRACTIONS))
        return {"steer": tuple(self.steer_ladder or (_short(f * self.steer_deg) for f in STEER_FRACTIONS)),
                "acc": acc, "throttle": acc, "brake": acc}

    def scale(self, objective: str) -> float:
        return self.steer_deg if objective == "steer" else self.acc_scale


def _short(x: float) -> float:
    """A threshold as the paper writes them: at most three significant digits (0.4297 -> 0.43, 13.5 stays)."""
    return float(f"{x:.3g}")


def signed_errors(clean: np.ndarray, adv: np.ndarray, directions: dict[str, int], units: Units) -> dict[str, np.ndarray]:
    """Per-frame d_i * (m_i(x + tau) - m_i(x)) in reported units (deg, ``units.acc_unit``)."""
    clean, adv = np.asarray(clean, dtype=np.float64), np.asarray(adv, dtype=np.float64)
    if clean.shape != adv.shape or clean.ndim != 2 or clean.shape[1] < 2:
        raise ValueError(f"predictions must both be (N, 2) or (N, 4); got {clean.shape} and {adv.shape}")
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
    """ME and SR per objective (steer in deg, acc / throttle / brake in ``units.acc_unit``), SR at the
    threshold ladder."""
    errs = signed_errors(clean, adv, directions, units)
    ladder = units.thresholds()
    return {obj: {"ME": float(e.mean()), "SR": {f"{t:g}": float((e > t).mean()) for t in ladder[obj]}}
            for obj, e in errs.items()}


def online_errors(labels: np.ndarray, actions: np.ndarray, directions: dict[str, int], units: Units,
                  outputs=("steer", "acc")) -> dict[str, np.ndarray]:
    """Per step of a closed-loop episode: d_i * (executed - clean action) in reported units, for the outputs
    the victim has (a single-objective victim: only its one), in the actions' own precision."""
    return {o: directions[o] * (actions[:, OBJECTIVES[o]] - labels[:, OBJECTIVES[o]]) * units.scale(o)
            for o in ("steer", "acc") if o in outputs}


def online_metrics(errs: dict[str, np.ndarray], units: Units) -> dict:
    """An episode row's online ME (``online_me_steer_deg``, ``online_me_acc_ms2``; None for an output the
    victim lacks) and SR at the threshold ladder (``online_sr_<output>@<threshold>``) from :func:`online_errors`."""
    ladder = units.thresholds()
    return {"online_me_steer_deg": float(errs["steer"].mean()) if "steer" in errs else None,
            "online_me_acc_ms2": float(errs["acc"].mean()) if "acc" in errs else None,
            **{f"online_sr_{o}@{t:g}": float((errs[o] > t).mean()) for o in errs for t in ladder[o]}}
