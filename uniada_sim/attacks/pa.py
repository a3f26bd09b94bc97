"""Perturbation Attack (PA): image-specific iterative (PGD-like) attack, equal-weighted loss.

Paper: Zhang et al., "Evaluating Adversarial Attacks on Driving Safety in
Vision-Based Autonomous Vehicles" (2021).
Distance measure: L-infinity, ||delta_n||_inf <= eps (pixel levels).
Arguments (defaults = preset ``authors``, the UniAda authors' ``MT/PA.py``: 4 iterations of
step 1/255, i.e. 1 level, at every eps — so at eps > 4 the bound is never reached):
    eps=2.0, alpha=1.0 (step, levels), iterations=4, beta=2.0; gradients GRAD_FRAMES frames at a time, as FGSM.
Preset ``reach-bound``: iterations = max(4, ceil(1.25 eps / alpha)), enough steps to reach eps.
``restarts`` (default 0): that many more searches per frame from uniform random starts in [-eps, eps] (a
generator seeded by ``seed`` and the restart's index: deterministic), keeping per frame the delta of the
lowest loss; ``benchmarks/pgd_restarts.py`` measures what they add.
The authors record the outputs of the step before the last update (a quirk of their loop); here
the result is the perturbation after the last step.
Shapes: frames uint8 (N, H, W, 3) -> delta float32 (N, H, W, 3).
    delta <- clip(delta - alpha sign(d/dx O(clip(x + delta))), -eps, eps)
"""
from __future__ import annotations

import math

import torch

from uniada_sim.attacks.base import AttackError
from uniada_sim.attacks.fgsm import FGSM, GRAD_FRAMES, joint_loss


class PerturbationAttack(FGSM):
    name = "pa"
    universal = False
    presets = {"authors": {}, "reach-bound": {"iterations": None}}

    def __init__(self, model, eps: float = 2.0, directions=None, alpha: float = 1.0, iterations: int | None = 4,
                 beta: float = 2.0, restarts: int = 0, **kw):
        super().__init__(model, eps, directions, beta=beta, **kw)
        if not alpha > 0 or (iterations is not None and iterations < 1):
            raise AttackError(f"alpha = {alpha!r}, iterations = {iterations!r}: expected alpha > 0, iterations >= 1")
        if not (isinstance(restarts, int) and 0 <= restarts <= 20):
            raise AttackError(f"restarts = {restarts!r}: expected a whole number from 0 to 20")
        self.alpha = alpha
        self.iterations = iterations
        self.restarts = restarts

    def steps(self) -> int:
        return self.iterations or max(4, math.ceil(1.25 * self.eps / self.alpha))

    def _run(self, frames, speeds, progress):
        clean = self.predict(frames, speeds)
        deltas = []
        n = GRAD_FRAMES
        for i in range(0, frames.shape[0], n):
            x0 = frames[i:i + n].float()
            s, c = speeds[i:i + n], clean[i:i + n]
            best, best_loss = None, None
            for r in range(self.restarts + 1):
                if r == 0:
                    delta = torch.zeros_like(x0)
                else:
                    g = torch.Generator().manual_seed(self.seed * 1000 + r)
                    u = torch.rand(x0.shape, generator=g, dtype=torch.float64).to(x0.dtype)
                    delta = self.project((2 * u - 1) * self.eps)
                for _ in range(self.steps()):
                    x = (x0 + delta).clamp(0, 255)
                    delta = self.project(delta - self.alpha * self._step_sign(x, c, s))
                if self.restarts == 0:
                    best = delta
                    break
                with torch.no_grad():
                    loss = joint_loss(self._forward((x0 + delta).clamp(0, 255), s), c, self.directions, self.beta)
                if best is None:
                    best, best_loss = delta, loss
                else:
                    better = loss < best_loss
                    best = torch.where(better.view(-1, *[1] * (delta.dim() - 1)), delta, best)
                    best_loss = torch.minimum(loss, best_loss)
            deltas.append(best)
        return torch.cat(deltas), {}
