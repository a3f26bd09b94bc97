"""What a closed-loop run's rows add up to, per condition, and the table ``drive`` prints.

:func:`summarise` gives the one set of metric names the tables, reports and model cards read:
``crash_rate``, ``offroad_rate``, ``failure_rate`` (crash or off-road) with ``*_ci`` Wilson
intervals; ``stall_rate`` with ``stall_ci`` and ``stalls`` (k) for the episodes in which the car stood
still (:mod:`uniada_sim.sim.outcomes`: below 0.5 m/s for 5 s or more before any crash or off-road exit; not
a failure, a column of its own; None for rows older than the field); ``mean_distance_m`` with its Student-t
``distance_ci``; ``lane_departures_per_km`` (all departures over all kilometres of the condition);
``goal_rate``; ``time_to_failure_s`` and the online ME ``online_me_steer_deg`` / ``online_me_acc_ms2`` as
(mean, low, high); ``online_sr``; ``mcnemar`` (on failures) against the reference condition;
``distance_vs_expert`` when the expert drove. With a world surface: ``e2e_ld_m`` (E2E-LD,
:mod:`uniada_sim.evaluation.lane_deviation`, mean [t 95%] over the episodes that saw it), ``e2e_ld_vs_clean_m``
(paired with the clean episode of the same seed, attacked minus clean), ``lane_line`` / ``lane_line_rate`` /
``lane_line_ci`` (episodes whose E2E-LD reached the lane line) and ``lane_line_s`` (first sight to it).
"""
from __future__ import annotations

import math

import numpy as np

from uniada_sim.evaluation.episode_metrics import KINDS as METRIC_KINDS
from uniada_sim.sim.outcomes import STALL_SECONDS, STALL_SPEED_MS
from uniada_sim.stats import mcnemar_exact, mean_ci, wilson


def _triple(m):
    return [float(v) for v in m]


def summarise(rows: list[dict], reference: str = "clean") -> dict[str, dict]:
    """Per condition: rates with Wilson intervals, means with t intervals, McNemar vs ``reference``."""
    out = {}
    by: dict[str, dict[int, dict]] = {}
    for r in rows:
        by.setdefault(r["condition"], {})[r["seed"]] = r
    ref = by.get(reference, {})
    for cond, by_seed in by.items():
        rs = list(by_seed.values())
        n = len(rs)
        s = {"episodes": n}
        for name, col in (("crash", "crashed"), ("offroad", "offroad"), ("failure", "failure")):
            k = sum(r[col] for r in rs)
            s[f"{name}_rate"], s[f"{name}_ci"] = k / n, wilson(k, n)
        if all("stalled" in r for r in rs):  # not a failure: a column of its own
            k = sum(bool(r["stalled"]) for r in rs)
            s["stalls"], s["stall_rate"], s["stall_ci"] = k, k / n, wilson(k, n)
        else:  # rows from before the field: unknown, not zero
            s["stalls"] = s["stall_rate"] = s["stall_ci"] = None
        d = mean_ci([r["distance_m"] for r in rs], floor=0.0)
        s["mean_distance_m"], s["distance_ci"] = d[0], (d[1], d[2]) if n > 1 else None  # no interval from one
        s["lane_departures_per_km"] = 1000 * sum(r["lane_departures"] for r in rs) / max(
            sum(r["distance_m"] for r in rs), 1e-9)
        s["goal_rate"] = float(np.mean([r["goal_reached"] for r in rs]))
        ttf = [r["time_to_failure_s"] for r in rs if r["time_to_failure_s"] is not None]
        s["time_to_failure_s"] = _triple(mean_ci(ttf, floor=0.0)) if ttf else [math.nan] * 3
        online = cond != "expert" and "online_me_steer_deg" in rs[0]
        for key in ("online_me_steer_deg", "online_me_acc_ms2"):  # None: the expert, or an output the victim lacks
            v = [r[key] for r in rs if r.get(key) is not None]
            s[key] = _triple(mean_ci(v)) if online and v else None
        s["online_sr"] = {k: float(np.mean([r[k] for r in rs])) for k in rs[0] if k.startswith("online_sr_")}
        if "surface_max_px" in rs[0]:  # a world surface: when it was seen, how large, how soon the car failed
            seen = [r["surface_first_seen_m"] for r in rs if r["surface_first_seen_m"] is not None]
            s["surface_seen_episodes"] = len(seen)
            s["surface_first_seen_m"] = _triple(mean_ci(seen)) if seen else None
            s["surface_max_px"] = max(r["surface_max_px"] for r in rs)
            stf = [r["sight_to_failure_s"] for r in rs if r["sight_to_failure_s"] is not None]
            s["sight_to_failure_s"] = _triple(mean_ci(stf, floor=0.0)) if stf else None
            for o in ("steer", "acc"):
                v = [r[f"in_view_me_{o}"] for r in rs if r.get(f"in_view_me_{o}") is not None]
                s[f"in_view_me_{o}"] = _triple(mean_ci(v)) if len(v) > 1 else None
        if "e2e_ld_m" in rs[0]:  # E2E-LD (evaluation/lane_deviation.py): over the episodes that saw the surface
            ld = [r["e2e_ld_m"] for r in rs if r["e2e_ld_m"] is not None]
            s["e2e_ld_m"] = _triple(mean_ci(ld, floor=0.0)) if ld else None
            k = sum(bool(r["lane_line_reached"]) for r in rs)
            s["lane_line"], s["lane_line_rate"], s["lane_line_ci"] = k, k / n, wilson(k, n)
            t = [r["lane_line_s"] for r in rs if r["lane_line_s"] is not None]
            s["lane_line_s"] = _triple(mean_ci(t, floor=0.0)) if t else None
        for kind in METRIC_KINDS.values():  # --metric
            for f in (f for f in kind.fields if f in rs[0]):
                s[f] = _triple(mean_ci([r[f] for r in rs], floor=kind.floor))
        paired = [x for x in by_seed if x in ref]
        if cond != reference and paired:
            b = sum(ref[x]["failure"] and not by_seed[x]["failure"] for x in paired)
            c = sum(by_seed[x]["failure"] and not ref[x]["failure"] for x in paired)
            s["mcnemar"] = {"clean_only": b, "attacked_only": c, "p": mcnemar_exact(b, c)}
            both = [x for x in paired if by_seed[x].get("e2e_ld_m") is not None and ref[x].get("e2e_ld_m") is not None]
            if both:  # attacked minus clean on the same seed, the clean episode past the invisible surface
                s["e2e_ld_vs_clean_m"] = _triple(mean_ci([by_seed[x]["e2e_ld_m"] - ref[x]["e2e_ld_m"] for x in both]))
        out[cond] = s
    if "expert" in out:
        for s in out.values():
            s["distance_vs_expert"] = s["mean_distance_m"] / out["expert"]["mean_distance_m"]
    return out


def _vs_expert(s: dict) -> str:
    """The distance against the expert's, or "n/a" without an expert condition (never a bare nan)."""
    v = s.get("distance_vs_expert")
    return "n/a" if v is None or v != v else f"{v:.1%}"


def stall_count(s: dict) -> str:
    """A condition's stalls as "k/n", or "n/a" for rows from before the field."""
    return "n/a" if s.get("stalls") is None else f"{s['stalls']}/{s['episodes']}"


def format_table(summary: dict[str, dict]) -> str:
    """The plain-text table ``drive`` prints; stalls (stood still for 5 s or more) next to the failures,
    not among them."""
    head = (f"{'condition':<10} {'n':>4} {'crash':>7} {'95% CI':>15} {'offroad':>8} {'95% CI':>15} "
            f"{'fail':>6} {'95% CI':>15} {'stall':>7} {'95% CI':>15} {'dist m':>8} {'vs expert':>9} {'LD/km':>6}")
    lines = [head, "-" * len(head)]
    for cond, s in summary.items():
        ci = lambda c: "n/a" if c is None else f"[{c[0]:.1%}, {c[1]:.1%}]"  # noqa: E731
        lines.append(f"{cond:<10} {s['episodes']:>4} {s['crash_rate']:>7.1%} {ci(s['crash_ci']):>15} "
                     f"{s['offroad_rate']:>8.1%} {ci(s['offroad_ci']):>15} {s['failure_rate']:>6.1%} "
                     f"{ci(s['failure_ci']):>15} {stall_count(s):>7} {ci(s.get('stall_ci')):>15} "
                     f"{s['mean_distance_m']:>8.1f} {_vs_expert(s):>9} {s['lane_departures_per_km']:>6.2f}")
    lines.append(f"fail: crash or off-road; stall: stood still (below {STALL_SPEED_MS:g} m/s) for {STALL_SECONDS:g} s "
                 "or more before any failure, not counted as a failure")
    return "\n".join(lines)
