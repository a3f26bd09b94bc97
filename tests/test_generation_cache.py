"""The cache of generated perturbations names the road they were made on: an artifact made from driving one
scenario is never injected on another (or on the same name with other values), and the victim's own scenario
keeps the shipped names."""
import pytest
import torch

from uniada_sim.evaluation.generate import Generation, _file_name, ensure_perturbation, scenario_digest


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    from uniada_sim.policies.agents import save_agent
    from uniada_sim.policies.models import build_model
    from uniada_sim.victims import load_victim

    monkeypatch.chdir(tmp_path)  # generated artifacts land in ./runs/perturbations
    torch.manual_seed(0)
    return load_victim(str(save_agent(tmp_path / "tiny", build_model("pilotnet").eval(), "pilotnet",
                                      {"height": 64, "width": 128}, "highway")))


def test_an_artifact_made_on_one_road_is_not_found_for_another(tiny, short_toml, tmp_path):
    other = tmp_path / "other.toml"
    other.write_text(short_toml.read_text().replace("vehicles_count = 5", "vehicles_count = 6"))
    assert scenario_digest(str(short_toml)) != scenario_digest(str(other))
    lines = []
    a = ensure_perturbation(tiny, str(short_toml), "uniada", 2.0, params={"epochs": 1}, log=lines.append,
                            progress=False)
    assert a.name.startswith("tiny-uniada-") and f"-on-short-{scenario_digest(str(short_toml))[:8]}" in a.name
    assert Generation(tiny, str(short_toml), "uniada", 2.0, params={"epochs": 1}).find() == a
    assert Generation(tiny, str(other), "uniada", 2.0, params={"epochs": 1}).find() is None
    b = ensure_perturbation(tiny, str(other), "uniada", 2.0, params={"epochs": 1}, log=lines.append, progress=False)
    assert b != a and a.is_file() and b.is_file()
    # the victim's own scenario keeps the plain (shipped) name
    assert _file_name(tiny, "uniada", 2.0, None, None, {}, 0, "highway") == "tiny-uniada-eps2.npz"
    assert _file_name(tiny, "uniada", 2.0, None, None, {}, 1, str(other)) == \
        f"tiny-uniada-on-other-{scenario_digest(str(other))[:8]}-eps2-clip1.npz"
