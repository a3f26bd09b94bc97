"""The shared base of every attack: inputs, validation, the paper's loss, projections.

Conventions for every attack in this package:

* frames: uint8 (N, H, W, 3) RGB in pixel levels; never modified.
* speeds: (N,) in m/s, or (N, k) measurements with the speed first (the CoIL victims take the
  high-level command as column 1); never perturbed.
* eps: L-infinity bound in pixel levels out of 255, 0 < eps <= 255.
* directions: {"steer": +1 | -1, "acc": +1 | -1}; +1 asks for a larger output
  (steer right / accelerate), -1 for a smaller one.
* model: (frames float [0, 255], speeds) -> (N, 2) normalised (acc, steer),
  eval mode, batch-independent outputs.
* result: a universal perturbation tau (H, W, 3) or, for image-specific
  methods, one delta per frame (N, H, W, 3), always within [-eps, eps].
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..metrics import OBJECTIVES
from ..perturb import apply_perturbation


class AttackError(ValueError):
    """Bad attack input (eps, frames, directions) or a model that produced NaN."""


@dataclass
class AttackResult:
    method: str
    universal: bool
    tau: np.ndarray                        # (H, W, 3) universal or (N, H, W, 3) per frame, float32 levels
    params: dict[str, Any]
    traces: dict[str, np.ndarray] = field(default_factory=dict)
    wall_time_s: float = 0.0


def exp_loss(pred: torch.Tensor, ref: torch.Tensor, direction: int, beta: float) -> torch.Tensor:
    """The paper's single-objective loss: (1/beta) exp(-(1/beta) (m_i(x + tau) - m_i(x)) d_i)."""
    return torch.exp(-(pred - ref) * direction / beta) / beta


class Attack:
    """Base class. Subclasses set ``name``, ``universal``, ``objectives`` and implement ``_run``."""

    name = "attack"
    universal = True
    objectives: tuple[str, ...] = ("steer", "acc")

    def __init__(self, model: torch.nn.Module, eps: float = 2.0, directions: dict[str, int] | None = None,
                 seed: int = 0, device: str = "cpu", batch_eval: int = 64, quantize: bool = True):
        if not isinstance(eps, (int, float)) or not (0 < eps <= 255) or math.isnan(eps):
            raise AttackError(f"eps = {eps!r}: expected pixel levels in (0, 255]")
        directions = dict(directions or {"steer": 1, "acc": 1})
        for obj, d in directions.items():
            if obj not in OBJECTIVES:
                raise AttackError(f"unknown objective {obj!r} in directions; expected {sorted(OBJECTIVES)}")
            if d not in (1, -1):
                raise AttackError(f"direction for {obj!r} is {d!r}: expected +1 or -1")
        self.model = model.eval()
        self.eps = float(eps)
        self.directions = {o: directions.get(o, 1) for o in self.objectives}
        self.seed = int(seed)
        self.device = torch.device(device)
        self.batch_eval = batch_eval
        self.quantize = quantize

    # -- helpers shared by the attacks ---------------------------------------
    def params(self) -> dict[str, Any]:
        return {"eps": self.eps, "directions": self.directions, "seed": self.seed, "quantize": self.quantize}

    def _check_inputs(self, frames, speeds) -> tuple[torch.Tensor, torch.Tensor]:
        frames = torch.as_tensor(np.asarray(frames))
        speeds = torch.as_tensor(np.asarray(speeds, dtype=np.float32))
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise AttackError(f"frames have shape {tuple(frames.shape)}: expected (N, H, W, 3)")
        if frames.shape[0] == 0:
            raise AttackError("no frames: the recording or clip is empty")
        if frames.dtype != torch.uint8:
            raise AttackError(f"frames have dtype {frames.dtype}: expected uint8 pixel levels")
        hw = getattr(self.model, "frame_hw", None)
        if hw is not None and tuple(frames.shape[1:3]) != tuple(hw):
            raise AttackError(f"frames are {tuple(frames.shape[1:3])} (H, W) but the model expects {tuple(hw)}")
        if speeds.ndim not in (1, 2) or speeds.shape[0] != frames.shape[0]:
            raise AttackError(f"speeds have shape {tuple(speeds.shape)}: expected ({frames.shape[0]},) or "
                              f"({frames.shape[0]}, k) measurements (speed first)")
        return frames.to(self.device), speeds.to(self.device)

    def _forward(self, x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        out = self.model(x, s)
        if not torch.isfinite(out).all():
            raise AttackError(f"the model returned NaN or inf for {int((~torch.isfinite(out)).any(1).sum())} "
                              "frame(s); cannot attack a model with non-finite outputs")
        return out

    @torch.no_grad()
    def predict(self, frames: torch.Tensor, speeds: torch.Tensor, tau=None) -> torch.Tensor:
        """Model outputs for ``apply_perturbation(frames, tau)`` (tau universal or per frame), batched."""
        outs = []
        for i in range(0, frames.shape[0], self.batch_eval):
            f = frames[i:i + self.batch_eval]
            if tau is not None:
                t = tau if tau.ndim == 3 else tau[i:i + self.batch_eval]
                f = apply_perturbation(f, t, quantize=self.quantize)
            outs.append(self._forward(f.float(), speeds[i:i + self.batch_eval]))
        return torch.cat(outs)

    def joint_me(self, clean: torch.Tensor, adv: torch.Tensor) -> dict[str, float]:
        """Signed mean error per objective in normalised output units."""
        return {o: float(((adv[:, OBJECTIVES[o]] - clean[:, OBJECTIVES[o]]) * d).mean())
                for o, d in self.directions.items()}

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        return tau.clamp(-self.eps, self.eps)

    # -- API -------------------------------------------------------------------
    def generate(self, frames, speeds, progress: bool = False) -> AttackResult:
        frames_t, speeds_t = self._check_inputs(frames, speeds)
        before = frames_t.clone()
        torch.manual_seed(self.seed)
        t0 = time.perf_counter()
        tau, traces = self._run(frames_t, speeds_t, progress)
        wall = time.perf_counter() - t0
        if not torch.equal(before, frames_t):  # a guard, the attacks work on copies
            raise RuntimeError(f"{self.name} modified its input frames")
        tau = self.project(tau.detach()).to(torch.float32).cpu().numpy()
        return AttackResult(self.name, self.universal, tau, self.params(),
                            {k: np.asarray(v) for k, v in traces.items()}, wall)

    def _run(self, frames: torch.Tensor, speeds: torch.Tensor, progress: bool):
        raise NotImplementedError
