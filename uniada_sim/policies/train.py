"""Behaviour cloning with DART-style noisy demonstrations and DAgger: the run, stage by stage.

Read top to bottom:
1. record expert demonstrations: clean episodes, plus episodes in which noise
   is added to the *executed* action while each frame keeps the clean expert
   label (DART; the policy sees recoveries from states the clean expert never visits);
2. fit the policy to the labels (weighted MSE on normalised acceleration and
   steering) with photometric and pixel-noise augmentation, so that random
   noise is not itself an attack;
3. DAgger: the policy drives, the expert labels every visited frame, the data
   are aggregated and the policy is fitted again;
4. save the agent folder (weights, the exact config, versions).

The episodes and their data are :mod:`uniada_sim.policies.train_data`'s, the fitting
:mod:`uniada_sim.policies.fitting`'s. Every stage writes a checkpoint
(:mod:`uniada_sim.policies.checkpoint`: tensors only, loaded with ``weights_only=True``)
atomically; ``--resume`` continues from it. With the same seed the run is reproducible on the CPU.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import torch

from uniada_sim.atomic import OutputLock
from uniada_sim.policies.agents import save_agent
from uniada_sim.policies.checkpoint import RunState, checkpoint_to_resume, restore, save_run
from uniada_sim.policies.fitting import FitState, UniversalAdversary, WeightAverage, fit, shipped_state
from uniada_sim.policies.models import build_model
from uniada_sim.policies.train_config import TrainConfig, chosen_stage
from uniada_sim.policies.train_data import dagger_round, demonstrations, load_data, validate
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.storage.recording import package_versions


def train(cfg: TrainConfig, resume: bool = False, log=print) -> dict:
    """Train an agent into ``cfg.out``, holding the folder's lock (one writer per agent folder)."""

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out):
        return _train(cfg, out, resume, log)


def _train(cfg: TrainConfig, out: Path, resume: bool, log) -> dict:
    ckpt_path, data_path = out / "checkpoint.pt", out / "train_data.pt"
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True)
    g = torch.Generator().manual_seed(cfg.seed)
    h, w, _ = CameraDrivingEnv(cfg.scenario).frame_shape
    model, arch_kwargs = _model(cfg, h, w)
    run = RunState(model, _adam(model, cfg), g, WeightAverage(model, cfg.ema) if cfg.ema != 0 else None,
                   UniversalAdversary((h, w, 3), cfg) if cfg.adv_eps > 0 else None, time.time())
    ckpt = checkpoint_to_resume(cfg, out, ckpt_path, resume)
    if ckpt is not None:
        restore(run, ckpt, cfg, out, (h, w, 3))
        log(f"resuming from {ckpt_path}: stage {ckpt['stage']} epoch {ckpt['epoch']}")
    data = demonstrations(cfg, data_path, log) if ckpt is None or not data_path.is_file() else \
        load_data(data_path)
    done_stage, done_epoch = (ckpt["stage"], ckpt["epoch"]) if ckpt is not None else (None, 0)
    skipping = done_stage is not None
    for k, (stage, epochs) in enumerate(_stages(cfg)):
        if skipping and stage != done_stage:
            continue
        start, resumed_here = 0, skipping
        if skipping:
            skipping, start = False, done_epoch
        elif stage.startswith("dagger"):
            data = dagger_round(cfg, run, arch_kwargs, k, stage, data, data_path, log)
        if not resumed_here and stage != "bc":  # a DAgger round or the final pass starts a fresh optimiser
            run.opt = _adam(model, cfg)
        _fit_stage(cfg, run, ckpt_path, arch_kwargs, stage, epochs, start, data, log)
    _ship(cfg, out, run, arch_kwargs, data, log)
    return {"frames": int(len(data[0])), "log": run.log_rows}


def _model(cfg: TrainConfig, h: int, w: int):
    """The untrained model of ``cfg`` for (h, w) frames, and its architecture's keyword arguments."""
    arch_kwargs = {"height": h, "width": w}
    if cfg.speed_features:
        if cfg.arch != "pilotnet":
            raise ValueError(f"TrainConfig.speed_features = {cfg.speed_features} applies to arch 'pilotnet' only "
                             f"(got {cfg.arch!r}; CILRS has its own speed branch)")
        arch_kwargs["speed_features"] = cfg.speed_features
    return build_model(cfg.arch, **arch_kwargs), arch_kwargs


def _adam(model, cfg: TrainConfig):
    return torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def _stages(cfg: TrainConfig) -> list[tuple[str, int]]:
    """(stage, epochs): behaviour cloning, the DAgger rounds, and the optional final pass."""
    stages = [("bc", cfg.epochs)] + [(f"dagger{k + 1}", cfg.dagger_epochs) for k in range(cfg.dagger_iters)]
    return stages + ([("final", cfg.final_epochs)] if cfg.final_epochs > 0 else [])


def _fit_stage(cfg: TrainConfig, run: RunState, ckpt_path: Path, arch_kwargs: dict, stage: str, epochs: int,
               start: int, data, log) -> None:
    """Train one stage from epoch ``start`` (a checkpoint after every epoch), then validate it if asked."""
    def on_epoch(epoch, opt_, loss):
        run.log_rows.append({"stage": stage, "epoch": epoch, "train_loss": loss,
                             **(run.adversary.stats() if run.adversary is not None else {})})
        save_run(ckpt_path, run, cfg, opt_, stage, epoch)

    hist = fit(run.model, data, epochs, cfg, run.g, stage, on_epoch=on_epoch,
               state=FitState(start, run.opt, run.average, run.adversary))
    if hist:
        log(f"{stage}: train loss {hist[0]:.4f} -> {hist[-1]:.4f} on {len(data[0])} frames")
    if cfg.select_episodes > 0 and stage not in {r["stage"] for r in run.selection}:
        state = shipped_state(run.model, run.average)
        fails = validate(cfg, arch_kwargs, state)
        run.selection.append({"stage": stage, "validation_failures": fails, "episodes": cfg.select_episodes})
        log(f"{stage}: validation {fails} of {cfg.select_episodes} episodes failed (crash, off-road or stall)"
            f" (seeds {cfg.select_seed}-{cfg.select_seed + cfg.select_episodes - 1})")
        if chosen_stage(run.selection)["stage"] == stage:
            run.best = state
        save_run(ckpt_path, run, cfg, run.opt, stage, epochs)


def _ship(cfg: TrainConfig, out: Path, run: RunState, arch_kwargs: dict, data, log) -> None:
    """The chosen stage's weights (else the averaged ones) into the agent folder, with config, versions, log."""

    if run.best is not None:
        chosen = chosen_stage(run.selection)
        log(f"shipping the weights after {chosen['stage']} ({chosen['validation_failures']} of "
            f"{chosen['episodes']} validation episodes failed)")
        run.model.load_state_dict(run.best)
    else:
        run.model.load_state_dict(shipped_state(run.model, run.average))
    run.model.eval()
    save_agent(out, run.model, cfg.arch, arch_kwargs, cfg.scenario,
               extra={"train_config": _jsonable(asdict(cfg)), "frames_trained": int(len(data[0])),
                      "train_seconds": round(time.time() - run.t0, 1),
                      **({"selection": run.selection} if run.selection else {})})
    (out / "versions.json").write_text(json.dumps(package_versions(), indent=2) + "\n")
    (out / "train_log.json").write_text(json.dumps(run.log_rows, indent=1) + "\n")


def _jsonable(d):
    return json.loads(json.dumps(d, default=list))
