"""Put each agent's clean driving on a second seed range into its card.

    for a in highway-pilotnet highway-pilotnet-plain ...; do
        uniada-sim drive --victim $a --conditions clean --episodes 50 --seed 420000 --json runs/second-range/$a.json
    done
    python scripts/second_range.py runs/second-range

Copies ``<folder>/<agent>.json`` to ``agents/<agent>/eval-second.json`` and rewrites the agent's card from
its ``eval.json`` (the card gains the section "The clean bar on two seed ranges").
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or not Path(argv[0]).is_dir():
        sys.exit("second_range: expected one folder of <agent>.json files from drive --json")
    from uniada_sim.atomic import write_json
    from uniada_sim.policies.agents import agents_dir
    from uniada_sim.policies.card import write_card

    for path in sorted(Path(argv[0]).glob("*.json")):
        folder = agents_dir() / path.stem
        if not (folder / "eval.json").is_file():
            print(f"skipped {path}: no agent folder {folder} with an eval.json")
            continue
        data = json.loads(path.read_text())
        if data.get("agent") != path.stem or "clean" not in data.get("summary", {}):
            sys.exit(f"second_range: {path}: expected drive --json of agent {path.stem!r} with a clean condition")
        write_json(folder / "eval-second.json", data)
        print(f"wrote {folder / 'eval-second.json'} and {write_card(folder, json.loads((folder / 'eval.json').read_text()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
