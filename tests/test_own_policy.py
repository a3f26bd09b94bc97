"""A user's own policy in the closed loop: a TorchScript module and a Stable-Baselines3 policy, created here,
driven and attacked (white-box: FGSM online and a universal UniAda perturbation) through the real commands."""
import csv
import json

import numpy as np
import pytest
import torch
from torch import nn

from uniada_sim.storage.artifact import file_sha256, load_perturbation
from uniada_sim.cli import main
from uniada_sim.victims import VictimError, load_victim


class TinyDriver(nn.Module):
    """(B, 3, H, W) [0, 1] images and (B, 1) speed [m/s] -> (B, 2) (steer, acc), in the order a user might pick."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 5, stride=4)
        self.head = nn.Linear(4 + 1, 2)

    def forward(self, x, speed):
        f = torch.relu(self.conv(x)).mean((2, 3))
        return torch.tanh(self.head(torch.cat([f, speed / 30.0], 1)))


@pytest.fixture
def scripted(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "tiny.pt"
    torch.jit.script(TinyDriver().eval()).save(str(path))
    return f"torchscript:{path}?steer_index=0&acc_index=1&speed_scale=1&frame=64x128"


def _rows(out_dir):
    return list(csv.DictReader(open(out_dir / "episodes.csv")))


def test_a_torchscript_policy_drives_and_is_attacked_in_the_loop(scripted, short_toml, tmp_path, capsys,
                                                                 monkeypatch):
    monkeypatch.chdir(tmp_path)  # the generated artifact lands in ./runs/perturbations
    victim = load_victim(scripted)
    assert victim.frame_shape == (64, 128, 3) and len(victim.fingerprint) == 64
    assert main(["drive", "--victim", scripted, "--scenario", str(short_toml), "--episodes", "1", "--workers", "1",
                 "--conditions", "clean,noise", "--json", str(tmp_path / "d.json")]) == 0
    summary = json.loads((tmp_path / "d.json").read_text())["summary"]
    assert set(summary) == {"clean", "noise"} and summary["clean"]["episodes"] == 1
    out = tmp_path / "cmp"
    assert main(["compare", "--victim", scripted, "--scenario", str(short_toml), "--conditions",
                 "uniada,fgsm-online", "--param", "epochs=2", "--episodes", "1", "--workers", "1",
                 "--out", str(out)]) == 0
    rows = {r["condition"]: r for r in _rows(out)}
    assert set(rows) == {"clean", "uniada@2", "fgsm-online"}
    assert float(rows["clean"]["online_me_steer_deg"]) == 0.0
    # white-box gradients reach the module: the online FGSM step pushes the steering right on average
    assert float(rows["fgsm-online"]["online_me_steer_deg"]) > 0
    text = capsys.readouterr().out
    assert "Attack goal: steer right and accelerate" in text


def test_the_universal_artifact_of_an_own_policy_is_fingerprinted_and_reaches_its_bound(scripted, short_toml,
                                                                                        tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # generated artifacts land in ./runs/perturbations
    assert main(["compare", "--victim", scripted, "--scenario", str(short_toml), "--conditions", "uniada",
                 "--param", "epochs=3", "--episodes", "1", "--workers", "1", "--out", "cmp"]) == 0
    (path,) = (tmp_path / "runs/perturbations").glob("tiny-uniada-*eps2.npz")
    pert = load_perturbation(path)
    model_file = scripted.partition(":")[2].partition("?")[0]
    assert pert.metadata["victim_fingerprint"] == file_sha256(model_file)
    assert 0 < np.abs(pert.tau).max() <= 2.0 + 1e-6


def test_a_steer_only_policy_is_attacked_and_reported_on_its_one_output(scripted, short_toml, tmp_path,
                                                                         monkeypatch, capsys):
    """acc_index=none: UniAda attacks steering alone (no phantom acceleration weight), the rows and the report
    carry no acceleration ME, and no flag calls the steering result no measurement."""
    monkeypatch.chdir(tmp_path)
    spec = scripted.replace("acc_index=1", "acc_index=none")
    victim = load_victim(spec)
    assert victim.outputs == ("steer",)
    assert main(["compare", "--victim", spec, "--scenario", str(short_toml), "--conditions", "uniada,fgsm-online",
                 "--param", "epochs=5", "--param", "lr=0.05", "--episodes", "1", "--workers", "1",
                 "--out", "cmp"]) == 0
    (path,) = (tmp_path / "runs/perturbations").glob("tiny-uniada-*eps2.npz")
    meta = load_perturbation(path).metadata
    assert meta["hyperparameters"]["objectives"] == ["steer"] and list(meta["directions"]) == ["steer"]
    assert set(meta["metrics"]) == {"steer"} and meta["flags"] == []
    rows = {r["condition"]: r for r in _rows(tmp_path / "cmp")}
    assert rows["uniada@2"]["online_me_acc_ms2"] == "" and rows["uniada@2"]["online_me_steer_deg"] != ""
    assert not any(k.startswith("online_sr_acc") for k in rows["uniada@2"])
    out = capsys.readouterr().out
    verdict = next(line for line in out.splitlines() if line.startswith(("no: uniada@2", "yes: uniada@2")))
    assert "shifted steering by" in verdict and "acceleration" not in verdict


def test_torchscript_options_are_checked_in_one_line(scripted, short_toml):
    path = scripted.partition(":")[2].partition("?")[0]
    with pytest.raises(VictimError, match=r"option frame='64': expected HxW"):
        load_victim(f"torchscript:{path}?frame=64")
    with pytest.raises(VictimError, match="unknown option 'size'"):
        load_victim(f"torchscript:{path}?size=3")
    with pytest.raises(SystemExit, match=r"takes frames \(32, 64, 3\).*scenario .* gives \(64, 128, 3\)"):
        main(["drive", "--victim", f"torchscript:{path}?frame=32x64", "--scenario", str(short_toml),
              "--episodes", "1"])
    with pytest.raises(SystemExit, match="names no scenario of its own; give --scenario"):
        main(["drive", "--victim", scripted, "--episodes", "1"])


@pytest.fixture
def sb3_zip(tmp_path, short_toml):
    sb3 = pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 is an optional extra: .[sb3]")
    from uniada_sim.sim.env import CameraDrivingEnv

    env = CameraDrivingEnv(str(short_toml))
    model = sb3.PPO("MultiInputPolicy", env, n_steps=8, batch_size=8, n_epochs=1, seed=0,
                    policy_kwargs={"net_arch": [16]}, device="cpu")
    model.learn(8)  # one real (tiny) PPO update
    path = tmp_path / "ppo.zip"
    model.save(path)
    return model, path


def test_a_stable_baselines3_policy_is_loaded_without_unpickling_and_matches_its_own_predict(sb3_zip, monkeypatch,
                                                                                             short_toml):
    import pickle

    import cloudpickle

    from uniada_sim.sim.env import CameraDrivingEnv

    model, path = sb3_zip

    def refuse(*a, **k):
        raise AssertionError("unpickled")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(cloudpickle, "loads", refuse)
    victim = load_victim(f"sb3:{path}")
    monkeypatch.undo()
    assert victim.frame_shape == (64, 128, 3) and victim.fingerprint == file_sha256(path)
    obs, _ = CameraDrivingEnv(str(short_toml)).reset(seed=4)
    want, _ = model.predict({"image": obs["image"].transpose(2, 0, 1), "speed": obs["speed"]}, deterministic=True)
    got = victim.act(obs["image"][None].astype(np.float32), obs["speed"]).numpy()[0]
    np.testing.assert_allclose(got, np.clip(want, -1, 1)[[0, 1]], atol=1e-5)
    x = torch.as_tensor(obs["image"][None].astype(np.float32), dtype=torch.float32).requires_grad_(True)
    victim.model(x, torch.as_tensor(obs["speed"]))[:, 1].sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0  # white-box gradients flow to the pixels


def test_a_stable_baselines3_policy_drives_and_is_attacked_in_the_loop(sb3_zip, short_toml, tmp_path):
    _, path = sb3_zip
    out = tmp_path / "cmp"
    assert main(["compare", "--victim", f"sb3:{path}", "--scenario", str(short_toml), "--conditions",
                 "fgsm-online,noise", "--episodes", "1", "--workers", "1", "--out", str(out)]) == 0
    rows = {r["condition"]: r for r in _rows(out)}
    assert set(rows) == {"clean", "fgsm-online", "noise"}
    assert float(rows["fgsm-online"]["online_me_steer_deg"]) > 0


def test_a_stable_baselines3_zip_with_python_objects_in_its_kwargs_is_refused(tmp_path, short_toml):
    sb3 = pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 is an optional extra: .[sb3]")
    from uniada_sim.sim.env import CameraDrivingEnv

    model = sb3.PPO("MultiInputPolicy", CameraDrivingEnv(str(short_toml)), n_steps=8, batch_size=8, seed=0,
                    policy_kwargs={"net_arch": [8], "activation_fn": nn.ReLU}, device="cpu")
    model.save(tmp_path / "relu.zip")
    with pytest.raises(VictimError, match="policy_kwargs hold Python objects"):
        load_victim(f"sb3:{tmp_path / 'relu.zip'}")
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(VictimError, match="not a Stable-Baselines3 model zip"):
        load_victim(f"sb3:{tmp_path / 'junk.zip'}")


def test_a_frozen_torchscript_archive_stays_float32_and_works(tmp_path):
    """torch.jit.freeze turns weights into float32 constants: the float64 wrapper cannot run it, so the
    victim keeps its float32 (precision says so) instead of failing on the first frame."""
    torch.manual_seed(0)
    path = tmp_path / "frozen.pt"
    torch.jit.freeze(torch.jit.script(TinyDriver().eval())).save(str(path))
    v = load_victim(f"torchscript:{path}?speed_scale=1&frame=64x128")
    assert v.precision == "float32"
    assert v.act(np.zeros((1, 64, 128, 3), np.float32), [20.0]).shape == (1, 2)
    scripted = tmp_path / "plain.pt"
    torch.jit.script(TinyDriver().eval()).save(str(scripted))
    assert load_victim(f"torchscript:{scripted}?speed_scale=1&frame=64x128").precision == "float64"


def test_a_left_steering_goal_generates_its_own_artifact(scripted, short_toml, tmp_path, monkeypatch, capsys):
    """--steer-direction -1: the artifact generated on the spot pursues that goal (its name and metadata say
    so) instead of the default right-steering one being refused or, worse, injected under the wrong goal."""
    monkeypatch.chdir(tmp_path)
    assert main(["compare", "--victim", scripted, "--scenario", str(short_toml), "--conditions", "uniada",
                 "--param", "epochs=2", "--steer-direction", "-1", "--episodes", "1", "--workers", "1",
                 "--out", "cmp"]) == 0
    (path,) = (tmp_path / "runs/perturbations").glob("tiny-uniada-*.npz")
    assert "-steer-left-" in path.name and path.name.endswith("-eps2.npz")  # the goal, the road, the eps
    assert load_perturbation(path).metadata["directions"]["steer"] == -1
    assert "Attack goal: steer left" in capsys.readouterr().out
