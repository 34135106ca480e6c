"""Push-T, Diffusion Policy's headline task: the scripted expert's success over 50 held-out seeds,
and CDP against DP (history 0, the same code path) at a CPU budget, over three seeds.

    python benchmarks/pusht.py [--seeds 0 1 2] [--steps 1500] [--demos 50] [--quick] [--report-only]

Each seed changes the demonstrations, the training and the evaluation together. Both methods get
the same demonstrations (keypoints + agent position, Diffusion Policy's low-dimensional Push-T
setting; episodes end at success), model size, optimiser, steps and evaluation episodes. Every
finished run is recorded in ``results/pusht_runs.json`` at once, so a rerun continues. Writes
``results/pusht.md`` and ``pusht.png``.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from _common import RESULTS, header, save_bars, set_threads
from cdp.cli import _build_policy
from cdp.data import DemoDataset, collect_demos
from cdp.envs import make_env, make_expert
from cdp.evaluate import evaluate
from cdp.train import Trainer, TrainConfig

ENV, OBS, MAX_STEPS = "pusht/push-t", "keypoints", 300


def expert_rate(seeds: int) -> dict:
    env = make_env(ENV, obs="state", max_steps=MAX_STEPS, terminate_on_success=True)
    expert = make_expert(ENV)
    wins, lengths, t0 = 0, [], time.perf_counter()
    for seed in range(1000, 1000 + seeds):
        env.set_seed(seed)
        td = env.rollout(MAX_STEPS, expert, break_when_any_done=True)
        if td["next", "success"].any():
            wins += 1
            lengths.append(td.shape[0])
    env.close()
    return {"successes": wins, "seeds": seeds, "mean_length": sum(lengths) / max(1, len(lengths)),
            "seconds_per_episode": (time.perf_counter() - t0) / seeds}


def model_config(kind: str, quick: bool) -> dict:
    cfg = dict(history=20, n_valid=8, n_redundant=4, chunk=4, history_noise=1 / 6, d_model=128, n_layers=2,
               n_heads=4, cyclic_period=32, dropout=0.1, num_inference_steps=10)
    if quick:
        cfg.update(d_model=32, n_layers=1, history=8, n_valid=4, n_redundant=0, cyclic_period=16)
    if kind == "dp":
        cfg["history"] = 0
    return cfg


def run_one(kind: str, seed: int, ds: DemoDataset, args, work: Path) -> dict:
    policy = _build_policy(ds, model_config(kind, args.quick), kind, seed=seed)
    tcfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup_steps=min(200, args.steps // 10),
                       ema_max=0.999, seed=seed, checkpoint_every=args.steps, log_every=100)
    t0 = time.time()
    trainer = Trainer(policy, ds, tcfg, work / f"{kind}-{seed}", progress=False, overwrite=True)
    trainer.fit()
    train_s = time.time() - t0
    r = evaluate(trainer.ema.model, ENV, OBS, episodes=args.eval_episodes, max_steps=MAX_STEPS,
                 seed=100_000 + 1000 * seed)
    return {"kind": kind, "seed": seed, "success": r["success_rate"], "episodes": r["episodes"],
            "coverage": min(1.0, r["mean_max_reward"]) * 0.95,
            "mean_length": r["mean_length"], "train_seconds": round(train_s, 1), "steps": args.steps,
            "final_loss": trainer.history[-1]}


def report(runs: list, expert: dict | None, args, name: str) -> str:
    def stats(kind, field="success"):
        xs = [100 * r[field] for r in runs if r["kind"] == kind and field in r]
        if not xs:
            return None
        mean = sum(xs) / len(xs)
        sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
        return mean, sd, xs

    lines = ["# Push-T: CDP vs DP at a CPU budget\n", header(),
             f"- {ENV}, {OBS} + agent position; {args.demos} expert demonstrations a seed (episodes end at success, "
             f"cap {MAX_STEPS}); width {model_config('cdp', args.quick)['d_model']}, "
             f"{model_config('cdp', args.quick)['n_layers']} layers, CDP history 20 / chunk 4 / 8 + 4 targets, "
             f"DP history 0; {args.steps} steps at batch {args.batch_size}, lr {args.lr}, EMA; "
             f"{args.eval_episodes} evaluation episodes a run (success = coverage > 0.95 before the cap). "
             "Seeds vary the demonstrations, training and evaluation together.\n"]
    if expert:
        lines.append(f"- Scripted expert (the design of `../shared/experts/pusht.md`): **{expert['successes']}/"
                     f"{expert['seeds']}** held-out seeds (1000..{999 + expert['seeds']}), "
                     f"{expert['mean_length']:.0f} steps an episode on average, "
                     f"{expert['seconds_per_episode']:.2f} s an episode.\n")
    lines += ["| method | success % per seed | mean | std | best coverage % per seed | mean | std |",
              "|---|---|---|---|---|---|---|"]
    for kind, label in (("cdp", "CDP"), ("dp", "DP")):
        s, c = stats(kind), stats(kind, "coverage")
        if s and c:
            lines.append(f"| {label} | {', '.join(f'{x:.0f}' for x in s[2])} | {s[0]:.1f} | {s[1]:.1f} | "
                         f"{', '.join(f'{x:.0f}' for x in c[2])} | {c[0]:.1f} | {c[1]:.1f} |")
    lines.append("\nBest coverage: each episode's highest goal coverage (Diffusion Policy's Push-T score, success "
                 "being coverage > 95 %), averaged over the episodes of a run.")
    n = max(1, args.eval_episodes)
    lines.append(f"\nOne run's binomial standard error at 50 % is {100 * math.sqrt(0.25 / n):.0f} points; "
                 "the spread across seeds is the number to read. The paper reports Push-T on a real robot only.")
    if runs:
        labels = [f"{r['kind']} seed {r['seed']}" for r in runs]
        lines.append(save_bars(name, labels, [100 * r.get("coverage", 0) for r in runs], "best coverage (%)"))
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--expert-seeds", type=int, default=50)
    p.add_argument("--work", type=Path, default=Path("outputs/pusht"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.seeds, args.steps, args.demos, args.eval_episodes, args.expert_seeds = [0], 4, 2, 1, 2
    name = "pusht_quick" if args.quick else "pusht"
    record = RESULTS / f"{name}_runs.json"
    state = json.loads(record.read_text()) if record.exists() else {"runs": [], "expert": None}
    if not args.report_only:
        if state["expert"] is None:
            state["expert"] = expert_rate(args.expert_seeds)
            record.write_text(json.dumps(state, indent=1))
        for seed in args.seeds:
            data = args.work / f"data-{seed}"
            if not (data / "meta.json").exists() or DemoDataset.load(data).n_episodes < args.demos:
                collect_demos(ENV, OBS, episodes=args.demos, seed=seed, max_steps=MAX_STEPS, out=data,
                              end_at_success=True, progress=False)
            ds = DemoDataset.load(data)
            for kind in ("cdp", "dp"):
                if any(r["kind"] == kind and r["seed"] == seed and r["steps"] == args.steps for r in state["runs"]):
                    continue
                state["runs"].append(run_one(kind, seed, ds, args, args.work))
                record.write_text(json.dumps(state, indent=1))
                print(state["runs"][-1], flush=True)
    text = report([r for r in state["runs"] if r["steps"] == args.steps], state["expert"], args, name)
    (RESULTS / f"{name}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    set_threads(2)
    main()
