"""Same commands, same results: run a fixed set of small shipped commands from two checkouts and diff them.

    git worktree add /tmp/before <old commit>
    python scripts/same_results.py run /tmp/before /tmp/same-before   # about 10 min on 2 cores
    python scripts/same_results.py run . /tmp/same-after
    python scripts/same_results.py diff /tmp/same-before /tmp/same-after

``run`` drives one clean episode of five shipped agents into recordings (``drive --record``), a compare of
the shipped victim (uniada generated on the spot, noise, fgsm-online; with ``--video``), a world compare on
the dashcam victim (grey and random textures) and a 2 x 2 sweep, each from the code in the given tree.
``diff`` holds every recording's arrays bit-identical, every row of every ``episodes.jsonl`` / sweep row
identical but for its resume ``key`` (which holds the code's fingerprint), the drive summaries identical,
the sweep's and compare's CSV tables identical (a CSV holds no key), and the videos' decoded frames
identical; it prints one line per output and exits 1 on any difference.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

AGENTS = ("highway-pilotnet", "highway-cilrs", "merge-pilotnet", "racetrack-pilotnet", "highway-dashcam-pilotnet")


def commands(out: Path) -> list[list[str]]:
    cmds = [["drive", "--victim", a, "--conditions", "clean", "--episodes", "1", "--seed", "777000", "--workers", "1",
             "--record", str(out / f"{a}.h5"), "--json", str(out / f"drive-{a}.json")] for a in AGENTS]
    return cmds + [
        ["compare", "--victim", "highway-pilotnet", "--conditions", "uniada,noise,fgsm-online", "--episodes", "2",
         "--seed", "777100", "--workers", "2", "--out", str(out / "compare"), "--video", str(out / "compare.mp4")],
        ["compare", "--victim", "highway-dashcam-pilotnet", "--conditions", "world-grey,world-random", "--episodes",
         "1", "--seed", "777200", "--workers", "2", "--out", str(out / "compare-world")],
        ["sweep", "--victim", "highway-pilotnet", "--conditions", "noise,fgsm-online", "--eps", "2,4", "--episodes", "2",
         "--seed", "777300", "--workers", "2", "--out", str(out / "sweep")]]


def run(tree: Path, out: Path) -> int:
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(tree.resolve()), "SDL_NO_SIGNAL_HANDLERS": "1"}
    for i, argv in enumerate(commands(out.resolve())):
        with open(out / f"{i:02d}-{argv[0]}.log", "w") as log:
            rc = subprocess.call([sys.executable, "-m", "uniada_sim", *argv], cwd=tree, env=env, stdout=log,
                                 stderr=subprocess.STDOUT)
        print(f"{' '.join(argv[:3])}: rc {rc}")
        if rc:
            return rc
    return 0


def _rows(path: Path) -> list[dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return sorted(({k: v for k, v in r.items() if k != "key"} for r in rows),
                  key=lambda r: json.dumps(r, sort_keys=True))


def _h5(path: Path) -> dict:
    import h5py
    import numpy as np

    arrays = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: arrays.__setitem__(name, np.asarray(obj)) if isinstance(obj, h5py.Dataset)
                     else None)
    return arrays


def _frames(path: Path):
    import cv2

    cap, frames = cv2.VideoCapture(str(path)), []
    while True:
        ok, frame = cap.read()
        if not ok:
            return frames
        frames.append(frame)


def diff(a: Path, b: Path) -> int:
    import numpy as np

    bad = 0
    for pa in sorted(a.rglob("*")):
        pb = b / pa.relative_to(a)
        what = None
        if pa.suffix == ".h5":
            x, y = _h5(pa), _h5(pb)
            same = x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
            what = f"{len(x)} arrays"
        elif pa.name in ("episodes.jsonl", "rows.jsonl"):
            x, y = _rows(pa), _rows(pb)
            same, what = x == y, f"{len(x)} rows"
        elif pa.name.startswith("drive-") and pa.suffix == ".json":
            same, what = json.loads(pa.read_text())["summary"] == json.loads(pb.read_text())["summary"], "summary"
        elif pa.name in ("sweep.csv", "episodes.csv"):
            same, what = pa.read_text() == pb.read_text(), "table"
        elif pa.suffix == ".mp4":
            x, y = _frames(pa), _frames(pb)
            same = len(x) == len(y) and all(np.array_equal(f, g) for f, g in zip(x, y))
            what = f"{len(x)} frames"
        if what is not None:
            print(f"{'same' if same else 'DIFFERENT'}: {pa.relative_to(a)} ({what})")
            bad += not same
    print(f"{bad} difference(s)")
    return 1 if bad else 0


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in ("run", "diff"):
        sys.exit("same_results: expected 'run TREE OUT' or 'diff OUT_A OUT_B'")
    sys.exit((run if sys.argv[1] == "run" else diff)(Path(sys.argv[2]), Path(sys.argv[3])))
