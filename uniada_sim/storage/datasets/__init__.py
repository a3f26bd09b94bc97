"""Dataset loaders behind a registry of prefixes: ``load_clip("carla100:PATH")``.

Prefixes: ``carla100:``, ``coil-h5:``, ``udacity:``, ``dave:``, ``kitti:``, ``video:``, ``frames:``,
``recording:`` (the project's own HDF5 recordings). Every loader returns RGB uint8 frames in a
deterministic (numeric) order and the labels its format has (see :class:`uniada_sim.storage.clip.Clip`); any folder may
carry ``coordinates.txt``, an attack surface for DeepBillboard / DeepManeuver (UniAda with use_mask).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from uniada_sim.lazy import Lazy

if TYPE_CHECKING:
    from uniada_sim.storage.clip import Clip


class Kind(NamedTuple):
    """One dataset format: the module and the function ``PATH -> Clip`` that reads it."""
    module: str
    function: str


#: prefix -> :class:`Kind`; imports nothing, so the command line lists the formats without cv2 or h5py. A new
#: format is one module with a loader and one line here.
KINDS: dict[str, Kind] = {
    "carla100": Kind("uniada_sim.storage.datasets.carla100", "load"),
    "coil-h5": Kind("uniada_sim.storage.datasets.coil_h5", "load"),
    "dave": Kind("uniada_sim.storage.datasets.dave", "load"),
    "kitti": Kind("uniada_sim.storage.datasets.kitti", "load"),
    "recording": Kind("uniada_sim.storage.datasets.recording", "load"),
    "udacity": Kind("uniada_sim.storage.datasets.udacity", "load"),
    "video": Kind("uniada_sim.storage.datasets.video", "load_video"),
    "frames": Kind("uniada_sim.storage.datasets.video", "load_frames"),
}


#: prefix -> loader, each module imported on first use
LOADERS = Lazy(KINDS, "function")

_FROM_BASE = ("COORDINATES", "DatasetError", "attack_surface")


def __getattr__(name: str):
    if name in _FROM_BASE:
        from uniada_sim.storage.datasets import base

        return getattr(base, name)
    raise AttributeError(f"module 'uniada_sim.storage.datasets' has no attribute {name!r}")


def load_clip(spec: str) -> Clip:
    """The clip behind ``PREFIX:PATH``. A folder holding ``coordinates.txt`` (the UniAda authors' billboard
    corners, one row per frame) gives the clip its attack-surface mask, whatever the format."""
    from uniada_sim.storage.datasets.base import COORDINATES, DatasetError, attack_surface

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


__all__ = ["KINDS", "LOADERS", "DatasetError", "load_clip"]
