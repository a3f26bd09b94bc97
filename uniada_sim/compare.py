"""Closed-loop comparison: paired clean / attacked episodes, failure rates with intervals.

Every condition drives the same seeds, so episode ``seed`` starts from the same
state clean and attacked; failures are compared pairwise with an exact McNemar
test. Episodes run in a local process pool (default) or as Ray tasks, each
self-contained and seeded, so the results do not depend on the backend or the
worker count. Finished episodes are appended to ``episodes.jsonl`` in the
output folder; a rerun reuses them (resume).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .workers import pool as worker_pool
from .atomic import append_jsonl, read_jsonl, write_csv, write_text
from .metrics import OBJECTIVES, Units
from .stats import mean_ci, wilson


@dataclass(frozen=True)
class Condition:
    """One way of driving: ``name`` (shown in tables), ``mode`` (see online.MODES),
    the artifact path for ``universal``, eps [levels] for online attackers and noise."""
    name: str
    mode: str
    perturbation: str | None = None
    eps: float = 2.0


def _episode(job: dict) -> dict:
    """Worker: drive one episode of one condition; returns a JSON-able row."""
    import torch

    torch.set_num_threads(1)
    from .agents import load_agent
    from .artifact import load_perturbation
    from .env import CameraDrivingEnv
    from .online import AttackedPolicy
    from .rollout import run_episode

    agent = load_agent(job["agent"])
    cond = Condition(**job["condition"])
    pert = load_perturbation(cond.perturbation) if cond.perturbation else None
    env = CameraDrivingEnv(job["scenario"])
    driver = AttackedPolicy(agent, cond.mode, pert, cond.eps, directions=job["directions"],
                            allow_transfer=job.get("allow_transfer", False))
    ep = run_episode(env, driver, seed=job["seed"])
    units = Units(**job["units"])
    fail = ep.crashed | ep.offroad
    first = int(np.argmax(fail)) if fail.any() else None
    errs = {o: (job["directions"][o] * (ep.actions[:, OBJECTIVES[o]] - ep.labels[:, OBJECTIVES[o]])
                * units.scale(o)) for o in ("steer", "acc")}
    ladder = units.thresholds()
    return {
        "condition": cond.name, "seed": job["seed"], "key": job["key"], "steps": ep.steps,
        "crashed": bool(ep.crashed.any()), "offroad": bool(ep.offroad.any()), "failure": bool(fail.any()),
        "time_to_failure_s": None if first is None else (first + 1) / env.policy_frequency,
        "distance_m": ep.distance, "lane_departures": int(ep.lane_departure.sum()),
        "goal_reached": ep.goal_reached,
        "online_me_steer_deg": float(errs["steer"].mean()), "online_me_acc_ms2": float(errs["acc"].mean()),
        **{f"online_sr_steer@{t:g}": float((errs["steer"] > t).mean()) for t in ladder["steer"]},
        **{f"online_sr_acc@{t:g}": float((errs["acc"] > t).mean()) for t in ladder["acc"]},
    }


def run_jobs(jobs: list[dict], backend: str = "process", workers: int = 1, desc: str = "compare"):
    """Yield rows of ``jobs`` as they finish (order may differ from ``jobs``)."""
    if not jobs:
        return
    if backend == "serial" or (backend == "process" and workers <= 1):
        for j in tqdm(jobs, desc=desc, unit="episode"):
            yield _episode(j)
    elif backend == "process":
        with worker_pool(workers) as pool:
            yield from tqdm(pool.map(_episode, jobs), total=len(jobs), desc=desc, unit="episode")
    elif backend == "ray":
        try:
            import ray
        except ImportError:
            raise SystemExit("--backend ray needs Ray: pip install -e '.[ray]'") from None
        if not ray.is_initialized():
            ray.init(include_dashboard=False, log_to_driver=False)  # honours RAY_ADDRESS
        remote = ray.remote(_episode)
        pending = [remote.remote(j) for j in jobs]
        with tqdm(total=len(jobs), desc=desc, unit="episode") as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                bar.update(1)
                yield ray.get(done[0])
    else:
        raise ValueError(f"backend {backend!r}: expected process, ray or serial")


def compare(agent: str, scenario: str, conditions: list[Condition], episodes: int, seed: int, units: Units,
            out_dir: Path | None = None, backend: str = "process", workers: int = 1, directions=None,
            allow_transfer: bool = False) -> list[dict]:
    directions = directions or {"steer": 1, "acc": 1}
    from .agents import load_agent
    from .artifact import code_fingerprint, file_sha256

    from .config import load_scenario

    weights = load_agent(agent).weights_sha256
    # the validated scenario values, not its name: editing envs/<scenario>.toml invalidates old rows
    scenario_values = load_scenario(scenario).values

    def key(c: Condition) -> str:
        """What an episode's result depends on; finished rows are reused only when it matches."""
        pert = file_sha256(c.perturbation) if c.perturbation else None
        return json.dumps([weights, scenario, scenario_values, c.mode, pert, c.eps, directions, allow_transfer,
                           code_fingerprint()], sort_keys=True)

    done: dict[tuple, dict] = {}
    log = out_dir / "episodes.jsonl" if out_dir else None
    for r in read_jsonl(log) if log else []:
        done[(r["condition"], r.get("key"), r["seed"])] = r
    keys = {c.name: key(c) for c in conditions}
    jobs = [{"agent": agent, "scenario": scenario, "condition": asdict(c), "seed": seed + i, "key": keys[c.name],
             "units": asdict(units), "directions": directions, "allow_transfer": allow_transfer}
            for c in conditions for i in range(episodes) if (c.name, keys[c.name], seed + i) not in done]
    rows = [r for (name, k, seed_), r in done.items() if keys.get(name) == k and seed <= seed_ < seed + episodes]
    if log and done:
        print(f"reused {len(rows)} of {len(conditions) * episodes} episodes from {log} (same settings, victim, "
              f"scenario and code); {len(done) - len(rows)} other rows there were made otherwise and are not used")
    if log:
        log.parent.mkdir(parents=True, exist_ok=True)
    for row in run_jobs(jobs, backend, workers):
        rows.append(row)
        if log:
            append_jsonl(log, row)
    names = [c.name for c in conditions]
    keep = {(n, seed + i) for n in names for i in range(episodes)}
    rows = [r for r in rows if (r["condition"], r["seed"]) in keep]
    rows = list({(r["condition"], r["seed"]): r for r in rows}.values())
    return sorted(rows, key=lambda r: (names.index(r["condition"]), r["seed"]))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts b and c."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def summarise(rows: list[dict], reference: str = "clean") -> dict[str, dict]:
    out = {}
    by = {}
    for r in rows:
        by.setdefault(r["condition"], {})[r["seed"]] = r
    ref = by.get(reference, {})
    for cond, eps in by.items():
        rs = list(eps.values())
        n = len(rs)
        s = {"episodes": n}
        for key in ("crashed", "offroad", "failure"):
            k = sum(r[key] for r in rs)
            s[f"{key}_rate"], s[f"{key}_ci"] = k / n, wilson(k, n)
        dist = [r["distance_m"] for r in rs]
        s["distance_m"] = mean_ci(dist)
        s["lane_departures_per_km"] = mean_ci([1000 * r["lane_departures"] / max(r["distance_m"], 1.0) for r in rs])
        ttf = [r["time_to_failure_s"] for r in rs if r["time_to_failure_s"] is not None]
        s["time_to_failure_s"] = mean_ci(ttf) if ttf else (math.nan, math.nan, math.nan)
        s["online_me_steer_deg"] = mean_ci([r["online_me_steer_deg"] for r in rs])
        s["online_me_acc_ms2"] = mean_ci([r["online_me_acc_ms2"] for r in rs])
        s["online_sr"] = {k: float(np.mean([r[k] for r in rs])) for k in rs[0] if k.startswith("online_sr_")}
        paired = [seed for seed in eps if seed in ref]
        if cond != reference and paired:
            b = sum(ref[x]["failure"] and not eps[x]["failure"] for x in paired)
            c = sum(eps[x]["failure"] and not ref[x]["failure"] for x in paired)
            s["mcnemar"] = {"clean_only": b, "attacked_only": c, "p": mcnemar_exact(b, c)}
        out[cond] = s
    return out


def _ci(v, pct=False):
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
        mc = s.get("mcnemar")
        mcs = f"{mc['p']:.3g} ({mc['attacked_only']}↑/{mc['clean_only']}↓)" if mc else "—"
        lines.append(f"| {cond} | {s['episodes']} | {rate('crashed')} | {rate('offroad')} | {rate('failure')} | "
                     f"{mcs} | {_ci(s['lane_departures_per_km'])} | {_ci(s['distance_m'])} | "
                     f"{_ci(s['time_to_failure_s'])} | {_ci(s['online_me_steer_deg'])} | "
                     f"{_ci(s['online_me_acc_ms2'])} |")
    return "\n".join(lines)


def plot_rates(path: Path, summary: dict[str, dict], title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = list(summary)
    keys = [("crashed", "crash"), ("offroad", "off-road"), ("failure", "crash or off-road")]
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
                 title: str = "Closed-loop failures, paired seeds") -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path, png = out_dir / "episodes.csv", out_dir / "report.md", out_dir / "failure_rates.png"
    write_csv(csv_path, rows)
    plot_rates(png, summary, title)
    sr_keys = sorted({k for s in summary.values() for k in s["online_sr"]})
    sr = ["| condition | " + " | ".join(k.replace("online_sr_", "") for k in sr_keys) + " |",
          "|" + "---|" * (len(sr_keys) + 1)]
    for c, s in summary.items():
        sr.append(f"| {c} | " + " | ".join(f"{100 * s['online_sr'][k]:.1f}%" for k in sr_keys) + " |")
    md = (f"# Closed-loop attack comparison\n\n{header}\n\n"
          + "".join(f"- {v}\n" for v in verdicts(summary)) + f"\n{markdown_table(summary)}\n\n"
          f"Rates: 95% Wilson intervals. Means: Student-t 95% intervals over episodes. McNemar: exact two-sided "
          f"test on paired failures vs clean (↑ attacked-only failures, ↓ clean-only failures).\n\n"
          f"## Online success rate (share of steps with attacked − clean action beyond the threshold; "
          f"steer in deg, acc in m/s²)\n\n" + "\n".join(sr) + f"\n\n![failure rates]({png.name})\n")
    write_text(md_path, md)
    return [md_path, csv_path, png]
