"""The ``uniada-sim`` command line."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from .atomic import read_jsonl
from .viz import add_rerun_args, close_stream, open_stream, rollout_logger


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
                hook = rollout_logger(rec, f"seed{args.seed + i}/{driver.name}", env, driver)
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
    close_stream(rec, args)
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


class _Once(argparse.Action):
    """Store a value given under one of several names at most once (--victim / --agent / --model)."""

    def __call__(self, parser, namespace, value, option_string=None):
        seen = getattr(namespace, f"_{self.dest}_given", None)
        if seen is not None and value != seen[1]:
            parser.error(f"{seen[0]} {seen[1]} and {option_string} {value}: give the {self.dest} once")
        setattr(namespace, f"_{self.dest}_given", (option_string, value))
        setattr(namespace, self.dest, value)


def add_victim_arg(p, required: bool = True, default: str | None = None, aliases=("--agent",)) -> None:
    from .victims import help_text

    p.add_argument("--victim", *aliases, dest="victim", action=_Once, required=required and default is None,
                   default=default,
                   metavar="SPEC", help=f"the model attacked or driven: {help_text()}"
                   + (f" (default: {default})" if default else "") + f"; {'/'.join(aliases)} is an alias")


def load_victim_or_exit(args, scenario_needed: bool = False):
    """(victim, scenario) for a command, or a one-line exit naming the spec or the scenario."""
    from .victims import VictimError, load_victim

    try:
        victim = load_victim(args.victim, device=getattr(args, "device", "cpu"))
    except VictimError as err:
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None
    if not scenario_needed:
        return victim, None
    scenario = getattr(args, "scenario", None) or victim.scenario
    if scenario is None:
        raise SystemExit(f"uniada-sim {args.command}: --scenario: victim {victim.name!r} names no scenario of its own; "
                         "give --scenario NAME (envs/<NAME>.toml)")
    sc = _scenario(scenario, args.command)  # validated here, not inside a worker
    try:
        victim.check_frames((sc["camera"]["height"], sc["camera"]["width"], 3), f"scenario {scenario!r}")
    except VictimError as err:
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None
    return victim, scenario


def _add_drive(sub) -> None:
    p = sub.add_parser("drive", help="drive a victim closed-loop and report crash / off-road rates")
    add_victim_arg(p)
    p.add_argument("--scenario", default=None,
                   help="scenario name (envs/<name>.toml) or .toml path (default: the agent's own; required for "
                        "other victims)")
    p.add_argument("--episodes", type=count, default=50, help="episodes per condition (default: 50)")
    p.add_argument("--seed", type=seed, default=None, help="first episode seed (default: 100000, unseen in training)")
    p.add_argument("--eps", "--noise", dest="noise", type=levels, default=8.0,
                   help="uniform noise amplitude of the 'noise' condition [pixel levels out of 255] (default: 8); "
                        "--noise is an alias")
    p.add_argument("--conditions", "--methods", dest="conditions", default="expert,clean,noise",
                   help="comma list of expert (the teacher on the same seeds), clean, noise (default: all three); "
                        "--methods is an alias")
    p.add_argument("--backend", default="process", choices=["process", "ray", "serial"],
                   help="where episodes run (default: process, a local pool)")
    p.add_argument("--workers", type=count, default=os.cpu_count() or 1, help="worker processes (default: the cores)")
    p.add_argument("--record", type=Path, default=None, help="write the victim's clean episodes to this .h5")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --record file (default: refuse)")
    p.add_argument("--json", type=Path, default=None, help="also write the summary as JSON")
    p.add_argument("--card", action="store_true",
                   help="write eval.json and the model card README.md into the agent folder")
    add_video_arg(p)
    add_rerun_args(p)
    p.set_defaults(func=cmd_drive)


def cmd_drive(args) -> int:
    from .closed_loop import EVAL_SEED, Condition, evaluate, format_table, summarise

    conditions = tuple(dict.fromkeys(c.strip() for c in args.conditions.split(",") if c.strip()))
    bad = set(conditions) - {"expert", "clean", "noise"}
    if bad or not conditions:
        raise SystemExit(f"uniada-sim drive: --conditions {args.conditions!r}: expected a comma list of "
                         "expert, clean, noise")
    if args.record is not None and "clean" not in conditions:
        raise SystemExit("uniada-sim drive: --record needs the 'clean' condition")
    if args.record is not None and args.record.exists() and not args.overwrite:
        raise SystemExit(f"uniada-sim drive: --record {args.record}: exists; --overwrite replaces it")
    victim, scenario = load_victim_or_exit(args, scenario_needed=True)
    if args.card and victim.folder is None:
        raise SystemExit(f"uniada-sim drive: --card writes into an agent folder; victim {victim.name!r} has none")
    seed = EVAL_SEED if args.seed is None else args.seed
    modes = {"expert": Condition("expert", "expert"), "clean": Condition("clean", "clean"),
             "noise": Condition("noise", "noise-uniform", eps=args.noise)}
    rows, kept = evaluate(victim, scenario, [modes[c] for c in conditions], args.episodes, seed,
                          backend=args.backend, workers=args.workers, keep="clean" if args.record else None,
                          desc="drive")
    summary = summarise(rows)
    print(f"victim {victim.name} on {scenario}, {args.episodes} episodes from seed {seed}, "
          f"noise ±{args.noise:g} levels")
    print(format_table(summary))
    if args.card:
        args.json = victim.folder / "eval.json"
    if args.json:
        from .atomic import write_text

        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text(args.json, json.dumps({"agent": victim.name, "scenario": scenario, "seed": seed,
                                          "episodes": args.episodes, "noise_eps": args.noise,
                                          "summary": summary}, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.card:
        from .card import write_card

        print(f"wrote {write_card(victim.folder, json.loads(args.json.read_text()))}")
    if args.record:
        from .env import CameraDrivingEnv
        from .recording import RecordingWriter

        env = CameraDrivingEnv(scenario)
        with RecordingWriter(args.record, env.scenario, seed, f"victim:{victim.name}", env.frame_shape,
                             overwrite=args.overwrite, extra_attrs={"agent_weights_sha256": victim.fingerprint}) as w:
            for ep in kept:
                w.write(ep)
        print(f"wrote {args.record} ({len(kept)} episodes of the victim driving)")
    shown = [("clean", "clean", None, 0.0)] + ([("noise", "noise-uniform", None, args.noise)]
                                                if "noise" in conditions else [])
    _write_video(args, victim, scenario, seed, shown)
    _log_rerun(args, "drive", victim, scenario, seed, shown)
    return 0


def add_video_arg(p) -> None:
    p.add_argument("--video", type=Path, default=None, metavar="FILE.mp4",
                   help="write one seed's episodes, clean and attacked camera views side by side with the steering "
                        "arrows and the failure moment marked, as an MP4")
    p.add_argument("--video-seed", type=seed, default=None, help="the seed --video shows (default: the first seed)")


def _write_video(args, victim, scenario, seed, conds):
    """--video: replay one seed of every condition in this process (seeded: the same episodes) into an MP4."""
    if not args.video:
        return None
    from .video import write_video

    path = write_video(args.video, victim, scenario, args.video_seed if args.video_seed is not None else seed,
                       conds, directions=_directions(args) if hasattr(args, "steer_direction") else None,
                       allow_transfer=getattr(args, "allow_transfer", False))
    print(f"wrote {path}")
    return path


def _log_rerun(args, app, victim, scenario, seed, conds) -> None:
    if args.rerun or args.save or args.spawn or args.serve:
        from .viz import log_rollouts

        log_rollouts(args, app, victim, scenario, seed, conds)


def _attack_common(p, offline: bool = False) -> None:
    add_victim_arg(p, aliases=("--agent", "--model") if offline else ("--agent",))
    p.add_argument("--recording", type=Path, required=not offline,
                   help="recording (.h5) whose frames are attacked (the same as --dataset recording:PATH)")
    if offline:
        p.add_argument("--dataset", action="append", default=[],
                       help="PREFIX:PATH clip (carla100:, coil-h5:, udacity:, dave:, kitti:, video:, frames:, "
                            "recording:); repeatable")
    p.add_argument("--eps", type=levels, default=2.0, help="L-inf bound [pixel levels out of 255] (default: 2)")
    p.add_argument("--clips", type=count, default=1, help="number of clips: clip k = episode k (default: 1)")
    p.add_argument("--clip-len", type=count, default=60, help="frames per clip from the episode start (default: 60)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the attack's random start (default: 0)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default: cpu)")
    p.add_argument("--steer-direction", type=int, default=1, choices=[1, -1],
                   help="+1 push steering right (default), -1 left")
    p.add_argument("--acc-direction", type=int, default=1, choices=[1, -1],
                   help="+1 push acceleration up (default), -1 down (CoIL three-objective mode: throttle follows "
                        "it, brake opposes it)")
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


def _clips_for(args, victim):
    """The clips of --recording / --dataset for a victim, side inputs bound and probed, or a one-line exit."""
    from dataclasses import replace

    from .datasets import DatasetError
    from .offline import bind_clips, dataset_clips, recording_clips
    from .victims import VictimError

    try:
        clips = dataset_clips(args.dataset, args.clip_len) if getattr(args, "dataset", None) else \
            recording_clips(args.recording, args.clips, args.clip_len)
        if victim.spec.startswith("agent:"):  # an agent takes the speed only, not [speed, command]
            clips = [replace(c, speeds=c.speeds.reshape(len(c.speeds), -1)[:, 0].copy()) for c in clips]
        for c in clips:
            victim.check_frames(c.frames.shape[1:], c.source)
        clips = bind_clips(victim.model, clips)
    except (DatasetError, VictimError, ValueError) as err:  # RecordingError is a ValueError naming the file
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None
    _probe_victim(victim.model, clips[0], victim.label)
    return clips


def _victim_record(victim) -> dict:
    """What an artifact and an offline row record about the victim."""
    return {"agent": victim.name, "agent_weights_sha256": victim.fingerprint, "victim": victim.label,
            "victim_spec": victim.spec}


def _add_attack(sub) -> None:
    p = sub.add_parser("attack", help="generate a perturbation offline from a recording; print ME / SR")
    _attack_common(p)
    p.add_argument("--method", "--methods", dest="method", default="uniada",
                   help="the attack: uniada, uniequal, single-steer, single-acc, deepbillboard, deepmaneuver, pa, "
                        "fgsm, ... (uniada_sim.attacks.ATTACKS; default: uniada); --methods is an alias")
    p.add_argument("--out", type=Path, required=True, help="the artifact .npz to write")
    p.add_argument("--plot", type=Path, default=None, help="also write a PNG of the ME and AWS weight traces")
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
    victim, _ = load_victim_or_exit(args)
    units = victim.units
    clip = _clips_for(args, victim)[0]
    directions = _directions(args)
    print(f"{_settings_line(args.method, presets[args.method], params[args.method])}; {_directions_line(directions)}")
    try:
        result, metrics = run_attack(victim.model, clip, args.method, args.eps, args.seed, units, args.device,
                                     directions=directions, progress=True, preset=presets[args.method],
                                     params=params[args.method])
    except (AttackError, ValueError, TypeError) as err:
        raise SystemExit(f"uniada-sim attack: {err}") from None
    meta = artifact_metadata(result, metrics, clip, args.eps, args.seed, units, _victim_record(victim),
                             presets[args.method], directions, recording=str(args.recording),
                             recording_sha256=file_sha256(args.recording), scenario=victim.scenario)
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
                    title=f"{args.method} on {victim.name}, eps={args.eps:g}")
        print(f"wrote {args.plot}")
    rec = open_stream(args, "attack")
    if rec is not None:
        log_attack_search(rec, victim.model, clip, result, args.eps, units)
        close_stream(rec, args)
    return 0


def _add_offline(sub) -> None:
    p = sub.add_parser("offline", help="all methods x clips x runs: paper-style ME / SR tables and t-tests")
    _attack_common(p, offline=True)
    p.add_argument("--methods", "--method", dest="methods", default="all",
                   help="comma list of attacks (uniada_sim.attacks.ATTACKS) or 'all' (default: all); --method is an alias")
    p.add_argument("--runs", type=count, default=5, help="runs per method and clip, seeds seed..seed+runs-1 (default: 5)")
    p.add_argument("--out-dir", type=Path, default=Path("runs/offline"),
                   help="tables, figures, rows.jsonl (resume) and artifacts/ (default: runs/offline)")
    add_rerun_args(p)
    p.set_defaults(func=cmd_offline)


def cmd_offline(args) -> int:
    import time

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
    if args.dataset and args.recording:
        raise SystemExit("uniada-sim offline: --dataset and --recording both give the clips: choose one "
                         "(recording:PATH is a dataset prefix too)")
    if not (args.dataset or args.recording):
        raise SystemExit("uniada-sim offline: no data: give --recording FILE.h5 or --dataset PREFIX:PATH")
    victim, _ = load_victim_or_exit(args)
    clips = _clips_for(args, victim)
    model, label, units, victim_rec = victim.model, victim.label, victim.units, _victim_record(victim)
    print(f"victim: {label}")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    settings = "; ".join(_settings_line(m, presets[m], params[m]) for m in methods)
    print(f"{_directions_line(directions)}; {settings}")
    from .atomic import LockError, OutputLock

    try:
        with OutputLock(args.out_dir):
            rows = evaluate_offline(model.to(args.device), clips, methods, args.eps, args.runs, args.seed, units,
                                    args.device, results_path=args.out_dir / "rows.jsonl", directions=directions,
                                    presets=presets, params=params, artifact_dir=args.out_dir / "artifacts",
                                    victim=victim_rec, warn=_warn)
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
            log_attack_search(rec, model, next(c for c in clips if c.name == first["clip"]), res, args.eps, units)
            close_stream(rec, args)
    frames_total = sum(len(c.frames) for c in clips) * args.runs * len(methods)
    elapsed = time.perf_counter() - t_start
    source = ", ".join(c.source for c in clips)
    header = (f"Victim `{label}` (weights `{victim.fingerprint[:12]}`), data `{source}`, "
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


DEFAULT_VICTIM = "highway-pilotnet"
ONLINE = {"clean": "clean", "fgsm-online": "fgsm-online", "pa-online": "pa-online", "noise": "noise-uniform",
          "noise-uniform": "noise-uniform", "noise-sign": "noise-sign"}


def _add_compare(sub) -> None:
    p = sub.add_parser("compare", help="main job: paired clean / attacked closed-loop episodes")
    add_victim_arg(p, default=DEFAULT_VICTIM)
    p.add_argument("--scenario", default=None,
                   help="scenario (default: the agent's own; required for other victims)")
    p.add_argument("--perturbation", type=Path, action="append", default=[],
                   help="universal artifact .npz (repeatable); each joins the conditions as <file stem>")
    p.add_argument("--conditions", "--methods", dest="methods", default="uniada,noise",
                   help="comma list: universal methods generated (or taken from perturbations/) at --eps (uniada, "
                        "uniequal, single-steer, deepbillboard, ...), fgsm-online, pa-online, noise (= "
                        "noise-uniform), noise-sign; clean always runs (default: uniada,noise); --methods is an alias")
    p.add_argument("--eps", type=levels, default=2.0,
                   help="L-inf bound of online attackers, noise and generated artifacts [pixel levels out of 255] "
                        "(default: 2)")
    p.add_argument("--episodes", type=count, default=20, help="paired episodes per condition (default: 20)")
    p.add_argument("--seed", type=seed, default=100_000, help="first episode seed (default: 100000)")
    p.add_argument("--backend", default="process", choices=["process", "ray", "serial"],
                   help="where episodes run (default: process, a local pool; ray honours RAY_ADDRESS)")
    p.add_argument("--workers", type=count, default=os.cpu_count() or 1, help="worker processes (default: the cores)")
    p.add_argument("--allow-transfer", action="store_true", help="inject an artifact made for another victim")
    p.add_argument("--steer-direction", type=int, default=1, choices=[1, -1],
                   help="sign of the steering error the online ME counts and online attackers push: +1 right "
                        "(default), -1 left")
    p.add_argument("--acc-direction", type=int, default=1, choices=[1, -1],
                   help="+1 faster (default), -1 slower")
    add_hyper_args(p)
    p.add_argument("--out-dir", type=Path, default=None,
                   help="default: runs/compare/<victim>-<scenario>-eps<eps>-<digest of the conditions>")
    add_video_arg(p)
    add_rerun_args(p)
    p.set_defaults(func=cmd_compare)


def cmd_compare(args) -> int:
    from .artifact import ArtifactError, load_perturbation
    from .attacks import ATTACKS, AttackError
    from .closed_loop import Condition, evaluate, scenario_units, summarise
    from .closed_loop_report import markdown_table, verdicts, write_report
    from .generate import ensure_perturbation
    from .online import check_artifact

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in ONLINE and not (m in ATTACKS and ATTACKS[m].universal):
            raise SystemExit(f"uniada-sim compare: method {m!r}: expected a universal attack "
                             f"({sorted(k for k, v in ATTACKS.items() if v.universal)}) or one of {sorted(ONLINE)}")
    generated = [m for m in methods if m in ATTACKS and ATTACKS[m].universal]
    presets, params = _hyper(args, generated) if generated else ({}, {})
    if not generated and (args.preset or args.param):
        raise SystemExit("uniada-sim compare: --preset / --param set the universal attacks generated on the spot; "
                         f"--methods {args.methods!r} names none")
    victim, scenario = load_victim_or_exit(args, scenario_needed=True)
    units = scenario_units(scenario)
    directions = _directions(args)
    frame = victim.frame_shape or (lambda c: (c["height"], c["width"], 3))(_scenario(scenario, "compare")["camera"])
    conditions = [Condition("clean", "clean", None, args.eps)]
    for path in args.perturbation:
        try:
            given = load_perturbation(path)
            check_artifact(given, frame, None if args.allow_transfer else victim, str(path))
        except ArtifactError as err:
            raise SystemExit(f"uniada-sim compare: {err}") from None
        name = path.stem.removeprefix(f"{victim.name}-")
        conditions.append(Condition(name, "universal", str(path), float(given.metadata["eps"])))
    for m in methods:
        if m in ONLINE:
            if m != "clean":
                conditions.append(Condition(m, ONLINE[m], None, args.eps))
            continue
        try:
            path = ensure_perturbation(victim, scenario, m, args.eps, preset=presets[m], params=params[m])
        except (AttackError, ValueError, TypeError) as err:
            raise SystemExit(f"uniada-sim compare: {err}") from None
        conditions.append(Condition(f"{m}@{args.eps:g}", "universal", str(path), args.eps))
    out_dir = args.out_dir
    if out_dir is None:  # one folder per set of conditions: another comparison never overwrites this report
        import hashlib

        what = [(c.name, c.mode, c.eps, c.perturbation and Path(c.perturbation).name) for c in conditions]
        if directions != {"steer": 1, "acc": 1}:
            what.append(directions)
        digest = hashlib.sha256(json.dumps(what).encode()).hexdigest()[:8]
        out_dir = Path("runs/compare") / f"{victim.name}-{Path(scenario).stem}-eps{args.eps:g}-{digest}"
    from .atomic import LockError, OutputLock

    try:
        with OutputLock(out_dir):
            rows, _ = evaluate(victim, scenario, conditions, args.episodes, args.seed, out_dir, args.backend,
                               args.workers, directions=directions, allow_transfer=args.allow_transfer,
                               desc="compare")
    except LockError as err:
        raise SystemExit(f"uniada-sim compare: {err}") from None
    except KeyboardInterrupt:
        n = len(read_jsonl(out_dir / "episodes.jsonl"))
        print(f"interrupted: {out_dir / 'episodes.jsonl'} keeps {n} finished episodes; rerun the same command "
              "to resume", file=sys.stderr)
        return 130
    summary = summarise(rows)
    goals = {"universal": "one fixed image added to every frame", "fgsm-online": "a fresh FGSM step on each frame",
             "pa-online": "a fresh PA search on each frame", "noise-uniform": "random noise (a control, no goal)",
             "noise-sign": "random ±eps noise (a control, no goal)"}
    header = (f"Victim `{victim.label}` (weights `{victim.fingerprint[:12]}`) on `{scenario}`, {args.episodes} paired "
              f"episodes, seeds {args.seed}..{args.seed + args.episodes - 1}. Attack goal: "
              f"{'steer right' if directions['steer'] > 0 else 'steer left'} and "
              f"{'accelerate' if directions['acc'] > 0 else 'brake'} (the online ME counts the victim's attacked "
              "minus clean action in those directions; a crash or an off-road exit is a failure). Conditions: "
              + ", ".join(f"{c.name} — {goals.get(c.mode, 'no attack')}"
                          + (f" (`{c.perturbation}`: {_artifact_line(c.perturbation)})" if c.perturbation else "")
                          for c in conditions)
              + f". Steering in deg (x{units.steer_deg:.2f} per normalised unit), acceleration in m/s².")
    print(header)
    for v in verdicts(summary):
        print(v)
    print(markdown_table(summary))
    title = (f"{victim.name} on {Path(scenario).stem}: closed-loop failures\n{args.episodes} paired seeds, "
             f"eps = {args.eps:g} levels (online attackers, noise)")
    conds = [(c.name, c.mode, load_perturbation(c.perturbation) if c.perturbation else None, c.eps)
             for c in conditions]
    video = _write_video(args, victim, scenario, args.seed, conds)
    for p in write_report(out_dir, rows, summary, header, title, video=video):
        print(f"wrote {p}")
    _log_rerun(args, "compare", victim, scenario, args.seed, conds)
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
    video = getattr(args, "video", None)
    if video is not None and video.suffix.lower() != ".mp4":
        raise SystemExit(f"{cmd}: --video {video}: expected a file name ending in .mp4")
    for flag in ("out", "json", "record", "save", "plot", "video"):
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
