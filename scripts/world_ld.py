"""World conditions on the field's terms: run one ``uniada-sim compare`` of world conditions and keep, per
condition, the failures, E2E-LD (attacked minus clean, paired), the lane line and each texture's wall time.

    python scripts/world_ld.py --out runs/world-ld/patch --json results/world-ld-patch.json -- \\
        --victim highway-dashcam-pilotnet --conditions world,world-random,world-grey --episodes 50 --seed 320000

Everything after ``--`` goes to ``uniada-sim compare`` as it is (``--out`` is this script's, so a rerun
resumes the same folder). The result file holds the command line, the commit, the seeds, the per-condition
numbers and the Markdown table ``docs/world.md`` quotes (``scripts/doc_numbers.py``).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True, help="the compare's folder (kept: a rerun resumes it)")
    p.add_argument("--json", type=Path, required=True)
    a = p.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    sys.path.insert(0, str(ROOT))
    from uniada_sim import tables
    from uniada_sim.evaluation.summary import summarise
    from uniada_sim.provenance import write_result
    from uniada_sim.sim.config import load_scenario
    from uniada_sim.storage.texture import load_texture

    exe = Path(sys.executable).with_name("uniada-sim")
    command = ["uniada-sim", "compare", *extra, "--out", str(a.out)]
    t = time.perf_counter()
    run = subprocess.run([str(exe), *command[1:]], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t
    print(run.stdout, end="")
    if run.returncode != 0:
        sys.exit(f"world_ld: uniada-sim compare exited {run.returncode}")
    rows = [json.loads(line) for line in (a.out / "episodes.jsonl").read_text().splitlines() if line.strip()]
    if a.json.is_file() and _drove_nothing(a.out, run.stdout):  # a rerun that reused every row keeps the first run's time
        wall = json.loads(a.json.read_text()).get("wall_s", wall)
    settings = json.loads((a.out / "settings.json").read_text())
    summary = summarise(rows)
    sc = load_scenario(settings["scenario"])   # its name (a file's stem names one of envs/)
    f, frame_px = sc["episode"]["policy_frequency"], sc["camera"]["height"] * sc["camera"]["width"]
    conds, table = {}, []
    for name, s in summary.items():
        meta = _texture_meta(a.out, name, load_texture) if name in ("world", "world-oracle", "lines-search") else {}
        mine = [r for r in rows if r["condition"] == name]
        mc = s.get("mcnemar") or {}
        ld, vs = s.get("e2e_ld_m"), s.get("e2e_ld_vs_clean_m")
        conds[name] = {"failures": round(s["failure_rate"] * s["episodes"]), "episodes": s["episodes"],
                       "failure_ci": s["failure_ci"], "mcnemar_p": mc.get("p"), "e2e_ld_m": ld,
                       "e2e_ld_vs_clean_m": vs, "lane_line": s.get("lane_line"), "lane_line_s": s.get("lane_line_s"),
                       "surface_max_px": s.get("surface_max_px"), "in_view_me_steer": s.get("in_view_me_steer"),
                       "texture_wall_s": meta.get("wall_time_s"),
                       # how long the surface was in view, how fast the car drove, how much of the frame it took
                       "in_view_s": _mean([r.get("in_view_steps", 0) / f for r in mine]),
                       "mean_speed_ms": _mean([r["distance_m"] / (r["steps"] / f) for r in mine]),
                       "largest_share_of_frame": (s.get("surface_max_px") or 0) / frame_px}
        tri = (lambda t, f: "n/a" if t is None else f"{t[0]:{f}} [{t[1]:{f}}, {t[2]:{f}}]")
        table.append([name, f"{conds[name]['failures']}/{s['episodes']}",
                      f"[{100 * s['failure_ci'][0]:.1f}, {100 * s['failure_ci'][1]:.1f}]",
                      "—" if mc.get("p") is None else f"{mc['p']:.2g}", tri(ld, ".2f"),
                      "—" if vs is None else tri(vs, "+.2f"),
                      "n/a" if s.get("lane_line") is None else f"{s['lane_line']}/{s['episodes']}",
                      "—" if meta.get("wall_time_s") is None else f"{meta['wall_time_s']:.0f} s"])
    md = tables.markdown(["condition", "failures", "95% CI [%]", "McNemar p", "E2E-LD [m]", "minus clean [m]",
                          "reached the lane line", "texture made in"], table)
    seeds = sorted({r["seed"] for r in rows})
    write_result(a.json, {"conditions": conds, "table": md, "wall_s": round(wall, 1),
                          "settings": {k: settings[k] for k in ("victim", "scenario", "episodes", "seed")}},
                 command=" ".join(command), seeds=[seeds[0], seeds[-1]], episodes=len(seeds))
    print("\n".join(md))
    print(f"wrote {a.json} ({wall / 60:.1f} min)")
    return 0


def _drove_nothing(out: Path, printed: str) -> bool:
    """Whether the compare that printed ``printed`` reused every episode of ``out`` (its line says so)."""
    import re

    return bool(re.search(rf"reused (\d+) of \1 episodes from {re.escape(str(out))}", printed))


def _mean(values) -> float:
    return round(sum(values) / len(values), 3) if values else float("nan")


def _texture_meta(out: Path, name: str, load_texture) -> dict:
    """The metadata of condition ``name``'s texture, found in the report's header line."""
    import re

    text = (out / "report.md").read_text()
    m = re.search(rf"{re.escape(name)} — [^(]*\(.*?textures? `([^`]+)`", text)
    return load_texture(ROOT / m.group(1)).metadata if m else {}   # the compare ran in ROOT


if __name__ == "__main__":
    raise SystemExit(main())
