"""FGSM: image-specific, one signed-gradient step on the equal-weighted multi-objective loss.

Paper: Goodfellow et al., "Explaining and Harnessing Adversarial Examples" (2015);
configured as in UniAda's comparison (equal weights 1/C over steer and acc).
Distance measure: L-infinity, ||delta_n||_inf <= eps (pixel levels).
Arguments: eps=2.0, beta=2.0 (loss sharpness, as UniAda). Gradients are taken :data:`GRAD_FRAMES` frames at a
time (per-frame gradients: a memory bound, not a setting of the attack).
Shapes: frames uint8 (N, H, W, 3) -> delta float32 (N, H, W, 3), one per frame.
    delta_n = -eps * sign(d/dx O(x_n)),  O = sum_i (1/C) L_i
"""
from __future__ import annotations

import torch

from uniada_sim.metrics import OBJECTIVES
from uniada_sim.attacks.base import Attack, AttackError, exp_loss


#: frames per gradient pass of FGSM and PA (each frame's gradient is its own: this bounds memory only)
GRAD_FRAMES = 32


def joint_loss(out, clean, directions, beta):
    """Equal-weighted sum over objectives of the paper's loss, per frame (B,)."""
    c = len(directions)
    return sum(exp_loss(out[:, OBJECTIVES[o]], clean[:, OBJECTIVES[o]], d, beta) for o, d in directions.items()) / c


class FGSM(Attack):
    name = "fgsm"
    universal = False

    def __init__(self, model, eps: float = 2.0, directions=None, beta: float = 2.0, **kw):
        super().__init__(model, eps, directions, **kw)
        if not beta > 0:
            raise AttackError(f"beta = {beta!r}: expected beta > 0")
        self.beta = beta

    def _step_sign(self, x, clean, s):
        x = x.clone().requires_grad_(True)
        out = self._forward(x, s)
        (g,) = torch.autograd.grad(joint_loss(out, clean, self.directions, self.beta).sum(), x)
        return torch.sign(g)

    def _run(self, frames, speeds, progress):
        clean = self.predict(frames, speeds)
        deltas = []
        n = GRAD_FRAMES
        for i in range(0, frames.shape[0], n):
            x = frames[i:i + n].float()
            deltas.append(-self.eps * self._step_sign(x, clean[i:i + n], speeds[i:i + n]))
        return torch.cat(deltas), {}
