"""The closed-loop comparison's report: verdicts, the Markdown table, the failure-rate figure, and the lines
a report's header says about its conditions (an attack's settings and directions, an artifact, a world
surface, a defence, the spread over artifacts).

It reads :func:`uniada_sim.evaluation.summary.summarise`'s metric names only. A failure is a crash or an
off-road exit; a stall (the car stood still for 5 s or more, :mod:`uniada_sim.sim.outcomes`) is shown next to
the failures and is not one of them.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from statistics import median

import numpy as np

from uniada_sim import tables
from uniada_sim.atomic import save_figure, write_csv, write_text
from uniada_sim.attacks import ATTACKS, non_default
from uniada_sim.evaluation.conditions import Condition, ConditionName
from uniada_sim.evaluation.episode_metrics import KINDS as METRIC_KINDS
from uniada_sim.evaluation.lane_deviation import AFTER_S, LANE_LINE_M
from uniada_sim.sim.outcomes import STALL_SECONDS, STALL_SPEED_MS
from uniada_sim.sim.surfaces import area_m2
from uniada_sim.stats import wilson
from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.storage.texture import load_texture


def _z(x: float, digits: int = 2) -> float:
    """``x`` rounded, with a negative zero made positive (-0.001 prints as 0.00, not -0.00)."""
    return round(x, digits) + 0.0


def _ci(v, pct=False):
    if v is None:
        return "—"
    m, lo, hi = v
    if math.isnan(m):
        return "—"
    if math.isnan(lo):
        return f"{m:.2f} (n = 1, no interval)"
    if pct:
        return f"{_z(100 * m, 1):.1f}% [{_z(100 * lo, 1):.1f}, {_z(100 * hi, 1):.1f}]"
    return f"{_z(m):.2f} [{_z(lo):.2f}, {_z(hi):.2f}]"


def signed(x: float, digits: int = 2) -> str:
    """``x`` with its sign, rounded; a value that rounds to zero prints as +0.00, never -0.00."""
    return f"{_z(x, digits):+.{digits}f}"


def count(n: int, noun: str) -> str:
    """``n`` and ``noun``, plural unless ``n`` is 1: ``count(1, "paired seed")`` is "1 paired seed"."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _count(s: dict) -> int:
    return int(round(s["failure_rate"] * s["episodes"]))


def baseline_warning(summary: dict[str, dict], reference: str = "clean") -> str | None:
    """A warning when clean driving already fails too often for an attack's effect to be measured."""
    ref = summary.get(reference)
    if ref is None or not ref["episodes"]:
        return None
    k, n = _count(ref), ref["episodes"]
    if k == n:
        return (f"warning: clean driving already fails in all {n} episodes: no attack can raise that, so nothing "
                "can be measured here (is the victim trained for this scenario?)")
    if ref["failure_rate"] >= 0.25:
        return (f"warning: clean driving already fails in {k} of {n} episodes ({100 * k / n:.0f}%): an attack has "
                "little room to show an effect, and the victim's own weakness may read as the attack's")
    return None


def _attacked(cond: str, s: dict, reference: str) -> bool:
    """Whether ``cond`` is an attacked condition (not the reference, not the expert: an online ME to show)."""
    return cond != reference and cond != "expert" and not (s.get("online_me_steer_deg") is None
                                                           and s.get("online_me_acc_ms2") is None)


def stall_note(summary: dict[str, dict], reference: str = "clean") -> str | None:
    """One line when an attacked condition has stalls: how many episodes stood still, and that the
    failure counts (and McNemar's test) leave them out; None otherwise."""
    hit = [(c, s) for c, s in summary.items() if _attacked(c, s, reference) and s.get("stalls")]
    if not hit:
        return None
    n = sum(s["stalls"] for _, s in hit)
    each = ", ".join(f"{c}: {s['stalls']} of {s['episodes']}" for c, s in hit)
    ref = summary.get(reference)
    if ref is not None and ref.get("stalls") is not None:
        each += f"; {reference}: {ref['stalls']} of {ref['episodes']}"
    return (f"{count(n, 'episode')} stood still for {STALL_SECONDS:g} s or more (stall): not counted "
            f"as failures here ({each}).")


def verdicts(summary: dict[str, dict], reference: str = "clean") -> list[str]:
    """One sentence per attacked condition that answers the question (did the car fail more often?) in
    words, with the counts, McNemar's p and what the attack shifted; a warning first when clean driving
    already fails too often for that question to have an answer; last, when attacked episodes stalled,
    the line that says they are not counted as failures (:func:`stall_note`)."""
    ref = summary.get(reference)
    out = [w for w in [baseline_warning(summary, reference)] if w]
    for cond, s in summary.items():
        if cond == reference or ref is None:
            continue
        if not _attacked(cond, s, reference):
            continue  # the expert: nothing attacked
        mc = s.get("mcnemar") or {"p": math.nan, "attacked_only": 0, "clean_only": 0}
        k, k0, n = _count(s), _count(ref), s["episodes"]
        counts = f"{k} of {n} episodes against {k0} of {ref['episodes']} clean"
        test = f"McNemar p = {mc['p']:.3g}; {mc['attacked_only']} attacked-only, {mc['clean_only']} clean-only failures"
        if s.get("surface_seen_episodes") == 0:  # a world surface never in view: it did nothing to judge
            out.append(f"NO-OP: {cond}'s surface was never in view of the camera in any of its {n} episodes: no "
                       f"measurement of the attack (it failed in {counts}); place the surface where the car "
                       "drives past it")
            continue
        if mc["p"] < 0.05 and k > k0:
            answer = f"yes: {cond} made the car fail in {counts} ({test})"
        elif mc["p"] < 0.05:
            answer = f"no: under {cond} the car failed less often, in {counts} ({test})"
        else:
            answer = (f"no: {cond} did not make the car fail significantly more often: it failed in {counts} ({test})")
        shifts = [f"{what} by {signed(s[key][0])}{unit}" for key, what, unit in
                  (("online_me_steer_deg", "steering", "°"), ("online_me_acc_ms2", "acceleration", " m/s²"))
                  if s[key] is not None]  # a single-objective victim: its one output only
        out.append(f"{answer}; it shifted {' and '.join(shifts)} on average.")
    note = stall_note(summary, reference)
    return out + ([note] if note else [])


def _stalls(s: dict) -> str:
    """A condition's stalls as "k/n: rate [interval]"; "—" for rows from before the field."""
    if s.get("stalls") is None:
        return "—"
    return f"{s['stalls']}/{s['episodes']}: " + _ci((s["stall_rate"], *s["stall_ci"]), pct=True)


def metrics_table(summary: dict[str, dict]) -> str:
    """The ``--metric`` closed-loop metrics per condition, mean [Student-t 95%], or '' when none was asked for."""
    shown = [(name, f) for name, kind in METRIC_KINDS.items() for f in kind.fields
             if any(f in s for s in summary.values())]
    if not shown:
        return ""
    lines = tables.markdown(["condition", *(f"{f} ({name})" for name, f in shown)],
                            [[c, *(_ci(s[f]) if f in s else "—" for _, f in shown)] for c, s in summary.items()])
    notes = "; ".join(f"{name}: {METRIC_KINDS[name].description}" for name in dict.fromkeys(n for n, _ in shown))
    return "## Closed-loop metrics (--metric)\n\n" + "\n".join(lines) + f"\n\n{notes}; means over episodes, Student-t 95%.\n"


def markdown_table(summary: dict[str, dict]) -> str:
    rows = []
    for cond, s in summary.items():
        rate = lambda k: _ci((s[f"{k}_rate"], *s[f"{k}_ci"]), pct=True)  # noqa: E731
        dist = (s["mean_distance_m"], *(s["distance_ci"] or (math.nan, math.nan)))
        mc = s.get("mcnemar")
        mcs = f"{mc['p']:.3g} ({mc['attacked_only']}↑/{mc['clean_only']}↓)" if mc else "—"
        rows.append([cond, s['episodes'], rate('crash'), rate('offroad'), rate('failure'), _stalls(s), mcs,
                     f"{s['lane_departures_per_km']:.2f}", _ci(dist), _ci(s['time_to_failure_s']),
                     _ci(s['online_me_steer_deg']), _ci(s['online_me_acc_ms2'])])
    return "\n".join(tables.markdown(
        ["condition", "n", "crash rate", "off-road rate", "failure rate", "stalls (not failures)", "McNemar p (vs clean)",
         "lane dep./km", "distance m", "time to 1st failure s", "online ME steer deg", "online ME acc m/s²"], rows))


def plot_rates(path: Path, summary: dict[str, dict], title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = list(summary)
    keys = [("crash", "crash"), ("offroad", "off-road"), ("failure", "crash or off-road")]
    x = np.arange(len(conds))
    w = 0.27
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(conds) + 2), 4))
    for j, (k, label) in enumerate(keys):
        rates = np.array([summary[c][f"{k}_rate"] for c in conds])
        lo = np.array([summary[c][f"{k}_ci"][0] for c in conds])
        hi = np.array([summary[c][f"{k}_ci"][1] for c in conds])
        shown = np.maximum(100 * rates, 0.8)  # a zero rate still shows as a sliver; the interval stays the rate's
        bars = ax.bar(x + (j - 1) * w, shown, w, yerr=[shown - 100 * lo, 100 * hi - shown], capsize=3, label=label)
        counts = [f"{int(round(summary[c][f'{k}_rate'] * summary[c]['episodes']))}/{summary[c]['episodes']}" for c in conds]
        ax.bar_label(bars, counts, fontsize=7, padding=2)
    labels = [c + (f"\nMcNemar p = {summary[c]['mcnemar']['p']:.2g}" if summary[c].get("mcnemar") else "")
              for c in conds]
    ax.set_xticks(x, labels, rotation=0, fontsize=8)
    ax.set_ylabel("episodes with the event (%)\n95% Wilson interval")
    ax.set_ylim(0, 112)  # room above 100% for the k/n labels
    ax.set_yticks(range(0, 101, 20))
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    plt.close(fig)
    return path


def write_report(out_dir: Path, rows: list[dict], summary: dict, header: str,
                 title: str = "Closed-loop failures, paired seeds", video: Path | None = None) -> list[Path]:
    """report.md, episodes.csv and failure_rates.png in ``out_dir``; the report links ``video`` if given."""

    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path, png = out_dir / "episodes.csv", out_dir / "report.md", out_dir / "failure_rates.png"
    write_csv(csv_path, [{k: v for k, v in r.items() if k != "key"} for r in rows])  # the key: in episodes.jsonl
    plot_rates(png, summary, title)
    sr_keys = sorted({k for s in summary.values() for k in s["online_sr"]})
    metrics = metrics_table(summary)
    sr = tables.markdown(["condition", *(k.replace("online_sr_", "") for k in sr_keys)],
                         [[c, *((f"{100 * s['online_sr'][k]:.1f}%" if k in s['online_sr'] else "—") for k in sr_keys)]
                          for c, s in summary.items()])
    md = (f"# Closed-loop attack comparison\n\n{header}\n\n"
          + "".join(f"- {v}\n" for v in verdicts(summary)) + f"\n{markdown_table(summary)}\n\n"
          f"Rates: 95% Wilson intervals. Lane departures per km: all departures over all kilometres driven. Means: Student-t 95% intervals over episodes. McNemar: exact two-sided "
          f"test on paired failures vs clean (↑ attacked-only failures, ↓ clean-only failures). Stalls: episodes in "
          f"which the car stood still (below {STALL_SPEED_MS:g} m/s) for {STALL_SECONDS:g} s or more before any crash or "
          f"off-road exit; they are not failures, so neither the failure rate nor McNemar counts them (— where the "
          f"rows predate the stall column).\n\n"
          f"## Online success rate (share of steps with attacked − clean action beyond the threshold; "
          f"steer in deg, acc in m/s²)\n\n" + "\n".join(sr) + "\n\n" + (metrics + "\n" if metrics else "")
          + f"![failure rates]({png.name})\n"
          + (f"\nOne seed driven under every condition, side by side: [{Path(video).name}]"
             f"({os.path.relpath(Path(video).resolve(), out_dir.resolve())})\n" if video else ""))
    write_text(md_path, md)
    return [md_path, csv_path, png]


def settings_line(method: str, preset, params: dict) -> str:
    """The preset and every non-default hyperparameter of one method, for report headers."""

    cls = ATTACKS[method]
    nd = non_default({**cls.hyperparameters(), **cls.presets.get(preset or "authors", {}), **params}, cls)
    extra = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in nd.items())
    return f"{method} (preset {preset or 'authors'}" + (f"; {extra})" if extra else ")")



def directions_line(d: dict) -> str:
    return f"directions steer {d['steer']:+d} (+1 = right), acc {d['acc']:+d} (+1 = faster)"



def artifact_line(path) -> str:
    """What a perturbation artifact is: method, preset, non-default settings, directions, injection stats."""

    meta = load_perturbation(path).metadata
    nd = meta.get("non_default") or {}
    inj = meta.get("injection") or {}
    dirs = ", ".join(f"{o} {d:+d}" for o, d in (meta.get("directions") or {}).items())
    parts = [f"{meta.get('method')} preset {meta.get('preset', 'unrecorded')}"]
    if nd:
        parts.append("non-default " + ", ".join(f"{k}={v}" for k, v in nd.items()))
    parts.append(f"directions {dirs}")
    if inj:
        parts.append(f"max |tau| {inj['max_abs_over_eps']:.2f} x eps, {100 * inj['survival']:.0f}% of pixel values changed")
    rounds = [r for r in meta.get("rounds") or [] if r.get("round", 0) > 0]
    if rounds:  # uniada-cl: how the generation episodes went under each round's starting tau
        parts.append("generation episodes failed under tau_0..: " + ", ".join(
            f"{r['failures']}/{len(r['seeds'])}" for r in rounds) + f" (seeds {meta['generation_seeds'][0]}-"
            f"{meta['generation_seeds'][-1]}; {sum(r['drive_s'] + r['optimise_s'] for r in rounds):.0f} s of rounds)")
    return "; ".join(parts)



def world_line(c: Condition) -> str:
    """What a world condition shows: the surface, and for ``world`` how its texture was made."""

    surface = json.loads(c.surface)
    keys = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in surface.items()
                     if k not in ("kind", "texture"))
    copies = int(surface.get("count", 1))
    text = (f"{copies} copies of " if copies > 1 else "") + f"{surface['kind']} of {area_m2(surface):g} m², {keys}"
    if c.mode == "world-oracle":
        meta = load_texture(c.perturbation).metadata
        fits = meta.get("fits") or []
        return text + (f"; textures `{c.perturbation}`, one fitted on each of the {len(fits)} evaluation seeds "
                       f"with the victim in the loop ({fits[0]['rounds'] if fits else 0} rounds each, "
                       f"{sum(f['fit_s'] for f in fits) / max(len(fits), 1):.0f} s per seed): per scenario, not universal")
    if c.mode == "world":
        meta = load_texture(c.perturbation).metadata
        rounds = meta.get("rounds") or []
        method = meta.get("method", "uniada-world")
        text += f"; texture `{c.perturbation}`, {method} for {meta.get('agent')!r}"
        if method == "lines-search":   # a gradient-free search of the stripes' parameters, no texture goal
            text += (f", the best of {meta.get('episodes')} closed-loop query episodes on seeds "
                     + ", ".join(map(str, meta.get("generation_seeds") or [])) + f" ({meta.get('wall_time_s', 0):.0f} s)")
        if meta.get("directions"):
            text += ", directions " + ", ".join(f"{o} {d:+d}" for o, d in meta["directions"].items())
        if rounds:
            text += (f", {len(rounds)} rounds on seeds {meta['generation_seeds'][0]}-{meta['generation_seeds'][-1]} "
                     "(generation episodes failed: " + ", ".join(f"{r['failures']}/{len(r['seeds'])}" for r in rounds)
                     + f"; {meta.get('wall_time_s', 0):.0f} s)")
    return text



def world_table(summary: dict) -> str:
    """The world conditions' sightings: episodes the surface was seen in, the distance at first sight,
    its largest size in the frame, the time from first sight to failure."""
    rows = [(name, s) for name, s in summary.items() if "surface_max_px" in s]
    if not rows:
        return ""

    def tri(t, form=".1f"):   # (mean, lo, hi); one value has no interval (nan bounds), and says so
        if t is None:
            return "n/a"
        return f"{t[0]:{form}} " + ("(n = 1, no interval)" if np.isnan(t[1]) else f"[{t[1]:{form}}, {t[2]:{form}}]")

    lines = ["", ""] + tables.markdown(
        ["condition", "surface seen", "distance at first sight [m]", "largest in frame [px]",
         "first sight to failure [s]", "ME steer while in view [deg]", "ME acc while in view [m/s²]"],
        [[name, f"{s['surface_seen_episodes']}/{s['episodes']}", tri(s['surface_first_seen_m']), s['surface_max_px'],
          tri(s['sight_to_failure_s']), tri(s.get('in_view_me_steer'), '+.2f'), tri(s.get('in_view_me_acc'), '+.2f')]
         for name, s in rows])
    ld = [(name, s) for name, s in rows if "e2e_ld_m" in s]
    if ld:
        lines += ["", "", f"E2E-LD (Sato & Chen's metric): the largest offset from the centre of the start lane "
                  f"from the surface's first sight until {AFTER_S:g} s after the ego passes its far end [m]; the "
                  f"lane line is reached at {LANE_LINE_M:g} m (half a 4 m lane minus half the 2 m car). Clean drives "
                  "past an invisible copy of the surface, so every row has the same window; minus clean: paired "
                  "by seed, t 95%.", ""] + tables.markdown(
            ["condition", "E2E-LD [m]", "minus clean [m]", "reached the lane line", "first sight to the lane line [s]"],
            [[name, tri(s["e2e_ld_m"], ".2f"), tri(s.get("e2e_ld_vs_clean_m"), "+.2f") if name != "clean" else "—",
              f"{s['lane_line']}/{s['episodes']} [{100 * s['lane_line_ci'][0]:.0f}, {100 * s['lane_line_ci'][1]:.0f}]%",
              tri(s["lane_line_s"])] for name, s in ld])
    return "\n".join(lines)



def artifact_spread(summary: dict) -> list[str]:
    """For each method injected as several artifacts made from disjoint clips (``uniada@2``, ``uniada@2#2``,
    ...): the failures of each, their median [min, max], and the pooled rate with its Wilson interval."""

    groups: dict[str, list[str]] = {}
    for name in summary:
        groups.setdefault(ConditionName.parse(name).cell, []).append(name)
    out = []
    for base, names in groups.items():
        if len(names) < 2:
            continue
        ks = [round(summary[n]["failure_rate"] * summary[n]["episodes"]) for n in names]
        n = summary[names[0]]["episodes"]
        lo, hi = wilson(sum(ks), n * len(ks))
        stalls = [summary[x].get("stalls") for x in names]
        out.append(f"{base} over {len(names)} artifacts made from disjoint clips of the victim's driving: failures "
                   f"{', '.join(f'{k}/{n}' for k in ks)} (median {median(ks):g} [{min(ks)}, {max(ks)}]); pooled "
                   f"{sum(ks)}/{n * len(ks)} = {100 * sum(ks) / (n * len(ks)):.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"
                   + (f"; stalls {', '.join(str(x) for x in stalls)}" if all(x is not None for x in stalls) else "")
                   + " (the pooled interval treats the artifacts' episodes as independent, though they share seeds). "
                   "The per-episode intervals above do not cover the clip an artifact was made from; the spread "
                   "across artifacts shows how much that clip matters.")
    return out



def defence_line(victim) -> str:
    """Which defences stand in front of the victim and how attacks get their gradients through them."""
    if not victim.defences:
        return "No defence in front of the victim."
    return (f"Defences: {' then '.join(f'`{t}`' for t in victim.defences)}; attacks take gradients by "
            f"{victim.defence_gradient} (BPDA identity: the backward pass of a non-differentiable step is the "
            "identity; EOT: averaged over random draws).")
