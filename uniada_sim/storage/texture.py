"""World-texture artifacts: one surface's texture plus the surface it was made for.

One ``.npz`` file, written atomically and read with ``allow_pickle=False``:

* ``texture`` — float32 (rows, cols, 3) in [0, 255] pixel levels (rows and columns as
  :func:`uniada_sim.sim.surfaces.texture_shape` gives them for the surface); a ``world-oracle`` file holds
  one per seed it was fitted on, (len(oracle_seeds), rows, cols, 3), in the order of ``oracle_seeds``;
* ``metadata`` — a JSON string: format, version, method, the validated ``surface`` table, the victim's
  name and weights SHA-256, the scenario, the generation seeds, hyperparameters, rounds and their
  times, offline ME over the generation views;
* ``trace_<name>`` — float arrays of the search's traces.
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uniada_sim.errors import UserError
from uniada_sim.storage.artifact import check_npz_sizes, save_npz, upgrade_metadata
from uniada_sim.sim.config import ScenarioError, parse_surface
from uniada_sim.sim.surfaces import texture_shape

TEXTURE_FORMAT = "uniada-sim-world-texture"
TEXTURE_VERSION = 2  # 2: 'victim_fingerprint' (v1: 'agent_weights_sha256'; still read)


class TextureError(ValueError, UserError):
    """A world-texture file is missing, malformed or does not fit its use."""


@dataclass
class WorldTexture:
    texture: np.ndarray
    metadata: dict[str, Any]
    traces: dict[str, np.ndarray]

    @property
    def surface(self) -> dict[str, Any]:
        return self.metadata["surface"]

    def for_seed(self, seed: int | None) -> np.ndarray:
        """The texture shown on episode ``seed``: the one texture, or a world-oracle file's texture fitted on
        that very seed (refused in one line when it holds none for it)."""
        seeds = self.metadata.get("oracle_seeds")
        if seeds is None:
            return self.texture
        if seed not in seeds:
            raise TextureError(f"world-oracle texture: fitted on seeds {seeds[0]}..{seeds[-1]}, none on seed {seed}")
        return self.texture[seeds.index(seed)]


def save_texture(path: str | Path, texture: np.ndarray, metadata: dict[str, Any],
                 traces: dict[str, np.ndarray] | None = None) -> Path:
    meta = {"format": TEXTURE_FORMAT, "format_version": TEXTURE_VERSION, **metadata}
    return save_npz(path, {"texture": np.asarray(texture, np.float32)}, meta, traces)


def load_texture(path: str | Path, traces: bool = False) -> WorldTexture:
    """A world-texture artifact, checked; its search traces read only with ``traces`` (an injection needs the
    texture alone)."""
    path = Path(path)
    want_traces = traces
    if path.is_dir():
        raise TextureError(f"{path}: is a folder; expected a world texture (.npz file)")
    if not path.is_file():
        raise TextureError(f"{path}: no such world-texture file")
    check_npz_sizes(path, TextureError)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "texture" not in z.files or "metadata" not in z.files:
                raise TextureError(f"{path}: not a world-texture artifact (needs arrays 'texture' and 'metadata', "
                                   f"has {sorted(z.files)})")
            meta = json.loads(str(z["metadata"]))
            tex = z["texture"]
            traces = {k[len("trace_"):]: z[k] for k in z.files if k.startswith("trace_")} if want_traces else {}
    except TextureError:
        raise
    except RecursionError:
        raise TextureError(f"{path}: its metadata nests too deeply to be a texture's") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise TextureError(f"{path}: unreadable world-texture file: {err}") from None
    if isinstance(meta, dict):
        meta = upgrade_metadata(meta, TEXTURE_FORMAT)
    if not isinstance(meta, dict) or meta.get("format") != TEXTURE_FORMAT or meta.get("format_version") != TEXTURE_VERSION:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise TextureError(f"{path}: metadata format {got!r}: expected {TEXTURE_FORMAT!r} v{TEXTURE_VERSION}")
    try:
        surface = parse_surface(f"{path}: metadata 'surface'", meta.get("surface"))
    except ScenarioError as err:
        raise TextureError(str(err)) from None
    want = texture_shape(surface) + (3,)
    seeds = meta.get("oracle_seeds")
    if seeds is not None:  # a world-oracle file: one texture per seed it was fitted on
        if not isinstance(seeds, list) or not seeds or not all(isinstance(x, int) for x in seeds):
            raise TextureError(f"{path}: metadata 'oracle_seeds' {str(seeds)[:60]}: expected a list of seeds")
        want = (len(seeds), *want)
    if tex.dtype != np.float32 or tuple(tex.shape) != want:
        raise TextureError(f"{path}: texture is {tex.dtype} {tex.shape}: expected float32 {want} for its surface")
    if not np.isfinite(tex).all() or tex.min() < 0 or tex.max() > 255:
        raise TextureError(f"{path}: texture holds values outside [0, 255] levels or non-finite ones")
    meta["surface"] = surface
    return WorldTexture(tex, meta, traces)
