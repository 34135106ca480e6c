"""Export a policy for deployment: the encoder and the cached AR step as ``torch.export`` programs.

``export(policy, folder)`` writes::

    folder/encode.pt2        observations (B, obs_frames, *frame) in env units -> tokens (B, T_mem, D)
    folder/ar_step.pt2       tokens, history, mask, chunk tokens, step, noise[, K/V cache]
                             -> the queue (normalised and in env units)[, the next K/V cache]
    folder/*.aoti.pt2        the same, compiled ahead of time by AOTInductor (``aot=True``)
    folder/export.json       the state layout and the schedule of chunks and AR steps
    folder/cdp_runtime.py    the stepping loop (:mod:`cdp.runtime`), torch alone

The normaliser is inside the programs, so they take and give env units. The
programs are traced in float32 on the policy's device for a fixed batch; the
state between AR steps (the history, the queue, the chunk tokens, the K/V
cache) is what :class:`cdp.CDPActor` keeps, held by the runtime instead of a
tensordict. The folder is written beside its destination and renamed into
place, so an interrupted export leaves no half folder; an existing folder is
replaced only if it is an earlier export (a user's folder is refused).
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
import threading
import time
import warnings
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

from . import runtime
from .folders import FolderError, fsync_dir, run_lock

__all__ = ["export_policy"]

log = logging.getLogger(__name__)
_EXPORTING = threading.Lock()


class _Encode(nn.Module):
    """The policy's observation tokens from plain tensors, in the order of ``policy.obs_keys``."""

    def __init__(self, policy):
        super().__init__()
        # Only the parts this program runs are submodules, so only their weights go into it.
        self.encoder, self.normalizer = policy.encoder, policy.normalizer
        object.__setattr__(self, "_policy", policy)

    def forward(self, *obs):
        td = TensorDict(dict(zip(self._policy.obs_keys, obs)), batch_size=[obs[0].shape[0]])
        return self._policy.encode(td)                                        # (B, T_mem, D)


class _ARStep(nn.Module):
    """One AR step as the actor runs it: the queue in both units, and the cache the next AR step reads."""

    def __init__(self, policy, use_cache: bool):
        super().__init__()
        self.sampler, self.normalizer = policy.sampler, policy.normalizer
        object.__setattr__(self, "_policy", policy)
        self.use_cache = use_cache

    def forward(self, obs_tokens, action_history, history_mask, chunk_obs, step, noise, kv_cache=None):
        policy = self._policy
        targets, kv = policy.sampler.sample(obs_tokens, action_history, history_mask, chunk_obs.to(obs_tokens.dtype),
                                            step, noise=noise, past_kv=kv_cache)
        queue = targets[:, : policy.config.n_valid]                           # (B, n_valid, A), normalised
        actions = policy.normalizer.unnormalize("action", queue)              # (B, n_valid, A), env units
        if not self.use_cache:
            return queue, actions
        keep = kv_cache.shape[-2]
        # Contiguous: the cache comes back as the next AR step's input, and an AOTInductor package reads its
        # inputs with the strides it was compiled for (a slice's strides gave actions 1e-3 off).
        return queue, actions, kv[..., kv.shape[-2] - keep:, :].to(kv_cache.dtype).contiguous()  # (B, L, 2, H, keep, d)


def _aot_difference(folder: Path, obs: list) -> float:
    """Largest difference between the actions of the packages and of the programs over three AR steps."""
    compiled, programs = runtime.ExportedPolicy(folder), runtime.ExportedPolicy(folder, aot=False)
    g = torch.Generator().manual_seed(1)
    worst = 0.0
    for _ in range(3 * compiled.meta["n_valid"]):
        frame = {k if isinstance(k, str) else tuple(k): torch.randn(x.shape, generator=g)
                 for k, x in zip(compiled.meta["obs_keys"], obs)}
        worst = max(worst, (compiled.act(frame) - programs.act(frame)).abs().max().item())
    return worst


@contextlib.contextmanager
def _eager(sampler):
    """The sampler's eager denoising step while exporting (a compiled step cannot be traced again)."""
    compiled, sampler._compiled = sampler._compiled, None
    try:
        yield
    finally:
        sampler._compiled = compiled


def _int8_copy(policy):
    """A copy of ``policy`` whose transformer's linear layers are int8 (:mod:`cdp.inference.quant`)."""
    import copy

    from .inference.quant import quantize_int8

    out = copy.deepcopy(policy)
    out.sampler.transformer = quantize_int8(out.sampler.transformer)
    return out


def export_policy(policy, folder, batch: int = 1, aot: bool = False, use_cache: bool | None = None,
                  weights: str = "float32") -> Path:
    """Write ``policy``'s encoder and AR step to ``folder`` (see the module's docstring); returns the folder.

    Args:
        policy: a :class:`~cdp.CausalDiffusionPolicy` (put in eval mode).
        folder: where to write: a new or empty folder, or an earlier export (replaced); a folder
            holding anything else is refused.
        batch: the number of envs the programs step at once.
        aot: also compile each program with AOTInductor (``*.aoti.pt2``,
            loaded in preference by the runtime): C++ kernels, no Python
            between them; minutes of compiling.
        use_cache: as :class:`~cdp.CDPActor`'s (default: cache when it is exact).
        weights: ``"float32"``, or ``"int8"``: the AR step's transformer with int8 linear layers
            (int8 weights per output channel, activations quantised per row at each call, as
            ``optimize_for_inference(weights="int8")`` runs it; a quarter of those weights' bytes;
            CPU only). The encoder stays float32.
    """
    from .actor import CDPActor

    if weights not in ("float32", "int8"):
        raise ValueError(f"export: weights must be 'float32' or 'int8', got {weights!r}")
    if weights == "int8":
        from .inference.quant import check_int8

        check_int8(policy.device)
    folder = Path(folder)
    if folder.is_symlink():  # replacing it would put a folder where the user's link was
        raise FolderError(f"export: {folder} is a symbolic link; give the folder it points to, or a new one")
    _check_replaceable(folder)
    # torch.export and AOTInductor keep process-wide state while tracing and compiling (two exports from two
    # threads at once failed inside torch), so a process exports one policy at a time.
    with _EXPORTING:
        policy.eval()
        actor = CDPActor(policy, use_cache=use_cache, cache_dtype=torch.float32)
        cfg = policy.config
        dev = policy.device
        specs = actor.state_specs()
        g = torch.Generator().manual_seed(0)
        obs = [torch.randn(batch, cfg.obs_frames, *policy.obs_shapes[k], generator=g).to(dev) for k in policy.obs_keys]
        state = {k: torch.zeros(batch, *spec.shape, dtype=spec.dtype, device=dev) for k, spec in specs.items()}
        started = time.perf_counter()
        stepping = _int8_copy(policy) if weights == "int8" else policy
        with torch.no_grad(), _eager(policy.sampler), _eager(stepping.sampler):
            encode = torch.export.export(_Encode(policy), tuple(obs))
            tokens = encode.module()(*obs)
            inputs = [tokens, state["action_history"], state["history_mask"], state["chunk_obs"],
                      torch.zeros(batch, dtype=torch.long, device=dev),
                      torch.zeros(batch, cfg.horizon, policy.action_dim, device=dev)]
            if actor.use_cache:
                inputs.append(state["kv_cache"])
            ar_step = torch.export.export(_ARStep(stepping, actor.use_cache), tuple(inputs))
        log.info("export: traced the encoder and the AR step in %.1f s", time.perf_counter() - started)
        meta = {
            "format": runtime.FORMAT,
            "batch": batch,
            "obs_keys": [k if isinstance(k, str) else list(k) for k in policy.obs_keys],
            "obs_shapes": [list(policy.obs_shapes[k]) for k in policy.obs_keys],
            "obs_frames": cfg.obs_frames,
            "action_dim": policy.action_dim,
            "history": cfg.history,
            "chunk": cfg.chunk,
            "n_valid": cfg.n_valid,
            "horizon": cfg.horizon,
            "use_cache": actor.use_cache,
            "state_dtype": "float32",
            "weights": weights,
            "state_shapes": {k: list(spec.shape) for k, spec in specs.items() if k != "step"},
            "device": str(dev),
            "torch": torch.__version__,
        }
        parent = folder.resolve().parent
        parent.mkdir(parents=True, exist_ok=True)
        # A full disk makes torch's archive writer abort the process: checked first. Each program holds its
        # modules' weights, AOTInductor packages again as much.
        size = sum(t.numel() * t.element_size() for t in [*policy.parameters(), *policy.buffers()])
        need, free = (2 + 2 * aot) * size + (8 << 20), shutil.disk_usage(parent).free
        if free < need:
            raise FolderError(f"export: {parent} has {free / 1e6:.0f} MB free; the export needs about "
                              f"{need / 1e6:.0f} MB")
        with run_lock(folder, path=parent / f".{folder.name}.cdp-lock"):  # a second export to it at once is refused
            _write(folder, parent, encode, ar_step, meta, obs, aot)
        return folder


_EXPORT_FILES = ("encode.pt2", "ar_step.pt2", "encode.aoti.pt2", "ar_step.aoti.pt2", "cdp_runtime.py", "export.json")


def _check_replaceable(folder: Path) -> None:
    """A folder an export may replace: new, empty, or an earlier export holding only the files its manifest
    records (an export replaces the whole folder, so anything else in it would be deleted)."""
    if not folder.exists():
        return
    if not folder.is_dir():
        raise FolderError(f"export: {folder} is a file, not a folder")
    names = sorted(p.name for p in folder.iterdir())
    if not names:
        return
    if "export.json" not in names:
        raise FolderError(f"export: {folder} holds files and is not a cdp export (no export.json); give a new "
                          "or an empty folder")
    try:
        meta = json.loads((folder / "export.json").read_text())
    except (ValueError, OSError):
        meta = None
    if not isinstance(meta, dict) or meta.get("format") != runtime.FORMAT:
        raise FolderError(f"export: {folder / 'export.json'} is not a cdp export's; cdp replaces only its own "
                          "exports: give a new or an empty folder")
    recorded = set(meta["files"]) | {"export.json"} if isinstance(meta.get("files"), dict) else set(_EXPORT_FILES)
    foreign = [n for n in names if n not in recorded or not (folder / n).is_file()]
    if foreign:
        raise FolderError(f"export: {folder / foreign[0]} is not a file cdp's export wrote, and replacing the "
                          "export would delete it; move it out, or give another folder")


def _write(folder: Path, parent: Path, encode, ar_step, meta: dict, obs: list, aot: bool) -> None:
    """The folder's files, written beside it and renamed into place (an earlier export moved aside first)."""
    work = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=parent))
    try:
        with warnings.catch_warnings():
            # The transformer's Linear weights are (in, out)-ordered views of their own storage (see
            # CausalActionTransformer._init_weights); the archive writer stores such a storage whole, with
            # the view's strides (the test loads it and gets the same actions), and warns that no
            # contiguous tensor covers it.
            warnings.filterwarnings("ignore", message="No complete tensor found in the group")
            torch.export.save(encode, str(work / "encode.pt2"))
            torch.export.save(ar_step, str(work / "ar_step.pt2"))
        shutil.copyfile(runtime.__file__, work / "cdp_runtime.py")
        (work / "export.json").write_text(json.dumps(runtime.seal(work, meta), indent=1))
        if aot:
            from .inference.kernels import AUTOTUNE, cpp_gemm_template

            # As optimize_for_inference compiles float32 on a CPU: frozen weights, GEMMs on Inductor's C++
            # template (AOTInductor's defaults keep MKL's unpacked GEMM, which reads every weight cold).
            cpu = meta["device"].startswith("cpu")
            configs = {"freezing": True, **(AUTOTUNE if cpu else {})}
            for name, program in (("encode", encode), ("ar_step", ar_step)):
                started = time.perf_counter()
                with cpp_gemm_template(cpu):
                    torch._inductor.aoti_compile_and_package(program, package_path=str(work / f"{name}.aoti.pt2"),
                                                             inductor_configs=configs)
                log.info("export: compiled %s ahead of time in %.1f s", name, time.perf_counter() - started)
            meta["aot_max_abs_diff"] = _aot_difference(work, obs)
            if meta["aot_max_abs_diff"] > 1e-5:
                log.warning("export: the AOTInductor packages' actions differ from the programs' by up to %.1e "
                            "over three AR steps (ExportedPolicy(..., aot=False) runs the programs)",
                            meta["aot_max_abs_diff"])
            (work / "export.json").write_text(json.dumps(runtime.seal(work, meta), indent=1))
        fsync_dir(work)
        _check_replaceable(folder)  # again, under the lock: files added since the first check are kept
        if folder.exists():  # an earlier export: moved aside, then removed once the new one is in place
            old = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old.", dir=parent))
            os.replace(folder, old / folder.name)
            os.replace(work, folder)
            shutil.rmtree(old)
        else:
            os.replace(work, folder)
        fsync_dir(parent)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
