"""A median filter as a defence (Xu et al., NDSS 2018, feature squeezing).

Distance: none (an input transform). Options: ``k`` odd, 3-9 (3): the window is k x k pixels per channel,
the border replicated. Shapes: frames (B, H, W, 3) float levels -> the same. The median is piecewise the
identity of one input pixel, so its gradient is exact (each output pixel passes its gradient to the
pixel it selected). Cost: k*k values per pixel (about 2 ms for 64 frames of 64x128 at k=3).

>>> import torch
>>> x = torch.zeros(1, 5, 5, 3); x[0, 2, 2] = 255.0          # one bright pixel
>>> float(DEFENCE(k=3).transform(x).max())
0.0
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from uniada_sim.defences.base import Defence
from uniada_sim.defences.options import Option


class Median(Defence):
    name = "median"
    OPTIONS = {"k": Option(int, 3, 3, 9, odd=True)}

    def short(self) -> str:
        return f"median{self.options['k']}"

    def transform(self, frames):
        k = self.options["k"]
        x = F.pad(frames.permute(0, 3, 1, 2), (k // 2,) * 4, mode="replicate")
        windows = x.unfold(2, k, 1).unfold(3, k, 1)               # (B, 3, H, W, k, k)
        return windows.reshape(*windows.shape[:4], k * k).median(-1).values.permute(0, 2, 3, 1)


DEFENCE = Median
