"""Per-AR-step latency of CDP with and without the history cache, against the history length.

    python benchmarks/kv_cache.py [--quick] [--rounds 3] [--iters 20]

Writes benchmarks/results/kv_cache.md and kv_cache.png.
"""
from __future__ import annotations

import argparse

import torch

from _common import RESULTS, fmt, header, optimize, time_ms, write
from cdp import CDPConfig
from cdp.modules import DiffusionSampler, steady_ar_step


def predicted(cfg) -> float:
    """Speed-up the token counts predict: all L + M tokens per step, against M per step plus n_valid once."""
    K, L, M = cfg.num_inference_steps, cfg.history, cfg.horizon
    return K * (L + M) / (K * M + min(cfg.n_valid, L))


def measure(cfg, B, rounds, iters, optimized=False, dtype=torch.float32):
    """bfloat16 is the users' one path: ``optimize_for_inference(torch.bfloat16)`` on the float32 module."""
    torch.manual_seed(0)
    sampler = DiffusionSampler(action_dim=4, config=cfg).eval()
    if optimized:
        optimize(sampler, None if dtype == torch.float32 else dtype)
    cached = time_ms(steady_ar_step(sampler, B, True), rounds, iters)
    uncached = time_ms(steady_ar_step(sampler, B, False), rounds, iters)
    return cached, uncached


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="a tiny setting (for the test suite)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--iters", type=int, default=20)
    args = p.parse_args()
    histories = [8, 16] if args.quick else [8, 16, 32, 64, 128, 256]
    batches = [1] if args.quick else [1, 16]
    size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
    rounds, iters = (1, 2) if args.quick else (args.rounds, args.iters)
    rows, curves = [], {}
    for B in batches:
        for L in histories:
            cfg = CDPConfig(history=L, chunk=8, n_valid=8, n_redundant=4, n_heads=4, cyclic_period=L + 12,
                            num_inference_steps=10, dropout=0.0, **size)
            cached, uncached = measure(cfg, B, rounds, iters)
            rows.append(("default", B, L, 10, cached, uncached, predicted(cfg)))
            curves.setdefault(f"batch {B}", []).append((L, cached[0], uncached[0]))
            if B == 1 and not args.quick:  # the deployment path: both paths compiled, weights frozen in
                cached, uncached = measure(cfg, B, rounds, iters, optimized=True)
                rows.append(("default, optimize_for_inference", B, L, 10, cached, uncached, predicted(cfg)))
                curves.setdefault("batch 1, optimised", []).append((L, cached[0], uncached[0]))
    official = []
    for K in ([10] if args.quick else [10, 100]):
        cfg = CDPConfig(history=32, chunk=8, n_valid=8, n_redundant=0, n_heads=4, cyclic_period=40,
                        num_inference_steps=K, dropout=0.0, **size)
        # --quick leaves out the compiled steps (a minute of compiling on CI's CPUs; tests/test_cache.py checks them).
        settings = ((False, torch.float32),) + (() if args.quick else ((True, torch.float32), (True, torch.bfloat16)))
        for optimized, dtype in settings:
            cached, uncached = measure(cfg, 1, rounds, iters, optimized, dtype)
            name = ("official size" + (", optimize_for_inference" if optimized else "")
                    + ("(torch.bfloat16)" if dtype == torch.bfloat16 else ""))
            official.append((name, 1, 32, K, cached, uncached, predicted(cfg)))
    lines = ["# KV cache: latency of one AR step\n", header(),
             "- model: width 256, 8 layers, 4 heads; chunk 8; M = 8 valid + 4 redundant targets (official size: "
             "history 32, 8 targets); `optimize_for_inference` = the sampler's compiled denoising step with "
             "the weights frozen in (Inductor freezing; `optimize_for_inference(torch.bfloat16)`: the float32 module's step in bfloat16 under autocast, autotuned against Inductor's "
             "C++ GEMM template, AMX here), for both the cached and the uncached path; "
             "times in ms, median (min-max) of 3 rounds of 20 calls (fewer calls, at least 3, "
             "when a round would pass 3 s)\n",
             "| setting | batch | history L | DDIM steps | cached ms | uncached ms | speed-up | predicted |",
             "|---|---|---|---|---|---|---|---|"]
    for name, B, L, K, c, u, pred in rows + official:
        lines.append(f"| {name} | {B} | {L} | {K} | {fmt(c)} | {fmt(u)} | {u[0] / c[0]:.2f}x | {pred:.2f}x |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, pts in curves.items():
        Ls = [p[0] for p in pts]
        axes[0].plot(Ls, [p[1] for p in pts], "o-", label=f"cached, {name}")
        axes[0].plot(Ls, [p[2] for p in pts], "s--", label=f"uncached, {name}")
        axes[1].plot(Ls, [p[2] / p[1] for p in pts], "o-", label=f"measured, {name}")
    Ls = [p[0] for p in curves["batch 1"]]
    axes[1].plot(Ls, [10 * (L + 12) / (10 * 12 + 8) for L in Ls], "k:", label="token count")
    official_ref = {8: 1.25, 16: 1.51, 32: 1.83, 64: 2.47, 128: 3.56}
    axes[1].plot(list(official_ref), list(official_ref.values()), "x-", color="gray", label="official code (ref.)")
    for ax in axes:
        ax.set_xscale("log", base=2)
        ax.set_xlabel("history length L")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("ms per AR step")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("speed-up of the cache")
    fig.tight_layout()
    png = RESULTS / ("kv_cache_quick.png" if args.quick else "kv_cache.png")
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    lines.append(f"\n![kv cache]({png.name})\n")
    write("kv_cache_quick" if args.quick else "kv_cache", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
