import os

import pytest

# Rendering works offscreen without SDL_VIDEODRIVER; "dummy" gives black frames.
os.environ.pop("SDL_VIDEODRIVER", None)

SHORT = {"episode": {"duration": 2}, "traffic": {"vehicles_count": 5}}


@pytest.fixture
def short_env():
    from uniada_sim.sim.env import CameraDrivingEnv

    env = CameraDrivingEnv("highway", overrides=SHORT)
    yield env
    env.close()


@pytest.fixture
def short_toml(tmp_path):
    from uniada_sim.sim.config import envs_dir

    text = (envs_dir() / "highway.toml").read_text()
    text = text.replace("duration = 40 ", "duration = 2 ").replace("vehicles_count = 20", "vehicles_count = 5")
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="session")
def short_recording(tmp_path_factory):
    """A lossless recording of the expert driving episodes 0 and 1 of a 2 s highway with 5 vehicles."""
    from uniada_sim.sim.env import CameraDrivingEnv
    from uniada_sim.sim.rollout import ExpertPolicy, run_episode
    from uniada_sim.storage.recording import RecordingWriter

    env = CameraDrivingEnv("highway", overrides=SHORT)
    path = tmp_path_factory.mktemp("recording") / "rec.h5"
    with RecordingWriter(path, env.scenario, 0, "expert", env.frame_shape) as w:
        for s in (0, 1):
            w.write(run_episode(env, ExpertPolicy(), seed=s))
    return path
