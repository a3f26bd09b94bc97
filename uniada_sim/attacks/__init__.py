"""The attack library: one class per method, a registry by name.

>>> from uniada_sim.attacks import get_attack
>>> attack = get_attack("uniada", model, eps=2.0)          # doctest: +SKIP
>>> result = attack.generate(frames_uint8, speeds_ms)      # doctest: +SKIP
>>> result.tau.shape                                        # doctest: +SKIP
(64, 128, 3)
"""
from __future__ import annotations

from .base import Attack, AttackError, AttackResult
from .deepbillboard import DeepBillboard
from .deepmaneuver import DeepManeuver
from .fgsm import FGSM
from .pa import PerturbationAttack
from .uniada import UniAda, UniAdaAcc, UniAdaSteer, UniEqual

ATTACKS: dict[str, type[Attack]] = {cls.name: cls for cls in (
    UniAda, UniEqual, UniAdaSteer, UniAdaAcc, FGSM, PerturbationAttack, DeepBillboard, DeepManeuver)}


def get_attack(name: str, model, **kwargs) -> Attack:
    if name not in ATTACKS:
        raise AttackError(f"unknown attack method {name!r}; expected one of {sorted(ATTACKS)}")
    return ATTACKS[name](model, **kwargs)


__all__ = ["ATTACKS", "Attack", "AttackError", "AttackResult", "get_attack"]
