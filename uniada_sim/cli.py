"""The ``uniada-sim`` command line: each command checks its input, calls one library function of
:mod:`uniada_sim.commands` (or :func:`uniada_sim.policies.train.train`) and prints where it wrote.

Bad input (a file, a field, a flag) is one line naming it, before any long work; a bug is one line
plus a traceback file. The parsers live in :mod:`uniada_sim.cli_options`.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from uniada_sim.errors import UserError
from uniada_sim.cli_options import build_parser, canonical_argv, check_before_work, pool_of, rerun_options
from uniada_sim.evaluation.conditions import ONLINE_MODES
from uniada_sim.evaluation.seeds import EVAL_SEED


def _scenario(scenario: str, command: str):
    """The validated scenario, or a one-line exit naming the file and field."""
    from uniada_sim.sim.config import ScenarioError, load_scenario

    try:
        return load_scenario(scenario)
    except ScenarioError as err:
        raise SystemExit(f"uniada-sim {command}: {err}") from None


def _victim(args, scenario_needed: bool = False):
    """(victim, scenario) for a command; a closed-loop victim must take the scenario's camera frames."""
    from uniada_sim.victims import load_victim

    if scenario_needed and getattr(args, "scenario", None):
        _scenario(args.scenario, args.command)  # a bad scenario file fails before the victim loads
    victim = load_victim(args.victim, device=getattr(args, "device", "cpu"))
    from uniada_sim.victims.precision import requested_precision

    if victim.precision != requested_precision(getattr(args, "device", "cpu")):
        print(f"note: victim {victim.name!r} runs in float32 (its module builds float32 tensors), so its "
              "trajectories are exact only on this CPU and thread count")
    if not scenario_needed:
        return victim, None
    if hasattr(victim.model, "bind_clips"):
        raise SystemExit(f"uniada-sim {args.command}: --victim {args.victim}: its inputs are computed from a whole "
                         "recorded clip (optical flow), so it runs offline only (uniada-sim offline)")
    scenario = getattr(args, "scenario", None) or victim.scenario
    if scenario is None:
        raise SystemExit(f"uniada-sim {args.command}: --scenario: victim {victim.name!r} names no scenario of its own; "
                         "give --scenario NAME (envs/<NAME>.toml)")
    cam = _scenario(scenario, args.command)["camera"]  # validated here, not inside a worker
    victim.check_frames((cam["height"], cam["width"], 3), f"scenario {scenario!r}")
    return victim, scenario


def _directions(args) -> dict[str, int]:
    return {"steer": args.steer_direction, "acc": args.acc_direction}


def _methods(text: str, allowed, flag: str) -> list[str]:
    methods = list(allowed) if text == "all" else list(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    bad = [m for m in methods if m not in allowed]
    if bad or not methods:
        raise SystemExit(f"uniada-sim {flag}: --methods {text!r}: unknown {bad}; expected a comma list of "
                         f"{sorted(allowed)} or 'all'")
    return methods


def _hyper(args, methods: list[str]) -> tuple[dict, dict]:
    """(presets, params) per method from --preset / --param, each checked by the attack's own constructor."""
    import torch

    from uniada_sim.attacks import check_preset, get_attack, parse_param_args

    presets, params = check_preset(args.preset, methods), parse_param_args(args.param, methods)
    for m in methods:  # before any data is loaded
        get_attack(m, torch.nn.Identity(), preset=presets[m], params=params[m], eps=args.eps)
    return presets, params


def _attack_settings(args, presets: dict, params: dict):
    """How this command's attacks are made: --eps, --preset / --param per method, the directions, --seed
    (the attack's random start; compare's --seed is the episodes', so its attacks start from 0), --device."""
    from uniada_sim.attacks.settings import AttackSettings

    seed = args.seed if args.command in ("attack", "offline") else 0
    return AttackSettings(args.eps, presets, params, _directions(args), seed, getattr(args, "device", "cpu"))


def _clips(args, victim):
    """The clips of --recording / --dataset for a victim, side inputs bound, probed with one forward pass."""
    from uniada_sim.evaluation.offline import bind_clips, dataset_clips, recording_clips

    try:
        clips = dataset_clips(args.dataset, args.clip_len) if getattr(args, "dataset", None) else \
            recording_clips(args.recording, args.clips, args.clip_len)
    except ValueError as err:  # a loader's message names the file and what it expected
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None
    for c in clips:
        victim.check_frames(c.frames.shape[1:], c.source)
    clips = bind_clips(victim.model, clips)
    victim.probe(clips[0].frames, clips[0].measurements(victim.model), clips[0].source)
    return clips


def _video(args, victim, scenario, seed, conds) -> Path | None:
    """--video: one seed replayed under every condition in this process (seeded: the episodes the rows count)."""
    if not args.video:
        return None
    if Path(args.video).exists() and not getattr(args, "overwrite", False):
        raise UserError(f"--video {args.video}: exists; --overwrite replaces it")
    from uniada_sim.video import write_video

    video = write_video(args.video, victim, scenario, seed if args.video_seed is None else args.video_seed, conds,
                        directions=_directions(args) if hasattr(args, "steer_direction") else None,
                        allow_transfer=getattr(args, "allow_transfer", False))
    print(f"wrote {video}")
    return video


def _rerun(args, app, victim, scenario, seed, conds) -> None:
    """--rerun / --save / --spawn / --serve: the first --rerun-episodes seeds replayed and logged."""
    options = rerun_options(args)
    if options.wanted:
        from uniada_sim.viz import log_rollouts

        log_rollouts(options, app, victim, scenario, seed, conds,
                     directions=_directions(args) if hasattr(args, "steer_direction") else None,
                     allow_transfer=getattr(args, "allow_transfer", False))


def cmd_record(args) -> int:
    from uniada_sim.commands.record import record
    from uniada_sim.viz import close_stream, open_stream, rollout_logger

    _scenario(args.scenario, "record")
    options = rerun_options(args)
    n = min(args.episodes, options.episodes)
    stream = open_stream(options, "record", [f"seed{args.seed + i}/expert" for i in range(n)])
    record(args.scenario, args.episodes, args.seed, args.out, args.noise_std, args.resume, args.overwrite,
           hook_for=lambda i, env, driver: rollout_logger(stream.rec, f"seed{args.seed + i}/expert", env, driver)
           if stream is not None and i < options.episodes else None)
    close_stream(stream)
    return 0


def cmd_train(args) -> int:
    from uniada_sim.cli_options import TRAIN_SKIP, dataclass_from_args
    from uniada_sim.policies.train import train
    from uniada_sim.policies.train_config import TrainConfig

    try:
        cfg = dataclass_from_args(TrainConfig, args, TRAIN_SKIP)
    except ValueError as err:  # ExpertConfig checks its times and distances
        raise SystemExit(f"uniada-sim train: {err}") from None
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


def cmd_drive(args) -> int:
    from uniada_sim import api
    from uniada_sim.commands.drive import DRIVE_CONDITIONS

    conditions = tuple(dict.fromkeys(c.strip() for c in args.conditions.split(",") if c.strip()))
    if set(conditions) - set(DRIVE_CONDITIONS) or not conditions:
        raise SystemExit(f"uniada-sim drive: --conditions {args.conditions!r}: expected a comma list of "
                         "expert, clean, noise")
    victim, scenario = _victim(args, scenario_needed=True)
    seed = EVAL_SEED if args.seed is None else args.seed
    api.drive(victim, scenario, conditions, args.episodes, seed, args.noise, args.workers, args.backend, args.record,
              args.json, args.card, args.overwrite, verbose=True, metrics=args.metric)
    from uniada_sim.evaluation.conditions import Condition

    shown = [Condition("clean", "clean")] + ([Condition("noise", "noise-uniform", eps=args.noise)]
                                             if "noise" in conditions else [])
    _video(args, victim, scenario, seed, shown)
    _rerun(args, "drive", victim, scenario, seed, shown)
    return 0


def cmd_attack(args) -> int:
    from uniada_sim.attacks import ATTACKS
    from uniada_sim.commands.attack import attack

    method = args.method
    if method not in ATTACKS:
        raise SystemExit(f"uniada-sim attack: --method {method!r}: expected one of {sorted(ATTACKS)}")
    if ATTACKS[method].closed_loop:
        raise SystemExit(f"uniada-sim attack: --method {method}: it drives the victim between rounds, so it is "
                         f"generated by compare / sweep (--conditions / --methods {method}), not from a recording")
    presets, params = _hyper(args, [method])
    if args.plot is not None:
        from uniada_sim.attacks.uniada import UniAda

        traced = sorted(n for n, c in ATTACKS.items() if issubclass(c, UniAda) and not c.closed_loop)
        if not issubclass(ATTACKS[method], UniAda):
            raise SystemExit(f"uniada-sim attack: --plot {args.plot}: {method} keeps no ME / AWS weight traces to "
                             f"plot (these do: {', '.join(traced)}); drop --plot")
    if args.clips != 1:
        raise SystemExit(f"uniada-sim attack: --clips {args.clips}: attack makes one perturbation from one clip "
                         "(episode 0); offline runs several")
    victim, _ = _victim(args)
    clip = _clips(args, victim)[0]
    result = attack(victim, clip, method, _attack_settings(args, presets, params), args.out,
                    recording=args.recording, plot=args.plot)
    from uniada_sim.viz import close_stream, log_attack_search, open_stream

    stream = open_stream(rerun_options(args), "attack")
    if stream is not None:
        log_attack_search(stream.rec, victim.model, clip, result, args.eps, victim.units)
        close_stream(stream)
    return 0


def cmd_offline(args) -> int:
    from uniada_sim.attacks import ATTACKS
    from uniada_sim.commands.offline import offline

    named = [m.strip() for m in args.methods.split(",")]
    for m in named:
        if m in ATTACKS and ATTACKS[m].closed_loop:
            raise SystemExit(f"uniada-sim offline: --methods {m}: it drives the victim between rounds, so it is "
                             f"generated by compare / sweep (--conditions / --methods {m}), not from a recording")
    methods = _methods(args.methods, {k: v for k, v in ATTACKS.items() if not v.closed_loop}, "offline")
    presets, params = _hyper(args, methods)
    if args.dataset and args.recording:
        raise SystemExit("uniada-sim offline: --dataset and --recording both give the clips: choose one "
                         "(recording:PATH is a dataset prefix too)")
    if not (args.dataset or args.recording):
        raise SystemExit("uniada-sim offline: no data: give --recording FILE.h5 or --dataset PREFIX:PATH")
    victim, _ = _victim(args)
    clips = _clips(args, victim)
    rows, _ = offline(victim, clips, methods, _attack_settings(args, presets, params), args.runs,
                      out_dir=args.out_dir, overwrite=args.overwrite)
    first = next((r for r in rows if r["method"] == "uniada" and r.get("artifact")), None)
    from uniada_sim.viz import close_stream, log_attack_search, open_stream

    stream = open_stream(rerun_options(args), "offline") if first is not None else None
    if stream is not None:  # the first UniAda run's search and predictions
        from uniada_sim.attacks import AttackResult
        from uniada_sim.storage.artifact import load_perturbation

        pert = load_perturbation(first["artifact"], traces=True)
        res = AttackResult("uniada", True, pert.tau, pert.metadata["hyperparameters"], pert.traces)
        log_attack_search(stream.rec, victim.model, next(c for c in clips if c.name == first["clip"]), res,
                          args.eps, victim.units)
        close_stream(stream)
    return 0


def cmd_compare(args) -> int:
    from uniada_sim import api
    from uniada_sim.attacks import ATTACKS
    from uniada_sim.commands.compare import compare_out_dir
    from uniada_sim.commands.conditions import check_directions, compare_conditions

    methods = list(dict.fromkeys(m.strip() for m in args.methods.split(",") if m.strip()))
    if not methods:
        raise SystemExit(f"uniada-sim compare: --conditions {args.methods!r}: expected a comma list of conditions, "
                         "e.g. uniada,noise")
    generated = [m for m in methods if m in ATTACKS and ATTACKS[m].universal]
    if not generated and (args.preset or args.param):
        raise SystemExit("uniada-sim compare: --preset / --param set the universal attacks generated on the spot; "
                         f"--conditions {args.methods!r} names none")
    presets, params = _hyper(args, generated) if generated else ({}, {})
    victim, scenario = _victim(args, scenario_needed=True)
    directions = _directions(args)
    surface = world_params = None
    world = [m for m in methods if m.startswith("world") or m == "lines-search"]
    if world or args.surface or args.texture or args.world_param:
        from uniada_sim.generation.world import parse_world_params
        from uniada_sim.sim.config import parse_surface_option

        if not world:
            raise SystemExit("uniada-sim compare: --surface / --texture / --world-param set the world conditions; "
                             f"--conditions {args.methods!r} names none (world, world-random, world-grey, lines-search)")
        if args.surface is not None and not args.surface.strip():
            raise SystemExit("uniada-sim compare: --surface '': expected KIND:KEY=VALUE,... (leave the flag out for "
                             "the default road patch)")
        surface = parse_surface_option(args.surface) if args.surface else None
        if surface is not None:  # a lane the road does not have, or too many pixels: now, in one line
            from uniada_sim.sim.config import check_surface_budget, load_scenario

            check_surface_budget(f"--surface {args.surface!r}", [surface],
                                 load_scenario(scenario).values.get("traffic", {}).get("lanes_count"))
        world_params = parse_world_params(args.world_param)
    conditions = compare_conditions(victim, scenario, args.perturbation, methods,
                                    _attack_settings(args, presets, params), allow_transfer=args.allow_transfer,
                                    seed=args.seed, episodes=args.episodes, surface=surface, texture=args.texture,
                                    world_params=world_params, artifacts=args.artifacts, pool=pool_of(args))
    check_directions(conditions, directions, args.allow_transfer)  # before the video, the folder, the episodes
    metrics = tuple(dict.fromkeys(args.metric))
    out_dir = args.out_dir or compare_out_dir(victim, scenario, args.eps, conditions, directions, args.episodes,
                                              args.seed, args.allow_transfer, metrics=metrics)
    video = _video(args, victim, scenario, args.seed, conditions)
    api.compare(victim, scenario, eps=args.eps, episodes=args.episodes, seed=args.seed, out=out_dir, workers=args.workers,
                backend=args.backend, directions=directions, allow_transfer=args.allow_transfer, overwrite=args.overwrite,
                video=video, verbose=True, metrics=metrics, _conditions=conditions)
    _rerun(args, "compare", victim, scenario, args.seed, conditions)
    return 0


def cmd_sweep(args) -> int:
    from argparse import Namespace

    from uniada_sim.commands import sweep as sw

    if args.surface or args.areas or args.world_param:
        return _world_sweep(args)
    specs, methods, eps, episodes = sw.grid(args.victims, args.methods, args.eps, args.episodes, args.full)
    universal = [m for m in methods if m not in ONLINE_MODES]
    presets, params = _hyper(Namespace(**{**vars(args), "eps": max(eps)}), universal) if universal else ({}, {})
    victims = [_victim(Namespace(**{**vars(args), "victim": s}), scenario_needed=True)[0] for s in specs]
    sw.sweep(victims, methods, eps, episodes, out_dir=args.out_dir, seed=args.seed, scenario=args.scenario,
             pool=pool_of(args), presets=presets, params=params, overwrite=args.overwrite, artifacts=args.artifacts or 3)
    return 0


def _world_sweep(args) -> int:
    """``sweep --surface ... --areas ...``: failures against the surface's area."""
    from argparse import Namespace

    from uniada_sim.generation.world import parse_world_params
    from uniada_sim.commands.world_sweep import world_sweep
    from uniada_sim.sim.config import parse_surface_option

    if not (args.surface and args.areas):
        raise SystemExit("uniada-sim sweep: --surface and --areas go together (the surface to resize and its areas "
                         "in m², e.g. --surface road-patch:ahead=50,length=10,width=3.5 --areas 10,20,35)")
    if args.methods or args.eps or args.full or args.artifacts is not None:
        raise SystemExit("uniada-sim sweep: --surface sweeps uniada-world and its random control over --areas; "
                         "--conditions / --eps / --full / --artifacts belong to the eps sweep")
    try:
        areas = [float(a) for a in args.areas.split(",") if a.strip()]
    except ValueError:
        raise SystemExit(f"uniada-sim sweep: --areas {args.areas!r}: expected a comma list of areas in m²") from None
    if not areas or any(not (0 < a <= 3000) for a in areas):
        raise SystemExit(f"uniada-sim sweep: --areas {args.areas!r}: expected areas in (0, 3000] m²")
    surface = parse_surface_option(args.surface)
    params = parse_world_params(args.world_param)
    specs = [s.strip() for s in (args.victims or "highway-dashcam-pilotnet").split(",") if s.strip()]
    victims = [_victim(Namespace(**{**vars(args), "victim": s}), scenario_needed=True)[0] for s in specs]
    world_sweep(victims, surface, areas, args.episodes or 10, out_dir=args.out_dir, seed=args.seed,
                scenario=args.scenario, pool=pool_of(args), world_params=params, overwrite=args.overwrite)
    return 0


def cmd_bench(args) -> int:
    from uniada_sim import api

    victim, scenario = _victim(args, scenario_needed=True)
    if args.surrogate:
        from argparse import Namespace

        _victim(Namespace(**{**vars(args), "victim": args.surrogate}), scenario_needed=True)  # a bad spec: now
    api.bench(victim, scenario, args.surrogate, args.episodes, args.out_dir, args.workers, args.backend,
              publish=args.publish, overwrite=args.overwrite, verbose=True, artifacts=args.artifacts,
              protocol=args.protocol)
    return 0


COMMANDS = {"record": cmd_record, "train": cmd_train, "drive": cmd_drive, "attack": cmd_attack,
            "offline": cmd_offline, "compare": cmd_compare, "sweep": cmd_sweep, "bench": cmd_bench}


def run(args) -> int:
    """Run a parsed command; bad input (the domains' own errors) becomes one line naming the command."""
    from uniada_sim.errors import UserError

    try:
        return COMMANDS[args.command](args)
    except UserError as err:
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None


DESCRIPTION = ("A closed-loop test bed for adversarial attacks on end-to-end driving policies:\n"
               "drive a victim, attack it offline or while it drives, and compare failure rates with intervals.")


def _threads(command: str) -> None:
    """``UNIADA_SIM_THREADS=N``: torch threads of the work done in this process (generation, offline attacks);
    episode workers always run 1 thread each. Unset: 1, except for ``train`` (torch's default, the cores).
    Measured (benchmarks/threads.py, UniAda on 60 frames, 2 cores): 2 threads against 1 took 1.05x the wall
    time on an idle host and 4.47x beside two busy processes, where OpenMP's waiting threads burn 6.7x the CPU."""
    value = os.environ.get("UNIADA_SIM_THREADS", "").strip()
    if not value:
        if command != "train":
            import torch

            torch.set_num_threads(1)
        return
    if not value.isdecimal() or not value.isascii() or not 1 <= int(value) <= 1024:
        raise SystemExit(f"uniada-sim: UNIADA_SIM_THREADS={value!r}: expected an integer from 1 to 1024")
    import torch

    torch.set_num_threads(int(value))


def main(argv: list[str] | None = None) -> int:
    words, notes = canonical_argv(list(sys.argv[1:] if argv is None else argv))
    for note in notes:
        print(note, file=sys.stderr)
    args = build_parser(DESCRIPTION).parse_args(words)
    _threads(args.command)
    from uniada_sim.atomic import OutputLock

    OutputLock.force = bool(getattr(args, "force", False))  # per command: a later call in this process starts over
    if argv is not None:  # called from Python (tests): errors propagate
        check_before_work(args)
        return run(args)
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)  # the console script kept Ctrl-C quiet until here
    try:
        check_before_work(args)
        return run(args)
    except KeyboardInterrupt as err:  # an Interrupted says what the run kept
        print(f"uniada-sim {args.command}: {str(err) or 'interrupted'}", file=sys.stderr)
        return 130
    except Exception as err:  # a bug, not bad input: one line, the traceback in a file
        if isinstance(err, OSError) and err.filename is not None:  # a path the system refuses: the path and why
            name = str(err.filename)
            shown = repr(name[:80] + "...") if len(name) > 80 else repr(name)
            print(f"uniada-sim {args.command}: {shown}: {err.strerror or err}", file=sys.stderr)
            return 1
        import tempfile
        import traceback

        fd, path = tempfile.mkstemp(prefix=f"uniada-sim-{args.command}-", suffix=".log")
        with os.fdopen(fd, "w") as fh:
            traceback.print_exc(file=fh)
        print(f"uniada-sim {args.command}: internal error: {type(err).__name__}: {err} (traceback in {path})",
              file=sys.stderr)
        return 1
    finally:  # the work is done, or its end reported: a Ctrl-C while the interpreter shuts down (torch's exit
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # handlers) changes nothing and must print no traceback


if __name__ == "__main__":
    sys.exit(main())
