"""The attack-strength frontier: victims × methods × eps in closed loop, with the offline ME of the same
attack next to each cell.

For every victim, one :func:`~uniada_sim.evaluation.closed_loop.evaluate` call drives clean and every
(method, eps) cell on the same evaluation seeds (paired), resumable from ``<out>/<victim>/episodes.jsonl``.
Universal artifacts are generated once per (victim, method, eps) from the victim's own driving on the
generation seed (:mod:`uniada_sim.evaluation.generate`) and reused. The offline ME / SR of each cell is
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
from pathlib import Path

import numpy as np

from uniada_sim.atomic import OutputLock, claim_folder, save_figure, settings_digest, write_csv, write_text
from uniada_sim.evaluation.closed_loop import evaluate, summarise
from uniada_sim.evaluation.conditions import (DEFAULT_DIRECTIONS, ONLINE_ATTACKS, ONLINE_MODES, Condition,
                                              named_twice, online_attack, perturbed_frames)
from uniada_sim.evaluation.generate import ensure_perturbation, generation_clip, reserved_seeds
from uniada_sim.evaluation.reliability import check_line, flags, gradient_check
from uniada_sim.evaluation.report import count
from uniada_sim.evaluation.seeds import (EVAL_SEED, GENERATION_FRAMES, GENERATION_SEED, OFFLINE_SEED,
                                         check_disjoint_seeds)
from uniada_sim.evaluation.sweep_grid import DEFAULT_EPS, FULL_METHODS, FULL_VICTIMS, SMALL
from uniada_sim.sim.units import scenario_units
from uniada_sim.attacks import ATTACKS
from uniada_sim.errors import warn
from uniada_sim.evaluation.jobs import UsageError
from uniada_sim.metrics import attack_metrics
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


def check_seeds(seed: int, episodes: int, methods=(), presets=None, params=None) -> None:
    """Generation (of every universal method named, uniada-cl's rounds included), offline and evaluation
    seeds never overlap."""

    check_disjoint_seeds([], seed, episodes, {
        "the offline clip": [OFFLINE_SEED],
        **{f"--methods {m} (generated here)": reserved_seeds(m, (presets or {}).get(m), (params or {}).get(m))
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


def sweep_settings(victims, methods, eps_list, episodes: int, seed: int, scenario, presets, params) -> dict:
    """Everything a sweep's report depends on (its default folder is keyed on it; ``settings.json``)."""
    return {"command": "sweep", "victims": [[v.name, v.fingerprint, v.precision] for v in victims],
            "methods": list(methods), "eps": list(eps_list), "episodes": episodes, "seed": seed, "scenario": scenario,
            "presets": presets or {}, "params": params or {}}


def sweep(victims, methods, eps_list, episodes: int, *, out_dir: Path | None = None, seed: int = EVAL_SEED,
          scenario: str | None = None, pool: Pool = Pool(), presets=None, params=None, overwrite: bool = False) -> dict:
    """Run the grid; write ``sweep.csv``, ``sweep.md`` and ``frontier.png`` into ``out_dir`` (default
    ``runs/sweep/<victims>-n<episodes>-s<seed>-<digest of the settings>``); return the tables. A folder
    holding the report of another grid is refused unless ``overwrite``; its rows are reused where their
    keys match."""

    try:
        check_seeds(seed, episodes, methods, presets, params)
    except ValueError as err:
        raise UsageError(str(err)) from None
    settings = sweep_settings(victims, methods, eps_list, episodes, seed, scenario, presets, params)
    out_dir = Path(out_dir or Path("runs/sweep") / (f"{'+'.join(v.name for v in victims)[:60]}-n{episodes}-s{seed}-"
                                                    f"{settings_digest(settings)}"))
    with OutputLock(out_dir):
        claim_folder(out_dir, settings, overwrite)
        return {**_sweep(victims, methods, eps_list, episodes, out_dir, seed, scenario, pool, presets, params),
                "out": out_dir}


def _sweep(victims, methods, eps_list, episodes, out_dir, seed, scenario, pool, presets, params) -> dict:
    cells, clean_rows, breaking, reliability = [], {}, [], {}
    for victim in victims:
        scen = scenario or victim.scenario
        conditions = _conditions(victim, scen, methods, eps_list, presets, params)
        rows, _ = evaluate(victim, scen, conditions, episodes, seed, out_dir=out_dir / victim.name, pool=pool,
                           desc=f"sweep {victim.name}")
        summary = summarise(rows)
        clip = generation_clip(victim, scen, OFFLINE_SEED)
        check = gradient_check(victim, clip.frames, clip.speeds)  # the white-box cells rest on this gradient
        reliability[victim.name] = {"check": check, "flags": flags(check)}
        clean_rows[victim.name] = summary["clean"]
        mine = [_cell(victim, cond, summary[cond.name], clip, scenario_units(scen), reliability[victim.name]["flags"])
                for cond in conditions[1:]]
        cells += mine
        breaking += [{"victim": victim.name, "method": method,
                      "breaking_eps": breaking_eps([c for c in mine if c["method"] == method],
                                                   summary["clean"]["failure_ci"][1])} for method in methods]
    corr = _correlation(cells)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(out_dir / "sweep.csv", cells)
    plot_frontier(out_dir / "frontier.png", cells, clean_rows, episodes)
    text = report(cells, clean_rows, breaking, corr, episodes, seed, reliability)
    write_text(out_dir / "sweep.md", text)
    print(text)
    print(f"wrote {out_dir / 'sweep.md'}, {out_dir / 'sweep.csv'}, {out_dir / 'frontier.png'} ({len(cells)} cells)")
    return {"cells": cells, "breaking": breaking, "correlation": corr, "clean": clean_rows, "reliability": reliability}


def _conditions(victim, scenario: str, methods, eps_list, presets, params) -> list[Condition]:
    """Clean, then one condition per method and eps: online attackers and noise as they are, universal
    attacks with their artifact (made now from the victim's own driving unless a matching one exists)."""

    conditions = [Condition("clean", "clean")]
    for m in methods:
        for eps in eps_list:
            if m in ONLINE_MODES:
                conditions.append(Condition(f"{m}@{eps:g}", ONLINE_MODES[m], None, eps))
            else:
                path = ensure_perturbation(victim, scenario, m, eps, preset=(presets or {}).get(m),
                                           params=(params or {}).get(m))
                conditions.append(Condition(f"{m}@{eps:g}", "universal", str(path), eps))
    try:  # the offline ME of a cell is never measured on the frames its artifact was made from
        check_disjoint_seeds(conditions, OFFLINE_SEED, 1, purpose="the offline clip's seed")
    except ValueError as err:
        raise UsageError(str(err)) from None
    return conditions


def _cell(victim, cond: Condition, s: dict, clip, units, victim_flags: list[str]) -> dict:
    """One cell of the frontier: the closed-loop failures of ``cond`` (summary ``s``) beside its offline ME."""
    me = offline_me(victim, clip, cond, units)
    noise = cond.mode in ("noise-uniform", "noise-sign")  # a control: the gradient's flags do not concern it
    flag = "; ".join(filter(None, [_flag(cond, me)] + ([] if noise else [f.split(":")[0] for f in victim_flags])))
    return {"victim": victim.name, "method": cond.name.rsplit("@", 1)[0], "eps": cond.eps, "episodes": s["episodes"],
            "failure_rate": s["failure_rate"], "failure_lo": s["failure_ci"][0], "failure_hi": s["failure_ci"][1],
            "mcnemar_p": s["mcnemar"]["p"], "time_to_failure_s": s["time_to_failure_s"][0], **me, "flag": flag}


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


def report(cells, clean_rows, breaking, corr, episodes: int, seed: int, reliability: dict | None = None) -> str:
    lines = [f"# Attack-strength frontier\n\n{episodes} paired episodes per cell, seeds {seed}..{seed + episodes - 1}; "
             f"universal artifacts from the victim's driving on seed {GENERATION_SEED}, offline ME on its driving on "
             f"seed {OFFLINE_SEED} ({GENERATION_FRAMES} frames). Failure = crash or off-road; 95% Wilson intervals.\n",
             "| victim | method | eps | failure rate | McNemar p | time to failure s | offline ME steer deg | "
             "offline ME acc m/s² |", "|---|---|---|---|---|---|---|---|"]
    for v, c in clean_rows.items():
        lo, hi = c["failure_ci"]
        lines.append(f"| {v} | clean | — | {100 * c['failure_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] | — | — | — | — |")
    for c in cells:
        ttf = "—" if math.isnan(c["time_to_failure_s"]) else f"{c['time_to_failure_s']:.1f}"
        mark = " ⚠" if c.get("flag") else ""
        lines.append(f"| {c['victim']} | {c['method']}{mark} | {c['eps']:g} | {100 * c['failure_rate']:.0f}% "
                     f"[{100 * c['failure_lo']:.0f}, {100 * c['failure_hi']:.0f}] | {c['mcnemar_p']:.3g} | {ttf} | "
                     f"{c['me_steer_deg']:+.3f} | {c['me_acc_ms2']:+.3f} |")
    lines += ["", "## Breaking eps (smallest eps whose failure interval lies above clean's)", "",
              "| victim | method | breaking eps |", "|---|---|---|"]
    for b in breaking:
        eps = "not within the grid" if b["breaking_eps"] is None else f"{b['breaking_eps']:g}"
        lines.append(f"| {b['victim']} | {b['method']} | {eps} |")
    flagged = [c for c in cells if c.get("flag")]
    if flagged:
        lines += ["", f"⚠ {len(flagged)} of {len(cells)} cells are no measurement of an attack (see the `flag` column "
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
        ax.set_title(f"{v}: {count(episodes, 'paired seed')} per point", fontsize=10)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=4, frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    plt.close(fig)
    return path
