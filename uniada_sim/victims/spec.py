"""The one victim type, and the helpers every victim loader shares.

A :class:`Victim` is what every command attacks: a differentiable module in the project's
convention plus what the reports and the closed loop need to know about it. The module maps

    frames float (B, H, W, 3) RGB pixel levels in [0, 255], meas (B,) or (B, k)  ->  (B, >= 2)

with column 0 the acceleration-like output and column 1 the steering, both normalised to
[-1, 1] (+1 = full throttle, +1 = full right); ``meas[:, 0]`` is the speed in m/s. In the closed
loop those two columns are the executed action, scaled by the scenario's ranges.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

from uniada_sim.metrics import Units
from uniada_sim.errors import UserError


class VictimError(ValueError, UserError):
    """A victim spec, checkpoint or agent folder is missing, malformed or does not match its architecture."""


@dataclass
class Victim:
    """A model to attack, offline or in the closed loop.

    ``spec`` reloads it (``load_victim(victim.spec)``; closed-loop workers do that);
    ``fingerprint`` is the SHA-256 of its weights (an artifact records it, and is injected only into
    the victim it was made for); ``frame_shape`` (H, W, 3) is the camera frame it takes, or ``None``
    for a model that resizes any frame; ``precision`` the arithmetic of its forward (``precision.py``);
    ``scenario`` is the scenario it was trained for (agents), the
    closed-loop default; ``config`` the agent folder's config.json (its teacher drives the expert
    condition) or ``{}``; ``reusable``: its forward keeps no state between calls, so a closed-loop
    worker may keep one copy across episodes (``False`` reloads it for every episode).
    """
    model: "torch.nn.Module"
    units: Units
    name: str
    label: str
    spec: str
    fingerprint: str
    frame_shape: tuple[int, int, int] | None = None
    scenario: str | None = None
    config: dict[str, Any] = field(default_factory=dict)
    folder: Path | None = None
    reusable: bool = True
    #: the arithmetic of ``model``'s forward: ``float64`` (wrapped by ``load_victim``, the same on any CPU) or
    #: ``float32`` (the module as loaded; exact only on the same CPU and thread count)
    precision: str = "float32"
    #: the defences in front of the module, as spec terms (``jpeg?quality=75&bpda=identity``; ``defences/``)
    defences: tuple[str, ...] = ()
    #: how attacks get gradients through them: "" (no defence), "exact", "bpda-identity", "eot", "none" (broken)
    defence_gradient: str = ""

    @property
    def outputs(self) -> tuple[str, ...]:
        """The objectives the model gives: ("steer", "acc") for most, one of them for a single-objective model
        (its module's ``outputs``); attacks and reports use only these."""
        return tuple(getattr(self.model, "outputs", ("steer", "acc")))

    def check_frames(self, shape, where: str) -> None:
        """Refuse frames of another shape than the victim takes (one line naming both)."""
        if self.frame_shape is not None and tuple(shape) != tuple(self.frame_shape):
            raise VictimError(f"victim {self.name!r} takes frames {tuple(self.frame_shape)} (H, W, C); "
                              f"{where} gives {tuple(shape)}")

    def probe(self, frames, speeds, where: str) -> None:
        """One forward pass on the first frame before any long work: a victim that cannot take these
        frames (a TorchScript model with other input sizes or outputs) is a one-line error, not a crash later."""
        import torch

        hw = getattr(self.model, "frame_hw", None)
        if hw is not None and tuple(frames.shape[1:3]) != tuple(hw):
            raise VictimError(f"{where}: frames are {tuple(frames.shape[1:3])} (H, W) but {self.label} expects "
                              f"{tuple(hw)}")
        try:
            with torch.no_grad():
                out = self.model(torch.as_tensor(frames[:1]).float(), torch.as_tensor(speeds[:1]))
        except (RuntimeError, IndexError, ValueError, TypeError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise VictimError(f"{self.label} fails on {where} (frames {tuple(frames.shape[1:])}): {first}") from None
        if out.ndim != 2 or out.shape[1] < 2:
            raise VictimError(f"{self.label} gives outputs of shape {tuple(out.shape)}: expected (N, 2) "
                              "(acceleration-like, steering); map its columns with ?steer_index=&acc_index=")

    def act(self, frames, speeds) -> "torch.Tensor":
        """Normalised (acc, steer) of a batch of float frames (B, H, W, 3) and speeds (B,) [m/s]."""
        import torch

        with torch.no_grad():
            return self.model(torch.as_tensor(frames, dtype=torch.float32),
                              torch.as_tensor(speeds, dtype=torch.float32))[:, :2]


def split_options(spec: str, rest: str, allowed, hint: str = "") -> tuple[str, dict[str, str]]:
    """``PATH?k=v&k2=v2`` -> (PATH, {k: v}); an option outside ``allowed`` is refused."""
    path, _, query = rest.partition("?")
    options = {}
    for item in filter(None, query.split("&")):
        k, _, v = item.partition("=")
        if k not in allowed:
            raise VictimError(f"{spec}: unknown option {k!r}" + (hint or f"; expected one of {sorted(allowed)}"))
        if k in options:
            raise VictimError(f"{spec}: option {k!r} given twice; give each option once")
        options[k] = v
    return path, options


def parse_hw(spec: str, key: str, text: str) -> tuple[int, int]:
    """``66x200`` -> (66, 200), both >= 8, or a one-line error naming the option."""
    try:
        hw = tuple(int(t) for t in text.split("x"))
    except ValueError:
        hw = ()
    if len(hw) != 2 or min(hw) < 8:
        raise VictimError(f"{spec}: option {key}={text!r}: expected HxW with both >= 8, e.g. 66x200")
    return hw


def load_state(path: Path, what: str) -> dict:
    """A state dict from ``path`` (bare, or under 'state_dict' / 'model_state_dict'), never unpickled."""
    import torch

    if not path.is_file():
        raise VictimError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # unpickling is refused for anything but tensors and containers
        raise VictimError(f"{path}: cannot load with weights_only=True: {err}") from None
    if isinstance(ckpt, dict):
        for key in ("state_dict", "model_state_dict"):
            if isinstance(ckpt.get(key), dict):
                ckpt = ckpt[key]
                break
    if not isinstance(ckpt, dict) or not all(isinstance(v, torch.Tensor) for v in ckpt.values()):
        raise VictimError(f"{path}: expected a {what} state dict (or a dict holding 'state_dict')")
    return {k.removeprefix("module."): v for k, v in ckpt.items()}


def weights_fingerprint(model) -> str:
    """SHA-256 of a module's state (names, shapes and bytes), for weights that are in no file (untrained
    ``:random`` victims, seeded)."""
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(f"{name}{tuple(t.shape)}{t.dtype}".encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
