"""A Stable-Baselines3 policy as a victim: ``sb3:MODEL.zip`` (optional extra: ``pip install -e '.[sb3]'``).

The zip that ``model.save()`` writes is read **without unpickling**: its ``data`` entry is JSON in which
SB3 pickles the spaces and the policy class but also writes them out readably; the policy class
(a class of the ``stable_baselines3`` package only), the observation space and the plain-JSON
``policy_kwargs`` are rebuilt from that readable part, and ``policy.pth`` is loaded with
``weights_only=True`` and strict key checking. A policy whose ``policy_kwargs`` hold Python objects
(an activation function, a custom extractor) cannot be rebuilt that way and is refused with a line
that says so.

Observations: a Dict with ``image`` (channel-first (3, H, W) uint8, as SB3's ``VecTransposeImage``
gives it, or channel-last) and optionally ``speed`` (1,) [m/s], as ``uniada_sim/<scenario>-v0``
has them; or a bare image Box. The policy's deterministic action (``_predict(..., deterministic=True)``:
the Gaussian mean for PPO / A2C, the squashed mean for SAC, the actor for TD3) is differentiable,
clipped to [-1, 1]; columns ``acc_index`` (default 0) and ``steer_index`` (default 1) map it to
(acceleration, steering), the camera envs' action order.
"""
from __future__ import annotations

import importlib
import json
import re
import zipfile
from pathlib import Path

import torch
from torch import nn
import numpy as np

from uniada_sim.metrics import Units
from uniada_sim.victims.spec import Victim, VictimError, split_options
from uniada_sim.atomic import file_sha256

_BOX = re.compile(r"Box\(([^,]+), ([^,]+), \(([\d, ]+)\), (\w+)\)")


def _box(text: str, where: str):
    from gymnasium import spaces

    m = _BOX.fullmatch(text.strip())
    if not m:
        raise VictimError(f"{where}: cannot read the space {text!r} (expected Box(low, high, shape, dtype))")
    shape = tuple(int(t) for t in m.group(3).replace(" ", "").split(",") if t)
    return spaces.Box(float(m.group(1)), float(m.group(2)), shape, np.dtype(m.group(4)))


class SB3Victim(nn.Module):
    """An SB3 policy in the project's convention (frames (B, H, W, 3) [0, 255], meas) -> (B, 2) (acc, steer)."""

    def __init__(self, policy, image_key: str | None, speed_key: str | None, channels_first: bool,
                 acc_index: int = 0, steer_index: int = 1):
        super().__init__()
        self.policy = policy
        self.image_key, self.speed_key, self.channels_first = image_key, speed_key, channels_first
        self.acc_index, self.steer_index = acc_index, steer_index

    def forward(self, frames, meas):
        image = frames.permute(0, 3, 1, 2) if self.channels_first else frames
        if self.image_key is None:
            obs = image
        else:
            obs = {self.image_key: image}
            if self.speed_key is not None:
                obs[self.speed_key] = meas.reshape(frames.shape[0], -1)[:, :1]
        action = self.policy._predict(obs, deterministic=True).clamp(-1, 1)
        return torch.stack([action[:, self.acc_index], action[:, self.steer_index]], 1)


def load(spec: str, kind: str, rest: str) -> Victim:
    path, options = split_options(spec, rest, ("acc_index", "steer_index"))
    where = Path(path)
    try:
        importlib.import_module("stable_baselines3")
    except ImportError:
        raise VictimError(f"{spec}: needs Stable-Baselines3: pip install -e '.[sb3]'") from None
    if not where.is_file():
        raise VictimError(f"{spec}: no such file {path!r}")
    data, state = _read_zip(where)
    cls, kwargs = _policy_class(where, data)
    obs_space, image_key, speed_key, channels_first, frame = _observation_space(where, data.get("observation_space", {}))
    action_space, idx = _action_columns(spec, where, data.get("action_space", {}), options)
    try:
        policy = cls(obs_space, action_space, lambda _: 0.0, **kwargs)
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except (TypeError, ValueError, RuntimeError) as err:
        first = str(err).strip().splitlines()[0]
        raise VictimError(f"{where}: weights do not fit {cls.__name__} on {obs_space}: {first}") from None
    if missing or unexpected:
        raise VictimError(f"{where}: weights do not fit {cls.__name__}: missing {list(missing)[:3]}, "
                          f"unexpected {list(unexpected)[:3]}")
    policy.set_training_mode(False)
    model = SB3Victim(policy, image_key, speed_key, channels_first, **idx)
    return Victim(model.eval(), Units(), where.stem, f"Stable-Baselines3 {cls.__name__} {where.name}", spec,
                  file_sha256(where), frame_shape=frame)


def _read_zip(where: Path) -> tuple[dict, dict]:
    """The model zip's ``data`` (JSON) and ``policy.pth`` (tensors only: never unpickled)."""
    try:
        with zipfile.ZipFile(where) as z:
            data = json.loads(z.read("data"))
            with z.open("policy.pth") as fh:
                state = torch.load(fh, map_location="cpu", weights_only=True)
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as err:
        raise VictimError(f"{where}: not a Stable-Baselines3 model zip (data + policy.pth): {err}") from None
    except Exception as err:  # torch refuses anything but tensors
        raise VictimError(f"{where}: policy.pth cannot be loaded with weights_only=True: {err}") from None
    return data, state


def _policy_class(where: Path, data: dict):
    """The stable_baselines3 policy class the zip names, and its plain-JSON keyword arguments."""
    pc = data.get("policy_class", {})
    m = re.match(r"<function (\w+)\.__init__", str(pc.get("__init__", "")))
    module = str(pc.get("__module__", ""))
    if not m or not module.startswith("stable_baselines3."):
        raise VictimError(f"{where}: data.policy_class does not name a stable_baselines3 policy class")
    cls = getattr(importlib.import_module(module), m.group(1), None)
    if cls is None:
        raise VictimError(f"{where}: policy class {module}.{m.group(1)} not found in this Stable-Baselines3")
    kwargs = data.get("policy_kwargs", {})
    if not isinstance(kwargs, dict) or ":serialized:" in kwargs:
        raise VictimError(f"{where}: policy_kwargs hold Python objects ({kwargs.get(':type:', '?')}); only plain-JSON "
                          "policy_kwargs (net_arch, ...) can be rebuilt without unpickling")
    return cls, kwargs


def _observation_space(where: Path, obs_entry: dict):
    """(observation space, image key, speed key, channels first, camera frame shape (H, W, 3)) of the zip's
    observation space: a Dict of image (and speed), or an image Box."""
    from gymnasium import spaces

    if "Dict" in str(obs_entry.get(":type:", "")):
        items = re.findall(r"'(\w+)': (Box\([^)]*\)[^)]*\))", str(obs_entry.get("spaces", "")))
        sub = {k: _box(v, f"{where}: observation_space.{k}") for k, v in items}
        if "image" not in sub:
            raise VictimError(f"{where}: observation space {obs_entry.get('spaces')!r} has no 'image' entry")
        extra = set(sub) - {"image", "speed"}
        if extra:
            raise VictimError(f"{where}: observation keys {sorted(extra)} are not given by the camera envs "
                              "(image and speed only)")
        obs_space, image_key, speed_key = spaces.Dict(sub), "image", "speed" if "speed" in sub else None
        img = sub["image"]
    elif "Box" in str(obs_entry.get(":type:", "")):
        shape = tuple(obs_entry.get("_shape") or ())
        img = spaces.Box(0, 255, shape, "uint8")
        obs_space, image_key, speed_key = img, None, None
    else:
        raise VictimError(f"{where}: observation_space {obs_entry.get(':type:')!r}: expected a Dict or an image Box")
    if len(img.shape) != 3 or 3 not in (img.shape[0], img.shape[-1]):
        raise VictimError(f"{where}: image space {img.shape}: expected (3, H, W) or (H, W, 3)")
    channels_first = img.shape[0] == 3 and img.shape[-1] != 3
    frame = (img.shape[1], img.shape[2], 3) if channels_first else tuple(img.shape)
    return obs_space, image_key, speed_key, channels_first, frame


def _action_columns(spec: str, where: Path, act: dict, options: dict):
    """The action space to rebuild the policy with, and the columns of acceleration and steering in it."""
    from gymnasium import spaces

    n_act = (act.get("_shape") or [0])[0]
    try:
        idx = {k: int(options.get(k, d)) for k, d in (("acc_index", 0), ("steer_index", 1))}
    except ValueError:
        raise VictimError(f"{spec}: acc_index / steer_index: expected column numbers") from None
    if n_act < 2 or max(idx.values()) >= n_act or min(idx.values()) < 0:
        raise VictimError(f"{where}: action space of {n_act} columns; acc_index {idx['acc_index']} and steer_index "
                          f"{idx['steer_index']} must be columns of it")
    return spaces.Box(-1.0, 1.0, (n_act,), "float32"), idx
