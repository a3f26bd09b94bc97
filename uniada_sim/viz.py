"""All rerun logging of uniada-sim, with one entity hierarchy and one blueprint.

Entity paths (timeline ``step`` for rollouts and offline frames, ``search_step`` for attack searches):

    world/<run>/scene                       Transform3D: moves the ego to the origin (the view follows it)
    world/<run>/scene/road                  LineStrips2D: lane borders (static, metres)
    world/<run>/scene/ego                   Boxes2D: the ego (top-down, metres)
    world/<run>/scene/ego/trajectory        LineStrips2D: the ego path so far
    world/<run>/scene/vehicles              Boxes2D: the other vehicles
    rollout/<run>/camera                    Image: the clean camera frame
    rollout/<run>/camera/steer              Arrows2D: the victim's steering on the clean frame (green, long)
                                            and on the attacked frame (red, shorter; attacked runs only)
    rollout/<run>/perturbed                 Image: the frame the policy saw (perturbed)
    rollout/<run>/perturbation              Image: perturbed - clean, scaled x(127 / eps) around grey
    rollout/<run>/actions/steer_deg/{clean,attacked}   Scalars [deg]
    rollout/<run>/actions/acc_ms2/{clean,attacked}     Scalars [m/s^2]
    rollout/<run>/deviation/{steer_deg,acc_ms2}        Scalars: attacked - clean
    rollout/<run>/events                    TextLog: crash, off-road, lane departure
    search/<method>/me/{steer_deg,acc_<unit>}  Scalars: clip ME during the search (unit: ms2, kmh)
    search/<method>/weights/{steer,acc}     Scalars: AWS weights
    search/<method>/loss                    Scalars
    search/<method>/perturbation            Image: snapshots of tau (scaled)
    offline/<clip>/frame                    Image
    offline/<clip>/pred/{steer_deg,acc_<unit>}/{clean,adversarial}   Scalars (unit: ms2, kmh)

``<run>`` is ``seed<seed>/<condition>``: the clean and attacked episodes of one
seed share the ``step`` timeline and sit side by side in the blueprint.
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from uniada_sim.errors import UserError

ARROW_LEN = 0.35  # of the frame width, for full-range steering


def add_rerun_args(p) -> None:
    """The shared option set of every command that can log to rerun."""
    g = p.add_argument_group("rerun")
    g.add_argument("--rerun", action="store_true", help="log to rerun (default: save to recordings/<command>.rrd)")
    g.add_argument("--save", type=Path, default=None, help="write the rerun log to this .rrd file")
    g.add_argument("--spawn", action="store_true", help="open the native rerun viewer")
    g.add_argument("--serve", action="store_true",
                   help="serve the web viewer (port 9090, data on 9876) on --bind, and keep serving after the run "
                        "until Ctrl-C or --serve-for seconds")
    g.add_argument("--bind", default="127.0.0.1",
                   help="address --serve listens on (default: 127.0.0.1, this machine only); another address "
                        "exposes the logged frames to the network and prints a warning")
    g.add_argument("--serve-for", type=float, default=None, metavar="SECONDS",  # checked in open_stream
                   help="with --serve: stop serving this many seconds after the run (default: until Ctrl-C)")
    g.add_argument("--rerun-episodes", type=int, default=1, help="episodes to log (rollout commands; default: 1)")


def open_stream(args, app: str, runs: list[str] | None = None):
    """A RecordingStream for the parsed options, or None without --rerun/--save/--spawn/--serve."""
    if not (args.rerun or args.save or args.spawn or args.serve):
        return None
    import os

    os.environ.setdefault("TELEMETRY_ENABLED", "false")  # the SDK's OpenTelemetry traces (quiet_rerun_vars)
    import rerun as rr

    rec = rr.RecordingStream(f"uniada-sim-{app}")  # an entry name: rerun 0.41 refuses "/"
    bp = blueprint(runs or [])
    if args.spawn:
        with _environ(quiet_rerun_vars()):  # the native viewer the SDK starts inherits them
            rec.spawn(default_blueprint=bp)
    if args.serve:
        args.rerun_server, url = serve(args.bind)
        rec.connect_grpc(url, default_blueprint=bp)
    if args.save or not (args.spawn or args.serve):
        path = args.save or Path("recordings") / f"{app}.rrd"
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(path), default_blueprint=bp)
        args.rrd_path = path
    return rec


def close_stream(rec, args) -> None:
    """Flush the stream, finalise the .rrd, and keep a --serve viewer up as asked."""
    if rec is None:
        return
    rec.flush()
    if getattr(args, "rrd_path", None):
        rec.disconnect()  # finalises the .rrd (footer)
        print(f"wrote rerun log {args.rrd_path} (open it with: rerun {args.rrd_path})")
    keep_serving(args)


def rollout_logger(rec, run, env, driver, eps: float = 2.0):
    from uniada_sim.sim.actions import steering_scale_deg

    base = env.unwrapped
    return RolloutLogger(rec, run, base, driver, steering_scale_deg(base.steering_range), eps,
                         dict(base.scenario["camera"]))


def log_rollouts(args, app, victim, scenario, seed, conds, directions=None) -> None:
    """Replay the first --rerun-episodes seeds in this process under each of ``conds`` (Conditions), with the
    run's ``directions``, logging each condition side by side."""
    from uniada_sim.evaluation.replay import drive_condition
    from uniada_sim.sim.env import CameraDrivingEnv

    runs = [f"seed{seed + i}/{c.name}" for i in range(args.rerun_episodes) for c in conds]
    rec = open_stream(args, app, runs)
    env = CameraDrivingEnv(scenario)
    for i in range(args.rerun_episodes):
        for c in conds:
            path = f"seed{seed + i}/{c.name}"
            drive_condition(env, victim, c, seed + i, directions=directions,
                            allow_transfer=getattr(args, "allow_transfer", False),
                            watch=lambda driver, path=path, eps=c.eps: rollout_logger(rec, path, env, driver, eps))
    close_stream(rec, args)


def log_attack_search(rec, model, clip, result, eps, units) -> None:
    """The search traces and the clip's clean / adversarial predictions, to a rerun stream."""
    import torch

    from uniada_sim.attacks import get_attack

    log_search(rec, result.method, result.traces, result.tau, eps, units, result.params["objectives"])
    device = next(model.parameters()).device
    att = get_attack(result.method, model, eps=eps, device=str(device),
                     params={"use_mask": True} if result.params.get("use_mask") else None)
    f, s_ = att.prepare(clip.frames, clip.measurements(model))
    att.set_mask(clip.mask, f)
    log_offline(rec, clip.name, clip.frames, att.predict(f, s_).numpy(),
                att.predict(f, s_, torch.as_tensor(result.tau)).numpy(), units)


GRPC_PORT, WEB_PORT = 9876, 9090  # rerun's data (gRPC) and web-viewer ports; read when a server starts


class ServeError(RuntimeError, UserError):
    """--serve cannot serve: a port is taken, --bind is no address of this machine, the server did not start."""


def check_serve_ports(args) -> None:
    """For ``cli_options.check_before_work``: with --serve, the ports must be free on --bind before any long
    work (compare logs its episodes only at the end). One line naming the command, as check_before_work's own."""
    if not getattr(args, "serve", False):
        return
    try:
        check_ports(args.bind)
    except ServeError as err:
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None


def check_ports(bind: str, grpc_port: int | None = None, web_port: int | None = None) -> None:
    """Refuse to serve on a port something already listens on: rerun's server would fail to bind, but the
    check that it is up (a connection to the port) would reach the other server, and the run would log into
    that one's viewer. Raises :class:`ServeError`, one line naming the port and what to do."""
    import errno

    for port, what in ((grpc_port or GRPC_PORT, "data"), (web_port or WEB_PORT, "web viewer")):
        err = _bind_error(bind, port)
        if err is None:
            continue
        if err.errno == errno.EADDRINUSE:
            raise ServeError(f"--serve: port {port} (rerun's {what} port) on {bind} is in use (another rerun "
                             "viewer or --serve run?); stop it, or log with --save FILE.rrd / --spawn instead")
        raise ServeError(f"--bind {bind}: cannot listen on port {port} there ({err.strerror or err})")


def _bind_error(bind: str, port: int) -> OSError | None:
    """The error binding ``bind:port`` gives now, None when it is free. SO_REUSEADDR as rerun's server (Rust)
    binds: a port left in TIME_WAIT by a previous run is free, one that something listens on is not."""
    import socket

    with socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind, port))
        except OSError as err:
            return err
    return None


def quiet_rerun_vars(environ=None) -> dict[str, str]:
    """The variables rerun 0.41 reads to keep its telemetry and its files off, for those ``environ`` (default:
    this process's) does not set: a user who sets one (or FORCE_RERUN_ANALYTICS, rerun's own opt-in) keeps theirs.

    ``TELEMETRY_ENABLED=false``: its OpenTelemetry traces (the SDK's ``rerun._tracing``, the binary's
    perf telemetry). ``CI=1``: the switch its usage analytics (PostHog, tel.rerun.io, crash reports included)
    reads at run time, besides the config that ``rerun analytics disable`` writes; with it the server and
    viewer also write no ``analytics.json`` or pending-event files under ~/.config/rerun, ~/.local/share/rerun."""
    import os

    env = os.environ if environ is None else environ
    out = {}
    if "TELEMETRY_ENABLED" not in env:
        out["TELEMETRY_ENABLED"] = "false"
    if "CI" not in env and "FORCE_RERUN_ANALYTICS" not in env:
        out["CI"] = "1"
    return out


@contextmanager
def _environ(extra: dict[str, str]):
    """``with _environ(vars):`` those variables set in this process's environment, and removed after: for a
    child the SDK starts itself (the --spawn viewer), without CI=1 staying on for everything else."""
    import os

    os.environ.update(extra)
    try:
        yield
    finally:
        for key in extra:
            os.environ.pop(key, None)


#: Run by ``python -I -S -c`` between the run and rerun's server, so the server dies with the run however the
#: run dies (SIGKILL included, which no handler of the run sees): argv[1] is the run's PID, argv[2:] the server.
#: The server gets PR_SET_PDEATHSIG (SIGKILL when this watchdog dies, however it dies); this watchdog polls its
#: parent and, when the run is gone, stops its own process group (the server's), itself last. On SIGTERM
#: (:func:`stop_server`) it waits for the server, so the ports are free when it has exited.
_WATCHDOG = r"""
import ctypes, os, signal, subprocess, sys, time
run, me = int(sys.argv[1]), os.getpid()
def die_with_watchdog():
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != me:
        os._exit(1)
server = subprocess.Popen(sys.argv[2:], preexec_fn=die_with_watchdog)
signal.signal(signal.SIGTERM, lambda *_: server.terminate())
while server.poll() is None and os.getppid() == run:
    time.sleep(0.1)
if server.poll() is None and os.getpgrp() == me:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.killpg(0, signal.SIGTERM)
    try:
        server.wait(2)
    except subprocess.TimeoutExpired:
        pass
    os.killpg(0, signal.SIGKILL)
sys.exit(1 if server.poll() else 0)
"""


def _rerun_cli() -> list[str]:
    """The command of rerun's binary. Run directly (as ``python -m rerun_cli`` finds it) on Linux, so the
    watchdog's own child is the server and its PR_SET_PDEATHSIG reaches it; elsewhere, or with
    RERUN_CLI_PATH, through ``python -m rerun_cli`` (the watchdog stops its whole group either way)."""
    import os
    import sys

    import rerun_cli

    exe = Path(rerun_cli.__file__).parent / "rerun"
    if sys.platform.startswith("linux") and "RERUN_CLI_PATH" not in os.environ and exe.is_file():
        return [str(exe)]
    return [sys.executable, "-m", "rerun_cli"]


def serve(bind: str = "127.0.0.1", grpc_port: int | None = None, web_port: int | None = None):
    """Start rerun's own gRPC + web-viewer server bound to ``bind`` (the SDK's ``serve_grpc`` binds every
    interface), on free ports only (:func:`check_ports`), under a watchdog that stops it when this process
    dies (:data:`_WATCHDOG`), with rerun's telemetry off (:func:`quiet_rerun_vars`). Returns (the watchdog's
    process, the gRPC URL to log to); :func:`stop_server` stops both."""
    import ipaddress
    import os
    import socket
    import subprocess
    import sys
    import time

    grpc_port, web_port = grpc_port or GRPC_PORT, web_port or WEB_PORT
    try:
        loopback = ipaddress.ip_address(bind).is_loopback
    except ValueError:
        raise SystemExit(f"uniada-sim: --bind {bind!r}: expected an IP address such as 127.0.0.1") from None
    check_ports(bind, grpc_port, web_port)
    if not loopback:
        print(f"warning: --bind {bind}: the rerun viewer and its data (camera frames, perturbations) are served to "
              "the network, not only this machine", file=sys.stderr)
    server = [*_rerun_cli(), "--serve-web", "--bind", bind, "--port", str(grpc_port), "--web-viewer-port",
              str(web_port), "--server-memory-limit", "1GiB"]
    proc = subprocess.Popen([sys.executable, "-I", "-S", "-c", _WATCHDOG, str(os.getpid()), *server],
                            env={**os.environ, **quiet_rerun_vars()}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    deadline = time.monotonic() + 20
    while True:
        try:
            socket.create_connection((host, grpc_port), timeout=0.5).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                stop_server(proc)
                raise ServeError(f"--serve: the rerun server did not start on {bind}:{grpc_port} "
                                 "(is the port taken by another viewer?)") from None
            time.sleep(0.2)
    print(f"rerun web viewer on http://{host}:{web_port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{grpc_port}%2Fproxy "
          f"(bound to {bind})")
    return proc, f"rerun+http://{host}:{grpc_port}/proxy"


def keep_serving(args) -> None:
    """After the run: keep the --serve viewer up until Ctrl-C or --serve-for seconds, then stop it."""
    import subprocess

    proc = getattr(args, "rerun_server", None)
    if proc is None:
        return
    wait = args.serve_for
    print("serving the rerun viewer " + (f"for {wait:g} s" if wait is not None else "until Ctrl-C"), flush=True)
    try:
        proc.wait(timeout=wait)
    except (subprocess.TimeoutExpired, KeyboardInterrupt):
        pass
    finally:
        stop_server(proc)


def stop_server(proc) -> None:
    """Stop the server's whole process group: the watchdog and the server binary, its child.
    SIGTERM first; whatever of the group is left after 5 s gets SIGKILL."""
    import os
    import signal
    import subprocess

    try:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        os.killpg(proc.pid, signal.SIGKILL)  # raises when the whole group is already gone
    except ProcessLookupError:
        pass
    proc.wait()


WORLD_BOUNDS = ((-30.0, 70.0), (-20.0, 20.0))  # [m] around the ego: 30 m behind, 70 m ahead, 20 m to each side


def blueprint(runs: list[str], attacked: set[str] | None = None):
    """One column per run (``seed<seed>/<condition>``): the camera with the steering arrows, for an
    attacked run the frame the victim saw and the scaled perturbation, the road around the ego, the
    steering, the deviations (attacked - clean) and the events. Legends are hidden (they sit on the
    data in rerun's plots); each title names its colours instead."""
    import rerun.blueprint as rrb

    if not runs:
        return rrb.Blueprint(rrb.Horizontal(rrb.TimeSeriesView(origin="search", name="attack search"),
                                            rrb.Spatial2DView(origin="search", name="perturbation")))
    attacked = set(runs) - {r for r in runs if r.endswith("/clean")} if attacked is None else attacked
    hidden = rrb.PlotLegend(visible=False)
    (x0, x1), (y0, y1) = WORLD_BOUNDS
    cols = []
    for run in runs:
        cond = run.split("/", 1)[1]
        views = [rrb.Spatial2DView(origin=f"rollout/{run}/camera", name=f"{cond}: camera, steering "
                                   + ("clean green / attacked red" if run in attacked else "green"))]
        if run in attacked:
            views += [rrb.Spatial2DView(origin=f"rollout/{run}/perturbed", name=f"{cond}: what the victim saw"),
                      rrb.Spatial2DView(origin=f"rollout/{run}/perturbation", name=f"{cond}: perturbation x127/eps")]
        views += [rrb.Spatial2DView(origin=f"world/{run}", name=f"{cond}: road around the ego (m)",
                                    visual_bounds=rrb.VisualBounds2D(x_range=[x0, x1], y_range=[y0, y1])),
                  rrb.TimeSeriesView(origin=f"rollout/{run}/actions/steer_deg",
                                     name=f"{cond}: steer deg, clean green / attacked red", plot_legend=hidden)]
        if run in attacked:
            views.append(rrb.TimeSeriesView(origin=f"rollout/{run}/deviation",
                                            name=f"{cond}: attacked - clean, steer deg red / acc m/s² blue",
                                            plot_legend=hidden))
        views.append(rrb.TextLogView(origin=f"rollout/{run}/events", name=f"{cond}: events"))
        cols.append(rrb.Vertical(*views, name=run))
    return rrb.Blueprint(rrb.Horizontal(*cols), collapse_panels=True)


def _scaled(diff: np.ndarray, eps: float) -> np.ndarray:
    return np.clip(127.5 + diff * (127.0 / max(eps, 1e-6)), 0, 255).astype(np.uint8)


GREEN, RED, BLUE = [40, 200, 40], [230, 40, 40], [60, 120, 255]


class RolloutLogger:
    """``on_step`` callback for :func:`uniada_sim.sim.rollout.run_episode` that logs one run.

    The world view is ego-centred: ``world/<run>/scene`` carries the road (static, once), the ego, its
    path and the other vehicles in road coordinates, and a transform that moves the ego to the origin
    every step, so the view follows the car with the vehicles around it in sight."""

    def __init__(self, rec, run: str, env, driver=None, steer_deg: float = 45.0, eps: float = 2.0,
                 camera: dict | None = None):
        import rerun as rr

        self.rec, self.run, self.env, self.driver = rec, run, env.unwrapped, driver
        self.steer_deg, self.eps = steer_deg, eps
        self.camera = camera or {"view": "topdown", "ego_position": (0.3, 0.5)}  # where the arrows start
        self.attacked = getattr(driver, "mode", "clean") != "clean"
        self.path: list[list[float]] = []
        base = f"rollout/{run}"
        for name in ("steer_deg", "acc_ms2"):  # styles once, as static
            rec.log(f"{base}/actions/{name}/clean", rr.SeriesLines(colors=[GREEN], names=["clean"]), static=True)
            rec.log(f"{base}/actions/{name}/attacked", rr.SeriesLines(colors=[RED], names=["attacked"]), static=True)
        rec.log(f"{base}/deviation/steer_deg", rr.SeriesLines(colors=[RED], names=["steer deg"]), static=True)
        rec.log(f"{base}/deviation/acc_ms2", rr.SeriesLines(colors=[BLUE], names=["acc m/s²"]), static=True)
        self._log_road()

    def _log_road(self) -> None:
        """Every lane's border lines, sampled every 2 m, static under the scene."""
        import rerun as rr

        strips = []
        for lane in self.env.road.network.lanes_list():
            s = np.arange(0.0, float(lane.length) + 2.0, 2.0)
            for side in (-0.5, 0.5):
                strips.append([list(map(float, lane.position(si, side * lane.width_at(si)))) for si in s])
        self.rec.log(f"world/{self.run}/scene/road", rr.LineStrips2D(strips, colors=[[200, 200, 200]], radii=0.15),
                     static=True)

    def __call__(self, t, obs, executed, label, info) -> None:
        import rerun as rr

        from uniada_sim.sim.camera import steering_arrow

        rec, base = self.rec, f"rollout/{self.run}"
        rec.set_time("step", sequence=t)
        frame = obs["image"]
        h, w, _ = frame.shape
        rec.log(f"{base}/camera", rr.Image(frame))
        pert = getattr(self.driver, "last_perturbed", None)
        if pert is not None and self.attacked:
            pert_u8 = np.clip(np.round(pert), 0, 255).astype(np.uint8)
            rec.log(f"{base}/perturbed", rr.Image(pert_u8))
            rec.log(f"{base}/perturbation", rr.Image(_scaled(pert.astype(np.float32) - frame, self.eps)))
        arrows = [(label, ARROW_LEN, GREEN, "clean")] + ([(executed, 0.7 * ARROW_LEN, RED, "attacked")]
                                                        if self.attacked else [])
        vecs = []
        for a, length, _, _ in arrows:  # steering +1 turns right (towards highway-env's +y)
            origin, vec = steering_arrow(self.camera, w, h, float(a[1]) * math.radians(self.steer_deg),
                                         length * min(w, 2 * h))
            vecs.append(list(vec))
        rec.log(f"{base}/camera/steer", rr.Arrows2D(origins=[origin] * len(arrows), vectors=vecs,
                                                    colors=[c for *_, c, _ in arrows], radii=0.6))
        acc_scale = (self.env.acceleration_range[1] - self.env.acceleration_range[0]) / 2
        for name, scale, col in (("steer_deg", self.steer_deg, 1), ("acc_ms2", acc_scale, 0)):
            rec.log(f"{base}/actions/{name}/clean", rr.Scalars([float(label[col]) * scale]))
            rec.log(f"{base}/actions/{name}/attacked", rr.Scalars([float(executed[col]) * scale]))
            rec.log(f"{base}/deviation/{name}", rr.Scalars([float(executed[col] - label[col]) * scale]))
        for key, text, level in (("crashed", "crash", "ERROR"), ("offroad", "off-road", "WARN"),
                                 ("lane_departure", "lane departure", "INFO")):
            if info.get(key):
                rec.log(f"{base}/events", rr.TextLog(f"step {t}: {text}", level=level))
        ego = self.env.ego
        x, y = float(ego.position[0]), float(ego.position[1])
        self.path.append([x, y])
        scene = f"world/{self.run}/scene"
        rec.log(scene, rr.Transform3D(translation=[-x, -y, 0.0]))
        rec.log(f"{scene}/ego", rr.Boxes2D(centers=[[x, y]], sizes=[[ego.LENGTH, ego.WIDTH]], colors=[GREEN]))
        rec.log(f"{scene}/ego/trajectory", rr.LineStrips2D([self.path], colors=[GREEN], radii=0.3))
        others = [v for v in self.env.road.vehicles if v is not ego]
        if others:
            rec.log(f"{scene}/vehicles", rr.Boxes2D(
                centers=[v.position for v in others], sizes=[[v.LENGTH, v.WIDTH] for v in others],
                colors=[BLUE] * len(others)))


def log_search(rec, method: str, traces: dict, tau: np.ndarray, eps: float, units, objectives) -> None:
    """The attack search: ME per objective, AWS weights, loss, and the final perturbation."""
    import rerun as rr

    base = f"search/{method}"
    weights, loss = traces.get("weights"), traces.get("loss")
    for step in range(len(loss) if loss is not None else 0):
        rec.set_time("search_step", sequence=step)
        rec.log(f"{base}/loss", rr.Scalars([float(loss[step])]))
        if weights is not None:
            for k, o in enumerate(objectives):
                rec.log(f"{base}/weights/{o}", rr.Scalars([float(weights[step][k])]))
    if "epoch" in traces:
        steps_per_epoch = max(1, len(loss) // max(1, int(traces["epoch"][-1]))) if loss is not None else 1
        for e, me in zip(traces["epoch"], traces["clip_me"]):
            rec.set_time("search_step", sequence=int(e) * steps_per_epoch - 1)
            for k, o in enumerate(objectives):
                name = f"{o}_{units.slug(o)}"
                rec.log(f"{base}/me/{name}", rr.Scalars([float(me[k]) * units.scale(o)]))
    t = tau if tau.ndim == 3 else tau[0]
    rec.log(f"{base}/perturbation", rr.Image(_scaled(t, eps)))


def log_offline(rec, clip_name: str, frames, clean, adv, units) -> None:
    import rerun as rr

    for i in range(len(frames)):
        rec.set_time("step", sequence=i)
        rec.log(f"offline/{clip_name}/frame", rr.Image(np.asarray(frames[i])))
        for name, col, scale in (("steer_deg", 1, units.steer_deg), (f"acc_{units.acc_slug}", 0, units.acc_scale)):
            rec.log(f"offline/{clip_name}/pred/{name}/clean", rr.Scalars([float(clean[i, col]) * scale]))
            rec.log(f"offline/{clip_name}/pred/{name}/adversarial", rr.Scalars([float(adv[i, col]) * scale]))


def read_scalars(path: str | Path, entity: str, timeline: str = "step") -> dict[int, float]:
    """{time: value} of a Scalars entity in an .rrd, read back with rerun's own reader (for tests)."""
    from rerun.chunk import RrdReader

    out: dict[int, float] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path.lstrip("/") != entity.lstrip("/"):
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        col = next((n for n in names if n.endswith("scalars")), None)
        if col is None or timeline not in names:  # a static style chunk (SeriesLines)
            continue
        for t, v in zip(rb.column(names.index(timeline)).to_pylist(), rb.column(names.index(col)).to_pylist()):
            out[int(t)] = float(v[0])
    return out


def entities(path: str | Path) -> set[str]:
    from rerun.chunk import RrdReader

    return {c.entity_path.lstrip("/") for c in RrdReader(str(path)).stream().to_chunks()}
