"""uniada-cl: closed-loop rounds on the attacked victim's own states (universal adversarial training: test_train)."""
import numpy as np
import pytest
import torch

from uniada_sim.workers import Pool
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
    from uniada_sim.generation.generate import Generation
    from uniada_sim.evaluation.seeds import GENERATION_SEED
    from uniada_sim.storage.artifact import load_perturbation

    monkeypatch.chdir(tmp_path)
    path = Generation(tiny_victim, str(short_toml), "uniada-cl", 2.0, params=TINY_CL).ensure()
    pert = load_perturbation(path, traces=True)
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
    assert meta["hyperparameters"]["near_miss"] is True                    # the default, recorded
    assert all({"closest_call_s", "peak_danger"} <= set(e) for r in rounds[1:] for e in r["episodes"])
    assert all(set(r) >= {"frames_optimised", "aws_weights", "max_abs_tau"} for r in rounds[1:])
    assert 0 < np.abs(pert.tau).max() <= 2.0 + 1e-6
    assert not np.array_equal(pert.tau, base.tau)                          # the rounds changed tau
    from uniada_sim.evaluation.report import artifact_line

    line = artifact_line(path)                                             # what compare's report says of it
    assert "uniada-cl preset authors" in line and "generation episodes failed under tau_0..: " in line
    assert f"{rounds[1]['failures']}/1, {rounds[2]['failures']}/1 (seeds 50000-52000" in line
    # asked again with the same settings: found, not generated
    assert Generation(tiny_victim, str(short_toml), "uniada-cl", 2.0, params=TINY_CL).ensure(log=print) == path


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
    from uniada_sim.generation.uniada_cl import frame_weights

    w = frame_weights(np.array([0.0, 0.0, 0.0, 2.0]), failed_at=3, frequency=1.0, fail_weight=3.0, offset_weight=1.0)
    assert w[0] == 1.0 and w[1] == pytest.approx(2.0) and w[2] == pytest.approx(3.0) and w[3] == pytest.approx(5.0)
    assert frame_weights(np.zeros(3), failed_at=None, frequency=5.0, fail_weight=3.0, offset_weight=0.0).tolist() \
        == [1.0, 1.0, 1.0]
    assert round_seeds(2, 3) == [52000, 52001, 52002] and max(round_seeds(9, 999)) < 100_000


def _old_frame_weights(lateral, failed_at, frequency, fail_weight, offset_weight):
    """HEAD's frame_weights before the near-miss term, verbatim (the reference near_miss=False must match)."""
    w = 1.0 + offset_weight * np.abs(lateral) / 2.0
    if failed_at is not None:
        before_s = (failed_at - np.arange(len(lateral))) / frequency
        w = w + fail_weight * np.clip(1.0 - before_s / 3.0, 0.0, None) * (before_s >= 0)
    return w


def test_near_miss_weights_a_non_failing_episode_before_its_closest_call():
    from uniada_sim.generation.rounds import closest_call, danger, frame_weights

    # 5 Hz, 30 steps: drifting to 1 m off centre at step 10, a lead vehicle at ttc 1 s at step 20
    lateral = np.zeros(30)
    lateral[10] = 1.0
    ttc = np.full(30, np.inf)
    ttc[20] = 1.0
    ttc[25] = 4.0
    d = danger(lateral, ttc)
    assert d[10] == 0.5 and d[20] == 1.0 and d[25] == 0.5 and d[0] == 0.0
    assert closest_call(lateral, ttc) == (20, 1.0)
    assert closest_call(np.zeros(0), np.zeros(0)) == (None, 0.0)
    old = frame_weights(lateral, None, 5.0, 2.0, 1.0, ttc=ttc, near_miss=False)
    new = frame_weights(lateral, None, 5.0, 2.0, 1.0, ttc=ttc, near_miss=True)
    # the 3 s (15 decisions) before the closest call gain fail_weight min(1, d) (1 - dt / 3 s), the rest nothing
    gain = new - old
    assert np.all(gain[6:21] > 0) and np.all(gain[:6] == 0) and np.all(gain[21:] == 0)
    assert gain[20] == pytest.approx(2.0) and gain[15] == pytest.approx(2.0 * (1 - 1.0 / 3.0))
    assert np.all(new >= old) and new[10] > old[10] > 1.0                  # the lane-offset term still counts
    # a weaker closest call (0.6 m off centre, no traffic) gets the term scaled by d_peak = 0.3
    weak = np.zeros(10)
    weak[9] = 0.6
    g = frame_weights(weak, None, 1.0, 2.0, 0.0, near_miss=True) - 1.0
    assert g[9] == pytest.approx(0.6) and g[8] == pytest.approx(0.4) and g[6] == pytest.approx(0.0)
    # a failure keeps its full weight and ignores the closest call; no danger at all: nothing added
    fail = frame_weights(lateral, 25, 5.0, 2.0, 1.0, ttc=ttc, near_miss=True)
    assert np.array_equal(fail, _old_frame_weights(lateral, 25, 5.0, 2.0, 1.0)) and fail[25] == pytest.approx(3.0)
    assert frame_weights(np.zeros(4), None, 5.0, 2.0, 1.0, ttc=np.full(4, np.inf), near_miss=True).tolist() == [1.0] * 4


def test_near_miss_off_reproduces_the_old_weights_exactly():
    from uniada_sim.generation.rounds import frame_weights

    rng = np.random.default_rng(3)
    for n, failed_at in ((40, None), (40, 39), (40, 7), (1, None), (1, 0), (0, None)):
        lateral = rng.normal(0, 1, n)
        ttc = rng.uniform(0.1, 20.0, n)
        for fw, ow, hz in ((2.0, 1.0, 5.0), (3.5, 0.0, 15.0)):
            old = _old_frame_weights(lateral, failed_at, hz, fw, ow)
            assert np.array_equal(frame_weights(lateral, failed_at, hz, fw, ow), old)
            assert np.array_equal(frame_weights(lateral, failed_at, hz, fw, ow, ttc=ttc, near_miss=False), old)
    from uniada_sim.generation import uniada_cl

    from uniada_sim.generation import rounds
    assert uniada_cl.frame_weights is rounds.frame_weights and uniada_cl.OffsetsSeen is rounds.OffsetsSeen
    assert (uniada_cl.FAILURE_HORIZON_S, uniada_cl.HALF_LANE_M) == (3.0, 2.0)   # the old imports still work


def test_run_rounds_drives_then_optimises_on_the_aggregate_and_times_both():
    import time

    from uniada_sim.generation.rounds import run_rounds

    calls, lines = [], []

    def drive(k, seeds):
        calls.append(("drive", k, list(seeds)))
        time.sleep(0.02)
        return [(k, s, t) for s in seeds for t in range(k)], [{"seed": s, "failure": s == 21} for s in seeds]

    def optimise(k, seen):
        calls.append(("optimise", k, list(seen)))
        time.sleep(0.01)
        return {"max_abs_tau": 0.5 * k}

    rows = run_rounds(2, lambda k: [10 * k, 10 * k + 1], drive, optimise, log=lines.append, name="test")
    # each round drives first, then optimises on every frame seen so far, in driving order
    assert [c[:2] for c in calls] == [("drive", 1), ("optimise", 1), ("drive", 2), ("optimise", 2)]
    assert calls[1][2] == [(1, 10, 0), (1, 11, 0)]
    assert calls[3][2] == calls[1][2] + [(2, 20, 0), (2, 20, 1), (2, 21, 0), (2, 21, 1)]
    assert [r["round"] for r in rows] == [1, 2] and rows[1]["seeds"] == [20, 21]
    assert [r["failures"] for r in rows] == [0, 1] and [r["frames_aggregated"] for r in rows] == [2, 6]
    assert all(set(r) >= {"round", "seeds", "episodes", "failures", "frames_aggregated", "drive_s", "optimise_s"}
               for r in rows)
    assert all(r["drive_s"] >= 0.0 and r["optimise_s"] >= 0.0 for r in rows) and rows[1]["max_abs_tau"] == 1.0
    assert rows[0]["episodes"] == [{"seed": 10, "failure": False}, {"seed": 11, "failure": False}]
    assert len(lines) == 2 and lines[1].startswith("  test round 2/2: under the attack of round 1 1/2 generation")
    # first=0 for an attack whose round 0 is driven too (a world texture from grey)
    assert [r["round"] for r in run_rounds(2, lambda k: [k], drive, optimise, log=lines.append, first=0)] == [0, 1]


def test_evaluation_refuses_seeds_an_artifact_was_generated_on(tmp_path, tiny_victim, short_toml):
    from uniada_sim.evaluation.closed_loop import Trial, evaluate
    from uniada_sim.evaluation.conditions import Condition
    from uniada_sim.evaluation.seeds import SeedOverlapError
    from uniada_sim.storage.artifact import save_perturbation

    path = save_perturbation(tmp_path / "p.npz", np.zeros((64, 128, 3), np.float32),
                             {"method": "uniada-cl", "universal": True, "eps": 2.0, "generation_seeds": [51000, 51001],
                              "victim_fingerprint": tiny_victim.fingerprint})
    cond = [Condition("clean", "clean"), Condition("cl", "universal", str(path), 2.0)]
    with pytest.raises(SeedOverlapError, match=r"generated on seeds \[51001\], which are evaluation seeds here "
                                               r"\(51001..51002\)"):
        evaluate(Trial(tiny_victim, str(short_toml), cond, episodes=2, seed=51001), pool=Pool("serial"))


def test_compare_refuses_generation_seeds_before_generating(tmp_path, tiny_victim, short_toml, monkeypatch):
    from uniada_sim.attacks import AttackError, get_attack
    from uniada_sim.attacks.settings import AttackSettings
    from uniada_sim.commands.conditions import compare_conditions
    from uniada_sim.evaluation.seeds import SeedOverlapError

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SeedOverlapError, match=r"--conditions uniada-cl \(generated here\): generated on seeds "
                                               r"\[52000, 52001\]"):
        compare_conditions(tiny_victim, str(short_toml), [], ["uniada-cl"],
                           AttackSettings(2.0, params={"uniada-cl": TINY_CL | {"round_episodes": 2}}), seed=52000,
                           episodes=2)
    assert not (tmp_path / "runs").exists()                                # nothing generated first
    with pytest.raises(AttackError, match="rounds = 10: expected a whole number >= 1 and <= 9"):
        get_attack("uniada-cl", tiny_victim.model, params={"rounds": 10})
    with pytest.raises(AttackError, match="near_miss = 1: expected true or false"):
        get_attack("uniada-cl", tiny_victim.model, params={"near_miss": 1})


def test_attack_and_offline_send_uniada_cl_to_compare(capsys, short_recording, tiny_victim):
    with pytest.raises(SystemExit, match="--method uniada-cl: it drives the victim between rounds"):
        main(["attack", "--victim", tiny_victim.spec, "--recording", str(short_recording), "--method", "uniada-cl",
              "--out", "never.npz"])
    with pytest.raises(SystemExit, match="offline: --methods uniada-cl: it drives the victim between rounds"):
        main(["offline", "--victim", tiny_victim.spec, "--recording", str(short_recording), "--methods", "uniada-cl"])



@pytest.mark.slow
def test_make_all_makes_missing_artifacts_side_by_side_and_they_equal_the_ones_made_in_order(
        tmp_path, tiny_victim, short_toml, monkeypatch):
    from uniada_sim.generation.generate import Generation, make_all
    from uniada_sim.storage.artifact import load_perturbation

    gens = [Generation(tiny_victim, str(short_toml), "uniada", 2.0, params={"epochs": 2}, clip=k) for k in (0, 1)]
    gens.append(Generation(tiny_victim, str(short_toml), "uniada-cl", 2.0, params=TINY_CL))
    made = {}
    for name, pool in (("side", Pool("process", 2)), ("order", Pool("serial"))):
        (tmp_path / name).mkdir()
        monkeypatch.chdir(tmp_path / name)
        lines = []
        count = make_all(gens, pool, log=lines.append)
        made[name] = [g.ensure(log=lambda *a: None, progress=False) for g in gens]
        if name == "side":  # the two uniada clips at once; uniada-cl, alone in its wave, is the caller's
            assert count == 2 and lines[0] == "generating 2 artifacts, 2 at a time"
            made_lines = [line for line in lines if line.startswith("generating runs/perturbations/")]
            assert len(made_lines) == 2 and "(seed 75001, " in made_lines[1]   # the workers' lines, logged here
        else:
            assert count == 0 and lines == []
    assert [p.name for p in made["side"]] == [p.name for p in made["order"]]
    assert made["side"][1].name.endswith("-clip1.npz")
    for a, b in zip(made["side"], made["order"]):
        ta, tb = load_perturbation(tmp_path / "side" / a).tau, load_perturbation(tmp_path / "order" / b).tau
        assert np.abs(ta).max() > 0 and np.array_equal(ta, tb)     # the same bits, wherever they were made
    assert not np.array_equal(load_perturbation(tmp_path / "side" / made["side"][0]).tau,
                              load_perturbation(tmp_path / "side" / made["side"][1]).tau)  # two clips, two artifacts
    monkeypatch.chdir(tmp_path / "side")
    assert make_all(gens, Pool("process", 2), log=print) == 0              # all found: nothing made again


def test_ctrl_c_while_generating_side_by_side_stops_the_workers_and_says_what_is_kept(tiny_victim, short_toml,
                                                                                     monkeypatch, tmp_path):
    from uniada_sim.errors import Interrupted
    from uniada_sim.generation import generate

    monkeypatch.chdir(tmp_path)
    stopped = []

    class Worker:
        def terminate(self):
            stopped.append("terminate")

    class Executor:  # the pool as Ctrl-C finds it: one artifact made, a second worker still generating
        _processes = {1: Worker(), 2: Worker()}

        def map(self, fn, jobs):
            yield []
            raise KeyboardInterrupt

        def shutdown(self, wait=True, cancel_futures=False):
            stopped.append(("shutdown", wait, cancel_futures))

    monkeypatch.setattr(generate, "worker_pool", lambda n: Executor())
    gens = [generate.Generation(tiny_victim, str(short_toml), "uniada", 2.0, params={"epochs": 2}, clip=k)
            for k in range(3)]
    with pytest.raises(Interrupted) as err:
        generate.make_all(gens, Pool("process", 2), log=lambda *a: None)
    assert str(err.value) == ("interrupted while generating: 1 artifact made side by side kept in "
                              "runs/perturbations; run the command again to make the rest")
    assert stopped[:3] == ["terminate", "terminate", ("shutdown", False, True)]


def test_uniada_cls_round_0_is_the_uniada_artifact_asked_with_the_default_goal_spelled_out_made_once(
        tiny_victim, short_toml, monkeypatch, tmp_path):
    from uniada_sim.generation import generate

    monkeypatch.chdir(tmp_path)
    sent = []

    class Executor:  # records what would go to the workers; makes nothing
        def map(self, fn, jobs):
            for job in jobs:
                sent.append(job)
                yield [f"made {job[3]} clip {job[-1]}"]

        def shutdown(self, wait=True, cancel_futures=False):
            pass

    monkeypatch.setattr(generate, "worker_pool", lambda n: Executor())
    goal = {"steer": 1, "acc": 1}  # what the command line passes: the default goal, written out
    gens = [generate.Generation(tiny_victim, str(short_toml), "uniada", 2.0, directions=goal, clip=k) for k in (0, 1)]
    gens.append(generate.Generation(tiny_victim, str(short_toml), "uniada-cl", 2.0))
    lines = []
    assert generate.make_all(gens, Pool("process", 2), log=lines.append) == 2
    assert [(job[3], job[-1]) for job in sent] == [("uniada", 0), ("uniada", 1)]  # not uniada clip 0 twice
    assert sent[0][1] == tiny_victim.precision                                   # the victim's own arithmetic
    assert lines == ["generating 2 artifacts, 2 at a time", "made uniada clip 0", "made uniada clip 1"]
