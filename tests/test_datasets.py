import json
import os
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from uniada_sim.storage.datasets import DatasetError, load_clip
from uniada_sim.victims.coil import CoILModel

CLIPS = Path(os.environ.get("UNIADA_CLIPS", Path(__file__).resolve().parents[2] / "shared/datasets/uniada-clips"))


def _img(h=8, w=12, value=0):
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = value          # red channel carries the frame's identity
    img[..., 2] = 200            # blue constant: catches BGR/RGB swaps
    return img


def _write(path, rgb):
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def test_carla100_order_channels_and_labels(tmp_path):
    for i in (2, 10, 1):  # numeric order must win over string order
        _write(tmp_path / f"CentralRGB_{i:05d}.png", _img(value=i * 10))
        (tmp_path / f"measurements_{i:05d}.json").write_text(json.dumps(
            {"steer": 0.1 * i, "throttle": 0.5, "brake": 0.0, "directions": 3.0,
             "playerMeasurements": {"forwardSpeed": float(i)}}))
    clip = load_clip(f"carla100:{tmp_path}")
    assert clip.frames.shape == (3, 8, 12, 3)
    assert clip.frames[:, 0, 0, 0].tolist() == [10, 20, 100] and (clip.frames[..., 2] == 200).all()
    np.testing.assert_allclose(clip.labels["speed_ms"], [1, 2, 10])
    np.testing.assert_allclose(clip.labels["steering_rad"], np.radians([7, 14, 70]))
    assert clip.labels["command"].tolist() == [3, 3, 3]


def test_carla100_bad_inputs_name_the_file(tmp_path):
    _write(tmp_path / "CentralRGB_00001.png", _img())
    with pytest.raises(DatasetError, match="measurements_00001.json: missing measurements"):
        load_clip(f"carla100:{tmp_path}")
    (tmp_path / "measurements_00001.json").write_text("{bad")
    with pytest.raises(DatasetError, match="measurements_00001.json: not valid JSON"):
        load_clip(f"carla100:{tmp_path}")
    (tmp_path / "measurements_00001.json").write_text(json.dumps({"steer": 0, "throttle": 0, "brake": 0}))
    with pytest.raises(DatasetError, match="missing field 'directions'"):
        load_clip(f"carla100:{tmp_path}")
    (tmp_path / "measurements_00001.json").write_text(json.dumps({"steer": 0, "throttle": 0, "brake": 0, "directions": 2}))
    (tmp_path / "measurements_00002.json").write_text("{}")
    with pytest.raises(DatasetError, match="measurements_00002.json: measurements without a frame"):
        load_clip(f"carla100:{tmp_path}")
    (tmp_path / "measurements_00002.json").unlink()
    (tmp_path / "CentralRGB_00003.png").write_bytes(b"not a png")
    (tmp_path / "measurements_00003.json").write_text(json.dumps({"steer": 0, "throttle": 0, "brake": 0, "directions": 2}))
    with pytest.raises(DatasetError, match="CentralRGB_00003.png: cannot decode image"):
        load_clip(f"carla100:{tmp_path}")


def test_coil_h5(tmp_path):
    path = tmp_path / "data.h5"
    targets = np.zeros((4, 28), np.float32)
    targets[:, 0], targets[:, 10], targets[:, 24] = [0.1, 0.2, 0.3, 0.4], 5.0, 4
    with h5py.File(path, "w") as f:
        f["rgb"] = np.stack([_img(88, 200, v) for v in range(4)])
        f["targets"] = targets
    clip = load_clip(f"coil-h5:{path}")
    assert clip.frames.shape == (4, 88, 200, 3) and clip.labels["command"].tolist() == [4] * 4
    np.testing.assert_allclose(clip.labels["speed_ms"], 5.0)
    with h5py.File(path, "w") as f:
        f["rgb"] = np.zeros((4, 8, 8, 3), np.uint8)
        f["targets"] = np.zeros((3, 28))
    with pytest.raises(DatasetError, match="'targets' is \\(3, 28\\)"):
        load_clip(f"coil-h5:{path}")


def test_udacity_csv_and_bare_frames(tmp_path):
    (tmp_path / "center").mkdir()
    rows = ["index,timestamp,width,height,frame_id,filename,angle,torque,speed,lat,long,alt"]
    for k, ts in enumerate((300, 100, 200)):
        _write(tmp_path / "center" / f"{ts}.jpg", _img(value=ts // 2))
        rows.append(f"{k},{ts},12,8,center_camera,center/{ts}.jpg,{0.1 * k},0,{k + 1.0},0,0,0")
    rows.append("9,150,12,8,left_camera,left/150.jpg,0,0,0,0,0,0")  # other cameras are skipped
    (tmp_path / "interpolated.csv").write_text("\n".join(rows))
    clip = load_clip(f"udacity:{tmp_path}")
    assert len(clip) == 3 and clip.names == ["100.jpg", "200.jpg", "300.jpg"]
    np.testing.assert_allclose(clip.labels["speed_ms"], [2, 3, 1])
    (tmp_path / "interpolated.csv").write_text("timestamp,filename\n1,x.jpg")
    with pytest.raises(DatasetError, match="interpolated.csv: missing columns \\['angle', 'speed'\\]"):
        load_clip(f"udacity:{tmp_path}")
    bare = tmp_path / "bare"
    bare.mkdir()
    for ts in (1000, 20):
        _write(bare / f"{ts}.jpg", _img())
    assert load_clip(f"udacity:{bare}").names == ["20.jpg", "1000.jpg"]


def test_dave_angles_and_attack_surface(tmp_path):
    for i in (9, 10):
        _write(tmp_path / f"{i}.jpg", _img(16, 16))
    (tmp_path / "data.txt").write_text("9.jpg 10.0\n10.jpg -5.0\n")
    (tmp_path / "coordinates.txt").write_text("0 2 2 10 2 2 10 10 10\n1 0 0 4 0 0 4 4 4\n")
    clip = load_clip(f"dave:{tmp_path}")
    np.testing.assert_allclose(clip.labels["steering_rad"], np.radians([10, -5]))
    assert clip.mask.shape == (2, 16, 16) and clip.mask[0, 5, 5] == 1 and clip.mask[0, 14, 14] == 0
    (tmp_path / "data.txt").write_text("9.jpg ten\n")
    with pytest.raises(DatasetError, match="data.txt:1: angle 'ten' is not a number"):
        load_clip(f"dave:{tmp_path}")


def test_kitti_and_video_and_frames(tmp_path):
    img_dir, oxts_dir = tmp_path / "image_02" / "data", tmp_path / "oxts" / "data"
    img_dir.mkdir(parents=True)
    oxts_dir.mkdir(parents=True)
    for i in range(3):
        _write(img_dir / f"{i:010d}.png", _img(value=i))
        vals = np.zeros(30)
        vals[8], vals[22] = 10.0 + i, 0.01 * i
        (oxts_dir / f"{i:010d}.txt").write_text(" ".join(map(str, vals)))
    clip = load_clip(f"kitti:{tmp_path}")
    np.testing.assert_allclose(clip.labels["speed_ms"], [10, 11, 12])
    np.testing.assert_allclose(clip.labels["yaw_rate_rads"], [0, 0.01, 0.02])
    (oxts_dir / "0000000002.txt").unlink()
    with pytest.raises(DatasetError, match="2 OXTS files but 3 frames"):
        load_clip(f"kitti:{tmp_path}")
    video = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 16))
    for i in range(5):
        w.write(cv2.cvtColor(_img(16, 32, 40 * i), cv2.COLOR_RGB2BGR))
    w.release()
    v = load_clip(f"video:{video}")
    assert v.frames.shape == (5, 16, 32, 3) and abs(int(v.frames[4, 8, 8, 0]) - 160) < 12
    assert v.frames[0, 8, 8, 2] > 150  # RGB order
    assert len(load_clip(f"frames:{img_dir}")) == 3
    with pytest.raises(DatasetError, match="expected PREFIX:PATH"):
        load_clip(f"nope:{tmp_path}")


@pytest.mark.skipif(not CLIPS.is_dir(), reason="real clips not available (../shared/datasets/uniada-clips)")
def test_real_clips_load():
    ped = load_clip(f"carla100:{CLIPS / 'carla100/pedestrian'}")
    assert ped.frames.shape == (18, 88, 200, 3) and set(ped.labels["command"]) <= {2, 3, 4, 5}
    assert load_clip(f"udacity:{CLIPS / 'udacity/curve1'}").frames.shape == (15, 480, 640, 3)
    dave = load_clip(f"dave:{CLIPS / 'dave/curve1'}")
    assert dave.frames.shape == (34, 256, 455, 3) and dave.mask is not None and dave.mask.any(axis=(1, 2)).all()


def test_offline_mode_end_to_end_on_untrained_cilrs(tmp_path, capsys, monkeypatch):
    from uniada_sim.cli import main

    clip = tmp_path / "episode"
    clip.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        _write(clip / f"CentralRGB_{i:05d}.png", rng.integers(0, 256, (88, 200, 3), dtype=np.uint8))
        (clip / f"measurements_{i:05d}.json").write_text(json.dumps(
            {"steer": 0.0, "throttle": 0.5, "brake": 0.0, "directions": 2.0,
             "playerMeasurements": {"forwardSpeed": 4.0}}))
    out = tmp_path / "out"
    assert main(["offline", "--dataset", f"carla100:{clip}", "--model", "cilrs:random", "--methods",
                 "uniada,uniequal,fgsm", "--runs", "2", "--param", "epochs=1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "UNTRAINED" in printed and "attacked frames/s" in printed
    report = (out / "offline_report.md").read_text()
    assert "UNTRAINED" in report and "| episode |" in report and (out / "sr_ladder.png").is_file()
    assert len((out / "offline_results.csv").read_text().splitlines()) == 1 + 3 * 2
    assert "ME_acc (km/h)" in report and "m/s²" not in report and "BGR input" in report


def test_flat_kitti_and_numbered_udacity_layouts(tmp_path):
    flat = tmp_path / "kitti_flat"
    flat.mkdir()
    for i in (10, 2, 1):
        _write(flat / f"{i:06d}.png", _img(value=i))
    clip = load_clip(f"kitti:{flat}")
    assert clip.names == ["000001.png", "000002.png", "000010.png"] and clip.labels == {}
    assert "no labels" in clip.note and clip.frames[2, 0, 0, 0] == 10
    ud = tmp_path / "udacity_numbered"
    ud.mkdir()
    for i in (12, 3, 100):
        _write(ud / f"frame{i:04d}.jpg", _img(value=i * 2))
    clip = load_clip(f"udacity:{ud}")
    assert clip.names == ["frame0003.jpg", "frame0012.jpg", "frame0100.jpg"] and "no labels" in clip.note
    _write(ud / "left camera.jpg", _img())
    with pytest.raises(DatasetError, match=r"<prefix><number>.jpg \(frame0001.jpg\); found left camera.jpg"):
        load_clip(f"udacity:{ud}")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="neither a KITTI raw drive"):
        load_clip(f"kitti:{empty}")


def test_coordinates_txt_gives_any_folder_an_attack_surface_that_reaches_the_attacks(tmp_path):
    from uniada_sim.attacks import get_attack
    from uniada_sim.evaluation.offline import dataset_clips

    rng = np.random.default_rng(0)
    for i in range(3):
        _write(tmp_path / f"{i}.png", rng.integers(0, 256, (88, 200, 3), dtype=np.uint8))
    (tmp_path / "coordinates.txt").write_text("\n".join(f"{i} 10 5 60 5 10 40 60 40" for i in range(3)))
    (clip,) = dataset_clips([f"frames:{tmp_path}"])
    assert clip.mask.shape == (3, 88, 200) and clip.mask[0, 20, 30] == 1 and clip.mask[0, 60, 150] == 0
    torch.manual_seed(0)
    model = CoILModel().eval()
    for method, kw in (("deepbillboard", {"iterations": 3}), ("deepmaneuver", {"iterations": 2}),
                       ("uniada", {"epochs": 2, "use_mask": True, "lr": 0.5})):
        res = get_attack(method, model, eps=4.0, **kw).generate(clip.frames, clip.measurements(model), mask=clip.mask)
        from uniada_sim.perturb import apply_perturbation
        adv = apply_perturbation(clip.frames, res.tau, mask=clip.mask)
        outside = clip.mask[..., None].repeat(3, -1) == 0
        assert np.array_equal(adv[outside], clip.frames[outside].astype(np.float32)), method
        assert res.params["mask"] == "used" and res.stats["changed_pixels"] > 0, method
    res = get_attack("uniada", model, eps=4.0, epochs=1).generate(clip.frames, clip.measurements(model), mask=clip.mask)
    assert res.params["mask"] == "given, not used by this method"
    (tmp_path / "coordinates.txt").write_text("0 1 2 3\n")
    with pytest.raises(DatasetError, match="coordinates.txt: 1 rows but 3 frames"):
        load_clip(f"frames:{tmp_path}")


def test_side_inputs_travel_in_the_clip_and_reach_only_the_victims_that_take_them(tmp_path):
    from uniada_sim.evaluation.offline import dataset_clips
    from uniada_sim.policies.models import build_model

    rng = np.random.default_rng(0)
    for i in range(4):
        _write(tmp_path / f"{i}.png", rng.integers(0, 256, (64, 128, 3), dtype=np.uint8))
    (clip,) = dataset_clips([f"frames:{tmp_path}"])
    assert clip.speeds.shape == (4,) and clip.side["command"].tolist() == [2, 2, 2, 2]   # follow lane: no labels
    coil = clip.measurements(CoILModel())
    assert coil.shape == (4, 2) and coil[:, 1].tolist() == [2, 2, 2, 2]                 # speed, command
    assert clip.measurements(build_model("pilotnet")).shape == (4,)                      # the speed only


def test_a_clip_reads_only_files_inside_its_folder(tmp_path):
    """A listed ../ or absolute path, or an image linked from outside, is refused in one line."""
    import cv2

    from uniada_sim.storage.datasets import load_clip
    from uniada_sim.storage.datasets.base import DatasetError

    secret = tmp_path / "secret.png"
    cv2.imwrite(str(secret), np.zeros((8, 8, 3), np.uint8))
    clip = tmp_path / "clip"
    clip.mkdir()
    (clip / "interpolated.csv").write_text("index,timestamp,width,height,frame_id,filename,angle,speed\n"
                                           "0,1,8,8,center_camera,../secret.png,0.0,10.0\n")
    with pytest.raises(DatasetError, match=r"interpolated.csv: '../secret.png' is outside the clip folder"):
        load_clip(f"udacity:{clip}")
    (clip / "interpolated.csv").unlink()
    (clip / "0001.png").symlink_to(secret)
    with pytest.raises(DatasetError, match=r"'0001.png' is outside the clip folder"):
        load_clip(f"udacity:{clip}")
