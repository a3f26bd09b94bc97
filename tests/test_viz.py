import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import rerun as rr  # a hard dependency (pyproject): a missing rerun is a broken install, not a skip

from uniada_sim.sim.actions import steering_scale_deg  # noqa: E402
from uniada_sim.policies.agents import save_agent
from uniada_sim.victims import load_victim  # noqa: E402
from uniada_sim.evaluation.conditions import Condition  # noqa: E402
from uniada_sim.policies.models import build_model  # noqa: E402
from uniada_sim.evaluation.online import AttackedPolicy  # noqa: E402
from uniada_sim.sim.rollout import run_episode  # noqa: E402
from uniada_sim.viz import RolloutLogger, blueprint, log_search  # noqa: E402
from tests.rerun_readers import entities, read_scalars  # noqa: E402


def _verify(path):
    exe = Path(sys.executable).parent / "rerun"
    out = subprocess.run([str(exe), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


def test_rollout_log_holds_exactly_the_recorded_actions(short_env, tmp_path):
    torch.manual_seed(0)
    agent = load_victim(str(save_agent(tmp_path / "a", build_model("pilotnet").eval(), "pilotnet",
                                       {"height": 64, "width": 128}, "highway")))
    path = tmp_path / "roll.rrd"
    rec = rr.RecordingStream("test")
    run = "seed3/noise"
    rec.save(str(path), default_blueprint=blueprint([run]))
    driver = AttackedPolicy(agent, "noise-uniform", eps=4.0)
    logger = RolloutLogger(rec, run, short_env, driver, steering_scale_deg(short_env.steering_range), 4.0)
    ep = run_episode(short_env, driver, seed=3, on_step=logger)
    rec.flush()
    rec.disconnect()
    scale = steering_scale_deg(short_env.steering_range)
    attacked = read_scalars(path, f"rollout/{run}/actions/steer_deg/attacked")
    clean = read_scalars(path, f"rollout/{run}/actions/steer_deg/clean")
    assert sorted(attacked) == list(range(ep.steps))
    np.testing.assert_allclose([attacked[t] for t in range(ep.steps)], ep.actions[:, 1] * scale, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([clean[t] for t in range(ep.steps)], ep.labels[:, 1] * scale, rtol=1e-5, atol=1e-6)
    dev = read_scalars(path, f"rollout/{run}/deviation/steer_deg")
    assert any(abs(v) > 0 for v in dev.values())  # noise changed the action
    ents = entities(path)
    for e in ("camera", "perturbed", "perturbation", "camera/steer"):
        assert f"rollout/{run}/{e}" in ents
    for e in ("scene", "scene/road", "scene/ego", "scene/ego/trajectory", "scene/vehicles"):
        assert f"world/{run}/{e}" in ents
    _verify(path)


def test_search_log_holds_aws_weights(tmp_path):
    path = tmp_path / "search.rrd"
    rec = rr.RecordingStream("test")
    rec.save(str(path))
    traces = {"loss": np.array([0.5, 0.4, 0.3, 0.2]), "weights": np.array([[0.5, 0.5], [0.6, 0.4], [0.7, 0.3],
                                                                          [0.65, 0.35]]),
              "epoch": np.array([1, 2]), "clip_me": np.array([[0.01, 0.02], [0.03, 0.04]])}
    from uniada_sim.metrics import Units

    log_search(rec, "uniada", traces, np.zeros((8, 8, 3), np.float32), 2.0, Units(45.0, 5.0), ("steer", "acc"))
    rec.flush()
    rec.disconnect()
    w = read_scalars(path, "search/uniada/weights/acc", timeline="search_step")
    assert w == {0: 0.5, 1: 0.4, 2: 0.3, 3: 0.35}
    me = read_scalars(path, "search/uniada/me/steer_deg", timeline="search_step")
    assert list(me.values()) == pytest.approx([0.45, 1.35])
    _verify(path)


def _listening(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp writes them) listening on ``port``."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:
                out.add(addr)
    return out


@pytest.mark.slow
def test_serve_binds_to_loopback_only_and_stops(capsys):
    import time

    from uniada_sim.rerun_server import ServeError, keep_serving, serve, stop_server

    proc, url = serve("127.0.0.1", grpc_port=19876, web_port=19090)
    try:
        assert url == "rerun+http://127.0.0.1:19876/proxy"
        assert _listening(19876) == {"0100007F"} and _listening(19090) == {"0100007F"}  # 127.0.0.1 only
        assert "bound to 127.0.0.1" in capsys.readouterr().out
        keep_serving(proc, 0.5)
        assert proc.poll() is not None
        time.sleep(0.5)
        assert _listening(19876) == set() and _listening(19090) == set()   # the viewer binary is gone too
    finally:
        stop_server(proc)
    with pytest.raises(ServeError, match="^--bind 'localhost:1': expected an IP address"):
        serve("localhost:1")


def test_video_shows_every_condition_side_by_side_and_marks_the_failure(tmp_path, short_toml):
    """--video: one panel per condition, as many video frames as the longest episode, readable by OpenCV."""
    import cv2

    from uniada_sim.video import write_video

    torch.manual_seed(0)
    victim = load_victim(str(save_agent(tmp_path / "a", build_model("pilotnet").eval(), "pilotnet",
                                        {"height": 64, "width": 128}, "highway")))
    path = write_video(tmp_path / "v.mp4", victim, str(short_toml), 3,
                       [Condition("clean", "clean"), Condition("noise", "noise-uniform", eps=8.0)], scale=2)
    cap = cv2.VideoCapture(str(path))
    n, w, h = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), int(cap.get(3)), int(cap.get(4))
    ok, first = cap.read()
    assert ok and n >= 2 and w == 2 * 128 * 2 + 6 and h == 34 + 64 * 2 + 22
    assert first[:, : 128 * 2].std() > 5 and first[:, -128 * 2:].std() > 5  # two real camera panels
    assert not list(tmp_path.glob("v.partial*"))
    try:
        import imageio_ffmpeg  # noqa: F401  (the video extra)
        assert b"avc1" in path.read_bytes()                   # H.264, which browsers play
    except ImportError:
        assert b"mp4v" in path.read_bytes()
    from uniada_sim.video import RED, _panel

    TOP = {"view": "topdown", "ego_position": [0.25, 0.5]}

    step = (np.zeros((64, 128, 3), np.uint8), np.zeros(2), np.array([0.0, 0.5]), 20.0, {})
    marked = _panel(step, 4, "uniada", 2, 8.6, TOP, 5.0, 3, "CRASH", True)
    assert tuple(marked[0, 0]) == RED and tuple(marked[-1, -1]) == RED          # red border from the failure on
    assert tuple(_panel(step, 2, "uniada", 2, 8.6, TOP, 5.0, 3, "CRASH", True)[-1, -1]) != RED
    with pytest.raises(ValueError, match=r"--video .*v.avi: expected a file name ending in .mp4"):
        write_video(tmp_path / "v.avi", victim, str(short_toml), 3, [Condition("clean", "clean")])


# --- the --serve server: dies with its run, refuses busy ports, keeps rerun's telemetry off (issue 26 item 6)

def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _alive(pid: int) -> bool:
    """Running (a zombie nobody reaps, as under a PID 1 that reaps none, counts as gone)."""
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
        except OSError:
            continue
    return out


#: a run that serves: open_stream with --serve on the ports of argv, then long work
_SERVING_RUN = """
import sys, time
from uniada_sim import rerun_server, viz
rerun_server.GRPC_PORT, rerun_server.WEB_PORT = int(sys.argv[1]), int(sys.argv[2])
stream = viz.open_stream(viz.RerunOptions(serve=True, bind="127.0.0.1"), "test")
print(stream.server.pid, flush=True)
time.sleep(120)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG and /proc are Linux's")
@pytest.mark.slow
def test_serve_dies_with_its_run_on_sigkill():
    import os
    import select
    import signal
    import time

    grpc, web = _free_port(), _free_port()
    run = subprocess.Popen([sys.executable, "-c", _SERVING_RUN, str(grpc), str(web)], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    procs = []
    try:
        line = ""
        while not line.strip().isdigit():  # after serve()'s own line (the URL)
            assert select.select([run.stdout], [], [], 60)[0], "the run did not start serving in 60 s"
            line = run.stdout.readline()
            assert line, run.stderr.read()
        watchdog = int(line)
        procs = [watchdog, *_children(watchdog)]
        assert len(procs) == 2 and all(map(_alive, procs)) and _listening(grpc) and _listening(web)
        os.kill(run.pid, signal.SIGKILL)
        run.wait(10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and (any(map(_alive, procs)) or _listening(grpc) or _listening(web)):
            time.sleep(0.1)
        assert not any(map(_alive, procs)), "the rerun server outlived its SIGKILLed run"
        assert _listening(grpc) == set() and _listening(web) == set()
    finally:
        run.kill()
        run.wait()
        for pid in procs:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_serve_refuses_a_busy_port_in_one_line(monkeypatch):
    import argparse
    import socket

    from uniada_sim import cli_options, rerun_server
    from uniada_sim.errors import UserError

    busy, web = _free_port(), _free_port()
    monkeypatch.setattr(rerun_server, "GRPC_PORT", busy)
    monkeypatch.setattr(rerun_server, "WEB_PORT", web)
    with socket.socket() as other:  # another viewer on the data port
        other.bind(("127.0.0.1", busy))
        other.listen()
        with pytest.raises(rerun_server.ServeError, match=rf"^--serve: port {busy} \(rerun's data port\) on "
                           r"127.0.0.1 is in use .*; stop it, or log with --save FILE.rrd / --spawn") as err:
            rerun_server.serve("127.0.0.1")
        assert isinstance(err.value, UserError) and "\n" not in str(err.value)
        assert _listening(web) == set()                    # nothing was started
        with pytest.raises(SystemExit, match=rf"^uniada-sim compare: --serve: port {busy} "):
            cli_options.check_serve_ports(argparse.Namespace(command="compare", serve=True, bind="127.0.0.1"))
    cli_options.check_serve_ports(argparse.Namespace(command="compare", serve=True, bind="127.0.0.1"))  # free again
    cli_options.check_serve_ports(argparse.Namespace(command="compare", serve=False, bind="127.0.0.1"))
    with pytest.raises(rerun_server.ServeError, match=r"^--bind 192.0.2.1: cannot listen on port \d+ there"):
        rerun_server.check_ports("192.0.2.1")  # TEST-NET-1: no address of this machine


@pytest.mark.slow
def test_cli_serve_on_a_busy_port_says_one_line_without_traceback(tmp_path):
    import socket

    from uniada_sim.rerun_server import GRPC_PORT

    with socket.socket() as other:
        try:
            other.bind(("127.0.0.1", GRPC_PORT))
            other.listen()
        except OSError:
            pass  # taken already: busy all the same
        out = subprocess.run([sys.executable, "-m", "uniada_sim.cli", "record", "--serve", "--episodes", "1",
                              "--out", str(tmp_path / "r.h5")], capture_output=True, text=True, timeout=120)
    lines = out.stderr.strip().splitlines()
    assert out.returncode != 0 and "Traceback" not in out.stderr, out.stderr
    assert len(lines) == 1 and lines[0].startswith(f"uniada-sim record: --serve: port {GRPC_PORT} "), out.stderr
    assert "serving" not in out.stdout and not (tmp_path / "r.h5").exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the child's /proc/<pid>/environ")
def test_serve_keeps_rerun_telemetry_off_unless_asked(monkeypatch):
    import os

    from uniada_sim.rerun_server import _environ, quiet_rerun_vars, serve, stop_server

    assert quiet_rerun_vars({}) == {"TELEMETRY_ENABLED": "false", "CI": "1"}
    assert quiet_rerun_vars({"TELEMETRY_ENABLED": "true", "FORCE_RERUN_ANALYTICS": "1"}) == {}   # asked for
    assert quiet_rerun_vars({"CI": "true"}) == {"TELEMETRY_ENABLED": "false"}
    for name in ("TELEMETRY_ENABLED", "CI", "FORCE_RERUN_ANALYTICS"):
        monkeypatch.delenv(name, raising=False)
    proc, _ = serve("127.0.0.1", grpc_port=_free_port(), web_port=_free_port())
    try:
        (server,) = _children(proc.pid)
        env = dict(e.split(b"=", 1) for e in Path(f"/proc/{server}/environ").read_bytes().split(b"\0") if b"=" in e)
        assert env[b"TELEMETRY_ENABLED"] == b"false" and env[b"CI"] == b"1"
    finally:
        stop_server(proc)
    assert "CI" not in os.environ                           # set for rerun's processes only
    with _environ({"CI": "1"}):                             # around --spawn: the SDK's own child inherits it
        assert os.environ["CI"] == "1"
    assert "CI" not in os.environ
    monkeypatch.setenv("TELEMETRY_ENABLED", "true")
    proc, _ = serve("127.0.0.1", grpc_port=_free_port(), web_port=_free_port())
    try:
        (server,) = _children(proc.pid)
        assert b"TELEMETRY_ENABLED=true" in Path(f"/proc/{server}/environ").read_bytes().split(b"\0")
    finally:
        stop_server(proc)
