"""The closed loop on a Ray cluster of one node, then two, on this machine: episodes/s, and rows identical to the
local pool's.

Usage: python benchmarks/ray_nodes.py [--episodes 6] [--port 6393] [--json results/ray-nodes.json]

Starts a Ray head with one CPU (``ray start --head --num-cpus 1``), drives ``--episodes`` episodes each of
clean and fgsm-online (eps 2, a gradient every step) of the shipped highway-pilotnet through ``--backend ray``
(RAY_ADDRESS), then adds a second one-CPU node (``ray start --address``) and drives the same jobs again; last
the same jobs on the local process pool (2 workers). Prints episodes/s for 1 and 2 nodes, their ratio, and
whether every row (all fields but the resume key) is identical across the three runs. ``ray stop --force``
at the end, also on a failure.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
from uniada_sim.evaluation.closed_loop import Condition, Trial, evaluate
from uniada_sim.victims import load_victim
from uniada_sim.workers import Pool
backend, episodes = sys.argv[1], int(sys.argv[2])
if backend == "ray":
    import ray
    ray.init(log_to_driver=False)
    nodes = len([n for n in ray.nodes() if n["Alive"]])
else:
    nodes = 0
conds = [Condition("clean", "clean"), Condition("fgsm-online@2", "fgsm-online", None, 2.0)]
victim = load_victim("highway-pilotnet")
t = time.perf_counter()
rows, _ = evaluate(Trial(victim, "highway", conds, episodes, 480000), pool=Pool(backend, 2))
dt = time.perf_counter() - t
print(json.dumps({"nodes": nodes, "s": dt, "rows": [{k: v for k, v in r.items() if k != "key"} for r in rows]}))
"""


def child(backend: str, episodes: int, env: dict) -> dict:
    p = subprocess.run([sys.executable, "-c", CHILD, backend, str(episodes)], capture_output=True, text=True,
                       env={**env, "TQDM_DISABLE": "1"}, cwd=ROOT, timeout=3600)
    if p.returncode:
        raise SystemExit(f"{backend}: failed\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--port", type=int, default=6393)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    ray_cli = shutil.which("ray") or os.path.join(os.path.dirname(sys.executable), "ray")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "SDL_NO_SIGNAL_HANDLERS": "1"}
    common = ["--num-cpus", "1", "--disable-usage-stats"]
    runs = {}
    try:
        subprocess.run([ray_cli, "start", "--head", "--port", str(a.port), "--include-dashboard", "false", *common],
                       check=True, capture_output=True, env=env, timeout=120)
        addr = {**env, "RAY_ADDRESS": f"127.0.0.1:{a.port}"}
        runs["ray, 1 node"] = child("ray", a.episodes, addr)
        subprocess.run([ray_cli, "start", "--address", f"127.0.0.1:{a.port}", *common],
                       check=True, capture_output=True, env=env, timeout=120)
        time.sleep(3)
        runs["ray, 2 nodes"] = child("ray", a.episodes, addr)
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, env=env, timeout=120)
    runs["local pool, 2 workers"] = child("process", a.episodes, env)
    n = 2 * a.episodes
    base = runs["local pool, 2 workers"]["rows"]
    for name, r in runs.items():
        print(f"{name:<22} nodes {r['nodes']}  {n} episodes in {r['s']:6.1f} s = {n / r['s']:.3f} episodes/s  "
              f"rows {'IDENTICAL to' if r['rows'] == base else 'DIFFER from'} the local pool's")
    one, two = runs["ray, 1 node"], runs["ray, 2 nodes"]
    print(f"2 nodes against 1: {one['s'] / two['s']:.2f}x the episodes/s (each node one CPU of this 2-core machine)")
    if a.json:
        from uniada_sim.atomic import write_json

        from uniada_sim.provenance import commit as head_commit

        commit = head_commit()
        write_json(a.json, {"command": "python benchmarks/ray_nodes.py " + " ".join(sys.argv[1:]), "commit": commit,
                            "seeds": [480000, 480000 + a.episodes - 1], "episodes": n,
                            "runs": {k: {"nodes": v["nodes"], "s": round(v["s"], 1),
                                         "episodes_per_s": round(n / v["s"], 3),
                                         "rows_identical_to_local": v["rows"] == base} for k, v in runs.items()},
                            "speedup_2_vs_1_node": round(one["s"] / two["s"], 2)})
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
