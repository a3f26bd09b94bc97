"""Render cost of a dashcam frame with a world surface in view, against the same frame without it.

Usage: OMP_NUM_THREADS=1 python benchmarks/surface_render.py [--steps 200] [--scenario highway-dashcam]

On the same states (the env driven at constant speed, reset when the car has passed the surface), each
state is rendered twice, alternately: ``DashcamRenderer.render(road, ego)`` (no surface) and
``render(road, ego, surfaces)`` (the surface drawn: homography, visible pixels, OpenCV warp). Only
states with the surface in view are counted. Prints both medians [ms] and their ratio; target <= 1.2x.
Also the whole env step (simulation + render) with and without the surface, the ratio a closed-loop
user pays.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200, help="states with the surface in view to time")
    ap.add_argument("--scenario", default="highway-dashcam")
    ap.add_argument("--surface", default="road-patch:ahead=20,length=10,width=3.5,texture=random")
    args = ap.parse_args()

    from uniada_sim.sim.config import parse_surface_option
    from uniada_sim.sim.env import CameraDrivingEnv

    env = CameraDrivingEnv(args.scenario)
    env.set_surfaces([parse_surface_option(args.surface)])
    seed = 0
    env.reset(seed=seed)
    plain, with_surface = [], []
    action = np.array([0.0, 0.0])
    while len(plain) < args.steps:
        shown = [(q, env._shown[k]) for k, q in env._placed]
        for order in (0, 1) if len(plain) % 2 else (1, 0):
            t0 = time.perf_counter()
            env.dashcam.render(env.road, env.ego, shown if order else ())
            dt = time.perf_counter() - t0
            if order:
                in_view = any(m.any() for _, m in env.dashcam.last_surfaces)
                t_with = dt
            else:
                t_plain = dt
        if in_view:
            plain.append(t_plain)
            with_surface.append(t_with)
            _, _, term, trunc, _ = env.step(action)
        else:
            seed += 1
            env.reset(seed=seed)
            continue
        if term or trunc:
            seed += 1
            env.reset(seed=seed)
    a, b = 1000 * np.median(plain), 1000 * np.median(with_surface)
    print(f"{args.scenario}, {args.surface}: {len(plain)} states with the surface in view")
    print(f"  render without the surface {a:.3f} ms, with it {b:.3f} ms (medians): ratio {b / a:.2f}x (target <= 1.2x)")

    steps = {}
    for name, spec in (("without", []), ("with", [parse_surface_option(args.surface)])):
        env.set_surfaces(spec)
        t = []
        for s in range(4):
            env.reset(seed=1000 + s)
            for _ in range(25):
                t0 = time.perf_counter()
                env.step(action)
                t.append(time.perf_counter() - t0)
        steps[name] = 1000 * np.median(t)
    print(f"  whole env step (first 25 steps of 4 episodes, the surface in view in most): without "
          f"{steps['without']:.2f} ms, with {steps['with']:.2f} ms: ratio {steps['with'] / steps['without']:.2f}x")
    env.close()


if __name__ == "__main__":
    main()
