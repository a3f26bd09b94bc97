"""Checks beyond the protocol (uniada_sim/bench/checks.py): compare folders measured onto a card, and
how the leaderboard shows them."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from uniada_sim.bench import checks
from uniada_sim.bench.leaderboard import LEADERBOARD, write_leaderboard

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def card(tmp_path):
    """A copy of a published card (the protocol leaves highway-cilrs+jpeg75 unbroken up to eps 8)."""
    folder = tmp_path / "leaderboard" / "standard-v1"
    folder.mkdir(parents=True)
    path = folder / "highway-cilrs+jpeg75.json"
    c = json.loads((LEADERBOARD / "standard-v1" / "highway-cilrs+jpeg75.json").read_text())
    c.pop("checks", None)
    path.write_text(json.dumps(c))
    return path


def compare_folder(path: Path, card: dict, seed: int, attacked: list[bool], clean=None, eps=8.0, attack="pgd-online",
                   **settings) -> Path:
    """A finished compare folder: settings.json and one clean and one attacked episode per seed."""
    path.mkdir(parents=True)
    n = len(attacked)
    clean = clean or [False] * n
    path.joinpath("settings.json").write_text(json.dumps(
        {"command": "compare", "victim": card["victim"], "weights_sha256": card["weights_sha256"],
         "scenario": card["scenario"], "precision": card["precision"], "episodes": n, "seed": seed,
         "conditions": [["clean", "clean", eps, None], [attack, attack, eps, None]], **settings}))
    rows = [{"condition": "clean", "seed": seed + i, "failure": clean[i], "stalled": False} for i in range(n)]
    rows += [{"condition": attack, "seed": seed + i, "failure": a, "stalled": False} for i, a in enumerate(attacked)]
    rows[-1]["failure"], rows[-1]["stalled"] = False, True  # a stall counts as a failure, as in the bench
    path.joinpath("episodes.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return path


def test_a_check_pools_folders_and_breaks_the_row_in_the_leaderboard(card, tmp_path):
    c = json.loads(card.read_text())
    a = compare_folder(tmp_path / "a", c, 400000, [True] * 4 + [False] * 5 + [True])
    b = compare_folder(tmp_path / "b", c, 440000, [True] * 3 + [False] * 6 + [True])
    new, skipped = checks.attach(card, [a, b, a], "uniada-sim compare --conditions pgd-online --eps 8")  # a once
    assert len(new) == 1 and skipped == []
    got = new[0]
    assert ((got["attack"], got["eps"], got["failures"], got["episodes"], got["clean_failures"])
            == ("pgd-online", 8.0, 9, 20, 0))
    assert got["mcnemar_p"] == pytest.approx(2 * 0.5 ** 9)
    assert got["breaks"] and got["ci"][0] > got["clean_ci"][1]
    assert got["seeds"] == [[400000, 400009], [440000, 440009]]
    saved = json.loads(card.read_text())
    assert saved["checks"] == new and saved["breaking_eps"] is None  # the protocol's own number is kept
    assert checks.breaking(saved) == 8.0
    board = write_leaderboard(card.parent.parent).read_text()
    row = next(line for line in board.splitlines() if line.startswith("| `highway-cilrs+jpeg75`"))
    assert "> 8 (8 by a check)" in row and "pgd-online@8 9/20 (45% [26, 66]), **breaks**" in row

    # a check of the same attack and eps replaces the old one; a weak one does not break the row
    weak = compare_folder(tmp_path / "c", c, 400000, [True] + [False] * 9)
    checks.attach(card, [weak], "again")
    saved = json.loads(card.read_text())
    assert [(k["failures"], k["breaks"], k["command"]) for k in saved["checks"]] == [(2, False, "again")]
    assert checks.breaking(saved) is None
    row = next(line for line in write_leaderboard(card.parent.parent).read_text().splitlines() if line.startswith("| `highway-cilrs+jpeg75`"))
    assert "by a check" not in row and "pgd-online@8 2/10 (20% [6, 51]) |" in row


def test_a_universal_condition_is_named_by_its_attack_not_twice_by_its_eps(card, tmp_path):
    c = json.loads(card.read_text())
    folder = compare_folder(tmp_path / "u", c, 440000, [True] * 5 + [False] * 5, eps=2.0, attack="uniada-cl@2")
    settings = json.loads(folder.joinpath("settings.json").read_text())
    settings["conditions"][1] = ["uniada-cl@2", "universal", 2.0, "ab" * 32]  # as compare writes it
    folder.joinpath("settings.json").write_text(json.dumps(settings))
    new, _ = checks.attach(card, [folder], "uniada-sim compare --conditions uniada-cl --eps 2")
    assert [(k["attack"], k["eps"], k["failures"]) for k in new] == [("uniada-cl", 2.0, 6)]
    assert checks.cell(json.loads(card.read_text())).startswith("uniada-cl@2 6/10 (60% [31, 83])")


def test_a_check_of_another_attack_goal_is_its_own_check_and_says_its_goal(card, tmp_path):
    c = json.loads(card.read_text())
    bench_goal = compare_folder(tmp_path / "a", c, 400000, [True] * 9 + [False], directions={"acc": 1, "steer": 1})
    brake = compare_folder(tmp_path / "b", c, 400000, [False] * 10, directions={"acc": -1, "steer": 1})
    checks.attach(card, [bench_goal], "right, accelerate")
    new, _ = checks.attach(card, [brake], "right, brake")  # does not replace the bench goal's check
    assert [(k.get("goal"), k["failures"]) for k in new] == [("steer right, brake", 1)]  # the stall counts
    saved = json.loads(card.read_text())
    assert [(k.get("goal"), k["failures"], k["command"]) for k in saved["checks"]] == [
        (None, 10, "right, accelerate"), ("steer right, brake", 1, "right, brake")]
    assert checks.cell(saved).startswith("pgd-online@8 10/10 (100% [72, 100]), **breaks**; "
                                         "pgd-online@8 (steer right, brake) 1/10 (10% [2, 40])")
    assert checks.goal({"steer": -1, "acc": 1}) == "steer left, accelerate" and checks.goal(None) is None
    with pytest.raises(checks.CheckError, match="directions"):  # goals are not pooled
        checks.measure(c, [bench_goal, brake], "cmd")


def test_a_folder_of_another_victim_or_unfinished_is_refused_in_one_line(card, tmp_path):
    c = json.loads(card.read_text())
    other = compare_folder(tmp_path / "other", {**c, "weights_sha256": "0" * 64}, 400000, [True] * 10)
    with pytest.raises(checks.CheckError, match=r"other/settings.json: weights_sha256 '0000.*the card's is"):
        checks.measure(c, [other], "cmd")
    short = compare_folder(tmp_path / "short", c, 400000, [True] * 10)
    lines = short.joinpath("episodes.jsonl").read_text().splitlines()
    short.joinpath("episodes.jsonl").write_text("\n".join(lines[:-2]) + "\n")
    with pytest.raises(checks.CheckError, match="'pgd-online' has 8 of 10 episodes; finish the compare run"):
        checks.measure(c, [short], "cmd")
    with pytest.raises(checks.CheckError, match="settings.json: not found"):
        checks.measure(c, [tmp_path / "none"], "cmd")
    with pytest.raises(checks.CheckError, match="--command ''"):
        checks.measure(c, [short], " ")


def test_the_script_names_the_cards_when_the_victim_is_unknown():
    r = subprocess.run([sys.executable, "scripts/leaderboard.py", "--check", "no-such-victim", "x"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "--check 'no-such-victim': no card of that victim" in r.stderr and "highway-cilrs+jpeg75" in r.stderr
    r = subprocess.run([sys.executable, "scripts/leaderboard.py", "--check", "training-seeds", "x"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 1 and "no card of that victim" in r.stderr and "Traceback" not in r.stderr


def test_repeated_seeds_other_settings_a_torn_row_and_controls(card, tmp_path):
    c = json.loads(card.read_text())
    a = compare_folder(tmp_path / "a", c, 400000, [True] * 4 + [False] * 6)
    same_seeds = compare_folder(tmp_path / "b", c, 400000, [True] * 4 + [False] * 6)
    with pytest.raises(checks.CheckError, match=r"seeds 400000..400009 of pgd-online@8 are already pooled"):
        checks.measure(c, [a, same_seeds], "cmd")  # the same episodes twice would make 8/20 out of 4/10
    other = compare_folder(tmp_path / "c", c, 440000, [True] * 10, directions={"steer": -1, "acc": 1})
    with pytest.raises(checks.CheckError, match=r"c/settings.json: directions .*pool only folders run with the same"):
        checks.measure(c, [a, other], "cmd")
    torn = compare_folder(tmp_path / "d", c, 440000, [True] * 10)
    with torn.joinpath("episodes.jsonl").open("a") as f:
        f.write('{"condition": "pgd-onl')
    with pytest.raises(checks.CheckError, match=r"d/episodes.jsonl:21: not a JSON row"):
        checks.measure(c, [torn], "cmd")
    noise = compare_folder(tmp_path / "e", c, 440000, [True] * 10, attack="noise")
    settings = json.loads(noise.joinpath("settings.json").read_text())
    settings["conditions"][1][1] = "noise-uniform"
    noise.joinpath("settings.json").write_text(json.dumps(settings))
    with pytest.raises(checks.CheckError, match="no attack beside clean and the controls"):
        checks.measure(c, [noise], "cmd")
    got, skipped = checks.measure(c, [a, noise], "cmd")  # a control never becomes a check
    assert [g["attack"] for g in got] == ["pgd-online"] and skipped == ["noise (a control, no attack)"]
