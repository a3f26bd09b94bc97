"""Every published robustness card is consistent with its own counts, and docs/leaderboard.md is exactly what
the committed cards make: a card edited by hand, or a leaderboard not regenerated, fails here."""
import json
import math
from statistics import median

import pytest

from uniada_sim.evaluation.bench import LEADERBOARD, PROTOCOLS, protocol_label, published_cards, write_leaderboard
from uniada_sim.stats import mcnemar_exact, wilson

CARDS = [(label, path, card) for label, found in published_cards().items() for path, card in found]


def _rate_ok(r: dict, where: str):
    k, n = r["failures"], r["episodes"]
    assert 0 <= k <= n and n > 0, where
    assert r["rate"] == pytest.approx(k / n), f"{where}: rate {r['rate']} is not {k}/{n}"
    lo, hi = wilson(k, n)
    assert r["ci"] == [pytest.approx(lo, abs=1e-12), pytest.approx(hi, abs=1e-12)], f"{where}: not Wilson({k}, {n})"


def test_the_published_cards_are_found_in_their_protocol_folders():
    assert CARDS, "no published card"
    assert {label for label, _, _ in CARDS} <= set(PROTOCOLS)
    for label, path, card in CARDS:
        assert protocol_label(card) == label and path.stem == card["victim"], path
    assert not [p for p in LEADERBOARD.glob("*.json") if p.name != "training-seeds.json"], "a card outside a protocol"


@pytest.mark.parametrize("label,path,card", CARDS, ids=[f"{label}/{p.stem}" for label, p, _ in CARDS])
def test_every_number_on_a_card_follows_from_its_counts(label, path, card):
    where = f"{label}/{path.name}"
    _rate_ok(card["clean"], f"{where} clean")
    n = card["clean"]["episodes"]
    assert n == card["protocol"]["episodes"], where
    clean_k = card["clean"]["failures"]
    assert card["clean"]["crashes_or_offroad"] + card["clean"]["stalls"] >= clean_k, where
    broken = []
    for eps, cell in card["eps"].items():
        w = cell["worst_case"]
        _rate_ok(w, f"{where} eps {eps} worst case")
        counts = {}
        for name, a in cell["attacks"].items():
            _rate_ok(a, f"{where} {name}")
            assert a["episodes"] == n and name.split("@")[1].split("#")[0] == eps, f"{where} {name}"
            counts[name] = a["failures"]
        # the worst case counts a seed once when any attack failed it: at least the strongest, at most all
        assert max(counts.values()) <= w["failures"] <= min(n, sum(counts.values())), f"{where} eps {eps}"
        top = max(counts.values())
        assert cell["strongest"] == ([k for k, v in counts.items() if v == top] if top else []), f"{where} eps {eps}"
        m = w["mcnemar"]
        assert w["failures"] == clean_k - m["clean_only"] + m["attacked_only"], f"{where} eps {eps}: McNemar pairs"
        assert m["p"] == pytest.approx(mcnemar_exact(m["clean_only"], m["attacked_only"])), f"{where} eps {eps}"
        for base, sp in cell.get("spread", {}).items():
            ks = [counts[k] for k in counts if k.split("#")[0] == base]
            assert sp["failures"] == ks and sp["median"] == median(ks), f"{where} {base}"
            assert (sp["min"], sp["max"]) == (min(ks), max(ks)), f"{where} {base}"
            assert sp["pooled"]["failures"] == sum(ks) and sp["pooled"]["episodes"] == n * len(ks)
            _rate_ok(sp["pooled"], f"{where} {base} pooled")
        if w["ci"][0] > card["clean"]["ci"][1]:
            broken.append(float(eps))
    assert card["breaking_eps"] == (min(broken) if broken else None), f"{where}: breaking eps"
    assert math.isfinite(card["wall_s"]) and card["wall_s"] > 0, where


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
