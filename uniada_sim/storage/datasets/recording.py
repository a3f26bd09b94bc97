"""The project's own recordings: ``recording:PATH`` (episode 0) or ``recording:PATH#EPISODE``."""
from __future__ import annotations

from pathlib import Path

from uniada_sim.storage.clip import Clip
from uniada_sim.storage.datasets.base import DatasetError
from uniada_sim.storage.recording import Recording, RecordingError


def load(path: Path) -> Clip:
    episode = 0
    if "#" in path.name:
        name, _, ep = path.name.partition("#")
        path, episode = path.with_name(name), int(ep)
    try:
        with Recording(path) as rec:
            ep = rec.episode(episode)
            frames, speeds, labels = ep.frames[()], ep.speeds, ep.labels
    except (RecordingError, IndexError) as err:
        raise DatasetError(str(err)) from None
    return Clip(f"{path.stem}#{episode}", frames, source=f"recording:{path}#{episode}", labels={"speed_ms": speeds.astype(float), "label_acc": labels[:, 0], "label_steer": labels[:, 1]}, names=[str(i) for i in range(len(frames))])
