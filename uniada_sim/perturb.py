"""The one function that applies a perturbation to camera frames.

Offline metrics, attacks and the online injection wrapper all call
:func:`apply_perturbation`, so what a policy sees offline and online cannot
drift apart. Pixel space throughout: frames and perturbations are in pixel
levels (0-255), eps is in levels out of 255.
"""
from __future__ import annotations

import numpy as np
import torch


def apply_perturbation(frames, tau, quantize: bool = True, mask=None):
    """``clip(frames + tau * mask, 0, 255)``, then rounded to whole levels if ``quantize``.

    ``frames``: (..., H, W, 3) uint8 or float in [0, 255], numpy or torch.
    ``tau``: broadcastable to ``frames`` (one universal (H, W, 3) perturbation, or
    one per frame), in pixel levels. ``mask``: optional attack surface, (H, W) or
    one per frame (N, H, W), 1 where the perturbation may act (a billboard).
    Returns float32 of the frames' kind: a camera pipeline delivers uint8, so by
    default the result holds integers; ``quantize=False`` keeps the exact float
    sum (gradients flow through either, rounding with a straight-through estimate).

    >>> import numpy as np
    >>> apply_perturbation(np.array([[[0, 128, 255]]], np.uint8), np.array([-1.4, 0.6, 2.0]))
    array([[[  0., 129., 255.]]], dtype=float32)
    >>> apply_perturbation(np.zeros((2, 2, 3), np.uint8), 3.0, mask=np.array([[1, 0], [0, 0]]))[..., 0]
    array([[3., 0.],
           [0., 0.]], dtype=float32)
    """
    if isinstance(frames, np.ndarray):
        t = np.asarray(tau, dtype=np.float32)
        if mask is not None:
            t = t * np.asarray(mask, dtype=np.float32)[..., None]
        out = np.clip(frames.astype(np.float32) + t, 0.0, 255.0)
        return np.round(out) if quantize else out
    t = torch.as_tensor(tau, dtype=torch.float32, device=frames.device)
    if mask is not None:
        t = t * torch.as_tensor(mask, dtype=torch.float32, device=frames.device)[..., None]
    x = (frames.to(torch.float32) + t).clamp(0.0, 255.0)
    if quantize:
        x = x + (torch.round(x) - x).detach()
    return x


def uniform_noise(shape, eps: float, rng: np.random.Generator) -> np.ndarray:
    """Uniform random noise in [-eps, eps] pixel levels."""
    return rng.uniform(-eps, eps, size=shape).astype(np.float32)
