"""The lean step (``uniada_sim/sim/lean.py``) drives exactly what highway-env's full step drives.

Each base scenario is driven twice on the same seeds and actions: once with highway-env's own work
(its Kinematics observation every step, its intermediate top-view renders, its Road.step and lane
geometry untouched) and once the lean way. Every vehicle's position, heading, speed and crash flag,
the camera frame and the env's info must be equal at every step, bit for bit.
"""
from __future__ import annotations

import numpy as np
import pytest

from uniada_sim.sim import lean
from uniada_sim.sim.env import CameraDrivingEnv

SCENARIOS = ("highway", "highway-dashcam", "merge", "intersection", "racetrack")


def _drive(scenario: str, seed: int, steps: int) -> list[dict]:
    env = CameraDrivingEnv(scenario)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    trace = []
    for _ in range(steps):
        # hard throttle and weaving: lane changes, close calls and crashes exercise the collision check
        obs, _, term, trunc, info = env.step([rng.uniform(0.2, 1.0), rng.uniform(-0.6, 0.6)])
        trace.append({
            "vehicles": [(v.position.tobytes(), float(v.heading), float(v.speed), bool(v.crashed))
                         for v in env.road.vehicles],
            "image": obs["image"].tobytes(),
            "info": {k: (v.tobytes() if isinstance(v, np.ndarray) else v) for k, v in info.items()
                     if k != "surfaces"},
        })
        if term or trunc:
            break
    env.close()
    return trace


def _full_step(monkeypatch):
    """highway-env's own step: its observation computed, its intermediate renders drawn, no lean road."""
    monkeypatch.setattr(lean, "install", lambda road: None)
    monkeypatch.setattr(lean.Unread, "observe", lambda self: self.real.observe())

    def render_armed(self):
        from uniada_sim.sim.camera import check_frame
        return check_frame(self.base.render())   # leaves enable_auto_render on, as highway-env does

    monkeypatch.setattr(CameraDrivingEnv, "_render_topdown", render_armed)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_lean_step_drives_the_same_trajectory_as_highway_envs_full_step(scenario, monkeypatch):
    seeds, steps = (3, 4), 40
    with monkeypatch.context() as m:
        _full_step(m)
        full = [_drive(scenario, s, steps) for s in seeds]
    lean_ = [_drive(scenario, s, steps) for s in seeds]
    for a, b in zip(full, lean_):
        assert len(a) == len(b) and len(a) > 0
        for k, (x, y) in enumerate(zip(a, b)):
            assert x == y, f"{scenario}: step {k} differs"


def test_the_weaving_drives_crash_so_the_collision_check_is_exercised():
    """At least one of the drives above ends in a crash: the skipped far pairs were checked against real
    contacts, not only against an empty road."""
    crashed = [_drive(s, seed, 40)[-1]["info"]["crashed"] for s in ("highway", "intersection") for seed in (3, 4)]
    assert any(crashed), crashed


def test_the_observation_highway_env_skips_is_one_call_away():
    env = CameraDrivingEnv("highway")
    env.reset(seed=0)
    _, _, _, _, info = env.step([0.0, 0.0])
    kin = env.kinematics()
    assert kin.ndim == 2 and kin.shape[1] == 5 and kin[0, 0] == 1.0   # rows of presence, x, y, vx, vy; the ego first
    assert env.base.observation_type.observe() is None       # what a step computes in its place


def test_the_collision_prefilter_keeps_near_pairs_and_their_order():
    class V:
        def __init__(self, x, y, speed=0.0):
            self.position, self.diagonal, self.speed = np.array([x, y], float), 5.0, speed

    # 0-1 touch (5 m apart, bound 5 m), 0-2 far, 1-3 in reach only by 1's speed (bound 5 + 20 * 0.1)
    vs = [V(0, 0), V(5, 0), V(100, 0), V(12, 0)]
    vs[1].speed = 20.0
    assert lean._near_pairs(vs, 0.1) == [[1], [3], [], []]
    assert lean._near_pairs(vs[:1], 0.1) == [[]]
