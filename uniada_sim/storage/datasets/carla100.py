"""Carla100 / CoIL per-episode folders: ``CentralRGB_%05d.png`` + ``measurements_%05d.json``.

Labels: ``steer`` [-1, 1] (CARLA's normalised wheel; the UniAda authors report x70 as degrees),
``throttle`` and ``brake`` [0, 1], ``directions`` (2 follow lane, 3 left, 4 right, 5 straight),
``playerMeasurements.forwardSpeed`` in m/s.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from uniada_sim.storage.clip import Clip
from uniada_sim.storage.datasets.base import DatasetError, image_files, require_dir, stack_frames

CARLA_STEER_DEG = 70.0  # degrees per unit of CARLA steer, as in the UniAda authors' code


def load(path: Path) -> Clip:
    require_dir(path, "a Carla100 episode folder")
    images = image_files(path, "CentralRGB_*")
    if not images:
        raise DatasetError(f"{path}: no CentralRGB_*.png frames")
    rows = {k: [] for k in ("steer", "throttle", "brake", "command", "speed")}
    for img in images:
        idx = img.stem.split("_")[-1]
        mpath = path / f"measurements_{idx}.json"
        if not mpath.is_file():
            raise DatasetError(f"{mpath}: missing measurements for frame {img.name}")
        try:
            m = json.loads(mpath.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise DatasetError(f"{mpath}: not valid JSON: {err}") from None
        if not isinstance(m, dict):
            raise DatasetError(f"{mpath}: a JSON {type(m).__name__}: expected an object of measurements")
        for key in ("steer", "throttle", "brake", "directions"):
            if key not in m:
                raise DatasetError(f"{mpath}: missing field {key!r}")
        player = m.get("playerMeasurements", {})
        if not isinstance(player, dict):
            raise DatasetError(f"{mpath}: field 'playerMeasurements' is {player!r}: expected an object")
        for key, value, lo, hi in (("steer", m["steer"], -1, 1), ("throttle", m["throttle"], 0, 1),
                                   ("brake", m["brake"], 0, 1), ("directions", m["directions"], 0, 10),
                                   ("playerMeasurements.forwardSpeed", player.get("forwardSpeed", 0.0), -100, 100)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
                raise DatasetError(f"{mpath}: field {key!r} is {value!r}: expected a number in [{lo}, {hi}]")
        rows["steer"].append(float(m["steer"]))
        rows["throttle"].append(float(m["throttle"]))
        rows["brake"].append(float(m["brake"]))
        rows["command"].append(int(m["directions"]))
        rows["speed"].append(float(player.get("forwardSpeed", 0.0)))
    extra = sorted(set(p.name for p in path.glob("measurements_*.json")) -
                   {f"measurements_{p.stem.split('_')[-1]}.json" for p in images})
    if extra:
        raise DatasetError(f"{path / extra[0]}: measurements without a frame ({len(extra)} such files); "
                           "frame and label counts differ")
    labels = {"steering_rad": np.radians(np.array(rows["steer"]) * CARLA_STEER_DEG),
              "steer_raw": np.array(rows["steer"]), "throttle": np.array(rows["throttle"]),
              "brake": np.array(rows["brake"]), "command": np.array(rows["command"]),
              "speed_ms": np.array(rows["speed"])}
    return Clip(path.name, stack_frames(images), source=f"carla100:{path}", labels=labels, names=[p.name for p in images])
