import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from uniada_sim.policies.agents import AgentError, load_agent, save_agent
from uniada_sim.policies.models import ARCHS, build_model
from uniada_sim.policies.fitting import augment, fit, loss_fn
from uniada_sim.policies.train_config import TrainConfig


def _batch(b=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 64, 128, 3, generator=g) * 255, torch.rand(b, generator=g) * 30


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_shapes_and_ranges(arch):
    model = build_model(arch).eval()
    x, s = _batch()
    out = model(x, s)
    assert out.shape == (4, 2) and out.abs().max() <= 1.0


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_normalisation_is_inside_the_module(arch):
    """The module takes raw pixel levels: feeding [0,1]-scaled frames changes the output."""
    torch.manual_seed(0)
    model = build_model(arch).eval()
    x, s = _batch()
    out = model(x, s)
    assert not torch.allclose(out, model(x / 255.0, s), atol=1e-4)
    # a pixel-level perturbation has a pixel-level-sized effect, and gradients flow to the pixels
    x.requires_grad_(True)
    model(x, s)[:, 1].sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_eval_outputs_are_batch_independent(arch):
    torch.manual_seed(0)
    model = build_model(arch)
    x, s = _batch(6)
    model.train()
    fit(model, (x.to(torch.uint8), s, torch.zeros(6, 2)), 1, TrainConfig(batch_size=3),
        torch.Generator().manual_seed(0), "t")  # move BatchNorm running stats off their init
    model.eval()
    full = model(x, s)
    single = torch.cat([model(x[i:i + 1], s[i:i + 1]) for i in range(6)])
    torch.testing.assert_close(full, single, atol=1e-5, rtol=1e-4)
    shuffled = model(x.flip(0), s.flip(0)).flip(0)
    torch.testing.assert_close(full, shuffled, atol=1e-5, rtol=1e-4)


def test_tiny_training_lowers_the_loss():
    torch.manual_seed(0)
    model = build_model("pilotnet")
    x, s = _batch(32)
    labels = torch.stack([torch.tanh(x[:, :, :64].mean((1, 2, 3)) / 64 - 1), (s / 30) - 0.5], 1)
    cfg = TrainConfig(batch_size=8, lr=1e-3, aug_noise=0.0, aug_brightness=0.0, aug_contrast=0.0)
    data = (x.to(torch.uint8), s, labels)
    model.eval()
    with torch.no_grad():
        before = float(loss_fn(model, x.to(torch.uint8).float(), s, labels, cfg)[1])
    fit(model, data, 15, cfg, torch.Generator().manual_seed(0), "t")
    model.eval()
    with torch.no_grad():
        after = float(loss_fn(model, x.to(torch.uint8).float(), s, labels, cfg)[1])
    assert after < 0.5 * before


def test_augmentation_stays_in_pixel_range_and_is_seeded():
    x = _batch(8)[0]
    cfg = TrainConfig()
    a = augment(x, cfg, torch.Generator().manual_seed(1))
    b = augment(x, cfg, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and a.min() >= 0 and a.max() <= 255 and not torch.equal(a, x)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = build_model("pilotnet").eval()
    folder = save_agent(tmp_path / "a", model, "pilotnet", {"height": 64, "width": 128}, "highway")
    return folder, model


def test_agent_roundtrip(saved):
    folder, model = saved
    agent = load_agent(folder)
    x, s = _batch()
    torch.testing.assert_close(agent.model(x, s), model(x, s))
    assert agent.frame_shape == (64, 128, 3) and not agent.model.training


def test_tampered_weights_are_rejected(saved):
    folder, _ = saved
    data = bytearray((folder / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (folder / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(AgentError, match="SHA-256 .* does not match"):
        load_agent(folder)


def test_wrong_architecture_is_rejected(saved):
    folder, _ = saved
    cilrs = build_model("cilrs")
    save_file({k: v.contiguous() for k, v in cilrs.state_dict().items()}, str(folder / "model.safetensors"))
    cfg = json.loads((folder / "config.json").read_text())
    from uniada_sim.policies.agents import sha256
    cfg["weights_sha256"] = sha256(folder / "model.safetensors")
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(AgentError, match="does not match architecture 'pilotnet': missing keys"):
        load_agent(folder)


def test_missing_agent_and_bad_config(tmp_path, saved):
    with pytest.raises(AgentError, match="no folder with config.json.*shipped agents"):
        load_agent("no-such-agent")
    folder, _ = saved
    (folder / "config.json").write_text("{not json")
    with pytest.raises(AgentError, match="config.json: not valid JSON"):
        load_agent(folder)


def test_a_victim_refuses_frames_of_another_shape(saved):
    from uniada_sim.sim.env import CameraDrivingEnv
    from uniada_sim.evaluation.online import AttackedPolicy
    from uniada_sim.victims import VictimError, load_victim

    folder, _ = saved
    env = CameraDrivingEnv("highway", overrides={"camera": {"height": 48}})
    env.reset(seed=0)
    with pytest.raises(VictimError, match=r"takes frames \(64, 128, 3\).*gives \(48, 128, 3\)"):
        AttackedPolicy(load_victim(str(folder))).reset(env, 0)


def test_dagger_relabels_policy_states_with_the_expert(saved):
    """In a DAgger rollout the executed action is the policy's, the label is the expert's at that state."""
    from uniada_sim.policies.train_config import TrainConfig, teacher_kwargs
    from uniada_sim.policies.train_data import _record

    folder, model = saved
    state = {k: v.clone() for k, v in model.state_dict().items()}
    frames, speeds, labels, _, _ = _record(("highway", 3, "dagger", ("pilotnet", {"height": 64, "width": 128}, state, 0.0),
                                                teacher_kwargs(TrainConfig())))
    with torch.no_grad():
        policy = model(torch.as_tensor(frames, dtype=torch.float32), torch.as_tensor(speeds)).numpy()
    assert frames.shape[0] == labels.shape[0] > 0
    assert np.abs(labels - policy).max() > 0.05  # labels are not the policy's own actions
    assert np.abs(labels).max() <= 1.0


def test_pilotnet_speed_encoder_bypasses_the_dropout(tmp_path):
    from uniada_sim.policies.models import PilotNet
    from uniada_sim.policies.train import train

    torch.manual_seed(0)
    x, _ = _batch(2)
    slow, fast = torch.zeros(2), torch.full((2,), 20.0)
    plain = PilotNet(dropout=1.0).train()  # the original layout drops the speed with the image features
    torch.testing.assert_close(plain(x, slow), plain(x, fast))
    coded = PilotNet(dropout=1.0, speed_features=8).train()
    assert (coded(x, slow) - coded(x, fast)).abs().max() > 1e-4
    coded.eval()
    torch.testing.assert_close(coded(x[:1], slow[:1]), coded(x, slow)[:1])  # still batch independent
    folder = save_agent(tmp_path / "a", coded, "pilotnet", {"height": 64, "width": 128, "speed_features": 8}, "racetrack")
    torch.testing.assert_close(load_agent(folder).model(x, fast), coded(x, fast))
    cfg = json.loads((folder / "config.json").read_text())
    cfg["arch_kwargs"].pop("speed_features")
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(AgentError, match="unexpected keys \\['speed_encoder"):
        load_agent(folder)
    with pytest.raises(ValueError, match="speed_features = -1: expected 0"):
        PilotNet(speed_features=-1)
    with pytest.raises(ValueError, match="speed_features = 8 applies to arch 'pilotnet' only"):
        train(TrainConfig(arch="cilrs", speed_features=8, out=str(tmp_path / "c")))


@pytest.mark.parametrize("name", sorted(p.name for p in (Path(__file__).resolve().parents[1] / "agents").iterdir()
                                        if (p / "config.json").is_file()))
def test_every_shipped_agent_loads_meets_its_bar_and_names_its_defence(name):
    """The ladder's rungs and the other shipped agents: weights verified, a frame through the model, the
    clean-driving bar of its own eval.json (50 unseen seeds: crash <= 5%, off-road <= 2%, distance >= 90% of
    the expert's), its defence in words."""
    from uniada_sim.policies.card import training_defence

    folder = Path(__file__).resolve().parents[1] / "agents" / name
    agent = load_agent(folder)
    h, w, _ = agent.frame_shape
    with torch.no_grad():
        out = agent.model(torch.zeros(1, h, w, 3), torch.tensor([20.0]))
    assert out.shape == (1, 2) and out.abs().max() <= 1
    ev = json.loads((folder / "eval.json").read_text())
    clean = ev["summary"]["clean"]
    assert ev["episodes"] >= 50 and ev["seed"] >= 100_000
    assert clean["crash_rate"] <= 0.05 and clean["offroad_rate"] <= 0.02 and clean["distance_vs_expert"] >= 0.9
    card = (folder / "README.md").read_text()
    tc = json.loads((folder / "config.json").read_text())["train_config"]
    assert f"* Training defence: {training_defence(tc)}." in card
