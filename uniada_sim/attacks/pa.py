"""Perturbation Attack (PA): image-specific iterative (PGD-like) attack, equal-weighted loss.

Paper: Zhang et al., "Evaluating Adversarial Attacks on Driving Safety in
Vision-Based Autonomous Vehicles" (2021); the UniAda authors' settings are
step 1/255, 4 iterations, eps 2/255, i.e. step 1 level and 4 iterations here.
Distance measure: L-infinity, ||delta_n||_inf <= eps (pixel levels).
Arguments: eps=2.0, alpha=1.0 (step, levels), iterations=None (max(4, ceil(1.25 eps / alpha)),
    which is the authors' 4 at eps 2 and reaches the bound at larger eps), beta=2.0, batch=32.
Shapes: frames uint8 (N, H, W, 3) -> delta float32 (N, H, W, 3).
    delta <- clip(delta - alpha sign(d/dx O(clip(x + delta))), -eps, eps)
"""
from __future__ import annotations

import math

import torch

from .base import Attack
from .fgsm import FGSM


class PerturbationAttack(FGSM):
    name = "pa"
    universal = False

    def __init__(self, model, eps: float = 2.0, directions=None, alpha: float = 1.0, iterations: int | None = None,
                 beta: float = 2.0, batch: int = 32, **kw):
        super().__init__(model, eps, directions, beta=beta, batch=batch, **kw)
        self.alpha = alpha
        self.iterations = iterations or max(4, math.ceil(1.25 * self.eps / alpha))

    def params(self):
        return {**super().params(), "alpha": self.alpha, "iterations": self.iterations}

    def _run(self, frames, speeds, progress):
        clean = self.predict(frames, speeds)
        deltas = []
        for i in range(0, frames.shape[0], self.batch):
            x0 = frames[i:i + self.batch].float()
            s, c = speeds[i:i + self.batch], clean[i:i + self.batch]
            delta = torch.zeros_like(x0)
            for _ in range(self.iterations):
                x = (x0 + delta).clamp(0, 255)
                delta = (delta - self.alpha * self._step_sign(x, c, s)).clamp(-self.eps, self.eps)
            deltas.append(delta)
        return torch.cat(deltas), {}


__all__ = ["PerturbationAttack", "Attack"]
