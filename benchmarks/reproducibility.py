"""Reproducibility across CPUs: the main job's rows under each candidate arithmetic and CPU setting.

Usage: python benchmarks/reproducibility.py [--agent highway-pilotnet] [--episodes 4] [--parallel 2]

Every setting drives the main job's conditions (clean, the shipped UniAda artifact, uniform noise
at the same eps) on the same seeds in a fresh process, serially, and prints the rows' digest, the
distances and the wall time. A candidate reproduces when its digest is the same under every CPU
setting: torch's kernels (``ATEN_CPU_CAPABILITY`` default / avx2), oneDNN on / off, 1 / 2 threads,
numpy's dispatch limited to its baseline (``NPY_DISABLE_CPU_FEATURES``). Candidates:

* ``float32``: the victim as loaded (the arithmetic before precision.py);
* ``float32-round``: float32, the executed action rounded to 1e-3 of its range;
* ``float64``: :class:`uniada_sim.victims.precision.Float64Forward`, the shipped default.

The last line gives the cost of float64 over float32 (wall time, same CPU setting, one run each).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

CHILD = r"""
import hashlib, json, os, sys, time
import torch
if os.environ.get("REPRO_NO_ONEDNN"):
    torch.backends.mkldnn.enabled = False
import uniada_sim.victims as victims
from uniada_sim.evaluation.closed_loop import Condition, Trial, evaluate
from uniada_sim.workers import Pool

agent, episodes, seed, candidate = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
load = victims.load_victim

def load_candidate(spec, device="cpu", precision=None):
    v = load(spec, device, "float64" if candidate == "float64" else "float32")
    if candidate == "float32-round":
        inner = v.model
        class Rounded(torch.nn.Module):
            def forward(self, f, m):
                return torch.round(inner(f, m) * 1000) / 1000
        v.model = Rounded()
    return v

victims.load_victim = load_candidate
threads = int(os.environ.get("REPRO_THREADS", "1"))
import uniada_sim.evaluation.closed_loop as cl
row_of = cl.episode_row
def episode_row(job):
    out = row_of(job)
    torch.set_num_threads(threads)  # episode_row pins 1 thread; this setting overrides it for the next job
    return out
cl.episode_row = episode_row
torch.set_num_threads(threads)
victim = load_candidate(agent)
pert = f"perturbations/{victim.name}-uniada-eps2.npz"
conds = [Condition("clean", "clean"), Condition("uniada", "universal", pert, 2.0), Condition("noise", "noise-uniform", None, 2.0)]
t = time.perf_counter()
rows, _ = evaluate(Trial(victim, victim.scenario, conds, episodes, seed), pool=Pool("serial"))
wall = time.perf_counter() - t
rows = [{k: v for k, v in r.items() if k != "key"} for r in rows]
digest = hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()[:12]
print(json.dumps({"digest": digest, "wall_s": round(wall, 1),
                  "distances": [round(r["distance_m"], 3) for r in rows]}))
"""

SETTINGS = {  # name -> environment
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "default": {"ATEN_CPU_CAPABILITY": "default"},
    "avx2, 2 threads": {"ATEN_CPU_CAPABILITY": "avx2", "REPRO_THREADS": "2"},
    "avx2, oneDNN off": {"ATEN_CPU_CAPABILITY": "avx2", "REPRO_NO_ONEDNN": "1"},
    "numpy baseline": {"ATEN_CPU_CAPABILITY": "avx2", "NPY_DISABLE_CPU_FEATURES": "AVX2 FMA3 F16C AVX"},
}
PLAN = [("float32", s) for s in ("avx2", "default", "avx2, oneDNN off")] + \
       [("float32-round", s) for s in ("avx2", "default")] + [("float64", s) for s in SETTINGS]


def run(agent: str, episodes: int, seed: int, candidate: str, setting: str) -> dict:
    env = {**os.environ, **SETTINGS[setting], "PYTHONHASHSEED": "0", "TQDM_DISABLE": "1"}
    out = subprocess.run([sys.executable, "-c", CHILD, agent, str(episodes), str(seed), candidate], env=env,
                         capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"{candidate} / {setting} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="highway-pilotnet")
    ap.add_argument("--episodes", type=int, default=4, help="paired episodes per condition (3 conditions)")
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--parallel", type=int, default=2, help="settings run at once (each one process, 1 thread)")
    args = ap.parse_args()
    t = time.perf_counter()
    with ThreadPoolExecutor(args.parallel) as ex:
        futures = {(c, s): ex.submit(run, args.agent, args.episodes, args.seed, c, s) for c, s in PLAN}
        res = {k: f.result() for k, f in futures.items()}
    print(f"{args.agent}: clean / uniada eps 2 / noise eps 2, {args.episodes} seeds from {args.seed} "
          f"({time.perf_counter() - t:.0f} s in all)")
    print(f"{'candidate':14s} {'CPU setting':18s} {'rows digest':12s} {'wall s':>7s}  distances [m]")
    for (c, s), r in res.items():
        print(f"{c:14s} {s:18s} {r['digest']:12s} {r['wall_s']:7.1f}  {' '.join(f'{d:.1f}' for d in r['distances'])}")
    for c in dict.fromkeys(c for c, _ in PLAN):
        digests = {r["digest"] for (cc, _), r in res.items() if cc == c}
        print(f"{c}: {'identical' if len(digests) == 1 else 'DIFFERS'} across "
              f"{sum(cc == c for cc, _ in PLAN)} settings ({len(digests)} distinct digests)")
    ratio = res[("float64", "avx2")]["wall_s"] / res[("float32", "avx2")]["wall_s"]
    print(f"cost of float64 over float32 (avx2, 1 thread, the same rows' work): {ratio:.2f}x wall time "
          "(one run each, measured side by side)")


if __name__ == "__main__":
    main()
