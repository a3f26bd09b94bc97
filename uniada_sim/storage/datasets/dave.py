"""Dave / SullyChen driving dataset: ``<index>.jpg`` frames, ``data.txt`` (``<index>.jpg <angle>``,
angle in degrees, positive = right) and optionally ``coordinates.txt`` (frame index then four
billboard corners x, y: top-left, top-right, bottom-left, bottom-right) as an attack surface, read by
:func:`~uniada_sim.storage.datasets.load_clip` for every frames folder.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from uniada_sim.storage.clip import Clip
from uniada_sim.storage.datasets.base import DatasetError, image_files, require_dir, stack_frames


def load(path: Path) -> Clip:
    require_dir(path, "a Dave clip folder")
    files = image_files(path)
    if not files:
        raise DatasetError(f"{path}: no frames")
    frames = stack_frames(files)
    labels = {}
    data = path / "data.txt"
    if data.is_file():
        angles = {}
        for k, line in enumerate(data.read_text().splitlines(), 1):
            parts = line.replace(",", " ").split()
            if not parts:
                continue
            if len(parts) < 2:
                raise DatasetError(f"{data}:{k}: expected '<frame>.jpg <angle degrees>', got {line!r}")
            try:
                angles[Path(parts[0]).name] = float(parts[1])
            except ValueError:
                raise DatasetError(f"{data}:{k}: angle {parts[1]!r} is not a number") from None
        missing = [f.name for f in files if f.name not in angles]
        if missing:
            raise DatasetError(f"{data}: no angle for {len(missing)} frame(s), e.g. {missing[0]}")
        labels["steering_rad"] = np.radians([angles[f.name] for f in files])
    return Clip(path.name, frames, source=f"dave:{path}", labels=labels, names=[f.name for f in files])
