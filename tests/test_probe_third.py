"""A stranger's third probe: hostile or careless input through the real command line and uniada_sim.api.

The rule every case checks: the command (or the API call) fails with ONE line that names the file, field
or flag, the value and what is expected, before any long work; no Python traceback; a non-zero exit (2 for
argparse, 1 otherwise); nothing outside the scratch folder created or changed. Expectations are written as
the line a demanding user should read, not as what the tool prints today.

None of these cases is in tests/test_bad_inputs.py or tests/test_inputs.py. A few mirror library-level
checks of other test files (test_generation_cache.py: a deep config.json, a 200-term defence chain) through
the command line, because the brief names them.
"""
from __future__ import annotations

import glob
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from uniada_sim.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
AGENT = str(ROOT / "agents" / "highway-pilotnet")
PERT = ROOT / "perturbations" / "highway-pilotnet-uniada-eps2.npz"
SHORT = "{tmp}/short.toml"
LONG_IN = "a" * 300 + ".h5"      # a file name over the 255 bytes a Linux file system takes
LONG_OUT = "b" * 300 + ".npz"
NON_UTF8 = "r\udcff.h5"          # the file name b"r\xff.h5" (os.fsdecode's surrogate escape)
TIMEOUT_S = 60                   # the host is busy: a refusal takes seconds, anything longer is work

DRIVE = ["drive", "--scenario", SHORT, "--episodes", "1", "--conditions", "clean"]
COMPARE = ["compare", "--victim", AGENT, "--scenario", SHORT, "--episodes", "1", "--conditions", "noise"]
# world options are parsed before the conditions are built; the broken --perturbation then stops the run,
# so an option accepted by mistake ends in seconds instead of a world-texture generation
WORLD = ["compare", "--victim", AGENT, "--scenario", SHORT, "--episodes", "1", "--conditions", "world",
         "--perturbation", "{tmp}/trunc.npz", "--out", "{tmp}/w"]
# the broken recording stops an attack whose --param was accepted by mistake
ATTACK = ["attack", "--agent", AGENT, "--recording", "{tmp}/broken.h5", "--out", "{tmp}/x.npz"]


def P(argv, *fragments, id):
    return pytest.param(argv, fragments, id=id)


CLI_CASES = [
    # -- bad files: agent folders -------------------------------------------------------------------------------
    P(["drive", "--victim", "{tmp}/a-deep", *DRIVE[1:]], "a-deep/config.json", "nest", id="agent-config-100000-nested-lists"),
    P(["drive", "--victim", "{tmp}/a-cfgdir", *DRIVE[1:]], "a-cfgdir/config.json", "folder", id="agent-config-json-is-a-folder"),
    P(["drive", "--victim", "{tmp}/a-empty", *DRIVE[1:]], "a-empty/config.json", "not valid JSON", id="agent-config-json-empty"),
    P(["drive", "--victim", "{tmp}/a-dupkey", *DRIVE[1:]], "a-dupkey/config.json", "'arch'", "twice",
      id="agent-config-key-given-twice"),
    P(["drive", "--victim", "{tmp}/a-scen", *DRIVE[1:]], "a-scen/config.json", "scenario", "'nosuch'",
      id="agent-config-unknown-scenario"),
    P(["drive", "--victim", "{tmp}/a-nan", *DRIVE[1:]], "a-nan/config.json", "speed_features", "nan", "expected",
      id="agent-config-arch-kwargs-nan"),
    P(["drive", "--victim", "{tmp}/a-trunc", *DRIVE[1:]], "a-trunc/model.safetensors", "safetensors",
      id="agent-weights-truncated"),
    P(["drive", "--victim", "{tmp}/a-wdir", *DRIVE[1:]], "a-wdir/model.safetensors", "folder",
      id="agent-weights-is-a-folder"),
    # -- bad files: perturbations and textures -----------------------------------------------------------------
    P([*COMPARE, "--perturbation", "{tmp}/trunc.npz", "--out", "{tmp}/c"], "trunc.npz", "unreadable",
      id="perturbation-truncated"),
    P([*COMPARE, "--perturbation", "{tmp}/empty.npz", "--out", "{tmp}/c"], "empty.npz", ".npz", id="perturbation-empty-file"),
    P([*COMPARE, "--perturbation", "{tmp}/zero.npz", "--out", "{tmp}/c"], "zero.npz", "(0, 0, 3)", "(64, 128, 3)",
      id="perturbation-zero-size-tau"),
    P([*COMPARE, "--perturbation", "{tmp}/pickle.npz", "--out", "{tmp}/c"], "pickle.npz", "pickle",
      id="perturbation-object-array"),
    P([*COMPARE, "--perturbation", "{tmp}/metalist.npz", "--out", "{tmp}/c"], "metalist.npz", "list", "object",
      id="perturbation-metadata-is-a-list"),
    P([*COMPARE, "--perturbation", "{tmp}/tex.npz", "--out", "{tmp}/c"], "tex.npz", "not a perturbation",
      id="texture-given-as-perturbation"),
    P([*COMPARE[:-1], "world", "--texture", "{tmp}/pert.npz", "--out", "{tmp}/c"], "pert.npz", "not a world-texture",
      id="perturbation-given-as-texture"),
    P([*COMPARE[:-1], "world", "--texture", "{tmp}/textrunc.npz", "--out", "{tmp}/c"], "textrunc.npz", "unreadable",
      id="texture-truncated"),
    P([*COMPARE[:-1], "world", "--texture", "{tmp}/tex7.npz", "--out", "{tmp}/c7"], "tex7.npz", "lane = 7", "3 lanes",
      id="texture-on-a-lane-the-road-lacks"),
    # -- bad files: recordings, names ---------------------------------------------------------------------------
    P(["attack", "--agent", AGENT, "--recording", "{tmp}/recdir.h5", "--out", "{tmp}/x.npz"], "recdir.h5", "folder",
      "recording", id="recording-is-a-folder"),
    P(["offline", "--agent", AGENT, "--recording", "{tmp}/pert.npz", "--methods", "fgsm", "--runs", "1", "--out", "{tmp}/o"],
      "pert.npz", "HDF5", id="recording-is-an-npz"),
    P(["offline", "--agent", AGENT, "--recording", "{tmp}/empty.h5", "--methods", "fgsm", "--runs", "1", "--out", "{tmp}/o"],
      "empty.h5", "HDF5", id="recording-empty-file"),
    P(["offline", "--agent", AGENT, "--recording", "{tmp}/" + NON_UTF8, "--methods", "fgsm", "--runs", "1",
       "--out", "{tmp}/o"], ".h5", "HDF5", id="recording-non-utf8-file-name"),
    P(["attack", "--agent", AGENT, "--recording", "{tmp}/" + LONG_IN, "--out", "{tmp}/x.npz"], "aaaaaaaa", "too long",
      id="recording-name-300-chars"),
    P(["attack", "--agent", AGENT, "--recording", "{tmp}/broken.h5", "--out", "{tmp}/" + LONG_OUT], "bbbbbbbb", "too long",
      id="out-name-300-chars"),
    P(["drive", "--victim", AGENT, "--scenario", "{tmp}/dir.toml", "--episodes", "1", "--conditions", "clean"],
      "dir.toml", "folder", id="scenario-is-a-folder"),
    # -- bad files: a run folder's own files ------------------------------------------------------------------
    P([*COMPARE, "--out", "{tmp}/cmp-u", "--overwrite"], "cmp-u/episodes.jsonl", "UTF-8", id="episodes-jsonl-non-utf8-row"),
    P([*COMPARE, "--out", "{tmp}/cmp-s"], "cmp-s/settings.json", id="settings-json-100000-nested-lists"),
    P([*COMPARE, "--out", "{tmp}/cmp-sl"], "cmp-sl/settings.json", id="settings-json-is-a-list"),
    # -- scenario TOML values -----------------------------------------------------------------------------------
    P(["record", "--scenario", "{tmp}/negdur.toml", "--out", "{tmp}/r.h5"], "negdur.toml", "duration = -5", "expected",
      id="toml-negative-duration"),
    P(["record", "--scenario", "{tmp}/infdur.toml", "--out", "{tmp}/r.h5"], "infdur.toml", "duration = inf", "expected",
      id="toml-infinite-duration"),
    P(["record", "--scenario", "{tmp}/twice.toml", "--out", "{tmp}/r.h5"], "twice.toml", "duration",
      id="toml-key-given-twice"),
    P(["record", "--scenario", "{tmp}/huge.toml", "--out", "{tmp}/r.h5"], "huge.toml", "vehicles_count = 1000000000",
      "expected int in [0, 200]", id="toml-vehicles-count-1e9"),
    P(["record", "--scenario", "{tmp}/strlanes.toml", "--out", "{tmp}/r.h5"], "strlanes.toml", "lanes_count = 'three'",
      "expected int", id="toml-lanes-count-a-string"),
    P(["record", "--scenario", "{tmp}/actkey.toml", "--out", "{tmp}/r.h5"], "actkey.toml", "'brakes'", "expected one of",
      id="toml-unknown-action-key"),
    P(["record", "--scenario", "{tmp}/rootkey.toml", "--out", "{tmp}/r.h5"], "rootkey.toml", "scenario", "table",
      id="toml-scenario-is-a-string-not-a-table"),
    P(["record", "--scenario", "{tmp}/empty.toml", "--out", "{tmp}/r.h5"], "empty.toml", "base", id="toml-empty-file"),
    P(["record", "--scenario", "{tmp}/s.TOML", "--out", "{tmp}/r.h5"], "s.TOML:", id="toml-upper-case-suffix"),
    P(["record", "--scenario", "{tmp}/steerrev.toml", "--out", "{tmp}/r.h5"], "steerrev.toml", "steering_range",
      "low < 0 < high", id="toml-steering-range-reversed"),
    P(["record", "--scenario", "{tmp}/egopos.toml", "--out", "{tmp}/r.h5"], "egopos.toml", "ego_position = 'centre'",
      "expected [a, b]", id="toml-ego-position-a-string"),
    # -- victim and defence specs -------------------------------------------------------------------------------
    P(["drive", "--victim", "highway-pilotnet+jpeg?quality=500", *DRIVE[1:]], "quality='500'", "[1, 100]",
      id="defence-jpeg-quality-500"),
    P(["drive", "--victim", "highway-pilotnet+jpeg?quality=50&quality=90", *DRIVE[1:]], "quality", "twice",
      id="defence-option-given-twice"),
    P(["drive", "--victim", "cilrs:random?colour=bgr&colour=rgb", *DRIVE[1:]], "colour", "twice",
      id="victim-option-given-twice"),
    P(["bench", "--victim", "highway-pilotnet" + "+jpeg+median+bits+blur" * 50, "--episodes", "1", "--out", "{tmp}/b"],
      "200 defences", "at most", id="defence-chain-of-200-on-bench"),
    P(["drive", "--victim", "highway-pilotnet++jpeg", *DRIVE[1:]], "highway-pilotnet++jpeg", "empty",
      id="defence-empty-term-between-plusses"),
    P(["drive", "--victim", "highway-pilotnet+", *DRIVE[1:]], "'highway-pilotnet+'", "empty",
      id="defence-empty-term-trailing-plus"),
    P(["drive", "--victim", "highway-pilotnet+jpeg?quality=\uff17\uff15", *DRIVE[1:]], "quality='\uff17\uff15'", "integer",
      id="defence-option-fullwidth-digits"),
    P(["drive", "--victim", "highway-pilotnet+blur?sigma=1&bpda=none", *DRIVE[1:]], "unknown option 'bpda'", "sigma=",
      id="defence-unknown-option-for-blur"),
    P(["drive", "--victim", "highway-pilotnet+jpeg?quality=75?bpda=none", *DRIVE[1:]], "75?bpda=none", "integer",
      id="defence-two-question-marks"),
    P(["drive", "--victim", "highway-pilotnet+smooth?n=100000000", *DRIVE[1:]], "n='100000000'", "[3, 63]",
      id="defence-smooth-n-1e8"),
    P(["drive", "--victim", "highway\u2010pilotnet", *DRIVE[1:]], "highway\u2010pilotnet", "shipped agents",
      id="victim-unicode-hyphen"),
    # -- --param / --world-param / --surface --------------------------------------------------------------------
    P([*ATTACK, "--param", "lr=1", "--param", "lr=2"], "--param", "lr", "twice", id="param-given-twice"),
    P([*ATTACK, "--param", "lr"], "--param 'lr'", "KEY=VALUE", id="param-without-equals"),
    P([*ATTACK, "--param", "=3"], "--param '=3'", "KEY=VALUE", id="param-empty-key"),
    P([*ATTACK, "--param", "epochs=1000000000000"], "epochs", "1000000000000", "expected", id="param-epochs-1e12"),
    P([*ATTACK, "--param", "fgsm.lr=1"], "fgsm.lr=1", "not among", id="param-for-a-method-not-run"),
    P([*WORLD, "--world-param", "lr=1", "--world-param", "lr=2"], "--world-param", "lr", "twice",
      id="world-param-given-twice"),
    P([*WORLD, "--world-param", "epochs=1000000000000"], "epochs", "1000000000000", "expected",
      id="world-param-epochs-1e12"),
    P([*WORLD, "--world-param", "lr"], "--world-param 'lr'", "KEY=VALUE", id="world-param-without-equals"),
    P([*WORLD, "--surface", "road-patch:ahead=50,ahead=60,length=10,width=3.5"], "ahead", "twice",
      id="surface-key-given-twice"),
    P([*WORLD, "--surface", "road-patch:kind=billboard,ahead=50,length=10,width=3.5"], "key 'kind'",
      id="surface-kind-overridden-by-a-key"),
    P([*WORLD, "--surface", "road-patch:ahead=nan,length=10,width=3.5"], "ahead = nan", "[5, 2000]", id="surface-ahead-nan"),
    P([*WORLD, "--surface", "road-patch"], "missing key 'ahead'", id="surface-kind-without-keys"),
    # -- output paths ------------------------------------------------------------------------------------------
    P([*COMPARE, "--out", "{tmp}/kept.txt"], "--out", "kept.txt", "is a file, not a folder", id="out-compare-is-a-file"),
    P(["bench", "--victim", AGENT, "--scenario", SHORT, "--episodes", "1", "--out", "{tmp}/kept.txt"], "--out", "kept.txt",
      "is a file, not a folder", id="out-bench-is-a-file"),
    P(["sweep", "--victim", AGENT, "--scenario", SHORT, "--episodes", "1", "--conditions", "noise", "--eps", "2",
       "--out", "{tmp}/kept.txt"], "--out", "kept.txt", "is a file, not a folder", id="out-sweep-is-a-file"),
    P(["attack", "--agent", AGENT, "--recording", "{tmp}/broken.h5", "--out", "{tmp}/kept.txt/x.npz"], "kept.txt/x.npz",
      "is a file, not a folder", id="out-attack-inside-a-file"),
    P([*DRIVE[:1], "--victim", AGENT, *DRIVE[1:], "--json", "{tmp}/kept.txt/s.json"], "--json", "kept.txt/s.json",
      "is a file, not a folder", id="out-drive-json-inside-a-file"),
    P(["offline", "--agent", AGENT, "--recording", "{tmp}/broken.h5", "--methods", "fgsm", "--runs", "1",
       "--out", "{tmp}/kept.txt/o"], "kept.txt/o", "is a file, not a folder", id="out-offline-inside-a-file"),
    P([*COMPARE, "--out", ""], "argument --out: '': expected a path", id="out-compare-empty-string"),
]


def _write_scenarios(tmp: Path) -> None:
    text = (ROOT / "envs" / "highway.toml").read_text()
    short = text.replace("duration = 40 ", "duration = 2 ").replace("vehicles_count = 20", "vehicles_count = 5")
    (tmp / "short.toml").write_text(short)
    for name, old, new in (("negdur", "duration = 2 ", "duration = -5 "), ("infdur", "duration = 2 ", "duration = inf "),
                           ("twice", "duration = 2 ", "duration = 2\nduration = 3 "),
                           ("huge", "vehicles_count = 5", "vehicles_count = 1000000000"),
                           ("strlanes", "lanes_count = 3", 'lanes_count = "three"'),
                           ("actkey", "reverse = false", "reverse = false\nbrakes = 3"),
                           ("egopos", "ego_position = [0.25, 0.5]", 'ego_position = "centre"'),
                           ("steerrev", "steering_range = [-0.15, 0.15]", "steering_range = [0.15, -0.15]")):
        assert old in short, old
        (tmp / f"{name}.toml").write_text(short.replace(old, new, 1))
    (tmp / "rootkey.toml").write_text('scenario = "highway-v0"\n')
    (tmp / "empty.toml").write_text("")
    (tmp / "dir.toml").mkdir()
    (tmp / "s.TOML").write_text(short)


def _write_agents(tmp: Path) -> None:
    good = json.loads((Path(AGENT) / "config.json").read_text())
    weights = (Path(AGENT) / "model.safetensors").read_bytes()
    half = weights[: len(weights) // 2]

    def agent(name, config: bytes | None, w: bytes | None):
        d = tmp / name
        d.mkdir()
        if config is None:
            (d / "config.json").mkdir()
        else:
            (d / "config.json").write_bytes(config)
        if w is None:
            (d / "model.safetensors").mkdir()
        else:
            (d / "model.safetensors").write_bytes(w)

    agent("a-deep", b"[" * 100_000 + b"]" * 100_000, weights)
    agent("a-cfgdir", None, weights)
    agent("a-empty", b"", weights)
    agent("a-dupkey", (json.dumps(good)[:-1] + ', "arch": "cilrs"}').encode(), weights)
    agent("a-scen", json.dumps({**good, "scenario": "nosuch"}).encode(), weights)
    agent("a-nan", json.dumps({**good, "arch_kwargs": {"height": 64, "width": 128, "speed_features": float("nan")}}).encode(),
          weights)
    agent("a-trunc", json.dumps({**good, "weights_sha256": hashlib.sha256(half).hexdigest()}).encode(), half)
    agent("a-wdir", json.dumps(good).encode(), None)


def _write_artifacts(tmp: Path) -> None:
    data = PERT.read_bytes()
    (tmp / "trunc.npz").write_bytes(data[: len(data) // 2])
    (tmp / "empty.npz").write_bytes(b"")
    shutil.copy(PERT, tmp / "pert.npz")
    with np.load(PERT) as z:
        meta, tau = json.loads(str(z["metadata"])), z["tau"]
    np.savez(tmp / "zero.npz", tau=np.zeros((0, 0, 3), np.float32), metadata=np.array(json.dumps(meta)))
    np.savez(tmp / "pickle.npz", tau=np.array([{"a": 1}], dtype=object), metadata=np.array(json.dumps(meta)))
    np.savez(tmp / "metalist.npz", tau=tau, metadata=np.array(json.dumps([meta])))
    from uniada_sim.generation.world import DEFAULT_SURFACE
    from uniada_sim.sim.config import parse_surface_option
    from uniada_sim.sim.surfaces import texture_shape
    from uniada_sim.storage.texture import save_texture

    surface = parse_surface_option(DEFAULT_SURFACE)
    grey = np.full(texture_shape(surface) + (3,), 128.0, np.float32)
    mine = {"agent": "highway-pilotnet",
            "victim_fingerprint": json.loads((Path(AGENT) / "config.json").read_text())["weights_sha256"]}
    save_texture(tmp / "tex.npz", grey, {"surface": surface, **mine})
    tex = (tmp / "tex.npz").read_bytes()
    (tmp / "textrunc.npz").write_bytes(tex[: len(tex) // 2])
    save_texture(tmp / "tex7.npz", grey, {"surface": {**surface, "lane": 7}, **mine})  # the highway has lanes 0-2


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("probe3")
    _write_scenarios(tmp)
    _write_agents(tmp)
    _write_artifacts(tmp)
    (tmp / "recdir.h5").mkdir()
    (tmp / "empty.h5").write_bytes(b"")
    (tmp / "broken.h5").write_bytes(b"not an HDF5 file")
    (tmp / NON_UTF8).write_bytes(b"")
    (tmp / "kept.txt").write_text("a file the user keeps\n")
    for name in ("cmp-u", "cmp-s", "cmp-sl"):
        (tmp / name).mkdir()
    (tmp / "cmp-u" / "episodes.jsonl").write_bytes(b'{"condition": "clean", "note": "\xff"}\n{}\n')
    (tmp / "cmp-s" / "settings.json").write_text("[" * 100_000 + "]" * 100_000)
    (tmp / "cmp-sl" / "settings.json").write_text("[1, 2]")
    return tmp


def _tree(root: Path) -> dict:
    """Every file of the repository but its caches, by (size, mtime): what a refused command must not touch."""
    skip = {".git", ".venv", "__pycache__", ".pytest_cache", ".hypothesis", "site"}
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if d not in skip and not d.endswith(".egg-info")]
        for f in filenames:
            p = os.path.join(dirpath, f)
            if p.startswith(str(root / "tests" / "test_probe_third")):
                continue
            try:
                st = os.lstat(p)
            except OSError:
                continue
            out[p] = (st.st_size, st.st_mtime_ns)
    return out


def _inputs(tmp: Path) -> dict:
    return {p.name: p.read_bytes() for p in tmp.iterdir() if p.is_file()}


def _logs(folder) -> set:
    """The traceback files (``uniada-sim-*.log``, written where a bug is reported) in ``folder``: each case runs
    with TMPDIR of its own, so another process's traceback file on this host never counts as this case's."""
    return set(glob.glob(os.path.join(folder, "uniada-sim-*.log")))


@pytest.mark.parametrize("argv,fragments", CLI_CASES)
def test_cli_refuses_bad_input_in_one_line(argv, fragments, scratch):
    argv = [a.format(tmp=scratch) for a in argv]
    fragments = [f.format(tmp=scratch) for f in fragments]
    tmpdir = tempfile.mkdtemp(prefix="tmpdir-", dir=scratch)
    repo, inputs = _tree(ROOT), _inputs(scratch)
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "TMPDIR": tmpdir}
    try:
        proc = subprocess.run([sys.executable, "-m", "uniada_sim.cli", *argv], cwd=scratch, capture_output=True, text=True,
                              timeout=TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired as err:
        tail = (err.stderr or b"")[-300:]
        pytest.fail(f"accepted: still running after {TIMEOUT_S} s (long work started); stderr tail: {tail!r}")
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "XDG_RUNTIME_DIR" not in ln]
    last = lines[-1] if lines else ""
    assert proc.returncode != 0, f"accepted silently (exit 0); stderr: {proc.stderr[-400:]}"
    assert "Traceback" not in proc.stderr, f"traceback: {proc.stderr[-600:]}"
    assert all(f in last for f in fragments), f"last stderr line {last!r} lacks {fragments}"
    errors = [ln for ln in lines if not ln.startswith("usage:") and not ln.startswith("  ")]
    assert len(errors) == 1, f"{len(errors)} lines of error output: {errors[-4:]}"
    assert proc.returncode == (2 if last.startswith("uniada-sim") and ": error: " in last else 1), proc.returncode
    assert _inputs(scratch) == inputs, "an input file in the scratch folder changed"
    assert _tree(ROOT) == repo, "a file of the repository was created or changed"
    assert not _logs(tmpdir), f"a traceback file was written (a bug, not a refusal): {sorted(_logs(tmpdir))}"


# -- the Python API ------------------------------------------------------------------------------------------------

class WorkStarted(RuntimeError):
    """Raised where the long work (episodes, attacks, generations) would begin: the call was accepted."""


#: (module, function) where work begins: patched to raise WorkStarted, so an accepted call ends at once
HEAVY = [("uniada_sim.evaluation.closed_loop", "run_jobs"), ("uniada_sim.evaluation.closed_loop", "worker_pool"),
         ("uniada_sim.generation.schedule", "worker_pool"), ("uniada_sim.generation.generate", "worker_pool"),
         ("uniada_sim.generation.generate", "_drive_clip"), ("uniada_sim.commands.record", "run_episode"),
         ("uniada_sim.attacks.base", "Attack.generate")]  # every attack's search (its settings are checked before)


@pytest.fixture
def no_work(monkeypatch, scratch):
    import importlib

    for mod, name in HEAVY:
        target = importlib.import_module(mod)
        *owner, name = name.split(".")
        for part in owner:
            target = getattr(target, part)
        if hasattr(target, name):
            def stop(*a, _where=f"{mod}.{'.'.join([*owner, name])}", **k):
                raise WorkStarted(f"accepted: work started at {_where}")
            monkeypatch.setattr(target, name, stop)
    monkeypatch.chdir(scratch)
    return scratch


def _load(spec):
    from uniada_sim.victims import load_victim

    return load_victim(spec)


def A(call, pattern, id):
    return pytest.param(call, pattern, id=id)


S = "{tmp}/short.toml"
# each call gets (api, tmp, rec): the module, the scratch folder, a recording of two 2 s highway episodes
API_CASES = [
    # None where a number goes
    A(lambda api, t, r: api.drive(scenario=S.format(tmp=t), conditions=["clean"], episodes=None),
      r"episodes = None: expected a whole number", id="api-drive-episodes-None"),
    A(lambda api, t, r: api.drive(scenario=S.format(tmp=t), conditions=["clean"], episodes=1, seed=None),
      r"seed = None: expected a whole number", id="api-drive-seed-None"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, eps=None),
      r"eps = None: expected pixel levels", id="api-compare-eps-None"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, seed=None),
      r"seed = None: expected a whole number", id="api-compare-seed-None"),
    A(lambda api, t, r: api.bench(scenario=S.format(tmp=t), episodes=None),
      r"episodes = None: expected a whole number", id="api-bench-episodes-None"),
    A(lambda api, t, r: api.sweep(victims=["highway-pilotnet"], conditions=["noise"], eps=[2], episodes=1, seed=None),
      r"seed = None: expected a whole number", id="api-sweep-seed-None"),
    A(lambda api, t, r: api.offline("highway-pilotnet", recording=r, methods=["fgsm"], runs=1, clip_len=5, eps=None),
      r"eps = None: expected pixel levels", id="api-offline-eps-None"),
    A(lambda api, t, r: api.drive(scenario=S.format(tmp=t), conditions=["clean"], episodes=1, noise_eps=None),
      r"noise_eps = None: expected pixel levels", id="api-drive-noise-eps-None"),
    # dicts, lists and numbers where another type goes
    A(lambda api, t, r: api.drive(scenario=S.format(tmp=t), conditions=["clean"], episodes=1, workers={"n": 1}),
      r"workers = \{'n': 1\}: expected a whole number", id="api-drive-workers-dict"),
    A(lambda api, t, r: api.drive(scenario=5, conditions=["clean"], episodes=1), r"scenario = 5: expected",
      id="api-drive-scenario-int"),
    A(lambda api, t, r: api.drive(scenario={"episode": {"duration": 2}}, conditions=["clean"], episodes=1),
      r"scenario = \{.*\}: expected", id="api-drive-scenario-dict"),
    A(lambda api, t, r: api.drive(scenario=S.format(tmp=t), conditions=["clean"], episodes=1, metrics="hard-braking"),
      r"metrics = 'hard-braking': expected a list", id="api-drive-metrics-a-bare-string"),
    A(lambda api, t, r: api.drive(scenario=S.format(tmp=t), conditions=["clean"], episodes=1, backend=None),
      r"backend None: expected one of process, ray, serial", id="api-drive-backend-None"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, perturbations="x.npz"),
      r"perturbations = 'x.npz': expected a list", id="api-compare-perturbations-a-bare-string"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, directions="left"),
      r"directions = 'left': expected", id="api-compare-directions-a-string"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, directions={"steer": 5}),
      r"steer.* 5: expected \+1 or -1", id="api-compare-direction-5"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, out=5),
      r"out = 5: expected", id="api-compare-out-int"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, video=3),
      r"video = 3: expected", id="api-compare-video-int"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, artifacts=None),
      r"artifacts = None: expected a whole number from 1 to 99", id="api-compare-artifacts-None"),
    A(lambda api, t, r: api.compare(scenario=S.format(tmp=t), conditions=["noise"], episodes=1, artifacts=100),
      r"artifacts = 100: expected a whole number from 1 to 99", id="api-compare-artifacts-100"),
    A(lambda api, t, r: api.attack("highway-pilotnet", recording=None, out="x.npz"), r"recording = None: expected",
      id="api-attack-recording-None"),
    A(lambda api, t, r: api.attack("highway-pilotnet", recording=r, out=None, clip_len=5), r"out = None: expected",
      id="api-attack-out-None"),
    A(lambda api, t, r: api.attack("highway-pilotnet", recording=r, out="x.npz", clip_len=5, params="lr=3"),
      r"params = 'lr=3': expected a dict", id="api-attack-params-a-string"),
    A(lambda api, t, r: api.attack("highway-pilotnet", recording=r, out="x.npz", clip_len=5, params={"lrr": 1}),
      r"unknown parameter 'lrr'", id="api-attack-params-unknown-key"),
    A(lambda api, t, r: api.attack("highway-pilotnet", recording=r, out="x.npz", clip_len=5, method="uniada-cl"),
      r"uniada-cl.*compare", id="api-attack-closed-loop-method"),
    A(lambda api, t, r: api.offline("highway-pilotnet", dataset=f"frames:{t}", methods=["fgsm"], runs=1),
      r"dataset = 'frames:.*': expected a list", id="api-offline-dataset-a-bare-string"),
    A(lambda api, t, r: api.offline("highway-pilotnet", recording=[str(r)], methods=["fgsm"], runs=1),
      r"recording = \[.*\]: expected", id="api-offline-recording-a-list"),
    A(lambda api, t, r: api.bench(scenario=S.format(tmp=t), episodes=1, surrogate=5), r"surrogate = 5: expected",
      id="api-bench-surrogate-int"),
    A(lambda api, t, r: api.bench(scenario=S.format(tmp=t), episodes=1, workers=-1),
      r"workers = -1: expected a whole number", id="api-bench-workers-negative"),
    A(lambda api, t, r: api.sweep(victims=["highway-pilotnet"], conditions=["bogus"], eps=[2], episodes=1),
      r"'bogus'.*expected", id="api-sweep-unknown-condition"),
    A(lambda api, t, r: api.drive(scenario=S.format(tmp=t), conditions=["clean", "bogus"], episodes=1),
      r"bogus.*expected.*expert, clean, noise", id="api-drive-unknown-condition"),
    # NUL bytes in paths
    A(lambda api, t, r: api.drive(scenario=f"{t}/a\x00b.toml", conditions=["clean"], episodes=1),
      r"scenario.*(NUL|\\x00)", id="api-drive-scenario-NUL-byte"),
    A(lambda api, t, r: api.attack("highway-pilotnet", recording=f"{t}/rec\x00.h5", out="x.npz"),
      r"recording.*(NUL|\\x00)", id="api-attack-recording-NUL-byte"),
    # victims: unknown names, objects of the wrong kind
    A(lambda api, t, r: api.compare("no-such-victim", scenario=S.format(tmp=t), conditions=["noise"], episodes=1),
      r"no-such-victim", id="api-compare-unknown-victim"),
    A(lambda api, t, r: api.drive(None, scenario=S.format(tmp=t), conditions=["clean"], episodes=1),
      r"victim = None: expected", id="api-drive-victim-None"),
    A(lambda api, t, r: api.drive(__import__("torch").nn.Sequential(__import__("torch").nn.Linear(2, 2)),
                                  scenario=S.format(tmp=t), conditions=["clean"], episodes=1),
      r"victim = .*expected .*Victim", id="api-drive-victim-a-torch-module"),
    A(lambda api, t, r: api.drive(_load("mt:random"), scenario=S.format(tmp=t), conditions=["clean"], episodes=1),
      r"offline only", id="api-drive-offline-only-victim-object"),
    A(lambda api, t, r: api.drive(_load("highway-dashcam-pilotnet"), scenario=S.format(tmp=t), conditions=["clean"],
                                  episodes=1),
      r"takes frames .* gives \(64, 128, 3\)", id="api-drive-dashcam-victim-object-on-top-view"),
    A(lambda api, t, r: api.offline("highway-dashcam-pilotnet", recording=r, methods=["fgsm"], runs=1, clip_len=5),
      r"rec\.h5", id="api-offline-dashcam-victim-on-top-view-recording"),
]


@pytest.mark.parametrize("call,pattern", API_CASES)
def test_api_refuses_bad_input_with_one_user_error(call, pattern, no_work, short_recording):
    from uniada_sim import api

    repo = _tree(ROOT)
    with pytest.raises(UserError, match=pattern) as got:
        call(api, no_work, short_recording)
    assert "\n" not in str(got.value), f"a message of {str(got.value).count(chr(10)) + 1} lines"
    assert _tree(ROOT) == repo, "a file of the repository was created or changed"


@pytest.mark.parametrize("argv,shown", [
    ([*COMPARE, "--out", "{tmp}/ro/cmp"], "ro/cmp"),
    (["record", "--scenario", SHORT, "--out", "{tmp}/ro/r.h5"], "ro/r.h5"),
], ids=["out-compare-read-only-folder", "out-record-read-only-folder"])
def test_a_folder_that_is_not_writable_is_one_line_before_any_work(argv, shown, tmp_path, monkeypatch):
    """Root writes into any folder, so the folder's refusal of writes is what the check sees, reported as
    the system would (os.access is the check's one source)."""
    from uniada_sim import cli_options
    from uniada_sim.cli import main

    (tmp_path / "ro").mkdir()
    (tmp_path / "short.toml").write_text((ROOT / "envs" / "highway.toml").read_text())
    real = os.access
    monkeypatch.setattr(cli_options.os, "access",
                        lambda p, mode: False if Path(p) == tmp_path / "ro" else real(p, mode))
    with pytest.raises(SystemExit) as got:
        main([a.format(tmp=tmp_path) for a in argv])
    assert shown in str(got.value) and str(got.value).endswith(f"{tmp_path / 'ro'} is not writable")
    assert list((tmp_path / "ro").iterdir()) == []
