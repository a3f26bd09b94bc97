"""Perturbation artifacts: the tensor plus everything needed to trust and reuse it.

One ``.npz`` file, written atomically and read with ``allow_pickle=False``:

* ``tau`` — float32, (H, W, 3) for a universal perturbation or (N, H, W, 3) for
  an image-specific method, in pixel levels, within [-eps, eps];
* ``metadata`` — a JSON string: format, version, method, universal, eps
  (levels), directions, hyperparameters, victim agent name and weights SHA-256,
  recording path and SHA-256, seed, wall time, offline metrics, frame shape;
* ``trace_<name>`` — float arrays of the per-step traces (loss, ME, AWS weights…).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uniada_sim.atomic import file_sha256, open_new, partial_path  # file_sha256 re-exported: artifacts are fingerprinted by it
from uniada_sim.errors import UserError

ARTIFACT_FORMAT = "uniada-sim-perturbation"
ARTIFACT_VERSION = 2  # 2: the victim's fingerprint is 'victim_fingerprint' (v1: 'agent_weights_sha256'; still read)


class ArtifactError(ValueError, UserError):
    """A perturbation file is missing, malformed or does not fit its use."""


@dataclass
class Perturbation:
    tau: np.ndarray
    metadata: dict[str, Any]
    traces: dict[str, np.ndarray]

    @property
    def universal(self) -> bool:
        return bool(self.metadata["universal"])

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return tuple(self.tau.shape[-3:])


def code_fingerprint() -> str:
    """SHA-256 (16 hex) of every source file of ``uniada_sim`` (their paths and bytes; not the version string,
    so a release of unchanged code keeps its resumable rows): part of the reuse keys of resumable results, so
    rows made by other code are recomputed, and the message that says so names the code as what changed."""
    global _CODE
    if _CODE is None:
        h = hashlib.sha256()
        root = Path(__file__).resolve().parents[1]  # the uniada_sim package
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
        _CODE = h.hexdigest()[:16]
    return _CODE


_CODE: str | None = None


def save_perturbation(path: str | Path, tau: np.ndarray, metadata: dict[str, Any],
                      traces: dict[str, np.ndarray] | None = None) -> Path:
    meta = {"format": ARTIFACT_FORMAT, "format_version": ARTIFACT_VERSION, **metadata}
    return save_npz(path, {"tau": np.asarray(tau, dtype=np.float32)}, meta, traces)


def save_npz(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any],
             traces: dict[str, np.ndarray] | None = None) -> Path:
    """Write ``arrays``, ``meta`` as the JSON string ``metadata`` and ``trace_<name>`` float arrays into one
    compressed ``.npz``, atomically (a ``.<pid>.partial.npz`` renamed into place: two processes making the same
    artifact at once never write one temporary file). Perturbation and world-texture artifacts share it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {**arrays, "metadata": np.array(json.dumps(meta, sort_keys=True, default=_jsonable))}
    for k, v in (traces or {}).items():
        arrays[f"trace_{k}"] = np.asarray(v, dtype=np.float64)
    tmp = partial_path(path, f"{path.name}.{os.getpid()}.partial.npz")
    try:
        with open_new(tmp) as fh:
            np.savez_compressed(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:  # a full disk, Ctrl-C, a terminated worker: no temporary file left behind
        tmp.unlink(missing_ok=True)
        raise
    return path


#: the most elements any array of an artifact may hold (a 4096 x 4096 RGB frame, times 4): checked in the
#: .npz headers before anything is decompressed, so a small file cannot inflate to gigabytes
MAX_ELEMENTS = 4 * 4096 * 4096 * 3
#: the most bytes all arrays of an artifact may hold together once decompressed (a perturbation of a
#: 4096 x 4096 frame with its traces is under 250 MiB): many arrays each under MAX_ELEMENTS cannot add up
MAX_TOTAL_BYTES = 256 * 2**20


def check_npz_sizes(path: Path, error=None) -> dict[str, tuple]:
    """{array: shape} read from the headers of an ``.npz``, each bounded by :data:`MAX_ELEMENTS`, without
    decompressing the arrays; one line (``error`` class) naming the array and its shape otherwise."""
    error = error or ArtifactError
    shapes, total = {}, 0
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                with zf.open(info) as fh:
                    major, _ = np.lib.format.read_magic(fh)
                    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                    shape, _, dtype = read(fh)
                n = math.prod(int(d) for d in shape)  # Python ints: a forged huge shape cannot wrap to 0
                if n > MAX_ELEMENTS or n * dtype.itemsize > 8 * MAX_ELEMENTS:
                    raise error(f"{path}: array {info.filename.removesuffix('.npy')!r} has shape {shape} "
                                f"({n} elements); an artifact holds at most {MAX_ELEMENTS}")
                shapes[info.filename.removesuffix(".npy")] = shape
                total += n * dtype.itemsize
                if total > MAX_TOTAL_BYTES:
                    first = "its first array holds" if len(shapes) == 1 else f"its first {len(shapes)} arrays hold"
                    raise error(f"{path}: {first} {total / 2**20:.0f} MiB or more once decompressed; an artifact "
                                f"holds at most {MAX_TOTAL_BYTES // 2**20} MiB")
    except error:  # already one line naming the file: not "unreadable"
        raise
    except (zipfile.BadZipFile, ValueError, OSError) as err:
        raise error(f"{path}: unreadable .npz file: {err}") from None
    return shapes


def victim_record(victim, described: bool = False) -> dict:
    """What an artifact records about the victim it was made on: its name and fingerprint (the injection
    checks the fingerprint); ``described`` adds its label and spec (offline attacks and their rows)."""
    record = {"agent": victim.name, "victim_fingerprint": victim.fingerprint}
    return {**record, "victim": victim.label, "victim_spec": victim.spec} if described else record


def upgrade_metadata(meta: dict, fmt: str) -> dict:
    """An artifact's metadata of format version 1 read as version 2: the victim's fingerprint was named
    ``agent_weights_sha256``, although any victim (not only an agent) makes artifacts."""
    if meta.get("format") == fmt and meta.get("format_version") == 1:
        meta = {**meta, "format_version": 2}
        if "agent_weights_sha256" in meta:
            meta["victim_fingerprint"] = meta.pop("agent_weights_sha256")
    return meta


def load_perturbation(path: str | Path, traces: bool = False) -> Perturbation:
    """A perturbation artifact, checked (sizes from the headers first, then metadata and bounds). The search
    traces are read only with ``traces`` (figures, uniada-cl's start): an injection needs only tau."""
    path = Path(path)
    want_traces = traces
    if path.is_dir():
        raise ArtifactError(f"{path}: is a folder; expected a perturbation (.npz file)")
    if not path.is_file():
        raise ArtifactError(f"{path}: no such perturbation file")
    check_npz_sizes(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            if "tau" not in files or "metadata" not in files:
                raise ArtifactError(f"{path}: not a perturbation artifact (needs arrays 'tau' and 'metadata', "
                                    f"has {sorted(files)})")
            tau = z["tau"]
            meta = json.loads(str(z["metadata"]))
            traces = {k[len("trace_"):]: z[k] for k in files if k.startswith("trace_")} if want_traces else {}
    except ArtifactError:
        raise
    except RecursionError:
        raise ArtifactError(f"{path}: its metadata nests too deeply to be an artifact's") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise ArtifactError(f"{path}: unreadable perturbation file: {err}") from None
    if not isinstance(meta, dict):
        raise ArtifactError(f"{path}: metadata is a JSON {type(meta).__name__}: expected an object")
    meta = upgrade_metadata(meta, ARTIFACT_FORMAT)
    if meta.get("format") != ARTIFACT_FORMAT or meta.get("format_version") != ARTIFACT_VERSION:
        raise ArtifactError(f"{path}: metadata format {meta.get('format')!r} v{meta.get('format_version')!r}, "
                            f"expected {ARTIFACT_FORMAT!r} v{ARTIFACT_VERSION}")
    for key, kinds, what in (("method", (str,), "a method name"), ("universal", (bool,), "true or false"),
                             ("eps", (int, float), "pixel levels in (0, 255]")):
        v = meta.get(key)
        if not isinstance(v, kinds) or (key == "eps" and (isinstance(v, bool) or not 0 < v <= 255)):
            raise ArtifactError(f"{path}: metadata field {key!r} is {v!r}: expected {what}")
    sha = meta.get("victim_fingerprint")
    if sha is not None and not (isinstance(sha, str) and len(sha) == 64):
        raise ArtifactError(f"{path}: metadata field 'victim_fingerprint' is {sha!r}: expected a SHA-256 hex string")
    if tau.dtype == np.float32 and tau.ndim != (3 if meta["universal"] else 4):
        raise ArtifactError(f"{path}: tau has shape {tau.shape} but the metadata says universal = {meta['universal']}: "
                            "expected (H, W, 3) for a universal perturbation, (N, H, W, 3) per frame")
    if tau.dtype != np.float32 or tau.ndim not in (3, 4) or tau.shape[-1] != 3:
        raise ArtifactError(f"{path}: tau is {tau.dtype} {tau.shape}: expected float32 (H, W, 3) or (N, H, W, 3)")
    eps = float(meta.get("eps", 0))
    if not np.isfinite(tau).all() or np.abs(tau).max(initial=0) > eps + 1e-4:
        raise ArtifactError(f"{path}: tau exceeds its eps = {eps} levels or holds non-finite values")
    return Perturbation(tau, meta, traces)


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o)}")
