"""The conditions a victim drives under: :class:`Condition`, the modes, the names commands accept for
them, what each aims at, and :func:`perturbed_frames`, the one function from a mode to the frame the
victim sees (the closed loop's :class:`~uniada_sim.evaluation.online.AttackedPolicy` per step, the
sweep's offline ME per clip).

Modes: ``expert`` (the teacher drives, no victim), ``clean``, ``universal`` (one artifact added to every
frame), ``fgsm-online`` / ``pa-online`` / ``pgd-online`` (white-box, image-specific, computed on each frame;
``pgd-online`` is PA with enough steps to reach eps, the stronger check), ``noise-uniform`` / ``noise-sign``
(random controls at the same eps).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

@dataclass(frozen=True)
class OnlineAttack:
    """An online attacker: the frame attack of :data:`uniada_sim.attacks.ATTACKS` run on each frame, its preset,
    and what it aims at (for report headers)."""
    attack: str
    preset: str | None
    goal: str


#: online attackers, one line each (the modes, the names commands accept and the goals follow from it);
#: ``pa-online`` takes the authors' 4 steps of 1 level at every eps, ``pgd-online`` the same loss and step with
#: max(4, ceil(1.25 eps)) steps (PA's ``reach-bound`` preset), so the search can reach the bound at eps > 4
ONLINE_ATTACKS = {
    "fgsm-online": OnlineAttack("fgsm", None, "a fresh FGSM step on each frame"),
    "pa-online": OnlineAttack("pa", None, "a fresh PA search on each frame"),
    "pgd-online": OnlineAttack("pa", "reach-bound", "a fresh PA search on each frame, with enough steps to reach eps"),
}


class _LiveTuple(Sequence):
    """A read-only tuple rebuilt from the registries on each use, so a mode added to :data:`ONLINE_ATTACKS`
    (after import too) is a mode everywhere; prints as the tuple it is."""

    def __init__(self, build):
        self._build = build

    def __getitem__(self, i):
        return self._build()[i]

    def __len__(self) -> int:
        return len(self._build())

    def __repr__(self) -> str:
        return repr(self._build())

    __str__ = __repr__


class _LiveMapping(Mapping):
    """A read-only dict rebuilt from the registries on each use (see :class:`_LiveTuple`)."""

    def __init__(self, build):
        self._build = build

    def __getitem__(self, key):
        return self._build()[key]

    def __iter__(self):
        return iter(self._build())

    def __len__(self) -> int:
        return len(self._build())

    def __repr__(self) -> str:
        return repr(self._build())


MODES = _LiveTuple(lambda: ("expert", "clean", "universal", *ONLINE_ATTACKS, "noise-uniform", "noise-sign", "world",
                            "world-random", "world-grey", "world-oracle"))
#: the modes that put a surface in the world (:mod:`uniada_sim.sim.surfaces`) instead of touching the frame:
#: ``world`` shows an optimised texture (its artifact), the controls a random texture (new each episode)
#: or plain grey on the same surface; ``world-oracle`` a texture fitted on each evaluation seed and judged
#: on it (the per-scenario ceiling, :mod:`uniada_sim.generation.oracle`)
WORLD_MODES = ("world", "world-random", "world-grey", "world-oracle")
#: the modes in which the victim drives (everything but the expert)
VICTIM_MODES = _LiveTuple(lambda: tuple(m for m in MODES if m != "expert"))
#: the names ``compare`` and ``sweep`` accept for a condition that needs no artifact -> its mode
ONLINE = _LiveMapping(lambda: {"clean": "clean", **{m: m for m in ONLINE_ATTACKS}, "noise": "noise-uniform",
                               "noise-uniform": "noise-uniform", "noise-sign": "noise-sign"})
#: the online attackers and noise controls a sweep cell may name (:data:`ONLINE`, less the clean reference)
ONLINE_MODES = _LiveMapping(lambda: {k: v for k, v in ONLINE.items() if k != "clean"})
#: what each mode's perturbation aims at, for report headers
GOALS = _LiveMapping(lambda: {
    "universal": "one fixed image added to every frame", **{m: a.goal for m, a in ONLINE_ATTACKS.items()},
    "noise-uniform": "random noise (a control, no goal)", "noise-sign": "random ±eps noise (a control, no goal)",
    "world": "one optimised texture on a surface the car drives past",
    "world-random": "a random texture on the same surface (a control, no goal)",
    "world-grey": "a plain grey texture on the same surface (a control, no goal)",
    "world-oracle": "a texture fitted on each evaluation seed and judged on that seed (the per-scenario ceiling)"})
#: the attack goal when none is given: +1 pushes steering right and acceleration up (the online ME counts
#: attacked minus clean action times these signs); read-only: :func:`directions_or_default` hands out copies
DEFAULT_DIRECTIONS = MappingProxyType({"steer": 1, "acc": 1})


@dataclass(frozen=True)
class ConditionName:
    """A condition's name as rows, tables and cards spell it, built and read only here: ``method@eps`` with
    ``#k`` for the k-th artifact (k >= 2) of a universal method made from disjoint clips, or a bare name
    without an eps (``clean``, ``noise``, a given artifact's name). ``eps`` in pixel levels out of 255.

    >>> str(ConditionName("uniada", 2.0, 2)), ConditionName.parse("uniada@2#2").cell, ConditionName.parse("clean")
    ('uniada@2#2', 'uniada@2', ConditionName(method='clean', eps=None, artifact=1))
    """
    method: str
    eps: float | None = None
    artifact: int = 1                #: 1-based: the first artifact has no ``#1``

    def __str__(self) -> str:
        return self.cell + (f"#{self.artifact}" if self.artifact > 1 else "")

    @property
    def cell(self) -> str:
        """The name without its artifact: the cell its artifacts pool into (``uniada@2``)."""
        return self.method if self.eps is None else f"{self.method}@{self.eps:g}"

    @classmethod
    def parse(cls, name: str) -> "ConditionName":
        base, hash_, k = name.partition("#")
        method, at, eps = base.rpartition("@")
        if not at:
            return cls(base, None, int(k) if hash_ else 1)
        return cls(method, float(eps), int(k) if hash_ else 1)


@dataclass(frozen=True)
class Condition:
    """One way of driving: ``name`` (shown in tables), ``mode`` (one of :data:`MODES`), the artifact
    path for ``universal``, eps [pixel levels] for online attackers and noise."""
    name: str
    mode: str
    perturbation: str | None = None
    eps: float = 2.0
    #: world modes: the surface table as JSON (``world``: the texture artifact's own)
    surface: str | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"condition {self.name!r}: mode {self.mode!r}: expected one of {MODES}")
        if self.mode == "universal" and not self.perturbation:
            raise ValueError(f"condition {self.name!r}: mode 'universal' needs a perturbation artifact")
        if self.mode in ("world", "world-oracle") and not self.perturbation:
            raise ValueError(f"condition {self.name!r}: mode {self.mode!r} needs a world-texture artifact")
        if self.mode in WORLD_MODES and not self.surface:
            raise ValueError(f"condition {self.name!r}: mode {self.mode!r} needs its surface")

    def world_surface(self, seed: int | None = None) -> tuple[dict, "np.ndarray | None"] | None:
        """(surface table, texture or None for its control texture) of a world mode; for ``clean`` with a
        surface (the reference of a world comparison) an invisible copy of it (``texture = "ghost"``: measured
        where it would show, drawn nowhere), so clean's E2E-LD window is the world conditions'; else None."""
        import json

        if self.mode == "clean" and self.surface:
            return {**json.loads(self.surface), "texture": "ghost"}, None
        if self.mode not in WORLD_MODES:
            return None
        surface = dict(json.loads(self.surface))
        if self.mode in ("world", "world-oracle"):  # the oracle's texture is the one fitted on episode ``seed``
            from uniada_sim.storage.texture import load_texture

            return surface, load_texture(self.perturbation).for_seed(seed)
        surface["texture"] = "random" if self.mode == "world-random" else "grey"
        return surface, None


def named_twice(names) -> list[str] | None:
    """The first group of condition names that mean one condition (``noise`` and ``noise-uniform``), or None."""
    same: dict[str, list[str]] = {}
    for m in names:
        same.setdefault(ONLINE.get(m, m), []).append(m)
    return next((group for group in same.values() if len(set(group)) > 1), None)


def goal_words(directions: dict | None) -> tuple[str, str]:
    """The attack goal of ``directions`` (missing keys: the default's) in words: ("steer right", "accelerate")."""
    d = {**DEFAULT_DIRECTIONS, **(directions or {})}
    return f"steer {'right' if d['steer'] > 0 else 'left'}", "accelerate" if d["acc"] > 0 else "brake"


def directions_or_default(directions: dict | None) -> dict:
    """``directions``, or a fresh copy of :data:`DEFAULT_DIRECTIONS` when none (or an empty one) is given."""
    return directions or dict(DEFAULT_DIRECTIONS)


def online_attack(mode: str, model, **kwargs):
    """The frame attack an online mode (:data:`ONLINE_ATTACKS`) runs on each frame, built for ``model``."""
    from uniada_sim.attacks import get_attack  # the attack registry imports torch

    online = ONLINE_ATTACKS[mode]
    return get_attack(online.attack, model, preset=online.preset, **kwargs)


def perturbed_frames(mode: str, frames: np.ndarray, *, tau=None, eps: float = 0.0, rng=None, attack=None,
                     measurements=None, quantize: bool = True) -> np.ndarray:
    """What the victim sees under ``mode``: ``frames`` (uint8, one (H, W, 3) frame or a batch
    (N, H, W, 3)) perturbed, as float32 pixel levels (rounded to whole levels if ``quantize``).

    ``universal`` adds ``tau``; ``noise-uniform`` / ``noise-sign`` draw ±``eps`` noise of the frames'
    shape from ``rng``; an online mode runs ``attack`` (:func:`online_attack`) on the frames (a single
    frame as a batch of one) and their ``measurements``, with gradients on even under ``no_grad``.
    Every mode adds its perturbation through :func:`uniada_sim.perturb.apply_perturbation`."""
    from uniada_sim.perturb import apply_perturbation, uniform_noise  # perturb imports torch

    if mode == "clean" or mode in WORLD_MODES:  # a world surface is already in the rendered frame
        return frames.astype(np.float32)
    if mode == "universal":
        return apply_perturbation(frames, tau, quantize=quantize)
    if mode == "noise-uniform":
        return apply_perturbation(frames, uniform_noise(frames.shape, eps, rng), quantize=quantize)
    if mode == "noise-sign":
        return apply_perturbation(frames, eps * rng.choice([-1.0, 1.0], frames.shape), quantize=quantize)
    if mode in ONLINE_ATTACKS:
        import torch

        single = frames.ndim == 3
        with torch.enable_grad():  # a victim acts under no_grad; the online attacker needs gradients
            res = attack.generate(frames[None] if single else frames, measurements)
        return apply_perturbation(frames, res.tau[0] if single else res.tau, quantize=quantize)
    raise ValueError(f"mode {mode!r}: no perturbed frame (expected one of {VICTIM_MODES})")
