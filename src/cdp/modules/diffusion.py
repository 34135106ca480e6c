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
import logging
import math
import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl.envs.utils import ExplorationType, exploration_type

from ..inference import compile as _compile
# Kept importable from here, where they lived before cdp.inference (the compiling machinery's package):
from ..inference.cpu import isa_caps, usable_cores  # noqa: F401
from ..inference.harness import busy_core, steady_ar_step  # noqa: F401
from ..inference.kernels import AUTOTUNE, cpp_gemm_template  # noqa: F401
from ..inference.threads import choose_threads  # noqa: F401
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




def _packed(t: torch.Tensor) -> torch.Tensor:
    """``t`` with the strides of a new tensor of its shape (copied only if it has others).

    Dynamo guards a compiled graph on its inputs' strides, of size-1 and size-0 dims too, where
    ``contiguous()`` returns a view as it is (a batch-1 view, the empty cache of ``history == n_valid``).
    """
    strides, step = [], 1
    for size in reversed(t.shape):
        strides.append(step)
        step *= max(size, 1)
    return t if t.stride() == tuple(reversed(strides)) else t.clone(memory_format=torch.contiguous_format)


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
        self._int8 = None  # optimize_for_inference(weights="int8"): the int8 copy the compiled step runs

    @property
    def compute_dtype(self) -> torch.dtype:
        """The dtype the denoising step computes in: the compiled step's autocast dtype, else the weights'."""
        if self._compiled is not None and self._autocast_dtype is not None:
            return self._autocast_dtype
        return self.transformer.action_in.weight.dtype

    @property
    def quantized(self) -> bool:
        """Whether sampling runs the int8 layers of ``optimize_for_inference(weights="int8")``."""
        return self._compiled is not None and self._int8 is not None


    def optimize_for_inference(self, dtype: torch.dtype | str | None = None, batch_sizes=(), n_tokens: int = 2,
                               threads: int | str | None = "auto", weights: str | None = None) -> "DiffusionSampler":
        """Compile the denoising step for sampling, with the weights frozen in; returns ``self``.

        ``dtype``: None (float32), ``torch.bfloat16`` / ``torch.float16`` (the compiled step
        computes in it, the module stays as it is) or ``"auto"`` (bfloat16 only where it is
        native and measured >= 10 % faster here). ``batch_sizes``: compiled at this call.
        ``n_tokens``: observation tokens of those inputs. ``threads``: ``"auto"`` (measured,
        quiet and with a core busy), None (torch's as it is) or a count. ``weights``: ``"float32"``
        (None), ``"int8"`` (the transformer's linear layers on int8 weights and activations,
        :mod:`cdp.inference.quant`; a CPU only) or ``"auto"`` (int8 only where measured >= 10 %
        faster here). Only :meth:`sample`
        uses the compiled step; ``train()`` drops it. How, and what each choice measured:
        :func:`cdp.inference.compile.optimize`.
        """
        return _compile.optimize(self, dtype, batch_sizes, n_tokens, threads, weights)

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
        # A compiled step's graphs are guarded on their inputs' strides and requires_grad: an actor called
        # outside no_grad (its encoder's tokens require grad), or handing in a view of its chunk tokens or of
        # its K/V cache, would compile again, silently, although optimize_for_inference compiled that shape.
        obs_tokens, history, history_obs_tokens = (t.detach() for t in (obs_tokens, history, history_obs_tokens))
        if past_kv is not None:  # an actor keeps the slice of last step's cache that stays in the window: a view
            past_kv = _packed(past_kv.detach())                               # (B, layers, 2, H, l, d)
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
            started = _compile.note_shape(self, (B, L, None if past_kv is None else past_kv.shape[-2],
                                        torch.get_num_threads()), 1 if past_kv is None or n_new == 0 else 2)
        net = self.transformer if not self.quantized else self._int8.transformer  # the net the step runs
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
        if past_kv is not None:
            # Packed: a view's strides depend on how many chunks the caller kept.
            newest_obs = _packed(history_obs_tokens[:, n_obs - n_new // cfg.chunk:])  # (B, n_new/c, T_mem, D)
            empty_obs = newest_obs[:, :0]
        with settings():
            for i in range(len(timesteps)):
                if past_kv is None:
                    x, _ = denoise(x, a_t[i], a_prev[i], obs_tokens, history, history_mask, history_obs_tokens,
                                   step, None, memory[i], mask, False)
                elif i == 0:
                    x, new = denoise(x, a_t[i], a_prev[i], obs_tokens, history[:, L - n_new:], history_mask,
                                     newest_obs, step, past_kv, memory[i], first_mask, True)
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
