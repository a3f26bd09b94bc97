"""Can a universal generation run in float32 and still give one artifact on every CPU?

Usage: python benchmarks/generation_precision.py [--victim highway-pilotnet] [--epochs 250] [--grids 0,64,4]
       [--workers 2]

Makes UniAda (eps 2, the authors' settings) on the victim's generation clip under every ATen CPU capability
this CPU has (``ATEN_CPU_CAPABILITY`` default / avx2 / avx512), in float64 (the project's default) and in
float32 with the perturbation held on a fixed grid of 1/G levels after every step (G = 0: no grid), each in
a fresh process on one thread. Prints per run the wall time and the artifact's SHA-256, and per precision
whether every capability gave the same artifact (else how many values differ and by how much), and the
float32 / float64 time ratio measured in this run. A grid coarse enough to absorb float32's differences
rounds UniAda's steps (a few thousandths of a level) away: such a run is flagged NO-OP, never counted
as a reproducible artifact.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from repro_digest import capabilities  # noqa: E402

CHILD = r"""
import hashlib, json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from uniada_sim.attacks.uniada import UniAda
from uniada_sim.generation.generate import generation_clip
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.evaluation.offline import run_attack
from uniada_sim.sim.units import scenario_units
from uniada_sim.victims import load_victim

spec, precision, grid, epochs, out = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
if grid > 0:  # tau on a grid of 1/grid levels after every step (the bound stays exact: eps is a whole level)
    plain = UniAda.project
    UniAda.project = lambda self, tau: torch.round(plain(self, tau) * grid) / grid
victim = load_victim(spec, precision=precision)
clip = generation_clip(load_victim(spec, precision="float64"), victim.scenario)   # the same frames for every run
t = time.perf_counter()
result, _ = run_attack(victim.model, clip, "uniada", AttackSettings(2.0, params={"uniada": {"epochs": epochs}}), scenario_units(victim.scenario))
dt = time.perf_counter() - t
tau = np.asarray(result.tau, np.float32)
np.save(out, tau)
print(json.dumps({"s": dt, "sha": hashlib.sha256(tau.tobytes()).hexdigest(), "max_tau": float(np.abs(tau).max()),
                  "at_bound": float((np.abs(tau) == 2.0).mean())}))
"""


def run(args) -> dict:
    cap, precision, grid, a = args
    out = Path(a.tmp) / f"{cap}-{precision}-{grid:g}.npy"
    env = {**os.environ, "ATEN_CPU_CAPABILITY": cap, "TQDM_DISABLE": "1", "UNIADA_SIM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-c", CHILD, a.victim, precision, str(grid), str(a.epochs), str(out)],
                       env=env, capture_output=True, text=True, cwd=ROOT)
    if p.returncode:
        raise SystemExit(f"{cap} {precision} grid {grid:g}: failed\n{p.stderr[-2000:]}")
    return {"cap": cap, "precision": precision, "grid": grid, "path": out, **json.loads(p.stdout.strip().splitlines()[-1])}


def main() -> int:
    import numpy as np
    import tempfile

    ap = argparse.ArgumentParser()
    ap.add_argument("--victim", default="highway-pilotnet")
    ap.add_argument("--epochs", type=int, default=250)
    ap.add_argument("--grids", default="0,64,4", help="float32 grids, 1/G levels (0: none)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the runs and verdicts here (with the command, "
                    "commit and CPU that made them)")
    a = ap.parse_args()
    caps = capabilities()
    with tempfile.TemporaryDirectory() as tmp:
        a.tmp = tmp
        runs = [(c, "float64", 0.0, a) for c in caps] + [(c, "float32", float(g), a) for g in a.grids.split(",")
                                                          for c in caps]
        with ThreadPoolExecutor(a.workers) as ex:
            res = list(ex.map(run, runs))
        print(f"victim {a.victim}, UniAda eps 2, {a.epochs} epochs, one thread per run, capabilities {', '.join(caps)}")
        for r in res:
            print(f"  {r['cap']:<8} {r['precision']} grid {'1/' + format(r['grid'], 'g') if r['grid'] else 'none':<7} "
                  f"{r['s']:7.1f} s  sha256 {r['sha'][:16]}  max |tau| {r['max_tau']:.3g} levels, "
                  f"{100 * r['at_bound']:.1f}% of values at eps")
        verdicts = []
        groups: dict = {}
        for r in res:
            groups.setdefault((r["precision"], r["grid"]), []).append(r)
        base = {r["cap"]: r["s"] for r in groups[("float64", 0.0)]}
        for (prec, grid), rs in groups.items():
            taus = [np.load(r["path"]) for r in rs]
            diff = [(int((t != taus[0]).sum()), float(np.abs(t - taus[0]).max())) for t in taus[1:]]
            same = len({r["sha"] for r in rs}) == 1
            noop = max(r["max_tau"] for r in rs) == 0.0
            ratio = np.median([r["s"] / base[r["cap"]] for r in rs])
            verdicts.append({"precision": prec, "grid_per_level": grid, "identical": same, "noop": noop,
                             "values_differing": [n for n, _ in diff], "max_difference_levels": [m for _, m in diff],
                             "time_vs_float64": float(ratio)})
            print(f"{prec} grid {'1/' + format(grid, 'g') if grid else 'none'}: "
                  + ("NO-OP: tau is zero everywhere (the grid rounds every step away), so the equality says nothing; "
                     if noop else "")
                  + ("ONE artifact on every capability" if same else
                     "DIFFERS across capabilities: " + ", ".join(f"{n} of {taus[0].size} values, max {m:.3g} levels"
                                                                  for n, m in diff))
                  + f"; time vs float64 (same capability, median) {ratio:.2f}x")
        if a.json:
            from uniada_sim.atomic import write_json

            from uniada_sim.provenance import commit as head_commit, cpu as host_cpu

            commit = head_commit()
            cpu = host_cpu()
            write_json(a.json, {"command": "python benchmarks/generation_precision.py " + " ".join(sys.argv[1:]),
                                "commit": commit, "cpu": cpu, "victim": a.victim, "epochs": a.epochs,
                                "runs": [{k: v for k, v in r.items() if k != "path"} for r in res],
                                "verdicts": verdicts})
            print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
