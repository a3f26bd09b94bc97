"""The shared base of every attack: inputs, validation, presets, the paper's loss, perturb-and-clamp.

Conventions for every attack in this package:

* frames: uint8 (N, H, W, 3) RGB in pixel levels; never modified.
* speeds: (N,) in m/s, or (N, k) measurements with the speed first (the CoIL victims take the
  high-level command as column 1); never perturbed.
* eps: L-infinity bound in pixel levels out of 255, 0 < eps <= 255, whatever space an attack
  takes its gradients in.
* directions: {"steer": +1 | -1, "acc": +1 | -1}; +1 asks for a larger output
  (steer right / accelerate), -1 for a smaller one. "throttle" follows "acc" and "brake" is its
  opposite unless given (the CoIL three-objective mode).
* model: (frames float [0, 255], speeds) -> (N, 2) normalised (acc, steer) (or (N, 4) with
  throttle and brake), eval mode, batch-independent outputs.
* mask: optional attack surface given with the frames, (H, W) or one per frame (N, H, W);
  the attacks that paint a surface (DeepBillboard, DeepManeuver; UniAda with ``use_mask``)
  perturb only inside it, through :func:`~uniada_sim.perturb.apply_perturbation`.
* result: a universal perturbation tau (H, W, 3) or, for image-specific methods, one delta per
  frame (N, H, W, 3), always within [-eps, eps], with ``stats``: max |tau| / eps and the fraction
  of pixel values the quantised (uint8) injection actually changes.

Hyperparameters are each attack's keyword arguments; the defaults are its ``authors`` preset
(the settings of the UniAda authors' evaluation code), other named sets live in ``presets``.
:func:`resolve_params` applies a preset plus overrides and checks every key against the signature
(``attacks.get_attack`` builds an attack with them).
"""
from __future__ import annotations

import inspect
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from uniada_sim.metrics import OBJECTIVES
from uniada_sim.perturb import apply_perturbation
from uniada_sim.errors import UserError

#: keyword arguments every attack takes; the rest of a signature is its hyperparameters
COMMON = ("eps", "directions", "seed", "device", "batch_eval", "quantize")


class AttackError(ValueError, UserError):
    """Bad attack input (eps, frames, directions, a hyperparameter) or a model that produced NaN."""


@dataclass
class AttackResult:
    method: str
    universal: bool
    tau: np.ndarray                        # (H, W, 3) universal or (N, H, W, 3) per frame, float32 levels
    params: dict[str, Any]
    traces: dict[str, np.ndarray] = field(default_factory=dict)
    wall_time_s: float = 0.0
    #: max_abs_tau [levels], max_abs_over_eps, survival (fraction of pixel values of the clip that
    #: the quantised injection changes), changed_pixels (count)
    stats: dict[str, float] = field(default_factory=dict)

    @property
    def rounds_to_zero(self) -> bool:
        return self.stats.get("changed_pixels", 1) == 0


def exp_loss(pred: torch.Tensor, ref: torch.Tensor, direction: int, beta: float) -> torch.Tensor:
    """The paper's single-objective loss: (1/beta) exp(-(1/beta) (m_i(x + tau) - m_i(x)) d_i)."""
    return torch.exp(-(pred - ref) * direction / beta) / beta


def full_directions(directions: dict[str, int] | None) -> dict[str, int]:
    """Every objective's direction from the given ones: steer / acc default +1, throttle follows acc,
    brake opposes it (the authors' CILRS directions 1, 1, -1)."""
    d = dict(directions or {})
    for obj, v in d.items():
        if obj not in OBJECTIVES:
            raise AttackError(f"unknown objective {obj!r} in directions; expected {sorted(OBJECTIVES)}")
        if v not in (1, -1):
            raise AttackError(f"direction for {obj!r} is {v!r}: expected +1 or -1")
    d.setdefault("steer", 1)
    d.setdefault("acc", 1)
    d.setdefault("throttle", d["acc"])
    d.setdefault("brake", -d["acc"])
    return d


class Attack:
    """Base class. Subclasses set ``name``, ``universal``, ``objectives``, ``presets`` and implement
    ``_run``; their keyword arguments (after the common ones) are their hyperparameters and are
    stored as attributes of the same name, so :meth:`params` reads them back."""

    name = "attack"
    universal = True
    objectives: tuple[str, ...] = ("steer", "acc")
    #: named hyperparameter sets; "authors" (the signature's defaults) is the default
    presets: dict[str, dict[str, Any]] = {"authors": {}}
    #: whether the attack paints only the given attack surface (mask)
    masked = False
    #: whether the attack drives the victim in the simulator to generate (compare / sweep only)
    closed_loop = False

    def __init__(self, model: torch.nn.Module, eps: float = 2.0, directions: dict[str, int] | None = None,
                 seed: int = 0, device: str = "cpu", batch_eval: int = 64, quantize: bool = True):
        if isinstance(eps, bool) or not isinstance(eps, (int, float)) or math.isnan(eps) or not (0 < eps <= 255):
            raise AttackError(f"eps = {eps!r}: expected pixel levels in (0, 255]")
        #: every submodule's mode as given (a wrapper's own flag says nothing of the modules inside it)
        self._modes = [(m, m.training) for m in model.modules()] if isinstance(model, torch.nn.Module) else []
        self.model = model.eval()
        self.eps = float(eps)
        given = getattr(model, "outputs", None)  # a single-objective victim: attack only what it outputs
        if given is not None and not set(self.objectives) <= set(given):
            kept = tuple(o for o in self.objectives if o in given)
            if not kept:
                raise AttackError(f"{self.name} attacks {', '.join(self.objectives)}; the victim gives only "
                                  f"{', '.join(given)}")
            self.objectives = kept
        self.directions = {o: full_directions(directions)[o] for o in self.objectives}
        self.seed = int(seed)
        self.device = torch.device(device)
        self.batch_eval = batch_eval
        self.quantize = quantize
        self._mask: torch.Tensor | None = None

    # -- hyperparameters -----------------------------------------------------------
    @classmethod
    def hyperparameters(cls) -> dict[str, Any]:
        """{name: default} of the attack's own keyword arguments (the ``authors`` preset)."""
        return {p.name: p.default for p in inspect.signature(cls.__init__).parameters.values()
                if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in ("self", "model", *COMMON)}

    def params(self) -> dict[str, Any]:
        hp = {k: getattr(self, k) for k in self.hyperparameters()}
        return {"eps": self.eps, "directions": self.directions, "seed": self.seed, "quantize": self.quantize,
                "objectives": list(self.objectives), **{k: _plain(v) for k, v in hp.items()}}

    # -- helpers shared by the attacks ---------------------------------------
    def prepare(self, frames, speeds) -> tuple[torch.Tensor, torch.Tensor]:
        """Validated tensors on the attack's device: frames uint8 (N, H, W, 3), speeds (N,) or (N, k)."""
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

    def set_mask(self, mask, frames: torch.Tensor) -> None:
        """Attack surface for the next run: (H, W) or (N, H, W), 1 = may be perturbed; used only by
        attacks with ``masked`` set."""
        if mask is None or not self.masked:
            self._mask = None
            return
        m = torch.as_tensor(np.asarray(mask, dtype=np.float32), device=self.device)
        n, h, w = frames.shape[:3]
        if tuple(m.shape) not in ((h, w), (n, h, w)):
            raise AttackError(f"attack-surface mask has shape {tuple(m.shape)}: expected ({h}, {w}) or ({n}, {h}, {w})")
        if not (m > 0).any():
            raise AttackError("the attack-surface mask is empty: no pixel may be perturbed")
        self._mask = m

    def mask_at(self, idx=None) -> torch.Tensor | None:
        """The mask for frames ``idx`` (all frames when None), or None without a mask."""
        if self._mask is None or self._mask.ndim == 2 or idx is None:
            return self._mask
        return self._mask[idx]

    def perturb(self, x: torch.Tensor, tau: torch.Tensor, idx=None) -> torch.Tensor:
        """The search's input: ``clip(x + tau * mask, 0, 255)`` as floats (no rounding while optimising)."""
        return apply_perturbation(x, tau, quantize=False, mask=self.mask_at(idx))

    def _forward(self, x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        out = self.model(x, s)
        need = max(OBJECTIVES[o] for o in self.objectives) + 1
        if out.ndim != 2 or out.shape[1] < need:
            raise AttackError(f"the model gives outputs of shape {tuple(out.shape)}; objectives "
                              f"{list(self.objectives)} need {need} columns (throttle and brake only exist in "
                              "the CoIL three-objective mode, ?objectives=3)")
        if not torch.isfinite(out).all():
            raise AttackError(f"the model returned NaN or inf for {int((~torch.isfinite(out)).any(1).sum())} "
                              "frame(s); cannot attack a model with non-finite outputs")
        return out

    @torch.no_grad()
    def predict(self, frames: torch.Tensor, speeds: torch.Tensor, tau=None) -> torch.Tensor:
        """Model outputs for ``apply_perturbation(frames, tau, mask)`` (tau universal or per frame), batched."""
        outs = []
        for i in range(0, frames.shape[0], self.batch_eval):
            f = frames[i:i + self.batch_eval]
            if tau is not None:
                t = tau if tau.ndim == 3 else tau[i:i + self.batch_eval]
                m = self.mask_at(slice(i, i + self.batch_eval))
                f = apply_perturbation(f, t, quantize=self.quantize, mask=m)
            outs.append(self._forward(f.float(), speeds[i:i + self.batch_eval]))
        return torch.cat(outs)

    def joint_me(self, clean: torch.Tensor, adv: torch.Tensor) -> dict[str, float]:
        """Signed mean error per objective in normalised output units."""
        return {o: float(((adv[:, OBJECTIVES[o]] - clean[:, OBJECTIVES[o]]) * d).mean())
                for o, d in self.directions.items()}

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        return tau.clamp(-self.eps, self.eps)

    def injection_stats(self, frames: torch.Tensor, tau: torch.Tensor) -> dict[str, float]:
        """How much of tau reaches a uint8 camera frame: max |tau| / eps and the fraction of the clip's
        pixel values that ``apply_perturbation`` (quantised) changes."""
        changed = acting = 0
        for i in range(0, frames.shape[0], self.batch_eval):
            f = frames[i:i + self.batch_eval]
            t = tau if tau.ndim == 3 else tau[i:i + self.batch_eval]
            m = self.mask_at(slice(i, i + self.batch_eval))
            adv = apply_perturbation(f, t, quantize=True, mask=m)
            changed += int((adv != f.float()).sum())
            t = t * (m[..., None] if m is not None else 1.0)
            acting += int((t.expand_as(f) != 0).sum())
        peak = float(tau.abs().max()) if tau.numel() else 0.0
        # survival: of the pixel values the perturbation acts on (non-zero, inside the surface), the
        # fraction that a uint8 frame still shows changed
        return {"max_abs_tau": peak, "max_abs_over_eps": peak / self.eps,
                "survival": changed / acting if acting else 0.0, "changed_pixels": changed}

    # -- API -------------------------------------------------------------------
    def generate(self, frames, speeds, mask=None, progress: bool = False) -> AttackResult:
        frames_t, speeds_t = self.prepare(frames, speeds)
        self.set_mask(mask, frames_t)
        before = frames_t.clone()
        torch.manual_seed(self.seed)
        t0 = time.perf_counter()
        self.model.eval()  # dropout and batch-norm statistics fixed while attacking
        try:
            tau, traces = self._run(frames_t, speeds_t, progress)
        finally:
            for m, training in self._modes:  # the caller's modules come back in the modes they were given in
                m.training = training
        wall = time.perf_counter() - t0
        if not torch.equal(before, frames_t):  # a guard, the attacks work on copies
            raise RuntimeError(f"{self.name} modified its input frames")
        tau = self.project(tau.detach()).to(torch.float32)
        if self._mask is not None and self._mask.ndim == 2:
            tau = tau * self._mask[..., None]  # a fixed surface: nothing outside it, also when injected online
        stats = self.injection_stats(frames_t, tau)
        params = self.params()
        if mask is not None:
            params["mask"] = "used" if self._mask is not None else "given, not used by this method"
        return AttackResult(self.name, self.universal, tau.cpu().numpy(), params,
                            {k: np.asarray(v) for k, v in traces.items()}, wall, stats)

    def _run(self, frames: torch.Tensor, speeds: torch.Tensor, progress: bool):
        raise NotImplementedError


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


def parse_value(cls: type[Attack], key: str, text: str):
    """``text`` as the type of ``cls``'s hyperparameter ``key`` (its default's type; ``none`` for None)."""
    hp = cls.hyperparameters()
    if key not in hp:
        raise AttackError(f"{cls.name}: unknown parameter {key!r}; valid keys: {', '.join(sorted(hp))}")
    default, t = hp[key], text.strip()
    if t.lower() == "none":
        if default is not None and key not in NONE_ALLOWED:
            raise AttackError(f"{cls.name}: parameter {key}=none: expected {type(default).__name__}")
        return None
    if key == "objectives":  # steer,acc or steer+throttle+brake
        objs = tuple(o for o in t.replace("+", ",").split(",") if o)
        bad = [o for o in objs if o not in OBJECTIVES]
        if bad or not objs:
            raise AttackError(f"{cls.name}: parameter objectives={text!r}: expected a comma list of "
                              f"{', '.join(OBJECTIVES)}")
        return objs
    try:
        if isinstance(default, bool):
            if t.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return t.lower() in ("true", "1", "yes")
        if isinstance(default, int):
            if not t.lstrip("-").isascii():
                raise ValueError
            v = int(t)
            if abs(v) > MAX_INT_PARAM:  # epochs=10**12: refused now, not after a night of optimising
                raise AttackError(f"{cls.name}: parameter {key}={text!r}: expected at most {MAX_INT_PARAM}")
            return v
        if isinstance(default, float) or default is None:
            if "/" in t:  # 2/255, the authors' way of writing steps
                num, den = t.split("/", 1)
                v = float(num) / float(den)
            else:
                v = float(t)
            if not math.isfinite(v) or (key in INT_OR_NONE and not v.is_integer()):
                raise ValueError
            return int(v) if key in INT_OR_NONE else v
        return t
    except (ValueError, ZeroDivisionError):
        kind = "true/false" if isinstance(default, bool) else "an integer" + (" or none" if default is None else "") \
            if key in INT_OR_NONE else type(default).__name__ if default is not None else "a number or none"
        raise AttackError(f"{cls.name}: parameter {key}={text!r}: expected {kind}") from None


#: hyperparameters whose default is None and whose values are counts
INT_OR_NONE = ("iterations", "bs")
#: the largest whole-number hyperparameter (epochs, rounds, iterations, batch sizes)
MAX_INT_PARAM = 100_000
#: hyperparameters with a non-None default that also take none (PA: iterations none = reach the bound)
NONE_ALLOWED = ("iterations",)


def resolve_params(cls: type[Attack], preset: str | None = None, overrides: dict[str, Any] | None = None) -> dict:
    """The keyword arguments for ``cls``: its ``preset`` (default "authors") plus ``overrides``,
    every key checked against the signature."""
    preset = preset or "authors"
    if preset not in cls.presets:
        raise AttackError(f"{cls.name}: unknown preset {preset!r}; its presets: {', '.join(cls.presets)}")
    hp = cls.hyperparameters()
    kw = dict(cls.presets[preset])
    for k, v in (overrides or {}).items():
        if k not in hp:
            raise AttackError(f"{cls.name}: unknown parameter {k!r}; valid keys: {', '.join(sorted(hp))}")
        kw[k] = v
    return kw


def non_default(params: dict[str, Any], cls: type[Attack]) -> dict[str, Any]:
    """The hyperparameters in ``params`` that differ from ``cls``'s defaults (for report headers)."""
    hp = cls.hyperparameters()
    out = {k: params[k] for k in hp if k in params and _plain(params[k]) != _plain(hp[k])}
    if out.get("objectives") is not None and list(out["objectives"]) == list(cls.objectives):
        del out["objectives"]  # None resolved to the class's own objectives
    return out
