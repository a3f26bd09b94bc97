import json

import numpy as np
import pytest
import torch

from uniada_sim.agents import save_agent
from uniada_sim.artifact import load_perturbation
from uniada_sim.cli import main
from uniada_sim.models import build_model
from uniada_sim.recording import RecordingWriter
from uniada_sim.rollout import ExpertPolicy, run_episode


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from uniada_sim.env import CameraDrivingEnv

    tmp = tmp_path_factory.mktemp("attack")
    env = CameraDrivingEnv("highway", overrides={"episode": {"duration": 2}, "traffic": {"vehicles_count": 5}})
    rec = tmp / "rec.h5"
    with RecordingWriter(rec, env.scenario, 0, "expert", env.frame_shape) as w:
        for s in (0, 1):
            w.write(run_episode(env, ExpertPolicy(), seed=s))
    torch.manual_seed(0)
    agent = save_agent(tmp / "agent", build_model("pilotnet").eval(), "pilotnet", {"height": 64, "width": 128},
                       "highway")
    return tmp, rec, agent


def test_attack_cli_writes_artifact_with_metadata(setup, capsys):
    tmp, rec, agent = setup
    out = tmp / "p.npz"
    png = tmp / "aws.png"
    assert main(["attack", "--agent", str(agent), "--recording", str(rec), "--method", "uniada", "--eps", "2",
                 "--epochs", "3", "--out", str(out), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "steer ME" in printed and "acc   ME" in printed and "km/h-style" in printed
    p = load_perturbation(out)
    m = p.metadata
    assert m["method"] == "uniada" and m["eps"] == 2.0 and m["agent"] == "agent" and m["frames"] == 10
    assert len(m["agent_weights_sha256"]) == 64 and len(m["recording_sha256"]) == 64
    assert m["hyperparameters"]["lr"] == 0.2 and m["hyperparameters"]["bs"] == 5
    assert p.traces["weights"].shape == (3 * 2, 2) and np.abs(p.tau).max() <= 2.0
    assert png.stat().st_size > 10_000


def test_attack_cli_rejects_mismatched_frames_and_empty_recordings(setup, tmp_path):
    tmp, rec, _ = setup
    wrong = save_agent(tmp_path / "wrong", build_model("pilotnet", height=96, width=192), "pilotnet",
                       {"height": 96, "width": 192}, "highway")
    with pytest.raises(SystemExit, match=r"has frames \(64, 128, 3\), agent 'wrong' expects \(96, 192, 3\)"):
        main(["attack", "--agent", str(wrong), "--recording", str(rec), "--out", str(tmp_path / "x.npz")])
    from uniada_sim.env import CameraDrivingEnv

    env = CameraDrivingEnv("highway")
    empty = tmp_path / "empty.h5"
    RecordingWriter(empty, env.scenario, 0, "expert", env.frame_shape).close()
    with pytest.raises(SystemExit, match="holds no episodes"):
        main(["attack", "--agent", str(setup[2]), "--recording", str(empty), "--out", str(tmp_path / "x.npz")])
    with pytest.raises(SystemExit, match="--method 'nope'"):
        main(["attack", "--agent", str(setup[2]), "--recording", str(rec), "--method", "nope",
              "--out", str(tmp_path / "x.npz")])


def test_offline_cli_tables_csv_markdown_and_resume(setup, capsys):
    tmp, rec, agent = setup
    out = tmp / "offline"
    args = ["offline", "--agent", str(agent), "--recording", str(rec), "--clips", "2", "--clip-len", "6",
            "--methods", "uniada,uniequal,fgsm", "--runs", "2", "--out-dir", str(out)]
    import uniada_sim.attacks.uniada as ua

    orig = ua.UniAda.__init__

    def short(self, *a, **kw):
        kw.setdefault("epochs", 2)
        orig(self, *a, **kw)

    ua.UniAda.__init__ = short
    try:
        assert main(args) == 0
        first = capsys.readouterr().out
        rows = (out / "rows.jsonl").read_text().splitlines()
        assert len(rows) == 3 * 2 * 2
        assert main(args) == 0  # resumes: nothing recomputed
        assert "run 0:" not in capsys.readouterr().out
    finally:
        ua.UniAda.__init__ = orig
    assert "UniAda vs UniEqual" in (out / "offline_report.md").read_text()
    assert "average" in first and "p (ME_S)" in first
    csv = (out / "offline_results.csv").read_text().splitlines()
    assert csv[0].startswith("method,clip,run,eps") and len(csv) == 13
    json.loads(rows[0])
