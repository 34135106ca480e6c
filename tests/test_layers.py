"""The transformer's numerics helpers: the compiled Mish and the written-out attention of bfloat16 training
and of compiled sampling."""
import torch
import torch.nn.functional as F

from cdp.modules import Mish
from cdp.modules.transformer import SMALL_SCORES, _attention, _mish_one_exp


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


def _bf16_leaves(shape_q, shape_kv, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(*shape_q, generator=g)
    k, v = torch.randn(*shape_kv, generator=g), torch.randn(*shape_kv, generator=g)
    return [t.bfloat16().requires_grad_() for t in (q, k, v)]


def _sdpa_float64(leaves, mask):
    ref = [t.detach().double().requires_grad_() for t in leaves]
    y = F.scaled_dot_product_attention(*ref, attn_mask=mask)
    y.sum().backward()
    return y, [t.grad for t in ref]


def test_bfloat16_training_attention_written_out_matches_sdpa_with_gradients():
    leaves = _bf16_leaves((2, 4, 12, 8), (2, 4, 12, 8))
    mask = torch.ones(2, 1, 12, 12, dtype=torch.bool).tril()
    mask[1, :, 5:, :3] = False  # padded history
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = _attention(*leaves, mask)
    assert y.dtype == torch.bfloat16
    y.float().sum().backward()
    ref, grads = _sdpa_float64(leaves, mask)
    torch.testing.assert_close(y.double(), ref, atol=3e-2, rtol=2e-2)
    for t, g in zip(leaves, grads):
        assert t.grad.dtype == torch.bfloat16
        torch.testing.assert_close(t.grad.double(), g, atol=6e-2, rtol=3e-2)


def test_bfloat16_training_attention_to_few_keys_as_broadcast_products(monkeypatch):
    # VACA's memory (3 tokens) takes the broadcast form inside a compiled graph; here without compiling
    leaves = _bf16_leaves((8, 4, 5, 16), (8, 4, 3, 16), seed=1)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = _attention(*leaves)
    y.float().sum().backward()
    ref, grads = _sdpa_float64(leaves, None)
    torch.testing.assert_close(y.double(), ref, atol=3e-2, rtol=2e-2)
    for t, g in zip(leaves, grads):
        torch.testing.assert_close(t.grad.double(), g, atol=6e-2, rtol=3e-2)


def test_bfloat16_training_attention_dropout_keeps_the_mean():
    leaves = [t.detach() for t in _bf16_leaves((1, 2, 6, 8), (1, 2, 6, 8), seed=2)]
    torch.manual_seed(0)
    with torch.enable_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        clean = _attention(*leaves).float()
        draws = torch.stack([_attention(*leaves, dropout_p=0.5).float() for _ in range(400)])
    assert (draws[0] - clean).abs().max() > 0.1  # dropout acts
    torch.testing.assert_close(draws.mean(0), clean, atol=0.12, rtol=0)


def test_compiled_sampling_writes_the_attention_out_and_matches_sdpa():
    # In a compiled graph without grad on a CPU (the optimised and the exported AR step) the attention is
    # written out, for Inductor to fuse; eager sampling and float32 training keep flash attention.
    g = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(2, 4, 8, 16, generator=g) for _ in range(3))
    mask = torch.ones(2, 1, 8, 8, dtype=torch.bool).tril()
    mask[0, :, 4:, :2] = False
    few_k, few_v = torch.randn(2, 4, 3, 16, generator=g), torch.randn(2, 4, 3, 16, generator=g)

    def both(q, k, v, mask, few_k, few_v):
        return _attention(q, k, v, mask), _attention(q, few_k, few_v)

    ref = (F.scaled_dot_product_attention(q, k, v, attn_mask=mask), F.scaled_dot_product_attention(q, few_k, few_v))
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            explained = torch._dynamo.explain(both)(q, k, v, mask, few_k, few_v)
            got = torch.compile(both, fullgraph=True)(q, k, v, mask, few_k, few_v)
        code = "\n".join(gm.code for gm in explained.graphs)
        assert ("scaled_dot_product_attention" in code) == grad, code
        for y, r in zip(got, ref):
            torch.testing.assert_close(y, r, atol=2e-6, rtol=2e-6)
    # a large attention (batch 16 at a long history) keeps flash attention, which is faster there
    big_q, big_k = torch.randn(8, 4, 16, 16, generator=g), torch.randn(8, 4, 40, 16, generator=g)
    assert big_q.shape[0] * 4 * 16 * 40 > SMALL_SCORES >= 2 * 4 * 8 * 8
    with torch.no_grad():
        code = "\n".join(gm.code for gm in torch._dynamo.explain(_attention)(big_q, big_k, big_k).graphs)
    assert "scaled_dot_product_attention" in code, code
