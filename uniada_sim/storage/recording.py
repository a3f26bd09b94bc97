"""Lossless episode recordings in HDF5 (format documented in ``recordings/README.md``).

Writing goes to ``<out>.partial`` and is renamed to ``<out>`` when the file is
closed, so a reader never sees a half-written file under the final name. Each
episode is written and flushed as soon as it ends: an interrupted run leaves a
valid recording of its completed episodes (attribute ``complete`` = False)
that :class:`RecordingWriter` can resume — after Ctrl-C (the file under its final
name) and after a hard kill (the ``.partial``, whose torn last episode is dropped).
An existing recording or ``.partial`` is never replaced without ``overwrite``.

HDF5 cannot survive a failed write (a full disk or a file-size limit left a file it then crashed on), so
:meth:`RecordingWriter.write` never lets one happen: before each episode it compresses the frames as the
file will (zlib level 6 per frame) and refuses, in one line, an episode that would not fit in the space
left (the disk's free space and the process's file-size limit, with a margin for HDF5's metadata). The
``.partial`` then holds every earlier episode, intact, and ``--resume`` continues it.
"""
from __future__ import annotations

import json
import os
import platform
import zlib
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from uniada_sim import FORMAT_VERSION
from uniada_sim.atomic import OutputLock, partial_path
from uniada_sim.sim.rollout import Episode
from uniada_sim.errors import UserError

FORMAT_NAME = "uniada-sim-recording"

#: dataset name -> (dtype, trailing shape; "F" = frame shape)
EPISODE_DATASETS: dict[str, tuple[str, tuple]] = {
    "frames": ("uint8", ("F",)),
    "speeds": ("float32", ()),
    "actions": ("float32", (2,)),
    "labels": ("float32", (2,)),
    "actions_physical": ("float64", (2,)),
    "poses": ("float64", (3,)),
    "crashed": ("bool", ()),
    "offroad": ("bool", ()),
    "lane_departure": ("bool", ()),
}


class RecordingError(ValueError, UserError):
    """A file is not a valid uniada-sim recording."""


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("uniada-sim", "torch", "gymnasium", "highway-env", "numpy", "h5py", "opencv-python-headless"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


class RecordingWriter:
    """Append episodes to a recording; use as a context manager.

    >>> import pathlib, tempfile
    >>> from uniada_sim.sim.env import CameraDrivingEnv
    >>> from uniada_sim.sim.rollout import ExpertPolicy, run_episode
    >>> env = CameraDrivingEnv("highway", overrides={"episode": {"duration": 1}})
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "x.h5"
    >>> with RecordingWriter(path, env.scenario, seed=0, driver="expert", frame_shape=env.frame_shape) as w:
    ...     w.write(run_episode(env, ExpertPolicy(), seed=0))
    >>> with Recording(path) as rec:
    ...     len(rec), rec.episode(0).frames.shape
    (1, (5, 64, 128, 3))
    """

    def __init__(self, path: str | Path, scenario, seed: int, driver: str,
                 frame_shape: tuple[int, int, int], resume: bool = False,
                 extra_attrs: dict[str, Any] | None = None, overwrite: bool = False):
        self.path = Path(path)
        self.tmp = partial_path(self.path)  # a link planted there is removed, never written through
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # one writer per recording: a second run (even with --overwrite) fails while this one lives
        self.lock = OutputLock.for_file(self.path).__enter__()
        try:
            self._open(scenario, seed, driver, frame_shape, resume, extra_attrs, overwrite)
        except BaseException:
            self.lock.release()
            raise

    def _open(self, scenario, seed, driver, frame_shape, resume, extra_attrs, overwrite) -> None:
        attrs = {
            "format": FORMAT_NAME, "format_version": FORMAT_VERSION,
            "scenario_name": scenario.name, "scenario_toml": scenario.text,
            "seed": int(seed), "driver": driver, "frame_shape": np.asarray(frame_shape, dtype=np.int64),
            "versions": json.dumps(package_versions()), "complete": False,
            **(extra_attrs or {}),
        }
        source = (self.tmp if self.tmp.exists() else self.path if self.path.exists() else None) if resume else None
        if source is not None:
            _drop_torn_episode(source)
            rec = Recording(source)  # validates
            theirs = rec.attrs
            rec.close()
            for key in ("scenario_toml", "seed", "driver"):
                if theirs[key] != attrs[key]:
                    raise RecordingError(
                        f"{source}: cannot resume: attribute {key!r} is {theirs[key]!r} in the file "
                        f"but {attrs[key]!r} in this run")
            if source != self.tmp:
                os.replace(self.path, self.tmp)
            self.file = h5py.File(self.tmp, "a")
            self.file.attrs["complete"] = False
        else:
            for existing in (self.path, self.tmp):
                if existing.exists() and not resume and not overwrite:
                    raise RecordingError(f"{existing}: exists; --resume adds the missing episodes, --overwrite "
                                         "replaces it")
            if self.tmp.exists():
                self.tmp.unlink()
            self.file = h5py.File(self.tmp, "w")
            for k, v in attrs.items():
                self.file.attrs[k] = v
            self.file.create_group("episodes")
            self.file.flush()  # a consistent file on disk from the start: a kill before episode 1 leaves it valid
        self.frame_shape = tuple(int(x) for x in frame_shape)

    @property
    def episodes_written(self) -> int:
        return len(self.file["episodes"])

    #: bytes kept free beyond an episode's estimate: HDF5's B-tree nodes, attributes and the closing write
    METADATA_MARGIN = 64 * 1024

    def _check_space(self, ep: Episode) -> None:
        """Refuse an episode that would not fit (disk or file-size limit) before HDF5 writes any of it."""
        frames = np.ascontiguousarray(ep.frames)
        need = sum(len(zlib.compress(f.tobytes(), 6)) + 96 for f in frames)  # each chunk and its index entry
        need += sum(getattr(ep, n).astype(EPISODE_DATASETS[n][0]).nbytes for n in EPISODE_DATASETS if n != "frames")
        need += self.METADATA_MARGIN
        left = {}
        if hasattr(os, "statvfs"):  # POSIX; elsewhere HDF5's own error is the last line of defence
            st = os.statvfs(self.tmp.parent)
            left["the disk"] = st.f_bavail * st.f_frsize
        try:
            import resource
        except ImportError:
            resource = None
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0] if resource else -1
        if resource and limit != resource.RLIM_INFINITY:
            left["the file-size limit (ulimit -f)"] = limit - self.tmp.stat().st_size
        if not left:
            return
        where, room = min(left.items(), key=lambda kv: kv[1])
        if need > room:
            raise RecordingError(f"{self.tmp}: episode {self.episodes_written} needs about {need / 1e6:.2f} MB, "
                                 f"{where} leaves {max(room, 0) / 1e6:.2f} MB; {self.episodes_written} episode(s) kept "
                                 "intact; make room and run again (record: --resume continues the recording)")

    def write(self, ep: Episode) -> None:
        if ep.frames.shape[1:] != self.frame_shape:
            raise RecordingError(f"{self.path}: episode frames {ep.frames.shape[1:]} != recording "
                                 f"frame shape {self.frame_shape}")
        self._check_space(ep)
        g = self.file["episodes"].create_group(f"{self.episodes_written:06d}")
        g.create_dataset("frames", data=ep.frames, chunks=(1, *self.frame_shape),
                         compression="gzip", compression_opts=6, shuffle=False)
        for name in EPISODE_DATASETS:
            if name != "frames":
                g.create_dataset(name, data=getattr(ep, name).astype(EPISODE_DATASETS[name][0]))
        for k in ("seed", "distance", "terminated", "truncated", "goal_reached"):
            g.attrs[k] = getattr(ep, k)
        self.file.flush()

    def close(self, complete: bool = True) -> Path:
        try:
            self.file.attrs["complete"] = bool(complete)
            self.file.close()
            os.replace(self.tmp, self.path)
        finally:
            self.lock.release()
        return self.path

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(complete=exc_type is None)
        return False


def _drop_torn_episode(path: Path) -> None:
    """Delete the last episode group of a recording if a hard kill left it half-written."""
    try:
        f = h5py.File(path, "a")
    except OSError as err:
        raise RecordingError(f"{path}: cannot resume from a corrupted file ({err}); --overwrite starts afresh") from None
    with f:
        eps = f.get("episodes")
        if eps is None or not len(eps):
            return
        last = sorted(eps)[-1]
        g = eps[last]
        lengths = {g[d].shape[0] for d in EPISODE_DATASETS if d in g}
        if any(d not in g for d in EPISODE_DATASETS) or len(lengths) != 1 or "seed" not in g.attrs \
                or "goal_reached" not in g.attrs:
            del eps[last]


@dataclass
class RecordedEpisode:
    """One stored episode. Small arrays are read on access; ``frames`` stays an h5py dataset."""
    group: h5py.Group

    @property
    def frames(self) -> h5py.Dataset:
        return self.group["frames"]

    def __getattr__(self, name: str):
        if name in EPISODE_DATASETS:
            return self.group[name][()]
        if name in ("seed", "distance", "terminated", "truncated", "goal_reached"):
            return self.group.attrs[name]
        raise AttributeError(name)

    def __len__(self) -> int:
        return int(self.group["frames"].shape[0])


class Recording:
    """Read a recording lazily, validating its schema and version on open.

    ``rec.iter_batches(64)`` yields ``(frames, speeds, labels)`` 64 frames at a time, never all at once
    (see :class:`RecordingWriter` for an example).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if self.path.is_dir():
            raise RecordingError(f"{self.path}: is a folder; expected a recording (.h5 file)")
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording file")
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as err:
            raise RecordingError(f"{self.path}: not a readable HDF5 file (truncated or corrupted?): {err}") from None
        try:
            self._validate()
        except RecordingError:
            self.file.close()
            raise
        except (OSError, KeyError, RuntimeError) as err:
            self.file.close()
            raise RecordingError(f"{self.path}: corrupted recording: {err}") from None

    def _validate(self) -> None:
        a = self.file.attrs
        if a.get("format") != FORMAT_NAME:
            raise RecordingError(f"{self.path}: not a uniada-sim recording (attribute 'format' is "
                                 f"{a.get('format')!r}, expected {FORMAT_NAME!r})")
        version = a.get("format_version")
        if version != FORMAT_VERSION:
            shown = version.item() if hasattr(version, "item") else version
            raise RecordingError(f"{self.path}: format_version {shown!r} is not supported "
                                 f"(expected {FORMAT_VERSION})")
        for key in ("scenario_toml", "scenario_name", "seed", "driver", "frame_shape", "versions", "complete"):
            if key not in a:
                raise RecordingError(f"{self.path}: missing file attribute {key!r}")
        if "episodes" not in self.file:
            raise RecordingError(f"{self.path}: missing group 'episodes'")
        self.frame_shape = tuple(int(x) for x in a["frame_shape"])
        for name, g in self.file["episodes"].items():
            n = None
            for ds, (dtype, trail) in EPISODE_DATASETS.items():
                where = f"{self.path}: episodes/{name}/{ds}"
                if ds not in g:
                    raise RecordingError(f"{where}: missing dataset")
                d = g[ds]
                shape = self.frame_shape if trail == ("F",) else trail
                if d.dtype != np.dtype(dtype):
                    raise RecordingError(f"{where}: dtype {d.dtype}, expected {dtype}")
                if tuple(d.shape[1:]) != tuple(shape):
                    raise RecordingError(f"{where}: shape {d.shape}, expected (T, {', '.join(map(str, shape))})")
                if n is None:
                    n = d.shape[0]
                elif d.shape[0] != n:
                    raise RecordingError(f"{where}: {d.shape[0]} steps, but frames has {n}")

    @property
    def attrs(self) -> dict[str, Any]:
        out = dict(self.file.attrs)
        out["versions"] = json.loads(out["versions"])
        return out

    @property
    def complete(self) -> bool:
        return bool(self.file.attrs["complete"])

    def __len__(self) -> int:
        return len(self.file["episodes"])

    def episode(self, i: int) -> RecordedEpisode:
        names = sorted(self.file["episodes"])
        if not 0 <= i < len(names):
            raise IndexError(f"{self.path}: episode {i} out of range (0..{len(names) - 1})")
        return RecordedEpisode(self.file["episodes"][names[i]])

    def __iter__(self) -> Iterator[RecordedEpisode]:
        return (self.episode(i) for i in range(len(self)))

    @property
    def total_frames(self) -> int:
        return sum(len(ep) for ep in self)

    def iter_batches(self, batch_size: int, episodes: list[int] | None = None,
                     fields: tuple[str, ...] = ("speeds", "labels")):
        """Yield ``(frames, *fields)`` in order, ``batch_size`` frames at a time (last may be short)."""
        for i in (episodes if episodes is not None else range(len(self))):
            ep = self.episode(i)
            small = [getattr(ep, f) for f in fields]
            for s in range(0, len(ep), batch_size):
                yield (ep.frames[s:s + batch_size], *[x[s:s + batch_size] for x in small])

    def close(self) -> None:
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
