"""Kill `record`, `offline` and `compare` part-way (SIGINT and SIGKILL), resume, and compare with an
uninterrupted run: the same result, no duplicates, nothing finished recomputed."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from uniada_sim.storage.recording import Recording

ROOT = Path(__file__).resolve().parents[1]


def _short_scenario(folder: Path) -> Path:
    text = (ROOT / "envs" / "highway.toml").read_text()
    text = text.replace("duration = 40 ", "duration = 2 ").replace("vehicles_count = 20", "vehicles_count = 5")
    path = folder / "short.toml"
    path.write_text(text)
    return path


def _cli(*args, cwd):
    return [sys.executable, "-m", "uniada_sim.cli", *map(str, args)]


def _run(args, cwd):
    proc = subprocess.run(_cli(*args, cwd=cwd), cwd=cwd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc


def _killed(args, cwd, sig, when: float):
    proc = subprocess.Popen(_cli(*args, cwd=cwd), cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(when)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert "Traceback" not in err, err
    return proc.returncode


def _frames(path):
    with Recording(path) as rec:
        return [ep.frames[()] for ep in rec], rec.complete


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    return tmp, _short_scenario(tmp)


@pytest.mark.parametrize("sig,when", [(signal.SIGINT, 4.5), (signal.SIGKILL, 4.5), (signal.SIGKILL, 6.0)])
def test_record_resumes_to_the_uninterrupted_recording(short, sig, when):
    tmp, scenario = short
    full = tmp / "full.h5"
    if not full.exists():
        _run(["record", "--scenario", scenario, "--episodes", 12, "--out", full], tmp)
    out = tmp / f"cut-{sig.name}-{when}.h5"
    _killed(["record", "--scenario", scenario, "--episodes", 12, "--out", out], tmp, sig, when)
    _run(["record", "--scenario", scenario, "--episodes", 12, "--out", out, "--resume"], tmp)
    got, complete = _frames(out)
    want, _ = _frames(full)
    assert complete and len(got) == len(want) == 12
    assert all(np.array_equal(a, b) for a, b in zip(got, want))
    assert not out.with_name(out.name + ".partial").exists()


def test_offline_and_compare_resume_without_redoing_finished_work(short):
    tmp, scenario = short
    rec = tmp / "full.h5"
    if not rec.exists():
        _run(["record", "--scenario", scenario, "--episodes", 12, "--out", rec], tmp)
    agent = ROOT / "agents" / "highway-pilotnet"
    base = ["offline", "--agent", agent, "--recording", rec, "--clips", 6, "--clip-len", 8, "--methods", "fgsm,pa",
            "--runs", 2]
    _run(base + ["--out", tmp / "off-full"], tmp)
    want = [json.loads(x) for x in (tmp / "off-full" / "rows.jsonl").read_text().splitlines()]
    key = lambda r: (r["method"], r["clip"], r["run"])  # noqa: E731
    for sig in (signal.SIGINT, signal.SIGKILL):
        cut = tmp / f"off-{sig.name}"
        _killed(base + ["--out", cut], tmp, sig, 5.0)
        kept = len((cut / "rows.jsonl").read_text().splitlines()) if (cut / "rows.jsonl").exists() else 0
        proc = _run(base + ["--out", cut], tmp)
        got = [json.loads(x) for x in (cut / "rows.jsonl").read_text().splitlines()]
        assert proc.stdout.count(" run ") == len(want) - kept      # finished runs are not redone
        assert sorted(map(key, got)) == sorted(map(key, want))    # no duplicates, nothing missing
        for a, b in zip(sorted(got, key=key), sorted(want, key=key)):
            assert a["ME_steer_deg"] == b["ME_steer_deg"] and a["ME_acc_ms2"] == b["ME_acc_ms2"]

    cmp = ["compare", "--agent", agent, "--scenario", scenario, "--methods", "noise", "--episodes", 6,
           "--workers", 1]
    _run(cmp + ["--out", tmp / "cmp-full"], tmp)
    want = [json.loads(x) for x in (tmp / "cmp-full" / "episodes.jsonl").read_text().splitlines()]
    for sig in (signal.SIGINT, signal.SIGKILL):
        cut = tmp / f"cmp-{sig.name}"
        _killed(cmp + ["--out", cut], tmp, sig, 6.0)
        _run(cmp + ["--out", cut], tmp)
        got = [json.loads(x) for x in (cut / "episodes.jsonl").read_text().splitlines()]
        k = lambda r: (r["condition"], r["seed"])  # noqa: E731
        assert sorted(map(k, got)) == sorted(map(k, want))
        by = {k(r): r for r in got}
        for r in want:
            assert by[k(r)]["crashed"] == r["crashed"] and by[k(r)]["distance_m"] == pytest.approx(r["distance_m"])
        assert not (cut / ".lock").exists()
