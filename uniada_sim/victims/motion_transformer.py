"""MotionTransformer (Oinar et al. 2022), the UniAda paper's third victim, for offline replay.

Architecture (module names as in the published code, so its checkpoint ``opticaltransformer.tar`` —
a state dict — loads with ``weights_only=True`` and strict key checking):

* ``position_encoder`` / ``motion_encoder``: two ResNet18 (fc -> 1000) for the RGB frame and its
  optical-flow image; ``position_embedder`` / ``motion_embedder``: Linear 1000 -> 512, ReLU.
* ``transformer_encoder``: two two-stream layers (4 heads, feed-forward 2048, post-norm). Each layer
  runs causal self-attention on the frame tokens and then, *with the same attention weights*,
  attends from the updated frame tokens to the motion tokens (query and key frames, value motion):
  that is the published wiring — its ``self_attn_motion`` weights exist in the checkpoint but are
  never used, and neither are the stand-alone ``encoder_layer`` and the ``pos_encoder`` table.
  The two streams are concatenated and projected back to 512 (``attention_linear``), then ReLU.
* ``reduce_combined`` (512 -> 64, ReLU), ``steering_predictor`` -> angle [rad] and
  ``speed_predictor`` -> speed.

Preprocessing, as in the UniAda authors' MotionTransformer evaluation: crop 65 rows at the top and
25 at the bottom, resize to 224x224 (bilinear), scale to [0, 1], ImageNet mean / std. Optical flow:
Farneback (pyramid 0.5, 3 levels, window 15, 3 iterations, poly_n 5, sigma 1.2) from the previous to
the current cropped grey frame (the first frame uses itself: zero flow), as HSV (hue = direction,
value = min-max normalised magnitude) converted to RGB, resized and normalised the same way.

Perturbation domain (``domain``): ``"input"`` (default, the authors') perturbs the cropped and
resized 224x224 input, in pixel levels: :meth:`MotionTransformerVictim.prepare_frames` crops and
resizes the clip once (``cv2.resize``, bilinear, as the authors' loader) and the attacks work on
those frames; ``"frame"`` perturbs the original camera frame before crop and resize. The authors
take gradients w.r.t. the ImageNet-normalised tensor (a per-channel factor std = 0.22-0.23 on the
[0, 1]-image gradient); the attacks here take them w.r.t. [0, 1] images, eps in levels as always.

Steering sign: the model's angle is positive to the left (Udacity's convention, where the authors'
"right" is the smaller angle, their direction -1); the victim reports minus the angle, so a steering
direction of +1 means right for this victim as for every other.

Threat model, as the authors': the flow is computed once from the *clean* clip and stays fixed under
attack (Farneback is not differentiable), so the perturbation reaches the model through the RGB
stream only.

Sequence. The authors feed each frame repeated ``seq_len = 5`` times under a causal mask and read the
last output. With identical tokens every attention row averages identical values, so that output
equals the single-token output; the victim runs one token per frame (5x cheaper) and
``tests/test_motion_transformer.py`` checks the equality.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from uniada_sim.metrics import Units
from uniada_sim.policies.models import ResNet, state_dict_mismatch
from uniada_sim.victims.spec import Victim, VictimError, load_state, split_options, weights_fingerprint
from uniada_sim.atomic import file_sha256

INPUT_HW = (224, 224)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CROP_ROWS = (65, 25)          # rows removed at the top and at the bottom (Udacity 480x640 frames)
SPEED_SCALE = 15.0            # the authors' ``scale``: the speed objective is speed / 15
MPH_TO_KMH = 1.609344         # the authors report speed errors x 1.609344 (speed read as mph)
#: Reporting as the UniAda authors do for MotionTransformer: angle error [rad] x 70 = "degrees"
#: (their convention; true degrees would be x 57.3); speed error x 1.609344 = km/h. The "acc" column
#: of this victim is speed / 15, so 15 x 1.609344 km/h per unit.
#: The SR ladder is the paper's: 3.5 / 14 / 21 / 28 deg and 4.6 / 13.8 / 23.0 / 32.2 km/h.
MT_UNITS = Units(steer_deg=70.0, acc_scale=SPEED_SCALE * MPH_TO_KMH, acc_unit="km/h",
                 steer_ladder=(3.5, 14.0, 21.0, 28.0), acc_ladder=(4.6, 13.8, 23.0, 32.2),
                 note="MotionTransformer: the second objective is the predicted speed, not an acceleration "
                      "(speed change x 1.609344 = km/h, the authors' convention). Steering: minus the angle "
                      "[rad] x 70, as the authors report it; +1 = right = the smaller angle.")


class _SinusoidTable(nn.Module):
    """Holds the published model's positional-encoding table (a checkpoint buffer; not applied)."""

    def __init__(self, d_model: int = 512, max_len: int = 5000):
        super().__init__()
        pos = torch.arange(max_len, dtype=torch.float32)[:, None]
        freq = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
        pe = torch.zeros(max_len, 1, d_model)
        pe[:, 0, 0::2], pe[:, 0, 1::2] = torch.sin(pos * freq), torch.cos(pos * freq)
        self.register_buffer("pe", pe)


class TwoStreamLayer(nn.Module):
    """One fusion layer on (T, B, d) frame and motion tokens; see the module docstring."""

    def __init__(self, d_model: int = 512, nhead: int = 4, dim_feedforward: int = 2048, dropout: float = 0.1):
        super().__init__()
        self.self_attn_frames = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.self_attn_motion = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.linear1, self.linear2 = nn.Linear(d_model, dim_feedforward), nn.Linear(dim_feedforward, d_model)
        self.linear1_m, self.linear2_m = nn.Linear(d_model, dim_feedforward), nn.Linear(dim_feedforward, d_model)
        self.norm1, self.norm2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.norm1_m, self.norm2_m = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.drop = nn.Dropout(dropout)
        self.d_model = d_model

    def _ffn(self, x, lin1, lin2):
        return self.drop(lin2(self.drop(F.relu(lin1(x)))))

    def forward(self, frames, motion, mask=None):
        attn = self.self_attn_frames
        frames = frames + self.drop(attn(frames, frames, frames, attn_mask=mask, need_weights=False)[0])
        out_f = self.norm2(self.norm1(frames) + self._ffn(frames, self.linear1, self.linear2))
        motion = motion + self.drop(attn(frames, frames, motion, attn_mask=mask, need_weights=False)[0])
        out_m = self.norm2_m(self.norm1_m(motion) + self._ffn(motion, self.linear1_m, self.linear2_m))
        return out_f, out_m


class TwoStreamEncoder(nn.Module):
    def __init__(self, layer: TwoStreamLayer, num_layers: int = 2):
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))
        self.attention_linear = nn.Linear(2 * layer.d_model, layer.d_model)

    def forward(self, frames, motion, mask=None):
        for layer in self.layers:
            frames, motion = layer(frames, motion, mask)
        return self.attention_linear(torch.cat([frames, motion], -1))


class MotionTransformer(nn.Module):
    """(frames, flows) normalised (B, T, 3, 224, 224) each -> (angle [rad], speed), each (B, T)."""

    def __init__(self):
        super().__init__()
        self.position_encoder = ResNet((2, 2, 2, 2), 1000)
        self.motion_encoder = ResNet((2, 2, 2, 2), 1000)
        self.position_embedder = nn.Linear(1000, 512)
        self.motion_embedder = nn.Linear(1000, 512)
        self.encoder_layer = TwoStreamLayer(512, 4, dropout=0.1)
        self.pos_encoder = _SinusoidTable(512)
        self.transformer_encoder = TwoStreamEncoder(self.encoder_layer, 2)
        self.reduce_combined = nn.Linear(512, 64)
        self.steering_predictor = nn.Linear(64, 1)
        self.speed_predictor = nn.Linear(64, 1)

    def forward(self, frames: torch.Tensor, flows: torch.Tensor):
        b, t = frames.shape[:2]
        f = F.relu(self.position_embedder(self.position_encoder(frames.flatten(0, 1))))
        m = F.relu(self.motion_embedder(self.motion_encoder(flows.flatten(0, 1))))
        f, m = f.reshape(b, t, -1).transpose(0, 1), m.reshape(b, t, -1).transpose(0, 1)
        mask = torch.triu(torch.full((t, t), float("-inf"), device=frames.device), diagonal=1)
        fused = F.relu(self.transformer_encoder(f, m, mask)).transpose(0, 1)
        reduced = F.relu(self.reduce_combined(fused))
        return self.steering_predictor(reduced).squeeze(-1), self.speed_predictor(reduced).squeeze(-1)


def _crop(frames, crop):
    """Rows ``top:H - bottom`` of a (N, H, W, 3) array or tensor; refuses a crop that leaves nothing."""
    top, bottom = crop
    h = frames.shape[1]
    if top + bottom >= h:
        raise ValueError(f"frames are {h} rows high; MotionTransformer's crop removes {top} + {bottom} rows "
                         "(use mt:...?crop=0,0 for frames that are already cropped)")
    return frames[:, top:h - bottom]


def optical_flow_images(frames: np.ndarray, crop=CROP_ROWS, size=INPUT_HW) -> np.ndarray:
    """uint8 (N, H, W, 3) RGB clip -> uint8 (N, 224, 224, 3) flow images (HSV-coded, as RGB)."""
    cropped = _crop(np.asarray(frames), crop)
    grey = [cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY) for f in cropped]
    out = np.empty((len(grey), *size, 3), np.uint8)
    hsv = np.zeros((*cropped.shape[1:3], 3), np.uint8)
    hsv[..., 1] = 255
    for i, cur in enumerate(grey):  # Farneback is one pair at a time; done once per clip
        flow = cv2.calcOpticalFlowFarneback(grey[max(i - 1, 0)], cur, None, 0.5, 3, 15, 3, 5, 1.2, 0)
        mag, ang = cv2.cartToPolar(flow[..., 0], flow[..., 1])
        hsv[..., 0] = ang * 180 / np.pi / 2
        hsv[..., 2] = cv2.normalize(mag, None, 0, 255, cv2.NORM_MINMAX)
        out[i] = cv2.resize(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), size[::-1], interpolation=cv2.INTER_LINEAR)
    return out


class MotionTransformerVictim(nn.Module):
    """MotionTransformer in the project's victim convention.

    ``(frames float (B, H, W, 3) RGB [0, 255], meas (B, k)) -> (B, 2)``: column 0 the predicted
    speed / 15 (the "acc" objective, as the authors attack speed), column 1 minus the angle [rad]
    (+ = right). In the ``input`` domain the frames are those of :meth:`prepare_frames`.
    ``meas[:, -1]`` is the frame's index into the flow table that :meth:`bind_clips` builds; the
    offline mode calls it once per run (``offline.bind_clips``).

    Example::

        victim = MotionTransformerVictim(untrained=True)
        (meas,) = victim.bind_clips([(frames, speeds)])   # flows computed once, index column added
        out = victim(torch.as_tensor(frames).float(), torch.as_tensor(meas))
    """

    def __init__(self, net: MotionTransformer | None = None, crop=CROP_ROWS, untrained: bool = False,
                 domain: str = "input"):
        super().__init__()
        if domain not in ("input", "frame"):
            raise ValueError(f"domain={domain!r}: expected input (the cropped 224x224 input) or frame")
        self.net = net if net is not None else MotionTransformer()
        self.crop = tuple(int(c) for c in crop)
        self.domain = domain
        self.frame_hw = None
        self.side_inputs = ("frame_index",)  # meas[:, -1], bound by offline.bind_clips
        self.untrained = untrained
        self._flows: torch.Tensor | None = None  # uint8 (M, 224, 224, 3), not part of the state dict
        self.register_buffer("_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def bind_clips(self, clips) -> list[np.ndarray]:
        """Compute the flow images of every clip ``(frames uint8 (N, H, W, 3), meas (N,) or (N, k))``;
        returns each clip's measurements with the global frame index appended as the last column."""
        flows, metas, offset = [], [], 0
        for frames, meas in clips:
            n = len(frames)
            flows.append(optical_flow_images(frames, self.crop))
            m = np.asarray(meas, np.float32).reshape(n, -1)
            metas.append(np.concatenate([m, np.arange(offset, offset + n, dtype=np.float32)[:, None]], 1))
            offset += n
        self._flows = torch.from_numpy(np.concatenate(flows)) if flows else None
        return metas

    def prepare_frames(self, frames: np.ndarray, mask=None):
        """In the ``input`` domain: the clip cropped and resized to the 224x224 uint8 input the
        attacks perturb (and its attack-surface mask the same way); in ``frame``: unchanged."""
        if self.domain == "frame":
            return frames, mask
        cropped = _crop(np.asarray(frames), self.crop)
        out = np.stack([cv2.resize(np.ascontiguousarray(f), INPUT_HW[::-1], interpolation=cv2.INTER_LINEAR)
                        for f in cropped])
        if mask is not None:  # (H, W) or (N, H, W)
            m = np.asarray(mask, np.uint8)
            m3 = _crop(m[None] if m.ndim == 2 else m, self.crop)
            m3 = np.stack([cv2.resize(x, INPUT_HW[::-1], interpolation=cv2.INTER_NEAREST) for x in m3])
            mask = m3[0] if m.ndim == 2 else m3
        return out, mask

    def _normalise(self, x01: torch.Tensor) -> torch.Tensor:
        return (x01 - self._mean) / self._std

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """float (B, H, W, 3) [0, 255] -> normalised (B, 3, 224, 224); differentiable."""
        if self.domain == "input":
            if tuple(frames.shape[1:3]) != INPUT_HW:
                raise ValueError(f"frames are {tuple(frames.shape[1:3])}; in the input domain MotionTransformer "
                                 "takes the 224x224 frames of prepare_frames (offline.bind_clips does it)")
            return self._normalise(frames.permute(0, 3, 1, 2) / 255.0)
        x = _crop(frames, self.crop).permute(0, 3, 1, 2) / 255.0
        x = F.interpolate(x, size=INPUT_HW, mode="bilinear", align_corners=False)
        return self._normalise(x)

    def forward_mt(self, frames: torch.Tensor, meas: torch.Tensor):
        """(angle [rad], speed) of each frame, each (B,)."""
        if self._flows is None:
            raise RuntimeError("MotionTransformerVictim: call bind_clips(...) first; the flow images of the "
                               "clip are an input of the model")
        idx = meas.reshape(frames.shape[0], -1)[:, -1].long()
        if idx.min() < 0 or idx.max() >= len(self._flows):
            raise IndexError(f"flow index {int(idx.max())} outside the {len(self._flows)} bound frames")
        flow = self._flows[idx.cpu()].to(frames.device).permute(0, 3, 1, 2).float() / 255.0
        angle, speed = self.net(self.preprocess(frames)[:, None], self._normalise(flow)[:, None])
        return angle[:, -1], speed[:, -1]

    def forward(self, frames, meas):
        angle, speed = self.forward_mt(frames, meas)
        return torch.stack([speed / SPEED_SCALE, -angle], 1)  # steering column: + = right


def load(spec: str, kind: str, rest: str) -> Victim:
    """``mt:CHECKPOINT[?crop=TOP,BOTTOM&domain=input|frame]`` or ``mt:random[?...]`` (untrained)."""

    path, options = split_options(spec, rest, ("crop", "domain"),
                                  hint="; expected crop=TOP,BOTTOM or domain=input|frame")
    crop = CROP_ROWS
    if "crop" in options:
        v = options["crop"]
        try:
            crop = tuple(int(t) for t in v.split(","))
        except ValueError:
            crop = ()
        if len(crop) != 2 or min(crop) < 0:
            raise VictimError(f"{spec}: crop={v!r}: expected two non-negative row counts, e.g. crop=65,25")
    domain = options.get("domain", "input")
    if domain not in ("input", "frame"):
        raise VictimError(f"{spec}: domain={domain!r}: expected input (the authors' cropped 224x224 input) or frame")
    where = f"perturbed in the {'224x224 input' if domain == 'input' else 'camera frame'}"
    if path == "random":
        torch.manual_seed(0)
        victim = MotionTransformerVictim(crop=crop, untrained=True, domain=domain)
        return Victim(victim.eval(), MT_UNITS, "mt-random",
                      f"MotionTransformer (UNTRAINED, random weights: numbers mean nothing; {where})", spec,
                      weights_fingerprint(victim))
    victim = MotionTransformerVictim(crop=crop, domain=domain)
    state = load_state(Path(path), "MotionTransformer")
    problem = state_dict_mismatch(victim.net, state)
    if problem:
        raise VictimError(f"{path}: not a MotionTransformer checkpoint: {problem}")
    victim.net.load_state_dict(state, strict=True)
    return Victim(victim.eval(), MT_UNITS, Path(path).stem, f"MotionTransformer {Path(path).name} ({where})", spec,
                  file_sha256(path))
