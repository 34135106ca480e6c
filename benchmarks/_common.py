"""Shared timing, header and plotting helpers for the benchmark scripts."""
from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from cdp.inference import isa_caps, usable_cores

RESULTS = Path(__file__).resolve().parent / "results"


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_isa() -> str:
    """The vector and matrix extensions that decide CPU speed: AMX, AVX-512 (with bf16), AVX2; and, where the
    environment caps torch's kernels below them (``ATEN_CPU_CAPABILITY`` and the like), the level they run at."""
    try:
        flags = next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split()
    except (OSError, StopIteration):
        return "unknown"
    have = [name for flag, name in (("amx_tile", "AMX"), ("avx512f", "AVX-512"), ("avx512_bf16", "AVX-512 BF16"),
                                    ("avx2", "AVX2")) if flag in flags]
    caps = isa_caps()
    capped = (f"; kernels capped at {torch.backends.cpu.get_cpu_capability()} by "
              f"{', '.join(f'{k}={v}' for k, v in caps.items())}") if caps else ""
    return (" / ".join(have) or "no AVX2") + capped


def _cpu_attention_flops(query, key, value, *args, out_val=None, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)  # QK^T and the weighted sum of V: 4 B H T_q S d


# torch.utils.flop_counter counts CUDA's fused attention but not the CPU's (what scaled_dot_product_attention
# dispatches to here, with a mask, in float32 and bfloat16).
CPU_ATTENTION = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_attention_flops}


def step_flops(fn, attention: bool = True) -> int:
    """The FLOPs of one call of ``fn`` (eager): its matmuls, and, where ``attention``, its CPU attention."""
    with FlopCounterMode(display=False, custom_mapping=CPU_ATTENTION if attention else {}) as counter:
        fn()
    return counter.get_total_flops()


def check_device(device: str, script: str) -> str:
    """``device`` where this torch build has it, else the script stops naming it (as ``cdp train --device``)."""
    from cdp.cli import CLIError, _check_device

    try:
        _check_device(device)
    except CLIError as err:
        raise SystemExit(f"{script}: {err}") from None
    return device


def set_threads(n: int) -> int:
    """torch's intra-op threads: ``n``, but no more than the usable cores (a thread more than the cores makes
    every small op wait for one that is not running). Returns the count set."""
    torch.set_num_threads(max(1, min(n, usable_cores())))
    return torch.get_num_threads()


def header(dtype: str = "float32") -> str:
    cmd = " ".join([Path(sys.executable).name, *sys.argv])
    return (f"- command: `{cmd}`\n- torch {torch.__version__}, threads {torch.get_num_threads()}, dtype {dtype}\n"
            f"- CPU: {cpu_name()} ({os.cpu_count()} logical cores, {usable_cores()} usable; {cpu_isa()})\n- date: {time.strftime('%Y-%m-%d %H:%M')}\n")


def time_ms(fn, rounds: int = 3, iters: int = 20, warmup: int = 3, round_budget_s: float = 3.0) -> tuple[float, float, float]:
    """Median, min and max over ``rounds`` of the mean time of ``iters`` calls, in ms.

    Calls slower than ``round_budget_s / iters`` get fewer calls a round (at
    least 3), so a 5-second call does not take 5 minutes to time.
    """
    for _ in range(warmup):
        t0 = time.perf_counter()
        fn()
    one = time.perf_counter() - t0
    iters = max(3, min(iters, int(round_budget_s / max(one, 1e-9))))
    per_round = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(iters):
            fn()
        per_round.append((time.perf_counter() - t0) / iters * 1e3)
    return statistics.median(per_round), min(per_round), max(per_round)


def positive_int(text: str) -> int:
    """An argparse type: a count of at least 1 (rounds, threads), refused before anything is compiled or timed."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give a whole number of at least 1")
    return value


def interleaved(fns: dict, rounds: int, budget_s: float = 1.0) -> dict:
    """ms per call of each callable in each of ``rounds`` rounds (about ``budget_s`` a callable a round), the
    order rotating each round, so the VM's drift (up to 1.75x over minutes here) hits every callable alike:
    ratios of callables from the same round are what a comparison should read."""
    iters = {}
    for name, fn in fns.items():
        for _ in range(2):  # past first-call effects (allocator growth, kernel caches)
            fn()
        t0 = time.perf_counter()
        fn()
        iters[name] = max(3, int(budget_s / max(time.perf_counter() - t0, 1e-6)))
    times = {name: [] for name in fns}
    names = list(fns)
    for r in range(rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            t0 = time.perf_counter()
            for _ in range(iters[name]):
                fns[name]()
            times[name].append((time.perf_counter() - t0) / iters[name] * 1e3)
    return times


def summary(times) -> tuple[float, float, float]:
    """Median, min and max of a list of times."""
    return statistics.median(times), min(times), max(times)


def fmt(t) -> str:
    med, lo, hi = t
    return f"{med:.1f} ({lo:.1f}-{hi:.1f})"


def save_bars(name: str, labels, values, xlabel: str, horizontal: bool = False) -> str:
    """A bar chart to ``results/<name>.png``; returns the markdown line that shows it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    (ax.barh if horizontal else ax.bar)(labels, values)
    (ax.set_xlabel if horizontal else ax.set_ylabel)(xlabel)
    ax.tick_params(axis="y" if horizontal else "x", labelsize=7)
    return save_fig(fig, name)


def save_fig(fig, name: str) -> str:
    """``fig`` to ``results/<name>.png``; returns the markdown line that shows it."""
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / f"{name}.png", dpi=120)
    return f"\n![{name}]({name}.png)\n"


def write(name: str, text: str) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.md"
    path.write_text(text)
    print(text)
    return path


def optimize(module, *args, **kwargs):
    """``module.optimize_for_inference(...)`` at the thread count the benchmark set (``threads=None``).

    ``optimize_for_inference`` picks torch's thread count by measurement by default; a benchmark
    that sets the count itself keeps it. (A ``--ref`` commit's code may predate the argument.)
    """
    import inspect

    if "threads" in inspect.signature(module.optimize_for_inference).parameters:
        kwargs.setdefault("threads", None)
    return module.optimize_for_inference(*args, **kwargs)

