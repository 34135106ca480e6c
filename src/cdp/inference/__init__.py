"""The machinery behind ``optimize_for_inference``: the CPU's features, Inductor's kernels, threads, compiling.

- :mod:`cdp.inference.cpu`: what this CPU computes natively, and what this
  process's kernels may use of it (:func:`isa_caps`, :func:`usable_cores`).
- :mod:`cdp.inference.kernels`: Inductor's kernel choices for the compiled CPU
  step and the patches that make them fast, each checked against the torch it
  was written for (:func:`stale_patches`).
- :mod:`cdp.inference.threads`: :func:`choose_threads`, quiet and with a core busy.
- :mod:`cdp.inference.compile`: compiling the denoising step, its guards and its
  recompile bookkeeping; ``DiffusionSampler.optimize_for_inference`` hands off here.
- :mod:`cdp.inference.quant`: :class:`Int8Linear` (int8 weights and activations,
  int32 products) and :func:`quantize_int8`, what ``weights="int8"`` runs.
- :mod:`cdp.inference.harness`: :func:`steady_ar_step` and :func:`busy_core`, what
  cdp's own benchmarks time with, for a harness of yours.

Nothing in this package imports the model: it is handed a sampler.
"""
from .cpu import isa_caps, usable_cores
from .harness import busy_core, steady_ar_step
from .kernels import AUTOTUNE, PATCHES, cpp_gemm_template, stale_patches
from .quant import Int8Linear, quantize_int8
from .threads import choose_threads

__all__ = ["AUTOTUNE", "Int8Linear", "PATCHES", "busy_core", "choose_threads", "cpp_gemm_template", "isa_caps",
           "quantize_int8",
           "stale_patches", "steady_ar_step", "usable_cores"]
