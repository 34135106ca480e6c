"""The causal action transformer, composed of TensorDictModules: CTA, VACA, the MLP, the block, the stack.

Read side by side with the paper's section 3. The action tokens are the
history (executed actions) and the targets (the actions being denoised).
Each block is a ``TensorDictSequential`` of three pre-norm residual parts
that read and write named tensors:

    "cta"          history, targets, mask, past_k, past_v -> history, targets, k, v
    "conditioning" history, targets, history_memory, target_memory -> history, targets
    "mlp"          history, targets -> history, targets

and the stack runs a mask module (history_mask, history, targets -> mask)
once, then the blocks in turn. The keys of one layer:

    "history"         (B, n_hist, D)          the history tokens computed here (the uncached ones)
    "targets"         (B, M, D)               the target tokens
    "history_mask"    (B, L)                  which of all L history slots hold an action
    "mask"            (B, n_hist + M, L + M)  who may attend to whom (True = may), see cta_mask
    "past_k", "past_v" (B, H, n_cached, d)    this layer's cached history keys / values
    "k", "v"          (B, H, n_hist, d)       the computed history's keys / values, for the cache
    "history_memory"  (B * n_hist / c, S, D)  each history chunk's memory [t_emb(0), its obs tokens]
    "target_memory"   (B, S, D)               the targets' memory [t_emb(t), the obs tokens]

A part is replaced by any TensorDictModule with the same keys: FiLM in
place of VACA (``FiLMConditioning``, as DP3 and LeRobot condition), a full
causal mask in place of CTA's (``FullCausalMask``), or your own. The config
picks the built-in ones (``CDPConfig.conditioning``, ``.temporal_mask``).
Sampling and training run the parts on plain tensors with
:func:`run_module`, which does what ``module(tensordict)`` does, so a
swapped part is what the compiled denoising step runs.

The blocks are pre-norm (as the official code) rather than the paper's
post-norm: pre-norm trains deep stacks without warm-up tricks.

Why the cache is exact: a history token attends only to its own chunk in
CTA, and in VACA to its own chunk's observation with the timestep fixed at
0. So its features at every layer depend on its chunk alone, and its K/V
can be computed once and reused by every later denoising step and AR step.
A mask whose history rows reach outside their chunk (``FullCausalMask``)
breaks this: its cached K/V were computed with keys that have since left
the window, so a cached actor only approximates the uncached one; the mask
module says so with ``cache_exact``.
"""
from __future__ import annotations

import collections
import math

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn

__all__ = [
    "Part",
    "cta_mask",
    "full_causal_mask",
    "CTAMask",
    "FullCausalMask",
    "CausalTemporalAttention",
    "VisualActionCrossAttention",
    "FiLMConditioning",
    "ActionMLP",
    "CausalActionBlock",
    "Mish",
    "CausalActionTransformer",
    "run_module",
    "CTA_KEYS",
    "CONDITIONING_KEYS",
    "MLP_KEYS",
    "MASK_KEYS",
]

HISTORY, TARGETS, HISTORY_MASK, MASK = "history", "targets", "history_mask", "mask"
PAST_K, PAST_V, K, V = "past_k", "past_v", "k", "v"
HISTORY_MEMORY, TARGET_MEMORY = "history_memory", "target_memory"

# (in_keys, out_keys) of each part; a replacement reads and writes the same.
CTA_KEYS = ([HISTORY, TARGETS, MASK, PAST_K, PAST_V], [HISTORY, TARGETS, K, V])
CONDITIONING_KEYS = ([HISTORY, TARGETS, HISTORY_MEMORY, TARGET_MEMORY], [HISTORY, TARGETS])
MLP_KEYS = ([HISTORY, TARGETS], [HISTORY, TARGETS])
MASK_KEYS = ([HISTORY_MASK, HISTORY, TARGETS], [MASK])
# What the stack gives each block, and what it reads back.
_BLOCK_INPUTS = {HISTORY, TARGETS, HISTORY_MASK, MASK, PAST_K, PAST_V, HISTORY_MEMORY, TARGET_MEMORY}
_BLOCK_OUTPUTS = {HISTORY, TARGETS, K, V}


class Part(TensorDictModule):
    """A ``TensorDictModule`` over positional keys (lists, no keyword dispatch), as cdp builds its parts.

    :func:`run_module` calls a ``Part``'s module directly while nothing would tell the difference
    (no forward hook on it, every out_key selected), which keeps a tensordict's bookkeeping off the
    batch-1 path; any other ``TensorDictModule``, or a ``Part`` with hooks or selected out_keys, runs
    through tensordict's public call. Use it for parts of your own to get the same speed.

    Example:
        >>> import torch
        >>> from cdp.modules import ActionMLP, MLP_KEYS
        >>> mlp = Part(ActionMLP(8), *MLP_KEYS)
        >>> run_module(mlp, {"history": torch.zeros(1, 4, 8), "targets": torch.zeros(1, 2, 8)})["targets"].shape
        torch.Size([1, 2, 8])
    """

    def __init__(self, module, in_keys, out_keys):
        if not isinstance(in_keys, (list, tuple)) or not isinstance(out_keys, (list, tuple)):
            raise TypeError("Part takes in_keys and out_keys as lists (a TensorDictModule takes keyword mappings)")
        super().__init__(module, in_keys=list(in_keys), out_keys=list(out_keys))


def _as_called(module) -> bool:
    """Whether calling ``module``'s parts directly is what its public call would do."""
    hooked = bool(module._forward_hooks or module._forward_pre_hooks)   # torch's hook registries
    return not hooked and list(module.out_keys) == list(getattr(module, "out_keys_source", module.out_keys))


def run_module(module: TensorDictModuleBase, env: dict) -> dict:
    """Run a TensorDictModule (or a TensorDictSequential of them) on a dict of tensors, in place.

    What ``module(TensorDict(env, []))`` does: a :class:`Part` (and a sequential of them) without
    hooks or selected out_keys is called directly, since at batch 1 a tensordict's bookkeeping
    costs as much as a small layer and ``torch.compile`` traces a dict away; everything else goes
    through tensordict's public call, so hooks, ``selected_out_keys`` and dispatch behave as a
    TorchRL user expects.

    Example:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> double = TensorDictModule(lambda x: 2 * x, in_keys=["x"], out_keys=["y"])
        >>> run_module(double, {"x": torch.ones(2)})["y"]
        tensor([2., 2.])
    """
    if isinstance(module, TensorDictSequential) and type(module) in (TensorDictSequential, CausalActionBlock) \
            and _as_called(module):
        parts = module.module
        for part in (parts.values() if isinstance(parts, nn.ModuleDict) else parts):
            run_module(part, env)
        return env
    if type(module) is Part and _as_called(module):
        try:
            out = module.module(*[env[k] for k in module.in_keys])
        except KeyError as err:
            missing = [k for k in module.in_keys if k not in env]
            if not missing:
                raise
            raise KeyError(f"{type(module.module).__name__} reads {missing}, which no earlier part wrote "
                           f"(available: {sorted(map(str, env))})") from err
        for key, value in zip(module.out_keys, out if isinstance(out, tuple) else (out,)):
            env[key] = value
        return env
    td = module(TensorDict(env, batch_size=[]))
    for key in module.out_keys:
        env[key] = td.get(key)
    return env


def cta_mask(history_mask: torch.Tensor, n_targets: int, chunk: int, n_cached: int = 0) -> torch.Tensor:
    """The Causal Temporal Attention mask (``True`` = may attend).

    Rows are the queries: the uncached history slots ``[n_cached, L)``
    followed by the ``M`` targets. Columns are the keys: all ``L`` history
    slots, then the targets. ``n_cached = 0`` is the training mask
    ``(L+M) x (L+M)``; ``n_cached = l`` is the paper's ``(L-l+M) x (L+M)``
    inference mask; ``n_cached = L`` leaves the target rows only.

    - a history query sees the valid keys of its own chunk (and itself, so
      an empty slot's row is never all-masked, which would give NaNs);
    - a target query sees every valid history slot and every target;
    - empty history slots (``history_mask`` False) are never keys.

    Args:
        history_mask: ``(B, L)`` bool, which history slots hold an action.
        n_targets: M.
        chunk: c.
        n_cached: history slots whose rows are left out.

    Returns:
        ``(B, L - n_cached + M, L + M)`` bool.

    Example:
        >>> import torch
        >>> m = cta_mask(torch.tensor([[False, True, True, True]]), n_targets=2, chunk=2)
        >>> m.int()[0]
        tensor([[1, 1, 0, 0, 0, 0],
                [0, 1, 0, 0, 0, 0],
                [0, 0, 1, 1, 0, 0],
                [0, 0, 1, 1, 0, 0],
                [0, 1, 1, 1, 1, 1],
                [0, 1, 1, 1, 1, 1]], dtype=torch.int32)
    """
    B, L = history_mask.shape
    device = history_mask.device
    q_slot = torch.arange(n_cached, L, device=device)                           # (Lq,)
    k_slot = torch.arange(L, device=device)                                     # (L,)
    same_chunk = (q_slot[:, None] // chunk) == (k_slot[None, :] // chunk)       # (Lq, L)
    is_self = q_slot[:, None] == k_slot[None, :]                                # (Lq, L)
    hist_hist = (same_chunk & history_mask[:, None, :]) | is_self               # (B, Lq, L)
    return _with_targets(hist_hist, history_mask, n_targets)


def full_causal_mask(history_mask: torch.Tensor, n_targets: int, n_cached: int = 0) -> torch.Tensor:
    """A full causal mask over the history, in place of CTA's chunk-local one (``True`` = may attend).

    The same rows and columns as :func:`cta_mask`, but a history query sees
    every valid history slot up to itself, not only its own chunk. Targets
    see every valid history slot and every target, as in CTA. The variant
    the paper's CTA improves on: a history token's features now depend on
    older tokens, which slide out of the window, so cached K/V go stale.

    Example:
        >>> import torch
        >>> full_causal_mask(torch.tensor([[False, True, True]]), n_targets=1).int()[0]
        tensor([[1, 0, 0, 0],
                [0, 1, 0, 0],
                [0, 1, 1, 0],
                [0, 1, 1, 1]], dtype=torch.int32)
    """
    B, L = history_mask.shape
    device = history_mask.device
    q_slot = torch.arange(n_cached, L, device=device)                           # (Lq,)
    k_slot = torch.arange(L, device=device)                                     # (L,)
    earlier = k_slot[None, :] <= q_slot[:, None]                                # (Lq, L)
    is_self = q_slot[:, None] == k_slot[None, :]                                # (Lq, L)
    hist_hist = (earlier & history_mask[:, None, :]) | is_self                  # (B, Lq, L)
    return _with_targets(hist_hist, history_mask, n_targets)


def _with_targets(hist_hist, history_mask, n_targets):
    """The whole mask from its history rows: history never sees targets; targets see valid history and each other."""
    (B, Lq, L), device = hist_hist.shape, hist_hist.device
    hist_tgt = torch.zeros(B, Lq, n_targets, dtype=torch.bool, device=device)
    tgt_hist = history_mask[:, None, :].expand(B, n_targets, L)                 # (B, M, L)
    tgt_tgt = torch.ones(B, n_targets, n_targets, dtype=torch.bool, device=device)
    top = torch.cat([hist_hist, hist_tgt], dim=2)                               # (B, Lq, L+M)
    bottom = torch.cat([tgt_hist, tgt_tgt], dim=2)                              # (B, M, L+M)
    return torch.cat([top, bottom], dim=1)                                      # (B, Lq+M, L+M)


class Rebuildable:
    """A part a checkpoint can rebuild: ``build_kwargs()`` gives its constructor's keyword arguments (kept in
    ``self.args``). A part of your own saves and loads with the policy when it has such a method."""

    def build_kwargs(self) -> dict:
        return dict(self.args)


class CTAMask(nn.Module):
    """The CTA mask as a module (keys :data:`MASK_KEYS`): rows for the computed history, then the targets.

    Only the shapes of ``history`` and ``targets`` are read (how many
    history slots are computed here, how many targets), so the sampler can
    pass the actions themselves.

    Example:
        >>> import torch
        >>> CTAMask(chunk=2)(torch.ones(1, 4, dtype=torch.bool), torch.zeros(1, 2, 8), torch.zeros(1, 3, 8)).shape
        torch.Size([1, 5, 7])
    """

    cache_exact = True  # a history row stays inside its chunk

    def __init__(self, chunk: int):
        super().__init__()
        self.chunk = chunk

    def forward(self, history_mask, history, targets):
        n_cached = history_mask.shape[1] - history.shape[1]
        return cta_mask(history_mask, targets.shape[1], self.chunk, n_cached)   # (B, n_hist + M, L + M)


class FullCausalMask(nn.Module):
    """:func:`full_causal_mask` as a module, with the keys of :class:`CTAMask`; its cache is not exact.

    Example:
        >>> import torch
        >>> FullCausalMask()(torch.ones(1, 4, dtype=torch.bool), torch.zeros(1, 4, 8), torch.zeros(1, 2, 8)).shape
        torch.Size([1, 6, 6])
    """

    cache_exact = False  # history rows reach back past their chunk, to tokens that leave the window

    def forward(self, history_mask, history, targets):
        n_cached = history_mask.shape[1] - history.shape[1]
        return full_causal_mask(history_mask, targets.shape[1], n_cached)      # (B, n_hist + M, L + M)


SMALL_SCORES = 2 ** 14  # batch x heads x queries x keys: batch 1 at the official size, 8 targets to 512 keys


def _attention(q, k, v, mask=None, dropout_p=0.0):
    """Scaled dot-product attention, (N, H, T, d) queries against (N, H, S, d) keys and values.

    Training in bfloat16 on a CPU, the attention is written out (bfloat16
    products around a float32 softmax): PyTorch's CPU flash attention is
    built for long sequences, and at ours (tens of tokens) its bfloat16
    backward is 3-6x slower than float32's. A compiled training step at the
    official size, batch 64: 363 ms with flash attention in float32, 312 ms
    written out, 301 ms with VACA's few keys as broadcast products
    (``benchmarks/train_throughput.py`` has the profile).

    Sampling in a compiled (or exported) graph on a CPU, a small attention
    (at most ``SMALL_SCORES`` scores) is written out too: each flash-attention
    call is a kernel outside the graph with its own buffers and a handful of
    tiny GEMMs, while written out Inductor fuses the masking and the softmax
    with their neighbours, and VACA's few keys into broadcast products. At
    the official size, batch 1, history 32, the optimised AR step ran 4-7 %
    faster so (AVX2 and AVX-512 kernels, 1 and 2 threads, same process), at
    history 256 alike; at batch 16, history 256, 1.11x slower, hence the bound.
    """
    scores = q.shape[0] * q.shape[1] * q.shape[2] * k.shape[2]
    written_out = q.device.type == "cpu" and (
        q.dtype == torch.bfloat16 and torch.is_grad_enabled()                                  # training
        or torch.compiler.is_compiling() and not torch.is_grad_enabled() and scores <= SMALL_SCORES)  # sampling
    if not written_out:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout_p)
    q = q * q.shape[-1] ** -0.5
    few_keys = k.shape[2] <= 4 and torch.compiler.is_compiling()
    if few_keys:  # VACA's memory: 3 tokens, too few for a batched matmul to pay its way; Inductor fuses these
        s = (q[:, :, :, None] * k[:, :, None]).sum(-1)                       # (N, H, T, S)
    else:
        s = q @ k.transpose(-2, -1)                                           # (N, H, T, S)
    if mask is not None:
        s = s.masked_fill(~mask, float("-inf"))                               # (N, H, T, S)
    a = torch.softmax(s, dim=-1, dtype=torch.float32).to(q.dtype)             # (N, H, T, S)
    a = F.dropout(a, dropout_p) if dropout_p else a                           # (N, H, T, S)
    if few_keys:
        return (a[..., None] * v[:, :, None]).sum(-2)                         # (N, H, T, d)
    return a @ v                                                              # (N, H, T, d)


class CausalTemporalAttention(Rebuildable, nn.Module):
    """CTA: pre-norm self-attention over ``[history, targets]`` under the mask, with this layer's K/V cache.

    Keys :data:`CTA_KEYS`. The queries' own keys come after the cached
    history (``past_k``, ``past_v``), so the key order is ``[cached history,
    computed history, targets]``: the order of the mask's columns. Returns
    the updated tokens and the computed history's K/V, which the cache keeps.

    Example:
        >>> import torch
        >>> cta = CausalTemporalAttention(d_model=32, n_heads=4)
        >>> history, targets = torch.randn(2, 4, 32), torch.randn(2, 2, 32)
        >>> mask = cta_mask(torch.ones(2, 4, dtype=torch.bool), n_targets=2, chunk=2)
        >>> empty = torch.zeros(2, 4, 0, 8)
        >>> h, t, k, v = cta(history, targets, mask, empty, empty)
        >>> h.shape, t.shape, k.shape
        (torch.Size([2, 4, 32]), torch.Size([2, 2, 32]), torch.Size([2, 4, 4, 8]))
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        self.args = dict(d_model=d_model, n_heads=n_heads, dropout=dropout)  # how a checkpoint rebuilds it
        self.n_heads = n_heads
        self.ln = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.dropout = dropout
        self.drop = nn.Dropout(dropout)

    def forward(self, history, targets, mask, past_k, past_v):
        n_hist = history.shape[1]
        x = torch.cat([history, targets], dim=1) if n_hist else targets       # (B, T, D)
        B, T, D = x.shape
        H = self.n_heads
        q, k, v = self.qkv(self.ln(x)).split(D, dim=2)                        # (B, T, D) x3
        q = q.view(B, T, H, D // H).transpose(1, 2)                           # (B, H, T, d)
        k = k.view(B, T, H, D // H).transpose(1, 2)                           # (B, H, T, d)
        v = v.view(B, T, H, D // H).transpose(1, 2)                           # (B, H, T, d)
        k_all = torch.cat([past_k, k], dim=2) if past_k.shape[2] else k       # (B, H, S+T, d)
        v_all = torch.cat([past_v, v], dim=2) if past_v.shape[2] else v       # (B, H, S+T, d)
        p = self.dropout if self.training else 0.0
        y = _attention(q, k_all, v_all, mask[:, None], p)                      # (B, H, T, d)
        x = x + self.drop(self.proj(y.transpose(1, 2).reshape(B, T, D)))      # (B, T, D)
        if not n_hist:  # a later denoising step: the targets only
            return history, x, k[:, :, :0], v[:, :, :0]
        return x[:, :n_hist], x[:, n_hist:], k[:, :, :n_hist], v[:, :, :n_hist]


class VisualActionCrossAttention(Rebuildable, nn.Module):
    """VACA: pre-norm cross-attention from the action tokens to their memory ``[t_emb, obs tokens]``.

    Keys :data:`CONDITIONING_KEYS`. The targets attend to the current
    observation's memory; each history chunk to its own chunk's memory
    (timestep 0), which keeps its features, and so its cache, its own.
    ``target_memory`` may also be the memory's :meth:`project_memory`.

    Example:
        >>> import torch
        >>> vaca = VisualActionCrossAttention(d_model=32, n_heads=4)
        >>> history, targets = torch.randn(3, 4, 32), torch.randn(3, 5, 32)
        >>> h, t = vaca(history, targets, torch.randn(3 * 2, 3, 32), torch.randn(3, 3, 32))  # 2 chunks of 2
        >>> h.shape, t.shape
        (torch.Size([3, 4, 32]), torch.Size([3, 5, 32]))
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        self.args = dict(d_model=d_model, n_heads=n_heads, dropout=dropout)
        self.n_heads = n_heads
        self.ln = nn.LayerNorm(d_model)
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.dropout = dropout
        self.drop = nn.Dropout(dropout)

    def project_memory(self, memory):
        """A memory's keys and values: (N, S, D) -> (N, 2, H, S, d).

        The sampler calls it once per AR step on the targets' memories of
        every denoising step and hands the result to :meth:`forward` as
        ``target_memory``, instead of projecting the same tokens at each of
        the K steps (a tenth of the linear layers of an AR step at batch 1).
        """
        N, S, D = memory.shape
        H = self.n_heads
        kv = self.kv(memory).view(N, S, 2, H, D // H)                         # (N, S, 2, H, d)
        return kv.permute(0, 2, 3, 1, 4)                                      # (N, 2, H, S, d)

    def attend(self, x, memory):
        """Cross-attention of (N, T, D) queries to an (N, S, D) memory, or its (N, 2, H, S, d) projection."""
        N, T, D = x.shape
        H = self.n_heads
        kv = self.project_memory(memory) if memory.dim() == 3 else memory    # (N, 2, H, S, d)
        q = self.q(x).view(N, T, H, D // H).transpose(1, 2)                   # (N, H, T, d)
        p = self.dropout if self.training else 0.0
        y = _attention(q, kv[:, 0], kv[:, 1], dropout_p=p)                    # (N, H, T, d)
        return self.proj(y.transpose(1, 2).reshape(N, T, D))                  # (N, T, D)

    def forward(self, history, targets, history_memory, target_memory):
        targets = targets + self.drop(self.attend(self.ln(targets), target_memory))  # (B, M, D)
        B, n_hist, D = history.shape
        if n_hist:
            chunks = self.ln(history).reshape(history_memory.shape[0], -1, D)  # (B * n_chunks, c, D)
            history = history + self.drop(self.attend(chunks, history_memory).reshape(B, n_hist, D))
        return history, targets


class FiLMConditioning(Rebuildable, nn.Module):
    """FiLM in place of VACA (keys :data:`CONDITIONING_KEYS`): the memory scales and shifts the tokens.

    How Diffusion Policy's U-Net, DP3 and LeRobot condition: no attention to
    the observation, a per-channel affine map computed from it. The memory's
    timestep token and the mean of its observation tokens give the scale
    and shift; each history chunk is modulated by its own chunk's memory,
    so the cache stays exact with FiLM too.

    Example:
        >>> import torch
        >>> film = FiLMConditioning(d_model=32)
        >>> h, t = film(torch.randn(3, 4, 32), torch.randn(3, 5, 32), torch.randn(6, 3, 32), torch.randn(3, 3, 32))
        >>> h.shape, t.shape
        (torch.Size([3, 4, 32]), torch.Size([3, 5, 32]))
    """

    def __init__(self, d_model: int, dropout: float = 0.0):
        super().__init__()
        self.args = dict(d_model=d_model, dropout=dropout)
        self.ln = nn.LayerNorm(d_model)
        self.film = nn.Sequential(Mish(), nn.Linear(2 * d_model, 2 * d_model))
        self.proj = nn.Linear(d_model, d_model)
        self.drop = nn.Dropout(dropout)

    def modulate(self, x, memory):
        """(N, T, D) tokens modulated by an (N, S, D) memory: (N, T, D)."""
        cond = torch.cat([memory[:, 0], memory[:, 1:].mean(dim=1)], dim=-1)   # (N, 2D)
        scale, shift = self.film(cond)[:, None].chunk(2, dim=-1)              # (N, 1, D) x2
        return self.proj(F.mish(self.ln(x) * (1 + scale) + shift))           # (N, T, D)

    def forward(self, history, targets, history_memory, target_memory):
        targets = targets + self.drop(self.modulate(targets, target_memory))  # (B, M, D)
        B, n_hist, D = history.shape
        if n_hist:
            chunks = history.reshape(history_memory.shape[0], -1, D)          # (B * n_chunks, c, D)
            history = history + self.drop(self.modulate(chunks, history_memory).reshape(B, n_hist, D))
        return history, targets


class ActionMLP(Rebuildable, nn.Module):
    """The block's pre-norm MLP over every action token (keys :data:`MLP_KEYS`).

    Example:
        >>> import torch
        >>> h, t = ActionMLP(d_model=32)(torch.randn(2, 4, 32), torch.randn(2, 3, 32))
        >>> h.shape, t.shape
        (torch.Size([2, 4, 32]), torch.Size([2, 3, 32]))
    """

    def __init__(self, d_model: int, mlp_ratio: int = 4, dropout: float = 0.0):
        super().__init__()
        self.args = dict(d_model=d_model, mlp_ratio=mlp_ratio, dropout=dropout)
        self.ln = nn.LayerNorm(d_model)
        self.net = nn.Sequential(
            nn.Linear(d_model, mlp_ratio * d_model), Mish(),
            nn.Linear(mlp_ratio * d_model, d_model), nn.Dropout(dropout),
        )

    def forward(self, history, targets):
        n_hist = history.shape[1]
        if not n_hist:
            return history, targets + self.net(self.ln(targets))              # (B, M, D)
        x = torch.cat([history, targets], dim=1)                              # (B, T, D)
        x = x + self.net(self.ln(x))                                          # (B, T, D)
        return x[:, :n_hist], x[:, n_hist:]


class Mish(nn.Module):
    """Mish, ``x * tanh(softplus(x))``; compiled, written with one exp instead of three transcendentals.

    ``tanh(log(1 + e^x)) = n / (n + 2)`` with ``n = e^x (e^x + 2)``. Inside
    ``torch.compile`` that fuses into one kernel with a third of the work of
    aten's Mish (-70 ms a training step at the official size on a CPU);
    eager keeps aten's kernel, which is faster than five unfused ops. Above
    x = 20 the ratio is 1 in float32, so clamping there changes nothing.

    Example:
        >>> import torch
        >>> x = torch.linspace(-30, 30, 61)
        >>> torch.allclose(Mish()(x), torch.nn.functional.mish(x))
        True
    """

    def forward(self, x):
        return _mish_one_exp(x) if torch.compiler.is_compiling() else F.mish(x)


def _mish_one_exp(x):
    e = x.clamp(max=20.0).exp()
    n = e * (e + 2)
    return x * n / (n + 2)


class CausalActionBlock(TensorDictSequential):
    """One block of the paper's Causal Action Generation module: ``cta``, ``conditioning``, ``mlp``.

    A ``TensorDictSequential`` of three TensorDictModules, each checked to
    read only keys the stack gives it or an earlier part writes, and the
    block to write this layer's ``"k"`` and ``"v"``. Replace a part by
    building a block with another module of the same keys; index a part by
    name (``block["cta"]``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from cdp import CDPConfig
        >>> block = CausalActionBlock.from_config(CDPConfig(history=4, chunk=2, d_model=32))
        >>> film = TensorDictModule(FiLMConditioning(32), *CONDITIONING_KEYS)
        >>> film_block = CausalActionBlock(block["cta"], film, block["mlp"])
        >>> B, empty = 2, torch.zeros(2, 4, 0, 8)
        >>> td = TensorDict(history=torch.randn(B, 4, 32), targets=torch.randn(B, 6, 32),
        ...                 mask=cta_mask(torch.ones(B, 4, dtype=torch.bool), 6, 2), past_k=empty, past_v=empty,
        ...                 history_memory=torch.randn(B * 2, 3, 32), target_memory=torch.randn(B, 3, 32))
        >>> film_block(td)["k"].shape
        torch.Size([2, 4, 4, 8])
    """

    def __init__(self, cta: TensorDictModuleBase, conditioning: TensorDictModuleBase, mlp: TensorDictModuleBase):
        parts = collections.OrderedDict(cta=cta, conditioning=conditioning, mlp=mlp)
        available, written = set(_BLOCK_INPUTS), set()
        for name, part in parts.items():
            if not isinstance(part, TensorDictModuleBase):
                raise TypeError(f"CausalActionBlock: {name} must be a TensorDictModule, got {type(part).__name__}")
            missing = [k for k in part.in_keys if k not in available]
            if missing:
                raise ValueError(f"CausalActionBlock: {name} reads {missing}, which the stack does not give "
                                 f"and no earlier part writes (given: {sorted(_BLOCK_INPUTS)})")
            available.update(part.out_keys)
            written.update(part.out_keys)
        if not {K, V} <= written:
            raise ValueError(f"CausalActionBlock: no part writes {sorted({K, V} - written)}, the layer's history "
                             "keys and values that the cache keeps (CTA writes them)")
        super().__init__(parts)

    @classmethod
    def from_config(cls, config) -> "CausalActionBlock":
        """The block the config names: CTA, then VACA or FiLM (``config.conditioning``), then the MLP."""
        D, H, p = config.d_model, config.n_heads, config.dropout
        conditioning = (VisualActionCrossAttention(D, H, p) if config.conditioning == "vaca"
                        else FiLMConditioning(D, p))
        return cls(Part(CausalTemporalAttention(D, H, p), *CTA_KEYS),
                   Part(conditioning, *CONDITIONING_KEYS),
                   Part(ActionMLP(D, config.mlp_ratio, p), *MLP_KEYS))


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(10000) * torch.arange(half) / (half - 1)), persistent=False)

    def forward(self, t):
        arg = t.float()[:, None] * self.freqs.float()[None]                   # (N, D/2)
        return torch.cat([arg.sin(), arg.cos()], dim=-1).to(self.freqs.dtype)  # (N, D), the model's dtype


def cyclic_sinusoids(period: int, dim: int) -> torch.Tensor:
    """A (period, dim) table of sinusoids whose frequencies divide the period.

    Every frequency completes whole cycles over the period, so the table is
    cyclic, and the dot product of two rows depends only on their distance
    mod the period: relative position is readable from the first step of
    training, which matters because the random cyclic offset leaves nothing
    else to tell a target its place in the chunk.
    """
    pos = torch.arange(period, dtype=torch.float32)[:, None]                  # (P, 1)
    k = 1 + torch.arange(dim // 2) % max(1, period // 2)                      # (D/2,)
    phase = torch.arange(dim // 2) // max(1, period // 2)                     # repeats get a shifted phase
    angle = 2 * math.pi * pos * k / period + phase * (math.pi / 4)            # (P, D/2)
    return torch.cat([angle.sin(), angle.cos()], dim=1)                       # (P, D)
class CausalActionTransformer(nn.Module):
    """The mask module, then P :class:`CausalActionBlock` over ``[history, targets]``, with a cyclic temporal embedding.

    A token at absolute env step ``s`` gets ``E[(s + offset) mod period]``;
    history slot ``i`` of ``L`` sits at step ``step - L + i`` and target ``j``
    at ``step + j``, where ``step`` is the env step of the first target.

    One call serves training, uncached sampling (``past_kv=None``, all the
    history recomputed) and cached sampling (``past_kv`` holds the first
    ``n_cached`` history slots; ``history`` holds only the rest).

    Args:
        action_dim: A.
        config: the :class:`~cdp.CDPConfig`; ``conditioning`` and
            ``temporal_mask`` pick the built-in parts.
        blocks: ``config.n_layers`` blocks of your own (default: built from
            the config).
        mask: a TensorDictModule with the keys :data:`MASK_KEYS` (default:
            the config's).

    Example:
        >>> import torch
        >>> from cdp import CDPConfig
        >>> cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2)
        >>> net = CausalActionTransformer(action_dim=3, config=cfg)
        >>> B = 2
        >>> pred, kv = net(
        ...     targets=torch.randn(B, 6, 3), timestep=torch.tensor([5, 9]),
        ...     obs_tokens=torch.randn(B, 2, 32), history=torch.randn(B, 8, 3),
        ...     history_mask=torch.ones(B, 8, dtype=torch.bool),
        ...     history_obs_tokens=torch.randn(B, 2, 2, 32), step=torch.tensor([8, 12]))
        >>> pred.shape, kv.shape   # kv: (B, layers, 2, H, L, d)
        (torch.Size([2, 6, 3]), torch.Size([2, 2, 2, 4, 8, 8]))
    """

    def __init__(self, action_dim: int, config, blocks=None, mask=None):
        super().__init__()
        D = config.d_model
        self.config = config
        self.action_in = nn.Linear(action_dim, D)
        self.temporal_embedding = nn.Parameter(cyclic_sinusoids(config.cyclic_period, D))
        self.timestep_embedding = nn.Sequential(
            SinusoidalEmbedding(D), nn.Linear(D, 4 * D), Mish(), nn.Linear(4 * D, D)
        )
        self.ln_out = nn.LayerNorm(D)
        self.action_out = nn.Linear(D, action_dim)
        self.apply(self._init_weights)  # before the parts: a part you built keeps its own initialisation
        if blocks is None:
            blocks = [CausalActionBlock.from_config(config) for _ in range(config.n_layers)]
            for block in blocks:
                block.apply(self._init_weights)
        if len(blocks) != config.n_layers:
            raise ValueError(f"CausalActionTransformer: {len(blocks)} blocks, but config.n_layers is "
                             f"{config.n_layers} (the cache holds one K/V per layer)")
        if mask is None:
            module = CTAMask(config.chunk) if config.temporal_mask == "cta" else FullCausalMask()
            mask = Part(module, *MASK_KEYS)
        self.mask = mask
        self.blocks = nn.ModuleList(blocks)

    @staticmethod
    def _init_weights(module):
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            nn.init.zeros_(module.bias)
            # Stored as (in, out) in memory (the (out, in) tensor a transposed view), so F.linear's GEMM
            # is x @ W.t() with W.t() contiguous: at the 8-16 rows of an AR step MKL's sgemm is 1.6-1.8x
            # faster that way than on nn.Linear's layout, which it repacks on every call (weights that
            # do not fit the cache, 1 thread, AMD EPYC); the eager official-size AR step took 10-19 % less.
            # Values, shapes, state dicts, .to() and deepcopy are unchanged; gradients take the layout.
            module.weight.data = module.weight.data.t().contiguous().t()

    @property
    def cache_exact(self) -> bool:
        """Whether cached history K/V equal recomputed ones (the mask keeps each history row in its chunk)."""
        return bool(getattr(getattr(self.mask, "module", self.mask), "cache_exact", False))

    def embed(self, actions, first_step, offset=None):
        """Action tokens at steps ``first_step + arange(T)``: (B, T, A) -> (B, T, D)."""
        T = actions.shape[1]
        pos = first_step[:, None] + torch.arange(T, device=actions.device)     # (B, T)
        if offset is not None:
            pos = pos + offset[:, None]
        pos = pos.remainder(self.config.cyclic_period)
        return self.action_in(actions) + self.temporal_embedding[pos]          # (B, T, D)

    def memory(self, timestep, obs_tokens):
        """VACA memory ``[t_emb, obs tokens]``: (N,), (N, T_mem, D) -> (N, 1 + T_mem, D)."""
        t_emb = self.timestep_embedding(timestep)                             # (N, D)
        return torch.cat([t_emb[:, None], obs_tokens], dim=1)

    def target_memories(self, timesteps, obs_tokens):
        """What each layer reads as ``"target_memory"`` at each of K timesteps, computed at once.

        The observation does not change during an AR step and the timesteps
        are the schedule's, so the memory ``[t_emb, obs tokens]`` of every
        denoising step is made once per AR step, and a conditioning part
        with a ``project_memory`` method (VACA's key/value projection)
        projects all of them in one call. Returns one (K, B, ...) tensor
        per layer.
        """
        K, (B, T, D) = timesteps.shape[0], obs_tokens.shape
        t_emb = self.timestep_embedding(timesteps)                            # (K, D)
        memory = torch.cat([t_emb[:, None, None].expand(K, B, 1, D),
                            obs_tokens[None].expand(K, B, T, D)], dim=2)      # (K, B, 1 + T_mem, D)
        per_layer = []
        for block in self.blocks:
            project = getattr(getattr(block["conditioning"], "module", None), "project_memory", None)
            if project is None:
                per_layer.append(memory)
            else:
                per_layer.append(project(memory.flatten(0, 1)).unflatten(0, (K, B)))  # (K, B, ...)
        return per_layer

    def attention_mask(self, history_mask, history, targets):
        """The mask module's mask for ``history`` (B, n_hist, ...) computed under ``targets`` (B, M, ...)."""
        return run_module(self.mask, {HISTORY_MASK: history_mask, HISTORY: history, TARGETS: targets})[MASK]

    def forward(self, targets, timestep, obs_tokens, history, history_mask, history_obs_tokens,
                step, offset=None, past_kv=None, target_memory=None, mask=None, need_kv=True):
        """Predict the clean targets (or their noise) and the history K/V.

        Args:
            targets: (B, M, A) noisy targets.
            timestep: (B,) diffusion timesteps of the targets (None when
                ``target_memory``, which carries them, is given).
            obs_tokens: (B, T_mem, D) the current observation's tokens.
            history: (B, L - n_cached, A) the history actions to compute.
            history_mask: (B, L) which of all L slots hold an action.
            history_obs_tokens: (B, (L - n_cached) / c, T_mem, D), each chunk's observation.
            step: (B,) env step of the first target.
            offset: (B,) cyclic offset (training) or None.
            past_kv: (B, layers, 2, H, n_cached, d) cached history K/V or None.
            target_memory: per layer, this step's slice of
                :meth:`target_memories` (sampling); None computes it here.
            mask: the attention mask, when the caller built it already.
            need_kv: False skips returning the history K/V.

        Returns:
            prediction (B, M, A) and the computed history's K/V
            (B, layers, 2, H, L - n_cached, d).
        """
        cfg = self.config
        B, n_hist = targets.shape[0], history.shape[1]
        env = {
            HISTORY: self.embed(history, step - n_hist, offset),              # (B, n_hist, D)
            TARGETS: self.embed(targets, step, offset),                       # (B, M, D)
            HISTORY_MASK: history_mask,                                       # (B, L)
        }
        if target_memory is None:
            target_memory = [self.memory(timestep, obs_tokens)] * len(self.blocks)  # (B, 1 + T_mem, D)
        env[TARGET_MEMORY] = target_memory[0]
        if n_hist:
            chunk_obs = history_obs_tokens.reshape(-1, *history_obs_tokens.shape[2:])  # (B * n_chunks, T_mem, D)
            t0 = torch.zeros(chunk_obs.shape[0], dtype=torch.long, device=chunk_obs.device)
            env[HISTORY_MEMORY] = self.memory(t0, chunk_obs)                  # (B * n_chunks, 1 + T_mem, D)
        else:
            env[HISTORY_MEMORY] = obs_tokens.new_zeros(0, 1 + obs_tokens.shape[1], obs_tokens.shape[2])
        if mask is None:
            run_module(self.mask, env)                                        # (B, n_hist + M, L + M)
        else:
            env[MASK] = mask
        if past_kv is None:
            empty = env[TARGETS].new_zeros(B, cfg.n_heads, 0, cfg.d_head)     # (B, H, 0, d)
        new_kv = []
        for i, block in enumerate(self.blocks):
            env[TARGET_MEMORY] = target_memory[i]
            if past_kv is None:
                env[PAST_K] = env[PAST_V] = empty
            else:
                env[PAST_K], env[PAST_V] = past_kv[:, i, 0], past_kv[:, i, 1]  # (B, H, n_cached, d)
            run_module(block, env)
            if need_kv:
                new_kv.append(torch.stack([env[K], env[V]], dim=1))           # (B, 2, H, n_hist, d)
        prediction = self.action_out(self.ln_out(env[TARGETS]))               # (B, M, A)
        return prediction, (torch.stack(new_kv, dim=1) if need_kv else None)  # (B, layers, 2, H, n_hist, d)
