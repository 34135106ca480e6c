"""The cached AR step beside the official CDP code's, in one process, against the history length.

    python benchmarks/official.py --official PATH [--ref COMMIT] [--threads 1 2] [--histories 8 16 32 64 128 256]

``PATH`` is a folder of the official code (GaavaMa/Causal-Diffusion-Policy: the folder that holds its
``diffusion_policy`` package, e.g. a snapshot fetched outside this repository). Nothing of it is copied
here: its modules are imported as they are, with two shims for its old pins (diffusers 0.11 names that
newer diffusers dropped; torchvision, imported and not used by the point-cloud encoder) and its own
dependencies ``einops`` and ``termcolor`` (``pip install einops termcolor``).

Each row is one AR step in steady state, batch 1, at the official size (8 layers, 4 heads, width 256,
chunk 8, 8 targets, 10 DDIM steps), without the observation encoder:

- official: ``DP.conditional_sample`` of ``policy/cdp3.py`` (``with_causal``, ``buffer_init="zero"``),
  called again and again on one buffer so that its K/V cache is full (history ``L`` = ``n_obs_steps``,
  ``horizon = L + 8``), under ``no_grad``, in ``eval()``;
- ours: :func:`cdp.modules.steady_ar_step` (what every benchmark here times), eager and after
  ``optimize_for_inference()`` (float32; compiled at the official size only: a compile per shape costs
  one to two minutes here), optimised with the C++ template's micro-kernel as Inductor writes it (not
  declared noexcept: what ``optimize_for_inference`` compiled before), and optimised with MKL's packed
  GEMM in place of the template (what it compiled before that), in the same rounds;
- ``--ref``: the same step of a commit of this repository (composition.py's ``import_ref``).

The callables are timed in interleaved rounds (the order rotating each round), so the VM's drift hits
all alike; the optimised step has its own rounds beside the official step (timed with it in one group,
the eager steps read 10-15 % slower). Two bounds: the GEMM bound is the step's matmul FLOPs
(``torch.utils.flop_counter``, which does not count CPU attention: a few % of them) at the rate of a
1024-cube float32 matmul timed in the same process at the same thread count; the weight bound is the
time to read the float32 weights once per denoising step (they do not fit a last-level cache) at the
read bandwidth of a 256 MB sum timed there too. Writes results/official.md and official.png
(``--name`` to change).
"""
from __future__ import annotations

import argparse
import collections
import importlib
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from _common import header, interleaved, optimize, save_fig, step_flops, summary, write

ROOT = Path(__file__).resolve().parents[1]
SIZE = dict(d_model=256, n_layers=8, n_heads=4)
CHUNK, TARGETS, STEPS = 8, 8, 10


def import_official(path: Path):
    """The official code's ``cdp3.DP`` and ``DDPMTEDiScheduler``, imported from ``path`` with its old pins shimmed."""
    if not (path / "diffusion_policy" / "policy" / "cdp3.py").is_file():
        raise SystemExit(f"--official {path}: no diffusion_policy/policy/cdp3.py there (give the folder that "
                         "holds the official code's diffusion_policy package)")
    import diffusers.utils

    # diffusers >= 0.2x dropped this list and turned deprecate() for "0.12.0" into an error; the official
    # code pins diffusers 0.11, where both were no-ops for the arguments it passes.
    if not hasattr(diffusers.utils, "_COMPATIBLE_STABLE_DIFFUSION_SCHEDULERS"):
        diffusers.utils._COMPATIBLE_STABLE_DIFFUSION_SCHEDULERS = []
    diffusers.utils.deprecate = lambda name, *_, take_from=None, **__: (
        take_from.pop(name, None) if isinstance(take_from, dict) else None)
    try:
        import torchvision  # noqa: F401
        stub = False
    except ImportError:  # pointnet_extractor.py imports it and never uses it
        sys.modules["torchvision"] = types.ModuleType("torchvision")
        stub = True
    sys.path.insert(0, str(path))
    try:
        from diffusion_policy.policy.cdp3 import DP
        from diffusion_policy.policy.schedulers import DDPMTEDiScheduler
    finally:
        if stub:  # gone again, so that nothing else (torchrl looks for torchvision) takes it for the package
            del sys.modules["torchvision"]
    return DP, DDPMTEDiScheduler


class _Cfg(dict):
    """The attribute-and-mapping access the official encoder expects of its (OmegaConf) config."""
    __getattr__, __setattr__ = dict.__getitem__, dict.__setitem__


def official_step(DP, Scheduler, L: int):
    """The official cached AR step at history ``L``: ``conditional_sample`` on a buffer whose cache is full."""
    torch.manual_seed(0)
    scheduler = Scheduler(num_train_timesteps=100, beta_start=1e-4, beta_end=0.02, beta_schedule="squaredcos_cap_v2",
                          variance_type="fixed_small", clip_sample=True, prediction_type="sample")
    # cdp3.yaml's settings; the observation shapes only size the encoder, which the step does not run.
    # (Read-only mappings, not dicts: its dict_apply() recurses into dicts, as OmegaConf's configs are not.)
    meta = types.MappingProxyType
    shape_meta = {"action": meta({"shape": [4]}),
                  "obs": {"point_cloud": meta({"shape": [512, 3]}), "agent_pos": meta({"shape": [9]})}}
    encoder_cfg = _Cfg(in_channels=3, out_channels=64, use_layernorm=True, final_norm="layernorm", normal_channel=False)
    policy = DP(shape_meta, scheduler, horizon=L + TARGETS, n_action_steps=CHUNK, n_obs_steps=L,
                num_inference_steps=STEPS, n_layer=SIZE["n_layers"], n_head=SIZE["n_heads"], n_emb=SIZE["d_model"],
                encoder_output_dim=64, pointcloud_encoder_cfg=encoder_cfg, temporally_constant_weight=0.1,
                chunk_wise_weight=0.9, buffer_init="zero", with_causal=True, causal_condition_noise_weight=50.0).eval()
    B, T, Da = 1, L + TARGETS, 4
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(B, L, policy.obs_feature_dim, generator=g)
    cond_data = torch.zeros(B, T, Da)
    cond_mask = torch.zeros(B, T, Da, dtype=torch.bool)
    cond_mask[:, :L] = True
    with torch.no_grad():
        policy.initialize_buffer_as_zero((B, T, Da), cond_data, cond_mask)
        for _ in range(2):  # the first call fills the cache; from the second on, each call is the cached step
            policy.conditional_sample(cond_data, cond_mask, cond=cond)

    def run():
        with torch.no_grad():
            return policy.conditional_sample(cond_data, cond_mask, cond=cond)

    run.weight_bytes = sum(p.numel() * p.element_size() for p in policy.model.parameters())
    return run


def our_step(pkg, L: int, optimized: bool, mkl: bool = False, dtype=None, stock_kernel: bool = False):
    """Our steady AR step; ``mkl``: optimised with the kernels optimize_for_inference used in float32 before it
    took Inductor's C++ template (MKL's packed GEMM, freezing alone), for a comparison in the same rounds;
    ``dtype``: optimised in that dtype (``optimize_for_inference(torch.bfloat16)``; the module stays float32);
    ``stock_kernel``: compiled (here, at once) with the template's micro-kernel as Inductor writes it, not
    declared noexcept (``cdp.inference.kernels._MICRO_GEMM_SIGNATURE``): what the step ran before that fix."""
    cfg = pkg.CDPConfig(history=L, chunk=CHUNK, n_valid=TARGETS, n_redundant=0, cyclic_period=L + TARGETS,
                        num_inference_steps=STEPS, dropout=0.0, **SIZE)
    torch.manual_seed(0)
    sampler = pkg.modules.DiffusionSampler(action_dim=4, config=cfg).eval()
    if optimized:
        optimize(sampler, dtype)
        if mkl:
            sampler._inductor = {"freezing": True, "cpp_wrapper": True}  # read when the first call compiles
    run = pkg.modules.steady_ar_step(sampler, 1, True)
    if stock_kernel:
        from unittest import mock

        kernels = importlib.import_module(f"{pkg.__name__}.inference.kernels") if importlib.util.find_spec(
            f"{pkg.__name__}.inference") else pkg.modules.diffusion  # where a --ref commit kept the patch
        with mock.patch.object(kernels, "_MICRO_GEMM_SIGNATURE", ""):  # never matched once
            run()  # compiles
    # what the graph reads: bfloat16 weights, frozen in, where the step runs in bfloat16
    size = dtype.itemsize if optimized and dtype is not None else None
    run.weight_bytes = sum(p.numel() * (size or p.element_size()) for p in sampler.parameters())
    return run


def our_exported_step(pkg, L: int, folder: Path):
    """Our AR step as ``export_policy(policy, folder, aot=True)`` packages it for a robot computer: all K
    denoising steps one AOTInductor graph (the in-process step is a graph a denoising step), loaded as ``cdp_runtime`` loads
    it, called on the inputs of :func:`our_step`'s steady AR step (the chunk tokens cut to the newest chunk,
    as the actor's state holds them); ``run.max_abs_diff`` is its targets' largest difference from the
    eager sampler's on those inputs. Compiled at this thread count (the package's kernels keep it)."""
    from torchrl.data import Bounded, Composite, Unbounded

    cfg = pkg.CDPConfig(history=L, chunk=CHUNK, n_valid=TARGETS, n_redundant=0, cyclic_period=L + TARGETS,
                        num_inference_steps=STEPS, dropout=0.0, **SIZE)
    torch.manual_seed(0)
    policy = pkg.CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 39))),
                                                  Bounded(-1, 1, shape=(4,)), cfg).eval()
    started = time.perf_counter()
    export = getattr(pkg, "export_policy", None) or (lambda policy, *a, **k: policy.export(*a, **k))  # older cdp
    export(policy, folder, aot=True)
    package = importlib.import_module(f"{pkg.__name__}.runtime").load_program(folder, "ar_step")
    eager = pkg.modules.steady_ar_step(policy.sampler, 1, True)
    x = eager.inputs
    new_chunks = -(-cfg.n_valid // cfg.chunk)
    inputs = (x["obs"], x["history"], x["mask"], x["chunk_obs"][:, -new_chunks:].contiguous(), x["step"],
              x["noise"], x["past"])

    def run():
        with torch.no_grad():
            return package(*inputs)

    run.max_abs_diff = (run()[0] - eager()[0][:, :cfg.n_valid]).abs().max().item()
    run.compile_s = time.perf_counter() - started
    run.weight_bytes = sum(p.numel() * p.element_size() for p in policy.sampler.parameters())
    return run


class _GemmShapes(TorchDispatchMode):
    """Counts the (rows, in, out) of every matmul a call runs (addmm / mm: the linear layers)."""

    def __init__(self):
        super().__init__()
        self.shapes = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in (torch.ops.aten.addmm.default, torch.ops.aten.mm.default):
            a, b = args[-2], args[-1]
            self.shapes[(a.shape[0], a.shape[1], b.shape[1])] += 1
        return func(*args, **(kwargs or {}))


def mkl_floor_ms(fn, cold_mb: int = 64) -> float:
    """What MKL's prepacked float32 GEMMs (what the optimised step called before the C++ template) take for the GEMMs ``fn`` runs.

    Each shape is timed on distinct weights cycled through ``cold_mb`` MB, more than a last-level cache holds,
    as a step that reads all its weights once per denoising step finds them; times the shape's count, summed.
    """
    with _GemmShapes() as mode:
        fn()
    total = 0.0
    for (m, k, n), count in mode.shapes.items():
        # At most 256 copies: MKL's packed buffers have a floor in size, and a tiny weight (the action
        # embedding's 4 -> 256) at 64 MB of copies took 24 GB packed (the run was OOM-killed).
        raw = [torch.randn(n, k) for _ in range(max(2, min(256, cold_mb * 2 ** 20 // (4 * n * k))))]
        packed = [torch.ops.mkl._mkl_reorder_linear_weight(w, m) for w in raw]
        x, bias = torch.randn(m, k), torch.randn(n)

        def cycle():
            for w, r in zip(packed, raw):
                torch.ops.mkl._mkl_linear(x, w, r, bias, m)

        cycle()
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            cycle()
            best = min(best, (time.perf_counter() - t0) / len(raw))
        total += best * count
    return total * 1e3


def cube_gflops(rounds: int = 5) -> float:
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    for _ in range(3):
        a @ b
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(5):
            a @ b
        best = min(best, (time.perf_counter() - t0) / 5)
    return 2 * 1024 ** 3 / best / 1e9


def read_gbps(rounds: int = 5) -> float:
    """The memory read bandwidth a sum over 256 MB reaches, GB/s (the best of ``rounds``)."""
    a = torch.ones(64 * 2 ** 20)
    a.sum()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        a.sum()
        best = min(best, time.perf_counter() - t0)
    return a.numel() * 4 / best / 1e9


def _summarised(times: dict) -> dict:
    return {name: summary(t) for name, t in times.items()}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--official", type=Path, required=True,
                   help="the folder holding the official code's diffusion_policy package")
    p.add_argument("--official-commit", default=None,
                   help="the official code's commit, for the table (default: git rev-parse in --official)")
    p.add_argument("--ref", default=None, help="also time this commit of this repository (eager)")
    p.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    p.add_argument("--histories", type=int, nargs="*", default=[8, 16, 32, 64, 128, 256])
    p.add_argument("--optimized-at", type=int, nargs="*", default=[32],
                   help="the histories at which ours is also timed after optimize_for_inference()")
    p.add_argument("--bf16", action="store_true",
                   help="also time ours optimised in bfloat16 where it is optimised (a CPU with native bfloat16: "
                        "AVX-512 BF16 or AMX; elsewhere optimize_for_inference warns that float32 is faster)")
    p.add_argument("--exported", action="store_true",
                   help="also time, at --optimized-at, the AR step as `export_policy(..., aot=True)` packages it "
                        "(one AOTInductor graph for all denoising steps; 5-8 minutes of compiling a thread count)")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--name", default="official")
    args = p.parse_args()
    DP, Scheduler = import_official(args.official.resolve())  # a wrong folder is refused before anything runs
    import cdp

    commit = args.official_commit or subprocess.run(
        ["git", "-C", str(args.official), "rev-parse", "--short", "HEAD"], capture_output=True,
        text=True).stdout.strip() or "an unknown commit"
    ref = None
    if args.ref:
        from composition import import_ref

        ref = import_ref(args.ref)
    ours = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    results = []  # (threads, L, [(name, (med, lo, hi), official's (med, lo, hi) in the same rounds)], ...)
    checks = []  # what the exported rows were checked against
    for threads in args.threads:
        torch.set_num_threads(threads)
        for L in args.histories:
            official = official_step(DP, Scheduler, L)
            fns = {"official": official, "ours eager": our_step(cdp, L, False)}
            if ref is not None:
                fns[f"ref {args.ref} eager"] = our_step(ref, L, False)
            work = {name: step_flops(fn, attention=False) for name, fn in fns.items()}  # the GEMM bound's
            weights = {name: fn.weight_bytes for name, fn in fns.items()}  # float32: 4 bytes a parameter
            floor = {name: mkl_floor_ms(fn) for name, fn in fns.items()}
            cube, gbps = cube_gflops(), read_gbps()
            groups = [_summarised(interleaved(fns, args.rounds))]
            if L in args.optimized_at:
                optimised = {"ours optimised": our_step(cdp, L, True),
                             "ours optimised, stock kernel": our_step(cdp, L, True, stock_kernel=True),
                             "ours optimised, MKL": our_step(cdp, L, True, mkl=True)}
                if args.bf16:
                    optimised["ours optimised, bf16"] = our_step(cdp, L, True, dtype=torch.bfloat16)
                if args.exported:
                    exported = our_exported_step(cdp, L, ROOT / "benchmarks" / "outputs" / "official_export")
                    optimised["ours exported"] = exported
                    checks.append(f"{threads} thread(s), L {L}: exported in {exported.compile_s:.0f} s, its targets "
                                  f"{exported.max_abs_diff:.1e} from the eager sampler's")
                    print(checks[-1], flush=True)
                    if exported.max_abs_diff > 1e-5:  # the package must run the policy's step, or its row means nothing
                        raise SystemExit(f"official.py: the exported package's targets are {exported.max_abs_diff:.1e} "
                                         "from the eager sampler's (tolerance 1e-5)")
                for d in (work, floor):
                    for name in optimised:
                        d[name] = d["ours eager"]
                weights.update({name: fn.weight_bytes for name, fn in optimised.items()})
                groups.append(_summarised(interleaved({"official": official, **optimised}, args.rounds)))
            # before and after: the faster of the two is the machine's rate
            cube, gbps = max(cube, cube_gflops()), max(gbps, read_gbps())
            rows = [(name, t, group["official"]) for group in groups for name, t in group.items()
                    if name != "official" or group is groups[0]]
            results.append((threads, L, rows, work, weights, floor, cube, gbps))
            line = ", ".join(f"{n} {t[0]:.1f} ms" for n, t, _ in rows)
            print(f"threads {threads}, L {L}: {line}; 1024-cube {cube:.0f} GFLOP/s, read {gbps:.1f} GB/s", flush=True)

    threads_used = "/".join(map(str, args.threads)) + " (per row)"
    lines = ["# Our cached AR step beside the official CDP code's\n",
             header().replace(f"threads {torch.get_num_threads()},", f"threads {threads_used},"),
             f"- official code: GaavaMa/Causal-Diffusion-Policy at {commit}, `DP.conditional_sample` (policy/cdp3.py) "
             "in steady state, imported from `--official` as it is; ours: this tree at "
             f"{ours}, `cdp.modules.steady_ar_step`" + (f"; ref: commit {args.ref}" if ref else "") + "\n",
             "- official size: width 256, 8 layers, 4 heads, chunk 8, 8 targets, 10 DDIM steps, batch 1, float32; "
             "history L = the official `n_obs_steps` (horizon L + 8); no observation encoder in the step\n",
             f"- ms per AR step: median (min-max) of {args.rounds} interleaved rounds (about 1 s each); ratio = ours / "
             "official in the same rounds (the optimised step has its own rounds with the official one); GEMM "
             "bound = the step's matmul FLOPs (`torch.utils.flop_counter`; CPU attention is not counted) at the "
             "1024-cube float32 matmul rate measured in the same process and thread count; weight bound = the "
             "float32 weights read once per denoising step (10x a step) at the read bandwidth of a 256 MB sum "
             "measured there too; MKL floor = the step's own GEMM shapes (rows x in -> out, counted as it runs) "
             "timed on MKL's prepacked float32 kernels with the weights cold "
             "(distinct weights cycled through 64 MB), summed; 'ours optimised' runs Inductor's C++ GEMM template, "
             "'ours optimised, stock kernel' the template's micro-kernel as Inductor writes it (GCC then stores "
             "its accumulators at every k; `optimize_for_inference` declares it noexcept), 'ours optimised, MKL' "
             "the kernels it ran before the template (MKL's packed GEMM), in the same rounds"
             + ("; 'ours optimised, bf16' is `optimize_for_inference(torch.bfloat16)` (its weight bound at 2 bytes a "
                "weight; its GEMM bound and MKL floor are float32's)" if args.bf16 else "")
             + ("; 'ours exported' is the AR step as `export_policy(..., aot=True)` packages it for deployment: all "
                "10 denoising steps one AOTInductor graph (the in-process step calls a graph a denoising step), "
                "loaded as `cdp_runtime` loads it, on the same inputs (its weights as float32's)" if args.exported else "")
             + "; goals (issue 37): optimised <= 0.3x official, eager <= 0.8x at every L, optimised within 3x of "
             "the GEMM bound\n",
             "| threads | L | step | ms | / official | GFLOP | GEMM bound ms | / GEMM bound | weights MB | "
             "weight bound ms | / weight bound | MKL floor ms | / MKL floor |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for threads, L, rows, work, weights, floor, cube, gbps in results:
        for name, (med, lo, hi), official in rows:
            bound = work[name] / (cube * 1e9) * 1e3
            wbound = STEPS * weights[name] / (gbps * 1e9) * 1e3
            ratio = "" if name == "official" else f"{med / official[0]:.2f}x"
            lines.append(f"| {threads} | {L} | {name} | {med:.1f} ({lo:.1f}-{hi:.1f}) | {ratio} | "
                         f"{work[name] / 1e9:.2f} | {bound:.1f} | {med / bound:.1f}x | {weights[name] / 1e6:.1f} | "
                         f"{wbound:.1f} | {med / wbound:.1f}x | {floor[name]:.1f} | {med / floor[name]:.2f}x |")
    for t in args.threads:
        mine = [r for r in results if r[0] == t]
        lines.append(f"\n{t} thread{'s' if t > 1 else ''}: 1024-cube float32 matmul "
                     f"{statistics.median([r[6] for r in mine]):.0f} GFLOP/s, read bandwidth "
                     f"{statistics.median([r[7] for r in mine]):.1f} GB/s")
    if checks:
        lines.append("\nExported packages: " + "; ".join(checks))
    lines.append(plot(results, args))
    write(args.name, "\n".join(lines) + "\n")


def plot(results, args) -> str:
    """Ours / official against L, a panel per thread count, with the issue's goals: ratios from the same rounds
    are what the VM's drift leaves alone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.threads), figsize=(5 * len(args.threads), 3.6), squeeze=False)
    for ax, threads in zip(axes[0], args.threads):
        ratios = {}
        for t, L, rows, *_ in results:
            if t == threads:
                for name, (med, _, _), official in rows:
                    if name != "official":
                        ratios.setdefault(name, []).append((L, med / official[0]))
        for name, pts in ratios.items():
            ax.plot(*zip(*pts), "o-" if len(pts) > 1 else "*", label=name, markersize=5 if len(pts) > 1 else 10)
        for goal, label in ((0.8, "eager goal 0.8x"), (0.3, "optimised goal 0.3x")):
            ax.axhline(goal, ls=":", c="k", lw=1)
            ax.text(0.02, goal + 0.01, label, fontsize=7, transform=ax.get_yaxis_transform())  # inside, any L
        ax.set_xscale("log", base=2)
        ax.set_ylim(0, 1.1)
        ax.set_xlabel("history L")
        ax.set_ylabel("ours / official (same rounds)")
        ax.set_title(f"{threads} thread{'s' if threads > 1 else ''}")
        ax.legend(fontsize=7, loc="lower right")
    return save_fig(fig, args.name)


if __name__ == "__main__":
    main()
