"""The paper's MetaWorld comparison at CPU scale: CDP vs DP (state), CDP3 vs DP3 (point clouds),
and the degraded-observation study (point-cloud noise).

    python benchmarks/paper_table.py [--steps 800] [--batch-size 32] [--seeds 0 1 2] [--quick] [--report-only]

Both methods of a pair get the same demonstrations (10 per task from the
scripted expert), encoder, model size, optimiser, steps and evaluation:
20 episodes at 3 checkpoints, the mean of the best 2 (3D Diffusion
Policy's protocol, scaled down). Each finished run is recorded in
``results/paper_table_runs.json`` at once, and a run's evaluations as they
end (``_study.py``: the trainer's checkpoint at each, in the work folder), so
an interrupted benchmark resumes where it stopped, mid-run too. ``--dry-run``
says what is left and what it would cost. Writes ``results/paper_table.md``
and ``paper_table_noise.png``.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from _common import RESULTS, check_device, header, set_threads
from _study import Partial, Record, TrainerFactory, median_or, paired, print_left, run_plan, std, train_evaluating
from cdp.cli import _build_policy
from cdp.data import DemoDataset, collect_demos
from cdp.evaluate import evaluate
from cdp.train import Trainer, TrainConfig

TASKS = ("bin-picking", "box-close", "disassemble", "reach")
PAPER = {  # Table 1 of the paper: (CDP, DP, CDP3, DP3) success in %
    "bin-picking": (24, 21, 43, 38), "box-close": (35, 30, 54, 42),
    "disassemble": (51, 43, 83, 69), "reach": (38, 27, 39, 24),
}
NOISE_TASKS = ("reach", "disassemble")  # fixed before any run, not picked from results
NOISE_LEVELS = (0.0, 0.01, 0.02, 0.04)


def model_config(policy: str) -> dict:
    cfg = dict(history=20, n_valid=8, n_redundant=4, chunk=4, history_noise=1 / 6, d_model=128, n_layers=4, n_heads=4,
               cyclic_period=32, dropout=0.1, num_inference_steps=10)
    if policy == "dp":
        cfg["history"] = 0
    return cfg


def run_key(task, obs, kind, seed) -> str:
    """Seed 0's key has no suffix: the runs recorded before seeds varied are seed 0's."""
    return f"{task}/{obs}/{kind}" + (f"/seed{seed}" if seed else "")


def dataset(root: Path, task: str, obs: str, args, seed: int = 0) -> DemoDataset:
    path = root / (f"{task}-{obs}" + (f"-seed{seed}" if seed else ""))
    if not (path / "meta.json").exists() or DemoDataset.load(path).n_episodes < args.demos:
        kw = {"num_points": args.num_points} if obs == "point_cloud" else {}
        collect_demos(f"metaworld/{task}", obs, episodes=args.demos, seed=seed, max_steps=args.max_steps, out=path,
                      progress=False, **kw)
    return DemoDataset.load(path)


def run_name(task, obs, kind, seed) -> str:
    """The run's folder and partial file in the work folder."""
    return f"{task}-{obs}-{kind}" + (f"-seed{seed}" if seed else "")


def run_one(task, obs, policy_kind, ds, args, work: Path, seed: int = 0, noise_study: bool = True) -> dict:
    """A seed varies the demonstrations (``dataset``), the training and the evaluation episodes together;
    ``noise_study`` adds the point-noise evaluations on :data:`NOISE_TASKS` (this table's, not other studies')."""
    name = run_name(task, obs, policy_kind, seed)
    tcfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup_steps=min(200, args.steps // 10),
                       ema_max=0.999, seed=seed, checkpoint_every=args.steps, log_every=100,
                       device=args.device)
    env_kwargs = ds.meta.get("env_kwargs", {})

    def success(p, noise=0.0):
        return evaluate(p, f"metaworld/{task}", obs, episodes=args.eval_episodes, max_steps=args.max_steps,
                        noise=noise, seed=100_000 + 1000 * seed, env_kwargs=env_kwargs)["success_rate"]

    part = Partial(work / "partial" / f"{name}.json")

    def build():  # the global RNG seeded, as the runs recorded before the study runner were built
        torch.manual_seed(seed)
        return _build_policy(ds, model_config(policy_kind), policy_kind)

    factory = TrainerFactory(build, ds, tcfg, work / name)
    t0 = time.time()
    trainer, evals = train_evaluating(factory, args.steps, args.evals, success, part)
    best = sorted(evals, reverse=True)[: args.best]
    out = {"task": task, "obs": obs, "policy": policy_kind, "seed": seed, "evals": list(evals),
           "score": sum(best) / len(best), "seconds": round(time.time() - t0),
           "train_seconds": round(trainer.train_seconds),
           "final_loss": sum(trainer.history[-50:]) / max(1, len(trainer.history[-50:]))}
    if noise_study and obs == "point_cloud" and task in NOISE_TASKS:
        noise = part.data.setdefault("noise", {})
        for n in NOISE_LEVELS:
            if str(n) not in noise:
                noise[str(n)] = success(trainer.ema.model, n)
                part.keep()
        out["noise"] = dict(noise)
    return out


def _todo_cost(todo, runs) -> float:
    """Hours the runs left would take here, from the recorded runs' seconds (2 minutes a run where none is)."""
    seconds = 0.0
    for task, obs, kind, seed in todo:
        same = [r["seconds"] for r in runs.values() if (r["obs"], r["policy"]) == (obs, kind) and "seconds" in r]
        seconds += median_or(same, 120.0)
    return seconds / 3600


BUDGET = (("--steps", int, 800), ("--batch-size", int, 32), ("--lr", float, 1e-3), ("--demos", int, 10),
          ("--max-steps", int, 200), ("--num-points", int, 128), ("--eval-episodes", int, 20), ("--evals", int, 3),
          ("--best", int, 2))


def add_budget(p: argparse.ArgumentParser) -> None:
    """This table's budget and protocol flags, for a study whose runs pair with its runs (official_train.py)."""
    for flag, kind, default in BUDGET:
        p.add_argument(flag, type=kind, default=default)


def main():
    p = argparse.ArgumentParser()
    add_budget(p)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu",
                   help="where the policies train and act (cuda: a GPU); the envs stay on the CPU")
    p.add_argument("--tasks", nargs="*", default=list(TASKS))
    p.add_argument("--seeds", type=int, nargs="*", default=[0], help="each seed varies the demonstrations, training "
                   "and evaluation together; the table gives the mean and spread over the seeds run")
    p.add_argument("--obs", nargs="*", default=["state", "point_cloud"], choices=["state", "point_cloud"])
    p.add_argument("--name", default="paper_table", help="results/<name>.md and <name>_runs.json: another budget, "
                   "another name")
    p.add_argument("--work", type=Path, default=Path("outputs/paper_table"))
    p.add_argument("--quick", action="store_true", help="a tiny setting, for the test suite")
    p.add_argument("--report-only", action="store_true", help="write the table from the runs recorded so far")
    p.add_argument("--dry-run", action="store_true", help="say how many runs are left and what they would cost")
    args = p.parse_args()
    if args.quick:
        args.steps, args.demos, args.max_steps, args.eval_episodes, args.evals, args.best = 4, 1, 60, 1, 1, 1
        args.tasks = ["reach"]
        args.work = args.work.parent / "paper_table_quick"  # never resume a real run's checkpoints at 4 steps
    set_threads(args.threads)
    check_device(args.device, "paper_table")
    name = "paper_table_quick" if args.quick else args.name
    record = Record(RESULTS / f"{name}_runs.json")
    runs = record.read()
    if args.report_only:
        return report(runs, args, name)
    plan = [(task, obs, kind, seed) for seed in args.seeds for task in args.tasks for obs in args.obs
            for kind in ("cdp", "dp")]
    if args.dry_run:
        todo = [q for q in plan if run_key(*q) not in runs]
        return print_left("paper_table", len(todo), len(plan), _todo_cost(todo, runs))

    def run(q):
        task, obs, kind, seed = q
        return run_one(task, obs, kind, dataset(args.work / "data", task, obs, args, seed), args, args.work, seed)

    def recorded(q):  # a recorded run's evaluations so far are done with
        Partial(args.work / "partial" / f"{run_name(*q)}.json").done()

    runs = run_plan(plan, record, lambda q: run_key(*q), run, said=lambda key, r: str(r), recorded=recorded)
    report(runs, args, name)


def noise_curves(runs) -> dict:
    """(task, policy) -> (mean, std) success per noise level over the seeds that ran the sweep."""
    out = {}
    for task in NOISE_TASKS:
        for kind in ("cdp", "dp"):
            rs = [r for k, r in sorted(runs.items()) if _is_run(k, task, "point_cloud", kind) and "noise" in r]
            if rs:
                xs = {n: [r["noise"][str(n)] for r in rs] for n in NOISE_LEVELS}
                out[task, kind] = ({n: statistics.mean(v) for n, v in xs.items()}, {n: std(v) for n, v in xs.items()},
                                   len(rs))
    return out


def noise_goal(curves) -> list[str]:
    """The issue's test, on the seed means: CDP3 keeps >= 80 % of its clean success at a noise level where DP3
    loses half."""
    out = []
    for task in NOISE_TASKS:
        if (task, "cdp") not in curves or (task, "dp") not in curves:
            continue
        c, d = curves[task, "cdp"][0], curves[task, "dp"][0]
        c0, d0 = c[0.0], d[0.0]
        halved = [n for n in NOISE_LEVELS[1:] if d0 > 0 and d[n] <= d0 / 2]
        if not halved:
            out.append(f"- {task}: DP3 never loses half of its clean success ({100 * d0:.0f} %) up to std "
                       f"{NOISE_LEVELS[-1]}, so the test has no level to compare at.")
            continue
        n = halved[0]
        kept = c[n] / c0 if c0 > 0 else float("nan")
        verdict = "met" if c0 > 0 and kept >= 0.8 else "not met"
        out.append(f"- {task}: DP3 halves first at std {n} ({100 * d0:.0f} -> {100 * d[n]:.0f} %); "
                   f"CDP3 there: {100 * c0:.0f} -> {100 * c[n]:.0f} % "
                   f"({'no clean success to keep' if c0 == 0 else f'{kept:.0%} kept'}): goal {verdict}.")
    return ["\nGoal (CDP3 keeps >= 80 % of its clean success where DP3 loses half; seed means):\n", *out, ""] \
        if out else []


def _is_run(key, task, obs, kind) -> bool:
    return key == f"{task}/{obs}/{kind}" or key.startswith(f"{task}/{obs}/{kind}/seed")


def paired_difference(runs, task, obs):
    """CDP minus DP over the seeds both ran (``_study.paired``), in points."""
    by_seed = {kind: {r.get("seed", 0): r["score"] for k, r in runs.items() if _is_run(k, task, obs, kind)}
               for kind in ("cdp", "dp")}
    return paired(by_seed["cdp"], by_seed["dp"])


def report(runs, args, name):
    def seeds(task, obs, kind):
        return [runs[k] for k in sorted(runs) if _is_run(k, task, obs, kind)]

    def score(task, obs, kind):
        rs = seeds(task, obs, kind)
        return None if not rs else 100 * sum(r["score"] for r in rs) / len(rs)

    def cell(task, obs, kind):
        rs = seeds(task, obs, kind)
        if not rs:
            return "-"
        if len(rs) == 1:
            r = rs[0]
            return f"{100 * r['score']:.0f} ({100 * min(r['evals']):.0f}-{100 * max(r['evals']):.0f})"
        xs = [100 * r["score"] for r in rs]
        return f"{statistics.mean(xs):.0f} ± {std(xs):.0f} ({', '.join(f'{x:.0f}' for x in xs)})"

    lines = ["# MetaWorld: CDP vs DP, CDP3 vs DP3 (CPU scale)\n", header(),
             f"- budget: {args.demos} expert demos per task, episodes of {args.max_steps} steps; model width 128, "
             f"4 layers, 4 heads; history 20, chunk 4, 8 + 4 targets, history noise 1/6 (DP: history 0); "
             f"{args.steps} steps at batch {args.batch_size}, AdamW lr {args.lr}, EMA; point clouds of "
             f"{args.num_points} points (+ 4-d robot state)",
             f"- runs made (and resumed) with `python paper_table.py --steps {args.steps} --batch-size "
             f"{args.batch_size}" + ("" if args.seeds == [0] else f" --seeds {' '.join(map(str, args.seeds))}")
             + ("" if name == "paper_table" else f" --name {name} --tasks {' '.join(args.tasks)}"
                                     f" --obs {' '.join(args.obs)}") + "` in `benchmarks/`; "
             "`--report-only` with the same arguments rewrites this table from "
             f"[{name}_runs.json]({name}_runs.json)",
             f"- protocol: {args.eval_episodes} episodes at {args.evals} checkpoints, mean of the best {args.best} "
             "(in brackets: the lowest and highest checkpoint; with several seeds: mean ± std over seeds, "
             "then each seed's score); success in %. With "
             f"{args.best * args.eval_episodes} episodes a score's binomial standard error is up to "
             f"{100 * (0.25 / (args.best * args.eval_episodes)) ** 0.5:.0f} points\n",
             "| task | CDP | DP | paper CDP / DP | CDP3 | DP3 | paper CDP3 / DP3 |", "|---|---|---|---|---|---|---|"]
    wins = {"state": 0, "point_cloud": 0}
    for task in args.tasks:
        c, d = score(task, "state", "cdp"), score(task, "state", "dp")
        c3, d3 = score(task, "point_cloud", "cdp"), score(task, "point_cloud", "dp")
        pc, pd, pc3, pd3 = PAPER[task]
        wins["state"] += c is not None and d is not None and c >= d
        wins["point_cloud"] += c3 is not None and d3 is not None and c3 >= d3
        lines.append(f"| {task} | {cell(task, 'state', 'cdp')} | {cell(task, 'state', 'dp')} | {pc} / {pd} | "
                     f"{cell(task, 'point_cloud', 'cdp')} | {cell(task, 'point_cloud', 'dp')} | {pc3} / {pd3} |")
    planned = {run_key(t, o, k, sd) for t in args.tasks for o in args.obs for k in ("cdp", "dp") for sd in args.seeds}
    done, total = len(planned & set(runs)), len(planned)
    n = len(args.tasks)
    claims = ([f"CDP >= DP on {wins['state']} of {n} tasks (goal: 3 of 4)"] if "state" in args.obs else []) + \
             ([f"CDP3 >= DP3 on {wins['point_cloud']} of {n}"] if "point_cloud" in args.obs else [])
    lines.append("\n" + "; ".join(claims) + f" ({done} of {total} runs done"
                 + ("" if done == total else "; '-' = not run yet: the same command resumes") + ").\n")
    pairs = [(task, obs, paired_difference(runs, task, obs)) for obs in args.obs for task in args.tasks]
    pairs = [(task, obs, p) for task, obs, p in pairs if p]
    if pairs:
        lines += ["## Which comparisons survive the seed spread\n",
                  "CDP minus DP (CDP3 minus DP3) in points, paired by seed (a seed gives both methods the same "
                  "demonstrations and evaluation episodes), with its standard error over seeds; a difference "
                  "survives when it is beyond Student's t at 95 % (4.3 standard errors with 3 seeds, 12.7 with 2).\n",
                  "| task | observation | difference | standard error | seeds | CDP ahead in | verdict |",
                  "|---|---|---|---|---|---|---|"]
        for task, obs, (m, se, both, ahead, verdict) in pairs:
            lines.append(f"| {task} | {obs} | {m:+.1f} | {se:.1f} | {', '.join(map(str, both))} | "
                         f"{ahead} of {len(both)} | {verdict} |")
        lines.append("")
    curves = noise_curves(runs)
    if curves:
        lines += ["## Point-cloud noise (trained on clean clouds, final checkpoint)\n",
                  "Success in % at each noise std (m); with several seeds, mean ± std over seeds.\n",
                  "| task | method | seeds | " + " | ".join(f"std {n}" for n in NOISE_LEVELS) + " |",
                  "|---|---|---|" + "---|" * len(NOISE_LEVELS)]
        for (task, kind), (mean, sd, k) in curves.items():
            label = "CDP3" if kind == "cdp" else "DP3"
            lines.append(f"| {task} | {label} | {k} | " + " | ".join(
                f"{100 * mean[n]:.0f}" + (f" ± {100 * sd[n]:.0f}" if k > 1 else "") for n in NOISE_LEVELS) + " |")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 4))
        for (task, kind), (mean, sd, k) in curves.items():
            ax.errorbar(NOISE_LEVELS, [100 * mean[n] for n in NOISE_LEVELS], yerr=[100 * sd[n] for n in NOISE_LEVELS],
                        fmt="o-" if kind == "cdp" else "s--", capsize=3,
                        label=f"{task} {'CDP3' if kind == 'cdp' else 'DP3'} ({k} seed{'s' if k > 1 else ''})")
        ax.set_xlabel("point-cloud noise std (m)")
        ax.set_ylabel("success (%)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(RESULTS / f"{name}_noise.png", dpi=120)
        lines.append(f"\n![noise]({name}_noise.png)\n")
        lines += noise_goal(curves)
    lines.append("\nPer-run details (every evaluation, seconds, final loss): "
                 f"[{name}_runs.json]({name}_runs.json).\n")
    (RESULTS / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
