"""Run the README's main job exactly as the README gives it, and keep its printed answer and numbers.

    python scripts/main_job.py --json results/main-job.json

Runs ``uniada-sim compare`` (no arguments but ``--out``, into a fresh folder), keeps the lines it prints that
answer the question (one verdict per condition and the table), and the per-condition numbers the report is
made from (failures, episodes, McNemar p, the online ME of the steering with its interval, the mean
distance), with the wall time. The README's answer block and its sentences are quoted from this file
(``scripts/doc_numbers.py``).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMAND = ["uniada-sim", "compare"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", type=Path, required=True)
    a = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from uniada_sim.evaluation.summary import summarise
    from uniada_sim.provenance import write_result
    from uniada_sim.stats import mcnemar_exact

    exe = Path(sys.executable).with_name("uniada-sim")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "compare"
        t = time.perf_counter()
        run = subprocess.run([str(exe), "compare", "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if run.returncode != 0:
            sys.exit(f"main_job: uniada-sim compare exited {run.returncode}: {run.stderr.strip().splitlines()[-1:]}")
        rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines() if line.strip()]
        settings = json.loads((out / "settings.json").read_text())
    answer = [ln for ln in run.stdout.splitlines() if ln.startswith(("yes:", "no:", "| ", "|---"))]
    summary = summarise(rows)
    conds = {}
    clean = {r["seed"]: bool(r["failure"]) for r in rows if r["condition"] == "clean"}
    for name, s in summary.items():
        mine = {r["seed"]: bool(r["failure"]) for r in rows if r["condition"] == name}
        b = sum(clean[x] and not f for x, f in mine.items())
        c = sum(f and not clean[x] for x, f in mine.items())
        conds[name] = {"failures": sum(mine.values()), "episodes": len(mine), "mcnemar_p": mcnemar_exact(b, c),
                       "mean_distance_m": s["mean_distance_m"], "online_me_steer_deg": s.get("online_me_steer_deg"),
                       "online_me_acc_ms2": s.get("online_me_acc_ms2")}
    seeds = sorted({r["seed"] for r in rows})
    write_result(a.json, {"printed_answer": answer, "conditions": conds, "wall_s": round(wall, 1),
                          "settings": {k: v for k, v in settings.items() if k in ("victim", "scenario", "eps",
                                                                                   "episodes", "seed", "conditions")}},
                 command=" ".join(COMMAND), seeds=[seeds[0], seeds[-1]], episodes=len(seeds))
    print("\n".join(answer))
    print(f"wrote {a.json} ({wall / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
