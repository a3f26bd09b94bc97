"""What each defence costs: the forward (closed-loop step, one frame) and the forward + input gradient (an
attack's step, a batch), against the same victim undefended, interleaved in one run.

    python benchmarks/defences.py [--victim highway-pilotnet] [--repeats 20]

Prints per defence the median milliseconds and the ratio to the undefended victim.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

DEFENCES = ["jpeg", "jpeg?bpda=approx", "median", "bits", "blur", "smooth?eot=1", "smooth"]


def _pair(ref, fn, repeats: int) -> tuple[float, float]:
    """Median ms of ``ref`` and of ``fn``, run alternately (a loaded host slows both alike)."""
    ref(), fn()
    a, b = [], []
    for _ in range(repeats):
        for f, out in ((ref, a), (fn, b)):
            t0 = time.perf_counter()
            f()
            out.append(time.perf_counter() - t0)
    return statistics.median(a) * 1000, statistics.median(b) * 1000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--victim", default="highway-pilotnet")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--batch", type=int, default=16)
    args = p.parse_args()
    from uniada_sim.generation.generate import generation_clip
    from uniada_sim.victims import load_victim

    torch.set_num_threads(1)
    base = load_victim(args.victim)
    clip = generation_clip(base, base.scenario)
    one = torch.tensor(clip.frames[:1]).float()
    batch = torch.tensor(clip.frames[:args.batch]).float()
    speeds = torch.tensor(clip.speeds[:args.batch])

    def step(v, x):
        return lambda: v.act(x, speeds[:len(x)])

    def grad(v, x):
        def run():
            xx = x.clone().requires_grad_()
            v.model(xx, speeds[:len(x)])[:, 1].sum().backward()
        return run

    print(f"{args.victim}, 1 torch thread; each defence timed alternately with the undefended victim")
    print(f"{'defence':<20} {'closed-loop step (1 frame) ms':>30} {'x':>6} {f'attack step ({args.batch} frames) ms':>28} {'x':>7}")
    for d in DEFENCES:
        v = load_victim(f"{args.victim}+{d}")
        r1, s1 = _pair(step(base, one), step(v, one), args.repeats)
        r2, s2 = _pair(grad(base, batch), grad(v, batch), max(3, args.repeats // 4))
        print(f"{d:<20} {f'{s1:.2f} vs {r1:.2f}':>30} {s1 / r1:>6.2f} {f'{s2:.0f} vs {r2:.0f}':>28} {s2 / r2:>7.2f}")

if __name__ == "__main__":
    main()
