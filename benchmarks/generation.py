"""Artifacts made one after another against side by side (``generate.make_all``), as bench, sweep and compare
make the ones they lack.

Usage: python benchmarks/generation.py [--victim highway-pilotnet] [--artifacts 2] [--epochs 60] [--workers 2]

Makes ``--artifacts`` UniAda artifacts at eps 2 (clips 0, 1, ...: disjoint clips of the victim's driving) in a
fresh folder, first in order in this process (one torch thread, the command line's default), then in another
fresh folder side by side on a local pool of ``--workers``. Prints both wall times, their ratio measured in
this one run, and whether the files hold the same perturbations. Close other work first: side by side needs
the free cores.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def make(victim, artifacts: int, epochs: int, pool) -> tuple[float, list]:
    from uniada_sim.generation.generate import Generation, make_all
    from uniada_sim.storage.artifact import load_perturbation

    gens = [Generation(victim, victim.scenario, "uniada", 2.0, params={"epochs": epochs}, clip=k)
            for k in range(artifacts)]
    t0 = time.perf_counter()
    make_all(gens, pool, log=lambda *a: None)
    paths = [g.ensure(log=lambda *a: None, progress=False) for g in gens]
    wall = time.perf_counter() - t0
    return wall, [load_perturbation(p).tau for p in paths]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--victim", default="highway-pilotnet")
    ap.add_argument("--artifacts", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from uniada_sim.victims import load_victim
    from uniada_sim.workers import Pool

    victim = load_victim(args.victim)
    res = {}
    for name, pool in (("in order", Pool("serial")), ("side by side", Pool("process", args.workers))):
        with tempfile.TemporaryDirectory() as tmp:
            os.chdir(tmp)  # generated artifacts go to runs/perturbations here: nothing is found, all is made
            res[name] = make(victim, args.artifacts, args.epochs, pool)
    os.chdir(Path(__file__).resolve().parents[1])
    same = all(np.array_equal(a, b) for a, b in zip(res["in order"][1], res["side by side"][1]))
    print(f"{args.artifacts} UniAda artifacts of {args.victim}, {args.epochs} epochs each, {os.cpu_count()} cores")
    for name, (wall, _) in res.items():
        print(f"{name:13s} {wall:8.1f} s")
    print(f"side by side ({args.workers} workers) vs in order: wall x{res['side by side'][0] / res['in order'][0]:.2f}; "
          f"the same perturbations: {same}")


if __name__ == "__main__":
    main()
