"""The exported policy at a fixed control rate on a simulated robot: latency p50 / p99, quiet and under load.

    python benchmarks/deploy.py [--quick] [--hz 10] [--steps 160] [--aot] [--checkpoint PATH]
                                [--weights float32 int8]

Exports a policy (the official size, state observations, untrained weights unless ``--checkpoint``: latency
does not depend on training) with ``cdp.export_policy``, then runs ``cdp_runtime.ExportedPolicy`` in a fresh
process that cannot import cdp, as a robot computer would: at each tick of a ``--hz`` clock it reads the
simulated robot (a point mass driven by the actions), acts, applies the action and sleeps to the next tick.
Every act call is timed; AR steps (every n_valid-th call) and queue pops are reported apart, with the ticks
whose call overran the period. Each condition runs with 1 and 2 torch threads, on a quiet machine and with
another process busy on one core (the case a robot computer is in: drivers and middleware never idle).
Beside it, the in-process step: CDPActor's AR step eager, and after ``optimize_for_inference`` (torch threads chosen
by measurement at the call), quiet and with the busy core. ``--weights float32 int8`` exports (and
optimises) each: int8 is ``weights="int8"`` (the AR step's transformer on int8 weights and activations).
Writes results/deploy.md and deploy.png (``_quick`` with ``--quick``; ``--name`` to change). Output folders go to
``benchmarks/outputs/deploy`` (ignored).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from _common import cpu_isa, cpu_name, header, write

from cdp.modules import busy_core

OUT = Path(__file__).resolve().parent / "outputs" / "deploy"

# Runs in the fresh process: torch and the export folder only.
ROBOT = r"""
import json, sys, time, torch
sys.modules["cdp"] = None
folder, hz, steps, threads, aot, out = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == "1", sys.argv[6]
torch.set_num_threads(threads)
sys.path.insert(0, folder)
from cdp_runtime import ExportedPolicy
policy = ExportedPolicy(folder, aot=aot)
m = policy.meta
frames, (dim,) = m["obs_frames"], m["obs_shapes"][0]
key = m["obs_keys"][0]
A = m["action_dim"]

def robot_obs(pos, vel, history):
    frame = torch.zeros(dim)
    frame[:A], frame[A:2 * A] = pos, vel
    history.append(frame)
    return torch.stack(history[-frames:])[None]                      # (1, frames, dim)

for warm in range(2 * m["n_valid"]):                                  # first calls allocate; not timed
    policy.act({key: torch.zeros(1, frames, dim)})
policy.reset()
pos, vel, history = torch.zeros(A), torch.zeros(A), [torch.zeros(dim)] * frames
period, late, times = 1.0 / hz, 0, []
tick = time.perf_counter()
for t in range(steps):
    start = time.perf_counter()
    action = policy.act({key: robot_obs(pos, vel, history)})[0]
    took = time.perf_counter() - start
    times.append(took)
    vel = 0.9 * vel + 0.1 * action.clamp(-1, 1)                      # the robot: a damped point mass
    pos = pos + vel * period
    tick += period
    wait = tick - time.perf_counter()
    if wait > 0:
        time.sleep(wait)
    else:
        late += 1
        tick = time.perf_counter()                                    # a late tick restarts the clock
json.dump({"times": times, "late": late, "n_valid": m["n_valid"]}, open(out, "w"))
"""


def percentile(values, q):
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q / 100 * (len(values) - 1))))]


def run_robot(folder, hz, steps, threads, aot, load: bool) -> dict:
    with busy_core() if load else contextlib.nullcontext():
        out = OUT / f"robot_{threads}_{int(load)}_{int(aot)}.json"
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        subprocess.run([sys.executable, "-c", ROBOT, str(folder), str(hz), str(steps), str(threads), "1" if aot else "0",
                        str(out)], check=True, env=env, timeout=3600)
        result = json.loads(out.read_text())
    n = result["n_valid"]
    ar = [t * 1e3 for i, t in enumerate(result["times"]) if i % n == 0]
    pop = [t * 1e3 for i, t in enumerate(result["times"]) if i % n]
    return {"ar_p50": statistics.median(ar), "ar_p99": percentile(ar, 99), "ar_max": max(ar),
            "pop_p50": statistics.median(pop), "late": result["late"], "ticks": len(result["times"]), "ar_times": ar}


def in_process(policy, ar_steps: int, load: bool = False) -> dict:
    """CDPActor's AR steps in this process on the same kind of observations, with ``policy`` as it is."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from cdp import CDPActor

    actor = CDPActor(policy)
    td = actor.make_tensordict_primer().primers.zero().expand(1).clone()
    key = policy.obs_keys[0]
    shape = (1, policy.config.obs_frames, *policy.obs_shapes[key])
    n = policy.config.n_valid
    times = []
    with busy_core() if load else contextlib.nullcontext(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range((ar_steps + 2) * n):  # the first two AR steps compile / allocate: not timed
            td.update({key: torch.zeros(shape), "is_init": torch.tensor([[t == 0]])})
            start = time.perf_counter()
            td = actor(td)  # the new state is at the root, where the next call reads it
            if t >= 2 * n and t % n == 0:
                times.append((time.perf_counter() - start) * 1e3)
    return {"ar_p50": statistics.median(times), "ar_p99": percentile(times, 99), "ar_max": max(times)}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="a tiny policy, few ticks (for the test suite)")
    p.add_argument("--hz", type=float, default=10.0)
    p.add_argument("--steps", type=int, default=160, help="control ticks per condition")
    p.add_argument("--aot", action="store_true", help="export AOTInductor packages too, and run them")
    p.add_argument("--checkpoint", type=Path)
    p.add_argument("--no-load", action="store_true", help="skip the conditions with a busy core")
    p.add_argument("--name", help="the results' name (default: deploy, or deploy_quick with --quick)")
    p.add_argument("--weights", nargs="+", default=["float32"], choices=("float32", "int8"),
                   help="export and optimise with these weights (int8: W8A8 layers), each its own rows")
    args = p.parse_args()
    from torchrl.data import Bounded, Composite, Unbounded

    from cdp import CDPConfig, CausalDiffusionPolicy, export_policy

    if args.checkpoint:
        policy = CausalDiffusionPolicy.load(args.checkpoint).eval()
    else:
        size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
        cfg = CDPConfig(history=32, chunk=8, n_valid=8, n_redundant=0, n_heads=4, cyclic_period=40,
                        num_inference_steps=10, dropout=0.0, **size)
        torch.manual_seed(0)
        policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 39))),
                                                  Bounded(-1, 1, shape=(4,)), cfg).eval()
    steps = 3 * policy.config.n_valid if args.quick else args.steps
    OUT.mkdir(parents=True, exist_ok=True)
    rows, export_s, folders = [], {}, {}
    for weights in args.weights:
        started = time.perf_counter()
        tag = "" if weights == "float32" else f"_{weights}"
        folders[weights] = folder = export_policy(policy, OUT / (("exported_quick" if args.quick else "exported") + tag),
                                                  aot=args.aot, weights=weights)
        export_s[weights] = time.perf_counter() - started
        for aot in ((False, True) if args.aot else (False,)):
            for load in ((False,) if args.no_load or args.quick else (False, True)):
                for threads in ((1,) if args.quick else (1, 2)):
                    r = run_robot(folder, args.hz, steps, threads, aot, load)
                    rows.append((f"exported{'' if weights == 'float32' else ' ' + weights}, "
                                 f"{'AOTInductor' if aot else 'program'}", threads, "busy core" if load else "quiet", r))
                    print(rows[-1][:3], {k: v for k, v in r.items() if k != "ar_times"}, flush=True)
    local = []
    threads_before = torch.get_num_threads()
    ar_steps = max(8, steps // policy.config.n_valid)
    torch.set_num_threads(2 if not args.quick else 1)
    local.append(("in process, eager", torch.get_num_threads(), "quiet", in_process(policy, ar_steps)))
    print(local[-1], flush=True)
    for weights in args.weights if not args.quick else ():
        # What a user gets: the thread count chosen by measurement at the call (threads="auto").
        policy.optimize_for_inference(batch_sizes=(1,), weights=weights)
        for load in ((False,) if args.no_load else (False, True)):
            local.append((f"in process, optimize_for_inference{'' if weights == 'float32' else ' ' + weights} "
                          "(threads chosen)", torch.get_num_threads(), "busy core" if load else "quiet",
                          in_process(policy, ar_steps, load)))
            print(local[-1], flush=True)
    torch.set_num_threads(threads_before)
    cfg = policy.config
    lines = ["# The exported policy at a fixed control rate\n", header(),
             f"- policy: {'checkpoint ' + str(args.checkpoint) if args.checkpoint else 'untrained'}, width "
             f"{cfg.d_model}, {cfg.n_layers} layers, history {cfg.history}, chunk {cfg.chunk}, {cfg.n_valid} actions "
             f"an AR step, {cfg.num_inference_steps} DDIM steps, batch 1, state observations (39-d, 2 frames)",
             f"- export: {', '.join(f'{w} {t:.0f} s' for w, t in export_s.items())} (`export_policy`"
             f"{', aot=True' if args.aot else ''}); the robot loop runs in a "
             f"fresh process without cdp at {args.hz:g} Hz for {steps} ticks; 'busy core': another process spins "
             "on one core meanwhile",
             f"- CPU: {cpu_name()} ({cpu_isa()}); times in ms\n",
             "| step | threads | machine | AR step p50 | AR step p99 | AR step max | queue pop p50 | late ticks |",
             "|---|---|---|---|---|---|---|---|"]
    for name, threads, machine, r in rows:
        lines.append(f"| {name} | {threads} | {machine} | {r['ar_p50']:.1f} | {r['ar_p99']:.1f} | {r['ar_max']:.1f} | "
                     f"{r['pop_p50']:.2f} | {r['late']} / {r['ticks']} |")
    for name, threads, machine, r in local:
        lines.append(f"| {name} | {threads} | {machine} | {r['ar_p50']:.1f} | {r['ar_p99']:.1f} | {r['ar_max']:.1f} | - | - |")
    lines.append("")
    for step_name in dict.fromkeys(n for n, *_ in rows + local):
        quiet = [r for n, t, m, r in rows + local if n == step_name and m == "quiet"]
        loaded = [(t, r) for n, t, m, r in rows + local if n == step_name and m == "busy core"]
        if quiet and loaded:
            best = min(r["ar_p50"] for r in quiet)
            for t, r in loaded:
                lines.append(f"- {step_name} under load, {t} thread(s): p99 {r['ar_p99']:.1f} ms = "
                             f"{r['ar_p99'] / best:.2f}x its best quiet p50 ({best:.1f} ms); goal <= 1.5x")
    for weights, folder in folders.items():
        diff = json.loads((folder / "export.json").read_text()).get("aot_max_abs_diff")
        if diff is not None:
            lines.append(f"- {weights}: AOTInductor packages against the programs at export: actions differ by up to "
                         f"{diff:.1e} (the programs equal the policy to 1e-5; see docs/design.md, 'Export')")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.5))
    ax.boxplot([r["ar_times"] for *_, r in rows], whis=(1, 99), showfliers=False)
    ax.set_xticks(range(1, len(rows) + 1), [f"{n.split(', ')[-1]}\n{t} thr, {m}" for n, t, m, _ in rows], fontsize=6)
    ax.set_ylabel("AR step, ms (whiskers p1-p99)")
    ax.set_title(f"exported step at {args.hz:g} Hz ({cpu_isa()})", fontsize=9)
    fig.tight_layout()
    name = args.name or ("deploy_quick" if args.quick else "deploy")
    fig.savefig(Path(__file__).resolve().parent / "results" / f"{name}.png", dpi=120)
    lines.append(f"\n![{name}]({name}.png)\n")
    write(name, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
