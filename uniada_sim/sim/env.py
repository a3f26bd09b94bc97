"""CameraDrivingEnv: a gymnasium env over highway-env with an ego camera frame.

>>> import gymnasium as gym, uniada_sim
>>> env = gym.make("uniada_sim/highway-v0")
>>> obs, info = env.reset(seed=0)
>>> obs["image"].shape, obs["image"].dtype, obs["speed"].shape        # speed in m/s
((64, 128, 3), dtype('uint8'), (1,))
>>> obs, r, terminated, truncated, info = env.step([0.0, 0.0])
>>> [k in info for k in ("crashed", "offroad", "lane_departure", "ttc")]
[True, True, True, True]
>>> env.spec.max_episode_steps       # 40 s at 5 Hz
200
"""
from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
import numpy as np
from gymnasium import spaces

from uniada_sim.sim.actions import to_normalised, to_physical
from uniada_sim.sim.camera import check_frame, ego_view, render_size
from uniada_sim.sim.config import Scenario, load_scenario
from uniada_sim.sim import lean, surfaces as world
from uniada_sim.sim.dashcam import DashcamRenderer, Pinhole
from uniada_sim.sim.surfaces import default_texture, place, texture_shape

MAX_SPEED = 40.0  # [m/s], highway-env's Vehicle.MAX_SPEED


def _base_class(base_id: str) -> type:
    """highway-env's class for ``base_id`` with its reward terms, its info and its observation switched off.

    Its rewards assume discrete actions (merge's ``action in [0, 2]`` fails on
    a continuous action) and this env reports events instead of rewards; its
    info and its Kinematics observation are read by nobody here (:mod:`uniada_sim.sim.lean`).
    """
    cls = gym.spec(base_id).entry_point
    if isinstance(cls, str):
        module, name = cls.split(":")
        cls = getattr(__import__(module, fromlist=[name]), name)

    def define_spaces(self) -> None:
        cls.define_spaces(self)
        self.observation_type = lean.Unread(self.observation_type)

    return type(f"Continuous{cls.__name__}", (cls,), {
        "_reward": lambda self, action: 0.0,
        "_rewards": lambda self, action: (_ for _ in ()).throw(NotImplementedError()),
        "_info": lambda self, obs, action=None: {},   # read by nobody: the camera env builds its own info
        "define_spaces": define_spaces,
    })


def highway_config(sc: Scenario) -> dict[str, Any]:
    """The highway-env config dict a scenario translates to."""
    ep, act, cam, traffic = sc["episode"], sc["action"], sc["camera"], sc["traffic"]
    cfg: dict[str, Any] = {
        "observation": {"type": "Kinematics", "vehicles_count": 1},
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True,
                   "acceleration_range": tuple(act["acceleration_range"]),
                   "steering_range": tuple(act["steering_range"]), "clip": True},
        "simulation_frequency": ep["simulation_frequency"],
        "policy_frequency": ep["policy_frequency"],
        # Truncation and off-road termination are decided here, not by highway-env.
        "duration": 10 * ep["duration"] + 100,
        "offroad_terminal": False,
        "terminate_off_road": False,
        "offscreen_rendering": True,
        "screen_width": render_size(cam["height"], cam["width"], cam["ego_position"]),
        "screen_height": render_size(cam["height"], cam["width"], cam["ego_position"]),
        "centering_position": [0.5, 0.5],
        "scaling": cam["scaling"],
    }
    for key, value in traffic.items():
        cfg[key] = None if value == "random" else value
    return cfg


class CameraDrivingEnv(gym.Env):
    """Drive the ego of a highway-env scenario from its camera frame.

    Observation: ``{"image": uint8 (H, W, 3), "speed": float32 (1,) [m/s]}``.
    Action: ``[acceleration, steering]`` in [-1, 1], mapped linearly to the
    scenario's ranges (see :mod:`uniada_sim.sim.actions`).
    Terminates on a crash, on the scenario's own goal (merge passed,
    intersection exited) and, if ``offroad_terminal``, on leaving every lane;
    truncates after ``duration`` seconds.
    """

    #: "rgb_array": the camera frame the policy sees (so gymnasium's RecordVideo records it);
    #: "rgb_array_topdown": highway-env's square top-down render the camera is cut from
    metadata = {"render_modes": ["rgb_array", "rgb_array_topdown"], "render_fps": 5}

    def __init__(self, scenario: str | Scenario = "highway", render_mode: str | None = None,
                 overrides: dict[str, dict[str, Any]] | None = None):
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario, overrides)
        if isinstance(scenario, Scenario) and overrides:
            raise ValueError("overrides apply to a scenario name, not to a loaded Scenario")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}: expected None, 'rgb_array' (the camera frame) or "
                             "'rgb_array_topdown'")
        self.render_mode = render_mode
        sc = self.scenario
        self.base_id = sc["scenario"]["base"]
        cam = sc["camera"]
        self.frame_shape = (cam["height"], cam["width"], 3)
        self.acceleration_range = tuple(sc["action"]["acceleration_range"])
        self.steering_range = tuple(sc["action"]["steering_range"])
        self.reverse = bool(sc["action"]["reverse"])
        self.policy_frequency = sc["episode"]["policy_frequency"]
        self.max_steps = int(round(sc["episode"]["duration"] * self.policy_frequency))
        self.metadata = dict(self.metadata, render_fps=self.policy_frequency)
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, self.frame_shape, np.uint8),
            "speed": spaces.Box(-MAX_SPEED, MAX_SPEED, (1,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.base = _base_class(self.base_id)(config=highway_config(sc), render_mode="rgb_array")
        self.destination: str | None = None
        self.view = cam["view"]
        self.dashcam = None
        if self.view == "dashcam":
            self.dashcam = DashcamRenderer(Pinhole(cam["height"], cam["width"], cam["fov"], cam["pitch"],
                                                   cam["mount_height"], cam["mount_forward"]))
        self._square: np.ndarray | None = None
        self._image: np.ndarray | None = None
        self.surface_specs: list[dict] = list(sc.surfaces)   # [[surface]] tables of the scenario
        self._textures: list[np.ndarray | None] = [None] * len(self.surface_specs)
        self._placed: list[tuple] = []                       # (spec index, Quad) of this episode
        self._shown: list[np.ndarray] = []                   # the texture each surface shows this episode
        self._views: dict | None = None

    # -- world surfaces --------------------------------------------------------
    def set_surfaces(self, specs: list[dict] | None = None, textures: list | None = None) -> None:
        """Surfaces of the next episodes: validated ``[[surface]]`` dicts (None: the scenario's own) and
        one texture per surface ((rows, cols, 3) levels, or None for its ``texture`` key's default).
        Takes effect at the next :meth:`reset`."""

        self.surface_specs = list(self.scenario.surfaces if specs is None else specs)
        textures = list(textures) if textures is not None else [None] * len(self.surface_specs)
        if len(textures) != len(self.surface_specs):
            raise ValueError(f"{len(textures)} textures for {len(self.surface_specs)} surfaces")
        for spec, tex in zip(self.surface_specs, textures):
            want = texture_shape(spec) + (3,)
            if tex is not None and tuple(np.shape(tex)) != want:
                raise ValueError(f"surface {spec['kind']}: texture of shape {tuple(np.shape(tex))}, expected {want} "
                                 f"(its extent [m] x resolution {spec['resolution']} px/m)")
        self._textures = [None if t is None else np.asarray(t, np.float32) for t in textures]

    def _place_surfaces(self, base_seed: int) -> None:
        rng = np.random.default_rng([base_seed, 11])  # a random texture: seeded by the episode, not the env's stream
        self._placed, self._shown = [], []
        for k, spec in enumerate(self.surface_specs):
            tex = self._textures[k] if self._textures[k] is not None else default_texture(spec, rng)
            # as printed: whole levels; a ghost (None) is measured where it would show and drawn nowhere
            self._shown.append(None if tex is None else np.clip(np.round(tex), 0, 255).astype(np.uint8))
            self._placed += [(k, q) for q in place(spec, self.road, self.ego)]

    def _paint_topdown(self, image: np.ndarray) -> np.ndarray:
        cam = self.scenario["camera"]
        h, w = image.shape[:2]
        pose = (float(self.ego.position[0]), float(self.ego.position[1]), float(self.ego.heading))
        pixel = (cam["ego_position"][0] * w - 0.5, cam["ego_position"][1] * h - 0.5)
        occluded = world.topdown_occluders(self.road.vehicles, pose, cam["scaling"], pixel, (h, w))
        self._views = {"background": image, "occluded": occluded, "surface": [], "homography": [], "mask": []}
        for k, quad in self._placed:
            if self.surface_specs[k]["kind"] == "billboard":
                continue  # vertical: the top view sees only what lies on the ground
            hom = world.topdown_homography(quad, pose, cam["scaling"], pixel)
            mask, box = world.visible_box(hom, (h, w), quad.shape, occluded)
            if box is not None and self._shown[k] is not None:
                image = world.paint(image, self._shown[k], hom, mask, box)
            self._add_view(k, hom, mask)
        return image

    def _add_view(self, k: int, hom: np.ndarray, mask: np.ndarray) -> None:
        self._views["surface"].append(k)
        self._views["homography"].append(hom)
        self._views["mask"].append(mask)

    # -- helpers -------------------------------------------------------------
    def kinematics(self) -> np.ndarray:
        """highway-env's own observation of this state (its Kinematics table: a row of presence, x, y,
        vx, vy, normalised, for the ego and its nearest vehicles), computed on demand: steps skip it."""
        return self.base.observation_type.real.observe()

    @property
    def ego(self):
        return self.base.vehicle

    @property
    def road(self):
        return self.base.road

    def _offroad(self) -> bool:
        ego = self.ego
        if ego.on_road:
            return False
        # on_road only checks the closest lane; "off-road" means outside every lane.
        return not any(lane.on_lane(ego.position) for lane in self.road.network.lanes_list())

    def _lane_state(self) -> tuple[float, bool, float]:
        ego = self.ego
        longitudinal, lateral = ego.lane.local_coordinates(ego.position)
        width = ego.lane.width_at(longitudinal)
        return float(lateral), abs(lateral) > width / 2 - ego.WIDTH / 2, float(width)

    def _lead(self) -> tuple[float, float]:
        """(gap [m], time to collision [s]) to the vehicle ahead in the ego's lane."""
        ego = self.ego
        front, _ = self.road.neighbour_vehicles(ego, ego.lane_index)
        if front is None:
            return math.inf, math.inf
        gap = ego.lane_distance_to(front) - (ego.LENGTH + front.LENGTH) / 2
        closing = ego.speed - front.speed * math.cos(front.heading - ego.heading)
        ttc = max(gap, 0.0) / closing if closing > 1e-6 else math.inf
        return float(gap), float(ttc)

    def _render_topdown(self) -> np.ndarray:
        square = check_frame(self.base.render())
        # highway-env's render() arms its automatic rendering, which would draw the next step's intermediate
        # simulation frames (2 more top views per decision, 15% of a step) for a viewer nobody reads
        self.base.enable_auto_render = False
        return square

    def _observe(self) -> dict[str, np.ndarray]:
        cam = self.scenario["camera"]
        self._views = None
        if self.dashcam is not None:
            # the top view only when asked for (render_mode="rgb_array_topdown"): it costs a pygame render
            self._square = self._render_topdown() if self.render_mode == "rgb_array_topdown" else None
            shown = [(q, self._shown[k]) for k, q in self._placed]
            image = check_frame(self.dashcam.render(self.road, self.ego, shown))
            if shown:
                d = self.dashcam
                self._views = {"background": d.last_background, "occluded": d.last_occluded, "surface": [],
                               "homography": [], "mask": []}
                for (k, _), (hom, mask) in zip(self._placed, d.last_surfaces):
                    self._add_view(k, hom, mask)
        else:
            self._square = self._render_topdown()
            image = check_frame(ego_view(self._square, self.ego.heading, cam["height"], cam["width"],
                                         cam["ego_position"]))
            if self._placed:
                image = self._paint_topdown(image)
        self._image = image
        return {"image": image, "speed": np.array([np.clip(self.ego.speed, -MAX_SPEED, MAX_SPEED)],
                                                  dtype=np.float32)}

    def _info(self) -> dict[str, Any]:
        ego = self.ego
        lateral, over, width = self._lane_state()
        gap, ttc = self._lead()
        offroad = self._offroad()
        info = {
            "crashed": bool(ego.crashed),
            "offroad": offroad,
            "lane_departure": bool(over and not self._over_marking),
            "over_marking": bool(over),
            "lateral_offset": lateral,          # [m] from the closest lane's centre, + to the right
            "lane_width": width,                # [m] of that lane where the ego is
            "lane_index": "/".join(map(str, ego.lane_index)),
            "speed": float(ego.speed),          # [m/s]
            "position": np.array(ego.position, dtype=np.float64),  # [m], world frame
            "heading": float(ego.heading),      # [rad]
            "distance": self._distance,         # [m] travelled since reset
            "lead_gap": gap,                    # [m], inf without a lead vehicle
            "ttc": ttc,                         # [s], inf when not closing in
            "time": self._steps / self.policy_frequency,  # [s]
            "destination": self.destination,
        }
        if self._views is not None:
            # what the surfaces looked like in this frame: the frame without them ("background"), the
            # pixels vehicles cover, and per placed quad its surface index, homography (texture px ->
            # image px) and visible pixels; an attack re-projects another texture through them
            info["surfaces"] = self._views
        self._over_marking = over
        return info

    # -- gymnasium API -------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self.base_id == "intersection-v0":
            dest = self.scenario["traffic"]["destination"]
            self.destination = f"o{int(self.np_random.integers(1, 4))}" if dest == "random" else dest
            self.base.config["destination"] = self.destination
        base_seed = int(self.np_random.integers(0, 2**31 - 1))
        self.base.reset(seed=base_seed)
        lean.install(self.base.road)   # the same trajectories, less repeated geometry (sim/lean.py)
        self._place_surfaces(base_seed)
        self._steps = 0
        self._distance = 0.0
        self._over_marking = self._lane_state()[1]
        obs = self._observe()
        info = self._info()
        # the same keys as step's: no action yet, so the executed action is zero and no goal is reached
        info["action_physical"] = to_physical(np.zeros(2), self.acceleration_range, self.steering_range)
        info["goal_reached"] = False
        return obs, info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action {action!r}: expected 2 finite values [acceleration, steering] in [-1, 1]")
        a = np.clip(a, -1.0, 1.0)
        if not self.reverse:
            # No reverse gear: a brake command decelerates at most to a standstill within this decision
            # (highway-env's vehicle would otherwise drive backwards, down to -40 m/s).
            phys = to_physical(a, self.acceleration_range, self.steering_range)
            floor = -max(float(self.ego.speed), 0.0) * self.policy_frequency  # [m/s^2]
            if phys[0] < floor:
                phys[0] = floor
                a = to_normalised(phys, self.acceleration_range, self.steering_range)
        before = np.array(self.ego.position)
        _, _, goal, _, _ = self.base.step(a)
        self._steps += 1
        self._distance += float(np.linalg.norm(self.ego.position - before))
        obs = self._observe()
        info = self._info()
        info["action_physical"] = to_physical(a, self.acceleration_range, self.steering_range)
        info["goal_reached"] = bool(goal and not info["crashed"])
        terminated = bool(info["crashed"] or goal
                          or (self.scenario["episode"]["offroad_terminal"] and info["offroad"]))
        truncated = bool(self._steps >= self.max_steps and not terminated)
        reward = float(info["speed"] / MAX_SPEED) * (not info["crashed"] and not info["offroad"])
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            return None if self._image is None else self._image.copy()
        if self.render_mode == "rgb_array_topdown":
            return None if self._square is None else self._square.copy()
        return None

    def close(self):
        self.base.close()
