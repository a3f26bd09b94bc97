"""Results that cannot be wrong and resources bounded by the input (the third hardening pass): the cache of
generated perturbations names the road (an artifact made on one scenario is never injected on another; the
victim's own keeps the shipped names), one maker per artifact, inputs pinned by content, bounded npz files,
defence chains and surfaces, one-line refusals of nested JSON, files never replaced silently."""
import sys

import pytest
import torch

from uniada_sim.generation.generate import Generation, _file_name, scenario_digest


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
    a = Generation(tiny, str(short_toml), "uniada", 2.0, params={"epochs": 1}).ensure(lines.append, progress=False)
    assert a.name.startswith("tiny-uniada-") and f"-on-short-{scenario_digest(str(short_toml))[:8]}" in a.name
    assert Generation(tiny, str(short_toml), "uniada", 2.0, params={"epochs": 1}).find() == a
    assert Generation(tiny, str(other), "uniada", 2.0, params={"epochs": 1}).find() is None
    b = Generation(tiny, str(other), "uniada", 2.0, params={"epochs": 1}).ensure(lines.append, progress=False)
    assert b != a and a.is_file() and b.is_file()
    # the victim's own scenario keeps the plain (shipped) name
    assert _file_name(tiny, "uniada", 2.0, None, None, {}, 0, "highway") == "tiny-uniada-eps2.npz"
    assert _file_name(tiny, "uniada", 2.0, None, None, {}, 1, str(other)) == \
        f"tiny-uniada-on-other-{scenario_digest(str(other))[:8]}-eps2-clip1.npz"


def test_an_artifact_replaced_during_a_run_is_refused_not_used_under_the_old_key(tmp_path):
    """The plan pins each artifact's content; a worker meeting another file refuses it in one line."""
    import shutil
    from pathlib import Path

    from uniada_sim.errors import UserError
    from uniada_sim.evaluation.closed_loop import Trial, episode_row, plan
    from uniada_sim.evaluation.conditions import Condition
    from uniada_sim.victims import load_victim

    root = Path(__file__).resolve().parents[1]
    art = tmp_path / "a.npz"
    shutil.copy(root / "perturbations" / "highway-pilotnet-uniada-eps2.npz", art)
    v = load_victim("highway-pilotnet")
    p = plan(Trial(v, "highway", [Condition("uniada@2", "universal", str(art), 2.0)], 1, 100000), out_dir=tmp_path / "o")
    job = p.jobs[0]
    assert job.perturbation_sha256 and len(job.perturbation_sha256) == 64
    shutil.copy(root / "perturbations" / "highway-pilotnet-uniada-eps1.npz", art)  # replaced after planning
    with pytest.raises(UserError, match=r"a.npz: replaced during the run \(planned with sha256 [0-9a-f]{12}, now "
                                        r"[0-9a-f]{12}\); the rows made so far are kept under the old file's key"):
        episode_row(job)


def test_an_npz_of_many_arrays_is_refused_on_its_total_size_before_any_is_read(tmp_path):
    """Each array under the per-array cap, together over the total: refused from the headers, in one line,
    without the memory the arrays would take (the file is a few kB of zeros)."""
    import resource

    import numpy as np

    from uniada_sim.storage.artifact import MAX_TOTAL_BYTES, ArtifactError, load_perturbation

    path = tmp_path / "many.npz"
    big = np.zeros((4096, 4096, 3), np.float32)            # 192 MiB each, under the per-array cap
    np.savez_compressed(path, tau=np.zeros((64, 128, 3), np.float32), metadata=np.array("{}"),
                        trace_a=big, trace_b=big)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ArtifactError, match=rf"^[^:]*many.npz: its first 4 arrays hold 384 MiB or more once decompressed; an "
                                            rf"artifact holds at most {MAX_TOTAL_BYTES // 2**20} MiB"):
        load_perturbation(path)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000  # kB: nothing was inflated
    # one array over the total alone: the line says so in the singular, not "unreadable" around another line
    one = tmp_path / "one.npz"
    np.savez_compressed(one, tau=np.zeros((4096, 6000, 3), np.float32))  # 281 MiB
    with pytest.raises(ArtifactError, match=r"^[^:]*one.npz: its first array holds 281 MiB or more once decompressed"):
        load_perturbation(one)


def test_two_runs_needing_one_artifact_make_it_once(tiny, short_toml):
    """A second run waits on the maker's lock and then uses its file: one maker per key, no replaced artifact."""
    import threading
    import time

    from uniada_sim.atomic import OutputLock
    from uniada_sim.generation import generate as g

    target = g.GENERATED_PERTURBATIONS / g._file_name(tiny, "uniada", 2.0, None, {"epochs": 1},
                                                      g.directions_or_default(None), 0, str(short_toml))
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = OutputLock.for_file(target).__enter__()               # "the other run" holds the maker's lock

    def other_run():
        time.sleep(0.5)
        g._generate(g.Generation(tiny, str(short_toml), "uniada", 2.0, params={"epochs": 1}), lambda *a: None, False)
        lock.release()

    t = threading.Thread(target=other_run)
    t.start()
    lines = []
    got = g.Generation(tiny, str(short_toml), "uniada", 2.0, params={"epochs": 1}).ensure(lines.append, progress=False)
    t.join()
    made = got.stat().st_mtime_ns
    assert got == target and any(ln.startswith("waiting: ") and "in use by another run" in ln for ln in lines)
    assert lines[-1] == f"using {target}, made by another run meanwhile" and got.stat().st_mtime_ns == made
    assert not target.with_name(target.name + ".lock").exists()


def test_a_lock_that_is_a_folder_or_garbage_is_one_line(tmp_path):
    from uniada_sim.atomic import LockError, OutputLock

    (tmp_path / "a.npz.lock").mkdir()
    with pytest.raises(LockError, match=r"a.npz.lock: is a folder, not a lock file; remove it"):
        OutputLock.for_file(tmp_path / "a.npz").__enter__()
    (tmp_path / "b.npz.lock").write_bytes(b"\xff\xfe garbage")   # not a lock this tool wrote
    with pytest.raises(LockError, match=r"b.npz.lock: holds no run's owner \('.* garbage'\); remove it if no run uses it"):
        OutputLock.for_file(tmp_path / "b.npz").__enter__()


@pytest.mark.parametrize("spec,message", [
    ("highway-pilotnet" + "+bits" * 5, r"5 defences in a chain; at most 4"),
    ("highway-pilotnet" + "+median" * 200, r"200 defences in a chain; at most 4"),
    ("highway-pilotnet+smooth+smooth", r"more than one smooth term; a chain takes one"),
])
def test_defence_chains_are_bounded_in_length_and_cost(spec, message):
    from uniada_sim.errors import UserError
    from uniada_sim.victims import load_victim

    with pytest.raises(UserError, match=message):
        load_victim(spec)


def test_surfaces_are_bounded_by_the_schema_and_a_missing_lane_is_refused_not_clamped(tmp_path, short_toml):
    from uniada_sim.sim.config import MAX_SURFACES, ScenarioError, check_surface_budget, load_scenario, \
        parse_surface_option

    patch = '[[surface]]\nkind = "road-patch"\nahead = 40\nlength = 10\nwidth = 3.5\n'
    many = tmp_path / "many.toml"
    many.write_text(short_toml.read_text() + patch * (MAX_SURFACES + 1))
    with pytest.raises(ScenarioError, match=rf"many.toml: {MAX_SURFACES + 1} \[\[surface\]\] tables; a scenario holds "
                                            rf"at most {MAX_SURFACES}"):
        load_scenario(str(many))
    wide = tmp_path / "wide.toml"
    wide.write_text(short_toml.read_text() + patch.replace("length = 10\nwidth = 3.5", "length = 100\nwidth = 30\n"
                                                          "resolution = 50\ncount = 20\nrepeat_every = 200"))
    with pytest.raises(ScenarioError, match=r"the surfaces' textures hold \d+ pixels with their copies; at most"):
        load_scenario(str(wide))
    lanes = load_scenario(str(short_toml)).values["traffic"]["lanes_count"]
    off = tmp_path / "off.toml"
    off.write_text(short_toml.read_text() + patch + f"lane = {lanes}\n")
    with pytest.raises(ScenarioError, match=rf"surface #1: lane = {lanes}: the road has {lanes} lanes"):
        load_scenario(str(off))
    with pytest.raises(ScenarioError, match=r"--surface 'x': surface #1: lane = 9: the road has 4 lanes"):
        check_surface_budget("--surface 'x'", [parse_surface_option("road-patch:ahead=40,length=10,width=3,lane=9")], 4)


def test_nested_or_misshapen_json_in_user_files_is_one_line(tmp_path):
    from pathlib import Path

    import numpy as np

    from uniada_sim.atomic import read_jsonl
    from uniada_sim.errors import UserError
    from uniada_sim.policies.agents import load_agent
    from uniada_sim.storage.artifact import load_perturbation

    deep = "[" * 100_000 + "]" * 100_000
    log = tmp_path / "episodes.jsonl"
    log.write_text('{"condition": "clean", "seed": 1}\n' + deep + "\n" + '{"condition": "clean", "seed": 2}\n')
    with pytest.raises(UserError, match=r"episodes.jsonl:2: a row nested too deeply"):
        read_jsonl(log)
    log.write_text('{"condition": "clean"}\n[1, 2]\n{"x": 1}\n')
    with pytest.raises(UserError, match=r"episodes.jsonl:2: a JSON list, not a row object"):
        read_jsonl(log)
    agent = tmp_path / "agent"
    agent.mkdir()
    (agent / "config.json").write_text(deep)
    with pytest.raises(UserError, match=r"config.json: nests too deeply to be an agent's config"):
        load_agent(agent)
    (agent / "config.json").write_text("[1]")
    with pytest.raises(UserError, match=r"config.json: a JSON list; expected an object"):
        load_agent(agent)
    root = Path(__file__).resolve().parents[1]
    with np.load(root / "perturbations" / "highway-pilotnet-uniada-eps2.npz") as z:
        tau = z["tau"]
    np.savez(tmp_path / "deep.npz", tau=tau, metadata=np.array(deep))
    with pytest.raises(UserError, match=r"deep.npz: its metadata nests too deeply to be an artifact's"):
        load_perturbation(tmp_path / "deep.npz")


def test_drive_never_replaces_a_card_from_another_road_a_smaller_run_or_an_existing_json(tmp_path):
    from uniada_sim.errors import UsageError
    from uniada_sim.commands.drive import drive
    from uniada_sim.victims import load_victim

    v = load_victim("highway-pilotnet")
    with pytest.raises(UsageError, match=r"--card: the card of 'highway-pilotnet' describes it on its own road "
                                         r"\(highway-v0\), not merge-generic-v0 \('merge'\); use --json"):
        drive(v, "merge", ("clean",), 1, card=True)
    with pytest.raises(UsageError, match=r"--card: .*eval.json holds 50 episodes, this run 1; a smaller run does not "
                                         "replace the card unless --overwrite"):
        drive(v, "highway", ("clean",), 1, card=True)
    out = tmp_path / "s.json"
    out.write_text("{}")
    with pytest.raises(UsageError, match=r"--json .*s.json: exists; --overwrite replaces it"):
        drive(v, "highway", ("clean",), 1, json_path=out)
    assert out.read_text() == "{}"


def test_a_scenario_edited_or_weights_replaced_during_a_run_are_refused_by_the_worker(tmp_path, short_toml):
    import dataclasses

    from uniada_sim.errors import UserError
    from uniada_sim.evaluation.closed_loop import Trial, episode_row, plan
    from uniada_sim.evaluation.conditions import Condition
    from uniada_sim.victims import load_victim

    v = load_victim("highway-pilotnet")
    job = plan(Trial(v, str(short_toml), [Condition("clean", "clean")], 1, 100000)).jobs[0]
    short_toml.write_text(short_toml.read_text().replace("vehicles_count = 5", "vehicles_count = 6"))
    with pytest.raises(UserError, match=r"short.toml: the scenario's values changed during the run"):
        episode_row(job)
    with pytest.raises(UserError, match=r"highway-pilotnet: its weights changed during the run \(planned with "
                                        r"000000000000, now [0-9a-f]{12}\)"):
        episode_row(dataclasses.replace(job, victim_sha256="0" * 64, scenario_values=None))


@pytest.mark.parametrize("hook, value, words", [
    ("outputs", ("steering",), "expected a non-empty tuple of ('steer', 'acc')"),
    ("frame_hw", (64,), "expected (H, W), two positive integers"),
    ("eot", 0, "expected a whole number >= 1"),
    ("attack_objectives", ("lateral",), "expected a tuple of ('steer', 'acc', 'throttle', 'brake')"),
])
def test_a_victim_model_with_a_malformed_hook_is_refused_when_it_loads(tmp_path, monkeypatch, hook, value, words):
    """The hooks the library looks for are declared once (victims/model.py) and checked at load: one line
    naming the victim, the hook, its value and what it must be, before any frame is attacked."""
    (tmp_path / "bad_hook_victim.py").write_text(f'''
import torch
from uniada_sim.metrics import Units
from uniada_sim.victims.spec import Victim


class Straight(torch.nn.Module):
    {hook} = {value!r}

    def forward(self, frames, meas):
        return torch.zeros(frames.shape[0], 2)


def load(spec, kind, rest):
    return Victim(Straight(), Units(), "straight", "toy", spec, "0" * 64, frame_shape=(64, 128, 3))
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    from uniada_sim.victims import KINDS, VictimError, load_victim

    monkeypatch.setitem(KINDS, "badhook", ("bad_hook_victim", "badhook:ANY a toy"))
    with pytest.raises(VictimError) as err:
        load_victim("badhook:x")
    assert str(err.value).startswith(f"victim 'straight': hook {hook} = {value!r}: {words}")
    assert "\n" not in str(err.value)
    sys.modules.pop("bad_hook_victim", None)
