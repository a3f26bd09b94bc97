"""Time of a full all-methods x 5-runs offline evaluation on one clip, and offline frames/s.

Usage:
  python benchmarks/offline_full.py [--model cilrs:random] [--dataset carla100:PATH] [--runs 5]
                                    [--probe 0.02] [--full] [--device cpu]

Every iterative method runs twice, with ``--probe`` and twice ``--probe`` of its iterations
(UniAda family: epochs, DeepBillboard: iterations, DeepManeuver: iterations); the difference gives the
cost per iteration, the rest the fixed cost (clean predictions, final evaluation), and a full run
is fixed + default iterations x per-iteration. FGSM and PA always run in full. ``--full`` runs everything for real instead (for a GPU). The architecture,
not the weights, sets the cost, so the untrained ``cilrs:random`` / ``mt:random`` victims time the
paper's CILRS / MotionTransformer exactly.

Default clip: the Carla100 ``pedestrian`` episode of ../shared/datasets/uniada-clips (18 frames,
88x200) when present, else a synthetic clip of the same size.
Prints, per method: seconds per run measured and the extrapolated seconds for ``runs`` full runs;
then the total and the offline inference rate (frames/s, forward only).
"""
from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from uniada_sim.attacks import ATTACKS, get_attack
from uniada_sim.evaluation.offline import bind_clips, dataset_clips
from uniada_sim.storage.clip import Clip
from uniada_sim.victims import load_victim

CLIPS = Path(os.environ.get("UNIADA_CLIPS", Path(__file__).resolve().parents[2] / "shared/datasets/uniada-clips"))
#: the iteration knob of each universal method (its default is read from the attack); others run in full
KNOB = {"uniada": "epochs", "uniequal": "epochs", "single-steer": "epochs", "single-acc": "epochs",
        "deepbillboard": "iterations", "deepmaneuver": "iterations"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="cilrs:random")
    p.add_argument("--dataset", default=None, help="PREFIX:PATH (default: the shared Carla100 pedestrian clip)")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--probe", type=float, default=0.02, help="fraction of each method's iterations actually run")
    p.add_argument("--full", action="store_true", help="run every method in full, runs times")
    p.add_argument("--eps", type=float, default=2.0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    t0 = time.perf_counter()
    _v = load_victim(args.model)
    model, units, label = _v.model, _v.units, _v.label
    model.to(args.device)
    spec = args.dataset or (f"carla100:{CLIPS / 'carla100/pedestrian'}" if (CLIPS / "carla100").is_dir() else None)
    if spec:
        clips = dataset_clips([spec])
    else:
        rng = np.random.default_rng(0)
        clips = [Clip("synthetic", rng.integers(0, 256, (18, 88, 200, 3), dtype=np.uint8),
                      np.tile(np.float32([[5.0, 2.0]]), (18, 1)), "synthetic")]
    clips = bind_clips(model, clips)
    clip = clips[0]
    t_load = time.perf_counter() - t0
    print(f"victim {label} on {args.device} ({torch.get_num_threads()} threads); clip {clip.name}: "
          f"{len(clip.frames)} frames {clip.frames.shape[1]}x{clip.frames.shape[2]}, decoded and prepared "
          f"once in {t_load:.1f} s")

    total = 0.0
    for method in ATTACKS:
        knob = KNOB.get(method)

        def timed(kw, runs=1):
            attack = get_attack(method, model, eps=args.eps, seed=0, device=args.device, **kw)
            t = time.perf_counter()
            for _ in range(runs):
                attack.generate(clip.frames, clip.speeds)
            return (time.perf_counter() - t) / runs

        if knob is None or args.full:
            per_run, what = timed({}, args.runs if args.full else 1), "full run"
        else:  # two probes separate the fixed cost (clean predictions, final evaluation) from the per-iteration cost
            name = knob
            full = getattr(get_attack(method, model, eps=args.eps, device=args.device), name)
            n1 = max(1, math.ceil(full * args.probe))
            t1, t2 = timed({name: n1}), timed({name: 2 * n1})
            per_iter = max(t2 - t1, 0.0) / n1
            per_run = max(t1 - n1 * per_iter, 0.0) + full * per_iter
            what = f"{name} {n1}: {t1:.2f} s, {2 * n1}: {t2:.2f} s"
        total += per_run * args.runs
        print(f"  {method:<14} {what:<34} {per_run:8.1f} s per full run -> {per_run * args.runs:8.1f} s "
              f"for {args.runs} runs", flush=True)
    how = "measured" if args.full else "extrapolated from the probes"
    print(f"full evaluation, all {len(ATTACKS)} methods x {args.runs} runs on one clip: {total:.0f} s "
          f"= {total / 60:.1f} min ({how}) + {t_load:.1f} s loading")
    # offline frames/s: clean + attacked prediction of the clip, as the metrics do it
    attack = get_attack("fgsm", model, eps=args.eps, device=args.device)
    f, s = attack.prepare(clip.frames, clip.speeds)
    t = time.perf_counter()
    for _ in range(3):
        attack.predict(f, s)
    fps = 3 * len(clip.frames) / (time.perf_counter() - t)
    print(f"offline inference: {fps:.1f} frames/s (forward only, batch {attack.batch_eval})")


if __name__ == "__main__":
    main()
