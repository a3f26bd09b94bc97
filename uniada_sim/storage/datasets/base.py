"""Shared pieces of the dataset loaders: their error, image decoding, ordering, the attack surface (the clip
type they return is :class:`uniada_sim.storage.clip.Clip`)."""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from uniada_sim.errors import UserError

COORDINATES = "coordinates.txt"


class DatasetError(ValueError, UserError):
    """A dataset path is missing, malformed or inconsistent; the message names the file."""


def natural_key(path: Path):
    """Numeric-aware sort key: frame_2 < frame_10 (never directory order)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: cannot decode image (missing, truncated or not an image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # OpenCV decodes to BGR


def stack_frames(paths: list[Path]) -> np.ndarray:
    frames = [read_rgb(p) for p in paths]
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise DatasetError(f"{paths[0].parent}: frames have different sizes {sorted(shapes)}")
    return np.stack(frames).astype(np.uint8)


def contained(folder: Path, name: str, where: str) -> Path:
    """``folder / name``, refused in one line unless it resolves inside ``folder`` (a listed ``../`` or
    absolute path, or a link out of the clip folder, would read a file the user did not give)."""
    candidate = folder / name
    root = folder.resolve()
    if not candidate.resolve().is_relative_to(root):
        raise DatasetError(f"{where}: {name!r} is outside the clip folder {folder}; a clip reads only its own files")
    return candidate


def image_files(folder: Path, pattern: str = "*") -> list[Path]:
    """The images of a clip folder, in natural order; a link that leads out of the folder is refused."""
    exts = {".png", ".jpg", ".jpeg", ".bmp"}
    files = [contained(folder, p.relative_to(folder).as_posix(), str(folder))
             for p in folder.glob(pattern) if p.suffix.lower() in exts]
    return sorted(files, key=natural_key)


def require_dir(path: Path, what: str) -> Path:
    if path.is_file():
        raise DatasetError(f"{path}: is a file; expected a folder ({what})")
    if not path.is_dir():
        raise DatasetError(f"{path}: no such folder ({what})")
    return path


def attack_surface(coords: Path, n_frames: int, hw: tuple[int, int]) -> np.ndarray:
    """``coordinates.txt`` (one row per frame: index, then the billboard's four corners x, y in the
    order top-left, top-right, bottom-left, bottom-right) -> uint8 (N, H, W) masks, 1 inside."""
    try:
        text = coords.read_text()
    except UnicodeDecodeError:
        raise DatasetError(f"{coords}: not a text file (expected one row per frame: index and 8 corner coordinates)") from None
    lines = [ln.replace(",", " ").split() for ln in text.splitlines() if ln.strip()]
    if len(lines) != n_frames:
        raise DatasetError(f"{coords}: {len(lines)} rows but {n_frames} frames")
    mask = np.zeros((n_frames, *hw), np.uint8)
    for i, row in enumerate(lines):
        if len(row) != 9:
            raise DatasetError(f"{coords}:{i + 1}: expected index and 8 corner coordinates, got {len(row)} values")
        try:
            pts = np.array(row[1:], dtype=np.float64).reshape(4, 2)[[0, 1, 3, 2]]  # polygon order
        except ValueError:
            raise DatasetError(f"{coords}:{i + 1}: corner coordinates must be numbers, got {row[1:]}") from None
        if not np.isfinite(pts).all():
            raise DatasetError(f"{coords}:{i + 1}: corner coordinates must be finite numbers, got {row[1:]}")
        cv2.fillPoly(mask[i], [np.round(pts).astype(np.int32)], 1)
    if not mask.any():
        raise DatasetError(f"{coords}: every billboard lies outside the {hw[0]}x{hw[1]} frames")
    return mask
