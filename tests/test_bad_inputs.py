"""Bad input through the real command line: a non-zero exit, one line naming the flag, file or field
and what is expected, no traceback, and nothing already on disk changed."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
AGENT = str(ROOT / "agents" / "highway-pilotnet")
BAD_TOML = "[episode]\nduration = 'long'\n"

# (arguments, expected text in the last stderr line); {tmp} is a scratch folder, {bad} a broken scenario
CASES = [
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz", "--eps", "300"],
     "argument --eps: '300': expected pixel levels out of 255 in (0, 255]"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz", "--eps", "nan"],
     "argument --eps: 'nan': expected pixel levels"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz", "--param", "lrr=1"],
     "unknown parameter 'lrr' for uniada; valid keys: beta, bs, decay"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz", "--param", "lr=fast"],
     "parameter lr='fast': expected float"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz", "--preset", "nope"],
     "--preset 'nope': no such preset for uniada"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz"],
     "r.h5: no such recording file"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz", "--method", "nope"],
     "--method 'nope': expected one of"),
    (["offline", "--methods", "fgsm"], "the following arguments are required: --victim/--agent/--model"),
    (["offline", "--agent", AGENT, "--methods", "fgsm"], "no data: give --recording FILE.h5 or --dataset PREFIX:PATH"),
    (["offline", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--runs", "0"], "argument --runs: '0': expected a whole"),
    (["offline", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--clip-len", "-3"], "argument --clip-len: '-3'"),
    (["offline", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--methods", "nope"], "--methods 'nope': unknown"),
    (["offline", "--dataset", "kitti:{tmp}/none", "--model", "cilrs:random"], "none: no such folder"),
    (["offline", "--agent", AGENT, "--dataset", "frames:{tmp}", "--methods", "fgsm", "--out", "{tmp}/o"],
     "victim 'highway-pilotnet' takes frames (64, 128, 3) (H, W, C); frames:"),
    (["offline", "--dataset", "nope:{tmp}", "--model", "cilrs:random"], "expected PREFIX:PATH with PREFIX one of"),
    (["offline", "--dataset", "frames:{tmp}", "--model", "cilrs:{tmp}/no.pth"], "no.pth: no such checkpoint"),
    (["offline", "--dataset", "frames:{tmp}", "--model", "mt:random?domain=crop"], "domain='crop': expected input"),
    (["offline", "--dataset", "frames:{tmp}", "--model", "cilrs:random?colour=hsv"], "colour='hsv': expected bgr"),
    (["offline", "--dataset", "frames:{tmp}", "--model", "nope:x"], "victim 'nope:x': unknown kind 'nope'; expected agent:, cilrs:"),
    (["offline", "--dataset", "frames:{tmp}", "--model", "torchscript:{tmp}/m.pt?steer_index=abc"],
     "option steer_index='abc': expected a column index >= 0"),
    (["offline", "--dataset", "frames:{tmp}", "--model", "cilrs:random?objectives=x"],
     "option objectives='x': expected 2 or 3"),
    (["offline", "--model", "cilrs:random", "--agent", AGENT, "--recording", "{tmp}/r.h5"],
     "--model cilrs:random and --agent {agent}: give the victim once".replace("{agent}", AGENT)),
    (["offline", "--dataset", "frames:{tmp}", "--model", "cilrs:random", "--device", "cuda"],
     "--device cuda: this torch build or machine has no CUDA device"),
    (["offline", "--dataset", "frames:{tmp}", "--model", "cilrs:random", "--device", "tpu9"],
     "--device 'tpu9': expected cpu or cuda[:N]"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}", "--eps", "2"],
     "--out {tmp}: is a folder; expected a file path"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz", "--clips", "3"],
     "--clips 3: attack makes one perturbation from one clip"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/r.h5", "--out", "{tmp}/x.npz", "--method", "deepbillboard",
      "--param", "step=-1"], "step = -1.0: expected levels in (0, 255]"),
    (["drive", "--agent", AGENT, "--seed", "-5"], "argument --seed: '-5': expected a whole number from 0 to 2147483647"),
    (["drive", "--agent", AGENT, "--rerun", "--rerun-episodes", "0"], "--rerun-episodes 0: expected a whole number"),
    (["compare", "--rerun", "--serve-for", "-1"], "--serve-for -1.0: expected seconds >= 0"),
    (["compare", "--serve-for", "5"], "--serve-for / --bind only apply with --serve"),
    (["compare", "--serve", "--bind", "foo"], "--bind 'foo': expected an IP address"),
    (["record", "--seed", "-5"], "argument --seed: '-5': expected a whole number from 0 to 2147483647"),
    (["train", "--expert-lane-changes", "Ture", "--out", "{tmp}/agent"], "'Ture': expected true or false"),
    (["train", "--scenario", "nosuch", "--out", "{tmp}/agent"], "--scenario nosuch:"),
    (["train", "--arch", "cilrs", "--speed-features", "4", "--out", "{tmp}/agent"], "only PilotNet has a speed encoder"),
    (["train", "--data-seed", "-5", "--out", "{tmp}/agent"], "--data-seed -5: expected a finite number >= 0"),
    (["drive", "--agent", AGENT, "--noise-eps", "nan"], "argument --noise-eps: 'nan': expected pixel levels"),
    (["drive", "--agent", AGENT, "--episodes", "0"], "argument --episodes: '0': expected a whole number from 1 to 100000"),
    (["drive", "--agent", AGENT, "--episodes", "1000000000"],
     "argument --episodes: '1000000000': expected a whole number from 1 to 100000"),
    (["record", "--seed", str(2**64)], f"argument --seed: '{2**64}': expected a whole number from 0 to 2147483647"),
    (["drive", "--agent", AGENT, "--workers", "0"], "argument --workers: '0'"),
    (["drive", "--agent", "{tmp}/no-agent"], "no-agent"),
    (["drive", "--agent", AGENT, "--scenario", "{bad}"], "bad.toml:"),
    (["drive", "--agent", AGENT, "--conditions", "clean,nope"], "--conditions 'clean,nope': expected"),
    (["drive", "--agent", AGENT, "--record", "{tmp}/kept.h5"], "kept.h5: exists; --overwrite replaces it"),
    (["compare", "--eps", "300"], "argument --eps: '300': expected pixel levels"),
    (["compare", "--video", "{tmp}/v.avi"], "--video {tmp}/v.avi: expected a file name ending in .mp4"),
    (["drive", "--victim", "torchscript:{tmp}/none.pt", "--scenario", "highway"], "no such file"),
    (["drive", "--victim", "sb3:{tmp}/none.zip", "--scenario", "highway"], "none.zip"),
    (["compare", "--episodes", "-1"], "argument --episodes: '-1'"),
    (["compare", "--scenario", "{bad}"], "bad.toml:"),
    (["compare", "--conditions", "nope"], "method 'nope': expected a universal attack"),
    (["compare", "--perturbation", "{tmp}/none.npz"], "none.npz: no such perturbation file"),
    (["compare", "--conditions", "noise", "--param", "epochs=3"], "--preset / --param set the universal attacks"),
    (["record", "--noise-std", "nan"], "argument --noise-std: 'nan': expected a finite number >= 0"),
    (["record", "--episodes", "0"], "argument --episodes: '0'"),
    (["record", "--out", "{tmp}/kept.h5"], "kept.h5: exists; --resume adds the missing episodes"),
    (["record", "--scenario", "{bad}"], "bad.toml:"),
    (["train", "--epochs", "-1", "--out", "{tmp}/agent"], "--epochs -1: expected a finite number >= 0"),
    (["train", "--arch", "resnet", "--out", "{tmp}/agent"], "--arch 'resnet': expected pilotnet or cilrs"),
    (["train", "--recordings", "{bad}", "--out", "{tmp}/agent"], "--recordings: "),
    (["train", "--out", AGENT], "already holds a trained agent; --overwrite replaces it"),
    (["train", "--out", AGENT, "--resume"], "--resume: no checkpoint.pt to resume from, and the folder holds a trained agent"),
    # files a user feeds: every field typed, every text UTF-8
    (["drive", "--agent", "{tmp}/typed", "--episodes", "1"], "typed/config.json: field 'arch' is 3; expected a str"),
    (["drive", "--agent", "{tmp}/tiny-frame", "--episodes", "1"],
     "field arch_kwargs.height is 2; expected a whole number of pixels from 8 to 4096"),
    (["drive", "--agent", "{tmp}/latin-agent", "--episodes", "1"], "latin-agent/config.json: not UTF-8 text (byte 0xe9"),
    (["record", "--scenario", "{tmp}/latin.toml", "--out", "{tmp}/r2.h5"], "latin.toml: not UTF-8 text (byte 0xe4"),
    # found by a stranger's probe: merged conditions, outputs onto inputs, devices as scenarios, offline-only victims
    (["compare", "--conditions", ",,", "--episodes", "1"], "--conditions ',,': expected a comma list of conditions"),
    (["compare", "--perturbation", "{tmp}/noise.npz", "--conditions", "noise", "--episodes", "1"],
     "conditions named 'noise' twice"),
    (["drive", "--agent", AGENT, "--record", "{tmp}/same.out", "--json", "{tmp}/same.out", "--episodes", "1"],
     "--record {tmp}/same.out is also --json: an output never replaces an input or another output"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/kept.h5", "--out", "{tmp}/kept.h5", "--overwrite"],
     "--out {tmp}/kept.h5 is also --recording"),
    (["record", "--scenario", "{tmp}/zero.toml", "--out", "{tmp}/r3.h5"], "zero.toml: not a regular file"),
    (["drive", "--victim", "mt:random", "--scenario", "highway", "--episodes", "1"], "so it runs offline only"),
    (["sweep", "--conditions", "bogus"], "--conditions 'bogus': unknown ['bogus']"),
    (["drive", "--agent", AGENT, "--episodes", "1", "--video", "{tmp}/v.mp4", "--video-seed", "5"],
     "--video-seed 5: not one of the episodes this run counts (seeds 100000..100000)"),
    (["compare", "--episodes", "1", "--perturbation", "{tmp}"], "is a folder; expected a perturbation"),
    (["compare", "--conditions", "world-grey", "--surface", "", "--episodes", "1"], "--surface '': expected KIND:KEY=VALUE"),
    (["compare", "--conditions", "bogus", "--episodes", "1"], "or a world condition (['lines-search', 'world'"),
    # directions: an artifact is injected only under the goal it was optimised for
    (["compare", "--episodes", "1", "--steer-direction", "-1", "--conditions", "clean", "--perturbation",
      str(ROOT / "perturbations" / "highway-pilotnet-uniada-eps2.npz")],
     "highway-pilotnet-uniada-eps2.npz: optimised for steer +1; this run asks for steer -1"),
    # outputs: an existing artifact is never replaced silently; a path under a regular file fails before work
    (["attack", "--agent", AGENT, "--recording", "{tmp}/kept.h5", "--out", "{tmp}/noise.npz"],
     "--out {tmp}/noise.npz: exists; --overwrite replaces it"),
    (["compare", "--episodes", "1", "--out", "{tmp}/kept.h5/cmp"], "--out {tmp}/kept.h5/cmp: {tmp}/kept.h5 is a file, not a folder"),
    (["record", "--out", "{tmp}/kept.h5/r.h5"], "--out {tmp}/kept.h5/r.h5: {tmp}/kept.h5 is a file, not a folder"),
    # the stranger's probe, second round
    (["compare", "--conditions", "noise,noise-uniform", "--episodes", "1"],
     "--conditions: noise and noise-uniform are one condition (noise-uniform); name it once"),
    (["sweep", "--conditions", "noise-uniform,noise", "--episodes", "1"], "noise-uniform and noise are one condition"),
    (["sweep", "--surface", "road-patch:ahead=50", "--areas", "10", "--artifacts", "2", "--episodes", "1"],
     "--conditions / --eps / --full / --artifacts belong to the eps sweep"),
    (["sweep", "--artifacts", "10", "--episodes", "1"], "argument --artifacts: '10': expected a whole number from 1 to 9"),
    (["bench", "--artifacts", "0", "--episodes", "1"], "argument --artifacts: '0': expected a whole number from 1 to 9"),
    (["compare", "--conditions", "world", "--surface", "billboard:ahead=60,width=6,height=3,offset=1", "--episodes", "1"],
     "a billboard on scenario 'highway': its top view shows only what lies on the ground"),
    (["sweep", "--victim", "highway-pilotnet", "--surface", "billboard:ahead=60,width=6,height=3,offset=1", "--areas",
      "10", "--episodes", "1"],
     "--surface billboard: highway-pilotnet drive(s) a top-view scenario"),
    (["compare", "--victim", "highway-dashcam-pilotnet", "--conditions", "world", "--texture", "{tmp}/other.npz",
      "--episodes", "1"], "other.npz: made for 'someone-else' (weights 000000000000), not for 'highway-dashcam-pilotnet'"),
    (["attack", "--agent", AGENT, "--recording", "{tmp}/kept.h5", "--method", "fgsm", "--out", "{tmp}/f.npz",
      "--plot", "{tmp}/f.png"], "--plot {tmp}/f.png: fgsm keeps no ME / AWS weight traces to plot"),
    (["offline", "--agent", AGENT, "--dataset", "recording:"], "dataset 'recording:': no path after 'recording:'"),
    (["offline", "--model", "cilrs:random", "--dataset", "udacity:{tmp}/kept.h5"],
     "kept.h5: is a file; expected a folder (a Udacity clip folder)"),
    (["compare", "--victim", "highway-pilotnet+jpg", "--episodes", "1"],
     "unknown defence 'jpg'; expected one of jpeg, median, bits, blur, smooth"),
    (["bench", "--victim", "highway-pilotnet+median?k=2", "--episodes", "1"], "option k='2': expected an odd integer"),
]


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    (tmp / "bad.toml").write_text(BAD_TOML)
    (tmp / "kept.h5").write_bytes(b"a finished recording")   # must never change
    (tmp / "latin.toml").write_bytes("[episode]\nduration = 40  # Dauer \xe4\n".encode("latin-1"))
    import json as _json
    good = _json.loads((Path(AGENT) / "config.json").read_text())
    for name, cfg in (("typed", {**good, "arch": 3}), ("tiny-frame", {**good, "arch_kwargs": {"height": 2, "width": 128}})):
        (tmp / name).mkdir()
        (tmp / name / "config.json").write_text(_json.dumps(cfg))
    import numpy as np
    import shutil as _shutil
    _shutil.copy(ROOT / "perturbations" / "highway-pilotnet-uniada-eps2.npz", tmp / "noise.npz")
    (tmp / "zero.toml").symlink_to("/dev/zero")
    from uniada_sim.generation.world import DEFAULT_SURFACE
    from uniada_sim.sim.config import parse_surface_option
    from uniada_sim.sim.surfaces import texture_shape
    from uniada_sim.storage.texture import save_texture

    surface = parse_surface_option(DEFAULT_SURFACE)
    save_texture(tmp / "other.npz", np.full(texture_shape(surface) + (3,), 128.0, np.float32),
                 {"surface": surface, "agent": "someone-else", "victim_fingerprint": "0" * 64})
    (tmp / "latin-agent").mkdir()
    (tmp / "latin-agent" / "config.json").write_bytes(b'{"arch": "pilotnet\xe9"}')
    import cv2
    import numpy as np

    cv2.imwrite(str(tmp / "frame0.png"), np.zeros((88, 200, 3), np.uint8))  # a frame of the wrong size
    return tmp


@pytest.mark.parametrize("argv,expected", CASES, ids=[" ".join(c[0][:1] + c[0][-2:]) for c in CASES])
def test_bad_input_gets_one_line_and_changes_nothing(argv, expected, scratch):
    argv = [a.format(tmp=scratch, bad=scratch / "bad.toml") for a in argv]
    expected = expected.format(tmp=scratch)
    before = {p.name: p.read_bytes() for p in scratch.iterdir() if p.is_file()}
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run([sys.executable, "-m", "uniada_sim.cli", *argv], cwd=scratch, capture_output=True,
                          text=True, timeout=120, env=env)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "XDG_RUNTIME_DIR" not in ln]
    assert proc.returncode != 0, proc.stdout
    assert "Traceback" not in proc.stderr, proc.stderr
    assert lines and expected in lines[-1], proc.stderr
    assert len([ln for ln in lines if not ln.startswith("usage:") and not ln.startswith("  ")]) == 1, proc.stderr
    after = {p.name: p.read_bytes() for p in scratch.iterdir() if p.is_file()}
    assert after == before


# -- property-based: every numeric option type accepts exactly its range, with one clear message ------
import argparse  # noqa: E402
import math  # noqa: E402

from hypothesis import given, strategies as st  # noqa: E402

from uniada_sim.attacks import ATTACKS, AttackError, parse_value  # noqa: E402
from uniada_sim.cli_options import MAX_COUNT, count, levels, non_negative  # noqa: E402

NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 6, 10 ** 6),
                    st.text(max_size=8))


def _accepts(fn, text):
    try:
        return True, fn(text)
    except argparse.ArgumentTypeError as err:
        assert repr(text) in str(err) and "expected" in str(err)
        return False, None


@given(NUMBERS)
def test_levels_accepts_exactly_0_to_255(value):
    ok, v = _accepts(levels, str(value))
    try:
        x = float(str(value))
    except ValueError:
        x = math.nan
    assert ok == (0 < x <= 255)
    if ok:
        assert v == x


@given(NUMBERS)
def test_count_accepts_exactly_whole_numbers_from_1(value):
    ok, v = _accepts(count, str(value))
    text = str(value)
    # isdecimal, not isdigit: "²" is a digit that int() refuses (Hypothesis found it)
    assert ok == (text.strip().lstrip("+-").isdecimal() and 1 <= int(text) <= MAX_COUNT)


@given(NUMBERS)
def test_non_negative_accepts_exactly_finite_numbers_from_0(value):
    ok, _ = _accepts(non_negative, str(value))
    try:
        x = float(str(value))
    except ValueError:
        x = math.nan
    assert ok == (0 <= x < math.inf)


@given(st.sampled_from(sorted(ATTACKS)), st.data())
def test_every_hyperparameter_parses_its_type_or_names_it(method, data):
    cls = ATTACKS[method]
    key = data.draw(st.sampled_from(sorted(cls.hyperparameters())))
    text = data.draw(st.one_of(st.floats(allow_nan=True).map(str), st.integers(-5, 500).map(str),
                               st.sampled_from(["none", "true", "x", "2/255", "1/0", "sum", "steer,acc"])))
    try:
        parse_value(cls, key, text)
    except AttackError as err:
        assert f"{method}: parameter {key}=" in str(err) and "expected" in str(err)


def test_help_lists_match_the_registries():
    import sys as _sys

    from uniada_sim.attacks import ATTACKS, KINDS
    from uniada_sim.cli_options import CLOSED_LOOP_ATTACK_NAMES, UNIVERSAL_ATTACK_NAMES
    from uniada_sim.evaluation.conditions import ONLINE

    for name, kind in KINDS.items():  # the torch-free table says of each attack what its class says
        cls = ATTACKS[name]
        assert (cls.name, cls.universal, cls.closed_loop) == (name, kind.universal, kind.closed_loop), name
    probe = subprocess.run([_sys.executable, "-c", "import sys, uniada_sim.cli_options; "
                            "print(sorted(m for m in ('torch', 'cv2', 'h5py') if m in sys.modules))"],
                           capture_output=True, text=True, timeout=60)
    assert probe.stdout.strip() == "[]", probe.stderr             # --help reads the tables without torch or cv2
    from uniada_sim.attacks.uniada_world import UniAdaWorld
    from uniada_sim.cli_options import WORLD_ATTACK_KEYS, WORLD_ROUND_KEYS
    from uniada_sim.generation.world import DEFAULT_SURFACE, ROUND_DEFAULTS

    assert sorted(WORLD_ATTACK_KEYS) == sorted(UniAdaWorld.hyperparameters())
    assert sorted(WORLD_ROUND_KEYS) == sorted(ROUND_DEFAULTS)
    out = subprocess.run([sys.executable, "-m", "uniada_sim.cli", "compare", "--help"], capture_output=True,
                         text=True, timeout=60).stdout
    text = "".join(out.split())  # argparse wraps lines, also at hyphens
    assert f"default:{DEFAULT_SURFACE}(" in text               # the help states the default surface as it is
    for name in [*UNIVERSAL_ATTACK_NAMES, *ONLINE]:
        assert name in text, name
