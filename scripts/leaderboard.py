"""Regenerate docs/leaderboard.md from the robustness cards in docs/leaderboard/*.json.

    python scripts/leaderboard.py
    python scripts/leaderboard.py --check highway-cilrs+jpeg75 runs/compare/A runs/compare/B \\
        --command "uniada-sim compare ..."

A card is written by ``uniada-sim bench --victim SPEC --publish`` (uniada_sim/evaluation/bench.py).
``--check VICTIM FOLDER...`` keeps, on that victim's card, what finished ``uniada-sim compare`` folders measured
beyond the protocol (uniada_sim/evaluation/checks.py), with ``--command``, the compare command that made them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    from uniada_sim.evaluation.bench import LEADERBOARD, write_leaderboard
    from uniada_sim.evaluation.checks import CheckError, attach
    from uniada_sim.evaluation.training_seeds import FILE as SEEDS_FILE

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--check", nargs="+", metavar=("VICTIM", "FOLDER"), default=None,
                   help="a published card's victim name, then the compare folders whose attacks are its checks")
    p.add_argument("--command", default="", help="the compare command line that made the --check folders")
    args = p.parse_args(argv)
    if args.command and not args.check:
        p.error("--command goes with --check VICTIM FOLDER...")
    if not any(LEADERBOARD.glob("*.json")):
        sys.exit(f"leaderboard: no cards in {LEADERBOARD}; run uniada-sim bench --victim SPEC --publish")
    if args.check:
        name, folders = args.check[0], [Path(f) for f in args.check[1:]]
        cards = sorted(c.stem for c in LEADERBOARD.glob("*.json") if c.name != SEEDS_FILE)
        if name not in cards:  # a card's name, never a path: the card is rewritten
            sys.exit(f"leaderboard: --check {name!r}: no card of that victim in {LEADERBOARD}; expected one of "
                     f"{', '.join(cards)}")
        card = LEADERBOARD / f"{name}.json"
        if not folders:
            sys.exit(f"leaderboard: --check {name}: expected one or more compare folders after the victim")
        try:
            new, skipped = attach(card, folders, args.command)
            if skipped:
                print(f"{name}: left out of the checks: {', '.join(skipped)}")
            for c in new:
                aim = f" ({c['goal']})" if c.get("goal") else ""
                print(f"{name}: {c['attack']}@{c['eps']:g}{aim} {c['failures']}/{c['episodes']} failures against "
                      f"{c['clean_failures']} clean, McNemar p = {c['mcnemar_p']:.3g}"
                      + (", breaks it" if c["breaks"] else ", does not break it"))
        except CheckError as err:
            sys.exit(f"leaderboard: {err}")
    print(f"wrote {write_leaderboard()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
