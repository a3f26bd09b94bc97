"""The attack library: one class per method, a registry by name, presets and validated parameters.

>>> from uniada_sim.attacks import ATTACKS, get_attack, resolve_params
>>> sorted(ATTACKS["uniada"].presets)
['authors', 'paper-table']
>>> resolve_params(ATTACKS["uniada"], "paper-table", {"epochs": 20})
{'grad_space': 'pixel', 'lr': 0.2, 'lr_grad': 0.005, 'epochs': 20}
>>> resolve_params(ATTACKS["fgsm"], None, {"lr": 0.1})
Traceback (most recent call last):
...
uniada_sim.attacks.base.AttackError: fgsm: unknown parameter 'lr'; valid keys: batch, beta
>>> attack = get_attack("uniada", model, eps=2.0)          # doctest: +SKIP
>>> result = attack.generate(frames_uint8, speeds_ms)      # doctest: +SKIP
>>> result.tau.shape, result.stats["survival"]             # doctest: +SKIP
((64, 128, 3), 0.93)
"""
from __future__ import annotations

from uniada_sim.attacks.base import COMMON, Attack, AttackError, AttackResult, non_default, parse_value, resolve_params
from uniada_sim.attacks.deepbillboard import DeepBillboard
from uniada_sim.attacks.deepmaneuver import DeepManeuver
from uniada_sim.attacks.fgsm import FGSM
from uniada_sim.attacks.pa import PerturbationAttack
from uniada_sim.attacks.uniada import UniAda, UniAdaAcc, UniAdaSteer, UniEqual
from uniada_sim.attacks.uniada_cl import UniAdaCL

ATTACKS: dict[str, type[Attack]] = {cls.name: cls for cls in (
    UniAda, UniEqual, UniAdaSteer, UniAdaAcc, UniAdaCL, FGSM, PerturbationAttack, DeepBillboard, DeepManeuver)}


def get_attack(name: str, model, preset: str | None = None, params: dict | None = None, **kwargs) -> Attack:
    """An attack by name: its ``preset`` (default "authors"), then ``params`` (hyperparameters,
    checked against the signature), then common keywords (eps, directions, seed, device, quantize)."""
    if name not in ATTACKS:
        raise AttackError(f"unknown attack method {name!r}; expected one of {sorted(ATTACKS)}")
    cls = ATTACKS[name]
    common = {k: v for k, v in kwargs.items() if k in COMMON}
    hyper = {**(params or {}), **{k: v for k, v in kwargs.items() if k not in COMMON}}
    return cls(model, **resolve_params(cls, preset, hyper), **common)


def parse_param_args(items: list[str], methods: list[str]) -> dict[str, dict]:
    """``--param KEY=VALUE`` / ``--param METHOD.KEY=VALUE`` -> {method: {key: value}}.

    A bare key applies to every listed method that has it; a key no listed method has, or a value
    of the wrong type, is an :class:`AttackError` naming the valid keys."""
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
            out[m][bare] = parse_value(ATTACKS[m], bare, value)
    return out


def check_preset(preset: str | None, methods: list[str]) -> dict[str, str | None]:
    """The preset each method runs under: ``preset`` where the method has it, else its default;
    a preset none of the methods has is an error."""
    if preset is None:
        return {m: None for m in methods}
    have = [m for m in methods if preset in ATTACKS[m].presets]
    if not have:
        names = sorted({p for m in methods for p in ATTACKS[m].presets})
        raise AttackError(f"--preset {preset!r}: no such preset for {', '.join(methods)}; presets: {', '.join(names)}")
    return {m: (preset if m in have else None) for m in methods}


__all__ = ["ATTACKS", "Attack", "AttackError", "AttackResult", "check_preset", "get_attack", "non_default",
           "parse_param_args", "parse_value", "resolve_params"]
