"""The parser of every subcommand, in the order ``--help`` lists them: built from the registries and the
config dataclasses with the shared option groups of :mod:`uniada_sim.cli_options`, so every flag carries its
default and its unit. No torch import: ``--help`` stays fast."""
from __future__ import annotations

import argparse

from uniada_sim import inputs
from uniada_sim.bench.protocol import DEFAULT_PROTOCOL, PROTOCOLS
from uniada_sim.cli_options import (DEFAULT_VICTIM, FRAME_ATTACK_NAMES, TRAIN_SKIP, UNIVERSAL_ATTACK_NAMES, VOCABULARY,
                                    WORLD_ATTACK_KEYS, WORLD_ROUND_KEYS, add_attack_common, add_dataclass_args,
                                    add_direction_args, add_hyper_args, add_metric_arg, add_pool_args, add_rerun_args,
                                    add_scenario_arg, add_victim_arg, add_video_arg, artifacts_per_cell, count, levels,
                                    non_negative, path_arg, seed)
from uniada_sim.evaluation.seeds import EVAL_SEED


def _add_record(sub) -> None:
    """record: the expert's episodes into an HDF5 recording."""
    p = sub.add_parser("record", help="the expert drives episodes into a lossless HDF5 recording")
    p.add_argument("--scenario", default="highway",
                   help="scenario name (envs/<name>.toml) or path to a .toml file (default: highway)")
    p.add_argument("--driver", default="expert", choices=["expert"], help="who drives (default: expert)")
    p.add_argument("--episodes", type=count, default=1, help="number of episodes (default: 1)")
    p.add_argument("--seed", type=seed, default=0, help="episode i is reset with seed + i (default: 0)")
    p.add_argument("--noise-std", type=non_negative, default=0.0,
                   help="std of Gaussian noise on the executed normalised action; frames stay labelled "
                        "with the clean expert action (default: 0)")
    p.add_argument("--out", type=path_arg, default=None, help="output .h5 (default: recordings/<scenario>-<driver>.h5)")
    p.add_argument("--resume", action="store_true",
                   help="append the missing episodes to an interrupted --out (after Ctrl-C or a hard kill)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out (default: refuse)")
    add_rerun_args(p)


def _add_train(sub) -> None:
    """train: one flag per TrainConfig field (the teacher's per-episode noise excepted)."""
    from uniada_sim.policies.train_config import TrainConfig

    p = sub.add_parser("train", help="behaviour cloning + DART + DAgger; writes an agent folder")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    p.add_argument("--overwrite", action="store_true", help="replace a trained agent already in --out")
    add_dataclass_args(p, TrainConfig, float_lists=("noise_std",), skip=TRAIN_SKIP)


def _add_drive(sub) -> None:
    """drive: a victim closed-loop, its crash / off-road rates, its card."""
    p = sub.add_parser("drive", help="drive a victim closed-loop and report crash / off-road rates")
    add_victim_arg(p)
    add_scenario_arg(p)
    p.add_argument("--episodes", type=count, default=50, help="episodes per condition (default: 50)")
    p.add_argument("--seed", type=seed, default=None,
                   help=f"first episode seed (default: {EVAL_SEED}, unseen in training)")
    p.add_argument("--noise-eps", dest="noise", type=levels, default=8.0,
                   help="uniform noise amplitude of the 'noise' condition [pixel levels out of 255] (default: 8, "
                        "the agents' cards' noise check; --eps is the attack bound on the attacking commands)")
    p.add_argument("--conditions", dest="conditions", default="expert,clean,noise",
                   help="comma list of expert (the teacher on the same seeds), clean, noise (default: all three)")
    add_pool_args(p)
    add_metric_arg(p)
    p.add_argument("--record", type=path_arg, default=None, help="write the victim's clean episodes to this .h5")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --record file (default: refuse)")
    p.add_argument("--json", type=path_arg, default=None, help="also write the summary as JSON")
    p.add_argument("--card", action="store_true",
                   help="write eval.json and the model card README.md into the agent folder")
    add_video_arg(p)
    add_rerun_args(p)


def _add_attack(sub) -> None:
    """attack: one perturbation from a recording."""
    p = sub.add_parser("attack", help="generate a perturbation offline from a recording; print ME / SR")
    add_attack_common(p)
    p.add_argument("--method", "--methods", dest="method", default="uniada",
                   help=f"the attack: {', '.join(FRAME_ATTACK_NAMES)} (default: uniada); --methods is an alias")
    p.add_argument("--out", type=path_arg, required=True, help="the artifact .npz to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out artifact (default: refuse)")
    p.add_argument("--plot", type=path_arg, default=None, help="also write a PNG of the ME and AWS weight traces")
    add_rerun_args(p)


def _add_offline(sub) -> None:
    """offline: every method x clip x run, the paper's tables."""
    p = sub.add_parser("offline", help="all methods x clips x runs: paper-style ME / SR tables and t-tests")
    add_attack_common(p, offline=True)
    p.add_argument("--methods", "--method", dest="methods", default="all",
                   help=f"comma list of {', '.join(FRAME_ATTACK_NAMES)}, or 'all' (default: all); --method is an alias")
    p.add_argument("--runs", type=count, default=5,
                   help="runs per method and clip, seeds seed..seed+runs-1 (default: 5)")
    p.add_argument("--out", dest="out_dir", type=path_arg, default=None,
                   help="tables, figures, rows.jsonl and the artifacts (default: runs/offline/<victim>-<digest of the "
                        "settings, clips by content>)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the report of other settings in --out (default: refuse)")
    add_rerun_args(p)


def _add_compare(sub) -> None:
    """compare: the main job, paired clean / attacked closed-loop episodes."""
    p = sub.add_parser("compare", help="main job: paired clean / attacked closed-loop episodes")
    add_victim_arg(p, default=DEFAULT_VICTIM)
    add_scenario_arg(p)
    p.add_argument("--perturbation", type=path_arg, action="append", default=[],
                   help="universal artifact .npz (repeatable); each joins the conditions as <file stem>")
    p.add_argument("--conditions", dest="methods", default="uniada,noise",
                   help=f"comma list: universal methods generated (or taken from perturbations/) at --eps "
                        f"({', '.join(UNIVERSAL_ATTACK_NAMES)}), online attackers fgsm-online, pa-online, pgd-online "
                        "(PA with enough steps to reach --eps), and the controls noise (= noise-uniform), noise-sign; "
                        "the world attack world (uniada-world: a texture optimised on --surface) and its controls "
                        "world-random, world-grey, its per-scenario ceiling world-oracle (a texture fitted on each "
                        "evaluation seed and judged there), the black-box painted-lines search lines-search (Boloor "
                        "et al.; its own lines surface); clean always runs (default: uniada,noise); --methods is an "
                        "alias")
    p.add_argument("--artifacts", type=inputs.parser(inputs.COMPARE_ARTIFACTS), default=1,
                   help="artifacts per generated universal method, each made from another clip of the victim's "
                        "driving (seeds 50000, 75001, 75002, ...): conditions uniada@2, uniada@2#2, ... and the "
                        "spread of their failures (default: 1; uniada-cl makes one)")
    p.add_argument("--eps", type=levels, default=2.0,
                   help="L-inf bound of online attackers, noise and generated artifacts [pixel levels out of 255] "
                        "(default: 2)")
    p.add_argument("--episodes", type=count, default=20, help="paired episodes per condition (default: 20)")
    p.add_argument("--seed", type=seed, default=EVAL_SEED, help=f"first episode seed (default: {EVAL_SEED})")
    add_pool_args(p)
    add_metric_arg(p)
    p.add_argument("--allow-transfer", action="store_true", help="inject an artifact made for another victim")
    add_direction_args(p)
    add_hyper_args(p)
    p.add_argument("--surface", default=None, metavar="KIND:KEY=VALUE,...",
                   help="the world surface of the world conditions, keys as a scenario's [[surface]] table (e.g. "
                        "road-patch:ahead=50,length=10,width=3.5; billboard:ahead=60,width=6,height=3; "
                        "lines:ahead=40,width=0.5,lines=3,gap=2,angle=30); default: "
                        "road-patch:ahead=50,length=10,width=3.5,lateral=2 (one lane by 10 m, centred on the right "
                        "marking of the ego's lane)")
    p.add_argument("--texture", type=path_arg, default=None,
                   help="a world-texture .npz to inject as the world condition (its own surface) instead of "
                        "optimising one")
    p.add_argument("--world-param", action="append", default=[], metavar="KEY=VALUE",
                   help=f"uniada-world hyperparameters ({', '.join(WORLD_ATTACK_KEYS)}; objectives=steer is "
                        f"DeepBillboard's objective) and its rounds ({', '.join(WORLD_ROUND_KEYS)}); the lines "
                        "search's queries, query_seeds; repeatable")
    p.add_argument("--out", dest="out_dir", type=path_arg, default=None,
                   help="default: runs/compare/<victim>-<scenario>-eps<eps>-n<episodes>-s<seed>-<digest of the "
                        "settings>; a folder holding the report of other settings is refused")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the report of other settings in --out (default: refuse)")
    add_video_arg(p)
    add_rerun_args(p)


def _add_sweep(sub) -> None:
    """sweep: the frontier grid (eps, or a world surface's area)."""
    from uniada_sim.commands.sweep_grid import FULL_METHODS, FULL_VICTIMS

    p = sub.add_parser("sweep", help="the frontier: failure rate vs eps for victims x methods, offline ME beside it")
    p.add_argument("--victim", dest="victims", default=None,
                   help="comma list of victim specs (default: highway-pilotnet; with --full: " + ",".join(FULL_VICTIMS)
                        + ")")
    p.add_argument("--conditions", dest="methods", default=None, help="comma list of universal attacks, fgsm-online, pa-online, "
                   "pgd-online, noise, noise-sign (default: uniada,fgsm-online,noise; with --full: " + ",".join(FULL_METHODS) + ")")
    p.add_argument("--eps", default=None, help="comma list of eps [pixel levels out of 255] (default: 2,4,8; with "
                   "--full: 0.5,1,2,4,8)")
    p.add_argument("--episodes", type=count, default=None, help="paired episodes per cell (default: 10; --full: 50)")
    p.add_argument("--full", action="store_true", help="the grid meant for a cluster (use --backend ray)")
    p.add_argument("--artifacts", type=artifacts_per_cell, default=None,
                   help="perturbations per universal cell, each made from another clip of the victim's driving; a "
                        "cell pools them and gives each one's failures (default: 3; uniada-cl makes one)")
    p.add_argument("--seed", type=seed, default=EVAL_SEED, help=f"first evaluation seed (default: {EVAL_SEED})")
    add_scenario_arg(p)
    add_pool_args(p)
    add_hyper_args(p)
    p.add_argument("--surface", default=None, metavar="KIND:KEY=VALUE,...",
                   help="sweep a world surface's area instead of eps: the road patch or billboard to resize (keys as "
                        "a scenario's [[surface]] table); needs --areas; methods are then uniada-world and its "
                        "random-texture control")
    p.add_argument("--areas", default=None, help="comma list of surface areas [m²] for --surface (e.g. 10,20,35)")
    p.add_argument("--world-param", action="append", default=[], metavar="KEY=VALUE",
                   help="uniada-world hyperparameters and rounds for --surface (as on compare); repeatable")
    p.add_argument("--out", dest="out_dir", type=path_arg, default=None,
                   help="sweep.csv, sweep.md, frontier.png and one resumable folder per victim (default: "
                        "runs/sweep/<victims>-n<episodes>-s<seed>-<digest of the grid>; the world sweep: "
                        "runs/sweep-world/<victims>-n<episodes>-s<seed>-<digest>)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the report of another grid in --out (its matching rows are still reused)")


def _add_bench(sub) -> None:
    """bench: the fixed robustness protocol."""
    from uniada_sim.evaluation.seeds import BENCH_SEED

    p = sub.add_parser("bench", help="a named, versioned robustness protocol: clean, then the worst case over an "
                                     "attack ensemble at eps 2, 4, 8; a robustness card and a leaderboard row",
                       description="One protocol for every victim, never tuned to one: clean driving and the expert, "
                                   "then at eps 2, 4 and 8 levels uniada, uniada-cl, a transfer perturbation (UniAda "
                                   f"made on --surrogate) and fgsm-online / pgd-online, on seeds {BENCH_SEED}.. "
                                   "(standard-v2; standard-v1 had pa-online, 4 steps of 1 level at every eps). "
                                   "The headline is the worst case per episode; a stall counts as a failure; "
                                   "defences are attacked through BPDA / EOT. uniada and transfer get --artifacts "
                                   "perturbations per eps, each from another clip of the driving. At the default 3: "
                                   "29 x --episodes episodes, 12 generations on the victim and 9 on the surrogate "
                                   "(made once per surrogate and reused). On a local pool the generations and the "
                                   "episodes share the workers (an episode waits only for the artifact it injects); "
                                   "the card's timing table says where the time went (generating, driving, idle, "
                                   "per attack). Measured: highway-pilotnet at the default size on 2 cores, 45 min "
                                   "from nothing generated (100 min before the lean step and the shared pool), 22 "
                                   "min when the surrogate's artifacts exist (results/bench-highway-pilotnet*).")
    add_victim_arg(p)
    add_scenario_arg(p)
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, choices=tuple(PROTOCOLS),
                   help=f"the protocol and its version (default: {DEFAULT_PROTOCOL}); the card records it and the "
                        "leaderboard has one table per protocol")
    p.add_argument("--surrogate", default=None, metavar="SPEC",
                   help="the victim the transfer perturbation is made on (default: the first shipped agent, in name "
                        "order, of the same scenario and camera with other weights)")
    p.add_argument("--episodes", type=count, default=20,
                   help="paired episodes per condition (default: 20, the protocol's size; another size is stated on "
                        "the card and the leaderboard)")
    p.add_argument("--artifacts", type=artifacts_per_cell, default=3,
                   help="perturbations of uniada and of transfer per eps, made from disjoint clips of the driving "
                        "(default: 3, the protocol's; uniada-cl makes one; another number is stated on the card)")
    add_pool_args(p)
    p.add_argument("--out", dest="out_dir", type=path_arg, default=None,
                   help="bench.json, bench.md and the resumable episodes.jsonl (default: "
                        "runs/bench/<victim>-n<episodes>-<digest of the settings>)")
    p.add_argument("--publish", action="store_true",
                   help="also write the card into docs/leaderboard/<protocol>/ and regenerate docs/leaderboard.md "
                        "(refused before the run for a victim that is not a shipped agent, or when it would "
                        "replace a card of other weights, another scenario or a larger run)")
    p.add_argument("--overwrite", action="store_true", help="replace the card of other settings in --out, and "
                   "with --publish a published card the new one may not replace otherwise")


def build_parser(description: str = "") -> argparse.ArgumentParser:
    """The ``uniada-sim`` parser: one subparser per command, in the order --help lists them, then
    ``--force`` on every command that writes."""
    parser = argparse.ArgumentParser(prog="uniada-sim", description=description, epilog=VOCABULARY,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_record, _add_train, _add_drive, _add_attack, _add_offline, _add_compare, _add_sweep, _add_bench):
        add(sub)
    for command in sub.choices.values():  # every command that writes takes its output's lock
        if any("--overwrite" in a.option_strings for a in command._actions):
            command.add_argument("--force", action="store_true",
                                 help="take an output lock held by a run on another host (only once that run is "
                                      "known to be gone; a lock of a live run on this host is never taken)")
    return parser
