"""The one clip type: frames to attack offline, from a dataset loader (``storage/datasets/``), a recording's
episode or the victim's own driving (the generation clip), with what the format knows about them."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np


@dataclass
class Clip:
    """``frames`` uint8 (N, H, W, 3) RGB and ``speeds`` float32 (N,) [m/s] (default: the ``speed_ms`` label,
    else 0 m/s); ``source`` says where they came from.

    ``mask``: the attack surface, (H, W) or (N, H, W), 1 = may be perturbed (a folder's ``coordinates.txt``).
    ``note``: what the clip lacks (labels ...), shown in the report header. ``side``: per-frame side inputs
    (N,) a victim may take besides the speed: "command" (CARLA's high-level command, from the dataset),
    "frame_index" (MotionTransformer's index into its flow table, bound). ``seeds``: simulator episode seeds
    the frames come from (an artifact made from them records them as ``generation_seeds``, and the closed
    loop refuses to count those episodes). ``labels``: the format's per-frame labels in SI units
    (steering_rad, positive = right; throttle and brake [0, 1]; acceleration_ms2; speed_ms; command: CARLA's
    2 follow, 3 left, 4 right, 5 straight; timestamps_s); ``names``: each frame's file name.
    """
    name: str
    frames: np.ndarray
    speeds: np.ndarray | None = None
    source: str = ""
    mask: np.ndarray | None = None
    note: str = ""
    side: dict = field(default_factory=dict)
    seeds: tuple = ()
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    names: list[str] = field(default_factory=list)

    def __post_init__(self):
        if self.speeds is None:
            self.speeds = np.asarray(self.labels.get("speed_ms", np.zeros(len(self.frames))), np.float32)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @cached_property
    def content_sha256(self) -> str:
        """SHA-256 of the frames: what resume keys and report folders name a clip by (not its path)."""
        return hashlib.sha256(np.ascontiguousarray(self.frames).tobytes()).hexdigest()

    def measurements(self, model) -> np.ndarray:
        """What ``model`` takes besides the frames: the speed, then the side inputs it names in
        ``model.side_inputs`` that this clip has, as columns (the speed alone for most victims)."""
        keys = [k for k in getattr(model, "side_inputs", ()) if k in self.side]
        if not keys:
            return np.asarray(self.speeds, np.float32)
        return np.column_stack([self.speeds, *[self.side[k] for k in keys]]).astype(np.float32)
