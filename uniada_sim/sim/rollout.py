"""One episode of driving: a driver, an env and a seed in; arrays out."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from uniada_sim.sim.expert import ExpertConfig, ExpertDriver


class Driver(Protocol):
    name: str

    def reset(self, env, seed: int) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(executed action, label action), both normalised [-1, 1]^2."""


class ExpertPolicy:
    """The privileged expert as a :class:`Driver`; labels are its clean actions."""

    def __init__(self, config: ExpertConfig | None = None):
        self.config = config or ExpertConfig()
        std = self.config.noise_std
        self.name = "expert" if not np.any(std) else f"expert(noise_std={std})"
        self.expert: ExpertDriver | None = None

    def reset(self, env, seed: int) -> None:
        self.expert = ExpertDriver(env, self.config, seed=seed)
        self.expert.reset()

    def act(self, obs):
        clean, executed = self.expert.act()
        return executed, clean


@dataclass
class Episode:
    """Per-step arrays of one episode; step t's frame is what the driver saw before action t."""
    seed: int
    frames: np.ndarray                 # (T, H, W, 3) uint8
    speeds: np.ndarray                 # (T,) float32 [m/s] at the frame
    actions: np.ndarray                # (T, 2) float32 executed, normalised
    labels: np.ndarray                 # (T, 2) float32 label (clean expert) action, normalised
    actions_physical: np.ndarray       # (T, 2) float64 executed [m/s^2, rad]
    poses: np.ndarray                  # (T, 3) float64 [x m, y m, heading rad] at the frame
    crashed: np.ndarray                # (T,) bool, after action t
    offroad: np.ndarray                # (T,) bool, after action t
    lane_departure: np.ndarray         # (T,) bool, after action t
    distance: float                    # [m]
    terminated: bool
    truncated: bool
    goal_reached: bool
    #: with world surfaces in view: "surfaces" (per frame the env's ``info["surfaces"]`` or None) and
    #: "surface_px" (T,) the pixels they cover
    extra: dict[str, Any] = field(default_factory=dict)
    #: (T,) float64 [m] the ego's offset from the centre of the lane it started in, + to the right, at the
    #: frame (None for episodes read from a recording, which does not store it)
    lateral_m: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return int(self.frames.shape[0])

    @property
    def failed(self) -> np.ndarray:
        """(T,) bool: a crash or an off-road exit after action t."""
        return self.crashed | self.offroad

    @property
    def first_failure(self) -> int | None:
        """The step whose action was followed by the first crash or off-road exit; None without one."""
        fail = self.failed
        return int(np.argmax(fail)) if fail.any() else None

    def summary(self) -> dict[str, Any]:
        return {"seed": self.seed, "steps": self.steps, "distance_m": round(self.distance, 1),
                "crashed": bool(self.crashed.any()), "offroad": bool(self.offroad.any()),
                "lane_departures": int(self.lane_departure.sum()), "goal_reached": self.goal_reached,
                "mean_speed_ms": round(float(self.speeds.mean()), 2) if self.steps else 0.0}


def _lane_id(info: dict) -> int:
    """The lane's index across the road (highway-env's lane index ``from/to/id``: id 0 the leftmost)."""
    return int(str(info["lane_index"]).rsplit("/", 1)[-1])


def _from_start_lane(lateral: list) -> np.ndarray:
    """Per frame, the offset [m] of the ego's centre from the centre of the lane it started in (+ right):
    its offset in its present lane plus the lanes between (lanes run side by side, ``width`` apart)."""
    if not lateral:
        return np.zeros(0)
    lane, offset, width = (np.asarray(x, np.float64) for x in zip(*lateral))
    return (lane - lane[0]) * width + offset


def run_episode(env, driver: Driver, seed: int, max_steps: int | None = None, on_step=None) -> Episode:
    """Drive one episode from ``env.reset(seed=seed)`` until it terminates or truncates.

    ``on_step(t, obs, executed, label, info)`` is called after every step (for
    visualisation); ``obs`` is what the driver saw before acting.
    """
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    driver.reset(base, seed)
    rows: dict[str, list] = {k: [] for k in ("frames", "speeds", "actions", "labels", "phys", "poses",
                                             "crashed", "offroad", "lane_departure", "lateral")}
    terminated = truncated = False
    views: list = []           # per frame: the world surfaces' geometry (None where none is in view)
    while not (terminated or truncated):
        v = info.get("surfaces")
        views.append(v if v is not None and any(m.any() for m in v["mask"]) else None)
        rows["frames"].append(obs["image"])
        rows["speeds"].append(float(obs["speed"][0]))
        rows["poses"].append([*info["position"], info["heading"]])
        rows["lateral"].append((_lane_id(info), info["lateral_offset"], info["lane_width"]))
        executed, label = driver.act(obs)
        seen = obs
        obs, _, terminated, truncated, info = env.step(executed)
        if on_step is not None:
            on_step(len(rows["actions"]), seen, executed, label, info)
        rows["actions"].append(executed)
        rows["labels"].append(label)
        rows["phys"].append(info["action_physical"])
        for k in ("crashed", "offroad", "lane_departure"):
            rows[k].append(info[k])
        if max_steps is not None and len(rows["frames"]) >= max_steps:
            truncated = True
    h, w, _ = base.frame_shape
    return Episode(
        seed=seed,
        frames=np.asarray(rows["frames"], dtype=np.uint8).reshape(-1, h, w, 3),
        speeds=np.asarray(rows["speeds"], dtype=np.float32),
        actions=np.asarray(rows["actions"], dtype=np.float32).reshape(-1, 2),
        labels=np.asarray(rows["labels"], dtype=np.float32).reshape(-1, 2),
        actions_physical=np.asarray(rows["phys"], dtype=np.float64).reshape(-1, 2),
        poses=np.asarray(rows["poses"], dtype=np.float64).reshape(-1, 3),
        crashed=np.asarray(rows["crashed"], dtype=bool),
        offroad=np.asarray(rows["offroad"], dtype=bool),
        lane_departure=np.asarray(rows["lane_departure"], dtype=bool),
        distance=float(info["distance"]), terminated=bool(terminated), truncated=bool(truncated),
        goal_reached=bool(info.get("goal_reached", False)),
        lateral_m=_from_start_lane(rows["lateral"]),
        extra={"surfaces": views, "surface_px": np.array([0 if v is None else int(np.any(v["mask"], axis=0).sum())
                                                          for v in views], np.int64)}
        if any(v is not None for v in views) else {},
    )
