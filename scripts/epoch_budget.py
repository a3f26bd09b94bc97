"""How many of UniAda's 250 epochs change the closed-loop outcome? Measured, never assumed.

Usage: python scripts/epoch_budget.py --victim highway-pilotnet --eps 4 [--at 30,50,100,150,250]
       [--episodes 20] [--seed 470000] [--workers 2] [--json results/epoch-budget-highway-pilotnet-eps4.json]

One UniAda generation (the bench's: the authors' settings, the victim's own driving on the generation seed)
keeps its perturbation at each epoch of ``--at`` (multiples of its trace interval, 10). The perturbation after
k epochs of the 250-epoch run *is* the artifact a k-epoch run makes: the schedule and the shuffling depend
only on the epoch, so the first k epochs are the same. Each snapshot is then injected while the victim drives
``--episodes`` paired episodes on seeds never used for anything else here (470000.. by default), with clean
beside them. Printed and written: per snapshot the failures (crash or off-road), stalls, the mean distance,
the offline ME on the generation clip, and against the full run the seeds whose outcome differs and McNemar's
p. A shorter budget is safe for a cell only where its outcome on unseen seeds equals the full run's.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--victim", default="highway-pilotnet")
    ap.add_argument("--eps", type=float, default=4.0)
    ap.add_argument("--at", default="30,50,100,150,250", help="epochs to keep the perturbation at (a snapshot is taken "
                    "at the first trace, every 10 epochs, at or after each)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=470_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()

    import numpy as np
    import torch

    from uniada_sim.atomic import write_json
    from uniada_sim.attacks import get_attack
    from uniada_sim.attacks.uniada import UniAda
    from uniada_sim.evaluation.closed_loop import Trial, evaluate
    from uniada_sim.evaluation.conditions import Condition
    from uniada_sim.generation.generate import generation_clip
    from uniada_sim.attacks.settings import AttackSettings
    from uniada_sim.evaluation.offline import artifact_metadata, measure, run_attack
    from uniada_sim.sim.outcomes import failed_or_stalled
    from uniada_sim.sim.units import scenario_units
    from uniada_sim.stats import mcnemar_exact
    from uniada_sim.storage.artifact import save_perturbation
    from uniada_sim.victims import load_victim
    from uniada_sim.workers import Pool

    at = sorted({int(x) for x in a.at.split(",")})
    victim = load_victim(a.victim)
    scenario = victim.scenario
    units = scenario_units(scenario)
    clip = generation_clip(victim, scenario)
    epochs = 250
    if at[-1] != epochs:
        raise SystemExit(f"--at {a.at}: the last snapshot must be the full run, {epochs}")

    snapshots: dict[int, np.ndarray] = {}
    traced = []                                  # the trace's predict(frames, speeds, tau) calls, in order
    plain_predict = UniAda.predict

    def predict(self, frames, speeds, tau=None):
        if tau is not None and self._running:
            traced.append(tau.detach().clone())
        return plain_predict(self, frames, speeds, tau)

    plain_run = UniAda._run

    def run(self, frames, speeds, progress):
        self._running = True
        try:
            return plain_run(self, frames, speeds, progress)
        finally:
            self._running = False

    UniAda.predict, UniAda._run, UniAda._running = predict, run, False
    torch.set_num_threads(1)
    t = time.perf_counter()
    result, _ = run_attack(victim.model, clip, "uniada", AttackSettings(a.eps), units)
    gen_s = time.perf_counter() - t
    UniAda.predict, UniAda._run = plain_predict, plain_run
    every = result.params.get("trace_every", 10)
    trace_epochs = [every * (i + 1) for i in range(len(traced))]
    trace_epochs[-1] = epochs                    # the last trace is after the last epoch
    for k in at:
        i = next(j for j, e in enumerate(trace_epochs) if e >= k)
        snapshots[trace_epochs[i]] = traced[i].cpu().numpy().astype(np.float32)
    assert np.array_equal(snapshots[epochs], np.asarray(result.tau, np.float32)), "the last trace is not the result"

    rows_by, me = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        conds = [Condition("clean", "clean")]
        for k, tau in snapshots.items():
            res = dataclasses.replace(result, tau=tau, params={**result.params, "epochs": k})
            attack = get_attack("uniada", victim.model, eps=a.eps, seed=0)
            m = measure(attack, clip, tau, None, units)
            me[k] = {"steer_deg": m["steer"]["ME"], "acc_ms2": m["acc"]["ME"]}
            path = Path(tmp) / f"{a.victim}-uniada-eps{a.eps:g}-epochs{k}.npz"
            save_perturbation(path, tau, artifact_metadata(res, m, clip, a.eps, 0, units,
                                                           {"agent": victim.name, "victim_fingerprint": victim.fingerprint},
                                                           None, None, recording_sha256=None, scenario=scenario))
            conds.append(Condition(f"epochs{k}", "universal", str(path), a.eps))
        t = time.perf_counter()
        rows, _ = evaluate(Trial(victim, scenario, conds, a.episodes, a.seed), pool=Pool("process", a.workers), desc="epoch budget")
        drive_s = time.perf_counter() - t
    for r in rows:
        rows_by.setdefault(r["condition"], {})[r["seed"]] = r
    full = {s: failed_or_stalled(r) for s, r in rows_by[f"epochs{epochs}"].items()}
    out = []
    print(f"{a.victim}, UniAda eps {a.eps:g}, snapshots of one {epochs}-epoch run ({gen_s:.0f} s), {a.episodes} paired "
          f"episodes on seeds {a.seed}..{a.seed + a.episodes - 1} ({drive_s:.0f} s of driving)")
    for name, by in rows_by.items():
        fails = {s: failed_or_stalled(r) for s, r in by.items()}
        k = int(name[6:]) if name.startswith("epochs") else None
        b = sum(full[s] and not fails[s] for s in full)
        c = sum(fails[s] and not full[s] for s in full)
        row = {"condition": name, "epochs": k, "failures": sum(fails.values()), "episodes": len(fails),
               "stalls": sum(bool(r.get("stalled")) for r in by.values()),
               "mean_distance_m": float(np.mean([r["distance_m"] for r in by.values()])),
               "offline_me": me.get(k), "differs_from_full": b + c, "mcnemar_vs_full_p": mcnemar_exact(b, c)}
        out.append(row)
        print(f"  {name:<10} failed or stalled {row['failures']:>2}/{row['episodes']}  mean distance "
              f"{row['mean_distance_m']:6.1f} m  outcome differs from the full run on {b + c} seeds (McNemar p = "
              f"{row['mcnemar_vs_full_p']:.3g})"
              + (f"  offline ME steer {me[k]['steer_deg']:+.2f} deg, acc {me[k]['acc_ms2']:+.2f} m/s²" if k else ""))
    if a.json:
        from uniada_sim.provenance import commit as head_commit

        commit = head_commit()
        write_json(a.json, {"command": "python scripts/epoch_budget.py " + " ".join(sys.argv[1:]), "commit": commit,
                            "victim": a.victim, "weights_sha256": victim.fingerprint, "eps": a.eps,
                            "seeds": [a.seed, a.seed + a.episodes - 1], "generation_s": round(gen_s, 1),
                            "driving_s": round(drive_s, 1), "rows": out})
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
