"""Camera env vs bare highway-env with rgb rendering: steps/s on the same scenario and seeds.

Usage: python benchmarks/env_overhead.py [--scenario highway] [--steps 150] [--repeats 3]
Prints the ratio camera/bare step time (target: at most 1.10). Runs alternate
between the two so that machine noise hits both alike.
"""
from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

from uniada_sim.sim.env import CameraDrivingEnv, highway_config


def run(env, steps, seed, render):
    env.reset(seed=seed)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(np.array([0.05, 0.0]))
        if render:
            env.render()
        if term or trunc:
            env.reset(seed=seed)
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="highway")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cam = CameraDrivingEnv(args.scenario)
    bare = gym.make(cam.base_id, render_mode="rgb_array", config=highway_config(cam.scenario))
    t_bare = t_cam = 0.0
    for r in range(args.repeats):
        t_bare += run(bare, args.steps, r, render=True)
        t_cam += run(cam, args.steps, r, render=False)
    n = args.steps * args.repeats
    print(f"scenario={args.scenario} steps={n}")
    print(f"bare highway-env + rgb render: {n / t_bare:.1f} steps/s ({1000 * t_bare / n:.2f} ms/step)")
    print(f"camera env (ego frame):        {n / t_cam:.1f} steps/s ({1000 * t_cam / n:.2f} ms/step)")
    print(f"ratio camera/bare step time: {t_cam / t_bare:.3f} (target <= 1.10)")


if __name__ == "__main__":
    main()
