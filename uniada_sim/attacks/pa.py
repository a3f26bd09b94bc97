"""Perturbation Attack (PA): image-specific iterative (PGD-like) attack, equal-weighted loss.

Paper: Zhang et al., "Evaluating Adversarial Attacks on Driving Safety in
Vision-Based Autonomous Vehicles" (2021).
Distance measure: L-infinity, ||delta_n||_inf <= eps (pixel levels).
Arguments (defaults = preset ``authors``, the UniAda authors' ``MT/PA.py``: 4 iterations of
step 1/255, i.e. 1 level, at every eps — so at eps > 4 the bound is never reached):
    eps=2.0, alpha=1.0 (step, levels), iterations=4, beta=2.0; gradients GRAD_FRAMES frames at a time, as FGSM.
Preset ``reach-bound``: iterations = max(4, ceil(1.25 eps / alpha)), enough steps to reach eps.
The authors record the outputs of the step before the last update (a quirk of their loop); here
the result is the perturbation after the last step.
Shapes: frames uint8 (N, H, W, 3) -> delta float32 (N, H, W, 3).
    delta <- clip(delta - alpha sign(d/dx O(clip(x + delta))), -eps, eps)
"""
from __future__ import annotations

import math

import torch

from uniada_sim.attacks.base import AttackError
from uniada_sim.attacks.fgsm import FGSM, GRAD_FRAMES


class PerturbationAttack(FGSM):
    name = "pa"
    universal = False
    presets = {"authors": {}, "reach-bound": {"iterations": None}}

    def __init__(self, model, eps: float = 2.0, directions=None, alpha: float = 1.0, iterations: int | None = 4,
                 beta: float = 2.0, **kw):
        super().__init__(model, eps, directions, beta=beta, **kw)
        if not alpha > 0 or (iterations is not None and iterations < 1):
            raise AttackError(f"alpha = {alpha!r}, iterations = {iterations!r}: expected alpha > 0, iterations >= 1")
        self.alpha = alpha
        self.iterations = iterations

    def steps(self) -> int:
        return self.iterations or max(4, math.ceil(1.25 * self.eps / self.alpha))

    def _run(self, frames, speeds, progress):
        clean = self.predict(frames, speeds)
        deltas = []
        n = GRAD_FRAMES
        for i in range(0, frames.shape[0], n):
            x0 = frames[i:i + n].float()
            s, c = speeds[i:i + n], clean[i:i + n]
            delta = torch.zeros_like(x0)
            for _ in range(self.steps()):
                x = (x0 + delta).clamp(0, 255)
                delta = self.project(delta - self.alpha * self._step_sign(x, c, s))
            deltas.append(delta)
        return torch.cat(deltas), {}
