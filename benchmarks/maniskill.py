"""ManiSkill3 / RoboFactory: the scripted experts' success over held-out seeds, and env steps/s
for each observation type and each route (one env, SerialEnv, ParallelEnv, ManiSkill's own batch).

    python benchmarks/maniskill.py [--seeds 50] [--quick] [--skip-experts] [--skip-speed]

Writes results/maniskill_experts.md, results/maniskill_speed.md and maniskill_speed.png.
Expert episodes use state observations (the expert reads "expert_state" only, so the
observation type does not change what it does) and seeds 1000.. that no test uses.
"""
from __future__ import annotations

import argparse
import functools
import time

import torch
from torchrl.envs import ParallelEnv, SerialEnv

from _common import header, save_bars, write
from cdp.envs import default_max_steps, make_env, make_expert

TASKS = ["robofactory/lift-barrier", "robofactory/place-food", "maniskill/pick-cube", "maniskill/stack-cube"]


def expert_rates(seeds: int, suffix: str = "") -> str:
    lines = ["# ManiSkill3 experts: success over held-out seeds\n", header(),
             f"- seeds 1000..{1000 + seeds - 1}, state observations, episode cap = the env's default "
             "(`cdp.envs.default_max_steps`); success = the task's flag at any step\n",
             "| env | expert | successes | rate | first success (mean step) | planning failures | s / episode |",
             "|---|---|---|---|---|---|---|"]
    for name in TASKS:
        cap = default_max_steps(name)
        env = make_env(name, obs="state", max_steps=cap)
        expert = make_expert(name)
        wins, firsts, t0 = 0, [], time.perf_counter()
        for seed in range(1000, 1000 + seeds):
            env.set_seed(seed)
            td = env.rollout(cap, expert)
            s = td["next", "success"].reshape(-1)
            if s.any():
                wins += 1
                firsts.append(int(s.float().argmax()) + 1)
            print(f"{name} seed {seed}: {'ok' if s.any() else 'FAIL'}", flush=True)
        dt = (time.perf_counter() - t0) / seeds
        env.close()
        mean_first = sum(firsts) / len(firsts) if firsts else float("nan")
        lines.append(f"| {name} | {type(expert).__name__} | {wins}/{seeds} | {wins / seeds:.0%} | {mean_first:.0f} | "
                     f"{expert.failures} | {dt:.2f} |")
    return write("maniskill_experts" + suffix, "\n".join(lines) + "\n")


def steps_per_s(make, steps: int) -> float:
    env = make()
    try:
        env.rollout(2)  # warm-up: the first render compiles lavapipe's shaders
        t0 = time.perf_counter()
        td = env.rollout(steps, break_when_any_done=False)
        return td.numel() / (time.perf_counter() - t0)
    finally:
        env.close()


def speed(quick: bool) -> str:
    name = "robofactory/lift-barrier"
    rows = []
    for obs in ("state", "pixels", "point_cloud"):
        steps = 60 if obs == "state" else 20
        steps = max(5, steps // (4 if quick else 1))
        one = functools.partial(make_env, name, obs=obs, max_steps=10_000)
        rows.append((obs, "one env (physx_cpu)", steps_per_s(one, steps)))
        rows.append((obs, "SerialEnv of 4", steps_per_s(lambda: SerialEnv(4, one), steps)))
        rows.append((obs, "ParallelEnv of 2 (2 cores)", steps_per_s(lambda: ParallelEnv(2, one), steps)))
        if torch.cuda.is_available():
            batched = functools.partial(make_env, name, obs=obs, max_steps=10_000, num_envs=64,
                                        sim_backend="physx_cuda", device="cuda")
            rows.append((obs, "ManiSkill batch of 64 (physx_cuda)", steps_per_s(batched, steps)))
    lines = ["# ManiSkill3 env speed\n", header(),
             f"- {name}, random actions, env steps per second summed over the envs of a route (no policy); "
             "renders on Mesa 25 lavapipe (CPU Vulkan)\n",
             "| obs | route | env steps/s |", "|---|---|---|"]
    lines += [f"| {o} | {r} | {v:.1f} |" for o, r, v in rows]
    if not torch.cuda.is_available():
        lines.append("\nNo GPU here, so ManiSkill's own batch (`num_envs=N, sim_backend=\"physx_cuda\"`) "
                     "was not measured: see the README's ManiSkill section for what it changes.")
    name = "maniskill_speed_quick" if quick else "maniskill_speed"
    lines.append(save_bars(name, [f"{o}: {r}" for o, r, _ in rows], [v for *_, v in rows],
                           "env steps/s", horizontal=True))
    return write(name, "\n".join(lines) + "\n")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--skip-experts", action="store_true")
    p.add_argument("--skip-speed", action="store_true")
    args = p.parse_args()
    if not args.skip_experts:
        expert_rates(3 if args.quick else args.seeds, "_quick" if args.quick else "")
    if not args.skip_speed:
        speed(args.quick)


if __name__ == "__main__":
    main()
