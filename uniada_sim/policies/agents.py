"""Trained agents: one folder per agent under ``agents/`` (rl-baselines3-zoo style).

``agents/<name>/`` holds ``model.safetensors`` (weights), ``config.json`` (the
architecture, its arguments, the scenario, the exact training config and the
weights' SHA-256), ``versions.json``, ``eval.json`` and ``README.md`` (the
model card). :func:`load_agent` rebuilds the module, checks the hash and loads
the weights with strict key and shape checks; nothing is unpickled.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from typing import TYPE_CHECKING

from uniada_sim.atomic import file_sha256 as sha256, partial_path, write_text
from uniada_sim.errors import UserError
from uniada_sim.sim.config import scenario_names

if TYPE_CHECKING:  # torch is imported where weights are read or written: finding a folder stays light
    import torch

WEIGHTS, CONFIG = "model.safetensors", "config.json"


class AgentError(ValueError, UserError):
    """An agent folder is missing, incomplete, tampered with or does not match its architecture."""


def agents_dir() -> Path:
    env = os.environ.get("UNIADA_SIM_AGENTS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "agents"


def agent_names() -> list[str]:
    d = agents_dir()
    return sorted(p.name for p in d.iterdir() if (p / CONFIG).is_file()) if d.is_dir() else []


def _atomic_json(path: Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def save_agent(folder: str | Path, model: torch.nn.Module, arch: str, arch_kwargs: dict, scenario: str,
               extra: dict[str, Any] | None = None) -> Path:
    """Write weights and config.json atomically into ``folder``."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(folder / WEIGHTS)
    save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, str(tmp))
    os.replace(tmp, folder / WEIGHTS)
    cfg = {"arch": arch, "arch_kwargs": arch_kwargs, "scenario": scenario,
           "weights_sha256": sha256(folder / WEIGHTS), **(extra or {})}
    _atomic_json(folder / CONFIG, cfg)
    return folder


@dataclass
class Agent:
    name: str
    folder: Path
    config: dict[str, Any]
    model: torch.nn.Module

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        kw = self.config["arch_kwargs"]
        return (kw["height"], kw["width"], 3)

    @property
    def weights_sha256(self) -> str:
        return self.config["weights_sha256"]


def resolve(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if (p / CONFIG).is_file():
        return p
    q = agents_dir() / str(name_or_path)
    if (q / CONFIG).is_file():
        return q
    for folder in (p, q):
        if (folder / CONFIG).is_dir():
            raise AgentError(f"{folder / CONFIG}: is a folder; an agent folder holds the file {CONFIG}")
    raise AgentError(f"agent {str(name_or_path)!r}: no folder with {CONFIG} at {p} or {q}; "
                     f"shipped agents: {agent_names()}")


#: the config.json fields load_agent reads, with their types
CONFIG_FIELDS = {"arch": str, "arch_kwargs": dict, "scenario": str, "weights_sha256": str}


def check_config(cfg, where: Path) -> None:
    """Every field a loaded agent reads, with its type: one line naming the file and the field."""
    if not isinstance(cfg, dict):
        raise AgentError(f"{where}: expected a JSON object, got {type(cfg).__name__}")
    for key, kind in CONFIG_FIELDS.items():
        if key not in cfg:
            raise AgentError(f"{where}: missing field {key!r}")
        if not isinstance(cfg[key], kind):
            raise AgentError(f"{where}: field {key!r} is {cfg[key]!r}; expected a {kind.__name__}")
    for key in ("height", "width"):
        v = cfg["arch_kwargs"].get(key)
        if isinstance(v, bool) or not isinstance(v, int) or not 8 <= v <= 4096:
            raise AgentError(f"{where}: field arch_kwargs.{key} is {v!r}; expected a whole number of pixels from 8 to 4096")
    if len(cfg["weights_sha256"]) != 64:
        raise AgentError(f"{where}: field 'weights_sha256' is {cfg['weights_sha256']!r}; expected 64 hex digits")
    for key in ("train_config",):
        if key in cfg and not isinstance(cfg[key], dict):
            raise AgentError(f"{where}: field {key!r} is {cfg[key]!r}; expected an object")
    for key, v in cfg["arch_kwargs"].items():  # the architecture's sizes: whole numbers, never NaN or text
        if isinstance(v, float) and not (math.isfinite(v) and v.is_integer()):
            raise AgentError(f"{where}: field arch_kwargs.{key} is {v!r}; expected a whole number")
    if Path(cfg["scenario"]).suffix != ".toml" and cfg["scenario"] not in scenario_names():  # a name: a known one
        raise AgentError(f"{where}: field 'scenario' is {cfg['scenario']!r}; expected one of {scenario_names()} "
                         "or a path to a .toml file")


def _no_duplicate_keys(pairs):
    """json object hook: a key given twice is refused (JSON keeps the last one silently)."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise AgentError(f"key {k!r} given twice")
        out[k] = v
    return out


def load_agent(name_or_path: str | Path, device: str = "cpu") -> Agent:
    """Find an agent by name (``agents/<name>``) or folder and load it in eval mode."""
    folder = resolve(name_or_path)
    where = folder / CONFIG
    try:
        cfg = json.loads((folder / CONFIG).read_bytes().decode("utf-8"), object_pairs_hook=_no_duplicate_keys)
    except AgentError as err:
        raise AgentError(f"{where}: {err}") from None
    except FileNotFoundError:
        raise AgentError(f"{where}: missing (an agent folder holds config.json and model.safetensors)") from None
    except UnicodeDecodeError as err:
        raise AgentError(f"{where}: not UTF-8 text (byte {err.object[err.start]:#04x} at offset {err.start})") from None
    except json.JSONDecodeError as err:
        raise AgentError(f"{where}: not valid JSON: {err}") from None
    except RecursionError:
        raise AgentError(f"{where}: nests too deeply to be an agent's config") from None
    if not isinstance(cfg, dict):
        raise AgentError(f"{where}: a JSON {type(cfg).__name__}; expected an object")
    check_config(cfg, where)
    weights = folder / WEIGHTS
    if weights.is_dir():
        raise AgentError(f"{weights}: is a folder; expected the weights file (safetensors)")
    if not weights.is_file():
        raise AgentError(f"{weights}: weights file missing")
    digest = sha256(weights)
    if digest != cfg["weights_sha256"]:
        raise AgentError(f"{weights}: SHA-256 {digest[:12]}… does not match weights_sha256 "
                         f"{cfg['weights_sha256'][:12]}… in {CONFIG} (file modified or replaced)")
    try:
        from safetensors.torch import load_file

        from uniada_sim.policies.models import build_model, state_dict_mismatch

        model = build_model(cfg["arch"], **cfg["arch_kwargs"])
    except (TypeError, ValueError) as err:
        raise AgentError(f"{folder / CONFIG}: arch {cfg['arch']!r} / arch_kwargs: {err}") from None
    try:
        state = load_file(str(weights))
    except Exception as err:  # safetensors raises its own error types
        raise AgentError(f"{weights}: not a readable safetensors file: {err}") from None
    problem = state_dict_mismatch(model, state)
    if problem:
        raise AgentError(f"{weights}: does not match architecture {cfg['arch']!r}: {problem}")
    model.load_state_dict(state, strict=True)
    model.to(device).eval()
    return Agent(folder.name, folder, cfg, model)
