import json
from pathlib import Path

import numpy as np
import pytest
import torch

from uniada_sim.policies.agents import save_agent
from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.cli import main
from uniada_sim.policies.models import build_model
from uniada_sim.storage.recording import RecordingWriter


@pytest.fixture(scope="module")
def setup(tmp_path_factory, short_recording):
    tmp = tmp_path_factory.mktemp("attack")
    rec = short_recording
    torch.manual_seed(0)
    agent = save_agent(tmp / "agent", build_model("pilotnet").eval(), "pilotnet", {"height": 64, "width": 128},
                       "highway")
    return tmp, rec, agent


def test_attack_cli_writes_artifact_with_metadata(setup, capsys):
    tmp, rec, agent = setup
    out = tmp / "p.npz"
    png = tmp / "aws.png"
    assert main(["attack", "--agent", str(agent), "--recording", str(rec), "--method", "uniada", "--eps", "2",
                 "--param", "epochs=20", "--out", str(out), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "steer ME" in printed and "acc   ME" in printed and "m/s²" in printed
    assert "uniada (preset authors; epochs=20)" in printed and "directions steer +1" in printed
    assert "x eps;" in printed and "survive uint8 quantisation" in printed and "AWS weights: a_steer" in printed
    p = load_perturbation(out, traces=True)
    m = p.metadata
    assert m["method"] == "uniada" and m["eps"] == 2.0 and m["agent"] == "agent" and m["frames"] == 10
    assert len(m["victim_fingerprint"]) == 64 and len(m["recording_sha256"]) == 64
    assert m["hyperparameters"]["lr"] == pytest.approx(2 / 255) and m["hyperparameters"]["bs"] == 5
    assert m["hyperparameters"]["grad_space"] == "unit" and m["preset"] == "authors"
    assert m["non_default"] == {"epochs": 20} and m["directions"] == {"steer": 1, "acc": 1}
    assert 0 < m["injection"]["max_abs_over_eps"] <= 1 and 0 < m["injection"]["survival"] <= 1
    assert p.traces["weights"].shape == (20 * 2, 2) and np.abs(p.tau).max() <= 2.0
    assert png.stat().st_size > 10_000


def test_attack_cli_rejects_mismatched_frames_and_empty_recordings(setup, tmp_path):
    tmp, rec, _ = setup
    wrong = save_agent(tmp_path / "wrong", build_model("pilotnet", height=96, width=192), "pilotnet",
                       {"height": 96, "width": 192}, "highway")
    with pytest.raises(SystemExit, match=r"victim 'wrong' takes frames \(96, 192, 3\) \(H, W, C\); .*rec.h5#episode0 gives \(64, 128, 3\)"):
        main(["attack", "--agent", str(wrong), "--recording", str(rec), "--out", str(tmp_path / "x.npz")])
    from uniada_sim.sim.env import CameraDrivingEnv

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
            "--methods", "uniada,uniequal,fgsm", "--runs", "2", "--out", str(out),
            "--param", "uniada.epochs=2", "--param", "uniequal.epochs=2"]
    assert main(args) == 0
    first = capsys.readouterr().out
    rows = (out / "rows.jsonl").read_text().splitlines()
    assert len(rows) == 3 * 2 * 2
    assert main(args) == 0  # resumes: nothing recomputed, and it says so
    second = capsys.readouterr().out
    assert "run 0:" not in second and "reused 12 of 12 runs from" in second
    with pytest.raises(SystemExit, match=r"offline: holds results of other settings \(params differ\); pass --overwrite"):
        main(args[:-2] + ["--param", "uniequal.epochs=3"])      # the report of other settings is not replaced silently
    capsys.readouterr()
    assert main(args[:-2] + ["--param", "uniequal.epochs=3", "--overwrite"]) == 0  # only uniequal recomputed
    again = capsys.readouterr().out
    assert "uniequal       ep000[0:6]     run 0:" in again and "uniada         ep000[0:6]     run 0:" not in again
    assert "UniAda vs UniEqual" in (out / "offline_report.md").read_text()
    assert "average" in first and "p (ME_steer)" in first and "ME_acc (m/s²)" in first
    assert "uniada (preset authors; epochs=2)" in first and "fgsm (preset authors)" in first
    csv = (out / "offline_results.csv").read_text().splitlines()
    assert csv[0].startswith("method,preset,clip,run,eps") and "ME_acc_ms2" in csv[0] and "survival" in csv[0]
    row = json.loads(rows[0])
    art = load_perturbation(row["artifact"])  # every run's artifact, in the attack command's format
    assert art.metadata["method"] == row["method"] and art.metadata["clip"] == row["clip"]
    assert art.metadata["agent"] == "agent" and art.metadata["seed"] == row["seed"]
    assert (out / "aws_trace.png").stat().st_size > 10_000


def test_param_and_preset_are_validated_in_one_line(setup, tmp_path, capsys):
    tmp, rec, agent = setup
    base = ["attack", "--agent", str(agent), "--recording", str(rec), "--out", str(tmp_path / "x.npz")]
    with pytest.raises(SystemExit, match=r"unknown parameter 'lrr' for uniada; valid keys: beta, bs, decay"):
        main(base + ["--param", "lrr=0.1"])
    with pytest.raises(SystemExit, match=r"parameter epochs='many': expected int"):
        main(base + ["--param", "epochs=many"])
    with pytest.raises(SystemExit, match=r"expected KEY=VALUE"):
        main(base + ["--param", "epochs"])
    with pytest.raises(SystemExit, match=r"--preset 'nope': no such preset for uniada; presets: authors, paper-table"):
        main(base + ["--preset", "nope"])
    off = ["offline", "--agent", str(agent), "--recording", str(rec), "--methods", "fgsm,pa", "--out",
           str(tmp_path / "o")]
    with pytest.raises(SystemExit, match=r"unknown parameter 'epochs' for fgsm, pa; valid keys: alpha, beta, iterations"):
        main(off + ["--param", "epochs=3"])
    with pytest.raises(SystemExit, match=r"method 'uniada' is not among the methods run"):
        main(off + ["--param", "uniada.epochs=3"])
    with pytest.raises(SystemExit, match=r"parameter epochs=none: expected int"):
        main(base + ["--param", "epochs=none"])
    with pytest.raises(SystemExit, match=r"parameter lr='1/0': expected float"):
        main(base + ["--param", "lr=1/0"])
    for flag, value in (("--eps", "nan"), ("--eps", "300"), ("--eps", "0")):
        with pytest.raises(SystemExit):
            main(base + [flag, value])
        assert f"argument --eps: '{value}': expected pixel levels out of 255 in (0, 255]" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no data: give --recording FILE.h5 or --dataset PREFIX:PATH"):
        main(["offline", "--victim", "highway-pilotnet", "--methods", "fgsm"])
    with pytest.raises(SystemExit, match=r"uniada-sim offline: bs = 0"):
        main(off[:6] + ["uniada", "--out", str(tmp_path / "o2"), "--param", "bs=0"])
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "o").exists()


def test_offline_honours_directions(setup, tmp_path, capsys):
    tmp, rec, agent = setup
    raw = {}
    for d in (1, -1):
        out = tmp_path / f"d{d}"
        assert main(["offline", "--agent", str(agent), "--recording", str(rec), "--methods", "fgsm", "--runs", "1",
                     "--clip-len", "8", "--steer-direction", str(d), "--out", str(out)]) == 0
        row = json.loads((out / "rows.jsonl").read_text().splitlines()[0])
        assert f"directions steer {d:+d}" in capsys.readouterr().out
        art = load_perturbation(row["artifact"])
        assert art.metadata["directions"]["steer"] == d
        raw[d] = d * row["ME_steer_deg"]   # the raw steering change: ME is signed in the attack direction
        assert row["ME_steer_deg"] > 0
    assert raw[1] > 0 > raw[-1]


def test_a_perturbation_that_rounds_away_is_flagged_not_reported(setup, tmp_path, capsys):
    tmp, rec, agent = setup
    out = tmp_path / "tiny"
    assert main(["offline", "--agent", str(agent), "--recording", str(rec), "--methods", "uniada", "--runs", "1",
                 "--clip-len", "5", "--eps", "0.4", "--param", "epochs=1", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "NO-OP: the quantised perturbation changes no pixel" in cap.err and "warning:" in cap.err
    row = json.loads((out / "rows.jsonl").read_text().splitlines()[0])
    assert row["flag"].startswith("NO-OP") and row["survival"] == 0.0
    assert "⚠" in (out / "offline_report.md").read_text()


def test_jsonl_logs_survive_a_torn_line_and_folders_have_one_owner(tmp_path):
    import os
    import subprocess
    import sys

    from uniada_sim.atomic import LockError, OutputLock, append_jsonl, read_jsonl

    log = tmp_path / "rows.jsonl"
    append_jsonl(log, {"a": 1})
    append_jsonl(log, {"a": 2})
    with open(log, "a") as fh:
        fh.write('{"a": 3, "b":')                       # killed in the middle of an append
    assert read_jsonl(log) == [{"a": 1}, {"a": 2}]
    append_jsonl(log, {"a": 4})
    assert read_jsonl(log) == [{"a": 1}, {"a": 2}, {"a": 4}]
    log.write_text('{"a": 1}\nnot json\n{"a": 2}\n')
    with pytest.raises(ValueError, match="rows.jsonl:2: not a JSON row"):
        read_jsonl(log)
    with OutputLock(tmp_path):
        with pytest.raises(LockError, match=f"in use by another run \\(host .*, PID {os.getpid()}\\)"):
            with OutputLock(tmp_path):
                pass
    assert not (tmp_path / ".lock").exists()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    import socket
    (tmp_path / ".lock").write_text(f"{socket.gethostname()} {dead.stdout.strip()}\n")   # a killed owner
    with OutputLock(tmp_path):                           # stale: taken over
        assert (tmp_path / ".lock").read_text().split()[1] == str(os.getpid())


def test_api_offline_names_the_default_folder_it_chose(short_recording, tmp_path, monkeypatch):
    from uniada_sim import api

    monkeypatch.chdir(tmp_path)
    res = api.offline("highway-pilotnet", recording=short_recording, methods=["fgsm"], runs=1, clip_len=8)
    assert res.out is not None and res.out.parent == Path("runs/offline") and res.out.name.startswith("highway-pilotnet-")
    assert (res.out / "offline_report.md").is_file() and len(res.rows) == 1
