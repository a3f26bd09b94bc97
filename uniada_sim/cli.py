"""The ``uniada-sim`` command line."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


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
    try:
        for i in tqdm(range(start, args.episodes), desc=f"record {args.scenario}", unit="episode",
                      initial=start, total=args.episodes):
            ep = run_episode(env, driver, seed=args.seed + i)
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
    if args.json:
        tmp = args.json.with_name(args.json.name + ".partial")
        tmp.write_text(json.dumps({"agent": agent.name, "scenario": scenario, "seed": seed,
                                   "episodes": args.episodes, "noise_eps": args.noise,
                                   "summary": summary}, indent=2) + "\n")
        os.replace(tmp, args.json)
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
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uniada-sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_record(sub)
    _add_train(sub)
    _add_drive(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
