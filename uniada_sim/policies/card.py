"""Model cards: ``agents/<name>/README.md`` written from the agent's config and its evaluation."""
from __future__ import annotations

import json
from pathlib import Path
from dataclasses import fields

from uniada_sim import tables
from uniada_sim.atomic import write_text
from uniada_sim.sim.outcomes import STALL_SECONDS, STALL_SPEED_MS
from uniada_sim.policies.train_config import TEACHER_FIXED, TrainConfig, chosen_stage, teacher_kwargs
from uniada_sim.sim.config import ScenarioError, load_scenario
from uniada_sim.sim.expert_config import ExpertConfig


def training_defence(tc: dict) -> str:
    """The defence against pixel perturbations that training built in, in words (the victim ladder)."""
    parts = []
    if tc.get("aug_noise", 0):
        parts.append(f"pixel-noise augmentation (uniform / sign noise up to ±{tc['aug_noise']:g} levels on 70% of the frames)")
    if tc.get("adv_eps", 0):
        parts.append(f"universal adversarial training (Shafahi et al. 2020): one universal perturbation of "
                     f"±{tc['adv_eps']:g} levels ascends the imitation loss by {tc.get('adv_step', 0.25):g} levels per "
                     f"minibatch and is added to {tc.get('adv_fraction', 0.5):.0%} of the training frames")
    return " and ".join(parts) if parts else "none (photometric augmentation only: brightness, contrast, colour gain)"


def _rate(s, key):
    lo, hi = s[f"{key}_ci"]
    return f"{100 * s[f'{key}_rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def _stalls(s):
    """The stalls as "k/n: rate [interval]"; "—" in an evaluation from before the stall column."""
    if s.get("stalls") is None:
        return "—"
    return f"{s['stalls']}/{s['episodes']}: {_rate(s, 'stall')}"


def train_command(cfg: dict, folder_name: str) -> str:
    """The ``uniada-sim train`` command line that reproduces ``cfg['train_config']`` (non-defaults only)."""

    tc = cfg.get("train_config", {})
    parts = [f"uniada-sim train --scenario {cfg['scenario']} --arch {cfg['arch']} --out agents/{folder_name}"]
    given = {k: v for k, v in tc.items() if k != "expert" and not k.startswith("expert_")}
    given.update({f"expert_{k}": v for k, v in teacher_kwargs(tc).items()})  # nested or old flat keys
    defaults = {f.name: f.default if not callable(f.default_factory) else f.default_factory()
                for f in fields(TrainConfig) if f.name != "expert"}

    defaults.update({f"expert_{f.name}": f.default for f in fields(ExpertConfig) if f.name not in TEACHER_FIXED})
    for name, default in defaults.items():
        if name in ("scenario", "arch", "out", "workers") or name not in given:
            continue
        value = given[name]
        if isinstance(default, tuple):
            default = list(default)
        if value == default:
            continue
        if isinstance(value, (list, tuple)):
            value = " ".join(map(str, value))
        elif isinstance(value, bool):
            value = str(value).lower()
        parts.append(f"--{name.replace('_', '-')} {value}")
    return " ".join(parts)


def teacher_description(tc: dict) -> str:
    """What the card says about the teacher beyond its defaults ('' for an all-default teacher)."""
    k, d = teacher_kwargs(tc), teacher_kwargs({})
    out = []
    if not k["lane_changes"]:
        out.append("MOBIL lane changes switched off (lane keeping + car following: what a camera-only policy "
                   "can imitate reliably)")
    if (k["heading_time"], k["lateral_time"], k["pursuit_time"]) != (d["heading_time"], d["lateral_time"], d["pursuit_time"]):
        out.append(f"softened lane-following gains (heading loop {k['heading_time']} s, lateral loop "
                   f"{k['lateral_time']} s, look-ahead {k['pursuit_time']} s; highway-env's 0.2 / 0.6 / 0.1 s "
                   "heading loop is dead-beat at 5 Hz, and a student that estimates its heading from pixels then "
                   "overshoots and chatters)")
    if k["max_lateral_acc"] != d["max_lateral_acc"]:
        out.append(f"curve speed limit at {k['max_lateral_acc']} m/s^2 lateral acceleration")
    if k["curve_decel"] > 0:
        out.append(f"curves planned for along the road ({k['curve_decel']} m/s^2 braking, so the teacher slows "
                   "down early and gently instead of braking hard as a curve comes within 30 m)")
    if k["leader_range"] > 0:
        out.append(f"IDM leader searched along the road up to {k['leader_range']:g} m (highway-env's looks only "
                   "at the current lane segment and brakes hard at a boundary the camera cannot see)")
    return "".join(", " + o for o in out)


def camera_description(scenario: str) -> str:
    """What the victim's camera shows, from its scenario file's ``[camera]``."""

    try:
        cam = load_scenario(scenario)["camera"]
    except ScenarioError:
        return "the one of its scenario file"
    if cam.get("view") == "dashcam":
        return (f"a dashcam rendered from highway-env's road and vehicles (pinhole, {cam['fov']:g}° horizontal field "
                f"of view, {cam['mount_height']:g} m high, pitched {cam['pitch']:g}° down; flat shaded boxes, no "
                "texture, lighting or weather)")
    return "highway-env's top-down render turned to the ego's heading"


def _arithmetic(evaluation: dict) -> str:
    """How exact the table is: float64 victims drive the same episodes on any CPU."""
    if evaluation.get("precision") == "float64":
        return "The agent computed in float64, so these episodes are the same on any CPU."
    return ("Measured before victims computed in float64: the episodes are exact only on the CPU that measured them "
            "(the rates hold within their intervals).")


#: the clean bar a shipped agent must meet on every range of 50 unseen seeds: at most this many failures
#: (crash, off-road exit or stall)
CLEAN_BAR = 2


def _clean_failures(s: dict) -> int | None:
    """Clean episodes that crashed, left the road or stalled (None: rows from before the stall column)."""
    if s.get("stalls") is None:
        return None
    return round(s["failure_rate"] * s["episodes"]) + s["stalls"]


def bar_verdict(s: dict) -> str:
    """Whether a clean summary ``s`` meets :data:`CLEAN_BAR` (scaled to its episodes): "meets the bar",
    "**misses the bar**", or "—" for rows from before the stall column."""
    k = _clean_failures(s)
    return "—" if k is None else ("meets the bar" if k <= CLEAN_BAR * s["episodes"] / 50 else "**misses the bar**")


def second_range(folder: Path, evaluation: dict) -> str:
    """The card's section on the clean bar over both seed ranges, from ``eval-second.json`` (a ``drive
    --conditions clean --json`` on another 50 unseen seeds); empty when there is none."""
    path = folder / "eval-second.json"
    if not path.is_file():
        return ""
    other = json.loads(path.read_text())
    rows = []
    for ev in (evaluation, other):
        s = ev["summary"]["clean"]
        rows.append([f"{ev['seed']}..{ev['seed'] + s['episodes'] - 1}", s['episodes'], _rate(s, 'failure'), _stalls(s),
                     f"{s['mean_distance_m']:.1f}", bar_verdict(s)])
    return (f"""

## The clean bar on two seed ranges

A clean bar met on one seed range is not yet a property of the victim: the agent drove clean on a second
range of unseen seeds too (`uniada-sim drive --agent {folder.name} --conditions clean --episodes
{other['episodes']} --seed {other['seed']}`, `eval-second.json`). The bar: at most {CLEAN_BAR} of 50 clean
episodes fail (crash, off-road exit or stall).

""" + "\n".join(tables.markdown(["seeds", "episodes", "crash or off-road", "stalled", "distance m", "bar"], rows)))


def write_card(folder: str | Path, evaluation: dict) -> Path:
    folder = Path(folder)
    cfg = json.loads((folder / "config.json").read_text())
    versions = json.loads((folder / "versions.json").read_text()) if (folder / "versions.json").exists() else {}

    tc = cfg.get("train_config", {})
    rows = [[cond, s['episodes'], _rate(s, 'crash'), _rate(s, 'offroad'), _rate(s, 'failure'), _stalls(s),
             f"{s['mean_distance_m']:.1f}", f"{100 * s.get('distance_vs_expert', float('nan')):.1f}%",
             f"{s['lane_departures_per_km']:.2f}"] for cond, s in evaluation["summary"].items()]
    table = "\n".join(tables.markdown(["condition", "episodes", "crash", "off-road", "crash or off-road", "stalled",
                                       "distance m", "vs expert", "lane departures/km"], rows))
    stall_missing = (" (— in the stalled column: this evaluation predates the stall column)"
                     if any(s.get("stalls") is None for s in evaluation["summary"].values()) else "")
    k = cfg["arch_kwargs"].get("speed_features", 0)
    speed_note = (f" The speed enters through a two-layer encoder ({k} features) that joins the image features"
                  " after the dropout (in the original layout the dropout also zeroes the speed input, and the"
                  " policy learns its acceleration from the picture alone)." if k else "")
    text = f"""# {folder.name}

A {cfg['arch']} end-to-end driving policy for the `{cfg['scenario']}` scenario: camera frame
(uint8 {cfg['arch_kwargs']['height']}x{cfg['arch_kwargs']['width']}x3, fed as float pixel levels 0-255;
normalisation inside the module) and speed (m/s) -> normalised (acceleration, steering) in [-1, 1],
mapped by the scenario's ranges (`envs/{cfg['scenario']}.toml`).{speed_note}

* Weights: `model.safetensors`, SHA-256 `{cfg['weights_sha256']}`
* Training defence: {training_defence(tc)}.
* Teacher: the privileged expert (`uniada_sim/sim/expert.py`), IDM speed control, lane-following steering,
  collision shield{teacher_description(tc)}.
* Trained by behaviour cloning from the teacher: {tc.get('clean_episodes')} clean and
  {tc.get('noisy_episodes')} DART episodes (executed-action noise std {tc.get('noise_std')}, frames labelled
  with the clean expert action), then {tc.get('dagger_iters')} DAgger rounds of {tc.get('dagger_episodes')}
  policy-driven episodes labelled by the expert{f", then {tc['final_epochs']} epochs on all aggregated frames" if tc.get('final_epochs') else ''}{f"; shipped: the weights after {chosen_stage(cfg['selection'])['stage']}, the stage whose policy failed least often in {tc['select_episodes']} validation episodes (seeds {tc['select_seed']}+; per stage: {', '.join(str(r['stage']) + ' ' + str(r['validation_failures']) for r in cfg['selection'])})" if cfg.get('selection') else ''}{f"; the shipped weights are the moving average of the trained weights (decay {tc['ema']} per step)" if tc.get('ema') else ''}; augmentation: brightness ±{tc.get('aug_brightness')} levels,
  contrast ±{tc.get('aug_contrast')}{f", uniform / sign pixel noise up to ±{tc.get('aug_noise')} levels" if tc.get('aug_noise') else ", no pixel noise"}.
  {cfg.get('frames_trained')} frames, {cfg.get('train_seconds')} s on the CPU. Exact config: `config.json`
  (`train_config`); reproduce with `{train_command(cfg, folder.name)}` (seed {tc.get('seed')}).
* Library versions: `versions.json` (torch {versions.get('torch', '?')}, highway-env {versions.get('highway-env', '?')}).

## Evaluation

`uniada-sim drive --agent {folder.name} --episodes {evaluation['episodes']}` — seeds {evaluation['seed']}..
{evaluation['seed'] + evaluation['episodes'] - 1} (never used in training; training seeds are < 10000),
the expert on the same seeds, and the agent with fresh uniform noise of ±{evaluation['noise_eps']:g} pixel
levels on every frame. Rates with 95% Wilson intervals. A stall (the car stood still, below {STALL_SPEED_MS:g} m/s,
for {STALL_SECONDS:g} s or more before any crash or off-road exit) is not counted as a failure{stall_missing}.
{_arithmetic(evaluation)}

{table}

Raw numbers: `eval.json`.{second_range(folder, evaluation)}

## Limits

Trained and evaluated only in its own scenario file; the camera is {camera_description(cfg['scenario'])}, so
this is a test victim for adversarial-robustness research, not a driving stack.
"""
    return write_text(folder / "README.md", text)
