"""The one in-process replay: the victim (or the expert) drives one seed under one way of driving.

Every path that drives an episode goes through :func:`drive_one`: the evaluator's worker
(:func:`~uniada_sim.evaluation.closed_loop.episode_row`), ``--video``, the rerun viewer, the generation
clip, and the closed-loop rounds of uniada-cl and of the world attacks. So a condition means the same
surfaces, driver, directions and seed wherever it is replayed. :func:`drive_condition` is the same for a
:class:`~uniada_sim.evaluation.conditions.Condition`, whose artifact files it loads.
"""
from __future__ import annotations

from uniada_sim.evaluation.conditions import Condition
from uniada_sim.evaluation.online import AttackedPolicy
from uniada_sim.sim.expert import ExpertConfig
from uniada_sim.sim.rollout import ExpertPolicy, run_episode
from uniada_sim.storage.artifact import load_perturbation


def set_world(env, world) -> None:
    """The surfaces of ``env``'s next episodes: its scenario's own, plus ``world`` = (surface, texture or None)
    of a world condition (:meth:`~uniada_sim.evaluation.conditions.Condition.world_surface`), or none more."""
    own = env.scenario.surfaces
    env.set_surfaces(own if world is None else own + [world[0]],
                     None if world is None else [None] * len(own) + [world[1]])


def drive_one(env, victim, mode: str, seed: int, *, perturbation=None, world=None, eps: float = 2.0,
              directions: dict | None = None, allow_transfer: bool = False, teacher: dict | None = None,
              max_steps: int | None = None, watch=None, wrap=None):
    """Drive ``seed`` in ``env`` in ``mode``; returns (Episode, driver).

    ``perturbation``: the Perturbation of mode ``universal``; ``world``: (surface, texture or None) put on
    the road for this episode (any mode: the rounds drive clean past their current texture), else only the
    scenario's own surfaces; ``eps`` [pixel levels] of online attackers and noise; ``teacher``: the expert's
    settings in mode ``expert``. ``wrap(driver)`` may wrap the driver (the rounds record what it saw);
    ``watch(driver)`` may return an ``on_step`` callback (the video, the viewer)."""

    set_world(env, world)  # an env is reused across episodes: every episode sets its own surfaces
    if mode == "expert":
        driver = ExpertPolicy(ExpertConfig(**(teacher or {})))
    else:
        driver = AttackedPolicy(victim, mode, perturbation, eps, directions=directions,
                                allow_transfer=allow_transfer)
    if wrap is not None:
        driver = wrap(driver)
    ep = run_episode(env, driver, seed=seed, max_steps=max_steps, on_step=watch(driver) if watch else None)
    return ep, driver


def drive_condition(env, victim, condition: Condition, seed: int, **kwargs):
    """:func:`drive_one` under ``condition``: its artifact (a perturbation, or a world texture on its
    surface) loaded from its file; ``kwargs`` as :func:`drive_one`'s."""
    pert = None
    if condition.mode == "universal":
        pert = load_perturbation(condition.perturbation)
    return drive_one(env, victim, condition.mode, seed, perturbation=pert, world=condition.world_surface(seed),
                     eps=condition.eps, **kwargs)
