"""Sweep machinery: 2 workers vs 1 on the same cells, and its per-episode overhead over the bare episode.

Usage: python benchmarks/sweep_throughput.py [--victim highway-pilotnet] [--episodes 6]

The cells are the sweep's own (`evaluate`, the one evaluator every sweep cell goes through): clean and
uniform noise at eps 2 on the same seeds, each episode a seeded job. Three timings, in one run:
* bare: the same episodes driven in this process by ``run_episode`` with one env and one driver
  (what an episode costs by itself);
* sweep machinery, 1 worker (job dicts, the worker's cached env and victim, rows, JSON lines);
* sweep machinery, 2 workers.
Prints the throughput ratio 2 vs 1 worker (target >= 1.8 on 2 free cores) and the per-episode
overhead (target <= 5%) twice: inside the 1-worker run itself (its time outside ``run_episode`` over
its time inside, both clocked in the same pass, so a machine that slows down between passes does
not move it) and as 1-worker / bare - 1 (a cross-check that drifts with the machine's load). As the
ceiling the ratios live under, it prints the machine's own scaling: the same pure-Python busy loop
in 2 processes at once vs one after the other. Run it on an otherwise idle machine; the bare loop is
timed after one warm-up episode.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def _busy(n: int) -> float:
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i % 7
    return time.perf_counter() - t0


def machine_scaling(n: int = 30_000_000) -> float:
    """Two copies of a CPU-bound loop one after the other vs in 2 processes at once (2.0 = ideal)."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2) as pool:
        list(pool.map(_busy, [1000, 1000]))          # start the workers
        t0 = time.perf_counter()
        list(pool.map(_busy, [n]))
        list(pool.map(_busy, [n]))
        serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        list(pool.map(_busy, [n, n]))
        parallel = time.perf_counter() - t0
    return serial / parallel


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--victim", default="highway-pilotnet")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=100_000)
    args = ap.parse_args()
    import torch

    from uniada_sim.evaluation.closed_loop import Condition, Trial, evaluate

    from uniada_sim.workers import Pool
    from uniada_sim.evaluation.online import AttackedPolicy
    from uniada_sim.sim.env import CameraDrivingEnv
    from uniada_sim.sim.rollout import run_episode
    from uniada_sim.victims import load_victim

    torch.set_num_threads(1)
    victim = load_victim(args.victim)
    conditions = [Condition("clean", "clean"), Condition("noise@2", "noise-uniform", None, 2.0)]
    seeds = range(args.seed, args.seed + args.episodes)

    env = CameraDrivingEnv(victim.scenario)
    run_episode(env, AttackedPolicy(victim), seed=args.seed - 1, max_steps=20)   # warm-up: imports, first passes
    t0 = time.perf_counter()
    steps = 0
    for c in conditions:
        driver = AttackedPolicy(victim, c.mode, None, c.eps)
        for s in seeds:
            steps += run_episode(env, driver, seed=s).steps
    bare = time.perf_counter() - t0

    import uniada_sim.sim.rollout as rollout

    inside = []                 # seconds spent in run_episode by the in-process (1-worker) machinery
    plain = rollout.run_episode

    def clocked(*a, **kw):
        t = time.perf_counter()
        try:
            return plain(*a, **kw)
        finally:
            inside.append(time.perf_counter() - t)

    times = {}
    for workers in (1, 2):
        rollout.run_episode = clocked if workers == 1 else plain  # the 1-worker pool runs in this process
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            rows, _ = evaluate(Trial(victim, victim.scenario, conditions, args.episodes, args.seed), out_dir=Path(tmp), pool=Pool("process", workers), desc=f"{workers} worker(s)")
            times[workers] = time.perf_counter() - t0
            assert sum(r["steps"] for r in rows) == steps, "the machinery drove other episodes than the bare loop"
    n = len(conditions) * args.episodes
    print(f"{n} episodes ({steps} steps) of {args.victim}: bare {bare:.1f} s ({1000 * bare / steps:.1f} ms/step), "
          f"sweep machinery 1 worker {times[1]:.1f} s, 2 workers {times[2]:.1f} s")
    print(f"throughput 2 vs 1 worker: {times[1] / times[2]:.2f}x (target >= 1.8)")
    assert len(inside) == n, "the 1-worker machinery did not drive its episodes in this process"
    print(f"per-episode overhead of the machinery, in the same pass (time outside run_episode / inside): "
          f"{100 * (times[1] / sum(inside) - 1):+.1f}% (target <= 5%)")
    print(f"per-episode overhead, 1 worker vs the bare loop (drifts with the machine's load): "
          f"{100 * (times[1] / bare - 1):+.1f}%")
    print(f"the machine's own scaling, a busy loop in 2 processes vs 1: {machine_scaling():.2f}x (the ceiling)")


if __name__ == "__main__":
    main()
