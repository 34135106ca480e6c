"""Training throughput: samples/s and ms per optimiser step at batch 64, the official model size.

    python benchmarks/train_throughput.py [--quick]

History 32 + 8 targets (40 tokens a sample), chunk 8, width 256, 8 layers, 4 heads,
state observations; float32 and bf16 autocast, eager and ``torch.compile``d loss. The FLOP count of the step (matmuls
of the transformer, forward x 3 for forward + backward) is printed beside it.
Writes results/train_throughput.md and train_throughput.png.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from _common import header, save_bars, time_ms, write
from cdp import CDPConfig, CausalDiffusionPolicy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import window_batch  # noqa: E402


def step_flops(cfg, B, obs_dim=39, T_mem=2):
    """Matmul FLOPs of one forward + backward (3x forward) of the transformer on a batch."""
    D, L, M = cfg.d_model, cfg.history, cfg.horizon
    T = L + M
    S = 1 + T_mem
    per_token = 2 * D * (3 * D + D + D + 2 * D + D + 2 * cfg.mlp_ratio * D)  # qkv, proj, q, kv(memory), proj, mlp
    attn = 2 * 2 * T * T * D + 2 * 2 * T * S * D
    fwd = cfg.n_layers * (B * T * per_token + B * attn)
    return 3 * fwd


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    size = dict(d_model=32, n_layers=2) if args.quick else dict(d_model=256, n_layers=8)
    B = 8 if args.quick else 64
    rounds, iters = (1, 1) if args.quick else (3, 5)
    cfg = CDPConfig(history=32, chunk=8, n_valid=8, n_redundant=0, n_heads=4, cyclic_period=40, dropout=0.0, **size)
    from torchrl.data import Composite, Unbounded

    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 39))), Unbounded(shape=(4,)), cfg)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, fused=True)  # as cdp.train.Trainer
    batch = window_batch(cfg, {"observation": (39,)}, 4, B, generator=torch.Generator().manual_seed(0))
    a = torch.randn(1024, 1024)
    gf32 = 2 * 1024 ** 3 / (time_ms(lambda: a @ a, 3, 5)[0] / 1e3) / 1e9
    rows = []
    compiled_loss = torch.compile(policy.loss)  # what TrainConfig(compile=True) does
    for compiled in ((False,) if args.quick else (False, True)):
        for bf16 in (False, True):
            loss_fn = compiled_loss if compiled else policy.loss

            def step():
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    loss = loss_fn(batch)["loss"]
                opt.zero_grad()
                loss.backward()
                opt.step()

            t = time_ms(step, rounds, iters, warmup=3 if compiled else 2)
            rows.append((("bf16 autocast" if bf16 else "float32") + (", torch.compile" if compiled else ""), t))
    flops = step_flops(cfg, B)
    lines = ["# Training throughput\n", header("float32 / bf16 autocast"),
             f"- batch {B}, history 32 + 8 targets, chunk 8, width {cfg.d_model}, {cfg.n_layers} layers, state obs (39-d)",
             f"- transformer matmul FLOPs per step (fwd + bwd): {flops / 1e9:.1f} GFLOP; a 1024-cube float32 matmul "
             f"runs at {gf32:.0f} GFLOP/s here, so the FLOP count allows {flops / gf32 / 1e6:.0f} ms a step in float32\n",
             "| precision | ms per step | samples/s | achieved GFLOP/s |", "|---|---|---|---|"]
    for name, t in rows:
        lines.append(f"| {name} | {t[0]:.0f} ({t[1]:.0f}-{t[2]:.0f}) | {B / t[0] * 1e3:.0f} | {flops / t[0] / 1e6:.0f} |")
    name = "train_throughput_quick" if args.quick else "train_throughput"
    lines.append(save_bars(name, [r[0] for r in rows] + ["FLOP bound (fp32)"],
                           [r[1][0] for r in rows] + [flops / gf32 / 1e6], "ms per optimiser step"))
    write(name, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
