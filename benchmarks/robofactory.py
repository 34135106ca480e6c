"""The paper's RoboFactory studies at a CPU budget: Table 1's RoboFactory columns, the degraded-observation
curve (Fig. 4a) and the ablations on Lift Barrier.

    python benchmarks/robofactory.py table      [--seeds 0 1 2] [--steps 1500] ...   # CDP/DP (64x64 images), CDP3/DP3 (128 points)
    python benchmarks/robofactory.py degraded   [--seeds 0 1 2] ...                   # CDP3/DP3 on clean 64-point clouds, evaluated degraded
    python benchmarks/robofactory.py ablations  [--seeds 0] ...                       # CDP3: history noise, chunk, history / target lengths
    python benchmarks/robofactory.py report                                           # the tables and plots from the runs so far
    python benchmarks/robofactory.py calibrate                                        # what one run of each kind costs here
    python benchmarks/robofactory.py table --dry-run                                  # runs left and their projected hours

Protocol (the same for every method of a comparison): the seed changes the demonstrations (the
expert's episodes from that seed on), the training and the evaluation episodes together; the
methods of one seed share the demonstrations, encoder, model size, optimiser, steps and
evaluation. Each run is evaluated at ``--evals`` checkpoints of ``--episodes`` episodes (the
MetaWorld table's protocol, scaled down; the paper evaluates 100 episodes at the last epoch), and
its score is the mean over those checkpoints; the table gives the mean and spread over seeds and
each score's binomial standard error. The RoboFactory settings of the paper (history noise 1/2,
images 64x64, clouds 128 points) are kept; the model and the steps are scaled to a 2-core CPU.
Evaluation episodes run in ``--eval-envs`` parallel envs.

Every finished run is written to ``results/robofactory_runs.json`` at once, and a run's evaluations
as they end (``_study.py``: the trainer's checkpoint at each, in the work folder), so an interrupted
command continues where it stopped, mid-run too (a run is keyed by study, task, obs, method, its
settings, seed and steps). Writes ``results/robofactory.md`` and ``robofactory_*.png``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from _common import RESULTS, check_device, header, set_threads
from _study import Partial, Record, TrainerFactory, binomial_se, mean_std, median_or, print_left, run_plan
from _study import train_evaluating
from cdp.envs import default_max_steps, eval_max_steps

TASKS = ("lift-barrier", "place-food")
PAPER_TABLE = {  # Table 1 of the paper, RoboFactory columns: success in %
    ("lift-barrier", "pixels", "cdp"): 22, ("lift-barrier", "pixels", "dp"): 29,
    ("lift-barrier", "point_cloud", "cdp"): 40, ("lift-barrier", "point_cloud", "dp"): 35,
    ("place-food", "pixels", "cdp"): 22, ("place-food", "pixels", "dp"): 17,
    ("place-food", "point_cloud", "cdp"): 19, ("place-food", "point_cloud", "dp"): 13,
}
# The degradations of the robustness study, fixed before any run (not picked from results). Gaussian point
# noise goes well past the 1-4 cm that did not hurt DP3 on MetaWorld.
DEGRADATIONS = [("clean", {}), ("noise 1 cm", {"noise": 0.01}), ("noise 3 cm", {"noise": 0.03}),
                ("noise 6 cm", {"noise": 0.06}), ("noise 12 cm", {"noise": 0.12}),
                ("dropout 50 %", {"dropout": 0.5}), ("dropout 80 %", {"dropout": 0.8}),
                ("occlusion 30 %", {"occlusion": 0.3}), ("occlusion 50 %", {"occlusion": 0.5})]
ABLATIONS = {  # the paper's ablation tables on Lift Barrier (CDP3), success in %
    "history noise": [("1/9", {"history_noise": 1 / 9}, 30), ("1/6", {"history_noise": 1 / 6}, 40),
                      ("1/3", {"history_noise": 1 / 3}, 36), ("1", {"history_noise": 1.0}, 25),
                      ("3", {"history_noise": 3.0}, 25), ("6", {"history_noise": 6.0}, 23)],
    # chunk must divide the history and n_valid: history 16, 8 + 4 targets
    "chunk": [(str(c), {"chunk": c, "history": 16, "n_valid": 8, "n_redundant": 4}, p)
              for c, p in ((1, 1), (2, 5), (4, 35), (8, 40))],
    # The paper's chunk table read as the official code has it: there one number (n_action_steps) is both the
    # history chunk and the actions an AR step executes, and the paper says "only the first chunk-size actions
    # are utilized". The chunk row executes 8 whatever the chunk. Chunk 8 is the same run in both rows, chunk 4 the
    # history-16 run of the 4 + 4 row.
    "chunk = actions executed (history 16, 4 redundant)": [
        (str(c), {"chunk": c, "history": 16, "n_valid": c, "n_redundant": 4}, p)
        for c, p in ((1, 1), (2, 5), (4, 35), (8, 40))],
    "history (targets 4 + 4)": [(str(L), {"history": L, "n_valid": 4, "n_redundant": 4}, p)
                                for L, p in ((4, 0), (8, 0), (16, 36))],
    "history (targets 4 + 8)": [(str(L), {"history": L, "n_valid": 4, "n_redundant": 8}, p)
                                for L, p in ((4, 0), (8, 6), (16, 37))],
    # 8 - ? - 8: n_valid 2 needs chunk 2 (chunks must tile n_valid)
    "valid targets (history 8, 8 redundant)": [(str(v), {"history": 8, "n_valid": v, "n_redundant": 8,
                                                          "chunk": min(4, v)}, p) for v, p in ((2, 0), (4, 6), (8, 33))],
}


# The table's budget, protocol and model size (the defaults of its flags): official_train.py pairs its
# RoboFactory runs with the runs made at these.
BUDGET = dict(steps=1500, batch_size=32, lr=1e-3, demos=20, evals=2, episodes=10, eval_envs=1, width=64, layers=2)

# Table 1's CDP3 settings that a study may change: a change to the value already here is no change.
BASE = dict(history=20, n_valid=8, n_redundant=4, chunk=4, history_noise=0.5)


def model_config(kind: str, args, **changes) -> dict:
    """The model of every run: the paper's history / targets / chunk and RoboFactory's history noise 1/2,
    at a width and depth a 2-core CPU trains in minutes."""
    cfg = dict(BASE, d_model=args.width, n_layers=args.layers, n_heads=4, cyclic_period=64, dropout=0.1, num_inference_steps=10)
    cfg.update(changes)
    if kind == "dp":
        cfg["history"] = 0
    return cfg


def episode_cap(task: str, args) -> int:
    """RoboFactory's own episode length (250 / 300 steps), for demonstrations and evaluation alike.
    Place Food's expert needs it: 0 of 65 episodes succeeded when cut at 200 steps. ``--quick`` (the
    test suite's setting) evaluates 30-step episodes."""
    return 30 if args.quick else eval_max_steps(f"robofactory/{task}")


def demo_cap(task: str, args) -> int:
    """The demonstrations' length: the task's, or under ``--quick`` the expert's cap (it has succeeded)."""
    return default_max_steps(f"robofactory/{task}") if args.quick else episode_cap(task, args)


def dataset_path(task: str, obs: str, points: int, seed: int, args) -> Path:
    name = f"{task}-{obs}{'-' + str(points) if obs == 'point_cloud' else ''}-T{demo_cap(task, args)}-seed{seed}"
    return args.work / "data" / name


TABLE_POINTS = 128  # Table 1's clouds; the degraded study's 64-point clouds are cut from these demonstrations


def fewer_points(source: Path, points: int, path: Path):
    """The dataset at ``source`` with ``points``-point clouds, saved at ``path``: the first ``points``
    of each stored cloud.

    Greedy farthest-point sampling from a fixed first point picks the same first k points whatever
    the number it is asked for, so the prefix is exactly the cloud the env gives at ``points`` (the
    env's sampler is checked for this in tests/test_maniskill.py). The degraded study then trains on
    Table 1's demonstrations without rendering them again. A cloud padded by repetition (fewer valid
    points than stored) has no such prefix: it repeats its first point, and is refused.
    """
    from cdp.data import DemoDataset

    ds = DemoDataset.load(source)
    pc = ds.frames["point_cloud"]                                                  # (N, P, 3)
    if points > pc.shape[1]:
        raise ValueError(f"{path}: cannot cut {points}-point clouds from {pc.shape[1]}-point ones")
    padded = (pc[:, 1:] == pc[:, :1]).all(-1).any(-1)                             # (N,)
    if bool(padded.any()):
        raise ValueError(f"{path}: {int(padded.sum())} stored clouds were padded by repetition (frame "
                         f"{int(padded.nonzero()[0])} first): their first {points} points are not a farthest-point sample")
    frames = ds.frames.clone()
    frames["point_cloud"] = pc[:, :points].contiguous()
    meta = {k: v for k, v in ds.meta.items() if k not in ("format", "files", "frames", "episodes", "obs_shapes")}
    meta["env_kwargs"] = {**meta.get("env_kwargs", {}), "num_points": points}
    meta["derived_from"] = {"dataset": str(source), "num_points": int(pc.shape[1]),
                            "how": f"the first {points} points of each farthest-point sample"}
    DemoDataset(frames, meta).save(path)
    return DemoDataset.load(path)


def dataset(task: str, obs: str, points: int, seed: int, args):
    from cdp.data import DemoDataset, collect_demos

    cap = demo_cap(task, args)
    path = dataset_path(task, obs, points, seed, args)
    if obs == "point_cloud" and points < TABLE_POINTS:
        if not (path / "meta.json").exists() or DemoDataset.load(path).n_episodes < args.demos:
            dataset(task, obs, TABLE_POINTS, seed, args)  # made first if absent
            fewer_points(dataset_path(task, obs, TABLE_POINTS, seed, args), points, path)
        return DemoDataset.load(path)
    kw = {"num_points": points} if obs == "point_cloud" else {"image_size": 64}
    # collect_demos resumes: a rerun appends the missing episodes, never rewrites the kept ones.
    if not (path / "meta.json").exists() or DemoDataset.load(path).n_episodes < args.demos:
        collect_demos(f"robofactory/{task}", obs, episodes=args.demos, seed=seed, max_steps=cap, out=path,
                      progress=False, **kw)
    return DemoDataset.load(path)


def _evaluate(policy, task, obs, points, seed, args, **degrade):
    from cdp.evaluate import evaluate

    kw = {"num_points": points} if obs == "point_cloud" else {"image_size": 64}
    t0 = time.time()
    r = evaluate(policy, f"robofactory/{task}", obs, episodes=args.episodes, max_steps=episode_cap(task, args),
                 seed=100_000 + 1000 * seed,
                 n_envs=args.eval_envs, env_kwargs=kw, **degrade)
    return {"success": r["success_rate"], "episodes": r["episodes"], "seconds": round(time.time() - t0, 1),
            "successes": r["successes"]}


def run_folder(study, task, obs, points, kind, seed, args, changes=None) -> Path:
    """One folder a run (its checkpoint and its partial file): the ablations' settings are in the name, so no
    run overwrites another's checkpoint."""
    changed = "".join(f"-{c}" for c in _changes(changes or {}))
    return args.work / "runs" / (f"{study}-{task}-{obs}{points if obs == 'point_cloud' else ''}-{kind}-{seed}"
                                 f"-T{episode_cap(task, args)}{changed}")


def train_and_evaluate(study, task, obs, points, kind, seed, args, changes=None, degraded=False) -> dict:
    """One run: train on the seed's demonstrations, evaluate at ``args.evals`` checkpoints (and, for the
    degraded study, the last checkpoint under each degradation); each evaluation kept as it ends."""
    from cdp.cli import _build_policy
    from cdp.train import TrainConfig

    ds = dataset(task, obs, points, seed, args)
    tcfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup_steps=min(200, args.steps // 10),
                       ema_max=0.999, seed=seed, checkpoint_every=args.steps, log_every=100,
                       device=args.device)
    run_dir = run_folder(study, task, obs, points, kind, seed, args, changes)
    part = Partial(run_dir.with_name(run_dir.name + ".partial.json"))
    factory = TrainerFactory(lambda: _build_policy(ds, model_config(kind, args, **(changes or {})), kind, seed=seed),
                             ds, tcfg, run_dir)
    trainer, evals = train_evaluating(factory, args.steps, args.evals,
                                      lambda p: _evaluate(p, task, obs, points, seed, args), part)
    out = {"study": study, "task": task, "obs": obs, "points": points, "kind": kind, "seed": seed, "steps": args.steps,
           "max_steps": episode_cap(task, args),
           "changes": changes or {}, "evals": list(evals), "score": sum(e["success"] for e in evals) / len(evals),
           "train_seconds": round(trainer.train_seconds),
           "final_loss": sum(trainer.history[-50:]) / max(1, len(trainer.history[-50:])),
           "demos": ds.n_episodes, "frames": len(ds)}
    out["eval_envs"] = args.eval_envs
    if degraded:
        # "clean" is the last checkpoint's evaluation already: the same policy on the same episodes.
        kept = part.data.setdefault("degraded", {})
        for name, d in DEGRADATIONS:
            if name not in kept:
                kept[name] = evals[-1] if not d else _evaluate(trainer.ema.model, task, obs, points, seed, args, **d)
                part.keep()
        out["degraded"] = {name: kept[name] for name, _ in DEGRADATIONS}
    return out


def _changes(changes: dict) -> list[str]:
    """A run's settings as ``name=value`` strings (floats to 4 digits), sorted, without those equal to
    ``BASE``: for its key and its folder, so two spellings of one model are one run."""
    return [f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in sorted(changes.items())
            if BASE.get(k) != v]


def _key(r) -> str:
    changes = ",".join(_changes(r["changes"]))
    # Runs recorded before 2026-12-06 have no max_steps: they used 200-step episodes, short of the tasks' caps, in 2 envs.
    # The number of evaluation envs is in the key because it changes which episodes a seed evaluates.
    return (f"{r['study']}/{r['task']}/{r['obs']}{r['points']}/{r['kind']}/{changes}/seed{r['seed']}/steps{r['steps']}"
            f"/T{r.get('max_steps', 200)}/E{r.get('eval_envs', 2)}")


def _planned_key(study, task, obs, points, kind, seed, changes, args) -> str:
    """The key a planned run will have in the record."""
    return _key({"study": study, "task": task, "obs": obs, "points": points, "kind": kind, "seed": seed,
                 "steps": args.steps, "changes": changes, "max_steps": episode_cap(task, args), "eval_envs": args.eval_envs})


def _plan(args):
    """(study, task, obs, points, kind, seed, changes, degraded) of every run the command asks for."""
    plan = []
    if args.command == "table":
        for seed in args.seeds:
            for task in args.tasks:
                for obs in args.obs:
                    for kind in ("cdp", "dp"):
                        plan.append(("table", task, obs, TABLE_POINTS, kind, seed, {}, False))
    elif args.command == "degraded":
        for seed in args.seeds:
            for kind in ("cdp", "dp"):
                plan.append(("degraded", "lift-barrier", "point_cloud", 64, kind, seed, {}, True))
    elif args.command == "ablations":
        for seed in args.seeds:
            settings = {}  # a model two tables share (chunk 8, 16-4-4, 8-4-8) is one run
            for rows in ABLATIONS.values():
                for _, changes, _ in rows:
                    settings.setdefault(tuple(_changes(changes)), changes)
            chosen = getattr(args, "settings", None)
            if chosen:  # a further seed for some settings only; spelled as the record keys spell them
                named = {",".join(k): c for k, c in settings.items()}
                unknown = sorted(set(chosen) - set(named))
                if unknown:
                    raise SystemExit(f"--settings: no ablation is spelled {unknown}; the settings are "
                                     f"{sorted(named)}")
                settings = {k: c for k, c in settings.items() if ",".join(k) in chosen}
            plan += [("ablation", "lift-barrier", "point_cloud", 128, "cdp", seed, c, False) for c in settings.values()]
    return plan


# What a run costs when none of its kind is recorded yet (measured on a 2-core VM, default budget): training
# seconds by (obs, method), evaluation episodes a minute by obs, and seconds a demonstration episode.
DEFAULT_COST = {"train": {("point_cloud", "cdp"): 400, ("point_cloud", "dp"): 70, ("pixels", "cdp"): 1300,
                          ("pixels", "dp"): 200},
                "episodes_per_min": {"point_cloud": 3.3, "pixels": 3.9}, "demo_s": 40}


def estimate(plan, runs: dict, args) -> tuple[int, float]:
    """(runs left, hours left) of a plan, from the recorded runs' costs at this budget (DEFAULT_COST else)."""
    done = [r for r in runs.values() if r["steps"] == args.steps]
    left, seconds, datasets = 0, 0.0, set()
    for study, task, obs, points, kind, seed, changes, degraded in plan:
        if _planned_key(study, task, obs, points, kind, seed, changes, args) in runs:
            continue
        left += 1
        train = median_or([r["train_seconds"] for r in done if (r["obs"], r["kind"]) == (obs, kind)],
                          DEFAULT_COST["train"][(obs, kind)])
        evals = [e for r in done if r["obs"] == obs for e in r["evals"]]
        rate = (60 * sum(e["episodes"] for e in evals) / sum(e["seconds"] for e in evals) if evals
                else DEFAULT_COST["episodes_per_min"][obs])
        episodes = args.evals * args.episodes + (len(DEGRADATIONS) - 1) * args.episodes * degraded
        seconds += train + 60 * episodes / rate
        path = dataset_path(task, obs, max(points, TABLE_POINTS) if obs == "point_cloud" else points, seed, args)
        if path not in datasets and not (path / "meta.json").exists():
            datasets.add(path)
            seconds += args.demos * DEFAULT_COST["demo_s"] * demo_cap(task, args) / 250
    return left, seconds / 3600


def report(runs: dict, args, name: str = "robofactory") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Only runs whose episodes had the task's length (earlier ones stopped at 200 steps) are reported.
    rs = [r for r in runs.values() if r["steps"] == args.steps and r.get("max_steps", 200) == episode_cap(r["task"], args)
          and r.get("eval_envs", 2) == args.eval_envs]
    short = [r for r in runs.values() if r["steps"] == args.steps and r not in rs]
    lines = ["# RoboFactory studies at a CPU budget\n", header(),
             f"- command: `python robofactory.py {{table,degraded,ablations}}` with --steps {args.steps} "
             f"--batch-size {args.batch_size} --lr {args.lr} --demos {args.demos} --evals {args.evals} "
             f"--episodes {args.episodes} --width {args.width} --layers {args.layers}\n",
             f"- model: width {args.width}, {args.layers} layers, 4 heads; CDP history 20, chunk 4, 8 + 4 targets, "
             "history noise 1/2 (the paper's RoboFactory setting); DP / DP3: history 0, the same code path. Images "
             "64 x 64, point clouds 128 points (64 for the degraded study). A seed changes the demonstrations, "
             "training and evaluation together.\n",
             f"- score of a run: success over {args.evals} checkpoints x {args.episodes} episodes (of "
             f"{' / '.join(str(episode_cap(t, args)) for t in TASKS)} steps, Lift Barrier / Place Food); per cell the mean "
             "and sample std over seeds, and (in brackets) the binomial standard error of one run's score.\n"]
    if short:
        lines.append(f"- not reported: {len(short)} earlier runs whose demonstrations and evaluation episodes stopped "
                     "at 200 steps, short of the tasks' lengths, evaluated in 2 envs (" + "; ".join(
                         f"{r['task']} {r['obs']} {r['kind']} seed {r['seed']}: {100 * r['score']:.0f} %"
                         for r in short) + "); they stay in the record.\n")
    # 1. Table 1
    table = [r for r in rs if r["study"] == "table"]
    if table:
        lines += ["## Table 1, RoboFactory columns\n",
                  "| task | method | success % per seed | mean | std | paper |", "|---|---|---|---|---|---|"]
        for task in TASKS:
            for obs, kind, label in (("point_cloud", "cdp", "CDP3"), ("point_cloud", "dp", "DP3"),
                                     ("pixels", "cdp", "CDP"), ("pixels", "dp", "DP")):
                cell = sorted((r for r in table if (r["task"], r["obs"], r["kind"]) == (task, obs, kind)),
                              key=lambda r: r["seed"])
                if not cell:
                    continue
                xs = [100 * r["score"] for r in cell]
                n = sum(e["episodes"] for e in cell[0]["evals"])
                m, sd = mean_std(xs)
                per = ", ".join(f"{x:.0f} (±{binomial_se(x / 100, n):.0f})" for x in xs)
                spread = f"{sd:.1f}" if len(xs) > 1 else "-"  # one seed has no spread, not a spread of 0
                lines.append(f"| {task} | {label} | {per} | {m:.1f} | {spread} | {PAPER_TABLE[(task, obs, kind)]} |")
        lines.append("")
    # 2. degraded observations
    deg = [r for r in rs if r["study"] == "degraded"]
    if deg:
        seeds = {kind: sorted(r["seed"] for r in deg if r["kind"] == kind) for kind in ("cdp", "dp")}
        lines += ["## Degraded observations (Fig. 4a): trained on clean 64-point clouds, evaluated degraded\n",
                  f"Seeds: CDP3 {seeds['cdp']}, DP3 {seeds['dp']}; each point is the last checkpoint's "
                  f"{args.episodes} episodes a seed (binomial SE up to {binomial_se(0.5, args.episodes):.0f} points).\n",
                  "| degradation | CDP3 success % (mean ± std over seeds) | DP3 | CDP3 / its clean | DP3 / its clean |",
                  "|---|---|---|---|---|"]
        curves = {}
        for kind in ("cdp", "dp"):
            for label, _ in DEGRADATIONS:
                xs = [100 * r["degraded"][label]["success"] for r in deg if r["kind"] == kind]
                if xs:
                    curves.setdefault(kind, []).append(mean_std(xs))
        for i, (label, _) in enumerate(DEGRADATIONS):
            cells = []
            for kind in ("cdp", "dp"):
                c = curves.get(kind)
                cells.append(f"{c[i][0]:.0f} ± {c[i][1]:.0f}" if c else "-")
            ratios = []
            for kind in ("cdp", "dp"):
                c = curves.get(kind)
                ratios.append(f"{c[i][0] / c[0][0]:.2f}" if c and c[0][0] > 0 else "-")
            lines.append(f"| {label} | {cells[0]} | {cells[1]} | {ratios[0]} | {ratios[1]} |")
        fig, ax = plt.subplots(figsize=(8, 3.5))
        names = [n for n, _ in DEGRADATIONS]
        for kind, label in (("cdp", "CDP3"), ("dp", "DP3")):
            if kind in curves:
                ax.errorbar(range(len(names)), [m for m, _ in curves[kind]], yerr=[s for _, s in curves[kind]],
                            marker="o", capsize=3, label=label)
        ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=7)
        ax.set_ylabel("success %")
        ax.legend()
        fig.tight_layout()
        fig.savefig(RESULTS / f"{name}_degraded.png", dpi=120)
        lines.append(f"\n![degraded]({name}_degraded.png)\n")
    # 3. ablations
    abl = [r for r in rs if r["study"] == "ablation"]
    if abl:
        lines += ["## Ablations on Lift Barrier (CDP3, 128 points)\n",
                  "Each setting changes only what its row says from the model above (history 20, chunk 4, 8 + 4 "
                  "targets, history noise 1/2); the chunk rows use history 16 and 8 + 4 targets so that every "
                  "chunk size tiles them, and execute 8 actions an AR step whatever the chunk; the rows "
                  "'chunk = actions executed' execute one chunk an AR step (8 + 4 targets become c + 4), "
                  "the other reading of the paper's chunk table. The reference row is Table 1's CDP3 run of the same seed (the "
                  "paper's RoboFactory setting, history noise 1/2). Success in % with the binomial standard "
                  "error of the run's score in brackets.\n",
                  "| ablation | setting | success % (per seed) | paper |", "|---|---|---|---|"]
        seeds = sorted({r["seed"] for r in abl})
        ref = [r for r in table if (r["task"], r["obs"], r["kind"]) == ("lift-barrier", "point_cloud", "cdp")
               and r["seed"] in seeds]
        groups = {}
        for title, rows in ABLATIONS.items():
            for label, changes, paper in rows:
                cell = sorted((r for r in abl if _changes(r["changes"]) == _changes(changes)), key=lambda r: r["seed"])
                if not cell:
                    continue
                n = sum(e["episodes"] for e in cell[0]["evals"])
                xs = [100 * r["score"] for r in cell]
                lines.append(f"| {title} | {label} | {', '.join(f'{x:.0f} (±{binomial_se(x / 100, n):.0f})' for x in xs)} "
                             f"| {paper} |")
                groups.setdefault(title, []).append((label, sum(xs) / len(xs), binomial_se(sum(xs) / len(xs) / 100, n * len(xs)), paper))
        for r in sorted(ref, key=lambda r: r["seed"]):
            n = sum(e["episodes"] for e in r["evals"])
            lines.append(f"| reference (Table 1) | history noise 1/2, seed {r['seed']} | {100 * r['score']:.0f} "
                         f"(±{binomial_se(r['score'], n):.0f}) | - |")
        lines.append("")
        fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.2), sharey=True, squeeze=False)
        for ax, (title, pts) in zip(axes[0], groups.items()):
            x = range(len(pts))
            ax.bar(x, [m for _, m, _, _ in pts], yerr=[e for _, _, e, _ in pts], capsize=3, color="C0",
                   label="ours (CDP3)")
            ax.plot(x, [p for *_, p in pts], "k_", markersize=18, markeredgewidth=2, label="paper")
            ax.set_xticks(list(x), [lb for lb, *_ in pts])
            ax.set_title(title, fontsize=8)
        axes[0][0].set_ylabel("success %")
        axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(RESULTS / f"{name}_ablations.png", dpi=120)
        lines.append(f"![ablations]({name}_ablations.png)\n")
    # costs, per study, observation type and method: CDP's training encodes every history chunk's observation
    if rs:
        lines += ["## What it cost\n", "| study | obs | method | runs | train s / run (median) | eval episodes / min |",
                  "|---|---|---|---|---|---|"]
        for study in ("table", "degraded", "ablation"):
            for obs in ("point_cloud", "pixels"):
                for kind in ("cdp", "dp"):
                    s = [r for r in rs if (r["study"], r["obs"], r["kind"]) == (study, obs, kind)]
                    if not s:
                        continue
                    # the degraded study's "clean" is its last checkpoint's evaluation, counted once
                    evals = [e for r in s for e in r["evals"] + [v for k, v in r.get("degraded", {}).items()
                                                                 if k != "clean"]]
                    n, sec = sum(e["episodes"] for e in evals), sum(e["seconds"] for e in evals)
                    train = sorted(r["train_seconds"] for r in s)[len(s) // 2]
                    lines.append(f"| {study} | {obs} | {kind.upper()} | {len(s)} | {train} | {60 * n / max(sec, 1e-9):.1f} |")
    text = "\n".join(lines) + "\n"
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.md").write_text(text)
    print(text)
    return text


def main():
    p = argparse.ArgumentParser()
    p.add_argument("command", choices=("table", "degraded", "ablations", "report", "calibrate"))
    p.add_argument("--seeds", type=int, nargs="*", default=None,
                   help="default: 0 1 2 (table, degraded), 0 (ablations: one seed, as the issue allows)")
    p.add_argument("--tasks", nargs="*", default=list(TASKS), choices=TASKS)
    p.add_argument("--steps", type=int, default=BUDGET["steps"])
    p.add_argument("--batch-size", type=int, default=BUDGET["batch_size"])
    p.add_argument("--lr", type=float, default=BUDGET["lr"])
    p.add_argument("--demos", type=int, default=BUDGET["demos"])
    p.add_argument("--evals", type=int, default=BUDGET["evals"])
    p.add_argument("--episodes", type=int, default=BUDGET["episodes"])
    p.add_argument("--obs", nargs="*", default=["point_cloud", "pixels"], choices=("point_cloud", "pixels"),
                   help="Table 1's observation types to run (both by default)")
    # One env: rendering bounds evaluation on 2 cores, and a ParallelEnv of 2 gave 11.8 env steps/s
    # against one env's 14.9.
    p.add_argument("--eval-envs", type=int, default=BUDGET["eval_envs"])
    p.add_argument("--width", type=int, default=BUDGET["width"])
    p.add_argument("--layers", type=int, default=BUDGET["layers"])
    p.add_argument("--device", default="cpu",
                   help="where the policies train and act (cuda: a GPU); the envs stay on the CPU")
    p.add_argument("--work", type=Path, default=Path("outputs/robofactory"))
    p.add_argument("--quick", action="store_true", help="a tiny setting, for the test suite")
    p.add_argument("--settings", nargs="*", default=None,
                   help="ablations only: run just these settings, spelled as in the record's keys "
                        "(e.g. history=16,n_valid=4); default: all of them")
    p.add_argument("--dry-run", action="store_true", help="say how many runs are left and what they would cost")
    args = p.parse_args()
    if args.seeds is None:
        args.seeds = [0] if args.command == "ablations" else [0, 1, 2]
    if args.quick:
        args.seeds, args.tasks, args.steps, args.demos, args.evals, args.episodes, args.eval_envs = \
            [0], ["lift-barrier"], 2, 1, 1, 1, 1
        args.width, args.layers = 32, 1
        args.work = args.work.parent / "robofactory_quick"
    set_threads(2)
    check_device(args.device, "robofactory")
    name = "robofactory_quick" if args.quick else "robofactory"
    # keyed anew: a record written before a key's format changed still finds its runs
    record = Record(RESULTS / f"{name}_runs.json", rekey=_key)
    runs = record.read()
    if args.command == "calibrate":
        args.seeds = args.seeds[:1]
        for obs in ("point_cloud", "pixels"):
            t0 = time.time()
            r = train_and_evaluate("calibrate", "lift-barrier", obs, 128, "cdp", args.seeds[0], args)
            print(f"{obs}: train {r['train_seconds']} s for {args.steps} steps, evals "
                  f"{[e['seconds'] for e in r['evals']]} s for {args.episodes} episodes each, total "
                  f"{time.time() - t0:.0f} s; score {r['score']:.2f}", flush=True)
        return
    if args.dry_run:
        left, hours = estimate(_plan(args), runs, args)
        return print_left(args.command, left, len(_plan(args)), hours)
    if args.command != "report":
        def folder(q):
            study, task, obs, points, kind, seed, changes, _ = q
            return run_folder(study, task, obs, points, kind, seed, args, changes)

        runs = run_plan(_plan(args), record, lambda q: _planned_key(*q[:7], args),
                        lambda q: train_and_evaluate(*q[:6], args, *q[6:]),
                        said=lambda key, r: f"score {r['score']:.2f}",
                        recorded=lambda q: Partial(folder(q).with_name(folder(q).name + ".partial.json")).done())
    report(runs, args, name)

if __name__ == "__main__":
    main()
