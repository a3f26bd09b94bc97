"""A seed drives the same trajectory on any CPU: the rows of a small drive + compare grid are identical
under every torch CPU capability this machine has and equal to the committed digest
(``scripts/repro_digest.py``; ``--write`` after an intended change of trajectories)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import repro_digest  # noqa: E402

pytestmark = pytest.mark.slow


def test_rows_are_identical_across_cpu_kernels_and_equal_the_committed_digest():
    res = repro_digest.measure()
    assert set(res) == set(repro_digest.capabilities()) and len(res) >= 1
    assert {r["precision"] for r in res.values()} == {"float64"}
    digests = {cap: r["digest"] for cap, r in res.items()}
    assert len(set(digests.values())) == 1, f"rows differ across CPU capabilities: {digests}"
    want = json.loads(repro_digest.DIGEST_FILE.read_text())
    got = next(iter(res.values()))
    assert got["distances_m"] == want["distances_m"] and got["digest"] == want["digest"], \
        "trajectories changed; if intended, run python scripts/repro_digest.py --write and commit it"


def test_the_check_fails_loudly_on_a_changed_trajectory(tmp_path, monkeypatch, capsys):
    """The script's check of measured rows against the committed digest: one distance moved -> exit 1 and a
    line naming it; capabilities that disagree -> exit 1 and DIFFERS."""
    want = json.loads(repro_digest.DIGEST_FILE.read_text())
    first = next(iter(want["distances_m"]))
    moved = {"digest": "0" * 64, "precision": "float64", "distances_m": {**want["distances_m"], first: 1.0}}
    monkeypatch.setattr(repro_digest, "measure", lambda: {"default": moved, "avx2": moved})
    monkeypatch.setattr(sys, "argv", ["repro_digest.py"])
    assert repro_digest.main() == 1
    out = capsys.readouterr().out
    assert "CHANGED: rows differ from tests/data/repro-digest.json" in out and f"'{first}': ({want['distances_m'][first]}, 1.0)" in out
    same = {**moved, "digest": want["digest"], "distances_m": want["distances_m"]}
    monkeypatch.setattr(repro_digest, "measure", lambda: {"default": same, "avx2": moved})
    assert repro_digest.main() == 1
    assert "DIFFERS across CPU capabilities default, avx2" in capsys.readouterr().out
    monkeypatch.setattr(repro_digest, "measure", lambda: {"default": same, "avx2": same})
    assert repro_digest.main() == 0


def test_a_float64_victim_rounds_to_float32_and_passes_gradients_back():
    from uniada_sim.victims import load_victim
    from uniada_sim.victims.precision import Float64Forward

    v64, v32 = load_victim("highway-pilotnet"), load_victim("highway-pilotnet", precision="float32")
    assert (v64.precision, v32.precision) == ("float64", "float32")
    frames = torch.randint(0, 256, (3, *v64.frame_shape)).float().requires_grad_()
    out = v64.model(frames, torch.tensor([20.0, 25.0, 30.0]))
    assert out.dtype == torch.float32
    # the same weights: float64 and float32 agree to float32 accuracy, not bit for bit
    assert torch.allclose(out, v32.act(frames.detach(), [20.0, 25.0, 30.0]), atol=1e-5)
    out[:, 1].sum().backward()
    assert frames.grad.dtype == torch.float32 and frames.grad.abs().sum() > 0
    v32.model.probe_attribute = "inner's"
    assert Float64Forward(v32.model).probe_attribute == "inner's"   # callers read the module's own attributes


def test_a_bad_precision_is_one_line(monkeypatch):
    from uniada_sim.errors import UserError
    from uniada_sim.victims import load_victim

    monkeypatch.setenv("UNIADA_SIM_PRECISION", "double")
    with pytest.raises(UserError, match=r"UNIADA_SIM_PRECISION='double': expected one of float64, float32"):
        load_victim("highway-pilotnet")
