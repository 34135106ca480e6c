"""Per-AR-step latency of CDP with and without the history cache, against the history length.

    python benchmarks/kv_cache.py [--quick] [--rounds 5]

Every setting's steps (each history length, cached and uncached) are timed in interleaved rounds, so the
VM's drift hits them alike and the cache's growth from L 8 (issue 37: <= 1.1x to L 256 at batch 1 and 16)
is read from the same rounds. Writes benchmarks/results/kv_cache.md and kv_cache.png.
"""
from __future__ import annotations

import argparse

import torch

from _common import (RESULTS, cpu_isa, fmt, header, interleaved, optimize, positive_int, set_threads, step_flops,
                     summary, write)
from cdp import CDPConfig
from cdp.modules import DiffusionSampler, steady_ar_step


def predicted(cfg) -> float:
    """Speed-up the token counts predict: all L + M tokens per step, against M per step plus n_valid once."""
    K, L, M = cfg.num_inference_steps, cfg.history, cfg.horizon
    return K * (L + M) / (K * M + min(cfg.n_valid, L))


def steps(cfg, B, optimized=False, dtype=torch.float32):
    """The cached and the uncached steady AR step of a fresh sampler (compiled at their first call where
    ``optimized``); bfloat16 is the users' one path: ``optimize_for_inference(torch.bfloat16)`` on the float32 module."""
    torch.manual_seed(0)
    sampler = DiffusionSampler(action_dim=4, config=cfg).eval()
    if optimized:
        optimize(sampler, None if dtype == torch.float32 else dtype)
    return steady_ar_step(sampler, B, True), steady_ar_step(sampler, B, False)


def flop_growth(cfgs: dict, B: int) -> dict:
    """L -> the cached AR step's FLOPs (matmuls and attention) over the shortest history's: the growth if every
    FLOP took the same time. Counted on the eager step (an optimised one computes the same)."""
    counts = {}
    for L, cfg in cfgs.items():
        torch.manual_seed(0)
        counts[L] = step_flops(steady_ar_step(DiffusionSampler(action_dim=4, config=cfg).eval(), B, True))
    first = counts[min(counts)]
    return {L: n / first for L, n in counts.items()}


def timed(group: dict, rounds: int) -> dict:
    """``group``: key -> (cached, uncached) steps, all timed in one set of interleaved rounds; key -> the
    (cached, uncached) per-round ms lists."""
    fns = {(key, path): fn for key, pair in group.items() for path, fn in zip(("cached", "uncached"), pair)}
    times = interleaved(fns, rounds)
    return {key: (times[key, "cached"], times[key, "uncached"]) for key in group}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a tiny setting (for the test suite)")
    p.add_argument("--rounds", type=positive_int, default=5, help="interleaved rounds (about 1 s a step a round)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch threads (default: as torch starts, one a usable core)")
    args = p.parse_args()
    if args.threads:
        set_threads(args.threads)
    histories = [8, 16] if args.quick else [8, 16, 32, 64, 128, 256]
    batches = [1] if args.quick else [1, 16]
    size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
    rounds = 1 if args.quick else args.rounds
    rows, curves, growth = [], {}, {}
    for B in batches:
        # the deployment path (batch 1): both paths compiled, weights frozen in
        for optimized in (False, True) if B == 1 and not args.quick else (False,):
            cfgs = {L: CDPConfig(history=L, chunk=8, n_valid=8, n_redundant=4, n_heads=4, cyclic_period=L + 12,
                                 num_inference_steps=10, dropout=0.0, **size) for L in histories}
            name = "default" + (", optimize_for_inference" if optimized else "")
            print(f"{name}, batch {B}: compiling and timing {len(histories)} histories", flush=True)
            times = timed({L: steps(cfg, B, optimized) for L, cfg in cfgs.items()}, rounds)
            flop = flop_growth(cfgs, B)
            base = times[histories[0]][0]
            for L, (cached, uncached) in times.items():
                grows = summary([c / b for c, b in zip(cached, base)])  # in-round ratios
                rows.append((name, B, L, 10, summary(cached), grows, flop[L], summary(uncached), predicted(cfgs[L])))
                curves.setdefault(f"batch {B}" + (", optimised" if optimized else ""), []).append(
                    (L, summary(cached)[0], summary(uncached)[0], grows[0], flop[L]))
            growth[f"batch {B}" + (", optimised" if optimized else "")] = (rows[-1][5], rows[-1][6])
    # --quick leaves out the compiled steps (a minute of compiling on CI's CPUs; tests/test_cache.py checks them).
    settings = ((False, torch.float32),) + (() if args.quick else ((True, torch.float32), (True, torch.bfloat16)))
    official, group = [], {}
    for K in ([10] if args.quick else [10, 100]):
        cfg = CDPConfig(history=32, chunk=8, n_valid=8, n_redundant=0, n_heads=4, cyclic_period=40,
                        num_inference_steps=K, dropout=0.0, **size)
        for optimized, dtype in settings:
            name = ("official size" + (", optimize_for_inference" if optimized else "")
                    + ("(torch.bfloat16)" if dtype == torch.bfloat16 else ""))
            group[name, K] = steps(cfg, 1, optimized, dtype)
            official.append((name, K, predicted(cfg)))
    print(f"official size: compiling and timing {len(group)} settings", flush=True)
    times = timed(group, rounds)
    for name, K, pred in official:
        cached, uncached = times[name, K]
        rows.append((name, 1, 32, K, summary(cached), None, None, summary(uncached), pred))
    lines = ["# KV cache: latency of one AR step\n", header(),
             f"- model: width {size['d_model']}, {size['n_layers']} layer(s), 4 heads; chunk 8; M = 8 valid + 4 redundant targets (official size: "
             "history 32, 8 targets); `optimize_for_inference` = the sampler's compiled denoising step with "
             "the weights frozen in (Inductor freezing, float32 GEMMs on Inductor's C++ template; "
             "`optimize_for_inference(torch.bfloat16)`: the float32 module's step in bfloat16 under autocast, "
             f"its GEMMs autotuned where the CPU has native bfloat16; this CPU: {cpu_isa()}), for both the cached "
             "and the uncached path\n",
             f"- ms: median (min-max) of {rounds} interleaved rounds, about 1 s a step a round: each setting's "
             "steps (every history, cached and uncached) take turns in each round, the order rotating; growth = "
             "the cached step over the same setting's at L 8 in the same round, median (min-max) over rounds "
             "(issue 37's goal: <= 1.1x at L 256, batch 1 and 16); FLOP growth = the cached step's FLOPs over L 8's, "
             "its attention's (QK^T and the weighted sum of V, 4 x batch x heads x queries x keys x head width "
             "a layer and denoising step) counted with its matmuls: the growth if every FLOP took the same time\n",
             "| setting | batch | history L | DDIM steps | cached ms | cached growth from L 8 | FLOP growth | "
             "uncached ms | speed-up | predicted |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, B, L, K, c, grows, flop, u, pred in rows:
        g = "" if grows is None else f"{grows[0]:.2f}x ({grows[1]:.2f}-{grows[2]:.2f})"
        f = "" if flop is None else f"{flop:.3f}x"
        lines.append(f"| {name} | {B} | {L} | {K} | {fmt(c)} | {g} | {f} | {fmt(u)} | {u[0] / c[0]:.2f}x | "
                     f"{pred:.2f}x |")
    lines.append(f"\ncached growth from L {histories[0]} to L {histories[-1]}: "
                 + ", ".join(f"{k} {v[0]:.2f}x ({v[1]:.2f}-{v[2]:.2f} over rounds; FLOPs {flop:.3f}x)"
                             for k, (v, flop) in growth.items()))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for name, pts in curves.items():
        Ls = [p[0] for p in pts]
        axes[0].plot(Ls, [p[1] for p in pts], "o-", label=f"cached, {name}")
        axes[0].plot(Ls, [p[2] for p in pts], "s--", label=f"uncached, {name}")
        axes[1].plot(Ls, [p[2] / p[1] for p in pts], "o-", label=f"measured, {name}")
        line, = axes[2].plot(Ls, [p[3] for p in pts], "o-", label=name)
        axes[2].plot(Ls, [p[4] for p in pts], ":", color=line.get_color(), label=f"FLOPs, {name}")
    Ls = [p[0] for p in curves["batch 1"]]
    axes[1].plot(Ls, [10 * (L + 12) / (10 * 12 + 8) for L in Ls], "k:", label="token count")
    official_ref = {8: 1.25, 16: 1.51, 32: 1.83, 64: 2.47, 128: 3.56}
    axes[1].plot(list(official_ref), list(official_ref.values()), "x-", color="gray", label="official code (ref.)")
    axes[2].axhline(1.1, ls=":", c="k", lw=1, label="goal 1.1x (issue 37)")
    for ax in axes:
        ax.set_xscale("log", base=2)
        ax.set_xlabel("history length L")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("ms per AR step")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("speed-up of the cache")
    axes[2].set_ylabel(f"cached step / L {Ls[0]}'s (same rounds)")
    fig.tight_layout()
    png = RESULTS / ("kv_cache_quick.png" if args.quick else "kv_cache.png")
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    lines.append(f"\n![kv cache]({png.name})\n")
    write("kv_cache_quick" if args.quick else "kv_cache", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
