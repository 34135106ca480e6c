"""The data path: training windows per second from a dataset in memory and memory-mapped from
disk, for state and image observations, and from multi-env collector buffers (flattened batches,
an ``ndim=2`` storage, a wrapped circular buffer), beside the training step they feed.

    python benchmarks/data_path.py [--quick]

Writes results/data_path.md and data_path.png. Windows are drawn by the Trainer's own path
(`WindowSampler` indices -> gather from the storage -> `assemble_windows`) at batch 64 with the
paper's window (history 20, chunk 4, 8 + 4 targets, 2 observation frames: 44 frames a window).
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded

from _common import fmt, header, save_bars, time_ms, write
from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.data import DemoDataset, WindowSampler, index_episodes
from cdp.train import Trainer, TrainConfig


def make_frames(kind: str, n: int, episode_len: int = 200) -> tuple[TensorDict, dict]:
    g = torch.Generator().manual_seed(0)
    frames = {"action": torch.rand(n, 4, generator=g) * 2 - 1,
              "episode": torch.arange(n) // episode_len, "step": torch.arange(n) % episode_len,
              "success": torch.zeros(n, 1, dtype=torch.bool)}
    if kind == "state":
        frames["observation"] = torch.randn(n, 39, generator=g)
        keys, spec = ["observation"], Composite(observation=Unbounded(shape=(2, 39)))
    else:
        frames["pixels"] = torch.randint(0, 255, (n, 3, 84, 84), generator=g, dtype=torch.uint8)
        frames["agent_pos"] = torch.randn(n, 4, generator=g)
        keys = ["pixels", "agent_pos"]
        spec = Composite(pixels=Unbounded(shape=(2, 3, 84, 84), dtype=torch.uint8), agent_pos=Unbounded(shape=(2, 4)))
    return TensorDict(frames, batch_size=[n]), {"obs_keys": keys, "spec": spec}


def collector_batches(n_envs: int, frames: int, per_batch: int = 50, seed: int = 0):
    """What a Collector over ``n_envs`` envs writes: [envs, steps] batches with trajectory ids, step
    counts and done flags; episodes of 50-250 steps end at different times and span batches."""
    g = torch.Generator().manual_seed(seed)
    steps = frames // n_envs
    traj = torch.empty(n_envs, steps, dtype=torch.long)
    step, next_id = torch.empty_like(traj), 0
    done = torch.zeros(n_envs, steps, 1, dtype=torch.bool)
    for e in range(n_envs):
        t = 0
        while t < steps:
            n = int(torch.randint(50, 251, (1,), generator=g))
            traj[e, t:t + n], step[e, t:t + n] = next_id, torch.arange(min(n, steps - t))
            done[e, min(t + n, steps) - 1] = t + n <= steps
            t, next_id = t + n, next_id + 1
    full = TensorDict({"observation": torch.randn(n_envs, steps, 2, 39, generator=g),
                       "action": torch.rand(n_envs, steps, 4, generator=g) * 2 - 1,
                       "step_count": step[..., None], ("collector", "traj_ids"): traj, ("next", "done"): done},
                      batch_size=[n_envs, steps])
    return [full[:, i:i + per_batch] for i in range(0, steps, per_batch)]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    B = 8 if args.quick else 64
    size = dict(d_model=32, n_layers=1) if args.quick else {}
    cfg = CDPConfig(**size)
    rows, lines, rebuilds = [], [], []
    work = Path(tempfile.mkdtemp(prefix="cdp-data-bench-"))
    for kind, n in (("state", 2_000 if args.quick else 40_000), ("pixels", 400 if args.quick else 10_000)):
        frames, info = make_frames(kind, n)
        policy = CausalDiffusionPolicy.from_specs(info["spec"], Unbounded(shape=(4,)), cfg, seed=0)
        memory = DemoDataset(frames, {"obs_keys": info["obs_keys"]})
        memory.save(work / kind)
        on_disk = DemoDataset.load(work / kind)
        mb = sum(f.stat().st_size for f in (work / kind).iterdir()) / 1e6
        tcfg = TrainConfig(steps=10**6, batch_size=B, warmup_steps=1)
        step_ms = None
        for where, ds in (("in memory", memory), ("memory-mapped", on_disk)):
            trainer = Trainer(policy, ds, tcfg, work / f"run-{kind}", progress=False)
            t = time_ms(trainer.sample, rounds=3, iters=20)
            rows.append((kind, where, mb, t, B * 1e3 / t[0]))
            if step_ms is None:
                trainer.fit(steps=1)  # fits the normaliser, sets up the EMA
                step_ms = time_ms(trainer.train_step, rounds=3, iters=3, warmup=1)
        lines.append((kind, step_ms))
        if kind == "state":  # multi-env collector buffers, frames stacked by the env ([2, 39] a frame)
            policy_mc = policy
            for where, make, flat in (("8 envs, flattened", lambda: LazyTensorStorage(n), True),
                                      ("8 envs, ndim=2", lambda: LazyTensorStorage(n, ndim=2), False),
                                      ("8 envs, wrapped (2x its size)", lambda: LazyTensorStorage(n // 2), True)):
                rb = TensorDictReplayBuffer(storage=make(), sampler=WindowSampler(cfg, frames_stacked=True),
                                            batch_size=B)
                for b in collector_batches(8, n):
                    rb.extend(b.reshape(-1) if flat else b)
                trainer = Trainer(policy_mc, rb, tcfg, work / "run-mc", progress=False)
                t = time_ms(trainer.sample, rounds=3, iters=20)
                # The episode index is rebuilt after every write: once per collected batch.
                rebuild = time_ms(lambda: index_episodes(rb.storage), rounds=3, iters=3)
                rows.append((kind, f"collector buffer, {where}", 0, t, B * 1e3 / t[0]))
                rebuilds.append((where, len(rb), rebuild))
    out = ["# Data path: training windows per second\n", header(),
           f"- batch {B}, window of {cfg.obs_frames + cfg.horizon + cfg.history + cfg.n_chunks * cfg.obs_frames} frames "
           f"(history {cfg.history}, chunk {cfg.chunk}, {cfg.n_valid} + {cfg.n_redundant} targets, "
           f"{cfg.obs_frames} frames); model width {cfg.d_model}, {cfg.n_layers} layers for the training step; "
           "median (min-max) of 3 rounds\n",
           "| observations | dataset | size on disk (MB) | ms per batch of windows | windows/s |", "|---|---|---|---|---|"]
    out += [f"| {k} | {w} | {mb:.0f} | {fmt(t)} | {wps:.0f} |" if mb else f"| {k} | {w} | (in memory) | {fmt(t)} | {wps:.0f} |"
            for k, w, mb, t, wps in rows]
    out += ["", "The episode index of a collector buffer (each frame's episode and step, from its trajectory id and "
            "step count) is rebuilt when the buffer is written, once per collected batch:", "",
            "| buffer | frames | index rebuild (ms) |", "|---|---|---|"]
    out += [f"| {w} | {n} | {fmt(t)} |" for w, n, t in rebuilds]
    out += ["", "| observations | training step (ms, same batch, eager float32) | windows' share of a step |", "|---|---|---|"]
    for kind, step in lines:
        worst = max(t[0] for k, _, _, t, _ in rows if k == kind)
        out.append(f"| {kind} | {fmt(step)} | {100 * worst / step[0]:.1f} % |")
    name = "data_path_quick" if args.quick else "data_path"
    out.append(save_bars(name, [f"{k}, {w}" for k, w, *_ in rows], [r[4] for r in rows], "windows/s", horizontal=True))
    write(name, "\n".join(out) + "\n")
    import shutil

    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
