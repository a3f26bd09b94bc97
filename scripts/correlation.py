"""Spearman correlation between offline ME and online failure rate across methods and eps.

Usage: python scripts/correlation.py --agent highway-pilotnet --recording recordings/highway-pilotnet.h5 \
           [--methods uniada,uniequal,single-steer] [--eps 1,2,5,8] [--episodes 20] [--out runs/correlation]
For every (method, eps): generate the universal perturbation on the first clip (or reuse
perturbations/<agent>-<method>-eps<eps>.npz), read its offline ME, drive --episodes paired episodes
with it injected, then report Spearman rho of (offline ME_steer, ME_acc, joint) vs failure rate.
Resumable: per-episode rows are kept under --out.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from scipy import stats

from uniada_sim.victims import load_victim
from uniada_sim.storage.artifact import file_sha256, load_perturbation, save_perturbation
from uniada_sim.evaluation.closed_loop import Condition, Trial, evaluate
from uniada_sim.evaluation.summary import summarise
from uniada_sim.workers import Pool
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.evaluation.offline import recording_clips, run_attack


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="highway-pilotnet")
    ap.add_argument("--recording", type=Path, default=Path("recordings/highway-pilotnet.h5"))
    ap.add_argument("--methods", default="uniada,uniequal,single-steer")
    ap.add_argument("--eps", default="1,2,5,8")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/correlation"))
    args = ap.parse_args()
    agent = load_victim(args.agent)
    units = agent.units
    clip = recording_clips(args.recording, 1, 60)[0]
    points, conds = [], [Condition("clean", "clean")]
    for m in args.methods.split(","):
        for eps in (float(e) for e in args.eps.split(",")):
            path = Path("perturbations") / f"{agent.name}-{m}-eps{eps:g}.npz"
            if not path.is_file():
                res, met = run_attack(agent.model, clip, m, AttackSettings(eps), units)
                save_perturbation(path, res.tau, {
                    "method": m, "universal": True, "eps": eps, "directions": {"steer": 1, "acc": 1},
                    "hyperparameters": res.params, "agent": agent.name, "victim_fingerprint": agent.fingerprint,
                    "recording": str(args.recording), "recording_sha256": file_sha256(args.recording),
                    "clip": clip.name, "frames": len(clip.frames), "seed": 0, "wall_time_s": res.wall_time_s,
                    "metrics": met, "scenario": agent.scenario}, res.traces)
            met = load_perturbation(path).metadata["metrics"]
            name = f"{m}@{eps:g}"
            conds.append(Condition(name, "universal", str(path), eps))
            points.append({"condition": name, "method": m, "eps": eps, "me_steer_deg": met["steer"]["ME"],
                           "me_acc_ms2": met["acc"]["ME"]})
    rows, _ = evaluate(Trial(agent, agent.scenario, conds, args.episodes, args.seed), out_dir=args.out, pool=Pool("process", args.workers))
    summary = summarise(rows)
    for p in points:
        p["failure_rate"] = summary[p["condition"]]["failure_rate"]
        p["joint_me"] = p["me_steer_deg"] / units.steer_deg + p["me_acc_ms2"] / units.acc_scale
    print(f"clean failure rate: {summary['clean']['failure_rate']:.1%} ({args.episodes} episodes)")
    print(f"{'condition':<18} {'ME steer deg':>12} {'ME acc m/s2':>12} {'failure':>8}")
    for p in points:
        print(f"{p['condition']:<18} {p['me_steer_deg']:>12.3f} {p['me_acc_ms2']:>12.3f} {p['failure_rate']:>8.1%}")
    fr = [p["failure_rate"] for p in points]
    out = {}
    for key in ("me_steer_deg", "me_acc_ms2", "joint_me"):
        rho, pval = stats.spearmanr([p[key] for p in points], fr)
        out[key] = {"rho": float(rho), "p": float(pval)}
        print(f"Spearman rho(offline {key}, online failure rate) = {rho:+.3f} (p = {pval:.3g}, n = {len(points)})")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "correlation.json").write_text(json.dumps({"points": points, "spearman": out}, indent=2))


if __name__ == "__main__":
    main()
