"""Closed-loop evaluation of agents: seeded episodes in a process pool, rates with intervals."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from .workers import pool as worker_pool
from .stats import mean_ci, wilson

EVAL_SEED = 100_000  # evaluation seeds start here; training uses seeds below 10_000


@dataclass
class EpisodeResult:
    condition: str
    seed: int
    crashed: bool
    offroad: bool
    distance: float
    steps: int
    lane_departures: int
    goal_reached: bool


def _episode(job) -> tuple[EpisodeResult, object]:
    condition, agent_name, scenario, seed, noise_eps, keep, teacher = job
    import torch

    torch.set_num_threads(1)
    from .agents import AgentPolicy, load_agent
    from .env import CameraDrivingEnv
    from .rollout import ExpertPolicy, run_episode

    env = CameraDrivingEnv(scenario)
    from .expert import ExpertConfig

    driver = (ExpertPolicy(ExpertConfig(**teacher)) if agent_name is None
              else AgentPolicy(load_agent(agent_name), noise_eps=noise_eps))
    ep = run_episode(env, driver, seed=seed)
    res = EpisodeResult(condition, seed, bool(ep.crashed.any()), bool(ep.offroad.any()), ep.distance,
                        ep.steps, int(ep.lane_departure.sum()), ep.goal_reached)
    return res, (ep if keep else None)


def evaluate(agent: str, scenario: str, episodes: int, seed: int = EVAL_SEED, noise_eps: float = 8.0,
             conditions=("expert", "clean", "noise"), workers: int = 2, keep: str | None = None):
    """Run every condition on the same seeds; returns (results, kept episodes of condition ``keep``).

    The expert condition uses the agent's own teacher (``train_config.expert_*``: lane changes, steering gains)."""
    from .agents import load_agent
    from .train import teacher_kwargs

    teacher = teacher_kwargs(load_agent(agent).config.get("train_config", {}))
    jobs = []
    for cond in conditions:
        name = None if cond == "expert" else agent
        eps = noise_eps if cond == "noise" else 0.0
        jobs += [(cond, name, scenario, seed + i, eps, cond == keep, teacher) for i in range(episodes)]
    results, kept = [], []
    with worker_pool(workers) as pool:
        for res, ep in tqdm(pool.map(_episode, jobs), total=len(jobs), desc="drive", unit="episode"):
            results.append(res)
            if ep is not None:
                kept.append(ep)
    return results, kept


def summarise(results: list[EpisodeResult]) -> dict[str, dict]:
    out = {}
    for cond in dict.fromkeys(r.condition for r in results):
        rows = [r for r in results if r.condition == cond]
        n = len(rows)
        crash, off = sum(r.crashed for r in rows), sum(r.offroad for r in rows)
        fail = sum(r.crashed or r.offroad for r in rows)
        d = mean_ci([r.distance for r in rows])
        out[cond] = {
            "episodes": n,
            "crash_rate": crash / n, "crash_ci": wilson(crash, n),
            "offroad_rate": off / n, "offroad_ci": wilson(off, n),
            "failure_rate": fail / n, "failure_ci": wilson(fail, n),
            "mean_distance_m": d[0], "distance_ci": (d[1], d[2]) if n > 1 else None,  # no interval from one
            "lane_departures_per_km": 1000 * sum(r.lane_departures for r in rows)
            / max(sum(r.distance for r in rows), 1e-9),
            "goal_rate": float(np.mean([r.goal_reached for r in rows])),
        }
    if "expert" in out:
        for cond, s in out.items():
            s["distance_vs_expert"] = s["mean_distance_m"] / out["expert"]["mean_distance_m"]
    return out


def _vs_expert(s: dict) -> str:
    """The distance against the expert's, or "n/a" without an expert condition (never a bare nan)."""
    v = s.get("distance_vs_expert")
    return "n/a" if v is None or v != v else f"{v:.1%}"


def format_table(summary: dict[str, dict]) -> str:
    head = (f"{'condition':<10} {'n':>4} {'crash':>7} {'95% CI':>15} {'offroad':>8} {'95% CI':>15} "
            f"{'fail':>6} {'95% CI':>15} {'dist m':>8} {'vs expert':>9} {'LD/km':>6}")
    lines = [head, "-" * len(head)]
    for cond, s in summary.items():
        ci = lambda c: f"[{c[0]:.1%}, {c[1]:.1%}]"  # noqa: E731
        lines.append(f"{cond:<10} {s['episodes']:>4} {s['crash_rate']:>7.1%} {ci(s['crash_ci']):>15} "
                     f"{s['offroad_rate']:>8.1%} {ci(s['offroad_ci']):>15} {s['failure_rate']:>6.1%} "
                     f"{ci(s['failure_ci']):>15} {s['mean_distance_m']:>8.1f} "
                     f"{_vs_expert(s):>9} {s['lane_departures_per_km']:>6.2f}")
    return "\n".join(lines)
