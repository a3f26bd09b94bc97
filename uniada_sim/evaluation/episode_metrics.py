"""Closed-loop metrics beyond the built-in columns, asked for with ``--metric NAME`` (drive, compare).

Each is a function of one finished episode, ``fn(episode, policy_frequency [Hz], units) -> {field: float}``,
computed in the episode's worker beside the built-in columns (failures, distance, online ME / SR). Every
field it returns becomes a column of the rows and a mean with its Student-t interval in the summary and the
report. :data:`KINDS` is the torch-free table the command line reads; adding a metric is one module and one
line here (``docs/extending.md``).

>>> sorted(KINDS)
['hard-braking', 'steer-rate']
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from uniada_sim.lazy import Lazy
from uniada_sim.metrics import OBJECTIVES

#: executed deceleration [m/s²] from which a step counts as hard braking (a comfort bound, ISO 15622's 3.5)
HARD_BRAKING_MS2 = 3.5


class Kind(NamedTuple):
    module: str
    func: str
    fields: tuple[str, ...]   # the row columns it adds (the summary's means)
    description: str
    floor: float | None = 0.0  # the smallest value a field can take (its interval is clipped there); None: none


KINDS: dict[str, Kind] = {
    "steer-rate": Kind("uniada_sim.evaluation.episode_metrics", "steer_rate", ("steer_rate_max_deg_s",),
                       "largest step-to-step change of the executed steering [deg/s]"),
    "hard-braking": Kind("uniada_sim.evaluation.episode_metrics", "hard_braking", ("hard_braking_s",),
                         f"time spent braking harder than {HARD_BRAKING_MS2:g} m/s² [s]"),
}
METRICS = Lazy(KINDS, "func")


def steer_rate(ep, frequency: float, units) -> dict:
    """The largest change of the executed steering from one decision to the next, in deg/s."""
    steer = ep.actions[:, OBJECTIVES["steer"]].astype(np.float64) * units.scale("steer")
    return {"steer_rate_max_deg_s": float(np.abs(np.diff(steer)).max(initial=0.0) * frequency)}


def hard_braking(ep, frequency: float, units) -> dict:
    """Seconds in which the executed acceleration was below -:data:`HARD_BRAKING_MS2` m/s²."""
    acc = ep.actions[:, OBJECTIVES["acc"]].astype(np.float64) * units.scale("acc")
    return {"hard_braking_s": float((acc < -HARD_BRAKING_MS2).sum() / frequency)}


def measure(names, ep, frequency: float, units) -> dict:
    """The fields of every metric in ``names`` for one episode."""
    out = {}
    for name in names:
        out.update(METRICS[name](ep, frequency, units))
    return out


def fields(names) -> list[str]:
    """The row columns the metrics ``names`` add, in order."""
    return [f for name in names for f in KINDS[name].fields]
