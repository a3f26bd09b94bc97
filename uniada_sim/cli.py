"""The ``uniada-sim`` command line."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def add_rerun_args(p) -> None:
    from .viz import add_rerun_args as _add

    _add(p)


def open_stream(args, app, runs=None):
    from .viz import open_stream as _open

    return _open(args, app, runs)


def _close_stream(rec, args) -> None:
    if rec is not None:
        rec.flush()
        if getattr(args, "rrd_path", None):
            rec.disconnect()  # finalises the .rrd (footer)
        if getattr(args, "rrd_path", None):
            print(f"wrote rerun log {args.rrd_path} (open it with: rerun {args.rrd_path})")


def _logger(rec, run, env, driver, eps: float = 2.0):
    from .actions import steering_scale_deg
    from .viz import RolloutLogger

    base = env.unwrapped
    return RolloutLogger(rec, run, base, driver, steering_scale_deg(base.steering_range), eps,
                         tuple(base.scenario["camera"]["ego_position"]))


def make_env(scenario: str):
    """The camera env for a scenario name (``envs/<name>.toml``) or a path to a ``.toml`` file."""
    from .config import ScenarioError
    from .env import CameraDrivingEnv

    try:
        return CameraDrivingEnv(scenario)
    except ScenarioError as err:
        raise SystemExit(f"uniada-sim: {err}") from None


def _add_record(sub) -> None:
    p = sub.add_parser("record", help="drive episodes and write a lossless HDF5 recording")
    p.add_argument("--scenario", default="highway", help="scenario name (envs/<name>.toml) or path to a .toml file (default: highway)")
    p.add_argument("--driver", default="expert", choices=["expert"], help="who drives (default: expert)")
    p.add_argument("--episodes", type=int, default=1, help="number of episodes (default: 1)")
    p.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i (default: 0)")
    p.add_argument("--noise-std", type=float, default=0.0,
                   help="std of Gaussian noise on the executed normalised action; frames stay labelled "
                        "with the clean expert action (default: 0)")
    p.add_argument("--out", type=Path, default=None,
                   help="output .h5 (default: recordings/<scenario>-<driver>.h5)")
    p.add_argument("--resume", action="store_true", help="append the missing episodes to an interrupted --out")
    add_rerun_args(p)
    p.set_defaults(func=cmd_record)


def cmd_record(args) -> int:
    from tqdm import tqdm

    from .expert import ExpertConfig
    from .recording import RecordingWriter
    from .rollout import ExpertPolicy, run_episode

    if args.episodes < 1:
        raise SystemExit("record: --episodes must be at least 1")
    if args.noise_std < 0:
        raise SystemExit("record: --noise-std must be >= 0")
    out = args.out or Path("recordings") / f"{Path(args.scenario).stem}-{args.driver}.h5"
    env = make_env(args.scenario)
    driver = ExpertPolicy(ExpertConfig(noise_std=args.noise_std))
    writer = RecordingWriter(out, env.scenario, args.seed, driver.name, env.frame_shape, resume=args.resume)
    start = writer.episodes_written
    summaries = []
    rec = open_stream(args, "record", [f"seed{args.seed + i}/{driver.name}" for i in
                                       range(start, min(args.episodes, start + args.rerun_episodes))])
    try:
        for i in tqdm(range(start, args.episodes), desc=f"record {args.scenario}", unit="episode",
                      initial=start, total=args.episodes):
            hook = None
            if rec is not None and i - start < args.rerun_episodes:
                hook = _logger(rec, f"seed{args.seed + i}/{driver.name}", env, driver)
            ep = run_episode(env, driver, seed=args.seed + i, on_step=hook)
            writer.write(ep)
            summaries.append(ep.summary())
    except KeyboardInterrupt:
        n = writer.episodes_written
        writer.close(complete=False)
        print(f"interrupted: {out} keeps its {n} completed episodes; rerun with --resume to finish", file=sys.stderr)
        return 130
    writer.close(complete=True)
    for s in summaries:
        print(json.dumps(s))
    print(f"wrote {out} ({args.episodes} episodes)")
    _close_stream(rec, args)
    return 0


def _add_train(sub) -> None:
    from dataclasses import fields

    from .train import TrainConfig

    p = sub.add_parser("train", help="behaviour cloning + DART + DAgger; writes an agent folder")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    for f in fields(TrainConfig):
        default = f.default if not callable(f.default_factory) else f.default_factory()
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, bool):
            p.add_argument(flag, type=lambda v: v.lower() in ("1", "true", "yes"), default=default)
        elif isinstance(default, (list, tuple)):
            kind = float if f.name == "noise_std" else str
            p.add_argument(flag, type=kind, nargs="+", default=default)
        else:
            p.add_argument(flag, type=type(default), default=default, help=f"(default: {default})")
    p.set_defaults(func=cmd_train)


def cmd_train(args) -> int:
    from dataclasses import fields

    from .train import TrainConfig, train

    cfg = TrainConfig(**{f.name: getattr(args, f.name) for f in fields(TrainConfig)})
    if cfg.out == TrainConfig.out and (cfg.scenario, cfg.arch) != ("highway", "pilotnet"):
        cfg.out = f"agents/{cfg.scenario}-{cfg.arch}"
    result = train(cfg, resume=args.resume)
    print(f"trained {cfg.arch} on {result['frames']} frames -> {cfg.out}")
    return 0


def _add_drive(sub) -> None:
    p = sub.add_parser("drive", help="drive an agent closed-loop and report crash / off-road rates")
    p.add_argument("--agent", required=True, help="agent name (agents/<name>) or folder")
    p.add_argument("--scenario", default=None, help="scenario (default: the agent's own)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=None, help="first episode seed (default: 100000, unseen in training)")
    p.add_argument("--noise", type=float, default=8.0, help="uniform noise amplitude for the 'noise' condition [pixel levels]")
    p.add_argument("--conditions", default="expert,clean,noise",
                   help="comma list of expert (same seeds), clean, noise (default: all three)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--record", type=Path, default=None, help="write the agent's clean episodes to this .h5")
    p.add_argument("--json", type=Path, default=None, help="also write the summary as JSON")
    p.add_argument("--card", action="store_true",
                   help="write eval.json and the model card README.md into the agent folder")
    add_rerun_args(p)
    p.set_defaults(func=cmd_drive)


def cmd_drive(args) -> int:
    from .agents import AgentError, load_agent
    from .evaluate import EVAL_SEED, evaluate, format_table, summarise

    try:
        agent = load_agent(args.agent)
    except AgentError as err:
        raise SystemExit(f"uniada-sim drive: {err}") from None
    scenario = args.scenario or agent.config["scenario"]
    conditions = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    bad = set(conditions) - {"expert", "clean", "noise"}
    if bad or not conditions:
        raise SystemExit(f"uniada-sim drive: --conditions {args.conditions!r}: expected a comma list of "
                         "expert, clean, noise")
    if args.record is not None and "clean" not in conditions:
        raise SystemExit("uniada-sim drive: --record needs the 'clean' condition")
    seed = EVAL_SEED if args.seed is None else args.seed
    results, kept = evaluate(str(agent.folder), scenario, args.episodes, seed, args.noise, conditions,
                             args.workers, keep="clean" if args.record else None)
    summary = summarise(results)
    print(f"agent {agent.name} on {scenario}, {args.episodes} episodes from seed {seed}, noise ±{args.noise:g} levels")
    print(format_table(summary))
    if args.card:
        args.json = agent.folder / "eval.json"
    if args.json:
        from .atomic import write_text

        write_text(args.json, json.dumps({"agent": agent.name, "scenario": scenario, "seed": seed,
                                   "episodes": args.episodes, "noise_eps": args.noise,
                                   "summary": summary}, indent=2) + "\n")
    if args.card:
        from .card import write_card

        print(f"wrote {write_card(agent.folder, json.loads(args.json.read_text()))}")
    if args.record:
        from .env import CameraDrivingEnv
        from .recording import RecordingWriter

        env = CameraDrivingEnv(scenario)
        kept.sort(key=lambda e: e.seed)
        with RecordingWriter(args.record, env.scenario, seed, f"agent:{agent.name}", env.frame_shape,
                             extra_attrs={"agent_weights_sha256": agent.weights_sha256}) as w:
            for ep in kept:
                w.write(ep)
        print(f"wrote {args.record} ({len(kept)} episodes of the agent driving)")
    if args.rerun or args.save or args.spawn or args.serve:
        _log_rollouts(args, "drive", agent, scenario, seed,
                      [("clean", "clean", None, 0.0)] + ([("noise", "noise-uniform", None, args.noise)]
                                                         if "noise" in conditions else []))
    return 0


def _log_rollouts(args, app, agent, scenario, seed, conds) -> None:
    """Replay the first --rerun-episodes seeds in this process, logging each condition side by side."""
    from .env import CameraDrivingEnv
    from .online import AttackedPolicy
    from .rollout import run_episode

    runs = [f"seed{seed + i}/{name}" for i in range(args.rerun_episodes) for name, *_ in conds]
    rec = open_stream(args, app, runs)
    env = CameraDrivingEnv(scenario)
    for i in range(args.rerun_episodes):
        for name, mode, pert, eps in conds:
            driver = AttackedPolicy(agent, mode, pert, eps or 2.0, allow_transfer=getattr(args, "allow_transfer", False))
            run_episode(env, driver, seed=seed + i, on_step=_logger(rec, f"seed{seed + i}/{name}", env, driver,
                                                                      eps or 2.0))
    _close_stream(rec, args)


def _attack_common(p, offline: bool = False) -> None:
    p.add_argument("--agent", required=not offline, help="victim agent name (agents/<name>) or folder")
    p.add_argument("--recording", type=Path, required=not offline, help="recording (.h5) whose frames are attacked")
    if offline:
        p.add_argument("--dataset", action="append", default=[],
                       help="PREFIX:PATH clip (carla100:, coil-h5:, udacity:, dave:, kitti:, video:, frames:, "
                            "recording:); repeatable")
        p.add_argument("--model", default=None,
                       help="cilrs:CHECKPOINT | cilr:CHECKPOINT | cilrs:random (untrained) | mt:CHECKPOINT[?crop=65,25] | "
                            "mt:random (untrained MotionTransformer) | torchscript:PATH?opts")
    p.add_argument("--eps", type=float, default=2.0, help="L-inf bound [pixel levels out of 255] (default: 2)")
    p.add_argument("--clips", type=int, default=1, help="number of clips: clip k = episode k (default: 1)")
    p.add_argument("--clip-len", type=int, default=60, help="frames per clip from the episode start (default: 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--steer-direction", type=int, default=1, choices=[1, -1], help="+1 steer right, -1 left")
    p.add_argument("--acc-direction", type=int, default=1, choices=[1, -1], help="+1 accelerate, -1 brake")


def _load_victim(args, clips: bool = True):
    from .agents import AgentError, load_agent
    from .metrics import Units
    from .offline import recording_clips

    try:
        agent = load_agent(args.agent, device=args.device)
    except AgentError as err:
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None
    if not clips:
        from .config import load_scenario

        sc = load_scenario(agent.config["scenario"])
        return agent, [], Units.from_ranges(sc["action"]["acceleration_range"], sc["action"]["steering_range"])
    try:
        clips = recording_clips(args.recording, args.clips, args.clip_len)
    except Exception as err:  # RecordingError / ValueError with the file named
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None
    if clips[0].frames.shape[1:] != agent.frame_shape:
        raise SystemExit(f"uniada-sim {args.command}: {args.recording} has frames {clips[0].frames.shape[1:]}, "
                         f"agent {agent.name!r} expects {agent.frame_shape}")
    from .config import load_scenario

    sc = load_scenario(agent.config["scenario"])
    units = Units.from_ranges(sc["action"]["acceleration_range"], sc["action"]["steering_range"])
    return agent, clips, units


def _add_attack(sub) -> None:
    p = sub.add_parser("attack", help="generate a perturbation offline from a recording; print ME / SR")
    _attack_common(p)
    p.add_argument("--method", default="uniada", help="attack method (see uniada_sim.attacks.ATTACKS)")
    p.add_argument("--epochs", type=int, default=None, help="override the method's epochs (UniAda family, DeepBillboard)")
    p.add_argument("--grad-space", default=None, choices=["pixel", "unit"],
                   help="UniAda family: gradients w.r.t. [0,255] (paper, default) or [0,1] images (authors' code)")
    p.add_argument("--lr", type=float, default=None, help="UniAda family: perturbation learning rate (paper: 0.2)")
    p.add_argument("--lr-grad", type=float, default=None, help="UniAda: AWS learning rate (paper: 0.005)")
    p.add_argument("--out", type=Path, required=True, help="artifact .npz")
    p.add_argument("--plot", type=Path, default=None, help="PNG of the ME and AWS weight traces")
    add_rerun_args(p)
    p.set_defaults(func=cmd_attack)


def cmd_attack(args) -> int:
    from .artifact import file_sha256, save_perturbation
    from .attacks import ATTACKS, AttackError
    from .offline import plot_traces, run_attack

    if args.method not in ATTACKS:
        raise SystemExit(f"uniada-sim attack: --method {args.method!r}: expected one of {sorted(ATTACKS)}")
    agent, clips, units = _load_victim(args)
    clip = clips[0]
    kw = {}
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    if args.grad_space is not None:
        kw["grad_space"] = args.grad_space
    if args.lr is not None:
        kw["lr"] = args.lr
    if args.lr_grad is not None:
        kw["lr_grad"] = args.lr_grad
    directions = {"steer": args.steer_direction, "acc": args.acc_direction}
    try:
        result, metrics = run_attack(agent.model, clip, args.method, args.eps, args.seed, units, args.device,
                                     directions=directions, progress=True, **kw)
    except (AttackError, ValueError, TypeError) as err:
        raise SystemExit(f"uniada-sim attack: {err}") from None
    meta = {"method": args.method, "universal": result.universal, "eps": args.eps, "directions": directions,
            "hyperparameters": result.params, "agent": agent.name, "agent_weights_sha256": agent.weights_sha256,
            "recording": str(args.recording), "recording_sha256": file_sha256(args.recording),
            "clip": clip.name, "frames": int(len(clip.frames)), "seed": args.seed,
            "wall_time_s": result.wall_time_s, "metrics": metrics, "units": {"steer": "deg", "acc": "m/s^2"},
            "scenario": agent.config["scenario"]}
    save_perturbation(args.out, result.tau, meta, result.traces)
    print(f"{args.method} eps={args.eps:g} on {clip.name} ({len(clip.frames)} frames, {result.wall_time_s:.1f} s)")
    for obj, m in metrics.items():
        unit = "deg" if obj == "steer" else "m/s^2"
        extra = f" ({m['ME_kmh']:+.2f} km/h-style)" if obj == "acc" else ""
        sr = ", ".join(f">{k}: {100 * v:.0f}%" for k, v in m["SR"].items())
        print(f"  {obj:<5} ME {m['ME']:+.3f} {unit}{extra}   SR {sr}")
    print(f"wrote {args.out}")
    if args.plot and "clip_me" in result.traces:
        plot_traces(args.plot, result.traces, ATTACKS[args.method].objectives, units,
                    title=f"{args.method} on {agent.name}, eps={args.eps:g}")
        print(f"wrote {args.plot}")
    rec = open_stream(args, "attack")
    if rec is not None:
        import torch

        from .attacks import get_attack
        from .viz import log_offline, log_search

        log_search(rec, args.method, result.traces, result.tau, args.eps, units, ATTACKS[args.method].objectives)
        att = get_attack(args.method, agent.model, eps=args.eps)
        f, s_ = att._check_inputs(clip.frames, clip.speeds)
        log_offline(rec, clip.name, clip.frames, att.predict(f, s_).numpy(),
                    att.predict(f, s_, torch.as_tensor(result.tau)).numpy(), units)
        _close_stream(rec, args)
    return 0


def _add_offline(sub) -> None:
    p = sub.add_parser("offline", help="all methods x clips x runs: paper-style ME / SR tables and t-tests")
    _attack_common(p, offline=True)
    p.add_argument("--methods", default="all", help="comma list or 'all'")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--out-dir", type=Path, default=Path("runs/offline"))
    add_rerun_args(p)
    p.set_defaults(func=cmd_offline)


def cmd_offline(args) -> int:
    from .attacks import ATTACKS
    from .offline import evaluate_offline, summary_tables, write_outputs

    import time

    t_start = time.perf_counter()
    if args.model or args.dataset:
        from .datasets import DatasetError
        from .offline import bind_clips, dataset_clips, recording_clips
        from .victims import VictimError, load_victim

        if not args.model and not args.agent:
            raise SystemExit("uniada-sim offline: --dataset needs --model (or --agent)")
        try:
            if args.model:
                model, units, label = load_victim(args.model)
            else:
                agent_, _, units = _load_victim(argparse.Namespace(**{**vars(args), "recording": None}), clips=False)
                model, label = agent_.model, agent_.name
            clips = dataset_clips(args.dataset, args.clip_len) if args.dataset else \
                recording_clips(args.recording, args.clips, args.clip_len)
            clips = bind_clips(model, clips)
        except (DatasetError, VictimError, ValueError) as err:
            raise SystemExit(f"uniada-sim offline: {err}") from None
        agent = type("Victim", (), {"model": model, "name": label, "weights_sha256": args.model or label})()
        print(f"victim: {label}")
    else:
        agent, clips, units = _load_victim(args)
    methods = list(ATTACKS) if args.methods == "all" else [m.strip() for m in args.methods.split(",")]
    bad = [m for m in methods if m not in ATTACKS]
    if bad:
        raise SystemExit(f"uniada-sim offline: unknown methods {bad}; expected {sorted(ATTACKS)} or 'all'")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    rows = evaluate_offline(agent.model, clips, methods, args.eps, args.runs, args.seed, units, args.device,
                            results_path=args.out_dir / "rows.jsonl")
    tables = summary_tables(rows, units)
    from .offline import plot_sr_ladder, plot_traces, run_attack

    plot_sr_ladder(args.out_dir / "sr_ladder.png", rows, units)
    if "uniada" in methods:  # the AWS figure: one UniAda search on the first clip, logged to rerun if asked
        res, _ = run_attack(agent.model, clips[0], "uniada", args.eps, args.seed, units, args.device)
        plot_traces(args.out_dir / "aws_trace.png", res.traces, ATTACKS["uniada"].objectives, units,
                    title=f"UniAda on {agent.name}, {clips[0].name}, eps={args.eps:g}")
        rec = open_stream(args, "offline")
        if rec is not None:
            import torch

            from .attacks import get_attack
            from .viz import log_offline, log_search

            log_search(rec, "uniada", res.traces, res.tau, args.eps, units, ATTACKS["uniada"].objectives)
            att = get_attack("uniada", agent.model, eps=args.eps)
            f, s_ = att._check_inputs(clips[0].frames, clips[0].speeds)
            log_offline(rec, clips[0].name, clips[0].frames, att.predict(f, s_).numpy(),
                        att.predict(f, s_, torch.as_tensor(res.tau)).numpy(), units)
            _close_stream(rec, args)
    frames_total = sum(len(c.frames) for c in clips) * args.runs * len(methods)
    elapsed = time.perf_counter() - t_start
    source = ", ".join(c.source for c in clips)
    header = (f"Victim `{agent.name}` (weights {str(agent.weights_sha256)[:12]}), data `{source}`, "
              f"{len(clips)} clip(s) of up to {args.clip_len} frames, eps = {args.eps:g} levels, {args.runs} runs, "
              f"{elapsed:.1f} s wall ({frames_total / max(elapsed, 1e-9):.1f} attacked frames/s over all methods and runs), "
              f"seeds {args.seed}..{args.seed + args.runs - 1}. Steering in degrees (x{units.steer_deg:.2f} per "
              f"normalised unit), acceleration in m/s² (x{units.acc_ms2:g}); km/h-style = m/s² x 3.6."
              + (f" {units.note}" if units.note else ""))
    print(header)
    print(tables["me"])
    print(tables["sr"])
    print(tables["ttest"])
    for p in write_outputs(args.out_dir, rows, tables, header):
        print(f"wrote {p}")
    return 0


DEFAULT_AGENT = "highway-pilotnet"
ONLINE = {"clean": "clean", "fgsm-online": "fgsm-online", "pa-online": "pa-online", "noise": "noise-uniform",
          "noise-uniform": "noise-uniform", "noise-sign": "noise-sign"}


def ensure_perturbation(agent, method: str, eps: float, seed: int = 0, log=print) -> Path:
    """The shipped artifact perturbations/<agent>-<method>-eps<eps>.npz, generated on the spot if missing
    (from 60 frames of the agent's own clean driving, seed 50000)."""
    from .artifact import save_perturbation
    from .config import load_scenario
    from .env import CameraDrivingEnv
    from .metrics import Units
    from .offline import Clip, run_attack
    from .agents import AgentPolicy
    from .rollout import run_episode

    path = Path("perturbations") / f"{agent.name}-{method}-eps{eps:g}.npz"
    if path.is_file():
        return path
    log(f"{path} not found: generating it from the agent's own driving (seed 50000, 60 frames)")
    env = CameraDrivingEnv(agent.config["scenario"])
    ep = run_episode(env, AgentPolicy(agent), seed=50000, max_steps=60)
    sc = load_scenario(agent.config["scenario"])
    units = Units.from_ranges(sc["action"]["acceleration_range"], sc["action"]["steering_range"])
    clip = Clip("agent-seed50000[0:60]", ep.frames, ep.speeds, "generated")
    result, metrics = run_attack(agent.model, clip, method, eps, seed, units)
    save_perturbation(path, result.tau, {
        "method": method, "universal": result.universal, "eps": eps, "directions": {"steer": 1, "acc": 1},
        "hyperparameters": result.params, "agent": agent.name, "agent_weights_sha256": agent.weights_sha256,
        "recording": "generated: agent episode seed 50000, first 60 frames", "recording_sha256": None,
        "clip": clip.name, "frames": len(clip.frames), "seed": seed, "wall_time_s": result.wall_time_s,
        "metrics": metrics, "scenario": agent.config["scenario"]}, result.traces)
    return path


def _add_compare(sub) -> None:
    p = sub.add_parser("compare", help="main job: paired clean / attacked closed-loop episodes")
    p.add_argument("--agent", default=DEFAULT_AGENT, help=f"victim agent (default: {DEFAULT_AGENT})")
    p.add_argument("--scenario", default=None, help="scenario (default: the agent's own)")
    p.add_argument("--perturbation", type=Path, action="append", default=[],
                   help="universal artifact .npz (repeatable); each joins the conditions as <file stem>")
    p.add_argument("--methods", default="uniada,noise",
                   help="comma list: universal methods (uniada, uniequal, single-steer, deepbillboard, ...), "
                        "fgsm-online, pa-online, noise (= noise-uniform), noise-sign; clean is always run")
    p.add_argument("--eps", type=float, default=2.0, help="eps for online attackers, noise and generated artifacts [levels]")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=100_000)
    p.add_argument("--backend", default="process", choices=["process", "ray", "serial"])
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--allow-transfer", action="store_true", help="inject an artifact made for another victim")
    p.add_argument("--out-dir", type=Path, default=None, help="default: runs/compare/<agent>-eps<eps>")
    add_rerun_args(p)
    p.set_defaults(func=cmd_compare)


def cmd_compare(args) -> int:
    from .agents import AgentError, load_agent
    from .artifact import ArtifactError, load_perturbation
    from .attacks import ATTACKS
    from .compare import Condition, compare, markdown_table, summarise, write_report
    from .config import load_scenario
    from .metrics import Units
    from .online import check_artifact

    try:
        agent = load_agent(args.agent)
    except AgentError as err:
        raise SystemExit(f"uniada-sim compare: {err}") from None
    scenario = args.scenario or agent.config["scenario"]
    sc = load_scenario(scenario)
    units = Units.from_ranges(sc["action"]["acceleration_range"], sc["action"]["steering_range"])
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    conditions = [Condition("clean", "clean", None, args.eps)]
    for path in args.perturbation:
        try:
            given = load_perturbation(path)
            check_artifact(given, agent.frame_shape, None if args.allow_transfer else agent, str(path))
        except ArtifactError as err:
            raise SystemExit(f"uniada-sim compare: {err}") from None
        name = path.stem.removeprefix(f"{agent.name}-")
        conditions.append(Condition(name, "universal", str(path), float(given.metadata["eps"])))
    for m in methods:
        if m in ONLINE:
            if m != "clean":
                conditions.append(Condition(m, ONLINE[m], None, args.eps))
        elif m in ATTACKS and ATTACKS[m].universal:
            path = ensure_perturbation(agent, m, args.eps)
            conditions.append(Condition(f"{m}@{args.eps:g}", "universal", str(path), args.eps))
        else:
            raise SystemExit(f"uniada-sim compare: method {m!r}: expected a universal attack "
                             f"({sorted(k for k, v in ATTACKS.items() if v.universal)}) or one of {sorted(ONLINE)}")
    out_dir = args.out_dir or Path("runs/compare") / f"{agent.name}-{scenario}-eps{args.eps:g}"
    rows = compare(str(agent.folder), scenario, conditions, args.episodes, args.seed, units, out_dir,
                   args.backend, args.workers, allow_transfer=args.allow_transfer)
    summary = summarise(rows)
    header = (f"Victim `{agent.name}` on `{scenario}`, {args.episodes} paired episodes, seeds {args.seed}.."
              f"{args.seed + args.episodes - 1}; conditions: " + ", ".join(
                  f"{c.name}" + (f" (`{c.perturbation}`)" if c.perturbation else "") for c in conditions) +
              f". Steering in deg (x{units.steer_deg:.2f}), acceleration in m/s².")
    print(header)
    print(markdown_table(summary))
    for p in write_report(out_dir, rows, summary, header):
        print(f"wrote {p}")
    if args.rerun or args.save or args.spawn or args.serve:
        conds = [(c.name, c.mode, load_perturbation(c.perturbation) if c.perturbation else None, c.eps)
                 for c in conditions]
        _log_rollouts(args, "compare", agent, scenario, args.seed, conds)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uniada-sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_record(sub)
    _add_train(sub)
    _add_drive(sub)
    _add_attack(sub)
    _add_offline(sub)
    _add_compare(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
