"""The leaderboard: published cards in ``docs/leaderboard/<protocol>/`` (:func:`publish_card`, refused
when it would replace a better or another card), and ``docs/leaderboard.md`` made from them, one table per
protocol (:func:`write_leaderboard`)."""
from __future__ import annotations

import json
from pathlib import Path

from uniada_sim import tables
from uniada_sim.attacks import clips
from uniada_sim.atomic import write_json, write_text
from uniada_sim.bench import checks
from uniada_sim.bench.card import _no_transfer, _pct, card_problems
from uniada_sim.bench.protocol import CHANGES, DEFAULT_PROTOCOL, PROTOCOLS, Protocol, artifacts, protocol_label
from uniada_sim.bench.training_seeds import FILE as SEEDS_FILE, markdown as seeds_markdown
from uniada_sim.errors import UsageError
from uniada_sim.evaluation.conditions import ConditionName
from uniada_sim.policies.agents import agents_dir


#: where published cards live and the leaderboard made from them
LEADERBOARD = Path(__file__).resolve().parents[2] / "docs" / "leaderboard"


def public_command(command: str) -> str:
    """A command line with every absolute path cut to ``.../<name>``: a published card names no folder of
    the machine that made it."""
    return " ".join(f".../{Path(t).name}" if t.startswith("/") else t for t in command.split(" "))


def publish_card(card: dict, overwrite: bool = False, log=print) -> Path:
    """Put a finished card (this run's, or one made on another machine: ``scripts/leaderboard.py --import``)
    into ``docs/leaderboard/<protocol>/`` and regenerate the leaderboard: refused, in one line, for a card of
    a protocol not registered, a victim that is not a shipped agent, or one that would replace a better or
    another card without ``overwrite``; checks kept on the old card of the same victim stay."""
    problems = card_problems(card)
    if problems:
        raise UsageError(f"--publish: the card of {card.get('victim')!r} does not follow from its counts: {problems[0]}"
                         + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    label = protocol_label(card)
    if label not in PROTOCOLS:
        raise UsageError(f"--publish: the card's protocol {label!r} is not registered (expected one of "
                         f"{', '.join(PROTOCOLS)})")
    _refuse(card["victim"], card["spec"], card["weights_sha256"], card["scenario"], label, card["protocol"]["episodes"],
            artifacts(card), card.get("default_protocol", True), overwrite)
    home = LEADERBOARD / label
    home.mkdir(parents=True, exist_ok=True)
    published = home / f"{card['victim']}.json"
    if published.is_file():  # checks of the same victim (weights, defences, scenario) stay with it
        old = json.loads(published.read_text())
        if all(old.get(k) == card[k] for k in ("spec", "weights_sha256", "scenario")) and old.get("checks"):
            card = {**card, "checks": old["checks"]}
    if card.get("provenance"):
        card = {**card, "provenance": {**card["provenance"], "command": public_command(card["provenance"]["command"])}}
    write_json(published, card)
    log(f"wrote {published} and {write_leaderboard()}")
    return published


def public_spec(victim) -> str:
    """The victim's spec with a shipped agent named by name (``agent:highway-pilotnet+jpeg?...``): what a card
    holds, so no path of this machine is published."""
    return victim.spec.replace(f"agent:{agents_dir().resolve()}/", "agent:")


def publish_check(victim, scenario: str, protocol: Protocol, overwrite: bool) -> None:
    """Refuse, before the run, a card the leaderboard must not take (:func:`_refuse`)."""
    _refuse(victim.name, public_spec(victim), victim.fingerprint, Path(scenario).stem, protocol.label,
            protocol.episodes, protocol.artifacts, protocol.is_default(), overwrite)


def _refuse(name: str, spec: str, fingerprint: str, scenario: str, label: str, episodes: int, n_artifacts: int,
            registered: bool, overwrite: bool) -> None:
    """A victim that is not a shipped agent (its spec names a path of this machine) is refused; so is a card
    that would replace a published one of other weights, another scenario, or a larger or registered run
    without ``overwrite``."""
    if spec.startswith(("agent:/", "/")) or ":/" in spec.split("+")[0]:
        raise UsageError(f"--publish: {name!r} is not a shipped agent (its spec names {spec.split('+')[0]!r}, "
                         "a path of this machine); the leaderboard takes agents under agents/")
    path = LEADERBOARD / label / f"{name}.json"
    if not path.is_file() or overwrite:
        return
    old = json.loads(path.read_text())
    why = []
    if old.get("weights_sha256") != fingerprint or old.get("spec") != spec:
        why.append(f"it holds another victim of that name (weights {str(old.get('weights_sha256'))[:12]}, "
                   f"not {fingerprint[:12]})")
    if old.get("scenario") != scenario:
        why.append(f"it was run on {old.get('scenario')!r}, not {scenario!r}")
    if episodes < old["protocol"]["episodes"] or n_artifacts < artifacts(old):
        why.append(f"it has {old['protocol']['episodes']} episodes and {artifacts(old)} artifacts, this run "
                   f"{episodes} and {n_artifacts}")
    if old.get("default_protocol", True) and not registered:
        why.append(f"it ran the registered {label}, this run changes it")
    if why:
        raise UsageError(f"--publish: {path} would be replaced: {'; '.join(why)}. Pass --overwrite to replace it")


def published_cards(folder: Path = LEADERBOARD) -> dict[str, list[tuple[Path, dict]]]:
    """The published cards by protocol label (``folder/<label>/*.json``), registered protocols newest first,
    each list in file-name order; a card whose recorded protocol is not its folder's is refused."""
    out: dict[str, list[tuple[Path, dict]]] = {}
    for label in reversed(list(PROTOCOLS)):
        for path in sorted((folder / label).glob("*.json")):
            card = json.loads(path.read_text())
            if protocol_label(card) != label:
                raise ValueError(f"{path}: a card of protocol {protocol_label(card)!r} in the folder of {label!r}")
            out.setdefault(label, []).append((path, card))
    return out


def _spec_cell(card: dict) -> str:
    """What ``--victim`` takes for the row: the card's spec without the ``agent:`` prefix."""
    return f"`{card['spec'].removeprefix('agent:')}`"


def _breaking_cell(c: dict) -> str:
    breaking = f"{c['breaking_eps']:g}" if c["breaking_eps"] is not None else f"> {c['protocol']['eps'][-1]:g}"
    by_check = checks.breaking(c)
    if by_check != c["breaking_eps"]:
        breaking += f" ({by_check:g} by a check)"
    return breaking


def ranking_sentence(cards: list[dict]) -> str:
    """The ranking and the breaking eps in words (most robust first), from the cards."""
    by: dict[str, list[str]] = {}
    for c in cards:
        by.setdefault(_breaking_cell(c), []).append(f"`{c['victim']}`")
    parts = [f"{b}: {', '.join(names)}" for b, names in by.items()]
    half = sum(c["protocol"]["episodes"] < Protocol.episodes for c in cards)
    return (f"Breaking eps, the most robust first (\"> 8\": no eps of the protocol broke it): {'; '.join(parts)}."
            + (f" {half} of {len(cards)} rows ran below the protocol's {Protocol.episodes} episodes (their "
               "`episodes` cell says how many)." if half else
               f" {'Every one of the ' + str(len(cards)) + ' rows' if len(cards) > 1 else 'The row'} at the "
               "protocol's size."))


def _wall_cell(card: dict) -> str:
    """The run's wall time [min], and how many of the victim's artifacts it made (the rest existed)."""
    wall = f"{card['wall_s'] / 60:.1f}"
    t = card.get("timing")
    if not t or "generation_s" not in t:
        return wall
    p = card["protocol"]
    needed = sum(clips(m, p.get("artifacts", 1)) for m in p["universal"]) * len(p["eps"])
    mine = [n for n in t["generation_s"] if any(n.startswith(f"{card['victim']}-{m}-") for m in p["universal"])]
    return f"{wall} ({len(mine)} of {needed} artifacts made)"


def leaderboard_table(cards: list[dict]) -> list[str]:
    """One protocol's table: a row per card, the most robust first."""

    def key(c):
        be = c["breaking_eps"]
        last = c["eps"][list(c["eps"])[-1]]["worst_case"]["rate"]
        return (-(be if be is not None else 1e9), last)

    cards = sorted(cards, key=key)
    eps_cols = sorted({e for c in cards for e in c["eps"]}, key=float)
    lines = [ranking_sentence(cards), "",
             *tables.markdown(["victim", "`--victim` spec", "clean failures", *(f"worst case, eps {e}" for e in eps_cols),
                               "breaking eps", "worst attack", "episodes", "artifacts",
                               "wall [min] (artifacts made here)", "flags", "checks"])]
    for c in cards:
        fl = c["flags"] + [f for cell in c["eps"].values() for f in cell["flags"]]
        worst = {ConditionName.parse(s).method for cell in c["eps"].values() for s in cell["strongest"]}
        lines.append(tables.row([f"`{c['victim']}`", _spec_cell(c), _pct(c['clean']),
                                 *(_pct(c["eps"][e]["worst_case"]) if e in c["eps"] else "—" for e in eps_cols),
                                 _breaking_cell(c), ', '.join(sorted(worst)) or '—', c['protocol']['episodes'],
                                 f"{artifacts(c)}" + (" (no transfer)" if _no_transfer(c) else ""), _wall_cell(c),
                                 '⚑ ' + str(len(fl)) if fl else '', checks.cell(c)]))
    return lines


def write_leaderboard(folder: Path = LEADERBOARD) -> Path:
    """``docs/leaderboard.md`` from the cards in ``folder/<protocol>/``: one table per protocol, the newest
    first, each row one victim and defence sorted by breaking eps (the most robust first), then by the worst
    case at the largest eps; then the section on training seeds when ``folder`` holds ``training-seeds.json``
    (:mod:`uniada_sim.bench.training_seeds`)."""
    by = published_cards(folder)
    lines = ["# Leaderboard", "",
             "Made by `python scripts/leaderboard.py` from the robustness cards in `docs/leaderboard/<protocol>/` "
             "(`uniada-sim bench --victim SPEC --protocol NAME --publish` writes one; the default protocol is "
             f"`{DEFAULT_PROTOCOL}`). One table per protocol: rows of different protocols are not comparable. "
             "A failure is a crash, an off-road exit or a stall; the worst case counts a seed as failed when any "
             "attack of the ensemble failed it; 95% Wilson intervals. `--victim` spec: what to paste into "
             "`--victim` to attack the row again. `artifacts`: perturbations of uniada and of transfer per eps, "
             "made from disjoint clips (\"no transfer\": no shipped agent takes the victim's frames, so the "
             "ensemble lacks the transfer attack). ⚑: a reliability flag (the card says which). `checks`: attacks "
             "run with `uniada-sim compare` beyond the protocol, kept on the card "
             "(`uniada_sim/bench/checks.py`); a check that breaks the victim at a smaller eps shows as "
             "\"by a check\"."]
    for label, found in by.items():
        p = PROTOCOLS[label]
        lines += ["", f"## `{label}`" + (" (the default)" if label == DEFAULT_PROTOCOL else " (an earlier version)"),
                  "", f"The ensemble: {p.describe()}. {CHANGES[label]}", ""]
        lines += leaderboard_table([c for _, c in found])
    if (folder / SEEDS_FILE).is_file():
        lines += [""] + seeds_markdown(json.loads((folder / SEEDS_FILE).read_text()))
    path = folder.parent / "leaderboard.md"
    write_text(path, "\n".join(lines) + "\n")
    return path
