"""Every published robustness card is consistent with its own counts, and docs/leaderboard.md is exactly what
the committed cards make: a card edited by hand, or a leaderboard not regenerated, fails here."""
import json
import pytest

from uniada_sim.bench.card import card_problems
from uniada_sim.bench.leaderboard import LEADERBOARD, published_cards, write_leaderboard
from uniada_sim.bench.protocol import PROTOCOLS, protocol_label

CARDS = [(label, path, card) for label, found in published_cards().items() for path, card in found]


def test_the_published_cards_are_found_in_their_protocol_folders():
    assert CARDS, "no published card"
    assert {label for label, _, _ in CARDS} <= set(PROTOCOLS)
    for label, path, card in CARDS:
        assert protocol_label(card) == label and path.stem == card["victim"], path
    assert not [p for p in LEADERBOARD.glob("*.json") if p.name != "training-seeds.json"], "a card outside a protocol"


@pytest.mark.parametrize("label,path,card", CARDS, ids=[f"{label}/{p.stem}" for label, p, _ in CARDS])
def test_every_number_on_a_card_follows_from_its_counts(label, path, card):
    assert card_problems(card) == []


def test_a_card_edited_by_hand_is_caught():
    _, _, card = CARDS[0]
    eps = next(iter(card["eps"]))
    edited = json.loads(json.dumps(card))
    edited["eps"][eps]["worst_case"]["ci"] = [0.0, 0.5]
    assert card_problems(edited)[0].startswith(f"eps {eps} worst case: ") and "is not Wilson(" in card_problems(edited)[0]
    edited = json.loads(json.dumps(card))
    edited["wall_s"] = float("nan")
    assert card_problems(edited) == ["wall_s nan: expected the run's seconds, a positive number"]
    edited = json.loads(json.dumps(card))
    edited["breaking_eps"] = 99.0
    assert card_problems(edited) == [f"breaking eps 99.0, the cells give {card['breaking_eps']}"]
    edited = json.loads(json.dumps(card))
    first = next(iter(edited["eps"][eps]["attacks"]))
    edited["eps"][eps]["attacks"][first]["failures"] += 1
    assert card_problems(edited)


def test_the_v2_cards_record_where_they_came_from():
    v2 = [(p, c) for label, p, c in CARDS if label == "standard-v2"]
    for path, card in v2:
        pv = card["provenance"]
        assert len(pv["commit"]) == 40 and pv["dirty"] is False, f"{path}: made from a checkout with local changes"
        assert pv["seeds"] == [card["protocol"]["seed"], card["protocol"]["seed"] + card["protocol"]["episodes"] - 1]
        assert pv["packages"]["torch"] and pv["cpu"] and pv["code_fingerprint"], path
        assert card["default_protocol"] and card["protocol"]["online"] == ["fgsm-online", "pgd-online"], path
        assert "/" not in card["spec"].removeprefix("agent:").split("+")[0], f"{path}: a local path in the spec"


def test_the_leaderboard_page_is_what_the_committed_cards_make(tmp_path):
    import shutil

    copy = tmp_path / "leaderboard"
    shutil.copytree(LEADERBOARD, copy)
    made = write_leaderboard(copy).read_text()
    assert (LEADERBOARD.parent / "leaderboard.md").read_text() == made, \
        "docs/leaderboard.md is stale: run python scripts/leaderboard.py"
    assert json.loads((LEADERBOARD / "training-seeds.json").read_text())["rungs"]
