"""Behaviour cloning with DART-style noisy demonstrations and DAgger, in one file.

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

Every stage writes a checkpoint (``checkpoint.pt``: tensors only, loaded with
``weights_only=True``) atomically; ``--resume`` continues from it. With the
same seed the run is reproducible on the CPU.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from uniada_sim.atomic import OutputLock, open_new, partial_path
from uniada_sim.errors import UserError
from uniada_sim.perturb import apply_perturbation, uniform_noise
from uniada_sim.policies.agents import save_agent
from uniada_sim.policies.models import build_model
# re-exported: the config itself has no torch import (fast --help)
from uniada_sim.policies.train_config import TrainConfig, chosen_stage, teacher_kwargs  # noqa: F401
from uniada_sim.sim.config import load_scenario
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.expert import ExpertConfig, ExpertDriver
from uniada_sim.sim.outcomes import stalled
from uniada_sim.sim.rollout import ExpertPolicy, run_episode
from uniada_sim.storage.recording import Recording, package_versions
from uniada_sim.workers import pool as worker_pool


# -- data ---------------------------------------------------------------------

def _record(job):
    """Worker: one episode (expert or policy-driven with expert labels); returns arrays."""
    scenario, seed, kind, payload, teacher = job
    torch.set_num_threads(1)

    env = CameraDrivingEnv(scenario)
    if kind == "expert":
        ep = run_episode(env, ExpertPolicy(ExpertConfig(noise_std=tuple(payload), **teacher)),
                         seed=seed)
    else:  # DAgger: the policy drives, the expert labels
        arch, kwargs, state, noise = payload
        model = build_model(arch, **kwargs)
        model.load_state_dict(state)
        model.eval()

        class Labelled:
            name = "dagger"

            def reset(self, env_, seed_):
                self.rng = np.random.default_rng([seed_, 3])
                self.expert = ExpertDriver(env_, ExpertConfig(**teacher), seed=seed_)
                self.expert.reset()

            @torch.no_grad()
            def act(self, obs):
                label = self.expert.clean_action()
                frame = obs["image"]
                if noise > 0:
                    frame = apply_perturbation(frame, uniform_noise(frame.shape, noise, self.rng))
                a = model(torch.as_tensor(frame, dtype=torch.float32)[None],
                          torch.tensor([float(obs["speed"][0])]))[0].numpy()
                return a.astype(np.float32), label

        ep = run_episode(env, Labelled(), seed=seed)
    return ep.frames, ep.speeds, ep.labels, bool(ep.crashed.any()), bool(ep.offroad.any())


def episodes(jobs, workers: int, desc: str):
    """Run ``_record`` jobs in a process pool with a progress bar; yields each episode's arrays in order."""
    with worker_pool(workers) as pool:
        yield from tqdm(pool.map(_record, jobs), total=len(jobs), desc=desc, unit="episode")


def collect(jobs, workers: int, desc: str):
    frames, speeds, labels, fails = [], [], [], 0
    for f, s, lab, crash, off in episodes(jobs, workers, desc):
        frames.append(f)
        speeds.append(s)
        labels.append(lab)
        fails += crash or off
    return (torch.from_numpy(np.concatenate(frames)), torch.from_numpy(np.concatenate(speeds)),
            torch.from_numpy(np.concatenate(labels)), fails)


def load_recordings(paths):
    frames, speeds, labels = [], [], []
    for p in paths:
        with Recording(p) as rec:
            for ep in rec:
                frames.append(ep.frames[()])
                speeds.append(ep.speeds)
                labels.append(ep.labels)
    return torch.from_numpy(np.concatenate(frames)), torch.from_numpy(np.concatenate(speeds)), \
        torch.from_numpy(np.concatenate(labels))


# -- augmentation (batched) ---------------------------------------------------

def augment(x: torch.Tensor, cfg: TrainConfig, g: torch.Generator) -> torch.Tensor:
    """Photometric jitter and uniform / sign pixel noise on a float (B, H, W, 3) batch in [0, 255]."""
    b = x.shape[0]
    u = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    contrast = 1 + cfg.aug_contrast * (2 * u(b, 1, 1, 1) - 1)
    gain = 1 + 0.05 * (2 * u(b, 1, 1, 3) - 1)
    bright = cfg.aug_brightness * (2 * u(b, 1, 1, 1) - 1)
    x = (x - 127.5) * contrast * gain + 127.5 + bright
    amp = cfg.aug_noise * u(b, 1, 1, 1) * (u(b, 1, 1, 1) < 0.7)
    noise = 2 * u(*x.shape) - 1
    sign = u(b, 1, 1, 1) < 0.3
    noise = torch.where(sign, torch.sign(noise), noise)
    return (x + amp * noise).clamp(0, 255)


# -- fitting ------------------------------------------------------------------

class WeightAverage:
    """Exponential moving average of a model's parameters (buffers are copied).

    A behaviour-cloned policy's output jitters from frame to frame with the
    last minibatches' noise; in closed loop that jitter becomes steering
    oscillation. The average over the last ~1/(1 - decay) steps is a smoother
    function of the frame. Warm-up: the decay is min(decay, (1 + t) / (10 + t)).
    """

    def __init__(self, model: torch.nn.Module, decay: float, state: dict | None = None):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"ema = {decay}: expected a decay in (0, 1), or 0 for no weight average")
        self.decay = decay
        self.steps = 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if state is not None:
            self.steps = int(state.pop("__steps__"))
            self.state = state

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = min(self.decay, (1 + self.steps) / (10 + self.steps))
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.state[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.state[k].copy_(v)
        self.steps += 1

    def state_dict(self) -> dict:
        return {**{k: v.clone() for k, v in self.state.items()}, "__steps__": torch.tensor(self.steps)}

class UniversalAdversary:
    """Universal adversarial training (Shafahi et al., "Universal adversarial training", AAAI 2020).

    One perturbation ``delta`` (H, W, 3) [levels], |delta| <= eps, shared by all frames, is trained
    against the policy while the policy is trained against it: every minibatch, ``adv_fraction`` of the
    (augmented) frames get ``clip(x + delta, 0, 255)``, one backward pass gives the weights' gradient
    and delta's, and delta takes a signed ascent step of ``adv_step`` levels on the imitation loss
    (labels stay the expert's), then is clipped to [-eps, eps]. Re-optimising it every minibatch keeps
    it a universal perturbation against the *current* policy at almost no extra cost.
    """

    def __init__(self, shape, cfg: TrainConfig, delta: torch.Tensor | None = None):
        self.eps, self.step, self.fraction = float(cfg.adv_eps), float(cfg.adv_step), float(cfg.adv_fraction)
        self.delta = torch.zeros(shape) if delta is None else delta.clone()

    def apply(self, x: torch.Tensor, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(the minibatch with delta on the chosen frames, the delta leaf whose gradient ``ascend`` uses)."""
        d = self.delta.clone().requires_grad_(True)
        chosen = (torch.rand(x.shape[0], 1, 1, 1, generator=g) < self.fraction)
        return torch.where(chosen, (x + d).clamp(0, 255), x), d

    @torch.no_grad()
    def ascend(self, d: torch.Tensor) -> None:
        if d.grad is not None:
            self.delta = (self.delta + self.step * torch.sign(d.grad)).clamp(-self.eps, self.eps)

    def stats(self) -> dict:
        a = self.delta.abs()
        return {"adv_max_abs": round(float(a.max()), 3), "adv_at_bound": round(float((a >= self.eps - 1e-6).float().mean()), 3)}


def loss_fn(model, frames, speeds, labels, cfg: TrainConfig):
    w = torch.tensor([1.0, cfg.steer_weight])
    if hasattr(model, "forward_all"):
        pred, speed_pred = model.forward_all(frames, speeds)
        speed_loss = torch.nn.functional.l1_loss(speed_pred / 30.0, speeds / 30.0)
    else:
        pred, speed_loss = model(frames, speeds), torch.zeros(())
    act_loss = (((pred - labels) ** 2) * w).mean()
    return act_loss + cfg.speed_weight * speed_loss, act_loss


def fit(model, data, epochs: int, cfg: TrainConfig, g: torch.Generator, desc: str, on_epoch=None,
        start_epoch: int = 0, opt=None, average: WeightAverage | None = None,
        adversary: UniversalAdversary | None = None):
    frames, speeds, labels = data
    opt = opt or torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = frames.shape[0]
    steps = (n + cfg.batch_size - 1) // cfg.batch_size
    history = []
    for epoch in range(start_epoch, epochs):
        lr = float(cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + np.cos(np.pi * epoch / max(epochs, 1))))
        for group in opt.param_groups:
            group["lr"] = lr
        model.train()
        perm = torch.randperm(n, generator=g)
        total = 0.0
        for i in tqdm(range(steps), desc=f"{desc} epoch {epoch + 1}/{epochs}", unit="batch", leave=False):
            idx = perm[i * cfg.batch_size:(i + 1) * cfg.batch_size]
            x = augment(frames[idx].float(), cfg, g)
            if adversary is not None:
                x, d = adversary.apply(x, g)
            loss, act_loss = loss_fn(model, x, speeds[idx], labels[idx], cfg)
            opt.zero_grad()
            loss.backward()
            if adversary is not None:
                adversary.ascend(d)
            opt.step()
            if average is not None:
                average.update(model)
            total += act_loss.item() * len(idx)
        history.append(total / n)
        if on_epoch:
            on_epoch(epoch + 1, opt, total / n)
    return history


# -- checkpoints --------------------------------------------------------------

class TrainResumeError(ValueError, UserError):
    """``--resume`` that would lose a trained agent or mix the settings of two runs."""


def _settings(cfg) -> str:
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


# -- the run ------------------------------------------------------------------

def train(cfg: TrainConfig, resume: bool = False, log=print) -> dict:
    """Train an agent into ``cfg.out``, holding the folder's lock (one writer per agent folder)."""

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out):
        return _train(cfg, out, resume, log)


@dataclass
class _Run:
    """What one training run carries from stage to stage (and what a checkpoint keeps of it)."""
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    g: torch.Generator
    average: WeightAverage | None
    adversary: "UniversalAdversary | None"
    t0: float
    log_rows: list = field(default_factory=list)
    selection: list = field(default_factory=list)  # per stage: validation failures (select_episodes > 0)
    best: dict | None = None                       # the weights of the best stage so far


def _train(cfg: TrainConfig, out: Path, resume: bool, log) -> dict:
    ckpt_path, data_path = out / "checkpoint.pt", out / "train_data.pt"
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True)
    g = torch.Generator().manual_seed(cfg.seed)
    h, w, _ = CameraDrivingEnv(cfg.scenario).frame_shape
    model, arch_kwargs = _model(cfg, h, w)
    run = _Run(model, _adam(model, cfg), g, WeightAverage(model, cfg.ema) if cfg.ema != 0 else None,
               UniversalAdversary((h, w, 3), cfg) if cfg.adv_eps > 0 else None, time.time())
    ckpt = _checkpoint_to_resume(cfg, out, ckpt_path, resume)
    if ckpt is not None:
        _restore(run, ckpt, cfg, out, (h, w, 3))
        log(f"resuming from {ckpt_path}: stage {ckpt['stage']} epoch {ckpt['epoch']}")
    data = _demonstrations(cfg, data_path, log) if ckpt is None or not data_path.is_file() else \
        _load_data(data_path)
    done_stage, done_epoch = (ckpt["stage"], ckpt["epoch"]) if ckpt is not None else (None, 0)
    skipping = done_stage is not None
    for k, (stage, epochs) in enumerate(_stages(cfg)):
        if skipping and stage != done_stage:
            continue
        start, resumed_here = 0, skipping
        if skipping:
            skipping, start = False, done_epoch
        elif stage.startswith("dagger"):
            data = _dagger_round(cfg, run, arch_kwargs, k, stage, data, data_path, log)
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


def _checkpoint_to_resume(cfg: TrainConfig, out: Path, ckpt_path: Path, resume: bool) -> dict | None:
    """The checkpoint ``--resume`` continues from, or None; refuses a resume that would replace a trained agent
    or mix settings."""
    if resume and not ckpt_path.is_file() and (out / "model.safetensors").is_file():
        raise TrainResumeError(f"{out}: --resume: no checkpoint.pt to resume from, and the folder holds a trained "
                               "agent (its weights would be replaced by a run from scratch); --overwrite retrains it")
    ckpt = load_checkpoint(ckpt_path) if resume and ckpt_path.is_file() else None
    if ckpt is not None and "config" in ckpt and ckpt["config"] != _settings(cfg):
        old, new = json.loads(ckpt["config"]), json.loads(_settings(cfg))
        changed = [f"{k} {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
        raise TrainResumeError(f"{ckpt_path}: --resume with other settings than the interrupted run "
                               f"({'; '.join(changed)}); run again with the same settings, or --overwrite to start afresh")
    return ckpt


def _restore(run: _Run, ckpt: dict, cfg: TrainConfig, out: Path, frame_shape) -> None:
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


def _load_data(path: Path):
    d = torch.load(path, weights_only=True)
    return d["frames"], d["speeds"], d["labels"]


def _demonstrations(cfg: TrainConfig, data_path: Path, log):
    """The teacher's clean and DART episodes (plus any recordings), saved beside the checkpoint."""
    teacher = teacher_kwargs(cfg)
    jobs = [(cfg.scenario, cfg.data_seed + i, "expert", (0.0, 0.0), teacher) for i in range(cfg.clean_episodes)]
    jobs += [(cfg.scenario, cfg.data_seed + 1000 + i, "expert", tuple(cfg.noise_std), teacher)
             for i in range(cfg.noisy_episodes)]
    f, s, lab, fails = collect(jobs, cfg.workers, "demonstrations")
    log(f"demonstrations: {len(f)} frames from {len(jobs)} episodes ({fails} ended in a failure)")
    if cfg.recordings:
        rf, rs, rl = load_recordings(cfg.recordings)
        f, s, lab = torch.cat([f, rf]), torch.cat([s, rs]), torch.cat([lab, rl])
    _save_data(data_path, (f, s, lab))
    return f, s, lab


def _dagger_round(cfg: TrainConfig, run: _Run, arch_kwargs: dict, k: int, stage: str, data, data_path: Path, log):
    """The policy drives, the expert labels what it saw; returns the data grown by those frames."""
    state = shipped_state(run.model, run.average)
    jobs = [(cfg.scenario, cfg.data_seed + 2000 + 100 * k + i, "dagger",
             (cfg.arch, arch_kwargs, state, cfg.dagger_noise if k >= cfg.dagger_noise_from else 0.0),
             teacher_kwargs(cfg))
            for i in range(cfg.dagger_episodes)]
    f, s, lab, fails = collect(jobs, cfg.workers, f"{stage} rollouts")
    log(f"{stage}: policy drove {len(jobs)} episodes, {fails} failed; +{len(f)} expert-labelled frames")
    run.log_rows.append({"stage": stage, "rollout_failures": fails, "episodes": len(jobs)})
    data = tuple(torch.cat([a, b]) for a, b in zip(data, (f, s, lab)))
    _save_data(data_path, data)
    return data


def _fit_stage(cfg: TrainConfig, run: _Run, ckpt_path: Path, arch_kwargs: dict, stage: str, epochs: int,
               start: int, data, log) -> None:
    """Train one stage from epoch ``start`` (a checkpoint after every epoch), then validate it if asked."""
    def checkpoint(epoch, opt_):
        extra = {"log": json.dumps(run.log_rows), "elapsed_s": time.time() - run.t0,
                 "selection": json.dumps(run.selection), "config": _settings(cfg)}
        if run.average is not None:
            extra["average"] = run.average.state_dict()
        if run.best is not None:
            extra["best"] = run.best
        if run.adversary is not None:
            extra["adv_delta"] = run.adversary.delta
        save_checkpoint(ckpt_path, run.model, opt_, run.g, stage, epoch, extra=extra)

    def on_epoch(epoch, opt_, loss):
        run.log_rows.append({"stage": stage, "epoch": epoch, "train_loss": loss,
                             **(run.adversary.stats() if run.adversary is not None else {})})
        checkpoint(epoch, opt_)

    hist = fit(run.model, data, epochs, cfg, run.g, stage, on_epoch=on_epoch, start_epoch=start, opt=run.opt,
               average=run.average, adversary=run.adversary)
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
        checkpoint(epochs, run.opt)


def _ship(cfg: TrainConfig, out: Path, run: _Run, arch_kwargs: dict, data, log) -> None:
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


def validate(cfg: TrainConfig, arch_kwargs: dict, state: dict) -> int:
    """Validation episodes (of cfg.select_episodes) that crashed, left the road or stalled
    (:func:`uniada_sim.sim.outcomes.stalled`: below 0.5 m/s for 5 s, 25 decisions at 5 Hz).

    Stalls count: a behaviour-cloned policy that brakes for a curve and then never
    drives on (speed input, "inertia") crashes nowhere and still fails its task.
    """

    hz = load_scenario(cfg.scenario)["episode"]["policy_frequency"]
    jobs = [(cfg.scenario, cfg.select_seed + i, "dagger", (cfg.arch, arch_kwargs, state, 0.0), teacher_kwargs(cfg))
            for i in range(cfg.select_episodes)]
    return sum(bool(crash or off or stalled(speeds, hz))
               for _, speeds, _, crash, off in episodes(jobs, cfg.workers, "validation"))


def shipped_state(model, average: WeightAverage | None) -> dict:
    """The weights that drive (DAgger rollouts) and ship: the average when there is one."""
    if average is None:
        return {k: v.clone() for k, v in model.state_dict().items()}
    return {k: v.clone() for k, v in average.state.items()}


def _save_data(path: Path, data) -> None:
    tmp = partial_path(path)
    with open_new(tmp) as fh:
        torch.save({"frames": data[0], "speeds": data[1], "labels": data[2]}, fh)
    os.replace(tmp, path)


def _jsonable(d):
    return json.loads(json.dumps(d, default=list))
