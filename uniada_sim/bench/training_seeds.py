"""Training-seed variance of the victim ladder: each rung trained with several seeds, the same UniAda sweep on
each, the breaking eps per rung as median [min, max] over the seeds.

A rung is one training recipe (plain, noise-augmented, universal adversarial training); training seed 0 is the
shipped agent (``agents/<rung>``), seed s > 0 lives in ``agents/seeds/<rung>-seed<s>`` and was trained with
``--seed s --data-seed 1000 s`` (demonstration seeds stay below 10000, evaluation seeds start at 100000).
``scripts/training_seeds.py`` runs the sweeps and writes ``docs/leaderboard/training-seeds.json``, which
``write_leaderboard`` turns into the leaderboard's section on training seeds.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from uniada_sim import tables
from uniada_sim.evaluation.report import count
from uniada_sim.policies.card import CLEAN_BAR, bar_verdict

#: rung -> (the shipped agent of training seed 0, the `uniada-sim train` flags of its recipe beyond the defaults)
RUNGS = {
    "plain": ("highway-pilotnet-plain", "--aug-noise 0.0"),
    "noise-augmented": ("highway-pilotnet", ""),
    "uat": ("highway-pilotnet-uat", "--aug-noise 0.0 --adv-eps 2.0"),
}
SEEDS_DIR = "seeds"  # under agents/
FILE = "training-seeds.json"  # in docs/leaderboard/, beside the robustness cards


def agent_folder(agents: Path, rung: str, seed: int) -> Path:
    """Where the agent of ``rung`` trained with ``seed`` lives (seed 0: the shipped one)."""
    if rung not in RUNGS:
        raise ValueError(f"rung {rung!r}: expected one of {sorted(RUNGS)}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"training seed {seed!r}: expected an integer >= 0")
    name = RUNGS[rung][0]
    return agents / name if seed == 0 else agents / SEEDS_DIR / f"{name}-seed{seed}"


def train_command(rung: str, seed: int) -> str:
    """The command that trained (or trains) the rung's agent with ``seed``."""
    name, extra = RUNGS[rung]
    out = f"agents/{name}" if seed == 0 else f"agents/{SEEDS_DIR}/{name}-seed{seed}"
    seeds = "" if seed == 0 else f" --seed {seed} --data-seed {1000 * seed}"
    return (f"uniada-sim train --scenario highway --arch pilotnet --out {out}"
            f"{' ' + extra if extra else ''} --expert-lane-changes false{seeds}")


def _order(be: float | None) -> float:
    return math.inf if be is None else float(be)


def spread(values: list[float | None]) -> dict:
    """Median, min and max of breaking eps values, None (not broken at any eps of the grid) ranking above all."""
    if not values:
        raise ValueError("spread of no breaking eps")
    ranked = sorted(values, key=_order)
    n = len(ranked)
    if n % 2:
        median = ranked[n // 2]
    else:  # the mean of the middle two, None when either is unbroken
        lo, hi = ranked[n // 2 - 1], ranked[n // 2]
        median = None if lo is None or hi is None else (lo + hi) / 2
    return {"median": median, "min": ranked[0], "max": ranked[-1], "seeds": n,
            "unbroken": sum(v is None for v in values)}


def fmt_eps(be: float | None, top: float) -> str:
    return f"> {top:g}" if be is None else f"{be:g}"


def rung_rows(rung: str, per_seed: dict[int, dict]) -> dict:
    """One rung's entry: ``per_seed[s]`` holds ``agent``, ``weights_sha256``, ``clean`` and ``eps`` (each
    ``{"failures", "episodes"}``) and ``breaking_eps``."""
    if not per_seed:
        raise ValueError(f"rung {rung!r}: no training seeds")
    seeds = [{"training_seed": s, **per_seed[s]} for s in sorted(per_seed)]
    return {"rung": rung, "seeds": seeds, "breaking_eps": spread([s["breaking_eps"] for s in seeds])}


#: the two disjoint ranges of 50 clean seeds every agent's card states its clean bar on (the replicas' too)
CLEAN_RANGES = (100_000, 420_000)
#: episodes per clean range (the bar is at most 2 failures of 50)
CLEAN_EPISODES = 50


def clean_command(folder: str, seed: int, out: Path) -> str:
    """The drive that measures one replica's clean bar on the range from ``seed``."""
    return (f"uniada-sim drive --agent {folder} --conditions clean --episodes {CLEAN_EPISODES} --seed {seed} "
            f"--json {out / f'{Path(folder).name}-{seed}.json'}")


def add_clean_bar(doc: dict, folder: Path, agents: Path) -> list[str]:
    """Put each replica's clean driving on :data:`CLEAN_RANGES` (``<folder>/<replica>-<seed>.json``, from
    :func:`clean_command`) into ``doc`` (``clean_ranges`` of its seed's row); return what is missing."""
    missing = []
    for r in doc["rungs"]:
        for s in r["seeds"]:
            if s["training_seed"] == 0:
                continue  # the shipped agent: its own card holds both ranges
            name, got = Path(s["agent"]).name, []
            for seed in CLEAN_RANGES:
                path = folder / f"{name}-{seed}.json"
                if not path.is_file():
                    missing.append(clean_command(str(agents / s["agent"]), seed, folder))
                    continue
                data = json.loads(path.read_text())
                c = data.get("summary", {}).get("clean") if isinstance(data, dict) else None
                if c is None or data.get("seed") != seed:
                    raise ValueError(f"{path}: expected drive --json with a clean condition on seeds from {seed}")
                if data.get("agent") != name:  # another agent's drive under this replica's file name
                    raise ValueError(f"{path}: drives {data.get('agent')!r}, not the replica {name!r}")
                if c.get("episodes") != CLEAN_EPISODES or data.get("episodes") != CLEAN_EPISODES:
                    raise ValueError(f"{path}: {c.get('episodes')} episodes; the clean bar takes {CLEAN_EPISODES} "
                                     f"on each range ({clean_command(str(agents / s['agent']), seed, folder)})")
                got.append({"seed": seed, "episodes": c["episodes"], "failures": round(c["failure_rate"] * c["episodes"]),
                            "stalls": c.get("stalls"), "distance_m": round(c["mean_distance_m"], 1),
                            "bar": bar_verdict(c)})
            if len(got) == len(CLEAN_RANGES):
                s["clean_ranges"] = got
    return missing


def markdown(doc: dict) -> list[str]:
    """The leaderboard's section on training seeds (lines)."""
    p = doc["protocol"]
    eps = [float(e) for e in p["eps"]]
    top = eps[-1]
    lines = ["## Training seeds", "",
             f"Each rung of the victim ladder trained with {count(len(doc['rungs'][0]['seeds']), 'seed')} (seed 0 is the shipped "
             f"agent; `agents/seeds/` holds the others), then `uniada-sim sweep --conditions {','.join(p['conditions'])} "
             f"--eps {','.join(f'{e:g}' for e in eps)} --episodes {p['episodes']} --seed {p['seed']} "
             f"--artifacts {p.get('artifacts', 1)}` on each "
             f"(`python scripts/training_seeds.py`). Failures out of {count(p['episodes'], 'paired episode')}"
             + (f" x {p['artifacts']} artifacts, pooled" if p.get("artifacts", 1) > 1 else "") + "; the breaking eps "
             "is the smallest eps whose failure interval lies above clean's.", "",
             *tables.markdown(["rung", "breaking eps, median [min, max]", "training seed", "clean",
                               *(f"eps {e:g}" for e in eps), "breaking eps"])]
    for r in doc["rungs"]:
        b = r["breaking_eps"]
        head = f"{fmt_eps(b['median'], top)} [{fmt_eps(b['min'], top)}, {fmt_eps(b['max'], top)}]"
        for i, s in enumerate(r["seeds"]):
            cells = [f"{s['eps'][f'{e:g}']['failures']}/{s['eps'][f'{e:g}']['episodes']}" for e in eps]
            lines.append(tables.row([r['rung'] if i == 0 else '', head if i == 0 else '',
                                     f"{s['training_seed']} (`{s['agent']}`)",
                                     f"{s['clean']['failures']}/{s['clean']['episodes']}", *cells,
                                     fmt_eps(s['breaking_eps'], top)]))
    return lines


def seeds_readme(doc: dict) -> str:
    """``agents/seeds/README.md``: what each replica is, the command that trained it and how it drove clean."""
    p = doc["protocol"]
    lines = ["# Training-seed replicas of the victim ladder", "",
             "Each rung of the ladder (`highway-pilotnet-plain`, `highway-pilotnet`, `highway-pilotnet-uat`) trained "
             "again with other seeds, the recipe otherwise unchanged, to tell the rung's effect from the seed's. "
             "They are measurement replicas, not shipped victims: `agent_names()` does not list them (pass the "
             "folder, e.g. `--victim agents/seeds/highway-pilotnet-plain-seed1`). Results: the leaderboard's "
             "section on training seeds (`docs/leaderboard.md`), made by `python scripts/training_seeds.py "
             f"--publish`; the clean column is the sweep's ({p['episodes']} episodes, seeds {p['seed']}.."
             f"{p['seed'] + p['episodes'] - 1}).", "",
             *tables.markdown(["folder", "rung", "training seed", "command", "clean failures (stalls)"])]
    bars = []
    for r in doc["rungs"]:
        for s in r["seeds"]:
            if s["training_seed"] == 0:
                continue
            c = s["clean"]
            stalls = "?" if c.get("stalls") is None else c["stalls"]
            lines.append(tables.row([f"`{Path(s['agent']).name}`", r['rung'], s['training_seed'],
                                     f"`{s['train_command']}`", f"{c['failures']}/{c['episodes']} ({stalls})"]))
            bars += [(Path(s["agent"]).name, c) for c in s.get("clean_ranges", [])]
    if bars:
        lines += ["", "## The clean bar on two seed ranges", "",
                  f"Like every shipped agent's card, each replica drove 50 clean episodes on two disjoint ranges of "
                  f"unseen seeds (`uniada-sim drive --agent agents/seeds/NAME --conditions clean --episodes 50 --seed "
                  f"S --json DIR/NAME-S.json` for S in {', '.join(map(str, CLEAN_RANGES))}, then `python "
                  f"scripts/training_seeds.py --clean-bar DIR`). The bar: at most {CLEAN_BAR} of 50 clean episodes "
                  "fail (crash, off-road exit or stall).", "",
                  *tables.markdown(["replica", "seeds", "crash or off-road", "stalled", "distance m", "bar"],
                                   [[f"`{name}`", f"{c['seed']}..{c['seed'] + c['episodes'] - 1}",
                                     f"{c['failures']}/{c['episodes']}", '?' if c['stalls'] is None else c['stalls'],
                                     f"{c['distance_m']:.1f}", c['bar']] for name, c in bars])]
        lacking = [Path(s["agent"]).name for r in doc["rungs"] for s in r["seeds"]
                   if s["training_seed"] and "clean_ranges" not in s]
        if lacking:
            lines += ["", f"Not yet driven on both ranges: {', '.join(f'`{n}`' for n in lacking)}."]
    return "\n".join(lines) + "\n"
