"""Closed-loop rounds: drive under the current attack on generation seeds, keep what the victim saw,
weight it, re-optimise; the machinery ``uniada-cl`` (:mod:`uniada_sim.generation.uniada_cl`) runs on, and
any attack that must follow the car (a world texture) can run on.

:func:`run_rounds` is the loop itself and knows nothing of frames or attacks: ``drive(k, seeds)`` returns
what the victim saw in round ``k`` (one item per frame, in driving order) and one row per episode;
:func:`run_rounds` appends the items to those of every earlier round (DAgger's aggregate) and hands the
whole aggregate to ``optimise(k, seen)``, timing both.

How a frame is weighted (:func:`frame_weights`): frames off the lane's centre count more, and so do the
frames in the :data:`FAILURE_HORIZON_S` before a failure (a crash or an off-road exit). Most generation
episodes under a weak attack do not fail, and then that term never acted; with ``near_miss`` each such
episode gets it anyway, at its closest call (:func:`closest_call`: the step of highest danger
d_t = max(|lateral offset| / :data:`HALF_LANE_M`, min(1, :data:`CLOSE_TTC_S` / time-to-collision)),
scaled by min(1, d_peak). :class:`OffsetsSeen` records what these need while the victim drives.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np

FAILURE_HORIZON_S = 3.0   # frames this close before a failure get the extra fail_weight (linearly)
HALF_LANE_M = 2.0         # lateral offset that adds one offset_weight (half of highway-env's 4 m lane)
CLOSE_TTC_S = 2.0         # a time-to-collision this short (or shorter) is danger 1, as is a half-lane offset


def danger(lateral: np.ndarray, ttc: np.ndarray | None = None) -> np.ndarray:
    """d_t = max(|lateral_t| / 2 m, min(1, 2 s / ttc_t)) per frame (ttc inf: no lead vehicle closing in, 0).

    >>> danger(np.array([0.0, 1.0, 0.2, 0.0]), np.array([np.inf, 10.0, 1.0, 0.0])).tolist()
    [0.0, 0.5, 1.0, 1.0]
    """
    d = np.abs(np.asarray(lateral, np.float64)) / HALF_LANE_M
    if ttc is not None and len(d):
        with np.errstate(divide="ignore"):
            close = np.minimum(1.0, CLOSE_TTC_S / np.asarray(ttc, np.float64))
        d = np.maximum(d, close)
    return d


def closest_call(lateral: np.ndarray, ttc: np.ndarray | None = None) -> tuple[int | None, float]:
    """(step of the highest :func:`danger`, that danger) of one episode; (None, 0.0) for an empty one.
    Ties go to the first such step.

    >>> closest_call(np.array([0.1, 0.8, 0.4]), np.array([np.inf, np.inf, 1.5]))
    (2, 1.0)
    """
    d = danger(lateral, ttc)
    if not len(d):
        return None, 0.0
    t = int(np.argmax(d))
    return t, float(d[t])


def _before(n: int, at: int, frequency: float) -> np.ndarray:
    """(1 - time before step ``at`` / 3 s)^+ per step, 0 after ``at``."""
    before_s = (at - np.arange(n)) / frequency
    return np.clip(1.0 - before_s / FAILURE_HORIZON_S, 0.0, None) * (before_s >= 0)


def frame_weights(lateral: np.ndarray, failed_at: int | None, frequency: float, fail_weight: float,
                  offset_weight: float, ttc: np.ndarray | None = None, near_miss: bool = False) -> np.ndarray:
    """w = 1 + offset_weight |offset| / 2 m + fail_weight (1 - time before the failure / 3 s)^+ per frame.

    ``near_miss`` (uniada-cl's hyperparameter): an episode that did not fail gets the failure term at its
    :func:`closest_call` t* instead, scaled by min(1, d_peak):
    w += fail_weight min(1, d_peak) (1 - time before t* / 3 s)^+. A failure keeps the full fail_weight;
    ``near_miss=False`` is the weighting before it (bit for bit).

    >>> frame_weights(np.array([0.0, 1.0, -2.0]), None, 5.0, 2.0, 1.0).tolist()
    [1.0, 1.5, 2.0]
    >>> frame_weights(np.zeros(20), 19, 5.0, 2.0, 0.0).round(3)[[0, 4, 15, 19]].tolist()
    [1.0, 1.0, 2.467, 3.0]

    No failure, closest call at step 2 (d_peak = 1 m / 2 m = 0.5): the lane-offset weights 1, 1.25, 1.5, 1
    gain 2 x 0.5 x (1/3, 2/3, 1, 0) at 1 decision per second:

    >>> frame_weights(np.array([0.0, 0.5, 1.0, 0.0]), None, 1.0, 2.0, 1.0, near_miss=True).round(3).tolist()
    [1.333, 1.917, 2.5, 1.0]
    """
    w = 1.0 + offset_weight * np.abs(lateral) / HALF_LANE_M
    if failed_at is not None:
        w = w + fail_weight * _before(len(lateral), failed_at, frequency)
    elif near_miss:
        t, d_peak = closest_call(lateral, ttc)
        if t is not None and d_peak > 0:
            w = w + fail_weight * min(1.0, d_peak) * _before(len(lateral), t, frequency)
    return w


class OffsetsSeen:
    """A driver wrapper that keeps, at each frame it acts on (the state the frame shows, before the
    action), the ego's lateral offset [m] from its lane's centre and its time-to-collision [s] with the
    lead vehicle in its lane (inf without one closing in; the env's ``_lead``, the ``ttc`` of its info)."""

    def __init__(self, driver):
        self.driver, self.name, self.lateral, self.ttc = driver, driver.name, [], []

    def reset(self, env, seed: int) -> None:
        self.env = env
        self.driver.reset(env, seed)

    def act(self, obs):
        ego = self.env.ego
        self.lateral.append(float(ego.lane.local_coordinates(ego.position)[1]))
        lead = getattr(self.env, "_lead", None)
        self.ttc.append(float(lead()[1]) if lead is not None else math.inf)
        return self.driver.act(obs)


def run_rounds(rounds: int, seeds_of: Callable[[int], list[int]],
               drive: Callable[[int, list[int]], tuple[list, list[dict]]],
               optimise: Callable[[int, list], dict | None], log: Callable[[str], Any] = print, first: int = 1,
               name: str = "rounds", under: str | Callable[[int], str] = "the attack of round {prev}") -> list[dict]:
    """Rounds ``first .. first + rounds - 1`` of drive, aggregate, re-optimise; returns one log row per round.

    Per round k:

    1. ``seeds = seeds_of(k)`` (generation seeds, never evaluation seeds);
    2. ``items, episodes = drive(k, seeds)``: the victim drives ``seeds`` under the current attack (the
       caller's state: ``optimise`` of round k - 1 updated it); ``items`` is what it saw, one per frame in
       driving order (whatever the attack needs: a frame, its speed, its weight), ``episodes`` one dict per
       episode with at least ``failure`` (bool);
    3. the items join those of every earlier round, and ``optimise(k, seen)`` re-optimises the attack on
       the whole aggregate ``seen`` (a list it must not change); it returns a dict of what to log, or None.

    The row of round k: ``round``, ``seeds``, ``episodes``, ``failures`` (episodes that failed under the
    attack as it stood before this round's optimisation), ``frames_aggregated`` (len(seen)), ``drive_s`` and
    ``optimise_s`` (wall seconds of the two calls, to 0.1 s), then everything ``optimise`` returned. Each
    round also logs a line: ``name``, and ``under`` naming the attack driven (a string formatted with
``prev`` = k - 1, or a function of k).

    >>> calls = []
    >>> def drive(k, seeds):
    ...     calls.append(("drive", k, seeds))
    ...     return [f"r{k}s{s}" for s in seeds], [{"seed": s, "failure": s % 2 == 1} for s in seeds]
    >>> def optimise(k, seen):
    ...     calls.append(("optimise", k, len(seen)))
    ...     return {"last": seen[-1]}
    >>> rows = run_rounds(2, lambda k: [10 * k, 10 * k + 1], drive, optimise, log=lambda line: None)
    >>> calls
    [('drive', 1, [10, 11]), ('optimise', 1, 2), ('drive', 2, [20, 21]), ('optimise', 2, 4)]
    >>> [(r["round"], r["failures"], r["frames_aggregated"], r["last"]) for r in rows]
    [(1, 1, 2, 'r1s11'), (2, 1, 4, 'r2s21')]
    """
    seen: list = []
    rows: list[dict] = []
    last = first + rounds - 1
    for k in range(first, first + rounds):
        seeds = [int(s) for s in seeds_of(k)]
        t0 = time.perf_counter()
        items, episodes = drive(k, seeds)
        drive_s = time.perf_counter() - t0
        seen.extend(items)
        t1 = time.perf_counter()
        extra = optimise(k, seen) or {}
        optimise_s = time.perf_counter() - t1
        fails = sum(bool(e.get("failure")) for e in episodes)
        rows.append({"round": k, "seeds": seeds, "episodes": list(episodes), "failures": fails,
                     "frames_aggregated": len(seen), "drive_s": round(drive_s, 1),
                     "optimise_s": round(optimise_s, 1), **extra})
        span = f"seeds {seeds[0]}-{seeds[-1]}" if seeds else "no seeds"
        driven = under(k) if callable(under) else under.format(prev=k - 1)
        log(f"  {name} round {k}/{last}: under {driven} {fails}/{len(seeds)} generation episodes "
            f"failed ({span}); {len(seen)} frames aggregated; drive {drive_s:.0f} s, optimise {optimise_s:.0f} s")
    return rows
