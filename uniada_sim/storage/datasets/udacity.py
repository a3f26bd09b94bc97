"""Udacity self-driving challenge 2: ``interpolated.csv`` + images, or a bare folder of frames named
by nanosecond timestamp (ordered by timestamp).

``interpolated.csv`` columns: index, timestamp (ns), width, height, frame_id, filename, angle (rad),
torque, speed (m/s), lat, long, alt. Only ``center_camera`` rows are used when frame_id is present.
"""
from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from uniada_sim.storage.clip import Clip
from uniada_sim.storage.datasets.base import DatasetError, contained, image_files, require_dir, stack_frames

REQUIRED = ("timestamp", "filename", "angle", "speed")


def load(path: Path) -> Clip:
    require_dir(path, "a Udacity clip folder")
    table = path / "interpolated.csv"
    if table.is_file():
        with open(table, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in REQUIRED if c not in (reader.fieldnames or [])]
            if missing:
                raise DatasetError(f"{table}: missing columns {missing}; has {reader.fieldnames}")
            rows = [r for r in reader if r.get("frame_id", "center_camera") == "center_camera"]
        rows.sort(key=lambda r: int(r["timestamp"]))
        files = [contained(path, r["filename"], str(table)) for r in rows]
        for f in files:
            if not f.is_file():
                raise DatasetError(f"{f}: listed in {table.name} but missing")
        labels = {"steering_rad": -np.array([float(r["angle"]) for r in rows]),  # Udacity: positive = left
                  "speed_ms": np.array([float(r["speed"]) for r in rows]),
                  "timestamps_s": np.array([int(r["timestamp"]) for r in rows]) * 1e-9}
        return Clip(path.name, stack_frames(files), source=f"udacity:{path}", labels=labels, names=[f.name for f in files])
    files = image_files(path)
    if not files:
        raise DatasetError(f"{path}: no interpolated.csv and no image frames")
    if all(f.stem.isdigit() for f in files):  # <nanosecond timestamp>.jpg
        stamps = np.array([int(f.stem) for f in files])
        order = np.argsort(stamps, kind="stable")
        files = [files[i] for i in order]
        return Clip(path.name, stack_frames(files), source=f"udacity:{path}", labels={"timestamps_s": stamps[order] * 1e-9}, names=[f.name for f in files], note=f"{path}: bare frames, no interpolated.csv: no labels")
    odd = [f.name for f in files if not re.fullmatch(r"[A-Za-z_-]*\d+", f.stem)]
    if odd:
        raise DatasetError(f"{path}: bare Udacity frames must be named <timestamp>.jpg or <prefix><number>.jpg "
                           f"(frame0001.jpg); found {odd[0]}")
    # frameNNNN.jpg, the layout the UniAda authors publish: image_files already sorts by the number
    return Clip(path.name, stack_frames(files), source=f"udacity:{path}", names=[f.name for f in files], note=f"{path}: numbered frames, no interpolated.csv: no labels, no timestamps")
