"""Nothing lost: atomic writes (to ``<name>.partial`` first, then renamed, so a reader never sees half a
file), append-only JSON-lines logs that survive a kill, and one run per output folder."""
from __future__ import annotations

import csv
import hashlib
import json
import os
import socket
import sys
from pathlib import Path
import io

from uniada_sim.errors import Interrupted, UserError


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def partial_path(path: str | Path, name: str | None = None) -> Path:
    """The temporary file a writer fills before renaming it onto ``path``: ``name`` (default
    ``<name>.partial``) beside it, in a folder that is not a symbolic link. A link planted at the temporary
    name is removed (only the link: the file it points to is never opened), so a write can never be
    redirected outside the output folder; the rename then replaces ``path`` itself, even when ``path`` is a
    link."""
    path = Path(path)
    if path.parent.is_symlink():
        raise UnsafePathError(f"{path.parent}: is a symbolic link (to {os.readlink(path.parent)}); a run writes "
                              "only into real folders: remove the link, or choose another output folder")
    tmp = path.with_name(name or path.name + ".partial")
    if tmp.is_symlink():
        tmp.unlink()
    return tmp


def open_new(tmp: Path, mode: str = "wb", **kw):
    """``tmp`` opened for writing without following a link (``O_NOFOLLOW``): a link planted between
    :func:`partial_path` and here makes the open fail instead of writing through it."""
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o644)
    return os.fdopen(fd, mode, **kw)


def write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    tmp = partial_path(path)
    with open_new(tmp) as fh:
        fh.write(data)
    os.replace(tmp, path)
    return path


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """A matplotlib figure as PNG, atomically: a kill never leaves a truncated figure where a good one was."""

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return write_bytes(path, buf.getvalue())


def json_safe(obj):
    """``obj`` with every NaN or infinity replaced by None (JSON has no NaN: ``null`` is "no value")."""
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_json(path: str | Path, obj, indent: int = 2) -> Path:
    """``obj`` as strict JSON (NaN -> null), written atomically."""
    return write_text(path, json.dumps(json_safe(obj), indent=indent, allow_nan=False) + "\n")


def write_csv(path: str | Path, rows: list[dict]) -> Path:
    path = Path(path)
    tmp = partial_path(path)
    with open_new(tmp, "w", newline="") as fh:
        # every column of any row, in first-seen order (world conditions add columns the others lack)
        w = csv.DictWriter(fh, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)
    return path


class UnsafePathError(ValueError, UserError):
    """An output file is a symbolic link: writing through it would change a file outside the output folder."""


def no_symlink(path: str | Path) -> Path:
    """``path``, refused in one line if it is a symbolic link (a log a run appends to or repairs is
    written in place, so a link would send the writes to the file it points to)."""
    path = Path(path)
    if path.is_symlink():
        raise UnsafePathError(f"{path}: is a symbolic link (to {os.readlink(path)}); an output file is never "
                              "written through a link: remove it, or choose another output folder")
    return path


class DamagedLogError(ValueError, UserError):
    """A line of a run's JSON-lines log is not one of its rows."""


def read_jsonl(path: str | Path) -> list[dict]:
    """The rows of a JSON-lines log that a run appends to. A torn last line (the run was killed in the
    middle of an append) is dropped and cut from the file, so the next append starts a clean line; a
    bad line elsewhere is an error naming it. A log that is a symbolic link is refused."""
    path = no_symlink(path)
    if not path.is_file():
        return []
    data = path.read_bytes()
    lines = data.splitlines(keepends=True)
    rows, good = [], 0
    for k, line in enumerate(lines):
        if line.strip():
            try:
                row = json.loads(line)
            except UnicodeDecodeError:
                raise DamagedLogError(f"{path}:{k + 1}: not UTF-8 text; the file was edited or damaged (remove the "
                                      "line or the file to recompute)") from None
            except RecursionError:
                raise DamagedLogError(f"{path}:{k + 1}: a row nested too deeply to be one of this tool's") from None
            except json.JSONDecodeError:
                if k != len(lines) - 1:
                    raise DamagedLogError(f"{path}:{k + 1}: not a JSON row; the file was edited or damaged "
                                          "(remove the line or the file to recompute)") from None
                break
            if not isinstance(row, dict) or not all(isinstance(key, str) for key in row):
                raise DamagedLogError(f"{path}:{k + 1}: a JSON {type(row).__name__}, not a row object; the file was "
                                      "edited or damaged (remove the line or the file to recompute)")
            rows.append(row)
        good += len(line)
    if good < len(data):
        with open(path, "r+b") as fh:
            fh.truncate(good)
    elif data and not data.endswith(b"\n"):
        with open(path, "ab") as fh:
            fh.write(b"\n")
    return rows


def interrupted(log: Path, what: str) -> Interrupted:
    """Ctrl-C during a job whose finished rows are in ``log``: what is kept and how to go on, in one line."""
    n = len(read_jsonl(log))
    return Interrupted(f"interrupted: {log} keeps {n} finished {what}; rerun the same command to resume")


def append_jsonl(path: str | Path, row: dict) -> None:
    """Append one row and flush it to disk before the run moves on (never through a symbolic link)."""
    with open(no_symlink(path), "a") as fh:
        fh.write(json.dumps(row) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


class LockError(RuntimeError, UserError):
    """Another live run owns the output folder."""


class OutputLock:
    """One run per output: ``<folder>/.lock`` (or ``<file>.lock`` for a single output file, :meth:`for_file`)
    holds the owner's host and PID. A lock whose process on this host is gone (killed) is stale and taken
    over; a lock from another host is taken only when ``OutputLock.force`` is set (the commands' ``--force``):
    that run may be alive on a shared filesystem, so the message names its host and PID and asks for that
    explicit act once the run is known to be gone."""

    #: take a lock held by another host (``--force``); set once per process by the CLI
    force: bool = False

    def __init__(self, folder: str | Path, lock: Path | None = None):
        self.path = Path(lock) if lock is not None else Path(folder) / ".lock"
        self.what = Path(folder)

    @classmethod
    def for_file(cls, path: str | Path) -> "OutputLock":
        path = Path(path)
        return cls(path, path.with_name(path.name + ".lock"))

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = f"{socket.gethostname()} {os.getpid()}\n"
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if self.path.is_dir() or self.path.is_symlink():
                    raise LockError(f"{self.path}: is a {'folder' if self.path.is_dir() else 'link'}, not a lock "
                                    "file; remove it") from None
                try:
                    host, _, pid = self.path.read_text(errors="replace").strip().partition(" ")
                except OSError as err:
                    raise LockError(f"{self.path}: unreadable lock file ({err.strerror}); remove it") from None
                if not host or not pid.isdigit():
                    raise LockError(f"{self.path}: holds no run's owner ({(host + ' ' + pid).strip()[:24]!r}); "
                                    "remove it if no run uses it") from None
                if host == socket.gethostname() and pid.isdigit() and _alive(int(pid)):
                    raise LockError(f"{self.what}: in use by another run (host {host}, PID {pid}); wait for it "
                                    "or choose another output") from None
                if host != socket.gethostname() and not OutputLock.force:
                    raise LockError(f"{self.what}: locked by a run on host {host!r} (PID {pid}); if that run is "
                                    f"gone, pass --force (or remove {self.path})") from None
                if host != socket.gethostname():
                    print(f"{self.what}: --force: taking the lock of host {host!r} (PID {pid})", file=sys.stderr)
                self.path.unlink(missing_ok=True)  # stale: its owner on this host is gone, or --force
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(me)
            return self
        raise LockError(f"{self.path}: could not take the lock")

    def __exit__(self, *exc):
        self.release()
        return False

    def release(self) -> None:
        self.path.unlink(missing_ok=True)


class FolderTakenError(ValueError, UserError):
    """An output folder holds the results of other settings, and replacing them was not asked for."""


def settings_digest(settings: dict) -> str:
    """8 hex digits of ``settings`` (JSON-able): the part of a default output folder's name that keys it."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:8]


def claim_folder(folder: str | Path, settings: dict, overwrite: bool = False) -> None:
    """Make ``folder`` hold the results of ``settings`` (JSON-able: everything its report depends on), before
    any work: ``settings.json`` there records them. A folder with results of other settings (or with a
    report and no record of its settings) is refused unless ``overwrite``; the same settings resume."""
    folder = Path(folder)
    record = folder / "settings.json"
    now = json.loads(json.dumps(settings, sort_keys=True, default=str))
    if record.is_file():
        try:
            old = json.loads(record.read_text())
        except (ValueError, UnicodeDecodeError, RecursionError):
            old = None
        if not isinstance(old, dict):  # not a settings record this tool wrote: unreadable, never reused
            old = None
        if old == now:
            return
        if not overwrite and old is None:
            raise FolderTakenError(f"{record}: not a settings record (unreadable, or not a JSON object); pass "
                                   "--overwrite to replace the folder's results, or choose another output folder")
        if not overwrite:
            changed = sorted(k for k in set(now) | set(old or {}) if (old or {}).get(k) != now.get(k))
            what = ", ".join(changed) or "unreadable settings.json"
            raise FolderTakenError(f"{folder}: holds results of other settings ({what} differ); pass --overwrite to "
                                   "replace them, or choose another output folder")
    elif not overwrite and folder.is_dir() and any(p.name != ".lock" for p in folder.iterdir()):
        raise FolderTakenError(f"{folder}: holds files but no settings.json saying what made them; pass --overwrite "
                               "to replace them, or choose another output folder")
    if folder.is_dir():
        _move_aside(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_text(record, json.dumps(now, indent=1, sort_keys=True) + "\n")


#: what an --overwrite leaves in place: the lock, the append-only logs (their rows are keyed one by one, so
#: rows of the new settings are reused and the others are not) and the artifacts those rows name (``offline``
#: keys each file by its row's key)
KEPT_ON_OVERWRITE = (".lock", "episodes.jsonl", "rows.jsonl", "artifacts")


def _move_aside(folder: Path) -> Path | None:
    """Before a folder is claimed for other settings, its old outputs go to ``<folder>.replaced-<n>/`` (beside
    it, never deleted): a run killed after the claim leaves the new settings with no old report beside them."""
    old = [p for p in folder.iterdir() if p.name not in KEPT_ON_OVERWRITE]
    if not old:
        return None
    n = 1
    while (aside := folder.with_name(f"{folder.name}.replaced-{n}")).exists():
        n += 1
    aside.mkdir()
    for p in old:
        os.replace(p, aside / p.name)
    return aside


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def file_sha256(path: str | Path) -> str:
    """The SHA-256 hex digest of a file's bytes (weights, recordings, artifacts), read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
