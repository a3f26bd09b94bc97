"""The attack-strength frontier: victims × methods × eps in closed loop, with the offline ME of the same
attack next to each cell.

For every victim, one :func:`~uniada_sim.evaluation.closed_loop.evaluate` call drives clean and every
(method, eps) cell on the same evaluation seeds (paired), resumable from ``<out>/<victim>/episodes.jsonl``.
Universal artifacts are generated per (victim, method, eps) from the victim's own driving
(:mod:`uniada_sim.generation.generate`) and reused: ``artifacts`` (default 3) of them, each from another clip
(the generation seeds 50000, 75001, ...; uniada-cl makes one, its rounds driving fixed seeds), because one
clip's artifact is one draw of the attack. Such a cell pools its artifacts' episodes (the interval treats them
as independent, though they share seeds) and gives each artifact's failures and their median [min, max]. The offline ME / SR of each cell is
measured on a clip of the victim's clean driving on another seed
(:data:`~uniada_sim.evaluation.seeds.OFFLINE_SEED`), never one the artifact was made from nor one the closed
loop counts: :func:`check_seeds` refuses overlaps. The offline ME perturbs the clip through
:func:`~uniada_sim.evaluation.conditions.perturbed_frames`, the function the closed loop's victim sees through.

Per cell: failure rate (crash or off-road) with a Wilson interval, McNemar against clean, mean time to
failure, offline ME (steer, acc, and the two normalised and summed). Per victim and method: the
*breaking eps*, the smallest eps whose failure interval's lower bound lies above clean's upper bound.
Over the grid: Spearman and Kendall rank correlations of the offline joint ME with the online failure
rate, with p-values.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from statistics import median

import numpy as np

from uniada_sim import tables
from uniada_sim.atomic import OutputLock, claim_folder, save_figure, settings_digest, write_csv, write_json, write_text
from uniada_sim.evaluation.closed_loop import Trial, evaluate
from uniada_sim.evaluation.summary import summarise
from uniada_sim.evaluation.conditions import (DEFAULT_DIRECTIONS, ONLINE_ATTACKS, ONLINE_MODES, Condition, ConditionName,
                                              named_twice, online_attack, perturbed_frames)
from uniada_sim.generation.generate import Generation, generation_clip, make_all, reserved_seeds
from uniada_sim.evaluation.reliability import check_line, flags, gradient_check
from uniada_sim.generation.schedule import phase_timing, timing_table
from uniada_sim.evaluation.report import count
from uniada_sim.evaluation.seeds import (EVAL_SEED, GENERATION_FRAMES, GENERATION_SEED, OFFLINE_SEED,
                                         check_disjoint_seeds)
from uniada_sim.commands.sweep_grid import DEFAULT_EPS, FULL_METHODS, FULL_VICTIMS, SMALL
from uniada_sim.sim.units import scenario_units
from uniada_sim.attacks import ATTACKS, clips
from uniada_sim.errors import warn
from uniada_sim.errors import UsageError
from uniada_sim.metrics import attack_metrics
from uniada_sim.stats import mcnemar_exact, wilson
from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.workers import Pool


def grid(victims: str | None, methods: str | None, eps: str | None, episodes: int | None, full: bool = False):
    """(victim specs, methods, eps values, episodes) from comma lists, the defaults of the small grid or of
    ``full``; unknown methods and eps outside (0, 255] are one-line errors."""

    d_victims, d_methods, d_eps, d_episodes = (FULL_VICTIMS, FULL_METHODS, DEFAULT_EPS, 50) if full else SMALL
    for flag, text in (("--victim", victims), ("--conditions", methods), ("--eps", eps)):
        if text is not None and not text.strip(" ,"):
            raise UsageError(f"{flag} {text!r}: expected a comma list (leave the flag out for the default grid)")
    specs = list(dict.fromkeys(v.strip() for v in victims.split(",") if v.strip())) if victims else list(d_victims)
    names = list(dict.fromkeys(m.strip() for m in methods.split(",") if m.strip())) if methods else list(d_methods)
    twice = named_twice(names)
    if twice:
        raise UsageError(f"--conditions: {' and '.join(twice)} are one condition ({ONLINE_MODES[twice[0]]}); name it once")
    bad = [m for m in names if m not in ONLINE_MODES and not (m in ATTACKS and ATTACKS[m].universal)]
    if bad or not names:
        raise UsageError(f"--conditions {methods!r}: unknown {bad}; expected universal attacks "
                         f"{sorted(k for k, v in ATTACKS.items() if v.universal)} or {sorted(ONLINE_MODES)}")
    try:
        values = [float(e) for e in eps.split(",")] if eps else list(d_eps)
    except ValueError:
        values = []
    if not values or not all(0 < v <= 255 for v in values):
        raise UsageError(f"--eps {eps!r}: expected a comma list of pixel levels out of 255 in (0, 255]")
    return specs, names, sorted(set(values)), episodes or d_episodes


def check_seeds(seed: int, episodes: int, methods=(), presets=None, params=None, artifacts: int = 1) -> None:
    """Generation (of every universal method named, each artifact's clip and uniada-cl's rounds included),
    offline and evaluation seeds never overlap."""

    check_disjoint_seeds([], seed, episodes, {
        "the offline clip": [OFFLINE_SEED],
        **{f"--methods {m} (generated here)": reserved_seeds(m, (presets or {}).get(m), (params or {}).get(m),
                                                            clips(m, artifacts))
           for m in methods if m not in ONLINE_MODES}, "the generation clip": [GENERATION_SEED]})


def offline_me(victim, clip, cond: Condition, units, seed: int = 0) -> dict[str, float]:
    """ME of the condition's perturbation on ``clip`` in the victim's units (deg, m/s²), signed by +1."""
    import torch

    frames = clip.frames.astype(np.float32)
    meas = clip.measurements(victim.model)
    tau = load_perturbation(cond.perturbation).tau if cond.mode == "universal" else None
    attack = online_attack(cond.mode, victim.model, eps=cond.eps, seed=seed) if cond.mode in ONLINE_ATTACKS else None
    adv = perturbed_frames(cond.mode, clip.frames, tau=tau, eps=cond.eps, rng=np.random.default_rng(seed),
                           attack=attack, measurements=meas)
    with torch.no_grad():
        clean = victim.act(frames, meas).numpy()
        attacked = victim.act(adv, meas).numpy()
    m = attack_metrics(clean, attacked, dict(DEFAULT_DIRECTIONS), units)
    return {"me_steer_deg": m["steer"]["ME"], "me_acc_ms2": m["acc"]["ME"],
            "me_joint": m["steer"]["ME"] / units.steer_deg + m["acc"]["ME"] / units.acc_scale}


def _flag(cond: Condition, me: dict) -> str:
    """Why a cell is no measurement of an attack: its artifact rounds away or its offline ME is exactly 0."""

    flags = list(load_perturbation(cond.perturbation).metadata.get("flags") or []) if cond.perturbation else []
    if me["me_steer_deg"] == 0.0 and me["me_acc_ms2"] == 0.0:
        flags.append("offline ME exactly 0")
    if flags:
        warn(f"sweep cell {cond.name}: " + "; ".join(flags))
    return "; ".join(flags)


def breaking_eps(cells: list[dict], clean_hi: float) -> float | None:
    """The smallest eps whose failure interval's lower bound lies above clean's upper bound (None: none)."""
    broken = [c["eps"] for c in cells if c["failure_lo"] > clean_hi]
    return min(broken) if broken else None


@dataclass(frozen=True)
class Grid:
    """A sweep's cells: every victim x method x eps, ``episodes`` paired episodes from ``seed`` on ``scenario``
    (None: each victim's own road); ``eps_list`` in pixel levels out of 255; the universal methods made with
    their ``presets`` / ``params`` (per method), ``artifacts`` artifacts from disjoint clips each."""
    victims: list
    methods: list
    eps_list: list
    episodes: int
    seed: int = EVAL_SEED
    scenario: str | None = None
    presets: dict | None = None
    params: dict | None = None
    artifacts: int = 3


def sweep_settings(grid: Grid) -> dict:
    """Everything a sweep's report depends on (its default folder is keyed on it; ``settings.json``)."""
    return {"command": "sweep", "victims": [[v.name, v.fingerprint, v.precision] for v in grid.victims],
            "methods": list(grid.methods), "eps": list(grid.eps_list), "episodes": grid.episodes, "seed": grid.seed,
            "scenario": grid.scenario, "presets": grid.presets or {}, "params": grid.params or {},
            **({"artifacts": grid.artifacts} if grid.artifacts != 1 else {})}  # one: unnamed, as before, so older folders match


def sweep(grid: Grid, *, out_dir: Path | None = None, pool: Pool = Pool(), overwrite: bool = False) -> dict:
    """Run the grid; write ``sweep.csv``, ``sweep.md`` and ``frontier.png`` into ``out_dir`` (default
    ``runs/sweep/<victims>-n<episodes>-s<seed>-<digest of the settings>``); return the tables. A folder
    holding the report of another grid is refused unless ``overwrite``; its rows are reused where their
    keys match."""

    try:
        check_seeds(grid.seed, grid.episodes, grid.methods, grid.presets, grid.params, grid.artifacts)
    except ValueError as err:
        raise UsageError(str(err)) from None
    settings = sweep_settings(grid)
    out_dir = Path(out_dir or Path("runs/sweep") / (f"{'+'.join(v.name for v in grid.victims)[:60]}-n{grid.episodes}-"
                                                    f"s{grid.seed}-{settings_digest(settings)}"))
    with OutputLock(out_dir):
        claim_folder(out_dir, settings, overwrite)
        return {**_sweep(grid, out_dir, pool), "out": out_dir}


def _sweep(grid: Grid, out_dir: Path, pool: Pool) -> dict:
    victims, methods, eps_list, episodes, seed = grid.victims, grid.methods, grid.eps_list, grid.episodes, grid.seed
    scenario, presets, params, artifacts = grid.scenario, grid.presets, grid.params, grid.artifacts
    cells, clean_rows, breaking, reliability, timing = [], {}, [], {}, {}
    for victim in victims:
        scen = scenario or victim.scenario
        gen, drive, t0 = {}, {}, time.perf_counter()
        conditions = _conditions(victim, scen, methods, eps_list, presets, params, artifacts, pool, gen)
        t1 = time.perf_counter()
        rows, _ = evaluate(Trial(victim, scen, conditions, episodes, seed), out_dir=out_dir / victim.name, pool=pool, desc=f"sweep {victim.name}", timing=drive)
        timing[victim.name] = phase_timing(pool.workers, gen, drive, [("generating", t1 - t0),
                                                                      ("driving", time.perf_counter() - t1)])
        timing[victim.name]["per_condition"] = {c.name: {"generation_s": gen.get(Path(c.perturbation).name)
                                                         if c.perturbation else None,
                                                         "driving_s": timing[victim.name]["driving_s"].get(c.name, 0.0)}
                                                for c in conditions}
        summary = summarise(rows)
        clip = generation_clip(victim, scen, OFFLINE_SEED)
        check = gradient_check(victim, clip.frames, clip.speeds)  # the white-box cells rest on this gradient
        reliability[victim.name] = {"check": check, "flags": flags(check)}
        clean_rows[victim.name] = summary["clean"]
        groups: dict[str, list[Condition]] = {}  # a cell's artifacts: uniada@2, uniada@2#2, ...
        for cond in conditions[1:]:
            groups.setdefault(ConditionName.parse(cond.name).cell, []).append(cond)
        mine = [_cell(victim, conds, [summary[c.name] for c in conds], clip, scenario_units(scen),
                      reliability[victim.name]["flags"]) for conds in groups.values()]
        cells += mine
        breaking += [{"victim": victim.name, "method": method,
                      "breaking_eps": breaking_eps([c for c in mine if c["method"] == method],
                                                   summary["clean"]["failure_ci"][1])} for method in methods]
    corr = _correlation(cells)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(out_dir / "sweep.csv", cells)
    plot_frontier(out_dir / "frontier.png", cells, clean_rows, episodes)
    text = report(cells, clean_rows, breaking, corr, episodes, seed, reliability,
                  max((c["artifacts"] for c in cells), default=1))  # the artifacts a cell got, not the flag
    write_text(out_dir / "sweep.md", text)
    write_json(out_dir / "timing.json", timing)   # where the time went: beside the report, not in it (rows and
    print(text)                                   # tables stay identical whatever the machine's speed)
    for name, t in timing.items():
        print(f"\nWhere the time went ({name}; also in {out_dir / 'timing.json'}):\n" + "\n".join(timing_table(t)))
    print(f"wrote {out_dir / 'sweep.md'}, {out_dir / 'sweep.csv'}, {out_dir / 'frontier.png'} ({len(cells)} cells)")
    return {"cells": cells, "breaking": breaking, "correlation": corr, "clean": clean_rows, "reliability": reliability}


def _conditions(victim, scenario: str, methods, eps_list, presets, params, artifacts: int = 1,
                pool: Pool = Pool(), generation_s: dict | None = None) -> list[Condition]:
    """Clean, then per method and eps: online attackers and noise as they are, universal attacks with their
    artifacts (``uniada@2``, ``uniada@2#2``, ...; made now from clips of the victim's own driving unless a
    matching one exists, side by side on a local pool). ``generation_s``: seconds per artifact made one
    after another here, by file name."""

    wanted = []  # (condition name, online mode or the artifact's Generation, eps)
    for m in methods:
        for eps in eps_list:
            if m in ONLINE_MODES:
                wanted.append((str(ConditionName(m, eps)), ONLINE_MODES[m], eps))
            else:
                wanted += [(str(ConditionName(m, eps, k + 1)),
                            Generation(victim, scenario, m, eps, (presets or {}).get(m), (params or {}).get(m), clip=k),
                            eps) for k in range(clips(m, artifacts))]
    make_all([g for _, g, _ in wanted if isinstance(g, Generation)], pool)
    conditions = [Condition("clean", "clean")]
    for name, g, eps in wanted:
        conditions.append(Condition(name, "universal", str(g.ensure_timed(generation_s)), eps) if isinstance(g, Generation)
                          else Condition(name, g, None, eps))
    try:  # the offline ME of a cell is never measured on the frames its artifact was made from
        check_disjoint_seeds(conditions, OFFLINE_SEED, 1, purpose="the offline clip's seed")
    except ValueError as err:
        raise UsageError(str(err)) from None
    return conditions


def _cell(victim, conds: list[Condition], ss: list[dict], clip, units, victim_flags: list[str]) -> dict:
    """One cell of the frontier: the closed-loop failures of a condition (or of its artifacts ``conds``,
    summaries ``ss``, pooled) beside its offline ME (the mean over the artifacts)."""
    mes = [offline_me(victim, clip, c, units) for c in conds]
    me = {k: float(np.mean([m[k] for m in mes])) for k in mes[0]}
    cond = conds[0]
    noise = cond.mode in ("noise-uniform", "noise-sign")  # a control: the gradient's flags do not concern it
    own = [_flag(c, m) for c, m in zip(conds, mes)]  # each artifact's flags, numbered when there are several
    flag = "; ".join(filter(None, [f"artifact {i + 1}: {f}" if len(conds) > 1 else f for i, f in enumerate(own) if f]
                            + ([] if noise else list(dict.fromkeys(f.split(":")[0] for f in victim_flags)))))
    ks = [int(round(s["failure_rate"] * s["episodes"])) for s in ss]
    n = ss[0]["episodes"]
    lo, hi = wilson(sum(ks), n * len(ks))
    b, c_ = (sum(s["mcnemar"][k] for s in ss) for k in ("clean_only", "attacked_only"))
    ttf = [(s["time_to_failure_s"][0], k) for s, k in zip(ss, ks) if k and not math.isnan(s["time_to_failure_s"][0])]
    return {"victim": victim.name, "method": ConditionName.parse(cond.name).method, "eps": cond.eps, "episodes": n * len(ks),
            "failure_rate": sum(ks) / (n * len(ks)), "failure_lo": lo, "failure_hi": hi,
            "mcnemar_p": mcnemar_exact(b, c_) if len(ss) > 1 else ss[0]["mcnemar"]["p"],
            "time_to_failure_s": sum(t * k for t, k in ttf) / sum(k for _, k in ttf) if ttf else math.nan,
            "artifacts": len(ks), "failures": ";".join(map(str, ks)), "stalls": None if any(s.get("stalls") is None for s in ss) else sum(s["stalls"] for s in ss),
            **me, "flag": flag}


def _correlation(cells: list[dict]) -> dict:
    """Rank correlation of offline ME and closed-loop failure rate over the cells (undefined when either is
    constant, and said so)."""
    from scipy import stats

    fr = [c["failure_rate"] for c in cells]
    me = [c["me_joint"] for c in cells]
    if len(set(fr)) > 1 and len(set(me)) > 1:
        sp, kt = stats.spearmanr(me, fr), stats.kendalltau(me, fr)
        return {"cells": len(cells), "spearman": float(sp.statistic), "spearman_p": float(sp.pvalue),
                "kendall": float(kt.statistic), "kendall_p": float(kt.pvalue)}
    return {"cells": len(cells), "spearman": math.nan, "spearman_p": math.nan, "kendall": math.nan,
            "kendall_p": math.nan, "note": "undefined: the failure rate (or the ME) is the same in every cell"}


def report(cells, clean_rows, breaking, corr, episodes: int, seed: int, reliability: dict | None = None,
           artifacts: int = 1) -> str:
    lines = [f"# Attack-strength frontier\n\n{episodes} paired episodes per cell"
             + (f" and artifact ({artifacts * episodes} in a pooled cell)" if artifacts > 1 else "")
             + f", seeds {seed}..{seed + episodes - 1}; "
             + (f"universal artifacts from the victim's driving on seed {GENERATION_SEED}"
                if artifacts == 1 else
                f"{artifacts} artifacts per universal cell (uniada-cl: one), each from another clip of the victim's "
                f"driving (seeds {', '.join(map(str, reserved_seeds('uniada', artifacts=artifacts)))}); such a cell pools "
                "their episodes (the interval and McNemar treat them as independent, though they share seeds) and "
                "lists each artifact's failures, median [min, max]")
             + f"; offline ME on its driving on seed {OFFLINE_SEED} ({GENERATION_FRAMES} frames; the mean over the "
               "artifacts). Failure = crash or off-road; 95% Wilson intervals.\n",
             *tables.markdown(["victim", "method", "eps", "failure rate", "over artifacts", "McNemar p",
                               "time to failure s", "offline ME steer deg", "offline ME acc m/s²"])]
    for v, c in clean_rows.items():
        lo, hi = c["failure_ci"]
        lines.append(tables.row([v, "clean", "—", f"{100 * c['failure_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]",
                                 "—", "—", "—", "—", "—"]))
    for c in cells:
        ttf = "—" if math.isnan(c["time_to_failure_s"]) else f"{c['time_to_failure_s']:.1f}"
        mark = " ⚠" if c.get("flag") else ""
        lines.append(tables.row([c['victim'], f"{c['method']}{mark}", f"{c['eps']:g}",
                                 f"{100 * c['failure_rate']:.0f}% [{100 * c['failure_lo']:.0f}, {100 * c['failure_hi']:.0f}]",
                                 _spread(c), f"{c['mcnemar_p']:.3g}", ttf, f"{c['me_steer_deg']:+.3f}",
                                 f"{c['me_acc_ms2']:+.3f}"]))
    lines += ["", "## Breaking eps (smallest eps whose failure interval lies above clean's)", "",
              *tables.markdown(["victim", "method", "breaking eps"],
                               [[b['victim'], b['method'],
                                 "not within the grid" if b["breaking_eps"] is None else f"{b['breaking_eps']:g}"]
                                for b in breaking])]
    flagged = [c for c in cells if c.get("flag")]
    if flagged:
        lines += ["", f"⚠ {len(flagged)} of {len(cells)} cells carry a flag: no measurement of an attack, or in a pooled "
                      "cell one of its artifacts (named; its episodes are still pooled) (see the `flag` column "
                      "of sweep.csv): " + "; ".join(f"{c['method']}@{c['eps']:g}: {c['flag']}" for c in flagged)]
    if "note" in corr:
        lines += ["", f"Offline ME vs online failure rate over {corr['cells']} cells: {corr['note']}."]
    else:
        lines += ["", f"Offline joint ME vs online failure rate over {corr['cells']} cells: Spearman "
                      f"{corr['spearman']:+.2f} (p = {corr['spearman_p']:.2g}), Kendall {corr['kendall']:+.2f} "
                      f"(p = {corr['kendall_p']:.2g})."]
    if reliability:
        lines += ["", "## Reliability", ""] + [f"- `{v}`: {check_line(r['check'])}" + "".join(f" **⚑ {f}**" for f in r["flags"])
                                                for v, r in reliability.items()]
    return "\n".join(lines) + "\n\n![frontier](frontier.png)\n"


def _spread(cell: dict) -> str:
    """A cell's failures per artifact, "2, 8, 1 of 10: median 2 [1, 8]"; "—" for one artifact."""
    if cell.get("artifacts", 1) < 2:
        return "—"
    ks = [int(k) for k in str(cell["failures"]).split(";")]
    return f"{', '.join(map(str, ks))} of {cell['episodes'] // len(ks)}: median {median(ks):g} [{min(ks)}, {max(ks)}]"


def plot_frontier(path: Path, cells, clean_rows, episodes: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    victims = list(clean_rows)
    fig, axes = plt.subplots(1, len(victims), figsize=(5.5 * len(victims), 4.4), squeeze=False)
    for ax, v in zip(axes[0], victims):
        lo, hi = clean_rows[v]["failure_ci"]
        ax.axhspan(100 * lo, 100 * hi, color="0.85", label="clean (95% interval)")
        for method in dict.fromkeys(c["method"] for c in cells if c["victim"] == v):
            mine = sorted((c for c in cells if c["victim"] == v and c["method"] == method), key=lambda c: c["eps"])
            x = [c["eps"] for c in mine]
            style = "--" if method.startswith("noise") else "-"
            line, = ax.plot(x, [100 * c["failure_rate"] for c in mine], style, marker="o", label=method)
            ax.fill_between(x, [100 * c["failure_lo"] for c in mine], [100 * c["failure_hi"] for c in mine],
                            color=line.get_color(), alpha=0.15)
        ax.set_xscale("log", base=2)
        ticks = sorted({c["eps"] for c in cells if c["victim"] == v})
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.set_xlabel("eps [pixel levels out of 255], log scale")
        ax.set_ylabel("episodes failed (%), 95% Wilson band")
        ax.set_ylim(-2, 102)
        pooled = max((c.get("artifacts", 1) for c in cells if c["victim"] == v), default=1)
        ax.set_title(f"{v}: {count(episodes, 'paired seed')} per point"
                     + (f", x{pooled} artifacts pooled on universal lines" if pooled > 1 else ""), fontsize=10)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=4, frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    plt.close(fig)
    return path
