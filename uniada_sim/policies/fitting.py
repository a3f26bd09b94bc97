"""Fitting a policy to the expert's labels: the loss, the augmentation, and the minibatch loop.

The loss is a weighted MSE on normalised acceleration and steering (plus CILRS's speed branch); every
minibatch gets photometric and pixel-noise augmentation, so that random noise is not itself an attack.
Optionally an exponential moving average of the weights (:class:`WeightAverage`) is kept, and a universal
perturbation is trained against the policy while the policy is trained against it
(:class:`UniversalAdversary`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from uniada_sim.policies.train_config import TrainConfig


# -- augmentation (batched) ---------------------------------------------------

def augment(x: torch.Tensor, cfg: TrainConfig, g: torch.Generator) -> torch.Tensor:
    """Photometric jitter and uniform / sign pixel noise on a float (B, H, W, 3) batch in [0, 255]."""
    b = x.shape[0]
    u = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    contrast = 1 + cfg.aug_contrast * (2 * u(b, 1, 1, 1) - 1)
    gain = 1 + 0.05 * (2 * u(b, 1, 1, 3) - 1)
    bright = cfg.aug_brightness * (2 * u(b, 1, 1, 1) - 1)
    x = (x - 127.5) * contrast * gain + 127.5 + bright
    amp = cfg.aug_noise * u(b, 1, 1, 1) * (u(b, 1, 1, 1) < 0.7)
    noise = 2 * u(*x.shape) - 1
    sign = u(b, 1, 1, 1) < 0.3
    noise = torch.where(sign, torch.sign(noise), noise)
    return (x + amp * noise).clamp(0, 255)


# -- what a fit updates besides the model -------------------------------------

class WeightAverage:
    """Exponential moving average of a model's parameters (buffers are copied).

    A behaviour-cloned policy's output jitters from frame to frame with the
    last minibatches' noise; in closed loop that jitter becomes steering
    oscillation. The average over the last ~1/(1 - decay) steps is a smoother
    function of the frame. Warm-up: the decay is min(decay, (1 + t) / (10 + t)).
    """

    def __init__(self, model: torch.nn.Module, decay: float, state: dict | None = None):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"ema = {decay}: expected a decay in (0, 1), or 0 for no weight average")
        self.decay = decay
        self.steps = 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if state is not None:
            self.steps = int(state.pop("__steps__"))
            self.state = state

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = min(self.decay, (1 + self.steps) / (10 + self.steps))
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.state[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.state[k].copy_(v)
        self.steps += 1

    def state_dict(self) -> dict:
        return {**{k: v.clone() for k, v in self.state.items()}, "__steps__": torch.tensor(self.steps)}


def shipped_state(model, average: WeightAverage | None) -> dict:
    """The weights that drive (DAgger rollouts) and ship: the average when there is one."""
    if average is None:
        return {k: v.clone() for k, v in model.state_dict().items()}
    return {k: v.clone() for k, v in average.state.items()}


class UniversalAdversary:
    """Universal adversarial training (Shafahi et al., "Universal adversarial training", AAAI 2020).

    One perturbation ``delta`` (H, W, 3) [levels], |delta| <= eps, shared by all frames, is trained
    against the policy while the policy is trained against it: every minibatch, ``adv_fraction`` of the
    (augmented) frames get ``clip(x + delta, 0, 255)``, one backward pass gives the weights' gradient
    and delta's, and delta takes a signed ascent step of ``adv_step`` levels on the imitation loss
    (labels stay the expert's), then is clipped to [-eps, eps]. Re-optimising it every minibatch keeps
    it a universal perturbation against the *current* policy at almost no extra cost.
    """

    def __init__(self, shape, cfg: TrainConfig, delta: torch.Tensor | None = None):
        self.eps, self.step, self.fraction = float(cfg.adv_eps), float(cfg.adv_step), float(cfg.adv_fraction)
        self.delta = torch.zeros(shape) if delta is None else delta.clone()

    def apply(self, x: torch.Tensor, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(the minibatch with delta on the chosen frames, the delta leaf whose gradient ``ascend`` uses)."""
        d = self.delta.clone().requires_grad_(True)
        chosen = (torch.rand(x.shape[0], 1, 1, 1, generator=g) < self.fraction)
        return torch.where(chosen, (x + d).clamp(0, 255), x), d

    @torch.no_grad()
    def ascend(self, d: torch.Tensor) -> None:
        if d.grad is not None:
            self.delta = (self.delta + self.step * torch.sign(d.grad)).clamp(-self.eps, self.eps)

    def stats(self) -> dict:
        a = self.delta.abs()
        return {"adv_max_abs": round(float(a.max()), 3), "adv_at_bound": round(float((a >= self.eps - 1e-6).float().mean()), 3)}


@dataclass(frozen=True)
class FitState:
    """Where a fit starts and what it updates besides the model: the first epoch (a resumed stage starts
    past 0), the optimiser (None: a fresh Adam), the weight average and the universal adversary (None:
    none)."""
    start_epoch: int = 0
    opt: torch.optim.Optimizer | None = None
    average: WeightAverage | None = None
    adversary: UniversalAdversary | None = None


# -- fitting ------------------------------------------------------------------

def loss_fn(model, frames, speeds, labels, cfg: TrainConfig):
    w = torch.tensor([1.0, cfg.steer_weight])
    if hasattr(model, "forward_all"):
        pred, speed_pred = model.forward_all(frames, speeds)
        speed_loss = torch.nn.functional.l1_loss(speed_pred / 30.0, speeds / 30.0)
    else:
        pred, speed_loss = model(frames, speeds), torch.zeros(())
    act_loss = (((pred - labels) ** 2) * w).mean()
    return act_loss + cfg.speed_weight * speed_loss, act_loss


def fit(model, data, epochs: int, cfg: TrainConfig, g: torch.Generator, desc: str, on_epoch=None,
        state: FitState = FitState()) -> list[float]:
    """Train ``model`` on ``data`` (frames, speeds, labels) from epoch ``state.start_epoch`` to ``epochs``
    (cosine learning rate from ``cfg.lr`` to ``cfg.lr_final``); ``on_epoch(epoch, opt, loss)`` after each.
    Returns each epoch's mean imitation loss."""
    frames, speeds, labels = data
    average, adversary = state.average, state.adversary
    opt = state.opt or torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = frames.shape[0]
    steps = (n + cfg.batch_size - 1) // cfg.batch_size
    history = []
    for epoch in range(state.start_epoch, epochs):
        lr = float(cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + np.cos(np.pi * epoch / max(epochs, 1))))
        for group in opt.param_groups:
            group["lr"] = lr
        model.train()
        perm = torch.randperm(n, generator=g)
        total = 0.0
        for i in tqdm(range(steps), desc=f"{desc} epoch {epoch + 1}/{epochs}", unit="batch", leave=False):
            idx = perm[i * cfg.batch_size:(i + 1) * cfg.batch_size]
            x = augment(frames[idx].float(), cfg, g)
            if adversary is not None:
                x, d = adversary.apply(x, g)
            loss, act_loss = loss_fn(model, x, speeds[idx], labels[idx], cfg)
            opt.zero_grad()
            loss.backward()
            if adversary is not None:
                adversary.ascend(d)
            opt.step()
            if average is not None:
                average.update(model)
            total += act_loss.item() * len(idx)
        history.append(total / n)
        if on_epoch:
            on_epoch(epoch + 1, opt, total / n)
    return history
