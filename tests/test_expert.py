import numpy as np

from uniada_sim.env import CameraDrivingEnv
from uniada_sim.expert import ExpertConfig, ExpertDriver
from uniada_sim.rollout import ExpertPolicy, run_episode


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
