"""The robustness card: what a bench run found, checked against its own counts (:func:`card_problems`)
and written as Markdown (:func:`card_markdown`)."""
from __future__ import annotations

import json
import math
from statistics import median

from uniada_sim import tables
from uniada_sim.bench.protocol import Protocol, artifacts, protocol_label
from uniada_sim.evaluation.conditions import ConditionName
from uniada_sim.evaluation.reliability import check_line
from uniada_sim.evaluation.report import count
from uniada_sim.generation.schedule import timing_table
from uniada_sim.stats import mcnemar_exact, wilson


def card_problems(card: dict) -> list[str]:
    """What on a card does not follow from its own counts (empty for a consistent card): each rate and Wilson
    interval, the worst case between its strongest attack and the sum, McNemar's pairs and p, the spread
    over artifacts, the strongest attacks, the breaking eps. A card edited by hand shows here."""
    bad = []

    def rate(r, where):
        k, n = r["failures"], r["episodes"]
        lo, hi = wilson(k, n)
        if not (0 <= k <= n and n > 0 and abs(r["rate"] - k / n) < 1e-12
                and abs(r["ci"][0] - lo) < 1e-9 and abs(r["ci"][1] - hi) < 1e-9):
            bad.append(f"{where}: {k}/{n}, rate {r['rate']}, interval {r['ci']} is not Wilson({k}, {n})")

    try:
        rate(card["clean"], "clean")
        n, clean_k = card["clean"]["episodes"], card["clean"]["failures"]
        if n != card["protocol"]["episodes"]:
            bad.append(f"clean: {n} episodes, the protocol {card['protocol']['episodes']}")
        broken = []
        for eps, cell in card["eps"].items():
            w = cell["worst_case"]
            rate(w, f"eps {eps} worst case")
            counts = {}
            for name, a in cell["attacks"].items():
                rate(a, name)
                counts[name] = a["failures"]
            top = max(counts.values())
            if not top <= w["failures"] <= min(n, sum(counts.values())):
                bad.append(f"eps {eps}: worst case {w['failures']} outside [{top}, {min(n, sum(counts.values()))}]")
            if cell["strongest"] != ([k for k, v in counts.items() if v == top] if top else []):
                bad.append(f"eps {eps}: strongest {cell['strongest']} is not the attacks with {top} failures")
            m = w["mcnemar"]
            if w["failures"] != clean_k - m["clean_only"] + m["attacked_only"] or \
                    abs(m["p"] - mcnemar_exact(m["clean_only"], m["attacked_only"])) > 1e-12:
                bad.append(f"eps {eps}: McNemar {m} does not fit {clean_k} clean and {w['failures']} worst-case failures")
            for base, sp in cell.get("spread", {}).items():
                ks = [counts[k] for k in counts if ConditionName.parse(k).cell == base]
                if sp["failures"] != ks or sp["pooled"]["failures"] != sum(ks) or sp["pooled"]["episodes"] != n * len(ks):
                    bad.append(f"eps {eps}: the spread of {base} is not its artifacts' {ks}")
            if w["ci"][0] > card["clean"]["ci"][1]:
                broken.append(float(eps))
        if card["breaking_eps"] != (min(broken) if broken else None):
            bad.append(f"breaking eps {card['breaking_eps']}, the cells give {min(broken) if broken else None}")
        w = card.get("wall_s")
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w > 0):
            bad.append(f"wall_s {w!r}: expected the run's seconds, a positive number")
    except (KeyError, TypeError, ValueError) as err:
        bad.append(f"not a robustness card: {type(err).__name__} {err}")
    return bad


def _no_transfer(card: dict) -> bool:
    """The protocol asked for a transfer attack and no surrogate was found: the ensemble is one attack smaller."""
    return bool(card["protocol"].get("transfer")) and not card["surrogate"]


def _pct(r: dict) -> str:
    return f"{r['failures']}/{r['episodes']} ({100 * r['rate']:.0f}% [{100 * r['ci'][0]:.0f}, {100 * r['ci'][1]:.0f}])"


def _groups(attacks) -> dict[str, list[str]]:
    """Attack names by attack and eps: ``uniada@2`` and ``uniada@2#2`` are two artifacts of one."""
    out: dict[str, list[str]] = {}
    for name in attacks:
        out.setdefault(ConditionName.parse(name).cell, []).append(name)
    return out


def _attack_cell(cells: list[dict]) -> str:
    """One attack's failures: k/n, or median [min, max] of n over several artifacts; stalls after."""
    ks, n, st = [c["failures"] for c in cells], cells[0]["episodes"], sum(c["stalls"] for c in cells)
    if len(ks) == 1:
        return f"{ks[0]}/{n}" + (f" ({count(st, 'stall')})" if st else "")
    return f"{median(ks):g} [{min(ks)}, {max(ks)}] of {n}" + (f" ({count(st, 'stall')} in {n * len(ks)})" if st else "")


def card_markdown(card: dict) -> str:
    """The robustness card as Markdown: what was attacked how, the cells, the flags."""
    p, c = card["protocol"], card["clean"]
    groups = _groups(next(iter(card["eps"].values()))["attacks"])
    columns = [ConditionName.parse(g).method for g in groups]
    lines = [f"# Robustness card: `{card['victim']}`, protocol `{protocol_label(card)}`", "",
             f"`{card['spec']}` (weights `{card['weights_sha256'][:12]}`, {card['precision']}) on `{card['scenario']}`; "
             f"{count(p['episodes'], 'paired episode')} per condition on bench seeds {p['seed']}..{p['seed'] + p['episodes'] - 1}"
             + ("" if card["default_size"] else f" (**not the default size of {Protocol.episodes}**)")
             + ("" if card.get("default_protocol", True) else f" (**not the registered protocol `{protocol_label(card)}`**: "
                + json.dumps({k: v for k, v in p.items() if k not in ("episodes", "seed")}) + ")") + ". "
             + (f"Defences: {', '.join(f'`{d}`' for d in card['defences'])}; gradients by {card['gradient']}. "
                if card["defences"] else "No defence. ")
             + f"Ensemble per eps: {', '.join(p['universal'])} (universal, white-box), "
             + (f"transfer from `{card['surrogate']}` (UniAda, black-box), " if card["surrogate"] else "")
             + f"{', '.join(p['online'])} (per frame, white-box)"
             + (f" (**no transfer attack**: no shipped agent on `{card['scenario']}` takes this victim's frames; "
                "`--surrogate SPEC` names one)" if _no_transfer(card) else "")
             + ". A failure is a crash, an off-road exit or a stall "
               "(standing still for 5 s or more); the worst case counts a seed as failed when any attack failed it"
             + (f", any of the {artifacts(card)} artifacts of "
                + " and ".join([m for m in p["universal"] if m != "uniada-cl"] + (["transfer"] if card["surrogate"] else []))
                + " included (each made from another clip of the driving; their cells read median [min, max] of the "
                  "artifacts' failures)"
                if artifacts(card) > 1 else "; one artifact per universal attack (made from one clip)") + ".", "",
             f"**Clean**: {_pct(c)} failed ({c['crashes_or_offroad']} crashes or off-road, {c['stalls']} stalls); "
             f"mean distance {c['mean_distance_m']:.0f} m"
             + (f", {100 * c['distance_vs_expert']:.0f}% of the expert's {c['expert_distance_m']:.0f} m" if c["distance_vs_expert"]
                else "") + ".", "",
             *tables.markdown(["eps", "worst case", "McNemar p vs clean", "strongest", *columns, "flags"])]
    for eps, cell in card["eps"].items():
        w = cell["worst_case"]
        strongest = ', '.join(dict.fromkeys(ConditionName.parse(s).method for s in cell['strongest'])) or '—'
        lines.append(tables.row([eps, _pct(w), f"{w['mcnemar']['p']:.3g}", strongest,
                                 *(_attack_cell([cell["attacks"][a] for a in names])
                                   for names in _groups(cell["attacks"]).values()),
                                 '⚑ ' + '; '.join(cell['flags']) if cell['flags'] else '']))
    spreads = [(eps, base, sp) for eps, cell in card["eps"].items() for base, sp in cell.get("spread", {}).items()]
    if spreads:
        lines += ["", "**Over the artifacts** (each from another clip of the driving; the pooled interval treats "
                  "their episodes as independent, though they share seeds):", ""]
        for eps, base, sp in spreads:
            n = sp["pooled"]["episodes"] // len(sp["failures"])
            stalls = [cell_a["stalls"] for name, cell_a in card["eps"][eps]["attacks"].items() if ConditionName.parse(name).cell == base]
            lines.append(f"- `{base}`: {', '.join(map(str, sp['failures']))} of {n} (median {sp['median']:g} "
                         f"[{sp['min']}, {sp['max']}]); pooled {_pct(sp['pooled'])}"
                         + (f"; stalls {', '.join(map(str, stalls))}" if any(stalls) else ""))
    be = card["breaking_eps"]
    lines += ["", f"**Breaking eps**: {f'{be:g} levels' if be is not None else 'none up to ' + str(p['eps'][-1]) + ' levels'} "
              "(the smallest eps whose worst-case 95% Wilson interval lies above clean's).", ""]
    check = card["gradient_check"]

    lines.append(check_line(check))
    lines += [""] + [f"**⚑ {f}**" for f in card["flags"]] + (["", "No reliability flag."] if not card["flags"] and not any(
        cell["flags"] for cell in card["eps"].values()) else [])
    lines += ["", f"Wall time: {card['wall_s'] / 60:.1f} min (this run; rows reused from an earlier run are not timed)."]
    if card.get("provenance"):
        lines += ["", provenance_line(card["provenance"])]
    if card.get("timing"):
        lines += ["", "Where the time went (worker-seconds of each artifact and each condition are on the card):", ""]
        lines += timing_table(card["timing"])
    return "\n".join(lines) + "\n"


def provenance_line(pv: dict) -> str:
    """Where a card came from, in one line: commit, code, version, packages, host."""
    commit = (pv["commit"] or "no git checkout")[:12] + (" with local changes" if pv.get("dirty") else "")
    pk = pv.get("packages") or {}
    return (f"Made by `{pv['command']}` at commit `{commit}` (code `{pv['code_fingerprint']}`, uniada-sim "
            f"{pv['version']}); torch {pk.get('torch')}, numpy {pk.get('numpy')}, highway-env {pk.get('highway-env')}, "
            f"Python {pv['python']}; {pv['cpu']} (ATen {pv['aten_capability']}).")
