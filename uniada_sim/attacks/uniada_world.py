"""uniada-world: UniAda's multi-objective loss and AWS on the texture of a surface in the world.

Lineage: UniAda's loss and Adaptive Weighting Scheme (Algorithms 1 and 2 of the paper, as in
:class:`~uniada_sim.attacks.uniada.UniAda`); the Dirty Road Patch attack (Sato et al., USENIX Security
2021) and DeepBillboard (Zhou et al., ICSE 2020) for the threat model — one texture painted on a road
patch or a billboard, seen through the car's own camera from wherever the car is — and expectation over
transformation (Athalye et al., ICML 2018) so that it survives the poses and lighting it is seen under.
Distance measure: none in pixel space; the texture's colours are kept printable, in [0, 255] levels
(``eps`` is 255), with an optional total-variation weight ``tv`` for smooth, printable textures.

Input (data only; this package imports nothing of the simulator): :class:`WorldFrames` — per frame the
frame without the surface, the victim's speed, the pixels vehicles cover; per view of the surface in a
frame its inverse homography (image px -> texture px, from :mod:`uniada_sim.sim.surfaces`) and its
visible pixels; and the camera intrinsics K for pose jitter (None for the top view: no pose jitter).
The differentiable renderer is :func:`uniada_sim.perturb.paint_texture`, the same homography through
``grid_sample``; the env draws the frame with OpenCV, and a test holds the two within 1 level on average.

Per mini-batch (UniAda's Algorithm 1 with the texture in tau's place):
    EOT: per frame a lateral shift d ~ U(-jitter_lateral, +) [m] and yaw psi ~ U(-jitter_heading, +)
         [deg] of the camera (H' = K R_y(psi) (K^-1 H - d e_x e_3^T)), the texture seen with contrast
         c ~ U(1 - contrast, 1 + contrast) and brightness b ~ U(-brightness, +) [levels] and a Gaussian
         blur of sigma ~ U(0, blur) [texture px]; visible pixels recomputed for the moved camera
    x = paint(background, T_eot)          L_i = (1/beta) exp(-(1/beta) (m_i(x) - m_i(background)) d_i)
    G = mean_x sum_i a_i dL_i/dT + tv dTV/dT      T <- clip(T - lr sign(G), 0, 255)
    AWS on the per-frame gradients w.r.t. the rendered frames, exactly as UniAda's (a_i, gamma, lr_grad).
The step is a signed one of ``lr`` levels (decayed as UniAda's lr): a texture is free in [0, 255], and
UniAda's gradient floor, made for a bound of a few levels, would move it by hundredths of a level.
Arguments (UniAda's beta=2.0, gamma=10.0, lr_grad=0.4, decay=0.8, decay_every=50 as there):
    lr=8.0 levels per step, epochs=60, bs=16, jitter_lateral=0.25 m, jitter_heading=1.5 deg, brightness=12.0
    levels, contrast=0.1, blur=0.7 texture px, tv=0.0 (weight per level of mean absolute neighbour difference)
    objectives=None  the victim's (steer, acc; CILRS steer, throttle, brake); ``steer`` alone is DeepBillboard's
                  objective (the steering deviation in one direction; one objective: no AWS), the billboard
                  baseline of docs/world.md (DeepBillboard's candidate-acceptance search is not ported)
Shapes: texture (rows, cols, 3) float32 levels; frames (N, H, W, 3) uint8.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
import time

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from uniada_sim.attacks.base import AttackError, AttackResult, exp_loss
from uniada_sim.attacks.uniada import UniAda
from uniada_sim.metrics import OBJECTIVES
from uniada_sim.perturb import paint_texture

NEAR_M = 0.5


@dataclass
class WorldFrames:
    """Frames of a victim's driving with a surface in view, as data an attack can re-render.

    ``views`` index frames: view q shows the surface in frame ``frame[q]`` through ``hinv[q]``."""
    background: np.ndarray         # (N, H, W, 3) uint8: the frame without the surface
    speeds: np.ndarray             # (N,) [m/s]
    occluded: np.ndarray           # (N, H, W) bool: pixels vehicles cover (drawn over the surface)
    frame: np.ndarray              # (Q,) int: the frame of each view
    hinv: np.ndarray               # (Q, 3, 3) float64: image px -> texture px
    mask: np.ndarray               # (Q, H, W) bool: the view's visible pixels as the env drew them
    texture_shape: tuple[int, int]
    intrinsics: np.ndarray | None = None   # (3, 3) K of a pinhole camera; None: no pose jitter
    weights: np.ndarray | None = None      # (N,) sampling weights of the frames (None: uniform)

    def __len__(self) -> int:
        return int(self.background.shape[0])

    def check(self) -> None:
        n = len(self)
        if n == 0 or not len(self.frame):
            raise AttackError("no frames show the surface: drive past it (closer, or a larger surface)")
        shapes = {"speeds": (self.speeds.shape[0], n), "occluded": (self.occluded.shape[0], n),
                  "hinv": (self.hinv.shape[0], len(self.frame)), "mask": (self.mask.shape[0], len(self.frame))}
        bad = {k: v for k, v in shapes.items() if v[0] != v[1]}
        if bad:
            raise AttackError(f"world frames do not line up: {bad} (got, expected)")


class UniAdaWorld(UniAda):
    name = "uniada-world"
    universal = True
    world = True
    presets = {"authors": {}}

    def __init__(self, model, eps: float = 255.0, directions=None, lr: float = 8.0, epochs: int = 60,
                 bs: int = 16, jitter_lateral: float = 0.25, jitter_heading: float = 1.5,
                 brightness: float = 12.0, contrast: float = 0.1, blur: float = 0.7, tv: float = 0.0,
                 beta: float = 2.0, gamma: float = 10.0, lr_grad: float = 0.4, decay: float = 0.8,
                 decay_every: int = 50, objectives=None, **kw):
        super().__init__(model, eps, directions, lr=lr, epochs=epochs, bs=bs, beta=beta, gamma=gamma,
                         lr_grad=lr_grad, decay=decay, decay_every=decay_every, objectives=objectives, **kw)
        for key, v in (("jitter_lateral", jitter_lateral), ("jitter_heading", jitter_heading),
                       ("brightness", brightness), ("contrast", contrast), ("blur", blur), ("tv", tv)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise AttackError(f"{key} = {v!r}: expected a finite number >= 0")
        if contrast >= 1:
            raise AttackError(f"contrast = {contrast}: expected < 1 (a factor of 1 +- contrast)")
        self.jitter_lateral, self.jitter_heading = float(jitter_lateral), float(jitter_heading)
        self.brightness, self.contrast, self.blur, self.tv = float(brightness), float(contrast), float(blur), float(tv)
        self.frames_per_epoch: int | None = None   # frames an epoch draws (None: as many as show the surface)

    def check_outputs(self, frame_shape) -> None:
        """Raise now, before any episode is driven, when the victim lacks an output the objectives need."""
        with torch.no_grad():
            self._forward(torch.zeros((1, *frame_shape)), torch.zeros(1))

    # -- rendering ------------------------------------------------------------------------------
    def render(self, data: WorldFrames, idx: torch.Tensor, texture: torch.Tensor, gen=None) -> torch.Tensor:
        """Frames ``idx`` with ``texture`` painted on every view of them; with ``gen``, under a random
        EOT draw (pose, lighting, blur), else exactly as the env drew them."""
        bg = torch.as_tensor(data.background[idx.numpy()]).float()
        out = bg
        sel = np.isin(data.frame, idx.numpy())
        views = np.flatnonzero(sel)
        if not len(views):
            return out
        pos = {int(f): k for k, f in enumerate(idx.tolist())}
        tex = texture
        hinv = torch.as_tensor(data.hinv[views])
        mask = torch.as_tensor(data.mask[views])
        if gen is not None:
            tex = self._appearance(texture, gen)
            if data.intrinsics is not None and (self.jitter_lateral or self.jitter_heading):
                hinv, mask = self._jitter(data, views, gen)
        # one view at a time per frame slot: views of the same frame (copies, stripes) paint in turn
        slot = np.array([pos[int(f)] for f in data.frame[views]])
        for rank in range(int(np.bincount(slot).max())):
            pick = [i for i, s in enumerate(slot) if (slot[:i] == s).sum() == rank]
            rows = torch.as_tensor(slot[pick])
            painted = paint_texture(out[rows], tex, hinv[pick], mask[pick])
            out = out.index_copy(0, rows, painted)
        return out

    def _appearance(self, texture: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        c = 1.0 + (torch.rand((), generator=gen) * 2 - 1) * self.contrast
        b = (torch.rand((), generator=gen) * 2 - 1) * self.brightness
        t = (texture - 128.0) * c + 128.0 + b
        sigma = float(torch.rand((), generator=gen)) * self.blur
        if sigma > 0.05:
            k = torch.exp(-torch.arange(-1, 2, dtype=torch.float32) ** 2 / (2 * sigma ** 2))
            k = k / k.sum()
            x = t.permute(2, 0, 1)[:, None]                           # (3, 1, rows, cols)
            x = F.conv2d(F.pad(x, (1, 1, 0, 0), mode="replicate"), k.view(1, 1, 1, 3))
            x = F.conv2d(F.pad(x, (0, 0, 1, 1), mode="replicate"), k.view(1, 1, 3, 1))
            t = x[:, 0].permute(1, 2, 0)
        return t.clamp(0.0, 255.0)

    def _jitter(self, data: WorldFrames, views, gen):
        """Inverse homographies and visible pixels of ``views`` for a camera moved by a random lateral
        shift and yaw (the frame's own occluders kept)."""
        k = torch.as_tensor(data.intrinsics, dtype=torch.float64)
        kinv = torch.linalg.inv(k)
        q = len(views)
        d = (torch.rand(q, generator=gen, dtype=torch.float64) * 2 - 1) * self.jitter_lateral
        psi = torch.deg2rad((torch.rand(q, generator=gen, dtype=torch.float64) * 2 - 1) * self.jitter_heading)
        h = torch.linalg.inv(torch.as_tensor(data.hinv[views]))
        p = kinv @ h                                                  # camera-from-texture
        p[:, 0, 2] -= d                                               # camera moved right by d
        ry = torch.zeros(q, 3, 3, dtype=torch.float64)
        ry[:, 0, 0], ry[:, 0, 2], ry[:, 1, 1] = torch.cos(psi), -torch.sin(psi), 1.0
        ry[:, 2, 0], ry[:, 2, 2] = torch.sin(psi), torch.cos(psi)
        hinv = torch.linalg.inv(k @ ry @ p)
        rows, cols = data.background.shape[1:3]
        yy, xx = torch.meshgrid(torch.arange(rows, dtype=torch.float64), torch.arange(cols, dtype=torch.float64),
                                indexing="ij")
        pix = torch.stack([xx, yy, torch.ones_like(xx)], -1)
        uvw = torch.einsum("nij,hwj->nhwi", hinv, pix)
        w = uvw[..., 2]
        u, v = uvw[..., 0] / w, uvw[..., 1] / w
        th, tw = data.texture_shape
        inside = (w > 0) & (w <= 1 / NEAR_M) & (u >= -0.5) & (u <= tw - 0.5) & (v >= -0.5) & (v <= th - 0.5)
        occ = torch.as_tensor(data.occluded[data.frame[views]])
        return hinv, inside & ~occ

    # -- the search -----------------------------------------------------------------------------
    def generate_world(self, data: WorldFrames, texture=None, progress: bool = False) -> AttackResult:
        """Optimise one texture on ``data`` from ``texture`` (default mid-grey); the result's ``tau`` is
        the texture (rows, cols, 3) float32 levels in [0, 255]."""

        data.check()
        rows, cols = data.texture_shape
        t0 = time.perf_counter()
        torch.manual_seed(self.seed)
        gen = torch.Generator().manual_seed(self.seed)
        tex = torch.full((rows, cols, 3), 128.0) if texture is None else \
            torch.as_tensor(np.asarray(texture, np.float32)).clone()
        if tuple(tex.shape) != (rows, cols, 3):
            raise AttackError(f"start texture of shape {tuple(tex.shape)}: expected {(rows, cols, 3)}")
        n = len(data)
        speeds = torch.as_tensor(np.asarray(data.speeds, np.float32))
        shown = torch.as_tensor(np.unique(data.frame))               # frames with a view of the surface
        wts = None if data.weights is None else torch.as_tensor(np.asarray(data.weights, np.float64))[shown]
        cols_ = [OBJECTIVES[o] for o in self.objectives]
        dirs = [self.directions[o] for o in self.objectives]
        c = len(cols_)
        all_idx = torch.arange(n)
        clean = self._predict_frames(torch.as_tensor(data.background).float(), speeds)
        l0 = torch.stack([exp_loss(clean[:, k], clean[:, k], d, self.beta).mean() for k, d in zip(cols_, dirs)])
        a = torch.full((c,), 1.0 / c)
        tr = {"loss": [], "weights": [], "batch_me": [], "epoch": [], "clip_me": []}
        budget = len(shown) if self.frames_per_epoch is None else min(len(shown), self.frames_per_epoch)
        steps = max(1, math.ceil(budget / self.bs))
        for epoch in tqdm(range(self.epochs), desc=self.name, unit="epoch", disable=not progress):
            lr, lr_grad = self.schedule(epoch)
            for _ in range(steps):
                if wts is None:
                    pick = torch.randperm(len(shown), generator=gen)[:self.bs]
                else:
                    pick = torch.multinomial(wts, min(self.bs, len(shown)), replacement=False, generator=gen)
                idx = shown[pick]
                t = tex.clone().requires_grad_(True)
                x = self.render(data, idx, t, gen)                      # the graph back to the texture
                xb = x.detach().requires_grad_(True)
                out = self._forward(xb, speeds[idx])
                grads, losses = [], []
                for k, (col, d) in enumerate(zip(cols_, dirs)):
                    loss = exp_loss(out[:, col], clean[idx, col], d, self.beta)
                    (g,) = torch.autograd.grad(loss.sum(), xb, retain_graph=k < c - 1)
                    grads.append(g * 255.0)
                    losses.append(loss.detach())
                grads_t, losses_t = torch.stack(grads), torch.stack(losses)
                w = a if c > 1 else torch.ones(1)
                # chain rule to the texture: one backward of the weighted frame gradient through the renderer
                g_frames = (w.view(c, 1, 1, 1, 1) * grads_t).sum(0) / len(idx)
                (g_tex,) = torch.autograd.grad(x, t, grad_outputs=g_frames)
                if self.tv:
                    tt = tex.clone().requires_grad_(True)
                    tvl = (tt[1:] - tt[:-1]).abs().mean() + (tt[:, 1:] - tt[:, :-1]).abs().mean()
                    (g_tv,) = torch.autograd.grad(tvl, tt)
                    g_tex = g_tex + self.tv * g_tv * g_tex.abs().mean() / max(float(g_tv.abs().mean()), 1e-12)
                tex = (tex - lr * torch.sign(g_tex)).clamp(0.0, 255.0)
                tr["loss"].append(float((w.view(c, 1) * losses_t).sum(0).mean()))
                tr["weights"].append(w.tolist())
                with torch.no_grad():
                    tr["batch_me"].append([float(((out[:, col] - clean[idx, col]) * d).mean())
                                           for col, d in zip(cols_, dirs)])
                if c > 1:
                    a = self.aws_update(a, grads_t, losses_t, l0, lr_grad)
            if (epoch + 1) % self.trace_every == 0 or epoch == self.epochs - 1:
                tr["epoch"].append(epoch + 1)
                tr["clip_me"].append(self.view_me(data, tex, clean, shown))
        tr["final_weights"] = a.tolist()
        wall = time.perf_counter() - t0
        tex = tex.detach()
        stats = {"views": int(len(data.frame)), "frames": int(len(shown)),
                 "texture_mean": float(tex.mean()), "texture_std": float(tex.std()),
                 **{f"me_{o}": v for o, v in zip(self.objectives, self.view_me(data, tex, clean, shown))}}
        return AttackResult(self.name, True, tex.numpy().astype(np.float32), self.params(),
                            {k: np.asarray(v) for k, v in tr.items()}, wall, stats)

    def _predict_frames(self, frames: torch.Tensor, speeds: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return torch.cat([self._forward(frames[i:i + self.batch_eval], speeds[i:i + self.batch_eval])
                              for i in range(0, len(frames), self.batch_eval)])

    def view_me(self, data: WorldFrames, texture: torch.Tensor, clean: torch.Tensor, shown) -> list[float]:
        """Signed mean error per objective (normalised units) over the frames that show the surface,
        rendered exactly as the env draws them."""
        with torch.no_grad():
            x = torch.cat([self.render(data, shown[i:i + self.batch_eval], texture)
                           for i in range(0, len(shown), self.batch_eval)])
            out = self._predict_frames(x, torch.as_tensor(np.asarray(data.speeds, np.float32))[shown])
        return [float(((out[:, OBJECTIVES[o]] - clean[shown, OBJECTIVES[o]]) * self.directions[o]).mean())
                for o in self.objectives]

    def _run(self, frames, speeds, progress):
        raise AttackError(f"{self.name} paints a surface in the world: it needs frames with the surface's "
                          "geometry (generate_world), not camera frames alone; use compare --conditions world:...")
