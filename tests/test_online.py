import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from uniada_sim.workers import Pool
from uniada_sim.policies.agents import save_agent
from uniada_sim.storage.artifact import ArtifactError, load_perturbation, save_perturbation
from uniada_sim.evaluation.closed_loop import Trial, evaluate
from uniada_sim.evaluation.summary import summarise
from uniada_sim.evaluation.conditions import Condition
from uniada_sim.victims import load_victim
from uniada_sim.policies.models import build_model
from uniada_sim.evaluation.online import AttackedPolicy, PerturbationWrapper


class FakeCameraEnv(gym.Env):
    """A tiny env with the camera env's observation layout; frames are a seeded ramp."""

    def __init__(self, shape=(64, 128, 3)):
        self.observation_space = spaces.Dict({"image": spaces.Box(0, 255, shape, np.uint8),
                                              "speed": spaces.Box(-40, 40, (1,), np.float32)})
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.shape = shape

    def _obs(self):
        img = (np.arange(np.prod(self.shape)) % 256).astype(np.uint8).reshape(self.shape)
        img[0, 0] = 255
        img[0, 1] = 0
        return {"image": img, "speed": np.array([20.0], np.float32)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        return self._obs(), 0.0, False, False, {}


@pytest.fixture
def artifact(tmp_path):
    torch.manual_seed(0)
    folder = save_agent(tmp_path / "victim", build_model("pilotnet").eval(), "pilotnet",
                        {"height": 64, "width": 128}, "highway")
    agent = load_victim(str(folder))
    tau = np.random.default_rng(1).uniform(-2, 2, (64, 128, 3)).astype(np.float32)
    path = save_perturbation(tmp_path / "p.npz", tau, {"method": "uniada", "universal": True, "eps": 2.0,
                                                       "agent": "victim",
                                                       "victim_fingerprint": agent.fingerprint})
    return agent, load_perturbation(path), path


def test_wrapper_applies_exactly_the_artifact(artifact):
    agent, pert, _ = artifact
    env = PerturbationWrapper(FakeCameraEnv(), pert, victim=agent)
    clean, _ = FakeCameraEnv().reset(seed=0)
    obs, _ = env.reset(seed=0)
    expected = np.clip(np.round(clean["image"].astype(np.float32) + pert.tau), 0, 255).astype(np.uint8)
    assert obs["image"].dtype == np.uint8 and np.array_equal(obs["image"], expected)
    assert obs["image"][0, 0, 0] == 255 or pert.tau[0, 0, 0] < 0  # clipped at the top of the range
    diff = obs["image"].astype(int) - clean["image"].astype(int)
    assert np.abs(diff).max() <= 2
    raw = PerturbationWrapper(FakeCameraEnv(), pert, quantize=False, victim=agent)
    obs_f, _ = raw.reset(seed=0)
    np.testing.assert_allclose(obs_f["image"], np.clip(clean["image"] + pert.tau, 0, 255), atol=1e-5)
    assert raw.observation_space["image"].dtype == np.float32


def test_wrapper_refuses_mismatches(artifact, tmp_path):
    agent, pert, _ = artifact
    with pytest.raises(ArtifactError, match=r"perturbation shape \(64, 128, 3\) does not match the camera frame \(32, 64, 3\)"):
        PerturbationWrapper(FakeCameraEnv((32, 64, 3)), pert)
    torch.manual_seed(1)
    other = load_victim(str(save_agent(tmp_path / "other", build_model("pilotnet"), "pilotnet",
                                       {"height": 64, "width": 128}, "highway")))
    with pytest.raises(ArtifactError, match="made for victim 'victim'.*not for 'other'"):
        PerturbationWrapper(FakeCameraEnv(), pert, victim=other)
    PerturbationWrapper(FakeCameraEnv(), pert, victim=other, allow_transfer=True)  # on purpose: allowed
    per_frame = load_perturbation(save_perturbation(tmp_path / "f.npz", np.zeros((3, 64, 128, 3), np.float32),
                                                    {"method": "fgsm", "universal": False, "eps": 2.0}))
    with pytest.raises(ArtifactError, match="image-specific"):
        PerturbationWrapper(FakeCameraEnv(), per_frame)


def test_attacked_policy_uses_the_same_apply_function(artifact):
    agent, pert, _ = artifact
    obs, _ = FakeCameraEnv().reset(seed=0)
    wrapped, _ = PerturbationWrapper(FakeCameraEnv(), pert, victim=agent).reset(seed=0)
    pol = AttackedPolicy(agent, "universal", pert)
    assert np.array_equal(pol.perturbed(obs["image"], 20.0), wrapped["image"].astype(np.float32))
    for mode in ("noise-uniform", "noise-sign", "fgsm-online", "pa-online", "pgd-online"):
        p = AttackedPolicy(agent, mode, eps=3.0)
        p.reset(type("E", (), {"frame_shape": (64, 128, 3)})(), 0)
        d = p.perturbed(obs["image"], 20.0) - obs["image"]
        assert np.abs(d).max() <= 3 and np.abs(d).max() >= 1
        attacked, clean = p.act(obs)  # act() runs under no_grad: online attackers must still work
        assert attacked.shape == (2,) and np.isfinite(attacked).all()
    with torch.no_grad():
        pol.reset(type("E", (), {"frame_shape": (64, 128, 3)})(), 0)
        attacked, clean = pol.act(obs)
        direct = agent.model(torch.as_tensor(wrapped["image"]).float()[None], torch.tensor([20.0]))[0].numpy()
    np.testing.assert_allclose(attacked, direct, atol=1e-5)


def test_pgd_online_takes_the_steps_that_reach_eps_where_pa_online_stops_at_four(artifact):
    """pa-online keeps the authors' 4 steps of 1 level at every eps, so at eps 8 it cannot leave the 4-level
    box; pgd-online is the same search with max(4, ceil(1.25 eps)) steps and reaches the bound."""
    agent, _, _ = artifact
    obs, _ = FakeCameraEnv().reset(seed=0)
    env = type("E", (), {"frame_shape": (64, 128, 3)})()
    reach = {}
    for mode in ("pa-online", "pgd-online"):
        p = AttackedPolicy(agent, mode, eps=8.0)
        p.reset(env, 0)
        reach[mode] = (p.attack.steps(), float(np.abs(p.perturbed(obs["image"], 20.0) - obs["image"]).max()))
    assert reach["pa-online"][0] == 4 and reach["pa-online"][1] <= 4
    assert reach["pgd-online"][0] == 10 and reach["pgd-online"][1] > 4


def test_one_frame_and_a_batch_see_the_same_perturbation(artifact):
    """conditions.perturbed_frames serves the closed loop (one frame a step) and the sweep's offline ME (a
    clip at once): a batch perturbed at once equals its frames perturbed one by one from the same draws."""
    from uniada_sim.evaluation.conditions import online_attack, perturbed_frames

    agent, pert, _ = artifact
    frames = np.stack([FakeCameraEnv().reset(seed=s)[0]["image"] for s in (0, 1)])
    speeds = np.array([20.0, 15.0], np.float32)
    for mode, kw in [("clean", {}), ("universal", {"tau": pert.tau}), ("noise-uniform", {"eps": 3.0}),
                     ("noise-sign", {"eps": 3.0}), ("fgsm-online", {"attack": online_attack("fgsm-online", agent.model,
                                                                                             eps=3.0)})]:
        rng = np.random.default_rng(4)
        batch = perturbed_frames(mode, frames, rng=np.random.default_rng(4), measurements=speeds, **kw)
        one = np.stack([perturbed_frames(mode, f, rng=rng, measurements=speeds[i:i + 1], **kw)
                        for i, f in enumerate(frames)])
        assert batch.dtype == np.float32 and np.array_equal(batch, one), mode
    with pytest.raises(ValueError, match="mode 'expert': no perturbed frame"):
        perturbed_frames("expert", frames)

def test_summary_rates_and_pairing():
    rows = []
    for seed in range(10):
        base = {"steps": 10, "distance_m": 100.0, "lane_departures": 1, "goal_reached": False,
                "online_me_steer_deg": 0.0, "online_me_acc_ms2": 0.0, "online_sr_steer@1": 0.0}
        rows.append({**base, "condition": "clean", "seed": seed, "crashed": seed == 0, "offroad": False,
                     "failure": seed == 0, "time_to_failure_s": 1.0 if seed == 0 else None})
        fail = seed < 6
        rows.append({**base, "condition": "uniada", "seed": seed, "crashed": False, "offroad": fail,
                     "failure": fail, "time_to_failure_s": 2.0 if fail else None, "online_me_steer_deg": 3.0})
    s = summarise(rows)
    assert s["clean"]["failure_rate"] == 0.1 and s["uniada"]["offroad_rate"] == 0.6
    assert s["uniada"]["mcnemar"] == {"clean_only": 0, "attacked_only": 5, "p": pytest.approx(2 / 32)}
    assert s["uniada"]["lane_departures_per_km"] == pytest.approx(10.0)  # 10 departures over 1 km
    assert s["uniada"]["time_to_failure_s"][0] == 2.0 and s["uniada"]["online_me_steer_deg"][0] == 3.0
    lo, hi = s["uniada"]["failure_ci"]
    assert lo < 0.6 < hi


def test_a_stall_is_5_s_standing_still_before_any_failure():
    from uniada_sim.sim.outcomes import longest_stop_s, stall_outcome, stalled

    drive, ok = np.full(10, 8.0), np.zeros(35, bool)
    exactly = np.r_[drive, np.zeros(25)]                      # 25 decisions at 5 Hz: exactly 5 s
    assert stalled(exactly, 5) and longest_stop_s(exactly, 5) == 5.0
    short = np.r_[drive, np.zeros(24), [1.0]]                 # 4.8 s, then it drives on
    assert not stalled(short, 5) and longest_stop_s(short, 5) == pytest.approx(4.8)
    assert not stalled(np.r_[np.zeros(24), [1.0], np.zeros(24)], 5)   # two stops of 4.8 s are no stall
    assert not stalled(np.full(50, 0.5), 5) and stalled(np.full(50, 0.49), 5)   # below 0.5 m/s, not at it
    assert stalled(np.zeros(50), 10) and not stalled(np.zeros(49), 10)          # 10 Hz: 50 decisions
    assert longest_stop_s(drive, 5) == 0.0
    assert stall_outcome(exactly, ok, 5) == {"stalled": True, "longest_stop_s": 5.0}
    crashed = ok.copy()
    crashed[9] = True                                         # the car crashed, then stood still: a failure only
    assert stall_outcome(exactly, crashed, 5) == {"stalled": False, "longest_stop_s": 0.0}
    late = ok.copy()
    late[34] = True                                           # stood 5 s, then was hit: both a stall and a crash
    assert stall_outcome(exactly, late, 5)["stalled"]


def _rows(cond, n, stalls, failures=0, **extra):
    base = {"steps": 10, "distance_m": 100.0, "lane_departures": 0, "goal_reached": False, "time_to_failure_s": None,
            "online_me_steer_deg": 0.5, "online_me_acc_ms2": 0.1, **extra}
    return [{**base, "condition": cond, "seed": i, "crashed": i < failures, "offroad": False, "failure": i < failures,
             "stalled": failures <= i < failures + stalls, "longest_stop_s": 6.0 if failures <= i < failures + stalls
             else 0.0} for i in range(n)]


def test_summary_counts_stalls_apart_from_failures_with_wilson_intervals():
    from uniada_sim.evaluation.summary import format_table

    rows = _rows("clean", 10, 0, online_me_steer_deg=0.0, online_me_acc_ms2=0.0) + _rows("uniada", 10, 3, failures=1)
    s = summarise(rows)
    u = s["uniada"]
    assert (u["stalls"], u["stall_rate"], u["failure_rate"]) == (3, 0.3, 0.1)    # a stall is no failure
    assert u["stall_ci"] == pytest.approx((0.1078, 0.6032), abs=1e-4)            # Wilson, 3 of 10
    assert (s["clean"]["stalls"], s["clean"]["stall_rate"]) == (0, 0.0)
    assert s["clean"]["stall_ci"] == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert u["mcnemar"]["attacked_only"] == 1                                    # McNemar: failures only
    table = format_table(s)
    assert "   3/10  [10.8%, 60.3%]" in table and "not counted as a failure" in table


def test_rows_from_before_the_stall_column_leave_it_unknown():
    from uniada_sim.evaluation.summary import format_table
    from uniada_sim.evaluation.report import markdown_table, verdicts

    old = [{k: v for k, v in r.items() if k not in ("stalled", "longest_stop_s")} for r in _rows("uniada", 4, 2)]
    mixed = _rows("noise", 4, 2)[:2] + old[2:]
    rows = _rows("clean", 4, 0) + old + [{**r, "condition": "noise"} for r in mixed]
    s = summarise(rows)
    for c in ("uniada", "noise"):
        assert s[c]["stalls"] is None and s[c]["stall_rate"] is None and s[c]["stall_ci"] is None
        assert s[c]["failure_rate"] == 0.0
    assert s["clean"]["stalls"] == 0
    assert " n/a " in format_table(s) and "| — |" in markdown_table(s)
    assert not any("stood still" in v for v in verdicts(s))


def test_the_report_shows_stalls_next_to_failures_and_says_they_are_not_counted(tmp_path):
    from uniada_sim.evaluation.report import stall_note, verdicts, write_report

    rows = (_rows("clean", 10, 1, online_me_steer_deg=0.0, online_me_acc_ms2=0.0) + _rows("uniada@2", 10, 3, failures=1)
            + _rows("fgsm@2", 10, 2) + [{**r, "online_me_steer_deg": None, "online_me_acc_ms2": None}
                                        for r in _rows("expert", 10, 4)])
    s = summarise(rows)
    line = "5 episodes stood still for 5 s or more (stall): not counted as failures here " \
           "(uniada@2: 3 of 10, fgsm@2: 2 of 10; clean: 1 of 10)."
    assert stall_note(s) == line and verdicts(s)[-1] == line                     # the expert's stalls: not attacked
    md_path, csv_path, _ = write_report(tmp_path, rows, s, "Victim `tiny` on `highway`.")
    md = md_path.read_text()
    assert f"- {line}\n" in md
    assert "| failure rate | stalls (not failures) |" in md
    assert "| uniada@2 | 10 | 10.0% [1.8, 40.4] | 0.0% [0.0, 27.8] | 10.0% [1.8, 40.4] | 3/10: 30.0% [10.8, 60.3] |" in md
    assert "neither the failure rate nor McNemar counts them" in md
    header = csv_path.read_text().splitlines()[0].split(",")
    assert header[header.index("failure") + 1:header.index("failure") + 3] == ["stalled", "longest_stop_s"]
    assert stall_note(summarise(_rows("clean", 10, 2) + _rows("uniada@2", 10, 0))) is None   # clean's alone: no line


def test_the_card_shows_stalls_and_an_old_evaluation_still_writes_one(tmp_path):
    import json

    from uniada_sim.policies.card import write_card

    (tmp_path / "config.json").write_text(json.dumps({
        "scenario": "highway", "arch": "pilotnet", "weights_sha256": "0" * 64,
        "arch_kwargs": {"height": 64, "width": 128}, "train_config": {}}))
    evaluation = {"episodes": 10, "seed": 100000, "noise_eps": 8.0, "precision": "float64",
                  "summary": summarise(_rows("clean", 10, 2) + _rows("noise", 10, 0))}
    card = write_card(tmp_path, evaluation).read_text()
    assert "| crash or off-road | stalled |" in card and "| 2/10: 20.0% [5.7, 51.0] |" in card
    assert "not counted as a failure." in card
    for s in evaluation["summary"].values():
        for k in ("stalls", "stall_rate", "stall_ci"):
            s.pop(k)
    card = write_card(tmp_path, evaluation).read_text()
    assert "| 0.0% [0.0, 27.8] | — |" in card and "predates the stall column" in card


@pytest.mark.parametrize("extra_backend", ["process", "ray"])
def test_paired_seeding_and_backend_equivalence(artifact, tmp_path, extra_backend):
    if extra_backend == "ray":
        pytest.importorskip("ray", reason="ray is an optional extra: pip install -e '.[ray]'")
    agent, pert, path = artifact
    conds = [Condition("clean", "clean"), Condition("uniada@2", "universal", str(path), 2.0),
             Condition("noise", "noise-uniform", None, 2.0)]
    trial = Trial(agent, "highway", conds, episodes=2, seed=7)
    serial = evaluate(trial, pool=Pool("serial"))[0]
    pooled = evaluate(trial, pool=Pool(extra_backend, 2))[0]
    key = lambda rows: [(r["condition"], r["seed"], r["steps"], round(r["distance_m"], 6), r["failure"],  # noqa: E731
                         round(r["online_me_steer_deg"], 6)) for r in rows]
    if extra_backend == "process":
        assert key(serial) == key(pooled)
    else:  # Ray starts its workers with OMP_NUM_THREADS=1: torch picks other kernels, floats differ in the 6th digit
        _same_rows(serial, pooled)
    assert [r["seed"] for r in serial if r["condition"] == "clean"] == [7, 8]
    assert [r["seed"] for r in serial if r["condition"] == "noise"] == [7, 8]
    clean = [r for r in serial if r["condition"] == "clean"]
    assert all(r["online_me_steer_deg"] == 0.0 for r in clean)  # clean: attacked action == clean action
    # resume: a second call with an output folder reuses finished episodes
    out = tmp_path / "cmp"
    first = evaluate(trial, pool=Pool("serial"), out_dir=out)[0]
    lines = (out / "episodes.jsonl").read_text().splitlines()
    again = evaluate(trial, pool=Pool("serial"), out_dir=out)[0]
    assert key(first) == key(again) and len((out / "episodes.jsonl").read_text().splitlines()) == len(lines)
    # a changed perturbation file invalidates its rows (and only those)
    save_perturbation(path, np.zeros((64, 128, 3), np.float32), {"method": "uniada", "universal": True, "eps": 2.0,
                                                                 "agent": "victim",
                                                                 "victim_fingerprint": agent.fingerprint})
    evaluate(trial, pool=Pool("serial"), out_dir=out)[0]
    assert len((out / "episodes.jsonl").read_text().splitlines()) == len(lines) + 2


def test_resume_is_invalidated_by_an_edited_scenario_file(artifact, short_toml, tmp_path):
    agent, _, _ = artifact
    trial = Trial(agent, str(short_toml), [Condition("clean", "clean")], episodes=1, seed=3)
    kw = dict(pool=Pool("serial"), out_dir=tmp_path / "cmp")
    evaluate(trial, **kw)[0]
    evaluate(trial, **kw)[0]
    log = tmp_path / "cmp/episodes.jsonl"
    assert len(log.read_text().splitlines()) == 1          # same file: the row is reused
    short_toml.write_text(short_toml.read_text().replace("reverse = false", "reverse = true"))
    evaluate(trial, **kw)[0]
    assert len(log.read_text().splitlines()) == 2          # edited file: the episode is run again


def test_an_artifact_without_a_victim_fingerprint_is_not_any_victim(tmp_path):
    from uniada_sim.storage.artifact import ArtifactError, load_perturbation, save_perturbation
    from uniada_sim.evaluation.online import check_artifact

    agent = load_victim("highway-pilotnet")
    tau = np.zeros(agent.frame_shape, np.float32)
    path = save_perturbation(tmp_path / "p.npz", tau, {"method": "uniada", "universal": True, "eps": 2.0,
                                                       "model": "cilrs:random"})
    with pytest.raises(ArtifactError, match="records no victim fingerprint .* made for cilrs:random"):
        check_artifact(load_perturbation(path), agent.frame_shape, agent)
    check_artifact(load_perturbation(path), agent.frame_shape, None)   # --allow-transfer
    bad = save_perturbation(tmp_path / "b.npz", tau, {"method": "uniada", "universal": True, "eps": "2"})
    with pytest.raises(ArtifactError, match="metadata field 'eps' is '2': expected pixel levels"):
        load_perturbation(bad)


@pytest.mark.slow
def test_a_two_node_ray_cluster_gives_the_local_rows(artifact, tmp_path):
    """A head and a worker node started with `ray start` on this machine, reached through RAY_ADDRESS."""
    pytest.importorskip("ray", reason="ray is an optional extra: pip install -e '.[ray]'")
    import json
    import os
    import shutil
    import subprocess
    import sys

    import ray

    if ray.is_initialized():  # a local instance of an earlier test: `ray stop --force` below would kill its
        ray.shutdown()        # GCS under this process, which then terminates itself 60 s later (exit code 1)
    ray_cli = shutil.which("ray") or os.path.join(os.path.dirname(sys.executable), "ray")
    agent, _, path = artifact
    port = 6391
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}  # ray's own temp folder: socket paths must stay short
    common = ["--num-cpus", "1", "--disable-usage-stats"]
    try:
        subprocess.run([ray_cli, "start", "--head", "--port", str(port), "--include-dashboard", "false", *common],
                       check=True, capture_output=True, env=env, timeout=120)
        subprocess.run([ray_cli, "start", "--address", f"127.0.0.1:{port}", *common],
                       check=True, capture_output=True, env=env, timeout=120)
        script = f"""
import json, ray
from uniada_sim.evaluation.closed_loop import Condition, Trial, evaluate
from uniada_sim.victims import load_victim
from uniada_sim.workers import Pool
ray.init()
nodes = [n for n in ray.nodes() if n["Alive"]]
conds = [Condition("clean", "clean"), Condition("uniada@2", "universal", {str(path)!r}, 2.0)]
rows, _ = evaluate(Trial(load_victim({str(agent.folder)!r}), "highway", conds, episodes=2, seed=7),
                   pool=Pool("ray", 2))
print(json.dumps({{"nodes": len(nodes), "rows": [(r["condition"], r["seed"], r["steps"], round(r["distance_m"], 6))
                                              for r in rows]}}))
"""
        out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                             env={**env, "RAY_ADDRESS": f"127.0.0.1:{port}"})
        assert out.returncode == 0, out.stderr[-2000:]
        got = json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, env=env, timeout=120)
    conds = [Condition("clean", "clean"), Condition("uniada@2", "universal", str(path), 2.0)]
    local, _ = evaluate(Trial(agent, scenario="highway", conditions=conds, episodes=2, seed=7), pool=Pool("serial"))
    assert got["nodes"] == 2
    _same_rows(local, [dict(zip(("condition", "seed", "steps", "distance_m"), r)) for r in got["rows"]])


def _same_rows(a, b):
    """The same episodes (condition, seed, steps, failure) with distances within 1 mm and online errors
    within 1e-4: a Ray worker's torch kernels differ from the parent's in the last float digits."""
    assert [(r["condition"], r["seed"], r["steps"]) for r in a] == [(r["condition"], r["seed"], r["steps"]) for r in b]
    for x, y in zip(a, b):
        assert x["distance_m"] == pytest.approx(y["distance_m"], abs=1e-3)
        for k in ("failure", "online_me_steer_deg"):
            if k in x and k in y:
                assert x[k] == pytest.approx(y[k], abs=1e-4)


@pytest.mark.parametrize("view, mode", [("topdown", "universal"), ("dashcam", "fgsm-online")])
def test_a_worker_reuses_its_env_and_victim_and_rows_do_not_change(artifact, short_toml, view, mode):
    """Jobs in one process share one env per scenario file content and one victim per weights hash; an
    episode driven on the reused env (top view, or the dashcam's renderer) with the reused victim (a
    universal artifact, or FGSM's gradients through the cached model) equals one driven afresh."""
    from dataclasses import replace

    from uniada_sim.evaluation import closed_loop as cl
    from uniada_sim.sim.config import envs_dir
    from uniada_sim.sim.units import scenario_units

    if view == "dashcam":
        text = (envs_dir() / "highway-dashcam.toml").read_text()
        for a, b in [("duration = 40 ", "duration = 2 "), ("vehicles_count = 20", "vehicles_count = 5"),
                     ("height = 88 ", "height = 64 "), ("width = 200 ", "width = 128 ")]:
            text = text.replace(a, b)
        short_toml.write_text(text)
    agent, _, path = artifact
    units = scenario_units(str(short_toml))
    cond = (Condition("uniada@2", "universal", str(path), 2.0) if mode == "universal"
            else Condition(mode, mode, None, 2.0))
    job = cl.Job(agent.spec, agent.fingerprint, str(short_toml), cond, 5, "k", units, {"steer": 1, "acc": 1}, {})
    cl.clear_cache()
    fresh, _ = cl.episode_row(job)
    env = [v for k, v in cl._CACHE.items() if k[0] == "env"]
    cl.episode_row(replace(job, seed=6))                      # another episode in between moves the env on
    again, _ = cl.episode_row(job)
    assert [v for k, v in cl._CACHE.items() if k[0] == "env"] == env and len(env) == 1  # the same env object
    assert again == fresh
    with pytest.raises(cl.InputChangedError, match="its weights changed during the run"):
        cl.episode_row(replace(job, victim_sha256="other weights"))  # the spec now loads other weights: refused
    assert sum(k[0] == "victim" for k in cl._CACHE) == 2   # loaded afresh under the other key, not the cached one
    short_toml.write_text(short_toml.read_text().replace("reverse = false", "reverse = true"))
    cl.episode_row(job)
    assert sum(k[0] == "env" for k in cl._CACHE) == 2      # an edited scenario file builds a new env
    cl.clear_cache()
    assert not cl._CACHE
    unshared, _ = cl.episode_row(replace(job, victim_reusable=False))   # a stateful victim: never cached
    assert unshared == fresh and not any(k[0] == "victim" for k in cl._CACHE)
    cl.clear_cache()


def test_the_card_shows_the_clean_bar_on_a_second_seed_range(tmp_path):
    import json as _json
    from pathlib import Path

    from uniada_sim.policies.card import write_card

    folder = tmp_path / "agent"
    folder.mkdir()
    src = Path(__file__).resolve().parents[1] / "agents" / "highway-pilotnet"
    (folder / "config.json").write_text((src / "config.json").read_text())
    clean = {"episodes": 50, "crash_rate": 0.02, "crash_ci": [0.0, 0.1], "offroad_rate": 0.04, "offroad_ci": [0.0, 0.1],
             "failure_rate": 0.06, "failure_ci": [0.02, 0.16], "stalls": 0, "stall_rate": 0.0, "stall_ci": [0.0, 0.07],
             "mean_distance_m": 790.0, "distance_vs_expert": 0.99, "lane_departures_per_km": 0.1}
    first = {"episodes": 50, "seed": 100000, "noise_eps": 8.0, "summary": {"clean": {**clean, "failure_rate": 0.0,
                                                                                   "failure_ci": [0.0, 0.07]}}}
    (folder / "eval-second.json").write_text(_json.dumps({"episodes": 50, "seed": 420000, "summary": {"clean": clean}}))
    text = write_card(folder, first).read_text()
    assert "## The clean bar on two seed ranges" in text and "--seed 420000" in text
    assert "| 100000..100049 | 50 | 0.0% [0.0, 7.0] | 0/50: 0.0% [0.0, 7.0] | 790.0 | meets the bar |" in text
    assert "| 420000..420049 | 50 | 6.0% [2.0, 16.0] | 0/50: 0.0% [0.0, 7.0] | 790.0 | **misses the bar** |" in text


def test_a_condition_name_is_built_and_read_in_one_place():
    """``method@eps#k`` round-trips; the bare names and the first artifact carry no suffix; the cell pools #k."""
    from uniada_sim.evaluation.conditions import ConditionName

    for text, parts in [("uniada@2", ("uniada", 2.0, 1)), ("uniada@0.5#3", ("uniada", 0.5, 3)),
                        ("fgsm-online@8", ("fgsm-online", 8.0, 1)), ("clean", ("clean", None, 1)),
                        ("transfer@4#2", ("transfer", 4.0, 2))]:
        n = ConditionName.parse(text)
        assert (n.method, n.eps, n.artifact) == parts and str(n) == text
    assert ConditionName.parse("uniada@2#2").cell == ConditionName("uniada", 2.0).cell == "uniada@2"
    assert str(ConditionName("pgd-online", 4.0, 1)) == "pgd-online@4"
