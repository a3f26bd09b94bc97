"""The ``uniada-sim`` command line."""
from __future__ import annotations

import argparse
import json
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uniada-sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_record(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
