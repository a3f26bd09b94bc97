"""What every defence shares: the option schema, BPDA, and :class:`Defended`, the module in front of a victim.

A :class:`Defence` maps frames float (B, H, W, 3) RGB pixel levels in [0, 255] to frames of the same
shape (an input transform), or wraps the whole forward (``smooth``). :class:`Defended` chains them in
front of the victim's module and keeps the victim's convention, so attacks, the closed loop and the
offline replay use a defended victim like any other.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from uniada_sim.defences.options import Option

Forward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def bpda(x: torch.Tensor, y: torch.Tensor, mode: str) -> torch.Tensor:
    """``y`` (the transform of ``x``, computed without a graph) with the backward pass ``mode`` gives:
    ``identity`` passes the gradient to ``x`` unchanged (BPDA, Athalye et al. 2018), ``none`` passes zero
    (the plain gradient of a non-differentiable step, which is what a naive attack sees)."""
    y = y.to(x.dtype).detach()
    if mode == "identity":
        return x + (y - x.detach())
    return y + 0.0 * x


class Defence(nn.Module):
    """An input transform (override :meth:`transform`) or a wrapper of the forward (override :meth:`wrap`).

    ``gradient`` says how attacks get through it: ``exact``, ``bpda-identity``, ``none`` (broken on
    purpose) or ``eot``; ``random`` that two forwards of one input differ."""
    OPTIONS: dict[str, Option] = {}
    name = ""
    random = False

    def __init__(self, **options):
        super().__init__()
        self.options = options

    @property
    def gradient(self) -> str:
        return "exact"

    @property
    def eot(self) -> int:
        return 1

    def term(self) -> str:
        """The spec term that rebuilds it, defaults included: ``jpeg?quality=75&bpda=identity``."""
        return self.name + "?" + "&".join(f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in self.options.items())

    def short(self) -> str:
        """A file-name-safe label of its non-default options: ``jpeg75``."""
        return self.name

    def transform(self, frames: torch.Tensor) -> torch.Tensor:
        return frames

    def wrap(self, fn: Forward) -> Forward:
        return lambda frames, meas: fn(self.transform(frames), meas)


class Defended(nn.Module):
    """``inner`` behind ``defences`` (applied left to right); attribute reads go to ``inner``.

    With a random defence, a forward under a gradient (an attack's step) averages ``eot`` independent
    forwards: the gradient of that mean is the expectation-over-transformation gradient."""

    def __init__(self, inner: nn.Module, defences: list[Defence]):
        super().__init__()
        self.inner = inner
        self.defences = nn.ModuleList(defences)
        self.training = inner.training  # the wrapper reports the mode of what it wraps
        self.eot = max((d.eot for d in defences if d.random), default=1)

    @property
    def random(self) -> bool:
        """A defence draws noise: two EOT draws of one input differ (each draw itself is reproducible)."""
        return any(d.random for d in self.defences)

    def _once(self, frames, meas, draw: int = 0):
        for d in self.defences:
            if d.random:
                d.draw = draw
        fn: Forward = self.inner
        for d in reversed(self.defences):
            fn = d.wrap(fn)
        return fn(frames, meas)

    def forward(self, frames, meas):
        if self.eot > 1 and torch.is_grad_enabled() and frames.requires_grad:
            return torch.stack([self._once(frames, meas, k) for k in range(self.eot)]).mean(0)
        return self._once(frames, meas)

    def __getattr__(self, name):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(super().__getattr__("inner"), name)
