"""Regenerate docs/leaderboard.md from the robustness cards in docs/leaderboard/*.json.

    python scripts/leaderboard.py

A card is written by ``uniada-sim bench --victim SPEC --publish`` (uniada_sim/evaluation/bench.py).
"""
from __future__ import annotations

import sys


def main() -> int:
    from uniada_sim.evaluation.bench import LEADERBOARD, write_leaderboard

    if not any(LEADERBOARD.glob("*.json")):
        sys.exit(f"leaderboard: no cards in {LEADERBOARD}; run uniada-sim bench --victim SPEC --publish")
    print(f"wrote {write_leaderboard()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
