"""uniada-sim: closed-loop test bed for universal adversarial attacks on E2E driving policies.

Importing the package registers one gymnasium id per scenario file in
``envs/``: ``uniada_sim/<scenario>-v0`` (idempotent).
"""
from __future__ import annotations

import os

# SDL (pygame, under highway-env's renderer) would turn SIGINT / SIGTERM into quit events; without its
# handlers Ctrl-C and kill work as usual (see workers.py). Must be set before SDL starts.
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

__version__ = "0.1.0"

FORMAT_VERSION = 1


def env_id(scenario: str) -> str:
    return f"uniada_sim/{scenario}-v0"


def register_envs() -> list[str]:
    """Register every scenario in ``envs/``; returns the ids. Safe to call repeatedly."""
    from gymnasium.envs.registration import register, registry

    from .config import scenario_names

    ids = []
    for name in scenario_names():
        eid = env_id(name)
        if eid not in registry:
            register(id=eid, entry_point="uniada_sim.env:CameraDrivingEnv", kwargs={"scenario": name})
        ids.append(eid)
    return ids


register_envs()
