"""JPEG compression as a defence (Dziugaite et al., 2016; Das et al., 2017).

Distance: none (an input transform). Options: ``quality`` 1-100 (75), ``bpda`` identity | approx | none.
Shapes: frames (B, H, W, 3) float RGB levels in [0, 255] -> the same, integer levels.
Each frame is rounded to uint8 and round-tripped through libjpeg (OpenCV, 4:2:0 chroma, the integer
DCT, bit-identical on any CPU). The step has no gradient: attacks see the identity (BPDA, default), or,
with ``bpda=approx``, the gradient of :func:`differentiable_jpeg` (Shin & Song 2017: the same colour
transform, chroma subsampling, 8x8 DCT and quantisation tables, with rounding replaced by
``r + (x - r)**3``), or with ``bpda=none`` the zero gradient a naive attack would see. The forward is the
real JPEG in every case. Cost: about 0.1 ms per 64x128 frame (``approx`` adds a DCT pass on the backward).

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


#: the JPEG standard's quantisation tables (ITU-T T.81, Annex K), luminance and chrominance
_LUMA = [16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
         14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
         49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99]
_CHROMA = [17, 18, 24, 47] + [99] * 4 + [18, 21, 26, 66] + [99] * 4 + [24, 26, 56] + [99] * 5 + [47, 66] + [99] * 38


def quant_table(base: list[int], quality: int, device=None) -> torch.Tensor:
    """libjpeg's scaling of a standard table to ``quality`` (8 x 8, entries in [1, 255])."""
    scale = 5000 / quality if quality < 50 else 200 - 2 * quality
    t = torch.tensor(base, dtype=torch.float64, device=device).view(8, 8)
    return ((t * scale + 50) // 100).clamp(1, 255)


def _dct_matrix(device=None) -> torch.Tensor:
    k, n = torch.meshgrid(torch.arange(8.0, dtype=torch.float64, device=device),
                          torch.arange(8.0, dtype=torch.float64, device=device), indexing="ij")
    m = torch.cos((2 * n + 1) * k * torch.pi / 16) * torch.sqrt(torch.tensor(2 / 8, dtype=torch.float64))
    m[0] /= torch.sqrt(torch.tensor(2.0, dtype=torch.float64))
    return m


def differentiable_jpeg(frames: torch.Tensor, quality: int) -> torch.Tensor:
    """A differentiable JPEG round trip (B, H, W, 3) levels -> the same: YCbCr, 2x2 chroma averaging,
    8x8 DCT, quantisation with the cubic soft rounding, and back. Close to libjpeg (a few levels), used
    only for its gradient."""
    import torch.nn.functional as F

    b, h, w, _ = frames.shape
    x = frames.permute(0, 3, 1, 2).double()
    ph, pw = (-h) % 16, (-w) % 16
    x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    r, g, bl = x[:, 0], x[:, 1], x[:, 2]
    y = 0.299 * r + 0.587 * g + 0.114 * bl
    cb = -0.168736 * r - 0.331264 * g + 0.5 * bl + 128
    cr = 0.5 * r - 0.418688 * g - 0.081312 * bl + 128
    cb, cr = (F.avg_pool2d(c.unsqueeze(1), 2).squeeze(1) for c in (cb, cr))
    d = _dct_matrix(frames.device)

    def code(c, table):
        n, hh, ww = c.shape
        blocks = (c - 128).reshape(n, hh // 8, 8, ww // 8, 8).permute(0, 1, 3, 2, 4)
        coef = d @ blocks @ d.T / table
        rounded = coef.round()
        coef = (rounded + (coef - rounded) ** 3) * table
        return (d.T @ coef @ d).permute(0, 1, 3, 2, 4).reshape(n, hh, ww) + 128

    y = code(y, quant_table(_LUMA, quality, frames.device))
    cb, cr = (F.interpolate(code(c, quant_table(_CHROMA, quality, frames.device)).unsqueeze(1), scale_factor=2,
                            mode="bilinear", align_corners=False).squeeze(1) for c in (cb, cr))
    rgb = torch.stack([y + 1.402 * (cr - 128), y - 0.344136 * (cb - 128) - 0.714136 * (cr - 128),
                       y + 1.772 * (cb - 128)], 1)
    return rgb[:, :, :h, :w].clamp(0, 255).permute(0, 2, 3, 1).to(frames.dtype)


class Jpeg(Defence):
    name = "jpeg"
    OPTIONS = {"quality": Option(int, 75, 1, 100),
               "bpda": Option(str, "identity", choices=("identity", "approx", "none"))}

    @property
    def gradient(self) -> str:
        return {"identity": "bpda-identity", "approx": "bpda-approx", "none": "none"}[self.options["bpda"]]

    def short(self) -> str:
        return f"jpeg{self.options['quality']}" + {"identity": "", "approx": "-approx", "none": "-nobpda"}[
            self.options["bpda"]]

    def transform(self, frames):
        u8 = frames.detach().round().clamp(0, 255).to(torch.uint8).cpu().numpy()
        y = torch.from_numpy(jpeg_round_trip(u8, self.options["quality"])).to(frames.device)
        if self.options["bpda"] == "approx":  # the real JPEG forward, the approximation's backward
            soft = differentiable_jpeg(frames, self.options["quality"])
            return y.to(frames.dtype) + (soft - soft.detach())
        return bpda(frames, y, self.options["bpda"])


DEFENCE = Jpeg
