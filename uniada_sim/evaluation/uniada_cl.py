"""The driving half of uniada-cl (:mod:`uniada_sim.attacks.uniada_cl` has the algorithm and its arguments):
K rounds of drive-under-attack, aggregate, re-optimise the same universal tau.

:func:`generate` is called by :func:`~uniada_sim.evaluation.generate.ensure_perturbation`, so ``compare``
and ``sweep`` name ``uniada-cl`` like any universal method. Round 0 is the ``uniada`` artifact of the same
UniAda settings (found or generated once, shared with the ``uniada`` condition). The generation seeds of
every round are recorded in the artifact (``generation_seeds``), and the evaluator refuses to count an
episode on any of them (:func:`~uniada_sim.evaluation.seeds.check_disjoint_seeds`; the round seeds are
:func:`~uniada_sim.evaluation.seeds.round_seeds`).
"""
from __future__ import annotations

import time

import numpy as np

from uniada_sim.evaluation.seeds import round_seeds

FAILURE_HORIZON_S = 3.0   # frames this close before a failure get the extra fail_weight (linearly)
HALF_LANE_M = 2.0         # lateral offset that adds one offset_weight (half of highway-env's 4 m lane)


def frame_weights(lateral: np.ndarray, failed_at: int | None, frequency: float, fail_weight: float,
                  offset_weight: float) -> np.ndarray:
    """w = 1 + offset_weight |offset| / 2 m + fail_weight (1 - time before the failure / 3 s)^+ per frame.

    >>> frame_weights(np.array([0.0, 1.0, -2.0]), None, 5.0, 2.0, 1.0).tolist()
    [1.0, 1.5, 2.0]
    >>> frame_weights(np.zeros(20), 19, 5.0, 2.0, 0.0).round(3)[[0, 4, 15, 19]].tolist()
    [1.0, 1.0, 2.467, 3.0]
    """
    w = 1.0 + offset_weight * np.abs(lateral) / HALF_LANE_M
    if failed_at is not None:
        before_s = (failed_at - np.arange(len(lateral))) / frequency
        w = w + fail_weight * np.clip(1.0 - before_s / FAILURE_HORIZON_S, 0.0, None) * (before_s >= 0)
    return w


class OffsetsSeen:
    """A driver wrapper that keeps the ego's lateral offset [m] from its lane's centre at each frame it
    acts on (the state the frame shows, before the action)."""

    def __init__(self, driver):
        self.driver, self.name, self.lateral = driver, driver.name, []

    def reset(self, env, seed: int) -> None:
        self.env = env
        self.driver.reset(env, seed)

    def act(self, obs):
        ego = self.env.ego
        self.lateral.append(float(ego.lane.local_coordinates(ego.position)[1]))
        return self.driver.act(obs)


def drive_round(victim, scenario: str, tau: np.ndarray, eps: float, seeds: list[int], max_steps: int,
                fail_weight: float, offset_weight: float):
    """The victim drives ``seeds`` with ``tau`` injected. Returns (frames, speeds, weights, per-episode rows)."""
    from uniada_sim.evaluation.online import AttackedPolicy
    from uniada_sim.sim.env import CameraDrivingEnv
    from uniada_sim.sim.rollout import run_episode
    from uniada_sim.storage.artifact import Perturbation

    pert = Perturbation(np.asarray(tau, np.float32), {"universal": True, "eps": eps,
                                                       "agent_weights_sha256": victim.fingerprint}, {})
    env = CameraDrivingEnv(scenario)
    frames, speeds, weights, rows = [], [], [], []
    for s in seeds:
        driver = OffsetsSeen(AttackedPolicy(victim, "universal", pert))
        ep = run_episode(env, driver, seed=s, max_steps=max_steps)
        lateral = np.asarray(driver.lateral)
        fail = ep.crashed | ep.offroad
        first = int(np.argmax(fail)) if fail.any() else None
        frames.append(ep.frames)
        speeds.append(ep.speeds)
        weights.append(frame_weights(lateral, first, env.policy_frequency, fail_weight, offset_weight))
        rows.append({"seed": s, "steps": ep.steps, "failure": first is not None,
                     "time_to_failure_s": None if first is None else (first + 1) / env.policy_frequency,
                     "max_abs_offset_m": round(float(np.abs(lateral).max()), 2) if len(lateral) else 0.0})
    return np.concatenate(frames), np.concatenate(speeds), np.concatenate(weights), rows


def generate(victim, scenario: str, eps: float, seed: int, params: dict | None, start, clip, log=print):
    """Rounds 1..K from the round-0 artifact ``start`` (the ``uniada`` Perturbation of the same UniAda
    settings). ``clip`` (the clean generation frames) is what the injection statistics are measured on.

    Returns (AttackResult of method ``uniada-cl``, its attack instance, the generation seeds of all rounds,
    the per-round log: failures under the previous tau, frames, drive and optimisation seconds)."""
    from uniada_sim.attacks import AttackResult, get_attack

    t_all = time.perf_counter()
    cl = get_attack("uniada-cl", victim.model, params=params, eps=eps, seed=seed)
    tau = np.asarray(start.tau, np.float32)
    traces0 = start.traces or {}
    # the AWS weights after round 0's last update (older artifacts: those of its last batch)
    final = traces0.get("final_weights")
    per_batch = traces0.get("weights")
    aws = np.asarray(final) if final is not None and len(final) else \
        (np.asarray(per_batch)[-1] if per_batch is not None and len(per_batch) else None)
    frames, speeds, w = [], [], []
    seeds0 = [int(x) for x in (start.metadata.get("generation_seeds") or [])]
    rounds = [{"round": 0, "source": f"the uniada artifact ({start.metadata.get('recording') or start.metadata.get('clip_source')})",
               "seeds": seeds0, "optimise_s": start.metadata.get("wall_time_s")}]
    seeds_used = list(seeds0)
    traces: dict = {}
    for k in range(1, cl.rounds + 1):
        t0 = time.perf_counter()
        seeds = round_seeds(k, cl.round_episodes)
        f, s, wk, episode_rows = drive_round(victim, scenario, tau, eps, seeds, cl.episode_steps, cl.fail_weight,
                                             cl.offset_weight)
        drive_s = time.perf_counter() - t0
        frames.append(f)
        speeds.append(s)
        w.append(wk)
        seeds_used += seeds
        all_f, all_s, all_w = np.concatenate(frames), np.concatenate(speeds), np.concatenate(w)
        rng = np.random.default_rng([seed, k, 11])
        pick = np.sort(rng.choice(len(all_f), size=min(cl.round_frames, len(all_f)), replace=False,
                                  p=all_w / all_w.sum()))
        round_attack = get_attack("uniada", victim.model, params={**cl.uniada_params(), "epochs": cl.round_epochs},
                                  eps=eps, seed=seed + k)
        round_attack.warm_start(tau, aws)
        res = round_attack.generate(all_f[pick], all_s[pick])
        tau = res.tau
        if len(res.traces.get("final_weights", [])):
            aws = np.asarray(res.traces["final_weights"])
        traces.update({f"round{k}_{key}": v for key, v in res.traces.items() if key in ("loss", "weights", "clip_me")})
        fails = sum(r["failure"] for r in episode_rows)
        rounds.append({"round": k, "seeds": seeds, "episodes": episode_rows, "failures": fails,
                       "frames_aggregated": int(len(all_f)), "frames_optimised": int(len(pick)),
                       "drive_s": round(drive_s, 1), "optimise_s": round(res.wall_time_s, 1),
                       "aws_weights": None if aws is None else [round(float(a), 4) for a in aws],
                       "max_abs_tau": round(float(np.abs(tau).max()), 3)})
        log(f"  uniada-cl round {k}/{cl.rounds}: under tau_{k - 1} {fails}/{len(seeds)} generation episodes failed "
            f"(seeds {seeds[0]}-{seeds[-1]}); {len(all_f)} frames aggregated, {len(pick)} optimised; "
            f"drive {drive_s:.0f} s, optimise {res.wall_time_s:.0f} s")
    import torch

    frames_t, _ = cl.prepare(clip.frames, clip.measurements(victim.model))
    stats = cl.injection_stats(frames_t, torch.as_tensor(tau))
    result = AttackResult("uniada-cl", True, np.asarray(tau, np.float32), cl.params(), traces,
                          time.perf_counter() - t_all, stats)
    return result, cl, seeds_used, rounds
