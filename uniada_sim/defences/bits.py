"""Bit-depth reduction as a defence (Xu et al., NDSS 2018, feature squeezing).

Distance: none (an input transform). Options: ``bits`` 1-7 (5), ``bpda`` identity | none.
Shapes: frames (B, H, W, 3) float RGB levels in [0, 255] -> the same, on ``2**bits`` levels
(``round(x / 255 * (2**bits - 1)) * 255 / (2**bits - 1)``). Rounding has a zero gradient almost
everywhere: attacks see the identity (BPDA) unless ``bpda=none``. Cost: one elementwise pass.

>>> import torch
>>> DEFENCE(bits=1, bpda="identity").transform(torch.tensor([[[[10.0, 130.0, 250.0]]]])).tolist()
[[[[0.0, 255.0, 255.0]]]]
"""
from __future__ import annotations

from uniada_sim.defences.base import Defence, bpda
from uniada_sim.defences.options import Option


class Bits(Defence):
    name = "bits"
    OPTIONS = {"bits": Option(int, 5, 1, 7), "bpda": Option(str, "identity", choices=("identity", "none"))}

    @property
    def gradient(self) -> str:
        return "bpda-identity" if self.options["bpda"] == "identity" else "none"

    def short(self) -> str:
        return f"bits{self.options['bits']}" + ("-nobpda" if self.options["bpda"] == "none" else "")

    def transform(self, frames):
        top = 2 ** self.options["bits"] - 1
        x = frames.detach().clamp(0, 255)
        return bpda(frames, (x / 255 * top).round() * (255 / top), self.options["bpda"])


DEFENCE = Bits
