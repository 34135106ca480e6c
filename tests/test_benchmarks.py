"""Each benchmark script runs on a tiny setting and writes its table and plot (no timing is asserted)."""
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.parametrize("script", ["kv_cache", "latency", "train_throughput", "collector"])
def test_benchmark_script_runs(script):
    proc = subprocess.run([sys.executable, f"{script}.py", "--quick"], cwd=BENCH, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = (BENCH / "results" / f"{script}_quick.md").read_text()
    assert table.count("|") > 10 and "torch" in table
    assert (BENCH / "results" / f"{script}_quick.png").stat().st_size > 1000
