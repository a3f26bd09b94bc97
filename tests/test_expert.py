import numpy as np

from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.expert import ExpertConfig, ExpertDriver
from uniada_sim.sim.rollout import ExpertPolicy, run_episode


def test_expert_drives_highway_without_incident():
    env = CameraDrivingEnv("highway", overrides={"episode": {"duration": 12}})
    for seed in range(3):
        ep = run_episode(env, ExpertPolicy(), seed=500 + seed)
        assert not ep.crashed.any() and not ep.offroad.any()
        assert ep.steps == 60 and ep.distance > 150  # keeps moving at highway speed
        np.testing.assert_array_equal(ep.actions, ep.labels)


def test_expert_follows_the_racetrack_curves():
    env = CameraDrivingEnv("racetrack", overrides={"episode": {"duration": 16}})
    ep = run_episode(env, ExpertPolicy(), seed=3)
    assert not ep.offroad.any() and not ep.crashed.any()
    assert np.ptp(np.unwrap(ep.poses[:, 2])) > 1.0  # it really went round a curve


def test_softer_steering_gains_still_follow_the_curves_more_smoothly():
    import pytest

    env = CameraDrivingEnv("racetrack", overrides={"episode": {"duration": 16}})
    stiff = run_episode(env, ExpertPolicy(ExpertConfig(lane_changes=False)), seed=3)
    soft = run_episode(env, ExpertPolicy(ExpertConfig(lane_changes=False, heading_time=0.5, lateral_time=1.5,
                                                      pursuit_time=0.5)), seed=3)
    assert not soft.offroad.any() and not soft.crashed.any()
    assert np.ptp(np.unwrap(soft.poses[:, 2])) > 1.0
    chatter = lambda ep: np.abs(np.diff(ep.actions[:, 1])).mean()  # noqa: E731
    assert chatter(soft) < 0.8 * chatter(stiff)  # the gains reach highway-env's steering controller
    with pytest.raises(ValueError, match=r"ExpertConfig.heading_time = 0: expected a time > 0 \[s\]"):
        ExpertConfig(heading_time=0)


def test_noisy_expert_labels_frames_with_the_clean_action():
    env = CameraDrivingEnv("highway", overrides={"episode": {"duration": 4}})
    env.reset(seed=1)
    noisy = ExpertDriver(env, ExpertConfig(noise_std=0.3), seed=0)
    noisy.reset()
    clean_twin = ExpertDriver(env, ExpertConfig(), seed=0)
    clean_twin.reset()
    differ = 0
    for _ in range(10):
        label, executed = noisy.act()
        reference = clean_twin.clean_action()  # same state -> same clean action
        np.testing.assert_allclose(label, reference, atol=1e-6)
        differ += not np.allclose(label, executed)
        env.step(executed)
    assert differ >= 8


def test_expert_never_brakes_into_reverse():
    env = CameraDrivingEnv("intersection", overrides={"episode": {"duration": 10}})
    ep = run_episode(env, ExpertPolicy(), seed=1002)
    assert (ep.speeds >= -1e-3).all()


def _racetrack_expert(seed, **cfg):
    env = CameraDrivingEnv("racetrack", overrides={"episode": {"duration": 6}})
    env.reset(seed=seed)
    expert = ExpertDriver(env, ExpertConfig(lane_changes=False, **cfg), seed=0)
    expert.reset()
    return env.unwrapped, expert


def test_road_lookahead_follows_the_next_segments():
    env, expert = _racetrack_expert(0, curve_decel=1.5, leader_range=60.0)
    network, ego = env.road.network, env.ego
    lane = network.get_lane(expert.brain.target_lane_index)
    left = lane.length - lane.local_coordinates(ego.position)[0]
    nxt = network.get_lane(network.next_lane(expert.brain.target_lane_index, position=lane.position(lane.length, 0)))
    ahead = expert._headings_ahead(np.array([0.0, left + 7.0]))
    np.testing.assert_allclose(ahead, [lane.heading_at(lane.local_coordinates(ego.position)[0]), nxt.heading_at(7.0)])
    # A vehicle 10 m into the next segment: highway-env's IDM leader search (current segment, 5 m
    # margin) misses it; the along-road search finds it at the along-road distance.
    other = next(v for v in env.road.vehicles if v is not ego)
    other.position, other.heading = nxt.position(10.0, 0.0), nxt.heading_at(10.0)
    assert left + 10.0 < 60.0, left
    assert env.road.neighbour_vehicles(ego, ego.lane_index)[0] is not other
    found, d = expert._leader()
    assert found is other and abs(d - (left + 10.0)) < 0.5
    expert.config.leader_range = left - 1.0  # out of range
    assert expert._leader() == (None, float("inf"))


def test_planned_curve_and_leader_braking_is_gentler():
    import pytest

    env = CameraDrivingEnv("racetrack", overrides={"episode": {"duration": 16}})
    soft = dict(lane_changes=False, heading_time=0.5, lateral_time=1.5, pursuit_time=0.5)
    hard = lambda ep: int((ep.actions_physical[:, 0] < -3.0).sum())  # noqa: E731  [m/s^2]
    react = [run_episode(env, ExpertPolicy(ExpertConfig(**soft)), seed=s) for s in (50000, 50001)]
    plan = [run_episode(env, ExpertPolicy(ExpertConfig(**soft, curve_decel=1.5, leader_range=60.0)), seed=s)
            for s in (50000, 50001)]
    assert sum(map(hard, react)) >= 4 and sum(map(hard, plan)) <= sum(map(hard, react)) // 4
    for ep, ref in zip(plan, react):
        assert not ep.crashed.any() and not ep.offroad.any()
        assert ep.distance > 0.9 * ref.distance
    with pytest.raises(ValueError, match=r"ExpertConfig.curve_decel = -1: expected a deceleration >= 0 \[m/s\^2\]"):
        ExpertConfig(curve_decel=-1)
    with pytest.raises(ValueError, match=r"ExpertConfig.leader_range = -5: expected a distance >= 0 \[m\]"):
        ExpertConfig(leader_range=-5)
