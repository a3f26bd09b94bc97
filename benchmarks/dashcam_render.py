"""Dashcam render cost against highway-env's own step, and the attacked closed-loop step on the dashcam view.

Usage: OMP_NUM_THREADS=1 python benchmarks/dashcam_render.py [--steps 150] [--scenarios highway-dashcam,...]

Per scenario, on the same states (the env driven with a constant action, reset on termination):
* highway-env's step (``env.base.step``: physics of all vehicles, no render) [ms];
* the dashcam render of that state (``DashcamRenderer.render``) [ms]; target <= 3 ms at 88x200 and 66x200
  on one core;
* their ratio render / step.
Then one closed-loop comparison on the first scenario, with a PilotNet of the camera's size (untrained:
the cost is the same): a whole step clean (one forward pass + env step) against a whole step with a
universal perturbation injected (injection + two forward passes + env step); ratio attacked / clean.
Runs alternate so that machine noise hits both alike.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np


def render_vs_step(scenario: str, steps: int, seed: int = 0) -> tuple[float, float]:
    from uniada_sim.sim.env import CameraDrivingEnv

    env = CameraDrivingEnv(scenario)
    env.reset(seed=seed)
    t_step = t_render = 0.0
    action = np.array([0.05, 0.0])
    for _ in range(steps):
        t0 = time.perf_counter()
        env.base.step(action)
        t1 = time.perf_counter()
        env.dashcam.render(env.road, env.ego)
        t2 = time.perf_counter()
        t_step += t1 - t0
        t_render += t2 - t1
        if env.ego.crashed or not env.ego.on_road:
            env.reset(seed=seed + 1)
    return 1000 * t_step / steps, 1000 * t_render / steps


def attacked_vs_clean(scenario: str, steps: int) -> tuple[float, float]:
    import torch

    from uniada_sim.evaluation.online import AttackedPolicy
    from uniada_sim.policies.agents import save_agent
    from uniada_sim.policies.models import build_model
    from uniada_sim.sim.env import CameraDrivingEnv
    from uniada_sim.storage.artifact import Perturbation
    from uniada_sim.victims import load_victim
    import tempfile

    env = CameraDrivingEnv(scenario)
    h, w, _ = env.frame_shape
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = save_agent(os.path.join(tmp, "bench"), build_model("pilotnet", height=h, width=w).eval(), "pilotnet",
                            {"height": h, "width": w}, env.scenario.name)
        victim = load_victim(str(folder))
    tau = np.random.default_rng(0).uniform(-2, 2, env.frame_shape).astype(np.float32)
    pert = Perturbation(tau, {"universal": True, "eps": 2.0, "victim_fingerprint": victim.fingerprint}, {})
    drivers = {"clean": AttackedPolicy(victim), "attacked": AttackedPolicy(victim, "universal", pert)}
    times = {k: 0.0 for k in drivers}
    with torch.no_grad():
        for rep in range(2):
            for name, driver in drivers.items():
                obs, _ = env.reset(seed=rep)
                driver.reset(env, rep)
                t0 = time.perf_counter()
                for _ in range(steps):
                    action, _ = driver.act(obs)
                    obs, _, term, trunc, _ = env.step(action)
                    if term or trunc:
                        obs, _ = env.reset(seed=rep + 10)
                        driver.reset(env, rep + 10)
                times[name] += time.perf_counter() - t0
    n = 2 * steps
    return 1000 * times["clean"] / n, 1000 * times["attacked"] / n


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--scenarios", default="highway-dashcam,highway-dashcam-dave,racetrack-dashcam")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    names = [s for s in args.scenarios.split(",") if s]
    print(f"one core (torch threads {torch.get_num_threads()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}), "
          f"{args.steps} steps per scenario")
    for s in names:
        step, render = render_vs_step(s, args.steps)
        from uniada_sim.sim.config import load_scenario

        cam = load_scenario(s)["camera"]
        ok = "meets" if render <= 3.0 else "MISSES"
        print(f"{s:22s} {cam['height']}x{cam['width']}: highway-env step {step:6.2f} ms, dashcam render {render:5.2f} ms "
              f"({ok} the 3 ms target), ratio render/step {render / step:.3f}")
    clean, attacked = attacked_vs_clean(names[0], args.steps)
    print(f"closed loop on {names[0]}: clean step {clean:.2f} ms, attacked step (universal, 2 forward passes) "
          f"{attacked:.2f} ms, ratio attacked/clean {attacked / clean:.3f}")


if __name__ == "__main__":
    main()
