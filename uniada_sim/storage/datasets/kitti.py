"""KITTI raw drives: ``image_02/data/*.png`` (left colour camera) and ``oxts/data/*.txt``, or a flat
folder of numbered frames (the layout the UniAda authors publish their KITTI clips in), which has no
labels.

From each OXTS line: ``vf`` (index 8, forward velocity m/s) -> speed, ``wu`` (index 22, yaw rate
around the upward axis, rad/s) -> yaw rate; ``af`` (index 14, forward acceleration m/s^2).
Timestamps from ``image_02/timestamps.txt`` when present.
"""
from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np

from uniada_sim.storage.clip import Clip
from uniada_sim.storage.datasets.base import DatasetError, image_files, natural_key, require_dir, stack_frames

VF, AF, WU = 8, 14, 22


def load(path: Path) -> Clip:
    require_dir(path, "a KITTI raw drive folder")
    if not (path / "image_02").is_dir() and not (path / "oxts").is_dir():
        files = image_files(path)
        if not files:
            raise DatasetError(f"{path}: neither a KITTI raw drive (image_02/data, oxts/data) nor a folder of frames")
        return Clip(path.name, stack_frames(files), source=f"kitti:{path}", names=[f.name for f in files], note=f"{path}: a flat folder of {len(files)} frames, no OXTS: no labels (speed 0 is fed to "
                             "victims that take a speed)")
    img_dir = require_dir(path / "image_02" / "data", "image_02/data")
    oxts_dir = require_dir(path / "oxts" / "data", "oxts/data")
    images = sorted((p for p in img_dir.glob("*.png")), key=natural_key)
    oxts = sorted(oxts_dir.glob("*.txt"), key=natural_key)
    if not images:
        raise DatasetError(f"{img_dir}: no frames")
    if len(images) != len(oxts):
        raise DatasetError(f"{oxts_dir}: {len(oxts)} OXTS files but {len(images)} frames in {img_dir}")
    vals = []
    for f in oxts:
        parts = f.read_text().split()
        if len(parts) < 23:
            raise DatasetError(f"{f}: {len(parts)} OXTS values, expected at least 23")
        vals.append([float(parts[VF]), float(parts[AF]), float(parts[WU])])
    v = np.array(vals)
    labels = {"speed_ms": v[:, 0], "acceleration_ms2": v[:, 1], "yaw_rate_rads": v[:, 2]}
    ts = path / "image_02" / "timestamps.txt"
    if ts.is_file():
        stamps = [datetime.strptime(t.strip()[:26], "%Y-%m-%d %H:%M:%S.%f").timestamp()
                  for t in ts.read_text().splitlines() if t.strip()]
        if len(stamps) == len(images):
            labels["timestamps_s"] = np.array(stamps)
    return Clip(path.name, stack_frames(images), source=f"kitti:{path}", labels=labels, names=[p.name for p in images])
