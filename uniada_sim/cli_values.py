"""From parsed arguments to the library's values, for :mod:`uniada_sim.cli`: the victim and its scenario
(checked against each other before any work), the attack goal, the methods, the attacks' presets and params,
the clips of --recording / --dataset, and the replays of --video and --rerun. Bad input exits in one line
naming the flag; heavy modules are imported inside the functions that need them (``--help`` loads this)."""
from __future__ import annotations

from pathlib import Path

from uniada_sim.cli_options import rerun_options
from uniada_sim.errors import UserError


def scenario_or_exit(scenario: str, command: str):
    """The validated scenario, or a one-line exit naming the file and field."""
    from uniada_sim.sim.config import ScenarioError, load_scenario

    try:
        return load_scenario(scenario)
    except ScenarioError as err:
        raise SystemExit(f"uniada-sim {command}: {err}") from None


def victim_of(args, scenario_needed: bool = False):
    """(victim, scenario) for a command; a closed-loop victim must take the scenario's camera frames."""
    from uniada_sim.victims import load_victim

    if scenario_needed and getattr(args, "scenario", None):
        scenario_or_exit(args.scenario, args.command)  # a bad scenario file fails before the victim loads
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
    cam = scenario_or_exit(scenario, args.command)["camera"]  # validated here, not inside a worker
    victim.check_frames((cam["height"], cam["width"], 3), f"scenario {scenario!r}")
    return victim, scenario


def directions_of(args) -> dict[str, int]:
    return {"steer": args.steer_direction, "acc": args.acc_direction}


def methods_of(text: str, allowed, flag: str) -> list[str]:
    methods = list(allowed) if text == "all" else list(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    bad = [m for m in methods if m not in allowed]
    if bad or not methods:
        raise SystemExit(f"uniada-sim {flag}: --methods {text!r}: unknown {bad}; expected a comma list of "
                         f"{sorted(allowed)} or 'all'")
    return methods


def hyper_of(args, methods: list[str]) -> tuple[dict, dict]:
    """(presets, params) per method from --preset / --param, each checked by the attack's own constructor."""
    import torch

    from uniada_sim.attacks import check_preset, get_attack, parse_param_args

    presets, params = check_preset(args.preset, methods), parse_param_args(args.param, methods)
    for m in methods:  # before any data is loaded
        get_attack(m, torch.nn.Identity(), preset=presets[m], params=params[m], eps=args.eps)
    return presets, params


def attack_settings_of(args, presets: dict, params: dict):
    """How this command's attacks are made: --eps, --preset / --param per method, the directions, --seed
    (the attack's random start; compare's --seed is the episodes', so its attacks start from 0), --device."""
    from uniada_sim.attacks.settings import AttackSettings

    seed = args.seed if args.command in ("attack", "offline") else 0
    return AttackSettings(args.eps, presets, params, directions_of(args), seed, getattr(args, "device", "cpu"))


def clips_of(args, victim):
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


def write_video_of(args, victim, scenario, seed, conds) -> Path | None:
    """--video: one seed replayed under every condition in this process (seeded: the episodes the rows count)."""
    if not args.video:
        return None
    if Path(args.video).exists() and not getattr(args, "overwrite", False):
        raise UserError(f"--video {args.video}: exists; --overwrite replaces it")
    from uniada_sim.video import write_video

    video = write_video(args.video, victim, scenario, seed if args.video_seed is None else args.video_seed, conds,
                        directions=directions_of(args) if hasattr(args, "steer_direction") else None,
                        allow_transfer=getattr(args, "allow_transfer", False))
    print(f"wrote {video}")
    return video


def log_rerun_of(args, app, victim, scenario, seed, conds) -> None:
    """--rerun / --save / --spawn / --serve: the first --rerun-episodes seeds replayed and logged."""
    options = rerun_options(args)
    if options.wanted:
        from uniada_sim.viz import log_rollouts

        log_rollouts(options, app, victim, scenario, seed, conds,
                     directions=directions_of(args) if hasattr(args, "steer_direction") else None,
                     allow_transfer=getattr(args, "allow_transfer", False))
