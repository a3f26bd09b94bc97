"""DeepManeuver: universal, steering-only sign-gradient attack with input noise.

Paper: von Stein et al., "DeepManeuver: Adversarial Test Generation for
Trajectory Manipulation of Autonomous Vehicles" (TSE 2023). The original
optimises a patch; UniAda's comparison (and the default) uses the whole image.
Distance measure: L-infinity, ||tau||_inf <= eps (pixel levels), tau = 0 outside the mask.
Arguments:
    eps=2.0; iterations=400; bs=5
    alpha=None    sign-step size in levels (default eps / 20)
    noise_std=2.0 std of the Gaussian noise [levels] added to the frames during
                  optimisation, for robustness to the changing camera view
    mask=None     (H, W) or (H, W, 3) attack surface
Shapes: frames uint8 (N, H, W, 3) -> tau float32 (H, W, 3).
    tau <- clip(tau + alpha sign(mean_x d/dx [d_steer m_steer(clip(x + tau + noise))]), -eps, eps)
"""
from __future__ import annotations

import torch
from tqdm import tqdm

from ..metrics import OBJECTIVES
from .deepbillboard import DeepBillboard


class DeepManeuver(DeepBillboard):
    name = "deepmaneuver"
    universal = True
    objectives = ("steer",)

    def __init__(self, model, eps: float = 2.0, directions=None, iterations: int = 400, bs: int = 5,
                 alpha: float | None = None, noise_std: float = 2.0, mask=None, **kw):
        super().__init__(model, eps, directions, mask=mask, **kw)
        self.iterations, self.bs = int(iterations), int(bs)
        self.alpha = alpha if alpha is not None else self.eps / 20
        self.noise_std = noise_std

    def params(self):
        base = {k: v for k, v in super().params().items()
                if k in ("eps", "directions", "seed", "quantize", "mask")}
        return {**base, "iterations": self.iterations, "bs": self.bs, "alpha": self.alpha,
                "noise_std": self.noise_std}

    def _run(self, frames, speeds, progress):
        col, d = OBJECTIVES["steer"], self.directions["steer"]
        x_ori = frames.float()
        n = x_ori.shape[0]
        mask = self._mask(x_ori[0])
        tau = torch.zeros_like(x_ori[0])
        gen = torch.Generator().manual_seed(self.seed)
        clean = self.predict(frames, speeds)
        tr = {"batch_me": []}
        for _ in tqdm(range(self.iterations), desc=self.name, unit="iter", disable=not progress):
            idx = torch.randint(0, n, (min(self.bs, n),), generator=gen)
            noise = torch.randn(x_ori[idx].shape, generator=gen) * self.noise_std
            xb = (x_ori[idx] + tau + noise.to(x_ori.device)).clamp(0, 255).requires_grad_(True)
            out = self._forward(xb, speeds[idx])
            (g,) = torch.autograd.grad((out[:, col] * d).sum(), xb)
            tau = ((tau + self.alpha * torch.sign(g.mean(0))) * mask).clamp(-self.eps, self.eps)
            tr["batch_me"].append(float(((out[:, col].detach() - clean[idx, col]) * d).mean()))
        return tau, tr
