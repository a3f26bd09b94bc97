"""What random restarts add to pgd-online (PA with enough steps to reach eps): the per-frame ME of the
search from zero against the best of it and R searches from random starts, on each victim's own driving.

    python benchmarks/pgd_restarts.py --victims highway-pilotnet,highway-cilrs --restarts 2 --json results/pgd-restarts.json

The bench's pgd-online takes restarts only if they raise the mean ME by more than ``--margin`` (default 5%)
on some victim and eps; the verdict is printed and written (standard-v2's choice is this file's verdict).
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--victims", default="highway-pilotnet,highway-cilrs,highway-pilotnet-uat,highway-dashcam-cilrs")
    p.add_argument("--eps", default="2,4,8")
    p.add_argument("--restarts", type=int, default=2)
    p.add_argument("--frames", type=int, default=30, help="frames of the generation clip (default 30)")
    p.add_argument("--margin", type=float, default=0.05)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)

    import torch

    from uniada_sim.generation.generate import generation_clip
    from uniada_sim.attacks.settings import AttackSettings
    from uniada_sim.evaluation.offline import run_attack
    from uniada_sim.sim.units import scenario_units
    from uniada_sim.victims import load_victim

    torch.set_num_threads(1)
    runs = []
    for spec in [s for s in a.victims.split(",") if s]:
        v = load_victim(spec)
        clip = generation_clip(v, v.scenario)
        clip = replace(clip, frames=clip.frames[:a.frames], speeds=clip.speeds[:a.frames])
        units = scenario_units(v.scenario)
        for eps in [float(e) for e in a.eps.split(",")]:
            row = {"victim": spec, "eps": eps}
            for r in (0, a.restarts):
                t = time.perf_counter()
                _, m = run_attack(v.model, clip, "pa", AttackSettings(eps, {"pa": "reach-bound"}, {"pa": {"restarts": r}}), units)
                row[f"me_steer_r{r}"] = m["steer"]["ME"]
                row[f"me_acc_r{r}"] = m["acc"]["ME"]
                row[f"s_r{r}"] = round(time.perf_counter() - t, 2)
            gain = max((row[f"me_{o}_r{a.restarts}"] - row[f"me_{o}_r0"]) / abs(row[f"me_{o}_r0"])
                       if row[f"me_{o}_r0"] else 0.0 for o in ("steer", "acc"))
            row["gain"] = gain
            runs.append(row)
            print(f"{spec} eps {eps:g}: ME steer {row['me_steer_r0']:.3f} -> {row[f'me_steer_r{a.restarts}']:.3f}, "
                  f"acc {row['me_acc_r0']:.3f} -> {row[f'me_acc_r{a.restarts}']:.3f} ({100 * gain:+.1f}% at best); "
                  f"{row['s_r0']:.1f} s -> {row[f's_r{a.restarts}']:.1f} s", flush=True)
    best = max(r["gain"] for r in runs)
    take = best > a.margin
    verdict = (f"restarts raise the ME by at most {100 * best:+.1f}% (margin {100 * a.margin:.0f}%): "
               + (f"pgd-online takes {a.restarts} restarts" if take else "pgd-online takes none"))
    print(verdict)
    if a.json:
        from uniada_sim.provenance import write_result

        write_result(a.json, {"restarts": a.restarts, "frames": a.frames, "runs": runs, "best_gain": best,
                              "take_restarts": take, "verdict": verdict},
                     command="python benchmarks/pgd_restarts.py " + " ".join(argv if argv is not None else sys.argv[1:]))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
