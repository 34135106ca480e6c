"""Collector overhead: frames/s of CDPActor in a Collector over 4 envs, against a plain MLP actor,
and the bytes of actor state per collected frame.

    python benchmarks/collector.py [--quick]

Writes results/collector.md and collector.png.
"""
from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from _common import header, save_bars, write
from cdp import CDPActor, CDPConfig, CausalDiffusionPolicy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import make_pendulum  # noqa: E402


def frames_per_s(env_fn, actor, frames, n_envs=4):
    env = SerialEnv(n_envs, env_fn)
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=frames * 3,
                          auto_register_policy_transforms=True)
    it = iter(collector)
    next(it)  # warm-up batch
    t0 = time.perf_counter()
    n = 0
    for data in it:
        n += data.numel()
    dt = time.perf_counter() - t0
    collector.shutdown()
    return n / dt


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    frames = 80 if args.quick else 800
    size = dict(d_model=32, n_layers=2) if args.quick else dict(d_model=256, n_layers=8)
    env_fn = functools.partial(make_pendulum, 200)
    env = make_pendulum()
    rows = []
    mlp = TensorDictModule(torch.nn.Sequential(torch.nn.Flatten(-2), torch.nn.Linear(6, 64), torch.nn.Tanh(),
                                               torch.nn.Linear(64, 1)), in_keys=["observation"], out_keys=["action"])
    with torch.no_grad():
        base = frames_per_s(env_fn, mlp, frames)
    rows.append(("MLP actor", base, 0))
    for L, label in ((20, "CDPActor, history 20"), (0, "CDPActor, DP (history 0)")):
        cfg = CDPConfig(history=L, dropout=0.0, **size)
        torch.manual_seed(0)
        policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, cfg).eval()
        actor = CDPActor(policy)
        rows.append((label, frames_per_s(env_fn, actor, frames), actor.bytes_per_frame()))
        if L and not args.quick:
            policy.optimize_for_inference()  # compiles for the batch of 4 in the warm-up batch
            rows.append((label + ", optimize_for_inference", frames_per_s(env_fn, actor, frames),
                         actor.bytes_per_frame()))
            policy.optimize_for_inference(torch.bfloat16)  # the step in bf16, the actor and its state float32
            rows.append((label + ", optimize_for_inference(bf16)", frames_per_s(env_fn, actor, frames),
                         actor.bytes_per_frame()))
        cfg0 = cfg.replace(num_inference_steps=1)
        policy0 = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, cfg0).eval()
        actor0 = CDPActor(policy0)
        rows.append((label + ", 1 denoising step (bookkeeping bound)", frames_per_s(env_fn, actor0, frames),
                     actor0.bytes_per_frame()))
    lines = ["# Collector overhead\n", header(),
             f"- Pendulum-v1 (frame-stacked state) in a SerialEnv of 4, {frames} frames a batch; model width "
             f"{size['d_model']}, {size['n_layers']} layers, 10 DDIM steps unless said\n",
             "| actor | frames/s | vs MLP | state bytes per frame |", "|---|---|---|---|"]
    for name, fps, nbytes in rows:
        lines.append(f"| {name} | {fps:.0f} | {fps / base:.0%} | {nbytes:,} |")
    name = "collector_quick" if args.quick else "collector"
    lines.append(save_bars(name, [r[0] for r in rows], [r[1] for r in rows], "frames/s", horizontal=True))
    write(name, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
