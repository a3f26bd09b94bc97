"""The bench's phases at a small size on the code before and after a change, interleaved, with ratios.

    git worktree add /tmp/before <old commit>
    python benchmarks/ab_phases.py /tmp/before .  [--repeats 3] [--episodes 2]

Each phase is one whole command, run from each tree in turn (A B A B ...: machine drift hits both alike),
each in a fresh working folder (no artifact or row carried over):

- ``drive-top``: ``drive`` of the shipped highway-pilotnet, clean, three episodes (the top view, 200 steps each; the process start included);
- ``drive-dashcam``: the same for highway-dashcam-pilotnet (the dashcam renderer);
- ``generate``: one UniAda generation (``attack``, eps 2, the authors' settings) on a recording of the
  victim's own clean episode;
- ``compare``: the main job as the README runs it (``uniada-sim compare``: 20 paired episodes, clean,
  the shipped UniAda artifact, noise; 2 workers);
- ``bench``: ``bench`` on 2 workers at ``--episodes`` episodes, one artifact, the default protocol
  (every attack and eps; the generations are the bulk of it) on the scenario cut to 10 s.

Prints per phase the median wall time of each tree and the median of the pairwise ratios after/before
(below 1: faster). The rows are not compared here: ``scripts/same_results.py`` does that.
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def phases(work: Path, episodes: int) -> dict[str, list[list[str]]]:
    short = work / "short.toml"
    return {
        "drive-top": [["drive", "--victim", "highway-pilotnet", "--conditions", "clean", "--episodes", "3",
                       "--seed", "777000", "--workers", "1", "--backend", "serial"]],
        "drive-dashcam": [["drive", "--victim", "highway-dashcam-pilotnet", "--conditions", "clean", "--episodes",
                           "3", "--seed", "777000", "--workers", "1", "--backend", "serial"]],
        "generate": [["drive", "--victim", "highway-pilotnet", "--conditions", "clean", "--episodes", "1", "--seed",
                      "777001", "--workers", "1", "--backend", "serial", "--record", str(work / "rec.h5")],
                     ["attack", "--victim", "highway-pilotnet", "--recording", str(work / "rec.h5"), "--method",
                      "uniada", "--eps", "2", "--clips", "1", "--clip-len", "60", "--out", str(work / "attack")]],
        "compare": [["compare", "--out", str(work / "compare")]],
        "bench": [["bench", "--victim", "highway-pilotnet", "--scenario", str(short), "--episodes", str(episodes),
                   "--artifacts", "1", "--workers", "2", "--out", str(work / "bench")]],
    }


def timed(tree: Path, phase: str, episodes: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        text = (tree / "envs" / "highway.toml").read_text()
        (work / "short.toml").write_text(re.sub(r"(?m)^duration = \d+ ", "duration = 10 ", text, count=1))
        env = {**os.environ, "PYTHONPATH": str(tree.resolve()), "SDL_NO_SIGNAL_HANDLERS": "1", "TQDM_DISABLE": "1"}
        cmds = phases(work, episodes)[phase]
        t = 0.0
        for i, argv in enumerate(cmds):
            start = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "uniada_sim", *argv], cwd=work, env=env, capture_output=True,
                               text=True)
            if p.returncode:
                raise SystemExit(f"{tree} {phase}: {' '.join(argv[:3])} failed (rc {p.returncode}):\n{p.stdout[-1500:]}"
                                 f"{p.stderr[-1500:]}")
            if phase != "generate" or i == len(cmds) - 1:   # the recording is set-up, not the generation
                t += time.perf_counter() - start
        return t


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=2, help="bench episodes per condition")
    ap.add_argument("--phases", default="drive-top,drive-dashcam,generate,bench")
    ap.add_argument("--json", type=Path, default=None, help="also write the times and ratios here (with the command, "
                    "both trees' commits and the CPU)")
    a = ap.parse_args()
    out = []
    print(f"before {a.before}, after {a.after}; {a.repeats} interleaved repeats per phase")
    for phase in a.phases.split(","):
        tb, ta = [], []
        for _ in range(a.repeats):
            tb.append(timed(a.before, phase, a.episodes))
            ta.append(timed(a.after, phase, a.episodes))
        ratios = [x / y for x, y in zip(ta, tb)]
        out.append({"phase": phase, "before_s": tb, "after_s": ta, "ratios": ratios,
                    "median_ratio": statistics.median(ratios)})
        print(f"{phase:<14} before {statistics.median(tb):7.1f} s  after {statistics.median(ta):7.1f} s  "
              f"after/before {statistics.median(ratios):.2f}x (pairs {', '.join(f'{r:.2f}' for r in ratios)})")
    if a.json:
        from uniada_sim.atomic import write_json

        def commit(tree):
            return subprocess.run(["git", "rev-parse", "HEAD"], cwd=tree, capture_output=True, text=True).stdout.strip()

        cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                    if ln.startswith("model name")), "unknown")
        write_json(a.json, {"command": "python benchmarks/ab_phases.py " + " ".join(sys.argv[1:]),
                            "before": commit(a.before), "after": commit(a.after), "cpu": cpu, "cores": os.cpu_count(),
                            "phases": out})
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
