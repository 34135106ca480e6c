"""Time per action chunk: CDP (history 20, cached) against the DP baseline (history 0), equal size.

    python benchmarks/latency.py [--quick]

float32 and bf16 weights, eager and ``optimize_for_inference`` (the compiled denoising step with the
weights frozen in). Writes results/latency.md and latency.png.
"""
from __future__ import annotations

import argparse

import torch

from _common import fmt, header, optimize, save_bars, time_ms, write
from cdp import CDPConfig
from cdp.modules import DiffusionSampler
from cdp.modules import steady_ar_step


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
    rounds, iters = (1, 2) if args.quick else (3, 20)
    rows = []
    for name, L in (("CDP", 20), ("DP", 0)):
        # bfloat16 is the users' one path: optimize_for_inference(torch.bfloat16) on the float32 module.
        for dtype, compiled in ((torch.float32, False),) + (() if args.quick else ((torch.float32, True),
                                                                                   (torch.bfloat16, True))):
            cfg = CDPConfig(history=L, chunk=4, n_valid=8, n_redundant=4, n_heads=4, cyclic_period=32,
                            dropout=0.0, **size)
            torch.manual_seed(0)
            sampler = DiffusionSampler(action_dim=4, config=cfg).eval()
            if compiled:
                optimize(sampler, None if dtype == torch.float32 else dtype)
            run = steady_ar_step(sampler, 1, use_cache=True)
            try:
                t = time_ms(run, rounds, iters, warmup=5 if compiled else 2)
            except Exception as err:  # a compile failure is a result too
                rows.append((name, str(dtype).split(".")[-1], compiled, None, f"failed: {type(err).__name__}"))
                continue
            rows.append((name, str(dtype).split(".")[-1], compiled, t, ""))
    lines = ["# Latency per action chunk (one AR step, 8 actions)\n", header("float32 / bfloat16 (optimize_for_inference(torch.bfloat16))"),
             "- width 256, 8 layers, 4 heads, 8 + 4 targets, 10 DDIM steps, batch 1; CDP: history 20, chunk 4, cached\n",
             "| policy | dtype | optimize_for_inference | ms per chunk | note |", "|---|---|---|---|---|"]
    for name, dt, comp, t, note in rows:
        lines.append(f"| {name} | {dt} | {'on' if comp else 'off'} | {fmt(t) if t else '-'} | {note} |")
    name = "latency_quick" if args.quick else "latency"
    lines.append(save_bars(name, [f"{n} {d}{' opt.' if c else ''}" for n, d, c, t, _ in rows if t],
                           [t[0] for *_, t, _ in rows if t], "ms per chunk", horizontal=True))
    write(name, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
