"""The reproducibility digest: a small drive + compare grid, run under every torch CPU capability this
CPU has, must give the same rows, and the rows must match the digest committed in
``tests/data/repro-digest.json``.

Usage: python scripts/repro_digest.py            # print each capability's digest, check the committed one
       python scripts/repro_digest.py --write    # after an intended change of trajectories: commit the new one

The grid: the shipped ``highway-pilotnet`` on the highway scenario cut to 20 s (100 policy steps), seeds 100000-100001,
conditions clean, expert, the shipped UniAda artifact (eps 2) and FGSM online (eps 2, gradients every
step). Rows are compared without their resume key (which holds the code's digest). The test
``tests/test_reproducibility.py`` runs the check; exit status 1 when a digest differs.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DIGEST_FILE = ROOT / "tests" / "data" / "repro-digest.json"
SEED, EPISODES, DURATION_S = 100000, 2, 20

CHILD = r"""
import hashlib, json, sys
from uniada_sim.evaluation.closed_loop import Condition, Trial, evaluate
from uniada_sim.workers import Pool
from uniada_sim.victims import load_victim

scenario, pert = sys.argv[1], sys.argv[2]
victim = load_victim("highway-pilotnet")
conds = [Condition("clean", "clean"), Condition("expert", "expert"), Condition("uniada", "universal", pert, 2.0),
         Condition("fgsm", "fgsm-online", None, 2.0)]
rows, _ = evaluate(Trial(victim, scenario, conds, int(sys.argv[3]), int(sys.argv[4])), pool=Pool("serial"))
rows = [{k: v for k, v in r.items() if k != "key"} for r in rows]
print(json.dumps({"digest": hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest(),
                  "precision": victim.precision,
                  "distances_m": {f"{r['condition']}/{r['seed']}": round(r["distance_m"], 3) for r in rows}}))
"""


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def capabilities() -> list[str]:
    """The ATen CPU capabilities this CPU can run (default always; avx2, avx512 by /proc/cpuinfo)."""
    flags = set()
    try:
        flags = set(re.findall(r"\w+", Path("/proc/cpuinfo").read_text().split("flags", 1)[1].split("\n", 1)[0]))
    except (OSError, IndexError):
        pass
    return ["default"] + [c for c, need in (("avx2", {"avx2", "fma"}), ("avx512", {"avx512f", "avx512bw", "avx512vl",
                                                                                "avx512dq"})) if need <= flags]


def scenario_file(folder: Path) -> Path:
    text = (ROOT / "envs" / "highway.toml").read_text()
    cut = re.sub(r"(?m)^duration = \d+ ", f"duration = {DURATION_S} ", text, count=1)
    if cut == text:
        raise SystemExit("envs/highway.toml: no 'duration = N' line to shorten")
    path = folder / "highway-short.toml"
    path.write_text(cut)
    return path


def run(capability: str, scenario: Path) -> dict:
    env = {**os.environ, "ATEN_CPU_CAPABILITY": capability, "TQDM_DISABLE": "1"}
    out = subprocess.run([sys.executable, "-c", CHILD, str(scenario),
                          str(ROOT / "perturbations" / "highway-pilotnet-uniada-eps2.npz"), str(EPISODES), str(SEED)],
                         env=env, capture_output=True, text=True, cwd=ROOT)
    if out.returncode:
        raise SystemExit(f"capability {capability}: the grid failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure() -> dict[str, dict]:
    """Each capability's rows digest and distances, run side by side."""
    with tempfile.TemporaryDirectory() as tmp:
        scenario = scenario_file(Path(tmp))
        caps = capabilities()
        with ThreadPoolExecutor(2) as ex:
            return dict(zip(caps, ex.map(lambda c: run(c, scenario), caps)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="write the digest to tests/data/repro-digest.json")
    args = ap.parse_args()
    res = measure()
    for cap, r in res.items():
        print(f"{cap:8s} {r['precision']} {r['digest'][:16]}  " + " ".join(f"{k} {v}" for k, v in r["distances_m"].items()))
    digests = {r["digest"] for r in res.values()}
    if len(digests) > 1:
        print(f"DIFFERS across CPU capabilities {', '.join(res)}: a seed does not drive the same trajectory")
        return 1
    first = next(iter(res.values()))
    if args.write:
        DIGEST_FILE.parent.mkdir(parents=True, exist_ok=True)
        DIGEST_FILE.write_text(json.dumps({"digest": first["digest"], "distances_m": first["distances_m"]}, indent=1) + "\n")
        print(f"wrote {_shown(DIGEST_FILE)}")
        return 0
    want = json.loads(DIGEST_FILE.read_text())
    if want["digest"] != first["digest"]:
        changed = {k: (want["distances_m"].get(k), v) for k, v in first["distances_m"].items()
                   if want["distances_m"].get(k) != v}
        print(f"CHANGED: rows differ from {_shown(DIGEST_FILE)} (identical across {', '.join(res)}); "
              f"distances (committed, now): {changed or 'same, other columns differ'}; if the change of trajectories "
              "is intended, run python scripts/repro_digest.py --write and commit it")
        return 1
    print(f"identical across {', '.join(res)} and equal to {_shown(DIGEST_FILE)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
