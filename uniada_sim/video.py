"""``--video FILE.mp4``: one seed driven under every condition, camera views side by side.

Each condition is one panel: the frame the victim saw (the perturbed frame under attack), scaled up
without smoothing, with the victim's steering on the clean frame (green) and on the attacked frame
(red; the executed one) drawn from the ego, and a caption with the step, the time, the speed and
both steering angles. The step a crash or an off-road exit happens turns the panel's border red and
names the event; an episode that ended keeps its last frame, marked, until the longest one ends.
Episodes are replayed in this process with the same seeds as the evaluation, so they are the
episodes the report counts. The red arrow's difference from the green one is drawn ``EXAGGERATE``
times larger (a 0.5° shift would not show), and the caption gives both angles and their difference.
Written as H.264 (yuv420p, which browsers play) through imageio-ffmpeg (the ``video`` extra) at the
policy frequency, else with OpenCV's ``mp4v`` and a warning; atomically (a ``.partial`` file renamed
at the end).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
from uniada_sim.errors import warn
from uniada_sim.evaluation.replay import drive_condition
from uniada_sim.sim.camera import steering_arrow
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.atomic import partial_path

GREEN, RED, WHITE = (40, 200, 40), (255, 60, 60), (255, 255, 255)
CAPTION_H = 34
EXAGGERATE = 10  # the attacked arrow's angle: clean + EXAGGERATE x (attacked - clean)


def _drive(victim, scenario: str, seed: int, condition, allow_transfer: bool, directions):
    """Per step: (frame the victim saw uint8, clean action, executed action, speed, info)."""

    env = CameraDrivingEnv(scenario)
    steps = []

    def watch(driver):
        def hook(t, obs, executed, label, info):
            seen = np.clip(np.round(driver.last_perturbed), 0, 255).astype(np.uint8)
            steps.append((seen, np.asarray(label), np.asarray(executed), float(obs["speed"][0]), dict(info)))
        return hook

    drive_condition(env, victim, condition, seed, directions=directions, allow_transfer=allow_transfer, watch=watch)
    base = env.unwrapped
    return steps, base.policy_frequency, math.degrees(base.steering_range[1]), base.scenario["camera"]


def _panel(step, t: int, name: str, scale: int, steer_deg: float, camera: dict, freq: float, failed_at,
           event: str | None, attacked: bool) -> np.ndarray:
    frame, clean, executed, speed, _ = step
    h, w, _ = frame.shape
    img = cv2.resize(frame, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    length = 0.35 * min(w, 2 * h) * scale
    shown = float(clean[1]) + EXAGGERATE * (float(executed[1]) - float(clean[1]))
    for steer, colour, thick in ((float(clean[1]), GREEN, 3), (shown, RED, 2)) if attacked else ((float(clean[1]), GREEN, 3),):
        (ox, oy), (dx, dy) = steering_arrow(camera, w * scale, h * scale, steer * math.radians(steer_deg), length)
        cv2.arrowedLine(img, (int(ox), int(oy)), (int(ox + dx), int(oy + dy)), colour, thick, cv2.LINE_AA,
                        tipLength=0.15)
    caption = np.zeros((CAPTION_H, img.shape[1], 3), np.uint8)
    cv2.putText(caption, name, (6, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1, cv2.LINE_AA)
    text = (f"t {t / freq:5.1f} s  {speed * 3.6:5.1f} km/h  steer {float(clean[1]) * steer_deg:+5.1f} deg"
            + (f" -> {float(executed[1]) * steer_deg:+5.1f} (d {(float(executed[1]) - float(clean[1])) * steer_deg:+.2f})"
               if attacked else ""))
    cv2.putText(caption, text, (6, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.4, WHITE, 1, cv2.LINE_AA)
    out = np.concatenate([caption, img], 0)
    if failed_at is not None and t >= failed_at:
        cv2.rectangle(out, (0, 0), (out.shape[1] - 1, out.shape[0] - 1), RED, 4)
        _banner(out, f"{event} at {(failed_at + 1) / freq:.1f} s", RED)
    return out


def _banner(img: np.ndarray, text: str, colour) -> None:
    """Text on a dark box at the bottom left of a panel (readable on any frame)."""
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.8, 2)
    y = img.shape[0] - 12
    cv2.rectangle(img, (6, y - th - 8), (16 + tw, y + 6), (0, 0, 0), -1)
    cv2.putText(img, text, (11, y), cv2.FONT_HERSHEY_SIMPLEX, 0.8, colour, 2, cv2.LINE_AA)


LEGEND = (f"green: the victim's steering on the clean frame   red: on the attacked frame (executed), its "
          f"difference from green drawn x{EXAGGERATE}")


def write_video(path: str | Path, victim, scenario: str, seed: int, conds, directions=None,
                allow_transfer: bool = False, scale: int | None = None) -> Path:
    """Drive ``seed`` under each of ``conds`` (Conditions) and write the MP4."""
    path = Path(path)
    if path.suffix.lower() != ".mp4":
        raise ValueError(f"--video {path}: expected a file name ending in .mp4")
    runs = []
    for c in conds:
        steps, freq, steer_deg, camera = _drive(victim, scenario, seed, c, allow_transfer, directions)
        fail = [i for i, s in enumerate(steps) if s[4].get("crashed") or s[4].get("offroad")]
        first = fail[0] if fail else None
        event = None if first is None else ("CRASH" if steps[first][4].get("crashed") else "OFF-ROAD")
        runs.append((f"{c.name} (seed {seed})", c.mode != "clean", steps, first, event))
    h, w, _ = runs[0][2][0][0].shape
    scale = scale or max(1, round(360 / max(h, 1)))
    length = max(len(r[2]) for r in runs)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(path, f"{path.stem}.partial-{os.getpid()}.mp4")  # per process: two runs never share one
    writer = None
    try:
        for t in range(length):
            panels = []
            for title, attacked, steps, first, event in runs:
                i = min(t, len(steps) - 1)
                p = _panel(steps[i], i, title, scale, steer_deg, camera, freq, first, event, attacked)
                if t >= len(steps) and first is None:  # ended without failing: say so
                    _banner(p, "episode over, no failure", WHITE)
                panels.append(p)
            gap = np.full((panels[0].shape[0], 6, 3), 30, np.uint8)
            frame = np.concatenate([x for p in panels for x in (p, gap)][:-1], 1)
            legend = np.zeros((22, frame.shape[1], 3), np.uint8)
            cv2.putText(legend, LEGEND, (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1, cv2.LINE_AA)
            frame = np.concatenate([frame, legend], 0)
            frame = np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)))  # H.264: even sizes
            if writer is None:
                writer = _Writer(tmp, path, float(freq), frame.shape[1], frame.shape[0])
            writer.write(frame)
    except BaseException:
        if writer is not None:
            writer.close()
        tmp.unlink(missing_ok=True)
        raise
    writer.close()
    os.replace(tmp, path)
    return path


class _Writer:
    """H.264 through imageio-ffmpeg when it is installed, else OpenCV's mp4v (with one warning line)."""

    def __init__(self, tmp: Path, path: Path, fps: float, width: int, height: int):
        try:
            import imageio_ffmpeg
        except ImportError:
            imageio_ffmpeg = None
        self.codec = "h264" if imageio_ffmpeg is not None else "mp4v"
        if imageio_ffmpeg is not None:
            self.gen = imageio_ffmpeg.write_frames(str(tmp), (width, height), fps=fps, codec="libx264",
                                                   pix_fmt_out="yuv420p", macro_block_size=1,
                                                   output_params=["-crf", "18"], ffmpeg_log_level="error")
            self.gen.send(None)
        else:
            warn(f"--video {path}: imageio-ffmpeg is not installed, so the video is mp4v, which browsers do not play; "
                 "pip install -e '.[video]' gives H.264")
            self.cv = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
            if not self.cv.isOpened():
                raise RuntimeError(f"--video {path}: OpenCV cannot open an MP4 writer here")

    def write(self, frame: np.ndarray) -> None:
        if self.codec == "h264":
            self.gen.send(np.ascontiguousarray(frame))
        else:
            self.cv.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self.codec == "h264":
            self.gen.close()
        else:
            self.cv.release()
