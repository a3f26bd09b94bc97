"""Policy cost: training throughput and inference latency vs an env step.

Usage: python benchmarks/policy_cost.py [--agent highway-pilotnet] [--steps 100]
Prints frames/s of a training step (batch 64, augmentation included), the
latency of one frame at inference (1 thread, as in rollout workers) and its
ratio to one camera-env step (target: at most 0.10).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from uniada_sim.policies.agents import load_agent
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.policies.models import build_model
from uniada_sim.policies.fitting import augment, loss_fn
from uniada_sim.policies.train_config import TrainConfig


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="highway-pilotnet")
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    agent = load_agent(args.agent)
    env = CameraDrivingEnv(agent.config["scenario"])
    obs, _ = env.reset(seed=0)
    t = time.perf_counter()
    for _ in range(args.steps):
        obs, _, term, trunc, _ = env.step(np.array([0.0, 0.0]))
        if term or trunc:
            obs, _ = env.reset(seed=1)
    env_ms = 1000 * (time.perf_counter() - t) / args.steps

    torch.set_num_threads(1)
    x = torch.as_tensor(obs["image"]).float()[None]
    s = torch.tensor([20.0])
    with torch.no_grad():
        for _ in range(10):
            agent.model(x, s)
        t = time.perf_counter()
        for _ in range(args.steps):
            agent.model(x, s)
    inf_ms = 1000 * (time.perf_counter() - t) / args.steps

    torch.set_num_threads(2)
    cfg = TrainConfig()
    model = build_model(agent.config["arch"], **agent.config["arch_kwargs"])
    opt = torch.optim.Adam(model.parameters())
    g = torch.Generator().manual_seed(0)
    xb = torch.randint(0, 256, (64, *agent.frame_shape), dtype=torch.uint8)
    sb, lb = torch.rand(64) * 30, torch.rand(64, 2) * 2 - 1
    n = 20
    t = time.perf_counter()
    for _ in range(n):
        loss, _ = loss_fn(model, augment(xb.float(), cfg, g), sb, lb, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    fps = 64 * n / (time.perf_counter() - t)
    print(f"agent={agent.name} arch={agent.config['arch']} frame={agent.frame_shape}")
    print(f"training throughput: {fps:.0f} frames/s (batch 64, 2 threads, augmentation included)")
    print(f"inference: {inf_ms:.2f} ms/frame (1 thread); env step: {env_ms:.2f} ms")
    print(f"ratio inference/env step: {inf_ms / env_ms:.3f} (target <= 0.10)")


if __name__ == "__main__":
    main()
