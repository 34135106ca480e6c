"""The denoising loop compiled: one graph per denoising step (what ``optimize_for_inference`` does, with
Inductor's C++ wrapper on a CPU) against the Python wrapper and against all K steps of an AR step in one
graph, at the official size.

    python benchmarks/one_graph.py [--quick] [--rounds 8] [--iters 20]

Every variant is built and compiled in this process and timed in alternating rounds (this VM drifts
20-50 % between runs, so only same-run ratios mean anything). Each variant's actions are checked against
the eager sampler's on the same noise (``TOLERANCE``; the script fails past it). Writes results/one_graph.md and one_graph.png.
"""
from __future__ import annotations

import argparse
import statistics
import time
import types

import torch

from _common import header, optimize, save_bars, write
from cdp import CDPConfig
from cdp.modules import DiffusionSampler
from cdp.inference.compile import _identity_guards
from cdp.modules import steady_ar_step


# How far a compiled variant's normalised actions (in [-1, 1]) may be from eager float32's on the same noise:
# float32 reassociates sums only; bfloat16 rounds every activation to 8 bits of mantissa.
TOLERANCE = {"float32": 1e-5, "bfloat16": 2e-2}


def whole_loop(sampler: DiffusionSampler):
    """All K denoising steps in one compiled function (Dynamo unrolls the loop): one guard check a call."""
    cfg = sampler.config

    def steps(x, a_t, a_prev, obs, history, history_mask, history_obs, step, past_kv, memory, first_mask, mask):
        x, new = sampler._denoise(x, a_t[0], a_prev[0], obs, history, history_mask, history_obs, step, past_kv,
                                  memory[0], first_mask, True)
        kv = torch.cat([past_kv.to(new.dtype), new], dim=-2)
        for i in range(1, cfg.num_inference_steps):
            x, _ = sampler._denoise(x, a_t[i], a_prev[i], obs, history[:, :0], history_mask, history_obs[:, :0],
                                    step, kv, memory[i], mask, False)
        return x, kv

    compiled = torch.compile(steps, dynamic=False, options={"guard_filter_fn": _identity_guards})

    def sample(obs, history, history_mask, history_obs, step, noise, past_kv):
        net, L = sampler.transformer, history_mask.shape[1]
        n_new = L - past_kv.shape[-2]
        ts = sampler.schedule.timesteps
        memory = torch.stack(net.target_memories(ts, obs), dim=1)
        first_mask = net.attention_mask(history_mask, history[:, L - n_new:], noise)
        mask = net.attention_mask(history_mask, history[:, :0], noise)
        _, settings = sampler._compiled  # the same Inductor settings and autocast as optimize_for_inference
        with settings():
            return compiled(noise, sampler.schedule.alphas_cumprod[ts], sampler.schedule.alphas_prev, obs,
                            history[:, L - n_new:], history_mask, history_obs[:, history_obs.shape[1] - n_new // cfg.chunk:],
                            step, past_kv, memory, first_mask, mask)

    return sample


def variant(cfg, dtype, kind, cpp):
    torch.manual_seed(0)
    sampler = DiffusionSampler(action_dim=4, config=cfg).eval()
    if kind != "eager":
        optimize(sampler, None if dtype == torch.float32 else dtype)
    run = steady_ar_step(sampler, 1, use_cache=True)
    env = run.inputs  # steady_ar_step's tensors, so every variant is called on the same ones
    if kind == "one graph":
        sample = whole_loop(sampler)

        def run():
            with torch.no_grad():  # as the actor runs it (Dynamo guards on the grad mode)
                return sample(env["obs"], env["history"], env["mask"], env["chunk_obs"], env["step"], env["noise"],
                              env["past"])
    else:
        def run():
            with torch.no_grad():  # as the actor runs it (Dynamo guards on the grad mode)
                return sampler.sample(env["obs"], env["history"], env["mask"], env["chunk_obs"], env["step"],
                                      noise=env["noise"], past_kv=env["past"])
    if kind != "eager":
        sampler._inductor["cpp_wrapper"] = cpp  # optimize_for_inference's default on a CPU: True
    t0 = time.perf_counter()
    out = run()  # compiles
    compile_s = time.perf_counter() - t0
    return run, out[0], compile_s


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--iters", type=int, default=20)
    args = p.parse_args()
    size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
    rounds, iters = (2, 2) if args.quick else (args.rounds, args.iters)
    cfg = CDPConfig(history=32, chunk=8, n_valid=8, n_redundant=0, n_heads=4, cyclic_period=40,
                    num_inference_steps=10, dropout=0.0, **size)
    names = [("float32", torch.float32, "eager", False)]
    for dt_name, dt in (("float32", torch.float32),) + (() if args.quick else (("bfloat16", torch.bfloat16),)):
        names += [(dt_name, dt, "per step", False), (dt_name, dt, "per step", True)]
        if not args.quick:
            names.append((dt_name, dt, "one graph", True))
    variants = {}
    for dt_name, dt, kind, cpp in names:
        label = f"{dt_name}, {kind}" + ("" if kind == "eager" else (", C++ wrapper" if cpp else ", Python wrapper"))
        print("compiling", label, flush=True)
        variants[label] = variant(cfg, dt, kind, cpp) + (dt_name,)
    ref = variants["float32, eager"][1]
    times = {k: [] for k in variants}
    for _ in range(rounds):  # alternating rounds: drift hits every variant alike
        for label, (run, *_rest) in variants.items():
            for _ in range(2):
                run()
            t0 = time.perf_counter()
            for _ in range(iters):
                run()
            times[label].append((time.perf_counter() - t0) / iters * 1e3)
    lines = ["# The denoising loop compiled: per step or as one graph\n", header("float32 / bfloat16"),
             "- official size: width 256, 8 layers, 4 heads, history 32, chunk 8, 8 targets, 10 DDIM steps, "
             "batch 1, cached AR step in steady state; `optimize_for_inference` (Inductor, weights frozen in; "
             "bfloat16 under autocast with the GEMMs autotuned)\n",
             f"- median (min) of {rounds} alternating rounds of {iters} calls; max |diff| = largest difference of "
             "the normalised actions from the eager float32 sampler's on the same noise; the official code: "
             "55 ms eager float32 on an Intel Xeon with AMX (measured 2026-12-15)\n",
             "| variant | ms per AR step | min | compile s | max abs diff vs eager fp32 |", "|---|---|---|---|---|"]
    bad = []
    for label, (run, out, compile_s, dt_name) in variants.items():
        diff = (out.float() - ref.float()).abs().max().item()
        if diff > TOLERANCE[dt_name]:
            bad.append(f"{label}: max |diff| {diff:.1e} > {TOLERANCE[dt_name]:.0e}")
        lines.append(f"| {label} | {statistics.median(times[label]):.1f} | {min(times[label]):.1f} | "
                     f"{compile_s:.0f} | {diff:.1e} |")
    name = "one_graph_quick" if args.quick else "one_graph"
    lines.append(save_bars(name, list(times), [statistics.median(v) for v in times.values()], "ms per AR step",
                           horizontal=True))
    write(name, "\n".join(lines) + "\n")
    if bad:
        raise SystemExit("compiled actions off the eager ones: " + "; ".join(bad))


if __name__ == "__main__":
    main()
