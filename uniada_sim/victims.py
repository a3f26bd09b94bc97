"""Victims for offline replay: coiltraine's CILRS / CILR, MotionTransformer (``motion_transformer.py``)
and any TorchScript model.

Every victim is a module ``(frames float (B, H, W, 3) RGB in [0, 255], meas (B,) or (B, 2)) -> (B, 2)``
in the project's convention (column 0 acceleration-like, column 1 steering, both normalised to
[-1, 1]), so the attack library and the metrics apply unchanged. ``meas[:, 0]`` is the speed in m/s,
``meas[:, 1]`` (optional) the CARLA high-level command (2 follow, 3 left, 4 right, 5 straight).

CILRS / CILR follow coiltraine's ``CoILICRA`` model with the CILRS configuration (module names
``perception`` (ResNet34, fc -> 512), ``measurements``, ``join``, ``speed_branch``,
``branches.branched_modules.<k>``, each fully connected block as ``layers.<i>.0``), so a
coiltraine checkpoint — a ``.pth`` dict holding ``state_dict`` — loads with ``weights_only=True``
and strict key checking. Preprocessing as coiltraine: frames resized to 88x200, channels in
**BGR order** (coiltraine and the UniAda authors read frames with ``cv2.imread`` and never convert,
so its checkpoints were trained on BGR; ``?colour=rgb`` feeds RGB instead), scaled to [0, 1],
speed divided by 12 (``SPEED_FACTOR``), the branch chosen by the command.
Outputs: steer [-1, 1] (x70 = degrees in the UniAda authors' reporting) and
acceleration-like ``throttle - brake`` in [-1, 1] (x46 = km/h in their reporting), see
:data:`COIL_UNITS`. With ``?objectives=3`` (the authors' three-objective mode) the model also
returns throttle and brake as columns 2 and 3 and names them as its ``attack_objectives``, so
UniAda attacks (steer, throttle, brake) with directions (+1, +1, -1) and equal initial weights 1/3.
CILR is the same network without the speed-prediction head.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .metrics import Units
from .models import ResNet, state_dict_mismatch

SPEED_FACTOR = 12.0
COIL_INPUT_HW = (88, 200)
#: 70 deg per steer unit; 46 km/h per throttle-brake unit (the authors' reporting scale); the SR
#: ladder is then the paper's 3.5 / 14 / 21 / 28 deg and 4.6 / 13.8 / 23.0 / 32.2 km/h
COIL_UNITS = Units(steer_deg=70.0, acc_scale=46.0, acc_unit="km/h",
                   note="CoIL: acceleration = (throttle - brake) x 46 km/h, the UniAda authors' reporting "
                        "scale, not a physical acceleration; steering = steer x 70 deg.")


class VictimError(ValueError):
    """A victim checkpoint or model spec is missing, malformed or does not match its architecture."""


class _FC(nn.Module):
    """coiltraine's FC block: Linear + Dropout (+ ReLU except after the last layer of an end block)."""

    def __init__(self, neurons, dropouts, end_layer):
        super().__init__()
        layers = []
        for i in range(len(neurons) - 1):
            parts = [nn.Linear(neurons[i], neurons[i + 1]), nn.Dropout(dropouts[i])]
            if not (end_layer and i == len(neurons) - 2):
                parts.append(nn.ReLU(inplace=True))
            layers.append(nn.Sequential(*parts))
        self.layers = nn.Sequential(*layers)

    def forward(self, x):
        return self.layers(x)


class _Join(nn.Module):
    def __init__(self, after_process):
        super().__init__()
        self.after_process = after_process

    def forward(self, x, m):
        return self.after_process(torch.cat((x, m), 1))


class _Branching(nn.Module):
    def __init__(self, modules):
        super().__init__()
        self.branched_modules = nn.ModuleList(modules)

    def forward(self, x):
        return [b(x) for b in self.branched_modules]


class CoILModel(nn.Module):
    """CILRS (``speed_head=True``) or CILR, with coiltraine's module names; see the module docstring."""

    def __init__(self, speed_head: bool = True, default_command: int = 2, untrained: bool = False,
                 colour: str = "bgr", objectives: int = 2):
        super().__init__()
        if colour not in ("bgr", "rgb"):
            raise VictimError(f"colour={colour!r}: expected bgr (coiltraine's order) or rgb")
        if objectives not in (2, 3):
            raise VictimError(f"objectives={objectives!r}: expected 2 (steer, throttle - brake) or 3 "
                              "(steer, throttle, brake)")
        self.frame_hw = None  # any frame size: resized to 88x200 inside
        self.default_command = default_command
        self.untrained = untrained
        self.colour, self.n_objectives = colour, objectives
        if objectives == 3:
            self.attack_objectives = ("steer", "throttle", "brake")
        self.perception = ResNet((3, 4, 6, 3), 512, pool=nn.AvgPool2d(2), fc_in=1536)  # coiltraine ResNet34
        self.measurements = _FC([1, 128, 128], [0.0, 0.0], False)
        self.join = _Join(_FC([640, 512], [0.0], False))
        if speed_head:
            self.speed_branch = _FC([512, 256, 256, 1], [0.0, 0.0, 0.0], True)
        self.branches = _Branching([_FC([512, 256, 256, 3], [0.0, 0.0, 0.0], True) for _ in range(4)])

    def forward_coil(self, frames: torch.Tensor, meas: torch.Tensor):
        """(steer, throttle, brake) of the selected branch, and the predicted speed [m/s] (or None)."""
        if self.colour == "bgr":  # frames arrive RGB; coiltraine's networks were trained on cv2's BGR
            frames = frames.flip(-1)
        x = frames.permute(0, 3, 1, 2) / 255.0
        if tuple(x.shape[-2:]) != COIL_INPUT_HW:
            x = F.interpolate(x, size=COIL_INPUT_HW, mode="bilinear", align_corners=False)
        meas = meas.reshape(frames.shape[0], -1)
        speed = meas[:, :1] / SPEED_FACTOR
        cmd = meas[:, 1].long() if meas.shape[1] > 1 else torch.full((frames.shape[0],), self.default_command)
        idx = (cmd - 2).clamp(0, 3)
        f = self.perception(x)
        j = self.join(f, self.measurements(speed))
        outs = torch.stack(self.branches(j), 1)                      # (B, 4, 3)
        sel = outs[torch.arange(outs.shape[0]), idx]
        pred_speed = self.speed_branch(f).squeeze(1) * SPEED_FACTOR if hasattr(self, "speed_branch") else None
        return sel, pred_speed

    def forward(self, frames, meas):
        sel, _ = self.forward_coil(frames, meas)
        steer, throttle, brake = sel[:, 0], sel[:, 1], sel[:, 2]
        cols = [(throttle - brake).clamp(-1, 1), steer.clamp(-1, 1)]
        if self.n_objectives == 3:
            cols += [throttle, brake]
        return torch.stack(cols, 1)


class TorchScriptVictim(nn.Module):
    """Any TorchScript model plus an output mapping into (acceleration-like, steering).

    ``steer_index`` / ``acc_index``: output columns; ``steer_scale`` and ``acc_scale`` divide them into
    [-1, 1] (for example a model giving radians with a +/-0.5 rad range: steer_scale 0.5).
    ``input_hw`` resizes frames; ``pixel_scale`` multiplies pixels (1/255 for [0, 1] models);
    ``speed_scale`` multiplies the speed input, or ``None`` for image-only models.
    """

    def __init__(self, path: str | Path, steer_index: int = 0, acc_index: int | None = 1, steer_scale: float = 1.0,
                 acc_scale: float = 1.0, input_hw=None, pixel_scale: float = 1 / 255, speed_scale: float | None = None,
                 channels_first: bool = True):
        super().__init__()
        try:
            self.inner = torch.jit.load(str(path), map_location="cpu")
        except (RuntimeError, ValueError, OSError) as err:
            raise VictimError(f"{path}: not a TorchScript archive: {err}") from None
        self.frame_hw = None
        self.steer_index, self.acc_index = steer_index, acc_index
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
        steer = out[:, self.steer_index] / self.steer_scale
        acc = out[:, self.acc_index] / self.acc_scale if self.acc_index is not None else torch.zeros_like(steer)
        return torch.stack([acc, steer], 1)


def load_victim(spec: str) -> tuple[nn.Module, Units, str]:
    """``cilrs:CHECKPOINT`` | ``cilr:CHECKPOINT`` | ``cilrs:random`` | ``mt:CHECKPOINT`` | ``mt:random``
    | ``torchscript:PATH[?k=v&...]``.

    Returns (model in eval mode, units for reporting, a label; untrained models say so).
    """
    kind, _, rest = spec.partition(":")
    if kind in ("cilrs", "cilr"):
        where, options = _split_options(spec, rest, ("colour", "objectives"),
                                        hint="; expected colour=bgr|rgb, objectives=2|3")
        if where == "random":
            torch.manual_seed(0)
        if options.get("objectives", "2") not in ("2", "3"):
            raise VictimError(f"{spec}: option objectives={options['objectives']!r}: expected 2 or 3")
        try:
            kw = {"colour": options.get("colour", "bgr"), "objectives": int(options.get("objectives", 2))}
            model = CoILModel(speed_head=kind == "cilrs", untrained=where == "random", **kw)
        except (VictimError, ValueError) as err:
            raise VictimError(f"{spec}: {err}") from None
        mode = f"{kw['colour'].upper()} input, {kw['objectives']} objectives"
        if where == "random":
            return model.eval(), COIL_UNITS, f"{kind.upper()} (UNTRAINED, random weights: numbers mean nothing; {mode})"
        path = Path(where)
        state = _load_state(path, f"coiltraine {kind.upper()}")
        problem = state_dict_mismatch(model, state)
        if problem:
            raise VictimError(f"{path}: not a coiltraine {kind.upper()} checkpoint: {problem}")
        model.load_state_dict(state, strict=True)
        return model.eval(), COIL_UNITS, f"{kind.upper()} {path.name} ({mode})"
    if kind == "mt":
        return _load_motion_transformer(spec, rest)
    if kind == "torchscript":
        path, options = _split_options(spec, rest, ("steer_index", "acc_index", "steer_scale", "acc_scale",
                                                     "pixel_scale", "speed_scale", "input_hw"))
        kw = {}
        for k, v in options.items():
            try:
                if k in ("steer_index", "acc_index"):
                    kw[k] = None if v == "none" and k == "acc_index" else int(v)
                    if kw[k] is not None and kw[k] < 0:
                        raise ValueError
                elif k in ("steer_scale", "acc_scale", "pixel_scale"):
                    kw[k] = float(v)
                    if not (kw[k] > 0 and kw[k] < float("inf")):
                        raise ValueError
                elif k == "speed_scale":
                    kw[k] = None if v == "none" else float(v)
                else:  # input_hw
                    kw[k] = tuple(int(t) for t in v.split("x"))
                    if len(kw[k]) != 2 or min(kw[k]) < 8:
                        raise ValueError
            except ValueError:
                want = {"steer_index": "a column index >= 0", "acc_index": "a column index >= 0 or none",
                        "input_hw": "HxW with both >= 8, e.g. 66x200", "speed_scale": "a number or none"}
                raise VictimError(f"{spec}: option {k}={v!r}: expected {want.get(k, 'a finite number > 0')}") from None
        model = TorchScriptVictim(path, **kw)
        return model.eval(), Units(steer_deg=float(kw.get("steer_scale", 1.0)) * 57.29578, acc_scale=1.0,
                                   acc_unit="model units"), \
            f"TorchScript {Path(path).name}"
    raise VictimError(f"model {spec!r}: expected cilrs:CHECKPOINT, cilr:CHECKPOINT, cilrs:random, "
                      "mt:CHECKPOINT, mt:random or torchscript:PATH")


def _split_options(spec: str, rest: str, allowed, hint: str = "") -> tuple[str, dict[str, str]]:
    """``PATH?k=v&k2=v2`` -> (PATH, {k: v}); an option outside ``allowed`` is refused."""
    path, _, query = rest.partition("?")
    options = {}
    for item in filter(None, query.split("&")):
        k, _, v = item.partition("=")
        if k not in allowed:
            raise VictimError(f"{spec}: unknown option {k!r}{hint}")
        options[k] = v
    return path, options


def _load_state(path: Path, what: str) -> dict:
    """A state dict from ``path`` (bare, or under 'state_dict' / 'model_state_dict'), never unpickled."""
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


def _load_motion_transformer(spec: str, rest: str):
    """``mt:CHECKPOINT[?crop=TOP,BOTTOM&domain=input|frame]`` or ``mt:random[?...]``."""
    from .motion_transformer import CROP_ROWS, MT_UNITS, MotionTransformerVictim

    path, options = _split_options(spec, rest, ("crop", "domain"),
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
        return victim.eval(), MT_UNITS, f"MotionTransformer (UNTRAINED, random weights: numbers mean nothing; {where})"
    victim = MotionTransformerVictim(crop=crop, domain=domain)
    state = _load_state(Path(path), "MotionTransformer")
    problem = state_dict_mismatch(victim.net, state)
    if problem:
        raise VictimError(f"{path}: not a MotionTransformer checkpoint: {problem}")
    victim.net.load_state_dict(state, strict=True)
    return victim.eval(), MT_UNITS, f"MotionTransformer {Path(path).name} ({where})"
