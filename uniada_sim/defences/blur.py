"""A Gaussian blur as a defence.

Distance: none (an input transform). Options: ``sigma`` 0.3-5 pixels (1.0); the kernel spans
``2 * ceil(3 sigma) + 1`` pixels, the border replicated. Shapes: frames (B, H, W, 3) float levels ->
the same. Differentiable: attacks take its exact gradient. Computed in float64 (the same on any CPU).

>>> import torch
>>> x = torch.rand(2, 16, 16, 3) * 255
>>> y = DEFENCE(sigma=1.0).transform(x)
>>> bool(abs(float(y.mean() - x.mean())) < 2.0 and float(y.std()) < float(x.std()))
True
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from uniada_sim.defences.base import Defence
from uniada_sim.defences.options import Option


class Blur(Defence):
    name = "blur"
    OPTIONS = {"sigma": Option(float, 1.0, 0.3, 5.0)}

    def short(self) -> str:
        return f"blur{self.options['sigma']:g}"

    def transform(self, frames):
        s = self.options["sigma"]
        r = math.ceil(3 * s)
        t = torch.arange(-r, r + 1, dtype=torch.float64, device=frames.device)
        g = torch.exp(-t ** 2 / (2 * s * s))
        g = g / g.sum()
        x = frames.permute(0, 3, 1, 2).double()
        x = F.pad(x, (r, r, r, r), mode="replicate")
        x = F.conv2d(x, g.view(1, 1, 1, -1).repeat(3, 1, 1, 1), groups=3)   # along W
        x = F.conv2d(x, g.view(1, 1, -1, 1).repeat(3, 1, 1, 1), groups=3)   # along H
        return x.permute(0, 2, 3, 1).to(frames.dtype)


DEFENCE = Blur
