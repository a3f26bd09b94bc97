"""The CoIL victims (victims/coil.py): coiltraine checkpoints loaded strictly, the command branches, the
colour order, and the authors' three-objective mode."""
import numpy as np
import pytest
import torch

from uniada_sim.victims import VictimError, load_victim
from uniada_sim.victims.coil import COIL_UNITS, CoILModel


def test_coil_checkpoint_loads_strictly(tmp_path):
    torch.manual_seed(0)
    model = CoILModel(speed_head=True)
    path = tmp_path / "ckpt.pth"
    torch.save({"state_dict": model.state_dict(), "iteration": 1}, path)
    _v = load_victim(f"cilrs:{path}")
    loaded, units, label = _v.model, _v.units, _v.label
    x, meas = torch.rand(2, 88, 200, 3) * 255, torch.tensor([[5.0, 2.0], [3.0, 4.0]])
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, meas), model.eval()(x, meas))
    assert units == COIL_UNITS and units.thresholds()["steer"] == (3.5, 14.0, 21.0, 28.0)
    assert units.acc_unit == "km/h" and units.thresholds()["acc"] == pytest.approx([4.6, 13.8, 23.0, 32.2])
    with pytest.raises(VictimError, match="not a coiltraine CILR checkpoint: .*unexpected keys \\['speed_branch"):
        load_victim(f"cilr:{path}")
    with pytest.raises(VictimError, match="no such checkpoint"):
        load_victim(f"cilrs:{tmp_path / 'missing.pth'}")
    _v = load_victim("cilrs:random")
    _, _, label = _v.model, _v.units, _v.label
    assert "UNTRAINED" in label


def test_command_selects_the_branch():
    torch.manual_seed(0)
    m = CoILModel().eval()
    x = torch.rand(1, 88, 200, 3) * 255
    with torch.no_grad():
        outs = [m(x, torch.tensor([[5.0, c]])) for c in (2, 3, 4, 5)]
    assert len({tuple(o.flatten().tolist()) for o in outs}) == 4


def test_coil_victims_get_bgr_by_default_and_rgb_on_request():
    torch.manual_seed(0)
    seen = {}

    def spy(module, inputs):
        seen["x"] = inputs[0].detach().clone()

    x = torch.zeros(1, 88, 200, 3)
    x[..., 0] = 255.0  # a pure red RGB frame
    for colour in ("bgr", "rgb"):
        _v = load_victim(f"cilrs:random?colour={colour}")
        model, _, label = _v.model, _v.units, _v.label
        h = model.perception.register_forward_pre_hook(spy)
        with torch.no_grad():
            model(x, torch.tensor([[5.0, 2.0]]))
        h.remove()
        red_channel = 2 if colour == "bgr" else 0   # channel index the red value reaches the network on
        assert seen["x"][0, red_channel].min() == 1.0 and seen["x"][0].sum() == seen["x"][0, red_channel].sum()
        assert colour.upper() in label
    with pytest.raises(VictimError, match="colour='hsv': expected bgr"):
        load_victim("cilrs:random?colour=hsv")
    with pytest.raises(VictimError, match="unknown option 'color'"):
        load_victim("cilrs:random?color=rgb")


def test_coil_three_objective_mode_as_the_authors():
    from uniada_sim.attacks import get_attack

    _v = load_victim("cilrs:random?objectives=3")

    model, units, label = _v.model, _v.units, _v.label
    assert model.attack_objectives == ("steer", "throttle", "brake") and "3 objectives" in label
    x, meas = torch.rand(2, 88, 200, 3) * 255, torch.tensor([[5.0, 2.0], [3.0, 2.0]])
    with torch.no_grad():
        out = model(x, meas)
    assert out.shape == (2, 4)
    torch.testing.assert_close(out[:, 0], (out[:, 2] - out[:, 3]).clamp(-1, 1))
    att = get_attack("uniada", model, eps=2.0, epochs=1)
    assert att.objectives == ("steer", "throttle", "brake")
    assert att.directions == {"steer": 1, "throttle": 1, "brake": -1}
    assert get_attack("uniada", model, directions={"acc": -1}, epochs=1).directions["brake"] == 1
    frames = np.random.default_rng(0).integers(0, 256, (5, 88, 200, 3), dtype=np.uint8)
    res = att.generate(frames, np.tile([[4.0, 2.0]], (5, 1)).astype(np.float32))
    assert np.asarray(res.traces["weights"]).shape[1] == 3
    assert np.asarray(res.traces["weights"])[0] == pytest.approx([1 / 3] * 3)
    _v = load_victim("cilrs:random")
    two, _, _ = _v.model, _v.units, _v.label
    with pytest.raises(Exception, match="three-objective mode"):
        get_attack("uniada", two, objectives=("steer", "brake"), epochs=1).generate(frames, np.zeros(5, np.float32))
