import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from cdp import CDPConfig
from cdp.inference import usable_cores

# Under `pytest -n N` (pytest-xdist) each worker gets its own share of the cores, and the processes it starts
# inherit it: two workers that each ran 2 threads on 2 cores would make every small op wait for a thread that is
# not running (a benchmark slowed 100x that way). Benchmarks and the CLI size their threads from this share.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")  # "gw0", "gw1", ...
if _WORKER.startswith("gw") and hasattr(os, "sched_setaffinity"):  # macOS: none
    _all, _n = sorted(os.sched_getaffinity(0)), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if 1 < _n <= len(_all):
        os.sched_setaffinity(0, _all[int(_WORKER[2:]) % _n::_n])
# The cores this process may run on (taskset, a container's cpuset, an xdist worker's share), not the machine's:
# more threads than cores and small ops wait for threads that are not running.
_CORES = usable_cores()
torch.set_num_threads(max(1, min(2, _CORES)))
THREADS = torch.get_num_threads()


@pytest.fixture(autouse=True)
def _same_threads_for_every_test():
    """optimize_for_inference() sets torch's thread count by measurement: a test that calls it must not
    change the count every later test runs at."""
    yield
    if torch.get_num_threads() != THREADS:
        torch.set_num_threads(THREADS)


@pytest.fixture
def small_config():
    return CDPConfig(history=8, n_valid=4, n_redundant=2, chunk=4, d_model=32, n_layers=2, n_heads=4,
                     cyclic_period=16, dropout=0.0, num_inference_steps=5)


@pytest.fixture(scope="session")
def reach_data(tmp_path_factory):
    """Two expert episodes of MetaWorld reach as a dataset folder, shared read-only by the tests
    (a load maps it copy-on-write: a test that changes frames changes its own copy)."""
    from cdp.cli import main as cli

    out = tmp_path_factory.mktemp("data") / "reach"
    assert cli(["collect", "--env", "metaworld/reach", "--obs", "state", "--episodes", "2", "--max-steps", "60",
                "--out", str(out), "--quiet"]) == 0
    return out
