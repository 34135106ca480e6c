"""CDPActor: the stateful actor that runs a CausalDiffusionPolicy in TorchRL envs and collectors.

The actor reads its state at the root of the tensordict and writes the new
state back to the root, in place of the one it read; ``step_mdp`` carries the
root on to the next step, ``make_tensordict_primer()`` gives the env the specs
and zeros for it, and ``InitTracker``'s ``"is_init"`` says which envs were
reset. Unlike TorchRL's ``LSTMModule`` (read the root, write ``"next"``) a
collected frame so holds one copy of the state, not two: at the default size
the state is the largest thing a frame holds. The primer registers it as an
env *state* (an input, at the root) and not as an observation, so the specs,
``fake_tensordict()``, collectors' buffers and ``check_env_specs`` all expect
it at the root only. The state a frame holds is the one *after* its action:
frame ``t``'s ``("cdp", "step")`` is ``t + 1`` steps since the reset.

Why not ``MultiStepActorWrapper``? It replays a chunk of actions, but keeps
nothing else: the executed actions, each chunk's observation tokens and the
per-layer K/V of the history, which CDP conditions on, would be lost at
every step. CDPActor carries all of it in the tensordict.

One env step, per env:

- at a chunk boundary (``step % chunk == 0``) the current observation's
  tokens become the observation of the history chunk that starts now;
- if the queue is empty (``step % n_valid == 0``) an AR step runs, for those
  envs only: the chunks executed since the last AR step are computed in the
  first denoising step, beside the K/V cache of the older ones, and the
  ``n_valid`` new actions fill the queue;
- the first queued action is executed and appended to the history.

The state holds only what the next AR step reads (see ``docs/design.md``,
"Actor state"): the K/V of the ``L - n_valid`` history slots that stay in
the window, and the observation tokens of the chunks not cached yet, both
in the dtype the step computes in. At the default size that is ~100 KB an
env in bfloat16 (~200 KB in float32), once per collected frame.
"""
from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import TensorDictPrimer

from .policy import CausalDiffusionPolicy, observation_shapes

__all__ = ["CDPActor", "STATE_KEYS", "exclude_state"]

STATE_KEYS = ("action_history", "history_mask", "chunk_obs", "kv_cache", "action_queue", "step")


def exclude_state(tensordict: TensorDictBase) -> TensorDictBase:
    """The tensordict without the actor's ``"cdp"`` state (at the root, and under ``"next"`` if a step put one there).

    Use it as a replay buffer transform or a collector ``postproc``; keep
    the state by not applying it.
    """
    return tensordict.exclude("cdp", ("next", "cdp"))


class _CDPPrimer(TensorDictPrimer):
    """A primer for a state that lives at the root only; it also checks that the env fits the policy.

    ``TensorDictPrimer`` registers its keys as observations and as states, and
    copies them from the root to ``"next"`` at every step, which is one copy
    too many for CDPActor (it writes its new state at the root): here they
    are states only, and a step leaves ``"next"`` alone. It stays a
    ``TensorDictPrimer`` (so collectors' primer detection and ``reset``'s zeros
    work as for any primer) and overrides only ``Transform``'s documented hooks
    (``transform_*_spec``, ``_step``, ``_inv_call``); nothing of the primer's own
    internals is called, so a torchrl minor release that reorganises them leaves
    it working (``tests/test_actor.py`` runs it on the newest torchrl the pins allow).
    """

    def __init__(self, primers, policy_keys, obs_shapes, obs_frames, action_dim, **kwargs):
        super().__init__(primers, **kwargs)
        self._policy_keys = policy_keys
        self._obs_shapes = obs_shapes
        self._obs_frames = obs_frames
        self._action_dim = action_dim

    def transform_output_spec(self, output_spec):
        obs_spec = output_spec["full_observation_spec"]
        found = observation_shapes(obs_spec, self._obs_frames, [k for k in self._policy_keys if k in obs_spec.keys(True, True)])
        missing = [k for k in self._policy_keys if k not in found]
        if missing:
            raise KeyError(f"CDPActor: the env has no observation {missing} that the policy reads "
                           f"(env observations: {list(obs_spec.keys(True, True))})")
        for key, shape in found.items():
            if tuple(shape) != tuple(self._obs_shapes[key]):
                raise ValueError(f"CDPActor: env observation {key!r} has frames of shape {list(shape)}, "
                                 f"the policy expects {list(self._obs_shapes[key])}")
        return super().transform_output_spec(output_spec)

    def transform_observation_spec(self, observation_spec):
        return observation_spec  # the state is not an observation: "next" never holds it

    def _step(self, tensordict, next_tensordict):
        return next_tensordict  # no root -> "next" copy: step_mdp keeps the root's state

    def _inv_call(self, tensordict):
        # The env never reads the actor's state: keep it out of the step the base env takes. A batched env
        # indexes every key of its input once per worker, and with the state's keys that cost 40 % of a
        # collector's frames/s at no model compute (benchmarks/collector.py).
        tensordict = tensordict.exclude("cdp", ("next", "cdp"))
        nxt = tensordict.get("next", None)
        if nxt is not None and nxt.is_empty():  # a ParallelEnv refuses an empty "next"
            tensordict = tensordict.exclude("next")
        return tensordict

    def transform_input_spec(self, input_spec):
        action_spec = input_spec["full_action_spec"]
        if "action" not in action_spec.keys():
            raise KeyError(f"CDPActor: the env has no 'action' in its action spec ({list(action_spec.keys())})")
        dim = action_spec["action"].shape[-1]
        if dim != self._action_dim:
            raise ValueError(f"CDPActor: the env's 'action' has {dim} dims, the policy acts in {self._action_dim}")
        state = input_spec["full_state_spec"]
        if state is None:
            state = Composite(shape=input_spec.shape, device=input_spec.device)
        if tuple(self.primers.shape) != tuple(state.shape):   # one state per env of a batched env
            self.primers = self.primers.expand(*state.shape, *self.primers.shape)
        state.update(self.primers.clone().to(state.device))
        input_spec["full_state_spec"] = state
        return input_spec


class CDPActor(TensorDictModuleBase):
    """Runs a :class:`CausalDiffusionPolicy` step by step, with its state in the tensordict.

    Args:
        policy: the policy.
        use_cache: keep the history's per-layer K/V in ``("cdp", "kv_cache")``
            (the paper's cache sharing). ``False`` recomputes the history at
            every denoising step; both give the same actions when the
            policy's mask keeps history rows in their chunk (CTA). The
            default, ``None``, caches exactly then, and recomputes for a mask
            whose cache would go stale (``temporal_mask="causal"``);
            ``True`` with such a mask caches anyway, as an approximation.
        cache_dtype: dtype of the stored cache and chunk tokens. The
            default, ``None``, is the dtype the policy's step computes in
            (``policy.sampler.compute_dtype``, read when the primer is made:
            bfloat16 after ``optimize_for_inference(torch.bfloat16)``), which
            loses nothing the step keeps; ``torch.bfloat16`` under a float32
            step halves the state at the cost of exactness.
        check_finite: refuse a NaN or infinite observation with an error that
            names the key and the env, before any state is written (one host
            sync a step); the actor also never writes a non-finite action into
            its history or cache. ``False`` skips the observation check.

    State keys (per env, all under ``"cdp"``), with ``n_new = min(n_valid, L)``
    the history slots each AR step computes: ``action_history`` [L, A]
    normalised executed actions; ``history_mask`` [L]; ``chunk_obs``
    [n_new/c, T_mem, D] the observation tokens of the newest chunks, the
    ones not in the cache (all ``L/c`` chunks without a cache);
    ``kv_cache`` [layers, 2, H, L - n_new, d_head], the K/V of the slots
    the next AR step keeps; ``action_queue`` [n_valid, A], the current chunk
    (entries ``step % n_valid`` onwards not executed yet); ``step`` [1].

    Deterministic actions: under ``set_exploration_type(DETERMINISTIC)``
    each AR step starts from zero noise (see
    :func:`cdp.modules.diffusion.initial_noise`); ``RANDOM``, or no mode, samples.

    Example:
        >>> import torch
        >>> from torchrl.envs import GymEnv, InitTracker, TransformedEnv, UnsqueezeTransform, CatFrames
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from tensordict import TensorDict
        >>> from cdp import CDPConfig, CausalDiffusionPolicy, CDPActor
        >>> cfg = CDPConfig(history=8, d_model=32, n_layers=2)
        >>> policy = CausalDiffusionPolicy.from_specs(
        ...     Composite(observation=Unbounded(shape=(2, 5))), Bounded(-1, 1, shape=(3,)), cfg).eval()
        >>> actor = CDPActor(policy)
        >>> td = actor.make_tensordict_primer().primers.zero()   # the state of a fresh env
        >>> td.update({"observation": torch.randn(2, 5), "is_init": torch.ones(1, dtype=torch.bool)})
        TensorDict(...)
        >>> td = actor(td)
        >>> td["action"].shape, td["cdp", "step"]   # the new state, in place of the one read
        (torch.Size([3]), tensor([1]))
    """

    def __init__(self, policy: CausalDiffusionPolicy, use_cache: bool | None = None,
                 cache_dtype: torch.dtype | None = None, check_finite: bool = True):
        super().__init__()
        if use_cache is None:
            use_cache = policy.sampler.transformer.cache_exact
        elif use_cache and not policy.sampler.transformer.cache_exact:
            # Kept possible (it is how the CTA ablation shows the stale cache), never silent.
            warnings.warn(f"CDPActor: use_cache=True on temporal_mask={policy.config.temporal_mask!r}: this cache "
                          "is not exact, so the actions drift from the model's; use_cache=None caches only where "
                          "exact", stacklevel=2)
        self.policy = policy
        self.use_cache = use_cache
        self.check_finite = check_finite
        self.cache_dtype = cache_dtype
        self.config = policy.config
        self.n_tokens = policy.n_tokens
        self.state_keys = [k for k in STATE_KEYS if use_cache or k != "kv_cache"]
        cfg = policy.config
        # History slots an AR step computes: those executed since the previous one, the rest come cached.
        self.n_new = min(cfg.n_valid, cfg.history) if use_cache else cfg.history
        state = [("cdp", k) for k in self.state_keys]
        self.in_keys = [*policy.obs_keys, *state, "is_init"]
        self.out_keys = ["action", *state]
        self._warned_train = False
        # Checked at every step: plain shapes, not specs, which cost more to build than the step's bookkeeping.
        self._state_shapes = {k: tuple(spec.shape) for k, spec in self.state_specs().items()}

    # -- specs ---------------------------------------------------------------
    def state_specs(self) -> dict:
        cfg, A = self.config, self.policy.action_dim
        dtype = self.state_dtype
        specs = {
            "action_history": Unbounded(shape=(cfg.history, A)),
            "history_mask": Unbounded(shape=(cfg.history,), dtype=torch.bool),
            "chunk_obs": Unbounded(shape=(self.n_new // cfg.chunk, self.n_tokens, cfg.d_model), dtype=dtype),
            "kv_cache": Unbounded(shape=(cfg.n_layers, 2, cfg.n_heads, cfg.history - self.n_new, cfg.d_head),
                                  dtype=dtype),
            "action_queue": Unbounded(shape=(cfg.n_valid, A)),
            "step": Unbounded(shape=(1,), dtype=torch.int64),
        }
        return {k: specs[k] for k in self.state_keys}

    @property
    def state_dtype(self) -> torch.dtype:
        """dtype of ``kv_cache`` and ``chunk_obs``: ``cache_dtype``, else the policy's compute dtype now."""
        return self.cache_dtype or self.policy.sampler.compute_dtype

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The ``TensorDictPrimer`` that registers the state in the env's specs (zeros at reset).

        Attaching it also checks that the env's observations and action fit
        the policy. Make it after ``optimize_for_inference``: the state's
        dtype is the step's (:attr:`state_dtype`) at this call.
        """
        primers = Composite({"cdp": Composite(self.state_specs())})
        return _CDPPrimer(primers, self.policy.obs_keys, self.policy.obs_shapes, self.config.obs_frames,
                          self.policy.action_dim, expand_specs=True)

    def bytes_per_frame(self) -> int:
        """Bytes of ``"cdp"`` state one collected frame holds (one copy, at the root)."""
        return sum(s.shape.numel() * s.dtype.itemsize for s in self.state_specs().values())

    # -- stepping ------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        policy = self.policy
        if policy.training and cfg.dropout > 0 and not self._warned_train:
            # A loaded checkpoint is in train mode, as every torch module: its actions would be dropout noise.
            self._warned_train = True
            warnings.warn("CDPActor: the policy is in train mode (dropout on), so its actions are perturbed by "
                          "dropout; call policy.eval() before acting", stacklevel=2)
        dev = policy.device
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) != 1 else tensordict
        B = flat.batch_size[0]
        if self.check_finite:
            self._check_observations(flat)
        state = self._read_state(flat, B, dev)
        hist, mask, chunk_obs, queue, step = (state[k] for k in ("action_history", "history_mask", "chunk_obs",
                                                                 "action_queue", "step"))
        kv = state.get("kv_cache")
        pos = step.squeeze(-1)                                                # (B,)
        need_ar = pos.remainder(cfg.n_valid) == 0
        at_chunk = pos.remainder(cfg.chunk) == 0
        # One host sync per mask; envs in lockstep (all rows) skip the gather/scatter of rows.
        n_chunk, n_ar = int(at_chunk.sum()), int(need_ar.sum())
        obs_tokens = None
        if n_chunk == B:
            obs_tokens = policy.encode(flat.select(*policy.obs_keys).to(dev))  # (B, T_mem, D)
        elif n_chunk:
            idx = at_chunk.nonzero().squeeze(-1)
            obs = flat.select(*policy.obs_keys)[idx].to(dev)
            obs_tokens = torch.zeros(B, self.n_tokens, cfg.d_model, device=dev)
            obs_tokens = obs_tokens.index_copy(0, idx, policy.encode(obs))    # (B, T_mem, D)
        if n_ar == B:
            queue, kv = self._ar_step(None, obs_tokens, hist, mask, chunk_obs, pos, queue, kv)
        elif n_ar:
            idx = need_ar.nonzero().squeeze(-1)
            queue, kv = self._ar_step(idx, obs_tokens, hist, mask, chunk_obs, pos, queue, kv)
        action_n = queue[torch.arange(B, device=dev), pos.remainder(cfg.n_valid)]   # (B, A)
        new = {
            "action_history": torch.cat([hist[:, 1:], action_n[:, None]], dim=1),
            "history_mask": torch.cat([mask[:, 1:], torch.ones_like(mask[:, :1])], dim=1),
            "chunk_obs": chunk_obs,
            "action_queue": queue,
            "step": step + 1,
        }
        if cfg.history == 0:
            new["action_history"], new["history_mask"] = hist, mask
        elif obs_tokens is not None:
            rolled = torch.cat([chunk_obs[:, 1:], obs_tokens[:, None].to(chunk_obs.dtype)], dim=1)  # (B, n, T_mem, D)
            new["chunk_obs"] = torch.where(at_chunk[:, None, None, None], rolled, chunk_obs)
        if self.use_cache:
            new["kv_cache"] = kv
        action = policy.normalizer.unnormalize("action", action_n)
        out = flat.empty()
        out.set("action", action.to(flat.device) if flat.device is not None else action)
        for key, value in new.items():
            out.set(("cdp", key), value)
        out = out.reshape(batch) if len(batch) != 1 else out
        return tensordict.update(out)

    def _ar_step(self, idx, obs_tokens, hist, mask, chunk_obs, pos, queue, kv):
        """An AR step for the envs ``idx`` (None: all of them)."""
        cfg = self.config
        sampler = self.policy.sampler

        def rows(x):
            return x if idx is None else x[idx]

        def put(x, new):
            return new if idx is None else x.index_copy(0, idx, new)

        # The cache holds the slots that stay in the window; the n_new newest are computed in the first step.
        n = None if idx is None else idx.shape[0]
        if idx is not None and sampler._compiled is not None:
            # Envs out of phase (an episode ended early) need AR steps for some rows only. A compiled step
            # compiles each batch size anew (tens of seconds, unlogged inside an episode, and toward the
            # recompile limit), so it runs at the full batch with the first row repeated, and keeps n rows:
            # rows are independent, and at a few rows the step costs the same.
            idx = torch.cat([idx, idx[:1].expand(obs_tokens.shape[0] - n)])
        past = rows(kv) if self.use_cache else None
        targets, new_kv = sampler.sample(rows(obs_tokens), rows(hist), rows(mask), rows(chunk_obs).to(obs_tokens.dtype),
                                         rows(pos), past_kv=past)
        if n is not None:
            idx, targets, new_kv = idx[:n], targets[:n], None if new_kv is None else new_kv[:n]
        bad = ~torch.isfinite(targets).flatten(1).all(1)                      # (B_ar,)
        if bool(bad.any()):  # one sync per AR step; the error leaves every state untouched (out of place)
            rows_bad = bad.nonzero().reshape(-1)
            envs = (rows_bad if idx is None else idx[rows_bad]).tolist()
            raise FloatingPointError(f"CDPActor: the policy produced non-finite actions for env(s) {envs}; its "
                                     "weights or normaliser are not finite (a NaN-trained checkpoint?)")
        queue = put(queue, targets[:, : cfg.n_valid])
        if self.use_cache:
            # Keep what the next AR step reads: its window drops the oldest n_valid slots.
            kv = put(kv, new_kv[..., new_kv.shape[-2] - kv.shape[-2]:, :].to(kv.dtype))
        return queue, kv

    def _check_observations(self, flat: TensorDictBase) -> None:
        keys = [k for k in self.policy.obs_keys if flat.get(k).is_floating_point()]
        if not keys:
            return
        finite = torch.stack([torch.isfinite(flat.get(k)).flatten(1).all(1) for k in keys])  # (keys, B)
        if bool(finite.all()):
            return
        k, env = (~finite).nonzero()[0].tolist()
        raise FloatingPointError(f"CDPActor: observation {keys[k]!r} of env {env} is not finite (NaN or inf); "
                                 "nothing was written to the actor's state")

    def _read_state(self, flat: TensorDictBase, B: int, dev) -> dict:
        is_init = flat.get("is_init", None)
        if is_init is None:
            raise KeyError("CDPActor: 'is_init' is missing; append torchrl.envs.InitTracker() to the env")
        reset = is_init.to(dev).reshape(B)
        state, specs = {}, None
        for key, shape in self._state_shapes.items():
            value = flat.get(("cdp", key), None)
            if value is None:
                if not bool(reset.all()):
                    raise KeyError(
                        f"CDPActor: state ('cdp', {key!r}) is missing from the tensordict of a step that is not a "
                        "reset. The actor writes its state at the root, not under 'next': go to the next step with "
                        "torchrl.envs.utils.step_mdp(env.step(td)) or env.step_and_maybe_reset(td) (as env.rollout "
                        "and collectors do), not env.step(td)['next']; and append actor.make_tensordict_primer() "
                        "and InitTracker() to the env (or pass auto_register_policy_transforms=True to the collector)."
                    )
                # A fresh env's state: what the primer gives at reset. A batched env whose workers hold the
                # primer returns observations only from reset, so its first tensordict has no state.
                specs = specs or self.state_specs()
                value = specs[key].zero((B,)).to(dev)
            value = value.to(dev)
            if tuple(value.shape[1:]) != shape:
                raise ValueError(f"CDPActor: state ('cdp', {key!r}) has shape {list(value.shape[1:])} per env, "
                                 f"expected {list(shape)}")
            state[key] = value
        if reset.any():
            for key, value in state.items():
                state[key] = value.masked_fill(reset.view((B,) + (1,) * (value.dim() - 1)), 0)
        return state
