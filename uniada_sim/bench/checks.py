"""Checks beyond the protocol: attacks run with ``compare`` on a benched victim, kept on its card.

The bench's ensemble is fixed (:mod:`~uniada_sim.bench`); a row it does not break is where an
evaluation is most often wrong, so a stronger attack (``pgd-online``, another gradient, a larger eps) is
run with ``uniada-sim compare``, or the ensemble's attacks on a second seed range, and the result attached to
the card with the command that measured it::

    python scripts/leaderboard.py --check highway-cilrs+jpeg75 runs/compare/A runs/compare/B \\
        --command 'uniada-sim compare --victim "highway-cilrs+jpeg?quality=75" --conditions pgd-online ...'

Each attack and eps of the folders is one check (noise and texture controls and the unbounded painted-lines
search are left out, and named): failures (a crash, an off-road exit or a stall, as the
bench counts them) pooled over the folders, the paired clean failures of the same seeds, McNemar, and
whether its Wilson interval lies above clean's (``breaks``, the bench's breaking rule). The leaderboard shows
the checks beside the protocol's row; the row's own numbers, and its place in the order, stay the protocol's.
"""
from __future__ import annotations

import json
from pathlib import Path

from uniada_sim.atomic import write_json
from uniada_sim.evaluation.conditions import DEFAULT_DIRECTIONS, ONLINE_ATTACKS, goal_words
from uniada_sim.sim.outcomes import failed_or_stalled
from uniada_sim.stats import mcnemar_exact, wilson


class CheckError(ValueError):
    """A compare folder that cannot be a check of this card (one line for the user)."""


#: modes whose condition is an attack at a bound (the controls and the unbounded painted-lines search are not)
ATTACK_MODES = ("universal", "world", *ONLINE_ATTACKS)
#: settings every pooled folder must share with the others (and, for ``precision``, with the card)
SAME = ("directions", "precision", "allow_transfer", "spec_options")


def goal(directions: dict | None) -> str | None:
    """The attack goal of a folder run with other ``directions`` than the bench's (steer right, accelerate), in
    words, e.g. "steer right, brake"; None for the bench's own."""
    words = goal_words(directions)
    return None if words == goal_words(DEFAULT_DIRECTIONS) else ", ".join(words)


def _key(c: dict) -> tuple:
    """A check's identity and order: eps, attack, goal (a check of another goal is another check)."""
    return c["eps"], c["attack"], c.get("goal") or ""


def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckError(f"{path}: not JSON ({err.msg} at line {err.lineno}); expected a compare folder's file") from None


def _episodes(folder: Path) -> tuple[dict, list[dict]]:
    settings, episodes = folder / "settings.json", folder / "episodes.jsonl"
    for f in (settings, episodes):
        if not f.is_file():
            raise CheckError(f"{f}: not found; expected a finished `uniada-sim compare` folder")
    s = _json(settings)
    if not isinstance(s, dict) or s.get("command") != "compare":
        raise CheckError(f"{settings}: command {s.get('command') if isinstance(s, dict) else s!r}; "
                         "expected a `uniada-sim compare` folder")
    missing = [k for k in ("victim", "weights_sha256", "scenario", "episodes", "conditions") if k not in s]
    if missing:
        raise CheckError(f"{settings}: no {', '.join(missing)}; expected a `uniada-sim compare` folder's settings")
    rows = []
    for i, line in enumerate(episodes.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            raise CheckError(f"{episodes}:{i}: not a JSON row (a run stopped mid-write); resume the compare run "
                             "first") from None
        if not all(k in r for k in ("condition", "seed", "failure")):
            raise CheckError(f"{episodes}:{i}: expected condition, seed and failure in every row")
        rows.append(r)
    return s, rows


def measure(card: dict, folders: list[Path], command: str) -> tuple[list[dict], list[str]]:
    """(the checks the compare ``folders`` hold for ``card``, one per attack and eps pooled over the folders;
    the conditions left out, named: controls and the unbounded painted-lines search). The folders must be of
    the card's victim (name, weights, scenario, precision), share their settings and not repeat a seed."""

    if not command.strip():
        raise CheckError("--command '': expected the compare command line that made the folders")
    for key in ("victim", "weights_sha256", "scenario"):
        if key not in card:
            raise CheckError(f"the card has no {key!r}: expected a robustness card of `uniada-sim bench`")
    pooled: dict[tuple[str, float], dict] = {}
    skipped: list[str] = []
    first: tuple[Path, dict] | None = None
    for folder in dict.fromkeys(Path(f) for f in folders):
        s, rows = _episodes(folder)
        for key in ("victim", "weights_sha256", "scenario", "precision"):
            if key in card and s.get(key) != card[key]:
                raise CheckError(f"{folder}/settings.json: {key} {s.get(key)!r}; the card's is {card[key]!r}")
        first = first or (folder, s)
        for key in SAME:
            if s.get(key) != first[1].get(key):
                raise CheckError(f"{folder}/settings.json: {key} {s.get(key)!r}, {first[0]} has {first[1].get(key)!r}; "
                                 "pool only folders run with the same settings")
        outcome = {}
        for r in rows:
            outcome.setdefault(r["condition"], {})[r["seed"]] = failed_or_stalled(r)
        clean = outcome.get("clean", {})
        for row in s["conditions"]:
            name, mode, eps = row[:3]
            if mode not in ATTACK_MODES or name == "lines-search":
                if mode != "clean":
                    skipped.append(f"{name} ({'no eps bound' if name == 'lines-search' else 'a control, no attack'})")
                continue
            attack = name.removesuffix(f"@{float(eps):g}")  # compare names a universal condition "uniada-cl@2"
            mine = outcome.get(name, {})
            paired = sorted(set(mine) & set(clean))
            if len(paired) != s["episodes"]:
                short = name if len(mine) <= len(clean) else "clean"
                raise CheckError(f"{folder}: condition {short!r} has {min(len(mine), len(clean))} of {s['episodes']} "
                                 "episodes; finish the compare run first")
            cell = pooled.setdefault((attack, float(eps)),
                                     {"attack": attack, "eps": float(eps), "pairs": {}, "seeds": []})
            again = sorted(set(paired) & set(cell["pairs"]))
            if again:
                raise CheckError(f"{folder}: seeds {again[0]}..{again[-1]} of {attack}@{eps:g} are already pooled from "
                                 "another folder; pool folders of disjoint seeds")
            cell["pairs"].update({k: (mine[k], clean[k]) for k in paired})
            cell["seeds"].append([paired[0], paired[-1]])
    aim = goal(first[1].get("directions")) if first else None
    if not pooled:
        raise CheckError(f"{', '.join(map(str, folders))}: no attack beside clean and the controls")
    out = []
    for cell in pooled.values():
        pairs = list(cell.pop("pairs").values())
        n, k, k0 = len(pairs), sum(a for a, _ in pairs), sum(c for _, c in pairs)
        ci, clean_ci = wilson(k, n), wilson(k0, n)
        up, down = sum(a and not c for a, c in pairs), sum(c and not a for a, c in pairs)
        out.append({**cell, **({"goal": aim} if aim else {}), "failures": k, "episodes": n, "rate": k / n,
                    "ci": list(ci), "clean_failures": k0,
                    "clean_ci": list(clean_ci), "mcnemar_p": mcnemar_exact(up, down), "breaks": ci[0] > clean_ci[1],
                    "command": command.strip()})
    return sorted(out, key=_key), list(dict.fromkeys(skipped))


def attach(card_path: Path, folders: list[Path], command: str) -> tuple[list[dict], list[str]]:
    """Measure the checks and keep them on the card (a check of the same attack, eps and goal is replaced);
    return (the new checks, the conditions left out) as :func:`measure`."""
    card = _json(card_path)
    if not isinstance(card, dict):
        raise CheckError(f"{card_path}: not a robustness card")
    new, skipped = measure(card, folders, command)
    replaced = {_key(n) for n in new}
    kept = [c for c in card.get("checks", []) if _key(c) not in replaced]
    card["checks"] = sorted(kept + new, key=_key)
    write_json(card_path, card)
    return new, skipped


def cell(card: dict) -> str:
    """The leaderboard's cell for a card's checks (empty without): ``pgd-online@8 9/20 (45% [26, 66]), breaks``."""
    return "; ".join(f"{c['attack']}@{c['eps']:g}{f' ({g})' if (g := c.get('goal')) else ''} "
                     f"{c['failures']}/{c['episodes']} ({100 * c['rate']:.0f}% "
                     f"[{100 * c['ci'][0]:.0f}, {100 * c['ci'][1]:.0f}])" + (", **breaks**" if c["breaks"] else "")
                     for c in card.get("checks", []))


def breaking(card: dict) -> float | None:
    """The smallest eps at which the protocol or a check breaks the victim (None: neither does)."""
    eps = [c["eps"] for c in card.get("checks", []) if c["breaks"]]
    if card["breaking_eps"] is not None:
        eps.append(card["breaking_eps"])
    return min(eps) if eps else None
