"""docs/dashcam-views.png: four dashcam frames the README shows (straight road, car ahead, lane change, curve).

Usage: python scripts/dashcam_gallery.py [--out docs/dashcam-views.png]
The expert drives; frames are picked by what happens (the closest lead vehicle, the step the lane index
changes, the largest heading rate on the racetrack), each shown x3 without smoothing under a caption.
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from uniada_sim.atomic import write_bytes
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.expert import ExpertConfig
from uniada_sim.sim.rollout import ExpertPolicy, run_episode


def drive(scenario: str, seed: int, lane_changes: bool, steps: int):
    env = CameraDrivingEnv(scenario)
    infos = []
    ep = run_episode(env, ExpertPolicy(ExpertConfig(lane_changes=lane_changes)), seed=seed, max_steps=steps,
                     on_step=lambda t, obs, a, lab, info: infos.append(info))
    return ep, infos


def panel(frame: np.ndarray, caption: str, scale: int = 3) -> np.ndarray:
    big = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    bar = np.full((28, big.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, caption, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, big], axis=0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/dashcam-views.png")
    args = ap.parse_args()
    ep, infos = drive("highway-dashcam", 3, lane_changes=True, steps=200)
    gaps = np.array([i["lead_gap"] for i in infos])
    lanes = [i["lane_index"] for i in infos]
    change = next((t for t in range(1, len(lanes)) if lanes[t] != lanes[t - 1]), None)
    ahead = int(np.argmin(np.where(np.isfinite(gaps) & (gaps > 6), gaps, np.inf)))
    panels = [panel(ep.frames[0], "highway, straight (t = 0 s)"),
              panel(ep.frames[ahead + 1], f"car ahead, gap {gaps[ahead]:.0f} m (t = {(ahead + 1) / 5:.1f} s)")]
    if change is not None:
        panels.append(panel(ep.frames[change], f"lane change (t = {change / 5:.1f} s)"))
    rt, rinfos = drive("racetrack-dashcam", 0, lane_changes=False, steps=150)
    rate = np.abs(np.diff(np.unwrap(rt.poses[:, 2])))
    bend = int(np.argmax(rate)) if len(rate) else 0
    panels.append(panel(rt.frames[bend], f"racetrack curve (t = {bend / 5:.1f} s)"))
    while len(panels) < 4:
        panels.append(np.full_like(panels[0], 255))
    rows = [np.concatenate(panels[i:i + 2], axis=1) for i in (0, 2)]
    img = np.concatenate(rows, axis=0)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    write_bytes(args.out, png.tobytes())
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]}); lane change at step {change}, lead gap "
          f"{gaps[ahead]:.1f} m at step {ahead}, racetrack bend at step {bend}")


if __name__ == "__main__":
    main()
