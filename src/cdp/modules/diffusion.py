"""DDPM training noise and DDIM sampling over the causal action transformer.

``NoiseSchedule`` is a compact, exact equivalent of diffusers'
``DDPMScheduler.add_noise`` and ``DDIMScheduler.step`` (``squaredcos_cap_v2``
betas, ``eta = 0``, ``timestep_spacing="leading"``, ``set_alpha_to_one``):
``tests/test_diffusion.py`` checks it against diffusers to float precision.
We keep our own because the denoising loop runs at batch 1 on a CPU, where
diffusers' per-step bookkeeping (config lookups, output dataclasses, numpy
timesteps) costs about as much as one of our small layers, and because it
saves a heavy runtime dependency.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import logging
import math
import os
import subprocess
import sys
import time
import types
import warnings

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch._inductor.custom_graph_pass import CustomGraphPass

from torchrl.envs.utils import ExplorationType, exploration_type

from .transformer import CausalActionTransformer

__all__ = ["NoiseSchedule", "DiffusionSampler", "busy_core", "choose_threads", "initial_noise", "steady_ar_step"]

log = logging.getLogger(__name__)

_DETERMINISTIC = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN, ExplorationType.MEDIAN)


def initial_noise(shape, like: torch.Tensor, generator=None) -> torch.Tensor:
    """The noise the targets start from: N(0, I), or zeros in TorchRL's deterministic modes.

    DDIM with ``eta = 0`` is a deterministic map from the initial noise to
    the actions, so fixing the noise fixes the actions. Zero is the mean
    (and mode) of the prior, which is what TorchRL's ``DETERMINISTIC``,
    ``MODE`` and ``MEAN`` ask a stochastic policy for; unlike a seeded
    draw it needs no generator state, is the same on every device and
    batch size, and does not consume the global RNG. ``RANDOM`` (and no
    mode set, as in a collector) samples.

    Example:
        >>> import torch
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     initial_noise((1, 2), torch.ones(1)).abs().sum().item()
        0.0
    """
    if exploration_type() in _DETERMINISTIC:
        return torch.zeros(shape, device=like.device, dtype=like.dtype)
    return torch.randn(shape, device=like.device, dtype=like.dtype, generator=generator)


def _squaredcos_betas(n: int, max_beta: float = 0.999) -> torch.Tensor:
    def alpha_bar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return torch.tensor(
        [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)],
        dtype=torch.float32,
    )


class NoiseSchedule(nn.Module):
    """The cosine ("squaredcos_cap_v2") schedule with DDPM noising and DDIM steps.

    Example:
        >>> import torch
        >>> s = NoiseSchedule(num_train_timesteps=100, num_inference_steps=10)
        >>> s.timesteps.tolist()
        [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        >>> x0 = torch.zeros(1, 4, 2)
        >>> s.add_noise(x0, torch.ones_like(x0), torch.tensor([99])).abs().max() > 0.99
        tensor(True)
    """

    def __init__(self, num_train_timesteps: int = 100, num_inference_steps: int = 10,
                 prediction_type: str = "sample", clip_sample: bool = True):
        super().__init__()
        self.num_train_timesteps = num_train_timesteps
        self.prediction_type = prediction_type
        self.clip_sample = clip_sample
        alphas_cumprod = torch.cumprod(1.0 - _squaredcos_betas(num_train_timesteps), dim=0)
        self.register_buffer("alphas_cumprod", alphas_cumprod, persistent=False)
        step_ratio = num_train_timesteps // num_inference_steps
        timesteps = (torch.arange(num_inference_steps) * step_ratio).flip(0)
        self.register_buffer("timesteps", timesteps, persistent=False)
        # alpha_prev of each inference step; the last one steps to t = -1, alpha = 1.
        prev = timesteps - step_ratio
        alpha_prev = torch.where(prev >= 0, alphas_cumprod[prev.clamp(min=0)], torch.ones(()))
        self.register_buffer("alphas_prev", alpha_prev, persistent=False)

    def _apply(self, fn, recurse=True):
        # The alphas follow the module's device but stay float32 under ``.to(torch.bfloat16)``:
        # 1 - alpha at t = 0 is ~1e-4, below bfloat16's resolution near 1, and the DDIM step divides by it.
        return super()._apply(lambda t: t.to(fn(t).device), recurse)

    def add_noise(self, x0, noise, timestep):
        a = self.alphas_cumprod[timestep].view(-1, *([1] * (x0.dim() - 1))).to(x0.dtype)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def step(self, model_output, index: int, x):
        """One DDIM step (eta 0) from inference step ``index`` of ``timesteps``."""
        return self.step_between(model_output, self.alphas_cumprod[self.timesteps[index]], self.alphas_prev[index], x)

    def step_between(self, model_output, a_t, a_prev, x):
        """One DDIM step from cumulative alpha ``a_t`` to ``a_prev`` (0-d tensors).

        Tensors, not a step index, so a compiled denoising step serves every step.
        """
        dtype = x.dtype
        x, model_output = x.float(), model_output.float()  # in bfloat16, 1 - a_t rounds to 0 at t = 0
        if self.prediction_type == "sample":
            x0 = model_output
            eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()
        else:
            eps = model_output
            x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
        if self.clip_sample:
            x0 = x0.clamp(-1.0, 1.0)
        return (a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps).to(dtype)


def _cpu_has(torch_checks: tuple, flag: str) -> bool | None:
    """Whether one of torch's CPU checks says yes, or /proc/cpuinfo lists ``flag``; None where neither can tell."""
    checks = [getattr(torch.cpu, name, None) for name in torch_checks]
    if any(check is not None and check() for check in checks):
        return True
    try:
        with open("/proc/cpuinfo") as f:
            return f" {flag}" in f.read(1 << 16)
    except OSError:  # not Linux
        return None


# What a process's kernels may use can be set below what its CPU has: ``ATEN_CPU_CAPABILITY`` caps ATen's and
# Inductor's vector code (``torch.backends.cpu.get_cpu_capability()`` reports the result),
# ``ONEDNN_MAX_CPU_ISA`` oneDNN's, ``MKL_ENABLE_INSTRUCTIONS`` MKL's. With all three at AVX2 an AVX-512 CPU
# runs the kernels of an AVX2-only one (benchmarks/results/official_zen4_avx2.md); its bfloat16 is then
# emulated, whatever the CPU's flags say. oneDNN's levels, lowest first (its aliases at their rank):
_ONEDNN_ISAS = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI",
                "AVX512_CORE_BF16", "AVX10_1_512", "AVX10_1_512_AMX", "AVX10_1_512_AMX_FP16")
_ONEDNN_ALIASES = {"AVX512_CORE_FP16": "AVX10_1_512", "AVX512_CORE_AMX": "AVX10_1_512_AMX",
                   "AVX512_CORE_AMX_FP16": "AVX10_1_512_AMX_FP16"}
ISA_CAPS = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS")


def isa_caps() -> dict:
    """The environment variables set in this process that cap torch's CPU kernels below the CPU's ISA."""
    return {name: os.environ[name] for name in ISA_CAPS if os.environ.get(name)}


def _kernels_reach(aten: str, onednn: str) -> bool:
    """Whether this process's kernels may use ISA level ``aten`` (ATen's name: "AVX2", "AVX512") and oneDNN's
    ``onednn``; an unknown cap is taken as no cap."""
    capability = getattr(torch.backends.cpu, "get_cpu_capability", lambda: None)()
    levels = ("DEFAULT", "AVX2", "AVX512")
    if capability in levels and levels.index(capability) < levels.index(aten):
        return False
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "ALL").upper()
    cap = _ONEDNN_ALIASES.get(cap, cap)
    return cap not in _ONEDNN_ISAS or _ONEDNN_ISAS.index(cap) >= _ONEDNN_ISAS.index(onednn)


@functools.lru_cache(maxsize=None)  # the CPU does not change; /proc/cpuinfo is read once
def _bf16_units() -> tuple:
    """Whether the CPU has AVX-512 BF16 or AMX, and whether AVX-NE-CONVERT (None: cannot tell)."""
    return (_cpu_has(("_is_avx512_bf16_supported", "_is_amx_tile_supported"), "avx512_bf16"),
            _cpu_has((), "avx_ne_convert"))


@functools.lru_cache(maxsize=None)
def _fp16_units() -> bool | None:
    """Whether the CPU has AMX-FP16 or AVX-512 FP16 (Sapphire Rapids and later; None: cannot tell)."""
    return _cpu_has(("_is_amx_fp16_supported",), "avx512_fp16")


@functools.lru_cache(maxsize=None)  # a process's caps are read by torch once, when it starts
def _native_bf16() -> bool:
    """Whether the CPU computes bfloat16 natively, and this process's kernels may use it: AVX-512 BF16 or AMX
    (at ATen's AVX512 level), or AVX-NE-CONVERT (at AVX2). (oneDNN's own check,
    ``torch.ops.mkldnn._is_mkldnn_bf16_supported``, says yes for any AVX-512 CPU, where bfloat16 is emulated.)"""
    avx512, ne_convert = _bf16_units()
    if avx512 is None and ne_convert is None:  # what oneDNN says, or unknown (do not warn)
        check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
        return bool(check()) if check is not None else True
    return bool(avx512 and _kernels_reach("AVX512", "AVX512_CORE_BF16")
                or ne_convert and _kernels_reach("AVX2", "AVX2_VNNI_2"))


@functools.lru_cache(maxsize=None)
def _native_fp16() -> bool:
    """Whether the CPU computes float16 natively, and this process's kernels may use it: AMX-FP16 or AVX-512
    FP16; AVX-512 BF16 alone (Zen 4, Cooper Lake) converts float16 but multiplies it in float32."""
    found = _fp16_units()
    return True if found is None else found and _kernels_reach("AVX512", "AVX10_1_512")  # unknown: do not warn


def _no_native(dtype: str, units: str, on_cpu: bool) -> str:
    """For a warning: why ``dtype`` is emulated here: the CPU lacks ``units`` (``on_cpu`` False), or this
    process's kernels are capped below them."""
    caps = isa_caps()
    if on_cpu and caps:
        return (f"this CPU has native {dtype} but this process's kernels are capped below it "
                f"({', '.join(f'{k}={v}' for k, v in caps.items())}): its {dtype} is emulated")
    return f"this CPU has no native {dtype} (no {units})"


# Set while an optimised float32 step compiles on a CPU: its GEMMs then take Inductor's C++ template.
_PREFER_CPP_GEMM = contextvars.ContextVar("cdp_prefer_cpp_gemm", default=False)
_HOOKED = False
# Below this width (a GEMM's in or out features) a linear layer keeps MKL: at width 32 the template took
# 10 % off an AR step of 4 ms for 40 % more compile time, at 256 a third off a step of 100 ms.
CPP_GEMM_MIN_WIDTH = 64


def _prefer_cpp_gemm(choices):
    """Inductor's autotuning hook: while :data:`_PREFER_CPP_GEMM` is set, a GEMM that has C++ template
    choices keeps only those (only the ATen ones when it is narrower than :data:`CPP_GEMM_MIN_WIDTH`); one
    without (a product of activations) keeps what it has. Nothing is timed at the call.

    Why not let the autotuner time them: it times one GEMM over and over, its weights hot in cache, where
    MKL wins at a few rows; in the step every weight is read once per denoising step from memory (36 MB at
    the official size, more than the last-level cache), and there the template's prepacked, blocked weights
    stream 1.1-2.4x faster (``benchmarks/gemm_backends.py --in-graph``).
    """
    if not _PREFER_CPP_GEMM.get():
        return choices
    from torch._inductor.select_algorithm import ExternKernelCaller

    templates = [c for c in choices if not isinstance(c, ExternKernelCaller)]
    externs = [c for c in choices if isinstance(c, ExternKernelCaller)]
    if not (templates and externs):
        return choices
    try:
        width = min(int(choices[0].input_nodes[0].get_size()[-1]), int(choices[0].layout.size[-1]))  # K, N
    except (AttributeError, IndexError, TypeError):  # a shape Inductor describes otherwise: the template
        width = CPP_GEMM_MIN_WIDTH
    return templates if width >= CPP_GEMM_MIN_WIDTH else externs


def _hook_autotuning():
    global _HOOKED
    if not _HOOKED:
        try:
            from torch._inductor.select_algorithm import add_preprocessing_fn
        except ImportError:  # a torch without the hook: its autotuner times the choices itself
            log.warning("optimize_for_inference: this torch has no autotuning hook; float32 GEMM kernels are timed "
                        "at the call instead of taking Inductor's C++ template")
            return
        add_preprocessing_fn(_prefer_cpp_gemm)
        _HOOKED = True


# Inductor's C++ GEMM micro-kernel (``CppMicroGemmFP32Vec``: float32, and bfloat16 or float16 weights, on
# AVX2 and AVX-512) keeps its accumulators in an array its lambdas capture by reference. Compiled by GCC 12
# at -O3, with exceptions on (as Inductor builds), that array is kept in memory beside the registers and
# stored whole at every k: 24 512-bit stores beside the 24 FMAs of an 8 x 48 tile, so the kernel alone ran
# an 8-row GEMM (the AR step's) at 40 GFLOP/s instead of 105-113 on a Zen 4 core. Declared ``noexcept``
# (nothing in it throws), the stores go: in a compiled graph the GEMMs ran 1.3-2.4x faster
# (benchmarks/results/gemm_in_graph_zen4.md) and the official-size AR step 1.3-1.5x (official_zen4*.md),
# the same actions bit for bit. (Found in the disassembly; the signature is matched exactly, and a torch
# whose template differs is left as it is.)
_MICRO_GEMM_SIGNATURE = "    int64_t ldc\n) {"


class _MicroGemmKey(CustomGraphPass):
    """A post-grad pass that does nothing, for its ``uuid``: Inductor's FX graph cache keys a compile on its
    config and custom passes, not on the template text, so without it a graph compiled before the
    micro-kernel was declared noexcept would come back from the on-disk cache with the slow kernels."""

    def __call__(self, graph):
        return None

    def uuid(self):
        return "cdp: CppMicroGemmFP32Vec kernel noexcept, 1"


# Inductor's options for autotuned CPU GEMMs (what the C++ template needs besides frozen weights); the
# post-grad pass keys the cache on the micro-kernel patch (a pass of the user's own set there does not run
# on cdp's compiled step).
AUTOTUNE = dict(max_autotune=True, max_autotune_gemm_backends="CPP,ATEN", autotune_num_choices_displayed=0,
                max_autotune_report_choices_stats=False, post_grad_custom_post_pass=_MicroGemmKey())


@functools.lru_cache(maxsize=None)
def _micro_gemm_class():
    """Inductor's float32-vector micro-GEMM class, or None where this torch has none by that name."""
    try:
        import torch._inductor.select_algorithm  # noqa: F401  (cpp_micro_gemm alone imports in a cycle)
        from torch._inductor.codegen.cpp_micro_gemm import CppMicroGemmFP32Vec
    except ImportError:
        return None
    return CppMicroGemmFP32Vec if isinstance(getattr(CppMicroGemmFP32Vec, "TEMPLATE_KERNEL", None), str) else None


@functools.lru_cache(maxsize=None)
def _micro_gemm_texts(signature: str):
    """(class, stock template, noexcept template), or None where the signature is not found exactly once.
    Made once: ``sample`` enters :func:`cpp_gemm_template` at every AR step, where rebuilding took 14 us."""
    gemm = _micro_gemm_class()
    stock = gemm.TEMPLATE_KERNEL if gemm is not None else ""
    if stock.count(signature) != 1:  # another torch's template
        return None
    return gemm, stock, stock.replace(signature, signature[:-1] + "noexcept {")


@contextlib.contextmanager
def _noexcept_micro_gemm():
    """Inside the block, Inductor writes its C++ micro-GEMM kernel ``noexcept`` (see :data:`_MICRO_GEMM_SIGNATURE`)."""
    texts = _micro_gemm_texts(_MICRO_GEMM_SIGNATURE)
    if texts is None or texts[0].TEMPLATE_KERNEL is not texts[1]:  # not found, or patched already (nested)
        yield
        return
    gemm, stock, patched = texts
    gemm.TEMPLATE_KERNEL = patched
    try:
        yield
    finally:
        gemm.TEMPLATE_KERNEL = stock


@contextlib.contextmanager
def cpp_gemm_template(on: bool = True):
    """Compile, inside the block, a float32 CPU graph's GEMMs to Inductor's C++ template, untimed
    (:func:`_prefer_cpp_gemm`); the graph must be compiled with ``freezing=True`` and :data:`AUTOTUNE`.
    ``optimize_for_inference`` and ``export(aot=True)`` both compile their step this way. Whatever ``on``,
    the template's micro-kernel is written ``noexcept`` (with GCC the kernel runs 2.5x faster:
    :data:`_MICRO_GEMM_SIGNATURE`), for the bfloat16 step's autotuned template GEMMs too."""
    if on:
        _hook_autotuning()
    token = _PREFER_CPP_GEMM.set(on)
    try:
        with _noexcept_micro_gemm():
            yield
    finally:
        _PREFER_CPP_GEMM.reset(token)


def _identity_guards(entries):
    """Dynamo guards a frozen denoising step keeps: everything but the module's bookkeeping.

    Checking the module's hooks, attribute dicts and types cost 150 us a call
    (a tenth of a denoising step at batch 1). The identity guards stay: the
    weights are baked into the graph, so it is valid for these very tensors
    only, and another sampler of the same class must compile its own.
    """
    return [e.guard_type == "ID_MATCH" or not e.orig_guard.source.is_unspecialized_nn_module() for e in entries]


class DiffusionSampler(TensorDictModuleBase):
    """Denoises the M targets with the causal action transformer.

    As a ``TensorDictModule`` it reads the observation tokens and the actor's
    history state (all optional but the tokens: a missing history is an
    empty one) and writes the normalised targets to ``("cdp", "targets")``.
    The actor calls :meth:`sample` on plain tensors instead.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from cdp import CDPConfig
        >>> cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2)
        >>> sampler = DiffusionSampler(action_dim=3, config=cfg).eval()
        >>> td = TensorDict({("cdp", "obs_tokens"): torch.randn(5, 2, 32)}, batch_size=[5])
        >>> sampler(td)["cdp", "targets"].shape
        torch.Size([5, 6, 3])
    """

    in_keys = [("cdp", "obs_tokens"), ("cdp", "action_history"), ("cdp", "history_mask"),
               ("cdp", "chunk_obs"), ("cdp", "step")]
    out_keys = [("cdp", "targets")]

    def __init__(self, action_dim: int, config, transformer: CausalActionTransformer | None = None):
        super().__init__()
        self.config = config
        self.action_dim = action_dim
        self.transformer = CausalActionTransformer(action_dim, config) if transformer is None else transformer
        self.schedule = NoiseSchedule(config.num_train_timesteps, config.num_inference_steps,
                                      config.prediction_type, config.clip_sample)
        self._compiled = None
        self._autocast_dtype = None

    @property
    def compute_dtype(self) -> torch.dtype:
        """The dtype the denoising step computes in: the compiled step's autocast dtype, else the weights'."""
        if self._compiled is not None and self._autocast_dtype is not None:
            return self._autocast_dtype
        return self.transformer.action_in.weight.dtype

    def optimize_for_inference(self, dtype: torch.dtype | str | None = None, batch_sizes=(), n_tokens: int = 2,
                               threads: int | str | None = "auto") -> "DiffusionSampler":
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
        shape logs (``logging``, logger ``cdp.modules.diffusion``) what it
        compiles and how long it took, and a shape past the recompile limit
        warns that it runs eager (the count is this sampler's own: the
        graphs each shape needs, against ``torch._dynamo.config.recompile_limit``).
        """
        if not (dtype in (None, torch.float32, torch.bfloat16, torch.float16) or dtype == "auto"):
            raise ValueError("optimize_for_inference: dtype must be float32, bfloat16, float16 or 'auto', "
                             f"got {dtype!r}")
        if not (threads in (None, "auto") or (isinstance(threads, int) and not isinstance(threads, bool) and threads >= 1)):
            raise ValueError(f"optimize_for_inference: threads must be 'auto', None or a count >= 1, got {threads!r}")
        if dtype == "auto":
            return self._optimize_either(batch_sizes, n_tokens, threads)
        self.eval()
        # Dynamo keeps its graphs, and counts them against the recompile limit, per code object: with the
        # class's own ``_denoise`` every optimised sampler in a process shared 8 graphs, and the third or so
        # silently ran eager. A copy of the code object gives this sampler a cache (and a limit) of its own,
        # freed with it.
        method = type(self)._denoise
        own = types.FunctionType(method.__code__.replace(), method.__globals__, method.__name__)
        compiled = torch.compile(types.MethodType(own, self), dynamic=False,
                                 options={"guard_filter_fn": _identity_guards})
        device = self.schedule.alphas_cumprod.device.type  # a buffer: it moves with the module
        autocast = dtype in (torch.bfloat16, torch.float16)
        # Without native bfloat16 the step is slower than float32's whatever the kernel: autotuning there (every
        # GEMM's choices compiled and timed, minutes at the call) buys nothing, so its GEMMs stay on oneDNN.
        weights = self.transformer.action_in.weight.dtype
        low = dtype if autocast else weights if weights in (torch.bfloat16, torch.float16) else None
        low_precision = low is not None
        emulated = device == "cpu" and low_precision and not (_native_bf16() if low == torch.bfloat16
                                                              else _native_fp16())
        if emulated and dtype == torch.bfloat16:
            why = _no_native("bfloat16", "AVX-512 BF16, AMX or AVX-NE-CONVERT", any(_bf16_units()))
            warnings.warn(f"optimize_for_inference(torch.bfloat16): {why}, where bfloat16 GEMMs ran 1.5-10x slower "
                          "than float32's (benchmarks/results/gemm_backends.md), so they are not autotuned: float32 "
                          "(dtype=None) is faster here", stacklevel=2)
        elif emulated and dtype == torch.float16:
            why = _no_native("float16", "AMX-FP16 or AVX-512 FP16", bool(_fp16_units()))
            warnings.warn(f"optimize_for_inference(torch.float16): {why}, "
                          "so its GEMMs are not autotuned: float32 (dtype=None) is faster here", stacklevel=2)
        # On a CPU, Inductor's C++ wrapper calls the step's ~200 kernels from C++ instead of Python:
        # 10-16 % off a cached AR step at the official size on a Xeon, for ~40 % more compile time; none on a
        # Zen 4 with the noexcept kernel (one_graph.md).
        inductor = {"freezing": True, "cpp_wrapper": device == "cpu"}
        cpp_gemm = device == "cpu" and not low_precision  # float32: the template, untimed (_prefer_cpp_gemm)
        if device == "cpu" and not emulated:
            inductor.update(AUTOTUNE)  # settings() hooks the autotuner (cpp_gemm_template) where it is used
        if device == "cpu":
            if threads == "auto":
                self._compiled = None  # time the eager step
                threads = choose_threads(steady_ar_step(self, batch_sizes[0] if batch_sizes else 1,
                                                        use_cache=self.transformer.cache_exact, n_tokens=n_tokens))
            if threads is not None:
                torch.set_num_threads(int(threads))
        elif threads not in (None, "auto"):
            raise ValueError(f"optimize_for_inference: threads={threads!r} is for a CPU step; this one runs on {device}")

        @contextlib.contextmanager
        def settings():
            # Inductor reads its config while it compiles, which happens inside the first call of a shape;
            # ``torch.compile(options=...)`` does not reach that stage (freezing would silently stay off).
            # ``sample`` enters this once per call, not per denoising step: a patch costs 15-30 us.
            with cpp_gemm_template(cpp_gemm), torch._inductor.config.patch(**self._inductor), \
                    torch.autocast(device, dtype, enabled=autocast):
                yield

        self._inductor = inductor  # read at the first call of each shape, when Inductor compiles
        self._compiled = (compiled, settings)  # not a submodule: the state dict stays as it was
        self._autocast_dtype = dtype if autocast else None
        self._graphs = {}  # shape of a sample call -> the graphs it needs (Dynamo keeps them per code object)
        self._threads = torch.get_num_threads()  # Dynamo guards on it: the graphs below are valid at this count
        for batch in batch_sizes:  # the path CDPActor takes by default: cached when the cache is exact
            steady_ar_step(self, batch, use_cache=self.transformer.cache_exact, n_tokens=n_tokens)()
        return self

    _OPTIMISED = ("_compiled", "_inductor", "_autocast_dtype", "_graphs", "_threads")  # what optimize_for_inference sets

    def _optimize_either(self, batch_sizes, n_tokens: int, threads):
        """``optimize_for_inference(dtype="auto")``: float32, or bfloat16 where it is native and >= 10 % faster."""
        device = self.schedule.alphas_cumprod.device.type
        native = _native_bf16() if device == "cpu" else device == "cuda" and torch.cuda.is_bf16_supported()
        if not native:
            log.info("optimize_for_inference(dtype='auto'): float32, as this %s has no native bfloat16", device)
            return self.optimize_for_inference(None, batch_sizes, n_tokens, threads)
        batch = batch_sizes[0] if batch_sizes else 1
        optimised, runs = {}, {}
        for dtype in (None, torch.bfloat16):
            self.optimize_for_inference(dtype, batch_sizes or (batch,), n_tokens, threads)
            threads = None if threads == "auto" else threads  # chosen by the first call, kept by the second
            optimised[dtype] = {name: getattr(self, name) for name in self._OPTIMISED}
            runs[dtype] = steady_ar_step(self, batch, use_cache=self.transformer.cache_exact, n_tokens=n_tokens)
        times = {dtype: [] for dtype in optimised}
        sync = torch.cuda.synchronize if device == "cuda" else lambda: None
        for _ in range(5):  # interleaved, so that a drifting machine slows both alike
            for dtype, state in optimised.items():
                for name, value in state.items():
                    setattr(self, name, value)
                runs[dtype]()  # a warm-up after the other dtype's step (caches)
                sync()
                start = time.perf_counter()
                runs[dtype]()
                sync()  # a GPU's step has only been launched when the call returns
                times[dtype].append(time.perf_counter() - start)
        ms = {dtype: sorted(t)[len(t) // 2] * 1e3 for dtype, t in times.items()}
        chosen = torch.bfloat16 if ms[torch.bfloat16] <= ms[None] / 1.1 else None
        for name, value in optimised[chosen].items():
            setattr(self, name, value)
        log.info("optimize_for_inference(dtype='auto'): %s chosen; AR step at batch %d: float32 %.1f ms, "
                 "bfloat16 %.1f ms", "bfloat16" if chosen else "float32", batch, ms[None], ms[torch.bfloat16])
        return self

    def _note_shape(self, key, graphs: int):
        """Account for a compiled call's shape: the first of each is logged and timed, one past the limit warned.

        ``key`` is (batch, history, cached slots, torch threads): Dynamo guards on the process's thread count,
        so each count the sampler is called at compiles all of its shapes again.
        """
        if key in self._graphs:
            return None
        threads = key[3]
        if threads != self._threads and all(k[3] != threads for k in self._graphs):
            warnings.warn(f"optimize_for_inference: torch's thread count is {threads} now, and this sampler was "
                          f"compiled at {self._threads} (torch.set_num_threads since, e.g. by a TorchRL ParallelEnv "
                          "starting its workers): every shape compiles again at this count, toward the recompile "
                          "limit; call optimize_for_inference after starting it, or give it num_threads",
                          stacklevel=3)
        limit = torch._dynamo.config.recompile_limit
        used = sum(self._graphs.values())
        self._graphs[key] = graphs
        if used + graphs > limit:
            warnings.warn(f"optimize_for_inference: the sampling shape {key} (batch, history, cached slots, threads) "
                          f"needs {graphs} more graph(s), past Dynamo's recompile limit of {limit} for this sampler "
                          f"({used} used), so some or all of its steps run eager; call optimize_for_inference "
                          "again for the shapes you use, or raise torch._dynamo.config.recompile_limit", stacklevel=3)
            return None
        log.info("optimize_for_inference: compiling the denoising step for batch %d, history %d, %s cached "
                 "slots, %d thread(s) (%d graph(s))", *key, graphs)
        return time.perf_counter()

    def train(self, mode: bool = True):
        if mode:
            self._compiled = None  # its weights are frozen in: stale once training changes them
        return super().train(mode)

    def loss(self, targets, obs_tokens, history, history_mask, history_obs_tokens, step,
             generator=None):
        """Diffusion loss of one batch, all in normalised space.

        The history is perturbed with N(0, sigma^2) (the paper's Historical
        Actions Re-Denoising), the cyclic embedding gets a random offset per
        sample, the targets are noised at a random timestep.
        """
        cfg = self.config
        B = targets.shape[0]
        dev = targets.device
        noise_h = torch.randn(history.shape, device=dev, generator=generator)
        history = torch.where(history_mask[..., None], history + cfg.history_noise * noise_h, 0.0)
        offset = torch.randint(0, cfg.cyclic_period, (B,), device=dev, generator=generator)
        t = torch.randint(0, cfg.num_train_timesteps, (B,), device=dev, generator=generator)
        noise = torch.randn(targets.shape, device=dev, generator=generator)
        noisy = self.schedule.add_noise(targets, noise, t)
        pred, _ = self.transformer(noisy, t, obs_tokens, history, history_mask, history_obs_tokens,
                                   step, offset=offset)
        goal = targets if cfg.prediction_type == "sample" else noise
        return torch.nn.functional.mse_loss(pred, goal)

    @torch.no_grad()
    def sample(self, obs_tokens, history, history_mask, history_obs_tokens, step, noise=None,
               past_kv=None, generator=None):
        """K DDIM steps on the targets; returns ``(targets, kv)``.

        Uncached (``past_kv=None``): every step recomputes the whole history.
        Cached: ``past_kv`` (B, layers, 2, H, l, d) holds the K/V of the first
        ``l`` history slots; the remaining ``L - l`` slots are computed once,
        in the first step, alongside the targets (the paper's
        ``(L-l+M) x (L+M)`` mask), and every later step attends to the full
        cache. ``history_obs_tokens`` may then hold only the ``(L - l)/c``
        computed chunks. ``kv`` is the K/V of all L slots, for the next AR
        step (None when uncached), in the dtype the step computes in
        (:attr:`compute_dtype`): ``past_kv`` may come in any dtype and is
        cast once, not at every step. The targets' VACA memory K/V and the
        masks are computed once per call, not per step.

        Without ``noise``, the initial noise is drawn from N(0, I), or is zero
        under ``set_exploration_type(DETERMINISTIC)`` (see :func:`initial_noise`).
        """
        cfg = self.config
        B = obs_tokens.shape[0]
        L = history_mask.shape[1]
        if noise is None:
            noise = initial_noise((B, cfg.horizon, self.action_dim), obs_tokens, generator)
        x = noise
        kv = past_kv
        n_new = L if past_kv is None else L - past_kv.shape[-2]
        if n_new % cfg.chunk:
            raise ValueError(f"past_kv: the uncached history ({n_new} slots) must be whole chunks of {cfg.chunk}")
        denoise, settings = (self._denoise, contextlib.nullcontext) if self._compiled is None else self._compiled
        started = None
        if self._compiled is not None:  # a cached step with new history slots runs two graphs: the first, the rest
            started = self._note_shape((B, L, None if past_kv is None else past_kv.shape[-2],
                                        torch.get_num_threads()), 1 if past_kv is None or n_new == 0 else 2)
        net = self.transformer
        timesteps = self.schedule.timesteps
        a_t = self.schedule.alphas_cumprod[timesteps]
        a_prev = self.schedule.alphas_prev
        # memory[i]: each layer's target memory at denoising step i; one (layers, B, ...) tensor when the layers'
        # parts agree on its shape, so a compiled step checks one input, not one per layer.
        per_layer = net.target_memories(timesteps, obs_tokens)               # per layer (K, B, ...)
        if all(m.shape == per_layer[0].shape for m in per_layer):
            memory = torch.stack(per_layer, dim=1)                            # (K, layers, B, ...)
        else:
            memory = list(zip(*(m.unbind(0) for m in per_layer)))
        if past_kv is None:
            mask = net.attention_mask(history_mask, history, noise)
        else:
            first_mask = net.attention_mask(history_mask, history[:, L - n_new:], noise)
            mask = net.attention_mask(history_mask, history[:, :0], noise)
        n_obs = history_obs_tokens.shape[1]  # all L/c chunks, or (cached) only the newest n_new/c ones
        empty_hist = history[:, :0]
        empty_obs = history_obs_tokens[:, :0]
        with settings():
            for i in range(len(timesteps)):
                if past_kv is None:
                    x, _ = denoise(x, a_t[i], a_prev[i], obs_tokens, history, history_mask, history_obs_tokens,
                                   step, None, memory[i], mask, False)
                elif i == 0:
                    x, new = denoise(x, a_t[i], a_prev[i], obs_tokens, history[:, L - n_new:], history_mask,
                                     history_obs_tokens[:, n_obs - n_new // cfg.chunk:], step, past_kv, memory[i],
                                     first_mask, True)
                    # In the step's dtype from here on: later steps read the cache as they compute, with no cast.
                    kv = torch.cat([past_kv.to(new.dtype), new], dim=-2)      # (B, layers, 2, H, L, d)
                else:
                    x, _ = denoise(x, a_t[i], a_prev[i], obs_tokens, empty_hist, history_mask, empty_obs, step, kv,
                                   memory[i], mask, False)
        if started is not None:
            log.info("optimize_for_inference: compiled for batch %d in %.1f s", B, time.perf_counter() - started)
        if past_kv is None:
            kv = None
        return x, kv

    def _denoise(self, x, a_t, a_prev, obs_tokens, history, history_mask, history_obs_tokens, step, past_kv,
                 memory, mask, need_kv):
        """One denoising step: the transformer's prediction, then the DDIM update. The unit that gets compiled."""
        # No timestep: the targets' memory already carries it.
        pred, kv = self.transformer(x, None, obs_tokens, history, history_mask, history_obs_tokens, step,
                                    past_kv=past_kv, target_memory=memory, mask=mask, need_kv=need_kv)
        return self.schedule.step_between(pred, a_t, a_prev, x), kv

    def empty_history(self, batch: int, n_tokens: int, device=None, dtype=torch.float32):
        """The history of a fresh episode: nothing executed yet."""
        cfg = self.config
        return (
            torch.zeros(batch, cfg.history, self.action_dim, device=device, dtype=dtype),
            torch.zeros(batch, cfg.history, dtype=torch.bool, device=device),
            torch.zeros(batch, cfg.n_chunks, n_tokens, cfg.d_model, device=device, dtype=dtype),
            torch.zeros(batch, dtype=torch.long, device=device),
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs_tokens = tensordict.get(("cdp", "obs_tokens"))
        batch = obs_tokens.shape[:-2]
        flat = obs_tokens.reshape(-1, *obs_tokens.shape[-2:])
        B = flat.shape[0]
        defaults = self.empty_history(B, flat.shape[-2], flat.device, flat.dtype)
        state = []
        for key, default in zip(self.in_keys[1:], defaults):
            value = tensordict.get(key, None)
            state.append(default if value is None else value.reshape(B, *default.shape[1:]))
        history, mask, chunk_obs, step = state
        targets, _ = self.sample(flat, history, mask, chunk_obs, step)
        tensordict.set(self.out_keys[0], targets.reshape(*batch, *targets.shape[1:]))
        return tensordict


def usable_cores() -> int:
    """The cores this process may run on (taskset, a container's cpuset, a test worker's share), not the machine's."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextlib.contextmanager
def busy_core():
    """Another process busy on one core while inside: the load a robot computer is never without.

    A fresh interpreter spinning (nothing imported; it starts in ~20 ms), killed on exit.
    :func:`choose_threads` times the step under it; cdp's latency benchmarks
    use it for their "busy core" rows.

    Example:
        >>> with busy_core() as spinner:
        ...     spinner.poll() is None
        True
    """
    spinner = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdout.write('.'); sys.stdout.flush()\n"
                                "while True: pass"], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
    try:
        spinner.stdout.read(1)  # spinning from here on, not still starting
        yield spinner
    finally:
        spinner.kill()
        spinner.wait()
        spinner.stdout.close()


def choose_threads(run, tolerance: float = 0.1, rounds: int = 3, most: int | None = None,
                   load: bool = True) -> int:
    """The fewest torch threads within ``tolerance`` of the fastest for ``run`` (a callable: one AR step).

    Times ``run`` at 1, 2, 4, ... up to ``most`` (default: the cores this process
    may run on, :func:`usable_cores`, so that a second call can choose more
    threads than the first one set) threads, in interleaved rounds (the best of two calls a round, median over
    rounds), quiet and, with ``load``, with another process busy on one core
    (:func:`busy_core`), and ranks each count by the slower of the two: a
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
    most = usable_cores() if most is None else most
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
                        stack.enter_context(busy_core())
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


def steady_ar_step(sampler: DiffusionSampler, batch: int = 1, use_cache: bool = True, n_tokens: int = 2,
                   dtype: torch.dtype | None = None, seed: int = 0):
    """A callable that runs one AR step in steady state: what cdp's benchmarks time, for a harness of yours.

    Steady state is the AR step an actor runs mid-episode: a full history of
    ``L`` actions, the newest ``min(n_valid, L)`` of them not cached yet (the
    cached step computes them beside the targets), env step 1000, fixed
    noise; uncached (``use_cache=False``) recomputes all ``L`` at every
    denoising step. The inputs are drawn once from ``seed`` on the sampler's
    device, as :class:`~cdp.CDPActor` gives them: in ``dtype`` (default: the
    weights'), the cache in the step's compute dtype unless ``dtype`` is
    given; kept in ``run.inputs``. Each call runs
    ``sampler.sample`` (under ``no_grad``, as the actor does), compiled if
    the sampler was optimised, and returns its ``(targets, kv)``.

    Example:
        >>> import torch
        >>> from cdp import CDPConfig
        >>> cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2)
        >>> run = steady_ar_step(DiffusionSampler(action_dim=3, config=cfg).eval())
        >>> run()[0].shape, run.inputs["past"].shape
        (torch.Size([1, 6, 3]), torch.Size([1, 2, 2, 4, 4, 8]))
    """
    cfg, A, B = sampler.config, sampler.action_dim, batch
    L = cfg.history
    device = sampler.schedule.alphas_cumprod.device
    cache_dtype = sampler.compute_dtype if dtype is None else dtype
    dtype = sampler.transformer.action_in.weight.dtype if dtype is None else dtype
    g = torch.Generator().manual_seed(seed)

    def draw(*shape, dtype=dtype):
        return torch.randn(*shape, generator=g).to(device=device, dtype=dtype)

    inputs = dict(obs=draw(B, n_tokens, cfg.d_model), history=draw(B, L, A),
                  mask=torch.ones(B, L, dtype=torch.bool, device=device),
                  chunk_obs=draw(B, cfg.n_chunks, n_tokens, cfg.d_model),
                  step=torch.full((B,), 1000, dtype=torch.long, device=device), noise=draw(B, cfg.horizon, A),
                  past=draw(B, cfg.n_layers, 2, cfg.n_heads, L - min(cfg.n_valid, L), cfg.d_head, dtype=cache_dtype))

    def run():  # under no_grad (``sample``'s), as the actor, collectors and evaluate() call it: Dynamo
        x = inputs  # guards on the grad mode, and inference_mode would compile graphs the actor never reuses
        return sampler.sample(x["obs"], x["history"], x["mask"], x["chunk_obs"], x["step"], noise=x["noise"],
                              past_kv=x["past"] if use_cache else None)

    run.inputs = inputs
    return run
