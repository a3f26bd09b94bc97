"""DeepBillboard: universal, steering-only perturbation on an attack surface.

Paper: Zhou et al., "DeepBillboard: Systematic Physical-World Testing of
Autonomous Driving Systems" (ICSE 2020). The original paints a billboard;
UniAda's comparison uses the whole image, and a clip's ``coordinates.txt``
(the billboard corners per frame) restricts it to the billboard.
Distance measure: L-infinity, ||tau||_inf <= eps (pixel levels), tau acts only inside the mask.
Arguments (defaults = preset ``authors``, the UniAda authors' ``DeepBillboard.py`` / ``update.py``):
    eps=2.0; iterations=250 candidate updates, each from a mini-batch of bs=5 frames (cycling
                  through the shuffled clip); the step decays x0.8 every 50 iterations
    combine="sum" | "max"  per-frame gradients of d_steer * steer combined by their sum or by the
                  signed value of largest magnitude (the authors' default 'mean' matches neither of
                  their branches and crashes; 'sum' is the one that runs)
    jsma_top=0.81  keep only the top-n pixel values by |combined gradient|: a fraction (<= 1) or a
                  count (> 1); the authors use 42800 of 52800 values (0.81) on their CoIL clips
    normalise=False  scale each frame's gradient to unit max-abs before combining (the authors: raw)
    step=None     update size in levels per iteration (default eps / 4), applied to the combined
                  gradient scaled to unit max-abs. The one departure: the authors tune lr per video
                  (0.025-0.5 in [0, 1] units, on raw gradients); one rule here works for every victim
    score="abs-sum"  candidate score: the sum over the clip of |steer(x + tau) - steer(x)|, as the
                  authors (unsigned); "signed" = mean of d_steer * (steer(x + tau) - steer(x))
    temperature=1/30, cooling=0.96  a worse candidate is accepted with probability
                  exp((new - current) / T_i), T_i = temperature * cooling^i: the authors'
                  exp(30 * delta / 0.96^i)
    keep="last"   return the last accepted perturbation (the authors) or "best" (highest score seen)
Preset ``signed-best``: normalise, signed score, keep the best (this project's earlier variant).
Shapes: frames uint8 (N, H, W, 3) -> tau float32 (H, W, 3).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from tqdm import tqdm

from uniada_sim.metrics import OBJECTIVES
from uniada_sim.attacks.base import Attack, AttackError


class DeepBillboard(Attack):
    name = "deepbillboard"
    universal = True
    objectives = ("steer",)
    masked = True
    presets = {"authors": {}, "signed-best": {"normalise": True, "score": "signed", "keep": "best"}}

    def __init__(self, model, eps: float = 2.0, directions=None, iterations: int = 250, bs: int = 5,
                 combine: str = "sum", jsma_top: float | None = 0.81, normalise: bool = False,
                 step: float | None = None, score: str = "abs-sum", temperature: float = 1 / 30,
                 cooling: float = 0.96, keep: str = "last", **kw):
        super().__init__(model, eps, directions, **kw)
        for key, value, allowed in (("combine", combine, ("sum", "max")), ("score", score, ("abs-sum", "signed")),
                                    ("keep", keep, ("last", "best"))):
            if value not in allowed:
                raise AttackError(f"{key} = {value!r}: expected one of {', '.join(allowed)}")
        if iterations < 1 or bs < 1 or not temperature > 0 or not 0 < cooling <= 1:
            raise AttackError(f"iterations = {iterations}, bs = {bs}, temperature = {temperature}, cooling = "
                              f"{cooling}: expected iterations, bs >= 1, temperature > 0, 0 < cooling <= 1")
        if step is not None and not 0 < step <= 255:
            raise AttackError(f"step = {step!r}: expected levels in (0, 255] or none (eps / 4)")
        if jsma_top is not None and not jsma_top > 0:
            raise AttackError(f"jsma_top = {jsma_top!r}: expected a fraction in (0, 1], a count > 1 or none")
        self.iterations, self.bs, self.combine, self.jsma_top = int(iterations), int(bs), combine, jsma_top
        self.normalise, self.step, self.score = bool(normalise), step, score
        self.temperature, self.cooling, self.keep = temperature, cooling, keep

    def _score(self, frames, speeds, clean, tau) -> float:
        col, d = OBJECTIVES["steer"], self.directions["steer"]
        diff = self.predict(frames, speeds, tau)[:, col] - clean[:, col]
        return float(diff.abs().sum()) if self.score == "abs-sum" else float((diff * d).mean())

    def combined_gradient(self, g: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) per-frame gradients -> (H, W, 3) update direction with unit max-abs."""
        if self.normalise:
            g = g / g.flatten(1).abs().amax(1).clamp_min(1e-12).view(-1, 1, 1, 1)
        if self.combine == "sum":
            comb = g.sum(0)
        else:
            comb = g.gather(0, g.abs().argmax(0, keepdim=True))[0]
        if self.jsma_top:
            k = int(round(self.jsma_top * comb.numel())) if self.jsma_top <= 1 else int(self.jsma_top)
            k = max(1, min(k, comb.numel()))
            thresh = comb.abs().flatten().topk(k).values[-1]
            comb = torch.where(comb.abs() >= thresh, comb, torch.zeros_like(comb))
        return comb / comb.abs().max().clamp_min(1e-12)

    def _run(self, frames, speeds, progress):
        col, d = OBJECTIVES["steer"], self.directions["steer"]
        x_ori = frames.float()
        n = x_ori.shape[0]
        step0 = self.step if self.step is not None else self.eps / 4
        clean = self.predict(frames, speeds)
        tau = torch.zeros_like(x_ori[0])
        best_tau, best = tau.clone(), self._score(frames, speeds, clean, tau)
        current = best
        gen = torch.Generator().manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        tr = {"objective": [], "accepted": []}
        perm, pos = torch.randperm(n, generator=gen), 0
        for i in tqdm(range(self.iterations), desc=self.name, unit="iter", disable=not progress):
            if pos >= n:
                perm, pos = torch.randperm(n, generator=gen), 0
            idx = perm[pos:pos + self.bs]
            pos += self.bs
            xb = self.perturb(x_ori[idx], tau, idx).requires_grad_(True)
            out = self._forward(xb, speeds[idx])
            (g,) = torch.autograd.grad((out[:, col] * d).sum(), xb)   # per-frame gradients (ascent)
            m = self.mask_at(idx)
            if m is not None:
                g = g * m[..., None]
            step = step0 * 0.8 ** (i // 50)
            cand = self.project(tau + step * self.combined_gradient(g))
            value = self._score(frames, speeds, clean, cand)
            temp = self.temperature * self.cooling ** i
            accept = value > current or (value != current and rng.random() < math.exp(min(0.0, (value - current) / temp)))
            if accept:
                tau, current = cand, value
            if value > best:
                best_tau, best = cand.clone(), value
            tr["objective"].append(value)
            tr["accepted"].append(bool(accept))
        return (tau if self.keep == "last" else best_tau), tr
