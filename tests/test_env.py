import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import uniada_sim
from uniada_sim.sim.actions import acceleration_scale, steering_scale_deg, to_normalised, to_physical
from uniada_sim.sim.camera import BlackFrameError
from uniada_sim.sim.env import CameraDrivingEnv

from .conftest import SHORT

IDS = [eid for eid in gym.registry if eid.startswith("uniada_sim/")]


def test_registry_holds_every_scenario_and_is_idempotent(tmp_path, monkeypatch):
    from gymnasium.envs.registration import registry

    assert {uniada_sim.env_id(s) for s in ("highway", "merge", "intersection", "racetrack")} <= set(IDS)
    before = set(registry)
    assert sorted(uniada_sim.register_envs()) == sorted(IDS) and set(registry) == before  # again: nothing new
    from uniada_sim.sim.config import envs_dir

    toml = (Path(envs_dir()) / "highway.toml").read_text()
    (tmp_path / "short-highway.toml").write_text(toml.replace("duration = 40 ", "duration = 3 "))
    monkeypatch.setenv("UNIADA_SIM_ENVS", str(tmp_path))        # another folder of scenario files
    (new,) = uniada_sim.register_envs()
    assert new == "uniada_sim/short-highway-v0" and registry[new].max_episode_steps == 15
    registry.pop(new)


@pytest.mark.parametrize("eid", IDS)
def test_check_env(eid):
    env = gym.make(eid).unwrapped
    check_env(env, skip_render_check=True)
    env.close()


def test_observation_and_info(short_env):
    obs, info = short_env.reset(seed=3)
    assert obs["image"].shape == (64, 128, 3) and obs["image"].dtype == np.uint8
    assert obs["speed"].dtype == np.float32 and obs["speed"][0] == pytest.approx(info["speed"], abs=1e-4)
    obs, _, term, trunc, info = short_env.step(np.array([0.2, 0.0]))
    for key in ("crashed", "offroad", "lane_departure", "speed", "position", "heading", "distance", "ttc",
                "lead_gap", "action_physical"):
        assert key in info
    assert info["distance"] > 0
    np.testing.assert_allclose(info["action_physical"], [1.0, 0.0])
    assert info["ttc"] > 0


def test_same_seed_same_frames_and_trajectory(short_env):
    def run(seed):
        obs, _ = short_env.reset(seed=seed)
        frames, poses = [obs["image"]], []
        rng = np.random.default_rng(0)
        for _ in range(6):
            obs, _, term, trunc, info = short_env.step(rng.uniform(-0.3, 0.3, 2))
            frames.append(obs["image"])
            poses.append(info["position"])
        return np.stack(frames), np.stack(poses)

    f1, p1 = run(11)
    f2, p2 = run(11)
    f3, _ = run(12)
    assert np.array_equal(f1, f2) and np.array_equal(p1, p2)
    assert not np.array_equal(f1, f3)


def test_truncates_after_duration(short_env):
    short_env.reset(seed=0)
    steps, done = 0, False
    while not done:
        _, _, term, trunc, info = short_env.step(np.zeros(2))
        steps += 1
        done = term or trunc
    assert trunc and not term and steps == 2 * 5


def test_leaving_the_road_is_reported_and_terminates():
    env = CameraDrivingEnv("highway", overrides=dict(SHORT, episode={"duration": 20}))
    env.reset(seed=0)
    for _ in range(100):
        _, _, term, trunc, info = env.step(np.array([0.0, 1.0]))  # hard right
        if term or trunc:
            break
    assert term and info["offroad"] and not info["crashed"]
    env.close()


def test_lane_departure_fires_once_per_crossing(short_env):
    short_env.reset(seed=0)
    events = []
    for _ in range(8):
        _, _, term, trunc, info = short_env.step(np.array([0.0, 0.08]))
        events.append(info["lane_departure"])
        if term or trunc:
            break
    assert sum(events) >= 1
    assert not any(a and b for a, b in zip(events, events[1:]))


def test_black_frames_never_reach_a_policy(short_env, monkeypatch):
    short_env.reset(seed=0)
    monkeypatch.setattr(short_env.base, "render", lambda: np.zeros((200, 200, 3), np.uint8))
    with pytest.raises(BlackFrameError, match="SDL_VIDEODRIVER"):
        short_env.step(np.zeros(2))


def test_bad_actions_are_rejected(short_env):
    short_env.reset(seed=0)
    with pytest.raises(ValueError, match="expected 2 finite values"):
        short_env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="expected 2 finite values"):
        short_env.step(np.zeros(3))


def test_action_mapping_roundtrip_and_units():
    acc_r, steer_r = (-5.0, 5.0), (-math.pi / 4, math.pi / 4)
    a = np.array([[1.0, -1.0], [0.0, 0.5], [-0.4, 0.0]])
    phys = to_physical(a, acc_r, steer_r)
    np.testing.assert_allclose(phys[0], [5.0, -math.pi / 4])
    np.testing.assert_allclose(phys[1], [0.0, math.pi / 8])
    np.testing.assert_allclose(to_normalised(phys, acc_r, steer_r), a)
    assert steering_scale_deg(steer_r) == pytest.approx(45.0)
    assert acceleration_scale(acc_r) == pytest.approx(5.0)


@pytest.mark.parametrize("reverse", [False, True])
def test_braking_stops_the_car_unless_reverse_is_allowed(reverse):
    over = dict(SHORT, episode={"duration": 20}, action={"reverse": reverse})
    env = CameraDrivingEnv("highway", overrides=over)
    env.reset(seed=0)
    speeds, executed = [], []
    for _ in range(40):  # full brake for 8 s from ~25 m/s
        _, _, term, trunc, info = env.step(np.array([-1.0, 0.0]))
        speeds.append(info["speed"])
        executed.append(info["action_physical"][0])
        if term or trunc:
            break
    if reverse:
        assert min(speeds) < -1.0                          # highway-env drives backwards
        assert executed[-1] == pytest.approx(-5.0)
    else:
        assert min(speeds) >= -1e-6 and speeds[-1] == pytest.approx(0.0, abs=1e-6)
        assert executed[0] == pytest.approx(-5.0)          # a full brake while moving fast
        assert executed[-1] == pytest.approx(0.0, abs=1e-6)  # at a standstill the brake does nothing
    env.close()


def test_gymnasium_api_render_is_the_camera_frame_and_info_keys_match():
    import gymnasium as gym

    env = gym.make("uniada_sim/highway-v0", render_mode="rgb_array")
    assert env.spec.max_episode_steps == 200                       # 40 s x 5 Hz
    obs, info = env.reset(seed=0)
    assert np.array_equal(env.render(), obs["image"])              # what RecordVideo records: the policy's view
    obs, _, _, _, step_info = env.step([0.0, 0.0])
    assert set(info) == set(step_info) and not info["goal_reached"]
    assert np.array_equal(env.render(), obs["image"])
    top = gym.make("uniada_sim/highway-v0", render_mode="rgb_array_topdown")
    top.reset(seed=0)
    assert top.render().shape[0] == top.render().shape[1] > obs["image"].shape[0]
    with pytest.raises(ValueError, match="render_mode='human': expected None, 'rgb_array'"):
        CameraDrivingEnv("highway", render_mode="human")
    env.close()
    top.close()


def test_gymnasium_record_video_writes_an_mp4(tmp_path):
    """The `video` extra (moviepy 1.x) makes gymnasium's RecordVideo work on the camera env."""
    pytest.importorskip("moviepy", reason="the video extra: pip install -e '.[video]'")
    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(gym.make("uniada_sim/highway-v0", render_mode="rgb_array"), str(tmp_path),
                      episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(2, np.float32))
    env.close()
    (video,) = tmp_path.glob("*.mp4")
    assert video.stat().st_size > 1000 and video.read_bytes()[4:8] == b"ftyp"
