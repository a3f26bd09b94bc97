"""DeepBillboard: universal, steering-only perturbation on an attack surface.

Paper: Zhou et al., "DeepBillboard: Systematic Physical-World Testing of
Autonomous Driving Systems" (ICSE 2020). The original paints a billboard;
UniAda's comparison (and the default here) uses the whole image as surface.
Distance measure: L-infinity, ||tau||_inf <= eps (pixel levels), tau = 0 outside the mask.
Arguments:
    eps=2.0; epochs=50; bs=5 (frames per candidate update)
    combine="sum" | "max"  per-frame gradients, each normalised to unit max-abs,
                  combined by their sum or by the element-wise value of largest magnitude
    jsma_top=None  keep only the top-n pixels (by combined magnitude) in each update
    step=None      update size in levels (default eps / 4)
    temperature=0.05, cooling=0.95  simulated annealing: a worse candidate is accepted with
                  probability exp((new - best) / T) (objective in normalised steering units)
    mask=None      (H, W) or (H, W, 3) attack surface, 1 = may be perturbed
Shapes: frames uint8 (N, H, W, 3) -> tau float32 (H, W, 3).
Objective: mean over the clip of d_steer * (m_steer(x + tau) - m_steer(x)).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from tqdm import tqdm

from ..metrics import OBJECTIVES
from .base import Attack, AttackError


class DeepBillboard(Attack):
    name = "deepbillboard"
    universal = True
    objectives = ("steer",)

    def __init__(self, model, eps: float = 2.0, directions=None, epochs: int = 50, bs: int = 5,
                 combine: str = "sum", jsma_top: int | None = None, step: float | None = None,
                 temperature: float = 0.05, cooling: float = 0.95, mask=None, **kw):
        super().__init__(model, eps, directions, **kw)
        if combine not in ("sum", "max"):
            raise AttackError(f"combine = {combine!r}: expected 'sum' or 'max'")
        self.epochs, self.bs, self.combine, self.jsma_top = int(epochs), int(bs), combine, jsma_top
        self.step = step if step is not None else self.eps / 4
        self.temperature, self.cooling = temperature, cooling
        self.mask = None if mask is None else np.asarray(mask, dtype=np.float32)

    def params(self):
        return {**super().params(), "epochs": self.epochs, "bs": self.bs, "combine": self.combine,
                "jsma_top": self.jsma_top, "step": self.step, "temperature": self.temperature,
                "cooling": self.cooling, "mask": None if self.mask is None else "given"}

    def _mask(self, like: torch.Tensor) -> torch.Tensor:
        if self.mask is None:
            return torch.ones_like(like)
        m = torch.as_tensor(self.mask, device=like.device)
        if m.ndim == 2:
            m = m[..., None].expand_as(like)
        if tuple(m.shape) != tuple(like.shape):
            raise AttackError(f"mask has shape {tuple(self.mask.shape)}: expected {tuple(like.shape[:2])} "
                              f"or {tuple(like.shape)}")
        return m

    def project(self, tau):
        return tau.clamp(-self.eps, self.eps)

    def _objective(self, frames, speeds, clean, tau) -> float:
        col, d = OBJECTIVES["steer"], self.directions["steer"]
        return float(((self.predict(frames, speeds, tau)[:, col] - clean[:, col]) * d).mean())

    def _run(self, frames, speeds, progress):
        col, d = OBJECTIVES["steer"], self.directions["steer"]
        x_ori = frames.float()
        n = x_ori.shape[0]
        mask = self._mask(x_ori[0])
        clean = self.predict(frames, speeds)
        tau = torch.zeros_like(x_ori[0])
        best_tau, best = tau.clone(), 0.0
        current = 0.0
        temp = self.temperature
        gen = torch.Generator().manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        tr = {"objective": [], "accepted": []}
        for _ in tqdm(range(self.epochs), desc=self.name, unit="epoch", disable=not progress):
            perm = torch.randperm(n, generator=gen)
            for s in range(0, n, self.bs):
                idx = perm[s:s + self.bs]
                xb = (x_ori[idx] + tau).clamp(0, 255).requires_grad_(True)
                out = self._forward(xb, speeds[idx])
                (g,) = torch.autograd.grad((out[:, col] * d).sum(), xb)   # per-frame gradients (ascent)
                g = g / g.flatten(1).abs().amax(1).clamp_min(1e-12).view(-1, 1, 1, 1)
                if self.combine == "sum":
                    comb = g.sum(0)
                else:
                    pick = g.abs().argmax(0, keepdim=True)
                    comb = g.gather(0, pick)[0]
                comb = comb * mask
                if self.jsma_top:
                    k = min(self.jsma_top, comb.numel())
                    thresh = comb.abs().flatten().topk(k).values[-1]
                    comb = torch.where(comb.abs() >= thresh, comb, torch.zeros_like(comb))
                comb = comb / comb.abs().max().clamp_min(1e-12)
                cand = ((tau + self.step * comb) * mask).clamp(-self.eps, self.eps)
                value = self._objective(frames, speeds, clean, cand)
                accept = value > current or rng.random() < math.exp((value - current) / max(temp, 1e-12))
                if accept:
                    tau, current = cand, value
                if value > best:
                    best_tau, best = cand.clone(), value
                tr["objective"].append(value)
                tr["accepted"].append(bool(accept))
            temp *= self.cooling
        return best_tau, tr
