"""MetaWorld v3: every task's scripted expert, its success over held-out seeds.

    python benchmarks/metaworld_experts.py [--seeds 20] [--max-steps 200] [--quick]

Writes results/metaworld_experts.md and .png, and src/cdp/envs/metaworld_experts.json, from
which `cdp.envs` registers the tasks whose expert succeeds reliably (>= 90 %).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _common import header, save_bars, write
from cdp.envs import make_env, register_env
from cdp.envs.experts import MetaWorldExpert
from cdp.envs.metaworld import make_metaworld_gym

RELIABLE = 0.9
TABLE = Path(__file__).resolve().parents[1] / "src" / "cdp" / "envs" / "metaworld_experts.json"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    tasks = sorted(name.removesuffix("-v3") for name in ALL_V3_ENVIRONMENTS)
    seeds = 2 if args.quick else args.seeds
    if args.quick:
        tasks = tasks[:3]
    register_env("metaworld", make_metaworld_gym, tasks, MetaWorldExpert)  # every task, to measure them all
    rows = []
    for task in tasks:
        env = make_env(f"metaworld/{task}", obs="state", max_steps=args.max_steps)
        expert = MetaWorldExpert(task)
        wins, firsts, t0 = 0, [], time.perf_counter()
        for seed in range(1000, 1000 + seeds):
            env.set_seed(seed)
            td = env.rollout(args.max_steps, expert)
            s = td["next", "success"].reshape(-1)
            if s.any():
                wins += 1
                firsts.append(int(s.float().argmax()) + 1)
        env.close()
        rows.append({"task": task, "successes": wins, "seeds": seeds,
                     "first_success": round(sum(firsts) / len(firsts), 1) if firsts else None,
                     "seconds_per_episode": round((time.perf_counter() - t0) / seeds, 3)})
        print(f"{task}: {wins}/{seeds}", flush=True)
    lines = ["# MetaWorld v3 scripted experts\n", header(),
             f"- seeds 1000..{999 + seeds}, {args.max_steps}-step episodes (the library's default cap), "
             f"state observations; success = MetaWorld's flag at any step; 'registered' = rate >= {RELIABLE:.0%}\n",
             "| task | successes | rate | first success (mean step) | registered |", "|---|---|---|---|---|"]
    for r in rows:
        rate = r["successes"] / r["seeds"]
        lines.append(f"| {r['task']} | {r['successes']}/{r['seeds']} | {rate:.0%} | {r['first_success'] or '-'} | "
                     f"{'yes' if rate >= RELIABLE else 'no'} |")
    reliable = [r for r in rows if r["successes"] / r["seeds"] >= RELIABLE]
    lines.append(f"\n{len(reliable)} of {len(rows)} tasks registered.")
    name = "metaworld_experts_quick" if args.quick else "metaworld_experts"
    lines.append(save_bars(name, [r["task"] for r in rows], [100 * r["successes"] / r["seeds"] for r in rows],
                           "expert success (%)", horizontal=True))
    write(name, "\n".join(lines) + "\n")
    if not args.quick:
        TABLE.write_text(json.dumps({"max_steps": args.max_steps, "seeds": seeds, "reliable": RELIABLE,
                                     "tasks": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
