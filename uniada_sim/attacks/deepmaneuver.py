"""DeepManeuver: universal, steering-only sign-gradient attack with input noise.

Paper: von Stein et al., "DeepManeuver: Adversarial Test Generation for
Trajectory Manipulation of Autonomous Vehicles" (TSE 2023). The original
optimises a patch; UniAda's comparison uses the whole image, and a clip's
``coordinates.txt`` restricts it to the billboard.
Distance measure: L-infinity, tau in [0, eps] (one-sided, the authors) or [-eps, eps] levels.
Arguments (defaults = preset ``authors``, the UniAda authors' ``DM/main.py`` / ``DM/run.py``):
    eps=2.0; iterations=400
    bs=None       frames per iteration; None = the whole clip every iteration (the authors)
    alpha=0.255   sign-step size in levels (their 1/1000 in [0, 1] units)
    noise_std=17.0  std [levels] of the Gaussian noise added to the frames during optimisation
                  (their randn / 15 in [0, 1] units), for robustness to the changing view
    one_sided=True  tau kept in [0, eps] (the authors start at 0.5 and clamp to [0, eps/255], so
                  the search starts at +eps); False = [-eps, eps] starting at 0
The authors report the outputs of the last (noisy) optimisation pass; here the result is
measured on the clean frames after the last update.
Preset ``symmetric``: [-eps, eps] from 0, 5 random frames per iteration, alpha = eps / 20,
noise 2 levels (this project's earlier variant).
Shapes: frames uint8 (N, H, W, 3) -> tau float32 (H, W, 3).
    tau <- clip(tau + alpha sign(mean_x d/dx [d_steer m_steer(clip(x + tau + noise))]), range)
"""
from __future__ import annotations

import torch
from tqdm import tqdm

from uniada_sim.metrics import OBJECTIVES
from uniada_sim.attacks.base import Attack, AttackError


class DeepManeuver(Attack):
    name = "deepmaneuver"
    universal = True
    objectives = ("steer",)
    masked = True
    presets = {"authors": {},
               "symmetric": {"one_sided": False, "bs": 5, "alpha": None, "noise_std": 2.0}}

    def __init__(self, model, eps: float = 2.0, directions=None, iterations: int = 400, bs: int | None = None,
                 alpha: float | None = 0.255, noise_std: float = 17.0, one_sided: bool = True, **kw):
        super().__init__(model, eps, directions, **kw)
        if iterations < 1 or (bs is not None and bs < 1) or (alpha is not None and not alpha > 0) or noise_std < 0:
            raise AttackError(f"iterations = {iterations}, bs = {bs}, alpha = {alpha}, noise_std = {noise_std}: "
                              "expected iterations >= 1, bs >= 1 or none, alpha > 0 or none, noise_std >= 0")
        self.iterations, self.bs = int(iterations), bs
        self.alpha, self.noise_std, self.one_sided = alpha, noise_std, bool(one_sided)

    def project(self, tau):
        return tau.clamp(0.0 if self.one_sided else -self.eps, self.eps)

    def _run(self, frames, speeds, progress):
        col, d = OBJECTIVES["steer"], self.directions["steer"]
        x_ori = frames.float()
        n = x_ori.shape[0]
        alpha = self.alpha if self.alpha is not None else self.eps / 20
        tau = torch.full_like(x_ori[0], self.eps) if self.one_sided else torch.zeros_like(x_ori[0])
        gen = torch.Generator().manual_seed(self.seed)
        clean = self.predict(frames, speeds)
        tr = {"batch_me": []}
        for _ in tqdm(range(self.iterations), desc=self.name, unit="iter", disable=not progress):
            idx = torch.arange(n) if self.bs is None else torch.randint(0, n, (min(self.bs, n),), generator=gen)
            noise = (torch.randn(x_ori[idx].shape, generator=gen) * self.noise_std).to(x_ori.device)
            xb = (self.perturb(x_ori[idx], tau, idx) + noise).clamp(0, 255).requires_grad_(True)
            out = self._forward(xb, speeds[idx])
            (g,) = torch.autograd.grad((out[:, col] * d).sum(), xb)
            m = self.mask_at(idx)
            if m is not None:
                g = g * m[..., None]
            tau = self.project(tau + alpha * torch.sign(g.mean(0)))
            tr["batch_me"].append(float(((out[:, col].detach() - clean[idx, col]) * d).mean()))
        return tau, tr
