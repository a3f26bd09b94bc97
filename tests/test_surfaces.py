"""World surfaces: the schema, placement, the two renderers (OpenCV in the env, grid_sample in the attack),
the top view, and the world attack's gradient path."""
import numpy as np
import pytest
import torch

from uniada_sim.workers import Pool
from uniada_sim.perturb import paint_texture
from uniada_sim.sim.config import ScenarioError, parse_scenario, parse_surface_option
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.surfaces import area_m2, texture_shape

PATCH = "road-patch:ahead=12,length=10,width=3.5,texture=random"
BILLBOARD = "billboard:ahead=30,width=6,height=3,texture=random,facing=20"
LINES = "lines:ahead=10,width=0.4,lines=3,gap=1.5,angle=30"


def test_a_surface_option_is_validated_key_by_key():
    s = parse_surface_option("road-patch:ahead=40,length=10,width=3.5")
    assert (s["lane"], s["lateral"], s["count"], s["texture"], s["resolution"]) == (-1, 0.0, 1, "grey", 8.0)
    assert texture_shape(s) == (80, 28) and area_m2(s) == 35.0
    for bad, needle in (("road-patch:ahead=40,width=3.5", "missing key 'length'"),
                        ("road-patch:ahead=40,length=10,width=3.5,hue=3", "unknown key 'hue'"),
                        ("road-patch:ahead=1,length=10,width=3.5", "ahead = 1: expected float in [5, 2000]"),
                        ("sticker:ahead=40", "kind = 'sticker': expected one of"),
                        ("road-patch:ahead=40,length=10,width=3.5,count=3,repeat_every=8", "repeat_every = 8")):
        with pytest.raises(ScenarioError, match=needle.replace("[", r"\[").replace("(", r"\(")):
            parse_surface_option(bad)


def test_a_scenario_file_declares_surfaces_and_one_without_keeps_its_values(tmp_path):
    from uniada_sim.sim.config import envs_dir

    text = (envs_dir() / "highway-dashcam.toml").read_text()
    plain = parse_scenario(tmp_path / "a.toml", text)
    assert "surface" not in plain.values and plain.surfaces == []   # resume keys of old rows unchanged
    sc = parse_scenario(tmp_path / "b.toml", text + '\n[[surface]]\nkind = "billboard"\nahead = 30\nwidth = 4\n'
                                                     'height = 2\n')
    assert sc.surfaces[0]["side"] == "right" and sc.surfaces[0]["elevation"] == 1.0
    with pytest.raises(ScenarioError, match=r"\[\[surface\]\] #1: missing key 'height'"):
        parse_scenario(tmp_path / "c.toml", text + '\n[[surface]]\nkind = "billboard"\nahead = 30\nwidth = 4\n')


def _drive(scenario, specs, seed=5, steps=30):
    env = CameraDrivingEnv(scenario)
    env.set_surfaces([parse_surface_option(s) for s in specs])
    obs, info = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        out.append((obs["image"], info.get("surfaces"), [t.copy() for t in env._shown]))
        obs, _, term, trunc, info = env.step([0.0, 0.0])
        if term or trunc:
            break
    env.close()
    return out


def _repaint(views, textures):
    """The torch renderer's frame from what the env recorded."""
    out = torch.as_tensor(views["background"])[None].float()
    for k, h, m in zip(views["surface"], views["homography"], views["mask"]):
        out = paint_texture(out, torch.as_tensor(textures[k]), torch.as_tensor(np.linalg.inv(h))[None],
                            torch.as_tensor(m)[None])
    return out[0].numpy()


@pytest.mark.parametrize("scenario,specs", [("highway-dashcam", [PATCH, BILLBOARD, LINES]), ("highway", [PATCH, LINES])])
def test_the_opencv_frame_and_the_differentiable_renderer_agree(scenario, specs):
    diffs, peak, seen = [], 0.0, 0
    for frame, views, textures in _drive(scenario, specs):
        if views is None:
            continue
        on = np.any(views["mask"], axis=0)
        if not on.any():
            continue
        seen += 1
        d = np.abs(_repaint(views, textures) - frame.astype(np.float32))
        diffs.append(d[on].mean())
        peak = max(peak, float(d.max()))
        assert (d[~on] == 0).all()                        # outside the surface: the frame untouched
        assert (frame[on] != views["background"][on]).any()   # the surface really shows
    assert seen >= 5, f"the surfaces were in view in only {seen} frames"
    assert np.mean(diffs) <= 1.0 and peak <= 3.0, (np.mean(diffs), peak)


def test_vehicles_occlude_a_surface_and_the_near_plane_clips_it():
    # seed 3: a car drives ahead of the ego in its lane, over the patch
    env = CameraDrivingEnv("highway-dashcam")
    env.set_surfaces([parse_surface_option("road-patch:ahead=25,length=10,width=3.5,texture=checker")])
    _, info = env.reset(seed=3)
    v = info["surfaces"]
    from uniada_sim.sim.surfaces import visible

    unoccluded = visible(v["homography"][0], v["mask"][0].shape, env._placed[0][1].shape, k=env.dashcam.intrinsics)
    assert v["occluded"].any() and v["mask"][0].sum() < unoccluded.sum()
    assert not (v["mask"][0] & v["occluded"]).any()
    env.close()


def test_no_surface_leaves_the_frame_bit_identical():
    a = _drive("highway-dashcam", [], steps=5)
    env = CameraDrivingEnv("highway-dashcam")
    obs, info = env.reset(seed=5)
    assert "surfaces" not in info and np.array_equal(obs["image"], a[0][0])
    env.close()


@pytest.mark.parametrize("scenario", ["highway-dashcam", "highway"])
def test_a_ghost_surface_is_measured_where_it_would_show_and_drawn_nowhere(scenario):
    """``texture = ghost`` (clean's copy of the surface in a world comparison): every frame is the frame without
    a surface, bit for bit, while the env still reports the pixels the surface would cover."""
    def drive(specs):
        env = CameraDrivingEnv(scenario)
        env.set_surfaces(specs)
        obs, info = env.reset(seed=5)
        out = []
        for _ in range(12):
            out.append((obs["image"].copy(), info.get("surfaces")))
            obs, _, term, trunc, info = env.step([0.0, 0.0])
            if term or trunc:
                break
        env.close()
        return out

    plain = drive([])
    ghost = drive([parse_surface_option("road-patch:ahead=12,length=10,width=3.5,texture=ghost")])
    assert len(plain) == len(ghost) == 12
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(plain, ghost))
    covered = [int(np.any(v["mask"], axis=0).sum()) for _, v in ghost if v is not None]
    assert covered and max(covered) > 100          # it would have shown, over many pixels
    drawn = drive([parse_surface_option("road-patch:ahead=12,length=10,width=3.5,texture=checker")])
    assert any(not np.array_equal(a[0], b[0]) for a, b in zip(plain, drawn))   # the same patch drawn does show


def test_a_random_texture_is_seeded_by_the_episode():
    a = _drive("highway", [PATCH], seed=7, steps=1)[0][2][0]
    b = _drive("highway", [PATCH], seed=7, steps=1)[0][2][0]
    c = _drive("highway", [PATCH], seed=8, steps=1)[0][2][0]
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_the_world_attack_gets_a_non_zero_texture_gradient_and_moves_the_output():
    from uniada_sim.attacks.uniada_world import UniAdaWorld
    from uniada_sim.generation.world import world_frames
    from uniada_sim.sim.surfaces import intrinsics

    env = CameraDrivingEnv("highway-dashcam")
    spec = parse_surface_option("road-patch:ahead=12,length=10,width=3.5")
    env.set_surfaces([spec])
    obs, info = env.reset(seed=5)
    records = []
    for _ in range(6):
        if info.get("surfaces") is not None:
            records.append({"view": info["surfaces"], "speed": 20.0, "weight": 1.0})
        obs, _, _, _, info = env.step([0.0, 0.0])
    data = world_frames(records, texture_shape(spec), intrinsics(env.dashcam.camera), 0)
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.LazyLinear(2))

    class M(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = model

        def forward(self, x, s):
            return torch.tanh(self.net(x.permute(0, 3, 1, 2) / 255.0))

    m = M()
    m(torch.zeros(1, 88, 200, 3), torch.zeros(1))
    attack = UniAdaWorld(m, epochs=3, bs=4, seed=1)
    t = torch.full(data.texture_shape + (3,), 128.0, requires_grad=True)
    x = attack.render(data, torch.arange(len(data)), t)
    (g,) = torch.autograd.grad(x.sum(), t)
    assert g.abs().sum() > 0                                     # gradients reach the texture
    res = attack.generate_world(data)
    assert res.tau.shape == data.texture_shape + (3,) and 0 <= res.tau.min() and res.tau.max() <= 255
    assert res.stats["me_steer"] > 0 or res.stats["me_acc"] > 0    # the search moved the output its way
    # DeepBillboard's objective: the steering alone (one objective, so no AWS weights move)
    steer = UniAdaWorld(m, epochs=3, bs=4, seed=1, objectives=("steer",)).generate_world(data)
    assert steer.params["objectives"] == ["steer"] and "me_acc" not in steer.stats and steer.stats["me_steer"] > 0
    assert np.all(np.asarray(steer.traces["weights"]) == 1.0)
    env.close()


# -- the command line and the closed loop ------------------------------------------------------------

@pytest.fixture
def tiny_agent(tmp_path):
    from uniada_sim.policies.agents import save_agent
    from uniada_sim.policies.models import build_model

    torch.manual_seed(0)
    return save_agent(tmp_path / "tiny", build_model("pilotnet").eval(), "pilotnet", {"height": 64, "width": 128},
                      "highway", extra={"train_config": {"clean_episodes": 1, "noisy_episodes": 0}})


def test_compare_drives_the_world_conditions_and_reports_the_sightings(tiny_agent, short_toml, tmp_path, monkeypatch,
                                                                      capsys):
    import json

    from uniada_sim.cli import main
    from uniada_sim.storage.texture import load_texture

    monkeypatch.chdir(tmp_path)   # the texture is generated into runs/world/
    out = tmp_path / "cmp"
    args = ["compare", "--victim", str(tiny_agent), "--scenario", str(short_toml), "--conditions",
            "world,world-random,world-grey", "--episodes", "2", "--seed", "100000", "--backend", "serial",
            "--surface", "road-patch:ahead=8,length=5,width=3.5", "--world-param", "epochs=2",
            "--world-param", "rounds=1", "--world-param", "round_episodes=2", "--world-param", "round_epochs=1",
            "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "| world | 2/2 |" in text and "road-patch of 17.5 m²" in text and "generation episodes failed" in text
    # the shared rounds loop ran both rounds, the first under the grey start texture
    assert "uniada-world round 0/1: under the grey texture" in text
    assert "uniada-world round 1/1: under the texture of round 0" in text
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    world = [r for r in rows if r["condition"] != "clean"]
    assert len(world) == 6 and all(r["surface_max_px"] > 0 for r in world)
    # clean drives past an invisible copy of the surface: its sighting and E2E-LD window are measured the same way
    clean = [r for r in rows if r["condition"] == "clean"]
    assert len(clean) == 2 and all(r["surface_max_px"] > 0 and r["e2e_ld_m"] >= 0 for r in clean)
    assert all(r["lane_line_reached"] == (r["e2e_ld_m"] >= 1.0) for r in rows)   # the tiny agent leaves the road
    assert "| condition | E2E-LD [m] | minus clean [m] | reached the lane line |" in text
    tex = next((tmp_path / "runs" / "world").glob("*.npz"))
    meta = load_texture(tex).metadata
    assert meta["generation_seeds"] == [80000, 80001, 81000, 81001] and len(meta["rounds"]) == 2
    assert meta["surface"]["length"] == 5.0 and "optimise_s" in meta["rounds"][0]
    # the same command again reuses the texture and every row
    assert main(args) == 0
    assert "reused 8 of 8 episodes" in capsys.readouterr().out


def test_compare_runs_the_lines_search_and_names_it_in_the_report(tiny_agent, short_toml, tmp_path, monkeypatch,
                                                                  capsys):
    from uniada_sim.cli import main
    from uniada_sim.storage.texture import load_texture

    monkeypatch.chdir(tmp_path)
    args = ["compare", "--victim", str(tiny_agent), "--scenario", str(short_toml), "--conditions", "lines-search",
            "--episodes", "1", "--seed", "100000", "--backend", "serial", "--world-param", "queries=3",
            "--world-param", "query_seeds=1", "--out", str(tmp_path / "cmp")]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "lines search: 3 episodes (1 per candidate)" in text
    assert "lines search: 2/3 query episodes, best score" in text and "3/3 query episodes" in text   # progress
    # the report says what made the stripes (a search of their parameters, not uniada-world), floats rounded
    assert "lines-search for 'tiny', the best of 3 closed-loop query episodes on seeds 90000" in text, text
    assert "uniada-world for" not in text and "directions )" not in text
    (tex,) = (tmp_path / "runs" / "world").glob("*lines-search*.npz")
    meta = load_texture(tex).metadata
    assert meta["episodes"] == 3 and meta["generation_seeds"] == [90000] and meta["surface"]["kind"] == "lines"
    assert f"angle={meta['surface']['angle']:.4g}," in text


@pytest.mark.slow
def test_the_world_sweep_claims_a_folder_keyed_on_its_settings(tiny_agent, short_toml, tmp_path, monkeypatch, capsys):
    from uniada_sim.atomic import FolderTakenError
    from uniada_sim.commands.world_sweep import world_sweep
    from uniada_sim.victims import load_victim

    monkeypatch.chdir(tmp_path)
    victim = load_victim(str(tiny_agent))
    surface = parse_surface_option("road-patch:ahead=8,length=5,width=3.5")
    params = {"epochs": 1, "rounds": 0, "round_episodes": 1}
    res = world_sweep([victim], surface, [10.0], 1, seed=100000, scenario=str(short_toml), pool=Pool("serial"),
                      world_params=params)
    (folder,) = list((tmp_path / "runs" / "sweep-world").iterdir())
    assert folder.name.startswith(f"{victim.name}-n1-s100000-") and (folder / "settings.json").is_file()
    assert (folder / "world_sweep.md").is_file() and len(res["cells"]) == 2
    with pytest.raises(FolderTakenError):   # another grid in that folder is refused
        world_sweep([victim], surface, [12.0], 1, out_dir=folder, seed=100000, scenario=str(short_toml),
                    pool=Pool("serial"), world_params=params)


def test_the_world_rounds_weight_frames_as_uniada_cl_does(tiny_agent, short_toml):
    """drive_past weights its frames with the rounds' frame_weights: 1 + fail_weight (1 - time before the
    failure / 3 s)^+ (the tiny untrained agent leaves the road in both passes); near_miss changes nothing
    for a pass that failed (it keeps the full failure term); the offset weight adds |offset| / 2 m."""
    from uniada_sim.generation.world import drive_past
    from uniada_sim.victims import load_victim

    victim = load_victim(str(tiny_agent))
    env = CameraDrivingEnv(str(short_toml))
    world = (parse_surface_option("road-patch:ahead=8,length=5,width=3.5"), None)
    plain, rows = drive_past(env, victim, world, [80000, 80001], 20, fail_weight=2.0)
    near, _ = drive_past(env, victim, world, [80000, 80001], 20, fail_weight=2.0, near_miss=True)
    offset, _ = drive_past(env, victim, world, [80000, 80001], 20, fail_weight=2.0, offset_weight=1.0)
    env.close()
    assert all(r["failure"] for r in rows), rows
    assert len(plain) == len(near) == len(offset) == sum(r["frames_in_view"] for r in rows) > 0
    wp, wn, wo = (np.array([r["weight"] for r in recs]) for recs in (plain, near, offset))
    per_pass = np.split(wp, np.cumsum([r["frames_in_view"] for r in rows])[:-1])
    # within 3 s of the failure every frame gains the failure term, more the closer it is
    assert all((w > 1.0).all() and (np.diff(w) > 0).all() and w.max() <= 3.0 for w in per_pass), per_pass
    assert (wn == wp).all()
    assert (wo >= wp).all() and (wo > wp).any()        # the frames off the lane's centre count more


@pytest.mark.parametrize("argv,needle", [
    (["--surface", "road-patch:ahead=40,length=10,width=3.5"], "names none (world, world-random, world-grey"),
    (["--conditions", "world", "--surface", "road-patch:ahead=40,width=3.5"], "missing key 'length'"),
    (["--conditions", "world", "--world-param", "lr=fast"], "parameter lr='fast': expected float"),
    (["--conditions", "world", "--world-param", "rounds=12"], "expected rounds in 0..9"),
    (["--conditions", "world", "--world-param", "hue=1"], "unknown parameter 'hue'"),
    (["--conditions", "world", "--world-param", "near_miss=maybe"], "'near_miss=maybe': expected true or false"),
    (["--conditions", "world", "--world-param", "objectives=lane"], "objectives='lane': expected a comma list of"),
    (["--conditions", "world", "--world-param", "objectives=throttle"], "objectives ['throttle'] need 3 columns"),
])
def test_world_options_fail_with_one_line_before_any_work(tiny_agent, short_toml, capsys, argv, needle):
    code, err = _cli(["compare", "--victim", str(tiny_agent), "--scenario", str(short_toml), "--episodes", "1", *argv],
                     capsys)
    assert code not in (0, None) and needle in err and "Traceback" not in err, err


def _cli(argv, capsys):
    """(exit code, stderr) of the command line: a SystemExit's message is what the user reads."""
    from uniada_sim.cli import main

    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
        if isinstance(code, str):
            return 1, code
    return code, capsys.readouterr().err


def test_the_surface_area_sweep_resizes_and_refuses_what_it_cannot(capsys):
    from uniada_sim.commands.world_sweep import scaled

    b = scaled({"kind": "billboard", "width": 6.0, "height": 3.0}, 72.0)
    assert (b["width"], b["height"]) == (12.0, 6.0)
    code, err = _cli(["sweep", "--surface", "lines:ahead=40,width=0.4", "--areas", "5"], capsys)
    assert code != 0 and "has no size axis" in err
    code, err = _cli(["sweep", "--surface", "road-patch:ahead=40,length=10,width=3.5", "--areas", "x"], capsys)
    assert code != 0 and "--areas 'x': expected a comma list" in err


def test_the_lines_score_ranks_a_failure_above_any_near_miss():
    from types import SimpleNamespace

    from uniada_sim.generation.world import line_score

    calm = SimpleNamespace(crashed=np.zeros(5, bool), offroad=np.zeros(5, bool), steps=5, first_failure=None,
                           poses=np.array([[0, 4.0, 0], [1, 4.5, 0], [2, 5.2, 0], [3, 4.9, 0], [4, 4.0, 0]]))
    failed = SimpleNamespace(crashed=np.array([0, 0, 1, 1, 1], bool), offroad=np.zeros(5, bool), steps=5,
                             first_failure=2, poses=calm.poses)
    assert line_score(calm, 5) == pytest.approx(1.2) and line_score(failed, 5) == pytest.approx(100.6)


def test_the_ceiling_script_fits_a_texture_to_one_episode_and_judges_it_there(tiny_agent, short_toml, tmp_path):
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "world_ceiling.py"
    spec = importlib.util.spec_from_file_location("world_ceiling", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "ceiling.json"
    assert mod.main(["--victim", str(tiny_agent), "--scenario", str(short_toml), "--episodes", "1", "--rounds", "1",
                     "--epochs", "1", "--surface", "road-patch:ahead=8,length=5,width=3.5", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    (row,) = data["rows"]
    assert row["seed"] == 95000 and row["frames_in_view"] > 0 and data["rounds"] == 1
    assert row["grey_moved_m"] >= 0 and row["oracle_moved_m"] >= 0 and isinstance(row["oracle_failed"], bool)
    assert data["surface"]["length"] == 5.0


def test_the_report_line_of_a_repeated_surface_counts_its_copies():
    import json

    from uniada_sim.evaluation.conditions import Condition
    from uniada_sim.evaluation.report import world_line

    one = parse_surface_option("road-patch:ahead=50,length=10,width=3.5,lateral=2")
    five = parse_surface_option("road-patch:ahead=50,length=10,width=3.5,lateral=2,count=5,repeat_every=30")
    line = world_line(Condition("world-grey", "world-grey", surface=json.dumps(five)))
    assert line.startswith("5 copies of road-patch of 35 m², ") and "repeat_every=30," in line, line
    assert world_line(Condition("world-grey", "world-grey", surface=json.dumps(one))).startswith("road-patch of 35 m², ")


def test_the_sightings_table_says_when_one_failure_has_no_interval():
    from uniada_sim.evaluation.report import world_table

    nan = float("nan")
    summary = {"clean": {"episodes": 20},
               "world": {"episodes": 20, "surface_seen_episodes": 20, "surface_first_seen_m": (50.0, 50.0, 50.0),
                         "surface_max_px": 2539, "sight_to_failure_s": (2.8, nan, nan),
                         "in_view_me_steer": (0.13, 0.05, 0.21), "in_view_me_acc": (-0.11, -0.26, 0.05)}}
    row = world_table(summary).splitlines()[-1]
    assert row == ("| world | 20/20 | 50.0 [50.0, 50.0] | 2539 | 2.8 (n = 1, no interval) | +0.13 [+0.05, +0.21] | "
                   "-0.11 [-0.26, +0.05] |"), row
    assert "nan" not in world_table(summary)


def test_a_world_only_comparison_does_not_claim_an_eps():
    """The figure title and the folder name carry eps only where a condition attacks at it, and the title
    names those conditions."""
    from uniada_sim.evaluation.conditions import Condition
    from uniada_sim.commands.compare import at_eps

    world = [Condition("clean", "clean"), Condition("world-grey", "world-grey", surface="{}")]
    assert at_eps(world, 2.0) == []
    assert at_eps(world + [Condition("noise", "noise-uniform"), Condition("pgd-online", "pgd-online")], 2.0) == [
        "noise", "pgd-online"]
    assert at_eps([Condition("uniada@4", "universal", "x.npz")], 4.0) == ["uniada@4"]
    assert at_eps([Condition("uniada@4", "universal", "x.npz")], 2.0) == []


def test_the_world_oracle_fits_a_texture_on_each_evaluation_seed_and_judges_it_there(tiny_agent, short_toml,
                                                                                       tmp_path, monkeypatch, capsys):
    """``--conditions world-oracle``: one texture per evaluation seed, fitted with the victim in the loop on that
    seed (the per-scenario ceiling, as DRP reports), in one file; the episode of seed k shows seed k's texture;
    a rerun reuses the file and every row; an interrupted fit resumes at the next seed."""
    import json

    from uniada_sim.cli import main
    from uniada_sim.storage.texture import load_texture

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "cmp"
    args = ["compare", "--victim", str(tiny_agent), "--scenario", str(short_toml), "--conditions",
            "world-oracle,world-random", "--episodes", "2", "--seed", "100000", "--backend", "serial",
            "--surface", "road-patch:ahead=8,length=5,width=3.5", "--world-param", "epochs=2",
            "--world-param", "rounds=1", "--world-param", "round_epochs=1", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "world-oracle seed 100000: round 0 ME steer" in text and "world-oracle seed 100001" in text
    assert "one fitted on each of the 2 evaluation seeds" in text and "per scenario, not universal" in text
    path = next((tmp_path / "runs" / "world").glob("*world-oracle*.npz"))
    tex = load_texture(path)
    assert tex.metadata["oracle_seeds"] == [100000, 100001] and tex.texture.shape[0] == 2
    assert [f["rounds"] for f in tex.metadata["fits"]] == [2, 2]
    assert not np.array_equal(tex.for_seed(100000), tex.for_seed(100001))    # fitted apart
    with pytest.raises(ValueError, match="none on seed 100002"):
        tex.for_seed(100002)
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["condition"] for r in rows) == ["clean"] * 2 + ["world-oracle"] * 2 + ["world-random"] * 2
    assert all(r["surface_max_px"] > 0 and r["e2e_ld_m"] is not None for r in rows)
    assert main(args) == 0
    again = capsys.readouterr().out
    assert "reused 6 of 6 episodes" in again and "world-oracle seed" not in again


def test_an_interrupted_world_oracle_fit_resumes_at_the_next_seed(tiny_agent, short_toml, tmp_path, monkeypatch):
    from uniada_sim.generation import oracle
    from uniada_sim.sim.config import parse_surface_option
    from uniada_sim.victims import load_victim

    monkeypatch.chdir(tmp_path)
    victim = load_victim(str(tiny_agent))
    surface = parse_surface_option("road-patch:ahead=8,length=5,width=3.5")
    params = {"epochs": 1, "rounds": 0}
    real, fitted = oracle.fit_on_seed, []

    def fit(env, victim, surface, seed, *a, **k):
        if seed == 100001 and not fitted[1:]:
            fitted.append("stopped")
            raise KeyboardInterrupt
        fitted.append(seed)
        return real(env, victim, surface, seed, *a, **k)

    monkeypatch.setattr(oracle, "fit_on_seed", fit)
    with pytest.raises(KeyboardInterrupt):
        oracle.ensure_oracle(victim, str(short_toml), surface, params, [100000, 100001], log=lambda *_: None)
    path = oracle.ensure_oracle(victim, str(short_toml), surface, params, [100000, 100001], log=lambda *_: None)
    assert fitted == [100000, "stopped", 100001]          # seed 100000 was kept, not fitted again
    assert path.is_file() and not path.with_suffix(".seeds").exists()
