"""FGSM: image-specific, one signed-gradient step on the equal-weighted multi-objective loss.

Paper: Goodfellow et al., "Explaining and Harnessing Adversarial Examples" (2015);
configured as in UniAda's comparison (equal weights 1/C over steer and acc).
Distance measure: L-infinity, ||delta_n||_inf <= eps (pixel levels).
Arguments: eps=2.0, beta=2.0 (loss sharpness, as UniAda), batch=32 frames per pass.
Shapes: frames uint8 (N, H, W, 3) -> delta float32 (N, H, W, 3), one per frame.
    delta_n = -eps * sign(d/dx O(x_n)),  O = sum_i (1/C) L_i
"""
from __future__ import annotations

import torch

from uniada_sim.metrics import OBJECTIVES
from uniada_sim.attacks.base import Attack, AttackError, exp_loss


def joint_loss(out, clean, directions, beta):
    """Equal-weighted sum over objectives of the paper's loss, per frame (B,)."""
    c = len(directions)
    return sum(exp_loss(out[:, OBJECTIVES[o]], clean[:, OBJECTIVES[o]], d, beta) for o, d in directions.items()) / c


class FGSM(Attack):
    name = "fgsm"
    universal = False

    def __init__(self, model, eps: float = 2.0, directions=None, beta: float = 2.0, batch: int = 32, **kw):
        super().__init__(model, eps, directions, **kw)
        if not beta > 0 or batch < 1:
            raise AttackError(f"beta = {beta!r}, batch = {batch!r}: expected beta > 0 and batch >= 1")
        self.beta, self.batch = beta, int(batch)

    def _step_sign(self, x, clean, s):
        x = x.clone().requires_grad_(True)
        out = self._forward(x, s)
        (g,) = torch.autograd.grad(joint_loss(out, clean, self.directions, self.beta).sum(), x)
        return torch.sign(g)

    def _run(self, frames, speeds, progress):
        clean = self.predict(frames, speeds)
        deltas = []
        for i in range(0, frames.shape[0], self.batch):
            x = frames[i:i + self.batch].float()
            deltas.append(-self.eps * self._step_sign(x, clean[i:i + self.batch], speeds[i:i + self.batch]))
        return torch.cat(deltas), {}
