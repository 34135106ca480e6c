"""The cached AR step's small GEMMs on each CPU backend: MKL, MKL prepacked, oneDNN prepacked, Inductor's C++ template.

    python benchmarks/gemm_backends.py [--quick] [--rounds 5]
    python benchmarks/gemm_backends.py --in-graph [--quick] [--name N]   # in a compiled graph, weights hot and cold

At batch 1 the AR step's linear layers multiply 8-16 rows (the targets, plus the new history in the
first denoising step) by the official size's weights (width 256, MLP 1024). Each backend is what one
of torch's CPU paths calls: ``F.linear`` (aten -> MKL sgemm, or oneDNN in bfloat16), MKL's packed
GEMM (``mkl._mkl_linear``: what ``optimize_for_inference``'s float32 freezing uses), oneDNN's
prepacked linear (``mkldnn._linear_pointwise``: what AOTInductor uses, and freezing in bfloat16),
and Inductor's C++ GEMM template (``max_autotune`` with the CPP backend only), in float32 and
bfloat16, on 1 and 2 threads, and on 2 threads with another process busy on one core. Beside them
the 1024-cube matmul rate measured in the same process: the rate the GEMM-bound estimate of the
step uses. A backend the CPU cannot run (oneDNN bfloat16 without AVX-512 or AVX-NE-CONVERT) is
listed as such. Writes results/gemm_backends.md and .png (``_quick`` with ``--quick``).

Timed one call at a time, a compiled GEMM carries the compiled function's own call cost (tens of us)
and keeps its weight hot in cache: neither is what the step sees. ``--in-graph`` times the GEMMs
where they run, inside one compiled graph (the frozen step ``optimize_for_inference`` builds): a chain
of MLP-shaped blocks (``x + W2 relu(W1 x)``, ``x + W3 x``: 256 -> 1024 -> 256 and 256 -> 256) at 8
and 16 rows, its weights either hot (4.5 MB, inside the last-level cache) or cold (54 MB, more than
it: every weight comes from memory once per pass, as the official-size step's 36 MB do once per
denoising step), eager (``F.linear``, our (in, out) weight layout), compiled with MKL's packed GEMM
(freezing alone), compiled with Inductor's C++ template (freezing, the template preferred as
``optimize_for_inference`` does, its micro-kernel declared noexcept) and with the template's micro-kernel
as Inductor writes it (GCC stores its accumulators at every k). Writes results/gemm_in_graph.md and .png.
"""
from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import torch
import torch.nn.functional as F

from _common import cpu_isa, header, write

from cdp.modules import busy_core

SHAPES = [(8, 256, 768), (16, 256, 768), (8, 256, 256), (8, 256, 1024), (8, 1024, 256)]  # rows, in, out


def per_call_us(fn, rounds, calls=200):
    for _ in range(20):
        fn()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(times)


# The one-call-at-a-time table is not what the step sees: said in the table, so nobody picks a backend from it.
NOT_IN_GRAPH = ("- read with care: each backend is timed one call at a time on one layer, so its weight stays in "
                "cache and a compiled call's own overhead is added; inside the compiled AR step the C++ template "
                "streams cold weights faster than MKL (see [gemm_in_graph.md](gemm_in_graph.md), "
                "`gemm_backends.py --in-graph`), which is why the float32 step uses it although it looks slowest "
                "here\n")


def backends(x, w, b, compile_template: bool):
    """name -> a zero-argument callable computing x @ w.T + b, or the reason it cannot run here."""
    rows = x.shape[0]
    out = {"aten F.linear": lambda: F.linear(x, w, b)}
    if x.dtype == torch.float32:
        packed = torch.ops.mkl._mkl_reorder_linear_weight(w, rows)
        out["MKL packed"] = lambda: torch.ops.mkl._mkl_linear(x, packed, w, b, rows)
    try:
        prepacked = torch.ops.mkldnn._reorder_linear_weight(w, rows)
        out["oneDNN prepacked"] = lambda: torch.ops.mkldnn._linear_pointwise(x, prepacked, b, "none", [], "")
    except RuntimeError as err:
        out["oneDNN prepacked"] = f"not on this CPU ({str(err).split(':')[0]})"
    if compile_template:
        linear = torch.nn.Linear(w.shape[1], w.shape[0]).to(x.dtype).eval()
        with torch.no_grad():
            linear.weight.copy_(w)
            linear.bias.copy_(b)
        # Set, not patched: Dynamo guards on Inductor's config, so a call outside a patch would recompile
        # without freezing, where the template has no constant weights to pack and refuses.
        for key, value in {"freezing": True, "max_autotune": True, "max_autotune_gemm_backends": "CPP",
                           "autotune_num_choices_displayed": 0}.items():
            setattr(torch._inductor.config, key, value)
        torch._dynamo.reset()
        fn = torch.compile(linear, dynamic=False)
        try:
            with torch.no_grad():
                fn(x)
            out["Inductor C++ template"] = lambda: fn(x)
        except Exception as err:  # a backend that does not compile here is a result too
            out["Inductor C++ template"] = f"did not compile ({type(err).__name__})"
    return out


def cube_gflops(dtype, rounds) -> float:
    a, b = torch.randn(1024, 1024).to(dtype), torch.randn(1024, 1024).to(dtype)
    us = per_call_us(lambda: a @ b, rounds, calls=5)
    return 2 * 1024 ** 3 / us / 1e3


class Chain(torch.nn.Module):
    """``blocks`` MLP-shaped blocks: the step's 256 -> 1024 -> 256 and 256 -> 256 GEMMs, one after another."""

    def __init__(self, blocks: int, width: int = 256, hidden: int = 1024):
        super().__init__()
        self.up = torch.nn.ModuleList(torch.nn.Linear(width, hidden) for _ in range(blocks))
        self.down = torch.nn.ModuleList(torch.nn.Linear(hidden, width) for _ in range(blocks))
        self.square = torch.nn.ModuleList(torch.nn.Linear(width, width) for _ in range(blocks))
        for m in self.modules():  # the transformer's layout: (in, out) in memory
            if isinstance(m, torch.nn.Linear):
                m.weight.data = m.weight.data.t().contiguous().t()

    def forward(self, x):
        for up, down, square in zip(self.up, self.down, self.square):
            x = x + down(torch.relu(up(x)))
            x = x + square(x)
        return x


def compiled(chain, x, template: bool, stock_kernel: bool = False):
    """``chain`` compiled as ``optimize_for_inference`` compiles the step: frozen weights, the C++ wrapper, and
    either MKL's packed GEMM (freezing alone) or Inductor's C++ template (preferred, as in float32 now);
    ``stock_kernel``: the template's micro-kernel as Inductor writes it, not declared noexcept."""
    import copy
    from unittest import mock

    from cdp.inference import kernels
    from cdp.inference.kernels import AUTOTUNE, cpp_gemm_template

    options = {"freezing": True, "cpp_wrapper": True, **(AUTOTUNE if template else {})}
    fn = torch.compile(copy.deepcopy(chain), dynamic=False)
    stock = mock.patch.object(kernels, "_MICRO_GEMM_SIGNATURE", "") if stock_kernel else contextlib.nullcontext()
    with stock, cpp_gemm_template(template), torch._inductor.config.patch(**options):
        t0 = time.perf_counter()
        fn(x)
        seconds = time.perf_counter() - t0
    return fn, seconds


def in_graph(args):
    """The ``--in-graph`` table: per-GEMM time inside one compiled graph, weights hot and cold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from _common import save_fig

    sizes = {"hot": 2} if args.quick else {"hot": 2, "cold": 24}  # blocks: 4.5 MB / 54 MB of float32 weights
    row_counts = (8,) if args.quick else (8, 16)
    thread_counts = (1,) if args.quick else (1, 2)
    rounds = 2 if args.quick else args.rounds
    torch.manual_seed(0)
    results = []
    with torch.no_grad():
        for size, blocks in sizes.items():
            chain = Chain(blocks).eval()
            mb = sum(m.weight.numel() * 4 for m in chain.modules() if isinstance(m, torch.nn.Linear)) / 1e6
            n_gemm = 3 * blocks
            for threads in thread_counts:
                torch.set_num_threads(threads)
                for rows_n in row_counts:
                    x = torch.randn(rows_n, 256)
                    ref = chain(x)
                    torch._dynamo.reset()  # Dynamo's recompile limit counts the chain's every compile: start afresh
                    calls = {"eager F.linear": (chain, 0.0)}
                    calls["compiled, MKL packed"] = compiled(chain, x, template=False)
                    calls["compiled, C++ template"] = compiled(chain, x, template=True)
                    calls["compiled, C++ template, stock kernel"] = compiled(chain, x, template=True, stock_kernel=True)
                    flops = 2 * rows_n * mb * 1e6 / 4
                    timed = {name: [] for name in calls}
                    for _ in range(rounds):  # interleaved, so the VM's drift hits all alike
                        for name, (fn, _) in calls.items():
                            timed[name].append(per_call_us(lambda: fn(x), 1, calls=20))
                    for name, (fn, compile_s) in calls.items():
                        us = statistics.median(timed[name])
                        err = ((fn(x) - ref).abs().max() / ref.abs().max()).item()  # the residual chain grows
                        results.append(dict(size=size, mb=mb, threads=threads, rows=rows_n, backend=name,
                                            us_gemm=us / n_gemm, gbs=mb * 1e3 / us, gflops=flops / us / 1e3,
                                            compile_s=compile_s, err=err))
                        print(results[-1], flush=True)
    torch.set_num_threads(1 if args.quick else 2)
    lines = ["# The step's GEMMs inside one compiled graph, weights hot and cold\n", header("float32"),
             f"- a chain of MLP-shaped blocks (256 -> 1024 -> 256 and 256 -> 256, residual), {', '.join(f'{k}: {v} blocks' for k, v in sizes.items())}; "
             f"median of {rounds} interleaved rounds of 20 passes; us per GEMM = a pass / its GEMMs; GB/s = weights read "
             "a pass / its time; compile = the first call's seconds; rel. err = max |out - eager| / max |eager|; 'stock "
             "kernel': the template's micro-kernel as Inductor writes it (cdp compiles it noexcept); CPU ISA: "
             + cpu_isa() + "\n",
             "| weights | MB | threads | rows | backend | us per GEMM | weights GB/s | GFLOP/s | compile s | rel. err |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['size']} | {r['mb']:.1f} | {r['threads']} | {r['rows']} | {r['backend']} | {r['us_gemm']:.0f} "
                     f"| {r['gbs']:.1f} | {r['gflops']:.1f} | {r['compile_s']:.0f} | {r['err']:.0e} |")
    fig, ax = plt.subplots(figsize=(7, 3.6))
    groups = list(dict.fromkeys((r["size"], r["threads"], r["rows"]) for r in results))
    names = list(dict.fromkeys(r["backend"] for r in results))
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        ys = [next(r["gbs"] for r in results if (r["size"], r["threads"], r["rows"]) == g_ and r["backend"] == name)
              for g_ in groups]
        ax.bar([j + i * width for j in range(len(groups))], ys, width, label=name)
    ax.set_xticks([j + 0.4 for j in range(len(groups))], [f"{s}, {t} thr, {m} rows" for s, t, m in groups],
                  rotation=30, fontsize=7, ha="right")
    ax.set_ylabel("weights read, GB/s")
    ax.legend(fontsize=7)
    name = args.name or ("gemm_in_graph_quick" if args.quick else "gemm_in_graph")
    lines.append(save_fig(fig, name))
    write(name, "\n".join(lines) + "\n")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--in-graph", action="store_true", help="time the GEMMs inside one compiled graph instead")
    p.add_argument("--name", default=None, help="the --in-graph table's name (default gemm_in_graph[_quick])")
    args = p.parse_args()
    if args.in_graph:
        return in_graph(args)
    shapes = SHAPES[:1] if args.quick else SHAPES
    rounds = 1 if args.quick else args.rounds
    dtypes = (torch.float32,) if args.quick else (torch.float32, torch.bfloat16)
    conditions = [(1, False)] if args.quick else [(1, False), (2, False), (2, True)]
    g = torch.Generator().manual_seed(0)
    rows, cube = [], {}
    with torch.no_grad():
        for dtype in dtypes:
            for rows_n, k, n in shapes:
                x = torch.randn(rows_n, k, generator=g).to(dtype)
                w = (torch.randn(n, k, generator=g) / k ** 0.5).to(dtype)
                b = torch.randn(n, generator=g).to(dtype)
                calls = backends(x, w, b, compile_template=not args.quick)
                ref = F.linear(x.float(), w.float(), b.float())
                for threads, load in conditions:
                    torch.set_num_threads(threads)
                    with busy_core() if load else contextlib.nullcontext():
                        for name, fn in calls.items():
                            if isinstance(fn, str):
                                rows.append((dtype, (rows_n, k, n), threads, load, name, None, fn))
                                continue
                            err = (fn().float() - ref).abs().max().item()
                            us = per_call_us(fn, rounds)
                            rows.append((dtype, (rows_n, k, n), threads, load, name, us, f"max err {err:.0e}"))
                            print(rows[-1], flush=True)
                        key = (dtype, threads, load)
                        if key not in cube:
                            cube[key] = cube_gflops(dtype, rounds)
    torch.set_num_threads(2 if not args.quick else 1)
    lines = ["# The AR step's small GEMMs on each CPU backend\n", header("float32 / bfloat16"),
             f"- shapes: rows x in -> out of the official size's linear layers at batch 1 (8 targets; 16 rows in the "
             f"first denoising step); median of {rounds} rounds of 200 calls, in us; GFLOP/s = 2 rows in out / time; "
             "'busy core': another process spins on one core meanwhile; CPU ISA: " + cpu_isa() + "\n",
             NOT_IN_GRAPH,
             "| dtype | rows x in -> out | threads | machine | backend | us per call | GFLOP/s | note |",
             "|---|---|---|---|---|---|---|---|"]
    for dtype, (m, k, n), threads, load, name, us, note in rows:
        gf = f"{2 * m * k * n / us / 1e3:.1f}" if us else "-"
        lines.append(f"| {str(dtype).split('.')[-1]} | {m} x {k} -> {n} | {threads} | {'busy core' if load else 'quiet'} "
                     f"| {name} | {f'{us:.1f}' if us else '-'} | {gf} | {note} |")
    lines.append("\n| dtype | threads | machine | 1024-cube matmul GFLOP/s |\n|---|---|---|---|")
    for (dtype, threads, load), gf in cube.items():
        lines.append(f"| {str(dtype).split('.')[-1]} | {threads} | {'busy core' if load else 'quiet'} | {gf:.0f} |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.8))
    labels = [f"{str(d).split('.')[-1][:4]} {s[0]}x{s[1]}>{s[2]} {t}t{' busy' if l else ''}"
              for d, s, t, l, *_ in rows]
    groups = dict.fromkeys(labels)
    names = list(dict.fromkeys(r[4] for r in rows))
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        ys = [next((2 * r[1][0] * r[1][1] * r[1][2] / r[5] / 1e3 for r, lab in zip(rows, labels)
                    if lab == g_ and r[4] == name and r[5]), 0) for g_ in groups]
        ax.bar([j + i * width for j in range(len(groups))], ys, width, label=name)
    ax.set_xticks([j + 0.4 for j in range(len(groups))], list(groups), rotation=75, fontsize=5)
    ax.set_ylabel("GFLOP/s")
    ax.legend(fontsize=6)
    fig.tight_layout()
    name = "gemm_backends_quick" if args.quick else "gemm_backends"
    fig.savefig(__import__("pathlib").Path(__file__).resolve().parent / "results" / f"{name}.png", dpi=120)
    lines.append(f"\n![{name}]({name}.png)\n")
    write(name, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
