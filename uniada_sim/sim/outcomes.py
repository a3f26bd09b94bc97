"""What became of an episode besides a crash or an off-road exit: a **stall**, the car standing still.

A policy that stops in its lane and never drives on crashes nowhere and still fails its task (a
behaviour-cloned policy that brakes for a curve and then sits there, "inertia"). The rule has one home,
here: training's validation (:func:`uniada_sim.policies.train_data.validate`) and the closed-loop rows
(:func:`uniada_sim.evaluation.closed_loop.episode_row`) both read it.

A car has stalled when its speed stays below :data:`STALL_SPEED_MS` for :data:`STALL_SECONDS` or more,
i.e. for ``STALL_SECONDS * policy_frequency`` consecutive decisions (25 at the shipped scenarios' 5 Hz).
Speeds are the ones the driver saw at each decision (``Episode.speeds``, m/s); a car rolling backwards is
below the threshold too.

>>> import numpy as np
>>> longest_stop_s(np.r_[np.full(10, 8.0), np.zeros(25)], 5)
5.0
>>> stalled(np.r_[np.full(10, 8.0), np.zeros(24)], 5)
False
"""
from __future__ import annotations

import math

import numpy as np

STALL_SPEED_MS = 0.5   # [m/s] below this the car stands still
STALL_SECONDS = 5.0    # [s] standing still this long (or longer) is a stall


def stall_decisions(policy_frequency: float, seconds: float = STALL_SECONDS) -> int:
    """The consecutive decisions at ``policy_frequency`` [Hz] that make ``seconds`` (25 for 5 s at 5 Hz)."""
    return max(1, math.ceil(seconds * policy_frequency - 1e-9))


def _longest_run(slow: np.ndarray) -> int:
    if not slow.any():
        return 0
    edges = np.diff(np.r_[0, slow.astype(np.int8), 0])
    return int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())


def longest_stop_s(speeds, policy_frequency: float) -> float:
    """The longest standstill in ``speeds`` [m/s, one per decision]: consecutive decisions below
    :data:`STALL_SPEED_MS`, in seconds at ``policy_frequency`` [Hz]; 0.0 when the car never stood still."""
    return _longest_run(np.asarray(speeds, dtype=np.float64) < STALL_SPEED_MS) / policy_frequency


def stalled(speeds, policy_frequency: float, seconds: float = STALL_SECONDS) -> bool:
    """True if ``speeds`` [m/s, one per decision at ``policy_frequency`` Hz] stays below
    :data:`STALL_SPEED_MS` for ``seconds`` or more (counted in whole decisions: 25 at 5 Hz)."""
    return _longest_run(np.asarray(speeds, dtype=np.float64) < STALL_SPEED_MS) >= stall_decisions(policy_frequency,
                                                                                                   seconds)


def stall_outcome(speeds, failed, policy_frequency: float) -> dict:
    """An episode's row fields: ``stalled`` (a standstill of :data:`STALL_SECONDS` or more) and
    ``longest_stop_s``, both over the decisions up to the first crash or off-road exit (``failed``: (T,) bool,
    after each decision's action; the whole episode without one): a car that stands after it failed has
    failed, not stalled. A stall is no failure; the two are counted apart."""
    failed = np.asarray(failed, dtype=bool)
    before = np.asarray(speeds)[:int(np.argmax(failed)) + 1] if failed.any() else np.asarray(speeds)
    return {"stalled": stalled(before, policy_frequency), "longest_stop_s": longest_stop_s(before, policy_frequency)}


def failed_or_stalled(row: dict) -> bool:
    """The bench's outcome of a closed-loop row: a crash, an off-road exit or a stall (rows written before the
    stall field existed count their failure only)."""
    return bool(row["failure"] or row.get("stalled"))
