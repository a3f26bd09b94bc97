"""The episodes training drives and the data they give.

The teacher's demonstrations: clean episodes, plus episodes in which noise is added to the *executed*
action while each frame keeps the clean expert label (DART; the policy sees recoveries from states the
clean expert never visits), plus any recordings. DAgger rounds: the policy drives, the expert labels every
visited frame, the data are aggregated. Validation: the policy drives unseen seeds, failures are counted.
The aggregated data live beside the checkpoint in ``train_data.pt``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from uniada_sim.atomic import open_new, partial_path
from uniada_sim.perturb import apply_perturbation, uniform_noise
from uniada_sim.policies.checkpoint import RunState
from uniada_sim.policies.fitting import shipped_state
from uniada_sim.policies.models import build_model
from uniada_sim.policies.train_config import TrainConfig, teacher_kwargs
from uniada_sim.sim.config import load_scenario
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.expert import ExpertConfig, ExpertDriver
from uniada_sim.sim.outcomes import stalled
from uniada_sim.sim.rollout import ExpertPolicy, run_episode
from uniada_sim.storage.recording import Recording
from uniada_sim.workers import pool as worker_pool


# -- episodes -----------------------------------------------------------------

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


# -- the stages' data ---------------------------------------------------------

def demonstrations(cfg: TrainConfig, data_path: Path, log):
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
    save_data(data_path, (f, s, lab))
    return f, s, lab


def dagger_round(cfg: TrainConfig, run: RunState, arch_kwargs: dict, k: int, stage: str, data, data_path: Path, log):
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
    save_data(data_path, data)
    return data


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


# -- train_data.pt ------------------------------------------------------------

def load_data(path: Path):
    d = torch.load(path, weights_only=True)
    return d["frames"], d["speeds"], d["labels"]


def save_data(path: Path, data) -> None:
    tmp = partial_path(path)
    with open_new(tmp) as fh:
        torch.save({"frames": data[0], "speeds": data[1], "labels": data[2]}, fh)
    os.replace(tmp, path)
