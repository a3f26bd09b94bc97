"""Victims: every model an attack can target, behind one registry of spec prefixes.

``load_victim(SPEC)`` returns a :class:`Victim` (see ``spec.py`` for the model convention):

=================  ================================================================  ===============
prefix             what                                                              module
=================  ================================================================  ===============
``agent:NAME``     a trained agent folder (``agents/<NAME>`` or a path); bare NAME too  ``agent.py``
``cilrs:CKPT``     coiltraine CILRS (``cilrs:random`` untrained)                      ``coil.py``
``cilr:CKPT``      coiltraine CILR                                                    ``coil.py``
``mt:CKPT``        MotionTransformer (``mt:random`` untrained)                        ``motion_transformer.py``
``torchscript:P``  any TorchScript module with a declared output mapping              ``torchscript.py``
``sb3:MODEL.zip``  a Stable-Baselines3 policy (optional extra)                        ``sb3.py``
=================  ================================================================  ===============

>>> from uniada_sim.victims import load_victim
>>> v = load_victim("highway-pilotnet")            # the same as "agent:highway-pilotnet"
>>> v.name, v.frame_shape, v.scenario, v.fingerprint[:12]
('highway-pilotnet', (64, 128, 3), 'highway', '4ad5a5eef1df')
>>> v.act([[[[0.0] * 3] * 128] * 64], [20.0]).shape        # (acc, steer), normalised
torch.Size([1, 2])

A new kind of victim is one module with a ``load(spec, kind, rest) -> Victim`` function and one
line in :data:`KINDS` (README, "Extending").
"""
from __future__ import annotations

import importlib

from uniada_sim.victims.model import check_model
from uniada_sim.victims.spec import Victim, VictimError

#: spec prefix -> (module with ``load(spec, kind, rest) -> Victim``, one-line description for --help)
KINDS: dict[str, tuple[str, str]] = {
    "agent": ("uniada_sim.victims.agent", "agent:NAME a trained agent (agents/<NAME> or a folder); a bare NAME works too"),
    "cilrs": ("uniada_sim.victims.coil", "cilrs:CHECKPOINT[?colour=bgr|rgb&objectives=2|3] coiltraine CILRS; cilrs:random untrained"),
    "cilr": ("uniada_sim.victims.coil", "cilr:CHECKPOINT coiltraine CILR"),
    "mt": ("uniada_sim.victims.motion_transformer", "mt:CHECKPOINT[?crop=65,25&domain=input|frame] MotionTransformer; mt:random"),
    "torchscript": ("uniada_sim.victims.torchscript", "torchscript:PATH[?steer_index=&acc_index=&frame=HxW&...] any TorchScript module"),
    "sb3": ("uniada_sim.victims.sb3", "sb3:MODEL.zip[?acc_index=0&steer_index=1] a Stable-Baselines3 policy"),
}


#: kinds whose modules run in float64 as they are (the others build float32 tensors inside their forward)
FLOAT64_KINDS = frozenset({"agent", "cilrs", "cilr", "torchscript"})


def load_victim(spec: str, device: str = "cpu", precision: str | None = None) -> Victim:
    """The victim a spec names; a spec without a known prefix is an agent name or folder.

    ``precision`` (``float64`` | ``float32``; default ``UNIADA_SIM_PRECISION``, else float64 on the CPU) is
    the arithmetic of its forward pass: float64 drives the same trajectory on any CPU (``precision.py``)."""
    from pathlib import Path

    from uniada_sim.victims.precision import PRECISIONS, Float64Forward, PrecisionError, requested_precision

    from uniada_sim.defences import split_chain

    given = str(spec).partition(":")[2].partition("?")[0] if ":" in str(spec) else str(spec)

    def exists(p: str) -> bool:  # a spec too long or odd to be a file name is no file
        try:
            return Path(p).exists()
        except (OSError, ValueError):
            return False

    if len(str(spec)) > 4096:
        raise VictimError(f"victim {str(spec)[:60]!r}...: {len(str(spec))} characters; a spec holds at most 4096")
    if not exists(spec) and not exists(given):  # a model file may hold a + in its name
        base, chain = split_chain(spec)
        if chain:
            return _defended(load_victim(base, device, precision), chain, spec)
    kind, sep, rest = str(spec).partition(":")
    if sep and kind not in KINDS and not exists(spec):
        raise VictimError(f"victim {spec!r}: unknown kind {kind!r}; expected " + ", ".join(f"{k}:" for k in KINDS)
                          + " or an agent name")
    if not sep or kind not in KINDS:
        kind, rest = "agent", str(spec)
    module = importlib.import_module(KINDS[kind][0])
    victim = module.load(f"{kind}:{rest}" if kind != "agent" else str(spec), kind, rest)
    precision = precision or requested_precision(device)
    if precision not in PRECISIONS:
        raise PrecisionError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if precision == "float64" and kind in FLOAT64_KINDS:
        wrapped = Float64Forward(victim.model)
        if kind == "torchscript" and not _runs_in_float64(wrapped, victim.frame_shape):
            wrapped.inner.float()  # a frozen or traced archive with float32 inside: it stays float32
        else:
            victim.model = wrapped
            victim.precision = "float64"
    if device != "cpu":
        victim.model.to(device)
    check_model(victim.model, f"victim {victim.name!r}")
    return victim


def _defended(victim: Victim, chain: list[tuple[str, str]], spec: str) -> Victim:
    """``victim`` behind the defences ``chain`` names (``defences/``): its name, spec and fingerprint say
    which, so an artifact made against the defended victim is injected into it alone."""
    import hashlib

    from uniada_sim.defences import build
    from uniada_sim.defences.base import Defended

    defences = [build(name, query, spec) for name, query in chain]
    terms = tuple(d.term() for d in defences)
    victim.model = Defended(victim.model, defences)
    victim.name = victim.name + "".join(f"+{d.short()}" for d in defences)
    victim.label = victim.label + "".join(f"+{t}" for t in terms)
    victim.spec = victim.spec + "".join(f"+{t}" for t in terms)
    victim.fingerprint = hashlib.sha256("+".join((victim.fingerprint, *terms)).encode()).hexdigest()
    victim.defences = victim.defences + terms
    kinds = [d.gradient for d in defences]
    victim.defence_gradient = "none" if "none" in kinds else ", ".join(dict.fromkeys(kinds))
    check_model(victim.model, f"victim {victim.name!r}")
    return victim


def _runs_in_float64(model, frame_shape) -> bool:
    """One forward pass of a user's module in float64 on a blank frame: frozen or traced TorchScript
    archives hold float32 constants or casts and fail there (they then run in float32)."""
    import torch

    if frame_shape is None:
        return False
    try:
        with torch.no_grad():
            model(torch.zeros((1, *frame_shape)), torch.zeros(1))
        return True
    except RuntimeError:
        return False


def help_text() -> str:
    from uniada_sim.defences import help_text as defences

    return "; ".join(desc for _, desc in KINDS.values()) + "; any of them followed by defences: " + defences()


__all__ = ["KINDS", "Victim", "VictimError", "help_text", "load_victim"]
