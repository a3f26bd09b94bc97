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
