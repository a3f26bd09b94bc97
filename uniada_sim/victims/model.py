"""The victim model's contract: what the library calls on a victim's module, and the optional hooks it looks
for, declared once here and checked once when a victim loads (:func:`check_model`, called by
:func:`~uniada_sim.victims.load_victim`), so a wrong hook is one line naming it at load, not a failure deep in
an attack. torch-free.

Required: ``model(frames, measurements) -> actions`` (the convention of :mod:`uniada_sim.victims.spec`).
Optional (:data:`HOOKS`): a module that lacks one gets the library's default behaviour.
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from uniada_sim.victims.spec import VictimError

OBJECTIVES = ("steer", "acc")
EXTRA_OBJECTIVES = ("throttle", "brake")


@runtime_checkable
class VictimModel(Protocol):
    """frames float (B, H, W, 3) pixel levels in [0, 255] and measurements (B,) or (B, k) [speed m/s first]
    -> (B, >= 2): column 0 acceleration-like, column 1 steering, both normalised to [-1, 1]."""

    def __call__(self, frames: Any, measurements: Any) -> Any: ...


def _names(allowed):
    def check(v):
        return isinstance(v, (tuple, list)) and len(v) > 0 and all(x in allowed for x in v)
    return check


def _hw(v) -> bool:
    return isinstance(v, (tuple, list)) and len(v) == 2 and all(isinstance(x, int) and x > 0 for x in v)


#: hook -> (is it well formed?, what it must be: the refusal's words)
HOOKS = {
    "outputs": (_names(OBJECTIVES), f"a non-empty tuple of {OBJECTIVES}: the objectives it gives (default both)"),
    "frame_hw": (_hw, "(H, W), two positive integers: the only frame size it takes (default any)"),
    "side_inputs": (lambda v: isinstance(v, (tuple, list)) and all(isinstance(x, str) for x in v),
                    "a tuple of names of a clip's side inputs appended to the measurements"),
    "attack_objectives": (lambda v: isinstance(v, (tuple, list)) and all(x in OBJECTIVES + EXTRA_OBJECTIVES for x in v),
                          f"a tuple of {OBJECTIVES + EXTRA_OBJECTIVES}: the objectives attacks may aim at"),
    "eot": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
            "a whole number >= 1: forward samples per gradient of a random defence"),
    "random": (lambda v: isinstance(v, bool), "True or False: whether its forward is random"),
    "prepare_frames": (callable, "a function (frames, mask) -> (frames, mask) applied to offline clips"),
    "bind_clips": (callable, "a function binding a whole clip's inputs (an offline-only model)"),
    "forward_all": (callable, "a function giving every head at once (training)"),
}


def check_model(model, where: str) -> None:
    """Refuse a module that is not callable or declares a hook of the wrong form, in one line naming
    ``where`` (the victim), the hook, its value and what it must be."""
    if not isinstance(model, VictimModel):
        raise VictimError(f"{where}: its model {type(model).__name__} is not callable as model(frames, measurements)")
    for name, (ok, expected) in HOOKS.items():
        value = getattr(model, name, None)
        if value is not None and not ok(value):
            raise VictimError(f"{where}: hook {name} = {value!r}: expected {expected}")
