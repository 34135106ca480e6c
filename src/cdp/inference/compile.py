"""Compiling the denoising step for sampling: what ``DiffusionSampler.optimize_for_inference`` does.

The step is compiled with its weights frozen in, kernels chosen for this CPU
(:mod:`cdp.inference.kernels`), at a thread count chosen by measurement
(:mod:`cdp.inference.threads`), and each compiled shape is counted against
Dynamo's recompile limit (:func:`note_shape`). The sampler keeps the result in
the attributes :data:`OPTIMISED` names; its ``sample`` runs the compiled step.
Nothing here imports the sampler's module: it is handed the sampler.
"""
from __future__ import annotations

import contextlib
import logging
import time
import types
import warnings

import torch

from . import cpu, harness, quant
from .kernels import AUTOTUNE, cpp_gemm_template, warn_stale_patches
from .threads import choose_threads

__all__ = ["OPTIMISED", "note_shape", "optimize", "optimize_either"]

log = logging.getLogger(__name__)


def _identity_guards(entries):
    """Dynamo guards a frozen denoising step keeps: everything but the module's bookkeeping.

    Checking the module's hooks, attribute dicts and types cost 150 us a call
    (a tenth of a denoising step at batch 1). The identity guards stay: the
    weights are baked into the graph, so it is valid for these very tensors
    only, and another sampler of the same class must compile its own.
    """
    return [e.guard_type == "ID_MATCH" or not e.orig_guard.source.is_unspecialized_nn_module() for e in entries]


class Int8Step:
    """What the int8 step is a method of: the sampler's transformer with int8 linear layers, and its schedule.

    Not a module, so that the sampler holding it keeps its state dict (float32) as it was.
    """

    def __init__(self, sampler):
        self.transformer = quant.quantize_int8(sampler.transformer)
        self.schedule = sampler.schedule


WEIGHTS = (None, "float32", "int8", "auto")


def optimize(sampler, dtype: torch.dtype | str | None = None, batch_sizes=(), n_tokens: int = 2,
             threads: int | str | None = "auto", weights: str | None = None):
    """Compile the denoising step for sampling, with the weights frozen in (Inductor ``freezing``).

    Freezing turns the weights into constants, so Inductor prepacks them
    for oneDNN/MKL and folds what depends on them alone; at batch 1 on a
    CPU that is what moves the latency (see ``benchmarks/results``).

    ``dtype=torch.bfloat16`` runs the compiled step in bfloat16 while the
    module, its state dict and every tensor in and out stay as they are:
    the step is traced under autocast, and freezing folds the weights'
    casts, so the graph holds bfloat16 weights. (A module already cast to
    bfloat16 takes the same path.)

    Kernels and threads are chosen on this machine, by measurement. In
    low precision on a CPU with native bfloat16 (AVX-512 BF16, AMX) every
    linear layer is autotuned at the call (Inductor's ``max_autotune``):
    each GEMM shape is timed on oneDNN and on Inductor's C++ GEMM template
    and the faster is compiled in (Inductor caches the timings on disk).
    At a few rows oneDNN's bfloat16 linear has a fixed cost of ~30 us a
    call, the template's AMX micro-kernel 4-15 us, so on an AMX CPU
    bfloat16 steps ran 1.5x faster than float32's; on an AVX-512 BF16
    EPYC (Zen 4, ``benchmarks/results/official_zen4.md``) 1.2-1.35x before
    the float32 micro-kernel fix below, 0.78-0.91x after it; on a CPU without
    (AVX2, or AVX-512 without BF16) bfloat16 ran slower whatever the
    kernel (``benchmarks/results/gemm_backends.md``), so there it warns and
    its GEMMs stay on oneDNN, untimed: autotuning took 4-8 minutes at the
    call for a one-layer test model on such a CPU. In float32 on a CPU
    every linear layer with a frozen weight, at least 64 wide, takes
    Inductor's C++ GEMM template, untimed: timed alone (weights hot in
    cache) MKL's packed kernel looks faster at a few rows, but inside the
    compiled step, where each weight comes from memory once per denoising
    step, the template's blocked, prepacked weights stream faster: the
    official-size AR step (36 MB of weights) ran 1.5x faster on 1 thread
    and 1.6x on 2 than with MKL on an AMD EPYC
    (``benchmarks/gemm_backends.py --in-graph`` measures both on yours),
    for ~60 % more compile time. Narrower layers keep MKL. The template's
    micro-kernel is compiled ``noexcept`` (:func:`cpp_gemm_template`): as
    Inductor writes it, GCC stores its accumulators at every step of k,
    and the official-size step ran 1.3-1.5x slower.
    ``dtype="auto"`` picks the precision by measurement too: where the
    device computes bfloat16 natively (AVX-512 BF16 or AMX; a CUDA GPU
    with bfloat16) it compiles the step in float32 and in bfloat16 at
    this call, times both (interleaved rounds, the first of
    ``batch_sizes``, default 1) and keeps bfloat16 only if its AR step
    is at least 10 % faster, since it changes the actions by up to ~3e-2
    (normalised); elsewhere it is float32, compiled once. The choice is
    logged and read back as :attr:`compute_dtype`. (Measured: bfloat16
    1.5x float32's speed on an AMX Xeon, 0.78-0.91x on a Zen 4 EPYC.)
    ``threads="auto"`` (the default, on a CPU) times the eager AR step at
    1, 2, 4, ... up to the usable cores' threads, quiet and with another
    process busy on one core (:func:`choose_threads`; a few seconds),
    before compiling (compiled kernels keep the thread count they were
    built for), and calls ``torch.set_num_threads`` with the fewest
    threads within 10 % of the fastest by the slower of the two: at
    batch 1 on 2 cores a second thread bought 0-10 % quiet, and made the
    step 3-8x slower whenever another process held a core
    (``benchmarks/results/deploy.md``). Torch's thread count
    is the process's: ``threads=None`` leaves it as it is, an ``int``
    sets it. The compiled graphs are valid at that count only: TorchRL's
    ``ParallelEnv`` sets this process's count when it starts its workers
    (cores minus workers, unless given ``num_threads``), and every graph
    then compiles again, toward the recompile limit (a warning says so at
    the first call at a new count); start it first, or give it
    ``num_threads=torch.get_num_threads()`` after this call. On a CPU the graph runs
    through Inductor's C++ wrapper (no Python between kernels). Each
    denoising step is one call of the compiled graph: all K steps in
    one graph gave 0-6 % more for 3-6x the compile time on an AMX Xeon,
    and 19 % for 4.4x (394 s) on a Zen 4 with the noexcept kernel
    (``benchmarks/results/one_graph.md``); :meth:`CausalDiffusionPolicy.export`
    compiles that one graph.

    The first call of each new input shape compiles (tens of seconds to
    two minutes at the official size); every batch size is a shape of
    its own, and past Dynamo's recompile limit (8 graphs for this
    sampler) a call runs eager again. Only :meth:`sample` uses the
    compiled step (``loss`` stays eager); ``train()`` drops it, and new
    weights need a new call.

    ``batch_sizes`` compiles at this call, for each batch size, the
    graphs an AR step runs (cached: the first denoising step with the
    new history and the later ones; uncached when the mask's cache is
    not exact, as the actor then runs), on inputs shaped as :class:`~cdp.CDPActor`
    gives them (``n_tokens`` observation tokens). Every first call of a
    shape logs (``logging``, logger ``cdp.inference``) what it
    compiles and how long it took, and a shape past the recompile limit
    warns that it runs eager (the count is this sampler's own: the
    graphs each shape needs, against ``torch._dynamo.config.recompile_limit``).
    A second call with the same dtype and threads on unchanged weights keeps
    every graph made so far and compiles only the new batch sizes
    (``threads="auto"`` keeps the count the first call chose); after new
    weights (``load_state_dict``, an optimiser step) or other settings, the
    batch sizes compiled so far compile again with the new ones, since the
    frozen graphs hold the old weights. The inputs a compiled step gets are
    copied to one layout (no grad, fresh strides) first: Dynamo guards on
    both, and an actor called outside ``no_grad`` would otherwise compile
    again, silently, at its first step.
    """
    if not (dtype in (None, torch.float32, torch.bfloat16, torch.float16) or dtype == "auto"):
        raise ValueError("optimize_for_inference: dtype must be float32, bfloat16, float16 or 'auto', "
                         f"got {dtype!r}")
    if not (threads in (None, "auto") or (isinstance(threads, int) and not isinstance(threads, bool) and threads >= 1)):
        raise ValueError(f"optimize_for_inference: threads must be 'auto', None or a count >= 1, got {threads!r}")
    if weights not in WEIGHTS:
        raise ValueError(f"optimize_for_inference: weights must be 'float32', 'int8' or 'auto', got {weights!r}")
    weights = None if weights == "float32" else weights
    if weights is not None and dtype not in (None, torch.float32):
        raise ValueError(f"optimize_for_inference: weights={weights!r} computes its products in int8 and the rest "
                         f"in float32; it does not combine with dtype={dtype!r}")
    if weights == "int8":
        quant.check_int8(sampler.schedule.alphas_cumprod.device)
    elif weights == "auto":
        try:
            quant.check_int8(sampler.schedule.alphas_cumprod.device)
        except ValueError as why:  # no exact int8 product here: float32, said in the log
            log.info("optimize_for_inference(weights='auto'): float32, as %s", str(why).removeprefix("weights='int8': "))
            weights = None
        else:
            return optimize_int8_either(sampler, batch_sizes, n_tokens, threads)
    if dtype == "auto":
        return optimize_either(sampler, batch_sizes, n_tokens, threads)
    sampler.eval()
    batch_sizes = tuple(batch_sizes)
    if sampler._compiled is not None:
        kept = _extend(sampler, dtype, batch_sizes, n_tokens, threads, weights)
        if kept is not None:
            return kept
        # Settings or weights changed: the earlier call's batch sizes compile again, with the new ones.
        earlier = sorted({key[0] for key in sampler._graphs} - set(batch_sizes))
        if earlier:
            log.info("optimize_for_inference: compiling batch size(s) %s again (compiled by an earlier call, "
                     "whose graphs the new settings or weights replace)", earlier)
        batch_sizes = batch_sizes + tuple(earlier)
    stale = warn_stale_patches()  # a newer torch than the patches were written for: each one that no longer fits
    # Dynamo keeps its graphs, and counts them against the recompile limit, per code object: with the
    # class's own ``_denoise`` every optimised sampler in a process shared 8 graphs, and the third or so
    # silently ran eager. A copy of the code object gives this sampler a cache (and a limit) of its own,
    # freed with it.
    method = type(sampler)._denoise
    own = types.FunctionType(method.__code__.replace(), method.__globals__, method.__name__)
    guards = {} if "identity guards" in stale else {"guard_filter_fn": _identity_guards}
    int8 = Int8Step(sampler) if weights == "int8" else None  # the step reads its transformer and schedule only
    compiled = torch.compile(types.MethodType(own, int8 or sampler), dynamic=False, options=guards)
    device = sampler.schedule.alphas_cumprod.device.type  # a buffer: it moves with the module
    autocast = dtype in (torch.bfloat16, torch.float16)
    # Without native bfloat16 the step is slower than float32's whatever the kernel: autotuning there (every
    # GEMM's choices compiled and timed, minutes at the call) buys nothing, so its GEMMs stay on oneDNN.
    weights = sampler.transformer.action_in.weight.dtype
    low = dtype if autocast else weights if weights in (torch.bfloat16, torch.float16) else None
    low_precision = low is not None
    emulated = device == "cpu" and low_precision and not (cpu.native_bf16() if low == torch.bfloat16
                                                          else cpu.native_fp16())
    if emulated and dtype == torch.bfloat16:
        why = cpu.no_native("bfloat16", "AVX-512 BF16, AMX or AVX-NE-CONVERT", any(cpu.bf16_units()))
        warnings.warn(f"optimize_for_inference(torch.bfloat16): {why}, where bfloat16 GEMMs ran 1.5-10x slower "
                      "than float32's (benchmarks/results/gemm_backends.md), so they are not autotuned: float32 "
                      "(dtype=None) is faster here", stacklevel=3)
    elif emulated and dtype == torch.float16:
        why = cpu.no_native("float16", "AMX-FP16 or AVX-512 FP16", bool(cpu.fp16_units()))
        warnings.warn(f"optimize_for_inference(torch.float16): {why}, "
                      "so its GEMMs are not autotuned: float32 (dtype=None) is faster here", stacklevel=3)
    # On a CPU, Inductor's C++ wrapper calls the step's ~200 kernels from C++ instead of Python:
    # 10-16 % off a cached AR step at the official size on a Xeon, for ~40 % more compile time; none on a
    # Zen 4 with the noexcept kernel (one_graph.md).
    inductor = {"freezing": True, "cpp_wrapper": device == "cpu"}
    cpp_gemm = device == "cpu" and not low_precision  # float32: the template, untimed (_prefer_cpp_gemm)
    if device == "cpu" and not emulated:
        inductor.update(AUTOTUNE)  # settings() hooks the autotuner (cpp_gemm_template) where it is used
    if device == "cpu":
        if threads == "auto":
            sampler._compiled = None  # time the eager step
            threads = choose_threads(harness.steady_ar_step(sampler, batch_sizes[0] if batch_sizes else 1,
                                                            use_cache=sampler.transformer.cache_exact,
                                                            n_tokens=n_tokens))
        if threads is not None:
            torch.set_num_threads(int(threads))
    elif threads not in (None, "auto"):
        raise ValueError(f"optimize_for_inference: threads={threads!r} is for a CPU step; this one runs on {device}")

    @contextlib.contextmanager
    def settings():
        # Inductor reads its config while it compiles, which happens inside the first call of a shape;
        # ``torch.compile(options=...)`` does not reach that stage (freezing would silently stay off).
        # ``sample`` enters this once per call, not per denoising step: a patch costs 15-30 us.
        with cpp_gemm_template(cpp_gemm), torch._inductor.config.patch(**sampler._inductor), \
                torch.autocast(device, dtype, enabled=autocast):
            yield

    sampler._inductor = inductor  # read at the first call of each shape, when Inductor compiles
    sampler._compiled = (compiled, settings)  # not a submodule: the state dict stays as it was
    sampler._autocast_dtype = dtype if autocast else None
    sampler._int8 = int8
    sampler._graphs = {}  # shape of a sample call -> the graphs it needs (Dynamo keeps them per code object)
    sampler._threads = torch.get_num_threads()  # Dynamo guards on it: the graphs below are valid at this count
    sampler._frozen = _fingerprint(sampler)  # the weights the graphs hold (a later call compares)
    for batch in batch_sizes:  # the path CDPActor takes by default: cached when the cache is exact
        harness.steady_ar_step(sampler, batch, use_cache=sampler.transformer.cache_exact, n_tokens=n_tokens)()
    return sampler


OPTIMISED = ("_compiled", "_inductor", "_autocast_dtype", "_int8", "_graphs", "_threads", "_frozen")  # by optimize()


def _fingerprint(sampler):
    """Which tensors, at which in-place version, a frozen step was compiled from: loading a state dict or an
    optimiser step bumps ``_version``, moving the module changes the storage."""
    return tuple((id(t), t.data_ptr(), t._version) for t in sampler.state_dict(keep_vars=True).values())


def _extend(sampler, dtype, batch_sizes, n_tokens: int, threads, weights):
    """A second call on an optimised sampler with its dtype, threads and weights: keep its graphs, add shapes.

    Recompiling would throw away every graph the first call made (a new compiled function has an empty
    Dynamo cache), and a shape compiled lazily then stalls its first step again. Returns None (compile anew)
    when the settings differ or the weights changed since (frozen weights would be stale).
    """
    autocast = dtype in (torch.bfloat16, torch.float16)
    if threads == "auto":
        threads = sampler._threads  # chosen by the first call: its graphs are valid at that count
    elif threads is None:
        threads = torch.get_num_threads()
    if ((dtype if autocast else None) != sampler._autocast_dtype or int(threads) != sampler._threads
            or (weights == "int8") != (sampler._int8 is not None)
            or getattr(sampler, "_frozen", None) != _fingerprint(sampler)):
        return None
    torch.set_num_threads(sampler._threads)
    compiled = sorted({key[0] for key in sampler._graphs})
    new = [b for b in dict.fromkeys(batch_sizes) if b not in compiled]
    log.info("optimize_for_inference: already optimised at %d thread(s) with these weights; batch size(s) %s "
             "kept, %s compiled now", sampler._threads, compiled or "none", new or "none")
    for batch in new:
        harness.steady_ar_step(sampler, batch, use_cache=sampler.transformer.cache_exact, n_tokens=n_tokens)()
    return sampler


def optimize_either(sampler, batch_sizes, n_tokens: int, threads):
    """``optimize_for_inference(dtype="auto")``: float32, or bfloat16 where it is native and >= 10 % faster."""
    device = sampler.schedule.alphas_cumprod.device.type
    native = cpu.native_bf16() if device == "cpu" else device == "cuda" and torch.cuda.is_bf16_supported()
    if not native:
        log.info("optimize_for_inference(dtype='auto'): float32, as this %s has no native bfloat16", device)
        return optimize(sampler, None, batch_sizes, n_tokens, threads)
    batch = batch_sizes[0] if batch_sizes else 1
    optimised, runs = {}, {}
    for dtype in (None, torch.bfloat16):
        optimize(sampler, dtype, batch_sizes or (batch,), n_tokens, threads)
        threads = None if threads == "auto" else threads  # chosen by the first call, kept by the second
        optimised[dtype] = {name: getattr(sampler, name) for name in OPTIMISED}
        runs[dtype] = harness.steady_ar_step(sampler, batch, use_cache=sampler.transformer.cache_exact,
                                             n_tokens=n_tokens)
    ms = _interleaved(sampler, optimised, runs)
    chosen = torch.bfloat16 if ms[torch.bfloat16] <= ms[None] / 1.1 else None
    for name, value in optimised[chosen].items():
        setattr(sampler, name, value)
    log.info("optimize_for_inference(dtype='auto'): %s chosen; AR step at batch %d: float32 %.1f ms, "
             "bfloat16 %.1f ms", "bfloat16" if chosen else "float32", batch, ms[None], ms[torch.bfloat16])
    return sampler


def optimize_int8_either(sampler, batch_sizes, n_tokens: int, threads):
    """``optimize_for_inference(weights="auto")``: int8 layers only where their AR step is >= 10 % faster here."""
    batch = batch_sizes[0] if batch_sizes else 1
    optimised, runs = {}, {}
    for weights in (None, "int8"):
        optimize(sampler, None, batch_sizes or (batch,), n_tokens, threads, weights)
        threads = None if threads == "auto" else threads  # chosen by the first call, kept by the second
        optimised[weights] = {name: getattr(sampler, name) for name in OPTIMISED}
        runs[weights] = harness.steady_ar_step(sampler, batch, use_cache=sampler.transformer.cache_exact,
                                               n_tokens=n_tokens)
    ms = _interleaved(sampler, optimised, runs)
    chosen = "int8" if ms["int8"] <= ms[None] / 1.1 else None
    for name, value in optimised[chosen].items():
        setattr(sampler, name, value)
    log.info("optimize_for_inference(weights='auto'): %s chosen; AR step at batch %d: float32 %.1f ms, "
             "int8 %.1f ms", chosen or "float32", batch, ms[None], ms["int8"])
    return sampler


def _interleaved(sampler, optimised: dict, runs: dict) -> dict:
    """Median ms of each optimised state's AR step, timed in interleaved rounds (a drifting machine slows all)."""
    device = sampler.schedule.alphas_cumprod.device.type
    times = {key: [] for key in optimised}
    sync = torch.cuda.synchronize if device == "cuda" else lambda: None
    for _ in range(5):
        for key, state in optimised.items():
            for name, value in state.items():
                setattr(sampler, name, value)
            runs[key]()  # a warm-up after the other's step (caches)
            sync()
            start = time.perf_counter()
            runs[key]()
            sync()  # a GPU's step has only been launched when the call returns
            times[key].append(time.perf_counter() - start)
    return {key: sorted(t)[len(t) // 2] * 1e3 for key, t in times.items()}


def note_shape(sampler, key, graphs: int):
    """Account for a compiled call's shape: the first of each is logged and timed, one past the limit warned.

    ``key`` is (batch, history, cached slots, torch threads): Dynamo guards on the process's thread count,
    so each count the sampler is called at compiles all of its shapes again.
    """
    if key in sampler._graphs:
        return None
    threads = key[3]
    if threads != sampler._threads and all(k[3] != threads for k in sampler._graphs):
        warnings.warn(f"optimize_for_inference: torch's thread count is {threads} now, and this sampler was "
                      f"compiled at {sampler._threads} (torch.set_num_threads since, e.g. by a TorchRL ParallelEnv "
                      "starting its workers): every shape compiles again at this count, toward the recompile "
                      "limit; call optimize_for_inference after starting it, or give it num_threads",
                      stacklevel=3)
    limit = torch._dynamo.config.recompile_limit
    used = sum(sampler._graphs.values())
    sampler._graphs[key] = graphs
    if used + graphs > limit:
        warnings.warn(f"optimize_for_inference: the sampling shape {key} (batch, history, cached slots, threads) "
                      f"needs {graphs} more graph(s), past Dynamo's recompile limit of {limit} for this sampler "
                      f"({used} used), so some or all of its steps run eager; call optimize_for_inference "
                      "again for the shapes you use, or raise torch._dynamo.config.recompile_limit", stacklevel=3)
        return None
    log.info("optimize_for_inference: compiling the denoising step for batch %d, history %d, %s cached "
             "slots, %d thread(s) (%d graph(s))", *key, graphs)
    return time.perf_counter()