"""Any TorchScript module as a victim (``torchscript:PATH?opts``), offline and in the closed loop.

Options (all optional): ``steer_index`` / ``acc_index`` (output columns; ``acc_index=none`` for a
steering-only model), ``steer_scale`` / ``acc_scale`` (divide the outputs into [-1, 1]),
``pixel_scale`` (1/255 by default: the module takes [0, 1] images), ``speed_scale`` (multiplies the
speed [m/s] given as a second input; ``none`` by default: image-only), ``input_hw=HxW`` (resize
frames before the module), ``channels_last=1`` (the module takes (B, H, W, 3)) and ``frame=HxW``
(the camera frame it takes; without it any frame size is accepted). Gradients flow through the
module, so every white-box attack applies.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from uniada_sim.metrics import Units
from uniada_sim.victims.spec import Victim, VictimError, parse_hw, split_options
from uniada_sim.atomic import file_sha256

OPTIONS = ("steer_index", "acc_index", "steer_scale", "acc_scale", "pixel_scale", "speed_scale", "input_hw",
           "channels_last", "frame")


class TorchScriptVictim(nn.Module):
    """Any TorchScript model plus an output mapping into (acceleration-like, steering).

    ``steer_index`` / ``acc_index``: output columns; ``steer_scale`` and ``acc_scale`` divide them into
    [-1, 1] (for example a model giving radians with a +/-0.5 rad range: steer_scale 0.5).
    ``input_hw`` resizes frames; ``pixel_scale`` multiplies pixels (1/255 for [0, 1] models);
    ``speed_scale`` multiplies the speed input, or ``None`` for image-only models.
    """

    def __init__(self, path: str | Path, steer_index: int | None = 0, acc_index: int | None = 1, steer_scale: float = 1.0,
                 acc_scale: float = 1.0, input_hw=None, pixel_scale: float = 1 / 255, speed_scale: float | None = None,
                 channels_first: bool = True):
        super().__init__()
        try:
            self.inner = torch.jit.load(str(path), map_location="cpu")
        except (RuntimeError, ValueError, OSError) as err:
            raise VictimError(f"{path}: not a TorchScript archive: {err}") from None
        self.frame_hw = None
        if steer_index is None and acc_index is None:
            raise VictimError(f"{path}: steer_index=none and acc_index=none: the model must give one of the two")
        self.steer_index, self.acc_index = steer_index, acc_index
        #: the objectives this model gives: a steer-only (acc_index=none) or acceleration-only (steer_index=none)
        #: model is attacked and reported on its one output; the missing column is 0 and never measured
        self.outputs = tuple(o for o, i in (("steer", steer_index), ("acc", acc_index)) if i is not None)
        self.steer_scale, self.acc_scale = steer_scale, acc_scale
        self.input_hw, self.pixel_scale, self.speed_scale = input_hw, pixel_scale, speed_scale
        self.channels_first = channels_first

    def forward(self, frames, meas):
        x = frames * self.pixel_scale
        x = x.permute(0, 3, 1, 2)
        if self.input_hw is not None:
            x = F.interpolate(x, size=tuple(self.input_hw), mode="bilinear", align_corners=False)
        if not self.channels_first:
            x = x.permute(0, 2, 3, 1)
        if self.speed_scale is None:
            out = self.inner(x)
        else:
            out = self.inner(x, meas.reshape(frames.shape[0], -1)[:, :1] * self.speed_scale)
        if isinstance(out, (tuple, list)):
            out = torch.cat([o.reshape(o.shape[0], -1) for o in out], 1)
        zero = out[:, 0] * 0
        steer = out[:, self.steer_index] / self.steer_scale if self.steer_index is not None else zero
        acc = out[:, self.acc_index] / self.acc_scale if self.acc_index is not None else zero
        return torch.stack([acc, steer], 1)


def load(spec: str, kind: str, rest: str) -> Victim:
    path, options = split_options(spec, rest, OPTIONS)
    kw, frame = {}, None
    for k, v in options.items():
        try:
            if k in ("steer_index", "acc_index"):
                kw[k] = None if v == "none" else int(v)
                if kw[k] is not None and kw[k] < 0:
                    raise ValueError
            elif k in ("steer_scale", "acc_scale", "pixel_scale"):
                kw[k] = float(v)
                if not (kw[k] > 0 and kw[k] < float("inf")):
                    raise ValueError
            elif k == "speed_scale":
                kw[k] = None if v == "none" else float(v)
            elif k == "channels_last":
                if v not in ("0", "1"):
                    raise ValueError
                kw["channels_first"] = v == "0"
            elif k == "input_hw":
                kw[k] = parse_hw(spec, k, v)
            else:  # frame
                frame = (*parse_hw(spec, k, v), 3)
        except VictimError:
            raise
        except ValueError:
            want = {"steer_index": "a column index >= 0 or none", "acc_index": "a column index >= 0 or none",
                    "speed_scale": "a number or none", "channels_last": "0 or 1"}
            raise VictimError(f"{spec}: option {k}={v!r}: expected {want.get(k, 'a finite number > 0')}") from None
    if not Path(path).is_file():
        raise VictimError(f"{spec}: no such file {path!r}")
    model = TorchScriptVictim(path, **kw)
    units = Units(steer_deg=float(kw.get("steer_scale", 1.0)) * 57.29578, acc_scale=1.0, acc_unit="model units")
    return Victim(model.eval(), units, Path(path).stem, f"TorchScript {Path(path).name}", spec, file_sha256(path),
                  frame_shape=frame, reusable=False)  # user code: its forward may keep state between calls
