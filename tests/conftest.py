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
