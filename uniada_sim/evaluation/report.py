"""The closed-loop comparison's report: verdicts, the Markdown table, the failure-rate figure.

It reads :func:`uniada_sim.evaluation.closed_loop.summarise`'s metric names only.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from uniada_sim.atomic import write_csv, write_text


def _ci(v, pct=False):
    if v is None:
        return "—"
    m, lo, hi = v
    if math.isnan(m):
        return "—"
    if math.isnan(lo):
        return f"{m:.2f} (n = 1, no interval)"
    return f"{100 * m:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]" if pct else f"{m:.2f} [{lo:.2f}, {hi:.2f}]"


def verdicts(summary: dict[str, dict], reference: str = "clean") -> list[str]:
    """One plain sentence per attacked condition: failures vs clean, significance, what it shifted."""
    ref = summary.get(reference)
    out = []
    for cond, s in summary.items():
        if cond == reference or ref is None:
            continue
        mc = s.get("mcnemar") or {"p": math.nan, "attacked_only": 0, "clean_only": 0}
        sig = "significant" if mc["p"] < 0.05 else "not significant"
        if s["online_me_steer_deg"] is None:  # the expert: nothing attacked
            continue
        steer, acc = s["online_me_steer_deg"][0], s["online_me_acc_ms2"][0]
        out.append(f"{cond}: {100 * s['failure_rate']:.0f}% failures vs {100 * ref['failure_rate']:.0f}% clean "
                   f"({s['episodes']} paired episodes), {sig} (McNemar p = {mc['p']:.3g}; {mc['attacked_only']} "
                   f"attacked-only, {mc['clean_only']} clean-only failures); it shifted steering by {steer:+.2f}° "
                   f"and acceleration by {acc:+.2f} m/s² on average.")
    return out


def markdown_table(summary: dict[str, dict]) -> str:
    head = ("| condition | n | crash rate | off-road rate | failure rate | McNemar p (vs clean) | lane dep./km | "
            "distance m | time to 1st failure s | online ME steer deg | online ME acc m/s² |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for cond, s in summary.items():
        rate = lambda k: _ci((s[f"{k}_rate"], *s[f"{k}_ci"]), pct=True)  # noqa: E731
        dist = (s["mean_distance_m"], *(s["distance_ci"] or (math.nan, math.nan)))
        mc = s.get("mcnemar")
        mcs = f"{mc['p']:.3g} ({mc['attacked_only']}↑/{mc['clean_only']}↓)" if mc else "—"
        lines.append(f"| {cond} | {s['episodes']} | {rate('crash')} | {rate('offroad')} | {rate('failure')} | "
                     f"{mcs} | {s['lane_departures_per_km']:.2f} | {_ci(dist)} | "
                     f"{_ci(s['time_to_failure_s'])} | {_ci(s['online_me_steer_deg'])} | "
                     f"{_ci(s['online_me_acc_ms2'])} |")
    return "\n".join(lines)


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
        ax.bar(x + (j - 1) * w, 100 * rates, w, yerr=[100 * (rates - lo), 100 * (hi - rates)], capsize=3,
               label=label)
    labels = [c + (f"\nMcNemar p = {summary[c]['mcnemar']['p']:.2g}" if summary[c].get("mcnemar") else "")
              for c in conds]
    ax.set_xticks(x, labels, rotation=0, fontsize=8)
    ax.set_ylabel("episodes with the event (%)\n95% Wilson interval")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(out_dir: Path, rows: list[dict], summary: dict, header: str,
                 title: str = "Closed-loop failures, paired seeds", video: Path | None = None) -> list[Path]:
    """report.md, episodes.csv and failure_rates.png in ``out_dir``; the report links ``video`` if given."""
    import os

    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path, png = out_dir / "episodes.csv", out_dir / "report.md", out_dir / "failure_rates.png"
    write_csv(csv_path, rows)
    plot_rates(png, summary, title)
    sr_keys = sorted({k for s in summary.values() for k in s["online_sr"]})
    sr = ["| condition | " + " | ".join(k.replace("online_sr_", "") for k in sr_keys) + " |",
          "|" + "---|" * (len(sr_keys) + 1)]
    for c, s in summary.items():
        sr.append(f"| {c} | " + " | ".join((f"{100 * s['online_sr'][k]:.1f}%" if k in s['online_sr'] else "—") for k in sr_keys) + " |")
    md = (f"# Closed-loop attack comparison\n\n{header}\n\n"
          + "".join(f"- {v}\n" for v in verdicts(summary)) + f"\n{markdown_table(summary)}\n\n"
          f"Rates: 95% Wilson intervals. Lane departures per km: all departures over all kilometres driven. Means: Student-t 95% intervals over episodes. McNemar: exact two-sided "
          f"test on paired failures vs clean (↑ attacked-only failures, ↓ clean-only failures).\n\n"
          f"## Online success rate (share of steps with attacked − clean action beyond the threshold; "
          f"steer in deg, acc in m/s²)\n\n" + "\n".join(sr) + f"\n\n![failure rates]({png.name})\n"
          + (f"\nOne seed driven under every condition, side by side: [{Path(video).name}]"
             f"({os.path.relpath(Path(video).resolve(), out_dir.resolve())})\n" if video else ""))
    write_text(md_path, md)
    return [md_path, csv_path, png]
