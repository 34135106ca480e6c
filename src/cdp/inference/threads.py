"""How many torch threads the AR step runs on: the fewest that are fast quiet and with a core busy."""
from __future__ import annotations

import contextlib
import logging
import math
import time

import torch

from . import cpu, harness

__all__ = ["choose_threads"]

log = logging.getLogger(__name__)


def choose_threads(run, tolerance: float = 0.1, rounds: int = 3, most: int | None = None,
                   load: bool = True) -> int:
    """The fewest torch threads within ``tolerance`` of the fastest for ``run`` (a callable: one AR step).

    Times ``run`` at 1, 2, 4, ... up to ``most`` (default: the cores this process
    may run on, :func:`~cdp.inference.cpu.usable_cores`, so that a second call can choose more
    threads than the first one set) threads, in interleaved rounds (the best of two calls a round, median over
    rounds), quiet and, with ``load``, with another process busy on one core
    (:func:`~cdp.inference.harness.busy_core`), and ranks each count by the slower of the two: a
    robot computer is never idle, and a small GEMM split over more threads
    than the free cores waits for the one that is not running (on 2 cores
    with one busy, 2 threads made the AR step's p99 5-8x its quiet p50 and
    1 thread 1.2-2.3x: ``benchmarks/results/deploy.md``).
    Fewer threads win ties for the same reason. Logs the timings and leaves
    torch's thread count as it found it. With one usable core there is
    nothing to time: 1.

    Example:
        >>> import torch
        >>> choose_threads(lambda: torch.randn(64, 64) @ torch.randn(64, 64), most=1)
        1
    """
    most = cpu.usable_cores() if most is None else most
    candidates = sorted({min(2 ** i, most) for i in range(most.bit_length() + 1)})
    if candidates == [1]:
        return 1
    conditions = ("quiet", "busy core") if load else ("quiet",)
    before = torch.get_num_threads()
    times = {(n, c): [] for n in candidates for c in conditions}

    def time_each(condition):
        for n in candidates:
            torch.set_num_threads(n)
            run()  # a warm-up at this count (thread pools, caches)
            best = math.inf
            for _ in range(2):
                start = time.perf_counter()
                run()
                best = min(best, time.perf_counter() - start)
            times[n, condition].append(best)

    try:
        for _ in range(rounds):  # both conditions in every round, so that a drifting machine moves them alike
            time_each("quiet")
            if load:
                with contextlib.ExitStack() as stack:
                    try:
                        stack.enter_context(harness.busy_core())
                    except OSError as error:  # no interpreter to start (an embedded Python): quiet only
                        log.warning("choose_threads: no busy process (%s); timing quiet only", error)
                        conditions, load = ("quiet",), False
                        continue
                    time_each("busy core")
    finally:
        torch.set_num_threads(before)
    median = {(n, c): sorted(times[n, c])[len(times[n, c]) // 2] * 1e3 for n in candidates for c in conditions}
    worst = {n: max(median[n, c] for c in conditions) for n in candidates}
    fastest = min(worst.values())
    chosen = min(n for n, t in worst.items() if t <= (1 + tolerance) * fastest)
    log.info("optimize_for_inference: %d thread(s) chosen; AR step ms by threads (%s): %s", chosen,
             " / ".join(conditions),
             ", ".join(f"{n}: " + " / ".join(f"{median[n, c]:.1f}" for c in conditions) for n in candidates))
    return chosen
