"""highway-env's step without the work nobody reads, and with its repeated geometry computed once.

Every shortcut here returns exactly what highway-env computes (the same floats, in the same order of
effects), so trajectories stay bit-identical (``tests/test_lean_step.py`` drives each base scenario both
ways; ``tests/data/repro-digest.json`` holds the rows):

- :class:`Unread`: the observation highway-env builds at every step (its Kinematics table, through
  pandas: 28% of a step) is skipped; the camera env renders its own frame.
- :func:`install` memoises each lane's ``local_coordinates`` for the positions of the current
  simulation frame (IDM's ``neighbour_vehicles`` asks for the same vehicle on the same lane hundreds of
  times per frame: a pure function of the lane and the position), and puts a vectorised distance test
  in front of the pairwise collision check (pairs farther apart than the check's own spherical bound,
  with a margin, cannot touch: highway-env's check returns "no contact" for them and changes nothing).

The intermediate top views highway-env draws between decisions are switched off by the env itself
(:meth:`uniada_sim.sim.env.CameraDrivingEnv._render_topdown`).
"""
from __future__ import annotations

import numpy as np
from highway_env.road.road import Road

#: a pair is skipped only when its distance exceeds the spherical bound by this much [m]: far more than
#: the last-bit difference between a vectorised norm and ``np.linalg.norm``, far less than any vehicle
MARGIN_M = 1e-6


class Unread:
    """highway-env's observation type with ``observe()`` skipped (it returns None): the camera env reads
    neither highway-env's observation nor anything built from it. The real one is ``.real``."""

    def __init__(self, real):
        self.real = real

    def observe(self):
        return None

    def __getattr__(self, name):
        return getattr(self.real, name)


class _Memo:
    """``lane.local_coordinates`` remembered by the exact position (two float64s) until :meth:`clear`."""

    __slots__ = ("fn", "cache")

    def __init__(self, fn):
        self.fn, self.cache = fn, {}

    def __call__(self, position):
        if type(position) is not np.ndarray or position.dtype != np.float64 or position.shape != (2,):
            return self.fn(position)
        key = position.tobytes()
        out = self.cache.get(key)
        if out is None:
            out = self.cache[key] = self.fn(position)
        return out

    def clear(self):
        self.cache.clear()


class _LeanRoad(Road):
    """Road.step with far vehicle pairs skipped before highway-env's collision check, and the lanes'
    memo cleared after the vehicles move."""

    def step(self, dt: float) -> None:
        vehicles = self.vehicles
        for vehicle in vehicles:
            vehicle.step(dt)
        for memo in self._lane_memos:
            memo.clear()
        near = _near_pairs(vehicles, dt)
        for i, vehicle in enumerate(vehicles):
            for j in near[i]:
                vehicle.handle_collisions(vehicles[j], dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)


def _near_pairs(vehicles, dt: float) -> list[list[int]]:
    """Per vehicle i, the j > i (in order) that highway-env's spherical pre-check might not rule out."""
    n = len(vehicles)
    if n < 2:
        return [[] for _ in range(n)]
    pos = np.array([v.position for v in vehicles], dtype=np.float64)
    half = np.array([v.diagonal for v in vehicles], dtype=np.float64) / 2
    reach = np.array([v.speed for v in vehicles], dtype=np.float64) * dt
    d = np.sqrt(((pos[None, :, :] - pos[:, None, :]) ** 2).sum(-1))
    bound = half[:, None] + half[None, :] + reach[:, None]     # the check's bound for (self=i, other=j)
    maybe = np.triu(d <= bound + MARGIN_M + 1e-12 * np.abs(bound), 1)
    return [np.flatnonzero(row).tolist() for row in maybe]


_CLASSES: dict[type, type] = {}


def install(road) -> None:
    """Make ``road`` (a fresh episode's) step the lean way; idempotent."""
    cls = type(road)
    if not issubclass(cls, _LeanRoad):
        if cls not in _CLASSES:
            # a Road subclass (intersection's RegulatedRoad) keeps its own step, whose super() reaches ours
            _CLASSES[cls] = _LeanRoad if cls is Road else type(f"Lean{cls.__name__}", (cls, _LeanRoad), {})
        road.__class__ = _CLASSES[cls]
    memos = []
    for lane in road.network.lanes_list():
        memo = vars(lane).get("local_coordinates")
        if not isinstance(memo, _Memo):
            memo = lane.local_coordinates = _Memo(lane.local_coordinates)
        memos.append(memo)
    road._lane_memos = memos
