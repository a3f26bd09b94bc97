"""uniada-sim: closed-loop test bed for universal adversarial attacks on E2E driving policies.

Importing the package registers one gymnasium id per scenario file in
``envs/`` (or the folder ``UNIADA_SIM_ENVS`` names): ``uniada_sim/<scenario>-v0``
(idempotent), with ``max_episode_steps`` = duration x policy frequency.
"""
from __future__ import annotations

import os
import sys as _sys


def _interrupted_while_starting(signum, frame):  # pragma: no cover - exercised through a subprocess
    """Ctrl-C before the command's own handling: one line and status 130 (``uniada_sim.entry``)."""
    _sys.stderr.write("uniada-sim: interrupted while starting\n")
    _sys.stderr.flush()
    os._exit(130)


def _run_as_the_command() -> bool:
    """This process is ``uniada-sim ...`` or ``python -m uniada_sim ...`` (not a program that imports us)."""
    argv = list(getattr(_sys, "orig_argv", []))
    as_module = "-m" in argv[1:] and argv[argv.index("-m", 1) + 1:argv.index("-m", 1) + 2] == ["uniada_sim"]
    return bool(_sys.argv) and os.path.basename(_sys.argv[0]) == "uniada-sim" or as_module


if _run_as_the_command():  # Ctrl-C while starting (importing gymnasium, torch) is one line
    import signal as _signal

    _signal.signal(_signal.SIGINT, _interrupted_while_starting)

# SDL (pygame, under highway-env's renderer) would turn SIGINT / SIGTERM into quit events; without its
# handlers Ctrl-C and kill work as usual (see workers.py). Must be set before SDL starts.
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")
# numpy runs float64 trig / power / exp through other (AVX-512) loops on AVX-512 hosts, a few ulps away
# from the AVX2 / libm results, and a closed loop turns that last bit into another trajectory; with those
# loops off the simulator computes the same bits on any x86-64 CPU. Only before numpy loads (a process
# that imported numpy first keeps its dispatch: see docs/reproducibility.md).
NUMPY_FEATURES_OFF = ("X86_V4 AVX512F AVX512CD AVX512VL AVX512BW AVX512DQ AVX512_SKX AVX512_CLX AVX512_CNL "
                      "AVX512_ICL AVX512_SPR AVX512_KNL AVX512_KNM AVX512FP16 AVX512BF16")
if "numpy" not in __import__("sys").modules:
    os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", NUMPY_FEATURES_OFF)
if not os.environ.get("XDG_RUNTIME_DIR"):
    # SDL prints "error: XDG_RUNTIME_DIR is invalid or not set" on every start without one; a private
    # (0700) folder of this user's is what it asks for
    import tempfile

    _xdg = os.path.join(tempfile.gettempdir(), f"uniada-sim-runtime-{os.getuid()}")
    try:
        os.makedirs(_xdg, mode=0o700, exist_ok=True)
        if os.stat(_xdg).st_uid == os.getuid():
            os.environ["XDG_RUNTIME_DIR"] = _xdg
    except OSError:
        pass

__version__ = "0.2.0"

FORMAT_VERSION = 1


def env_id(scenario: str) -> str:
    return f"uniada_sim/{scenario}-v0"


def register_envs() -> list[str]:
    """Register every scenario in ``envs/``; returns the ids. Safe to call repeatedly."""
    from gymnasium.envs.registration import register, registry

    from uniada_sim.sim.config import ScenarioError, load_scenario, scenario_names

    ids = []
    for name in scenario_names():
        eid = env_id(name)
        if eid not in registry:
            try:  # truncation at the scenario's duration, stated in the spec too
                ep = load_scenario(name)["episode"]
                steps = int(round(ep["duration"] * ep["policy_frequency"]))
            except ScenarioError:  # a broken file must not break the import: gym.make reports it
                steps = None
            register(id=eid, entry_point="uniada_sim.sim.env:CameraDrivingEnv", kwargs={"scenario": name},
                     max_episode_steps=steps)
        ids.append(eid)
    return ids


register_envs()
