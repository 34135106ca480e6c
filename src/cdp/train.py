"""Training: AdamW, cosine LR with warm-up, EMA, atomic checkpoints, exact resume, DDP.

Run it as ``cdp train ...`` or, for several processes,
``torchrun --nproc_per_node N -m cdp train ...`` (same arguments): each rank
draws its own windows, gradients are averaged by ``DistributedDataParallel``
(gloo on CPU, nccl on GPU), and rank 0 logs and writes checkpoints.
"""
from __future__ import annotations

import copy
import dataclasses
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn

from .data import DemoDataset, WindowSampler, fit_normalizer, windows_buffer
from .data.windows import assemble_windows, gather, stored_frames
from .folders import RECORD, FolderError, FolderRecord, run_lock
from .policy import CausalDiffusionPolicy, atomic_save, read_checkpoint

log = logging.getLogger(__name__)

__all__ = ["TrainConfig", "Trainer", "EMA", "CHECKPOINT", "RunFolderError", "claim_run_folder", "run_lock",
           "estimate_train_bytes", "top_k_mean"]

CHECKPOINT = "checkpoint.pt"
TRAIN_FORMAT = "cdp.TrainCheckpoint"
LOCK = ".cdp-run.lock"
__all__ += ["LOCK"]


RunFolderError = FolderError  # a run folder that cannot be used: not writable, in use, or holding others' files

# What a run may create in its folder besides its logs (recorded before it is created).
_RUN_FILES = (CHECKPOINT, f".{CHECKPOINT}.cdp-tmp", "checkpoint.eval.json", "config.yaml", "command.txt")


def claim_run_folder(out, resume: bool = False, overwrite: bool = False) -> Path:
    """Check that ``out`` can take this run, before any expensive work; returns it.

    A fresh run needs an empty (or new) folder; ``resume`` needs the checkpoint there;
    ``overwrite`` deletes what cdp's record (:class:`~cdp.folders.FolderRecord`) says an earlier
    run created, and nothing else: a folder with other files is refused. Raises
    :class:`RunFolderError` with the reason in one line.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=out, prefix=".cdp-probe-")
        probe.close()
    except OSError as err:
        raise RunFolderError(f"--out {out}: cannot write there ({err.strerror or err})") from None
    record = FolderRecord(out)
    recorded = {p.name for p in map(Path, record.paths()) if len(Path(p).parts) == 1}
    entries = [p for p in out.iterdir() if p.name not in (LOCK, RECORD)]
    other = [p for p in entries if p.name not in recorded]
    ours = [p for p in entries if p.name in recorded]
    if resume:
        if not (out / CHECKPOINT).is_file():
            raise RunFolderError(f"--resume: no checkpoint at {out / CHECKPOINT}")
        return out
    if other:
        names = ", ".join(sorted(p.name for p in other)[:3])
        raise RunFolderError(f"--out {out} holds files cdp did not write ({names}); cdp never deletes or writes over "
                             "them: choose another --out")
    failed = ours and not (out / CHECKPOINT).exists()  # a run that died before its first checkpoint
    if ours and not overwrite and not failed:
        raise RunFolderError(f"--out {out} holds another run ({', '.join(sorted(p.name for p in ours))}): "
                             "pass --resume to continue it, --overwrite to replace it, or another --out")
    record.remove_all()
    return out


def _trim_csv_logs(out: Path, step: int) -> None:
    """Drop CSV log rows after ``step`` in the log folders cdp recorded: a resumed run logs those
    steps again, once. No other CSV is read or written."""
    for folder in FolderRecord(out).existing():
        if not folder.is_dir() or folder.is_symlink():
            continue
        for csv in folder.rglob("*.csv"):
            if csv.is_symlink() or "scalars" not in csv.relative_to(folder).parts:
                continue
            lines = csv.read_text().splitlines(keepends=True)
            kept = [line for line in lines if not line.strip() or int(float(line.split(",", 1)[0])) <= step]
            if len(kept) != len(lines):
                tmp = csv.with_name(f".{csv.name}.tmp")
                tmp.write_text("".join(kept))
                os.replace(tmp, csv)


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping settings (defaults: Diffusion Policy's recipe).

    ``bf16`` trains under bfloat16 autocast and ``compile`` wraps the loss in
    ``torch.compile``; together they are the fast setting (at the official
    size on 2 CPU cores with AMX: ~300 ms a step at batch 64, against ~780 in
    float32 eager; ``benchmarks/results/train_throughput.md``).
    """

    steps: int = 20_000
    batch_size: int = 64
    lr: float = 1e-4
    betas: tuple = (0.9, 0.95)
    weight_decay: float = 1e-3
    encoder_weight_decay: float = 1e-6
    warmup_steps: int = 500
    grad_clip: float = 1.0
    ema_power: float = 0.75
    ema_max: float = 0.9999
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 1000
    eval_every: int = 0
    eval_episodes: int = 10
    eval_max_steps: int = 200
    compile: bool = False
    bf16: bool = False
    device: str = "cpu"
    normalize: str = "min-max"

    def __post_init__(self):
        from .config import check_types

        check_types(self, "TrainConfig")
        from .normalizer import MODES

        if self.normalize not in MODES:
            raise ValueError(f"TrainConfig.normalize: one of {MODES}, got {self.normalize!r}")
        for name in ("steps", "batch_size", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "eval_every", "eval_episodes", "eval_max_steps", "seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("lr", "weight_decay", "encoder_weight_decay", "grad_clip", "ema_power"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name}: must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.ema_max <= 1:
            raise ValueError(f"TrainConfig.ema_max: must lie in [0, 1], got {self.ema_max}")
        self.betas = tuple(float(b) for b in self.betas)
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"TrainConfig.betas: must be two numbers in [0, 1), got {self.betas}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d


def estimate_train_bytes(config, batch_size: int, obs_shapes: dict, action_dim: int) -> int:
    """A rough upper estimate of a training step's memory (float32): the gathered window frames, the
    transformer's activations kept for backward, the attention maps and the weights with their
    gradients, AdamW moments and EMA. Used to refuse sizes that cannot fit, before any allocation."""
    cfg = config
    frames = cfg.obs_frames * (1 + cfg.n_chunks) + cfg.horizon + cfg.history
    frame_bytes = sum(4 * math.prod(s) for s in obs_shapes.values()) + 4 * action_dim
    tokens = cfg.history + cfg.horizon
    memory = (1 + cfg.n_chunks) * cfg.obs_frames * max(1, max((s[0] for s in obs_shapes.values() if len(s) == 2),
                                                               default=1))
    per_layer = tokens * cfg.d_model * 24 + cfg.n_heads * tokens * (tokens + memory) * 3
    width = cfg.d_model
    params = cfg.n_layers * 16 * width * width + 4 * width * width
    return int(batch_size * (frames * frame_bytes * 3 + 4 * cfg.n_layers * per_layer) + 5 * 4 * params)


class EMA:
    """Diffusion Policy's EMA of the weights: decay ``1 - (1 + step) ** -power``, capped at ``max``."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay = power, max_decay
        self.step = 0

    def decay(self) -> float:
        return 0.0 if self.step == 0 else min(self.max_decay, 1 - (1 + self.step) ** -self.power)

    @torch.no_grad()
    def update(self, model: nn.Module):
        d = self.decay()
        torch._foreach_lerp_(list(self.model.parameters()), [p.detach() for p in model.parameters()], 1 - d)
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)
        self.step += 1


class _Loss(nn.Module):
    """The policy's loss as a forward, so DistributedDataParallel can hook it."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, batch, generator=None):
        return self.policy.loss(batch, generator=generator)["loss"]


def _dist():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return world, rank


class Trainer:
    """Trains a policy on a dataset; resumable from its checkpoint.

    Args:
        policy: the policy to train (its normaliser is fitted to the data
            on a fresh start).
        dataset: the demonstrations: a :class:`~cdp.data.DemoDataset`, or a
            ``TensorDictReplayBuffer`` whose sampler is a :class:`~cdp.data.WindowSampler`
            (e.g. filled by a ``Collector``; its storage is read, never loaded whole).
        config: a :class:`TrainConfig`.
        out: the run folder (``checkpoint.pt``, logs).
        eval_fn: ``eval_fn(policy) -> dict`` of metrics, run every
            ``eval_every`` steps and at the end, on the EMA weights.
        logger: a TorchRL logger, or ``"csv"`` (the default: a ``CSVLogger`` in ``out``),
            ``"tensorboard"``, ``"wandb"``, or ``None`` for no logs.
        run_info: JSON-able facts kept in the checkpoint (env, obs, dataset).
        overwrite: let :meth:`fit` replace an earlier run in ``out`` (its checkpoint and logs);
            without it, and without :meth:`resume`, a folder holding a run is refused, as is one
            holding files cdp did not write (the CLI's rules, :func:`claim_run_folder`).
        claim_folder: check ``out`` as above when :meth:`fit` starts (the CLI has checked it already).
    """

    def __init__(self, policy: CausalDiffusionPolicy, dataset: DemoDataset, config: TrainConfig, out, eval_fn=None,
                 logger="csv", run_info: dict | None = None, progress: bool = True, overwrite: bool = False,
                 claim_folder: bool = True):
        from .folders import check_fits_memory

        check_fits_memory(estimate_train_bytes(policy.config, config.batch_size, policy.obs_shapes, policy.action_dim),
                          f"Trainer: training at batch_size={config.batch_size}")
        self.world, self.rank = _dist()
        self.config = config
        self.out = Path(out)
        self.device = torch.device(config.device)
        if self.world > 1 and not torch.distributed.is_initialized():
            backend = "nccl" if self.device.type == "cuda" else "gloo"
            torch.distributed.init_process_group(backend)
            if self.device.type == "cuda":
                self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
                torch.cuda.set_device(self.device)
        self.policy = policy.to(self.device)
        self.dataset = dataset
        self.eval_fn = eval_fn
        self.run_info = dict(run_info or {})
        self.progress = progress and self.rank == 0
        torch.manual_seed(config.seed + self.rank)
        self.window_gen = torch.Generator().manual_seed(config.seed * 1000 + self.rank)
        self.buffer = self._windows(dataset)
        self.noise_gen = torch.Generator(device=self.device).manual_seed(config.seed * 1000 + 500 + self.rank)
        enc_params = list(policy.encoder.parameters())
        enc_ids = {id(p) for p in enc_params}
        rest = [p for p in policy.parameters() if id(p) not in enc_ids]
        # fused: one kernel over all tensors, not ~10 per tensor (-20 ms a step at the official size on CPU)
        self.optimizer = torch.optim.AdamW(
            [{"params": rest, "weight_decay": config.weight_decay},
             {"params": enc_params, "weight_decay": config.encoder_weight_decay}],
            lr=config.lr, betas=config.betas, fused=True)
        warm, total = config.warmup_steps, config.steps

        def schedule(step):
            if step < warm:
                return (step + 1) / warm
            return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))

        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, schedule)
        self.step = 0
        self.train_seconds = 0.0  # wall time in training steps, summed over resumes (what the run cost)
        # Each evaluation made during training, {"step": s, "success_rate": ...}: kept in the checkpoint, so that
        # the paper's metric (the mean of the top k of the evaluations, `top_k_mean`) survives a resume.
        self.evals: list[dict] = []
        self.ema = None
        self.loss_module = _Loss(self.policy)
        if self.world > 1:
            self.loss_module = nn.parallel.DistributedDataParallel(self.loss_module)
        if config.compile:
            self.loss_module = torch.compile(self.loss_module)
        self.logger = logger
        self.overwrite = overwrite
        self._claimed = not claim_folder
        self._resumed = False
        self.history: list[float] = []

    def _windows(self, data):
        """A replay buffer of training windows over ``data`` (a dataset, or a buffer with a WindowSampler)."""
        from torchrl.data import TensorDictReplayBuffer

        if isinstance(data, DemoDataset):
            buffer = windows_buffer(data, self.policy.config, self.config.batch_size, generator=self.window_gen)
        elif isinstance(data, TensorDictReplayBuffer):
            if not isinstance(data.sampler, WindowSampler):
                raise ValueError(f"Trainer: the replay buffer samples with {type(data.sampler).__name__}; "
                                 "give it sampler=cdp.data.WindowSampler(config)")
            data.sampler.generator = self.window_gen
            buffer = data
        else:
            raise TypeError(f"Trainer: data must be a DemoDataset or a TensorDictReplayBuffer, got {type(data).__name__}")
        inner = stored_frames(buffer.storage)
        missing = [k for k in ["action", *self.policy.obs_keys] if k not in inner.keys(True, True)]
        if missing:
            raise ValueError(f"Trainer: the data has no {missing} (it has {sorted(map(str, inner.keys(True, True)))})")
        action_dim = inner.get("action").shape[-1]
        if action_dim != self.policy.action_dim:
            raise ValueError(f"the data's actions have {action_dim} dims, the policy acts in {self.policy.action_dim}")
        return buffer

    def sample(self) -> TensorDictBase:
        """A batch of training windows (gathered from the storage, assembled, on the device).

        The sampler's indices are gathered for the keys the loss reads only (a collector's
        buffer also holds ``"next"``, rewards, ...), straight from a tensor storage.
        """
        storage = self.buffer.storage
        index, info = self.buffer.sampler.sample(storage, self.config.batch_size)
        raw = gather(storage, index, ["action", *self.policy.obs_keys])
        for key, value in info.items():
            raw.set(key, value)
        return assemble_windows(raw, self.policy.config, obs_shapes=self.policy.obs_shapes).to(self.device)

    # -- checkpoints -----------------------------------------------------------
    def state(self) -> dict:
        # The RNG states first: nothing below may move them, but a resumed run must start where this one stands.
        rng = {"torch": torch.get_rng_state(), "window": self.window_gen.get_state(),
               "noise": self.noise_gen.get_state().cpu()}
        return {
            "format": TRAIN_FORMAT,
            "policy": self.ema.model.payload(),  # what evaluation and `CausalDiffusionPolicy.load` use
            "model": self.policy.payload(),
            "ema_step": self.ema.step,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": rng,
            "step": self.step,
            "train_seconds": self.train_seconds,
            "evals": list(self.evals),
            "train_config": self.config.to_dict(),
            "run": self.run_info,
        }

    def save(self, path=None):
        if self.rank == 0:
            if path is None:
                FolderRecord(self.out).add(CHECKPOINT, f".{CHECKPOINT}.cdp-tmp")
                atomic_save(self.state(), self.out / CHECKPOINT, tmp_name=f".{CHECKPOINT}.cdp-tmp")
            else:
                atomic_save(self.state(), path)

    def resume(self, path=None):
        """Continue from a checkpoint: weights, EMA, optimiser, LR schedule, RNG states, step."""
        path = Path(path or self.out / CHECKPOINT)
        ckpt = read_checkpoint(path, map_location=self.device)
        if ckpt.get("format") != TRAIN_FORMAT:
            raise ValueError(f"{path} is not a cdp training checkpoint")
        model = CausalDiffusionPolicy.from_payload(ckpt["model"], config=self.policy.config, source=str(path))
        self.policy.load_state_dict(model.state_dict())
        self.ema = EMA(self.policy, self.config.ema_power, self.config.ema_max)
        ema = CausalDiffusionPolicy.from_payload(ckpt["policy"], source=str(path))
        self.ema.model.load_state_dict(ema.state_dict())
        self.ema.step = ckpt["ema_step"]
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["rng"]["torch"].cpu())
        self.window_gen.set_state(ckpt["rng"]["window"].cpu())
        self.noise_gen.set_state(ckpt["rng"]["noise"].to(self.noise_gen.device) if self.device.type == "cuda"
                                 else ckpt["rng"]["noise"].cpu())
        self.step = ckpt["step"]
        self.train_seconds = float(ckpt.get("train_seconds", 0.0))  # checkpoints before it: from this resume on
        self.evals = [dict(e) for e in ckpt.get("evals", [])]
        self._resumed = True
        if self.rank == 0:
            _trim_csv_logs(self.out, self.step)
        return self

    # -- the loop ------------------------------------------------------------------
    def train_step(self) -> float:
        self.policy.train()
        batch = self.sample()
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.bf16):
            loss = self.loss_module(batch, generator=self.noise_gen)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        value = loss.item()
        if not math.isfinite(value):
            # Before the optimiser step: the weights, the EMA and the last checkpoint stay as they were.
            ckpt = self.out / CHECKPOINT
            kept = f"the last checkpoint {ckpt} is kept" if ckpt.exists() else "no checkpoint was written"
            raise FloatingPointError(
                f"training loss is {value} at step {self.step + 1}; stopped before updating the weights and "
                f"{kept} (a NaN/inf in the data, or a learning rate too high?)")
        if self.config.grad_clip:
            nn.utils.clip_grad_norm_(self.policy.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.ema.update(self.policy)
        self.step += 1
        return value

    def fit(self, steps: int | None = None) -> dict:
        """Train up to ``config.steps`` (or ``steps`` more); returns the last metrics.

        Holds the run folder's lock (:class:`run_lock`) while it trains.
        """
        cfg = self.config
        if self.rank != 0:
            self._start()
            return self._fit(self._end(steps))
        with run_lock(self.out):
            if not self._claimed:
                claim_run_folder(self.out, resume=self._resumed, overwrite=self.overwrite)
                self._claimed = True
            self._start()
            return self._fit(self._end(steps))

    def _end(self, steps):
        return self.config.steps if steps is None else min(self.config.steps, self.step + steps)

    def _start(self):
        cfg = self.config
        if isinstance(self.logger, str):
            self.logger = make_logger(self.logger, self.out) if self.rank == 0 else None
        if self.ema is None:
            fit_normalizer(self.policy, self.dataset, mode=cfg.normalize)
            self.ema = EMA(self.policy, cfg.ema_power, cfg.ema_max)

    def _fit(self, end: int) -> dict:
        from tqdm.auto import tqdm

        cfg = self.config
        metrics = {}
        bar = tqdm(total=end, initial=self.step, desc="train", unit="step", disable=not self.progress)
        t0, window = time.time(), []
        while self.step < end:
            started = time.time()
            loss = self.train_step()
            self.train_seconds += time.time() - started
            self.history.append(loss)
            window.append(loss)
            bar.update(1)
            if self.step % cfg.log_every == 0 or self.step == end:
                metrics = {"train/loss": sum(window) / len(window), "train/lr": self.scheduler.get_last_lr()[0],
                           "train/steps_per_s": len(window) / max(1e-9, time.time() - t0)}
                bar.set_postfix(loss=f"{metrics['train/loss']:.4f}")
                self._log(metrics)
                t0, window = time.time(), []
            if self.eval_fn is not None and self.rank == 0 and (
                    (cfg.eval_every and self.step % cfg.eval_every == 0) or self.step == cfg.steps):
                result = self.eval_fn(self.ema.model)
                numbers = {k: v for k, v in result.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
                self._log({f"eval/{k}": v for k, v in numbers.items()})
                self.evals = [e for e in self.evals if e["step"] != self.step] + [{"step": self.step, **numbers}]
                frames = result.pop("frames", None)
                if frames is not None and self.logger is not None:
                    log_video(self.logger, "eval/rollout", frames[None], self.step)  # (1, T, C, H, W)
                metrics.update({f"eval/{k}": v for k, v in result.items()})
            # After the evaluation of this step, so that the checkpoint holds it.
            if self.step % cfg.checkpoint_every == 0 or self.step == end:
                self.save()
        bar.close()
        if self.world > 1:
            self._check_ranks_agree()
        return metrics

    def _check_ranks_agree(self):
        """All ranks must end with the same weights; say so (and fail loudly if not)."""
        flat = torch.cat([p.detach().reshape(-1).double() for p in self.policy.parameters()])
        checksum = torch.stack([flat.sum(), (flat * torch.arange(flat.numel(), dtype=torch.float64)).sum()])
        gathered = [torch.zeros_like(checksum) for _ in range(self.world)]
        torch.distributed.all_gather(gathered, checksum.to(self.device))
        print(f"rank {self.rank}: weights checksum {checksum[0].item():.10e} {checksum[1].item():.10e}", flush=True)
        if any(not torch.equal(gathered[0], g) for g in gathered[1:]):
            raise RuntimeError("DDP ranks ended with different weights")

    def log_resume(self, notes) -> None:
        """The settings a resume changed, in the run's log (the logger's hparams, keyed by the step)."""
        if self.logger is not None and self.rank == 0 and notes:
            self.logger.log_hparams({f"resume_at_step_{self.step}": "; ".join(notes)})

    def _log(self, metrics: dict):
        if self.logger is None or self.rank != 0:
            return
        for k, v in metrics.items():
            if isinstance(v, (int, float)):
                self.logger.log_scalar(k, float(v), step=self.step)


def top_k_mean(evals, k: int = 5, key: str = "success_rate") -> dict:
    """The final evaluation and the mean of the best ``k`` of ``evals`` (a run's ``Trainer.evals``).

    The paper (as 3D Diffusion Policy) reports the mean of the top 5 of the evaluations made during
    training; a single final checkpoint is what a user deploys. Both, so a result can be set beside
    either. With fewer than ``k`` evaluations the mean is over all of them (``"k"`` says how many).

    Example:
        >>> top_k_mean([{"step": 100, "success_rate": 0.2}, {"step": 200, "success_rate": 0.6},
        ...             {"step": 300, "success_rate": 0.4}], k=2)
        {'final': 0.4, 'top_k_mean': 0.5, 'k': 2, 'evaluations': 3, 'best_step': 200}
    """
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"top_k_mean: k must be a positive integer, got {k!r}")
    scored = [e for e in evals if key in e]
    if not scored:
        raise ValueError(f"top_k_mean: no evaluation records {key!r} (evaluations: {len(evals)})")
    ordered = sorted(scored, key=lambda e: e["step"])
    best = sorted(ordered, key=lambda e: -e[key])[:k]
    return {"final": ordered[-1][key], "top_k_mean": sum(e[key] for e in best) / len(best), "k": len(best),
            "evaluations": len(ordered), "best_step": best[0]["step"]}


def make_logger(kind: str, out: Path, name: str = "cdp"):
    """A TorchRL logger: ``csv`` (default), ``tensorboard`` or ``wandb`` (when installed), or ``none``."""
    if kind == "none":
        return None
    from torchrl.record.loggers import CSVLogger, get_logger

    FolderRecord(out).add(name)  # the logger writes under out/name: recorded as cdp's before it exists

    if kind == "csv":
        # Rollout videos are kept as tensors (.pt): get_logger's MP4 would need torchcodec.
        return CSVLogger(exp_name=name, log_dir=str(out), video_format="pt")
    return get_logger(kind, logger_name=str(out), experiment_name=name)


def log_video(logger, tag: str, video, step: int) -> bool:
    """``logger.log_video`` where the logger can write videos here; ``False`` (and one warning a process) where it
    cannot: TorchRL's TensorBoard and W&B loggers write them through moviepy, which cdp does not need (its own
    MP4s are written by PyAV), so a missing moviepy costs the logged copy, never the run."""
    import importlib.util

    if type(logger).__name__ in ("TensorboardLogger", "WandbLogger") and importlib.util.find_spec("moviepy") is None:
        if not _VIDEO_NOTED:
            _VIDEO_NOTED.append(tag)
            log.warning("%s logs videos through moviepy, which is not installed: %r is not logged there "
                        "(pip install moviepy; `cdp eval --video` writes MP4 files all the same)",
                        type(logger).__name__, tag)
        return False
    logger.log_video(tag, video, step=step)
    return True


_VIDEO_NOTED: list = []


if __name__ == "__main__":  # the entry is the CLI's (cdp/__main__.py): this module does not import it
    raise SystemExit("cdp: error: run `python -m cdp train ...` (under torchrun: `torchrun ... -m cdp train ...`)")
