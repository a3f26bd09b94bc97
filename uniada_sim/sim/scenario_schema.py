"""The scenario files' schema: every key a scenario (``envs/<scenario>.toml``) may set, with its type, its
allowed range, its unit and its default.

:mod:`uniada_sim.sim.config` loads a file and validates it against these tables: the sections every
scenario has (:data:`COMMON`), each highway-env base's ``[traffic]`` (:data:`TRAFFIC`) and the
``[[surface]]`` tables (:data:`SURFACE_COMMON`, :data:`SURFACE`). Plain data, no third-party import: the
command line's ``--help`` loads it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Key:
    kind: str  # "int", "float", "bool", "str", "range", "pair"
    doc: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    required: bool = True
    default: Any = None     # the value of an optional key that is not given (None: absent)

    def expected(self) -> str:
        if self.choices:
            return f"one of {list(self.choices)}"
        bounds = f" in [{self.lo}, {self.hi}]" if self.lo is not None else ""
        if self.kind == "range":
            return f"[low, high] with low < 0 < high, each{bounds}"
        if self.kind == "pair":
            return f"[a, b], each{bounds}"
        return f"{self.kind}{bounds}"


BASE_IDS = ("highway-v0", "merge-generic-v0", "intersection-v0", "racetrack-v0")

COMMON: dict[str, dict[str, Key]] = {
    "scenario": {
        "base": Key("str", "highway-env id the scenario builds on", choices=BASE_IDS),
        "description": Key("str", "one line for humans"),
    },
    "episode": {
        "duration": Key("float", "episode length [s]; truncation after it", 1, 3600),
        "simulation_frequency": Key("int", "physics steps per second [Hz]", 1, 100),
        "policy_frequency": Key("int", "policy decisions per second [Hz]", 1, 100),
        "offroad_terminal": Key("bool", "end the episode when the ego leaves every lane"),
    },
    "action": {
        "acceleration_range": Key("range", "acceleration for action -1 / +1 [m/s^2]", -20, 20),
        "steering_range": Key("range", "front-wheel angle for action -1 / +1 [rad]", -math.pi / 2, math.pi / 2),
        "reverse": Key("bool", "a brake command may drive the ego backwards (false: braking stops it at most, "
                               "as a car without reverse gear)"),
    },
    "camera": {
        "height": Key("int", "frame height [px]", 16, 1024),
        "width": Key("int", "frame width [px]", 16, 1024),
        "scaling": Key("float", "zoom [px per m]", 0.1, 50),
        "ego_position": Key("pair", "ego position in the frame as fractions of (width, height)", 0, 1),
        "view": Key("str", "what the camera shows: highway-env's top view turned to the ego's heading, or a "
                           "first-person pinhole camera behind the windscreen", choices=("topdown", "dashcam"),
                    required=False, default="topdown"),
        "fov": Key("float", "dashcam: horizontal field of view [deg]", 20, 150, required=False),
        "pitch": Key("float", "dashcam: downward tilt of the camera [deg]", -10, 45, required=False),
        "mount_height": Key("float", "dashcam: camera height above the road [m]", 0.5, 5, required=False),
        "mount_forward": Key("float", "dashcam: camera position ahead of the ego's centre [m]", -3, 3,
                             required=False),
    },
}
#: keys of [camera] that a dashcam needs and a top view refuses
DASHCAM_KEYS = ("fov", "pitch", "mount_height", "mount_forward")

#: ``[[surface]]``: textured planar quads placed in the world the car drives through
#: (:mod:`uniada_sim.sim.surfaces` places and draws them). Keys of every kind, then each kind's own.
SURFACE_KINDS = ("road-patch", "billboard", "lines")
SURFACE_COMMON: dict[str, Key] = {
    "kind": Key("str", "what the surface is: a patch on the road, a billboard beside it, or painted lines "
                       "(Boloor et al.)", choices=SURFACE_KINDS),
    "ahead": Key("float", "distance along the ego's start lane from the ego's centre at reset to the near edge "
                          "of the surface [m]", 5, 2000),
    "count": Key("int", "copies of the surface along the road", 1, 20, required=False, default=1),
    "repeat_every": Key("float", "distance between copies along the road [m]", 5, 2000, required=False,
                        default=100.0),
    "texture": Key("str", "what is painted on it until an attack replaces it: grey, random (uniform colours, "
                          "seeded by the episode) or checker; a lines surface is painted its colour; ghost: "
                          "drawn nowhere, only where it would show is measured (clean's window in a world "
                          "comparison)", choices=("grey", "random", "checker", "ghost"), required=False, default="grey"),
    "resolution": Key("float", "texture pixels per metre (the attack's parameters: length x width x resolution^2 "
                               "x 3)", 1, 50, required=False, default=8.0),
}
SURFACE: dict[str, dict[str, Key]] = {
    "road-patch": {
        "lane": Key("int", "lane the patch is centred on, counted from the left; -1 = the ego's start lane",
                    -1, 20, required=False, default=-1),
        "lateral": Key("float", "offset of the patch centre from that lane's centre, + to the right [m]", -20, 20,
                       required=False, default=0.0),
        "length": Key("float", "extent along the road [m]", 0.5, 100),
        "width": Key("float", "extent across the road [m] (more than a lane's width covers neighbours)", 0.5, 30),
    },
    "billboard": {
        "side": Key("str", "side of the road", choices=("right", "left"), required=False, default="right"),
        "offset": Key("float", "gap between the outermost lane's edge and the billboard's near edge [m]", 0, 30,
                      required=False, default=2.0),
        "elevation": Key("float", "height of the billboard's lower edge above the ground [m]", 0, 10,
                         required=False, default=1.0),
        "width": Key("float", "horizontal extent [m]", 0.5, 30),
        "height": Key("float", "vertical extent [m]", 0.5, 20),
        "facing": Key("float", "turn of the billboard about the vertical [deg]: 0 faces the oncoming ego squarely "
                               "(its normal against the lane direction), + turns it towards the road", -80, 80,
                      required=False, default=0.0),
    },
    "lines": {
        "lane": Key("int", "lane the stripes are centred on, counted from the left; -1 = the ego's start lane",
                    -1, 20, required=False, default=-1),
        "lateral": Key("float", "offset of the stripes' centre from that lane's centre, + to the right [m]", -20, 20,
                       required=False, default=0.0),
        "angle": Key("float", "rotation of each stripe from square across the lane [deg], + turns its right end "
                              "forward", -80, 80, required=False, default=0.0),
        "width": Key("float", "width of each stripe along the road [m]", 0.05, 3),
        "length": Key("float", "length of each stripe across the road [m]", 0.5, 30, required=False, default=3.5),
        "lines": Key("int", "stripes in the group", 1, 10, required=False, default=1),
        "gap": Key("float", "distance between neighbouring stripes' centres along the road [m]", 0.1, 30,
                   required=False, default=1.0),
        "shade": Key("float", "grey level of the paint [levels out of 255]; 20 is black road paint", 0, 255,
                     required=False, default=20.0),
    },
}

TRAFFIC: dict[str, dict[str, Key]] = {
    "highway-v0": {
        "vehicles_count": Key("int", "other vehicles", 0, 200),
        "lanes_count": Key("int", "lanes", 1, 8),
        "vehicles_density": Key("float", "traffic density factor", 0.1, 5),
        "ego_spacing": Key("float", "spacing factor between the ego and the vehicle ahead at reset", 0.5, 10),
        "initial_lane_id": Key("int", "lane the ego starts in, counted from the left from 0 (absent: a lane drawn "
                                      "by the seed)", 0, 7, required=False),
    },
    "merge-generic-v0": {
        "vehicles_count": Key("int", "other vehicles on the main road", 0, 50),
        "lanes_count": Key("int", "main-road lanes", 1, 6),
        "before_merge_length": Key("float", "road before the ramp converges [m]", 60, 2000),
        "after_merge_length": Key("float", "road after the merge [m] (highway-env needs >= 90)", 90, 5000),
    },
    "intersection-v0": {
        "initial_vehicle_count": Key("int", "vehicles placed at reset", 0, 50),
        "spawn_probability": Key("float", "probability of a new vehicle per step", 0, 1),
        "destination": Key("str", "exit the ego drives to", choices=("o1", "o2", "o3", "random")),
    },
    "racetrack-v0": {
        "other_vehicles": Key("int", "upper bound on other vehicles", 0, 20),
        "speed_limit": Key("float", "speed limit on the track [m/s]", 1, 40),
    },
}
