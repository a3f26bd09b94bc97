"""Training-seed variance of the victim ladder (issue 28, item 5).

    python scripts/training_seeds.py --seeds 0,1,2 --train --publish

For every training seed: trains the ladder's three rungs with it where their folder is missing (``--train``;
seed 0 is the shipped agent, never retrained), runs ``uniada-sim sweep --conditions uniada --eps 2,4,8
--episodes 10 --seed 100000 --artifacts 1`` on the three (resumable: a folder under --out per seed), and reports each rung's
breaking eps as median [min, max] over the seeds. ``--publish`` writes docs/leaderboard/training-seeds.json
and agents/seeds/README.md and regenerates docs/leaderboard.md. See uniada_sim/bench/training_seeds.py.
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path


def _ints(text: str, flag: str) -> list[int]:
    try:
        out = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        out = []
    if not out or any(s < 0 for s in out) or len(set(out)) != len(out):
        sys.exit(f"training_seeds: {flag} {text!r}: expected a comma list of distinct integers >= 0, e.g. 0,1,2")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2", help="training seeds (default: 0,1,2; 0 is the shipped agent)")
    p.add_argument("--train", action="store_true", help="train a rung's missing agent (seed > 0) before its sweep")
    p.add_argument("--eps", default="2,4,8", help="comma list of eps [pixel levels out of 255] (default: 2,4,8)")
    p.add_argument("--episodes", type=int, default=10, help="paired episodes per cell (default: 10)")
    p.add_argument("--seed", type=int, default=100_000, help="first evaluation seed (default: 100000, the ladder's)")
    p.add_argument("--artifacts", type=int, default=1,
                   help="UniAda perturbations per cell, each from another clip (default: 1, as the published table "
                        "was made; the sweep's own default is 3)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--out", type=Path, default=Path("runs/training-seeds"), help="one sweep folder per training seed")
    p.add_argument("--publish", action="store_true", help="write docs/leaderboard/training-seeds.json and the leaderboard")
    p.add_argument("--clean-bar", type=Path, default=None, metavar="DIR",
                   help="only put the replicas' clean driving on the two ranges of 50 (drive --json files "
                        "DIR/<replica>-<seed>.json; the commands are printed when any is missing) into the "
                        "published training-seeds.json and agents/seeds/README.md; no sweep runs")
    args = p.parse_args(argv)
    seeds = _ints(args.seeds, "--seeds")
    try:
        eps = [float(e) for e in args.eps.split(",") if e.strip()]
    except ValueError:
        eps = []
    if not eps or any(not 0 < e <= 255 for e in eps) or args.episodes < 1 or args.workers < 1:
        sys.exit(f"training_seeds: --eps {args.eps!r} / --episodes {args.episodes} / --workers {args.workers}: "
                 "expected eps in (0, 255], episodes >= 1, workers >= 1")
    from uniada_sim import api
    from uniada_sim.atomic import write_json, write_text
    from uniada_sim.errors import UserError
    from uniada_sim.bench import training_seeds as ts
    from uniada_sim.bench.leaderboard import LEADERBOARD, write_leaderboard
    from uniada_sim.policies.agents import agents_dir

    agents = agents_dir()
    if args.clean_bar is not None:
        return _clean_bar(args.clean_bar, agents)
    missing = [(r, s) for s in seeds for r in ts.RUNGS if not (ts.agent_folder(agents, r, s) / "config.json").is_file()]
    if missing and (not args.train or any(s == 0 for _, s in missing)):
        sys.exit("training_seeds: no agent folder for " + ", ".join(f"{r} seed {s}" for r, s in missing)
                 + ("; pass --train to train them" if all(s for _, s in missing) else "; seed 0 is the shipped agent"))
    for rung, s in missing:
        cmd = ts.train_command(rung, s)
        print(f"training {rung} seed {s}: {cmd}", flush=True)
        subprocess.run(shlex.split(cmd), check=True)

    per_rung: dict[str, dict[int, dict]] = {r: {} for r in ts.RUNGS}
    for s in seeds:
        folders = [ts.agent_folder(agents, r, s) for r in ts.RUNGS]
        try:
            res = api.sweep([str(f) for f in folders], conditions=["uniada"], eps=eps, episodes=args.episodes,
                            seed=args.seed, out=args.out / f"seed{s}", workers=args.workers, verbose=True,
                            artifacts=args.artifacts)
        except UserError as err:
            sys.exit(f"training_seeds: {err}")
        cells, summary = res.rows, res.summary
        for rung, folder in zip(ts.RUNGS, folders):
            name = folder.name
            mine = cells[cells["victim"] == name]
            clean = summary["clean"][name]
            be = next(b["breaking_eps"] for b in summary["breaking"] if b["victim"] == name)
            per_rung[rung][s] = {
                "agent": str(folder.relative_to(agents)), "train_command": ts.train_command(rung, s),
                "clean": {"failures": round(clean["failure_rate"] * clean["episodes"]), "episodes": clean["episodes"],
                          "stalls": clean.get("stalls")},
                "eps": {f"{float(c.eps):g}": {"failures": round(c.failure_rate * c.episodes), "episodes": int(c.episodes)}
                        for c in mine.itertuples()},
                "breaking_eps": be}
    doc = {"protocol": {"conditions": ["uniada"], "eps": eps, "episodes": args.episodes, "seed": args.seed,
                        "artifacts": args.artifacts},
           "rungs": [ts.rung_rows(r, per_rung[r]) for r in ts.RUNGS]}
    print("\n".join(ts.markdown(doc)))
    if args.publish:
        write_json(LEADERBOARD / ts.FILE, doc)
        write_text(agents / ts.SEEDS_DIR / "README.md", ts.seeds_readme(doc))
        print(f"wrote {LEADERBOARD / ts.FILE} and {write_leaderboard()}")
    return 0



def _clean_bar(folder: Path, agents: Path) -> int:
    import json

    from uniada_sim.atomic import write_json, write_text
    from uniada_sim.bench import training_seeds as ts
    from uniada_sim.bench.leaderboard import LEADERBOARD, write_leaderboard

    path = LEADERBOARD / ts.FILE
    if not path.is_file():
        sys.exit(f"training_seeds: --clean-bar: no {path}; run with --publish first")
    doc = json.loads(path.read_text())
    try:
        missing = ts.add_clean_bar(doc, folder, agents)
    except ValueError as err:
        sys.exit(f"training_seeds: --clean-bar: {err}")
    write_json(path, doc)  # what is measured is kept; a replica lacking a range is left out and named
    if missing:
        print(f"warning: training_seeds: --clean-bar {folder}: {len(missing)} drive(s) missing (those replicas stay "
              "out of the table); run:\n" + "\n".join(missing), file=sys.stderr)
    write_text(agents / ts.SEEDS_DIR / "README.md", ts.seeds_readme(doc))
    print(f"wrote {path}, {agents / ts.SEEDS_DIR / 'README.md'} and {write_leaderboard()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
