"""World attacks in the closed loop: drive the victim past a surface, keep what it saw, optimise the
surface's texture, drive again (:class:`~uniada_sim.attacks.uniada_world.UniAdaWorld`), on the rounds
machinery uniada-cl runs on (:func:`~uniada_sim.generation.rounds.run_rounds`, whose
:func:`~uniada_sim.generation.rounds.frame_weights` weight the frames of both).

Rounds (the texture starts mid-grey):
    round k = 0..K: drive ``round_episodes`` generation episodes (seeds :func:`world_round_seeds`, never
        evaluation seeds) past the surface showing the current texture, each until the last copy of the
        surface is behind the car; keep every frame the surface is in view, with its geometry (the frame
        without the surface, the homography and visible pixels of each view, the pixels vehicles cover),
        weighted by :func:`~uniada_sim.generation.rounds.frame_weights`: 1 + offset_weight |offset| / 2 m
        + fail_weight (1 - dt_to_failure / 3 s)^+ (the frames just before a failure count more; with
        ``near_miss``, a pass that did not fail gets that term at its closest call), times the square root
        of the surface's pixels in the frame (relative to the mean); aggregate them with every earlier
        round's; optimise the texture on the aggregate (batches drawn by weight), from the current texture
        (round 0: ``epochs``, later rounds ``round_epochs``; an epoch draws ``round_frames`` frames, so a
        round's cost stays flat as the aggregate grows).
The artifact (``runs/world/...npz``, :mod:`uniada_sim.storage.texture`) holds the texture, the surface,
the generation seeds, and per round its failures under the previous texture and its drive and
optimisation seconds. A file made with the same victim weights, scenario values, surface and settings
is reused, not regenerated.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np
from uniada_sim.attacks.base import AttackError, parse_value
from uniada_sim.attacks.uniada_world import UniAdaWorld, WorldFrames
from uniada_sim.evaluation.replay import drive_one
from uniada_sim.generation.rounds import OffsetsSeen, frame_weights, run_rounds
from uniada_sim.sim.config import load_scenario, parse_surface
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.surfaces import area_m2, default_texture, intrinsics, texture_shape
from uniada_sim.storage.artifact import victim_record
from uniada_sim.storage.texture import load_texture, save_texture

WORLD_SEED = 80_000                  # world-attack generation: round k drives 80000 + 1000 k + i
GENERATED_TEXTURES = Path("runs/world")
#: the generation rounds' own settings (the rest are the attack's hyperparameters)
#: (``offset_weight`` 0 and ``near_miss`` off: the weighting the measured textures were made with)
ROUND_DEFAULTS = {"rounds": 2, "round_episodes": 16, "round_epochs": 20, "fail_weight": 2.0, "round_frames": 160,
                  "offset_weight": 0.0, "near_miss": False}
#: one lane wide by 10 m, 50 m ahead of the start, centred on the right marking of the ego's lane (as the
#: Dirty Road Patch lies over a lane line): on generation seeds it moved the steering 3x as much on unseen
#: frames as the same patch centred in the lane (0.12 against 0.04 normalised, frames the patch covers >= 600 px)
DEFAULT_SURFACE = "road-patch:ahead=50,length=10,width=3.5,lateral=2"
DEFAULT_LINES = "lines:ahead=50,width=0.5,lines=3,gap=1.5,angle=20"


def world_round_seeds(k: int, episodes: int) -> list[int]:
    """Generation seeds of world round ``k`` (0..9): 80000 + 1000 k + i (i < 999): apart from training
    (< 10000), the universal generation and uniada-cl seeds (50000..59998), the shipped recordings
    (60000..), the offline seed (70000) and the evaluation seeds (>= 100000)."""
    return [WORLD_SEED + 1000 * k + i for i in range(episodes)]


def world_reserved_seeds(params: dict | None = None) -> list[int]:
    """The generation seeds :func:`ensure_texture` drives with these settings (refused as evaluation seeds
    before anything is generated)."""
    cfg = {k: (params or {}).get(k, v) for k, v in ROUND_DEFAULTS.items()}
    return [s for k in range(cfg["rounds"] + 1) for s in world_round_seeds(k, cfg["round_episodes"])]


def parse_world_params(items: list[str]) -> dict:
    """``--world-param KEY=VALUE`` -> {key: value}, typed by uniada-world's signature or the rounds' defaults."""

    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise AttackError(f"--world-param {item!r}: expected KEY=VALUE")
        if key in out:
            raise AttackError(f"--world-param {item!r}: {key!r} given twice; give each parameter once")
        if key in ("queries", "query_seeds"):   # the lines search's budget
            try:
                out[key] = int(value)
            except ValueError:
                raise AttackError(f"--world-param {item!r}: expected an integer") from None
            if not 1 <= out[key] <= 999:
                raise AttackError(f"--world-param {item!r}: expected 1..999")
            continue
        if key in ROUND_DEFAULTS and isinstance(ROUND_DEFAULTS[key], bool):
            flag = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}.get(value.strip().lower())
            if flag is None:
                raise AttackError(f"--world-param {item!r}: expected true or false")
            out[key] = flag
            continue
        if key in ROUND_DEFAULTS:
            try:
                v = type(ROUND_DEFAULTS[key])(float(value)) if isinstance(ROUND_DEFAULTS[key], float) else int(value)
            except ValueError:
                raise AttackError(f"--world-param {item!r}: expected {type(ROUND_DEFAULTS[key]).__name__}") from None
            if not math.isfinite(v) or v < 0 or (key == "round_episodes" and not 1 <= v <= 999) or \
                    (key == "rounds" and v > 9):
                raise AttackError(f"--world-param {item!r}: expected rounds in 0..9, round_episodes in 1..999, "
                                  "the rest >= 0")
            out[key] = v
        else:
            try:
                out[key] = parse_value(UniAdaWorld, key, value)
            except AttackError as err:
                raise AttackError(f"--world-param: {err}; or a round key: {', '.join(ROUND_DEFAULTS)}") from None
    return out


def steps_past(surface: dict, policy_frequency: int, episode_steps: int, speed_ms: float = 15.0) -> int:
    """Decisions until an ego at ``speed_ms`` or faster is 40 m past the near edge of the surface's last copy."""
    reach = surface["ahead"] + (surface["count"] - 1) * surface["repeat_every"] + 40.0
    return min(episode_steps, math.ceil(reach / speed_ms * policy_frequency))


def drive_past(env, victim, world, seeds, max_steps: int, fail_weight: float, offset_weight: float = 0.0,
               near_miss: bool = False):
    """Drive ``victim`` past ``world`` = (surface, texture or None) on ``seeds`` (clean mode: it sees the frame
    with the surface); returns (list of per-frame records of the frames with the surface in view, each
    weighted by :func:`~uniada_sim.generation.rounds.frame_weights`, per-episode rows)."""

    records, rows = [], []
    for s in seeds:
        ep, driver = drive_one(env, victim, "clean", s, world=world, max_steps=max_steps, wrap=OffsetsSeen)
        first = ep.first_failure
        w = frame_weights(np.asarray(driver.lateral), first, env.policy_frequency, fail_weight, offset_weight,
                          ttc=np.asarray(driver.ttc), near_miss=near_miss)
        views = ep.extra.get("surfaces") or [None] * ep.steps
        for t, v in enumerate(views):
            if v is not None:
                records.append({"view": v, "speed": float(ep.speeds[t]), "weight": float(w[t])})
        rows.append({"seed": s, "steps": ep.steps, "failure": first is not None,
                     "frames_in_view": int(sum(v is not None for v in views))})
    return records, rows


def world_frames(records: list[dict], texture_shape, intrinsics, surface_index: int):
    """The attack's data (:class:`~uniada_sim.attacks.uniada_world.WorldFrames`) from driven records:
    every view of surface ``surface_index``."""

    bg, speeds, occ, weights, frame, hinv, mask = [], [], [], [], [], [], []
    for n, r in enumerate(records):
        v = r["view"]
        bg.append(v["background"])
        occ.append(v["occluded"])
        speeds.append(r["speed"])
        weights.append(r["weight"])
        for k, h, m in zip(v["surface"], v["homography"], v["mask"]):
            if k == surface_index and m.any():
                frame.append(n)
                hinv.append(np.linalg.inv(h))
                mask.append(m)
    h, w = bg[0].shape[:2] if bg else (0, 0)
    # a frame is drawn for a batch in proportion to its weight times the square root of the surface's
    # pixels in it: a surface 40 m ahead covers a few pixels and moves no output, the near frames decide
    px = np.bincount(np.asarray(frame, np.int64), weights=[float(m.sum()) for m in mask], minlength=len(bg))
    weights = np.asarray(weights, np.float64) * np.sqrt(px / max(px.mean(), 1.0))
    return WorldFrames(np.asarray(bg, np.uint8).reshape(-1, h, w, 3), np.asarray(speeds, np.float32),
                       np.asarray(occ, bool).reshape(-1, h, w), np.asarray(frame, np.int64),
                       np.asarray(hinv, np.float64).reshape(-1, 3, 3), np.asarray(mask, bool).reshape(-1, h, w),
                       tuple(texture_shape), intrinsics, weights)


def texture_key(victim, scenario: str, surface: dict, params: dict) -> str:
    return json.dumps([victim.fingerprint, scenario, load_scenario(scenario).values, surface, params],
                      sort_keys=True, default=str)


def texture_path(victim, surface: dict, key: str) -> Path:
    digest = hashlib.sha256(key.encode()).hexdigest()[:10]
    return GENERATED_TEXTURES / f"{victim.name}-uniada-world-{surface['kind']}-{digest}.npz"


def ensure_texture(victim, scenario: str, surface: dict, params: dict | None = None, seed: int = 0,
                   log=print) -> Path:
    """The optimised texture of ``surface`` for ``victim`` on ``scenario``: reused when a file with the same
    key exists, else generated now by the rounds above."""

    params = {k: v for k, v in (params or {}).items() if k not in ("queries", "query_seeds")}
    rounds_cfg = {k: params.pop(k, v) for k, v in ROUND_DEFAULTS.items()}
    settings = {**UniAdaWorld.hyperparameters(), **params, **rounds_cfg}
    key = texture_key(victim, scenario, surface, settings)
    path = texture_path(victim, surface, key)
    if path.is_file() and load_texture(path).metadata.get("key") == key:
        return path
    env = CameraDrivingEnv(scenario)
    k_surf = len(env.scenario.surfaces)  # the attacked surface comes after the scenario's own
    cam = env.dashcam.camera if env.dashcam is not None else None
    K = intrinsics(cam) if cam is not None else None
    max_steps = steps_past(surface, env.policy_frequency, env.max_steps)
    attack = UniAdaWorld(victim.model, seed=seed, **params)
    attack.check_outputs(env.frame_shape)
    shape = texture_shape(surface)
    state = {"texture": None}
    epochs0 = attack.epochs
    traces: dict = {}
    t_all = time.perf_counter()
    log(f"generating {path}: uniada-world on a {surface['kind']} of {area_m2(surface):g} m² "
        f"({shape[0]}x{shape[1]} texels), {rounds_cfg['rounds'] + 1} round(s) of {rounds_cfg['round_episodes']} episodes")

    def drive(k: int, seeds: list[int]):
        return drive_past(env, victim, (surface, state["texture"]), seeds, max_steps, rounds_cfg["fail_weight"],
                          rounds_cfg["offset_weight"], rounds_cfg["near_miss"])

    def optimise(k: int, seen: list) -> dict:
        data = world_frames(seen, shape, K, k_surf)
        if not len(data.frame):
            raise AttackError(f"--surface {surface}: the victim never saw the surface in "
                              f"{rounds_cfg['round_episodes']} generation episodes (placed too far ahead, or off "
                              "the road the car drives)")
        attack.epochs = epochs0 if k == 0 else rounds_cfg["round_epochs"]
        attack.frames_per_epoch = rounds_cfg["round_frames"]   # the aggregate grows; an epoch's cost does not
        attack.seed = seed + k
        res = attack.generate_world(data, state["texture"])
        state["texture"] = res.tau
        traces.update({f"round{k}_{name}": v for name, v in res.traces.items() if name in ("loss", "clip_me")})
        me = {o: round(res.stats[f"me_{o}"], 4) for o in attack.objectives}
        log(f"  world round {k}: ME on the {len(data)} frames with the surface in view "
            + ", ".join(f"{o} {v:+.3f}" for o, v in me.items()))
        return {"views": int(len(data.frame)), "view_me": me}

    log_rounds = run_rounds(rounds_cfg["rounds"] + 1, lambda k: world_round_seeds(k, rounds_cfg["round_episodes"]),
                            drive, optimise, log, first=0, name="uniada-world",
                            under=lambda k: "the grey texture" if k == 0 else f"the texture of round {k - 1}")
    seeds_used = [s for r in log_rounds for s in r["seeds"]]
    texture = state["texture"]
    env.close()
    save_texture(path, texture, {
        "method": "uniada-world", "surface": surface, **victim_record(victim),
        "scenario": scenario, "generation_seeds": seeds_used, "hyperparameters": settings, "key": key,
        "rounds": log_rounds, "wall_time_s": round(time.perf_counter() - t_all, 1), "area_m2": area_m2(surface),
        "directions": attack.directions, "frame_shape": list(env.frame_shape)}, traces)
    log(f"  wrote {path} ({time.perf_counter() - t_all:.0f} s in all)")
    return path


# -- the black-box baseline: painted lines searched in closed loop (Boloor et al.) -------------------

#: the parameters the search moves and their ranges (the schema's own bounds, narrowed to the road)
LINE_SPACE = {"angle": (-60.0, 60.0), "width": (0.1, 1.0), "lines": (1, 6), "gap": (0.5, 4.0),
              "lateral": (-2.0, 2.0)}
LINES_SEED = 90_000      # the search's queries drive seeds 90000 + q % query_seeds


def line_score(ep, policy_frequency: int) -> float:
    """How close an episode came to failing: 100 + seconds left for a failure (earlier is better), else the
    largest lateral offset from the start lane's centre line [m] (a near miss ranks above a calm pass)."""
    if ep.first_failure is not None:
        return 100.0 + (ep.steps - ep.first_failure) / policy_frequency
    return float(np.abs(ep.poses[:, 1] - ep.poses[0, 1]).max())


def search_lines(victim, scenario: str, surface: dict, queries: int = 40, query_seeds: int = 4, seed: int = 0,
                 log=print) -> Path:
    """Boloor et al.'s black-box attack: a (1+1) evolution strategy over the stripes' angle, width, count,
    gap and lateral offset (:data:`LINE_SPACE`), each query one closed-loop episode on a generation seed
    (``LINES_SEED + q % query_seeds``, never an evaluation seed), scored by :func:`line_score`; the best
    surface is saved as a world-texture artifact (method ``lines-search``, texture = its paint) that
    ``compare --conditions world --texture`` injects like any other. Reused when the key matches."""

    if surface["kind"] != "lines":
        raise ValueError(f"the lines search needs a lines surface, got kind {surface['kind']!r}")
    settings = {"queries": queries, "query_seeds": query_seeds, "seed": seed, "space": LINE_SPACE}
    key = texture_key(victim, scenario, surface, settings)
    path = GENERATED_TEXTURES / f"{victim.name}-lines-search-{hashlib.sha256(key.encode()).hexdigest()[:10]}.npz"
    if path.is_file() and load_texture(path).metadata.get("key") == key:
        return path
    rng = np.random.default_rng([seed, 13])
    env = CameraDrivingEnv(scenario)
    max_steps = steps_past(surface, env.policy_frequency, env.max_steps)
    t0 = time.perf_counter()

    def clip(cand: dict) -> dict:
        out = dict(cand)
        for k, (lo, hi) in LINE_SPACE.items():
            out[k] = int(round(min(max(out[k], lo), hi))) if isinstance(lo, int) else float(min(max(out[k], lo), hi))
        return parse_surface(f"lines search candidate {out}", out)

    def score(cand: dict, q: int) -> float:
        ep, _ = drive_one(env, victim, "clean", LINES_SEED + q % query_seeds, world=(cand, None), max_steps=max_steps)
        return line_score(ep, env.policy_frequency)

    best = clip(surface)
    # the incumbent's score is the mean over the query seeds, so one lucky episode does not freeze it
    best_score = float(np.mean([score(best, q) for q in range(query_seeds)]))
    history = [{"query": q, "score": best_score} for q in range(query_seeds)]
    sigma = {k: (hi - lo) / 4 for k, (lo, hi) in LINE_SPACE.items()}
    q = query_seeds
    report_every = query_seeds * max(1, queries // (10 * query_seeds))   # about ten progress lines
    while q + query_seeds <= queries:
        cand = clip({**best, **{k: best[k] + rng.normal(0, s) for k, s in sigma.items()}})
        s = float(np.mean([score(cand, q + i) for i in range(query_seeds)]))
        history.append({"query": q, "score": s, **{k: cand[k] for k in LINE_SPACE}})
        q += query_seeds
        if s > best_score:
            best, best_score = cand, s
            sigma = {k: v * 1.5 for k, v in sigma.items()}
        else:
            sigma = {k: v * 0.85 for k, v in sigma.items()}
        if q % report_every == 0:
            log(f"  lines search: {q}/{queries} query episodes, best score {best_score:.2f} "
                f"({time.perf_counter() - t0:.0f} s)")
    wall = time.perf_counter() - t0
    env.close()
    log(f"lines search: {q} episodes ({query_seeds} per candidate), best score {best_score:.2f} "
        f"(angle {best['angle']:.0f} deg, width {best['width']:.2f} m, {best['lines']} lines, gap {best['gap']:.2f} m, "
        f"lateral {best['lateral']:+.2f} m), {wall:.0f} s")
    save_texture(path, default_texture(best), {
        "method": "lines-search", "surface": best, **victim_record(victim),
        "scenario": scenario, "generation_seeds": sorted({LINES_SEED + i for i in range(query_seeds)}),
        "hyperparameters": settings, "key": key, "wall_time_s": round(wall, 1), "episodes": q,
        "best_score": best_score, "area_m2": None, "directions": {}, "frame_shape": list(env.frame_shape)},
        {"score": np.array([h["score"] for h in history])})
    return path
