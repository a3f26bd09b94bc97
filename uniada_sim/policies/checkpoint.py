"""A training run's state and its checkpoint (``checkpoint.pt``): what it keeps, and ``--resume``.

Every stage writes the checkpoint (tensors and plain types only, loaded with ``weights_only=True``)
atomically after every epoch; ``--resume`` puts the model, the optimiser, the random state, the weight
average, the adversary, the log and the time back, and refuses a resume that would replace a trained agent
or mix the settings of two runs.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from uniada_sim.atomic import open_new, partial_path
from uniada_sim.errors import UserError
from uniada_sim.policies.fitting import UniversalAdversary, WeightAverage
from uniada_sim.policies.train_config import TrainConfig


class TrainResumeError(ValueError, UserError):
    """``--resume`` that would lose a trained agent or mix the settings of two runs."""


@dataclass
class RunState:
    """What one training run carries from stage to stage (and what a checkpoint keeps of it)."""
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    g: torch.Generator
    average: WeightAverage | None
    adversary: UniversalAdversary | None
    t0: float
    log_rows: list = field(default_factory=list)
    selection: list = field(default_factory=list)  # per stage: validation failures (select_episodes > 0)
    best: dict | None = None                       # the weights of the best stage so far


def settings(cfg) -> str:
    """The run's settings as the checkpoint records them (the output folder is where, not what)."""
    return json.dumps({k: v for k, v in asdict(cfg).items() if k != "out"}, sort_keys=True, default=str)


def save_checkpoint(path: Path, model, opt, g, stage: str, epoch: int, extra: dict | None = None) -> None:
    tmp = partial_path(path)
    state = {"model": model.state_dict(), "opt": opt.state_dict(), "rng": g.get_state(),
             "torch_rng": torch.get_rng_state(), "stage": stage, "epoch": epoch, **(extra or {})}
    with open_new(tmp) as fh:
        torch.save(state, fh)
    os.replace(tmp, path)


def load_checkpoint(path: Path):
    return torch.load(path, weights_only=True)


def save_run(path: Path, run: RunState, cfg: TrainConfig, opt, stage: str, epoch: int) -> None:
    """The run after ``epoch`` of ``stage`` into the checkpoint (what :func:`restore` reads back)."""
    extra = {"log": json.dumps(run.log_rows), "elapsed_s": time.time() - run.t0,
             "selection": json.dumps(run.selection), "config": settings(cfg)}
    if run.average is not None:
        extra["average"] = run.average.state_dict()
    if run.best is not None:
        extra["best"] = run.best
    if run.adversary is not None:
        extra["adv_delta"] = run.adversary.delta
    save_checkpoint(path, run.model, opt, run.g, stage, epoch, extra=extra)


def checkpoint_to_resume(cfg: TrainConfig, out: Path, ckpt_path: Path, resume: bool) -> dict | None:
    """The checkpoint ``--resume`` continues from, or None; refuses a resume that would replace a trained agent
    or mix settings."""
    if resume and not ckpt_path.is_file() and (out / "model.safetensors").is_file():
        raise TrainResumeError(f"{out}: --resume: no checkpoint.pt to resume from, and the folder holds a trained "
                               "agent (its weights would be replaced by a run from scratch); --overwrite retrains it")
    ckpt = load_checkpoint(ckpt_path) if resume and ckpt_path.is_file() else None
    if ckpt is not None and "config" in ckpt and ckpt["config"] != settings(cfg):
        old, new = json.loads(ckpt["config"]), json.loads(settings(cfg))
        changed = [f"{k} {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
        raise TrainResumeError(f"{ckpt_path}: --resume with other settings than the interrupted run "
                               f"({'; '.join(changed)}); run again with the same settings, or --overwrite to start afresh")
    return ckpt


def restore(run: RunState, ckpt: dict, cfg: TrainConfig, out: Path, frame_shape) -> None:
    """Put the interrupted run's model, optimiser, random state, averages, adversary, log and time back."""
    run.model.load_state_dict(ckpt["model"])
    run.opt.load_state_dict(ckpt["opt"])
    run.g.set_state(ckpt["rng"])
    torch.set_rng_state(ckpt["torch_rng"])
    if run.average is not None:
        run.average = WeightAverage(run.model, cfg.ema, state=dict(ckpt["average"]))
    run.selection = json.loads(ckpt.get("selection", "[]"))
    if run.adversary is not None and "adv_delta" in ckpt:
        run.adversary = UniversalAdversary(frame_shape, cfg, delta=ckpt["adv_delta"])
    run.best = ckpt.get("best")
    # the log and time of the interrupted run (checkpoints of older runs: the agent's train_log.json)
    if "log" in ckpt:
        run.log_rows = json.loads(ckpt["log"])
    elif (out / "train_log.json").is_file():
        run.log_rows = json.loads((out / "train_log.json").read_text())
    if "elapsed_s" in ckpt:
        run.t0 -= float(ckpt["elapsed_s"])
    elif (out / "config.json").is_file():
        run.t0 -= float(json.loads((out / "config.json").read_text()).get("train_seconds", 0.0))
