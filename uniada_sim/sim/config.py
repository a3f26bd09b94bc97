"""Scenario files (``envs/<scenario>.toml``): loading and strict validation.

Every key a scenario may set is declared in :data:`SCHEMA` with its type, its
allowed range and its unit. highway-env silently ignores a misspelt config
key; here an unknown key, a wrong type or an out-of-range value raises
:class:`ScenarioError` naming the file, the key and what was expected.
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from uniada_sim.errors import UserError


class ScenarioError(ValueError, UserError):
    """A scenario file is missing, malformed or holds an invalid value."""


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

TRAFFIC: dict[str, dict[str, Key]] = {
    "highway-v0": {
        "vehicles_count": Key("int", "other vehicles", 0, 200),
        "lanes_count": Key("int", "lanes", 1, 8),
        "vehicles_density": Key("float", "traffic density factor", 0.1, 5),
        "ego_spacing": Key("float", "spacing factor between the ego and the vehicle ahead at reset", 0.5, 10),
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


def envs_dir() -> Path:
    """Folder holding the scenario files: ``$UNIADA_SIM_ENVS`` or the repository's ``envs/``."""
    env = os.environ.get("UNIADA_SIM_ENVS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "envs"


def scenario_names() -> list[str]:
    return sorted(p.stem for p in envs_dir().glob("*.toml"))


def scenario_path(name: str) -> Path:
    path = envs_dir() / f"{name}.toml"
    if not path.is_file():
        raise ScenarioError(
            f"{path}: no such scenario file; known scenarios: {scenario_names()}")
    return path


def _check(path: Path, section: str, name: str, key: Key, value: Any) -> Any:
    where = f"{path}: [{section}] {name} = {value!r}"
    bad = f"{where}: expected {key.expected()} ({key.doc})"
    if key.kind == "bool":
        if not isinstance(value, bool):
            raise ScenarioError(bad)
        return value
    if key.kind == "str":
        if not isinstance(value, str) or (key.choices and value not in key.choices):
            raise ScenarioError(bad)
        return value
    if key.kind in ("int", "float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(bad)
        if key.kind == "int" and not isinstance(value, int):
            raise ScenarioError(bad)
        if not (key.lo <= value <= key.hi) or (isinstance(value, float) and not math.isfinite(value)):
            raise ScenarioError(bad)
        return value if key.kind == "int" else float(value)
    # range / pair
    if (not isinstance(value, list) or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
            or any(not (key.lo <= v <= key.hi) for v in value)):
        raise ScenarioError(bad)
    if key.kind == "range" and not (value[0] < 0 < value[1]):
        raise ScenarioError(bad)
    return [float(v) for v in value]


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: ``name``, its file ``path``, raw ``text`` and ``values``."""
    name: str
    path: Path
    text: str
    values: dict[str, dict[str, Any]]

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.values[section]


def parse_scenario(path: Path, text: str, name: str | None = None,
                   overrides: dict[str, dict[str, Any]] | None = None) -> Scenario:
    """Validate TOML ``text`` (read from ``path``); ``overrides`` replace keys section-wise."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    for section, keys in (overrides or {}).items():
        if not isinstance(keys, dict):
            raise ScenarioError(f"{path}: override for [{section}] must be a dict of keys")
        raw.setdefault(section, {}).update(keys)
    base = raw.get("scenario", {}).get("base")
    if base not in BASE_IDS:
        raise ScenarioError(
            f"{path}: [scenario] base = {base!r}: expected one of {list(BASE_IDS)}")
    schema = dict(COMMON, traffic=TRAFFIC[base])
    for section in raw:
        if section not in schema:
            raise ScenarioError(f"{path}: unknown section [{section}]; expected one of {sorted(schema)}")
        if not isinstance(raw[section], dict):
            raise ScenarioError(f"{path}: {section} must be a table [{section}]")
    values: dict[str, dict[str, Any]] = {}
    for section, keys in schema.items():
        given = raw.get(section, {})
        for name_ in given:
            if name_ not in keys:
                raise ScenarioError(
                    f"{path}: [{section}] unknown key {name_!r}; expected one of {sorted(keys)}")
        values[section] = {}
        for key_name, key in keys.items():
            if key_name not in given and not key.required:
                if key.default is not None:
                    values[section][key_name] = key.default
                continue
            if key_name not in given:
                raise ScenarioError(
                    f"{path}: [{section}] missing key {key_name!r}: expected {key.expected()} ({key.doc})")
            values[section][key_name] = _check(path, section, key_name, key, given[key_name])
    cam = values["camera"]
    given = [k for k in DASHCAM_KEYS if k in cam]
    if cam["view"] == "dashcam" and len(given) < len(DASHCAM_KEYS):
        missing = next(k for k in DASHCAM_KEYS if k not in cam)
        key = COMMON["camera"][missing]
        raise ScenarioError(f"{path}: [camera] view = 'dashcam' needs key {missing!r}: expected {key.expected()} "
                            f"({key.doc})")
    if cam["view"] == "topdown" and given:
        raise ScenarioError(f"{path}: [camera] {given[0]} = {cam[given[0]]!r}: applies to view = 'dashcam' only "
                            f"(this camera is view = 'topdown')")
    ep = values["episode"]
    if ep["policy_frequency"] > ep["simulation_frequency"]:
        raise ScenarioError(
            f"{path}: [episode] policy_frequency = {ep['policy_frequency']}: expected at most "
            f"simulation_frequency = {ep['simulation_frequency']}")
    if ep["simulation_frequency"] % ep["policy_frequency"]:
        # highway-env runs int(simulation / policy) physics steps per decision: the policy would run at
        # another rate than the file says
        raise ScenarioError(
            f"{path}: [episode] simulation_frequency = {ep['simulation_frequency']} is not a multiple of "
            f"policy_frequency = {ep['policy_frequency']}: expected a whole number of physics steps per decision")
    return Scenario(name or path.stem, path, text, values)


def load_scenario(name_or_path: str | Path,
                  overrides: dict[str, dict[str, Any]] | None = None) -> Scenario:
    """Load ``envs/<name>.toml`` (or a path to a ``.toml`` file) and validate it.

    ``overrides`` (for example ``{"camera": {"height": 96}}``) are validated like the file.
    """
    p = Path(name_or_path)
    path = p if p.suffix == ".toml" else scenario_path(str(name_or_path))
    try:
        text = path.read_text()
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read scenario file: {err}") from None
    return parse_scenario(path, text, overrides=overrides)

