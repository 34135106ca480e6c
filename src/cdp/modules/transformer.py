"""The causal action transformer: CTA, VACA, the block, and the stack.

Read side by side with the paper's section 3. The sequence is
``[history (L), targets (M)]``; each block is

    x = x + CTA(LN(x))      # history chunks see themselves, targets see all
    x = x + VACA(LN(x))     # cross-attention to [t_emb, obs tokens]
    x = x + MLP(LN(x))

The blocks are pre-norm (as the official code) rather than the paper's
post-norm: pre-norm trains deep stacks without warm-up tricks.

Why the cache is exact: a history token attends only to its own chunk in
CTA, and in VACA to its own chunk's observation with the timestep fixed at
0. So its features at every layer depend on its chunk alone, and its K/V
can be computed once and reused by every later denoising step and AR step.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "cta_mask",
    "CausalTemporalAttention",
    "VisualActionCrossAttention",
    "CausalActionBlock",
    "Mish",
    "CausalActionTransformer",
]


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
    hist_tgt = torch.zeros(B, L - n_cached, n_targets, dtype=torch.bool, device=device)
    tgt_hist = history_mask[:, None, :].expand(B, n_targets, L)                 # (B, M, L)
    tgt_tgt = torch.ones(B, n_targets, n_targets, dtype=torch.bool, device=device)
    top = torch.cat([hist_hist, hist_tgt], dim=2)                               # (B, Lq, L+M)
    bottom = torch.cat([tgt_hist, tgt_tgt], dim=2)                              # (B, M, L+M)
    return torch.cat([top, bottom], dim=1)                                      # (B, Lq+M, L+M)


def _attention(q, k, v, mask=None, dropout_p=0.0):
    """Scaled dot-product attention, (N, H, T, d) queries against (N, H, S, d) keys and values.

    Training in bfloat16 on a CPU, the attention itself runs in float32: at
    these lengths PyTorch's bfloat16 flash-attention backward on CPU is
    3-6x slower than float32's (forward + backward at batch 64, 40 tokens:
    25 ms against 7.5), and attention is a small share of the FLOPs.
    """
    if q.dtype == torch.bfloat16 and q.device.type == "cpu" and torch.is_grad_enabled():
        with torch.autocast("cpu", enabled=False):
            y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask, dropout_p=dropout_p)
        return y.to(q.dtype)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout_p)


class CausalTemporalAttention(nn.Module):
    """Self-attention over actions with the CTA mask and a K/V cache.

    The queries' own keys come after ``past_kv`` (the cached history), so the
    key order is ``[cached history, uncached history, targets]``: the order
    of the mask's columns.

    Example:
        >>> import torch
        >>> cta = CausalTemporalAttention(d_model=32, n_heads=4)
        >>> x = torch.randn(2, 6, 32)
        >>> mask = cta_mask(torch.ones(2, 4, dtype=torch.bool), n_targets=2, chunk=2)
        >>> y, k, v = cta(x, mask)
        >>> y.shape, k.shape
        (torch.Size([2, 6, 32]), torch.Size([2, 4, 6, 8]))
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def forward(self, x, mask, past_kv=None):
        """x: (B, T, D); mask: (B, T, S+T); past_kv: (k, v), each (B, H, S, d).

        Returns the output (B, T, D) and the queries' own k and v, each
        (B, H, T, d): three tensors, so a ``TensorDictModule`` can name them.
        """
        B, T, D = x.shape
        H = self.n_heads
        q, k, v = self.qkv(x).split(D, dim=2)                                 # (B, T, D) x3
        q = q.view(B, T, H, D // H).transpose(1, 2)                           # (B, H, T, d)
        k = k.view(B, T, H, D // H).transpose(1, 2)                           # (B, H, T, d)
        v = v.view(B, T, H, D // H).transpose(1, 2)                           # (B, H, T, d)
        k_all, v_all = k, v
        if past_kv is not None:
            k_all = torch.cat([past_kv[0], k], dim=2)                         # (B, H, S+T, d)
            v_all = torch.cat([past_kv[1], v], dim=2)                         # (B, H, S+T, d)
        p = self.dropout if self.training else 0.0
        y = _attention(q, k_all, v_all, mask[:, None], p)                      # (B, H, T, d)
        y = y.transpose(1, 2).reshape(B, T, D)                                # (B, T, D)
        return self.proj(y), k, v


class VisualActionCrossAttention(nn.Module):
    """Cross-attention from action tokens to the memory ``[t_emb, obs tokens]``.

    Example:
        >>> import torch
        >>> vaca = VisualActionCrossAttention(d_model=32, n_heads=4)
        >>> vaca(torch.randn(3, 5, 32), torch.randn(3, 3, 32)).shape
        torch.Size([3, 5, 32])
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def project(self, memory):
        """Keys and values of a memory: (N, S, D) -> (k, v), each (N, H, S, d)."""
        N, S, D = memory.shape
        H = self.n_heads
        k, v = self.kv(memory).split(D, dim=2)                                # (N, S, D) x2
        return (k.view(N, S, H, D // H).transpose(1, 2),                      # (N, H, S, d)
                v.view(N, S, H, D // H).transpose(1, 2))                      # (N, H, S, d)

    def forward(self, x, memory=None, memory_kv=None):
        """x: (N, T, D) queries; memory (N, S, D), or its projection ``memory_kv``. Returns (N, T, D)."""
        N, T, D = x.shape
        H = self.n_heads
        q = self.q(x).view(N, T, H, D // H).transpose(1, 2)                   # (N, H, T, d)
        k, v = self.project(memory) if memory_kv is None else memory_kv       # (N, H, S, d) x2
        p = self.dropout if self.training else 0.0
        y = _attention(q, k, v, dropout_p=p)                                  # (N, H, T, d)
        return self.proj(y.transpose(1, 2).reshape(N, T, D))                  # (N, T, D)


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


class CausalActionBlock(nn.Module):
    """One block of the paper's Causal Action Generation module: CTA, VACA, MLP."""

    def __init__(self, d_model: int, n_heads: int, mlp_ratio: int = 4, dropout: float = 0.0):
        super().__init__()
        self.ln_cta = nn.LayerNorm(d_model)
        self.cta = CausalTemporalAttention(d_model, n_heads, dropout)
        self.ln_vaca = nn.LayerNorm(d_model)
        self.vaca = VisualActionCrossAttention(d_model, n_heads, dropout)
        self.ln_mlp = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, mlp_ratio * d_model), Mish(),
            nn.Linear(mlp_ratio * d_model, d_model), nn.Dropout(dropout),
        )
        self.drop = nn.Dropout(dropout)

    def forward(self, x, n_history, chunk, history_memory, target_memory, mask, past_kv=None):
        """x: (B, n_history + M, D), the uncached history then the targets.

        history_memory: (B * n_history / chunk, S, D), one memory per history
        chunk; target_memory: (B, S, D), or its VACA projection (k, v).
        Returns x and this layer's (k, v) of the history part, each
        (B, H, n_history, d).
        """
        h, k, v = self.cta(self.ln_cta(x), mask, past_kv)
        x = x + self.drop(h)
        x = x + self.drop(self._vaca(self.ln_vaca(x), n_history, chunk, history_memory, target_memory))
        x = x + self.mlp(self.ln_mlp(x))
        return x, (k[:, :, :n_history], v[:, :, :n_history])

    def _vaca(self, x, n_history, chunk, history_memory, target_memory):
        B, T, D = x.shape
        if isinstance(target_memory, tuple):
            targets = self.vaca(x[:, n_history:], memory_kv=target_memory)    # (B, M, D)
        else:
            targets = self.vaca(x[:, n_history:], target_memory)              # (B, M, D)
        if n_history == 0:
            return targets
        chunks = x[:, :n_history].reshape(-1, chunk, D)                       # (B * n_chunks, c, D)
        history = self.vaca(chunks, history_memory).reshape(B, n_history, D)  # (B, n_history, D)
        return torch.cat([history, targets], dim=1)                           # (B, T, D)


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
    """P causal action blocks over ``[history, targets]`` with a cyclic temporal embedding.

    A token at absolute env step ``s`` gets ``E[(s + offset) mod period]``;
    history slot ``i`` of ``L`` sits at step ``step - L + i`` and target ``j``
    at ``step + j``, where ``step`` is the env step of the first target.

    One call serves training, uncached sampling (``past_kv=None``, all the
    history recomputed) and cached sampling (``past_kv`` holds the first
    ``n_cached`` history slots; ``history`` holds only the rest).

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

    def __init__(self, action_dim: int, config):
        super().__init__()
        D = config.d_model
        self.config = config
        self.action_in = nn.Linear(action_dim, D)
        self.temporal_embedding = nn.Parameter(cyclic_sinusoids(config.cyclic_period, D))
        self.timestep_embedding = nn.Sequential(
            SinusoidalEmbedding(D), nn.Linear(D, 4 * D), Mish(), nn.Linear(4 * D, D)
        )
        self.blocks = nn.ModuleList(
            CausalActionBlock(D, config.n_heads, config.mlp_ratio, config.dropout)
            for _ in range(config.n_layers)
        )
        self.ln_out = nn.LayerNorm(D)
        self.action_out = nn.Linear(D, action_dim)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module):
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            nn.init.zeros_(module.bias)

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

    def target_memory_kv(self, timesteps, obs_tokens):
        """Each layer's VACA keys and values of the targets' memory, for every denoising step at once.

        The observation does not change during an AR step and the timesteps
        are the schedule's, so this is computed once per AR step instead of
        once per denoising step and layer. Returns one tensor
        (K, layers, 2, B, H, 1 + T_mem, d): a single input per denoising
        step keeps a compiled step's guards few.
        """
        K, (B, T, D) = timesteps.shape[0], obs_tokens.shape
        t_emb = self.timestep_embedding(timesteps)                            # (K, D)
        memory = torch.cat([t_emb[:, None, None].expand(K, B, 1, D),
                            obs_tokens[None].expand(K, B, T, D)], dim=2)      # (K, B, 1 + T_mem, D)
        memory = memory.reshape(K * B, T + 1, D)                              # (K * B, S, D)
        kv = [torch.stack(block.vaca.project(memory)) for block in self.blocks]  # (2, K * B, H, S, d) per layer
        kv = torch.stack(kv)                                                  # (layers, 2, K * B, H, S, d)
        kv = kv.view(*kv.shape[:2], K, B, *kv.shape[3:])                      # (layers, 2, K, B, H, S, d)
        return kv.permute(2, 0, 1, 3, 4, 5, 6)                                # (K, layers, 2, B, H, S, d)

    def forward(self, targets, timestep, obs_tokens, history, history_mask, history_obs_tokens,
                step, offset=None, past_kv=None, target_memory_kv=None, mask=None, need_kv=True):
        """Predict the clean targets (or their noise) and the history K/V.

        Args:
            targets: (B, M, A) noisy targets.
            timestep: (B,) diffusion timesteps of the targets (None when
                ``target_memory_kv``, which carries them, is given).
            obs_tokens: (B, T_mem, D) the current observation's tokens.
            history: (B, L - n_cached, A) the history actions to compute.
            history_mask: (B, L) which of all L slots hold an action.
            history_obs_tokens: (B, (L - n_cached) / c, T_mem, D), each chunk's observation.
            step: (B,) env step of the first target.
            offset: (B,) cyclic offset (training) or None.
            past_kv: (B, layers, 2, H, n_cached, d) cached history K/V or None.
            target_memory_kv: this step's (layers, 2, B, H, S, d) slice of
                :meth:`target_memory_kv` (sampling); None computes it here.
            mask: the CTA mask, when the caller built it already.
            need_kv: False skips returning the history K/V.

        Returns:
            prediction (B, M, A) and the computed history's K/V
            (B, layers, 2, H, L - n_cached, d).
        """
        c = self.config.chunk
        B, M, _ = targets.shape
        L = history_mask.shape[1]
        n_hist = history.shape[1]
        n_cached = L - n_hist
        x = torch.cat([
            self.embed(history, step - n_hist, offset),                       # (B, n_hist, D)
            self.embed(targets, step, offset),                                # (B, M, D)
        ], dim=1)                                                             # (B, n_hist + M, D)
        if target_memory_kv is None:
            target_memory = [self.memory(timestep, obs_tokens)] * len(self.blocks)  # (B, 1 + T_mem, D)
        else:
            target_memory = [(kv[0], kv[1]) for kv in target_memory_kv]       # (B, H, S, d) x2 per layer
        history_memory = None
        if n_hist:
            chunk_obs = history_obs_tokens.reshape(-1, *history_obs_tokens.shape[2:])  # (B * n_chunks, T_mem, D)
            t0 = torch.zeros(chunk_obs.shape[0], dtype=torch.long, device=x.device)
            history_memory = self.memory(t0, chunk_obs)                       # (B * n_chunks, 1 + T_mem, D)
        if mask is None:
            mask = cta_mask(history_mask, M, c, n_cached)                     # (B, n_hist + M, L + M)
        new_kv = []
        for i, block in enumerate(self.blocks):
            past = None if past_kv is None else (past_kv[:, i, 0], past_kv[:, i, 1])
            x, (k, v) = block(x, n_hist, c, history_memory, target_memory[i], mask, past)
            if need_kv:
                new_kv.append(torch.stack([k, v], dim=1))                     # (B, 2, H, n_hist, d)
        prediction = self.action_out(self.ln_out(x[:, n_hist:]))              # (B, M, A)
        return prediction, (torch.stack(new_kv, dim=1) if need_kv else None)  # (B, layers, 2, H, n_hist, d)
