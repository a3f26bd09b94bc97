"""Dataset loaders behind a registry of prefixes: ``load_clip("carla100:PATH")``.

Prefixes: ``carla100:``, ``coil-h5:``, ``udacity:``, ``dave:``, ``kitti:``, ``video:``, ``frames:``,
``recording:`` (the project's own HDF5 recordings). Every loader returns RGB uint8 frames in a
deterministic (numeric) order and the labels its format has (see :class:`DataClip`).
"""
from __future__ import annotations

from pathlib import Path

from . import carla100, coil_h5, dave, kitti, recording, udacity, video  # noqa: F401  (register)
from .base import LOADERS, DataClip, DatasetError


def load_clip(spec: str) -> DataClip:
    prefix, sep, path = spec.partition(":")
    if not sep or prefix not in LOADERS:
        raise DatasetError(f"dataset {spec!r}: expected PREFIX:PATH with PREFIX one of {sorted(LOADERS)}")
    return LOADERS[prefix](Path(path))


__all__ = ["LOADERS", "DataClip", "DatasetError", "load_clip"]
