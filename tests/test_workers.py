import os
import signal
import subprocess
import sys
import time

# Workers busy in a long task with SDL started (as when highway-env renders): before the fix they
# ignored SIGTERM and outlived a killed parent until their task ended.
SCRIPT = """
import os, sys, time
from uniada_sim.workers import pool
def busy(folder):
    import pygame
    pygame.display.init()
    open(os.path.join(folder, str(os.getpid())), "w").close()
    time.sleep(60)
with pool(2) as p:
    list(p.map(busy, [sys.argv[1]] * 2))
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_busy_workers_die_with_their_parent(tmp_path):
    for sig in (signal.SIGKILL, signal.SIGTERM):
        folder = tmp_path / sig.name
        folder.mkdir()
        proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(folder)])
        deadline = time.monotonic() + 30
        while len(os.listdir(folder)) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        pids = [int(p) for p in os.listdir(folder)]
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        os.kill(proc.pid, sig)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in pids), f"workers outlived a parent killed by {sig.name}"


def test_the_package_turns_off_sdl_signal_handlers():
    env = {k: v for k, v in os.environ.items() if k != "SDL_NO_SIGNAL_HANDLERS"}
    out = subprocess.run([sys.executable, "-c", "import os, uniada_sim; print(os.environ['SDL_NO_SIGNAL_HANDLERS'])"],
                         capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == "1"
