"""Inductor's kernel choices for cdp's compiled CPU step, and the patches that make them fast.

Each patch reaches into torch internals, so each is written against one torch
version (:data:`PATCHES`) and checked before it is used: where a newer torch no
longer matches, :func:`stale_patches` says which patch, why, and what it costs,
and cdp compiles without it (the same actions, slower) and warns once a process.
``tests/test_inference.py`` fails on a torch where any patch no longer applies,
so a torch upgrade cannot drop one silently.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import logging
import warnings
from dataclasses import dataclass
from typing import Callable

import torch
from torch._inductor.custom_graph_pass import CustomGraphPass

__all__ = ["AUTOTUNE", "CPP_GEMM_MIN_WIDTH", "PATCHES", "cpp_gemm_template", "stale_patches", "warn_stale_patches"]

log = logging.getLogger(__name__)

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
    if not _HOOKED and _autotuning_hook() is None:
        from torch._inductor.select_algorithm import add_preprocessing_fn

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
        _hook_autotuning()  # a torch without the hook: its autotuner times the choices (stale_patches says so)
    token = _PREFER_CPP_GEMM.set(on)
    try:
        with _noexcept_micro_gemm():
            yield
    finally:
        _PREFER_CPP_GEMM.reset(token)


# --- which patches apply to this torch ------------------------------------------------------------------------


def _autotuning_hook():
    """None where Inductor has the autotuning hook :func:`_prefer_cpp_gemm` needs, else why not."""
    try:
        from torch._inductor.select_algorithm import add_preprocessing_fn  # noqa: F401
    except ImportError:
        return "torch._inductor.select_algorithm.add_preprocessing_fn is gone"
    return None


def _micro_gemm_signature():
    """None where the micro-kernel template holds :data:`_MICRO_GEMM_SIGNATURE` exactly once, else why not."""
    if _micro_gemm_class() is None:
        return "torch._inductor.codegen.cpp_micro_gemm.CppMicroGemmFP32Vec.TEMPLATE_KERNEL is gone"
    if _micro_gemm_texts(_MICRO_GEMM_SIGNATURE) is None:
        return "its TEMPLATE_KERNEL no longer holds the kernel's signature exactly once"
    return None


def _guard_entries():
    """None where Dynamo's guard filter takes entries with the fields ``compile._identity_guards`` reads."""
    try:
        from torch._guards import GuardSource  # noqa: F401
        from torch._dynamo.types import GuardFilterEntry
    except ImportError:
        return "torch._dynamo.types.GuardFilterEntry is gone"
    fields = set(getattr(GuardFilterEntry, "_fields", ()) or getattr(GuardFilterEntry, "__annotations__", {}))
    missing = {"guard_type", "orig_guard"} - fields
    return f"GuardFilterEntry has no {', '.join(sorted(missing))}" if missing else None


@dataclass(frozen=True)
class Patch:
    """One reach into torch internals: what it needs, the torch it was written against, what is lost without it."""

    name: str
    written_against: str
    check: Callable[[], str | None]  # None where it applies to this torch, else why not
    without: str


PATCHES = (
    Patch("autotuning hook", "2.13.0", _autotuning_hook,
          "float32 GEMMs are timed at the call instead of taking Inductor's C++ template (minutes more "
          "compiling, and MKL where it times faster alone, slower in the step)"),
    Patch("noexcept micro-GEMM", "2.13.0", _micro_gemm_signature,
          "the template's GEMMs keep GCC's accumulator stores (the official-size step ran 1.3-1.5x slower)"),
    Patch("identity guards", "2.13.0", _guard_entries,
          "Dynamo keeps every guard of the module (about 150 us more a denoising step at batch 1)"),
)


def stale_patches() -> dict:
    """name -> why it no longer applies, for each patch in :data:`PATCHES` that this torch no longer matches."""
    out = {}
    for patch in PATCHES:
        why = patch.check()
        if why is not None:
            out[patch.name] = (f"written against torch {patch.written_against}, and in torch {torch.__version__} "
                               f"{why}; without it {patch.without}")
    return out


@functools.lru_cache(maxsize=None)  # once a process
def warn_stale_patches() -> dict:
    """Warn, once a process, for each patch this torch no longer matches (cdp then compiles without it)."""
    stale = stale_patches()
    for name, why in stale.items():
        warnings.warn(f"cdp: the Inductor patch '{name}' does not apply: {why}. The compiled step gives the same "
                      "actions; pin torch to the version named for the speed", stacklevel=3)
    return stale
