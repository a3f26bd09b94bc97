"""The driving half of uniada-cl (:mod:`uniada_sim.attacks.uniada_cl` has the algorithm and its arguments):
K rounds of drive-under-attack, aggregate, re-optimise the same universal tau, on the shared rounds loop
(:func:`~uniada_sim.generation.rounds.run_rounds`, which also has the frame weights).

:func:`generate` is called by :func:`~uniada_sim.generation.generate.ensure_perturbation`, so ``compare``
and ``sweep`` name ``uniada-cl`` like any universal method. Round 0 is the ``uniada`` artifact of the same
UniAda settings (found or generated once, shared with the ``uniada`` condition). The generation seeds of
every round are recorded in the artifact (``generation_seeds``), and the evaluator refuses to count an
episode on any of them (:func:`~uniada_sim.evaluation.seeds.check_disjoint_seeds`; the round seeds are
:func:`~uniada_sim.evaluation.seeds.round_seeds`).
"""
from __future__ import annotations

import time

import numpy as np

# the weights and the driver wrapper live in rounds.py now; re-exported for the old imports
from uniada_sim.generation.rounds import (CLOSE_TTC_S, FAILURE_HORIZON_S, HALF_LANE_M, OffsetsSeen,  # noqa: F401
                                          closest_call, frame_weights, run_rounds)
from uniada_sim.evaluation.seeds import round_seeds
from uniada_sim.attacks import AttackResult, get_attack
from uniada_sim.evaluation.replay import drive_one
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.storage.artifact import Perturbation


def drive_round(victim, scenario: str, tau: np.ndarray, eps: float, seeds: list[int], max_steps: int,
                fail_weight: float, offset_weight: float, near_miss: bool = False):
    """The victim drives ``seeds`` with ``tau`` injected. Returns (frames, speeds, weights, per-episode rows);
    ``near_miss``: see :func:`~uniada_sim.generation.rounds.frame_weights`."""

    pert = Perturbation(np.asarray(tau, np.float32), {"universal": True, "eps": eps,
                                                       "victim_fingerprint": victim.fingerprint}, {})
    env = CameraDrivingEnv(scenario)
    frames, speeds, weights, rows = [], [], [], []
    for s in seeds:
        ep, driver = drive_one(env, victim, "universal", s, perturbation=pert, max_steps=max_steps, wrap=OffsetsSeen)
        lateral, ttc = np.asarray(driver.lateral), np.asarray(driver.ttc)
        first = ep.first_failure
        peak, d_peak = closest_call(lateral, ttc)
        frames.append(ep.frames)
        speeds.append(ep.speeds)
        weights.append(frame_weights(lateral, first, env.policy_frequency, fail_weight, offset_weight, ttc=ttc,
                                     near_miss=near_miss))
        rows.append({"seed": s, "steps": ep.steps, "failure": first is not None,
                     "time_to_failure_s": None if first is None else (first + 1) / env.policy_frequency,
                     "max_abs_offset_m": round(float(np.abs(lateral).max()), 2) if len(lateral) else 0.0,
                     "closest_call_s": None if peak is None else round(peak / env.policy_frequency, 1),
                     "peak_danger": round(d_peak, 3)})
    return np.concatenate(frames), np.concatenate(speeds), np.concatenate(weights), rows


def generate(victim, scenario: str, eps: float, seed: int, params: dict | None, start, clip, log=print):
    """Rounds 1..K from the round-0 artifact ``start`` (the ``uniada`` Perturbation of the same UniAda
    settings). ``clip`` (the clean generation frames) is what the injection statistics are measured on.

    Returns (AttackResult of method ``uniada-cl``, its attack instance, the generation seeds of all rounds,
    the per-round log: failures under the previous tau, frames, drive and optimisation seconds)."""

    t_all = time.perf_counter()
    cl = get_attack("uniada-cl", victim.model, params=params, eps=eps, seed=seed)
    traces0 = start.traces or {}
    # the AWS weights after round 0's last update (older artifacts: those of its last batch)
    final = traces0.get("final_weights")
    per_batch = traces0.get("weights")
    aws = np.asarray(final) if final is not None and len(final) else \
        (np.asarray(per_batch)[-1] if per_batch is not None and len(per_batch) else None)
    state = {"tau": np.asarray(start.tau, np.float32), "aws": aws}
    seeds0 = [int(x) for x in (start.metadata.get("generation_seeds") or [])]
    rounds = [{"round": 0, "source": f"the uniada artifact ({start.metadata.get('recording') or start.metadata.get('clip_source')})",
               "seeds": seeds0, "optimise_s": start.metadata.get("wall_time_s")}]
    traces: dict = {}

    def drive(k: int, seeds: list[int]):
        # what the victim saw: (frame, speed, weight) per frame
        f, s, w, episode_rows = drive_round(victim, scenario, state["tau"], eps, seeds, cl.episode_steps,
                                            cl.fail_weight, cl.offset_weight, cl.near_miss)
        return list(zip(f, s, w)), episode_rows

    def optimise(k: int, seen: list) -> dict:
        all_f = np.stack([x[0] for x in seen])
        all_s = np.array([x[1] for x in seen], np.float32)
        all_w = np.array([x[2] for x in seen], np.float64)
        rng = np.random.default_rng([seed, k, 11])
        pick = np.sort(rng.choice(len(all_f), size=min(cl.round_frames, len(all_f)), replace=False,
                                  p=all_w / all_w.sum()))
        round_attack = get_attack("uniada", victim.model, params={**cl.uniada_params(), "epochs": cl.round_epochs},
                                  eps=eps, seed=seed + k)
        round_attack.warm_start(state["tau"], state["aws"])
        res = round_attack.generate(all_f[pick], all_s[pick])
        state["tau"] = res.tau
        if len(res.traces.get("final_weights", [])):
            state["aws"] = np.asarray(res.traces["final_weights"])
        traces.update({f"round{k}_{key}": v for key, v in res.traces.items() if key in ("loss", "weights", "clip_me")})
        aws_now = state["aws"]
        return {"frames_optimised": int(len(pick)),
                "aws_weights": None if aws_now is None else [round(float(a), 4) for a in aws_now],
                "max_abs_tau": round(float(np.abs(res.tau).max()), 3)}

    rows = run_rounds(cl.rounds, lambda k: round_seeds(k, cl.round_episodes), drive, optimise, log,
                      name="uniada-cl", under="tau_{prev}")
    rounds += rows
    seeds_used = seeds0 + [s for r in rows for s in r["seeds"]]
    tau = state["tau"]
    import torch

    frames_t, _ = cl.prepare(clip.frames, clip.measurements(victim.model))
    stats = cl.injection_stats(frames_t, torch.as_tensor(tau))
    result = AttackResult("uniada-cl", True, np.asarray(tau, np.float32), cl.params(), traces,
                          time.perf_counter() - t_all, stats)
    return result, cl, seeds_used, rounds
