"""The ``uniada-sim`` console script: Ctrl-C while the package is still importing (torch takes a second or
two) ends the run with one line and status 130, like Ctrl-C later on, not with a traceback from inside an
import or an abort from torch's C++ side."""
from __future__ import annotations

import signal
import sys


def quiet_start() -> None:
    """Ctrl-C ends the process quietly (status 130) until :func:`uniada_sim.cli.main` restores Python's handler;
    the package does the same first thing when it runs as the ``uniada-sim`` script (its import registers the
    scenarios, which imports gymnasium)."""
    from uniada_sim import _interrupted_while_starting

    signal.signal(signal.SIGINT, _interrupted_while_starting)


def main() -> int:
    """Quiet Ctrl-C until :func:`uniada_sim.cli.main` has parsed its arguments and imported what they need;
    it then restores Python's handler, and Ctrl-C becomes the KeyboardInterrupt it reports."""
    quiet_start()
    from uniada_sim.cli import main as run

    return run()


if __name__ == "__main__":
    sys.exit(main())
