"""--device cuda: runs where torch sees a GPU, skipped (with the reason) everywhere else."""
import numpy as np
import pytest
import torch

from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.cli import main
from uniada_sim.storage.recording import RecordingWriter
from uniada_sim.sim.rollout import ExpertPolicy, run_episode

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (torch.cuda.is_available() "
                                                                        "is False): --device cuda is untested here")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from uniada_sim.sim.env import CameraDrivingEnv

    tmp = tmp_path_factory.mktemp("cuda")
    env = CameraDrivingEnv("highway", overrides={"episode": {"duration": 2}, "traffic": {"vehicles_count": 5}})
    path = tmp / "rec.h5"
    with RecordingWriter(path, env.scenario, 0, "expert", env.frame_shape) as w:
        w.write(run_episode(env, ExpertPolicy(), seed=0))
    return tmp, path


@pytest.mark.parametrize("method", ["fgsm", "uniada"])
def test_an_attack_on_cuda_gives_the_cpu_perturbation(recording, method):
    tmp, rec = recording
    out = {}
    extra = ["--param", "epochs=3"] if method == "uniada" else []
    for device in ("cpu", "cuda"):
        path = tmp / f"{method}-{device}.npz"
        assert main(["attack", "--victim", "highway-pilotnet", "--recording", str(rec), "--method", method,
                     "--clip-len", "10", "--device", device, "--out", str(path), *extra]) == 0
        out[device] = load_perturbation(path)
    me_cpu = out["cpu"].metadata["metrics"]["steer"]["ME"]
    me_gpu = out["cuda"].metadata["metrics"]["steer"]["ME"]
    assert me_gpu == pytest.approx(me_cpu, abs=0.05 * max(abs(me_cpu), 1e-3))
    assert np.abs(out["cuda"].tau).max() <= out["cuda"].metadata["eps"] + 1e-5
