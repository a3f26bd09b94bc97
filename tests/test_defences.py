"""Defences in front of a victim (uniada_sim/defences/): each changes the frame as documented, and the
gradient an attack gets through it is the adaptive one (BPDA, EOT), never the broken one by default."""
import cv2
import numpy as np
import pytest
import torch

from uniada_sim.defences import DefenceError, split_chain
from uniada_sim.defences.base import Defended
from uniada_sim.defences.bits import Bits
from uniada_sim.defences.blur import Blur
from uniada_sim.defences.jpeg import Jpeg, jpeg_round_trip
from uniada_sim.defences.median import Median
from uniada_sim.defences.smoothing import Smooth
from uniada_sim.victims import load_victim


def _frames(b=3, h=16, w=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(b, h, w, 3, generator=g) * 255)


def _grad(defence, x, weight):
    x = x.clone().requires_grad_()
    (defence.transform(x) * weight).sum().backward()
    return x.grad


def test_jpeg_is_the_libjpeg_round_trip_of_the_rounded_frame_and_lower_quality_loses_more():
    x = _frames()
    u8 = x.round().clamp(0, 255).to(torch.uint8).numpy()
    y = Jpeg(quality=75, bpda="identity").transform(x)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(u8[1][..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 75])
    assert np.array_equal(y[1].numpy().astype(np.uint8), cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    assert torch.equal(y, y.round())                                   # integer levels
    err = {q: float((Jpeg(quality=q, bpda="identity").transform(x) - x).abs().mean()) for q in (95, 75, 20)}
    assert 0 < err[95] < err[75] < err[20]
    assert np.array_equal(jpeg_round_trip(u8, 75), jpeg_round_trip(u8, 75))   # deterministic


def test_the_differentiable_jpeg_is_close_to_libjpeg_and_passes_a_gradient_of_its_own(short_env):
    from uniada_sim.defences.jpeg import differentiable_jpeg, quant_table, _LUMA

    assert quant_table(_LUMA, 50)[0, 0] == 16 and quant_table(_LUMA, 75)[0, 0] == 8 and quant_table(_LUMA, 100).max() == 1
    from uniada_sim.sim.rollout import ExpertPolicy, run_episode

    frames = run_episode(short_env, ExpertPolicy(), seed=0).frames[:4]              # rendered road frames
    x = torch.from_numpy(frames).float()
    real = torch.from_numpy(jpeg_round_trip(frames, 75)).float()
    soft = differentiable_jpeg(x, 75)
    assert float((soft - real).abs().mean()) < 0.3 * float((real - x).abs().mean())   # closer to JPEG than to the input
    approx = Jpeg(quality=75, bpda="approx")
    assert torch.equal(approx.transform(x), real)                                   # the forward is the real JPEG
    w = torch.randn_like(x)
    g = _grad(approx, x, w)
    assert float(g.abs().sum()) > 0 and not torch.allclose(g, w) and approx.gradient == "bpda-approx"


@pytest.mark.parametrize("make", [lambda m: Jpeg(quality=75, bpda=m), lambda m: Bits(bits=4, bpda=m)])
def test_bpda_passes_the_gradient_unchanged_where_the_plain_gradient_is_zero(make):
    x, w = _frames(), torch.randn(3, 16, 24, 3)
    assert torch.equal(_grad(make("identity"), x, w), w)               # BPDA identity: d(y.w)/dx = w
    assert float(_grad(make("none"), x, w).abs().max()) == 0.0         # the naive gradient through rounding
    assert make("identity").gradient == "bpda-identity" and make("none").gradient == "none"


def test_bits_keeps_two_to_the_bits_levels():
    y = Bits(bits=3, bpda="identity").transform(_frames())
    levels = torch.unique(y)
    assert len(levels) <= 8 and torch.allclose(levels, torch.round(levels / (255 / 7)) * (255 / 7))
    assert float((Bits(bits=3, bpda="identity").transform(_frames()) - _frames()).abs().max()) <= 255 / 14 + 1e-4


def test_median_matches_a_numpy_median_filter_and_its_gradient_goes_to_the_selected_pixels():
    x = _frames(b=2, h=9, w=11)
    y = Median(k=3).transform(x)
    pad = np.pad(x.numpy(), ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    ref = np.median(np.stack([pad[:, i:i + 9, j:j + 11] for i in range(3) for j in range(3)]), axis=0)
    assert np.allclose(y.numpy(), ref)
    w = torch.randn_like(x)
    g = _grad(Median(k=3), x, w)
    assert float(g.abs().sum()) > 0 and torch.isclose(g.sum(), w.sum(), atol=1e-4)   # each output picks one input
    salt = torch.zeros(1, 7, 7, 3)
    salt[0, 3, 3] = 255
    assert float(Median(k=3).transform(salt).max()) == 0.0


def test_blur_keeps_a_constant_frame_and_its_gradient_is_exact():
    assert torch.allclose(Blur(sigma=1.5).transform(torch.full((1, 12, 12, 3), 77.0)), torch.tensor(77.0), atol=1e-4)
    x = (torch.rand(1, 8, 8, 3, dtype=torch.float64) * 255).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: Blur(sigma=1.0).transform(t), (x,), eps=1e-3, atol=1e-6)


def _linear_victim():
    torch.manual_seed(0)
    lin = torch.nn.Linear(16 * 24 * 3, 2)
    return lambda f, m: torch.tanh(lin(f.reshape(f.shape[0], -1) / 255))


def test_smoothing_is_the_median_of_noisy_copies_and_its_noise_depends_on_the_frames_and_draw_only():
    from uniada_sim.defences.smoothing import noise_for

    fn, x, m = _linear_victim(), _frames(b=2), torch.zeros(2)
    a = Smooth(sigma=8.0, n=5, eot=1, seed=3)
    ya = a.wrap(fn)(x, m)
    assert torch.equal(ya, Smooth(sigma=8.0, n=5, eot=1, seed=3).wrap(fn)(x, m))   # no stream: history-free
    assert torch.equal(ya, a.wrap(fn)(x, m))                                      # the same frame, the same draw
    assert not torch.equal(ya, a.wrap(fn)(x + 1, m))                              # a new frame, new noise
    a.draw = 1
    assert not torch.equal(ya, a.wrap(fn)(x, m))                                  # another EOT draw, other noise
    noise = torch.from_numpy(noise_for(x, 5, 8.0, 3, 0))
    copies = torch.stack([fn(x + noise[i], m) for i in range(5)])
    assert torch.allclose(ya, copies.median(0).values)
    assert 6.5 < float(noise.std()) < 9.5


class _Relu(torch.nn.Module):
    """A small ReLU net in the victim convention: its input gradient changes with the noise."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(16 * 24 * 3, 64), torch.nn.ReLU(), torch.nn.Linear(64, 2))

    def forward(self, f, m):
        return self.net(f.reshape(f.shape[0], -1) / 255 - 0.5)


def test_eot_averages_the_gradient_of_a_random_defence():
    x, m = _frames(b=1), torch.zeros(1)

    def grad(eot, seed):
        model = Defended(_Relu(), [Smooth(sigma=64.0, n=3, eot=eot, seed=seed)])
        xx = x.clone().requires_grad_()
        model(xx, m)[:, 1].sum().backward()
        return xx.grad.flatten()

    cos = torch.nn.functional.cosine_similarity
    single = float(cos(grad(1, 1), grad(1, 2), dim=0))
    averaged = float(cos(grad(32, 1), grad(32, 2), dim=0))
    assert float(grad(32, 1).abs().sum()) > 0
    assert averaged > single + 0.05             # two EOT estimates agree more than two single draws
    with torch.no_grad():                       # no gradient taken: one draw, as the closed loop drives
        model = Defended(_Relu(), [Smooth(sigma=64.0, n=3, eot=32, seed=1)])
        assert torch.equal(model(x, m), Defended(_Relu(), [Smooth(sigma=64.0, n=3, eot=1, seed=1)])(x, m))


def test_a_defended_spec_loads_with_its_own_name_spec_and_fingerprint():
    base = load_victim("highway-pilotnet")
    v = load_victim("highway-pilotnet+jpeg?quality=50+median")
    assert v.name == "highway-pilotnet+jpeg50+median3"
    assert v.spec.endswith("+jpeg?quality=50&bpda=identity+median?k=3") and v.fingerprint != base.fingerprint
    assert v.defences == ("jpeg?quality=50&bpda=identity", "median?k=3") and v.defence_gradient == "bpda-identity, exact"
    again = load_victim(v.spec)                                         # workers reload it by its spec
    assert again.fingerprint == v.fingerprint and again.name == v.name
    x = torch.rand(2, 64, 128, 3) * 255
    assert torch.equal(v.act(x, [20.0, 20.0]), base.act(Median(k=3).transform(Jpeg(quality=50, bpda="identity")
                                                                               .transform(x)), [20.0, 20.0]))
    assert load_victim("highway-pilotnet+smooth?n=3").model.random is True
    assert load_victim("highway-pilotnet+smooth?n=3&eot=4&seed=3").name == "highway-pilotnet+smooth8x3-eot4-seed3"
    assert load_victim("highway-pilotnet+blur?sigma=1.2345678").spec.endswith("+blur?sigma=1.2345678")


@pytest.mark.parametrize("spec, message", [
    ("highway-pilotnet+jpg", "unknown defence 'jpg'; expected one of jpeg, median, bits, blur, smooth"),
    ("highway-pilotnet+jpeg?quality=0", "option quality='0': expected a integer in [1, 100]".replace("a integer", "an integer")),
    ("highway-pilotnet+median?k=4", "option k='4': expected an odd integer in [3, 9]"),
    ("highway-pilotnet+jpeg?q=75", "unknown option 'q'; expected quality=, bpda="),
    ("highway-pilotnet+smooth?sigma=nan", "option sigma='nan': expected a number in [0.5, 64]"),
    ("highway-pilotnet+bits?bpda=bpda", "option bpda='bpda': expected one of identity, none"),
    ("highway-pilotnet+jpeg?bpda=bpda", "option bpda='bpda': expected one of identity, approx, none"),
])
def test_bad_defence_terms_are_one_line_errors(spec, message):
    with pytest.raises(DefenceError, match=None) as err:
        load_victim(spec)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_path_with_a_plus_in_it_is_not_split(tmp_path):
    assert split_chain("runs/my+agent") == ("runs/my+agent", [])
    assert split_chain("torchscript:models/pilot+median.pt") == ("torchscript:models/pilot+median.pt", [])
    assert split_chain("sb3:ppo+blur.zip") == ("sb3:ppo+blur.zip", [])
    assert split_chain("torchscript:m.pt?steer_index=1+bits") == ("torchscript:m.pt?steer_index=1", [("bits", "")])
