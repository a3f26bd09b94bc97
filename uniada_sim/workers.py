"""The one process pool of the project: workers that die with their parent and honour SIGTERM.

SDL (pygame, under highway-env's renderer) installs SIGINT / SIGTERM handlers that turn the signals
into quit events, so a worker rendering frames ignored both and outlived a killed parent for
minutes. ``SDL_NO_SIGNAL_HANDLERS=1`` (set when the package is imported, before SDL starts) stops
that; on Linux each worker also asks the kernel for SIGTERM when its parent dies (PR_SET_PDEATHSIG).
Workers ignore SIGINT: a Ctrl-C reaches the parent, which stops the pool and says what it kept.
"""
from __future__ import annotations

import os
import signal
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

#: where episodes can run: a local process pool, a Ray cluster (RAY_ADDRESS), or this process
BACKENDS = ("process", "ray", "serial")

PR_SET_PDEATHSIG = 1


def _init_worker() -> None:
    os.environ["SDL_NO_SIGNAL_HANDLERS"] = "1"
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: workers still honour SIGTERM
        pass
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)


@dataclass(frozen=True)
class Pool:
    """Where a batch of episodes runs: ``backend`` (one of :data:`BACKENDS`) and ``workers`` (processes).

    >>> Pool("serial"), Pool(workers=2).workers
    (Pool(backend='serial', workers=1), 2)
    """
    backend: str = "process"
    workers: int = 1

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r}: expected one of {', '.join(BACKENDS)}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers = {self.workers!r}: expected an integer >= 1")


def pool(workers: int) -> ProcessPoolExecutor:
    """A process pool of ``workers`` whose workers die with this process."""
    return ProcessPoolExecutor(workers, initializer=_init_worker)


def stop(executor: ProcessPoolExecutor) -> None:
    """Stop a pool's workers now (they ignore SIGINT) instead of waiting out their jobs; drop what is queued."""
    for proc in list((getattr(executor, "_processes", None) or {}).values()):
        proc.terminate()
    executor.shutdown(wait=False, cancel_futures=True)
