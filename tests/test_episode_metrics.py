"""The --metric closed-loop metrics (evaluation/episode_metrics.py): values on a known episode, their summary."""
from types import SimpleNamespace

import numpy as np
import pytest

from uniada_sim.evaluation.summary import summarise
from uniada_sim.evaluation.episode_metrics import HARD_BRAKING_MS2, KINDS, measure
from uniada_sim.evaluation.report import metrics_table
from uniada_sim.metrics import Units


def test_steer_rate_and_hard_braking_on_a_known_episode():
    units = Units.from_ranges((-5.0, 5.0), (-np.pi / 4, np.pi / 4))         # 5 m/s², 45°
    acc = np.array([0.0, -0.8, -0.8, -0.6, 0.2])                            # -4, -4 m/s² brake hard; -3 does not
    steer = np.array([0.0, 0.1, -0.1, -0.1, 0.0])                           # 0.2 x 45° = 9° in one step
    ep = SimpleNamespace(actions=np.stack([acc, steer], 1).astype(np.float32))
    got = measure(["steer-rate", "hard-braking"], ep, 5.0, units)
    assert got["steer_rate_max_deg_s"] == pytest.approx(9.0 * 5, rel=1e-5)  # 9° in 0.2 s
    assert got["hard_braking_s"] == pytest.approx(2 / 5) and HARD_BRAKING_MS2 == 3.5
    assert set(got) == {f for name in ("steer-rate", "hard-braking") for f in KINDS[name].fields}


def test_a_metric_is_summarised_with_an_interval_clipped_at_its_floor_and_reported():
    base = {"steps": 10, "distance_m": 100.0, "lane_departures": 0, "goal_reached": False, "crashed": False,
            "offroad": False, "failure": False, "time_to_failure_s": None}
    rows = [{**base, "condition": "clean", "seed": s, "hard_braking_s": v} for s, v in enumerate([0.0, 0.0, 3.0])]
    mean, lo, hi = summarise(rows)["clean"]["hard_braking_s"]
    assert mean == pytest.approx(1.0) and lo == 0.0 and hi > 3.0            # a duration: never below 0
    table = metrics_table(summarise(rows))
    assert "| clean | 1.00 [0.00," in table and "hard-braking: time spent braking harder than 3.5 m/s²" in table
    assert metrics_table(summarise([{k: v for k, v in r.items() if k != "hard_braking_s"} for r in rows])) == ""


def test_e2e_ld_takes_the_largest_offset_from_the_start_lane_in_the_surface_window():
    """The window runs from first sight to 2 s after the far end; a lane change counts from the start lane."""
    from uniada_sim.evaluation.lane_deviation import LANE_LINE_M, e2e_ld, extent_m
    from uniada_sim.sim.rollout import _from_start_lane

    # 1 m per frame along x, 5 frames per second; the patch lies 10..20 m ahead, first in view at frame 4
    n, f = 40, 5
    lateral = np.zeros(n)
    lateral[6] = 0.7                    # inside the window
    lateral[33] = 3.0                   # frame 33 > 20 + 2 s x 5 = frame 30: outside
    px = np.zeros(n, np.int64)
    px[4:20] = 50
    ep = SimpleNamespace(steps=n, poses=np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)]),
                         lateral_m=lateral, extra={"surface_px": px})
    patch = {"kind": "road-patch", "ahead": 10.0, "length": 10.0, "width": 3.5, "count": 1, "repeat_every": 100.0}
    assert extent_m(patch) == 10.0 and extent_m({**patch, "count": 3, "repeat_every": 30.0}) == 70.0
    got = e2e_ld(ep, patch, f)
    assert got == {"e2e_ld_m": 0.7, "lane_line_reached": False, "lane_line_s": None}
    lateral[9] = -1.2                   # 5 frames after first sight, past the lane line (1.0 m) to the left
    assert LANE_LINE_M == 1.0
    assert e2e_ld(ep, patch, f) == {"e2e_ld_m": 1.2, "lane_line_reached": True, "lane_line_s": 1.0}
    ep.extra = {"surface_px": np.zeros(n, np.int64)}  # never in view: no window, nothing measured
    assert e2e_ld(ep, patch, f) == {"e2e_ld_m": None, "lane_line_reached": None, "lane_line_s": None}
    # a lane change to the right: 1.5 m right of the new lane's centre is 5.5 m from the start lane's
    got = _from_start_lane([(1, 0.2, 4.0), (1, 1.9, 4.0), (2, -1.9, 4.0), (2, 1.5, 4.0)])
    assert np.allclose(got, [0.2, 1.9, 2.1, 5.5])
