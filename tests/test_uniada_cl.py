"""uniada-cl (closed-loop rounds on the attacked victim's own states) and universal adversarial training."""
import numpy as np
import pytest
import torch

from uniada_sim.cli import main
from uniada_sim.policies.agents import save_agent
from uniada_sim.policies.models import build_model

TINY_CL = {"epochs": 2, "rounds": 2, "round_episodes": 1, "episode_steps": 8, "round_frames": 10, "round_epochs": 2}


@pytest.fixture
def tiny_victim(tmp_path):
    from uniada_sim.victims import load_victim

    torch.manual_seed(0)
    folder = save_agent(tmp_path / "tiny", build_model("pilotnet").eval(), "pilotnet", {"height": 64, "width": 128},
                        "highway")
    return load_victim(str(folder))


def test_uniada_cl_continues_the_uniada_artifact_on_states_driven_under_it(tmp_path, tiny_victim, short_toml,
                                                                             monkeypatch):
    from uniada_sim.evaluation.generate import ensure_perturbation
    from uniada_sim.evaluation.seeds import GENERATION_SEED
    from uniada_sim.storage.artifact import load_perturbation

    monkeypatch.chdir(tmp_path)
    path = ensure_perturbation(tiny_victim, str(short_toml), "uniada-cl", 2.0, params=TINY_CL)
    pert = load_perturbation(path)
    meta = pert.metadata
    assert meta["method"] == "uniada-cl" and meta["hyperparameters"]["rounds"] == 2
    # round 0 is the uniada artifact of the same UniAda settings, generated once and kept beside it
    base = load_perturbation(next(p for p in (tmp_path / "runs/perturbations").glob("tiny-uniada-*-eps2.npz")
                                  if "uniada-cl" not in p.name))
    assert base.metadata["method"] == "uniada" and base.metadata["hyperparameters"]["epochs"] == 2
    assert meta["generation_seeds"] == [GENERATION_SEED, GENERATION_SEED + 1000, GENERATION_SEED + 2000]
    rounds = meta["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2]
    steps = [sum(e["steps"] for e in r["episodes"]) for r in rounds[1:]]
    assert all(0 < n <= 8 for n in steps)                                  # episode_steps caps each episode
    assert [r["frames_aggregated"] for r in rounds[1:]] == [steps[0], steps[0] + steps[1]]  # all rounds' states
    assert all(r["frames_optimised"] == min(10, r["frames_aggregated"]) for r in rounds[1:])
    assert all(r["drive_s"] >= 0 and r["optimise_s"] >= 0 for r in rounds[1:])
    assert rounds[0]["seeds"] == [GENERATION_SEED] and "round1_loss" in pert.traces and "round2_loss" in pert.traces
    assert 0 < np.abs(pert.tau).max() <= 2.0 + 1e-6
    assert not np.array_equal(pert.tau, base.tau)                          # the rounds changed tau
    from uniada_sim.evaluation.jobs import artifact_line

    line = artifact_line(path)                                             # what compare's report says of it
    assert "uniada-cl preset authors" in line and "generation episodes failed under tau_0..: " in line
    assert f"{rounds[1]['failures']}/1, {rounds[2]['failures']}/1 (seeds 50000-52000" in line
    # asked again with the same settings: found, not generated
    assert ensure_perturbation(tiny_victim, str(short_toml), "uniada-cl", 2.0, params=TINY_CL, log=print) == path


def test_warm_start_continues_from_the_given_tau_and_weights(tiny_victim):
    from uniada_sim.attacks import get_attack

    frames = np.random.default_rng(0).integers(0, 255, (6, 64, 128, 3), dtype=np.uint8)
    speeds = np.full(6, 20.0, np.float32)
    start = np.random.default_rng(1).uniform(-2, 2, (64, 128, 3)).astype(np.float32)
    frozen = get_attack("uniada", tiny_victim.model, params={"epochs": 1, "lr": 0.0, "lr_grad": 0.0}, eps=2.0)
    frozen.warm_start(start, [0.9, 0.1])
    res = frozen.generate(frames, speeds)
    assert np.allclose(res.tau, start)                                     # lr 0: tau stays where it started
    assert np.allclose(res.traces["weights"][0], [0.9, 0.1])               # and the AWS weights too
    too_big = get_attack("uniada", tiny_victim.model, params={"epochs": 1, "lr": 0.0}, eps=1.0)
    too_big.warm_start(start)
    assert np.abs(too_big.generate(frames, speeds).tau).max() <= 1.0       # projected onto the new eps


def test_frame_weights_favour_frames_before_a_failure_and_off_centre():
    from uniada_sim.evaluation.seeds import round_seeds
    from uniada_sim.evaluation.uniada_cl import frame_weights

    w = frame_weights(np.array([0.0, 0.0, 0.0, 2.0]), failed_at=3, frequency=1.0, fail_weight=3.0, offset_weight=1.0)
    assert w[0] == 1.0 and w[1] == pytest.approx(2.0) and w[2] == pytest.approx(3.0) and w[3] == pytest.approx(5.0)
    assert frame_weights(np.zeros(3), failed_at=None, frequency=5.0, fail_weight=3.0, offset_weight=0.0).tolist() \
        == [1.0, 1.0, 1.0]
    assert round_seeds(2, 3) == [52000, 52001, 52002] and max(round_seeds(9, 999)) < 100_000


def test_evaluation_refuses_seeds_an_artifact_was_generated_on(tmp_path, tiny_victim, short_toml):
    from uniada_sim.evaluation.closed_loop import evaluate
    from uniada_sim.evaluation.conditions import Condition
    from uniada_sim.evaluation.seeds import SeedOverlapError
    from uniada_sim.storage.artifact import save_perturbation

    path = save_perturbation(tmp_path / "p.npz", np.zeros((64, 128, 3), np.float32),
                             {"method": "uniada-cl", "universal": True, "eps": 2.0, "generation_seeds": [51000, 51001],
                              "agent_weights_sha256": tiny_victim.fingerprint})
    cond = [Condition("clean", "clean"), Condition("cl", "universal", str(path), 2.0)]
    with pytest.raises(SeedOverlapError, match=r"generated on seeds \[51001\], which are evaluation seeds here "
                                               r"\(51001..51002\)"):
        evaluate(tiny_victim, str(short_toml), cond, episodes=2, seed=51001, backend="serial")


def test_compare_refuses_generation_seeds_before_generating(tmp_path, tiny_victim, short_toml, monkeypatch):
    from uniada_sim.attacks import AttackError, get_attack
    from uniada_sim.evaluation.jobs import compare_conditions
    from uniada_sim.evaluation.seeds import SeedOverlapError

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SeedOverlapError, match=r"--conditions uniada-cl \(generated here\): generated on seeds "
                                               r"\[52000, 52001\]"):
        compare_conditions(tiny_victim, str(short_toml), [], ["uniada-cl"], 2.0, params={"uniada-cl": TINY_CL | {
            "round_episodes": 2}}, seed=52000, episodes=2)
    assert not (tmp_path / "runs").exists()                                # nothing generated first
    with pytest.raises(AttackError, match="rounds = 10: expected a whole number >= 1 and <= 9"):
        get_attack("uniada-cl", tiny_victim.model, params={"rounds": 10})


def test_attack_and_offline_send_uniada_cl_to_compare(capsys, short_recording, tiny_victim):
    with pytest.raises(SystemExit, match="--method uniada-cl: it drives the victim between rounds"):
        main(["attack", "--victim", tiny_victim.spec, "--recording", str(short_recording), "--method", "uniada-cl",
              "--out", "never.npz"])
    with pytest.raises(SystemExit, match="offline: --methods uniada-cl: it drives the victim between rounds"):
        main(["offline", "--victim", tiny_victim.spec, "--recording", str(short_recording), "--methods", "uniada-cl"])


# -- universal adversarial training -------------------------------------------

def test_universal_adversary_ascends_the_imitation_loss_within_eps():
    from uniada_sim.policies.train import UniversalAdversary, loss_fn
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
