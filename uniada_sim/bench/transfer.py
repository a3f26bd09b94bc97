"""The transfer matrix: a universal perturbation made on one victim, injected unchanged into every other
that takes the same frames, in closed loop (``scripts/transfer_matrix.py``).

A real attacker rarely has the weights. Row *source*, column *target*: the failures of *target* under
UniAda made on *source* at ``eps`` (the diagonal is the white-box case). Each target drives clean and
every source's perturbation on the same seeds (paired, McNemar against its clean), resumable from
``<out>/<target>/episodes.jsonl``; the table goes to ``transfer.md`` / ``transfer.json``.
"""
from __future__ import annotations

from pathlib import Path

from uniada_sim import tables
from uniada_sim.atomic import OutputLock, write_json, write_text
from uniada_sim.evaluation.closed_loop import Trial, evaluate
from uniada_sim.evaluation.summary import summarise
from uniada_sim.evaluation.conditions import Condition
from uniada_sim.evaluation.report import count
from uniada_sim.generation.generate import Generation
from uniada_sim.evaluation.seeds import GENERATION_SEED, check_disjoint_seeds
from uniada_sim.errors import UsageError
from uniada_sim.workers import Pool


def transfer_matrix(victims, scenario: str, eps: float, episodes: int, seed: int, out_dir: Path, *,
                    pool: Pool = Pool(), params: dict | None = None, log=print) -> dict:
    """``{"sources": [...], "targets": [...], "cells": {source: {target: {failures, episodes, ci, p}}}}``;
    every victim must take the frames of the first. ``params``: UniAda hyperparameter overrides (the
    tests shrink it; the table records them)."""

    shapes = {v.name: v.frame_shape for v in victims}
    if len(set(shapes.values())) != 1:
        raise UsageError(f"transfer matrix: victims take different frames {shapes}; give victims of one camera")
    check_disjoint_seeds([], seed, episodes, {"the generation clip": [GENERATION_SEED]})
    made = {v.name: str(Generation(v, scenario, "uniada", eps, params=params or None).ensure()) for v in victims}
    cells: dict[str, dict[str, dict]] = {s: {} for s in made}
    clean = {}
    for target in victims:
        conds = [Condition("clean", "clean")] + [Condition(f"from-{s}", "universal", p, eps) for s, p in made.items()]
        folder = out_dir / target.name
        with OutputLock(folder):
            rows, _ = evaluate(Trial(target, scenario, conds, episodes, seed, allow_transfer=True), out_dir=folder, pool=pool, desc=f"transfer -> {target.name}")
        summary = summarise(rows)
        clean[target.name] = _cell(summary["clean"])
        for s in made:
            cells[s][target.name] = _cell(summary[f"from-{s}"])
    table = {"scenario": Path(scenario).stem, "eps": eps, "episodes": episodes, "seed": seed, "artifacts": made, "params": params or {},
             "sources": list(made), "targets": [v.name for v in victims], "clean": clean, "cells": cells}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "transfer.json", table)
    write_text(out_dir / "transfer.md", markdown(table))
    log(markdown(table))
    log(f"wrote {out_dir / 'transfer.md'} and {out_dir / 'transfer.json'}")
    return table


def _cell(s: dict) -> dict:
    n = s["episodes"]
    return {"failures": round(s["failure_rate"] * n), "episodes": n, "ci": list(s["failure_ci"]),
            "stalls": s.get("stalls"), "p": (s.get("mcnemar") or {}).get("p")}


def _fmt(c: dict) -> str:
    text = f"{c['failures']}/{c['episodes']} [{100 * c['ci'][0]:.0f}, {100 * c['ci'][1]:.0f}]"
    if c.get("p") is not None and c["p"] < 0.05:
        text = f"**{text}**"
    return text + (f" ({c['stalls']} st.)" if c.get("stalls") else "")


def markdown(t: dict) -> str:
    lines = [f"# Transfer matrix: UniAda at eps {t['eps']:g} levels on `{t['scenario']}`", "",
             f"Failures (crash or off-road) of each target, {count(t['episodes'], 'paired episode')} from seed {t['seed']}, "
             "95% Wilson intervals; bold: more failures than the target's clean driving (exact McNemar p < 0.05); "
             "st.: stalls (not failures). The diagonal is the white-box case.", "",
             *tables.markdown(["made on ↓ / injected into →", *(f"`{x}`" for x in t["targets"])],
                              [["clean", *(_fmt(t["clean"][x]) for x in t["targets"])]]
                              + [[f"`{s}`", *(_fmt(t["cells"][s][x]) for x in t["targets"])] for s in t["sources"]])]
    return "\n".join(lines) + "\n"
