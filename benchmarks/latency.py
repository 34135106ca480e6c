"""Time per action chunk: CDP (history 20, cached) against the DP baseline (history 0), equal size.

    python benchmarks/latency.py [--quick] [--rounds 5]

float32 eager, ``optimize_for_inference()`` (the compiled denoising step with the weights frozen in) and
``optimize_for_inference(torch.bfloat16)``; all six steps timed in interleaved rounds, so CDP / DP is read
from the same rounds. Writes results/latency.md and latency.png.
"""
from __future__ import annotations

import argparse
import statistics

import torch

from _common import cpu_isa, fmt, header, interleaved, optimize, positive_int, save_bars, set_threads, summary, write
from cdp import CDPConfig
from cdp.modules import DiffusionSampler
from cdp.modules import steady_ar_step


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a tiny model, eager only (for the test suite)")
    p.add_argument("--rounds", type=positive_int, default=5, help="interleaved rounds (about 1 s a step a round)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch threads (default: as torch starts, one a usable core)")
    args = p.parse_args()
    if args.threads:
        set_threads(args.threads)
    size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
    # bfloat16 is the users' one path: optimize_for_inference(torch.bfloat16) on the float32 module.
    settings = (("float32", False),) + (() if args.quick else (("float32", True), ("bfloat16", True)))
    steps = {}
    for name, L in (("CDP", 20), ("DP", 0)):
        for dtype, compiled in settings:
            cfg = CDPConfig(history=L, chunk=4, n_valid=8, n_redundant=4, n_heads=4, cyclic_period=32,
                            dropout=0.0, **size)
            torch.manual_seed(0)
            sampler = DiffusionSampler(action_dim=4, config=cfg).eval()
            if compiled:
                optimize(sampler, None if dtype == "float32" else getattr(torch, dtype))
            steps[name, dtype, compiled] = steady_ar_step(sampler, 1, use_cache=True)
    times = interleaved(steps, 1 if args.quick else args.rounds)  # the compiled steps compile at their first call
    lines = ["# Latency per action chunk (one AR step, 8 actions)\n",
             header("float32 / bfloat16 (optimize_for_inference(torch.bfloat16))"),
             f"- width {size['d_model']}, {size['n_layers']} layer(s), 4 heads, 8 + 4 targets, 10 DDIM steps, batch 1; "
             f"CDP: history 20, chunk 4, cached; DP: history 0; CPU ISA: {cpu_isa()}\n",
             f"- ms: median (min-max) of {1 if args.quick else args.rounds} interleaved rounds, about 1 s a step a "
             "round, the order rotating; CDP / DP: the two steps' ratio in each round, median\n",
             "| policy | dtype | optimize_for_inference | ms per chunk | CDP / DP |", "|---|---|---|---|---|"]
    for (name, dtype, compiled), t in times.items():
        ratio = statistics.median(c / d for c, d in zip(t, times["DP", dtype, compiled]))
        lines.append(f"| {name} | {dtype} | {'on' if compiled else 'off'} | {fmt(summary(t))} | "
                     f"{f'{ratio:.2f}x' if name == 'CDP' else ''} |")
    name = "latency_quick" if args.quick else "latency"
    lines.append(save_bars(name, [f"{n} {d}{' opt.' if c else ''}" for n, d, c in times],
                           [statistics.median(t) for t in times.values()], "ms per chunk", horizontal=True))
    write(name, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
