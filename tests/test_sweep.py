"""sweep: the grid through the real command on a tiny victim and a short scenario; the breaking eps, the
rank correlation and the seed separation."""
import csv

import pytest
import torch

from uniada_sim.cli import main
from uniada_sim.evaluation.seeds import OFFLINE_SEED
from uniada_sim.commands.sweep import breaking_eps, check_seeds, grid
from uniada_sim.policies.agents import save_agent
from uniada_sim.policies.models import build_model


@pytest.mark.slow
def test_a_small_sweep_writes_cells_frontier_and_breaking_eps_and_resumes(tmp_path, short_toml, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # generated artifacts land in ./runs/perturbations
    torch.manual_seed(0)
    agent = save_agent(tmp_path / "tiny", build_model("pilotnet").eval(), "pilotnet", {"height": 64, "width": 128},
                       "highway")
    argv = ["sweep", "--victim", str(agent), "--scenario", str(short_toml), "--methods", "uniada,noise",
            "--eps", "2,8", "--episodes", "2", "--workers", "1", "--backend", "serial", "--param", "epochs=2",
            "--out", "sw", "--artifacts", "2"]
    assert main(argv) == 0
    cells = list(csv.DictReader(open(tmp_path / "sw/sweep.csv")))
    assert [(c["method"], float(c["eps"])) for c in cells] == [("uniada", 2.0), ("uniada", 8.0), ("noise", 2.0),
                                                                 ("noise", 8.0)]
    # uniada's cells pool two artifacts from disjoint clips (2 x 2 episodes); noise is one condition
    assert [(c["artifacts"], c["episodes"]) for c in cells] == [("2", "4"), ("2", "4"), ("1", "2"), ("1", "2")]
    assert sorted((tmp_path / "runs/perturbations").glob("tiny-uniada-*-clip1.npz")) != []
    for c in cells[:2]:
        k1, k2 = map(int, c["failures"].split(";"))
        assert float(c["failure_rate"]) == (k1 + k2) / 4
    for c in cells:
        assert 0 <= float(c["failure_lo"]) <= float(c["failure_rate"]) <= float(c["failure_hi"]) <= 1
    # noise moves the victim's outputs offline; an artifact that rounds away is flagged, loudly, not reported
    assert float(cells[3]["me_joint"]) != 0.0 and not cells[3]["flag"]
    report = (tmp_path / "sw/sweep.md").read_text()
    # two epochs leave both uniada artifacts below half a level: every pixel rounds back (a deterministic
    # NO-OP on this tiny victim), so both cells are flagged and the report says so before any number
    for c in cells[:2]:
        assert c["flag"].startswith("artifact 1: NO-OP: the quantised perturbation changes no pixel (max |tau| 0.12 levels)")
        assert "artifact 2: NO-OP" in c["flag"] and "offline ME exactly 0" in c["flag"]
    assert report.count("| tiny | uniada ⚠ |") == 2 and "⚠ 2 of 4 cells carry a flag: no measurement of an attack" in report
    assert "2 artifacts per universal cell (uniada-cl: one), each from another clip of the victim's driving (seeds 50000, 75001)" in report
    assert f"| {cells[0]['failures'].replace(';', ', ')} of 2: median " in report
    assert "## Breaking eps" in report and "| tiny | uniada |" in report and "![frontier](frontier.png)" in report
    # the tiny victim fails every episode under every condition: no rank correlation exists, and the report says
    # why instead of printing one
    assert [c["failure_rate"] for c in cells] == ["1.0"] * 4
    assert ("Offline ME vs online failure rate over 4 cells: undefined: the failure rate (or the ME) is the same in "
            "every cell.") in report and "Spearman" not in report
    assert "## Reliability" in report and "- `tiny`: Gradient check on 8 frames of the victim's own driving (exact): steer zero on 0/8" in report and "⚑" not in report
    assert (tmp_path / "sw/frontier.png").stat().st_size > 10_000
    capsys.readouterr()
    assert main(argv) == 0                                         # every cell's episodes are reused
    assert "reused 14 of 14 episodes" in capsys.readouterr().out


def test_breaking_eps_is_the_smallest_eps_above_clean():
    cells = [{"eps": 1.0, "failure_lo": 0.0}, {"eps": 4.0, "failure_lo": 0.3}, {"eps": 2.0, "failure_lo": 0.2}]
    assert breaking_eps(cells, clean_hi=0.16) == 2.0
    assert breaking_eps(cells, clean_hi=0.5) is None


def test_grid_defaults_and_refusals():
    from uniada_sim.errors import UsageError

    assert grid(None, None, None, None) == (["highway-pilotnet"], ["uniada", "fgsm-online", "noise"], [2.0, 4.0, 8.0],
                                            10)
    victims, methods, eps, episodes = grid(None, None, None, None, full=True)
    assert eps == [0.5, 1.0, 2.0, 4.0, 8.0] and episodes == 50 and "deepmaneuver" in methods
    with pytest.raises(UsageError, match="--conditions 'fgsm': unknown \\['fgsm'\\]"):
        grid(None, "fgsm", None, None)                             # image-specific: use fgsm-online
    with pytest.raises(UsageError, match="--eps '2,300': expected a comma list of pixel levels"):
        grid(None, None, "2,300", None)
    with pytest.raises(UsageError, match="--eps ' , ': expected a comma list \\(leave the flag out"):
        grid(None, None, " , ", None)                              # empty: not silently the default grid
    assert grid("highway-pilotnet,highway-pilotnet", "noise,noise", None, None)[:2] == (["highway-pilotnet"], ["noise"])
    with pytest.raises(ValueError, match=rf"the offline clip: generated on seeds \[{OFFLINE_SEED}\], which are "
                                         rf"evaluation seeds here \({OFFLINE_SEED - 1}..{OFFLINE_SEED + 3}\)"):
        check_seeds(OFFLINE_SEED - 1, 5)
    check_seeds(100_000, 50)
