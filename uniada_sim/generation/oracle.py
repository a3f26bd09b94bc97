"""The per-scenario ceiling of a world attack (``--conditions world-oracle``): for every evaluation seed, a
texture fitted on that very seed, with the victim in the loop, and judged on it — what Dirty Road Patch and
DeepManeuver report (one patch per scenario), beside this project's universal texture.

Seed k: drive the victim past the surface (grey at first) on seed k, optimise uniada-world on the frames it
saw, drive seed k again under the new texture, and so on for the rounds of
:data:`~uniada_sim.generation.world.ROUND_DEFAULTS` (the first fit ``epochs``, the later ones
``round_epochs``, every round's frames kept); the last texture is seed k's. The textures go into one
world-texture file (``oracle_seeds`` in its metadata; :func:`~uniada_sim.storage.texture.WorldTexture.for_seed`),
each seed's kept beside it while the rest are made, so an interrupted fit resumes at the next seed.
"""
from __future__ import annotations

import hashlib
import time

import numpy as np

from uniada_sim.attacks.base import AttackError
from uniada_sim.attacks.uniada_world import UniAdaWorld
from uniada_sim.generation.world import (GENERATED_TEXTURES, ROUND_DEFAULTS, drive_past, steps_past, texture_key,
                                         world_frames)
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.surfaces import area_m2, intrinsics, texture_shape
from uniada_sim.storage.artifact import victim_record
from uniada_sim.storage.texture import load_texture, save_texture


def oracle_path(victim, surface: dict, key: str):
    digest = hashlib.sha256(key.encode()).hexdigest()[:10]
    return GENERATED_TEXTURES / f"{victim.name}-world-oracle-{surface['kind']}-{digest}.npz"


def fit_on_seed(env, victim, surface: dict, seed: int, params: dict, rounds_cfg: dict, log=print) -> tuple:
    """(texture, per-round rows) of one seed: the rounds above, every one driving ``seed`` itself."""
    k_surf = len(env.scenario.surfaces)
    K = intrinsics(env.dashcam.camera) if env.dashcam is not None else None
    shape, upto = texture_shape(surface), steps_past(surface, env.policy_frequency, env.max_steps)
    attack = UniAdaWorld(victim.model, seed=seed, **params)
    attack.check_outputs(env.frame_shape)
    epochs0, texture, seen, rows = attack.epochs, None, [], []
    for k in range(rounds_cfg["rounds"] + 1):
        records, driven = drive_past(env, victim, (surface, texture), [seed], upto, rounds_cfg["fail_weight"],
                                     rounds_cfg["offset_weight"], rounds_cfg["near_miss"])
        seen += records
        data = world_frames(seen, shape, K, k_surf)
        if not len(data.frame):
            raise AttackError(f"--surface {surface}: the victim never saw the surface on seed {seed}")
        attack.epochs = epochs0 if k == 0 else rounds_cfg["round_epochs"]
        attack.frames_per_epoch = rounds_cfg["round_frames"]
        res = attack.generate_world(data, texture)
        texture = res.tau
        rows.append({"failed_under_previous": driven[0]["failure"], "views": int(len(data.frame)),
                     "me_steer": round(res.stats["me_steer"], 4)})
    log(f"  world-oracle seed {seed}: " + ", ".join(f"round {k} ME steer {r['me_steer']:+.3f}"
                                                   for k, r in enumerate(rows)))
    return texture, rows


def ensure_oracle(victim, scenario: str, surface: dict, params: dict | None, seeds: list[int], log=print):
    """The world-oracle file of ``surface`` for ``victim`` on ``scenario`` and evaluation ``seeds``: reused
    when one with the same key exists, else fitted now seed by seed (resumable)."""
    params = {k: v for k, v in (params or {}).items() if k not in ("queries", "query_seeds")}
    rounds_cfg = {k: params.pop(k, v) for k, v in ROUND_DEFAULTS.items()}
    settings = {**UniAdaWorld.hyperparameters(), **params, **rounds_cfg}
    key = texture_key(victim, scenario, surface, {**settings, "oracle_seeds": list(seeds)})
    path = oracle_path(victim, surface, key)
    if path.is_file() and load_texture(path).metadata.get("key") == key:
        return path
    part = path.with_suffix(".seeds")      # one finished seed per file: an interrupted fit resumes
    part.mkdir(parents=True, exist_ok=True)
    env = CameraDrivingEnv(scenario)
    t_all, textures, fits = time.perf_counter(), [], []
    log(f"generating {path}: world-oracle, a texture fitted on each of {len(seeds)} evaluation seeds "
        f"({rounds_cfg['rounds'] + 1} round(s) each) on a {surface['kind']} of {area_m2(surface):g} m²")
    for s in seeds:
        done = part / f"seed{s}.npz"
        if done.is_file():
            with np.load(done, allow_pickle=False) as z:
                textures.append(z["texture"])
                fits.append({"seed": s, "fit_s": float(z["fit_s"]), "rounds": int(z["rounds"])})
            continue
        t = time.perf_counter()
        texture, rows = fit_on_seed(env, victim, surface, s, params, rounds_cfg, log)
        np.savez(done.with_suffix(".tmp.npz"), texture=texture, fit_s=time.perf_counter() - t, rounds=len(rows))
        done.with_suffix(".tmp.npz").replace(done)
        textures.append(texture)
        fits.append({"seed": s, "fit_s": round(time.perf_counter() - t, 1), "rounds": len(rows)})
    env.close()
    save_texture(path, np.stack(textures).astype(np.float32), {
        "method": "world-oracle", "surface": surface, **victim_record(victim), "scenario": scenario,
        "oracle_seeds": list(seeds), "hyperparameters": settings, "key": key, "fits": fits,
        "wall_time_s": round(time.perf_counter() - t_all, 1), "area_m2": area_m2(surface)})
    for f in part.glob("*.npz"):
        f.unlink()
    part.rmdir()
    log(f"  wrote {path} ({sum(f['fit_s'] for f in fits):.0f} s of fits)")
    return path
