"""Output folders never collide: default folders are keyed on everything that changes their content, and a
folder holding the results of other settings is refused unless --overwrite (issue 27 item 2)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from uniada_sim.workers import Pool
from uniada_sim.atomic import FolderTakenError, claim_folder


def test_claim_folder_resumes_the_same_settings_and_refuses_others(tmp_path):
    folder = tmp_path / "out"
    claim_folder(folder, {"episodes": 20, "seed": 100000})
    assert json.loads((folder / "settings.json").read_text()) == {"episodes": 20, "seed": 100000}
    (folder / "report.md").write_text("n = 20")
    claim_folder(folder, {"seed": 100000, "episodes": 20})          # the same settings: resume
    with pytest.raises(FolderTakenError, match=r"out: holds results of other settings \(episodes differ\); "
                                               r"pass --overwrite to replace them"):
        claim_folder(folder, {"episodes": 1, "seed": 100000})
    assert (folder / "report.md").read_text() == "n = 20"           # nothing was touched
    claim_folder(folder, {"episodes": 1, "seed": 100000}, overwrite=True)
    assert json.loads((folder / "settings.json").read_text())["episodes"] == 1


def test_a_folder_with_files_but_no_settings_is_not_taken_silently(tmp_path):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "report.md").write_text("someone's report")
    with pytest.raises(FolderTakenError, match="holds files but no settings.json"):
        claim_folder(tmp_path / "old", {"episodes": 1})
    claim_folder(tmp_path / "empty", {"episodes": 1})               # a new folder is fine
    (tmp_path / "locked").mkdir()
    (tmp_path / "locked" / ".lock").write_text("host 1\n")        # only our own lock in it: fine
    claim_folder(tmp_path / "locked", {"episodes": 1})


def test_the_default_compare_folder_is_keyed_on_episodes_seeds_and_weights():
    from uniada_sim.evaluation.closed_loop import Trial
    from uniada_sim.evaluation.conditions import DEFAULT_DIRECTIONS, Condition
    from uniada_sim.commands.compare import compare_out_dir
    from uniada_sim.victims import load_victim

    v = load_victim("highway-pilotnet")
    conds = [Condition("clean", "clean"), Condition("noise", "noise-uniform", None, 2.0)]
    folder = lambda c, n, s: compare_out_dir(Trial(v, "highway", c, n, s, DEFAULT_DIRECTIONS), 2.0)  # noqa: E731
    main = folder(conds, 20, 100000)
    assert main.name.startswith("highway-pilotnet-highway-eps2-n20-s100000-")
    others = {folder(conds, 1, 100000), folder(conds, 20, 100005), folder(conds[:1], 20, 100000)}
    assert main not in others and len(others) == 3
    v.fingerprint = "other weights"
    assert folder(conds, 20, 100000) != main


def test_a_one_episode_compare_does_not_replace_a_report_of_other_seeds(short_toml, tmp_path):
    from uniada_sim.commands import compare as jobs
    from uniada_sim.evaluation.closed_loop import Trial
    from uniada_sim.evaluation.conditions import Condition
    from uniada_sim.victims import load_victim

    v = load_victim("highway-pilotnet")
    trial = lambda seed: Trial(v, str(short_toml), [Condition("clean", "clean")], 1, seed)  # noqa: E731
    kw = dict(out_dir=tmp_path / "cmp", pool=Pool("serial"))
    jobs.compare(trial(3), **kw)
    report = (tmp_path / "cmp" / "report.md").read_text()
    with pytest.raises(FolderTakenError, match=r"cmp: holds results of other settings \(seed differ\)"):
        jobs.compare(trial(4), **kw)
    assert (tmp_path / "cmp" / "report.md").read_text() == report
    jobs.compare(trial(3), **kw)                                    # the same run again: resumes, same report
    assert (tmp_path / "cmp" / "report.md").read_text() == report


def test_json_outputs_are_strict_json_and_intervals_respect_their_range(tmp_path):
    from uniada_sim.atomic import write_json
    from uniada_sim.metrics import Units
    from uniada_sim.stats import mean_ci

    path = write_json(tmp_path / "s.json", {"ttf": [float("nan")] * 3, "p": float("inf"), "n": 1})
    assert json.loads(path.read_text()) == {"ttf": [None, None, None], "p": None, "n": 1}
    assert "NaN" not in path.read_text()
    # three failures at 2, 4 and 36 s: Student-t would reach below 0 s; a duration cannot
    m, lo, hi = mean_ci([2.0, 4.0, 36.0], floor=0.0)
    assert lo == 0.0 and m == 14.0 and hi > 36.0
    assert Units(steer_deg=8.594).thresholds()["steer"] == (0.43, 1.72, 2.58, 3.44)   # not steer@0.4297


def test_logs_and_figures_are_never_written_through_a_symlink(tmp_path):
    from uniada_sim.atomic import UnsafePathError, append_jsonl, read_jsonl

    outside = tmp_path / "precious.jsonl"
    outside.write_text('{"mine": 1}\n')
    (tmp_path / "out").mkdir()
    link = tmp_path / "out" / "episodes.jsonl"
    link.symlink_to(outside)
    with pytest.raises(UnsafePathError, match=r"episodes.jsonl: is a symbolic link \(to .*precious.jsonl\)"):
        append_jsonl(link, {"row": 1})
    with pytest.raises(UnsafePathError):
        read_jsonl(link)
    assert outside.read_text() == '{"mine": 1}\n'


def test_figures_are_written_atomically(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from uniada_sim.atomic import save_figure

    fig, _ = plt.subplots()
    path = save_figure(fig, tmp_path / "f.png")
    good = path.read_bytes()
    assert good[:8] == b"\x89PNG\r\n\x1a\n" and not (tmp_path / "f.png.partial").exists()

    # a render that dies half way (a kill, a full disk) leaves the good figure untouched: a plain
    # fig.savefig(path) would have truncated it to the bytes written so far
    def dies(target, **kw):
        if isinstance(target, (str, Path)):
            Path(target).write_bytes(b"\x89PNG half")
        else:
            target.write(b"\x89PNG half")
        raise OSError("disk full")

    fig.savefig = dies
    with pytest.raises(OSError, match="disk full"):
        save_figure(fig, path)
    assert path.read_bytes() == good and sorted(p.name for p in tmp_path.iterdir()) == ["f.png"]


def test_offline_resume_is_keyed_on_the_frames_not_the_path(tmp_path):
    """A recording replaced under the same name and path: its old rows are not reused as if fresh."""
    import numpy as np

    from uniada_sim.attacks.settings import AttackSettings
    from uniada_sim.evaluation.offline import evaluate_offline
    from uniada_sim.storage.clip import Clip
    from uniada_sim.metrics import Units
    from uniada_sim.victims import load_victim

    model = load_victim("highway-pilotnet").model
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (4, 64, 128, 3), dtype=np.uint8)
    log = tmp_path / "rows.jsonl"
    kw = dict(methods=["fgsm"], settings=AttackSettings(2.0), runs=1, units=Units(), log=lambda *_: None, out_dir=tmp_path)
    clip = Clip("rec-ep0", frames, np.full(4, 20.0, np.float32), "rec.h5")
    evaluate_offline(model, [clip], **kw)
    evaluate_offline(model, [clip], **kw)
    assert len(log.read_text().splitlines()) == 1                 # the same frames: reused
    replaced = Clip("rec-ep0", 255 - frames, clip.speeds, "rec.h5")  # same name, same source, other content
    evaluate_offline(model, [replaced], **kw)
    assert len(log.read_text().splitlines()) == 2                 # recomputed


def test_an_npz_that_would_inflate_is_refused_from_its_header(tmp_path):
    """A tiny compressed file whose array header claims billions of elements: refused before decompressing."""
    import numpy as np

    from uniada_sim.storage.artifact import ArtifactError, load_perturbation

    import io
    import zipfile

    path = tmp_path / "bomb.npz"
    header = io.BytesIO()  # what a zip bomb's .npy starts with: a header claiming 3.2e9 elements
    np.lib.format.write_array_header_1_0(header, {"descr": "|u1", "fortran_order": False, "shape": (2**15, 2**15, 3)})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("tau.npy", header.getvalue() + bytes(1000))
        zf.writestr("metadata.npy", header.getvalue())
    assert path.stat().st_size < 10_000
    with pytest.raises(ArtifactError, match=r"bomb.npz: array 'tau' has shape \(32768, 32768, 3\) "
                                            r"\(3221225472 elements\); an artifact holds at most"):
        load_perturbation(path)


def test_more_clips_than_the_recording_has_episodes_is_refused(tmp_path, short_env):
    from uniada_sim.evaluation.offline import recording_clips
    from uniada_sim.sim.rollout import ExpertPolicy, run_episode
    from uniada_sim.storage.recording import RecordingWriter

    path = tmp_path / "one.h5"
    with RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape) as w:
        w.write(run_episode(short_env, ExpertPolicy(), seed=0))
    assert len(recording_clips(path, 1, 5)) == 1
    with pytest.raises(ValueError, match=r"one.h5: --clips 3: the recording holds 1 episode\(s\); ask for at most 1"):
        recording_clips(path, 3, 5)


@pytest.mark.parametrize("command", ["compare", "sweep", "offline", "bench"])
def test_a_second_run_on_a_live_runs_folder_is_one_line_and_touches_nothing(command, tmp_path):
    """Two writers, one folder: while a run holds its output's lock, another run of any folder command on the
    same --out stops at once with the holder's host and PID, without suggesting --overwrite."""
    import os
    import subprocess
    import sys

    from uniada_sim.atomic import OutputLock

    import cv2
    import numpy as np

    (tmp_path / "clip").mkdir()
    cv2.imwrite(str(tmp_path / "clip" / "0.png"), np.full((88, 200, 3), 90, np.uint8))
    out = tmp_path / "live"
    out.mkdir()
    (out / "episodes.jsonl").write_text('{"condition": "clean"}\n')
    argv = {"compare": ["compare", "--conditions", "noise", "--episodes", "1"],
            "sweep": ["sweep", "--conditions", "noise", "--episodes", "1"],
            "offline": ["offline", "--victim", "cilrs:random", "--dataset", f"frames:{tmp_path / 'clip'}", "--methods", "fgsm"],
            "bench": ["bench", "--victim", "highway-pilotnet", "--episodes", "1"]}[command]
    with OutputLock(out):  # this test process is the live run
        proc = subprocess.run([sys.executable, "-m", "uniada_sim.cli", *argv, "--out", str(out), "--overwrite"],
                              capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "XDG_RUNTIME_DIR" not in ln and "%|" not in ln]
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    assert f"in use by another run (host {os.uname().nodename}, PID {os.getpid()})" in lines[-1], proc.stderr
    assert "--overwrite" not in lines[-1]
    assert (out / "episodes.jsonl").read_text() == '{"condition": "clean"}\n' and not (out / "settings.json").exists()


@pytest.mark.parametrize("command", ["train", "attack"])
def test_train_and_attack_hold_their_outputs_lock(command, tmp_path, short_recording):
    """train locks its agent folder and attack its artifact file (``<out>.lock``): a second writer stops in one
    line naming the live run, and the output is untouched."""
    import os
    import subprocess
    import sys

    from uniada_sim.atomic import OutputLock

    out = tmp_path / ("agent" if command == "train" else "a.npz")
    argv = {"train": ["train", "--out", str(out), "--overwrite"],
            "attack": ["attack", "--victim", "highway-pilotnet", "--recording", str(short_recording), "--out", str(out),
                       "--overwrite"]}[command]
    lock = OutputLock(out) if command == "train" else OutputLock.for_file(out)
    with lock:  # this test process is the live run
        proc = subprocess.run([sys.executable, "-m", "uniada_sim.cli", *argv], capture_output=True, text=True,
                              timeout=120, cwd=tmp_path)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    assert f"in use by another run (host {os.uname().nodename}, PID {os.getpid()})" in proc.stderr.splitlines()[-1]
    assert not (out / "model.safetensors").exists() and not (out.is_file())


def test_force_takes_another_hosts_lock_from_the_command_line(tmp_path):
    import subprocess
    import sys

    import cv2
    import numpy as np

    (tmp_path / "clip").mkdir()
    cv2.imwrite(str(tmp_path / "clip" / "0.png"), np.full((88, 200, 3), 90, np.uint8))
    out = tmp_path / "o"
    out.mkdir()
    (out / ".lock").write_text("gone-host 4242\n")
    argv = ["offline", "--victim", "cilrs:random", "--dataset", f"frames:{tmp_path / 'clip'}", "--methods", "fgsm",
            "--runs", "1", "--out", str(out)]
    proc = subprocess.run([sys.executable, "-m", "uniada_sim.cli", *argv], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)
    assert proc.returncode != 0 and "pass --force (or remove" in proc.stderr.splitlines()[-1], proc.stderr
    proc = subprocess.run([sys.executable, "-m", "uniada_sim.cli", *argv, "--force"], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "--force: taking the lock of host 'gone-host' (PID 4242)" in proc.stderr
    assert not (out / ".lock").exists() and (out / "settings.json").is_file()


def test_no_writer_follows_a_planted_link_or_writes_into_a_linked_folder(tmp_path):
    """A link at a writer's temporary name is removed, never written through; a folder that is a link is
    refused in one line; a target that is a link is replaced by the file, its old target untouched."""
    import numpy as np

    from uniada_sim.atomic import UnsafePathError, write_csv, write_json, write_text
    from uniada_sim.storage.artifact import save_npz

    victim_file = tmp_path / "precious.txt"
    victim_file.write_text("keep me")
    out = tmp_path / "out"
    out.mkdir()
    for name, write in (("a.json", lambda p: write_json(p, {"x": 1})), ("b.md", lambda p: write_text(p, "hi")),
                        ("c.csv", lambda p: write_csv(p, [{"x": 1}]))):
        (out / f"{name}.partial").symlink_to(victim_file)
        write(out / name)
        assert victim_file.read_text() == "keep me" and not (out / name).is_symlink()
        assert not (out / f"{name}.partial").exists()
    link = out / "d.json"
    link.symlink_to(victim_file)                          # the target itself a link: replaced, not written through
    write_json(link, {"y": 2})
    assert victim_file.read_text() == "keep me" and json.loads(link.read_text()) == {"y": 2} and not link.is_symlink()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "artifacts").symlink_to(elsewhere)
    with pytest.raises(UnsafePathError, match=r"artifacts: is a symbolic link \(to .*elsewhere\); a run writes only "
                                              "into real folders"):
        save_npz(out / "artifacts" / "x.npz", {"tau": np.zeros(3)}, {})
    with pytest.raises(UnsafePathError, match="is a symbolic link"):
        write_text(out / "artifacts" / "y.md", "no")
    assert list(elsewhere.iterdir()) == []
    import os
    (out / f"e.npz.{os.getpid()}.partial.npz").symlink_to(victim_file)  # the artifact writer's own temporary name
    save_npz(out / "e.npz", {"tau": np.zeros(3)}, {})
    assert victim_file.read_text() == "keep me" and np.load(out / "e.npz")["tau"].shape == (3,)


def test_overwrite_moves_the_old_outputs_aside_before_the_new_settings_land(tmp_path):
    """Claimed with --overwrite, a folder keeps its lock and keyed logs; the old report goes beside it, so a
    run killed right after the claim never shows new settings next to the old report."""
    out = tmp_path / "cmp"
    claim_folder(out, {"episodes": 20})
    (out / "report.md").write_text("old report")
    (out / "episodes.jsonl").write_text('{"condition": "clean"}\n')
    with pytest.raises(FolderTakenError):
        claim_folder(out, {"episodes": 10})
    claim_folder(out, {"episodes": 10}, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["episodes.jsonl", "settings.json"]
    aside = tmp_path / "cmp.replaced-1"
    assert (aside / "report.md").read_text() == "old report"
    assert json.loads((aside / "settings.json").read_text()) == {"episodes": 20}
    claim_folder(out, {"episodes": 5}, overwrite=True)
    assert (tmp_path / "cmp.replaced-2" / "settings.json").is_file() and (aside / "report.md").is_file()
