"""The official CDP3 and DP3 trained beside ours: the same demonstrations, budget, evaluation episodes and seeds.

    python benchmarks/official_train.py --official PATH [--tasks disassemble bin-picking lift-barrier] [--seeds 0 1 2]
        [--steps 800] [--batch-size 32] [--evals 3] [--name official_train] [--device cpu] [--quick] [--report-only]
        [--dry-run]

``PATH`` is a folder of the official code (GaavaMa/Causal-Diffusion-Policy: the folder that holds its
``diffusion_policy`` package). Nothing of it is copied here (``_official.py`` imports it, shims its old pins,
and adapts cdp's data and envs to it); it needs ``pip install einops termcolor diffusers``.

The four methods of a seed share everything a seed varies: ``paper_table.py``'s demonstrations (10 scripted
expert episodes of 200 steps, 128-point clouds + the 4-d robot state), its gradient steps and batch, and its
evaluation (20 episodes at 3 evenly spaced checkpoints, env seeds ``100000 + 1000 * seed``). Ours (CDP3, DP3:
ours with history 0) are ``paper_table.py``'s runs (read from ``results/paper_table_runs.json``, run here
where missing); the official ones are trained here with their own ``compute_loss``, optimiser, cosine
schedule and EMA, and evaluated through :class:`_official.OfficialActor` in :func:`cdp.evaluate.evaluate`.

The reduced size, one for all four (the CPU cannot train the official size: ``official_settings``):
width 128, 4 layers, 4 heads (ours and the official CDP3); DP3's U-Net at down_dims (64, 128, 256); the
official models condition on ``--obs-steps`` 8 frames (their ``n_obs_steps``: action history and observation
frames both; ours: 20 past actions, 2 frames) and act ``--action-steps`` 4 at a time (ours: chunk 4); the
official CDP3 samples with 10 noise levels (its TEDi sampler steps each position one training level a call,
so its inference steps equal its training steps: its 100 cost 100 transformer passes a chunk, 22 s an episode
here). Peak LR 1e-3 with min(200, steps / 10) warmup steps for all four (80 at 800) (the official 1e-4 with 1000 / 500 warmup steps would
not finish warming up in 800 steps).

A RoboFactory task (``lift-barrier``, ``place-food``) pairs with ``robofactory.py``'s Table 1 runs instead:
its datasets (20 demonstrations of the task's length, 128-point clouds + the arms' joint positions), its
budget and protocol (``robofactory.BUDGET``: 1500 steps at batch 32, 2 checkpoints x 10 episodes in one env,
width 64 and 2 layers for ours and the official CDP3; its score, the mean of both checkpoints, is the
"top 2"), whatever the MetaWorld flags say; ours are read from ``results/robofactory_runs.json``.

Each finished run goes into ``results/official_train_runs.json`` at once and its evaluations into the work
folder as they end, with a checkpoint at each, so a stopped command continues where it stopped.
Another budget is another study: give it its own ``--name`` (its record, and its work folder
``outputs/<name>``) and ``--ours NAME``, since ``paper_table_runs.json`` holds ours at paper_table.py's
budget only; ours are then trained here, as paper_table.py trains them. The long run toward the paper's
budget: ``--tasks disassemble --seeds 0 --steps 4000 --evals 5 --name official_long --ours official_long_ours``.
A run cut off before it was recorded shows in the report (and plot) as "in progress", from its partial file.
``--device cuda`` trains and samples all four on a GPU (the envs stay on the CPU), the route to the paper's
budget (``--steps 96000 --batch-size 64 --evals 15 --best 5``: about 3 days on our 2-core CPUs).
Writes ``results/official_train.md`` and ``official_train.png`` (success against steps, all four).
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from _common import RESULTS, check_device, header, save_fig, set_threads, write
from _official import OfficialActor, OfficialTrainer, load_official, official_settings
from _study import T95, Partial, Record, paired, print_left, run_plan, std

PAPER = {"bin-picking": (43, 38), "box-close": (54, 42), "disassemble": (83, 69), "reach": (39, 24),  # CDP3, DP3
         "lift-barrier": (40, 35), "place-food": (19, 13)}
ROBOFACTORY = ("lift-barrier", "place-food")  # robofactory.py's tasks; the others are paper_table.py's (MetaWorld)
KINDS = ("official-cdp3", "official-dp3", "ours-cdp3", "ours-dp3")
LABEL = {"official-cdp3": "official CDP3", "official-dp3": "official DP3", "ours-cdp3": "our CDP3", "ours-dp3": "our DP3"}


def run_key(task, kind, seed) -> str:
    return f"{task}/{kind}/seed{seed}"


def settings(kind: str, args) -> dict:
    st = official_settings(kind.removeprefix("official-"), n_obs_steps=args.obs_steps, n_action_steps=args.action_steps,
                           width=args.width, layers=args.layers, down_dims=args.down_dims, lr=args.lr, warmup=args.warmup)
    if st["kind"] == "cdp3":
        st["scheduler"]["num_train_timesteps"] = st["policy"]["num_inference_steps"] = args.cdp3_levels
    return st


def budget(task: str, args):
    """The budget, protocol and model size of the runs of ours that ``task``'s runs pair with: the command's
    flags (paper_table.py's) for MetaWorld, robofactory.py's table (``robofactory.BUDGET``: 20 demonstrations,
    1500 steps, 2 checkpoints x 10 episodes of the task's length, width 64, 2 layers) for RoboFactory."""
    if task not in ROBOFACTORY:
        return args
    import robofactory

    b = argparse.Namespace(**vars(args))
    rf = dict(robofactory.BUDGET)
    if args.quick:
        rf.update(steps=args.steps, demos=args.demos, evals=args.evals, episodes=args.eval_episodes,
                  width=args.width, layers=args.layers)
    b.steps, b.batch_size, b.lr, b.demos, b.evals, b.episodes, b.eval_envs, b.width, b.layers = (
        rf[k] for k in ("steps", "batch_size", "lr", "demos", "evals", "episodes", "eval_envs", "width", "layers"))
    b.eval_episodes, b.best, b.num_points = b.episodes, b.evals, robofactory.TABLE_POINTS  # its score: all checkpoints
    b.max_steps = robofactory.episode_cap(task, b)
    b.warmup = args.warmup if args.quick else min(200, b.steps // 10)  # robofactory.py's rule for its trainer
    return b


def demos(task: str, seed: int, args):
    """The dataset of this task and seed that our runs trained on (the same call, so the same episodes):
    paper_table.py's or robofactory.py's."""
    if task in ROBOFACTORY:
        import robofactory

        return robofactory.dataset(task, "point_cloud", args.num_points, seed, args)
    import paper_table

    return paper_table.dataset(args.work / "data", task, "point_cloud", args, seed)


def evaluate_on(task: str, actor, seed: int, ds, args) -> dict:
    """Our evaluation of ``actor`` on the seed's episodes, as the paired runs of ours were evaluated."""
    if task in ROBOFACTORY:
        import robofactory

        r = robofactory._evaluate(actor, task, "point_cloud", args.num_points, seed, args)
        return {"success_rate": r["success"], "successes": r["successes"]}
    from cdp.evaluate import evaluate

    return evaluate(actor, f"metaworld/{task}", "point_cloud", episodes=args.eval_episodes, max_steps=args.max_steps,
                    seed=100_000 + 1000 * seed, env_kwargs=ds.meta.get("env_kwargs", {}))


def run_official(task: str, kind: str, seed: int, off, args) -> dict:
    """Train one official policy to ``args.steps``, evaluating its EMA at ``args.evals`` evenly spaced steps;
    resumes from the checkpoint of its last kept evaluation, or of the one it was cut off in (as
    ``_study.train_evaluating`` resumes ours)."""
    args = budget(task, args)
    ds = demos(task, seed, args)
    name = f"{task}-{kind}-seed{seed}"
    part = Partial(partial_file(task, kind, seed, args))
    ckpt = args.work / name / "checkpoint.pt"
    trainer = OfficialTrainer(off, settings(kind, args), ds, steps=args.steps, batch_size=args.batch_size, seed=seed,
                              device=args.device)
    at = checkpoints(args)
    evals, successes = part.data.setdefault("evals", []), part.data.setdefault("successes", [])
    k = len(evals)
    resumable = {at[k - 1] if 0 < k <= len(at) else None, at[k] if k < len(at) else None} - {None}
    if ckpt.exists() and torch.load(ckpt, weights_only=False)["step"] in resumable:
        trainer.resume(ckpt)
    else:  # another budget's checkpoint, or evaluations no checkpoint explains: start over
        evals.clear()
        successes.clear()
    t0 = time.time()
    for k in range(len(evals), args.evals):
        if trainer.step < at[k]:
            trainer.fit(at[k] - trainer.step)
            trainer.save(ckpt)
        r = evaluate_on(task, OfficialActor(trainer.ema_model), seed, ds, args)
        evals.append(r["success_rate"])
        successes.append(r["successes"])
        part.keep()
    best = sorted(evals, reverse=True)[: args.best]
    return {"task": task, "kind": kind, "seed": seed, "evals": list(evals), "steps_at": at, "final": evals[-1],
            "score": sum(best) / len(best), "successes": list(successes),
            "seconds": round(time.time() - t0), "train_seconds": round(trainer.train_seconds),
            "final_loss": statistics.mean(trainer.losses[-50:]),
            "params": sum(p.numel() for p in trainer.model.parameters())}


def ours_budget_differs(args) -> str:
    """The flags where this study's MetaWorld budget departs from the one ``paper_table_runs.json`` was made at
    (paper_table.py's defaults), as ``--steps 4000 (800)``; empty where it does not. Its records hold no budget."""
    import paper_table

    return ", ".join(f"{flag} {getattr(args, flag[2:].replace('-', '_'))} ({default})"
                     for flag, _, default in paper_table.BUDGET
                     if getattr(args, flag[2:].replace("-", "_")) != default)


def run_ours(task: str, kind: str, seed: int, args) -> dict:
    """Ours from paper_table.py's (or robofactory.py's) record where it is there, else trained here as they are."""
    policy = "cdp" if kind == "ours-cdp3" else "dp"
    if task in ROBOFACTORY:
        return _run_ours_robofactory(task, kind, policy, seed, budget(task, args))
    import paper_table

    recorded = Record(RESULTS / f"{args.ours}_runs.json").read().get(paper_table.run_key(task, "point_cloud", policy, seed))
    r = recorded or paper_table.run_one(task, "point_cloud", policy, demos(task, seed, args), args, args.work, seed,
                                        noise_study=False)
    evals = list(r["evals"])
    return {"task": task, "kind": kind, "seed": seed, "evals": evals,
            "steps_at": [args.steps * k // len(evals) for k in range(1, len(evals) + 1)], "final": evals[-1],
            "score": r["score"], "seconds": r.get("seconds"), "from": f"{args.ours}_runs.json" if recorded else "here"}


def _run_ours_robofactory(task, kind, policy, seed, b) -> dict:
    import robofactory

    source = f"{b.ours}_runs.json" if b.quick else "robofactory_runs.json"
    key = robofactory._planned_key("table", task, "point_cloud", b.num_points, policy, seed, {}, b)
    recorded = Record(RESULTS / source, rekey=robofactory._key).read().get(key)
    r = recorded or robofactory.train_and_evaluate("table", task, "point_cloud", b.num_points, policy, seed, b)
    evals = [e["success"] for e in r["evals"]]
    return {"task": task, "kind": kind, "seed": seed, "evals": evals,
            "steps_at": [b.steps * k // len(evals) for k in range(1, len(evals) + 1)], "final": evals[-1],
            "score": r["score"], "seconds": r.get("train_seconds"), "from": source if recorded else "here"}


def checkpoints(b) -> list[int]:
    """The steps a budget ``b`` (``budget(task, args)``) evaluates at: ``b.evals`` evenly spaced, the last its end."""
    return [b.steps * k // b.evals for k in range(1, b.evals + 1)]


def partial_file(task: str, kind: str, seed: int, args) -> Path:
    """Where a run keeps its evaluations until it is recorded: the official runs' own name (any task), ours
    ``paper_table.run_one``'s (MetaWorld; on RoboFactory ours are robofactory.py's runs, with their own)."""
    import paper_table

    stem = f"{task}-{kind}-seed{seed}" if kind.startswith("official") else paper_table.run_name(
        task, "point_cloud", "cdp" if kind == "ours-cdp3" else "dp", seed)
    return args.work / "partial" / f"{stem}.json"


def in_progress(runs: dict, args) -> dict:
    """``{(task, kind, seed): evaluations so far}`` of this plan's runs cut off (or still running) before they
    were recorded: their partial files in the work folder, which the same command continues."""
    out = {}
    for seed in args.seeds:
        for task in args.tasks:
            for kind in args.kinds:
                if run_key(task, kind, seed) in runs or (task in ROBOFACTORY and kind.startswith("ours")):
                    continue
                evals = Partial(partial_file(task, kind, seed, args)).data.get("evals")
                if evals:
                    out[task, kind, seed] = list(evals)
    return out


def report(runs: dict, args, name: str):
    progress = in_progress(runs, args)

    def scores(task, kind, metric):
        return {r["seed"]: r[metric] for k, r in runs.items() if r["task"] == task and r["kind"] == kind}

    lines = [f"# The official CDP3 and DP3 beside ours (point clouds, CPU scale)\n", header()]
    if any(t not in ROBOFACTORY for t in args.tasks):
        lines.append(
            f"- MetaWorld budget (all four): {args.demos} expert demonstrations per task and seed, {args.steps} gradient "
            f"steps at batch {args.batch_size}, {args.num_points}-point clouds + the 4-d robot state; ours: width 128, "
            "4 layers, history 20, chunk 4, 8 + 4 targets (paper_table.py); the official: width "
            f"{args.width}, {args.layers} layers (CDP3), U-Net down_dims {tuple(args.down_dims)} (DP3); peak LR "
            f"{args.lr}, {args.warmup} warmup steps; protocol: {args.eval_episodes} episodes of {args.max_steps} steps "
            f"at {args.evals} checkpoints")
    rf = [t for t in args.tasks if t in ROBOFACTORY]
    if rf:
        b = budget(rf[0], args)
        lines.append(
            f"- RoboFactory budget (all four): {b.demos} expert demonstrations per task and seed, {b.steps} gradient "
            f"steps at batch {b.batch_size}, {b.num_points}-point clouds + the arms' joint positions; ours: "
            f"width {b.width}, {b.layers} layers, history 20, chunk 4, 8 + 4 targets, history noise 1/2 "
            f"(robofactory.py's table); the official: width {b.width}, {b.layers} layers (CDP3), U-Net down_dims "
            f"{tuple(args.down_dims)} (DP3); peak LR {b.lr}, {b.warmup} warmup steps; protocol: {b.eval_episodes} "
            f"episodes of the task's length ({', '.join(f'{t} {budget(t, args).max_steps}' for t in rf)} steps) at "
            f"{b.evals} checkpoints")
    lines += [
        f"- the official models (all tasks): {args.obs_steps} observation frames and action history, "
        f"{args.action_steps} actions a chunk, CDP3 with {args.cdp3_levels} noise levels (train = inference, its "
        "sampler's rule), cosine LR, EMA (power 0.75)",
        "- parameters of the official models (from the runs): " + "; ".join(
            f"{task} " + ", ".join(f"{LABEL[kind].removeprefix('official ')} {p / 1e6:.2f} M" for kind, p in sorted(
                {r["kind"]: r["params"] for r in runs.values() if r["task"] == task and "params" in r}.items()))
            for task in args.tasks),
        "- **final** = the last checkpoint's success; **top k** = the mean of the best k checkpoints (the paper: the "
        "top 5 of evaluations every 200 of 3000 epochs); seeds paired (a seed's four runs share demonstrations and "
        "evaluation episodes); success in %, mean ± std over seeds",
        f"- record: [{name}_runs.json]({name}_runs.json); the same command resumes, `--report-only` rewrites this",
        *[f"- **in progress**, not in the tables (the same command continues it): {task} {LABEL[kind]} seed {seed}, "
          + ", ".join(f"{100 * e:.0f} %" for e in evals) + " at "
          + ", ".join(map(str, checkpoints(budget(task, args))[:len(evals)])) + " steps"
          for (task, kind, seed), evals in progress.items()],
        "",
        "| task | metric | seeds (each column) | official CDP3 | official DP3 | our CDP3 | our DP3 | paper CDP3 / DP3 |",
        "|---|---|---|---|---|---|---|---|"]

    def cell(xs):
        v = [100 * x for x in xs.values()]
        return "-" if not v else f"{statistics.mean(v):.0f}" + (f" ± {std(v):.0f}" if len(v) > 1 else "")

    for task in args.tasks:
        for metric in ("final", "score"):
            cols = [scores(task, kind, metric) for kind in KINDS]
            seeds = " / ".join(str(len(c)) for c in cols)  # each method's own, in the columns' order
            label = "final" if metric == "final" else f"top {budget(task, args).best}"
            paper = "{} / {}".format(*PAPER[task]) if task in PAPER else "-"
            lines.append(f"| {task} | {label} | {seeds} | " + " | ".join(cell(c) for c in cols) + f" | {paper} |")
    lines += ["\n## Paired differences (points, ± standard error over seeds; Student's t at 95 %)\n",
              "| task | metric | difference | value | seeds | verdict | smallest difference this detects |",
              "|---|---|---|---|---|---|---|"]
    pairs = (("official-cdp3", "ours-cdp3"), ("official-cdp3", "official-dp3"), ("ours-cdp3", "ours-dp3"),
             ("official-dp3", "ours-dp3"))
    for task in args.tasks:
        for metric in ("final", "score"):
            for a, b in pairs:
                p = paired(scores(task, a, metric), scores(task, b, metric), names=(LABEL[a], LABEL[b]))
                if p is None:
                    continue
                m, se, both, ahead, verdict = p
                if se < 1e-6:  # every seed differs by the same amount: t is undefined, say so beside the verdict
                    se, verdict = 0.0, f"{verdict}, every seed by the same amount"
                # The smallest true difference this many seeds would find at 95 % (two-sided, power 80 %: t + 0.84).
                mdd = (T95.get(len(both) - 1, 1.96) + 0.84) * se
                label = "final" if metric == "final" else f"top {budget(task, args).best}"
                lines.append(f"| {task} | {label} | {LABEL[a]} - {LABEL[b]} | "
                             f"{m:+.1f} ± {se:.1f} | {len(both)} | {verdict} ({LABEL[a]} ahead in {ahead}) | "
                             f"{f'{mdd:.0f}' if se else '-'} |")
    lines += ["", *DIFFERENCES]
    write(name, "\n".join(lines) + "\n" + _plot(runs, progress, args, name))


# Read from the official code (policy/cdp3.py, model/diffusion/causal_transformer.py, config/cdp3.yaml,
# env_runner/metaworld_runner.py), not from the paper.
DIFFERENCES = [
    "## What the official CDP3 does that the paper's text (and our CDP) does not\n",
    "1. **A TEDi buffer, one noise level a position** (`DDPMTEDiScheduler`, `get_diff_steps_training`). At its "
    "own settings (horizon 40, 32 observation steps, 8 actions a chunk) the buffer holds one chunk ahead, so the "
    "chunk-wise scheme (90 % of its batches) gives that chunk a single noise level: ordinary chunk diffusion. The "
    "staggered levels only act with several chunks ahead.",
    "2. **History noise 1/50** (`causal_condition_noise_weight: 50`) where the paper's table says 1/6 (ours).",
    "3. **History zeroed before an episode's start** (`sample_start_idx`), and the position embedding started at "
    "`buffer_start_idx` (a frame index into the whole dataset, taken modulo the horizon) or `To - start`.",
    "4. **32 observation frames** through the point encoder, one cross-attention token each, with their own K/V "
    "cache (ours: 2 frames into VACA), and 32 past actions (ours: 20).",
    "5. **100 DDPM steps at inference = its 100 training levels**: its sampler moves each position one training "
    "level a call, so fewer inference steps are not possible without fewer training levels (ours: 10 DDIM steps "
    "of 100 levels). At 100 a chunk costs 100 transformer passes; here the reduced size uses 10 levels for both.",
    "6. **The action one frame late**: it executes the actions at positions `To .. To + Ta - 1` of a window whose "
    "newest observation is frame `To - 1`, i.e. the demonstrator's action of the next frame (its DP3 takes "
    "`To - 1`, as ours do).",
    "7. **Training**: no gradient clipping (ours: 1.0), LR 1e-4 with 1000 warmup steps, cosine, EMA power 0.75 "
    "up to 0.9999; 3000 epochs (about 96,000 steps at batch 64 on 10 demonstrations of 200 steps).",
    "8. **Metric**: the mean of the 5 best evaluations of 20 episodes (`SR_test_L5`), one every 200 epochs; "
    "`cdp train --eval-every` and `cdp eval --top-k` give it for our runs.",
]


def _plot(runs, progress, args, name) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.tasks), figsize=(4.5 * len(args.tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], args.tasks):
        for kind in KINDS:
            rs = [r for r in runs.values() if r["task"] == task and r["kind"] == kind]
            if not rs:
                continue
            steps = rs[0]["steps_at"]
            ys = [[100 * r["evals"][i] for r in rs if len(r["evals"]) > i] for i in range(len(steps))]
            ax.errorbar(steps, [statistics.mean(y) for y in ys], yerr=[std(y) for y in ys], marker="o", capsize=3,
                        label=f"{LABEL[kind]} ({len(rs)} seed{'s' if len(rs) > 1 else ''})", linestyle="--" if kind.startswith("ours") else "-")
        for (t, kind, seed), evals in progress.items():
            if t == task:
                ax.plot(checkpoints(budget(task, args))[:len(evals)], [100 * e for e in evals],
                        marker="x", linestyle=":", label=f"{LABEL[kind]} seed {seed} (in progress)")
        ax.set_ylim(-3, 103)  # success on one scale, whatever the curves span
        ax.set_xlim(0, budget(task, args).steps * 1.04)
        ax.set_title(f"{task} (point clouds)")
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("success (%)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    return save_fig(fig, name)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--official", type=Path, required=True, help="the folder holding the official diffusion_policy")
    p.add_argument("--tasks", nargs="*", default=None, choices=sorted(PAPER),
                   help="MetaWorld tasks pair with paper_table.py's runs, lift-barrier / place-food with "
                        "robofactory.py's table (its budget: robofactory.BUDGET); default: disassemble bin-picking")
    p.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    import paper_table

    paper_table.add_budget(p)  # the budget and protocol of the runs of ours this study pairs with
    p.add_argument("--warmup", type=int, default=None,
                   help="the official models' warmup steps (default: min(200, steps / 10), paper_table.py's rule for ours)")
    p.add_argument("--obs-steps", type=int, default=8, help="the official n_obs_steps (history and frames)")
    p.add_argument("--action-steps", type=int, default=4, help="the official n_action_steps")
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--down-dims", type=int, nargs=3, default=[64, 128, 256])
    p.add_argument("--cdp3-levels", type=int, default=10, help="the official CDP3's noise levels (its yaml: 100)")
    p.add_argument("--kinds", nargs="*", default=list(KINDS), choices=KINDS)
    p.add_argument("--ours", default="paper_table", help="the record of our runs: results/<ours>_runs.json")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu",
                   help="where all four train and act (cuda: a GPU); the envs stay on the CPU")
    p.add_argument("--name", default="official_train", help="results/<name>.md and <name>_runs.json: another budget, "
                   "another name")
    p.add_argument("--work", type=Path, default=None, help="checkpoints, partial runs, datasets (default: outputs/<name>)")
    p.add_argument("--quick", action="store_true", help="a tiny setting, for the test suite")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--dry-run", action="store_true")
    args = p.parse_args()
    name = args.name
    args.work = args.work or Path("outputs") / name  # another budget never resumes this one's checkpoints
    if args.quick:
        args.steps, args.demos, args.max_steps, args.eval_episodes, args.evals, args.best = 4, 1, 60, 2, 2, 1
        args.tasks, args.seeds, args.num_points, args.obs_steps, args.action_steps = args.tasks or ["reach"], [0], 32, 2, 2
        args.width, args.layers, args.down_dims, args.cdp3_levels, args.warmup = 32, 1, [16, 32, 64], 4, 2
        args.work, args.ours, name = args.work.parent / "official_train_quick", "official_train_quick_ours", \
            "official_train_quick"
    args.tasks = args.tasks or ["disassemble", "bin-picking"]
    if args.warmup is None:  # the rule paper_table.run_one gives ours, so that any --steps keeps all four alike
        args.warmup = min(200, args.steps // 10)
    args.threads = set_threads(args.threads)
    check_device(args.device, "official_train")
    record = Record(RESULTS / f"{name}_runs.json")
    runs = record.read()
    if args.report_only:
        return report(runs, args, name)
    plan = [(task, kind, seed) for seed in args.seeds for task in args.tasks for kind in args.kinds]
    if args.dry_run:
        todo = [q for q in plan if run_key(*q) not in runs]
        return print_left("official_train", len(todo), len(plan), 0.2 * len(todo))
    # A run is keyed by task, kind and seed only: a record made at another budget must not stand in for this one.
    for task, kind, seed in plan:
        r, at = runs.get(run_key(task, kind, seed)), checkpoints(budget(task, args))  # --steps and --evals both
        if r and r["steps_at"] != at:
            raise SystemExit(f"official_train: results/{name}_runs.json holds {run_key(task, kind, seed)} trained to "
                             f"{r['steps_at'][-1]} steps, evaluated at {r['steps_at']}, not {at}: give this budget "
                             "its own --name")
    # paper_table_runs.json holds no budget: ours from it pair only with paper_table.py's own.
    if args.ours == "paper_table" and ours_budget_differs(args) and any(
            kind.startswith("ours") and task not in ROBOFACTORY for task, kind, _ in plan):
        raise SystemExit(f"official_train: results/paper_table_runs.json holds ours at paper_table.py's budget, not "
                         f"this one ({ours_budget_differs(args)}): pass --ours NAME, a record of ours at this budget "
                         "(ours are trained here where it has none)")
    off = load_official(args.official)

    def run(q):
        task, kind, seed = q
        return run_official(task, kind, seed, off, args) if kind.startswith("official") else run_ours(task, kind, seed, args)

    def recorded(q):
        if q[1].startswith("official") or q[0] not in ROBOFACTORY:  # robofactory.py ends its own runs' files
            Partial(partial_file(*q, args)).done()

    said = lambda key, r: f"evals {r['evals']} final {r['final']:.2f} score {r['score']:.2f} ({r.get('seconds')} s)"
    runs = run_plan(plan, record, lambda q: run_key(*q), run, said=said, recorded=recorded)
    report(runs, args, name)


if __name__ == "__main__":
    main()
