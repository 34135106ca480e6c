"""int8 linear layers for the deployed AR step: ``optimize_for_inference(weights="int8")`` and ``export(weights=)``.

At batch 1 a denoising step reads every weight once and does little with
it, so its latency is the weights' bytes and the float32 FMA rate
(``benchmarks/results/int8.md``). :class:`Int8Linear` stores a linear
layer's weight as int8, one float32 scale per output channel (absmax / 127),
and quantises its input per row at each call (dynamic, absmax / 127), so
that the product runs on int8 units (``torch._int_mm``: int32 sums, VNNI
on x86) and comes back to float32 through the two scales: W8A8. Bias,
LayerNorm, attention and the K/V cache stay float32.

Why not weight-only int8 (float32 activations): measured on an AMD EPYC
(AVX-512 VNNI, 2026-12-24) in the compiled official-size step,
``F.linear(x, w_int8.to(x.dtype)) * scale`` is constant-folded by Inductor's
freezing back into float32 weights (no int8 in the generated code: 1.04x
float32's time), torchao's ``Int8WeightOnlyConfig`` the same (1.04x), and
``torch._weight_int8pack_mm``, the op that keeps int8, ran 20x slower than
float32 on float32 inputs. W8A8 ran 0.46x float32's time with ours, 0.65x with torchao 0.18's
``Int8DynamicActivationInt8WeightConfig``, whose actions were also 3x
further from float32's (max 0.115 against 0.041, normalised, over one AR
step of random official-size weights). Ours is 40 lines with no
dependency, and its reference is the three lines of :meth:`Int8Linear.reference`.
"""
from __future__ import annotations

import copy
import functools

import torch
from torch import nn

from ..runtime import int8_probe, int8_wrong

__all__ = ["Int8Linear", "MIN_WIDTH", "check_int8", "quantize_int8"]

MIN_WIDTH = 64  # narrower layers (the action embedding and head, A -> D -> A) stay float32: no bytes to save


def _absmax_scale(x, dim):
    return x.abs().amax(dim, keepdim=True).clamp_min(1e-12) / 127           # 127: symmetric, -128 unused


class Int8Linear(nn.Module):
    """A linear layer with int8 weights (per output channel) and int8 activations (per row, at each call).

    ``y = (q(x) @ W_q^T) * (s_x * s_w) + b``: the int8 product sums in int32,
    exactly (below 2**31), and is rescaled in float32. Holds buffers only;
    made from a trained ``nn.Linear`` by :meth:`from_linear`.

    Example:
        >>> import torch
        >>> torch.manual_seed(0) and None
        >>> linear = torch.nn.Linear(64, 32)
        >>> q = Int8Linear.from_linear(linear)
        >>> x = torch.randn(5, 64)
        >>> q.weight.dtype, q.weight.shape, bool((q(x) - linear(x)).abs().max() < 0.02)
        (torch.int8, torch.Size([64, 32]), True)
        >>> torch.equal(q(x), q.reference(x))
        True
    """

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        # (in, out): torch._int_mm's right operand, row-major, as the CPU kernel reads it
        self.register_buffer("weight", torch.zeros(in_features, out_features, dtype=torch.int8))
        self.register_buffer("scale", torch.ones(out_features))
        self.register_buffer("bias", torch.zeros(out_features))

    @classmethod
    def from_linear(cls, linear: nn.Linear) -> "Int8Linear":
        w = linear.weight.detach().float()                                    # (out, in)
        scale = _absmax_scale(w, 1)                                           # (out, 1)
        q = cls(linear.in_features, linear.out_features).to(w.device)
        q.weight.copy_(torch.round(w / scale).clamp(-127, 127).t())          # (in, out)
        q.scale.copy_(scale[:, 0])
        if linear.bias is not None:
            q.bias.copy_(linear.bias.detach())
        return q

    def quantize_input(self, x):
        """``x`` (M, in) as int8 rows and their scales: (M, in) int8, (M, 1) float32."""
        scale = _absmax_scale(x, 1)                                           # (M, 1)
        return torch.round(x / scale).clamp(-127, 127).to(torch.int8), scale

    def forward(self, x):
        lead = x.shape[:-1]
        xq, sx = self.quantize_input(x.reshape(-1, self.in_features))        # (M, in), (M, 1)
        y = torch._int_mm(xq, self.weight)                                    # (M, out) int32
        return (y.to(x.dtype) * (sx * self.scale) + self.bias).view(*lead, self.out_features)

    def reference(self, x):
        """The same layer unfused: dequantise both operands, then a float64 matmul (exact for int8 sums)."""
        xq, sx = self.quantize_input(x.reshape(-1, self.in_features))
        y = (xq.double() @ self.weight.double()).to(x.dtype)                  # (M, out)
        return (y * (sx * self.scale) + self.bias).view(*x.shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, int8 weights and activations"


def check_int8(device) -> None:
    """Refuse, in one line, a device where the int8 product is missing or not exact (eager or compiled)."""
    device = torch.device(device)
    if device.type != "cpu":
        raise ValueError(f"weights='int8': int8 layers are for CPU deployment, and this policy is on {device}; "
                         "on a GPU use dtype=torch.bfloat16")
    why = int8_wrong() or _compiled_int8_wrong()
    if why:
        raise ValueError(f"weights='int8': {why}; use float32 (weights='auto' chooses it)")


@functools.lru_cache(maxsize=None)
def _compiled_int8_wrong() -> str | None:
    """Why Inductor's int8 matmul is not exact in this process, or None (compiled once: a few seconds).

    With torch's kernels capped at AVX2 (``ATEN_CPU_CAPABILITY=avx2``) on an AVX-512 VNNI EPYC, eager
    ``_int_mm`` was exact and the compiled one returned NaN (torch 2.13).
    """
    from torch._inductor import config

    from .kernels import AUTOTUNE, cpp_gemm_template

    a, b = int8_probe()
    step = torch.compile(lambda x, w: torch._int_mm(x, w).float() * 0.5, dynamic=False)
    try:
        with cpp_gemm_template(True), config.patch(freezing=True, **AUTOTUNE):  # as the step compiles
            got = step(a, b)
    except Exception as error:  # noqa: BLE001  (any compiler failure means: not here)
        return f"Inductor cannot compile this torch's int8 matmul here ({type(error).__name__}: " \
               f"{str(error).splitlines()[0] if str(error) else ''})"
    off = (got.double() - (a.double() @ b.double()) * 0.5).abs().max().item()
    if not off == 0:  # NaN too
        return (f"Inductor's compiled int8 matmul is not exact here (off by {off:.0f} on a probe; with torch's "
                "kernels capped below AVX-512, ATEN_CPU_CAPABILITY, it returned NaN)")
    return None


def quantize_int8(module: nn.Module) -> nn.Module:
    """A copy of ``module`` with each ``nn.Linear`` at least :data:`MIN_WIDTH` wide both ways as :class:`Int8Linear`.

    The module itself is unchanged (its state dict stays float32); the copy is in eval mode.
    """
    out = copy.deepcopy(module).eval()
    swaps = [(parent, name, child) for parent in out.modules() for name, child in parent.named_children()
             if isinstance(child, nn.Linear) and min(child.in_features, child.out_features) >= MIN_WIDTH]
    if not swaps:  # int8 would change nothing: say so rather than run float32 under the name
        widths = sorted({(m.in_features, m.out_features) for m in out.modules() if isinstance(m, nn.Linear)})
        raise ValueError(f"weights='int8': no linear layer is {MIN_WIDTH} wide or more both ways (widths {widths}); "
                         "at this size there are no weight bytes to save: use float32")
    for parent, name, child in swaps:
        setattr(parent, name, Int8Linear.from_linear(child))
    return out
