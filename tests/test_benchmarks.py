"""Each benchmark script runs on a tiny setting and writes its table and plot (no timing is asserted)."""
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.parametrize("script", ["kv_cache", "latency", "train_throughput", "collector", "composition",
                                    "one_graph", "gpu", "deploy"])
def test_benchmark_script_runs(script):
    proc = subprocess.run([sys.executable, f"{script}.py", "--quick"], cwd=BENCH, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = (BENCH / "results" / f"{script}_quick.md").read_text()
    assert table.count("|") > 10 and "torch" in table
    assert (BENCH / "results" / f"{script}_quick.png").stat().st_size > 1000


def test_step_flops_counts_the_cpu_attention_torchs_counter_leaves_out(monkeypatch):
    """A masked attention on the CPU is 4 x batch x heads x queries x keys x head width FLOPs (QK^T and the
    weighted sum of V), where torch's own counter says 0; and a cached AR step's count grows with the history
    by exactly its attention's when the matmuls stay the same (kv_cache.md's FLOP growth)."""
    import torch
    import torch.nn.functional as F

    from cdp import CDPConfig
    from cdp.modules import DiffusionSampler, steady_ar_step

    monkeypatch.syspath_prepend(str(BENCH))
    from _common import step_flops

    B, H, T, S, d = 2, 4, 5, 13, 8
    q, k, v = torch.randn(B, H, T, d), torch.randn(B, H, S, d), torch.randn(B, H, S, d)
    mask = torch.rand(B, 1, T, S) > 0.3
    mask[..., 0] = True
    for dtype in (torch.float32, torch.bfloat16):
        run = lambda: F.scaled_dot_product_attention(q.to(dtype), k.to(dtype), v.to(dtype), attn_mask=mask)
        assert step_flops(run, attention=False) == 0
        assert step_flops(run) == 4 * B * H * T * S * d

    counts = {}
    for L in (8, 16):
        cfg = CDPConfig(history=L, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2, n_heads=4,
                        cyclic_period=L + 8, num_inference_steps=3)
        run = steady_ar_step(DiffusionSampler(action_dim=3, config=cfg).eval(), 1, True)
        counts[L] = step_flops(run), step_flops(run, attention=False)
    assert counts[8][1] == counts[16][1]  # the matmuls do not see the history: its K/V are cached
    # 8 more keys for every query at each denoising step: 4 x 8 keys x 32 (heads x head width) FLOPs a query in
    # each of the 2 layers; the first step's queries are the 4 uncached history actions and the 6 targets,
    # each later step's the 6 targets
    queries = (4 + 6) + 2 * 6
    assert counts[16][0] - counts[8][0] == 2 * queries * 4 * 8 * 32 > 0


def test_official_comparison_names_the_folder_it_cannot_use(tmp_path):
    """official.py imports the official code from a folder given by the user (none ships here): a wrong one
    is refused with its path and what should be there, before any timing."""
    proc = subprocess.run([sys.executable, "official.py", "--official", str(tmp_path)], cwd=BENCH,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert f"--official {tmp_path}: no diffusion_policy/policy/cdp3.py there" in proc.stderr, proc.stderr[-2000:]


def test_robofactory_study_runs_resumes_and_reports(tmp_path):
    """Table 1's four methods on Lift Barrier at a tiny budget; a rerun finds every run recorded."""
    import json

    record = BENCH / "results" / "robofactory_quick_runs.json"
    record.unlink(missing_ok=True)
    cmd = [sys.executable, "robofactory.py", "table", "--quick"]
    proc = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = json.loads(record.read_text())
    assert sorted((r["obs"], r["kind"]) for r in runs.values()) == [
        ("pixels", "cdp"), ("pixels", "dp"), ("point_cloud", "cdp"), ("point_cloud", "dp")]
    assert all(len(r["evals"]) == 1 and r["evals"][0]["episodes"] == 1 for r in runs.values())
    table = (BENCH / "results" / "robofactory_quick.md").read_text()
    for label in ("CDP3", "DP3", "| CDP |", "| DP |"):
        assert label in table, table
    again = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "score" not in again.stdout.split("# RoboFactory")[0]  # nothing rerun
    left = subprocess.run([*cmd, "--dry-run"], cwd=BENCH, capture_output=True, text=True, timeout=300)
    assert left.returncode == 0 and "table: 0 of 4 runs left" in left.stdout, left.stdout + left.stderr[-2000:]


def test_robofactory_cuts_fewer_point_clouds_from_stored_demonstrations(tmp_path, monkeypatch):
    """The degraded study's 64-point dataset: the stored clouds' prefixes, with the env's 64-point meta;
    clouds padded by repetition (not a farthest-point sample) are refused."""
    import torch
    from tensordict import TensorDict

    from cdp.data import DemoDataset
    from cdp.envs.maniskill import batched_farthest_point_sample

    monkeypatch.syspath_prepend(str(BENCH))
    import robofactory

    g = torch.Generator().manual_seed(0)
    raw = torch.rand(6, 500, 3, generator=g)
    clouds = batched_farthest_point_sample(raw, torch.ones(6, 500, dtype=torch.bool), 16)
    frames = TensorDict(point_cloud=clouds, agent_pos=torch.randn(6, 2), action=torch.randn(6, 2),
                        episode=torch.tensor([0, 0, 0, 1, 1, 1]), step=torch.tensor([0, 1, 2, 0, 1, 2]),
                        success=torch.ones(6, 1, dtype=torch.bool), batch_size=[6])
    src = DemoDataset(frames, {"obs_keys": ["agent_pos", "point_cloud"], "env": "robofactory/lift-barrier",
                               "env_kwargs": {"num_points": 16}})
    src.save(tmp_path / "full")
    cut = robofactory.fewer_points(tmp_path / "full", 8, tmp_path / "cut")
    ref = batched_farthest_point_sample(raw, torch.ones(6, 500, dtype=torch.bool), 8)
    assert torch.equal(cut.frames["point_cloud"], ref)
    assert torch.equal(cut.frames["action"], frames["action"]) and cut.n_episodes == 2
    assert cut.meta["env_kwargs"]["num_points"] == 8 and cut.meta["obs_shapes"]["point_cloud"] == [8, 3]
    assert cut.meta["derived_from"]["dataset"] == str(tmp_path / "full")
    frames["point_cloud"][4] = raw[4, torch.arange(16) % 5]  # a 5-point cloud, padded by repetition
    DemoDataset(frames, src.meta).save(tmp_path / "padded")
    with pytest.raises(ValueError, match="padded by repetition"):
        robofactory.fewer_points(tmp_path / "padded", 8, tmp_path / "cut2")
    assert not (tmp_path / "cut2").exists()


def test_robofactory_report_writes_the_degraded_curve_under_the_study_name(tmp_path, monkeypatch):
    """A degradation's label must not rename the report's files (it once wrote 'occlusion 50 %.md')."""
    from argparse import Namespace

    monkeypatch.syspath_prepend(str(BENCH))
    import robofactory

    monkeypatch.setattr(robofactory, "RESULTS", tmp_path)
    args = Namespace(steps=10, batch_size=4, lr=1e-3, demos=2, evals=1, episodes=10, width=32, layers=1, eval_envs=1,
                     quick=False)
    runs = {}
    for kind, clean in (("cdp", 0.5), ("dp", 0.2)):
        degraded = {label: {"success": clean / (1 + i), "episodes": 10, "seconds": 60.0}
                    for i, (label, _) in enumerate(robofactory.DEGRADATIONS)}
        r = {"study": "degraded", "task": "lift-barrier", "obs": "point_cloud", "points": 64, "kind": kind, "seed": 0,
             "steps": 10, "max_steps": 250, "eval_envs": 1, "changes": {}, "evals": [degraded["clean"]],
             "score": clean, "train_seconds": 5, "degraded": degraded}
        runs[robofactory._key(r)] = r
    text = robofactory.report(runs, args, "study")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.md", "study_degraded.png"]
    assert "| noise 12 cm | 10 ± 0 | 4 ± 0 | 0.20 | 0.20 |" in text, text
    assert "Seeds: CDP3 [0], DP3 [0]" in text


def test_robofactory_report_tables_the_ablations_beside_the_paper_and_table_1s_run(tmp_path, monkeypatch):
    """Each ablation row is the run with exactly that change (not a neighbour's), with its standard error and
    the paper's number; Table 1's CDP3 run of the same seed is the reference row; the plot is written."""
    from argparse import Namespace

    monkeypatch.syspath_prepend(str(BENCH))
    import robofactory

    monkeypatch.setattr(robofactory, "RESULTS", tmp_path)
    args = Namespace(steps=10, batch_size=4, lr=1e-3, demos=2, evals=2, episodes=10, width=32, layers=1, eval_envs=1,
                     quick=False)

    def run(study, changes, score, seed=0, kind="cdp"):
        evals = [{"success": score, "episodes": 10, "seconds": 60.0}] * 2
        return {"study": study, "task": "lift-barrier", "obs": "point_cloud", "points": 128, "kind": kind,
                "seed": seed, "steps": 10, "max_steps": 250, "eval_envs": 1, "changes": changes, "evals": evals,
                "score": score, "train_seconds": 5}

    rows = [(changes, paper) for rs in robofactory.ABLATIONS.values() for _, changes, paper in rs]
    runs = [run("ablation", changes, i / 20) for i, (changes, _) in enumerate(rows)]
    runs += [run("table", {}, 0.35), run("table", {}, 0.9, seed=1), run("table", {}, 0.05, kind="dp")]
    text = robofactory.report({robofactory._key(r): r for r in runs}, args, "study")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.md", "study_ablations.png"]
    # chunk 1 is the 7th setting (score 6/20 = 30 %), 20 episodes: SE sqrt(.3 * .7 / 20) = 10 points
    assert "| chunk | 1 | 30 (±10) | 1 |" in text, text
    assert "| history noise | 1/6 | 5 (±5) | 40 |" in text, text
    assert "| reference (Table 1) | history noise 1/2, seed 0 | 35 (±11) | - |" in text, text
    assert "seed 1 |" not in text  # seed 1 ran no ablation
    # Table 1: the sample std over seeds, and none for a cell of one seed (not "0.0")
    assert "| lift-barrier | CDP3 | 35 (±11), 90 (±7) | 62.5 | 38.9 | 40 |" in text, text
    assert "| lift-barrier | DP3 | 5 (±5) | 5.0 | - | 35 |" in text, text


def test_robofactory_ablations_run_each_model_once_whatever_its_spelling(monkeypatch):
    """A setting two tables share (chunk 4 written out or left at Table 1's value) is one key and one
    planned run."""
    from argparse import Namespace

    monkeypatch.syspath_prepend(str(BENCH))
    import robofactory

    a = {"chunk": 4, "history": 16, "n_valid": 4, "n_redundant": 4}
    b = {"history": 16, "n_valid": 4, "n_redundant": 4}
    assert robofactory._changes(a) == robofactory._changes(b) == ["history=16", "n_valid=4"]
    assert robofactory._changes({"history_noise": 1 / 6}) == ["history_noise=0.1667"]
    args = Namespace(command="ablations", seeds=[0], steps=10, eval_envs=1, quick=False)
    plan = robofactory._plan(args)
    keys = [robofactory._planned_key(*p[:7], args) for p in plan]
    assert len(keys) == len(set(keys))
    models = {tuple(robofactory._changes(c)) for rows in robofactory.ABLATIONS.values() for _, c, _ in rows}
    assert len(plan) == len(models) < sum(len(rows) for rows in robofactory.ABLATIONS.values())


def test_robofactory_ablations_can_run_a_further_seed_for_named_settings_only(monkeypatch):
    """`--settings` keeps just the named models (in the record keys' spelling) and names a misspelt one."""
    from argparse import Namespace

    monkeypatch.syspath_prepend(str(BENCH))
    import robofactory

    args = Namespace(command="ablations", seeds=[1], steps=10, eval_envs=1, quick=False,
                     settings=["history=16,n_valid=4", "history=8,n_redundant=8"])
    plan = robofactory._plan(args)
    assert sorted(",".join(robofactory._changes(p[6])) for p in plan) == sorted(args.settings)
    assert {p[5] for p in plan} == {1}
    args.settings = ["history=16,n_valid=4", "history=99"]
    with pytest.raises(SystemExit, match=r"history=99"):
        robofactory._plan(args)


def test_paper_table_runs_a_seed_and_resumes(tmp_path):
    """A seed other than 0 names its own data, checkpoints and record key (its work folder once failed to join)."""
    import json

    record = BENCH / "results" / "paper_table_quick_runs.json"
    record.unlink(missing_ok=True)
    cmd = [sys.executable, "paper_table.py", "--quick", "--seeds", "1", "--obs", "state", "--work",
           str(tmp_path / "paper_table")]
    proc = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = json.loads(record.read_text())
    assert sorted(runs) == ["reach/state/cdp/seed1", "reach/state/dp/seed1"]
    assert {r["seed"] for r in runs.values()} == {1}
    assert (tmp_path / "paper_table_quick" / "data" / "reach-state-seed1" / "meta.json").exists()
    assert (tmp_path / "paper_table_quick" / "reach-state-cdp-seed1").is_dir()
    again = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "reach/state/cdp/seed1 {" not in again.stdout  # nothing retrained
    assert json.loads(record.read_text()) == runs


def test_paper_table_report_pairs_seeds_and_averages_the_noise_curves(tmp_path, monkeypatch):
    """Three seeds: a paired difference beyond t's 95 % survives, one inside its spread does not; the noise
    curves and the goal use the seed means."""
    from argparse import Namespace

    monkeypatch.syspath_prepend(str(BENCH))
    import paper_table

    monkeypatch.setattr(paper_table, "RESULTS", tmp_path)
    scores = {("reach", "state"): ((0.80, 0.85, 0.90), (0.20, 0.30, 0.25)),  # +60 +- 2.9: survives
              ("disassemble", "state"): ((0.50, 0.10, 0.60), (0.30, 0.40, 0.20)),  # +10 +- 21: inside the spread
              ("reach", "point_cloud"): ((0.4, 0.4, 0.4), (0.4, 0.4, 0.4))}
    runs = {}
    for (task, obs), (cdp, dp) in scores.items():
        for kind, xs in (("cdp", cdp), ("dp", dp)):
            for seed, x in enumerate(xs):
                r = {"task": task, "obs": obs, "policy": kind, "seed": seed, "evals": [x, x, x], "score": x}
                if obs == "point_cloud":  # DP3 halves at 2 cm in the mean only (seed 2 alone would not)
                    drop = {"cdp": (1.0, 0.9, 0.9, 0.5), "dp": (1.0, 0.8, (0.3, 0.3, 0.6)[seed], 0.1)}[kind]
                    r["noise"] = {str(n): x * f for n, f in zip(paper_table.NOISE_LEVELS, drop)}
                if seed == 0:
                    del r["seed"]  # seed 0's runs were recorded before seeds varied
                runs[paper_table.run_key(task, obs, kind, seed)] = r
    args = Namespace(steps=10, batch_size=4, lr=1e-3, demos=2, max_steps=50, num_points=128, eval_episodes=20,
                     evals=3, best=2, tasks=["disassemble", "reach"], seeds=[0, 1, 2], obs=["state", "point_cloud"])
    paper_table.report(runs, args, "study")
    text = (tmp_path / "study.md").read_text()
    assert "--seeds 0 1 2" in text
    assert "| reach | 85 ± 5 (80, 85, 90) | 25 ± 5 (20, 30, 25) |" in text, text
    assert "| reach | state | +60.0 | 2.9 | 0, 1, 2 | 3 of 3 | CDP ahead |" in text, text
    assert "| disassemble | state | +10.0 | 20.8 | 0, 1, 2 | 2 of 3 | within the spread |" in text, text
    assert "| reach | point_cloud | +0.0 | 0.0 | 0, 1, 2 | 0 of 3 | within the spread |" in text, text
    assert "| reach | DP3 | 3 | 40 ± 0 | 32 ± 0 | 16 ± 7 | 4 ± 0 |" in text, text
    assert "reach: DP3 halves first at std 0.02 (40 -> 16 %); CDP3 there: 40 -> 36 % (90% kept): goal met" in text
    assert "18 of 24 runs done" in text
    assert (tmp_path / "study_noise.png").stat().st_size > 1000


def test_history_study_quick_mode_runs_resumes_and_reports(tmp_path):
    """Both methods under every temporal degradation, the diagnostic on CDP only, the budget curve; a rerun
    retrains nothing and the dry run finds nothing left."""
    import json

    record = BENCH / "results" / "history_study_quick_runs.json"
    record.unlink(missing_ok=True)
    cmd = [sys.executable, "history_study.py", "degraded", "--quick", "--work", str(tmp_path / "history_study")]
    proc = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = json.loads(record.read_text())
    assert sorted(runs) == ["degraded/metaworld/reach/cdp/seed0/steps4", "degraded/metaworld/reach/dp/seed0/steps4"]
    for r in runs.values():
        assert {n: sorted(v) for n, v in r["degraded"].items()} == {
            "frozen": ["0.05,10", "0.1,10", "0.2,10"], "dropped": ["0.25", "0.5", "0.75"], "latency": ["2", "4", "8"],
            "blackout": ["10,zeros", "20,zeros", "40,zeros"]}
        assert all(e["episodes"] == 1 for levels in r["degraded"].values() for e in levels.values())
        assert r["demos"] == 1 and r["distinct_start_states"] == 1
    assert "diagnostic" in runs["degraded/metaworld/reach/cdp/seed0/steps4"]
    assert "diagnostic" not in runs["degraded/metaworld/reach/dp/seed0/steps4"]  # DP has no history to swap
    assert set(runs["degraded/metaworld/reach/cdp/seed0/steps4"]["diagnostic"]["loss_gap"]) == {
        "other episode", "zeroed", "shifted"}
    table = (BENCH / "results" / "history_study_quick.md").read_text()
    assert "## Success under temporal degradations" in table and "## History use of the CDP checkpoints" in table
    assert "| reach | latency | 8 | 1 |" in table, table
    assert (BENCH / "results" / "history_study_quick.png").stat().st_size > 1000
    again = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "clean" not in again.stdout.split("# Where")[0]  # nothing rerun
    assert json.loads(record.read_text()) == runs
    left = subprocess.run([*cmd, "--dry-run"], cwd=BENCH, capture_output=True, text=True, timeout=300)
    assert left.returncode == 0 and "degraded: 0 of 2 runs left" in left.stdout, left.stdout + left.stderr[-2000:]
    # Cut off after training and part of CDP's evaluations: the checkpoints are loaded, not trained again, the
    # evaluations kept are not redone, and the rest equal the first run's (one evaluation seed, one evaluation).
    work = tmp_path / "history_study_quick"
    ckpts = {k: work / "runs" / f"reach-{k}-seed0-steps4" / "checkpoint.pt" for k in ("cdp", "dp")}
    mtimes = {k: p.stat().st_mtime_ns for k, p in ckpts.items()}
    key = "degraded/metaworld/reach/cdp/seed0/steps4"
    kept = {**runs[key], "clean": {**runs[key]["clean"], "seconds": -1.0},
            "degraded": {"frozen": runs[key]["degraded"]["frozen"]}}
    del kept["diagnostic"]
    part = work / "partial" / (key.replace("/", "_") + ".json")
    part.parent.mkdir(parents=True, exist_ok=True)
    part.write_text(json.dumps(kept))
    record.unlink()
    resumed = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    again_runs = json.loads(record.read_text())
    assert again_runs[key]["clean"]["seconds"] == -1.0 and not part.exists()
    successes = lambda r: {n: {lv: e["success"] for lv, e in v.items()} for n, v in r["degraded"].items()}  # noqa: E731
    assert all(successes(again_runs[k]) == successes(runs[k]) for k in runs)
    assert again_runs[key]["diagnostic"] == runs[key]["diagnostic"]
    assert {k: p.stat().st_mtime_ns for k, p in ckpts.items()} == mtimes
    from cdp.policy import read_checkpoint  # a loaded checkpoint's training time is its own, not "none"
    assert again_runs["degraded/metaworld/reach/dp/seed0/steps4"]["train_seconds"] == round(
        read_checkpoint(ckpts["dp"])["train_seconds"])
    budget = subprocess.run([sys.executable, "history_study.py", "budget", "--quick", "--work",
                             str(tmp_path / "history_study")], cwd=BENCH, capture_output=True, text=True, timeout=900)
    assert budget.returncode == 0, budget.stderr[-3000:]
    runs = json.loads(record.read_text())
    assert sorted(k for k in runs if k.startswith("budget/")) == [
        "budget/metaworld/reach/cdp/seed0/steps2", "budget/metaworld/reach/cdp/seed0/steps4",
        "budget/metaworld/reach/dp/seed0/steps2", "budget/metaworld/reach/dp/seed0/steps4"]
    assert "## Budget curve (reach, state)" in (BENCH / "results" / "history_study_quick.md").read_text()
    assert (BENCH / "results" / "history_study_quick_budget.png").stat().st_size > 1000


def test_history_study_report_pairs_seeds_and_names_the_surviving_degradation(tmp_path, monkeypatch):
    """A lead beyond t's 95 % under one degradation survives and is named; a clean difference inside its spread
    does not; the plan and its cost cover both suites."""
    from argparse import Namespace

    monkeypatch.syspath_prepend(str(BENCH))
    import history_study as hs

    monkeypatch.setattr(hs, "RESULTS", tmp_path)
    runs = {}
    for seed, (c_clean, d_clean) in enumerate(((0.9, 0.8), (0.7, 0.9), (0.8, 0.8))):  # clean: +0 +- 12
        for kind, clean in (("cdp", c_clean), ("dp", d_clean)):
            degraded = {n: {lv: {"success": clean, "episodes": 20, "seconds": 10.0} for lv in levels}
                        for n, levels in hs.LEVELS.items()}
            # latency 4: CDP keeps 0.6 (+ seed), DP falls to 0.2 (+ seed): +40 +- 0, survives
            degraded["latency"]["4"]["success"] = (0.6 if kind == "cdp" else 0.2) + 0.05 * seed
            runs[hs.run_key("degraded", "metaworld", "reach", kind, seed, 800)] = {
                "study": "degraded", "suite": "metaworld", "task": "reach", "kind": kind, "seed": seed, "steps": 800,
                "train_seconds": 100 if kind == "cdp" else 50, "demos": 10, "distinct_start_states": 10,
                "clean": {"success": clean, "episodes": 20, "seconds": 10.0}, "degraded": degraded}
    args = Namespace(command="degraded", suite="metaworld", tasks=["reach", "disassemble"], seeds=[0, 1, 2],
                     steps=800, episodes=20, quick=False, rf_work=None, budgets=[800])
    text = hs.report(runs, args, "study")
    assert "| reach | clean | - | 3 | 80 ± 10 | 83 ± 6 | -3.3 ± 8.8 | within the spread (CDP ahead in 1 of 3) |" in text, text
    assert "| reach | latency | 4 | 3 | 65 ± 5 | 25 ± 5 | **+40.0 ± 0.0** | CDP ahead (CDP ahead in 3 of 3) |" in text
    assert "Goal (CDP's lead survives at 95 % under at least one degradation on some task): met (reach latency 4)." \
        in text
    assert "reach seed 0: 10 / 10" in text
    assert "6 planned runs not made yet" in text  # disassemble's, at the recorded costs
    assert "; 20 evaluation episodes per condition (a success rate's binomial standard error is up to 11 points)" \
        in text
    # A seed with CDP's run recorded and DP's still to come: each column its own seeds, the pairs the common ones.
    half = dict(runs)
    half[hs.run_key("degraded", "metaworld", "reach", "cdp", 3, 800)] = {
        **runs[hs.run_key("degraded", "metaworld", "reach", "cdp", 0, 800)], "seed": 3}
    assert "| reach | clean | - | 4 / 3 | 82 ± 10 | 83 ± 6 | -3.3 ± 8.8 |" in hs.report(half, args, "half")
    assert (tmp_path / "study.png").stat().st_size > 1000
    # The runs left cost the recorded seconds a step and an episode: 3 seeds x (CDP 100 s + DP 50 s) + 6 x 13 x 20
    # episodes x 0.5 s.
    todo = [q for q in hs.plan(args) if hs.run_key(*q) not in runs]
    assert len(todo) == 6 and abs(hs.estimate(todo, runs, args) * 3600 - (3 * 150 + 6 * 13 * 20 * 0.5)) < 1e-6
    rf = hs.plan(Namespace(**{**vars(args), "suite": "robofactory"}))
    assert sorted({(q[2], q[5]) for q in rf}) == [("lift-barrier", 1500)] and len(rf) == 6


def test_study_commands_for_other_seeds_add_to_the_record_on_disk(tmp_path, monkeypatch):
    """Commands for other seeds side by side: each adds its runs to the record as it is on disk, under a lock,
    so none drops the runs another recorded after it started (the study runner every study script uses)."""
    import json
    import threading

    monkeypatch.syspath_prepend(str(BENCH))
    from _study import Record

    record = Record(tmp_path / "study_runs.json")
    record.add("degraded/metaworld/reach/cdp/seed0/steps800", {"seed": 0})
    record.add("degraded/metaworld/reach/cdp/seed1/steps800", {"seed": 1})
    with record.locked() as runs:
        assert sorted(r["seed"] for r in runs.values()) == [0, 1]
    # The lock excludes another writer (flock: each open() of the lock file is its own holder, threads too).
    writer = threading.Thread(target=record.add, args=("degraded/metaworld/reach/dp/seed0/steps800", {"seed": 2}))
    with record.locked():
        writer.start()
        writer.join(timeout=1.0)
        assert writer.is_alive(), "the second writer did not wait for the lock"
        assert len(json.loads(record.path.read_text())) == 2
    writer.join(timeout=60)
    assert not writer.is_alive()
    with record.locked() as runs:
        assert sorted(r["seed"] for r in runs.values()) == [0, 1, 2]
    rekeyed = Record(record.path, rekey=lambda r: f"seed{r['seed']}")  # a key format that grew
    assert sorted(rekeyed.read()) == ["seed0", "seed1", "seed2"]


def test_a_run_another_study_command_is_training_is_left_to_it(tmp_path, monkeypatch, capsys):
    """Two commands whose seeds overlap: a run the other is training (its claim held) is skipped, not trained a
    second time; once the claim is let go unrecorded (that command died), the next command trains it; a run
    recorded meanwhile is not trained again."""
    monkeypatch.syspath_prepend(str(BENCH))
    from _study import Record, run_plan

    record = Record(tmp_path / "study_runs.json")
    key = lambda q: f"reach/cdp/seed{q}"  # noqa: E731
    trained = []

    def run(q):
        trained.append(q)
        return {"seed": q}

    with record.running(key(1)) as ours:
        assert ours
        with record.running(key(1)) as theirs:
            assert not theirs
        runs = run_plan([0, 1, 2], record, key, run)
    assert trained == [0, 2] and sorted(runs) == [key(0), key(2)]
    assert "reach/cdp/seed1: another command is training it" in capsys.readouterr().out
    record.add(key(3), {"seed": 3})
    runs = run_plan([0, 1, 2, 3], record, key, run)
    assert trained == [0, 2, 1] and sorted(runs) == [key(0), key(1), key(2), key(3)]
    assert runs[key(1)] == {"seed": 1} and runs[key(3)] == {"seed": 3}
    assert not list(record.path.with_name(record.path.name + ".running").iterdir())  # claims of recorded runs go


def test_study_runs_resume_from_their_last_evaluation(reach_data, tmp_path, monkeypatch):
    """A run cut off after its first of three evaluations continues from that evaluation's checkpoint: the
    evaluation kept is not redone, training is not redone, and the run ends with the weights and evaluations an
    uninterrupted one has. A checkpoint no kept evaluation explains starts the run over."""
    monkeypatch.syspath_prepend(str(BENCH))
    from _study import Partial, TrainerFactory, train_evaluating

    from cdp.cli import _build_policy
    from cdp.data import DemoDataset
    from cdp.train import TrainConfig

    ds = DemoDataset.load(reach_data)
    model = dict(d_model=32, n_layers=1, history=8, n_valid=4, n_redundant=0, chunk=4, cyclic_period=16)
    config = TrainConfig(steps=6, batch_size=8, warmup_steps=2, log_every=1, checkpoint_every=6, seed=3)
    calls = []

    def evaluate(policy):  # a stand-in that depends on the weights, and counts its calls
        calls.append(1)
        return {"weights": float(sum(p.double().sum() for p in policy.parameters()))}

    def factory(folder):
        return TrainerFactory(lambda: _build_policy(ds, dict(model), "cdp", seed=3), ds, config, tmp_path / folder)

    whole, evals = train_evaluating(factory("whole"), 6, 3, evaluate, Partial(tmp_path / "whole.json"))
    assert len(evals) == 3 and len(calls) == 3 and whole.step == 6

    class Stop(Exception):
        pass

    def stops_at_the_second(policy):
        if len(calls) == 4:
            raise Stop
        return evaluate(policy)

    part = Partial(tmp_path / "cut.json")
    with pytest.raises(Stop):
        train_evaluating(factory("cut"), 6, 3, stops_at_the_second, part)
    assert len(Partial(tmp_path / "cut.json").data["evals"]) == 1  # the first evaluation was kept
    calls.clear()
    resumed, again = train_evaluating(factory("cut"), 6, 3, evaluate, Partial(tmp_path / "cut.json"))
    assert len(calls) == 2, "the kept evaluation was redone"
    assert again == evals, "the resumed run's evaluations differ from the uninterrupted run's"
    import torch
    for a, b in zip(whole.ema.model.parameters(), resumed.ema.model.parameters()):
        assert torch.equal(a, b)
    # Evaluations lost (no partial file) beside a checkpoint: the run starts over, and still ends the same.
    calls.clear()
    over, fresh = train_evaluating(factory("cut"), 6, 3, evaluate, Partial(tmp_path / "gone.json"))
    assert len(calls) == 3 and fresh == evals


def test_official_train_refuses_a_record_made_at_another_budget():
    """official_train keys a run by task, kind and seed: a record of 800-step runs must not be reused at --steps 1600."""
    import json

    record = BENCH / "results" / "zz_budget_check_runs.json"
    record.write_text(json.dumps({"disassemble/ours-dp3/seed0": {"task": "disassemble", "kind": "ours-dp3", "seed": 0,
                                                                   "evals": [0.1] * 3, "steps_at": [266, 533, 800], "final": 0.1,
                                                                   "score": 0.1}}))
    try:
        proc = subprocess.run([sys.executable, "official_train.py", "--official", "/nonexistent", "--tasks", "disassemble",
                               "--seeds", "0", "--kinds", "ours-dp3", "--steps", "1600", "--name", "zz_budget_check"],
                              cwd=BENCH, capture_output=True, text=True, timeout=300)
        assert proc.returncode != 0
        assert "disassemble/ours-dp3/seed0 trained to 800 steps, evaluated at [266, 533, 800], not [533, 1066, 1600]" in proc.stderr
        assert "give this budget its own --name" in proc.stderr
        # The same steps evaluated at other checkpoints are another protocol too.
        proc = subprocess.run([sys.executable, "official_train.py", "--official", "/nonexistent", "--tasks", "disassemble",
                               "--seeds", "0", "--kinds", "ours-dp3", "--evals", "2", "--name", "zz_budget_check"],
                              cwd=BENCH, capture_output=True, text=True, timeout=300)
        assert proc.returncode != 0 and "evaluated at [266, 533, 800], not [400, 800]" in proc.stderr
    finally:
        for f in (BENCH / "results").glob("zz_budget_check*"):
            f.unlink()


@pytest.mark.parametrize("script", ["official_train.py", "paper_table.py", "robofactory.py"])
def test_studies_refuse_a_device_torch_does_not_have_naming_it(script):
    """``--device`` takes the studies to a GPU; one torch cannot use stops the study before any run, named."""
    extra = {"official_train.py": ["--official", "/nonexistent"], "robofactory.py": ["table"]}.get(script, [])
    proc = subprocess.run([sys.executable, script, *extra, "--device", "gpu0", "--dry-run"], cwd=BENCH,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert f"{script.removesuffix('.py')}: --device gpu0: not a torch device" in proc.stderr, proc.stderr[-2000:]


def test_official_train_pairs_ours_from_paper_table_only_at_its_budget():
    """paper_table_runs.json's runs of ours hold no budget: at --steps 1600 official_train must train ours anew
    (``--ours NAME``), not pair the 800-step ones with 1600-step official runs."""
    proc = subprocess.run([sys.executable, "official_train.py", "--official", "/nonexistent", "--tasks", "disassemble",
                           "--seeds", "0", "--kinds", "ours-cdp3", "--steps", "1600", "--name", "zz_ours_budget"],
                          cwd=BENCH, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "holds ours at paper_table.py's budget, not this one (--steps 1600 (800)): pass --ours NAME" in proc.stderr
    # The official kinds alone need none of ours: that plan passes this check (and stops at the missing code).
    proc = subprocess.run([sys.executable, "official_train.py", "--official", "/nonexistent", "--tasks", "disassemble",
                           "--seeds", "0", "--kinds", "official-dp3", "--steps", "1600", "--name", "zz_ours_budget"],
                          cwd=BENCH, capture_output=True, text=True, timeout=300)
    assert "paper_table.py's budget" not in proc.stderr and "/nonexistent" in proc.stderr
    assert not list((BENCH / "results").glob("zz_ours_budget*.md"))
