import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from uniada_sim.policies import checkpoint as checkpoint_mod
from uniada_sim.policies import train as train_mod
from uniada_sim.policies import train_data
from uniada_sim.policies.models import build_model
from uniada_sim.policies.train import train
from uniada_sim.policies.train_config import TrainConfig


def _cfg(short_toml, out):
    return TrainConfig(scenario=str(short_toml), arch="pilotnet", out=str(out), seed=3, clean_episodes=1,
                       noisy_episodes=1, epochs=2, dagger_iters=1, dagger_episodes=1, dagger_epochs=1,
                       dagger_noise_from=1, final_epochs=1, batch_size=8, workers=1)


def _interrupt_at_checkpoint(monkeypatch, n: int) -> None:
    """Make the n-th checkpoint save raise KeyboardInterrupt right after it is written."""
    calls = {"n": 0}
    orig = checkpoint_mod.save_checkpoint

    def save_then_interrupt(*args, **kw):
        orig(*args, **kw)
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint_mod, "save_checkpoint", save_then_interrupt)


@pytest.mark.slow
def test_training_is_seeded_and_resumable(short_toml, tmp_path, monkeypatch):
    a = train(_cfg(short_toml, tmp_path / "a"), log=lambda *_: None)
    b = train(_cfg(short_toml, tmp_path / "b"), log=lambda *_: None)
    wa, wb = load_file(str(tmp_path / "a/model.safetensors")), load_file(str(tmp_path / "b/model.safetensors"))
    assert a["frames"] == b["frames"] > 0
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # same seed -> identical weights on the CPU
    assert [r["stage"] for r in a["log"] if "epoch" in r] == ["bc", "bc", "dagger1", "final"]

    _interrupt_at_checkpoint(monkeypatch, 1)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(short_toml, tmp_path / "c"), log=lambda *_: None)
    assert (tmp_path / "c/checkpoint.pt").is_file() and not (tmp_path / "c/model.safetensors").exists()
    lines = []
    c = train(_cfg(short_toml, tmp_path / "c"), resume=True, log=lines.append)
    # the training log survives the interruption: same rows (stage, epoch, loss) as the uninterrupted run
    assert c["log"] == a["log"]
    assert any("resuming" in ln and "stage bc epoch 1" in ln for ln in lines)
    wc = load_file(str(tmp_path / "c/model.safetensors"))
    assert all(torch.equal(wa[k], wc[k]) for k in wa)  # interrupted + resumed == uninterrupted
    ckpt = torch.load(tmp_path / "c/checkpoint.pt", weights_only=True)  # tensors and plain types only
    assert ckpt["stage"] == "final"


@pytest.mark.slow
def test_weight_average_is_shipped_and_survives_resume(short_toml, tmp_path, monkeypatch):
    from dataclasses import replace

    cfg = replace(_cfg(short_toml, tmp_path / "a"), final_epochs=0, ema=0.9)
    train(cfg, log=lambda *_: None)
    shipped = load_file(str(tmp_path / "a/model.safetensors"))
    ckpt = torch.load(tmp_path / "a/checkpoint.pt", weights_only=True)
    raw, avg = ckpt["model"], ckpt["average"]
    # what ships is the average, not the last step's weights
    assert all(torch.equal(shipped[k], avg[k]) for k in shipped)
    assert any(not torch.equal(shipped[k], raw[k]) for k in shipped)
    assert int(avg["__steps__"]) > 0

    _interrupt_at_checkpoint(monkeypatch, 1)
    with pytest.raises(KeyboardInterrupt):
        train(replace(cfg, out=str(tmp_path / "b")), log=lambda *_: None)
    from uniada_sim.policies.checkpoint import TrainResumeError

    with pytest.raises(TrainResumeError, match=r"--resume with other settings than the interrupted run \(ema 0.9 -> 0.5\)"):
        train(replace(cfg, out=str(tmp_path / "b"), ema=0.5), resume=True, log=lambda *_: None)
    train(replace(cfg, out=str(tmp_path / "b")), resume=True, log=lambda *_: None)
    resumed = load_file(str(tmp_path / "b/model.safetensors"))
    assert all(torch.equal(shipped[k], resumed[k]) for k in shipped)  # the average resumes exactly


@pytest.mark.slow
def test_validation_selects_the_stage_with_fewest_failures(short_toml, tmp_path, monkeypatch):
    import json
    from dataclasses import replace

    # validation outcomes by stage: bc 2 failures, dagger1 0, final 1 -> dagger1's weights ship
    outcomes = {"bc": 2, "dagger1": 0, "final": 1}
    seen = []

    def fake_validate(cfg, arch_kwargs, state):
        stage = list(outcomes)[len(seen)]
        seen.append({k: v.clone() for k, v in state.items()})
        return outcomes[stage]

    monkeypatch.setattr(train_mod, "validate", fake_validate)
    cfg = replace(_cfg(short_toml, tmp_path / "a"), select_episodes=3)
    lines = []
    train(cfg, log=lines.append)
    shipped = load_file(str(tmp_path / "a/model.safetensors"))
    assert len(seen) == 3
    assert all(torch.equal(shipped[k], seen[1][k]) for k in shipped)
    assert any(not torch.equal(shipped[k], seen[2][k]) for k in shipped)
    assert any("shipping the weights after dagger1 (0 of 3" in ln for ln in lines)
    stored = json.loads((tmp_path / "a/config.json").read_text())
    assert [(r["stage"], r["validation_failures"]) for r in stored["selection"]] == list(outcomes.items())

    # interrupted right after bc's validation: resuming neither repeats nor skips a validation
    seen.clear()
    _interrupt_at_checkpoint(monkeypatch, cfg.epochs + 1)  # two epoch checkpoints, then bc's validation
    with pytest.raises(KeyboardInterrupt):
        train(replace(cfg, out=str(tmp_path / "b")), log=lambda *_: None)
    assert len(seen) == 1
    train(replace(cfg, out=str(tmp_path / "b")), resume=True, log=lambda *_: None)
    assert len(seen) == 3
    resumed = load_file(str(tmp_path / "b/model.safetensors"))
    assert all(torch.equal(shipped[k], resumed[k]) for k in shipped)


def test_a_policy_that_stands_still_for_5_s_has_stalled():
    """Validation's rule is the closed loop's (uniada_sim/sim/outcomes.py): 25 decisions at 5 Hz."""
    import numpy as np

    from uniada_sim.sim import outcomes

    assert train_data.stalled is outcomes.stalled
    assert train_data.stalled(np.r_[np.full(10, 8.0), np.zeros(25)], 5)         # brakes for a curve, never drives on
    assert not train_data.stalled(np.r_[np.zeros(24), [1.0], np.zeros(24)], 5)   # stops shorter than 5 s, twice
    assert not train_data.stalled(np.full(200, 0.6), 5)                          # slow is not stalled


def test_validation_counts_crashes_off_road_exits_and_stalls(short_toml, tmp_path, monkeypatch):
    import numpy as np

    drove, stood = np.full(50, 8.0), np.r_[np.full(10, 8.0), np.zeros(25)]
    eps = [(None, drove, None, False, False), (None, drove, None, True, False), (None, drove, None, False, True),
           (None, stood, None, False, False), (None, stood[:-1], None, False, False)]   # the last stood 4.8 s
    monkeypatch.setattr(train_data, "episodes", lambda jobs, workers, desc: iter(eps[:len(jobs)]))
    cfg = TrainConfig(scenario=str(short_toml), out=str(tmp_path), select_episodes=len(eps))
    assert train_data.validate(cfg, {}, {}) == 3


def test_weight_average_follows_the_weights():
    from uniada_sim.policies.fitting import WeightAverage

    lin = torch.nn.Linear(2, 1)
    with torch.no_grad():
        lin.weight.zero_()
    avg = WeightAverage(lin, 0.5)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    avg.update(lin)  # warm-up decay min(0.5, 1/10) = 0.1: 0.1 * 0 + 0.9 * 1
    assert torch.allclose(avg.state["weight"], torch.full((1, 2), 0.9))
    for _ in range(30):
        avg.update(lin)
    assert torch.allclose(avg.state["weight"], torch.ones(1, 2))
    with pytest.raises(ValueError, match=r"ema = 1.5: expected a decay in \(0, 1\)"):
        WeightAverage(lin, 1.5)


def test_card_train_command_reproduces_the_config():
    import shlex
    from dataclasses import asdict

    from uniada_sim.policies.card import train_command
    from uniada_sim.cli import build_parser
    from uniada_sim.policies.train import _jsonable

    from uniada_sim.cli_options import TRAIN_SKIP, dataclass_from_args
    from uniada_sim.sim.expert_config import ExpertConfig

    cfg = TrainConfig(scenario="racetrack", out="agents/racetrack-pilotnet", expert=ExpertConfig(lane_changes=False),
                      dagger_iters=7, dagger_noise_from=99, noise_std=(0.2, 0.1), lr=5e-4)
    stored = {"scenario": cfg.scenario, "arch": cfg.arch, "train_config": _jsonable(asdict(cfg))}
    cmd = train_command(stored, "racetrack-pilotnet")
    assert "--dagger-iters 7" in cmd and "--expert-lane-changes false" in cmd and "--epochs" not in cmd
    args = build_parser().parse_args(shlex.split(cmd)[1:])
    rebuilt = dataclass_from_args(TrainConfig, args, TRAIN_SKIP)
    assert _jsonable(asdict(rebuilt)) == stored["train_config"]


def test_teacher_options_reach_the_expert_and_the_card():
    from dataclasses import asdict

    from uniada_sim.policies.card import teacher_description
    from uniada_sim.sim.expert import ExpertConfig
    from uniada_sim.policies.train import _jsonable
    from uniada_sim.policies.train_config import teacher_kwargs

    # An agent trained before these options existed stored none of them: its teacher is the default one.
    old = {"expert_lane_changes": True, "expert_heading_time": 0.2}
    assert ExpertConfig(**teacher_kwargs(old)) == ExpertConfig()
    assert teacher_description(old) == ""
    cfg = TrainConfig(expert=ExpertConfig(lane_changes=False, curve_decel=1.5, leader_range=60.0, max_lateral_acc=2.5))
    teacher = ExpertConfig(**teacher_kwargs(_jsonable(asdict(cfg))))
    assert (teacher.curve_decel, teacher.leader_range, teacher.max_lateral_acc, teacher.lane_changes) == (1.5, 60.0, 2.5, False)
    text = teacher_description(_jsonable(asdict(cfg)))
    assert "MOBIL lane changes switched off" in text and "1.5 m/s^2 braking" in text
    assert "up to 60 m" in text and "2.5 m/s^2 lateral" in text and "softened" not in text
    # the shipped agents stored the flat expert_<field> keys: they still give their teacher and config
    from uniada_sim.policies.train_config import train_config_from

    stored = json.loads((Path("agents") / "racetrack-pilotnet" / "config.json").read_text())["train_config"]
    assert any(k.startswith("expert_") for k in stored) and "expert" not in stored
    old_cfg = train_config_from(stored)
    assert asdict(old_cfg.expert) == {**asdict(ExpertConfig()), **teacher_kwargs(stored)}
    assert old_cfg.expert.lane_changes == stored["expert_lane_changes"]


def test_universal_adversary_ascends_the_imitation_loss_within_eps():
    from uniada_sim.policies.fitting import UniversalAdversary, loss_fn
    from uniada_sim.policies.train_config import TrainConfig

    cfg = TrainConfig(adv_eps=2.0, adv_step=0.5, adv_fraction=1.0, aug_noise=0.0)
    torch.manual_seed(0)
    model = build_model("pilotnet").eval()
    g = torch.Generator().manual_seed(0)
    x = torch.rand(16, 64, 128, 3) * 255
    s, lab = torch.full((16,), 20.0), torch.zeros(16, 2)
    adv = UniversalAdversary((64, 128, 3), cfg)
    before = loss_fn(model, x, s, lab, cfg)[1].item()
    for _ in range(8):  # the model stays fixed: only delta moves
        xa, d = adv.apply(x, g)
        loss_fn(model, xa, s, lab, cfg)[0].backward()
        adv.ascend(d)
    after = loss_fn(model, (x + adv.delta).clamp(0, 255), s, lab, cfg)[1].item()
    assert after > before
    assert adv.delta.abs().max() <= 2.0 and adv.stats()["adv_max_abs"] == 2.0
    half = UniversalAdversary((64, 128, 3), TrainConfig(adv_eps=2.0, adv_fraction=0.5))
    half.delta += 1.0
    xa, _ = half.apply(x, g)
    moved = (xa - x).flatten(1).abs().amax(1) > 0
    assert 0 < int(moved.sum()) < 16                                       # a fraction of the batch, not all


def test_adversarial_training_flags_are_checked_and_named_in_the_card():
    from uniada_sim.policies.card import training_defence
    from uniada_sim.policies.train_config import TrainConfig

    assert "--adv-fraction 0.0: expected a fraction in (0, 1]" in TrainConfig(adv_fraction=0.0).problems()
    assert any(p.startswith("--adv-step 3.0: expected a step in (0, --adv-eps 2.0]")
               for p in TrainConfig(adv_eps=2.0, adv_step=3.0).problems())
    assert training_defence({"aug_noise": 0.0}).startswith("none (photometric augmentation only")
    assert training_defence({"aug_noise": 12.0}).startswith("pixel-noise augmentation (uniform / sign noise up to ±12")
    text = training_defence({"aug_noise": 0.0, "adv_eps": 2.0, "adv_step": 0.25, "adv_fraction": 0.5})
    assert text.startswith("universal adversarial training (Shafahi et al. 2020)") and "±2 levels" in text \
        and "50% of the training frames" in text
