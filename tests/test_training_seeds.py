"""Training-seed variance: where each seed's agent lives, the spread of breaking eps, the leaderboard section."""
import json
from pathlib import Path

import pytest

from uniada_sim.bench import training_seeds as ts
from uniada_sim.bench.leaderboard import write_leaderboard


def test_seed_zero_is_the_shipped_agent_and_other_seeds_live_under_agents_seeds():
    agents = Path("/x/agents")
    assert ts.agent_folder(agents, "plain", 0) == agents / "highway-pilotnet-plain"
    assert ts.agent_folder(agents, "uat", 2) == agents / "seeds" / "highway-pilotnet-uat-seed2"
    assert ts.train_command("uat", 2) == ("uniada-sim train --scenario highway --arch pilotnet --out "
                                          "agents/seeds/highway-pilotnet-uat-seed2 --aug-noise 0.0 --adv-eps 2.0 "
                                          "--expert-lane-changes false --seed 2 --data-seed 2000")
    assert ts.train_command("noise-augmented", 0).endswith("--out agents/highway-pilotnet --expert-lane-changes false")
    with pytest.raises(ValueError, match="rung 'dense': expected one of"):
        ts.agent_folder(agents, "dense", 1)
    with pytest.raises(ValueError, match="training seed -1: expected an integer >= 0"):
        ts.agent_folder(agents, "plain", -1)


def test_the_shipped_rungs_were_trained_with_the_recipe_the_module_names():
    """Seed 0 of each rung is the shipped agent: its config holds the flags RUNGS gives the other seeds."""
    from uniada_sim.policies.agents import agents_dir

    for rung, (name, extra) in ts.RUNGS.items():
        tc = json.loads((agents_dir() / name / "config.json").read_text())["train_config"]
        lane_changes = tc["expert"]["lane_changes"] if "expert" in tc else tc["expert_lane_changes"]  # older key
        assert tc["seed"] == 0 and tc["data_seed"] == 0 and lane_changes is False, name
        assert tc["aug_noise"] == (0.0 if "--aug-noise 0.0" in extra else 12.0), name
        assert tc.get("adv_eps", 0.0) == (2.0 if "--adv-eps 2.0" in extra else 0.0), name


def test_spread_ranks_an_unbroken_seed_above_every_eps():
    assert ts.spread([4.0, 2.0, 8.0]) == {"median": 4.0, "min": 2.0, "max": 8.0, "seeds": 3, "unbroken": 0}
    assert ts.spread([8.0, None, 4.0]) == {"median": 8.0, "min": 4.0, "max": None, "seeds": 3, "unbroken": 1}
    assert ts.spread([2.0, 4.0])["median"] == 3.0 and ts.spread([2.0, None])["median"] is None
    assert ts.fmt_eps(None, 8) == "> 8" and ts.fmt_eps(4.0, 8) == "4"
    with pytest.raises(ValueError, match="no breaking eps"):
        ts.spread([])


def _seed(agent, fails, be):
    return {"agent": agent, "clean": {"failures": 0, "episodes": 10, "stalls": 0}, "breaking_eps": be,
            "eps": {e: {"failures": k, "episodes": 10} for e, k in zip(("2", "4", "8"), fails)}}


def test_the_leaderboard_gains_a_training_seed_section_and_skips_the_file_as_a_card(tmp_path):
    doc = {"protocol": {"conditions": ["uniada"], "eps": [2.0, 4.0, 8.0], "episodes": 10, "seed": 100000},
           "rungs": [ts.rung_rows("uat", {0: _seed("highway-pilotnet-uat", (0, 0, 7), 8.0),
                                          1: _seed("seeds/highway-pilotnet-uat-seed1", (0, 3, 5), None),
                                          2: _seed("seeds/highway-pilotnet-uat-seed2", (0, 9, 10), 4.0)})]}
    cards = tmp_path / "leaderboard"
    cards.mkdir()
    (cards / ts.FILE).write_text(json.dumps(doc))
    text = write_leaderboard(cards).read_text()
    assert "## Training seeds" in text and "--eps 2,4,8 --episodes 10 --seed 100000" in text
    assert "| uat | 8 [4, > 8] | 0 (`highway-pilotnet-uat`) | 0/10 | 0/10 | 0/10 | 7/10 | 8 |" in text
    assert "|  |  | 1 (`seeds/highway-pilotnet-uat-seed1`) | 0/10 | 0/10 | 3/10 | 5/10 | > 8 |" in text
    assert not [line for line in text.splitlines() if line.startswith("| `")]  # no card row from the seeds file


def test_the_replicas_readme_lists_each_non_shipped_seed_with_its_command():
    seed = lambda s, stalls: {**_seed(f"seeds/highway-pilotnet-plain-seed{s}", (9, 10, 10), 2.0),
                              "train_command": ts.train_command("plain", s),
                              "clean": {"failures": 1, "episodes": 10, "stalls": stalls}}
    doc = {"protocol": {"conditions": ["uniada"], "eps": [2.0, 4.0, 8.0], "episodes": 10, "seed": 100000},
           "rungs": [ts.rung_rows("plain", {0: seed(0, 0), 1: seed(1, 2), 2: seed(2, None)})]}
    text = ts.seeds_readme(doc)
    assert "seeds 100000..100009" in text and "| `highway-pilotnet-plain-seed0`" not in text
    assert ("| `highway-pilotnet-plain-seed1` | plain | 1 | `uniada-sim train --scenario highway --arch pilotnet --out "
            "agents/seeds/highway-pilotnet-plain-seed1 --aug-noise 0.0 --expert-lane-changes false --seed 1 "
            "--data-seed 1000` | 1/10 (2) |") in text
    assert text.rstrip().endswith("| 1/10 (?) |")  # stalls unknown, not zero


def test_the_replicas_clean_bar_on_two_ranges_goes_into_the_doc_and_the_readme(tmp_path):
    seed = lambda s: {**_seed(f"seeds/highway-pilotnet-uat-seed{s}", (0, 0, 9), 8.0),
                      "train_command": ts.train_command("uat", s)}
    doc = {"protocol": {"conditions": ["uniada"], "eps": [2.0, 4.0, 8.0], "episodes": 10, "seed": 100000},
           "rungs": [ts.rung_rows("uat", {0: seed(0), 1: seed(1)})]}
    agents = tmp_path / "agents"

    def drive(name, first, failures, stalls):
        (tmp_path / f"{name}-{first}.json").write_text(json.dumps({"agent": name, "seed": first, "episodes": 50,
            "summary": {"clean": {"episodes": 50, "failure_rate": failures / 50, "stalls": stalls,
                                  "mean_distance_m": 801.234}}}))

    drive("highway-pilotnet-uat-seed1", 100000, 1, 0)
    missing = ts.add_clean_bar(doc, tmp_path, agents)             # the second range is not driven yet
    assert missing == [f"uniada-sim drive --agent {agents}/seeds/highway-pilotnet-uat-seed1 --conditions clean "
                       f"--episodes 50 --seed 420000 --json {tmp_path}/highway-pilotnet-uat-seed1-420000.json"]
    assert "clean_ranges" not in doc["rungs"][0]["seeds"][1]
    assert "## The clean bar" not in ts.seeds_readme(doc)                 # no replica has both ranges yet
    drive("highway-pilotnet-uat-seed1", 420000, 2, 1)                # 3 of 50 with the stall: over the bar of 2
    assert ts.add_clean_bar(doc, tmp_path, agents) == []           # seed 0 is the shipped agent: its card has both
    assert [c["bar"] for c in doc["rungs"][0]["seeds"][1]["clean_ranges"]] == ["meets the bar", "**misses the bar**"]
    text = ts.seeds_readme(doc)
    assert "## The clean bar on two seed ranges" in text and "at most 2 of 50 clean episodes fail" in text
    assert "| `highway-pilotnet-uat-seed1` | 100000..100049 | 1/50 | 0 | 801.2 | meets the bar |" in text
    assert "| `highway-pilotnet-uat-seed1` | 420000..420049 | 2/50 | 1 | 801.2 | **misses the bar** |" in text
    assert "Not yet driven on both ranges" not in text
    (tmp_path / "highway-pilotnet-uat-seed1-420000.json").write_text(json.dumps({"seed": 420000, "summary": {}}))
    with pytest.raises(ValueError, match="highway-pilotnet-uat-seed1-420000.json: expected drive --json with a clean"):
        ts.add_clean_bar(doc, tmp_path, agents)
    drive("highway-pilotnet-uat", 420000, 0, 0)                     # the shipped agent's drive under the replica's name
    (tmp_path / "highway-pilotnet-uat-420000.json").rename(tmp_path / "highway-pilotnet-uat-seed1-420000.json")
    with pytest.raises(ValueError, match="drives 'highway-pilotnet-uat', not the replica 'highway-pilotnet-uat-seed1'"):
        ts.add_clean_bar(doc, tmp_path, agents)
    one = {"agent": "highway-pilotnet-uat-seed1", "seed": 420000, "episodes": 1,
           "summary": {"clean": {"episodes": 1, "failure_rate": 0.0, "stalls": 0, "mean_distance_m": 800.0}}}
    (tmp_path / "highway-pilotnet-uat-seed1-420000.json").write_text(json.dumps(one))
    with pytest.raises(ValueError, match="1 episodes; the clean bar takes 50 on each range"):
        ts.add_clean_bar(doc, tmp_path, agents)


def test_the_script_refuses_bad_seeds_and_missing_replicas_in_one_line(tmp_path, monkeypatch):
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import training_seeds as script

    for argv, msg in ((["--seeds", "1,1"], "--seeds '1,1': expected a comma list of distinct integers >= 0"),
                      (["--eps", "0"], "--eps '0' / --episodes 10 / --workers"),
                      (["--seeds", "7"], "no agent folder for plain seed 7, noise-augmented seed 7, uat seed 7; "
                                         "pass --train to train them")):
        with pytest.raises(SystemExit, match=msg.replace("(", r"\(").replace("[", r"\[")):
            script.main(argv + ["--out", str(tmp_path)])
    monkeypatch.setenv("UNIADA_SIM_AGENTS", str(tmp_path))  # no shipped agents there: seed 0 is never trained
    with pytest.raises(SystemExit, match="no agent folder for plain seed 0.*seed 0 is the shipped agent"):
        script.main(["--seeds", "0", "--train", "--out", str(tmp_path)])


def test_every_replica_loads_and_was_trained_by_its_rung_recipe_with_its_seed():
    """The shipped replicas (seeds 1 and 2 of each rung): weights verified by load_agent, and the stored training
    config differs from the shipped rung's only by the seeds and the folder."""
    from uniada_sim.policies.agents import agents_dir, load_agent

    agents = agents_dir()
    for rung, (name, _) in ts.RUNGS.items():
        shipped = json.loads((agents / name / "config.json").read_text())["train_config"]
        for seed in (1, 2):
            folder = ts.agent_folder(agents, rung, seed)
            agent = load_agent(folder)  # raises on a tampered or mismatched file
            tc = agent.config["train_config"]
            assert (tc["seed"], tc["data_seed"], tc["out"]) == (seed, 1000 * seed, f"agents/seeds/{folder.name}")
            same = {k for k in shipped if k in tc and k not in ("seed", "data_seed", "out", "workers")}
            assert {k: tc[k] for k in same} == {k: shipped[k] for k in same}, folder.name
            assert ts.train_command(rung, seed).split("--out ")[1].startswith(f"agents/seeds/{folder.name} ")
