"""What this CPU computes natively, and what this process's kernels may use of it.

Read once a process: the CPU does not change, and torch reads its kernel caps
(``ATEN_CPU_CAPABILITY`` and the like) when it starts. :mod:`cdp.inference.compile`
asks these before it chooses a precision or a kernel; benchmark headers and
``cdp eval``'s ``ran`` record print :func:`isa_caps`.
"""
from __future__ import annotations

import functools
import os

import torch

__all__ = ["ISA_CAPS", "isa_caps", "kernels_reach", "bf16_units", "fp16_units", "native_bf16", "native_fp16",
           "no_native", "usable_cores"]


def usable_cores() -> int:
    """The cores this process may run on (taskset, a container's cpuset, a test worker's share), not the machine's."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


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


def kernels_reach(aten: str, onednn: str) -> bool:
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
def bf16_units() -> tuple:
    """Whether the CPU has AVX-512 BF16 or AMX, and whether AVX-NE-CONVERT (None: cannot tell)."""
    return (_cpu_has(("_is_avx512_bf16_supported", "_is_amx_tile_supported"), "avx512_bf16"),
            _cpu_has((), "avx_ne_convert"))


@functools.lru_cache(maxsize=None)
def fp16_units() -> bool | None:
    """Whether the CPU has AMX-FP16 or AVX-512 FP16 (Sapphire Rapids and later; None: cannot tell)."""
    return _cpu_has(("_is_amx_fp16_supported",), "avx512_fp16")


@functools.lru_cache(maxsize=None)  # a process's caps are read by torch once, when it starts
def native_bf16() -> bool:
    """Whether the CPU computes bfloat16 natively, and this process's kernels may use it: AVX-512 BF16 or AMX
    (at ATen's AVX512 level), or AVX-NE-CONVERT (at AVX2). (oneDNN's own check,
    ``torch.ops.mkldnn._is_mkldnn_bf16_supported``, says yes for any AVX-512 CPU, where bfloat16 is emulated.)"""
    avx512, ne_convert = bf16_units()
    if avx512 is None and ne_convert is None:  # what oneDNN says, or unknown (do not warn)
        check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
        return bool(check()) if check is not None else True
    return bool(avx512 and kernels_reach("AVX512", "AVX512_CORE_BF16")
                or ne_convert and kernels_reach("AVX2", "AVX2_VNNI_2"))


@functools.lru_cache(maxsize=None)
def native_fp16() -> bool:
    """Whether the CPU computes float16 natively, and this process's kernels may use it: AMX-FP16 or AVX-512
    FP16; AVX-512 BF16 alone (Zen 4, Cooper Lake) converts float16 but multiplies it in float32."""
    found = fp16_units()
    return True if found is None else found and kernels_reach("AVX512", "AVX10_1_512")  # unknown: do not warn


def no_native(dtype: str, units: str, on_cpu: bool) -> str:
    """For a warning: why ``dtype`` is emulated here: the CPU lacks ``units`` (``on_cpu`` False), or this
    process's kernels are capped below them."""
    caps = isa_caps()
    if on_cpu and caps:
        return (f"this CPU has native {dtype} but this process's kernels are capped below it "
                f"({', '.join(f'{k}={v}' for k, v in caps.items())}): its {dtype} is emulated")
    return f"this CPU has no native {dtype} (no {units})"
