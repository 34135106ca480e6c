"""Each benchmark script runs on a tiny setting and writes its table and plot (no timing is asserted)."""
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.parametrize("script", ["kv_cache", "latency", "train_throughput", "collector", "composition",
                                    "one_graph", "gpu"])
def test_benchmark_script_runs(script):
    proc = subprocess.run([sys.executable, f"{script}.py", "--quick"], cwd=BENCH, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = (BENCH / "results" / f"{script}_quick.md").read_text()
    assert table.count("|") > 10 and "torch" in table
    assert (BENCH / "results" / f"{script}_quick.png").stat().st_size > 1000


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
