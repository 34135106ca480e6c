"""The actor in a collector: frames/s of CDPActor in a Collector over 4 envs, against a plain MLP actor and
against the bound the model's own compute sets, and the bytes of actor state per collected frame.

    python benchmarks/collector.py [--quick]

The compute bound: the MLP actor's time a collector step (env, collector, a trivial policy) plus the
policy's own work spread over the actions it gives, each timed alone at the collector's batch: an AR step
every ``n_valid`` steps and an observation encoding every ``chunk`` steps. ``vs bound`` near 100 % means
the actor's bookkeeping costs nothing beside the model. Writes results/collector.md and collector.png.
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

from _common import header, save_bars, time_ms, write
from _common import optimize as optimize_fixed
from cdp import CDPActor, CDPConfig, CausalDiffusionPolicy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import make_pendulum  # noqa: E402

N_ENVS = 4


def collect(env_fn, actor, frames, batches=3):
    """frames/s over ``batches`` batches after a warm-up batch (which compiles), and one batch's state bytes."""
    env = SerialEnv(N_ENVS, env_fn)
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=frames * (batches + 1),
                          auto_register_policy_transforms=True)
    it = iter(collector)
    data = next(it)
    state = data.select("cdp", ("next", "cdp"), strict=False).bytes() / data.numel()
    t0 = time.perf_counter()
    n = 0
    for data in it:
        n += data.numel()
    dt = time.perf_counter() - t0
    collector.shutdown()
    return n / dt, state


def model_ms(policy, actor):
    """(AR step, encoding) in ms at the collector's batch, in steady state: a full history, a full cache."""
    cfg, B = policy.config, N_ENVS
    obs = policy.example_observation(B)
    with torch.no_grad():
        tokens = policy.encode(obs)
        hist, mask = torch.randn(B, cfg.history, policy.action_dim), torch.ones(B, cfg.history, dtype=torch.bool)
        specs = actor.state_specs()
        chunk_obs = tokens[:, None].expand(B, specs["chunk_obs"].shape[0], *tokens.shape[1:]).contiguous()
        past = torch.randn(B, *specs["kv_cache"].shape).to(specs["kv_cache"].dtype) if actor.use_cache else None
        step = torch.full((B,), 8 * cfg.history, dtype=torch.long)

        def ar():
            policy.sampler.sample(tokens, hist, mask, chunk_obs, step, past_kv=past)

        ar_ms = time_ms(ar, rounds=3, iters=10)[0]
        enc_ms = time_ms(lambda: policy.encode(obs), rounds=3, iters=50)[0]
    return ar_ms, enc_ms


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    frames = 80 if args.quick else 800
    size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
    env_fn = functools.partial(make_pendulum, 200)
    env = make_pendulum()
    mlp = TensorDictModule(torch.nn.Sequential(torch.nn.Flatten(-2), torch.nn.Linear(6, 64), torch.nn.Tanh(),
                                               torch.nn.Linear(64, 1)), in_keys=["observation"], out_keys=["action"])
    with torch.no_grad():
        base, _ = collect(env_fn, mlp, frames)
    step_ms = N_ENVS / base * 1e3  # env + collector + a trivial policy, a collector step
    rows = [("MLP actor", base, base, 0, "")]
    settings = [("1 denoising step (bookkeeping bound)", dict(num_inference_steps=1), None),
                ("10 DDIM steps", {}, None)]
    if not args.quick:
        settings += [("1 denoising step, optimize_for_inference(bf16)", dict(num_inference_steps=1), torch.bfloat16),
                     ("10 DDIM steps, optimize_for_inference", {}, torch.float32),
                     ("10 DDIM steps, optimize_for_inference(bf16)", {}, torch.bfloat16)]
    for L in (20, 0):
        for label, changes, optimize in settings:
            if L == 0 and optimize is not None:
                continue
            cfg = CDPConfig(history=L, dropout=0.0, **size, **changes)
            torch.manual_seed(0)
            policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, cfg).eval()
            if optimize is not None:
                optimize_fixed(policy, optimize)
            actor = CDPActor(policy)  # after optimize_for_inference: the state takes the step's dtype
            ar_ms, enc_ms = model_ms(policy, actor)  # also compiles the batch-4 step before the collector runs
            bound = N_ENVS / (step_ms + ar_ms / cfg.n_valid + enc_ms / cfg.chunk) * 1e3
            fps, state = collect(env_fn, actor, frames)
            name = f"history {L}" if L else "DP (history 0)"
            rows.append((f"CDPActor, {name}, {label}", fps, bound, state, f"{ar_ms:.1f}"))
    lines = ["# The actor in a collector\n", header(),
             f"- Pendulum-v1 (frame-stacked state) in a SerialEnv of {N_ENVS}, {frames} frames a batch, 3 batches "
             f"timed after a warm-up batch; model width {size['d_model']}, {size['n_layers']} layers, "
             "n_valid 8, chunk 4\n",
             "- bound: the frames/s the model's own compute allows, the MLP actor's collector step plus an AR step "
             "(timed alone at batch 4, column `AR ms`) every n_valid steps and an encoding every chunk steps\n",
             "- state bytes: the actor's state in one collected frame (one copy, at the root), measured on the batch\n",
             "| actor | frames/s | vs MLP | vs bound | AR ms | state bytes per frame |", "|---|---|---|---|---|---|"]
    for name, fps, bound, nbytes, ar in rows:
        lines.append(f"| {name} | {fps:.0f} | {fps / base:.0%} | {fps / bound:.0%} | {ar} | {nbytes:,.0f} |")
    name = "collector_quick" if args.quick else "collector"
    lines.append(save_bars(name, [r[0] for r in rows], [r[1] for r in rows], "frames/s", horizontal=True))
    write(name, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
