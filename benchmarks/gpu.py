"""The latency and training tables on a GPU: the cached AR step eager, compiled and replayed as CUDA graphs,
and the training step in bfloat16.

    python benchmarks/gpu.py             # needs a CUDA GPU; ~5 minutes, most of it compiling
    python benchmarks/gpu.py --quick     # a tiny model on the CPU, no CUDA graphs or compiled training (tests the script)

Prepared without a GPU (none was lent while it was written): every row but the CUDA-graph ones runs in the
test suite on a CPU. The CUDA-graph rows compile the step as ``optimize_for_inference`` does and add
Inductor's ``triton.cudagraphs`` (what ``torch.compile(mode="reduce-overhead")`` sets): each denoising
step replays one graph. CUDA graphs reuse their output buffers, so a caller that keeps a step's output
past the next AR step (the actor keeps the new K/V) must clone it; this script clones and calls
``torch.compiler.cudagraph_mark_step_begin()`` before each AR step. Every compiled variant's actions are
checked against eager float32's on the same noise (``TOLERANCE``; the script fails past it).

Writes results/gpu.md and gpu.png (gpu_quick.* with --quick).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from _common import header, save_bars, time_ms, write
from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.modules import DiffusionSampler
from cdp.modules import steady_ar_step

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import window_batch  # noqa: E402

TOLERANCE = {"float32": 1e-4, "bfloat16": 3e-2}  # normalised actions in [-1, 1]; TF32 may round GPU matmuls


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def synced(fn, device):
    """``fn`` followed by a device synchronisation, so ``_common.time_ms`` times the GPU's work too."""
    def call():
        fn()
        sync(device)
    return call


def ar_variant(cfg, B, device, dtype, kind):
    """(call, first actions, compile s) of a cached AR step: kind is eager, compiled or cuda graphs."""
    torch.manual_seed(0)
    sampler = DiffusionSampler(action_dim=4, config=cfg).eval().to(device)
    if kind != "eager":
        sampler.optimize_for_inference(None if dtype == torch.float32 else dtype)
        if kind == "cuda graphs":
            sampler._inductor["triton.cudagraphs"] = True  # read when the first call compiles
    inputs = {k: v.to(device) for k, v in steady_ar_step(sampler, B, use_cache=True).inputs.items()}

    def call():
        if kind == "cuda graphs":
            torch.compiler.cudagraph_mark_step_begin()
        with torch.no_grad():  # as the actor runs it (Dynamo guards on the grad mode)
            actions, kv = sampler.sample(inputs["obs"], inputs["history"], inputs["mask"], inputs["chunk_obs"],
                                         inputs["step"], noise=inputs["noise"], past_kv=inputs["past"])
        return actions.clone(), kv.clone()

    t0 = time.perf_counter()
    out = call()
    sync(device)
    return call, out[0], time.perf_counter() - t0


def train_variant(device, quick, bf16, compiled):
    size = dict(d_model=32, n_layers=1) if quick else dict(d_model=256, n_layers=8)
    cfg = CDPConfig(history=32, chunk=8, n_valid=8, n_redundant=0, n_heads=4, cyclic_period=40, dropout=0.0, **size)
    from torchrl.data import Composite, Unbounded

    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 39))), Unbounded(shape=(4,)),
                                              cfg).to(device)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, fused=True)
    batch = window_batch(cfg, {"observation": (39,)}, 4, 8 if quick else 64,
                         generator=torch.Generator().manual_seed(0)).to(device)
    loss_fn = torch.compile(policy.loss) if compiled else policy.loss

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            loss = loss_fn(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(3):
        step()
    return step


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="a tiny model on the CPU, no CUDA graphs (for the tests)")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--iters", type=int, default=20)
    args = p.parse_args()
    if not args.quick and not torch.cuda.is_available():
        raise SystemExit("gpu.py: torch sees no CUDA GPU (run with --quick to try the script on the CPU)")
    device = torch.device("cpu" if args.quick else "cuda")
    size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
    rounds, iters = (1, 2) if args.quick else (args.rounds, args.iters)
    cfg = CDPConfig(history=32, chunk=8, n_valid=8, n_redundant=0, n_heads=4, cyclic_period=40,
                    num_inference_steps=10, dropout=0.0, **size)
    kinds = ["eager", "compiled"] + ([] if args.quick else ["cuda graphs"])
    dtypes = [("float32", torch.float32)] + ([] if args.quick else [("bfloat16", torch.bfloat16)])
    rows, bad = [], []
    for B in ((1,) if args.quick else (1, 16)):
        variants = {}
        for dt_name, dt in dtypes:
            for kind in kinds:
                if kind == "eager" and dt_name != "float32":
                    continue
                print(f"batch {B}: {dt_name}, {kind}", flush=True)
                variants[(dt_name, kind)] = ar_variant(cfg, B, device, dt, kind)
        ref = variants[("float32", "eager")][1]
        times = {k: [] for k in variants}
        for _ in range(rounds):  # alternating rounds
            for k, (call, *_rest) in variants.items():
                times[k].append(time_ms(synced(call, device), rounds=1, iters=iters, warmup=1)[0])
        for (dt_name, kind), (call, out, compile_s) in variants.items():
            diff = (out.float() - ref.float()).abs().max().item()
            if diff > TOLERANCE[dt_name]:
                bad.append(f"batch {B} {dt_name} {kind}: max |diff| {diff:.1e} > {TOLERANCE[dt_name]:.0e}")
            ts = times[(dt_name, kind)]
            rows.append((B, dt_name, kind, statistics.median(ts), min(ts), compile_s, diff))
    train = []
    for bf16, compiled in ((False, False), (True, False)) + (() if args.quick else ((True, True),)):
        label = ("bf16 autocast" if bf16 else "float32") + (", torch.compile" if compiled else "")
        print("training step:", label, flush=True)
        step = train_variant(device, args.quick, bf16, compiled)
        med, lo, _ = time_ms(synced(step, device), rounds=rounds, iters=max(3, iters // 4), warmup=1)
        train.append((label, med, lo))
    name_dev = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (quick mode)"
    lines = ["# On a GPU: the cached AR step and the training step\n", header("float32 / bfloat16"),
             f"- device: {name_dev}\n",
             f"- model: width {cfg.d_model}, {cfg.n_layers} layers, 4 heads, history 32, chunk 8, 8 targets, "
             f"{cfg.num_inference_steps} DDIM steps; cached AR step in steady state; median (min) of {rounds} "
             f"alternating rounds of {iters} calls, synchronised; max |diff| against eager float32's actions on the "
             "same noise\n",
             "| batch | dtype | variant | ms per AR step | min | compile s | max abs diff |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {B} | {dt} | {kind} | {m:.2f} | {lo:.2f} | {c:.0f} | {d:.1e} |" for B, dt, kind, m, lo, c, d in rows]
    lines += ["", f"## Training step (batch {8 if args.quick else 64}, history 32 + 8 targets)\n",
              "| precision | ms per step | min |", "|---|---|---|"]
    lines += [f"| {label} | {m:.1f} | {lo:.1f} |" for label, m, lo in train]
    name = "gpu_quick" if args.quick else "gpu"
    lines.append(save_bars(name, [f"B{B} {dt} {kind}" for B, dt, kind, *_ in rows],
                           [r[3] for r in rows], "ms per AR step", horizontal=True))
    write(name, "\n".join(lines) + "\n")
    if bad:
        raise SystemExit("compiled actions off the eager ones: " + "; ".join(bad))


if __name__ == "__main__":
    main()
