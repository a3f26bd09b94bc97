"""Scenario files (``envs/<scenario>.toml``): loading and strict validation.

Every key a scenario may set is declared in :mod:`uniada_sim.sim.scenario_schema` with its type, its
allowed range and its unit. highway-env silently ignores a misspelt config
key; here an unknown key, a wrong type or an out-of-range value raises
:class:`ScenarioError` naming the file, the key and what was expected.
"""
from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from uniada_sim.errors import UserError
from uniada_sim.sim.scenario_schema import (BASE_IDS, COMMON, DASHCAM_KEYS, SURFACE, SURFACE_COMMON, SURFACE_KINDS,
                                            TRAFFIC, Key)


class ScenarioError(ValueError, UserError):
    """A scenario file is missing, malformed or holds an invalid value."""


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


def parse_surface(where: str, table: Any) -> dict[str, Any]:
    """One ``[[surface]]`` table (or a ``--surface`` option) validated: every key of its kind with defaults
    filled in. ``where`` names the file and table (or the flag) in errors."""
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: expected a table of keys (kind = ..., ahead = ..., ...)")
    kind = table.get("kind")
    if kind not in SURFACE_KINDS:
        raise ScenarioError(f"{where}: kind = {kind!r}: expected one of {list(SURFACE_KINDS)}")
    keys = {**SURFACE_COMMON, **SURFACE[kind]}
    for name in table:
        if name not in keys:
            raise ScenarioError(f"{where}: unknown key {name!r} for kind {kind!r}; expected one of {sorted(keys)}")
    out: dict[str, Any] = {}
    for name, key in keys.items():
        if name not in table:
            if key.required:
                raise ScenarioError(f"{where}: missing key {name!r}: expected {key.expected()} ({key.doc})")
            if key.default is not None:
                out[name] = key.default
            continue
        out[name] = _check(Path(where), "surface", name, key, table[name])
    if out["count"] > 1 and out["repeat_every"] <= _surface_extent(out):
        raise ScenarioError(f"{where}: repeat_every = {out['repeat_every']}: expected more than the surface's own "
                            f"extent along the road ({_surface_extent(out):g} m), or copies overlap")
    return out


#: the most [[surface]] tables of a scenario, and the most texture pixels all of them (every copy) may hold:
#: a surface's texture is drawn into every frame, so both bound a run's memory by the scenario file
MAX_SURFACES = 16
MAX_TEXTURE_PIXELS = 16 * 2**20


def check_surface_budget(where: str, surfaces: list[dict[str, Any]], lanes: int | None = None) -> None:
    """Refuse, in one line, surfaces whose textures together pass :data:`MAX_TEXTURE_PIXELS`, or that name a
    lane the road does not have (``lanes``: the scenario's lane count, when it has one)."""
    from uniada_sim.sim.surfaces import texture_shape  # cv2 and numpy: only a scenario with surfaces pays for them

    total = 0
    for i, s in enumerate(surfaces):
        rows, cols = texture_shape(s)
        total += rows * cols * s.get("count", 1)
        if lanes is not None and s.get("lane", -1) >= lanes:
            raise ScenarioError(f"{where}: surface #{i + 1}: lane = {s['lane']}: the road has {lanes} lanes "
                                f"(0 to {lanes - 1} from the left, or -1 for the ego's start lane)")
    if total > MAX_TEXTURE_PIXELS:
        raise ScenarioError(f"{where}: the surfaces' textures hold {total} pixels with their copies; at most "
                            f"{MAX_TEXTURE_PIXELS} (lower resolution, size or count)")


def _surface_extent(s: dict[str, Any]) -> float:
    """Extent of a surface along the road [m] (a billboard's width counts, whatever it faces)."""
    if s["kind"] == "road-patch":
        return s["length"]
    if s["kind"] == "lines":
        return (s["lines"] - 1) * s["gap"] + s["width"] + s["length"] * abs(math.sin(math.radians(s["angle"])))
    return s["width"]


def parse_surface_option(text: str) -> dict[str, Any]:
    """``--surface KIND:key=value,key=value`` (numbers as numbers, the rest as text), validated.

    >>> parse_surface_option("road-patch:ahead=40,length=10,width=3.5")["lane"]
    -1
    """
    kind, _, rest = text.partition(":")
    table: dict[str, Any] = {"kind": kind.strip()}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        name, eq, value = item.partition("=")
        if not eq:
            raise ScenarioError(f"--surface {text!r}: {item!r} is not key=value")
        if name.strip() == "kind":
            raise ScenarioError(f"--surface {text!r}: key 'kind' may not change the kind (the part before ':')")
        if name.strip() in table:
            raise ScenarioError(f"--surface {text!r}: {name.strip()!r} given twice; give each key once")
        try:
            table[name.strip()] = int(value) if value.strip().lstrip("-").isdigit() else float(value)
        except ValueError:
            table[name.strip()] = value.strip()
    return parse_surface(f"--surface {text!r}", table)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: ``name``, its file ``path``, raw ``text`` and ``values``."""
    name: str
    path: Path
    text: str
    values: dict[str, dict[str, Any]]

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.values[section]

    @property
    def surfaces(self) -> list[dict[str, Any]]:
        """The validated ``[[surface]]`` tables (none: an empty list)."""
        return self.values.get("surface", [])


def parse_scenario(path: Path, text: str, name: str | None = None,
                   overrides: dict[str, dict[str, Any]] | None = None) -> Scenario:
    """Validate TOML ``text`` (read from ``path``); ``overrides`` replace keys section-wise."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        m = re.search(r"at line (\d+)", str(err))
        lines = text.splitlines()
        at = lines[int(m[1]) - 1].strip() if m and 0 < int(m[1]) <= len(lines) else ""
        why = " (a key given twice?)" if "overwrite" in str(err).lower() else ""
        raise ScenarioError(f"{path}: not valid TOML: {err}" + (f": {at[:80]!r}{why}" if at else "")) from None
    for section, keys in (overrides or {}).items():
        if not isinstance(keys, dict):
            raise ScenarioError(f"{path}: override for [{section}] must be a dict of keys")
        raw.setdefault(section, {}).update(keys)
    for section, body in raw.items():  # every top-level key is a [section] (or the [[surface]] array)
        if section != "surface" and not isinstance(body, dict):
            raise ScenarioError(f"{path}: {section} = {body!r}: {section} must be a table [{section}]")
    base = raw.get("scenario", {}).get("base")
    if base not in BASE_IDS:
        raise ScenarioError(
            f"{path}: [scenario] base = {base!r}: expected one of {list(BASE_IDS)}")
    schema = dict(COMMON, traffic=TRAFFIC[base])
    surfaces = raw.pop("surface", [])
    if not isinstance(surfaces, list):
        raise ScenarioError(f"{path}: surface must be an array of tables [[surface]]")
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
    if len(surfaces) > MAX_SURFACES:
        raise ScenarioError(f"{path}: {len(surfaces)} [[surface]] tables; a scenario holds at most {MAX_SURFACES} "
                            "(each is drawn into every frame)")
    if surfaces:  # absent, not empty, without surfaces: the values (and every key made of them) stay as before
        values["surface"] = [parse_surface(f"{path}: [[surface]] #{i + 1}", t) for i, t in enumerate(surfaces)]
        check_surface_budget(str(path), values["surface"], values.get("traffic", {}).get("lanes_count"))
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
    traffic = values["traffic"]
    if "initial_lane_id" in traffic and traffic["initial_lane_id"] >= traffic["lanes_count"]:
        raise ScenarioError(f"{path}: [traffic] initial_lane_id = {traffic['initial_lane_id']}: expected a lane "
                            f"in [0, {traffic['lanes_count'] - 1}] (lanes_count = {traffic['lanes_count']})")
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


#: a scenario file's largest size: it is read whole, before its fields are checked
MAX_SCENARIO_BYTES = 1 << 20


def load_scenario(name_or_path: str | Path,
                  overrides: dict[str, dict[str, Any]] | None = None) -> Scenario:
    """Load ``envs/<name>.toml`` (or a path to a ``.toml`` file) and validate it.

    ``overrides`` (for example ``{"camera": {"height": 96}}``) are validated like the file.
    """
    p = Path(name_or_path)
    if p.suffix.lower() == ".toml" and p.suffix != ".toml":
        raise ScenarioError(f"{p}: a scenario file ends in .toml (lower case)")
    path = p if p.suffix == ".toml" else scenario_path(str(name_or_path))
    if path.exists() and not path.is_file():
        raise ScenarioError(f"{path}: not a regular file (a folder or a device); a scenario is a .toml file")
    if path.is_file() and path.stat().st_size > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{path}: {path.stat().st_size} bytes; a scenario file holds at most {MAX_SCENARIO_BYTES}")
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read scenario file: {err}") from None
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{path}: not UTF-8 text (byte {err.object[err.start]:#04x} at offset {err.start}); "
                            "a scenario file is TOML in UTF-8") from None
    return parse_scenario(path, text, overrides=overrides)

