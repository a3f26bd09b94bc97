"""Dataset loaders behind a registry of prefixes: ``load_clip("carla100:PATH")``.

Prefixes: ``carla100:``, ``coil-h5:``, ``udacity:``, ``dave:``, ``kitti:``, ``video:``, ``frames:``,
``recording:`` (the project's own HDF5 recordings). Every loader returns RGB uint8 frames in a
deterministic (numeric) order and the labels its format has (see :class:`DataClip`); any folder may
carry ``coordinates.txt``, an attack surface for DeepBillboard / DeepManeuver (UniAda with use_mask).
"""
from __future__ import annotations

from pathlib import Path

from uniada_sim.storage.datasets import carla100, coil_h5, dave, kitti, recording, udacity, video  # noqa: F401  (register)
from uniada_sim.storage.datasets.base import COORDINATES, LOADERS, DataClip, DatasetError, attack_surface


def load_clip(spec: str) -> DataClip:
    """The clip behind ``PREFIX:PATH``. A folder holding ``coordinates.txt`` (the UniAda authors' billboard
    corners, one row per frame) gives the clip its attack-surface mask, whatever the format."""
    prefix, sep, path = spec.partition(":")
    if not sep or prefix not in LOADERS:
        raise DatasetError(f"dataset {spec!r}: expected PREFIX:PATH with PREFIX one of {sorted(LOADERS)}")
    if not path.strip():
        raise DatasetError(f"dataset {spec!r}: no path after {prefix + ':'!r}; expected {prefix}:PATH")
    clip = LOADERS[prefix](Path(path))
    coords = Path(path) / COORDINATES
    if clip.mask is None and coords.is_file():
        clip.mask = attack_surface(coords, len(clip), clip.frames.shape[1:3])
    return clip


__all__ = ["LOADERS", "DataClip", "DatasetError", "load_clip"]
