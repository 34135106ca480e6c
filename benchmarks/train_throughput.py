"""Training throughput: ms per optimiser step at batch 64, the official model size, beside its bounds.

    python benchmarks/train_throughput.py [--quick]

History 32 + 8 targets (40 tokens a sample), chunk 8, width 256, 8 layers, 4 heads, state
observations; float32 and bf16 autocast, eager and ``torch.compile``d loss (``TrainConfig(bf16=,
compile=)``). Beside the steps, measured in the same run:

- the matmul bounds: the step's transformer matmul FLOPs (forward x 3 for forward + backward) at the
  rate of a 1024-cube matmul, in float32 and bfloat16;
- the attention the bf16 step used before 2026-12-15 (CPU flash attention in float32), compiled and
  timed in alternating rounds with today's written-out attention;
- where a compiled bf16 step's time goes (torch.profiler, grouped: matmuls, attention, Inductor's fused
  kernels, optimiser, the rest);
- the data path: training windows per second drawn by the Trainer's own sampler at the same batch.

Writes results/train_throughput.md and train_throughput.png.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from _common import fmt, header, time_ms, write
from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.modules import transformer

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import window_batch  # noqa: E402


CHOICE = "written out"  # the attention the bf16 step uses (see main)


def step_flops(cfg, B, obs_dim=39, T_mem=2):
    """Matmul FLOPs of one forward + backward (3x forward) of the transformer on a batch."""
    D, L, M = cfg.d_model, cfg.history, cfg.horizon
    T = L + M
    S = 1 + T_mem
    per_token = 2 * D * (3 * D + D + D + 2 * D + D + 2 * cfg.mlp_ratio * D)  # qkv, proj, q, kv(memory), proj, mlp
    attn = 2 * 2 * T * T * D + 2 * 2 * T * S * D
    fwd = cfg.n_layers * (B * T * per_token + B * attn)
    return 3 * fwd


def gemm_rate(dtype, n=1024) -> float:
    """GFLOP/s of an n-cube matmul in ``dtype``."""
    a = torch.randn(n, n, dtype=dtype)
    return 2 * n ** 3 / (time_ms(lambda: a @ a, 3, 10)[0] / 1e3) / 1e9


def flash_float32_attention(q, k, v, mask=None, dropout_p=0.0):
    """The bf16 training attention before 2026-12-15: CPU flash attention on float32 copies."""
    if q.dtype == torch.bfloat16 and q.device.type == "cpu" and torch.is_grad_enabled():
        with torch.autocast("cpu", enabled=False):
            y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask, dropout_p=dropout_p)
        return y.to(q.dtype)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout_p)


def make_step(policy, opt, batch, loss_fn, bf16):
    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = loss_fn(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def alternate(variants: dict, step, rounds: int, iters: int) -> dict:
    """Median and min ms per step of each variant (a function that selects it), in alternating rounds."""
    times = {name: [] for name in variants}
    for select in variants.values():  # compile each, so no round pays for it
        select()
        for _ in range(3):
            step()
    for _ in range(rounds):
        for name, select in variants.items():
            select()
            for _ in range(iters):
                t0 = time.perf_counter()
                step()
                times[name].append((time.perf_counter() - t0) * 1e3)
    return {name: (statistics.median(ts), min(ts)) for name, ts in times.items()}


def breakdown(step, n: int = 2) -> dict:
    """ms per step by group, from torch.profiler's self times (the profiler adds its own overhead)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(n):
            step()
    groups = {"matmuls": 0.0, "attention kernels": 0.0, "Inductor's fused kernels": 0.0, "optimiser": 0.0, "the rest": 0.0}
    for e in prof.key_averages():
        ms = e.self_cpu_time_total / 1e3 / n
        if e.key in ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"):
            groups["matmuls"] += ms
        elif "scaled_dot_product" in e.key and e.key.startswith("aten::"):
            groups["attention kernels"] += ms
        elif e.key.startswith("## Call CompiledFxGraph"):
            groups["Inductor's fused kernels"] += ms
        elif "adam" in e.key.lower() or e.key.startswith("Optimizer."):
            groups["optimiser"] += ms
        else:
            groups["the rest"] += ms
    return groups


def windows_per_second(cfg, B: int) -> tuple:
    """Windows/s the Trainer's sampler gives at batch B from a state dataset in memory."""
    from tensordict import TensorDict

    from cdp.data import DemoDataset
    from cdp.train import Trainer, TrainConfig

    n, g = 20_000, torch.Generator().manual_seed(0)
    frames = TensorDict({"action": torch.rand(n, 4, generator=g) * 2 - 1, "observation": torch.randn(n, 39, generator=g),
                         "episode": torch.arange(n) // 200, "step": torch.arange(n) % 200,
                         "success": torch.zeros(n, 1, dtype=torch.bool)}, batch_size=[n])
    ds = DemoDataset(frames, {"obs_keys": ["observation"]})
    from torchrl.data import Composite, Unbounded

    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 39))), Unbounded(shape=(4,)), cfg)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(policy, ds, TrainConfig(steps=10, batch_size=B, warmup_steps=1), Path(tmp) / "run",
                          progress=False)
        t = time_ms(trainer.sample, rounds=3, iters=20)
    return t, B * 1e3 / t[0]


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
    rate = {"float32": gemm_rate(torch.float32), "bfloat16": gemm_rate(torch.bfloat16)}
    flops = step_flops(cfg, B)
    bound = {k: flops / r / 1e6 for k, r in rate.items()}  # ms
    rows = []
    compiled_loss = torch.compile(policy.loss)  # what TrainConfig(compile=True) does
    for compiled in ((False,) if args.quick else (False, True)):
        for bf16 in (False, True):
            step = make_step(policy, opt, batch, compiled_loss if compiled else policy.loss, bf16)
            t = time_ms(step, rounds, iters, warmup=3 if compiled else 2)
            rows.append((("bf16 autocast" if bf16 else "float32") + (", torch.compile" if compiled else ""), t))
    # today's bf16 attention against the one before it, compiled, alternating rounds in this process
    loss_fn = policy.loss if args.quick else compiled_loss
    written_out = transformer._attention
    use = {"flash": flash_float32_attention, "written out": written_out}

    def dispatch(*a, **k):  # dynamo guards on the global CHOICE: one compiled graph per attention
        return use[CHOICE](*a, **k)

    def select(name):
        global CHOICE
        CHOICE = name

    transformer._attention = dispatch
    torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 16)
    ab = alternate({name: (lambda n=name: select(n)) for name in use},
                   make_step(policy, opt, batch, loss_fn, True), rounds=1 if args.quick else 6, iters=1 if args.quick else 3)
    select("written out")
    groups = breakdown(make_step(policy, opt, batch, loss_fn, True), n=1 if args.quick else 3)
    transformer._attention = written_out
    window_ms, wps = windows_per_second(cfg, B)

    best = rows[-1][1][0]
    lines = ["# Training throughput\n", header("float32 / bf16 autocast"),
             f"- batch {B}, history 32 + 8 targets, chunk 8, width {cfg.d_model}, {cfg.n_layers} layers, state obs (39-d)",
             f"- transformer matmul FLOPs per step (fwd + bwd): {flops / 1e9:.1f} GFLOP. A 1024-cube matmul runs at "
             f"{rate['float32']:.0f} GFLOP/s in float32 and {rate['bfloat16']:.0f} in bfloat16 here, so the FLOPs allow "
             f"{bound['float32']:.0f} ms a step in float32 and {bound['bfloat16']:.0f} ms in bfloat16 (goal of issue 18: "
             f"1.5x that, {1.5 * bound['bfloat16']:.0f} ms; it named 230 ms)\n",
             "| precision | ms per step, median (min-max) | samples/s | achieved GFLOP/s | x bf16 matmul bound |",
             "|---|---|---|---|---|"]
    for name, t in rows:
        lines.append(f"| {name} | {fmt(t)} | {B / t[0] * 1e3:.0f} | {flops / t[0] / 1e6:.0f} | "
                     f"{t[0] / bound['bfloat16']:.2f} |")
    lines += ["", f"## bf16 attention: written out against flash attention in float32 (before), "
              f"{'eager' if args.quick else 'compiled'}, alternating rounds\n",
              "| attention | median ms per step | min |", "|---|---|---|"]
    lines += [f"| {name} | {m:.1f} | {lo:.1f} |" for name, (m, lo) in ab.items()]
    total = sum(groups.values())
    lines += ["", f"## Where a {'eager' if args.quick else 'compiled'} bf16 step's time goes (torch.profiler self "
              f"times, {total:.0f} ms a step under the profiler)\n", "| group | ms | share |", "|---|---|---|"]
    lines += [f"| {g} | {ms:.1f} | {100 * ms / total:.0f} % |" for g, ms in groups.items()]
    lines += ["", "## The data path beside it\n", "| windows per batch | ms per batch (Trainer.sample) | windows/s | "
              "share of the fastest step |", "|---|---|---|---|",
              f"| {B} | {fmt(window_ms)} | {wps:.0f} | {100 * window_ms[0] / best:.1f} % |"]
    name = "train_throughput_quick" if args.quick else "train_throughput"
    lines.append(plot(name, rows, bound))
    write(name, "\n".join(lines) + "\n")


def plot(name, rows, bound) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from _common import save_fig

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.barh([r[0] for r in rows], [r[1][0] for r in rows], xerr=[[r[1][0] - r[1][1] for r in rows],
                                                                  [r[1][2] - r[1][0] for r in rows]])
    for key, style in (("float32", ":"), ("bfloat16", "--")):
        ax.axvline(bound[key], ls=style, c="k", label=f"{key} matmul bound")
    ax.axvline(1.5 * bound["bfloat16"], ls="-.", c="r", label="1.5x bf16 bound (goal)")
    ax.set_xlabel("ms per optimiser step (batch 64)")
    ax.tick_params(axis="y", labelsize=7)
    ax.legend(fontsize=7)
    return save_fig(fig, name)


if __name__ == "__main__":
    main()
