"""The ``uniada-sim`` command line."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from .atomic import read_jsonl


def _checked(kind, ok, expected: str):
    """An argparse type: ``kind(text)`` that satisfies ``ok``, else one line naming the value."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            v = None
        if v is None or not ok(v):
            raise argparse.ArgumentTypeError(f"{text!r}: expected {expected}")
        return v
    parse.__name__ = expected
    return parse


#: a whole number >= 1 (episodes, runs, clips, frames, workers)
count = _checked(int, lambda v: v >= 1, "a whole number >= 1")
#: an episode / run seed (highway-env refuses negative seeds)
seed = _checked(int, lambda v: v >= 0, "a whole number >= 0")
#: an L-inf bound or noise amplitude in pixel levels out of 255 (refuses nan)
levels = _checked(float, lambda v: 0 < v <= 255, "pixel levels out of 255 in (0, 255]")
#: a finite number >= 0
non_negative = _checked(float, lambda v: 0 <= v < float("inf"), "a finite number >= 0")


def boolean(text: str) -> bool:
    """argparse type: true/false (also 1/0, yes/no)."""
    t = text.strip().lower()
    if t not in ("1", "true", "yes", "0", "false", "no"):
        raise argparse.ArgumentTypeError(f"{text!r}: expected true or false")
    return t in ("1", "true", "yes")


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
        from .viz import keep_serving

        keep_serving(args)


def _logger(rec, run, env, driver, eps: float = 2.0):
    from .actions import steering_scale_deg
    from .viz import RolloutLogger

    base = env.unwrapped
    return RolloutLogger(rec, run, base, driver, steering_scale_deg(base.steering_range), eps,
                         tuple(base.scenario["camera"]["ego_position"]))


def _scenario(scenario: str, command: str):
    """The validated scenario, or a one-line exit naming the file and field."""
    from .config import ScenarioError, load_scenario

    try:
        return load_scenario(scenario)
    except ScenarioError as err:
        raise SystemExit(f"uniada-sim {command}: {err}") from None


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
    p.add_argument("--episodes", type=count, default=1, help="number of episodes (default: 1)")
    p.add_argument("--seed", type=seed, default=0, help="episode i is reset with seed + i (default: 0)")
    p.add_argument("--noise-std", type=non_negative, default=0.0,
                   help="std of Gaussian noise on the executed normalised action; frames stay labelled "
                        "with the clean expert action (default: 0)")
    p.add_argument("--out", type=Path, default=None,
                   help="output .h5 (default: recordings/<scenario>-<driver>.h5)")
    p.add_argument("--resume", action="store_true",
                   help="append the missing episodes to an interrupted --out (after Ctrl-C or a hard kill)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out (default: refuse)")
    add_rerun_args(p)
    p.set_defaults(func=cmd_record)


def cmd_record(args) -> int:
    from tqdm import tqdm

    from .expert import ExpertConfig
    from .recording import RecordingWriter
    from .rollout import ExpertPolicy, run_episode

    out = args.out or Path("recordings") / f"{Path(args.scenario).stem}-{args.driver}.h5"
    env = make_env(args.scenario)
    driver = ExpertPolicy(ExpertConfig(noise_std=args.noise_std))
    from .recording import RecordingError

    try:
        writer = RecordingWriter(out, env.scenario, args.seed, driver.name, env.frame_shape, resume=args.resume,
                                 overwrite=args.overwrite)
    except RecordingError as err:
        raise SystemExit(f"uniada-sim record: {err}") from None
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


def _field_help(cls) -> dict[str, str]:
    """{field: its comment} from a dataclass's source (continuation comment lines joined)."""
    import inspect
    import re

    out, last = {}, None
    for line in inspect.getsource(cls).splitlines():
        m = re.match(r"\s+(\w+): [^#]*?(?:#\s*(.*))?$", line)
        if m and not line.strip().startswith("#"):
            last = m.group(1)
            out[last] = (m.group(2) or "").strip()
        elif last and re.match(r"\s+#\s*(.*)$", line):
            out[last] += " " + line.strip().lstrip("#").strip()
        elif line.strip().startswith("def "):
            break
    return out


def _add_train(sub) -> None:
    from dataclasses import fields

    from .train_config import TrainConfig

    p = sub.add_parser("train", help="behaviour cloning + DART + DAgger; writes an agent folder")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    p.add_argument("--overwrite", action="store_true", help="replace a trained agent already in --out")
    helps = _field_help(TrainConfig)
    for f in fields(TrainConfig):
        default = f.default if not callable(f.default_factory) else f.default_factory()
        flag = "--" + f.name.replace("_", "-")
        text = f"{helps.get(f.name, '')} (default: {default})".strip()
        if isinstance(default, bool):
            p.add_argument(flag, type=boolean, default=default, help=text)
        elif isinstance(default, (list, tuple)):
            kind = float if f.name == "noise_std" else str
            p.add_argument(flag, type=kind, nargs="+", default=default, help=text)
        else:
            p.add_argument(flag, type=type(default), default=default, help=text)
    p.set_defaults(func=cmd_train)


def cmd_train(args) -> int:
    from dataclasses import fields

    from .train import train
    from .train_config import TrainConfig

    cfg = TrainConfig(**{f.name: getattr(args, f.name) for f in fields(TrainConfig)})
    if cfg.out == TrainConfig.out and (cfg.scenario, cfg.arch) != ("highway", "pilotnet"):
        cfg.out = f"agents/{cfg.scenario}-{cfg.arch}"
    problems = cfg.problems()
    if problems:
        raise SystemExit(f"uniada-sim train: {problems[0]}" + (f" (and {len(problems) - 1} more)" if problems[1:] else ""))
    if (Path(cfg.out) / "model.safetensors").is_file() and not (args.resume or args.overwrite):
        raise SystemExit(f"uniada-sim train: {cfg.out} already holds a trained agent; --overwrite replaces it, "
                         "--out names another folder")
    result = train(cfg, resume=args.resume)
    print(f"trained {cfg.arch} on {result['frames']} frames -> {cfg.out}")
    return 0


def _add_drive(sub) -> None:
    p = sub.add_parser("drive", help="drive an agent closed-loop and report crash / off-road rates")
    p.add_argument("--agent", required=True, help="agent name (agents/<name>) or folder")
    p.add_argument("--scenario", default=None, help="scenario (default: the agent's own)")
    p.add_argument("--episodes", type=count, default=50, help="episodes per condition (default: 50)")
    p.add_argument("--seed", type=seed, default=None, help="first episode seed (default: 100000, unseen in training)")
    p.add_argument("--noise", type=levels, default=8.0,
                   help="uniform noise amplitude for the 'noise' condition [pixel levels] (default: 8)")
    p.add_argument("--conditions", default="expert,clean,noise",
                   help="comma list of expert (same seeds), clean, noise (default: all three)")
    p.add_argument("--workers", type=count, default=os.cpu_count() or 1, help="worker processes (default: the cores)")
    p.add_argument("--record", type=Path, default=None, help="write the agent's clean episodes to this .h5")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --record file (default: refuse)")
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
    _scenario(scenario, "drive")  # validated here, not inside a worker
    conditions = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    bad = set(conditions) - {"expert", "clean", "noise"}
    if bad or not conditions:
        raise SystemExit(f"uniada-sim drive: --conditions {args.conditions!r}: expected a comma list of "
                         "expert, clean, noise")
    if args.record is not None and "clean" not in conditions:
        raise SystemExit("uniada-sim drive: --record needs the 'clean' condition")
    if args.record is not None and args.record.exists() and not args.overwrite:
        raise SystemExit(f"uniada-sim drive: --record {args.record}: exists; --overwrite replaces it")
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

        args.json.parent.mkdir(parents=True, exist_ok=True)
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
                             overwrite=args.overwrite, extra_attrs={"agent_weights_sha256": agent.weights_sha256}) as w:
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
    p.add_argument("--eps", type=levels, default=2.0, help="L-inf bound [pixel levels out of 255] (default: 2)")
    p.add_argument("--clips", type=count, default=1, help="number of clips: clip k = episode k (default: 1)")
    p.add_argument("--clip-len", type=count, default=60, help="frames per clip from the episode start (default: 60)")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--steer-direction", type=int, default=1, choices=[1, -1], help="+1 steer right, -1 left")
    p.add_argument("--acc-direction", type=int, default=1, choices=[1, -1],
                   help="+1 accelerate, -1 brake (CoIL three-objective mode: throttle follows it, brake opposes it)")
    add_hyper_args(p)


def add_hyper_args(p) -> None:
    p.add_argument("--preset", default=None,
                   help="hyperparameter preset of each attack (default: authors, the UniAda authors' settings; "
                        "uniada/uniequal/single-*: paper-table; pa: reach-bound; deepbillboard: signed-best; "
                        "deepmaneuver: symmetric)")
    p.add_argument("--param", action="append", default=[], metavar="[METHOD.]KEY=VALUE",
                   help="override one hyperparameter (repeatable), checked against the attack's signature, "
                        "e.g. --param epochs=50 --param uniada.lr=2/255; see each attack's docstring")


def _hyper(args, methods: list[str]) -> tuple[dict, dict]:
    """(presets, params) per method from --preset / --param, or a one-line exit."""
    from .attacks import AttackError, check_preset, parse_param_args

    import torch

    from .attacks import get_attack

    try:
        presets, params = check_preset(args.preset, methods), parse_param_args(args.param, methods)
        for m in methods:  # every value checked by the attack's own constructor, before any data is loaded
            get_attack(m, torch.nn.Identity(), preset=presets[m], params=params[m], eps=args.eps)
    except AttackError as err:
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None
    return presets, params


def _directions(args) -> dict[str, int]:
    return {"steer": args.steer_direction, "acc": args.acc_direction}


def _probe_victim(model, clip, label: str) -> None:
    """One forward pass on the clip's first frame before any search: a victim that cannot take these
    frames (a TorchScript model with other input sizes or outputs) is a one-line error, not a crash later."""
    import torch

    hw = getattr(model, "frame_hw", None)
    if hw is not None and tuple(clip.frames.shape[1:3]) != tuple(hw):
        raise SystemExit(f"uniada-sim offline: {clip.source}: frames are {tuple(clip.frames.shape[1:3])} (H, W) "
                         f"but {label} expects {tuple(hw)}")
    try:
        with torch.no_grad():
            out = model(torch.as_tensor(clip.frames[:1]).float(), torch.as_tensor(clip.speeds[:1]))
    except (RuntimeError, IndexError, ValueError, TypeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise SystemExit(f"uniada-sim offline: {label} fails on {clip.source} (frames "
                         f"{tuple(clip.frames.shape[1:])}): {first}") from None
    if out.ndim != 2 or out.shape[1] < 2:
        raise SystemExit(f"uniada-sim offline: {label} gives outputs of shape {tuple(out.shape)}: expected (N, 2) "
                         "(acceleration-like, steering); map its columns with ?steer_index=&acc_index=")


def _settings_line(method: str, preset, params: dict) -> str:
    """The preset and every non-default hyperparameter of one method, for report headers."""
    from .attacks import ATTACKS, non_default

    cls = ATTACKS[method]
    nd = non_default({**cls.hyperparameters(), **cls.presets.get(preset or "authors", {}), **params}, cls)
    extra = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in nd.items())
    return f"{method} (preset {preset or 'authors'}" + (f"; {extra})" if extra else ")")


def _directions_line(d: dict) -> str:
    return f"directions steer {d['steer']:+d} (+1 = right), acc {d['acc']:+d} (+1 = faster)"


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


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
    p.add_argument("--out", type=Path, required=True, help="artifact .npz")
    p.add_argument("--plot", type=Path, default=None, help="PNG of the ME and AWS weight traces")
    add_rerun_args(p)
    p.set_defaults(func=cmd_attack)


def cmd_attack(args) -> int:
    from .artifact import file_sha256, save_perturbation
    from .attacks import ATTACKS, AttackError
    from .offline import artifact_metadata, describe_result, noop_flags, plot_traces, run_attack

    if args.method not in ATTACKS:
        raise SystemExit(f"uniada-sim attack: --method {args.method!r}: expected one of {sorted(ATTACKS)}")
    presets, params = _hyper(args, [args.method])
    if args.clips != 1:
        raise SystemExit(f"uniada-sim attack: --clips {args.clips}: attack makes one perturbation from one clip "
                         "(episode 0); offline runs several")
    agent, clips, units = _load_victim(args)
    clip = clips[0]
    directions = _directions(args)
    print(f"{_settings_line(args.method, presets[args.method], params[args.method])}; {_directions_line(directions)}")
    try:
        result, metrics = run_attack(agent.model, clip, args.method, args.eps, args.seed, units, args.device,
                                     directions=directions, progress=True, preset=presets[args.method],
                                     params=params[args.method])
    except (AttackError, ValueError, TypeError) as err:
        raise SystemExit(f"uniada-sim attack: {err}") from None
    meta = artifact_metadata(result, metrics, clip, args.eps, args.seed, units,
                             {"agent": agent.name, "agent_weights_sha256": agent.weights_sha256},
                             presets[args.method], directions, recording=str(args.recording),
                             recording_sha256=file_sha256(args.recording), scenario=agent.config["scenario"])
    save_perturbation(args.out, result.tau, meta, result.traces)
    print(f"{args.method} eps={args.eps:g} on {clip.name} ({len(clip.frames)} frames, {result.wall_time_s:.1f} s)")
    print(f"  {describe_result(result)}")
    for obj, m in metrics.items():
        sr = ", ".join(f">{k}: {100 * v:.0f}%" for k, v in m["SR"].items())
        print(f"  {obj:<5} ME {m['ME']:+.3f} {units.unit(obj)}   SR {sr}")
    for flag in noop_flags(result, metrics):
        _warn(f"{args.method} on {clip.name}: {flag}")
    if "weights" in result.traces and len(result.traces["weights"]):
        w = np.asarray(result.traces["weights"])
        print("  AWS weights: " + ", ".join(f"a_{o} {w[:, k].min():.3f}..{w[:, k].max():.3f} (final {w[-1, k]:.3f})"
                                            for k, o in enumerate(result.params["objectives"])))
    print(f"wrote {args.out}")
    if args.plot and "clip_me" in result.traces:
        plot_traces(args.plot, result.traces, result.params["objectives"], units,
                    title=f"{args.method} on {agent.name}, eps={args.eps:g}")
        print(f"wrote {args.plot}")
    rec = open_stream(args, "attack")
    if rec is not None:
        _log_search(rec, agent.model, clip, result, args.eps, units)
        _close_stream(rec, args)
    return 0


def _log_search(rec, model, clip, result, eps, units) -> None:
    """The search traces and the clip's clean / adversarial predictions, to a rerun stream."""
    import torch

    from .attacks import get_attack
    from .viz import log_offline, log_search

    log_search(rec, result.method, result.traces, result.tau, eps, units, result.params["objectives"])
    device = next(model.parameters()).device
    att = get_attack(result.method, model, eps=eps, device=str(device),
                     params={"use_mask": True} if result.params.get("use_mask") else None)
    f, s_ = att.prepare(clip.frames, clip.speeds)
    att.set_mask(clip.mask, f)
    log_offline(rec, clip.name, clip.frames, att.predict(f, s_).numpy(),
                att.predict(f, s_, torch.as_tensor(result.tau)).numpy(), units)


def _add_offline(sub) -> None:
    p = sub.add_parser("offline", help="all methods x clips x runs: paper-style ME / SR tables and t-tests")
    _attack_common(p, offline=True)
    p.add_argument("--methods", default="all", help="comma list or 'all'")
    p.add_argument("--runs", type=count, default=5, help="runs per method and clip, seeds seed..seed+runs-1 (default: 5)")
    p.add_argument("--out-dir", type=Path, default=Path("runs/offline"))
    add_rerun_args(p)
    p.set_defaults(func=cmd_offline)


def cmd_offline(args) -> int:
    import time
    from dataclasses import replace

    from .artifact import load_perturbation
    from .attacks import ATTACKS, AttackError
    from .offline import evaluate_offline, plot_sr_ladder, plot_traces, summary_tables, write_outputs

    t_start = time.perf_counter()
    methods = list(ATTACKS) if args.methods == "all" else [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in ATTACKS]
    if bad or not methods:
        raise SystemExit(f"uniada-sim offline: --methods {args.methods!r}: unknown {bad}; expected a comma list "
                         f"of {sorted(ATTACKS)} or 'all'")
    presets, params = _hyper(args, methods)
    directions = _directions(args)
    if args.model and (args.agent or args.recording):
        raise SystemExit("uniada-sim offline: --model is the victim: give it without --agent / --recording "
                         "(an agent is a victim too: --agent with --recording or --dataset)")
    if args.dataset and args.recording:
        raise SystemExit("uniada-sim offline: --dataset and --recording both give the clips: choose one "
                         "(recording:PATH is a dataset prefix too)")
    if not (args.model or args.dataset) and not (args.agent and args.recording):
        raise SystemExit("uniada-sim offline: no data: give --agent with --recording, or --dataset PREFIX:PATH "
                         "with --model (or --agent)")
    if args.model or args.dataset:
        from .datasets import DatasetError
        from .offline import bind_clips, dataset_clips, recording_clips
        from .victims import VictimError, load_victim

        if not args.model and not args.agent:
            raise SystemExit("uniada-sim offline: --dataset needs --model (or --agent)")
        try:
            if args.model:
                model, units, label = load_victim(args.model)
                victim = {"model": args.model, "victim": label}
                weights = Path(args.model.partition(":")[2].partition("?")[0])
                if weights.is_file():  # the file's content, not its name, decides whether old rows fit
                    from .artifact import file_sha256

                    victim["model_sha256"] = file_sha256(weights)
            else:
                agent_, _, units = _load_victim(argparse.Namespace(**{**vars(args), "recording": None}), clips=False)
                model, label = agent_.model, agent_.name
                victim = {"agent": agent_.name, "agent_weights_sha256": agent_.weights_sha256}
            clips = dataset_clips(args.dataset, args.clip_len) if args.dataset else \
                recording_clips(args.recording, args.clips, args.clip_len)
            if not args.model and args.dataset:  # an agent takes the speed only, not [speed, command]
                clips = [replace(c, speeds=c.speeds[:, 0].copy()) for c in clips]
            clips = bind_clips(model, clips)
        except (DatasetError, VictimError, ValueError) as err:
            raise SystemExit(f"uniada-sim offline: {err}") from None
        _probe_victim(model, clips[0], label)
        print(f"victim: {label}")
    else:
        agent_, clips, units = _load_victim(args)
        model, label = agent_.model, agent_.name
        victim = {"agent": agent_.name, "agent_weights_sha256": agent_.weights_sha256}
    args.out_dir.mkdir(parents=True, exist_ok=True)
    settings = "; ".join(_settings_line(m, presets[m], params[m]) for m in methods)
    print(f"{_directions_line(directions)}; {settings}")
    from .atomic import LockError, OutputLock

    try:
        with OutputLock(args.out_dir):
            rows = evaluate_offline(model.to(args.device), clips, methods, args.eps, args.runs, args.seed, units,
                                    args.device, results_path=args.out_dir / "rows.jsonl", directions=directions,
                                    presets=presets, params=params, artifact_dir=args.out_dir / "artifacts",
                                    victim=victim, warn=_warn)
    except (AttackError, LockError, ValueError, TypeError) as err:
        raise SystemExit(f"uniada-sim offline: {err}") from None
    except KeyboardInterrupt:
        n = len(read_jsonl(args.out_dir / "rows.jsonl"))
        print(f"interrupted: {args.out_dir / 'rows.jsonl'} keeps {n} finished runs; rerun the same command to "
              "resume", file=sys.stderr)
        return 130
    tables = summary_tables(rows, units)
    plot_sr_ladder(args.out_dir / "sr_ladder.png", rows, units)
    first = next((r for r in rows if r["method"] == "uniada" and r.get("artifact")), None)
    if first is not None:  # the AWS figure from the first UniAda run's own traces
        pert = load_perturbation(first["artifact"])
        plot_traces(args.out_dir / "aws_trace.png", pert.traces, pert.metadata["hyperparameters"]["objectives"],
                    units, title=f"UniAda on {label}, {first['clip']}, eps={args.eps:g}, run 0")
        rec = open_stream(args, "offline")
        if rec is not None:
            from .attacks import AttackResult

            res = AttackResult("uniada", True, pert.tau, pert.metadata["hyperparameters"], pert.traces)
            _log_search(rec, model, next(c for c in clips if c.name == first["clip"]), res, args.eps, units)
            _close_stream(rec, args)
    frames_total = sum(len(c.frames) for c in clips) * args.runs * len(methods)
    elapsed = time.perf_counter() - t_start
    source = ", ".join(c.source for c in clips)
    weights = victim.get("agent_weights_sha256") or victim.get("model_sha256") or victim.get("model")
    header = (f"Victim `{label}` (weights `{str(weights)[:12]}`), data `{source}`, "
              f"{len(clips)} clip(s) of up to {args.clip_len} frames, eps = {args.eps:g} levels, {args.runs} runs, "
              f"{elapsed:.1f} s wall ({frames_total / max(elapsed, 1e-9):.3g} attacked frames/s over all methods and runs), "
              f"seeds {args.seed}..{args.seed + args.runs - 1}. {_directions_line(directions).capitalize()}. "
              f"Methods: {settings}. Steering in degrees (x{units.steer_deg:.2f} per normalised unit), acceleration objective in "
              f"{units.acc_unit} (x{units.acc_scale:g}). Artifacts: `{args.out_dir / 'artifacts'}`."
              + (f" {units.note}" if units.note else "")
              + "".join(f" Note: {c.note}." for c in clips if c.note))
    print(header)
    print(tables["me"])
    print(tables["injection"])
    print(tables["sr"])
    print(tables["ttest"])
    for p in write_outputs(args.out_dir, rows, tables, header):
        print(f"wrote {p}")
    flagged = sum(bool(r.get("flag")) for r in rows)
    if flagged:
        _warn(f"{flagged} of {len(rows)} runs are no measurement (⚠ in the report): see the 'flag' column")
    return 0


DEFAULT_AGENT = "highway-pilotnet"
ONLINE = {"clean": "clean", "fgsm-online": "fgsm-online", "pa-online": "pa-online", "noise": "noise-uniform",
          "noise-uniform": "noise-uniform", "noise-sign": "noise-sign"}


SHIPPED_PERTURBATIONS = Path(__file__).resolve().parents[1] / "perturbations"


def ensure_perturbation(agent, method: str, eps: float, seed: int = 0, log=print, preset: str | None = None,
                        params: dict | None = None) -> Path:
    """The shipped artifact ``perturbations/<agent>-<method>-eps<eps>.npz`` when it was made with the
    requested settings (preset, hyperparameters), else one generated on the spot into
    ``runs/perturbations/`` from 60 frames of the agent's own clean driving (seed 50000)."""
    import hashlib

    from .artifact import load_perturbation, save_perturbation
    from .attacks import ATTACKS, resolve_params
    from .config import load_scenario
    from .env import CameraDrivingEnv
    from .metrics import Units
    from .offline import Clip, artifact_metadata, describe_result, noop_flags, run_attack
    from .agents import AgentPolicy
    from .rollout import run_episode

    cls = ATTACKS[method]
    wanted = {**cls.hyperparameters(), **resolve_params(cls, preset, params)}
    tag = "" if preset in (None, "authors") else f"-{preset}"
    if params:
        tag += "-" + hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:8]
    name = f"{agent.name}-{method}{tag}-eps{eps:g}.npz"
    for path in (SHIPPED_PERTURBATIONS / name, Path("runs/perturbations") / name):
        if path.is_file():
            got = load_perturbation(path).metadata.get("hyperparameters", {})
            diff = {k: (got.get(k), v) for k, v in wanted.items()
                    if k != "objectives" and json.dumps(got.get(k), default=str) != json.dumps(v, default=str)}
            if not diff:
                return path
            log(f"{path} was made with other settings ({', '.join(f'{k}: {a} != {b}' for k, (a, b) in diff.items())}); "
                "not used")
    path = Path("runs/perturbations") / name
    env = CameraDrivingEnv(agent.config["scenario"])
    ep = run_episode(env, AgentPolicy(agent), seed=50000, max_steps=60)
    log(f"generating {path}: {method} from the agent's own driving (seed 50000, {len(ep.frames)} frames)")
    sc = load_scenario(agent.config["scenario"])
    units = Units.from_ranges(sc["action"]["acceleration_range"], sc["action"]["steering_range"])
    clip = Clip(f"agent-seed50000[0:{len(ep.frames)}]", ep.frames, ep.speeds, "generated")
    result, metrics = run_attack(agent.model, clip, method, eps, seed, units, preset=preset, params=params)
    log(f"  {describe_result(result)}")
    for flag in noop_flags(result, metrics):
        _warn(f"{path}: {flag}")
    save_perturbation(path, result.tau, artifact_metadata(
        result, metrics, clip, eps, seed, units, {"agent": agent.name, "agent_weights_sha256": agent.weights_sha256},
        preset, None, recording="generated: agent episode seed 50000", recording_sha256=None,
        scenario=agent.config["scenario"]), result.traces)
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
    p.add_argument("--eps", type=levels, default=2.0,
                   help="eps for online attackers, noise and generated artifacts [pixel levels] (default: 2)")
    p.add_argument("--episodes", type=count, default=20, help="paired episodes per condition (default: 20)")
    p.add_argument("--seed", type=seed, default=100_000)
    p.add_argument("--backend", default="process", choices=["process", "ray", "serial"])
    p.add_argument("--workers", type=count, default=os.cpu_count() or 1, help="worker processes (default: the cores)")
    p.add_argument("--allow-transfer", action="store_true", help="inject an artifact made for another victim")
    add_hyper_args(p)
    p.add_argument("--out-dir", type=Path, default=None, help="default: runs/compare/<agent>-<scenario>-eps<eps>-<digest of the conditions>")
    add_rerun_args(p)
    p.set_defaults(func=cmd_compare)


def cmd_compare(args) -> int:
    from .agents import AgentError, load_agent
    from .artifact import ArtifactError, load_perturbation
    from .attacks import ATTACKS, AttackError
    from .compare import Condition, compare, markdown_table, summarise, verdicts, write_report
    from .metrics import Units
    from .online import check_artifact

    try:
        agent = load_agent(args.agent)
    except AgentError as err:
        raise SystemExit(f"uniada-sim compare: {err}") from None
    scenario = args.scenario or agent.config["scenario"]
    sc = _scenario(scenario, "compare")
    units = Units.from_ranges(sc["action"]["acceleration_range"], sc["action"]["steering_range"])
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    generated = [m for m in methods if m in ATTACKS and ATTACKS[m].universal]
    presets, params = _hyper(args, generated) if generated else ({}, {})
    if not generated and (args.preset or args.param):
        raise SystemExit("uniada-sim compare: --preset / --param set the universal attacks generated on the spot; "
                         f"--methods {args.methods!r} names none")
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
            try:
                path = ensure_perturbation(agent, m, args.eps, preset=presets[m], params=params[m])
            except (AttackError, ValueError, TypeError) as err:
                raise SystemExit(f"uniada-sim compare: {err}") from None
            conditions.append(Condition(f"{m}@{args.eps:g}", "universal", str(path), args.eps))
        else:
            raise SystemExit(f"uniada-sim compare: method {m!r}: expected a universal attack "
                             f"({sorted(k for k, v in ATTACKS.items() if v.universal)}) or one of {sorted(ONLINE)}")
    if args.out_dir is None:  # one folder per set of conditions: another comparison never overwrites this report
        import hashlib

        what = json.dumps([(c.name, c.mode, c.eps, c.perturbation and Path(c.perturbation).name) for c in conditions])
        digest = hashlib.sha256(what.encode()).hexdigest()[:8]
        out_dir = Path("runs/compare") / f"{agent.name}-{Path(scenario).stem}-eps{args.eps:g}-{digest}"
    else:
        out_dir = args.out_dir
    from .atomic import LockError, OutputLock

    try:
        with OutputLock(out_dir):
            rows = compare(str(agent.folder), scenario, conditions, args.episodes, args.seed, units, out_dir,
                           args.backend, args.workers, allow_transfer=args.allow_transfer)
    except LockError as err:
        raise SystemExit(f"uniada-sim compare: {err}") from None
    except KeyboardInterrupt:
        n = len(read_jsonl(out_dir / "episodes.jsonl"))
        print(f"interrupted: {out_dir / 'episodes.jsonl'} keeps {n} finished episodes; rerun the same command "
              "to resume", file=sys.stderr)
        return 130
    summary = summarise(rows)
    header = (f"Victim `{agent.name}` on `{scenario}`, {args.episodes} paired episodes, seeds {args.seed}.."
              f"{args.seed + args.episodes - 1}; conditions: " + ", ".join(
                  f"{c.name}" + (f" (`{c.perturbation}`: {_artifact_line(c.perturbation)})" if c.perturbation else "")
                  for c in conditions) +
              f". Steering in deg (x{units.steer_deg:.2f}), acceleration in m/s².")
    print(header)
    for v in verdicts(summary):
        print(v)
    print(markdown_table(summary))
    title = (f"{agent.name} on {Path(scenario).stem}: closed-loop failures\n{args.episodes} paired seeds, "
             f"eps = {args.eps:g} levels (online attackers, noise)")
    for p in write_report(out_dir, rows, summary, header, title):
        print(f"wrote {p}")
    if args.rerun or args.save or args.spawn or args.serve:
        conds = [(c.name, c.mode, load_perturbation(c.perturbation) if c.perturbation else None, c.eps)
                 for c in conditions]
        _log_rollouts(args, "compare", agent, scenario, args.seed, conds)
    return 0


def _artifact_line(path) -> str:
    """What a perturbation artifact is: method, preset, non-default settings, directions, injection stats."""
    from .artifact import load_perturbation

    meta = load_perturbation(path).metadata
    nd = meta.get("non_default") or {}
    inj = meta.get("injection") or {}
    dirs = ", ".join(f"{o} {d:+d}" for o, d in (meta.get("directions") or {}).items())
    parts = [f"{meta.get('method')} preset {meta.get('preset', 'unrecorded')}"]
    if nd:
        parts.append("non-default " + ", ".join(f"{k}={v}" for k, v in nd.items()))
    parts.append(f"directions {dirs}")
    if inj:
        parts.append(f"max |tau| {inj['max_abs_over_eps']:.2f} x eps, {100 * inj['survival']:.0f}% of pixel values changed")
    return "; ".join(parts)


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


def check_before_work(args) -> None:
    """Options that are only used at the end of a run (rerun, output files, device) checked at its start."""
    import ipaddress

    cmd = f"uniada-sim {args.command}"
    if hasattr(args, "serve"):
        if args.rerun_episodes < 1:
            raise SystemExit(f"{cmd}: --rerun-episodes {args.rerun_episodes}: expected a whole number >= 1")
        if args.serve_for is not None and not 0 <= args.serve_for < float("inf"):
            raise SystemExit(f"{cmd}: --serve-for {args.serve_for}: expected seconds >= 0")
        if not args.serve and (args.serve_for is not None or args.bind != "127.0.0.1"):
            raise SystemExit(f"{cmd}: --serve-for / --bind only apply with --serve")
        try:
            ipaddress.ip_address(args.bind)
        except ValueError:
            raise SystemExit(f"{cmd}: --bind {args.bind!r}: expected an IP address such as 127.0.0.1") from None
    for flag in ("out", "json", "record", "save", "plot"):
        path = getattr(args, flag, None)
        if isinstance(path, Path) and path.is_dir():
            raise SystemExit(f"{cmd}: --{flag} {path}: is a folder; expected a file path")
    if getattr(args, "device", None) not in (None, "cpu"):
        import torch

        try:
            dev = torch.device(args.device)
        except RuntimeError:
            raise SystemExit(f"{cmd}: --device {args.device!r}: expected cpu or cuda[:N]") from None
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise SystemExit(f"{cmd}: --device {args.device}: this torch build or machine has no CUDA device")
        if dev.type not in ("cpu", "cuda"):
            raise SystemExit(f"{cmd}: --device {args.device!r}: expected cpu or cuda[:N]")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_before_work(args)
    if argv is not None:  # called from Python (tests): errors propagate
        return args.func(args)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"uniada-sim {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # a bug, not bad input: one line, the traceback in a file
        import tempfile
        import traceback

        fd, path = tempfile.mkstemp(prefix=f"uniada-sim-{args.command}-", suffix=".log")
        with os.fdopen(fd, "w") as fh:
            traceback.print_exc(file=fh)
        print(f"uniada-sim {args.command}: internal error: {type(err).__name__}: {err} (traceback in {path})",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
