import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from cdp import CDPConfig

# The cores this process may run on (taskset, a container's cpuset), not the machine's: more threads than
# cores and small ops wait for threads that are not running.
_CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1  # macOS: none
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
