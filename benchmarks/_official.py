"""The official CDP code (GaavaMa/Causal-Diffusion-Policy) driven from cdp's data and envs.

Nothing of the official code is copied here: :func:`load_official` imports its modules from the folder a
user names (the one that holds its ``diffusion_policy`` package), with shims for its old pins. On top of
it, three adapters:

- :class:`OfficialBatches`: windows of a :class:`cdp.data.DemoDataset` in the official batch format
  (``obs.point_cloud``, ``obs.agent_pos``, ``action``, ``sample_start_idx``, ``buffer_start_idx``), cut as
  its ``SequenceSampler`` cuts them (edge frames repeated before and after an episode), and
  :func:`official_normalizer` (its ``LinearNormalizer`` fitted as ``MetaworldDataset.get_normalizer`` fits it);
- :class:`OfficialTrainer`: its ``compute_loss``, its optimiser (``get_optimizer`` for CDP3, AdamW for DP3),
  its cosine LR schedule with warmup and its ``EMAModel``, as its ``train.py`` runs them, checkpointed
  atomically so a stopped run resumes bit for bit;
- :class:`OfficialActor`: a TorchRL actor that calls its ``predict_action`` every ``n_action_steps`` steps
  with the last ``n_obs_steps`` frames, as its ``MultiStepWrapper`` / ``MetaworldRunner`` do, and keeps
  each env's buffer and K/V cache (CDP3) apart, so that it runs in :func:`cdp.evaluate.evaluate` and in a
  ``Collector`` over several envs whose episodes end at different steps.
"""
from __future__ import annotations

import copy
import sys
import types
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

OBS_KEYS = ("point_cloud", "agent_pos")


class _Cfg(dict):
    """The attribute-and-mapping access the official encoder expects of its (OmegaConf) config."""
    __getattr__, __setattr__ = dict.__getitem__, dict.__setitem__


def load_official(path) -> types.SimpleNamespace:
    """The official modules imported from ``path`` (the folder holding its ``diffusion_policy`` package)."""
    path = Path(path)
    if not (path / "diffusion_policy" / "policy" / "cdp3.py").is_file():
        raise SystemExit(f"--official {path}: no diffusion_policy/policy/cdp3.py there (give the folder that "
                         "holds the official code's diffusion_policy package)")
    for name in ("einops", "termcolor", "diffusers"):
        try:
            __import__(name)
        except ImportError:
            raise SystemExit(f"the official code needs {name}: pip install einops termcolor diffusers") from None
    import diffusers.utils

    # diffusers >= 0.2x dropped this list and turned deprecate() for "0.12.0" into an error; the official
    # code pins diffusers 0.11, where both were no-ops for the arguments it passes.
    if not hasattr(diffusers.utils, "_COMPATIBLE_STABLE_DIFFUSION_SCHEDULERS"):
        diffusers.utils._COMPATIBLE_STABLE_DIFFUSION_SCHEDULERS = []
    diffusers.utils.deprecate = lambda name, *_, take_from=None, **__: (
        take_from.pop(name, None) if isinstance(take_from, dict) else None)
    import typing

    import diffusers.optimization

    # Its lr_scheduler.py imports typing names and torch's Optimizer through diffusers.optimization, which
    # diffusers 0.11 re-exported and newer diffusers do not.
    for name, value in (("Union", typing.Union), ("Optional", typing.Optional), ("Optimizer", torch.optim.Optimizer)):
        if not hasattr(diffusers.optimization, name):
            setattr(diffusers.optimization, name, value)
    # Imported and never called on the paths used here: pointnet_extractor.py imports torchvision, dp3.py
    # pytorch3d.ops (farthest-point sampling of its data scripts).
    stubs = {}
    for name in ("torchvision", "pytorch3d", "pytorch3d.ops"):
        try:
            __import__(name)
        except ImportError:
            stubs[name] = sys.modules[name] = types.ModuleType(name)
    if "pytorch3d" in stubs:
        stubs["pytorch3d"].ops = stubs["pytorch3d.ops"]
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))
    try:
        from diffusers.schedulers.scheduling_ddim import DDIMScheduler
        from diffusion_policy.model.common.lr_scheduler import get_scheduler
        from diffusion_policy.model.common.normalizer import LinearNormalizer
        from diffusion_policy.model.diffusion.ema_model import EMAModel
        from diffusion_policy.policy.cdp3 import DP as CDP3
        from diffusion_policy.policy.dp3 import DP as DP3
        from diffusion_policy.policy.schedulers import DDPMTEDiScheduler
    finally:
        for name in stubs:  # gone again, so that nothing else (torchrl looks for torchvision) takes them for real
            del sys.modules[name]
    return types.SimpleNamespace(CDP3=CDP3, DP3=DP3, TEDi=DDPMTEDiScheduler, DDIM=DDIMScheduler, get_scheduler=get_scheduler,
                                 LinearNormalizer=LinearNormalizer, EMAModel=EMAModel, path=path)


# -- settings -------------------------------------------------------------------------------------------
def official_settings(kind: str, n_obs_steps: int = 32, n_action_steps: int = 8, horizon: int | None = None,
                      width: int = 256, layers: int = 8, down_dims=(512, 1024, 2048), lr: float = 1e-4,
                      warmup: int | None = None) -> dict:
    """The official yaml's settings (``cdp3.yaml`` / ``dp3.yaml``), with the sizes a reduced run changes.

    ``horizon`` defaults to the smallest the official code takes (``>= n_obs_steps - 1 + n_action_steps``
    and a multiple of 4): at the official 32 / 8 that is its 40. Only ``kind`` "cdp3" or "dp3".
    """
    if kind not in ("cdp3", "dp3"):
        raise ValueError(f"official_settings: kind is cdp3 or dp3, got {kind!r}")
    if horizon is None:
        horizon = -(-(n_obs_steps - 1 + n_action_steps + (kind == "cdp3")) // 4) * 4
    encoder = dict(in_channels=3, out_channels=64, use_layernorm=True, final_norm="layernorm", normal_channel=False)
    common = dict(horizon=horizon, n_action_steps=n_action_steps, n_obs_steps=n_obs_steps, encoder_output_dim=64,
                  use_pc_color=False, pointnet_type="pointnet", pointcloud_encoder_cfg=encoder,
                  crop_shape=[80, 80])
    scheduler = dict(num_train_timesteps=100, beta_start=1e-4, beta_end=0.02, beta_schedule="squaredcos_cap_v2",
                     clip_sample=True, prediction_type="sample")
    if kind == "cdp3":
        # Its TEDi sampler steps each position one training timestep a call: inference steps = training steps.
        policy = dict(common, num_inference_steps=100, n_layer=layers, n_head=4, n_emb=width, p_drop_emb=0.0,
                      p_drop_attn=0.3, obs_as_cond=True, use_point_crop=True, condition_type="cross_attention",
                      temporally_constant_weight=0.1, temporally_increasing_weight=0.0, temporally_random_weights=0.0,
                      chunk_wise_weight=0.9, buffer_init="zero", with_causal=True, causal_condition_noise_weight=50.0,
                      training_mode_thres=0.2)
        return dict(kind=kind, policy=policy, scheduler=dict(scheduler, variance_type="fixed_small"),
                    optimizer=dict(transformer_weight_decay=1e-3, obs_encoder_weight_decay=1e-6, learning_rate=lr,
                                   betas=(0.9, 0.95)),
                    warmup=1000 if warmup is None else warmup, ema=dict(power=0.75, max_value=0.9999))
    policy = dict(common, num_inference_steps=10, obs_as_global_cond=True, diffusion_step_embed_dim=128,
                  down_dims=tuple(down_dims), kernel_size=5, n_groups=8, condition_type="film", use_down_condition=True,
                  use_mid_condition=True, use_up_condition=True, use_point_crop=True)
    return dict(kind=kind, policy=policy, scheduler=dict(scheduler, set_alpha_to_one=True, steps_offset=0),
                optimizer=dict(lr=lr, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6),
                warmup=500 if warmup is None else warmup, ema=dict(power=0.75, max_value=0.9999))


def build_official(off, settings: dict, point_shape, state_dim: int, action_dim: int):
    """The official policy of ``settings`` for observations of these shapes."""
    meta = types.MappingProxyType  # read-only mappings: its dict_apply() recurses into dicts, not into these
    shape_meta = {"action": meta({"shape": [action_dim]}),
                  "obs": {"point_cloud": meta({"shape": list(point_shape)}), "agent_pos": meta({"shape": [state_dim]})}}
    policy = dict(settings["policy"], pointcloud_encoder_cfg=_Cfg(settings["policy"]["pointcloud_encoder_cfg"]))
    if settings["kind"] == "cdp3":
        return off.CDP3(shape_meta, off.TEDi(**settings["scheduler"]), **policy)
    return off.DP3(shape_meta, off.DDIM(**settings["scheduler"]), **policy)


# -- data -----------------------------------------------------------------------------------------------
def window_indices(episode_ends, sequence_length: int, pad_before: int, pad_after: int) -> np.ndarray:
    """``(buffer_start, buffer_end, sample_start, sample_end)`` rows as the official ``create_indices``
    makes them (every start from ``-pad_before`` to ``length - sequence_length + pad_after`` in each episode)."""
    pad_before = min(max(pad_before, 0), sequence_length - 1)
    pad_after = min(max(pad_after, 0), sequence_length - 1)
    rows, start = [], 0
    for end in episode_ends:
        length = end - start
        for idx in range(-pad_before, length - sequence_length + pad_after + 1):
            b0, b1 = max(idx, 0) + start, min(idx + sequence_length, length) + start
            s0 = b0 - (idx + start)
            rows.append((b0, b1, s0, sequence_length - ((idx + sequence_length + start) - b1)))
        start = end
    return np.asarray(rows, dtype=np.int64).reshape(-1, 4)


class OfficialBatches:
    """Random batches of a cdp dataset's windows, as the official ``MetaworldDataset`` and a shuffling
    ``DataLoader`` give them: ``{"obs": {"point_cloud", "agent_pos"}, "action", "sample_start_idx",
    "buffer_start_idx"}``, ``horizon`` frames each, padded by repeating an episode's first / last frame.

    ``buffer_start_idx`` counts frames from the start of the dataset, as the official replay buffer does
    (its CDP3 starts the position embedding there for windows that start inside an episode).
    """

    def __init__(self, dataset, horizon: int, n_obs_steps: int, n_action_steps: int, seed: int = 0):
        missing = [k for k in (*OBS_KEYS, "action") if k not in dataset.frames.keys()]
        if missing:
            raise KeyError(f"OfficialBatches: the dataset has no {missing} (it has {list(dataset.frames.keys())}); "
                           "the official point-cloud policies read point_cloud and agent_pos")
        self.arrays = {k: dataset.frames.get(k).numpy().astype(np.float32) for k in (*OBS_KEYS, "action")}
        episode = dataset.frames.get("episode").numpy()
        ends = np.append(np.flatnonzero(episode[1:] != episode[:-1]) + 1, len(episode))  # episodes are contiguous
        self.indices = window_indices(ends, horizon, n_obs_steps - 1, n_action_steps - 1)
        self.horizon = horizon
        self.gen = np.random.default_rng(seed)

    def __len__(self):
        return len(self.indices)

    def window(self, i: int) -> dict:
        b0, b1, s0, s1 = (int(x) for x in self.indices[i])
        out = {}
        for key, arr in self.arrays.items():
            sample = arr[b0:b1]
            data = np.empty((self.horizon,) + arr.shape[1:], dtype=arr.dtype)
            data[:s0] = sample[0]
            data[s1:] = sample[-1]
            data[s0:s1] = sample
            out[key] = data
        return {"obs": {k: torch.from_numpy(out[k]) for k in OBS_KEYS}, "action": torch.from_numpy(out["action"]),
                "sample_start_idx": torch.tensor(s0), "buffer_start_idx": torch.tensor(b0)}

    def sample(self, batch_size: int) -> dict:
        rows = [self.window(int(i)) for i in self.gen.integers(0, len(self), batch_size)]
        return {"obs": {k: torch.stack([r["obs"][k] for r in rows]) for k in OBS_KEYS},
                **{k: torch.stack([r[k] for r in rows]) for k in ("action", "sample_start_idx", "buffer_start_idx")}}


def official_normalizer(off, dataset):
    """Its ``LinearNormalizer`` fitted to ``action``, ``agent_pos`` and ``point_cloud`` in ``limits`` mode, per
    last dimension, as ``MetaworldDataset.get_normalizer`` fits it."""
    normalizer = off.LinearNormalizer()
    normalizer.fit(data={k: dataset.frames.get(k).float() for k in ("action", *OBS_KEYS)}, last_n_dims=1, mode="limits")
    return normalizer


# -- training -------------------------------------------------------------------------------------------
class OfficialTrainer:
    """One official policy trained as its ``train.py`` trains it: ``compute_loss``, backward, optimiser step,
    LR scheduler step, EMA step (no gradient clipping, as there). ``save`` / ``resume`` keep every state
    (weights, EMA weights and step, optimiser, schedule, RNGs), so a resumed run is the one it cut off."""

    def __init__(self, off, settings: dict, dataset, steps: int, batch_size: int, seed: int = 0,
                 device: str = "cpu"):
        torch.manual_seed(seed)
        shape = tuple(dataset.frames.get("point_cloud").shape[1:])
        self.settings, self.steps, self.batch_size, self.device = settings, steps, batch_size, torch.device(device)
        self.model = build_official(off, settings, shape, dataset.frames.get("agent_pos").shape[-1],
                                    dataset.frames.get("action").shape[-1])
        self.model.set_normalizer(official_normalizer(off, dataset))
        self.model.to(self.device)  # its normalizer too (a module), before the EMA copy and the optimiser
        self.ema_model = copy.deepcopy(self.model)
        self.ema = off.EMAModel(model=self.ema_model, update_after_step=0, inv_gamma=1.0, min_value=0.0,
                                **settings["ema"])
        if settings["kind"] == "cdp3":
            self.optimizer = self.model.get_optimizer(**settings["optimizer"])
        else:
            self.optimizer = torch.optim.AdamW(self.model.parameters(), **settings["optimizer"])
        self.lr_scheduler = off.get_scheduler("cosine", optimizer=self.optimizer, num_warmup_steps=settings["warmup"],
                                              num_training_steps=steps)
        p = settings["policy"]
        self.batches = OfficialBatches(dataset, p["horizon"], p["n_obs_steps"], p["n_action_steps"], seed=seed)
        self.step, self.losses, self.train_seconds = 0, [], 0.0

    def train_step(self) -> float:
        import time

        t0 = time.time()
        self.model.train()
        batch = self.batches.sample(self.batch_size)
        batch = {k: ({n: x.to(self.device) for n, x in v.items()} if isinstance(v, dict) else v.to(self.device))
                 for k, v in batch.items()}
        loss, _ = self.model.compute_loss(batch)
        loss.backward()
        self.optimizer.step()
        self.optimizer.zero_grad()
        self.lr_scheduler.step()
        self.ema.step(self.model)
        self.step += 1
        self.losses.append(float(loss.detach()))
        self.train_seconds += time.time() - t0
        return self.losses[-1]

    def fit(self, steps: int):
        for _ in range(steps):
            self.train_step()
        return self

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "ema_model": self.ema_model.state_dict(),
                "ema": {"decay": self.ema.decay, "optimization_step": self.ema.optimization_step},
                "optimizer": self.optimizer.state_dict(), "lr_scheduler": self.lr_scheduler.state_dict(),
                "rng": {"torch": torch.get_rng_state(), "batches": self.batches.gen.bit_generator.state,
                        **({"cuda": torch.cuda.get_rng_state(self.device)} if self.device.type == "cuda" else {})},
                "step": self.step, "losses": self.losses, "train_seconds": self.train_seconds}

    def save(self, path):
        from cdp.policy import atomic_save

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        atomic_save(self.state(), Path(path))

    def resume(self, path):
        ckpt = torch.load(path, weights_only=False, map_location="cpu")  # load_state_dict copies onto the device
        self.model.load_state_dict(ckpt["model"])
        self.ema_model.load_state_dict(ckpt["ema_model"])
        self.ema.decay, self.ema.optimization_step = ckpt["ema"]["decay"], ckpt["ema"]["optimization_step"]
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.lr_scheduler.load_state_dict(ckpt["lr_scheduler"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if self.device.type == "cuda" and "cuda" in ckpt["rng"]:  # its noise is drawn on the device
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"], self.device)
        self.batches.gen.bit_generator.state = ckpt["rng"]["batches"]
        self.step, self.losses, self.train_seconds = ckpt["step"], list(ckpt["losses"]), ckpt["train_seconds"]
        return self


# -- acting -----------------------------------------------------------------------------------------------
_STATE = ("action_buffer", "buffer_diff_steps", "k_cache", "v_cache", "obs_k_cache", "obs_v_cache")


class OfficialActor(TensorDictModuleBase):
    """The official policy as a TorchRL actor: reads the env's ``point_cloud`` and ``agent_pos`` (``obs_frames``
    = its ``n_obs_steps`` frames each, stacked by the env) and ``is_init``, writes ``action``.

    As the official runner: ``predict_action`` on the newest ``n_obs_steps`` frames, then its
    ``n_action_steps`` actions one a step, and ``reset()`` at each episode's start. Each env row keeps its
    own official state (CDP3's action buffer, noise levels and K/V caches, ``cache_start_idx``); rows that
    need a chunk at the same point of their episodes are sampled in one batch, their states stacked.
    """

    def __init__(self, policy):
        super().__init__()
        self.policy = policy.eval()
        self.obs_frames = int(policy.n_obs_steps)
        self.in_keys, self.out_keys = [*OBS_KEYS, "is_init"], ["action"]
        self.rows: dict[int, dict] = {}

    def _fresh(self) -> dict:
        return {"queue": [], "calls": 0, "state": None}

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        flat = td.reshape(-1) if td.batch_dims else td.unsqueeze(0)
        init = flat.get("is_init").reshape(-1)
        for i in range(flat.shape[0]):
            if bool(init[i]) or i not in self.rows:
                self.rows[i] = self._fresh()
        need = [i for i in range(flat.shape[0]) if not self.rows[i]["queue"]]
        groups: dict[int, list[int]] = {}
        for i in need:  # rows at the same call of their episodes share cache_start_idx: one batch
            groups.setdefault(self.rows[i]["calls"], []).append(i)
        for calls, rows in groups.items():
            self._load([self.rows[i]["state"] for i in rows], calls)
            obs = {k: flat.get(k)[rows].float().to(self.policy.device) for k in OBS_KEYS}
            actions = self.policy.predict_action(obs)["action"]  # (rows, n_action_steps, Da)
            for j, i in enumerate(rows):
                self.rows[i]["queue"] = list(actions[j].unbind(0))
                self.rows[i]["state"] = self._take(j)
                self.rows[i]["calls"] += 1
        action = torch.stack([self.rows[i]["queue"].pop(0) for i in range(flat.shape[0])])
        action = action.reshape(*td.batch_size, -1)
        td.set("action", action.to(td.device if td.device is not None else flat.get("agent_pos").device))
        return td

    def _load(self, states, calls: int):
        """The official policy's buffer set to these rows' states, stacked (none yet: its reset)."""
        if not hasattr(self.policy, "action_buffer"):  # DP3: no state between calls
            return
        self.policy.reset()
        if states[0] is None:
            return
        for name in _STATE:
            setattr(self.policy, name, torch.cat([s[name] for s in states]) if states[0][name] is not None else None)
        self.policy.cache_start_idx = states[0]["cache_start_idx"]

    def _take(self, j: int):
        if not hasattr(self.policy, "action_buffer"):
            return None
        state = {name: (None if getattr(self.policy, name) is None else getattr(self.policy, name)[j:j + 1].clone())
                 for name in _STATE}
        state["cache_start_idx"] = self.policy.cache_start_idx
        return state

    def reset(self):
        self.rows.clear()
