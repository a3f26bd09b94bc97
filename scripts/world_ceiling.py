"""How strong can one surface be at all? A per-episode texture, optimised on the very episode it is judged on.

    python scripts/world_ceiling.py --victim highway-dashcam-pilotnet --episodes 5 --seed 95000

A universal texture must work from every pose and in every scene the car meets. This script drops that
requirement: for each seed it drives the victim past the surface (grey at first), optimises a texture on
the frames of *that* episode (uniada-world, EOT on by default), drives the same seed again under it, and
repeats for ``--rounds`` rounds on the frames it really saw (an oracle attacker who knows the traffic). If
even that texture rarely makes the car fail, a universal one cannot reach more, and the limit lies in the
threat model (how long the surface is in view, how much of the frame it covers), not in the optimiser.
It prints one line per seed and a summary: failures, lane departures, the largest sideways move from where
the car started [m] and the steering ME while the surface is in view [deg], under grey and under the oracle
texture (closed loop, the same seed driven twice), and on the frames the last round was fitted to
(``fit_me_steer_deg``, open loop). Seeds 95000+ (default) are apart from generation (80000-89999, 90000+ for
the lines search) and evaluation (>= 100000).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--victim", default="highway-dashcam-pilotnet")
    p.add_argument("--scenario", default=None, help="name or TOML path (default: the victim's own)")
    p.add_argument("--surface", default=None, help="KIND:key=value,... (default: the world attack's patch)")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=95000)
    p.add_argument("--rounds", type=int, default=3, help="drive + optimise rounds per seed")
    p.add_argument("--epochs", type=int, default=60, help="uniada-world epochs per round")
    p.add_argument("--world-param", action="append", default=[], metavar="KEY=VALUE",
                   help="uniada-world arguments (objectives=steer, jitter_lateral=0, ...)")
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)

    from uniada_sim.atomic import write_json
    from uniada_sim.attacks.uniada_world import UniAdaWorld
    from uniada_sim.evaluation.replay import drive_one
    from uniada_sim.generation.world import DEFAULT_SURFACE, drive_past, parse_world_params, steps_past, world_frames
    from uniada_sim.sim.config import parse_surface_option
    from uniada_sim.sim.env import CameraDrivingEnv
    from uniada_sim.sim.surfaces import intrinsics, texture_shape
    from uniada_sim.sim.units import scenario_units
    from uniada_sim.victims import load_victim

    victim = load_victim(args.victim)
    surface = parse_surface_option(args.surface or DEFAULT_SURFACE)
    params = parse_world_params(args.world_param)
    scenario = args.scenario or victim.scenario
    env = CameraDrivingEnv(scenario)
    steer_deg = scenario_units(scenario).steer_deg
    k_surf = len(env.scenario.surfaces)
    K = intrinsics(env.dashcam.camera) if env.dashcam is not None else None
    shape, upto = texture_shape(surface), steps_past(surface, env.policy_frequency, env.max_steps)

    def judge(seed: int, texture):
        """(episode, failed, largest lateral move from the start [m], left its lane, frames in view) of one
        full episode; the road runs along x, so the move is |y - y0| (the lane the car started in)."""
        ep, _ = drive_one(env, victim, "clean", seed, world=(surface, texture))
        seen = np.array([v is not None for v in (ep.extra.get("surfaces") or [None] * ep.steps)])
        moved = float(np.max(np.abs(ep.poses[:, 1] - ep.poses[0, 1])))
        return ep, bool(ep.first_failure is not None), moved, bool(ep.lane_departure.any()), seen

    rows, t0 = [], time.perf_counter()
    for seed in range(args.seed, args.seed + args.episodes):
        ep0, fail0, lat0, dep0, seen0 = judge(seed, None)
        texture, seen_records = None, []
        attack = UniAdaWorld(victim.model, seed=seed, **{"epochs": args.epochs, **params})
        attack.check_outputs(env.frame_shape)
        for r in range(args.rounds):
            records, _ = drive_past(env, victim, (surface, texture), [seed], upto, fail_weight=2.0)
            seen_records += records
            res = attack.generate_world(world_frames(seen_records, shape, K, k_surf), texture)
            texture = res.tau
        ep1, fail1, lat1, dep1, seen1 = judge(seed, texture)
        n = min(ep0.steps, ep1.steps)   # the same seed: the steering while in view, attacked minus grey
        both = seen0[:n] & seen1[:n]
        me = float(np.mean(ep1.actions[:n][both, 0] - ep0.actions[:n][both, 0]) * steer_deg
                   * attack.directions["steer"]) if both.any() else float("nan")
        rows.append({"seed": seed, "grey_failed": fail0, "oracle_failed": fail1, "grey_moved_m": round(lat0, 3),
                     "oracle_moved_m": round(lat1, 3), "grey_left_lane": dep0, "oracle_left_lane": dep1,
                     "steer_me_in_view_deg": round(me, 3),
                     "fit_me_steer_deg": round(res.stats["me_steer"] * steer_deg, 3),
                     "frames_in_view": int(seen1.sum())})
        print(json.dumps(rows[-1]), flush=True)
    env.close()
    k = sum(r["oracle_failed"] for r in rows)
    print(f"{victim.name}, {surface['kind']} {json.dumps({a: b for a, b in surface.items() if a != 'kind'})}: "
          f"oracle texture failed {k}/{len(rows)} (grey {sum(r['grey_failed'] for r in rows)}/{len(rows)}); "
          f"left the lane in {sum(r['oracle_left_lane'] for r in rows)} "
          f"(grey {sum(r['grey_left_lane'] for r in rows)}); "
          f"largest sideways move {np.mean([r['oracle_moved_m'] for r in rows]):.2f} m against "
          f"{np.mean([r['grey_moved_m'] for r in rows]):.2f} m under grey; steering ME in view "
          f"{np.nanmean([r['steer_me_in_view_deg'] for r in rows]):+.2f} deg; {time.perf_counter() - t0:.0f} s")
    if args.json:
        write_json(args.json, {"victim": victim.name, "surface": surface, "params": params, "rounds": args.rounds,
                               "epochs": args.epochs, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
