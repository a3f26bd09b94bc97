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

A stream opens from :class:`RerunOptions` (plain values; ``cli_options.rerun_options`` builds them from the
flags) and closes with :func:`close_stream`; the ``--serve`` server process lives in
:mod:`uniada_sim.rerun_server`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
import os

import numpy as np
from uniada_sim.attacks import get_attack
from uniada_sim.evaluation.replay import drive_condition
from uniada_sim.rerun_server import _environ, keep_serving, quiet_rerun_vars, serve
from uniada_sim.sim.actions import steering_scale_deg
from uniada_sim.sim.camera import steering_arrow
from uniada_sim.sim.env import CameraDrivingEnv

ARROW_LEN = 0.35  # of the frame width, for full-range steering


@dataclass(frozen=True)
class RerunOptions:
    """Where a command's rerun log goes (the flags of ``cli_options.add_rerun_args``, built from them by
    ``cli_options.rerun_options``): the default .rrd (``rerun``), a named .rrd (``save``), the native viewer
    (``spawn``), the web viewer served on ``bind`` (``serve``) and kept up ``serve_for`` seconds after the run
    (None: until Ctrl-C); ``episodes`` seeds logged by the rollout commands."""

    rerun: bool = False
    save: Path | None = None
    spawn: bool = False
    serve: bool = False
    bind: str = "127.0.0.1"
    serve_for: float | None = None
    episodes: int = 1

    @property
    def wanted(self) -> bool:
        """Anything to log to: without --rerun / --save / --spawn / --serve nothing is logged."""
        return bool(self.rerun or self.save or self.spawn or self.serve)


@dataclass(frozen=True)
class Stream:
    """An open rerun log: the RecordingStream ``rec`` logged to, the .rrd it writes (None: none), the
    ``--serve`` server process (None: none) and how long to keep it up after the run."""

    rec: object  # rerun.RecordingStream (rerun is imported only once a stream opens)
    rrd_path: Path | None = None
    server: object = None  # subprocess.Popen of rerun_server.serve
    serve_for: float | None = None


def open_stream(options: RerunOptions, app: str, runs: list[str] | None = None) -> Stream | None:
    """A :class:`Stream` for ``options``, or None without --rerun/--save/--spawn/--serve."""
    if not options.wanted:
        return None

    os.environ.setdefault("TELEMETRY_ENABLED", "false")  # the SDK's OpenTelemetry traces (quiet_rerun_vars)
    import rerun as rr

    rec = rr.RecordingStream(f"uniada-sim-{app}")  # an entry name: rerun 0.41 refuses "/"
    bp = blueprint(runs or [])
    if options.spawn:
        with _environ(quiet_rerun_vars()):  # the native viewer the SDK starts inherits them
            rec.spawn(default_blueprint=bp)
    server = path = None
    if options.serve:
        server, url = serve(options.bind)
        rec.connect_grpc(url, default_blueprint=bp)
    if options.save or not (options.spawn or options.serve):
        path = options.save or Path("recordings") / f"{app}.rrd"
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(path), default_blueprint=bp)
    return Stream(rec, path, server, options.serve_for)


def close_stream(stream: Stream | None) -> None:
    """Flush the stream, finalise the .rrd, and keep a --serve viewer up as asked."""
    if stream is None:
        return
    stream.rec.flush()
    if stream.rrd_path:
        stream.rec.disconnect()  # finalises the .rrd (footer)
        print(f"wrote rerun log {stream.rrd_path} (open it with: rerun {stream.rrd_path})")
    if stream.server is not None:
        keep_serving(stream.server, stream.serve_for)


def rollout_logger(rec, run, env, driver, eps: float = 2.0):
    base = env.unwrapped
    return RolloutLogger(rec, run, base, driver, steering_scale_deg(base.steering_range), eps,
                         dict(base.scenario["camera"]))


def log_rollouts(options: RerunOptions, app, victim, scenario, seed, conds, directions=None,
                 allow_transfer: bool = False) -> None:
    """Replay the first ``options.episodes`` seeds in this process under each of ``conds`` (Conditions), with
    the run's ``directions`` (and its ``allow_transfer``), logging each condition side by side."""

    runs = [f"seed{seed + i}/{c.name}" for i in range(options.episodes) for c in conds]
    stream = open_stream(options, app, runs)
    rec = stream.rec if stream is not None else None
    env = CameraDrivingEnv(scenario)
    for i in range(options.episodes):
        for c in conds:
            path = f"seed{seed + i}/{c.name}"
            drive_condition(env, victim, c, seed + i, directions=directions, allow_transfer=allow_transfer,
                            watch=lambda driver, path=path, eps=c.eps: rollout_logger(rec, path, env, driver, eps))
    close_stream(stream)


def log_attack_search(rec, model, clip, result, eps, units) -> None:
    """The search traces and the clip's clean / adversarial predictions, to a rerun stream."""
    import torch

    log_search(rec, result.method, result.traces, result.tau, eps, units, result.params["objectives"])
    device = next(model.parameters()).device
    att = get_attack(result.method, model, eps=eps, device=str(device),
                     params={"use_mask": True} if result.params.get("use_mask") else None)
    f, s_ = att.prepare(clip.frames, clip.measurements(model))
    att.set_mask(clip.mask, f)
    log_offline(rec, clip.name, clip.frames, att.predict(f, s_).numpy(),
                att.predict(f, s_, torch.as_tensor(result.tau)).numpy(), units)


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
