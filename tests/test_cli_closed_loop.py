"""drive, compare and the model card through the command line, on a small agent and a short scenario."""
import csv
import json

import numpy as np
import pytest
import torch

from uniada_sim.cli import main
from uniada_sim.policies.agents import save_agent
from uniada_sim.policies.models import build_model
from uniada_sim.storage.artifact import load_perturbation, save_perturbation
from uniada_sim.storage.recording import Recording


@pytest.fixture
def agent(tmp_path):
    torch.manual_seed(0)
    folder = save_agent(tmp_path / "tiny", build_model("pilotnet").eval(), "pilotnet", {"height": 64, "width": 128},
                        "highway", extra={"train_config": {"clean_episodes": 1, "noisy_episodes": 0}})
    return folder


def test_drive_writes_the_summary_the_card_and_the_recording_of_the_same_episodes(agent, short_toml, tmp_path,
                                                                                  capsys):
    rec = tmp_path / "clean.h5"
    assert main(["drive", "--victim", str(agent), "--scenario", str(short_toml), "--episodes", "2", "--seed", "5",
                 "--workers", "1", "--backend", "serial", "--card", "--record", str(rec)]) == 0
    out = capsys.readouterr().out
    assert "victim tiny on" in out and f"wrote {agent / 'eval.json'}" in out and f"wrote {rec}" in out
    ev = json.loads((agent / "eval.json").read_text())
    assert (ev["episodes"], ev["seed"], ev["noise_eps"]) == (2, 5, 8.0)
    s = ev["summary"]
    assert list(s) == ["expert", "clean", "noise"] and s["expert"]["distance_vs_expert"] == 1.0
    for cond in s.values():
        lo, hi = cond["failure_ci"]
        assert 0 <= lo <= cond["failure_rate"] <= hi <= 1 and cond["episodes"] == 2
    with Recording(rec) as r:
        assert len(r) == 2 and r.attrs["victim_fingerprint"] == json.loads((agent / "config.json").read_text())[
            "weights_sha256"]
        distances = [r.episode(i).distance for i in range(2)]
    assert np.mean(distances) == pytest.approx(s["clean"]["mean_distance_m"])  # the recorded episodes are the rows
    card = (agent / "README.md").read_text()
    assert "| clean | 2 |" in card and "seeds 5.." in card and "uniada-sim drive --agent tiny --episodes 2" in card


def test_compare_reports_verdicts_reuses_rows_and_drives_the_clean_episodes_drive_drives(agent, short_toml,
                                                                                          tmp_path, capsys):
    from uniada_sim.victims import load_victim

    victim = load_victim(str(agent))
    tau = np.random.default_rng(0).choice([-4.0, 4.0], (64, 128, 3)).astype(np.float32)
    pert = save_perturbation(tmp_path / "tiny-sign.npz", tau, {"method": "uniada", "universal": True, "eps": 4.0,
                                                               "agent": "tiny",
                                                               "victim_fingerprint": victim.fingerprint})
    out = tmp_path / "cmp"
    argv = ["compare", "--victim", str(agent), "--scenario", str(short_toml), "--perturbation", str(pert),
            "--conditions", "noise", "--eps", "4", "--episodes", "2", "--seed", "5", "--workers", "1",
            "--backend", "serial", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "Attack goal: steer right and accelerate" in text
    assert " sign " in text and " noise " in text and "paired episodes" in text        # one verdict each
    assert sum(line.startswith(("no: ", "yes: ")) for line in text.splitlines()) == 2
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    assert [(r["condition"], int(r["seed"])) for r in rows] == [(c, s) for c in ("clean", "sign", "noise")
                                                                for s in (5, 6)]
    report = (out / "report.md").read_text()
    assert "| clean | 2 |" in report and "![failure rates](failure_rates.png)" in report
    assert main(argv) == 0
    assert "reused 6 of 6 episodes" in capsys.readouterr().out
    assert main(["drive", "--victim", str(agent), "--scenario", str(short_toml), "--episodes", "2", "--seed", "5",
                 "--conditions", "clean", "--workers", "1", "--backend", "serial",
                 "--json", str(tmp_path / "d.json")]) == 0
    drive = json.loads((tmp_path / "d.json").read_text())["summary"]["clean"]
    clean = [float(r["distance_m"]) for r in rows if r["condition"] == "clean"]
    assert drive["mean_distance_m"] == pytest.approx(np.mean(clean), abs=1e-9)   # one evaluator, same episodes


def test_a_given_artifact_that_rounds_away_is_said_to_drive_clean(agent, short_toml, tmp_path, capsys):
    from uniada_sim.victims import load_victim

    victim = load_victim(str(agent))
    tau = np.full((64, 128, 3), 0.3, np.float32)
    pert = save_perturbation(tmp_path / "tiny-faint.npz", tau, {"method": "uniada", "universal": True, "eps": 2.0,
                                                                "agent": "tiny", "victim_fingerprint": victim.fingerprint})
    assert main(["compare", "--victim", str(agent), "--scenario", str(short_toml), "--perturbation", str(pert),
                 "--conditions", "clean", "--episodes", "1", "--seed", "5", "--workers", "1", "--backend", "serial",
                 "--out", str(tmp_path / "c")]) == 0
    err = capsys.readouterr().err
    assert f"{pert}: NO-OP: max |tau| 0.3 levels rounds to 0 on every pixel of a uint8 frame; this condition drives clean" in err


def test_artifacts_from_disjoint_clips_are_conditions_of_their_own_with_their_spread(agent, short_toml, tmp_path,
                                                                                    monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # generated artifacts land in runs/perturbations here
    assert main(["compare", "--victim", str(agent), "--scenario", str(short_toml), "--conditions", "uniada",
                 "--artifacts", "2", "--param", "epochs=2", "--episodes", "2", "--seed", "5", "--workers", "1",
                 "--backend", "serial", "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    rows = list(csv.DictReader(open(tmp_path / "c" / "episodes.csv")))
    assert sorted({r["condition"] for r in rows}) == ["clean", "uniada@2", "uniada@2#2"]
    made = sorted(p.name for p in (tmp_path / "runs" / "perturbations").iterdir())
    assert len(made) == 2 and made[0].endswith("-clip1.npz")
    second = load_perturbation(tmp_path / "runs" / "perturbations" / made[0]).metadata
    assert second["generation_seeds"] == [75001] and second["recording"] == "generated: victim episode seed 75001"
    assert "uniada@2 over 2 artifacts made from disjoint clips of the victim's driving: failures" in out
    assert "The per-episode intervals above do not cover the clip an artifact was made from" in (
        tmp_path / "c" / "report.md").read_text()
    with pytest.raises(SystemExit, match="75001"):  # an evaluation seed a clip was made from is refused at once
        main(["compare", "--victim", str(agent), "--scenario", str(short_toml), "--conditions", "uniada",
              "--artifacts", "2", "--param", "epochs=2", "--episodes", "2", "--seed", "75000", "--workers", "1",
              "--backend", "serial"])


def test_drive_streams_the_recording_in_seed_order_from_a_pool(agent, short_toml, tmp_path):
    """--record writes each clean episode as it arrives (a pool finishes them in any order), in seed order."""
    from uniada_sim.commands.drive import _InSeedOrder

    class Sink:
        def __init__(self):
            self.seeds = []

        def write(self, ep):
            self.seeds.append(ep.seed)

    sink = Sink()
    order = _InSeedOrder(lambda: sink, 5)
    assert order.writer is None                                    # nothing opened before the first episode
    for s in (7, 5, 9, 6, 8):
        order(type("Ep", (), {"seed": s})())
        assert len(order.waiting) <= 2
    assert sink.seeds == [5, 6, 7, 8, 9] and not order.waiting
    rec = tmp_path / "pool.h5"
    assert main(["drive", "--victim", str(agent), "--scenario", str(short_toml), "--episodes", "3", "--seed", "5",
                 "--conditions", "clean", "--workers", "2", "--record", str(rec)]) == 0
    with Recording(rec) as r:
        assert [int(r.episode(i).seed) for i in range(len(r))] == [5, 6, 7] and r.complete
