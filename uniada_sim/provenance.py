"""Where a result came from: the commit, the code, the packages and the host that made it.

Every card the bench writes and every file under ``results/`` carries :func:`provenance` so that a number
quoted in a paper can be traced to the exact code and machine (RobustBench's ``model_info`` and AutoAttack's
``version=`` are the anchors). :func:`write_result` is the one writer of ``results/*.json``: the command line,
the seeds and episodes it ran, and the numbers, beside the provenance — nothing typed by hand.

>>> p = provenance(seeds=[400000, 400019])
>>> sorted(p) == sorted(FIELDS)
True
>>> p["version"] == __import__("uniada_sim").__version__ and p["seeds"] == [400000, 400019]
True
"""
from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from uniada_sim import __version__
from uniada_sim.atomic import write_json
from uniada_sim.storage.artifact import code_fingerprint

#: the keys of :func:`provenance`
FIELDS = ("commit", "dirty", "code_fingerprint", "version", "packages", "python", "cpu", "aten_capability",
          "command", "seeds")
#: the packages whose versions can change a number (the simulator, the arithmetic, the statistics)
PACKAGES = ("torch", "numpy", "gymnasium", "highway-env", "scipy", "opencv-python-headless")
ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def commit() -> str | None:
    """The checkout's HEAD commit (40 hex), or None outside a git checkout (an installed wheel)."""
    return _git("rev-parse", "HEAD") if (ROOT / ".git").exists() else None


def dirty() -> bool | None:
    """Whether the package's sources differ from HEAD (a number made then is not HEAD's); None without git."""
    if commit() is None:
        return None
    return bool(_git("status", "--porcelain", "--", "uniada_sim", "envs", "agents"))


def cpu() -> str:
    """The host CPU's model name (``/proc/cpuinfo``; the platform's processor elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def packages() -> dict[str, str | None]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def aten_capability() -> str | None:
    """The float32 kernels torch picked for this CPU (``ATEN_CPU_CAPABILITY``; float64 rows do not depend on it)."""
    try:
        import torch

        return torch.backends.cpu.get_cpu_capability()
    except Exception:  # noqa: BLE001 - an old or absent torch: the field says unknown, nothing else depends on it
        return None


def provenance(command: str | None = None, seeds: list[int] | None = None) -> dict:
    """The commit (and whether the sources differed from it), code fingerprint, version, package versions,
    Python, CPU and ATen capability of this process; ``command`` (default: this process's command line) and
    ``seeds`` ([first, last]) as given."""
    if command is None:
        argv = sys.argv[:]
        argv[0] = Path(argv[0]).name if argv else ""
        command = " ".join(argv)
    return {"commit": commit(), "dirty": dirty(), "code_fingerprint": code_fingerprint(), "version": __version__,
            "packages": packages(), "python": platform.python_version(), "cpu": cpu(),
            "aten_capability": aten_capability(), "command": command, "seeds": seeds}


def write_result(path: str | Path, numbers: dict, *, command: str | None = None, seeds: list[int] | None = None,
                 episodes: int | None = None) -> Path:
    """Write one result file: ``{"provenance": ..., "episodes": ..., **numbers}`` atomically, and return its path.
    ``numbers`` must not use the keys ``provenance`` or ``episodes``."""
    clash = {"provenance", "episodes"} & set(numbers)
    if clash:
        raise ValueError(f"write_result({path}): numbers use the reserved keys {sorted(clash)}")
    return write_json(Path(path), {"provenance": provenance(command, seeds), "episodes": episodes, **numbers})
