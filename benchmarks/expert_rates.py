"""Expert crash / off-road rates over seeded episodes per scenario.

Usage: python benchmarks/expert_rates.py [--episodes 50] [--seed 10000] [--workers 2] [scenario ...]
Targets: crash rate <= 2%, off-road rate 0%.
"""
from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from uniada_sim.stats import wilson


def one(args):
    scenario, seed = args
    from uniada_sim.sim.env import CameraDrivingEnv
    from uniada_sim.sim.rollout import ExpertPolicy, run_episode

    env = CameraDrivingEnv(scenario)
    ep = run_episode(env, ExpertPolicy(), seed=seed)
    return scenario, bool(ep.crashed.any()), bool(ep.offroad.any()), ep.distance, ep.goal_reached, ep.steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scenarios", nargs="*", default=["highway", "merge", "intersection", "racetrack"])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=10000)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    jobs = [(s, args.seed + i) for s in args.scenarios for i in range(args.episodes)]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(one, jobs))
    print(f"{'scenario':<13} {'episodes':>8} {'crash':>7} {'95% CI':>15} {'offroad':>8} {'goal':>6} {'dist m':>8} {'steps':>6}")
    for s in args.scenarios:
        rows = [r for r in results if r[0] == s]
        n, crash, off = len(rows), sum(r[1] for r in rows), sum(r[2] for r in rows)
        lo, hi = wilson(crash, n)
        print(f"{s:<13} {n:>8} {crash / n:>7.1%} {f'[{lo:.1%}, {hi:.1%}]':>15} {off / n:>8.1%} "
              f"{np.mean([r[4] for r in rows]):>6.0%} {np.mean([r[3] for r in rows]):>8.1f} "
              f"{np.mean([r[5] for r in rows]):>6.0f}")


if __name__ == "__main__":
    main()
