"""UniAda: universal multi-objective perturbation with the Adaptive Weighting Scheme.

Paper: "UniAda: Universal Adaptive Multiobjective Adversarial Attack for
End-to-End Autonomous Driving Systems" (Algorithms 1 and 2).
Distance measure: L-infinity, ||tau||_inf <= eps (pixel levels out of 255, always).

Arguments (defaults = preset ``authors``: the convention of the authors' code, UniAdaRepo/UniAda
``update.py`` / ``Universal.py``, which produced the paper's numbers — images in [0, 1],
lr 2/255, lrgrad 0.4, norm threshold 0.3, tau clamped to +-eps/255):
    eps=2.0       bound [pixel levels out of 255]
    lr=2/255      perturbation learning rate, in the units of ``grad_space``
    lr_grad=0.4   AWS learning rate
    bs=5          mini-batch size
    beta=2.0      loss sharpness
    epochs=250
    gamma=10.0    AWS rebalance strength
    theta=0.3     gradient floor: 0 < ||G||_2 < theta  ->  G *= theta / ||G||_2
    decay=0.8, decay_every=50   lr and lr_grad schedule (per epoch)
    grad_space="unit"  gradients and steps w.r.t. images in [0, 1] (the authors' code); "pixel"
                  takes them w.r.t. images in [0, 255]
    objectives=None    the objectives attacked; default the class's (steer, acc), or the model's
                  ``attack_objectives`` (CoIL three-objective mode: steer, throttle, brake)
    use_mask=False     perturb only inside the clip's attack surface (``coordinates.txt``)
Preset ``paper-table``: the Table "UniAda Hyperparameters" read literally — lr 0.2, lr_grad 0.005
on gradients w.r.t. [0, 255] images. Measured here: the search then never reaches eps, the AWS
weights stay within 0.500-0.506, and on real clips uint8 rounding erases the perturbation; the
table's numbers match no consistent convention. Kept to show exactly that.
Shapes: frames uint8 (N, H, W, 3); tau (H, W, 3) float32 in [-eps, eps] levels.

Per mini-batch (Algorithm 1, lines 10-22):
    L_i(x) = (1/beta) exp(-(1/beta) (m_i(x) - m_i(x_ori)) d_i)   (clean prediction as reference)
    G = mean_x sum_i a_i dL_i(x)/dx   -> floor theta -> tau = clip(tau - lr G, -eps, eps)
    X = clip(X_ori + tau, 0, 255)
    AWS: N_i = mean_x ||a_i dL_i/dx||, N_bar = mean_i N_i, l_i = mean_x L_i / L_i^0,
         q_i = l_i / mean_i l_i, target_i = N_bar q_i^gamma (detached),
         a_i <- a_i - lr_grad sign(N_i - target_i) mean_x ||dL_i/dx||  if it stays > 0,
         then a <- a / sum(a).
Per-image gradients come from one backward pass per objective per mini-batch:
with batch-independent outputs, d/dx_n sum_m L_i(x_m) = dL_i(x_n)/dx_n.
The AWS variables use the losses and gradients computed before the tau update
of the same mini-batch (the only ones Algorithm 1 computes).
"""
from __future__ import annotations

import math

import torch
from tqdm import tqdm

from uniada_sim.metrics import OBJECTIVES
from uniada_sim.attacks.base import Attack, AttackError, exp_loss


class UniAda(Attack):
    name = "uniada"
    universal = True
    objectives = ("steer", "acc")
    use_aws = True
    presets = {"authors": {}, "paper-table": {"grad_space": "pixel", "lr": 0.2, "lr_grad": 0.005}}

    def __init__(self, model, eps: float = 2.0, directions=None, lr: float = 2 / 255, lr_grad: float = 0.4,
                 bs: int = 5, beta: float = 2.0, epochs: int = 250, gamma: float = 10.0, theta: float = 0.3,
                 decay: float = 0.8, decay_every: int = 50, grad_space: str = "unit", objectives=None,
                 use_mask: bool = False, trace_every: int = 10, **kw):
        if objectives is not None:
            self.objectives = tuple(objectives)
        elif len(type(self).objectives) > 1 and getattr(model, "attack_objectives", None):
            self.objectives = tuple(model.attack_objectives)
        super().__init__(model, eps, directions, **kw)
        if grad_space not in ("pixel", "unit"):
            raise AttackError(f"grad_space = {grad_space!r}: expected 'pixel' or 'unit'")
        if bs < 1 or epochs < 1 or decay_every < 1 or trace_every < 1:
            raise AttackError(f"bs = {bs}, epochs = {epochs}, decay_every = {decay_every}, trace_every = "
                              f"{trace_every}: each must be >= 1")
        for key, v in (("lr", lr), ("lr_grad", lr_grad), ("beta", beta), ("theta", theta), ("decay", decay)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) or (key == "beta" and v == 0):
                raise AttackError(f"{key} = {v!r}: expected a finite number >= 0" + (" (> 0)" if key == "beta" else ""))
        self.lr, self.lr_grad, self.bs, self.beta = lr, lr_grad, int(bs), beta
        self.epochs, self.gamma, self.theta = int(epochs), gamma, theta
        self.decay, self.decay_every, self.grad_space, self.trace_every = decay, decay_every, grad_space, trace_every
        self.use_mask = self.masked = bool(use_mask)
        self.start_tau = self.start_weights = None

    def warm_start(self, tau, weights=None) -> None:
        """Continue from ``tau`` (H, W, 3) [levels] and AWS ``weights`` (C,) instead of zeros and 1/C
        (uniada-cl continues one perturbation across rounds)."""
        self.start_tau = torch.as_tensor(tau, dtype=torch.float32)
        self.start_weights = None if weights is None else torch.as_tensor(weights, dtype=torch.float32)

    def params(self):
        return {**super().params(), "objectives": list(self.objectives), "aws": self.use_aws}

    # The pieces below are methods so that tests can check each against a direct computation.
    def schedule(self, epoch: int) -> tuple[float, float]:
        """(lr, lr_grad) in ``epoch`` (0-based): multiplied by ``decay`` every ``decay_every`` epochs."""
        f = self.decay ** (epoch // self.decay_every)
        return self.lr * f, self.lr_grad * f

    def floor(self, g: torch.Tensor) -> torch.Tensor:
        """Raise a non-zero gradient whose L2 norm is below theta to norm theta."""
        n = g.norm()
        return g * (self.theta / n) if 0 < n < self.theta else g

    def aws_update(self, a: torch.Tensor, grads: torch.Tensor, losses: torch.Tensor, l0: torch.Tensor,
                   lr_grad: float) -> torch.Tensor:
        """Algorithm 2. a: (C,), grads: (C, B, ...) per-image dL_i/dx, losses: (C, B), l0: (C,)."""
        m = grads.flatten(2).norm(dim=2).mean(1)          # mean_x ||dL_i/dx||, (C,)
        n = a * m                                           # N_i = mean_x ||a_i dL_i/dx|| (a_i > 0)
        l = losses.mean(1) / l0
        q = l / l.mean()
        target = (n.mean() * q ** self.gamma).detach()
        step = torch.sign(n - target) * m                   # d f_i / d a_i
        new = a - lr_grad * step
        a = torch.where(new > 0, new, a)
        return a / a.sum()

    def _run(self, frames, speeds, progress):
        x_ori = frames.float()
        n = x_ori.shape[0]
        scale = 255.0 if self.grad_space == "unit" else 1.0
        cols = [OBJECTIVES[o] for o in self.objectives]
        dirs = [self.directions[o] for o in self.objectives]
        c = len(cols)
        clean = self.predict(frames, speeds)                          # m_i(x_ori)
        l0 = torch.stack([exp_loss(clean[:, k], clean[:, k], d, self.beta).mean() for k, d in zip(cols, dirs)])
        a = torch.full((c,), 1.0 / c, device=x_ori.device)
        tau = torch.zeros_like(x_ori[0])
        if self.start_tau is not None:
            tau = self.project(self.start_tau.to(x_ori.device).reshape(tau.shape))
        if self.start_weights is not None:
            a = self.start_weights.to(x_ori.device) / self.start_weights.sum()
        gen = torch.Generator().manual_seed(self.seed)
        tr = {"loss": [], "weights": [], "batch_me": [], "grad_norm": [], "epoch": [], "clip_me": []}
        for epoch in tqdm(range(self.epochs), desc=self.name, unit="epoch", disable=not progress):
            lr, lr_grad = self.schedule(epoch)
            perm = torch.randperm(n, generator=gen).to(x_ori.device)
            for s in range(0, n, self.bs):
                idx = perm[s:s + self.bs]
                xb = self.perturb(x_ori[idx], tau, idx).requires_grad_(True)   # Process(X_ori + tau)
                out = self._forward(xb, speeds[idx])
                grads, losses = [], []
                for k, (col, d) in enumerate(zip(cols, dirs)):
                    loss = exp_loss(out[:, col], clean[idx, col], d, self.beta)
                    (g,) = torch.autograd.grad(loss.sum(), xb, retain_graph=k < c - 1)
                    grads.append(g * scale)
                    losses.append(loss.detach())
                grads_t, losses_t = torch.stack(grads), torch.stack(losses)
                m = self.mask_at(idx)
                if m is not None:  # d/dtau of clip(x + tau * mask) is the image gradient times the mask
                    grads_t = grads_t * m[..., None]
                w = a if self.use_aws or c == 1 else torch.full_like(a, 1.0 / c)
                big_g = self.floor((w.view(c, 1, 1, 1, 1) * grads_t).sum(0).mean(0))
                tau = self.project((tau / scale - lr * big_g) * scale)
                tr["loss"].append(float((w.view(c, 1) * losses_t).sum(0).mean()))
                tr["weights"].append(w.tolist())
                tr["grad_norm"].append(float(big_g.norm()))
                with torch.no_grad():
                    tr["batch_me"].append([float(((out[:, col] - clean[idx, col]) * d).mean())
                                           for col, d in zip(cols, dirs)])
                if self.use_aws and c > 1:
                    a = self.aws_update(a, grads_t, losses_t, l0, lr_grad)
            if (epoch + 1) % self.trace_every == 0 or epoch == self.epochs - 1:
                me = self.joint_me(clean, self.predict(frames, speeds, tau))
                tr["epoch"].append(epoch + 1)
                tr["clip_me"].append([me[o] for o in self.objectives])
        tr["final_weights"] = a.tolist()   # after the last AWS update ("weights" holds those used per batch)
        return tau, tr


class UniEqual(UniAda):
    """UniEqual: UniAda without AWS (fixed equal weights 1/C). Same arguments as :class:`UniAda`."""
    name = "uniequal"
    use_aws = False


class UniAdaSteer(UniAda):
    """Single-objective UniAda on steering only (L_steer). Same arguments as :class:`UniAda`."""
    name = "single-steer"
    objectives = ("steer",)
    use_aws = False


class UniAdaAcc(UniAda):
    """Single-objective UniAda on acceleration only (L_acc). Same arguments as :class:`UniAda`."""
    name = "single-acc"
    objectives = ("acc",)
    use_aws = False
