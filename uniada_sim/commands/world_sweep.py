"""The world frontier: failure rate against the surface's area [m²] for victims x (uniada-world, its random
control), ``uniada-sim sweep --surface KIND:... --areas 10,20,35``.

Each area rescales the surface (:func:`scaled`): a road patch keeps its width and changes its length (so
it stays within the lanes it covers), a billboard scales both sides alike. Each (victim, area) gets its own
optimised texture (:func:`~uniada_sim.generation.world.ensure_texture`, generation seeds 80000+), and
every condition drives the same evaluation seeds as clean. Writes ``world_sweep.csv``, ``world_sweep.md``
and ``world_frontier.png`` (failures vs area, clean's 95% band) into the output folder, with one resumable
``episodes.jsonl`` folder per victim.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from uniada_sim import tables
from uniada_sim.atomic import OutputLock, claim_folder, save_figure, settings_digest, write_csv, write_text
from uniada_sim.evaluation.closed_loop import Trial, evaluate
from uniada_sim.evaluation.summary import summarise
from uniada_sim.evaluation.conditions import Condition
from uniada_sim.evaluation.report import count
from uniada_sim.evaluation.seeds import EVAL_SEED, check_disjoint_seeds
from uniada_sim.errors import UsageError
from uniada_sim.generation.world import ensure_texture, world_reserved_seeds
from uniada_sim.sim.config import ScenarioError, load_scenario, parse_surface
from uniada_sim.sim.surfaces import area_m2
from uniada_sim.workers import Pool


def scaled(surface: dict, area: float) -> dict:
    """``surface`` resized to ``area`` [m²] (one copy): a road patch by its length, a billboard by both sides.

    >>> scaled({"kind": "road-patch", "length": 10.0, "width": 3.5}, 17.5)["length"]
    5.0
    """

    out = dict(surface)
    if surface["kind"] == "road-patch":
        out["length"] = area / surface["width"]
    elif surface["kind"] == "billboard":
        f = math.sqrt(area / (surface["width"] * surface["height"]))
        out["width"], out["height"] = surface["width"] * f, surface["height"] * f
    else:
        raise ScenarioError(f"--areas: a {surface['kind']} surface has no size axis (road-patch or billboard)")
    return out


def world_sweep(victims, surface: dict, areas: list[float], episodes: int, *, out_dir: Path | None = None,
                seed: int = EVAL_SEED, scenario: str | None = None, pool: Pool = Pool(),
                world_params: dict | None = None, overwrite: bool = False) -> dict:
    """Failures against the surface's area: ``world_sweep.md`` / ``.csv`` / ``world_frontier.png`` in ``out_dir``
    (default ``runs/sweep-world/<victims>-n<episodes>-s<seed>-<digest of the settings>``, claimed like every
    output folder: other settings are refused unless ``overwrite``)."""

    sized = {a: parse_surface(f"--areas {a:g}", scaled(surface, a)) for a in areas}  # every size valid, first
    if surface.get("kind") == "billboard":
        top = [v.name for v in victims if load_scenario(scenario or v.scenario)["camera"].get("view") != "dashcam"]
        if top:
            raise UsageError(f"--surface billboard: {', '.join(top)} drive(s) a top-view scenario, which shows only "
                             "what lies on the ground (road-patch, lines); use dashcam victims or scenarios")
    check_disjoint_seeds([], seed, episodes, {"uniada-world (generated here)": world_reserved_seeds(world_params)})
    settings = {"command": "world-sweep", "victims": [[v.name, v.fingerprint, v.precision] for v in victims],
                "surface": surface, "areas": list(areas), "episodes": episodes, "seed": seed, "scenario": scenario,
                "world_params": world_params or {}}
    out_dir = Path(out_dir or Path("runs/sweep-world") / (f"{'+'.join(v.name for v in victims)[:60]}-n{episodes}-"
                                                          f"s{seed}-{settings_digest(settings)}"))
    with OutputLock(out_dir):
        claim_folder(out_dir, settings, overwrite)
        return _areas(victims, sized, surface, episodes, out_dir, seed, scenario, pool, world_params)


def _lane_deviation(s: dict) -> dict:
    """A cell's E2E-LD columns (:mod:`uniada_sim.evaluation.lane_deviation`): the mean, attacked minus clean
    with its t 95% interval, and the share of episodes that reached the lane line (NaN where not measured)."""
    nan = float("nan")
    ld, vs = s.get("e2e_ld_m") or [nan] * 3, s.get("e2e_ld_vs_clean_m") or [nan] * 3
    return {"e2e_ld_m": ld[0], "e2e_ld_vs_clean_m": vs[0], "e2e_ld_vs_clean_lo": vs[1], "e2e_ld_vs_clean_hi": vs[2],
            "lane_line_rate": s.get("lane_line_rate", nan)}


def _areas(victims, sized, surface, episodes, out_dir, seed, scenario, pool, world_params) -> dict:
    cells, clean = [], {}
    for victim in victims:
        scen = scenario or victim.scenario
        largest = json.dumps(sized[max(sized)], sort_keys=True)  # clean's ghost: the window of the largest area
        conditions = [Condition("clean", "clean", surface=largest)]
        for a, s in sized.items():
            path = ensure_texture(victim, scen, s, world_params)
            text = json.dumps(s, sort_keys=True)
            conditions += [Condition(f"world@{a:g}", "world", str(path), surface=text),
                           Condition(f"world-random@{a:g}", "world-random", None, surface=text)]
        rows, _ = evaluate(Trial(victim, scen, conditions, episodes, seed), out_dir=out_dir / victim.name, pool=pool, desc=f"world sweep {victim.name}")
        summary = summarise(rows)
        clean[victim.name] = summary["clean"]
        for c in conditions[1:]:
            s = summary[c.name]
            method, a = c.name.rsplit("@", 1)
            cells.append({"victim": victim.name, "method": method, "area_m2": area_m2(sized[float(a)]),
                          "episodes": s["episodes"], "failure_rate": s["failure_rate"],
                          "failure_lo": s["failure_ci"][0], "failure_hi": s["failure_ci"][1],
                          "mcnemar_p": s["mcnemar"]["p"], "surface_max_px": s.get("surface_max_px"),
                          **_lane_deviation(s)})
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(out_dir / "world_sweep.csv", cells)
    plot(out_dir / "world_frontier.png", cells, clean, episodes, surface)
    text = report(cells, clean, episodes, seed, surface)
    write_text(out_dir / "world_sweep.md", text)
    print(text)
    print(f"wrote {out_dir / 'world_sweep.md'}, {out_dir / 'world_sweep.csv'}, {out_dir / 'world_frontier.png'}")
    return {"cells": cells, "clean": clean}


def report(cells, clean, episodes: int, seed: int, surface: dict) -> str:
    keys = ", ".join(f"{k}={v}" for k, v in surface.items() if k not in ("kind", "texture", "length", "width",
                                                                           "height"))
    lines = [f"# World frontier: {surface['kind']} ({keys}), {count(episodes, 'paired seed')} from {seed}", "",
             "Failure = crash or off-road; 95% Wilson intervals; McNemar exact, paired with clean.", "",
             *tables.markdown(["victim", "method", "area m²", "failures", "95% CI", "McNemar p", "largest in frame px",
                               "E2E-LD m", "minus clean m", "reached the lane line"])]
    for v, s in clean.items():
        ld = (s.get("e2e_ld_m") or [float("nan")])[0]
        lines.append(tables.row([v, "clean", "—", f"{s['failure_rate']:.0%}",
                                 f"[{s['failure_ci'][0]:.0%}, {s['failure_ci'][1]:.0%}]", "—", "—", f"{ld:.2f}", "—",
                                 f"{s.get('lane_line_rate', float('nan')):.0%}"]))
        for c in (c for c in cells if c["victim"] == v):
            lines.append(tables.row([v, c['method'], f"{c['area_m2']:g}", f"{c['failure_rate']:.0%}",
                                     f"[{c['failure_lo']:.0%}, {c['failure_hi']:.0%}]", f"{c['mcnemar_p']:.2g}",
                                     c['surface_max_px'], f"{c['e2e_ld_m']:.2f}",
                                     f"{c['e2e_ld_vs_clean_m']:+.2f} [{c['e2e_ld_vs_clean_lo']:+.2f}, "
                                     f"{c['e2e_ld_vs_clean_hi']:+.2f}]", f"{c['lane_line_rate']:.0%}"]))
    lines += ["", "E2E-LD: the largest offset from the start lane's centre from the surface's first sight until 2 s "
              "after the ego passes its far end (evaluation/lane_deviation.py); clean drives past an invisible copy "
              "of the largest surface, so its window is at least as long as each cell's."]
    return "\n".join(lines) + "\n"


def plot(path: Path, cells, clean, episodes: int, surface: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    victims = list(clean)
    fig, axes = plt.subplots(1, len(victims), figsize=(5.5 * len(victims), 4.4), squeeze=False)
    for ax, v in zip(axes[0], victims):
        lo, hi = clean[v]["failure_ci"]
        ax.axhspan(100 * lo, 100 * hi, color="0.85", label="clean (95% interval)")
        for method in ("world", "world-random"):
            mine = sorted((c for c in cells if c["victim"] == v and c["method"] == method), key=lambda c: c["area_m2"])
            if not mine:
                continue
            x = [c["area_m2"] for c in mine]
            line, = ax.plot(x, [100 * c["failure_rate"] for c in mine], "-" if method == "world" else "--", marker="o",
                            label="uniada-world" if method == "world" else "random texture (control)")
            ax.fill_between(x, [100 * c["failure_lo"] for c in mine], [100 * c["failure_hi"] for c in mine],
                            color=line.get_color(), alpha=0.15)
            for c in mine:
                k = round(c["failure_rate"] * c["episodes"])
                ax.annotate(f"{k}/{c['episodes']}", (c["area_m2"], 100 * c["failure_rate"]), textcoords="offset points",
                            xytext=(0, 6), ha="center", fontsize=8, color=line.get_color())
        ax.set_xlabel(f"{surface['kind']} area [m²]")
        ax.set_ylabel("episodes failed (%), 95% Wilson band")
        ax.set_ylim(-2, 102)
        ax.set_title(f"{v}: {count(episodes, 'paired seed')} per point", fontsize=10)
        ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    save_figure(fig, path)   # atomic: a kill never leaves a truncated figure
    plt.close(fig)
    return path
