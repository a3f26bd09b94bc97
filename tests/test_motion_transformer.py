import cv2
import numpy as np
import pytest
import torch

from uniada_sim.victims.motion_transformer import (MT_UNITS, MotionTransformer, MotionTransformerVictim,
                                           optical_flow_images)
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.evaluation.offline import bind_clips, evaluate_offline
from uniada_sim.storage.clip import Clip
from uniada_sim.victims import VictimError, load_victim
from uniada_sim.victims.coil import CoILModel


def _texture(h=120, w=200, seed=0):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (7, 7), 2)
    return cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)


def _moving_clip(axis, n=3, step=3):
    base = _texture()
    return np.stack([np.repeat(np.roll(base, step * i, axis=axis)[..., None], 3, -1) for i in range(n)])


@pytest.fixture(scope="module")
def victim():
    torch.manual_seed(0)
    return MotionTransformerVictim(crop=(0, 0), untrained=True, domain="frame").eval()


def test_published_module_names_and_shapes():
    sd = MotionTransformer().state_dict()
    expected = {
        "position_encoder.conv1.weight": (64, 3, 7, 7),
        "position_encoder.layer4.1.bn2.running_var": (512,),
        "motion_encoder.layer2.0.downsample.0.weight": (128, 64, 1, 1),
        "motion_encoder.fc.weight": (1000, 512),
        "position_embedder.weight": (512, 1000),
        "encoder_layer.self_attn_motion.in_proj_weight": (1536, 512),
        "transformer_encoder.layers.1.linear1_m.weight": (2048, 512),
        "transformer_encoder.layers.0.norm2_m.bias": (512,),
        "transformer_encoder.attention_linear.weight": (512, 1024),
        "pos_encoder.pe": (5000, 1, 512),
        "reduce_combined.weight": (64, 512),
        "steering_predictor.weight": (1, 64),
        "speed_predictor.bias": (1,),
    }
    for k, shape in expected.items():
        assert tuple(sd[k].shape) == shape, k
    assert not any(k.startswith(("net.", "_")) for k in sd)


def test_single_token_equals_the_authors_five_repeats():
    torch.manual_seed(1)
    net = MotionTransformer().eval()
    x, o = torch.randn(2, 1, 3, 224, 224), torch.randn(2, 1, 3, 224, 224)
    with torch.no_grad():
        a1, s1 = net(x, o)
        a5, s5 = net(x.repeat(1, 5, 1, 1, 1), o.repeat(1, 5, 1, 1, 1))
    torch.testing.assert_close(a5[:, -1], a1[:, 0], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(s5[:, -1], s1[:, 0], atol=1e-5, rtol=1e-4)
    # and a real sequence is not the same thing (the causal attention mixes tokens)
    with torch.no_grad():
        a_mix, _ = net(torch.cat([torch.randn(2, 4, 3, 224, 224), x], 1), o.repeat(1, 5, 1, 1, 1))
    assert not torch.allclose(a_mix[:, -1], a1[:, 0], atol=1e-4)


def test_flow_images_encode_direction_as_hue():
    right = optical_flow_images(_moving_clip(axis=1), crop=(0, 0))
    down = optical_flow_images(_moving_clip(axis=0), crop=(0, 0))
    assert right.shape == (3, 224, 224, 3) and right.dtype == np.uint8
    r, g, b = right[1].reshape(-1, 3).mean(0)
    assert r > 5 * max(g, b)                 # flow to the right: hue 0 (red)
    r, g, b = down[1].reshape(-1, 3).mean(0)
    assert g > r > b                          # flow downwards: hue 90 deg (yellow-green)
    with pytest.raises(ValueError, match="80 rows high.*crop removes 65 \\+ 25.*crop=0,0"):
        optical_flow_images(np.zeros((2, 80, 50, 3), np.uint8))


def test_victim_gradients_reach_pixels_and_flow_stays_fixed(victim):
    frames = _moving_clip(axis=1, n=4)
    (meas,) = victim.bind_clips([(frames, np.full(4, 5.0, np.float32))])
    assert meas.shape == (4, 2) and meas[:, -1].tolist() == [0, 1, 2, 3]
    x = torch.as_tensor(frames).float().requires_grad_(True)
    out = victim(x, torch.as_tensor(meas))
    assert out.shape == (4, 2) and torch.isfinite(out).all()
    out.sum().backward()
    assert x.grad.abs().sum() > 0
    # the flow of frame k is bound to its index: swapping indices changes the output
    with torch.no_grad():
        swapped = victim(x.detach(), torch.as_tensor(meas[[1, 0, 3, 2]]))
    assert not torch.allclose(swapped, out.detach())


def test_victim_errors():
    v = MotionTransformerVictim(untrained=True, domain="frame").eval()
    with pytest.raises(RuntimeError, match="call bind_clips"):
        v(torch.zeros(1, 200, 200, 3), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="80 rows high"):
        v.bind_clips([(np.zeros((2, 80, 100, 3), np.uint8), np.zeros(2))])
    v.bind_clips([(np.zeros((2, 120, 100, 3), np.uint8), np.zeros(2))])
    with pytest.raises(IndexError, match="outside the 2 bound frames"):
        v(torch.zeros(1, 120, 100, 3), torch.tensor([[0.0, 7.0]]))


def test_checkpoint_loading(tmp_path):
    torch.manual_seed(2)
    net = MotionTransformer().eval()
    bare, wrapped = tmp_path / "opticaltransformer.tar", tmp_path / "wrapped.pth"
    torch.save(net.state_dict(), bare)
    torch.save({"state_dict": {f"module.{k}": v for k, v in net.state_dict().items()}, "epoch": 3}, wrapped)
    frames = _moving_clip(axis=1, n=2)
    outs = []
    for path in (bare, wrapped):
        _v = load_victim(f"mt:{path}?crop=0,0&domain=frame")
        v, units, label = _v.model, _v.units, _v.label
        assert units == MT_UNITS and "MotionTransformer" in label and "UNTRAINED" not in label
        (meas,) = v.bind_clips([(frames, np.zeros(2, np.float32))])
        with torch.no_grad():
            outs.append(v(torch.as_tensor(frames).float(), torch.as_tensor(meas)))
    torch.testing.assert_close(outs[0], outs[1])
    coil = tmp_path / "coil.pth"
    torch.save({"state_dict": CoILModel().state_dict()}, coil)
    with pytest.raises(VictimError, match="not a MotionTransformer checkpoint: missing keys"):
        load_victim(f"mt:{coil}")
    with pytest.raises(VictimError, match="no such checkpoint"):
        load_victim(f"mt:{tmp_path / 'none.tar'}")
    with pytest.raises(VictimError, match="crop='x': expected two non-negative row counts"):
        load_victim("mt:random?crop=x")
    with pytest.raises(VictimError, match="unknown option 'size'"):
        load_victim("mt:random?size=3")
    assert "UNTRAINED" in load_victim("mt:random").label


def test_reported_me_is_the_model_output_change_in_the_authors_units(victim):
    """The ME an attack reports equals the victim's own output change on the attacked clip, x70 for the
    angle (deg) and x acc_scale for the speed column (a predicted-speed change of 1/15 reads 1.609344
    km/h, the authors' mph -> km/h), and the SR ladder is the paper's."""
    import torch

    from uniada_sim.attacks.settings import AttackSettings
    from uniada_sim.evaluation.offline import run_attack

    frames = _moving_clip(axis=1, n=3)
    (clip,) = bind_clips(victim, [Clip("moving", frames, np.full(3, 5.0, np.float32), "test")])
    result, metrics = run_attack(victim, clip, "fgsm", AttackSettings(2.0), MT_UNITS)
    x = torch.as_tensor(clip.frames).float()
    s = torch.as_tensor(clip.measurements(victim))
    with torch.no_grad():
        clean = victim(x, s).numpy()
        adv = victim(torch.as_tensor(np.clip(np.round(clip.frames + result.tau), 0, 255)).float(), s).numpy()
    assert metrics["steer"]["ME"] == pytest.approx(70.0 * (adv[:, 1] - clean[:, 1]).mean(), rel=1e-4, abs=1e-6)
    assert metrics["acc"]["ME"] == pytest.approx(MT_UNITS.acc_scale * (adv[:, 0] - clean[:, 0]).mean(), rel=1e-4,
                                                 abs=1e-6)
    assert MT_UNITS.acc_scale / 15 == pytest.approx(1.609344) and MT_UNITS.acc_unit == "km/h"
    assert list(metrics["steer"]["SR"]) == ["3.5", "14", "21", "28"]            # deg, the paper's ladder
    assert list(metrics["acc"]["SR"]) == ["4.6", "13.8", "23", "32.2"]           # km/h


def test_offline_evaluation_runs_on_motion_transformer(victim, tmp_path):
    frames = _moving_clip(axis=1, n=3)
    clips = bind_clips(victim, [Clip("moving", frames, np.full(3, 5.0, np.float32), "test")])
    assert clips[0].speeds.shape == (3,) and clips[0].side["frame_index"].tolist() == [0, 1, 2]
    assert clips[0].measurements(victim).shape == (3, 2)            # speed, then the frame index
    rows = evaluate_offline(victim, clips, ["fgsm"], AttackSettings(2.0), runs=1, units=MT_UNITS, log=lambda *_: None,
                            out_dir=tmp_path)
    assert len(rows) == 1 and rows[0]["clip"] == "moving"
    assert np.isfinite(rows[0]["ME_steer_deg"]) and rows[0]["ME_steer_deg"] != 0.0
    assert (tmp_path / "rows.jsonl").read_text().count("\n") == 1


def test_offline_report_says_the_second_objective_is_speed(tmp_path, capsys):
    from uniada_sim.cli import main

    clip = tmp_path / "frames"
    clip.mkdir()
    for i, f in enumerate(_moving_clip(axis=1, n=3)):
        cv2.imwrite(str(clip / f"{i}.png"), f)
    out = tmp_path / "out"
    assert main(["offline", "--dataset", f"frames:{clip}", "--model", "mt:random?crop=0,0", "--methods", "fgsm",
                 "--runs", "1", "--out", str(out)]) == 0
    report = (out / "offline_report.md").read_text()
    assert "UNTRAINED" in report and "second objective is the predicted speed" in report


def test_steering_plus_means_right_the_smaller_angle(victim):
    frames = _moving_clip(axis=1, n=2)
    (meas,) = victim.bind_clips([(frames, np.zeros(2, np.float32))])
    x, m = torch.as_tensor(frames).float(), torch.as_tensor(meas)
    with torch.no_grad():
        angle, _ = victim.forward_mt(x, m)
        out = victim(x, m)
    torch.testing.assert_close(out[:, 1], -angle)  # + = right = the authors' smaller angle


def test_input_domain_perturbs_the_cropped_224_input(tmp_path):
    from uniada_sim.attacks import get_attack

    _v = load_victim("mt:random?crop=10,5")

    v, _, label = _v.model, _v.units, _v.label
    assert v.domain == "input" and "224x224 input" in label
    frames = _moving_clip(axis=1, n=3)
    clips = bind_clips(v, [Clip("moving", frames, np.zeros(3, np.float32), "test")])
    assert clips[0].frames.shape == (3, 224, 224, 3) and clips[0].frames.dtype == np.uint8
    expect = cv2.resize(np.ascontiguousarray(frames[1, 10:-5]), (224, 224), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(clips[0].frames[1], expect)
    res = get_attack("fgsm", v, eps=2.0).generate(clips[0].frames, clips[0].measurements(v))
    assert res.tau.shape == (3, 224, 224, 3)
    with pytest.raises(ValueError, match="input domain MotionTransformer takes the 224x224 frames"):
        v(torch.as_tensor(frames).float(), torch.as_tensor(clips[0].measurements(v)))
    with pytest.raises(VictimError, match="domain='crop': expected input"):
        load_victim("mt:random?domain=crop")
