"""Bytes per recorded frame vs raw uint8, and a lossless check.

Usage: python benchmarks/recording_size.py [--scenario highway] [--episodes 3]
Target: at least 10x smaller than raw, bit-exact on read-back.
"""
from __future__ import annotations

import argparse
import os
import tempfile

import numpy as np

from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.storage.recording import Recording, RecordingWriter
from uniada_sim.sim.rollout import ExpertPolicy, run_episode


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="highway")
    ap.add_argument("--episodes", type=int, default=3)
    args = ap.parse_args()
    env = CameraDrivingEnv(args.scenario)
    eps = [run_episode(env, ExpertPolicy(), seed=s) for s in range(args.episodes)]
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "r.h5")
        with RecordingWriter(path, env.scenario, 0, "expert", env.frame_shape) as w:
            for ep in eps:
                w.write(ep)
        size = os.path.getsize(path)
        with Recording(path) as rec:
            exact = all(np.array_equal(r.frames[()], e.frames) for r, e in zip(rec, eps))
            frames = rec.total_frames
    raw = int(np.prod(env.frame_shape))
    print(f"scenario={args.scenario} frames={frames} frame={env.frame_shape}")
    print(f"raw uint8: {raw} B/frame; recorded (whole file): {size / frames:.0f} B/frame")
    print(f"ratio raw/recorded: {raw * frames / size:.1f}x (target >= 10x); lossless: {exact}")


if __name__ == "__main__":
    main()
