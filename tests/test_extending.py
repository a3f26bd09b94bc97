"""The "Extending" recipes (docs/extending.md), each run through the real command with a toy extension.

Each extension is one new file plus at most one registry line: here the file is the test's own code
and the registry line is a ``monkeypatch.setitem`` on the same registry the package reads.
"""
import json
import sys

import numpy as np
import pytest
import torch

from uniada_sim.cli import main


@pytest.fixture
def recording(short_recording):
    return short_recording


def test_a_toy_attack_is_one_module_and_one_registry_entry(recording, tmp_path, monkeypatch):
    (tmp_path / "toy_attack.py").write_text('''
import torch

from uniada_sim.attacks.base import Attack


class ShiftRight(Attack):
    """Toy: a universal, constant +eps image (paper: none; distance L-inf; arguments: eps)."""
    name = "shift-right"
    universal = True

    def _run(self, frames, speeds, progress):
        return torch.full(frames.shape[1:], float(self.eps)), {}
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    from uniada_sim.attacks import KINDS, Kind
    from uniada_sim.storage.artifact import load_perturbation

    monkeypatch.setitem(KINDS, "shift-right", Kind("toy_attack", "ShiftRight", True, False, "a toy"))  # the line
    out = tmp_path / "toy.npz"
    assert main(["attack", "--victim", "highway-pilotnet", "--recording", str(recording), "--method", "shift-right",
                 "--eps", "3", "--clip-len", "8", "--out", str(out)]) == 0
    pert = load_perturbation(out)
    assert pert.universal and np.allclose(pert.tau, 3.0) and pert.metadata["method"] == "shift-right"
    assert pert.metadata["injection"]["max_abs_over_eps"] == pytest.approx(1.0)
    sys.modules.pop("toy_attack", None)


def test_a_toy_victim_is_one_module_and_one_registry_entry(tmp_path, monkeypatch, short_toml):
    module = tmp_path / "toy_victim.py"
    module.write_text('''
import torch
from uniada_sim.metrics import Units
from uniada_sim.victims.spec import Victim, weights_fingerprint


class KeepLane(torch.nn.Module):
    """Steers towards the brighter half of the frame, never accelerates."""
    def forward(self, frames, meas):
        top, bottom = frames[:, : frames.shape[1] // 2].mean((1, 2, 3)), frames[:, frames.shape[1] // 2:].mean((1, 2, 3))
        return torch.stack([torch.zeros_like(top), torch.tanh((bottom - top) / 50.0)], 1)


def load(spec, kind, rest):
    model = KeepLane()
    return Victim(model.eval(), Units(), "keep-lane", "toy keep-lane victim", spec, weights_fingerprint(model)
                  if list(model.state_dict()) else "0" * 64, frame_shape=(64, 128, 3))
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    from uniada_sim.victims import KINDS

    monkeypatch.setitem(KINDS, "toy", ("toy_victim", "toy:ANY a toy victim"))    # the registry line
    out = tmp_path / "d.json"
    assert main(["drive", "--victim", "toy:x", "--scenario", str(short_toml), "--episodes", "1", "--workers", "1",
                 "--conditions", "clean", "--backend", "serial", "--json", str(out)]) == 0
    summary = json.loads(out.read_text())["summary"]["clean"]
    assert summary["episodes"] == 1 and summary["mean_distance_m"] > 0
    sys.modules.pop("toy_victim", None)


def test_a_toy_defence_is_one_module_and_one_registry_entry(recording, tmp_path, monkeypatch, capsys):
    (tmp_path / "toy_defence.py").write_text('''
from uniada_sim.defences.base import Defence, bpda
from uniada_sim.defences.options import Option


class Posterise(Defence):
    """Toy: every level rounded to a multiple of ``step`` (BPDA identity for the rounding)."""
    name = "posterise"
    OPTIONS = {"step": Option(int, 16, 2, 128)}

    @property
    def gradient(self):
        return "bpda-identity"

    def transform(self, frames):
        s = self.options["step"]
        return bpda(frames, (frames.detach() / s).round() * s, "identity")


DEFENCE = Posterise
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    from uniada_sim.defences import DEFENCES

    monkeypatch.setitem(DEFENCES, "posterise", ("toy_defence", "+posterise[?step=16] a toy"))   # the registry line
    out = tmp_path / "toy.npz"
    assert main(["attack", "--victim", "highway-pilotnet+posterise?step=32", "--recording", str(recording),
                 "--method", "fgsm", "--eps", "4", "--clip-len", "8", "--out", str(out)]) == 0
    from uniada_sim.storage.artifact import load_perturbation

    meta = load_perturbation(out).metadata
    assert "Defences: `posterise?step=32`; attacks take gradients by bpda-identity" in capsys.readouterr().out
    assert meta["agent"] == "highway-pilotnet+posterise" and meta["victim_spec"].endswith("+posterise?step=32")
    sys.modules.pop("toy_defence", None)


def test_a_toy_dataset_format_is_one_loader_and_one_registry_entry(tmp_path, monkeypatch):
    (tmp_path / "toy_format.py").write_text('''
import numpy as np

from uniada_sim.storage.clip import Clip


def load_npy(path):
    return Clip(name=path.name, source=f"npy:{path}", frames=np.load(path / "frames.npy"), note="toy, no labels")
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    from uniada_sim.storage.datasets import KINDS, Kind

    folder = tmp_path / "clip"
    folder.mkdir()
    rng = np.random.default_rng(0)
    np.save(folder / "frames.npy", rng.integers(0, 256, (6, 88, 200, 3), dtype=np.uint8))
    monkeypatch.setitem(KINDS, "npy", Kind("toy_format", "load_npy"))              # the registry line
    out_dir = tmp_path / "off"
    assert main(["offline", "--dataset", f"npy:{folder}", "--victim", "cilrs:random", "--methods", "fgsm",
                 "--runs", "1", "--out", str(out_dir)]) == 0
    (row,) = [json.loads(x) for x in (out_dir / "rows.jsonl").read_text().splitlines()]
    assert row["method"] == "fgsm" and row["clip"] == "clip" and row["max_abs_over_eps"] == pytest.approx(1.0)
    assert "up to 6 frames" in (out_dir / "offline_report.md").read_text()
    sys.modules.pop("toy_format", None)


def test_a_toy_scenario_is_one_toml_file(tmp_path, short_toml):
    toy = tmp_path / "two-lanes.toml"
    toy.write_text(short_toml.read_text().replace("lanes_count = 3", "lanes_count = 2"))
    out = tmp_path / "two.h5"
    assert main(["record", "--scenario", str(toy), "--episodes", "1", "--out", str(out)]) == 0
    from uniada_sim.storage.recording import Recording

    rec = Recording(out)
    assert len(rec) == 1 and rec.complete and "lanes_count = 2" in rec.attrs["scenario_toml"]


def test_a_toy_closed_loop_metric_is_one_module_and_one_registry_entry(tmp_path, monkeypatch, short_toml, capsys):
    (tmp_path / "toy_metric.py").write_text('''
import numpy as np


def top_speed(ep, frequency, units):
    """The fastest the ego drove in the episode [m/s]."""
    return {"top_speed_ms": float(np.max(ep.speeds))}
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    from uniada_sim.evaluation.episode_metrics import KINDS, Kind

    monkeypatch.setitem(KINDS, "top-speed", Kind("toy_metric", "top_speed", ("top_speed_ms",), "top speed [m/s]"))
    out = tmp_path / "d.json"
    assert main(["drive", "--victim", "highway-pilotnet", "--scenario", str(short_toml), "--episodes", "2",
                 "--conditions", "clean", "--backend", "serial", "--metric", "top-speed", "--json", str(out)]) == 0
    mean, lo, hi = json.loads(out.read_text())["summary"]["clean"]["top_speed_ms"]
    assert 5 < mean < 45 and 0 <= lo <= mean <= hi                     # m/s on a highway, an interval over 2
    printed = capsys.readouterr().out
    assert "| condition | top_speed_ms (top-speed) |" in printed and "top-speed: top speed [m/s]" in printed
    sys.modules.pop("toy_metric", None)


def test_a_toy_bench_protocol_is_one_registry_entry(tmp_path, monkeypatch, short_toml):
    """A protocol is one entry of PROTOCOLS: ``bench --protocol`` offers it, the card records its name and
    version, and the ensemble is what the entry says (here clean, the expert and fgsm-online at eps 2)."""
    from uniada_sim.bench.protocol import PROTOCOLS, Protocol

    monkeypatch.setitem(PROTOCOLS, "tiny-v1", Protocol(name="tiny", version=1, eps=(2.0,), episodes=1, universal=(),
                                                       online=("fgsm-online",), transfer=False))  # the line
    out = tmp_path / "b"
    assert main(["bench", "--victim", "highway-pilotnet", "--scenario", str(short_toml), "--protocol", "tiny-v1",
                 "--episodes", "1", "--backend", "serial", "--out", str(out)]) == 0
    card = json.loads((out / "bench.json").read_text())
    assert (card["protocol"]["name"], card["protocol"]["version"], card["protocol_label"]) == ("tiny", 1, "tiny-v1")
    assert card["default_protocol"] and list(card["eps"]) == ["2"]
    assert sorted(card["eps"]["2"]["attacks"]) == ["fgsm-online@2"]
    assert "protocol `tiny-v1`" in (out / "bench.md").read_text()


def test_a_toy_online_attack_mode_is_one_registry_entry(recording, tmp_path, monkeypatch, short_toml):
    """An online mode is one entry of ONLINE_ATTACKS over a frame attack (here a toy one, itself one file plus
    its KINDS line): ``compare --conditions`` accepts it, it runs on every frame, the report names its goal."""
    (tmp_path / "toy_frame_attack.py").write_text('''
import torch

from uniada_sim.attacks.base import Attack


class BrightenEachFrame(Attack):
    """Toy: +eps on every pixel of each frame (paper: none; distance L-inf; arguments: eps)."""
    name = "brighten"
    universal = False

    def _run(self, frames, speeds, progress):
        return torch.full(frames.shape, float(self.eps)), {}
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    from uniada_sim.attacks import KINDS, Kind
    from uniada_sim.evaluation.conditions import GOALS, MODES, ONLINE, ONLINE_ATTACKS, OnlineAttack

    monkeypatch.setitem(KINDS, "brighten", Kind("toy_frame_attack", "BrightenEachFrame", False, False, "a toy"))
    monkeypatch.setitem(ONLINE_ATTACKS, "brighten-online", OnlineAttack("brighten", None, "+eps on each frame"))  # the line
    assert "brighten-online" in MODES and ONLINE["brighten-online"] == "brighten-online"
    assert GOALS["brighten-online"] == "+eps on each frame"
    out = tmp_path / "c"
    assert main(["compare", "--victim", "highway-pilotnet", "--scenario", str(short_toml), "--conditions",
                 "brighten-online", "--eps", "3", "--episodes", "1", "--backend", "serial", "--out", str(out)]) == 0
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["condition"] for r in rows) == ["brighten-online", "clean"]
    attacked = next(r for r in rows if r["condition"] == "brighten-online")
    assert attacked["online_me_steer_deg"] != 0.0            # +3 levels on every frame moves the victim
    assert "brighten-online — +eps on each frame" in (out / "report.md").read_text()
    sys.modules.pop("toy_frame_attack", None)
