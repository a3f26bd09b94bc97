"""Kill `record`, `offline` and `compare` part-way (SIGINT and SIGKILL), resume, and compare with an
uninterrupted run: the same result, no duplicates, nothing finished recomputed."""
import json
import os
import re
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
    return proc.returncode, err


def _killed_after(args, cwd, sig, episodes: int, total: int):
    """Send ``sig`` once the command's progress bar shows ``episodes`` of ``total`` done (not after a fixed
    time, which on a loaded host may land before it starts or after it ends): the cut always falls mid-run."""
    import threading

    proc = subprocess.Popen(_cli(*args, cwd=cwd), cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    seen, err = threading.Event(), bytearray()

    def read():
        while chunk := os.read(proc.stderr.fileno(), 4096):
            err.extend(chunk)
            # the bar redraws at most every 0.1 s, so it may skip a count: any count from ``episodes`` on
            done = [int(k) for k in re.findall(rf"(\d+)/{total} ".encode(), bytes(err))]
            if any(episodes <= k < total for k in done):
                seen.set()
        seen.set()

    t = threading.Thread(target=read, daemon=True)
    t.start()
    assert seen.wait(300), "the command showed no progress"
    proc.send_signal(sig)
    proc.wait(timeout=60)
    t.join(10)
    text = err.decode(errors="replace")
    assert "Traceback" not in text, text
    return proc.returncode, text


def _frames(path):
    with Recording(path) as rec:
        return [ep.frames[()] for ep in rec], rec.complete


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    return tmp, _short_scenario(tmp)


@pytest.mark.parametrize("sig,after", [(signal.SIGINT, 2), (signal.SIGKILL, 2), (signal.SIGKILL, 6)])
@pytest.mark.slow
def test_record_resumes_to_the_uninterrupted_recording(short, sig, after):
    tmp, scenario = short
    full = tmp / "full.h5"
    if not full.exists():
        _run(["record", "--scenario", scenario, "--episodes", 12, "--out", full], tmp)
    out = tmp / f"cut-{sig.name}-{after}.h5"
    rc, err = _killed_after(["record", "--scenario", scenario, "--episodes", 12, "--out", out], tmp, sig, after, 12)
    assert rc == (130 if sig == signal.SIGINT else -signal.SIGKILL), err   # the cut fell mid-run, always
    assert not out.exists() or sig == signal.SIGINT                     # a killed run leaves no final file
    if sig == signal.SIGINT:  # one line: what it kept and how to go on
        last = err.strip().splitlines()[-1]
        kept = re.search(r"^uniada-sim record: interrupted: .*cut-SIGINT-2.h5 keeps its (\d+) completed episodes; "
                         r"rerun with --resume to finish$", last)
        assert kept and after <= int(kept[1]) < 12, err
    _run(["record", "--scenario", scenario, "--episodes", 12, "--out", out, "--resume"], tmp)
    got, complete = _frames(out)
    want, _ = _frames(full)
    assert complete and len(got) == len(want) == 12
    assert all(np.array_equal(a, b) for a, b in zip(got, want))
    assert not out.with_name(out.name + ".partial").exists()


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_file_size_limit_during_record_ends_in_one_line_and_a_recording_resume_completes(short):
    """ulimit -f during record: HDF5 never writes past the limit (it crashed on a failed write), the
    episodes before it stay intact, and --resume gives the uninterrupted recording."""
    import resource

    tmp, scenario = short
    out, whole = tmp / "limited.h5", tmp / "unlimited.h5"
    args = ["record", "--scenario", scenario, "--episodes", "6", "--seed", "0", "--out", out]

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (120 * 1024, resource.RLIM_INFINITY))

    proc = subprocess.run(_cli(*args, cwd=tmp), cwd=tmp, capture_output=True, text=True, timeout=600, preexec_fn=limit)
    lines = [line for line in proc.stderr.splitlines() if line.startswith("uniada-sim record:")]
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr
    assert "the file-size limit (ulimit -f) leaves" in lines[0] and "--resume continues the recording" in lines[0]
    kept, complete = _frames(out)
    assert 1 <= len(kept) < 6 and not complete and not (tmp / "limited.h5.lock").exists()
    _run(args + ["--resume"], tmp)
    _run(["record", "--scenario", scenario, "--episodes", "6", "--seed", "0", "--out", whole], tmp)
    resumed, done = _frames(out)
    assert done and len(resumed) == 6 and all(np.array_equal(a, b) for a, b in zip(resumed, _frames(whole)[0]))


def test_a_full_disk_refuses_the_episode_before_hdf5_writes_it(tmp_path, monkeypatch, short_env):
    import os as _os
    from types import SimpleNamespace

    from uniada_sim.sim.rollout import ExpertPolicy, run_episode
    from uniada_sim.storage import recording
    from uniada_sim.storage.recording import RecordingError, RecordingWriter

    ep = run_episode(short_env, ExpertPolicy(), seed=0)
    path = tmp_path / "full.h5"
    real = _os.statvfs
    with RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape) as w:
        w.write(ep)
        monkeypatch.setattr(recording.os, "statvfs", lambda p: SimpleNamespace(f_bavail=10, f_frsize=4096))
        with pytest.raises(RecordingError, match=r"episode 1 needs about 0\.\d+ MB, the disk leaves 0\.04 MB; "
                                                 r"1 episode\(s\) kept intact"):
            w.write(ep)
        monkeypatch.setattr(recording.os, "statvfs", real)
    kept, complete = _frames(path)
    assert len(kept) == 1 and complete and np.array_equal(kept[0], ep.frames)


@pytest.mark.parametrize("how", ["script", "module"])
@pytest.mark.parametrize("when", [0.05, 0.3, 0.8, 1.5])
def test_ctrl_c_while_the_command_starts_is_one_line_and_status_130(tmp_path, when, how):
    """Ctrl-C during the imports (torch, gymnasium) once gave a traceback from inside an import, or an abort from
    torch's C++ side; the console script keeps it quiet until the command's own handling takes over."""
    script = Path(sys.executable).with_name("uniada-sim")
    t0 = time.perf_counter()  # the interpreter's own start (site, before any code of ours) is not ours to handle:
    subprocess.run([sys.executable, "-c", "pass"], check=True)  # ``when`` counts from the end of it, measured now
    startup = time.perf_counter() - t0
    command = [str(script)] if how == "script" else [sys.executable, "-m", "uniada_sim"]
    proc = subprocess.Popen([*command, "drive", "--victim", "highway-pilotnet", "--episodes", "1", "--conditions",
                             "clean", "--workers", "1"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(startup + when)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    lines = [ln for ln in err.splitlines() if ln.strip() and "%|" not in ln and "XDG_RUNTIME_DIR" not in ln]
    assert proc.returncode == 130 and "Traceback" not in err and "what()" not in err, err
    assert lines and lines[-1] in ("uniada-sim: interrupted while starting", "uniada-sim drive: interrupted"), err


def test_a_ctrl_c_while_record_starts_says_nothing_was_written(tmp_path, monkeypatch):
    from uniada_sim.errors import Interrupted
    from uniada_sim.commands import record as jobs

    def cut(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(jobs, "CameraDrivingEnv", cut)
    out = tmp_path / "r.h5"
    with pytest.raises(Interrupted, match=r"^interrupted while starting: nothing written to .*r\.h5; run the same command again$"):
        jobs.record("highway", 2, out=out)
    assert not out.exists() and not list(tmp_path.iterdir())
