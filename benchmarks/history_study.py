"""Where the action history must matter: CDP against DP (history 0, same code path) under temporal
degradations, the history-use diagnostic beside the success numbers, and the budget curve.

    python benchmarks/history_study.py degraded [--tasks reach disassemble] [--seeds 0 1 2]  # MetaWorld, state
    python benchmarks/history_study.py degraded --suite robofactory                           # Lift Barrier, clouds
    python benchmarks/history_study.py budget [--budgets 800 1600 3200 6400]                  # MetaWorld reach, state
    python benchmarks/history_study.py report                                                 # tables and plots so far
    python benchmarks/history_study.py degraded --dry-run                                     # runs left, projected hours

Protocol. A seed changes the demonstrations (distinct MetaWorld layouts within a seed: no goal drawn
twice), the training and the evaluation episodes together, and both methods of a seed share all
three, so a difference is paired by seed. Training is clean (as in the paper); the final EMA
checkpoint is evaluated on ``--episodes`` episodes clean and under each temporal degradation at
three levels (``LEVELS``, in ``cdp eval --degrade`` syntax), with the same evaluation seed, so the
degradations' own randomness is the same for both methods. A comparison survives when the paired
difference over seeds is beyond Student's t at 95 % (paper_table.py's test: 4.3 standard errors with
3 seeds). Each CDP checkpoint also gets the history-use diagnostic (``cdp.diagnose.history_use``) on
windows of held-out demonstrations (episodes no seed trains on).

MetaWorld runs use the paper-table budget (paper_table.py: 10 demonstrations, width 128, 4 layers,
800 steps at batch 32). The Lift Barrier suite uses Table 1's recorded settings (robofactory.py:
20 demonstrations of 128-point clouds, history noise 1/2, width 64, 2 layers, 1500 steps) and
evaluates Table 1's checkpoint where it is still on disk (robofactory.py's run folder), else
trains it again with those settings. The budget curve trains a separate run per budget (each with
its own cosine schedule), so a point is what that budget gives, not a checkpoint of a longer run.

Every finished run is written to ``results/history_study_runs.json`` at once (atomically), and a run's
evaluations are kept as they end (in the work folder's ``partial/``), so an interrupted command continues
where it stopped: a trained run's checkpoint is loaded again, not retrained, and its evaluations done are kept.
Commands for different seeds may run side by side (``--seeds 1`` and ``--seeds 2`` at ``--threads 1`` each on a
machine with cores to spare): each adds its runs to the record under a lock. Writes ``results/history_study.md``,
``history_study.png`` and ``history_study_budget.png``.
"""
from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import torch

from _common import RESULTS, header, set_threads
from _study import Partial, Record, median_or, print_left, run_plan, std
from _study import cell as _cell
from _study import paired as _paired

TASKS = ("reach", "disassemble")          # fixed before any run: both succeed well when clean (paper_table.md)
BUDGET_TASK = "reach"
BUDGETS = (800, 1600, 3200, 6400)          # today's paper-table budget up to 8x
# Three levels of each degradation, mild to severe, as `cdp eval --degrade NAME=VALUE` takes them. The stall and
# blackout lengths are in control steps; a MetaWorld episode is 200 of them, an executed chunk 4.
LEVELS = {"frozen": ("0.05,10", "0.1,10", "0.2,10"),       # a stall starts with p a step and lasts 10 steps
          "dropped": ("0.25", "0.5", "0.75"),              # each frame lost with p
          "latency": ("2", "4", "8"),                      # frames d steps late
          "blackout": ("10,zeros", "20,zeros", "40,zeros")}  # k steps of zeros, once an episode
# What a run costs when none of its kind is recorded yet (this 2-core VM): training seconds a step by
# (suite, method), evaluation seconds an episode by suite, demonstration seconds an episode by suite.
DEFAULT_COST = {"train_step": {("metaworld", "cdp"): 0.12, ("metaworld", "dp"): 0.06,
                               ("robofactory", "cdp"): 0.27, ("robofactory", "dp"): 0.05},
                "episode": {"metaworld": 1.5, "robofactory": 18.0}, "demo": {"metaworld": 1.0, "robofactory": 40.0}}


def run_key(study, suite, task, kind, seed, steps) -> str:
    return f"{study}/{suite}/{task}/{kind}/seed{seed}/steps{steps}"


# --- the suites: data, model and evaluation of each -----------------------------------------------------------


def metaworld_model(kind: str, quick: bool = False) -> dict:
    """The paper table's model; ``quick`` (the test suite) a tiny one of the same shape of settings, where the
    paper table's 4 layers at width 128 spent most of the quick study's minutes in evaluation."""
    import paper_table

    if quick:
        return dict(history=0 if kind == "dp" else 8, n_valid=8, n_redundant=4, chunk=4, history_noise=1 / 6,
                    d_model=32, n_layers=1, n_heads=4, cyclic_period=32, dropout=0.1, num_inference_steps=3)
    return paper_table.model_config(kind)


def metaworld_data_path(task: str, seed: int, args, held_out: bool = False) -> Path:
    return args.work / "data" / f"{task}-state-{'heldout' if held_out else 'demos'}-seed{seed}"


def metaworld_data(task: str, seed: int, args, held_out: bool = False):
    """The seed's demonstrations (distinct layouts), or ``held_out``: a few episodes from another seed, for the
    diagnostic's windows."""
    from cdp.data import DemoDataset, collect_demos

    demos, first = (args.held_out, 10_000 + seed) if held_out else (args.demos, seed)
    path = metaworld_data_path(task, seed, args, held_out)
    if not (path / "meta.json").exists() or DemoDataset.load(path).n_episodes < demos:
        collect_demos(f"metaworld/{task}", "state", episodes=demos, seed=first, max_steps=args.max_steps, out=path,
                      progress=False)
    return DemoDataset.load(path)


def robofactory_args(args):
    """robofactory.py's arguments at Table 1's recorded settings, so its data, model and folders are reused."""
    import robofactory

    quick = args.quick
    ns = argparse.Namespace(command="table", seeds=args.seeds, tasks=["lift-barrier"], steps=2 if quick else 1500,
                          batch_size=32, lr=1e-3, demos=1 if quick else 20, evals=1 if quick else 2,
                          episodes=args.episodes, obs=["point_cloud"], eval_envs=1, width=32 if quick else 64,
                          layers=1 if quick else 2, quick=quick, settings=None,
                          work=args.rf_work if args.rf_work else Path("outputs") / ("robofactory_quick" if quick
                                                                                    else "robofactory"))
    ns.max_steps = robofactory.episode_cap("lift-barrier", ns)
    return ns


def lift_barrier_held_out_path(seed: int, args) -> Path:
    import robofactory

    return args.work / "data" / f"lift-barrier-point_cloud{robofactory.TABLE_POINTS}-heldout-seed{seed}"


def lift_barrier_held_out(seed: int, args):
    """A few Lift Barrier demonstrations (128-point clouds) that no seed trains on, for the diagnostic's windows:
    ``--held-out`` episodes from seed 10000 + seed (the training demonstrations start at the seed itself)."""
    import robofactory
    from cdp.data import DemoDataset, collect_demos

    rf = robofactory_args(args)
    path = lift_barrier_held_out_path(seed, args)
    if not (path / "meta.json").exists() or DemoDataset.load(path).n_episodes < args.held_out:
        collect_demos("robofactory/lift-barrier", "point_cloud", episodes=args.held_out, seed=10_000 + seed,
                      max_steps=robofactory.demo_cap("lift-barrier", rf), out=path, progress=False,
                      num_points=robofactory.TABLE_POINTS)
    return DemoDataset.load(path)


def _table_run_dir(rf, kind, seed) -> Path:
    """robofactory.py's folder of Table 1's Lift Barrier point-cloud run (its naming, kept in step with it)."""
    import robofactory

    return rf.work / "runs" / (f"table-lift-barrier-point_cloud{robofactory.TABLE_POINTS}-{kind}-{seed}"
                               f"-T{robofactory.episode_cap('lift-barrier', rf)}")


# --- one run ------------------------------------------------------------------------------------------------


def _evaluate(policy, suite, task, seed, args, degrade=None) -> dict:
    from cdp.evaluate import evaluate

    t0 = time.time()
    if suite == "metaworld":
        r = evaluate(policy, f"metaworld/{task}", "state", episodes=args.episodes, max_steps=args.max_steps,
                     seed=100_000 + 1000 * seed, degrade=degrade)
    else:
        import robofactory

        rf = robofactory_args(args)
        r = evaluate(policy, "robofactory/lift-barrier", "point_cloud", episodes=args.episodes,
                     max_steps=robofactory.episode_cap("lift-barrier", rf), seed=100_000 + 1000 * seed,
                     env_kwargs={"num_points": robofactory.TABLE_POINTS}, degrade=degrade)
    return {"success": r["success_rate"], "episodes": r["episodes"], "seconds": round(time.time() - t0, 1)}


def _finished(run_dir: Path, steps: int):
    """(the EMA policy, its training seconds or None where the checkpoint predates them) of a run in ``run_dir``
    that trained all ``steps``, or None."""
    from cdp import CausalDiffusionPolicy
    from cdp.policy import read_checkpoint

    ckpt = run_dir / "checkpoint.pt"
    if ckpt.exists() and (state := read_checkpoint(ckpt)).get("step") == steps:
        return CausalDiffusionPolicy.load(ckpt), state.get("train_seconds")
    return None


def _train(suite, task, kind, seed, steps, args):
    """(policy, training seconds (None where a finished checkpoint does not say them), dataset, where it came
    from)."""
    from cdp.cli import _build_policy
    from cdp.train import Trainer, TrainConfig

    if suite == "robofactory":
        import robofactory

        rf = robofactory_args(args)
        ds = robofactory.dataset("lift-barrier", "point_cloud", robofactory.TABLE_POINTS, seed, rf)
        table = _finished(_table_run_dir(rf, kind, seed), rf.steps)
        if table is not None:
            return *table, ds, f"Table 1's checkpoint ({_table_run_dir(rf, kind, seed)})"
        model = robofactory.model_config(kind, rf)
        tcfg = dict(steps=rf.steps, batch_size=rf.batch_size, lr=rf.lr)
        source = "trained again with Table 1's recorded settings"
    else:
        ds = metaworld_data(task, seed, args)
        model = metaworld_model(kind, args.quick)
        tcfg = dict(steps=steps, batch_size=args.batch_size, lr=args.lr)
        source = "trained here"
    run_dir = args.work / "runs" / f"{task}-{kind}-seed{seed}-steps{tcfg['steps']}"
    done = _finished(run_dir, tcfg["steps"])  # trained before an interruption cut its evaluations short
    if done is not None:
        return *done, ds, source
    policy = _build_policy(ds, model, kind, seed=seed)
    config = TrainConfig(**tcfg, warmup_steps=min(200, tcfg["steps"] // 10), ema_max=0.999, seed=seed,
                         checkpoint_every=tcfg["steps"], log_every=100)
    trainer = Trainer(policy, ds, config, run_dir, progress=False, overwrite=True)  # an unfinished run starts again
    trainer.fit()
    trainer.save()
    return trainer.ema.model, trainer.train_seconds, ds, source


def _diagnose(policy, suite, task, seed, args) -> dict:
    from cdp.diagnose import history_use

    if suite == "metaworld":
        data = metaworld_data(task, seed, args, held_out=True)
    else:
        data = lift_barrier_held_out(seed, args)
    r = history_use(policy, data, windows=args.windows, seed=seed)
    return {k: r[k] for k in ("loss", "loss_gap", "action_change", "windows", "shift") if k in r}


def partial(key: str, args) -> Partial:
    """A run's evaluations so far, kept until the run is recorded (in the work folder)."""
    return Partial(args.work / "partial" / (key.replace("/", "_") + ".json"))


def run_one(study, suite, task, kind, seed, steps, args) -> dict:
    """One run; each evaluation is kept in its partial file as it ends, so an interrupted run resumes from its
    finished checkpoint and its evaluations so far."""
    part = partial(run_key(study, suite, task, kind, seed, steps), args)
    out = part.data
    policy, train_s, ds, source = _train(suite, task, kind, seed, steps, args)
    if not out:
        out.update({"study": study, "suite": suite, "task": task, "kind": kind, "seed": seed, "steps": steps,
                    "source": source, "train_seconds": None if train_s is None else round(train_s),
                    "demos": ds.n_episodes, "frames": len(ds),
                    "distinct_start_states": ds.meta.get("distinct_start_states"), "episodes": args.episodes,
                    # evaluate() seeds the policy's sampling noise since 2026-12-18; runs without this field drew
                    # it from torch's global RNG (the same episodes, other noise)
                    "eval_noise_seeded": True})
    keep = part.keep

    if "clean" not in out:
        out["clean"] = _evaluate(policy, suite, task, seed, args)
        keep()
    if study == "degraded":
        degraded = out.setdefault("degraded", {})
        for name, levels in LEVELS.items():
            for level in levels:
                if level not in degraded.setdefault(name, {}):
                    degraded[name][level] = _evaluate(policy, suite, task, seed, args, {name: level})
                    keep()
        if kind == "cdp" and "diagnostic" not in out:
            out["diagnostic"] = _diagnose(policy, suite, task, seed, args)
    return out


# --- the plan, its cost, the record ---------------------------------------------------------------------------


def plan(args) -> list[tuple]:
    """(study, suite, task, kind, seed, steps) of every run the command asks for."""
    if args.command == "degraded":
        tasks = ["lift-barrier"] if args.suite == "robofactory" else args.tasks
        steps = robofactory_args(args).steps if args.suite == "robofactory" else args.steps
        return [("degraded", args.suite, task, kind, seed, steps) for seed in args.seeds for task in tasks
                for kind in ("cdp", "dp")]
    if args.command == "budget":  # budget by budget, so an interrupted curve has all seeds of its first budgets
        return [("budget", "metaworld", BUDGET_TASK, kind, seed, b) for b in args.budgets for seed in args.seeds
                for kind in ("cdp", "dp")]
    return []


def same_run(runs, study, suite, task, kind, seed, steps, args):
    """The degraded study's run that a budget run would repeat exactly (same task, method, seed, steps and
    evaluation), so its clean score is the budget point; None if there is none."""
    if study != "budget" or steps != args.steps or args.quick:
        return None
    r = runs.get(run_key("degraded", suite, task, kind, seed, steps))
    if r is None or r.get("episodes") != args.episodes:
        return None
    return {k: v for k, v in r.items() if k not in ("degraded", "diagnostic")} | {
        "study": "budget", "source": f"the degraded study's run {run_key('degraded', suite, task, kind, seed, steps)}"}


def demos_left(suite: str, task: str, seed: int, args, held_out: bool) -> int:
    """Episodes a seed's runs still have to collect: its training demonstrations, and the held-out ones of the
    diagnostic (``held_out``: a CDP run of the seed is left)."""
    from cdp.data import DemoDataset

    def left(path, want):
        return max(0, want - (DemoDataset.load(path).n_episodes if (path / "meta.json").exists() else 0))

    if suite == "robofactory":
        import robofactory

        rf = robofactory_args(args)
        train = left(robofactory.dataset_path("lift-barrier", "point_cloud", robofactory.TABLE_POINTS, seed, rf),
                     rf.demos)
        return train + (left(lift_barrier_held_out_path(seed, args), args.held_out) if held_out else 0)
    train = left(metaworld_data_path(task, seed, args), args.demos)
    return train + (left(metaworld_data_path(task, seed, args, True), args.held_out) if held_out else 0)


def estimate(todo, runs, args) -> float:
    """Hours the runs left would take here, from the recorded runs' costs (DEFAULT_COST where none is recorded),
    with the demonstrations not on disk yet."""
    seeds = {}
    for _, suite, task, kind, seed, _ in todo:
        seeds[(suite, task, seed)] = seeds.get((suite, task, seed), False) or kind == "cdp"
    seconds = 0.0 if getattr(args, "work", None) is None else sum(  # a report's namespace has no data folder
        demos_left(suite, task, seed, args, cdp) * DEFAULT_COST["demo"][suite] for (suite, task, seed), cdp in seeds.items())
    for study, suite, task, kind, seed, steps in todo:
        same = [r for r in runs.values() if (r["suite"], r["kind"]) == (suite, kind) and (r["train_seconds"] or 0) > 0]
        per_step = median_or([r["train_seconds"] / r["steps"] for r in same],
                             DEFAULT_COST["train_step"][(suite, kind)])
        evals = [e for r in runs.values() if r["suite"] == suite for e in _evals(r)]
        per_episode = (sum(e["seconds"] for e in evals) / sum(e["episodes"] for e in evals) if evals
                       else DEFAULT_COST["episode"][suite])
        n_evals = 1 + (sum(map(len, LEVELS.values())) if study == "degraded" else 0)
        seconds += per_step * steps + per_episode * args.episodes * n_evals
    return seconds / 3600


def _evals(r):
    return [r["clean"], *(e for levels in r.get("degraded", {}).values() for e in levels.values())]


# --- the report -----------------------------------------------------------------------------------------------


def paired(cdp: dict, dp: dict):
    """CDP minus DP in points over the seeds both have: (mean, se, n, CDP ahead in, verdict) or None."""
    p = _paired(cdp, dp)
    return None if p is None else (p[0], p[1], len(p[2]), p[3], p[4])


def _success(runs, study, suite, task, kind, steps, name=None, level=None) -> dict:
    """seed -> success of the matching runs, clean or under ``name`` at ``level``."""
    out = {}
    for r in runs.values():
        if (r["study"], r["suite"], r["task"], r["kind"], r["steps"]) != (study, suite, task, kind, steps):
            continue
        out[r["seed"]] = r["clean"]["success"] if name is None else r["degraded"][name][level]["success"]
    return out


SUITE_NAMES = {"metaworld": "MetaWorld", "robofactory": "Lift Barrier"}


def report(runs: dict, args, name: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # The episodes per condition as recorded (MetaWorld's runs and Lift Barrier's were evaluated on different counts)
    by_suite = {}
    for r in runs.values():
        by_suite.setdefault(SUITE_NAMES.get(r["suite"], r["suite"]), set()).add(r["clean"]["episodes"])
    counts = sorted(set().union(*by_suite.values())) or [args.episodes]
    episodes = (str(counts[0]) if len(counts) == 1 else
                ", ".join(f"{'/'.join(map(str, sorted(v)))} ({suite})" for suite, v in sorted(by_suite.items())))
    lines = ["# Where the action history must matter: temporal degradations, history use, budget\n", header(),
             "- protocol: a seed varies the demonstrations, training and evaluation together and both methods of a "
             "seed share them; final EMA checkpoint; "
             f"{episodes} evaluation episodes per condition (a success rate's binomial standard error is up to "
             f"{100 * (0.25 / min(counts)) ** 0.5:.0f} points); success in %, mean ± std over seeds; "
             "degradations at evaluation only, training clean",
             "- MetaWorld (state): paper_table.py's budget (10 demonstrations of distinct layouts, width 128, 4 "
             "layers, history 20, chunk 4, 8 + 4 targets, history noise 1/6; DP: history 0), 800 steps at batch 32; "
             "Lift Barrier (128-point clouds): robofactory.py's Table 1 settings",
             f"- levels (`cdp eval --degrade` syntax): " + "; ".join(f"{k} {', '.join(v)}" for k, v in LEVELS.items()),
             f"- record: [{name}_runs.json]({name}_runs.json); the same command resumes, `report` rewrites this file\n"]
    degraded = [r for r in runs.values() if r["study"] == "degraded"]
    groups = sorted({(r["suite"], r["task"], r["steps"]) for r in degraded})
    survived = []
    if groups:
        lines += ["## Success under temporal degradations\n",
                  "CDP / DP success in %, and CDP minus DP in points paired by seed (± its standard error; "
                  "**bold** where it survives Student's t at 95 %; seeds: CDP / DP where a seed has one method "
                  "only so far, each column its own seeds' mean ± std).\n",
                  "| task | degradation | level | seeds | CDP | DP | CDP - DP | verdict |",
                  "|---|---|---|---|---|---|---|---|"]
        for suite, task, steps in groups:
            rows = [("clean", None)] + [(n, lv) for n in LEVELS for lv in LEVELS[n]]
            for deg, level in rows:
                c = _success(runs, "degraded", suite, task, "cdp", steps, None if level is None else deg, level)
                d = _success(runs, "degraded", suite, task, "dp", steps, None if level is None else deg, level)
                p = paired(c, d)
                diff = "-" if p is None else (f"**{p[0]:+.1f} ± {p[1]:.1f}**" if p[4] != "within the spread"
                                              else f"{p[0]:+.1f} ± {p[1]:.1f}")
                verdict = "-" if p is None else f"{p[4]} (CDP ahead in {p[3]} of {p[2]})"
                if p is not None and p[4] == "CDP ahead" and level is not None:
                    survived.append(f"{task} {deg} {level}")
                seeds = len(set(c) & set(d)) if set(c) == set(d) else f"{len(c)} / {len(d)}"  # a seed half run
                lines.append(f"| {task} | {deg} | {level or '-'} | {seeds} | {_cell(c)} | {_cell(d)} | "
                             f"{diff} | {verdict} |")
        lines.append("")
        lines.append("Goal (CDP's lead survives at 95 % under at least one degradation on some task): "
                     + (f"met ({'; '.join(survived)})." if survived else "not met by the runs so far."))
        lines.append("")
        # Datasets: how many distinct start states each seed's demonstrations hold.
        ds_rows = sorted({(r["task"], r["seed"], r["demos"], r.get("distinct_start_states")) for r in degraded})
        lines += ["Demonstrations per seed (distinct start states / episodes): " + "; ".join(
            f"{t} seed {s}: {k} / {n}" for t, s, n, k in ds_rows) + ".\n"]
        diag = [r for r in degraded if "diagnostic" in r]
        if diag:
            lines += ["## History use of the CDP checkpoints\n",
                      "On held-out windows: the denoising loss with the true history, and its rise (and the mean change "
                      "of the deterministic actions, normalised units) when the history is another episode's, zeroed, "
                      "or the same episode's one history length earlier. A model that ignores its history has no gap.\n",
                      "| task | seed | windows | loss (true) | gap: other episode | gap: zeroed | gap: shifted | "
                      "action change: other / zeroed / shifted |", "|---|---|---|---|---|---|---|---|"]
            for r in sorted(diag, key=lambda r: (r["task"], r["seed"])):
                g, a = r["diagnostic"]["loss_gap"], r["diagnostic"]["action_change"]
                lines.append(f"| {r['task']} | {r['seed']} | {r['diagnostic']['windows']} | "
                             f"{r['diagnostic']['loss']['true']:.4f} | {g['other episode']:+.4f} | {g['zeroed']:+.4f} | "
                             f"{g['shifted']:+.4f} | {a['other episode']:.3f} / {a['zeroed']:.3f} / {a['shifted']:.3f} |")
            lines.append("")
        fig, axes = plt.subplots(len(groups), len(LEVELS), figsize=(3.2 * len(LEVELS), 2.8 * len(groups)),
                                 squeeze=False)
        for gi, (suite, task, steps) in enumerate(groups):
            for di, deg in enumerate(LEVELS):
                ax = axes[gi][di]
                xs = ["clean", *LEVELS[deg]]
                for kind, style in (("cdp", "o-"), ("dp", "s--")):
                    vals = [_success(runs, "degraded", suite, task, kind, steps)] + [
                        _success(runs, "degraded", suite, task, kind, steps, deg, lv) for lv in LEVELS[deg]]
                    if not vals[0]:
                        continue
                    ax.errorbar(range(len(xs)), [100 * statistics.mean(v.values()) for v in vals],
                                yerr=[100 * std(list(v.values())) for v in vals], fmt=style, capsize=3,
                                label=f"{kind.upper()} ({len(vals[0])} seed{'s' if len(vals[0]) > 1 else ''})")
                ax.set_xticks(range(len(xs)), xs, fontsize=7)
                ax.set_title(f"{task}: {deg}", fontsize=9)
                ax.set_ylim(-5, 105)
                if di == 0:
                    ax.set_ylabel("success (%)")
                    ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(RESULTS / f"{name}.png", dpi=110)
        plt.close(fig)
        lines.append(f"![degradations]({name}.png)\n")
    budget = [r for r in runs.values() if r["study"] == "budget"]
    if budget:
        steps_run = sorted({r["steps"] for r in budget})
        lines += [f"## Budget curve ({BUDGET_TASK}, state)\n",
                  "Success in % at the final checkpoint of a run trained for that many steps (its own cosine "
                  "schedule), mean ± std over seeds; CDP minus DP paired by seed.\n",
                  "| steps | seeds | CDP | DP | CDP - DP | verdict |", "|---|---|---|---|---|---|"]
        fig, ax = plt.subplots(figsize=(5, 3.6))
        for kind, style in (("cdp", "o-"), ("dp", "s--")):
            pts = [(s, _success(runs, "budget", "metaworld", BUDGET_TASK, kind, s)) for s in steps_run]
            pts = [(s, v) for s, v in pts if v]
            if pts:
                ax.errorbar([s for s, _ in pts], [100 * statistics.mean(v.values()) for _, v in pts],
                            yerr=[100 * std(list(v.values())) for _, v in pts], fmt=style, capsize=3,
                            label=kind.upper())
        for s in steps_run:
            c = _success(runs, "budget", "metaworld", BUDGET_TASK, "cdp", s)
            d = _success(runs, "budget", "metaworld", BUDGET_TASK, "dp", s)
            p = paired(c, d)
            lines.append(f"| {s} | {len(set(c) & set(d))} | {_cell(c)} | {_cell(d)} | "
                         + ("- | - |" if p is None else f"{p[0]:+.1f} ± {p[1]:.1f} | {p[4]} |"))
        ax.set_xscale("log", base=2)
        ax.set_xlabel("training steps")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(RESULTS / f"{name}_budget.png", dpi=110)
        plt.close(fig)
        lines.append(f"\n![budget]({name}_budget.png)\n")
    todo = [p for p in plan(args) if run_key(*p) not in runs] if args.command in ("degraded", "budget") else []
    if todo:
        lines.append(f"{len(todo)} planned runs not made yet (about {estimate(todo, runs, args):.1f} h here); "
                     "the same command resumes.\n")
    text = "\n".join(lines) + "\n"
    (RESULTS / f"{name}.md").write_text(text)
    print(text)
    return text


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=("degraded", "budget", "report"))
    p.add_argument("--suite", choices=("metaworld", "robofactory"), default="metaworld",
                   help="degraded only: MetaWorld state tasks, or Lift Barrier with point clouds")
    p.add_argument("--tasks", nargs="*", default=list(TASKS))
    p.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    p.add_argument("--budgets", type=int, nargs="*", default=list(BUDGETS))
    p.add_argument("--steps", type=int, default=800, help="MetaWorld's training steps in the degraded study")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--demos", type=int, default=10)
    p.add_argument("--held-out", type=int, default=3, help="held-out demonstrations for the diagnostic's windows")
    p.add_argument("--windows", type=int, default=256)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--work", type=Path, default=Path("outputs/history_study"))
    p.add_argument("--rf-work", type=Path, default=None,
                   help="robofactory.py's work folder, where Table 1's checkpoints are looked for "
                        "(default: outputs/robofactory)")
    p.add_argument("--quick", action="store_true", help="a tiny setting, for the test suite")
    p.add_argument("--dry-run", action="store_true", help="say how many runs are left and what they would cost")
    args = p.parse_args()
    if args.quick:
        args.seeds, args.tasks, args.budgets = args.seeds[:1], ["reach"], [2, 4]
        args.steps, args.demos, args.held_out, args.windows, args.max_steps, args.episodes = 4, 1, 1, 8, 60, 1
        args.work = args.work.parent / "history_study_quick"  # never resume a real run's checkpoints at 4 steps
    set_threads(args.threads)
    name = "history_study_quick" if args.quick else "history_study"
    record = Record(RESULTS / f"{name}_runs.json")
    runs = record.read()
    todo = [q for q in plan(args) if run_key(*q) not in runs]
    if args.dry_run:
        todo = [q for q in todo if not same_run(runs, *q, args)]  # those cost nothing
        return print_left(args.command, len(todo), len(plan(args)), estimate(todo, runs, args))
    runs = run_plan(todo, record, lambda q: run_key(*q),
                    lambda q: same_run(record.read(), *q, args) or run_one(*q, args),
                    said=lambda key, r: f"clean {r['clean']['success']:.2f}",
                    recorded=lambda q: partial(run_key(*q), args).done())
    report(runs, args, name)


if __name__ == "__main__":
    main()
