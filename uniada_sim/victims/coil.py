"""coiltraine's CILRS / CILR as victims (``cilrs:CHECKPOINT``, ``cilr:CHECKPOINT``, ``cilrs:random``).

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

from uniada_sim.metrics import Units
from uniada_sim.policies.models import ResNet, state_dict_mismatch
from uniada_sim.victims.spec import Victim, VictimError, load_state, split_options, weights_fingerprint
from uniada_sim.atomic import file_sha256

SPEED_FACTOR = 12.0
COIL_INPUT_HW = (88, 200)
#: 70 deg per steer unit; 46 km/h per throttle-brake unit (the authors' reporting scale); the SR
#: ladder is then the paper's 3.5 / 14 / 21 / 28 deg and 4.6 / 13.8 / 23.0 / 32.2 km/h
COIL_UNITS = Units(steer_deg=70.0, acc_scale=46.0, acc_unit="km/h",
                   note="CoIL: acceleration = (throttle - brake) x 46 km/h, the UniAda authors' reporting "
                        "scale, not a physical acceleration; steering = steer x 70 deg.")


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
        self.side_inputs = ("command",)  # meas[:, 1] when the clip has it (offline.Clip.measurements)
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


def load(spec: str, kind: str, rest: str) -> Victim:
    """``cilrs:CHECKPOINT[?colour=bgr|rgb&objectives=2|3]``, ``cilr:...`` or ``cilrs:random`` (untrained)."""

    where, options = split_options(spec, rest, ("colour", "objectives"),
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
        return Victim(model.eval(), COIL_UNITS, f"{kind}-random",
                      f"{kind.upper()} (UNTRAINED, random weights: numbers mean nothing; {mode})", spec,
                      weights_fingerprint(model))
    path = Path(where)
    state = load_state(path, f"coiltraine {kind.upper()}")
    problem = state_dict_mismatch(model, state)
    if problem:
        raise VictimError(f"{path}: not a coiltraine {kind.upper()} checkpoint: {problem}")
    model.load_state_dict(state, strict=True)
    return Victim(model.eval(), COIL_UNITS, path.stem, f"{kind.upper()} {path.name} ({mode})", spec,
                  file_sha256(path))
