"""``uniada-sim record``: the expert drives; lossless recordings of the camera frames, resumable."""
from __future__ import annotations

from pathlib import Path
import json

from uniada_sim.errors import Interrupted
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.expert import ExpertConfig
from uniada_sim.sim.rollout import ExpertPolicy, run_episode
from uniada_sim.storage.recording import RecordingWriter


def record(scenario: str, episodes: int, seed: int = 0, out: Path | None = None, noise_std: float = 0.0,
           resume: bool = False, overwrite: bool = False, hook_for=None) -> Path:
    """The expert drives ``episodes`` seeded episodes into a lossless HDF5 recording (resumable).
    ``hook_for(i, env, driver)`` may return an ``on_step`` callback for episode ``i`` (rerun logging)."""
    from tqdm import tqdm

    driver = ExpertPolicy(ExpertConfig(noise_std=noise_std))
    out = out or Path("recordings") / f"{Path(scenario).stem}-expert.h5"
    try:  # a Ctrl-C while the env starts: nothing was written yet, and the line says so
        env = CameraDrivingEnv(scenario)
        writer = RecordingWriter(out, env.scenario, seed, driver.name, env.frame_shape, resume=resume,
                                 overwrite=overwrite)
    except KeyboardInterrupt:
        raise Interrupted(f"interrupted while starting: nothing written to {out}; run the same command again") \
            from None
    start, summaries = writer.episodes_written, []
    try:
        for i in tqdm(range(start, episodes), desc=f"record {scenario}", unit="episode", initial=start,
                      total=episodes):
            ep = run_episode(env, driver, seed=seed + i, on_step=hook_for(i, env, driver) if hook_for else None)
            writer.write(ep)
            summaries.append(ep.summary())
    except KeyboardInterrupt:
        n = writer.episodes_written
        writer.close(complete=False)
        raise Interrupted(f"interrupted: {out} keeps its {n} completed episodes; rerun with --resume to finish") \
            from None
    except BaseException:  # any other failure: the finished episodes stay resumable and the lock is released
        writer.close(complete=False)
        raise
    writer.close(complete=True)
    for s in summaries:
        print(json.dumps(s))
    print(f"wrote {out} ({episodes} episodes)")
    return out
