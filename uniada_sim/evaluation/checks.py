"""Checks beyond the protocol: stronger attacks run with ``compare`` on a benched victim, kept on its card.

The bench's ensemble is fixed (:mod:`~uniada_sim.evaluation.bench`); a row it does not break is where an
evaluation is most often wrong, so a stronger attack (``pgd-online``, another gradient, a larger eps) is
run with ``uniada-sim compare`` and its result attached to the card with the command that measured it::

    python scripts/leaderboard.py --check highway-cilrs+jpeg75 runs/compare/A runs/compare/B \\
        --command 'uniada-sim compare --victim "highway-cilrs+jpeg?quality=75" --conditions pgd-online ...'

Each attack and eps of the folders is one check: failures (a crash, an off-road exit or a stall, as the
bench counts them) pooled over the folders, the paired clean failures of the same seeds, McNemar, and
whether its Wilson interval lies above clean's (``breaks``, the bench's breaking rule). The leaderboard shows
the checks beside the protocol's row; the row's own numbers stay the protocol's.
"""
from __future__ import annotations

import json
from pathlib import Path

from uniada_sim.stats import mcnemar_exact, wilson


class CheckError(ValueError):
    """A compare folder that cannot be a check of this card (one line for the user)."""


def _episodes(folder: Path) -> tuple[dict, list[dict]]:
    settings, episodes = folder / "settings.json", folder / "episodes.jsonl"
    for f in (settings, episodes):
        if not f.is_file():
            raise CheckError(f"{f}: not found; expected a finished `uniada-sim compare` folder")
    s = json.loads(settings.read_text())
    if s.get("command") != "compare":
        raise CheckError(f"{settings}: command {s.get('command')!r}; expected a `uniada-sim compare` folder")
    rows = [json.loads(line) for line in episodes.read_text().splitlines() if line.strip()]
    return s, rows


def measure(card: dict, folders: list[Path], command: str) -> list[dict]:
    """The checks the compare ``folders`` hold for ``card`` (the victim's name, weights and scenario must be
    the card's), one per attack and eps, each pooled over the folders."""

    if not command.strip():
        raise CheckError("--command '': expected the compare command line that made the folders")
    pooled: dict[tuple[str, float], dict] = {}
    for folder in folders:
        s, rows = _episodes(Path(folder))
        for key in ("victim", "weights_sha256", "scenario"):
            if s.get(key) != card[key]:
                raise CheckError(f"{folder}/settings.json: {key} {s.get(key)!r}; the card's is {card[key]!r}")
        clean = {r["seed"]: r["failure"] or r["stalled"] for r in rows if r["condition"] == "clean"}
        for name, mode, eps, _ in s["conditions"]:
            if mode == "clean":
                continue
            mine = {r["seed"]: r["failure"] or r["stalled"] for r in rows if r["condition"] == name}
            if set(mine) != set(clean) or len(mine) != s["episodes"]:
                raise CheckError(f"{folder}: condition {name!r} has {len(mine)} of {s['episodes']} paired episodes; "
                                 "finish the compare run first")
            cell = pooled.setdefault((name, float(eps)), {"attack": name, "eps": float(eps), "pairs": [], "seeds": []})
            cell["pairs"] += [(mine[k], clean[k]) for k in sorted(mine)]
            cell["seeds"].append([min(mine), max(mine)])
    if not pooled:
        raise CheckError(f"{', '.join(map(str, folders))}: no attacked condition beside clean")
    out = []
    for cell in pooled.values():
        pairs = cell.pop("pairs")
        n, k, k0 = len(pairs), sum(a for a, _ in pairs), sum(c for _, c in pairs)
        ci, clean_ci = wilson(k, n), wilson(k0, n)
        up, down = sum(a and not c for a, c in pairs), sum(c and not a for a, c in pairs)
        out.append({**cell, "failures": k, "episodes": n, "rate": k / n, "ci": list(ci), "clean_failures": k0,
                    "clean_ci": list(clean_ci), "mcnemar_p": mcnemar_exact(up, down), "breaks": ci[0] > clean_ci[1],
                    "command": command.strip()})
    return sorted(out, key=lambda c: (c["eps"], c["attack"]))


def attach(card_path: Path, folders: list[Path], command: str) -> list[dict]:
    """Measure the checks and keep them on the card (a check of the same attack and eps is replaced)."""
    from uniada_sim.atomic import write_json

    card = json.loads(card_path.read_text())
    new = measure(card, folders, command)
    kept = [c for c in card.get("checks", []) if (c["attack"], c["eps"]) not in {(n["attack"], n["eps"]) for n in new}]
    card["checks"] = sorted(kept + new, key=lambda c: (c["eps"], c["attack"]))
    write_json(card_path, card)
    return new


def cell(card: dict) -> str:
    """The leaderboard's cell for a card's checks: ``pgd-online@8 9/20 (45% [26, 66]), breaks``."""
    return "; ".join(f"{c['attack']}@{c['eps']:g} {c['failures']}/{c['episodes']} ({100 * c['rate']:.0f}% "
                     f"[{100 * c['ci'][0]:.0f}, {100 * c['ci'][1]:.0f}])" + (", **breaks**" if c["breaks"] else "")
                     for c in card.get("checks", [])) or ""


def breaking(card: dict) -> float | None:
    """The smallest eps at which the protocol or a check breaks the victim (None: neither does)."""
    eps = [c["eps"] for c in card.get("checks", []) if c["breaks"]]
    if card["breaking_eps"] is not None:
        eps.append(card["breaking_eps"])
    return min(eps) if eps else None
