"""JPEG compression as a defence (Dziugaite et al., 2016; Das et al., 2017).

Distance: none (an input transform). Options: ``quality`` 1-100 (75), ``bpda`` identity | none.
Shapes: frames (B, H, W, 3) float RGB levels in [0, 255] -> the same, integer levels.
Each frame is rounded to uint8 and round-tripped through libjpeg (OpenCV, 4:2:0 chroma, the integer
DCT, bit-identical on any CPU). The step has no gradient: attacks see the identity (BPDA) unless
``bpda=none`` asks for the zero gradient a naive attack would see. Cost: about 0.1 ms per 64x128 frame.

>>> import torch
>>> d = DEFENCE(quality=75, bpda="identity")
>>> x = torch.full((1, 16, 16, 3), 100.0, requires_grad=True)
>>> y = d.transform(x); y.shape, float(y.detach().max() - y.detach().min()) <= 1
(torch.Size([1, 16, 16, 3]), True)
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from uniada_sim.defences.base import Defence, bpda
from uniada_sim.defences.options import Option


def jpeg_round_trip(frames: np.ndarray, quality: int) -> np.ndarray:
    """(B, H, W, 3) uint8 RGB -> the same after JPEG encoding at ``quality`` and decoding."""
    out = np.empty_like(frames)
    for i, f in enumerate(frames):
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(f[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise RuntimeError("OpenCV could not JPEG-encode a frame")
        out[i] = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return out


class Jpeg(Defence):
    name = "jpeg"
    OPTIONS = {"quality": Option(int, 75, 1, 100), "bpda": Option(str, "identity", choices=("identity", "none"))}

    @property
    def gradient(self) -> str:
        return "bpda-identity" if self.options["bpda"] == "identity" else "none"

    def short(self) -> str:
        return f"jpeg{self.options['quality']}" + ("-nobpda" if self.options["bpda"] == "none" else "")

    def transform(self, frames):
        u8 = frames.detach().round().clamp(0, 255).to(torch.uint8).cpu().numpy()
        y = torch.from_numpy(jpeg_round_trip(u8, self.options["quality"])).to(frames.device)
        return bpda(frames, y, self.options["bpda"])


DEFENCE = Jpeg
