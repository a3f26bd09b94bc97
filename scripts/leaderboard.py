"""Regenerate docs/leaderboard.md from the robustness cards in docs/leaderboard/*.json.

    python scripts/leaderboard.py
    python scripts/leaderboard.py --check highway-cilrs+jpeg75 runs/compare/A runs/compare/B \\
        --command "uniada-sim compare ..." [--protocol standard-v1]

A card is written by ``uniada-sim bench --victim SPEC --publish`` (uniada_sim/bench/).
``--check VICTIM FOLDER...`` keeps, on that victim's card, what finished ``uniada-sim compare`` folders measured
beyond the protocol (uniada_sim/bench/checks.py), with ``--command``, the compare command that made them.
``--import BENCH.json...`` publishes cards a bench wrote elsewhere (another machine, a pinned worktree) under
the rules of ``bench --publish``: the card must follow from its counts, its protocol be registered, its victim
a shipped agent; a better or another card is not replaced without ``--overwrite``; local paths are cut from
its command.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    from uniada_sim.bench.leaderboard import LEADERBOARD, published_cards, write_leaderboard
    from uniada_sim.bench.checks import CheckError, attach

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--check", nargs="+", metavar=("VICTIM", "FOLDER"), default=None,
                   help="a published card's victim name, then the compare folders whose attacks are its checks")
    p.add_argument("--command", default="", help="the compare command line that made the --check folders")
    p.add_argument("--import", dest="imports", nargs="+", type=Path, default=None, metavar="BENCH.json",
                   help="publish these finished cards (bench.json files) as bench --publish would")
    p.add_argument("--overwrite", action="store_true", help="with --import: replace a card the rules keep")
    p.add_argument("--protocol", default=None, help="the protocol whose card --check VICTIM names (default: the "
                   "newest protocol that has a card of that victim)")
    args = p.parse_args(argv)
    if args.command and not args.check:
        p.error("--command goes with --check VICTIM FOLDER...")
    if args.imports:
        import json

        from uniada_sim.bench.leaderboard import publish_card
        from uniada_sim.errors import UsageError

        for path in args.imports:
            try:
                card = json.loads(path.read_text())
            except (OSError, ValueError) as err:
                sys.exit(f"leaderboard: --import {path}: {err}")
            try:
                publish_card(card, overwrite=args.overwrite)
            except UsageError as err:
                sys.exit(f"leaderboard: --import {path}: {err}")
        return 0
    by = published_cards()
    if not by:
        sys.exit(f"leaderboard: no cards in {LEADERBOARD}/<protocol>/; run uniada-sim bench --victim SPEC --publish")
    if args.protocol and args.protocol not in by:
        sys.exit(f"leaderboard: --protocol {args.protocol!r}: no cards of it; expected one of {', '.join(by)}")
    if args.check:
        name, folders = args.check[0], [Path(f) for f in args.check[1:]]
        homes = [label for label in by if (args.protocol in (None, label))
                 and any(path.stem == name for path, _ in by[label])]
        if not homes:  # a card's name, never a path: the card is rewritten
            names = sorted({path.stem for label in by for path, _ in by[label] if args.protocol in (None, label)})
            sys.exit(f"leaderboard: --check {name!r}: no card of that victim in {LEADERBOARD}"
                     f"{'/' + args.protocol if args.protocol else ''}; expected one of {', '.join(names)}")
        card = LEADERBOARD / homes[0] / f"{name}.json"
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
