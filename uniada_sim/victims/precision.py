"""Victims computed in float64 so that a seed drives the same trajectory on any CPU.

torch picks its float32 kernels by CPU (``ATEN_CPU_CAPABILITY``, oneDNN, the BLAS) and by thread
count; their sums round differently in the last bit, and a closed loop amplifies that bit into
another trajectory (812.2 m against 816.8 m for the same seed). :class:`Float64Forward` runs the
victim's own module in float64 and rounds its outputs (and the gradients it passes back to the
frame) to float32: two float64 results that differ by a few float64 ulps round to the same float32
unless they straddle a float32 rounding boundary, which for outputs of order 0.1 happens about once in
10⁸ outputs. Measured on this project's victims (``benchmarks/reproducibility.py``): rows identical
across ``ATEN_CPU_CAPABILITY`` default / avx2, oneDNN on / off and 1 / 2 threads.

The precision is ``float64`` on the CPU unless ``UNIADA_SIM_PRECISION=float32`` asks for the
victim's own float32 (faster for large models; rows are then exact only on the same CPU and thread
count). On a GPU the victim stays float32 unless ``float64`` is asked for.

>>> import torch
>>> m = Float64Forward(torch.nn.Linear(3, 2))
>>> m(torch.ones(1, 3)).dtype, next(m.inner.parameters()).dtype
(torch.float32, torch.float64)
"""
from __future__ import annotations

import os

import torch
from torch import nn

from uniada_sim.errors import UserError

PRECISIONS = ("float64", "float32")
ENV_VAR = "UNIADA_SIM_PRECISION"


class PrecisionError(ValueError, UserError):
    """``UNIADA_SIM_PRECISION`` names no known precision."""


def requested_precision(device: str = "cpu") -> str:
    """The precision ``UNIADA_SIM_PRECISION`` asks for, else ``float64`` on the CPU and ``float32`` elsewhere."""
    value = os.environ.get(ENV_VAR, "").strip()
    if not value:
        return "float64" if str(device).split(":")[0].strip().lower() == "cpu" else "float32"
    if value not in PRECISIONS:
        raise PrecisionError(f"{ENV_VAR}={value!r}: expected one of {', '.join(PRECISIONS)}")
    return value


class Float64Forward(nn.Module):
    """``inner`` in float64 behind a float32 interface: inputs are cast up, outputs rounded to float32.

    Attributes the callers read from a victim's module (``frame_hw``, ``crop``, …) are those of
    ``inner``; gradients with respect to the float32 inputs flow through both casts."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner.double()
        self.training = inner.training  # the wrapper reports the mode of what it wraps

    def forward(self, *args):
        return self.inner(*(a.double() if torch.is_tensor(a) and a.is_floating_point() else a
                            for a in args)).float()

    def __getattr__(self, name):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(super().__getattr__("inner"), name)
