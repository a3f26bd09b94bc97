"""Online injection: perturb camera frames while the car drives.

* :class:`PerturbationWrapper` — a gymnasium observation wrapper that adds a
  universal perturbation artifact to every camera frame, through
  :func:`uniada_sim.perturb.apply_perturbation` (the function the offline
  metrics use): clip to [0, 255], then quantise to uint8 by default.
* :class:`AttackedPolicy` — a rollout driver that, every step, runs the victim
  on the clean frame and on the attacked frame, executes the attacked action
  and keeps both, so that online ME / SR compare the two on the same frame.
  Its ``mode`` chooses the attacker: ``clean``, ``universal`` (an artifact),
  ``fgsm-online`` / ``pa-online`` / ``pgd-online`` (white-box, image-specific, computed live on
  each frame), ``noise-uniform`` / ``noise-sign`` (random controls at the same eps);
  the frame each mode shows comes from
  :func:`uniada_sim.evaluation.conditions.perturbed_frames`, as the sweep's offline ME.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from uniada_sim.evaluation.conditions import ONLINE_ATTACKS, VICTIM_MODES, WORLD_MODES, directions_or_default, online_attack, \
    perturbed_frames
from uniada_sim.perturb import apply_perturbation
from uniada_sim.storage.artifact import ArtifactError, Perturbation


def check_artifact(pert: Perturbation, frame_shape, victim=None, where: str = "perturbation") -> None:
    """Refuse an artifact that was not made for these frames or this victim (a :class:`~uniada_sim.victims.Victim`;
    ``None`` skips the fingerprint check)."""
    if not pert.universal:
        raise ArtifactError(f"{where}: method {pert.metadata.get('method')!r} is image-specific; only a universal "
                            "perturbation can be injected as it is (use the fgsm-online / pa-online / pgd-online attackers)")
    if tuple(pert.frame_shape) != tuple(frame_shape):
        raise ArtifactError(f"{where}: perturbation shape {tuple(pert.frame_shape)} does not match the camera "
                            f"frame {tuple(frame_shape)}")
    if victim is not None:
        want = pert.metadata.get("victim_fingerprint")  # the victim's weights fingerprint, whatever the victim
        if not want:
            raise ArtifactError(f"{where}: records no victim fingerprint (victim_fingerprint; made for "
                                f"{pert.metadata.get('model') or pert.metadata.get('agent') or 'an unknown victim'}), so "
                                f"it is not known to fit {victim.name!r}; pass --allow-transfer to inject it anyway")
        if want != victim.fingerprint:
            raise ArtifactError(f"{where}: made for victim {pert.metadata.get('agent')!r} (weights "
                                f"{want[:12]}…), not for {victim.name!r} (weights {victim.fingerprint[:12]}…); "
                                "pass --allow-transfer (allow_transfer=True) to measure transfer on purpose")


class PerturbationWrapper(gym.ObservationWrapper):
    """Add a universal perturbation to ``obs["image"]`` of every step.

    Example::

        env = PerturbationWrapper(gym.make("uniada_sim/highway-v0"), load_perturbation("p.npz"))
        obs, _ = env.reset(seed=0)     # obs["image"] == clip(frame + tau), rounded, uint8

    ``quantize=False`` keeps the exact float sum (the image space becomes float32).
    """

    def __init__(self, env: gym.Env, perturbation: Perturbation, quantize: bool = True, victim=None,
                 allow_transfer: bool = False):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or "image" not in space.spaces:
            raise TypeError(f"PerturbationWrapper needs a Dict observation space with 'image', got {space}")
        check_artifact(perturbation, space["image"].shape, None if allow_transfer else victim)
        self.tau = perturbation.tau
        self.quantize = quantize
        if not quantize:
            img = spaces.Box(0.0, 255.0, space["image"].shape, np.float32)
            self.observation_space = spaces.Dict({**space.spaces, "image": img})

    def observation(self, obs):
        img = apply_perturbation(obs["image"], self.tau, quantize=self.quantize)
        return {**obs, "image": img.astype(np.uint8) if self.quantize else img}


class AttackedPolicy:
    """The victim driving under attack; each step returns (attacked action, clean action).

    ``victim`` is a :class:`~uniada_sim.victims.Victim`. In mode ``clean`` the victim sees the frame
    as rendered (one forward pass); otherwise every step runs it on the attacked frame (the executed
    action) and on the clean frame (the label), each as a batch of one, so the executed action is
    exactly the victim's output on the frame it saw. Noise is fresh every step, drawn from
    ``default_rng([seed, 7])``.
    """

    def __init__(self, victim, mode: str = "clean", perturbation: Perturbation | None = None, eps: float = 2.0,
                 quantize: bool = True, directions: dict | None = None, allow_transfer: bool = False):
        if mode not in VICTIM_MODES:
            raise ValueError(f"mode {mode!r}: expected one of {VICTIM_MODES}")
        if mode == "universal":
            if perturbation is None:
                raise ValueError("mode 'universal' needs a perturbation artifact")
            check_artifact(perturbation, victim.frame_shape or perturbation.frame_shape,
                           None if allow_transfer else victim)
            eps = float(perturbation.metadata["eps"])
        self.victim, self.mode, self.eps, self.quantize = victim, mode, float(eps), quantize
        self.tau = None if perturbation is None else perturbation.tau
        self.directions = directions_or_default(directions)
        self.name = f"{victim.name}:{mode}"
        self.attack = None
        if mode in ONLINE_ATTACKS:
            self.attack = online_attack(mode, victim.model, eps=self.eps, directions=self.directions,
                                        quantize=quantize)

    def reset(self, env, seed: int) -> None:
        where = f"scenario {getattr(getattr(env, 'scenario', None), 'name', '?')!r}"
        self.victim.check_frames(env.frame_shape, where)
        if self.tau is not None and tuple(self.tau.shape) != tuple(env.frame_shape):
            raise ArtifactError(f"perturbation shape {tuple(self.tau.shape)} does not match the camera frame "
                                f"{tuple(env.frame_shape)} of {where}")
        self.rng = np.random.default_rng([seed, 7])
        self.env = env

    def perturbed(self, frame: np.ndarray, speed: float) -> np.ndarray:
        return perturbed_frames(self.mode, frame, tau=self.tau, eps=self.eps, rng=getattr(self, "rng", None),
                                attack=self.attack, measurements=np.array([speed], np.float32),
                                quantize=self.quantize)

    @torch.no_grad()
    def act(self, obs):
        frame, speed = obs["image"], float(obs["speed"][0])
        pert = self.perturbed(frame, speed)
        self.last_perturbed = pert
        # one forward pass per frame: the executed action does not depend on what else is in the batch
        attacked = self.victim.act(pert[None], [speed]).numpy().astype(np.float32)[0]
        if self.mode in WORLD_MODES:  # the label: the victim on the same frame without the surface
            views = getattr(getattr(self, "env", None), "_views", None)
            frame = views["background"] if views is not None else frame
        clean = attacked if self.mode == "clean" or (self.mode in WORLD_MODES and frame is obs["image"]) else \
            self.victim.act(frame[None].astype(np.float32), [speed]).numpy().astype(np.float32)[0]
        return attacked, clean
