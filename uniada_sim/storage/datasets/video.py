"""Any video file OpenCV reads (``video:``) and bare folders of frames (``frames:``)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from uniada_sim.storage.clip import Clip
from uniada_sim.storage.datasets.base import DatasetError, image_files, require_dir, stack_frames


def load_video(path: Path) -> Clip:
    if not path.is_file():
        raise DatasetError(f"{path}: no such video file")
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    cap.release()
    if not frames:
        raise DatasetError(f"{path}: OpenCV decoded no frames (unsupported codec or not a video)")
    labels = {"timestamps_s": np.arange(len(frames)) / fps} if fps > 0 else {}
    return Clip(path.stem, np.stack(frames).astype(np.uint8), source=f"video:{path}", labels=labels, names=[str(i) for i in range(len(frames))])


def load_frames(path: Path) -> Clip:
    require_dir(path, "a folder of frames")
    files = image_files(path)
    if not files:
        raise DatasetError(f"{path}: no image frames")
    return Clip(path.name, stack_frames(files), source=f"frames:{path}", names=[f.name for f in files])
