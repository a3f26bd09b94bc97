"""Closed-loop overheads, each measured in one run.

Usage: python benchmarks/rollout_overhead.py [--agent highway-pilotnet] [--perturbation P] [--episodes 4]
1. attacked driving (wrapper + policy on clean and perturbed frame + online metrics) vs stepping the
   bare camera env with the same actions (target: at most 1.10);
2. episodes/s with 1 vs 2 local workers (target: at least 1.7x);
3. rerun logging on vs off (target: at most 1.20).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from uniada_sim.victims import load_victim
from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.evaluation.closed_loop import Condition, Trial, evaluate
from uniada_sim.workers import Pool
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.evaluation.online import AttackedPolicy
from uniada_sim.sim.rollout import run_episode


class Replay:
    """Replays recorded actions: the bare cost of stepping the env along the same trajectory."""
    name = "replay"

    def __init__(self, actions):
        self.actions = actions

    def reset(self, env, seed):
        self.t = 0

    def act(self, obs):
        a = self.actions[min(self.t, len(self.actions) - 1)]
        self.t += 1
        return a, a


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="highway-pilotnet")
    ap.add_argument("--perturbation", type=Path, default=Path("perturbations/highway-pilotnet-uniada-eps2.npz"))
    ap.add_argument("--episodes", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(1)
    agent = load_victim(args.agent)
    pert = load_perturbation(args.perturbation)
    env = CameraDrivingEnv(agent.scenario)
    t_att = t_bare = 0.0
    steps = 0
    for i in range(args.episodes):
        driver = AttackedPolicy(agent, "universal", pert)
        t = time.perf_counter()
        ep = run_episode(env, driver, seed=200 + i)
        t_att += time.perf_counter() - t
        t = time.perf_counter()
        run_episode(env, Replay(ep.actions), seed=200 + i)
        t_bare += time.perf_counter() - t
        steps += ep.steps
    print(f"1. attacked driving {1000 * t_att / steps:.2f} ms/step vs bare env {1000 * t_bare / steps:.2f} ms/step: "
          f"ratio {t_att / t_bare:.3f} (target <= 1.10)")

    conds = [Condition("uniada", "universal", str(args.perturbation), 2.0)]
    n = 2 * args.episodes
    trial = Trial(agent, agent.scenario, conds, episodes=n, seed=300)
    t = time.perf_counter()
    evaluate(trial, pool=Pool("process", 1))
    t1 = time.perf_counter() - t
    t = time.perf_counter()
    evaluate(trial, pool=Pool("process", 2))
    t2 = time.perf_counter() - t
    print(f"2. {n} episodes: 1 worker {n / t1:.2f} episodes/s, 2 workers {n / t2:.2f} episodes/s: "
          f"speedup {t1 / t2:.2f}x (target >= 1.7)")

    import rerun as rr

    from uniada_sim.sim.actions import steering_scale_deg
    from uniada_sim.viz import RolloutLogger

    t_off = t_on = 0.0
    with tempfile.TemporaryDirectory() as d:
        rec = rr.RecordingStream("bench")
        rec.save(str(Path(d) / "b.rrd"))
        for i in range(args.episodes):
            driver = AttackedPolicy(agent, "universal", pert)
            t = time.perf_counter()
            run_episode(env, driver, seed=400 + i)
            t_off += time.perf_counter() - t
            driver = AttackedPolicy(agent, "universal", pert)
            log = RolloutLogger(rec, f"seed{400 + i}/uniada", env, driver, steering_scale_deg(env.steering_range))
            t = time.perf_counter()
            run_episode(env, driver, seed=400 + i, on_step=log)
            t_on += time.perf_counter() - t
        t = time.perf_counter()
        rec.flush()
        rec.disconnect()
        t_on += time.perf_counter() - t
    print(f"3. rerun logging on/off: {t_on / t_off:.3f} (target <= 1.20)")


if __name__ == "__main__":
    main()
