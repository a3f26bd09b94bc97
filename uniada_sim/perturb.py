"""The one function that applies a perturbation to camera frames.

Offline metrics, attacks and the online injection wrapper all call
:func:`apply_perturbation`, so what a policy sees offline and online cannot
drift apart. Pixel space throughout: frames and perturbations are in pixel
levels (0-255), eps is in levels out of 255.
"""
from __future__ import annotations

import numpy as np
import torch


def apply_perturbation(frames, tau, quantize: bool = True):
    """``clip(frames + tau, 0, 255)``, then rounded to whole levels if ``quantize``.

    ``frames``: (..., H, W, 3) uint8 or float in [0, 255], numpy or torch.
    ``tau``: broadcastable to ``frames`` (one universal (H, W, 3) perturbation, or
    one per frame), in pixel levels. Returns float32 of the frames' kind: a
    camera pipeline delivers uint8, so by default the result holds integers;
    ``quantize=False`` keeps the exact float sum (gradients flow through either,
    rounding with a straight-through estimate).
    """
    if isinstance(frames, np.ndarray):
        out = np.clip(frames.astype(np.float32) + np.asarray(tau, dtype=np.float32), 0.0, 255.0)
        return np.round(out) if quantize else out
    x = frames.to(torch.float32) + torch.as_tensor(tau, dtype=torch.float32, device=frames.device)
    x = x.clamp(0.0, 255.0)
    if quantize:
        x = x + (torch.round(x) - x).detach()
    return x


def uniform_noise(shape, eps: float, rng: np.random.Generator) -> np.ndarray:
    """Uniform random noise in [-eps, eps] pixel levels."""
    return rng.uniform(-eps, eps, size=shape).astype(np.float32)
