"""Peak memory of the resource cases of the third hardening pass, at this checkout and at an earlier tree.

    python benchmarks/resource_peaks.py [--before /tmp/before45] [--json results/resource-peaks.json]

Each case builds a small hostile input (a few kB to a few MB on disk) and hands it to the library in a fresh
child process, which reports what happened (refused in one line, or accepted) and its peak resident memory
(``ru_maxrss``). ``--before`` runs every case a second time with the package of another tree on PYTHONPATH
(a worktree of the commit before the pass: ``git worktree add --detach /tmp/before45 513c88e``), so the
table shows the same input before and after, measured in one run. Peaks are the child's ``VmHWM`` (Linux):
``ru_maxrss`` would include the parent's image from before ``exec``. The first row is a child that only
imports the package: the floor every peak includes. Children are capped at ``--cap-gib`` of address space
so that a case cannot take the host down; a case that hits the cap is reported as such.

Cases:
- ``surfaces-120``: a scenario with 120 road patches of 40 x 6 m at 40 px/m (each valid alone), recording one
  2 s episode (10 frames).
- ``surfaces-copies``: 16 such patches (the most a scenario may hold now), each with 20 copies along the road.
- ``artifact-traces``: a valid perturbation with 6 unused trace arrays of 384 MiB each (zeros: 2.3 MB on disk).
- ``artifact-tau-shape``: a perturbation whose ``tau`` is 8192 x 8192 x 3 (under the old per-array cap; the
  victim takes 64 x 128 x 3).
- ``texture-traces``: a valid road-patch texture with the same 6 trace arrays.
- ``smooth-chain``: ``highway-pilotnet+smooth+smooth+smooth`` acting on one frame.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TRACE_SHAPE = (2, 4096, 4096, 3)  # 384 MiB of float32 each, under the per-array cap of both trees
TRACES = 6

CHILD = r"""
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (int(float(sys.argv[2]) * 2**30),) * 2)
case, folder = sys.argv[1], sys.argv[3]
outcome, line = "accepted", ""
try:
    if case == "import":
        import uniada_sim.cli, uniada_sim.storage.artifact, uniada_sim.victims  # noqa: F401
    elif case in ("surfaces-120", "surfaces-copies"):
        from uniada_sim.cli import main
        toml = folder + ("/many.toml" if case == "surfaces-120" else "/copies.toml")
        rc = main(["record", "--scenario", toml, "--episodes", "1", "--out", folder + "/rec.h5"])
        outcome = "accepted" if rc == 0 else f"exit {rc}"
    elif case in ("artifact-traces", "artifact-tau-shape"):
        from uniada_sim.storage.artifact import load_perturbation
        p = load_perturbation(folder + f"/{case}.npz")
        if tuple(p.tau.shape) != (64, 128, 3):  # what an injection into highway-pilotnet refuses next
            raise ValueError(f"tau {tuple(p.tau.shape)} refused after loading: the victim takes (64, 128, 3)")
    elif case == "texture-traces":
        from uniada_sim.storage.texture import load_texture
        load_texture(folder + "/texture-traces.npz")
    elif case == "smooth-chain":
        import numpy as np
        from uniada_sim.victims import load_victim
        v = load_victim("highway-pilotnet+smooth+smooth+smooth")
        v.act(np.zeros((1, *v.frame_shape), np.float32), np.zeros(1, np.float32))
except MemoryError:
    outcome, line = "MemoryError", f"hit the {sys.argv[2]} GiB cap"
except BaseException as err:  # noqa: BLE001 - the outcome is what is measured
    outcome = type(err).__name__
    line = (str(err).strip().splitlines() or [""])[0][:400]
# VmHWM: this process image's own high-water mark (ru_maxrss would also count the parent's image before exec)
hwm = next(int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
print(json.dumps({"outcome": outcome, "line": line, "peak_mib": round(hwm / 1024)}))
"""

CASES = ("import", "surfaces-120", "surfaces-copies", "artifact-traces", "artifact-tau-shape", "texture-traces", "smooth-chain")


def make_inputs(folder: Path) -> dict[str, int]:
    """The hostile inputs, written with this checkout's own writers; {file: bytes on disk}."""
    from uniada_sim.storage.artifact import load_perturbation
    from uniada_sim.storage.texture import save_texture
    from uniada_sim.sim.config import parse_surface
    from uniada_sim.sim.surfaces import texture_shape

    text = (ROOT / "envs" / "highway.toml").read_text()
    short = text.replace("duration = 40 ", "duration = 2 ").replace("vehicles_count = 20", "vehicles_count = 5")
    patch = '\n[[surface]]\nkind = "road-patch"\nahead = {a}\nlength = 40\nwidth = 6\nresolution = 40\n'
    (folder / "many.toml").write_text(short + "".join(patch.format(a=20 + 5 * i) for i in range(120)))
    copies = patch.replace("resolution = 40\n", "resolution = 40\ncount = 20\nrepeat_every = 45\n")
    (folder / "copies.toml").write_text(short + "".join(copies.format(a=20 + 3 * i) for i in range(16)))
    src = load_perturbation(ROOT / "perturbations" / "highway-pilotnet-uniada-eps2.npz")
    with np.load(ROOT / "perturbations" / "highway-pilotnet-uniada-eps2.npz") as z:
        meta = np.array(str(z["metadata"]))
    big = np.zeros(TRACE_SHAPE, np.float32)
    traces = {f"trace_extra{i}": big for i in range(TRACES)}
    np.savez_compressed(folder / "artifact-traces.npz", tau=src.tau.astype(np.float32), metadata=meta, **traces)
    np.savez_compressed(folder / "artifact-tau-shape.npz", tau=np.zeros((8192, 8192, 3), np.float32), metadata=meta)
    surface = parse_surface("resource case", {"kind": "road-patch", "ahead": 40, "length": 10, "width": 3.5})
    save_texture(folder / "texture-traces.npz", np.zeros(texture_shape(surface) + (3,), np.float32),
                 {"surface": surface, "victim_fingerprint": "0" * 64, "eps": 8.0},
                 {f"extra{i}": big for i in range(TRACES)})
    return {p.name: p.stat().st_size for p in sorted(folder.iterdir())}


def run_case(case: str, tree: Path, folder: Path, cap_gib: float) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "SDL_NO_SIGNAL_HANDLERS": "1"}
    work = folder / f"run-{tree.name}-{case}"
    work.mkdir()
    for p in folder.iterdir():
        if p.is_file():
            os.symlink(p, work / p.name)
    proc = subprocess.run([sys.executable, "-c", CHILD, case, str(cap_gib), str(work)], capture_output=True,
                          text=True, env=env, cwd=work, timeout=1800)
    try:
        return json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"outcome": f"child exit {proc.returncode}", "line": (proc.stderr.strip().splitlines() or [""])[-1][:400],
                "peak_mib": None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", type=Path, default=None, help="a tree of an earlier commit to run the cases against")
    p.add_argument("--cap-gib", type=float, default=12.0)
    p.add_argument("--only", default=None, help="comma list of cases")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    trees = {"after": ROOT} | ({"before": args.before.resolve()} if args.before else {})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        sizes = make_inputs(folder)
        for case in CASES:
            if args.only and case not in ["import", *args.only.split(",")]:
                continue
            row = {"case": case}
            for label, tree in trees.items():
                got = run_case(case, tree, folder, args.cap_gib)
                row[label] = got
                print(f"{case:<20} {label:<6} {got['peak_mib']!s:>7} MiB  {got['outcome']}: {got['line']}", flush=True)
            rows.append(row)
    cols = list(trees)
    from uniada_sim import tables  # here: the module itself imports no package code at its top

    table = tables.markdown(["case", *(h for c in cols for h in (f"{c}: peak [MiB]", f"{c}: outcome"))],
                            [[f"`{r['case']}`", *(v for c in cols for v in (r[c]['peak_mib'], _said(r[c])))] for r in rows],
                            align="l" + "rl" * len(cols))
    print("\n" + "\n".join(table))
    if args.json:
        sys.path.insert(0, str(ROOT))
        from uniada_sim.provenance import write_result

        before = {"before_commit": _commit(args.before)} if args.before else {}
        numbers = {"table": table, "inputs_bytes": sizes, "cap_gib": args.cap_gib, **before, "rows": rows}
        command = " ".join(["python", *(f".../{Path(a).name}" if a.startswith("/") else a for a in sys.argv)])
        print(f"wrote {write_result(args.json, numbers, command=command)}")
    return 0


def _said(got: dict) -> str:
    """The outcome for the table: accepted, or the refusal's line cut to its reason (no paths of this host)."""
    if got["outcome"] == "accepted":
        return "accepted"
    line = got["line"].replace("|", "/")
    line = " ".join(f".../{Path(t).name}" if t.startswith("/") else t for t in line.split(" "))
    return f"{got['outcome']}: {line}"


def _commit(tree: Path) -> str | None:
    out = subprocess.run(["git", "-C", str(tree), "rev-parse", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip() or None


if __name__ == "__main__":
    sys.exit(main())
