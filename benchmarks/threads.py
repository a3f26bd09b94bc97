"""Torch threads of in-process work (UniAda generation) on an idle and on a loaded host.

Usage: python benchmarks/threads.py [--epochs 20] [--threads 1,2]

Generates UniAda on the shipped agent's 60-frame generation clip with each thread count, first on
the host as it is ("idle": close other work first), then beside one busy process per core
("loaded", the shared-host case). Prints wall time, the process's CPU time and CPU per wall second
for each; the ratios in the last lines are measured in this one run. ``UNIADA_SIM_THREADS`` sets the
count the command line uses (default: torch's, the cores).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time

CHILD = r"""
import resource, sys, time, torch
torch.set_num_threads(int(sys.argv[1]))
from uniada_sim.victims import load_victim
from uniada_sim.generation.generate import generation_clip
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.evaluation.offline import run_attack
from uniada_sim.sim.units import scenario_units
v = load_victim("highway-pilotnet")
clip = generation_clip(v, "highway")
r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
run_attack(v.model, clip, "uniada", AttackSettings(2.0, params={"uniada": {"epochs": int(sys.argv[2])}}), scenario_units("highway"))
r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
print(t1 - t0, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
"""


def _spin(stop):
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def run(threads: int, epochs: int) -> tuple[float, float]:
    out = subprocess.run([sys.executable, "-c", CHILD, str(threads), str(epochs)], capture_output=True, text=True,
                         env={**os.environ, "TQDM_DISABLE": "1"})
    if out.returncode:
        raise SystemExit(out.stderr[-2000:])
    wall, cpu = map(float, out.stdout.split()[-2:])
    return wall, cpu


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--threads", default="1,2")
    args = ap.parse_args()
    counts = [int(t) for t in args.threads.split(",")]
    res = {}
    for t in counts:
        res[("idle", t)] = run(t, args.epochs)
    stop = mp.Event()
    busy = [mp.Process(target=_spin, args=(stop,), daemon=True) for _ in range(os.cpu_count() or 1)]
    for p in busy:
        p.start()
    try:
        for t in counts:
            res[("loaded", t)] = run(t, args.epochs)
    finally:
        stop.set()
        for p in busy:
            p.join()
    print(f"UniAda, {args.epochs} epochs on 60 frames, {os.cpu_count()} cores; loaded = {len(busy)} busy processes")
    print(f"{'host':7s} {'threads':>7s} {'wall s':>8s} {'CPU s':>8s} {'CPU/wall':>9s}")
    for (host, t), (wall, cpu) in res.items():
        print(f"{host:7s} {t:7d} {wall:8.1f} {cpu:8.1f} {cpu / wall:9.2f}")
    if len(counts) >= 2:
        a, b = counts[0], counts[-1]
        for host in ("idle", "loaded"):
            (wa, ca), (wb, cb) = res[(host, a)], res[(host, b)]
            print(f"{host}: {b} threads vs {a}: wall x{wb / wa:.2f}, CPU x{cb / ca:.2f}")


if __name__ == "__main__":
    main()
