"""How attacks are made in one run, as one value the job functions pass along (torch-free).

>>> s = AttackSettings(eps=4.0, presets={"uniada": "paper-table"}, params={"uniada": {"epochs": 50}})
>>> s.preset("uniada"), s.params_of("uniada"), s.params_of("fgsm"), s.eps
('paper-table', {'epochs': 50}, None, 4.0)
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class AttackSettings:
    """``eps``: the L-inf bound [pixel levels out of 255]; per method its ``presets`` name and ``params``
    (hyperparameters, checked by the attack's constructor); ``directions`` of the goal ({"steer": ±1,
    "acc": ±1}; None: the default goal); ``seed`` of the attack's random start; the torch ``device``."""
    eps: float = 2.0
    presets: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    directions: dict | None = None
    seed: int = 0
    device: str = "cpu"

    def preset(self, method: str) -> str | None:
        return (self.presets or {}).get(method)

    def params_of(self, method: str) -> dict | None:
        return (self.params or {}).get(method)
