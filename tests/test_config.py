import re

import pytest

from uniada_sim.sim.config import ScenarioError, envs_dir, load_scenario, parse_scenario, scenario_names
from uniada_sim.sim.env import CameraDrivingEnv


def _text(**replace):
    text = (envs_dir() / "highway.toml").read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


def test_shipped_scenarios_load():
    names = scenario_names()
    assert {"highway", "merge", "intersection", "racetrack"} <= set(names)
    for name in names:
        sc = load_scenario(name)
        assert sc["camera"]["height"] >= 16 and sc["episode"]["policy_frequency"] >= 1


@pytest.mark.parametrize("old,new,pattern", [
    ("vehicles_count = 20", "vehicle_count = 20", r"\[traffic\] unknown key 'vehicle_count'.*vehicles_count"),
    ("height = 64 ", "height = 4 ", r"\[camera\] height = 4: expected int in \[16, 1024\]"),
    ("height = 64 ", "height = 64.5 ", r"\[camera\] height = 64.5: expected int"),
    ("offroad_terminal = true", "offroad_terminal = 1", r"\[episode\] offroad_terminal = 1: expected bool"),
    ("acceleration_range = [-5.0, 5.0]", "acceleration_range = [1.0, 5.0]",
     r"acceleration_range = \[1.0, 5.0\]: expected \[low, high\] with low < 0 < high"),
    ('base = "highway-v0"', 'base = "highway-v9"', r"\[scenario\] base = 'highway-v9': expected one of"),
    ("policy_frequency = 5 ", "policy_frequency = 30 ", r"policy_frequency = 30: expected at most simulation_frequency"),
    ("policy_frequency = 5 ", "policy_frequency = 4 ",
     r"simulation_frequency = 15 is not a multiple of policy_frequency = 4"),
    ("[camera]", "[kamera]", r"unknown section \[kamera\]"),
    ("scaling = 2.0 ", "", r"\[camera\] missing key 'scaling'"),
    ("ego_spacing = 2", "initial_lane_id = 3\nego_spacing = 2",
     r"\[traffic\] initial_lane_id = 3: expected a lane in \[0, 2\] \(lanes_count = 3\)"),
    ("ego_spacing = 2", "initial_lane_id = -1\nego_spacing = 2",
     r"\[traffic\] initial_lane_id = -1: expected int in \[0, 7\]"),
])
def test_bad_values_name_file_key_and_expectation(tmp_path, old, new, pattern):
    path = tmp_path / "bad.toml"
    with pytest.raises(ScenarioError, match=re.escape(str(path)) + ".*" + pattern):
        parse_scenario(path, _text(**{old: new}))


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="not valid TOML"):
        parse_scenario(tmp_path / "x.toml", "[scenario\nbase=")
    with pytest.raises(ScenarioError, match="no such scenario file.*known scenarios"):
        load_scenario("nonexistent")


def test_overrides_are_validated_like_the_file():
    sc = load_scenario("highway", {"camera": {"height": 96}})
    assert sc["camera"]["height"] == 96
    with pytest.raises(ScenarioError, match=r"\[camera\] unknown key 'heigth'"):
        load_scenario("highway", {"camera": {"heigth": 96}})


def test_the_ego_starts_in_the_lane_the_scenario_names():
    """``initial_lane_id`` pins the start lane (the right-lane scenario: 2 of 3, counted from the left, y = 8 m);
    without it the seed draws the lane, as before (seeds 1-3 start in lanes 0, 1, 2)."""
    pinned, drawn = CameraDrivingEnv("highway-dashcam-dave-right-lane"), CameraDrivingEnv("highway-dashcam-dave")
    lanes = {}
    for seed in (1, 2, 3):
        pinned.reset(seed=seed)
        drawn.reset(seed=seed)
        lanes[seed] = (pinned.ego.lane_index[2], drawn.ego.lane_index[2])
        assert abs(float(pinned.ego.position[1]) - 8.0) < 1e-9
    pinned.close()
    drawn.close()
    assert [p for p, _ in lanes.values()] == [2, 2, 2]
    assert sorted(d for _, d in lanes.values()) == [0, 1, 2]
    assert "initial_lane_id" not in load_scenario("highway-dashcam-dave")["traffic"]   # absent keeps old keys
