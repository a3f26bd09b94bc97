"""uniada-sim bench: the fixed protocol, the worst case per episode, the reliability flags, the card and the
leaderboard made from the cards."""
import json
from dataclasses import asdict

import pytest
import torch

from uniada_sim.workers import Pool
from uniada_sim.bench.card import card_markdown
from uniada_sim.bench.leaderboard import write_leaderboard
from uniada_sim.bench.protocol import Protocol, artifacts
from uniada_sim.bench.run import bench, score
from uniada_sim.evaluation.conditions import Condition
from uniada_sim.evaluation.reliability import flags, gradient_check


def _row(cond, seed, failure=False, stalled=False, distance=500.0):
    return {"condition": cond, "seed": seed, "failure": failure, "crashed": failure, "offroad": False,
            "stalled": stalled, "distance_m": distance, "lane_departures": 0, "goal_reached": False,
            "time_to_failure_s": 3.0 if failure else None, "steps": 10}


def test_the_worst_case_counts_a_seed_once_when_any_attack_failed_it_and_a_stall_counts():
    plan = [(Condition("clean", "clean"), "", 0.0), (Condition("expert", "expert"), "", 0.0),
            (Condition("uniada@2", "universal", "a.npz", 2.0), "white-box", 2.0),
            (Condition("transfer@2", "universal", "b.npz", 2.0), "transfer", 2.0),
            (Condition("fgsm-online@2", "fgsm-online", None, 2.0), "white-box", 2.0)]
    rows = [_row("clean", s, failure=(s == 0)) for s in range(10)] + [_row("expert", s, distance=1000.0)
                                                                     for s in range(10)]
    rows += [_row("uniada@2", s, failure=s in (1, 2)) for s in range(10)]
    rows += [_row("transfer@2", s, failure=s in (2, 3, 4)) for s in range(10)]
    rows += [_row("fgsm-online@2", s, stalled=(s == 5)) for s in range(10)]
    card = score(rows, plan, Protocol(eps=(2.0,), episodes=10))
    assert card["clean"]["failures"] == 1 and card["clean"]["distance_vs_expert"] == pytest.approx(0.5)
    cell = card["eps"]["2"]
    assert cell["worst_case"]["failures"] == 5                      # seeds 1, 2, 3, 4 (attacks) and 5 (a stall)
    assert cell["worst_case"]["mcnemar"] == {"clean_only": 1, "attacked_only": 5, "p": pytest.approx(0.21875)}
    assert cell["strongest"] == ["transfer@2"] and cell["attacks"]["fgsm-online@2"]["stalls"] == 1
    assert cell["flags"] == ["GRADIENT MASKING SUSPECTED: transfer@2 (3 failures) beats every white-box attack "
                             "(at most 2)"]
    assert card["breaking_eps"] is None                             # 5/10 [23.7, 76.3] overlaps clean's [1.8, 40.4]


def test_artifacts_from_several_clips_give_a_spread_and_all_count_in_the_worst_case():
    plan = [(Condition("clean", "clean"), "", 0.0), (Condition("expert", "expert"), "", 0.0)]
    plan += [(Condition(name, "universal", f"{name}.npz", 2.0), "white-box", 2.0)
             for name in ("uniada@2", "uniada@2#2", "uniada@2#3", "uniada-cl@2")]
    rows = [_row("clean", s) for s in range(10)] + [_row("expert", s, distance=800.0) for s in range(10)]
    rows += [_row("uniada@2", s, failure=s < 2) for s in range(10)]
    rows += [_row("uniada@2#2", s, failure=s < 7, stalled=(s == 9)) for s in range(10)]
    rows += [_row("uniada@2#3", s, failure=s in (8,)) for s in range(10)]
    rows += [_row("uniada-cl@2", s) for s in range(10)]
    protocol = Protocol(eps=(2.0,), episodes=10, universal=("uniada", "uniada-cl"), online=(), transfer=False)
    assert protocol.clips("uniada") == 3 and protocol.clips("uniada-cl") == 1 and protocol.size() == (6, 4)
    cell = score(rows, plan, protocol)["eps"]["2"]
    assert cell["worst_case"]["failures"] == 9                      # seeds 0-6 (#2), 8 (#3), 9 (#2's stall)
    assert cell["strongest"] == ["uniada@2#2"]
    sp = cell["spread"]["uniada@2"]
    assert sp["failures"] == [2, 8, 1] and (sp["median"], sp["min"], sp["max"]) == (2, 1, 8)
    assert sp["pooled"]["failures"] == 11 and sp["pooled"]["episodes"] == 30 and "uniada-cl@2" not in cell["spread"]
    card = {**_card("v", 2.0, 9), "protocol": {**asdict(protocol), "eps": [2.0]}, "eps": {"2": cell}}
    md = card_markdown(card)
    assert "| uniada | uniada-cl |" in md and "| 2 [1, 8] of 10 (1 stall in 30) | 0/10 |" in md
    assert "- `uniada@2`: 2, 8, 1 of 10 (median 2 [1, 8]); pooled 11/30 (37% [22, 54]); stalls 0, 1, 0" in md
    assert "any of the 3 artifacts of uniada included" in md  # no surrogate here: no transfer
    old = _card("old", 8.0, 9)                                      # a card from before the field: one artifact
    assert "one artifact per universal attack" in card_markdown(old) and artifacts(old) == 1
    # a folder's settings name the artifacts only above one, so a folder made before the field still matches
    from uniada_sim.bench.run import _keyed
    assert "artifacts" not in _keyed(Protocol(artifacts=1)) and _keyed(Protocol())["artifacts"] == 3
    from uniada_sim import api
    from uniada_sim.errors import UserError
    with pytest.raises(UserError, match="artifacts = 0: expected a whole number from 1 to 9"):
        api.bench("highway-pilotnet", artifacts=0)
    with pytest.raises(UserError, match="with a protocol: set the protocol's own artifacts field"):
        api.bench("highway-pilotnet", artifacts=2, protocol=Protocol())


def test_a_defence_that_breaks_the_gradient_is_flagged_and_bpda_is_not():
    from uniada_sim.victims import load_victim

    frames = torch.rand(6, 64, 128, 3).numpy() * 255
    speeds = torch.full((6,), 20.0).numpy()
    broken = gradient_check(load_victim("highway-pilotnet+bits?bits=4&bpda=none"), frames, speeds)
    assert broken["zero"] == {"steer": 6, "acc": 6} and broken["gradient"] == "none" and not broken["random"]
    got = flags(broken)
    assert got[0] == ("BLIND GRADIENT: the steer gradient is zero on 6 and NaN/inf on 0, the acc gradient is zero on 6 "
                      "and NaN/inf on 0 of 6 frames; a gradient attack cannot use it (BPDA needed)")
    assert any(f.startswith("BROKEN ON PURPOSE") for f in got)
    adaptive = gradient_check(load_victim("highway-pilotnet+bits?bits=4"), frames, speeds)
    assert adaptive["zero"] == {"steer": 0, "acc": 0} and flags(adaptive) == []
    noisy = gradient_check(load_victim("highway-pilotnet+smooth?n=3&eot=1"), frames[:2], speeds[:2])
    assert noisy["random"] and any(f.startswith("RANDOM WITHOUT EOT") for f in flags(noisy))
    assert not any(f.startswith("RANDOM") for f in flags(gradient_check(
        load_victim("highway-pilotnet+smooth?n=3&eot=2"), frames[:2], speeds[:2])))


def _rate(k, n):
    from uniada_sim.stats import wilson

    return {"failures": k, "episodes": n, "rate": k / n, "ci": list(wilson(k, n))}


def _card(name, breaking, worst8, defences=(), version=None):
    cell = lambda k: {"worst_case": {**_rate(k, 10), "mcnemar": {"clean_only": 0, "attacked_only": k, "p": 0.5}},
                      "strongest": ["uniada@8"] if k else [], "flags": [],
                      "attacks": {"uniada@8": {**_rate(k, 10), "kind": "white-box", "stalls": 0}}}
    protocol = {"eps": [8.0], "episodes": 10, "seed": 400000, "universal": ["uniada"], "online": [],
                "transfer": False, "params": {}}
    if version:
        protocol.update(name="standard", version=version)
    return {"victim": name, "spec": f"agent:{name}", "weights_sha256": "0" * 64, "precision": "float64",
            "defences": list(defences), "gradient": "exact", "scenario": "highway", "default_size": False,
            "protocol": protocol,
            "surrogate": None, "gradient_check": {"frames": 4, "zero": {"steer": 0}, "nonfinite": {"steer": 0},
                                                  "random": False, "eot": 1, "gradient": "exact"},
            "flags": [], "clean": {**_rate(0, 10), "crashes_or_offroad": 0, "stalls": 0, "mean_distance_m": 800.0,
                                   "expert_distance_m": 820.0, "distance_vs_expert": 800 / 820},
            "eps": {"8": cell(worst8)}, "breaking_eps": breaking, "wall_s": 60.0}


def test_the_card_reads_and_the_leaderboard_puts_the_most_robust_first(tmp_path):
    md = card_markdown(_card("a", 8.0, 9))
    assert "# Robustness card: `a`, protocol `standard-v1`" in md and "(**not the default size of 20**)" in md
    # 9/10: Wilson [59.6, 98.2] %, shown rounded; the interval is computed from the counts, not typed here
    assert "| 8 | 9/10 (90% [60, 98]) |" in md and "**Breaking eps**: 8 levels" in md and "No reliability flag." in md
    one = _card("a", 8.0, 9)
    one["protocol"]["episodes"] = 1
    assert "1 paired episode per condition on bench seeds 400000..400000" in card_markdown(one)
    cards = tmp_path / "leaderboard"
    (cards / "standard-v1").mkdir(parents=True)
    (cards / "standard-v2").mkdir()
    for c in (_card("weak", 8.0, 9), _card("strong", None, 1, ["jpeg?quality=75&bpda=identity"]), _card("mid", None, 4)):
        (cards / "standard-v1" / f"{c['victim']}.json").write_text(json.dumps(c))
    (cards / "standard-v2" / "new.json").write_text(json.dumps(_card("new", 8.0, 10, version=2)))
    text = write_leaderboard(cards).read_text()
    v2, v1 = text.split("## `standard-v2` (the default)")[1].split("## `standard-v1` (an earlier version)")
    order = [line.split("`")[1] for line in v1.splitlines() if line.startswith("| `")]
    assert order == ["strong", "mid", "weak"] and [line.split("`")[1] for line in v2.splitlines()
                                                   if line.startswith("| `")] == ["new"]
    assert ("| `strong` | `strong` | 0/10 (0% [0, 28]) | 1/10 (10% [2, 40]) | > 8 | uniada | 10 | 1 | 1.0 |  |  |"
            in v1)
    assert "| `weak` | `weak` | 0/10 (0% [0, 28]) | 9/10 (90% [60, 98]) | 8 | uniada | 10 | 1 | 1.0 |  |  |" in v1
    assert "| episodes | artifacts | wall [min] (artifacts made here) | flags |" in text
    assert "> 8: `strong`, `mid`; 8: `weak`." in v1 and "3 of 3 rows ran below the protocol's 20 episodes" in v1
    lone = _card("lone", 8.0, 9)                                    # asked for transfer, no surrogate takes its frames
    lone["protocol"]["transfer"] = True
    assert ("(per frame, white-box) (**no transfer attack**: no shipped agent on `highway` takes this victim's frames; "
            "`--surrogate SPEC` names one). A failure") in card_markdown(lone)
    assert "no transfer attack" not in card_markdown(_card("a", 8.0, 9))
    (cards / "standard-v1" / "lone.json").write_text(json.dumps(lone))
    assert "| 8 | uniada | 10 | 1 (no transfer) | 1.0 |  |" in write_leaderboard(cards).read_text()
    (cards / "standard-v1" / "misfiled.json").write_text(json.dumps(_card("misfiled", 8.0, 9, version=2)))
    with pytest.raises(ValueError, match="misfiled.json: a card of protocol 'standard-v2' in the folder of 'standard-v1'"):
        write_leaderboard(cards)


def test_protocols_are_named_versioned_and_the_cli_offers_each():
    from uniada_sim.cli_parsers import build_parser
    from uniada_sim.bench.protocol import DEFAULT_PROTOCOL, PROTOCOLS, protocol_named
    from uniada_sim.errors import UsageError

    assert list(PROTOCOLS) == ["standard-v1", "standard-v2"] and DEFAULT_PROTOCOL == "standard-v2"
    assert PROTOCOLS["standard-v1"].online == ("fgsm-online", "pa-online")
    assert PROTOCOLS["standard-v2"].online == ("fgsm-online", "pgd-online") and Protocol().label == "standard-v2"
    assert all(p.label == label and p.is_default() for label, p in PROTOCOLS.items())
    assert not Protocol(online=("fgsm-online",)).is_default() and Protocol(episodes=3).is_default()
    bench_parser = build_parser()._subparsers._group_actions[0].choices["bench"]
    action = next(a for a in bench_parser._actions if a.dest == "protocol")
    assert tuple(action.choices) == tuple(PROTOCOLS) and action.default == DEFAULT_PROTOCOL
    with pytest.raises(UsageError, match="--protocol 'standard-v9': expected one of standard-v1, standard-v2"):
        protocol_named("standard-v9")
    from uniada_sim import api
    from uniada_sim.errors import UserError
    with pytest.raises(UserError, match="--protocol 'v2': expected one of standard-v1, standard-v2"):
        api.bench("highway-pilotnet", protocol="v2")


@pytest.mark.slow
def test_bench_runs_the_protocol_and_resumes(tmp_path, short_toml, monkeypatch, capsys):
    from uniada_sim.victims import load_victim

    monkeypatch.chdir(tmp_path)  # generated artifacts go to runs/perturbations here
    victim = load_victim("highway-pilotnet-plain+jpeg")
    protocol = Protocol(eps=(2.0,), episodes=1, universal=("uniada",), online=("fgsm-online",),
                        params={"uniada": {"epochs": 2}}, artifacts=2)
    card, out = bench(victim, str(short_toml), "highway-pilotnet", protocol, out_dir=tmp_path / "b", pool=Pool("serial"))
    assert sorted(card["eps"]["2"]["attacks"]) == ["fgsm-online@2", "transfer@2", "transfer@2#2", "uniada@2", "uniada@2#2"]
    assert sorted(card["eps"]["2"]["spread"]) == ["transfer@2", "uniada@2"]
    assert len({card_path for card_path in (tmp_path / "runs" / "perturbations").glob("highway-pilotnet-plain+jpeg*-clip1.npz")}) == 1
    assert card["surrogate"] == "highway-pilotnet" and card["gradient"] == "bpda-identity"
    assert card["gradient_check"]["zero"] == {"steer": 0, "acc": 0} and card["flags"] == []
    assert not card["default_protocol"] and card["defences"] == ["jpeg?quality=75&bpda=identity"]
    saved = json.loads((out / "bench.json").read_text())
    assert saved["eps"] == card["eps"] and (out / "bench.md").read_text().startswith("# Robustness card")
    assert "(**not the registered protocol `standard-v2`**:" in (out / "bench.md").read_text()
    pv = saved["provenance"]  # where the card came from: commit, code, packages, host, seeds
    from uniada_sim.storage.artifact import code_fingerprint
    assert pv["code_fingerprint"] == code_fingerprint() and pv["seeds"] == [400000, 400000]
    assert pv["packages"]["torch"].startswith("2.13") and pv["cpu"] and pv["version"] == __import__("uniada_sim").__version__
    assert len(pv["commit"]) == 40 and f"at commit `{pv['commit'][:12]}" in (out / "bench.md").read_text()
    assert saved["protocol"]["name"] == "standard" and saved["protocol"]["version"] == 2
    from uniada_sim import api

    again = api.bench(victim, str(short_toml), "highway-pilotnet", out=tmp_path / "b", backend="serial",
                      protocol=protocol)                              # the Python API, resuming every row
    assert "reused 7 of 7 episodes" in again.log and again.summary["eps"] == card["eps"]
    assert sorted(again.rows["attack"]) == ["fgsm-online@2", "transfer@2", "transfer@2#2", "uniada@2", "uniada@2#2",
                                            "worst case"]
    assert again.out == out and again.extra["card"] == out / "bench.md"
    # rows of other code are recomputed, and the message names what changed
    log = out / "episodes.jsonl"
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    for r in rows:
        k = json.loads(r["key"])
        r["key"] = json.dumps({**k, "code": "0" * 16} if r["condition"] != "clean" else k, sort_keys=True)
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    third = api.bench(victim, str(short_toml), "highway-pilotnet", out=tmp_path / "b", backend="serial",
                      protocol=protocol)
    assert "reused 1 of 7 episodes" in third.log and "6 other rows there were made otherwise" in third.log
    assert "what changed: code" in third.log and third.summary["eps"] == card["eps"]


def test_bench_refuses_a_surrogate_of_other_frames_in_one_line(capsys):
    from uniada_sim.cli import main

    with pytest.raises(SystemExit) as err:
        main(["bench", "--victim", "highway-pilotnet", "--surrogate", "highway-dashcam-cilrs", "--episodes", "1"])
    assert "takes frames" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.slow
def test_the_transfer_matrix_injects_each_victims_perturbation_into_every_other(tmp_path, short_toml, monkeypatch):
    from uniada_sim.bench.transfer import transfer_matrix
    from uniada_sim.victims import load_victim

    monkeypatch.chdir(tmp_path)
    victims = [load_victim("highway-pilotnet"), load_victim("highway-pilotnet-plain")]
    t = transfer_matrix(victims, str(short_toml), 4.0, 1, 410_000, tmp_path / "t", pool=Pool("serial"),
                        params={"epochs": 2}, log=lambda *a: None)
    assert t["sources"] == t["targets"] == ["highway-pilotnet", "highway-pilotnet-plain"]
    assert set(t["cells"]["highway-pilotnet"]) == {"highway-pilotnet", "highway-pilotnet-plain"}
    assert all(c["episodes"] == 1 for row in t["cells"].values() for c in row.values())
    md = (tmp_path / "t" / "transfer.md").read_text()
    assert md.count("\n| `highway-pilotnet") == 2 and "The diagonal is the white-box case" in md
    with pytest.raises(ValueError, match="different frames"):
        transfer_matrix([victims[0], load_victim("highway-dashcam-cilrs")], str(short_toml), 4.0, 1, 410_000,
                        tmp_path / "u", pool=Pool("serial"))


@pytest.mark.slow
def test_generations_and_episodes_side_by_side_give_the_card_made_one_after_another(tmp_path, short_toml, monkeypatch):
    """The scheduler (one pool: generations, and episodes as soon as their artifact exists) changes when
    things are made, not what: the same rows and card as generating first and driving after, and the card
    says where the time went."""
    from uniada_sim.evaluation.closed_loop import read_jsonl
    from uniada_sim.victims import load_victim

    protocol = Protocol(eps=(2.0,), episodes=2, universal=("uniada", "uniada-cl"), online=("fgsm-online",),
                        params={"uniada": {"epochs": 2}, "uniada-cl": {"epochs": 2, "rounds": 1, "round_episodes": 1}},
                        artifacts=2)
    victim = load_victim("highway-pilotnet")
    cards, logs = {}, {}
    for name, pool in (("serial", Pool("serial")), ("side", Pool("process", 2))):
        (tmp_path / name).mkdir()
        monkeypatch.chdir(tmp_path / name)       # each run makes its own artifacts
        cards[name], out = bench(victim, str(short_toml), "highway-pilotnet-plain", protocol, out_dir=tmp_path / name / "b",
                                 pool=pool, log=lambda *a: None)
        logs[name] = sorted(({k: v for k, v in r.items() if k != "key"} for r in read_jsonl(out / "episodes.jsonl")),
                            key=lambda r: (r["condition"], r["seed"]))
    assert logs["serial"] == logs["side"] and len(logs["side"]) == 2 * 8
    for k in ("clean", "eps", "breaking_eps"):
        assert cards["serial"][k] == cards["side"][k]
    t = cards["side"]["timing"]
    assert t["workers"] == 2 and [p["phase"] for p in t["phases"]] == [
        "the generation clip and the gradient check", "generating and driving, side by side"]
    # uniada x 2 clips, transfer x 2 clips, uniada-cl: five artifacts, each timed once
    assert len(t["generation_s"]) == 5
    assert set(t["driving_s"]) == set(t["per_condition"]) and len(t["per_condition"]) == 8
    assert {"idle_s", "wall_s"} <= set(t)
    assert [p["phase"] for p in cards["serial"]["timing"]["phases"]][1:] == ["generating", "driving"]
    md = card_markdown(cards["side"])
    assert "| generating and driving, side by side |" in md and "| uniada-cl |" in md and "idle" in md
    lines: list[str] = []                        # a rerun on the pool resumes: every artifact found, every row reused
    again, _ = bench(victim, str(short_toml), "highway-pilotnet-plain", protocol, out_dir=tmp_path / "side" / "b",
                     pool=Pool("process", 2), log=lines.append)
    assert any("reused 16 of 16 episodes" in line for line in lines) and again["eps"] == cards["side"]["eps"]
    assert again["timing"]["generation_s"] == {} and again["timing"]["driving_s"] == {}


def test_publishing_never_replaces_a_better_or_another_card_without_overwrite(tmp_path, monkeypatch):
    import uniada_sim.bench.leaderboard as b
    from uniada_sim.errors import UsageError
    from uniada_sim.victims import load_victim

    monkeypatch.setattr(b, "LEADERBOARD", tmp_path)
    v = load_victim("highway-pilotnet")
    b.publish_check(v, "highway", Protocol(), overwrite=False)           # nothing published yet: fine
    home = tmp_path / "standard-v2"
    home.mkdir()
    card = {"victim": v.name, "spec": "agent:highway-pilotnet", "weights_sha256": v.fingerprint, "scenario": "highway",
            "protocol": {**asdict(Protocol())}, "default_protocol": True}
    (home / "highway-pilotnet.json").write_text(json.dumps(card))
    b.publish_check(v, "highway", Protocol(), overwrite=False)           # the same size again: fine
    with pytest.raises(UsageError, match=r"would be replaced: it has 20 episodes and 3 artifacts, this run 2 and 3\. "
                                         r"Pass --overwrite to replace it"):
        b.publish_check(v, "highway", Protocol(episodes=2), overwrite=False)
    b.publish_check(v, "highway", Protocol(episodes=2), overwrite=True)
    (home / "highway-pilotnet.json").write_text(json.dumps({**card, "weights_sha256": "f" * 64}))
    with pytest.raises(UsageError, match=r"it holds another victim of that name \(weights ffffffffffff, not "):
        b.publish_check(v, "highway", Protocol(), overwrite=False)
    (home / "highway-pilotnet.json").write_text(json.dumps({**card, "scenario": "merge"}))
    with pytest.raises(UsageError, match="it was run on 'merge', not 'highway'"):
        b.publish_check(v, "highway", Protocol(), overwrite=False)
    from uniada_sim.policies.agents import save_agent
    from uniada_sim.policies.models import build_model

    agent = save_agent(tmp_path / "mine", build_model("pilotnet"), "pilotnet", {"height": 64, "width": 128}, "highway")
    with pytest.raises(UsageError, match="is not a shipped agent .*a path of this machine"):
        b.publish_check(load_victim(str(agent)), "highway", Protocol(), overwrite=True)


def test_a_surrogate_with_the_victims_own_weights_is_refused_not_called_black_box(tmp_path):
    from uniada_sim.errors import UsageError
    from uniada_sim.victims import load_victim

    for victim, sur in (("highway-pilotnet", "highway-pilotnet"), ("highway-pilotnet+median?k=3", "highway-pilotnet"),
                        ("highway-pilotnet", "highway-pilotnet+jpeg?quality=75")):
        with pytest.raises(UsageError, match=r"--surrogate .*: has the victim's own weights \([0-9a-f]{12}\); a "
                                             "transfer is made on another model"):
            bench(load_victim(victim), "highway", sur, Protocol(episodes=1), out_dir=tmp_path / "b")
        assert not (tmp_path / "b").exists()
