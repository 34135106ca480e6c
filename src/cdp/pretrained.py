"""Pretrained folders: ``config.json`` and ``model.safetensors``, the layout hub models use, loadable without pickles.

``config.json`` holds everything but the weights as JSON: the :class:`~cdp.CDPConfig`, the
action dimension, the observation keys and frame shapes, the encoder's recipe and the
composition (as a checkpoint records them), the normaliser's statistics (readable; the
weights file's copy is the one loaded, and the two must agree), and the SHA-256 of
``model.safetensors``. ``model.safetensors`` holds the weights alone (a training
checkpoint's EMA weights). Neither file can run code when read: JSON and safetensors
have no pickles.

The weights are written first and ``config.json`` last, each by a rename, so a write cut
off half-way leaves a folder whose checksum does not match, refused on load with one
line, never a policy with mismatched parts. Only those two files are written; a folder
whose ``config.json`` is not cdp's is refused, and so is a second writer while one writes
(a lock beside the folder, as ``cdp collect`` takes for a dataset).

A hub id (``owner/name``) works where a folder does, through ``huggingface_hub`` where it is
installed (``pip install 'cdp[import]'``): :func:`push_to_hub` uploads the two files and a
model card, :func:`resolve_pretrained` downloads them into the hub's cache (or, with
``HF_HUB_OFFLINE=1``, reads that cache only), and the same checks apply to what arrives.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from .folders import run_lock, write_atomic, write_json_atomic
from .runtime import _sha256  # the runtime's own: it imports torch alone, so it cannot import ours

__all__ = ["FORMAT", "check_normalizer", "push_to_hub", "read_pretrained", "resolve_pretrained", "save_pretrained"]

FORMAT = "cdp.pretrained"
VERSION = 1
CONFIG = "config.json"
WEIGHTS = "model.safetensors"


def _normalizer_stats(policy) -> dict:
    from .normalizer import key_name

    out = {}
    for key in policy.normalizer.keys:
        centre, scale = policy.normalizer._buffers_of(key)
        out[key_name(key)] = {"centre": centre.tolist(), "scale": scale.tolist(),
                              **policy.normalizer.modes.get(key_name(key), {})}
    return out


def save_pretrained(policy, folder) -> Path:
    """Write ``policy`` to ``folder`` as ``config.json`` + ``model.safetensors``; returns the folder."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise FileExistsError(f"save_pretrained: {folder} is a file, not a folder")
    with run_lock(folder, path=folder.parent / f".{folder.name}.cdp-lock"):
        return _save(policy, folder)


def _save(policy, folder: Path) -> Path:
    from safetensors.torch import save_file

    config_path = folder / CONFIG
    if config_path.exists():
        try:
            theirs = json.loads(config_path.read_text()).get("format")
        except (ValueError, AttributeError):
            theirs = None
        if theirs != FORMAT:
            raise FileExistsError(f"save_pretrained: {config_path} is not a cdp pretrained config (format "
                                  f"{theirs!r}); choose another folder, cdp does not write over it")
    folder.mkdir(parents=True, exist_ok=True)
    payload = policy.payload()
    # safetensors stores each tensor's own storage: contiguous copies (the transformer keeps its Linear weights
    # as transposed views) with no memory shared between entries.
    weights = {k: v.detach().cpu().contiguous().clone() for k, v in payload.pop("state_dict").items()}
    write_atomic(folder / WEIGHTS, lambda tmp: save_file(weights, tmp, metadata={"format": "pt", "cdp": FORMAT}))
    config = {"format": FORMAT, "version": VERSION, "policy": payload, "normalizer": _normalizer_stats(policy),
              "weights": {"file": WEIGHTS, "sha256": _sha256(folder / WEIGHTS)}}
    write_json_atomic(config_path, config)
    return folder


def _hub():
    try:
        import huggingface_hub
    except ImportError:
        return None
    return huggingface_hub


def _looks_like_hub_id(name: str) -> bool:
    parts = name.split("/")
    return len(parts) == 2 and all(p and p not in (".", "..") and not p.startswith("~") for p in parts)


def resolve_pretrained(name_or_folder, revision: str | None = None, cache_dir=None) -> Path:
    """The local folder of a pretrained policy: ``name_or_folder`` itself where it is a folder here, else
    a hub id's snapshot of ``config.json`` and ``model.safetensors`` (downloaded into the hub cache, or
    read from it alone under ``HF_HUB_OFFLINE=1``). Errors name the id and say what is missing."""
    folder = Path(name_or_folder)
    if folder.is_dir() or not _looks_like_hub_id(str(name_or_folder)):
        return folder
    hub = _hub()
    if hub is None:
        raise FileNotFoundError(f"from_pretrained: {name_or_folder} is no folder here; as a hub id it needs "
                                "huggingface_hub (pip install 'cdp[import]')")
    try:
        local = hub.snapshot_download(str(name_or_folder), revision=revision, cache_dir=cache_dir,
                                      allow_patterns=[CONFIG, WEIGHTS])
    except Exception as err:  # hub errors are many classes (offline, missing repo, auth, network)
        raise FileNotFoundError(f"from_pretrained: {name_or_folder} is no folder here and the hub gave no "
                                f"snapshot of it ({type(err).__name__}: {' '.join(str(err).split())[:200]})") from None
    return Path(local)


_CARD = """---
library_name: cdp
tags: [robotics, diffusion-policy, causal-diffusion-policy, torchrl]
---
# {repo_id}

A Causal Diffusion Policy ({kind}) saved by [cdp](https://github.com/) : `config.json` (settings, specs,
normaliser statistics) and `model.safetensors` (weights). Load it with

```python
from cdp import CausalDiffusionPolicy
policy = CausalDiffusionPolicy.from_pretrained("{repo_id}")
```

History {history}, {n_valid} actions executed per step, width {d_model}, {n_layers} layers;
observations: {obs}; {action_dim}-d actions.
"""


def push_to_hub(policy, repo_id: str, private: bool | None = None, token: str | None = None,
                commit_message: str = "Upload a cdp policy", revision: str | None = None) -> str:
    """Upload ``policy`` to the hub repository ``repo_id`` (made if it is new) as a pretrained folder
    plus a model card; returns the commit's URL. Needs ``huggingface_hub`` and a login (``hf auth login``)."""
    import tempfile

    hub = _hub()
    if hub is None:
        raise ImportError("push_to_hub needs huggingface_hub (pip install 'cdp[import]')")
    if not _looks_like_hub_id(repo_id):
        raise ValueError(f"push_to_hub: {repo_id!r} is not a hub id (owner/name)")
    api = hub.HfApi(token=token)
    with tempfile.TemporaryDirectory(prefix="cdp-push-") as tmp:
        folder = save_pretrained(policy, Path(tmp) / "policy")
        cfg = policy.config
        (folder / "README.md").write_text(_CARD.format(
            repo_id=repo_id, kind="CDP" if cfg.history else "Diffusion Policy, history 0", history=cfg.history,
            n_valid=cfg.n_valid, d_model=cfg.d_model, n_layers=cfg.n_layers, action_dim=policy.action_dim,
            obs=", ".join(str(k) for k in policy.obs_shapes)))
        api.create_repo(repo_id, private=private, exist_ok=True, repo_type="model")
        info = api.upload_folder(repo_id=repo_id, folder_path=str(folder), commit_message=commit_message,
                                 revision=revision, repo_type="model")
    return str(getattr(info, "commit_url", info))


def read_pretrained(folder, map_location="cpu") -> tuple[dict, dict]:
    """``(the policy's payload without its weights, the weights)`` of a :func:`save_pretrained` folder, checked:
    the format, the version and the weights' checksum. The policy class builds the policy from them."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    config_path, weights_path = folder / CONFIG, folder / WEIGHTS
    for path in (config_path, weights_path):
        if not path.is_file():
            raise FileNotFoundError(f"from_pretrained: {path} is missing; is {folder} a save_pretrained folder?")
    try:
        config = json.loads(config_path.read_text())
    except ValueError as err:
        raise ValueError(f"from_pretrained: {config_path} is not valid JSON ({err})") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise ValueError(f"from_pretrained: {config_path} is not a cdp pretrained config (no format {FORMAT!r})")
    if config.get("version") != VERSION:
        raise ValueError(f"from_pretrained: {config_path} is version {config.get('version')!r}; this cdp reads "
                         f"version {VERSION}")
    recorded = (config.get("weights") or {}).get("sha256")
    if recorded != _sha256(weights_path):
        raise ValueError(f"from_pretrained: {weights_path} does not match the checksum {config_path} records (a "
                         "write cut off, or an edited file): save the folder again")
    try:
        weights = load_file(str(weights_path), device=str(map_location))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"from_pretrained: {weights_path} is not a readable safetensors file ({err})") from None
    if not isinstance(config.get("policy"), dict):
        raise ValueError(f"from_pretrained: {config_path} has no 'policy' settings")
    return config, weights


def check_normalizer(policy, config: dict, folder) -> None:
    """The normaliser statistics ``config.json`` shows must be the ones the weights file loaded."""
    stats = _normalizer_stats(policy)
    for key, recorded in (config.get("normalizer") or {}).items():
        if key not in stats or any(not torch.allclose(torch.tensor(recorded[f]), torch.tensor(stats[key][f]))
                                   for f in ("centre", "scale")):
            raise ValueError(f"from_pretrained: {Path(folder) / CONFIG}'s normaliser statistics for {key!r} differ "
                             f"from {Path(folder) / WEIGHTS}'s")
