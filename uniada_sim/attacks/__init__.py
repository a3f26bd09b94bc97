"""The attack library: one class per method, a registry by name, presets and validated parameters.

:data:`KINDS` (name -> module, class, universal, closed loop, one line for --help) is the registry; it
imports nothing, so the command line lists the attacks without torch. :data:`ATTACKS` gives the classes,
importing each module when first asked. A new attack is one module and one line in :data:`KINDS`.

>>> from uniada_sim.attacks import ATTACKS, get_attack, resolve_params
>>> sorted(ATTACKS["uniada"].presets)
['authors', 'paper-table']
>>> resolve_params(ATTACKS["uniada"], "paper-table", {"epochs": 20})
{'grad_space': 'pixel', 'lr': 0.2, 'lr_grad': 0.005, 'epochs': 20}
>>> resolve_params(ATTACKS["fgsm"], None, {"lr": 0.1})
Traceback (most recent call last):
...
uniada_sim.attacks.base.AttackError: fgsm: unknown parameter 'lr'; valid keys: beta
>>> attack = get_attack("uniada", model, eps=2.0)          # doctest: +SKIP
>>> result = attack.generate(frames_uint8, speeds_ms)      # doctest: +SKIP
>>> result.tau.shape, result.stats["survival"]             # doctest: +SKIP
((64, 128, 3), 0.93)
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, NamedTuple

from uniada_sim.lazy import Lazy

if TYPE_CHECKING:
    from uniada_sim.attacks.base import Attack


class Kind(NamedTuple):
    """One attack in the registry: where its class lives and what the command line needs to know of it."""
    module: str
    cls: str
    universal: bool        #: one perturbation for every frame (else a fresh one per frame)
    closed_loop: bool      #: it drives the victim while generating (compare / sweep only)
    help: str


#: name -> :class:`Kind`; the classes' own ``name`` / ``universal`` / ``closed_loop`` agree (tests check)
KINDS: dict[str, Kind] = {
    "uniada": Kind("uniada_sim.attacks.uniada", "UniAda", True, False, "UniAda: multi-objective, AWS (the paper)"),
    "uniequal": Kind("uniada_sim.attacks.uniada", "UniEqual", True, False, "UniAda with equal, fixed weights"),
    "single-steer": Kind("uniada_sim.attacks.uniada", "UniAdaSteer", True, False, "UniAda on steering alone"),
    "single-acc": Kind("uniada_sim.attacks.uniada", "UniAdaAcc", True, False, "UniAda on acceleration alone"),
    "uniada-cl": Kind("uniada_sim.attacks.uniada_cl", "UniAdaCL", True, True, "UniAda re-optimised on closed-loop rounds"),
    "fgsm": Kind("uniada_sim.attacks.fgsm", "FGSM", False, False, "FGSM, one signed step per frame"),
    "pa": Kind("uniada_sim.attacks.pa", "PerturbationAttack", False, False, "PA, iterative per frame (Zhang et al.)"),
    "deepbillboard": Kind("uniada_sim.attacks.deepbillboard", "DeepBillboard", True, False, "DeepBillboard (ICSE 2020)"),
    "deepmaneuver": Kind("uniada_sim.attacks.deepmaneuver", "DeepManeuver", True, False, "DeepManeuver"),
}


#: name -> attack class, each module imported on first use
ATTACKS: Mapping[str, "type[Attack]"] = Lazy(KINDS, "cls")

#: what ``from uniada_sim.attacks import X`` reaches in ``base`` (imported, with torch, only when asked for)
_FROM_BASE = ("COMMON", "Attack", "AttackError", "AttackResult", "non_default", "parse_value", "resolve_params")


def __getattr__(name: str):
    if name in _FROM_BASE:
        from uniada_sim.attacks import base

        return getattr(base, name)
    raise AttributeError(f"module 'uniada_sim.attacks' has no attribute {name!r}")


def get_attack(name: str, model, preset: str | None = None, params: dict | None = None, **kwargs) -> Attack:
    """An attack by name: its ``preset`` (default "authors"), then ``params`` (hyperparameters,
    checked against the signature), then common keywords (eps, directions, seed, device, quantize)."""
    from uniada_sim.attacks.base import COMMON, AttackError, resolve_params

    if name not in KINDS:
        raise AttackError(f"unknown attack method {name!r}; expected one of {sorted(KINDS)}")
    cls = ATTACKS[name]
    common = {k: v for k, v in kwargs.items() if k in COMMON}
    hyper = {**(params or {}), **{k: v for k, v in kwargs.items() if k not in COMMON}}
    return cls(model, **resolve_params(cls, preset, hyper), **common)


def parse_param_args(items: list[str], methods: list[str]) -> dict[str, dict]:
    """``--param KEY=VALUE`` / ``--param METHOD.KEY=VALUE`` -> {method: {key: value}}.

    A bare key applies to every listed method that has it; a key no listed method has, or a value
    of the wrong type, is an :class:`AttackError` naming the valid keys."""
    from uniada_sim.attacks.base import AttackError, parse_value

    out: dict[str, dict] = {m: {} for m in methods}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise AttackError(f"--param {item!r}: expected KEY=VALUE or METHOD.KEY=VALUE")
        method, dot, bare = key.rpartition(".")
        targets = [method] if dot else [m for m in methods if bare in ATTACKS[m].hyperparameters()]
        if dot and method not in methods:
            raise AttackError(f"--param {item!r}: method {method!r} is not among the methods run ({', '.join(methods)})")
        if not targets:
            valid = sorted({k for m in methods for k in ATTACKS[m].hyperparameters()})
            raise AttackError(f"--param {item!r}: unknown parameter {bare!r} for {', '.join(methods)}; "
                              f"valid keys: {', '.join(valid)}")
        for m in targets:
            if bare in out[m]:
                raise AttackError(f"--param {item!r}: {bare!r} given twice for {m}; give each parameter once")
            out[m][bare] = parse_value(ATTACKS[m], bare, value)
    return out


def check_preset(preset: str | None, methods: list[str]) -> dict[str, str | None]:
    """The preset each method runs under: ``preset`` where the method has it, else its default;
    a preset none of the methods has is an error."""
    from uniada_sim.attacks.base import AttackError

    if preset is None:
        return {m: None for m in methods}
    have = [m for m in methods if preset in ATTACKS[m].presets]
    if not have:
        names = sorted({p for m in methods for p in ATTACKS[m].presets})
        raise AttackError(f"--preset {preset!r}: no such preset for {', '.join(methods)}; presets: {', '.join(names)}")
    return {m: (preset if m in have else None) for m in methods}


__all__ = ["ATTACKS", "KINDS", "Attack", "AttackError", "AttackResult", "check_preset", "get_attack", "non_default",
           "parse_param_args", "parse_value", "resolve_params"]


def clips(method: str, artifacts: int) -> int:
    """Artifacts a universal ``method`` gets per eps under ``--artifacts``: a closed-loop attack (uniada-cl)
    one, its rounds driving fixed generation seeds; any other ``artifacts``. Read from :data:`KINDS`, so the
    protocol and the command line use it without importing torch."""
    return 1 if KINDS[method].closed_loop else artifacts
