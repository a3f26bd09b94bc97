"""UniAda step cost: vs the bare forward + C backward passes, and vs a literal per-image loop.

Usage: python benchmarks/attack_step.py [--agent highway-pilotnet] [--frames 60] [--epochs 250] [--device cpu]
Prints:
  * ratio UniAda step / bare (one forward + C backward passes on the same batch); target <= 1.25
  * speedup over a literal per-image-loop implementation of Algorithm 1 (one forward and C
    backward passes per image, as the pseudo-code is written)
  * wall time of a full 250-epoch search on a 60-frame clip
Frames come from one expert episode of the agent's scenario (recorded on the spot).
"""
from __future__ import annotations

import argparse
import time

import torch

from uniada_sim.policies.agents import load_agent
from uniada_sim.attacks.base import exp_loss
from uniada_sim.attacks.uniada import UniAda
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.rollout import ExpertPolicy, run_episode


def bare_steps(model, x_ori, speeds, clean, bs, steps, c=2):
    """Only the unavoidable work: a forward and C backward passes per mini-batch."""
    n = x_ori.shape[0]
    t = time.perf_counter()
    for k in range(steps):
        idx = torch.arange(k * bs, k * bs + bs) % n
        xb = x_ori[idx].clone().requires_grad_(True)
        out = model(xb, speeds[idx])
        for j, col in enumerate((1, 0)[:c]):
            torch.autograd.grad(exp_loss(out[:, col], clean[idx, col], 1, 2.0).sum(), xb, retain_graph=j < c - 1)
    return (time.perf_counter() - t) / steps


def loop_steps(att, x_ori, speeds, clean, bs, steps):
    """Algorithm 1 read literally: per image, a forward and C backward passes; then G and AWS."""
    n = x_ori.shape[0]
    a = torch.tensor([0.5, 0.5])
    tau = torch.zeros_like(x_ori[0])
    l0 = torch.full((2,), 0.5)
    t = time.perf_counter()
    for k in range(steps):
        grads, losses = [[], []], [[], []]
        for i in (torch.arange(k * bs, k * bs + bs) % n).tolist():
            xi = (x_ori[i:i + 1] + tau).clamp(0, 255).requires_grad_(True)
            out = att.model(xi, speeds[i:i + 1])
            for j, col in enumerate((1, 0)):
                loss = exp_loss(out[:, col], clean[i:i + 1, col], 1, att.beta)
                (g,) = torch.autograd.grad(loss.sum(), xi, retain_graph=j == 0)
                grads[j].append(g[0])
                losses[j].append(loss.detach()[0])
        g_t = torch.stack([torch.stack(g) for g in grads])
        l_t = torch.stack([torch.stack(v) for v in losses])
        big = att.floor((a.view(2, 1, 1, 1, 1) * g_t).sum(0).mean(0))
        scale = 255.0 if att.grad_space == "unit" else 1.0   # the same update as UniAda._run
        tau = ((tau / scale - att.lr * big * scale) * scale).clamp(-att.eps, att.eps)
        a = att.aws_update(a, g_t, l_t, l0, att.lr_grad)
    return (time.perf_counter() - t) / steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="highway-pilotnet")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--epochs", type=int, default=250)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    agent = load_agent(args.agent, device=args.device)
    env = CameraDrivingEnv(agent.config["scenario"])
    ep = run_episode(env, ExpertPolicy(), seed=4242, max_steps=args.frames)
    frames, speeds = ep.frames[:args.frames], ep.speeds[:args.frames]
    dev = torch.device(args.device)
    att = UniAda(agent.model, eps=2.0, epochs=args.epochs, device=args.device, trace_every=10 ** 9)
    f, s = att.prepare(frames, speeds)
    x_ori, clean = f.float(), att.predict(f, s)
    steps_per_epoch = -(-len(frames) // att.bs)

    # warm-up, then the three measurements interleaved twice
    UniAda(agent.model, eps=2.0, epochs=1, device=args.device).generate(frames, speeds)
    t_uni, t_bare, t_loop = [], [], []
    for _ in range(2):
        t = time.perf_counter()
        UniAda(agent.model, eps=2.0, epochs=5, device=args.device, trace_every=10 ** 9).generate(frames, speeds)
        t_uni.append((time.perf_counter() - t) / (5 * steps_per_epoch))
        t_bare.append(bare_steps(agent.model, x_ori, s, clean, att.bs, 5 * steps_per_epoch))
        t_loop.append(loop_steps(att, x_ori, s, clean, att.bs, 2 * steps_per_epoch))
    uni, bare, loop = min(t_uni), min(t_bare), min(t_loop)
    print(f"agent={agent.name} device={dev} frames={len(frames)} bs={att.bs} threads={torch.get_num_threads()}")
    print(f"bare forward + 2 backward per mini-batch: {1000 * bare:.2f} ms")
    print(f"UniAda step (batched per-image grads):   {1000 * uni:.2f} ms   ratio {uni / bare:.3f} (target <= 1.25)")
    print(f"literal per-image loop step:             {1000 * loop:.2f} ms   speedup {loop / uni:.2f}x")
    t = time.perf_counter()
    res = UniAda(agent.model, eps=2.0, epochs=args.epochs, device=args.device).generate(frames, speeds)
    wall = time.perf_counter() - t
    print(f"full search: {args.epochs} epochs x {steps_per_epoch} steps on {len(frames)} frames: {wall:.1f} s "
          f"(default settings, preset authors: max |tau| {res.stats['max_abs_over_eps']:.2f} x eps, "
          f"{100 * res.stats['survival']:.0f}% of pixel values survive uint8 rounding)")


if __name__ == "__main__":
    main()
