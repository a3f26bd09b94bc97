"""CoIL HDF5 files (coiltraine's training data): datasets ``rgb`` (N, 88, 200, 3) uint8 RGB and
``targets`` (N, K) float.

Column meanings (coiltraine ``coil_dataset``/``data_parser``): 0 steer [-1, 1], 1 throttle [0, 1],
2 brake [0, 1], 10 forward speed [m/s], 24 high-level command (2 follow, 3 left, 4 right, 5 straight).
"""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from uniada_sim.storage.clip import Clip
from uniada_sim.storage.datasets.base import DatasetError
from uniada_sim.storage.datasets.carla100 import CARLA_STEER_DEG

COLUMNS = {"steer_raw": 0, "throttle": 1, "brake": 2, "speed_ms": 10, "command": 24}


def load(path: Path) -> Clip:
    if not path.is_file():
        raise DatasetError(f"{path}: no such CoIL HDF5 file")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{path}: not a readable HDF5 file: {err}") from None
    with f:
        for key in ("rgb", "targets"):
            if key not in f:
                raise DatasetError(f"{path}: missing dataset {key!r} (a CoIL file has 'rgb' and 'targets')")
        rgb, targets = f["rgb"], f["targets"]
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise DatasetError(f"{path}: 'rgb' is {rgb.dtype} {rgb.shape}: expected uint8 (N, H, W, 3)")
        if targets.ndim != 2 or targets.shape[0] != rgb.shape[0] or targets.shape[1] <= max(COLUMNS.values()):
            raise DatasetError(f"{path}: 'targets' is {targets.shape}: expected ({rgb.shape[0]}, >= "
                               f"{max(COLUMNS.values()) + 1}) rows matching 'rgb'")
        frames, t = rgb[()], targets[()]
    labels = {k: t[:, c].astype(np.float64) for k, c in COLUMNS.items()}
    labels["command"] = labels["command"].astype(int)
    labels["steering_rad"] = np.radians(labels["steer_raw"] * CARLA_STEER_DEG)
    return Clip(path.stem, frames, source=f"coil-h5:{path}", labels=labels, names=[str(i) for i in range(len(frames))])
