"""docs/surfaces.png: each world-surface kind seen from the car (dashcam, 88x200) and, for the ground
surfaces, in the top view (64x128), plus an optimised texture if one is given.

Usage: python scripts/surface_gallery.py [--texture runs/world/....npz] [--out docs/surfaces.png]
The car drives straight at constant speed (seed 5); each panel is the first frame in which the surface
covers at least a third of the largest area it reaches, so that it is seen on the road ahead, not only
filling the bottom of the frame.
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from uniada_sim.atomic import write_bytes
from uniada_sim.sim.config import parse_surface_option
from uniada_sim.sim.env import CameraDrivingEnv

KINDS = [("road-patch, 10 m x 3.5 m (one lane), checker", "road-patch:ahead=30,length=10,width=3.5,texture=checker"),
         ("billboard, 6 m x 3 m, 2 m off the road, random", "billboard:ahead=45,width=6,height=3,texture=random,facing=15"),
         ("lines (Boloor et al.), 3 stripes 0.5 m, 30 deg", "lines:ahead=30,width=0.5,lines=3,gap=2,angle=30")]


def best_frame(scenario: str, spec: dict, texture=None, seed: int = 5, steps: int = 40) -> np.ndarray:
    env = CameraDrivingEnv(scenario)
    env.set_surfaces([spec], [texture])
    obs, info = env.reset(seed=seed)
    frames, areas = [], []
    for _ in range(steps):
        v = info.get("surfaces")
        frames.append(obs["image"])
        areas.append(0 if v is None else int(np.any(v["mask"], axis=0).sum()))
        obs, _, term, trunc, info = env.step([0.0, 0.0])
        if term or trunc:
            break
    env.close()
    areas = np.array(areas)
    if not areas.any():
        raise SystemExit(f"{spec['kind']}: never in view in {steps} steps")
    return frames[int(np.argmax(areas >= areas.max() / 3))]


def panel(frame: np.ndarray, caption: str, height: int = 264) -> np.ndarray:
    scale = height / frame.shape[0]
    big = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    bar = np.full((26, big.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, caption, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, big], axis=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texture", default=None, help="a world-texture .npz: adds its surface with that texture")
    ap.add_argument("--out", default="docs/surfaces.png")
    args = ap.parse_args()
    rows = []
    kinds = [(c, parse_surface_option(s), None) for c, s in KINDS]
    if args.texture:
        from uniada_sim.storage.texture import load_texture

        art = load_texture(args.texture)
        kinds.append((f"uniada-world texture for {art.metadata['agent']}", art.surface, art.texture))
    for caption, spec, tex in kinds:
        dash = panel(best_frame("highway-dashcam", spec, tex), f"dashcam: {caption}")
        if spec["kind"] != "billboard":
            top = panel(best_frame("highway", spec, tex), "top view")
        else:
            top = panel(np.full((64, 128, 3), 255, np.uint8), "top view: ground surfaces only")
        rows.append(np.concatenate([dash, np.full((dash.shape[0], 8, 3), 255, np.uint8), top], axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 8), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    img = np.concatenate(rows, axis=0)
    ok, png = cv2.imencode(".png", img[..., ::-1])
    write_bytes(args.out, png.tobytes())
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")


if __name__ == "__main__":
    main()
