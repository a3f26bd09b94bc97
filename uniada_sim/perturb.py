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


def texture_grid(hinv, shape, texture_shape):
    """Sampling grid (N, H, W, 2) in ``grid_sample``'s [-1, 1] (align_corners=True) for image pixels
    (H, W) = ``shape``, from per-frame inverse homographies ``hinv`` (N, 3, 3), image px -> texture px
    (the coordinates are computed in float64, as OpenCV's warp computes them)."""
    rows, cols = shape
    yy, xx = torch.meshgrid(torch.arange(rows, dtype=torch.float64), torch.arange(cols, dtype=torch.float64),
                            indexing="ij")
    pix = torch.stack([xx, yy, torch.ones_like(xx)], -1).to(hinv.device)            # (H, W, 3)
    p = torch.einsum("nij,hwj->nhwi", hinv.to(torch.float64), pix)
    w = p[..., 2]
    w = torch.where(w.abs() < 1e-12, torch.full_like(w, 1e-12), w)
    uv = p[..., :2] / w[..., None]
    th, tw = texture_shape
    scale = torch.tensor([2.0 / max(tw - 1, 1), 2.0 / max(th - 1, 1)], dtype=torch.float64, device=uv.device)
    return (uv * scale - 1.0).to(torch.float32)


def paint_texture(background, texture, hinv, mask, quantize: bool = True):
    """The world-surface counterpart of :func:`apply_perturbation`: ``texture`` (rows, cols, 3) [levels]
    drawn on each frame of ``background`` (N, H, W, 3) [levels] through its inverse homography ``hinv``
    (N, 3, 3; image px -> texture px) on the pixels of ``mask`` (N, H, W); bilinear, edge texels
    replicated, as :func:`uniada_sim.sim.surfaces.paint` draws it with OpenCV. Differentiable in
    ``texture`` (rounding with a straight-through estimate when ``quantize``). Returns float32 (N, H, W, 3).

    >>> import torch
    >>> bg = torch.zeros(1, 2, 3, 3); tex = torch.full((2, 2, 3), 7.0)
    >>> paint_texture(bg, tex, torch.eye(3)[None].double(), torch.tensor([[[1, 1, 0], [0, 0, 0]]]))[0, ..., 0]
    tensor([[7., 7., 0.],
            [0., 0., 0.]])
    """
    import torch.nn.functional as F

    bg = torch.as_tensor(background).to(torch.float32)
    tex = torch.as_tensor(texture, dtype=torch.float32)
    m = torch.as_tensor(mask).to(torch.bool)
    n, rows, cols = m.shape
    grid = texture_grid(torch.as_tensor(hinv), (rows, cols), tex.shape[:2])
    src = tex.permute(2, 0, 1)[None].expand(n, -1, -1, -1)
    drawn = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)
    drawn = drawn.permute(0, 2, 3, 1).clamp(0.0, 255.0)
    if quantize:
        drawn = drawn + (torch.round(drawn) - drawn).detach()
    return torch.where(m[..., None], drawn, bg)
