"""Median smoothing of the outputs as a defence (Chiang et al., "Detection as regression: certified
object detection by median smoothing", NeurIPS 2020; Cohen et al., ICML 2019, for the Gaussian noise).

Distance: none (a randomised forward). Options: ``sigma`` 0.5-64 pixel levels (8): the Gaussian noise
added to each copy; ``n`` odd, 3-63 (15): noisy copies per frame, the output is their per-column median;
``eot`` 1-64 (8): forwards averaged whenever an attack takes a gradient (expectation over
transformation; ``eot=1`` is the naive single draw); ``seed`` (0). The noise of a forward is numpy's PCG64
seeded by ``seed``, the draw's index and a hash of the frames: the same on any CPU, in any process and
whatever ran before (no stream to advance), fresh for every new frame, and different for each EOT draw.
Shapes: frames (B, H, W, 3) float levels -> outputs (B, K). Cost: ``n`` forwards per frame, and
``n * eot`` per attack step.

>>> import torch
>>> d = DEFENCE(sigma=8.0, n=5, eot=1, seed=0)
>>> out = d.wrap(lambda f, m: f.mean((1, 2)))(torch.full((2, 4, 4, 3), 100.0), torch.zeros(2))
>>> out.shape, bool((out - 100).abs().max() < 8)
(torch.Size([2, 3]), True)
"""
from __future__ import annotations

import numpy as np
import torch
import hashlib

from uniada_sim.defences.base import Defence
from uniada_sim.defences.options import Option


class Smooth(Defence):
    name = "smooth"
    random = True
    OPTIONS = {"sigma": Option(float, 8.0, 0.5, 64.0), "n": Option(int, 15, 3, 63, odd=True), "eot": Option(int, 8, 1, 64),
               "seed": Option(int, 0, 0, 2 ** 31 - 1)}

    def __init__(self, **options):
        super().__init__(**options)
        self.draw = 0  # the EOT draw being computed (set by Defended)

    @property
    def gradient(self) -> str:
        return "eot" if self.options["eot"] > 1 else "none"

    @property
    def eot(self) -> int:
        return self.options["eot"]

    def short(self) -> str:
        o = self.options
        return (f"smooth{o['sigma']:g}x{o['n']}" + ("-noeot" if self.eot == 1 else f"-eot{self.eot}" if self.eot != 8 else "")
                + (f"-seed{o['seed']}" if o["seed"] else ""))

    def wrap(self, fn):
        def smoothed(frames, meas):
            n = self.options["n"]
            noise = noise_for(frames, n, self.options["sigma"], self.options["seed"], self.draw)
            noisy = (frames.unsqueeze(0) + torch.from_numpy(noise).to(frames.device)).reshape(n * len(frames), *frames.shape[1:])
            out = fn(noisy, meas.repeat(n, *([1] * (meas.ndim - 1))))
            return out.reshape(n, len(frames), *out.shape[1:]).median(0).values
        return smoothed


def noise_for(frames, n: int, sigma: float, seed: int, draw: int = 0) -> np.ndarray:
    """(n, *frames.shape) float32 Gaussian noise of ``sigma`` levels for these frames and this draw."""

    digest = hashlib.blake2b(frames.detach().cpu().numpy().tobytes(), digest_size=8).digest()
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, draw, int.from_bytes(digest, "little")])))
    return rng.standard_normal((n, *frames.shape), dtype=np.float32) * np.float32(sigma)


DEFENCE = Smooth
