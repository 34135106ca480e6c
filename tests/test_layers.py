"""The transformer's numerics helpers: the compiled Mish and the float32 attention of bfloat16 training."""
import torch
import torch.nn.functional as F

from cdp.modules import Mish
from cdp.modules.transformer import _attention, _mish_one_exp


def test_one_exp_mish_equals_mish_with_gradients():
    x = torch.linspace(-60, 60, 2401, dtype=torch.float64, requires_grad=True)
    ref = F.mish(x)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    got = _mish_one_exp(x)
    (g,) = torch.autograd.grad(got.sum(), x)
    torch.testing.assert_close(got, ref, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(g, g_ref, atol=1e-8, rtol=1e-8)
    x32 = x.detach().float()
    torch.testing.assert_close(_mish_one_exp(x32), F.mish(x32), atol=2e-6, rtol=2e-6)


def test_compiled_mish_takes_the_one_exp_form_and_matches_eager():
    x = torch.randn(64, 33) * 8
    mish = Mish()
    compiled = torch.compile(mish, fullgraph=True)
    torch.testing.assert_close(compiled(x), F.mish(x), atol=2e-6, rtol=2e-6)
    graph = torch._dynamo.explain(mish)(x).graphs[0].code
    assert "exp" in graph and "mish" not in graph


def test_bfloat16_training_attention_runs_in_float32():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 4, 12, 8, generator=g) for _ in range(3))
    mask = torch.ones(2, 1, 12, 12, dtype=torch.bool).tril()
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    leaves = [t.bfloat16().requires_grad_() for t in (q, k, v)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = _attention(*leaves, mask)
    assert y.dtype == torch.bfloat16
    # float32 inside: exactly float32 attention on the rounded inputs, rounded once at the end
    exact = F.scaled_dot_product_attention(*(t.detach().float() for t in leaves), attn_mask=mask).bfloat16()
    assert torch.equal(y, exact)
    torch.testing.assert_close(y.float(), ref, atol=3e-2, rtol=0)
    y.float().sum().backward()
    assert all(t.grad is not None and t.grad.dtype == torch.bfloat16 for t in leaves)
