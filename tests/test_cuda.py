"""--device cuda: runs where torch sees a GPU, skipped (with the reason) everywhere else."""
import numpy as np
import pytest
import torch

from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.cli import main

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (torch.cuda.is_available() "
                                                                        "is False): --device cuda is untested here")


@pytest.fixture
def recording(short_recording, tmp_path):
    return tmp_path, short_recording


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
