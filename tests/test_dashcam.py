"""The dashcam view: projection geometry against hand-computed points, occlusion, culling, determinism and
the scenario keys."""
import math

import numpy as np
import pytest

from uniada_sim.sim.dashcam import (ASPHALT, GRASS, MARKING, SHOULDER, VEHICLE_HEIGHT_M, DashcamRenderer, Pinhole,
                                    clip_near)

CAM = Pinhole(height=88, width=200, fov=90.0, pitch=8.0, mount_height=1.4, mount_forward=1.0)
DASHCAM = {"camera": {"height": 88, "width": 200, "view": "dashcam", "fov": 90.0, "pitch": 8.0,
                      "mount_height": 1.4, "mount_forward": 1.0}}


class Ego:
    def __init__(self, x=100.0, y=0.0, heading=0.0):
        self.position, self.heading = np.array([x, y]), heading


def one_lane_road(vehicles=()):
    """A straight 4 m lane along +x from 0 to 1000 m, solid edges, centred on y = 0."""
    from highway_env.road.lane import LineType, StraightLane
    from highway_env.road.road import Road, RoadNetwork

    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [1000, 0], line_types=(LineType.CONTINUOUS_LINE,) * 2))
    road = Road(network=net)
    return road


def add_vehicle(road, x, y=0.0, colour=None):
    from highway_env.vehicle.kinematics import Vehicle

    v = Vehicle(road, np.array([x, y], float), heading=0.0)
    if colour:
        v.color = colour
    road.vehicles.append(v)
    return v


def ground_pixel(d: float, b: float) -> tuple[int, int]:
    """(row, column) of the ground point d m ahead of the camera and b m to its right, by hand."""
    p = math.radians(CAM.pitch)
    h, f = CAM.mount_height, (200 / 2) / math.tan(math.radians(45))
    z = d * math.cos(p) + h * math.sin(p)
    y = h * math.cos(p) - d * math.sin(p)
    return round(43.5 + f * y / z), round(99.5 + f * b / z)


def test_projection_matches_the_hand_computed_pinhole():
    assert CAM.focal == pytest.approx(100.0)
    assert CAM.horizon_row() == pytest.approx(43.5 - 100 * math.tan(math.radians(8)))
    pts = np.array([[101.0 + 10.0, 1.5, 0.0], [101.0 + 30.0, -2.0, 0.0]])   # camera at x = 101 (1 m mount)
    uv = CAM.project(CAM.to_camera(pts, (100.0, 0.0, 0.0)))
    for (d, b), (col, row) in zip(((10.0, 1.5), (30.0, -2.0)), uv):
        assert (round(row), round(col)) == ground_pixel(d, b)
    # turning the ego by 90 degrees turns the world with it: a point ahead stays ahead
    turned = CAM.project(CAM.to_camera(np.array([[100.0, 1.0 + 10.0, 0.0]]), (100.0, 0.0, math.pi / 2)))
    assert turned[0] == pytest.approx(uv[0] - [CAM.focal * 1.5 / CAM.to_camera(pts, (100.0, 0, 0))[0, 2], 0])


def test_lane_markings_land_on_the_hand_computed_rows():
    img = DashcamRenderer(CAM).render(one_lane_road(), Ego())
    assert img.shape == (88, 200, 3) and img.dtype == np.uint8
    for d in (5.0, 10.0, 20.0):
        row, col = ground_pixel(d, 2.0)                      # the right solid edge, 2 m right of the centre
        assert tuple(img[row, col]) == MARKING, d
        row, col = ground_pixel(d, -2.0)
        assert tuple(img[row, col]) == MARKING, d
        row, col = ground_pixel(d, 0.0)
        assert tuple(img[row, col]) == ASPHALT, d
        row, col = ground_pixel(d, 2.9)                      # beyond the edge: the gravel shoulder
        assert tuple(img[row, col]) == SHOULDER, d
        row, col = ground_pixel(d, 4.5)                      # beyond the shoulder: grass
        assert tuple(img[row, col]) == GRASS, d
    above = math.floor(CAM.horizon_row()) - 1
    assert (img[:above, :, 1] > img[:above, :, 0]).all() and (img[:above, :, 2] > 150).all()  # sky


def _pixels(img, colour):
    return int((img == np.array(colour, np.uint8)).all(axis=2).sum())


def test_a_vehicle_ahead_grows_as_the_gap_shrinks_and_has_its_projected_height():
    red = (220, 30, 30)
    sizes, heights = [], []
    for gap in (40.0, 20.0, 10.0):
        road = one_lane_road()
        add_vehicle(road, 101.0 + gap + 2.5, colour=red)    # rear face `gap` m ahead of the camera
        img = DashcamRenderer(CAM).render(road, Ego())
        rear = np.round(np.array(red) * 0.85).astype(int)
        mask = (np.abs(img.astype(int) - rear) <= 1).all(axis=2)
        rows = np.flatnonzero(mask.any(axis=1))
        sizes.append(int(mask.sum()))
        heights.append(rows.max() - rows.min() + 1)
        top = CAM.project(CAM.to_camera(np.array([[101.0 + gap, 0.0, VEHICLE_HEIGHT_M]]), (100.0, 0.0, 0.0)))[0, 1]
        bottom = CAM.project(CAM.to_camera(np.array([[101.0 + gap, 0.0, 0.0]]), (100.0, 0.0, 0.0)))[0, 1]
        assert abs(heights[-1] - (bottom - top)) <= 1.5, (gap, heights[-1], bottom - top)
    assert sizes[0] < sizes[1] < sizes[2] and heights[0] < heights[1] < heights[2]


def test_a_vehicle_behind_the_camera_is_not_drawn():
    empty = DashcamRenderer(CAM).render(one_lane_road(), Ego())
    road = one_lane_road()
    add_vehicle(road, 100.0 - 12.0, colour=(220, 30, 30))
    assert np.array_equal(DashcamRenderer(CAM).render(road, Ego()), empty)
    road = one_lane_road()
    add_vehicle(road, 100.0 + 2.0, y=0.0, colour=(220, 30, 30))  # straddling the near plane: clipped, no error
    assert DashcamRenderer(CAM).render(road, Ego()).shape == (88, 200, 3)


def test_nearer_vehicles_occlude_farther_ones():
    red, blue = (220, 30, 30), (30, 30, 220)
    far_only = one_lane_road()
    add_vehicle(far_only, 130.0, y=1.8, colour=blue)
    alone = _pixels(DashcamRenderer(CAM).render(far_only, Ego()), np.round(np.array(blue) * 0.85))
    both = one_lane_road()
    add_vehicle(both, 115.0, y=0.0, colour=red)             # the near one first: drawing in list order would fail
    add_vehicle(both, 130.0, y=1.8, colour=blue)
    img = DashcamRenderer(CAM).render(both, Ego())
    hidden = _pixels(img, np.round(np.array(blue) * 0.85))
    assert 0 < hidden < alone                                # partly hidden behind the nearer box
    row, col = ground_pixel(115.0 - 2.5 - 101.0, 0.0)
    assert tuple(img[row - 2, col]) == tuple(np.round(np.array(red) * 0.85).astype(int))


def test_clip_near_keeps_the_front_part():
    poly = np.array([[-1.0, 0.0, -2.0], [1.0, 0.0, -2.0], [1.0, 0.0, 4.0], [-1.0, 0.0, 4.0]])
    out = clip_near(poly, 1.0)
    assert (out[:, 2] >= 1.0 - 1e-9).all() and len(out) == 4
    assert len(clip_near(poly - [0, 0, 10.0], 1.0)) == 0


def test_the_dashcam_env_is_deterministic_and_renders_every_road():
    from uniada_sim.sim.env import CameraDrivingEnv

    a = CameraDrivingEnv("highway", overrides={**DASHCAM, "episode": {"duration": 2}})
    b = CameraDrivingEnv("highway", overrides={**DASHCAM, "episode": {"duration": 2}})
    fa, fb = a.reset(seed=4)[0]["image"], b.reset(seed=4)[0]["image"]
    assert fa.shape == (88, 200, 3) and np.array_equal(fa, fb)
    for _ in range(3):
        fa, fb = a.step([0.2, 0.0])[0]["image"], b.step([0.2, 0.0])[0]["image"]
    assert np.array_equal(fa, fb) and fa.std() > 10
    # the racetrack's circular lanes and the intersection's junction go through the same quads
    for scenario in ("racetrack", "intersection", "merge"):
        frame = CameraDrivingEnv(scenario, overrides=DASHCAM).reset(seed=0)[0]["image"]
        assert (frame == np.array(MARKING, np.uint8)).all(axis=2).sum() > 50, scenario
        assert (frame == np.array(ASPHALT, np.uint8)).all(axis=2).mean() > 0.1, scenario


@pytest.mark.parametrize("change, message", [
    ({"view": "dashcam", "fov": None}, "[camera] view = 'dashcam' needs key 'fov': expected float in [20, 150]"),
    ({"view": "topdown", "fov": 90.0}, "[camera] fov = 90.0: applies to view = 'dashcam' only"),
    ({"view": "fisheye"}, "[camera] view = 'fisheye': expected one of ['topdown', 'dashcam']"),
    ({"view": "dashcam", "pitch": 60.0}, "[camera] pitch = 60.0: expected float in [-10, 45]"),
])
def test_camera_keys_are_validated(change, message):
    from uniada_sim.sim.config import ScenarioError, load_scenario

    cam = {**DASHCAM["camera"], **change}
    cam = {k: v for k, v in cam.items() if v is not None}
    with pytest.raises(ScenarioError) as err:
        if change.get("view") == "topdown":
            cam = {"view": "topdown", "fov": 90.0}
        load_scenario("highway", overrides={"camera": cam})
    assert message in str(err.value)


def test_topdown_stays_the_default():
    from uniada_sim.sim.config import load_scenario

    assert load_scenario("highway")["camera"]["view"] == "topdown"


def test_steering_arrows_start_at_the_bottom_centre_of_a_dashcam_frame():
    from uniada_sim.video import CAPTION_H, GREEN, _panel

    frame = np.full((88, 200, 3), 80, np.uint8)
    step = (frame, np.array([0.0, 0.0]), np.array([0.0, 0.0]), 20.0, {})
    img = _panel(step, 0, "clean", 2, 8.6, {"view": "dashcam"}, 5.0, None, None, False)[CAPTION_H:]
    rows, cols = np.nonzero((np.abs(img.astype(int) - GREEN) <= 40).all(axis=2))
    assert abs(cols.mean() - 200) < 4                        # straight ahead: up the middle of the frame
    assert rows.max() >= 2 * 88 - 6 and rows.min() < 2 * 88 - 40


def test_a_dashcam_victim_goes_through_drive_attack_offline_and_compare(tmp_path, monkeypatch, capsys):
    """Everything downstream takes the dashcam frame as it comes: a PilotNet of DAVE-2's 66x200 input."""
    import json

    import torch

    from uniada_sim.cli import main
    from uniada_sim.policies.agents import save_agent
    from uniada_sim.policies.models import build_model
    from uniada_sim.sim.config import envs_dir
    from uniada_sim.storage.artifact import load_perturbation
    from uniada_sim.storage.recording import Recording

    monkeypatch.chdir(tmp_path)
    text = (envs_dir() / "highway-dashcam-dave.toml").read_text()
    short = tmp_path / "dash.toml"
    short.write_text(text.replace("duration = 40 ", "duration = 2 ").replace("vehicles_count = 20", "vehicles_count = 5"))
    torch.manual_seed(0)
    agent = save_agent(tmp_path / "dave", build_model("pilotnet", height=66, width=200).eval(), "pilotnet",
                       {"height": 66, "width": 200}, "highway-dashcam-dave")
    common = ["--victim", str(agent), "--scenario", str(short)]
    assert main(["drive", *common, "--episodes", "1", "--conditions", "clean", "--backend", "serial",
                 "--record", "rec.h5"]) == 0
    with Recording(tmp_path / "rec.h5") as r:
        assert tuple(r.frame_shape) == (66, 200, 3)
    assert main(["attack", "--victim", str(agent), "--recording", "rec.h5", "--method", "uniada", "--eps", "8",
                 "--param", "epochs=3", "--out", "p.npz"]) == 0
    pert = load_perturbation(tmp_path / "p.npz")
    assert pert.tau.shape == (66, 200, 3) and 0 < abs(pert.tau).max() <= 8
    assert main(["offline", "--victim", str(agent), "--recording", "rec.h5", "--methods", "fgsm", "--eps", "8",
                 "--runs", "1", "--out", "off"]) == 0
    assert pert.metadata["generation_seeds"] == [100000]          # the recorded episode's seed
    with pytest.raises(SystemExit, match=r"p.npz: generated on seeds \[100000\], which are evaluation seeds"):
        main(["compare", *common, "--perturbation", "p.npz", "--episodes", "1", "--backend", "serial"])
    assert main(["compare", *common, "--perturbation", "p.npz", "--conditions", "fgsm-online", "--eps", "8",
                 "--episodes", "1", "--seed", "100001", "--backend", "serial", "--out", "cmp"]) == 0
    rows = [json.loads(line) for line in (tmp_path / "cmp/episodes.jsonl").read_text().splitlines()]
    assert sorted(r["condition"] for r in rows) == ["clean", "fgsm-online", "p"]
    assert any(r["online_me_steer_deg"] != 0 for r in rows if r["condition"] == "fgsm-online")
