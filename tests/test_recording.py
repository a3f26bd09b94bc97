import h5py
import numpy as np
import pytest

from uniada_sim.cli import main
from uniada_sim.storage.recording import Recording, RecordingError, RecordingWriter
from uniada_sim.sim.rollout import ExpertPolicy, run_episode


@pytest.fixture
def recorded(short_env, tmp_path):
    path = tmp_path / "rec.h5"
    eps = [run_episode(short_env, ExpertPolicy(), seed=s) for s in (0, 1)]
    with RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape) as w:
        for ep in eps:
            w.write(ep)
    return path, eps


def test_roundtrip_is_lossless_and_lazy(recorded):
    path, eps = recorded
    with Recording(path) as rec:
        assert len(rec) == 2 and rec.complete and rec.frame_shape == (64, 128, 3)
        assert "highway" in rec.attrs["scenario_toml"] and rec.attrs["versions"]["torch"].startswith("2.13")
        for ep, stored in zip(eps, rec):
            assert isinstance(stored.frames, h5py.Dataset)  # not loaded
            np.testing.assert_array_equal(stored.frames[()], ep.frames)
            np.testing.assert_array_equal(stored.labels, ep.labels)
            np.testing.assert_array_equal(stored.actions_physical, ep.actions_physical)
            assert stored.seed == ep.seed
        batches = list(rec.iter_batches(4))
        assert sum(len(b[0]) for b in batches) == rec.total_frames
        assert max(len(b[0]) for b in batches) == 4


def test_frames_are_compressed(recorded):
    path, _ = recorded
    with Recording(path) as rec:
        assert rec.episode(0).frames.compression == "gzip"


def test_truncated_file(recorded, tmp_path):
    path, _ = recorded
    bad = tmp_path / "trunc.h5"
    bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(RecordingError, match="trunc.h5.*(truncated or corrupted|corrupted recording)"):
        Recording(bad)


def test_wrong_dtype_missing_dataset_and_version(recorded, tmp_path):
    path, _ = recorded
    with h5py.File(path, "a") as f:
        del f["episodes/000001/speeds"]
        f["episodes/000001/speeds"] = np.zeros(10, np.int32)
    with pytest.raises(RecordingError, match=r"episodes/000001/speeds: dtype int32, expected float32"):
        Recording(path)
    with h5py.File(path, "a") as f:
        del f["episodes/000001/speeds"]
    with pytest.raises(RecordingError, match=r"episodes/000001/speeds: missing dataset"):
        Recording(path)
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(RecordingError, match="format_version 99 is not supported"):
        Recording(path)


def test_foreign_files(tmp_path):
    foreign = tmp_path / "other.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.arange(3)
    with pytest.raises(RecordingError, match="other.h5: not a uniada-sim recording"):
        Recording(foreign)
    text = tmp_path / "notes.h5"
    text.write_text("hello")
    with pytest.raises(RecordingError, match="not a readable HDF5 file"):
        Recording(text)
    with pytest.raises(RecordingError, match="no such recording file"):
        Recording(tmp_path / "missing.h5")


def test_interrupted_write_keeps_finished_episodes_and_resumes(short_env, tmp_path):
    path = tmp_path / "rec.h5"
    ep = run_episode(short_env, ExpertPolicy(), seed=0)
    with pytest.raises(KeyboardInterrupt):
        with RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape) as w:
            w.write(ep)
            raise KeyboardInterrupt
    assert not path.with_name("rec.h5.partial").exists()
    with Recording(path) as rec:
        assert len(rec) == 1 and not rec.complete
    w = RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape, resume=True)
    assert w.episodes_written == 1
    w.write(ep)
    w.close()
    with Recording(path) as rec:
        assert len(rec) == 2 and rec.complete
    with pytest.raises(RecordingError, match="cannot resume: attribute 'seed'"):
        RecordingWriter(path, short_env.scenario, 5, "expert", short_env.frame_shape, resume=True)


def test_cli_record(short_toml, tmp_path, capsys):
    out = tmp_path / "cli.h5"
    assert main(["record", "--scenario", str(short_toml), "--episodes", "2", "--seed", "4", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert '"seed": 4' in printed and '"seed": 5' in printed and "wrote" in printed
    with Recording(out) as rec:
        assert len(rec) == 2 and rec.attrs["seed"] == 4 and rec.episode(1).seed == 5
        assert len(rec.episode(0)) == 10


def test_cli_record_rejects_bad_scenario(short_toml, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(short_toml.read_text().replace("scaling = ", "zoom = "))
    with pytest.raises(SystemExit, match=r"bad.toml: \[camera\] unknown key 'zoom'"):
        main(["record", "--scenario", str(bad), "--out", str(tmp_path / "x.h5")])


def test_a_finished_recording_is_never_replaced_without_overwrite(short_env, tmp_path):
    path = tmp_path / "rec.h5"
    ep = run_episode(short_env, ExpertPolicy(), seed=0)
    with RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape) as w:
        w.write(ep)
        w.write(ep)
    before = path.read_bytes()
    with pytest.raises(RecordingError, match="exists; --resume adds the missing episodes, --overwrite replaces it"):
        RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape)
    assert path.read_bytes() == before
    with RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape, overwrite=True) as w:
        w.write(ep)
    with Recording(path) as rec:
        assert len(rec) == 1


def test_resume_after_a_hard_kill_keeps_the_partial_and_drops_a_torn_episode(short_env, tmp_path):
    import h5py

    path = tmp_path / "rec.h5"
    ep = run_episode(short_env, ExpertPolicy(), seed=0)
    w = RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape)
    w.write(ep)
    w.write(ep)
    torn = w.file["episodes"].create_group("000002")          # killed inside the third write
    torn.create_dataset("frames", data=ep.frames)
    w.file.close()                                             # no rename: what SIGKILL leaves behind,
    import socket                                              # with the lock of a process that is gone

    w.lock.path.write_text(f"{socket.gethostname()} 999999999\n")
    partial = path.with_name("rec.h5.partial")
    assert partial.exists() and not path.exists()
    with pytest.raises(RecordingError, match="rec.h5.partial: exists; --resume"):
        RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape)
    w = RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape, resume=True)
    assert w.episodes_written == 2                              # both finished episodes kept, torn one dropped
    w.write(ep)
    w.close()
    with Recording(path) as rec:
        assert len(rec) == 3 and rec.complete
    assert not partial.exists()
    with h5py.File(path, "r") as f:
        assert sorted(f["episodes"]) == ["000000", "000001", "000002"]


def test_a_second_writer_of_a_live_recording_is_refused_even_with_overwrite(short_env, tmp_path):
    """Two runs, one file: the second fails in one line naming the live run, and never deletes its episodes."""
    from uniada_sim.atomic import LockError

    path = tmp_path / "rec.h5"
    ep = run_episode(short_env, ExpertPolicy(), seed=0)
    w = RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape)
    w.write(ep)
    with pytest.raises(LockError, match=r"rec.h5: in use by another run \(host .*, PID \d+\); wait for it"):
        RecordingWriter(path, short_env.scenario, 0, "expert", short_env.frame_shape, overwrite=True)
    w.write(ep)
    w.close()
    with Recording(path) as rec:
        assert len(rec) == 2 and rec.complete
    assert not path.with_name("rec.h5.lock").exists()


def test_a_lock_from_another_host_is_never_taken(tmp_path):
    from uniada_sim.atomic import LockError, OutputLock

    (tmp_path / ".lock").write_text("other-host 12345\n")
    with pytest.raises(LockError, match=r"locked by a run on host 'other-host' \(PID 12345\); if that run is gone, "
                                        r"pass --force \(or remove .*\.lock\)"):
        with OutputLock(tmp_path):
            pass
    assert (tmp_path / ".lock").read_text() == "other-host 12345\n"


def test_force_takes_a_lock_from_another_host_and_says_so(tmp_path, capsys, monkeypatch):
    from uniada_sim.atomic import OutputLock

    (tmp_path / ".lock").write_text("other-host 12345\n")
    monkeypatch.setattr(OutputLock, "force", True)
    with OutputLock(tmp_path):
        assert (tmp_path / ".lock").read_text().split()[1] == str(__import__("os").getpid())
    assert "--force: taking the lock of host 'other-host' (PID 12345)" in capsys.readouterr().err
    assert not (tmp_path / ".lock").exists()


def test_force_never_takes_a_live_lock_on_this_host(tmp_path, monkeypatch):
    import os
    import socket

    from uniada_sim.atomic import LockError, OutputLock

    (tmp_path / ".lock").write_text(f"{socket.gethostname()} {os.getppid()}\n")
    monkeypatch.setattr(OutputLock, "force", True)
    with pytest.raises(LockError, match=r"in use by another run"):
        with OutputLock(tmp_path):
            pass
