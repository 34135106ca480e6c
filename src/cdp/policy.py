"""CausalDiffusionPolicy: encoder -> sampler, with its normaliser, loss and checkpoint."""
from __future__ import annotations

import os
import re
import warnings
import tempfile
from pathlib import Path

import torch
from torch import nn
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Composite
from torchrl.envs.utils import exploration_type

from .config import CDPConfig
from .data.windows import assemble_windows, is_window_sample
from .modules.diffusion import _DETERMINISTIC, DiffusionSampler
from .modules.encoders import ENCODERS, check_observation, frame_kind
from .normalizer import Normalizer

__all__ = ["CausalDiffusionPolicy", "observation_shapes"]

CHECKPOINT_FORMAT = "cdp.CausalDiffusionPolicy"
CHECKPOINT_VERSION = 2  # 2: the blocks are TensorDictSequentials (cta, conditioning, mlp); 1 is read too
ACTION = "action"
ACTION_CHUNK = "action_chunk"
# Keys an env may carry that are not observations for the policy.
_NOT_OBSERVATIONS = {"is_init", "step_count", "success", "done", "terminated", "truncated", "reward",
                     "expert_state"}  # privileged state for scripted experts, never a policy input


def observation_shapes(observation_spec: Composite, obs_frames: int, keys=None) -> dict:
    """Frame shape of each observation key of a spec (its leading dim must be ``obs_frames``).

    Keys default to every float or uint8 leaf outside ``"cdp"`` that is not
    bookkeeping (``is_init``, ``step_count``, ``success``, ...).
    """
    batch = len(observation_spec.shape)
    if keys is None:
        keys = []
        for key in observation_spec.keys(True, True):
            top = key[0] if isinstance(key, tuple) else key
            leaf = key[-1] if isinstance(key, tuple) else key
            dtype = observation_spec[key].dtype
            # Transforms add float leaves that are not observations: RewardSum's "episode_reward", and the like.
            if top == "cdp" or leaf in _NOT_OBSERVATIONS or "reward" in leaf:
                continue
            if dtype.is_floating_point or dtype == torch.uint8:
                keys.append(key)
        if not keys:
            raise ValueError(f"the observation spec has no float or uint8 observation: {list(observation_spec.keys(True, True))}")
        stacked = [k for k in keys if len(observation_spec[k].shape) - batch >= 2
                   and observation_spec[k].shape[batch] == obs_frames]
        if stacked and len(stacked) < len(keys):
            others = {k: list(observation_spec[k].shape[batch:]) for k in keys if k not in stacked}
            raise ValueError(f"cannot tell the observation keys: {stacked} have obs_frames={obs_frames} stacked "
                             f"frames, {others} do not (a key a transform added, or one not frame-stacked); "
                             f"pass obs_keys=[...] to from_specs to say which the policy reads")
    shapes = {}
    for key in keys:
        if key not in observation_spec.keys(True, True):
            raise KeyError(f"observation key {key!r} is not in the observation spec "
                           f"(it has {list(observation_spec.keys(True, True))})")
        shape = tuple(observation_spec[key].shape[batch:])
        if len(shape) < 2 or shape[0] != obs_frames:
            stack = (f"TransformedEnv(env, cdp.envs.FrameStack({{{key!r}: {tuple(shape)}}}, {obs_frames})) "
                     "(or cdp.envs.make_env, which does it)")
            if len(shape) >= 2:  # perhaps frames stacked already, by another count
                advice = (f"if its leading dim holds {shape[0]} stacked frames of {list(shape[1:])}, build the policy "
                          f"with CDPConfig(obs_frames={shape[0]}); if {list(shape)} is one frame, stack "
                          f"{obs_frames} of them with {stack}")
            else:
                advice = f"stack {obs_frames} frames with {stack}"
            raise ValueError(f"observation {key!r} has shape {list(shape)}: the policy needs a leading frame dim of "
                             f"obs_frames={obs_frames}, e.g. [{obs_frames}, ...]; {advice}.")
        frame_kind(shape[1:])
        shapes[key] = shape[1:]
    return shapes


class CausalDiffusionPolicy(TensorDictSequential):
    """A Causal Diffusion Policy: ``encoder -> DiffusionSampler``.

    Called on a tensordict with the observation keys (and, optionally, the
    actor's ``"cdp"`` history state), it writes ``("cdp", "obs_tokens")``,
    the normalised targets ``("cdp", "targets")`` and the ``n_valid``
    actions to execute, ``"action_chunk"``, in env units. Low-dimensional
    observations and actions are normalised to [-1, 1] by
    :attr:`normalizer`, stored with the weights.

    Args:
        encoder: a ``TensorDictModule`` writing ``("cdp", "obs_tokens")``.
        action_dim: A.
        config: the :class:`CDPConfig`.
        obs_shapes: frame shape of each observation key the encoder reads;
            the vectors among them are normalised.

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from cdp import CDPConfig, CausalDiffusionPolicy
        >>> obs_spec = Composite(observation=Unbounded(shape=(2, 39)))
        >>> act_spec = Bounded(-1, 1, shape=(4,))
        >>> cfg = CDPConfig(history=8, d_model=64, n_layers=2)
        >>> policy = CausalDiffusionPolicy.from_specs(obs_spec, act_spec, cfg).eval()
        >>> from tensordict import TensorDict
        >>> td = policy(TensorDict(observation=torch.randn(3, 2, 39), batch_size=[3]))
        >>> td["action_chunk"].shape
        torch.Size([3, 8, 4])
    """

    def __init__(self, encoder, action_dim: int, config: CDPConfig, obs_shapes: dict, sampler=None):
        if not isinstance(config, CDPConfig):
            raise TypeError(f"config must be a CDPConfig, got {type(config).__name__}")
        missing = [k for k in encoder.in_keys if k not in obs_shapes]
        if missing:
            raise ValueError(f"obs_shapes has no frame shape for the encoder's keys {missing}")
        sampler = DiffusionSampler(action_dim, config) if sampler is None else sampler
        if not isinstance(sampler, DiffusionSampler):
            raise TypeError(f"sampler must be a DiffusionSampler, got {type(sampler).__name__}")
        if sampler.config != config or sampler.action_dim != action_dim:
            raise ValueError(f"the sampler was built for {sampler.action_dim}-d actions and another config than the "
                             "policy's; build it with the same action_dim and config")
        # The keys that join the parts: the encoder must write what the sampler reads first.
        tokens = sampler.in_keys[0]
        if tokens not in encoder.out_keys:
            raise ValueError(f"the encoder writes {encoder.out_keys}, but the sampler reads {tokens!r}: give the "
                             f"encoder out_keys=[{tokens!r}]")
        super().__init__(encoder, sampler)
        self.config = config
        self.action_dim = action_dim
        self.obs_shapes = {k: tuple(obs_shapes[k]) for k in encoder.in_keys}
        self.state_keys = [k for k, s in self.obs_shapes.items() if len(s) == 1]
        dims = {ACTION: action_dim, **{k: self.obs_shapes[k][0] for k in self.state_keys}}
        self.normalizer = Normalizer([ACTION, *self.state_keys], dims)
        self.out_keys = [*self.out_keys, ACTION_CHUNK]  # written by forward, after the sampler
        self._check_encoder_width(tokens)

    def _check_encoder_width(self, tokens_key) -> None:
        """Run the encoder once on zeros: its tokens must be ``[T_mem, d_model]`` (else the first forward fails
        deep in the sampler with torch's "expanded size" error)."""
        encoder = self.encoder
        was_training = encoder.training
        with torch.no_grad(), torch.random.fork_rng(devices=[]):  # a dry run: no gradient, no RNG consumed
            encoder.eval()
            try:
                out = encoder(self.example_observation(1)).get(tokens_key)
            finally:
                encoder.train(was_training)
        width, d_model = out.shape[-1], self.config.d_model
        if out.dim() < 3 or width != d_model:
            # A plain TensorDictModule is named by the module it wraps; cdp's encoders by their own class.
            inner = encoder.module if type(encoder) is TensorDictModule else encoder
            raise ValueError(f"the encoder {type(inner).__name__} writes {tokens_key!r} of shape {list(out.shape)} "
                             f"(batch 1): tokens {width} wide, but the sampler's d_model is {d_model}; build the "
                             f"encoder with width {d_model} (or CDPConfig(d_model={width}))")

    # -- parts ---------------------------------------------------------------
    @property
    def encoder(self):
        return self.module[0]

    @property
    def sampler(self) -> DiffusionSampler:
        return self.module[1]

    def optimize_for_inference(self, dtype: torch.dtype | str | None = None, batch_sizes=(),
                               threads: int | str | None = "auto",
                               weights: str | None = None) -> "CausalDiffusionPolicy":
        """Compile the denoising step with the weights frozen in (see :meth:`DiffusionSampler.optimize_for_inference`).

        For deployment and evaluation, after training: 2.5-3x faster AR
        steps at batch 1 on a Zen 4 CPU (``benchmarks/results/official_zen4.md``),
        2.3x with ``dtype=torch.bfloat16`` on a CPU with AMX
        (``benchmarks/results/kv_cache.md``), with the policy,
        its inputs and outputs still float32; an actor made afterwards keeps
        its K/V cache and chunk tokens in the step's bfloat16 (half the
        state per frame). Each new batch size compiles once, at its first AR
        step, or at this call for the ``batch_sizes`` given (``(1,)`` for one
        robot, the number of envs for a collector in lockstep); each compile
        is logged with its time, and a shape past Dynamo's recompile limit
        warns that it runs eager. On a CPU torch's (process-wide) thread count
        is set to the fewest threads within 10 % of the fastest AR step,
        measured at this call, quiet and with another process busy on one
        core, by the slower of the two (``threads=None`` keeps it, an int sets it);
        a later change of it (a ``ParallelEnv`` starting its workers) compiles
        every shape again, with a warning;
        float32 linear layers 64 wide or more run on Inductor's C++ GEMM
        template, bfloat16 ones on whichever of it and oneDNN autotuning
        finds faster. ``dtype="auto"`` compiles float32 and, where the CPU or
        GPU has native bfloat16, bfloat16 too, and keeps bfloat16 only if
        its AR step is at least 10 % faster (read the choice back as
        ``policy.sampler.compute_dtype``). ``weights="int8"`` runs the
        transformer's linear layers on int8 weights (per output channel)
        and int8 activations (per row, at each call), on a CPU: 0.46x
        float32's AR step at batch 1 on an AVX-512 VNNI EPYC, actions within
        0.01 (normalised) of float32's on trained checkpoints
        (``benchmarks/results/int8*.md``); refused where this CPU's int8
        product is not exact (x86 without VNNI). The policy and its state
        dict stay float32. ``weights="auto"`` compiles both and keeps int8
        only where it is >= 10 % faster here.
        """
        self.eval()
        self.sampler.optimize_for_inference(dtype, batch_sizes=batch_sizes, n_tokens=self.n_tokens, threads=threads,
                                            weights=weights)
        return self

    @property
    def obs_keys(self) -> list:
        return list(self.encoder.in_keys)

    @property
    def device(self) -> torch.device:
        return self.sampler.schedule.alphas_cumprod.device  # a buffer that moves with the module; no parameter walk

    @property
    def n_tokens(self) -> int:
        """Observation tokens per step, T_mem."""
        n = getattr(self.encoder, "n_tokens", None)
        if n is None:
            td = self.example_observation(1)
            n = self.encoder(td)[("cdp", "obs_tokens")].shape[-2]
        return int(n)

    def example_observation(self, batch: int = 1) -> TensorDict:
        """Zeros with every observation key, for dry runs."""
        T = self.config.obs_frames
        return TensorDict({k: torch.zeros(batch, T, *s, device=self.device) for k, s in self.obs_shapes.items()},
                          batch_size=[batch])

    # -- construction --------------------------------------------------------
    @classmethod
    def from_dataset(cls, dataset, config: CDPConfig | None = None, encoder=None,
                     seed: int | None = None) -> "CausalDiffusionPolicy":
        """Build a policy for a :class:`~cdp.data.DemoDataset`'s observations and actions, with no env:
        the specs :meth:`from_specs` takes, read from the stored frames (``obs_frames`` of each).

        Example:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from cdp import CDPConfig, CausalDiffusionPolicy
            >>> from cdp.data import DemoDataset
            >>> frames = TensorDict(observation=torch.randn(6, 5), action=torch.randn(6, 2),
            ...                     episode=torch.zeros(6, dtype=torch.long), step=torch.arange(6), batch_size=[6])
            >>> ds = DemoDataset(frames, {"obs_keys": ["observation"]})
            >>> cfg = CDPConfig(history=4, chunk=4, n_valid=4, n_redundant=0, d_model=32, n_layers=1)
            >>> CausalDiffusionPolicy.from_dataset(ds, cfg).obs_shapes
            {'observation': (5,)}
        """
        from torchrl.data import Unbounded

        config = config or CDPConfig()
        spec = {}
        for key in dataset.obs_keys:
            column = dataset.frames.get(key)
            spec[key] = Unbounded(shape=(config.obs_frames, *column.shape[1:]),
                                  dtype=torch.uint8 if column.dtype == torch.uint8 else torch.float32)
        return cls.from_specs(Composite(spec), Unbounded(shape=(dataset.action_dim,)), config, encoder=encoder,
                              seed=seed)

    @classmethod
    def from_specs(cls, observation_spec: Composite, action_spec, config: CDPConfig | None = None,
                   encoder=None, obs_keys=None, seed: int | None = None, sampler=None) -> "CausalDiffusionPolicy":
        """Build a policy for an env's specs, picking the encoder by the observation shapes.

        A point cloud anywhere gives a :class:`PointCloudEncoder`, else an
        image gives an :class:`ImageEncoder`, else a :class:`StateEncoder`;
        all the keys go to that one encoder, the richest key first. Pass
        ``encoder`` to use your own, ``sampler`` (a :class:`DiffusionSampler`, e.g. around a
        transformer with parts of your own) likewise. The action normaliser starts from the
        action spec's bounds when they are finite (identity otherwise), so a
        fresh policy can act. ``seed`` fixes the initial weights (without
        touching the global RNG); ``cdp train`` passes its ``seed``.
        """
        if seed is not None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                return cls.from_specs(observation_spec, action_spec, config, encoder, obs_keys, sampler=sampler)
        config = config or CDPConfig()
        if isinstance(action_spec, Composite):
            action_spec = action_spec[ACTION]
        action_dim = _check_action_spec(action_spec, observation_spec)
        if encoder is not None:
            keys = list(encoder.in_keys) if obs_keys is None else obs_keys
            shapes = observation_shapes(observation_spec, config.obs_frames, keys)
        else:
            shapes = observation_shapes(observation_spec, config.obs_frames, obs_keys)
            rank = {"point_cloud": 0, "image": 1, "state": 2}
            kinds = {k: frame_kind(s) for k, s in shapes.items()}
            order = sorted(shapes, key=lambda k: rank[kinds[k]])
            encoder = ENCODERS[kinds[order[0]]]({k: shapes[k] for k in order}, config.d_model, config.obs_frames)
        policy = cls(encoder, action_dim, config, shapes, sampler=sampler)
        low = getattr(getattr(action_spec, "space", None), "low", None)
        high = getattr(getattr(action_spec, "space", None), "high", None)
        if low is not None and high is not None:
            low = low.reshape(-1, action_dim)[0]
            high = high.reshape(-1, action_dim)[0]
            if torch.isfinite(low).all() and torch.isfinite(high).all():
                policy.normalizer.set_range(ACTION, low, high)
        return policy

    # -- inference -----------------------------------------------------------
    def normalized_observation(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A new tensordict holding the observation keys, the vectors normalised."""
        present = set(tensordict.keys(True, True))
        missing = [k for k in self.obs_keys if k not in present]
        if missing:
            raise KeyError(f"observation key(s) {missing} missing from the tensordict "
                           f"(the policy reads {self.obs_keys}; it has {sorted(map(str, present))})")
        obs = tensordict.select(*self.obs_keys)
        for key in self.state_keys:
            x = obs.get(key)
            check_observation(key, x, self.obs_shapes[key], self.config.obs_frames)
            obs.set(key, self.normalizer.normalize(key, x))
        return obs

    def encode(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Observation tokens ``[*batch, T_mem, D]`` of a tensordict of observations."""
        return self.encoder(self.normalized_observation(tensordict)).get(("cdp", "obs_tokens"))

    def forward(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        if self.training and self.config.dropout > 0 and exploration_type() in _DETERMINISTIC:
            warnings.warn("CausalDiffusionPolicy acts in train mode (dropout on) under a deterministic exploration "
                          "type, so its actions are not deterministic: call policy.eval() first", stacklevel=2)
        work = self.normalized_observation(tensordict)
        for key in self.sampler.in_keys[1:]:
            value = tensordict.get(key, None)
            if value is not None:
                work.set(key, value)
        work = super().forward(work, **kwargs)
        targets = work.get(("cdp", "targets"))
        tensordict.set(("cdp", "obs_tokens"), work.get(("cdp", "obs_tokens")))
        tensordict.set(("cdp", "targets"), targets)
        tensordict.set(ACTION_CHUNK, self.normalizer.unnormalize(ACTION, targets[..., : self.config.n_valid, :]))
        return tensordict

    # -- training ------------------------------------------------------------
    def loss(self, batch: TensorDictBase, generator=None) -> TensorDict:
        """The diffusion loss of a batch of training windows (see :mod:`cdp.data`).

        ``batch`` holds, per sample: the observation keys ``[T_o, ...]`` at
        the first target; ``"action"`` ``[M, A]`` the targets;
        ``("history", "action")`` ``[L, A]``, ``("history", "mask")`` ``[L]``
        and ``("history", "obs")`` (the observation keys, ``[L/c, T_o, ...]``)
        for the history; ``"step"`` the env step of the first target.
        A ``[B, K]`` sample of :class:`~cdp.data.WindowSampler` (``rb.sample()``) is put in that
        layout first. Returns a tensordict with ``"loss"``.
        """
        if is_window_sample(batch):
            batch = assemble_windows(batch, self.config, obs_shapes=self.obs_shapes)
        cfg = self.config
        need = [ACTION, "step", *self.obs_keys] + ([("history", ACTION), ("history", "mask")] if cfg.history else [])
        have = set(batch.keys(True, True))
        missing = [k for k in need if k not in have]
        if missing:
            raise KeyError(f"policy.loss: the batch has no {missing[0]!r} (it has {sorted(map(str, have))}); give it "
                           "a WindowSampler sample (rb.sample()) or the window layout cdp.data.assemble_windows makes")
        B = batch.batch_size[0]
        targets = batch.get(ACTION)
        if targets.shape[1:] != (cfg.horizon, self.action_dim):
            raise ValueError(f"batch 'action': expected shape [B, {cfg.horizon}, {self.action_dim}] "
                             f"(M targets of A), got {list(targets.shape)}")
        targets = self.normalizer.normalize(ACTION, targets)
        obs_tokens = self.encode(batch)
        if cfg.history:
            history = self.normalizer.normalize(ACTION, batch.get(("history", ACTION)))
            mask = batch.get(("history", "mask"))
            if history.shape[1:] != (cfg.history, self.action_dim) or mask.shape[1:] != (cfg.history,):
                raise ValueError(f"batch ('history', 'action') / ('history', 'mask'): expected shapes "
                                 f"[B, {cfg.history}, {self.action_dim}] / [B, {cfg.history}], got "
                                 f"{list(history.shape)} / {list(mask.shape)}")
            history_obs = self.encode(batch.get(("history", "obs")))          # (B, L/c, T_mem, D)
        else:
            history = targets.new_zeros(B, 0, self.action_dim)
            mask = torch.zeros(B, 0, dtype=torch.bool, device=targets.device)
            history_obs = obs_tokens.new_zeros(B, 0, *obs_tokens.shape[1:])
        step = batch.get("step").reshape(B).long()
        loss = self.sampler.loss(targets, obs_tokens, history, mask, history_obs, step, generator=generator)
        return TensorDict(loss=loss)

    # -- checkpoints ---------------------------------------------------------
    def payload(self) -> dict:
        """Config, encoder recipe, normaliser and weights, as plain types for ``torch.save``."""
        enc = self.encoder
        recipe = None
        if type(enc).__name__ in {c.__name__ for c in ENCODERS.values()} and hasattr(enc, "build_kwargs"):
            recipe = {"class": type(enc).__name__, "kwargs": enc.build_kwargs()}
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": self.config.to_dict(),
            "action_dim": self.action_dim,
            "obs_shapes": [[list(k) if isinstance(k, tuple) else k, list(s)] for k, s in self.obs_shapes.items()],
            "encoder": recipe,
            # How the policy was composed where it departs from what its config builds (see describe_part).
            "encoder_part": None if recipe is not None else _describe_or_none(enc),
            "parts": self._composition(),
            "normalizer": {k: dict(v) for k, v in self.normalizer.modes.items()},
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }

    def _composition(self) -> dict:
        """``{"blocks.<i>.<part>": description}`` for every block part that is not the config's own."""
        from .modules.transformer import CausalActionBlock

        with torch.random.fork_rng(devices=[]):  # building the reference block must not move a run's RNG
            default = CausalActionBlock.from_config(self.config)
        out = {}
        for i, block in enumerate(self.sampler.transformer.blocks):
            if not isinstance(block, CausalActionBlock):
                raise ValueError(f"block {i} is a {type(block).__name__}; a policy saves CausalActionBlocks (replace "
                                 "its parts: CausalActionBlock(cta, conditioning, mlp))")
            for name in ("cta", "conditioning", "mlp"):
                try:
                    described = describe_part(block[name], f"blocks.{i}.{name}")
                except ValueError as err:  # saved all the same (training must not stop); loading it says why
                    described = {"unrecorded": str(err)}
                if described != describe_part(default[name], name):
                    out[f"blocks.{i}.{name}"] = described
        return out

    def save(self, path) -> None:
        """Write the policy to ``path`` atomically (a temporary file, then a rename)."""
        atomic_save(self.payload(), path)

    @classmethod
    def from_payload(cls, payload: dict, config: CDPConfig | None = None, encoder=None, source="checkpoint"):
        if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{source} is not a cdp policy checkpoint (no '{CHECKPOINT_FORMAT}' header)")
        missing = [k for k in ("config", "obs_shapes", "encoder", "action_dim", "state_dict") if k not in payload]
        if missing:
            raise ValueError(f"{source}: the checkpoint lacks the field(s) {missing}")
        saved = CDPConfig.from_dict(payload["config"])
        if config is not None and config != saved:
            diffs = [f"{k}: file {v!r}, given {getattr(config, k)!r}" for k, v in saved.to_dict().items()
                     if getattr(config, k) != v]
            raise ValueError(f"{source} was saved with a different config ({'; '.join(diffs)})")
        shapes = {tuple(k) if isinstance(k, list) else k: tuple(s) for k, s in payload["obs_shapes"]}
        if encoder is None and payload["encoder"] is None and payload.get("encoder_part"):
            encoder = build_part(payload["encoder_part"], f"{source}: the encoder")
        if encoder is None:
            recipe = payload["encoder"]
            if recipe is None:
                raise ValueError(f"{source} was saved with a custom encoder that records no build_kwargs(): pass "
                                 "encoder=... to load it")
            known = {c.__name__: c for c in ENCODERS.values()}
            if not isinstance(recipe, dict) or recipe.get("class") not in known or not isinstance(recipe.get("kwargs"), dict):
                name = recipe.get("class") if isinstance(recipe, dict) else recipe
                raise ValueError(f"{source}: its encoder recipe is malformed (class {name!r}; cdp builds "
                                 f"{', '.join(sorted(known))} with a dict of keyword arguments)")
            try:
                kwargs = dict(recipe["kwargs"])
                kwargs["shapes"] = {tuple(k) if isinstance(k, list) else k: tuple(s) for k, s in kwargs["shapes"]}
                encoder = known[recipe["class"]](**kwargs)
            except (TypeError, ValueError, KeyError) as err:
                raise ValueError(f"{source}: its {recipe['class']} cannot be built from the recorded keyword "
                                 f"arguments ({err})") from None
        policy = cls(encoder, payload["action_dim"], saved, shapes)
        if payload.get("parts"):
            policy._recompose(payload["parts"], source)
        state = payload["state_dict"]
        if payload.get("version", 1) == 1 and isinstance(state, dict):
            state = _upgrade_v1(state)
        _check_state_dict(policy, state, source)
        policy.load_state_dict(state)
        policy.normalizer.modes.update({k: dict(v) for k, v in (payload.get("normalizer") or {}).items()
                                        if k in policy.normalizer.modes})
        return policy

    def _recompose(self, parts: dict, source: str) -> None:
        from .modules.transformer import CausalActionBlock

        blocks = self.sampler.transformer.blocks
        for where, described in parts.items():
            _, i, name = where.split(".")
            i = int(i)
            if not (0 <= i < len(blocks)) or name not in ("cta", "conditioning", "mlp"):
                raise ValueError(f"{source}: records a part {where!r} this policy does not have")
            block = blocks[i]
            kept = {n: block[n] for n in ("cta", "conditioning", "mlp")}
            kept[name] = build_part(described, f"{source}: {where}")
            blocks[i] = CausalActionBlock(**kept)

    def save_pretrained(self, folder) -> Path:
        """Write ``config.json`` (config, specs, encoder recipe, composition, normaliser statistics) and
        ``model.safetensors`` (the weights alone) to ``folder``: the layout hub models use, read back without
        pickles by :meth:`from_pretrained` (see :mod:`cdp.pretrained`). Returns the folder.

        Example:
            >>> import tempfile, torch
            >>> from torchrl.data import Bounded, Composite, Unbounded
            >>> from cdp import CDPConfig, CausalDiffusionPolicy
            >>> cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1)
            >>> policy = CausalDiffusionPolicy.from_specs(
            ...     Composite(observation=Unbounded(shape=(2, 5))), Bounded(-1, 1, shape=(3,)), cfg)
            >>> folder = policy.save_pretrained(tempfile.mkdtemp())
            >>> sorted(p.name for p in folder.iterdir())
            ['config.json', 'model.safetensors']
            >>> CausalDiffusionPolicy.from_pretrained(folder).training
            False
        """
        from .pretrained import save_pretrained

        return save_pretrained(self, folder)

    @classmethod
    def from_pretrained(cls, folder, map_location="cpu", revision: str | None = None,
                        cache_dir=None) -> "CausalDiffusionPolicy":
        """The policy :meth:`save_pretrained` wrote to ``folder`` (or a hub id, ``owner/name``, through
        huggingface_hub where installed), in eval mode; nothing read can run code."""
        from .pretrained import check_normalizer, read_pretrained, resolve_pretrained

        folder = resolve_pretrained(folder, revision=revision, cache_dir=cache_dir)
        config, weights = read_pretrained(folder, map_location)
        payload = {**config["policy"], "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                   "state_dict": weights}
        policy = cls.from_payload(payload, source=str(folder))
        check_normalizer(policy, config, folder)
        return policy.to(map_location).eval()

    def push_to_hub(self, repo_id: str, private: bool | None = None, token: str | None = None,
                    commit_message: str = "Upload a cdp policy") -> str:
        """Upload this policy to the hub as a pretrained folder with a model card (see
        :func:`cdp.pretrained.push_to_hub`); :meth:`from_pretrained` takes ``repo_id`` back."""
        from .pretrained import push_to_hub

        return push_to_hub(self, repo_id, private=private, token=token, commit_message=commit_message)

    @classmethod
    def load(cls, path, config: CDPConfig | None = None, encoder=None, map_location="cpu") -> "CausalDiffusionPolicy":
        """Load a policy saved by :meth:`save` (or a training checkpoint).

        ``config``, when given, must equal the saved one; ``encoder`` is
        needed only for a policy built with a custom encoder.
        """
        payload = read_checkpoint(path, map_location)
        if isinstance(payload, dict) and payload.get("format") == "cdp.TrainCheckpoint":
            payload = payload["policy"]  # a training checkpoint: its EMA weights
        return cls.from_payload(payload, config, encoder, source=str(path))


def _check_action_spec(spec, observation_spec) -> int:
    """The action dimension of a continuous vector action spec; a clear error for anything else."""
    from torchrl.data import Binary, Categorical, MultiCategorical, MultiOneHot, OneHot

    kind = type(spec).__name__
    if isinstance(spec, (OneHot, Categorical, MultiCategorical, MultiOneHot, Binary)) or not spec.dtype.is_floating_point:
        raise ValueError(f"action spec: CDP acts in continuous vectors; got a {kind} of dtype {spec.dtype} "
                         "(discrete actions are not supported)")
    lead = tuple(getattr(observation_spec, "shape", ()))  # an env's batch dims come first
    shape = tuple(spec.shape)
    vec = shape[len(lead):] if shape[:len(lead)] == lead else shape
    if len(vec) != 1 or vec[0] < 1:
        raise ValueError(f"action spec: must be a vector of shape (action_dim,) after the batch dims {lead}, "
                         f"got shape {shape}; flatten a multi-dimensional action first")
    low = getattr(getattr(spec, "space", None), "low", None)
    high = getattr(getattr(spec, "space", None), "high", None)
    if low is not None and high is not None and bool((low > high).any()):
        bad = (low > high).reshape(-1, vec[0]).any(0).nonzero().reshape(-1).tolist()
        raise ValueError(f"action spec: low > high in action dim(s) {bad}")
    return int(vec[0])


_V1_BLOCK_PARTS = {"ln_cta": "cta.module.ln", "cta": "cta.module", "ln_vaca": "conditioning.module.ln",
                   "vaca": "conditioning.module", "ln_mlp": "mlp.module.ln", "mlp": "mlp.module.net"}


def _upgrade_v1(state: dict) -> dict:
    """Version-1 weights (plain ``nn.Module`` blocks) under the names of the TensorDictModule blocks."""
    pattern = re.compile(r"(.*\.blocks\.\d+)\.(ln_cta|cta|ln_vaca|vaca|ln_mlp|mlp)\.(.*)")
    out = {}
    for key, value in state.items():
        m = pattern.fullmatch(key)
        out[f"{m[1]}.module.{_V1_BLOCK_PARTS[m[2]]}.{m[3]}" if m else key] = value
    return out


def _keys(keys):
    return [list(k) if isinstance(k, tuple) else k for k in keys]


def describe_part(obj, where: str = "part") -> dict:
    """How to rebuild a part, in plain types a checkpoint keeps: a ``TensorDictModule`` (its keys and
    inner module), a ``TensorDictSequential`` (its parts in order), or a module whose class has
    ``build_kwargs()`` (its import path and constructor keyword arguments). Anything else is an
    error naming the part: give its class a ``build_kwargs()`` to save it."""
    from .modules.transformer import Part

    if type(obj) in (TensorDictModule, Part):
        return {"tdmodule": describe_part(obj.module, where), "in_keys": _keys(obj.in_keys),
                "out_keys": _keys(obj.out_keys), "part": type(obj) is Part}
    if type(obj) is TensorDictSequential:
        return {"sequential": [describe_part(m, f"{where}[{j}]") for j, m in enumerate(obj.module)]}
    build = getattr(obj, "build_kwargs", None)
    if callable(build):
        cls = type(obj)
        return {"class": f"{cls.__module__}:{cls.__qualname__}", "kwargs": build()}
    raise ValueError(f"{where}: cannot record how to rebuild a {type(obj).__module__}.{type(obj).__qualname__}: give "
                     "its class a build_kwargs() method returning its constructor's keyword arguments")


def _describe_or_none(obj):
    try:
        return describe_part(obj)
    except ValueError:
        return None


def build_part(described: dict, where: str):
    """The part :func:`describe_part` described, freshly built (weights come from the state dict)."""
    import importlib

    def key(k):
        return tuple(k) if isinstance(k, list) else k

    if not isinstance(described, dict):
        raise ValueError(f"{where}: a malformed part description ({str(described)[:100]})")
    if "unrecorded" in described:
        raise ValueError(f"{where}: the policy was saved with a part it could not record ({described['unrecorded']})")
    if "tdmodule" in described:
        from .modules.transformer import Part

        cls = Part if described.get("part") else TensorDictModule
        return cls(build_part(described["tdmodule"], where), in_keys=[key(k) for k in described["in_keys"]],
                   out_keys=[key(k) for k in described["out_keys"]])
    if "sequential" in described:
        return TensorDictSequential(*[build_part(d, where) for d in described["sequential"]])
    path = described.get("class")
    if not isinstance(path, str) or ":" not in path or not isinstance(described.get("kwargs"), dict):
        raise ValueError(f"{where}: a malformed part description ({str(described)[:100]})")
    module_name, qualname = path.split(":", 1)
    try:
        target = importlib.import_module(module_name)
        for attr in qualname.split("."):
            target = getattr(target, attr)
    except Exception as err:
        raise ValueError(f"{where}: its class {path} cannot be imported ({type(err).__name__}: {err}); install or "
                         "put on the path the package that defines it") from None
    kwargs = dict(described["kwargs"])
    if "shapes" in kwargs and isinstance(kwargs["shapes"], list):  # an encoder's shapes, as its recipe keeps them
        kwargs["shapes"] = {key(k): tuple(s) for k, s in kwargs["shapes"]}
    try:
        return target(**kwargs)
    except Exception as err:
        raise ValueError(f"{where}: {path} cannot be built from its recorded arguments ({err})") from None


def _check_state_dict(module: nn.Module, state: dict, source: str) -> None:
    """A clear error naming the keys and sizes that do not fit, before ``load_state_dict``."""
    own = module.state_dict()
    if not isinstance(state, dict):
        raise ValueError(f"{source}: 'state_dict' is a {type(state).__name__}, not a dict of tensors")
    problems = [f"missing {k}" for k in own if k not in state]
    problems += [f"unexpected {k}" for k in state if k not in own]
    problems += [f"{k}: file {tuple(v.shape)}, policy {tuple(own[k].shape)}" for k, v in state.items()
                 if k in own and (not torch.is_tensor(v) or v.shape != own[k].shape)]
    if problems:
        shown = "; ".join(problems[:4]) + (f"; and {len(problems) - 4} more" if len(problems) > 4 else "")
        raise ValueError(f"{source}: the weights do not fit this policy ({shown})")


def read_checkpoint(path, map_location="cpu") -> dict:
    """``torch.load(weights_only=True)`` with errors that name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises many kinds for a bad file
        # torch's own message goes on to advise weights_only=False, i.e. running the file's code:
        # never repeat that. Name the file and the kind of failure only.
        text = str(err).strip()
        if "weights_only" in text or "Unpickl" in type(err).__name__ or "pickle" in text.lower():
            reason = "not a torch file of tensors and plain values; cdp never loads one that could run code"
        elif "zip" in text.lower() or "central directory" in text.lower() or "EOF" in text:
            reason = "truncated or not a torch checkpoint"
        else:
            reason = text.splitlines()[0][:160] if text else type(err).__name__
        raise ValueError(f"{path} is not a readable cdp checkpoint ({reason})") from None


def atomic_save(obj, path, tmp_name: str | None = None) -> None:
    """``torch.save`` to a temporary file beside ``path``, then rename it into place.

    ``tmp_name`` fixes the temporary file's name (a run folder records it, so a write killed
    half-way leaves only a file cdp knows). A full disk or any failed write keeps the file
    that was there and raises ``OSError`` naming ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if tmp_name is None:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    else:
        tmp = str(path.parent / tmp_name)
        if os.path.islink(tmp):
            os.unlink(tmp)
        fd = os.open(tmp, os.O_CREAT | os.O_TRUNC | os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0), 0o644)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        reason = getattr(err, "strerror", None) or str(err).splitlines()[0][:160]
        kept = "the previous one is kept" if path.exists() else "nothing was written"
        raise OSError(getattr(err, "errno", None) or 5, f"could not be written ({reason}); {kept}", str(path)) from None
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
