import math

import numpy as np
import pytest
import torch
from torch import nn

from uniada_sim.storage.artifact import ArtifactError, load_perturbation, save_perturbation
from uniada_sim.attacks import ATTACKS, AttackError, get_attack
from uniada_sim.attacks.base import exp_loss
from uniada_sim.attacks.uniada import UniAda
from uniada_sim.metrics import Units, attack_metrics, signed_errors
from uniada_sim.perturb import apply_perturbation

FAST = {"uniada": {"epochs": 3}, "uniequal": {"epochs": 3}, "single-steer": {"epochs": 3},
        "single-acc": {"epochs": 3}, "deepbillboard": {"iterations": 8}, "deepmaneuver": {"iterations": 10}}


class Tiny(nn.Module):
    """A small batch-independent victim: (B, 16, 32, 3) levels + speed -> (B, 2)."""

    def __init__(self):
        super().__init__()
        self.frame_hw = (16, 32)
        self.conv = nn.Conv2d(3, 4, 4, stride=4)
        self.fc = nn.Linear(4 * 4 * 8 + 1, 2)

    def forward(self, x, s):
        f = torch.relu(self.conv(x.permute(0, 3, 1, 2) / 127.5 - 1)).flatten(1)
        return torch.tanh(self.fc(torch.cat([f, s.reshape(-1, 1) / 30], 1)))


@pytest.fixture
def victim():
    torch.manual_seed(0)
    return Tiny().eval()


@pytest.fixture
def clip():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (12, 16, 32, 3), dtype=np.uint8)
    frames[0] = 255
    frames[1] = 0  # saturated frames exercise the pixel-range projection
    return frames, np.full(12, 20.0, np.float32)


@pytest.mark.parametrize("name", sorted(ATTACKS))
def test_every_method_respects_eps_and_leaves_frames_alone(name, victim, clip):
    frames, speeds = clip
    before = frames.copy()
    res = get_attack(name, victim, eps=3.0, **FAST.get(name, {})).generate(frames, speeds)
    assert np.array_equal(frames, before)
    assert np.abs(res.tau).max() <= 3.0 + 1e-6
    assert res.tau.shape == ((16, 32, 3) if res.universal else (12, 16, 32, 3))
    adv = apply_perturbation(frames, res.tau)
    assert adv.min() >= 0 and adv.max() <= 255 and np.array_equal(adv, np.round(adv))


def test_loss_at_zero_perturbation_is_one_over_beta():
    pred = torch.tensor([0.3, -0.7, 0.0])
    for beta in (1.0, 2.0, 5.0):
        torch.testing.assert_close(exp_loss(pred, pred, 1, beta), torch.full((3,), 1 / beta))
        torch.testing.assert_close(exp_loss(pred, pred, -1, beta), torch.full((3,), 1 / beta))
    # moving in the attack direction lowers the loss
    assert exp_loss(torch.tensor(0.5), torch.tensor(0.0), 1, 2.0) < 0.5


def test_aws_update_matches_autograd(victim, clip):
    frames, speeds = clip
    att = UniAda(victim, eps=2.0, gamma=2.0)
    x = torch.as_tensor(frames[:5]).float().requires_grad_(True)
    s = torch.as_tensor(speeds[:5])
    clean = victim(x.detach(), s).detach()
    out = victim(x + 1.0, s)
    grads, losses = [], []
    for k, (col, d) in enumerate([(1, 1), (0, -1)]):
        loss = exp_loss(out[:, col], clean[:, col], d, att.beta)
        (g,) = torch.autograd.grad(loss.sum(), x, retain_graph=k == 0)
        grads.append(g)
        losses.append(loss.detach())
    grads, losses = torch.stack(grads), torch.stack(losses)
    # Per-image gradients from the batched pass equal those of a per-image loop.
    for i in range(5):
        xi = x[i:i + 1].detach().requires_grad_(True)
        li = exp_loss(victim(xi + 1.0, s[i:i + 1])[:, 1], clean[i:i + 1, 1], 1, att.beta).sum()
        (gi,) = torch.autograd.grad(li, xi)
        torch.testing.assert_close(gi[0], grads[0, i], atol=1e-7, rtol=1e-5)
    a0 = torch.tensor([0.6, 0.4])
    l0 = torch.full((2,), 1 / att.beta)
    got = att.aws_update(a0, grads, losses, l0, lr_grad=0.05)
    # Direct: f_i = |N_i(a) - target| with target detached; autograd on a.
    a = a0.clone().requires_grad_(True)
    norms = grads.flatten(2).norm(dim=2)                       # (C, B)
    n = (a.view(2, 1) * norms).mean(1)
    lr_ = losses.mean(1) / l0
    q = lr_ / lr_.mean()
    target = (n.mean() * q ** att.gamma).detach()
    (n - target).abs().sum().backward()
    new = a0 - 0.05 * a.grad
    new = torch.where(new > 0, new, a0)
    torch.testing.assert_close(got, new / new.sum())
    assert got.sum().item() == pytest.approx(1.0)


def test_aws_keeps_a_weight_that_would_turn_negative():
    att = UniAda(Tiny(), eps=2.0)
    grads = torch.stack([torch.full((2, 4), 10.0), torch.full((2, 4), 0.1)])
    losses = torch.tensor([[0.1, 0.1], [0.5, 0.5]])
    got = att.aws_update(torch.tensor([0.5, 0.5]), grads, losses, torch.full((2,), 0.5), lr_grad=1.0)
    # objective 0 would go to 0.5 - 20 < 0: kept at 0.5; objective 1 moves; then renormalised
    assert got[0] > 0 and got[1] > 0 and got.sum().item() == pytest.approx(1.0)


def test_gradient_floor():
    att = UniAda(Tiny(), theta=0.3)
    small = torch.full((10,), 0.01)
    assert att.floor(small).norm().item() == pytest.approx(0.3)
    big = torch.full((10,), 1.0)
    assert torch.equal(att.floor(big), big)
    zero = torch.zeros(10)
    assert torch.equal(att.floor(zero), zero)


def test_decay_schedule():
    att = UniAda(Tiny(), lr=0.2, lr_grad=0.005)
    assert att.schedule(0) == (0.2, 0.005) and att.schedule(49) == (0.2, 0.005)
    assert att.schedule(50) == pytest.approx((0.16, 0.004))
    assert att.schedule(249) == pytest.approx((0.2 * 0.8 ** 4, 0.005 * 0.8 ** 4))


def test_uniada_is_deterministic_under_a_seed(victim, clip):
    frames, speeds = clip
    a = UniAda(victim, eps=2.0, epochs=3, seed=5).generate(frames, speeds)
    b = UniAda(victim, eps=2.0, epochs=3, seed=5).generate(frames, speeds)
    c = UniAda(victim, eps=2.0, epochs=3, seed=6).generate(frames, speeds)
    assert np.array_equal(a.tau, b.tau) and not np.array_equal(a.tau, c.tau)
    assert len(a.traces["weights"]) == 3 * math.ceil(12 / 5)


def test_uniada_moves_outputs_in_the_asked_direction(victim, clip):
    frames, speeds = clip
    att = UniAda(victim, eps=8.0, epochs=20, lr=50.0, quantize=False)
    res = att.generate(frames, speeds)
    f, s = att.prepare(frames, speeds)
    me = att.joint_me(att.predict(f, s), att.predict(f, s, torch.as_tensor(res.tau)))
    assert me["steer"] > 0 and me["acc"] > 0


@pytest.mark.parametrize("eps", [0, -1, 256, float("nan")])
def test_bad_eps(victim, eps):
    with pytest.raises(AttackError, match=r"eps = .*expected pixel levels in \(0, 255\]"):
        get_attack("uniada", victim, eps=eps)


def test_bad_inputs(victim, clip):
    frames, speeds = clip
    att = get_attack("fgsm", victim, eps=2.0)
    with pytest.raises(AttackError, match="no frames"):
        att.generate(frames[:0], speeds[:0])
    with pytest.raises(AttackError, match=r"frames are \(16, 16\) \(H, W\) but the model expects \(16, 32\)"):
        att.generate(frames[:, :, :16], speeds)
    with pytest.raises(AttackError, match="dtype"):
        att.generate(frames.astype(np.float32), speeds)
    with pytest.raises(AttackError, match="unknown attack method"):
        get_attack("nope", victim)
    with pytest.raises(AttackError, match="direction for 'steer' is 2"):
        get_attack("uniada", victim, directions={"steer": 2})

    class NaNModel(Tiny):
        def forward(self, x, s):
            return super().forward(x, s) * torch.nan

    with pytest.raises(AttackError, match="NaN or inf"):
        get_attack("uniada", NaNModel().eval(), epochs=1).generate(frames, speeds)


def test_me_and_sr_against_hand_computed_values():
    clean = np.array([[0.0, 0.0], [0.1, -0.2], [0.5, 0.5]])
    adv = np.array([[0.2, 0.1], [0.1, -0.4], [0.3, 0.9]])
    units = Units(steer_deg=45.0, acc_scale=5.0)
    m = attack_metrics(clean, adv, {"steer": 1, "acc": -1}, units)
    # steer errors: +0.1, -0.2, +0.4 normalised -> +4.5, -9, +18 deg
    assert m["steer"]["ME"] == pytest.approx((4.5 - 9 + 18) / 3)
    assert m["steer"]["SR"]["2.25"] == pytest.approx(2 / 3) and m["steer"]["SR"]["18"] == 0.0
    assert m["steer"]["SR"]["13.5"] == pytest.approx(1 / 3)
    # acc with d = -1: -(0.2, 0, -0.2) * 5 = -1, 0, +1 m/s^2
    assert m["acc"]["ME"] == pytest.approx(0.0, abs=1e-12)
    assert m["acc"]["SR"]["0.5"] == pytest.approx(1 / 3)
    assert units.thresholds()["steer"] == (2.25, 9.0, 13.5, 18.0)
    assert units.thresholds()["acc"] == (0.5, 1.5, 2.5, 3.5)
    with pytest.raises(ValueError, match="NaN"):
        signed_errors(clean, adv * np.nan, {"steer": 1}, units)


def test_units_follow_the_scenario_ranges():
    u = Units.from_ranges((-5.0, 5.0), (-0.15, 0.15))
    assert u.steer_deg == pytest.approx(math.degrees(0.15)) and u.acc_scale == 5.0


def test_artifact_roundtrip_and_rejections(tmp_path):
    tau = np.random.default_rng(0).uniform(-2, 2, (16, 32, 3)).astype(np.float32)
    path = save_perturbation(tmp_path / "p.npz", tau, {"method": "uniada", "universal": True, "eps": 2.0},
                             {"loss": [0.5, 0.4]})
    p = load_perturbation(path, traces=True)
    assert np.array_equal(p.tau, tau) and p.universal and p.traces["loss"].tolist() == [0.5, 0.4]
    assert load_perturbation(path).traces == {}                     # an injection reads tau alone
    save_perturbation(tmp_path / "big.npz", tau * 2, {"method": "x", "universal": True, "eps": 2.0})
    with pytest.raises(ArtifactError, match="exceeds its eps"):
        load_perturbation(tmp_path / "big.npz")
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(ArtifactError, match="not a perturbation artifact"):
        load_perturbation(tmp_path / "foreign.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ArtifactError, match="unreadable"):
        load_perturbation(tmp_path / "junk.npz")


def test_defaults_are_the_authors_convention_and_paper_table_is_a_preset(victim, clip):
    frames, speeds = clip
    assert ATTACKS["uniada"].hyperparameters()["lr"] == pytest.approx(2 / 255)
    att = get_attack("uniada", victim, eps=4.0, epochs=4)
    assert (att.grad_space, att.lr_grad, att.theta) == ("unit", 0.4, 0.3)
    table = get_attack("uniada", victim, eps=4.0, preset="paper-table", epochs=4)
    assert (table.grad_space, table.lr, table.lr_grad) == ("pixel", 0.2, 0.005)
    unit, pixel = att.generate(frames, speeds), table.generate(frames, speeds)
    # the same search: [0, 1] gradients are 255x larger, so the authors' steps move tau much further
    assert unit.stats["max_abs_tau"] > 5 * pixel.stats["max_abs_tau"]
    w = np.asarray(unit.traces["weights"])
    assert np.abs(w - 0.5).max() > 0.05 and np.abs(np.asarray(pixel.traces["weights"]) - 0.5).max() < 0.01
    with pytest.raises(AttackError, match="unknown preset 'nope'; its presets: authors, paper-table"):
        get_attack("uniada", victim, preset="nope")
    with pytest.raises(AttackError, match="unknown parameter 'epoch'"):
        get_attack("uniada", victim, epoch=3)


def test_injection_stats_count_what_survives_uint8_rounding(victim, clip):
    frames, speeds = clip
    att = get_attack("fgsm", victim, eps=2.0)
    f, _ = att.prepare(frames, speeds)
    tiny = att.injection_stats(f, torch.full((16, 32, 3), 0.3))
    assert tiny["changed_pixels"] == 0 and tiny["survival"] == 0.0 and tiny["max_abs_over_eps"] == pytest.approx(0.15)
    half = att.injection_stats(f, torch.full((16, 32, 3), 0.6))
    # +0.6 rounds up every value but those already at 255 (clipped: the all-white frame and a few others)
    assert half["survival"] == pytest.approx((frames < 255).mean()) and 0.9 < half["survival"] < 11 / 12


def test_authors_baselines_pa_four_steps_deepmaneuver_one_sided(victim, clip):
    frames, speeds = clip
    pa = get_attack("pa", victim, eps=8.0).generate(frames, speeds)
    assert np.abs(pa.tau).max() <= 4.0 + 1e-6                   # 4 steps of 1 level at every eps
    reach = get_attack("pa", victim, eps=8.0, preset="reach-bound").generate(frames, speeds)
    assert np.abs(reach.tau).max() == pytest.approx(8.0)
    dm = get_attack("deepmaneuver", victim, eps=3.0, iterations=5).generate(frames, speeds)
    assert dm.tau.min() >= 0.0 and dm.tau.max() == pytest.approx(3.0)
    sym = get_attack("deepmaneuver", victim, eps=3.0, iterations=5, preset="symmetric").generate(frames, speeds)
    assert sym.tau.min() < 0.0
    db = get_attack("deepbillboard", victim, eps=3.0, iterations=6, keep="best")
    assert db.params()["keep"] == "best" and db.params()["score"] == "abs-sum"


@pytest.mark.parametrize("method", ["fgsm", "pa", "uniada", "deepbillboard", "deepmaneuver"])
def test_attacks_run_the_model_in_eval_mode_and_give_it_back_in_its_own(method):
    from uniada_sim.attacks import get_attack

    class Spy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(8 * 8 * 3, 2)
            self.seen = set()

        def forward(self, x, s):
            self.seen.add(self.training)
            return torch.tanh(self.lin(x.reshape(len(x), -1) / 255))

    model = Spy().train()
    model.lin.eval()                        # a submodule in another mode than its parent: each comes back as it was
    params = {"uniada": {"epochs": 2}, "deepbillboard": {"iterations": 2}, "deepmaneuver": {"iterations": 2}}.get(method, {})
    attack = get_attack(method, model, eps=2.0, params=params)
    frames = np.random.default_rng(0).integers(0, 255, (6, 8, 8, 3), dtype=np.uint8)
    result = attack.generate(frames, np.full(6, 20.0, np.float32))
    assert model.seen == {False} and model.training is True and model.lin.training is False
    assert float(np.abs(result.tau).max()) <= 2.0 + 1e-6


def test_a_version_1_artifact_reads_its_agent_weights_field_as_the_victim_fingerprint(tmp_path):
    """Artifact format 2 renamed ``agent_weights_sha256`` (any victim makes artifacts, not only agents) to
    ``victim_fingerprint``; files of version 1, the shipped ones included, still load."""
    import json
    from pathlib import Path

    from uniada_sim.storage.artifact import ARTIFACT_VERSION

    sha = "ab" * 32
    meta = {"format": "uniada-sim-perturbation", "format_version": 1, "method": "uniada", "universal": True,
            "eps": 2.0, "agent_weights_sha256": sha}
    np.savez(tmp_path / "old.npz", tau=np.zeros((4, 4, 3), np.float32), metadata=json.dumps(meta))
    got = load_perturbation(tmp_path / "old.npz").metadata
    assert ARTIFACT_VERSION == 2 and got["format_version"] == 2 and got["victim_fingerprint"] == sha
    assert "agent_weights_sha256" not in got
    shipped = Path(__file__).parent.parent / "perturbations" / "highway-pilotnet-uniada-eps2.npz"
    assert len(load_perturbation(shipped).metadata["victim_fingerprint"]) == 64
    save_perturbation(tmp_path / "new.npz", np.zeros((4, 4, 3), np.float32),
                      {"method": "uniada", "universal": True, "eps": 2.0, "victim_fingerprint": sha})
    assert json.loads(str(np.load(tmp_path / "new.npz")["metadata"]))["format_version"] == 2  # written as v2
