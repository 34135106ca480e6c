"""The ``cdp`` command: ``collect``, ``import``, ``train``, ``eval`` and ``quickstart``.

Errors a user can cause (a missing dataset, an unknown env or preset, a
corrupt checkpoint, a dataset that does not fit the env) print one line,
``cdp: error: ...``, and exit with status 2.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Optional

from .config import CDPConfig

__all__ = ["main", "PRESETS"]

_OBS = ("state", "pixels", "point_cloud")
_OBS_CHOICES = _OBS + ("keypoints",)  # Push-T's keypoints


# A run's settings as a file: what presets are (src/cdp/presets/*.yaml), what every run writes to its
# folder (config.yaml), what `cdp train --config FILE` reads. Parsed and merged by OmegaConf.
CONFIG_KEYS = ("env", "obs", "policy", "data", "model", "train", "collect", "eval")


@dataclasses.dataclass
class _CollectSection:
    episodes: int = 50
    max_steps: Optional[int] = None


@dataclasses.dataclass
class _EvalSection:
    episodes: int = 10
    max_steps: Optional[int] = None


def _schema():
    """The whole file as an OmegaConf structured config: the dataclasses are the schema, so a value of
    the wrong type is named by its key (``train.steps``) before anything runs."""
    from .train import TrainConfig

    field = dataclasses.field
    # Built with real types: this module's annotations are strings, which OmegaConf resolves globally.
    return dataclasses.make_dataclass("RunFile", [
        ("env", Optional[str], None), ("obs", Optional[str], None), ("policy", str, "cdp"),
        ("data", Optional[str], None), ("model", CDPConfig, field(default_factory=CDPConfig)),
        ("train", TrainConfig, field(default_factory=TrainConfig)),
        ("collect", _CollectSection, field(default_factory=_CollectSection)),
        ("eval", _EvalSection, field(default_factory=_EvalSection))])


def read_config(path) -> dict:
    """A run config file (YAML) as a plain dict of the keys it gives, checked against the schema of
    CDPConfig, TrainConfig and the run's own fields (OmegaConf's structured configs) and then by the
    dataclasses' own rules: a wrong key, type or value is named with the file, before anything runs."""
    import yaml
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from .train import TrainConfig

    path = Path(path)
    if not path.is_file():
        raise CLIError(f"--config {path}: no such file")
    try:
        conf = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except (OmegaConfBaseException, ValueError, OSError, yaml.YAMLError) as err:
        raise CLIError(f"{path}: not a YAML config ({' '.join(str(err).split())[:160]})") from None
    if conf is None:
        conf = {}
    if not isinstance(conf, dict):
        raise CLIError(f"{path}: a config is a mapping of {', '.join(CONFIG_KEYS)}")
    unknown = [k for k in conf if k not in CONFIG_KEYS]
    if unknown:
        raise CLIError(f"{path}: unknown key {unknown[0]!r} (a config has {', '.join(CONFIG_KEYS)})")
    sections = {"model": CDPConfig, "train": TrainConfig, "collect": _CollectSection, "eval": _EvalSection}
    for section, cls in sections.items():
        if section not in ("model", "train") and section not in conf:
            continue
        conf.setdefault(section, {})
        if not isinstance(conf[section], dict):
            raise CLIError(f"{path}: {section!r} must be a mapping of {cls.__name__.strip('_')} fields")
        fields = {f.name for f in dataclasses.fields(cls)}
        bad = [k for k in conf[section] if k not in fields]
        if bad:
            raise CLIError(f"{path}: {section}.{bad[0]} is not a field of {cls.__name__.strip('_')}")
    try:
        merged = OmegaConf.to_container(OmegaConf.merge(OmegaConf.structured(_schema()), conf))
    except OmegaConfBaseException as err:
        value = getattr(err, "value", None)
        raise CLIError(f"{path}: {err.full_key}: {str(err).splitlines()[0]}" if value is not None or err.full_key
                       else f"{path}: {str(err).splitlines()[0]}") from None
    # The file's own keys, with the schema's conversions (YAML's 1 for a float field becomes 1.0).
    out = {k: ({f: _plain(merged[k][f]) for f in v} if isinstance(v, dict) else merged[k]) for k, v in conf.items()}
    _check_run_file(path, out, merged)
    return out


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


def _check_run_file(path: Path, conf: dict, merged: dict) -> None:
    """The values' own rules, before any work: names are names (``policy`` is written into folder and
    logger names), counts are counts, and the model and train sections build their dataclasses."""
    from .train import TrainConfig

    def fail(key, rule):
        raise CLIError(f"{path}: {key}: {rule}")

    if merged["policy"] not in ("cdp", "dp"):
        fail("policy", f"must be cdp or dp, got {merged['policy']!r}")
    if merged["obs"] is not None and merged["obs"] not in _OBS_CHOICES:
        fail("obs", f"must be one of {', '.join(_OBS_CHOICES)}, got {merged['obs']!r}")
    if merged["env"] is not None and (not merged["env"].strip() or ".." in merged["env"].split("/")
                                      or merged["env"].startswith("/")):
        fail("env", f"must be a registered env name such as metaworld/reach, got {merged['env']!r}")
    for section, low in (("collect", 1), ("eval", 0)):
        if section in conf:
            if merged[section]["episodes"] < low:
                fail(f"{section}.episodes", f"must be at least {low}, got {merged[section]['episodes']}")
            if merged[section]["max_steps"] is not None and merged[section]["max_steps"] < 1:
                fail(f"{section}.max_steps", f"must be at least 1, got {merged[section]['max_steps']}")
    for section, cls in (("model", CDPConfig), ("train", TrainConfig)):
        try:
            cls(**conf[section])
        except ValueError as err:  # names the field: CDPConfig.n_heads: ...
            raise CLIError(f"{path}: {err}") from None
    if "device" in conf["train"]:
        try:
            _check_device(conf["train"]["device"])
        except CLIError as err:
            fail("train.device", str(err).removeprefix("--device "))


def _presets() -> dict:
    from importlib.resources import files

    folder = files("cdp") / "presets"
    return {Path(str(p)).stem: read_config(Path(str(p))) for p in folder.iterdir() if str(p).endswith(".yaml")}


PRESETS = _presets()


class CLIError(Exception):
    pass


def _parse_value(key: str, text: str, default):
    """A ``--set`` value by OmegaConf's grammar (YAML's: true / 1e-3 / [0.9, 0.95]), fitted to the field."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        value = OmegaConf.to_container(OmegaConf.from_dotlist([f"v={text}"]))["v"]
    except (OmegaConfBaseException, ValueError) as err:
        raise CLIError(f"cannot be parsed ({str(err).splitlines()[0][:120]})") from None
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise CLIError(f"expected a boolean (true or false), got {text!r}")
    elif isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    elif isinstance(default, tuple):
        if not isinstance(value, list):
            raise CLIError(f"expected a list such as [0.9, 0.95], got {text!r}")
        value = tuple(value)
    elif isinstance(default, str) and not isinstance(value, str):
        value = text
    if type(value) is not type(default):
        raise CLIError(f"expected {type(default).__name__}, got {text!r}")
    return value


def _set_pairs(groups) -> list:
    """``--set`` may be given several times: its groups merge in order; a key given twice is an error."""
    pairs, seen = [], {}
    for group in groups or []:
        for pair in (group if isinstance(group, list) else [group]):
            if "=" not in pair:
                raise CLIError(f"--set takes key=value, got {pair!r}")
            key = pair.split("=", 1)[0]
            if key in seen:
                raise CLIError(f"--set {key}: given twice ({seen[key]!r} and {pair!r}); give each key once")
            seen[key] = pair
            pairs.append(pair)
    return pairs


def _overrides(pairs, model: dict, train: dict) -> set:
    """Apply ``key=value`` pairs to the model and train settings; returns the keys given."""
    from .train import TrainConfig

    model_fields = {f.name: f.default for f in dataclasses.fields(CDPConfig)}
    train_fields = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    given = set()
    for pair in _set_pairs(pairs):
        key, value = pair.split("=", 1)
        try:
            if key in model_fields:
                model[key] = _parse_value(key, value, model_fields[key])
            elif key in train_fields:
                train[key] = _parse_value(key, value, train_fields[key])
            else:
                raise CLIError(f"--set {key}: not a field of CDPConfig or TrainConfig")
        except (ValueError, CLIError) as err:
            raise CLIError(f"--set {key}={value}: {err}") from None
        if key == "device":
            try:
                _check_device(value)
            except CLIError as err:
                raise CLIError(f"--set {str(err).removeprefix('--')}") from None
        given.add(key)
    return given


# Settings a resumed run may change (they change how the run is watched or how long it goes on; the
# LR schedule follows a new `steps`); any other change is refused, never recorded without being used.
RESUMABLE = ("steps", "log_every", "checkpoint_every", "eval_every", "eval_episodes", "eval_max_steps", "device",
             "compile")


def _resumed_settings(ckpt_path: Path, args, model: dict, train: dict, given: set, env_name, obs):
    """The settings of a resumed run: the checkpoint's, with the changes asked for that a resume can apply."""
    from .policy import read_checkpoint

    ckpt = read_checkpoint(ckpt_path)
    run = ckpt.get("run", {}) if isinstance(ckpt, dict) else {}
    recorded_train = dict(ckpt.get("train_config") or {})
    recorded_model = dict((ckpt.get("model") or {}).get("config") or {})
    if not recorded_train or not recorded_model:
        raise CLIError(f"{ckpt_path}: records no training settings; it cannot be resumed")
    if run.get("policy", "cdp") != args.policy:
        raise CLIError(f"--resume: {ckpt_path} trains --policy {run.get('policy')}, not {args.policy}")
    for name, now in (("env", env_name), ("obs", obs)):
        if run.get(name) is not None and now is not None and run.get(name) != now:
            raise CLIError(f"--resume: {ckpt_path} was trained on {name} {run.get(name)!r}, not {now!r}")
    changed = []
    for key in sorted(given):
        if key in recorded_model and model.get(key) != recorded_model.get(key) and not (
                key == "history" and args.policy == "dp"):
            changed.append((key, recorded_model[key], model[key]))
        if key in recorded_train and _norm(train.get(key)) != _norm(recorded_train.get(key)) and key not in RESUMABLE:
            changed.append((key, recorded_train[key], train[key]))
    if changed:
        key, was, now = changed[0]
        raise CLIError(f"--resume: {key} was {was!r} in {ckpt_path}, {now!r} asked for; a resumed run keeps it "
                       f"(only {', '.join(RESUMABLE)} may change): undo the change (--set or the config file), or start a new run")
    new_train = {**recorded_train, **{k: train[k] for k in given if k in RESUMABLE}}
    if args.steps is not None:
        new_train["steps"] = args.steps
    notes = [f"{k} {recorded_train.get(k)!r} -> {new_train[k]!r}" for k in RESUMABLE
             if k in new_train and _norm(new_train[k]) != _norm(recorded_train.get(k))]
    if new_train["steps"] <= int(ckpt.get("step", 0)) and "steps" in given | ({"steps"} if args.steps else set()):
        raise CLIError(f"--resume: {ckpt_path} is at step {ckpt.get('step')}; steps={new_train['steps']} ends "
                       "before it")
    return recorded_model, new_train, run, notes


def _norm(value):
    return list(value) if isinstance(value, tuple) else value


def _preset(name: str) -> dict:
    if name not in PRESETS:
        raise CLIError(f"unknown preset {name!r}; presets: {', '.join(sorted(PRESETS))}")
    return json.loads(json.dumps(PRESETS[name]))


def _settings(args) -> dict:
    """The run's starting settings: a shipped preset, or a config file (a run's config.yaml reproduces it)."""
    if getattr(args, "config", None) is not None and args.preset:
        raise CLIError("give --preset or --config, not both (a preset is a config file cdp ships)")
    if getattr(args, "config", None) is not None:
        return read_config(args.config)
    return _preset(args.preset) if args.preset else {"model": {}, "train": {}}


def _at_least(flag: str, value, low: int) -> None:
    if value is not None and value < low:
        raise CLIError(f"{flag} must be at least {low}, got {value}")


def _check_dataset_out(out: Path) -> None:
    """A dataset folder to write: new, empty or a cdp dataset to continue, in a writable place
    (checked before collecting)."""
    import tempfile

    from .data.storage import _check_replaceable

    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out} is a file, not a folder")
    if out.is_dir():
        _check_replaceable(out)
    parent = out if out.is_dir() else out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tempfile.NamedTemporaryFile(dir=parent, prefix=".cdp-probe-").close()
    except OSError as err:
        raise CLIError(f"--out {out}: cannot write there ({err.strerror or err})") from None


def _check_writable(path: Path, what: str) -> None:
    """A file about to be written: its folder exists (or can be made) and takes a file (checked first)."""
    import tempfile

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tempfile.NamedTemporaryFile(dir=path.parent, prefix=".cdp-probe-").close()
    except OSError as err:
        raise CLIError(f"{what}: cannot write {path} ({err.strerror or err})") from None
    if path.is_dir():
        raise CLIError(f"{what}: {path} is a folder")


def _check_device(device: str | None) -> None:
    if device is None:
        return
    import torch

    try:
        dev = torch.device(device)
    except RuntimeError:
        raise CLIError(f"--device {device}: not a torch device (try cpu, cuda, cuda:1)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise CLIError(f"--device {device}: this torch build sees no CUDA GPU (torch {torch.__version__})")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise CLIError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise CLIError(f"--device {device}: MPS is not available here")


def _check_logger(kind: str) -> None:
    import importlib.util

    need = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(kind)
    if need and importlib.util.find_spec(need) is None:
        raise CLIError(f"--logger {kind} needs the {need} package: pip install 'cdp[{kind}]' (or --logger csv)")


def cmd_collect(args):
    from .data import collect_demos, dataset_size_bytes

    from .envs import _lookup, default_max_steps

    try:
        _lookup(args.env)
    except ValueError as err:
        raise CLIError(str(err)) from None
    _at_least("--episodes", args.episodes, 1)
    _at_least("--max-steps", args.max_steps, 1)
    _at_least("--num-points", args.num_points, 1)
    _at_least("--image-size", args.image_size, 8)
    _check_dataset_out(args.out)
    env_kwargs = {k: v for k, v in (("num_points", args.num_points), ("image_size", args.image_size)) if v}
    max_steps = args.max_steps or default_max_steps(args.env)
    from .folders import check_fits_memory

    # One episode's frames are held by the collector before they are written (obs_frames stacked, root and next).
    size = args.image_size or 128
    frame = {"pixels": 3 * size * size + 3 * size * size * 4, "point_cloud": 4 * 3 * (args.num_points or 512)
             + 4 * 4 * size * size}.get(args.obs, 4096)
    try:
        check_fits_memory(max_steps * frame * 2 * 3, f"collecting {max_steps}-step episodes of {args.obs} "
                          f"(image size {args.image_size}, {args.num_points} points)")
    except ValueError as err:
        raise CLIError(str(err)) from None
    ds = collect_demos(args.env, args.obs, episodes=args.episodes, seed=args.seed, max_steps=max_steps,
                       end_at_success=args.end_at_success,
                       out=args.out, progress=not args.quiet, **env_kwargs)
    rate = ds.meta["expert_success_rate"]
    distinct = ds.meta.get("distinct_start_states")
    print(f"kept {ds.n_episodes} episodes ({len(ds)} frames; {distinct} distinct start states); expert success "
          f"{rate:.0%} over {ds.meta['attempts']} attempts; {dataset_size_bytes(args.out) / 1e6:.1f} MB on disk at "
          f"{args.out}")
    return ds


def _key_pairs(pairs, flag: str) -> dict:
    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise CLIError(f"{flag} takes SOURCE=KEY, got {pair!r}")
        src, dst = pair.split("=", 1)
        if src in out:
            raise CLIError(f"{flag} {src}: given twice")
        out[src] = dst
    return out


def cmd_import(args):
    from .data import DatasetError, dataset_size_bytes
    from .data.external import check_against_env

    if args.env is not None:
        from .envs import _lookup

        try:
            _lookup(args.env)
        except ValueError as err:
            raise CLIError(str(err)) from None
    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        raise CLIError(f"--out {args.out} exists and is not empty; cdp never writes over a folder's files")
    key_map = _key_pairs(args.map, "--map")
    if key_map and args.minari:
        raise CLIError("--map renames LeRobot columns and zarr / HDF5 arrays; Minari's keys are its env's")
    _check_dataset_out(args.out)
    source = args.minari or args.lerobot or args.zarr or args.hdf5
    try:
        ds, what = _read_source(args, key_map)
    except (CLIError, DatasetError, ImportError, MemoryError):
        raise
    except Exception as err:  # a format library's own error on a damaged file: one line naming the source
        raise CLIError(f"{source}: cannot be imported ({type(err).__name__}: {' '.join(str(err).split())[:160]})") from None
    if args.env is not None:
        check_against_env(ds, args.env, ds.meta["obs"])
    ds.save(args.out)
    shapes = ", ".join(f"{k} {list(ds.frames.get(k).shape[1:])} {str(ds.frames.get(k).dtype).removeprefix('torch.')}"
                       for k in ds.obs_keys)
    print(f"imported {ds.n_episodes} episodes ({len(ds)} frames) of {what}: {shapes}; action "
          f"[{ds.action_dim}]; {dataset_size_bytes(args.out) / 1e6:.1f} MB on disk at {args.out}")
    return ds


def _read_source(args, key_map):
    from .data.external import from_hdf5, from_lerobot, from_minari, from_zarr

    if args.minari:
        ds, what = from_minari(args.minari, env=args.env, obs=args.obs or "state", local=args.local), f"Minari's {args.minari}"
    elif args.lerobot:
        ds = from_lerobot(args.lerobot, env=args.env, obs=args.obs, key_map=key_map, obs_keys=args.obs_keys,
                          revision=args.revision)
        what = f"LeRobot's {args.lerobot}"
    elif args.zarr:
        ds, what = from_zarr(args.zarr, env=args.env, obs=args.obs or "state", obs_keys=args.obs_keys,
                                key_map=key_map), f"{args.zarr}"
    else:
        ds, what = from_hdf5(args.hdf5, env=args.env, obs=args.obs or "state", obs_keys=args.obs_keys,
                                key_map=key_map), f"{args.hdf5}"
    return ds, what


def _build_policy(dataset, model_cfg: dict, policy_kind: str, obs_frames_default=2, seed: int | None = None):
    from .policy import CausalDiffusionPolicy

    if policy_kind == "dp":
        model_cfg["history"] = 0
    return CausalDiffusionPolicy.from_dataset(dataset, CDPConfig(**model_cfg), seed=seed)


def cmd_train(args, extra_eval=None):
    from .data import DemoDataset
    from .train import CHECKPOINT, TrainConfig, claim_run_folder, run_lock

    preset = _settings(args)
    if args.data is None:
        if not preset.get("data"):
            raise CLIError("give --data (or a --config that names its data)")
        args.data = Path(preset["data"])
    if args.policy is None:
        args.policy = preset.get("policy", "cdp")
    dataset = DemoDataset.load(args.data)
    env_name = args.env or preset.get("env") or dataset.meta.get("env")
    obs = args.obs or preset.get("obs") or dataset.meta.get("obs", "state")
    if env_name is not None:
        from .envs import _lookup

        try:
            _lookup(env_name)
        except ValueError as err:
            raise CLIError(str(err)) from None
    model, train = dict(preset["model"]), dict(preset["train"])
    given = _overrides(args.set, model, train)
    for flag, key, value in (("--steps", "steps", args.steps), ("--eval-every", "eval_every", getattr(args, "eval_every", None)),
                             ("--device", "device", args.device)):
        # a flag and --set naming one setting twice: neither silently wins
        if value is not None and key in given and train.get(key) != value:
            raise CLIError(f"{flag} {value} and --set {key}={train.get(key)} ask for two values of {key}: give one")
    if getattr(args, "config", None) is not None:
        # A file's settings are asked for as much as --set's: a resume compares them with the checkpoint
        # (an edited lr is refused, an edited steps applied), never drops them.
        given |= set(preset["model"]) | set(preset["train"])
    _at_least("--steps", args.steps, 1)
    _at_least("--eval-episodes", args.eval_episodes, 0)
    _at_least("--eval-every", getattr(args, "eval_every", None), 1)
    if args.steps is not None:
        train["steps"] = args.steps
    if getattr(args, "eval_every", None) is not None:
        train["eval_every"] = args.eval_every
        given.add("eval_every")
    if args.device:
        _check_device(args.device)
        train["device"] = args.device
        given.add("device")
    notes, resumed_run = [], None
    ckpt_path = Path(args.out) / CHECKPOINT
    if args.resume and ckpt_path.is_file():
        model, train, resumed_run, notes = _resumed_settings(ckpt_path, args, model, train, given, env_name, obs)
        if not args.other_data and resumed_run.get("data_fingerprint") not in (None, dataset.fingerprint()):
            raise CLIError(f"--resume: {args.data} is not the dataset {ckpt_path} was trained on ("
                           f"{resumed_run.get('data', '?')}, by its manifest's checksum); pass --other-data to "
                           "continue on this one")
    tcfg = TrainConfig(**train)
    config = CDPConfig(**({**model, "history": 0} if args.policy == "dp" else model))
    _check_train_fits(config, tcfg, dataset)
    _check_logger(args.logger)
    if dataset.meta.get("env") not in (None, env_name):
        raise CLIError(f"dataset {args.data} was made on {dataset.meta['env']}, not {env_name}")
    if dataset.meta.get("obs") not in (None, obs):
        raise CLIError(f"dataset {args.data} holds {dataset.meta['obs']!r} observations, not {obs!r}")
    if env_name is not None:
        env_action_dim = _env_action_dim(env_name, obs, dataset.meta.get("env_kwargs") or {})
        if dataset.action_dim != env_action_dim:
            raise CLIError(f"dataset {args.data} has {dataset.action_dim}-d actions; {env_name} acts in {env_action_dim}")
    out = Path(args.out)
    ckpt = out / CHECKPOINT
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun, rank 0 owns the folder
        return _train(args, dataset, env_name, obs, preset, config, tcfg, out, ckpt, notes)
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out} is a file, not a folder")
    with run_lock(out):
        claim_run_folder(out, resume=args.resume, overwrite=args.overwrite)
        for note in notes:
            print(f"resume: {note}")
        return _train(args, dataset, env_name, obs, preset, config, tcfg, out, ckpt, notes)


def _check_train_fits(config, tcfg, dataset) -> None:
    """Refuse, before anything is built, a training run whose memory estimate the machine cannot hold."""
    from .folders import check_fits_memory
    from .train import estimate_train_bytes

    shapes = {k: tuple(dataset.frames.get(k).shape[1:]) for k in dataset.obs_keys}
    try:
        check_fits_memory(estimate_train_bytes(config, tcfg.batch_size, shapes, dataset.action_dim),
                          f"training at batch_size={tcfg.batch_size} (history {config.history}, width {config.d_model}, "
                          f"{config.n_layers} layers)")
    except ValueError as err:
        raise CLIError(str(err)) from None


def _train(args, dataset, env_name, obs, preset, config, tcfg, out, ckpt, notes=()):
    from .envs import eval_max_steps
    from .evaluate import evaluate
    from .train import Trainer, make_logger

    # The same seed, the same run: initial weights here, data order, noise and dropout in the Trainer.
    policy = _build_policy(dataset, config.to_dict(), args.policy, seed=tcfg.seed)
    eval_cfg = preset.get("eval", {})
    eval_episodes = args.eval_episodes if args.eval_episodes is not None else eval_cfg.get("episodes", tcfg.eval_episodes)
    if env_name is None:  # an imported dataset for no registered env: shapes come from the dataset
        for flag, value in (("--eval-episodes", args.eval_episodes), ("--eval-every", getattr(args, "eval_every", None))):
            if value:
                raise CLIError(f"{flag} needs --env: {args.data} names no env to evaluate in")
        eval_episodes, eval_steps = 0, None
    else:
        eval_steps = eval_cfg.get("max_steps") or eval_max_steps(env_name, dataset.meta.get("max_steps", tcfg.eval_max_steps))
    if getattr(args, "eval_every", None) and not eval_episodes:
        raise CLIError("--eval-every evaluates with --eval-episodes episodes each time; --eval-episodes is 0")
    env_kwargs = dataset.meta.get("env_kwargs", {})

    def eval_fn(p):
        return evaluate(p, env_name, obs, episodes=eval_episodes, max_steps=eval_steps, env_kwargs=env_kwargs,
                        progress=not args.quiet, return_frames=obs == "pixels")

    logger = make_logger(args.logger, out, name=f"{args.policy}-{(env_name or 'data').replace('/', '_')}-{obs}")
    run = {"env": env_name, "obs": obs, "data": str(Path(args.data).resolve()), "policy": args.policy, "preset": args.preset,
           "eval_max_steps": eval_steps, "env_kwargs": env_kwargs, "data_fingerprint": dataset.fingerprint()}
    trainer = Trainer(policy, dataset, tcfg, out, eval_fn=eval_fn if eval_episodes else None, logger=logger,
                      run_info=run, progress=not args.quiet, claim_folder=False)  # claimed above
    if trainer.rank == 0:
        _write_run_config(out, {"env": env_name, "obs": obs, "policy": args.policy, "data": str(Path(args.data).resolve()),
                                "model": config.to_dict(), "train": tcfg.to_dict(),
                                "eval": {"episodes": eval_episodes, "max_steps": eval_steps}})
    if args.resume:
        trainer.resume(ckpt)
        trainer.log_resume(notes)
    metrics = trainer.fit()
    if trainer.rank == 0:
        shown = {k: (float(f"{v:.4g}") if isinstance(v, float) else v) for k, v in metrics.items()
                 if isinstance(v, (int, float))}
        print(f"trained {trainer.step} steps -> {ckpt}; {shown}")
        if env_name is None:
            print(f"no evaluation: {args.data} names no env; `cdp eval --checkpoint {ckpt}` needs --env NAME")
    return trainer, metrics


def _write_run_config(out: Path, conf: dict) -> None:
    """``config.yaml`` (every setting resolved: `cdp train --config` on it repeats the run) and
    ``command.txt`` (the command as given) in the run folder, both recorded as cdp's."""
    import shlex

    from omegaconf import OmegaConf

    from .folders import FolderRecord

    FolderRecord(out).add("config.yaml", "command.txt")
    text = ("# Written by cdp train: every setting of this run. `cdp train --config THIS --out NEW` repeats it.\n"
            + OmegaConf.to_yaml(OmegaConf.create(conf)))
    for name, body in (("config.yaml", text), ("command.txt", shlex.join(["cdp", *_ARGV]) + "\n")):
        tmp = out / f".{name}.tmp"
        tmp.write_text(body)
        os.replace(tmp, out / name)


def _env_action_dim(env_name: str, obs: str = "state", env_kwargs: dict | None = None) -> int:
    """The env's action size; building it once here also checks the dataset's env_kwargs, which the
    evaluation at the end of training uses (a bad one fails now, not after the training)."""
    from .envs import make_env

    if not isinstance(env_kwargs or {}, dict):
        raise CLIError(f"the dataset's env_kwargs {env_kwargs!r} is not a mapping")
    try:
        env = make_env(env_name, obs=obs if obs in _OBS_CHOICES else "state", **(env_kwargs or {}))
    except TypeError as err:
        raise CLIError(f"{env_name} does not take the dataset's env_kwargs {env_kwargs} ({err})") from None
    try:
        return int(env.action_spec.shape[-1])
    finally:
        env.close()


def cmd_eval(args):
    import torch

    from .evaluate import evaluate, write_mp4
    from .policy import CausalDiffusionPolicy, read_checkpoint

    _at_least("--episodes", args.episodes, 1)
    _at_least("--top-k", args.top_k, 1)
    _at_least("--video", args.video, 0)
    _at_least("--num-envs", args.num_envs, 1)
    if args.num_envs > args.episodes:
        raise CLIError(f"--num-envs {args.num_envs} is more than --episodes {args.episodes}: each env runs at least one episode")
    _at_least("--max-steps", args.max_steps, 1)
    bad = [n for n in args.noise if not (n >= 0 and n < float("inf"))]
    if bad:
        raise CLIError(f"--noise takes standard deviations >= 0, got {bad}")
    out = Path(args.json) if args.json else Path(args.checkpoint).with_suffix(".eval.json")
    _check_writable(out, "--json" if args.json else f"the results file {out} (beside the checkpoint; --json elsewhere)")
    _check_results_file(out, "--json" if args.json else "the results file")
    from .folders import run_lock

    # One evaluation writes a results file at a time: a second one is refused now, never lost at the end.
    with run_lock(out, path=out.parent / f".{out.name}.cdp-lock"):
        return _eval(args, out)


EVAL_FORMAT = "cdp.EvalResults"


def _check_results_file(out: Path, what: str) -> None:
    """A results file cdp may write: new, or one an earlier evaluation wrote (it says so); never a user's file."""
    if not out.exists():
        return
    try:
        theirs = json.loads(out.read_text())
    except (ValueError, OSError, UnicodeDecodeError):
        theirs = None
    ours = isinstance(theirs, dict) and (theirs.get("format") == EVAL_FORMAT
                                         or set(theirs) == {"checkpoint", "ran", "results"})  # before the format key
    if not ours:
        raise CLIError(f"{what} {out} exists and is not an evaluation cdp wrote; cdp does not write over it "
                       "(--json PATH writes the results elsewhere)")


def _eval(args, out: Path):
    import torch

    from .evaluate import evaluate, write_mp4
    from .policy import CausalDiffusionPolicy, read_checkpoint

    ckpt = read_checkpoint(args.checkpoint)
    run = ckpt.get("run", {}) if isinstance(ckpt, dict) else {}
    if not isinstance(run.get("env_kwargs", {}), dict):
        raise CLIError(f"{args.checkpoint}: its run records env_kwargs {run.get('env_kwargs')!r}, not a mapping")
    if run.get("eval_max_steps") is not None and not (isinstance(run["eval_max_steps"], int)
                                                       and run["eval_max_steps"] >= 1):
        raise CLIError(f"{args.checkpoint}: its run records eval_max_steps {run['eval_max_steps']!r}")
    _check_device(args.device)
    policy = CausalDiffusionPolicy.load(args.checkpoint, map_location=args.device or "cpu")
    env_name = args.env or run.get("env")
    obs = args.obs or run.get("obs", "state")
    if env_name is None:
        raise CLIError(f"{args.checkpoint} does not say its env: pass --env")
    from .envs import _lookup

    try:
        _lookup(env_name)
    except ValueError as err:
        raise CLIError(str(err)) from None
    # Built once now: an env_kwargs the env does not take, or actions of another size, fail before the episodes.
    action_dim = _env_action_dim(env_name, obs, run.get("env_kwargs") or {})
    if action_dim != policy.action_dim:
        raise CLIError(f"{args.checkpoint} acts in {policy.action_dim} dims; {env_name} takes {action_dim}")
    from .envs.transforms import TEMPORAL, temporal_degradation

    degrade = {}
    for pair in [pair for group in args.degrade or [] for pair in group]:  # --degrade A --degrade B: both
        name, _, value = pair.partition("=")
        if name not in TEMPORAL or not value:
            raise CLIError(f"--degrade {pair}: give NAME=VALUE, NAME one of "
                           + "; ".join(f"{k}={v}" for k, v in TEMPORAL.items()))
        if name in degrade:
            raise CLIError(f"--degrade {name}: given twice")
        temporal_degradation(name, value)   # a bad value is one line now, not after the checkpoint loads
        degrade[name] = value
    videos_dir = None
    if args.video:
        import importlib.util

        if importlib.util.find_spec("av") is None:
            raise CLIError("--video writes MP4s with PyAV: pip install 'cdp[video]'")
        videos_dir = Path(args.video_dir) if args.video_dir else Path(args.checkpoint).with_suffix(".videos")
        _check_writable(videos_dir / "probe", "--video-dir")
    _check_logger(args.logger)
    from .train import log_video, make_logger

    logger = make_logger(args.logger, videos_dir or Path(args.checkpoint).parent, name="eval") \
        if args.logger != "none" else None
    if args.optimize:
        # Compiled for the batch the collector steps (one row an env), so no episode waits on a compile.
        dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16, "auto": "auto", "int8": None}[args.optimize]
        try:
            policy.optimize_for_inference(dtype, batch_sizes=(args.num_envs,),
                                          weights="int8" if args.optimize == "int8" else None)
        except ValueError as error:  # int8 where this torch or device has no int8 matmul
            raise CLIError(f"--optimize {args.optimize}: {error}") from None
    # What the episodes really ran: the device, the step's dtype, compiled or eager, the threads, and the ISA
    # level torch's CPU kernels ran at, with the environment's caps on it (ATEN_CPU_CAPABILITY and the like).
    from .inference import isa_caps

    ran = {"device": str(policy.device), "compute_dtype": str(policy.sampler.compute_dtype).removeprefix("torch."),
           "optimize": args.optimize, "weights": "int8" if policy.sampler.quantized else "float32",
           "threads": torch.get_num_threads(),
           "cpu_kernels": torch.backends.cpu.get_cpu_capability(), "kernel_caps": isa_caps()}
    results = []
    for noise in args.noise:
        r = evaluate(policy, env_name, obs, episodes=args.episodes, max_steps=args.max_steps or run.get("eval_max_steps", 200),
                     seed=args.seed, n_envs=args.num_envs, noise=noise, env_kwargs=run.get("env_kwargs", {}),
                     progress=not args.quiet, video_episodes=args.video, degrade=degrade)
        for k, video in enumerate(r.pop("videos", [])):
            name = f"noise{noise:g}_episode{k}.mp4"
            write_mp4(videos_dir / name, video)
            print(f"wrote {videos_dir / name} ({video.shape[0]} frames)")
            if logger is not None and not log_video(logger, f"eval/noise{noise:g}/episode{k}", video[None], 0):
                print(f"(--logger {args.logger} logs videos through moviepy, not installed here: this {obs} run's "
                      "videos are the MP4 files)")
        if logger is not None:
            for key in ("success_rate", "mean_return", "mean_length"):
                logger.log_scalar(f"eval/noise{noise:g}/{key}", float(r[key]), step=0)
        results.append(r)
    shown = " ".join(f"{k}={v}" for k, v in degrade.items()) or "none"
    caps = "".join(f", {k}={v}" for k, v in ran["kernel_caps"].items())
    weights = ", int8 layers" if ran["weights"] == "int8" else ""
    print(f"policy on {ran['device']}, {ran['compute_dtype']}{weights} {'compiled' if args.optimize else 'eager'}, "
          f"{ran['threads']} thread(s), {ran['cpu_kernels']} CPU kernels{caps}")
    print("| env | obs | noise | degradation | episodes | success | return | length |\n|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['env']} | {r['obs']} | {r['noise']} | {shown} | {r['episodes']} | {r['success_rate']:.0%} | "
              f"{r['mean_return']:.1f} | {r['mean_length']:.1f} |")
    during = _training_evals(ckpt, args.top_k)
    from .folders import write_json_atomic

    _check_results_file(out, "--json" if args.json else "the results file")  # made while the episodes ran?
    write_json_atomic(out, {"format": EVAL_FORMAT, "checkpoint": str(args.checkpoint), "ran": ran, "results": results,
                            **({"training_evals": during} if during else {})})
    print(f"wrote {out}")
    return results


def _training_evals(ckpt, k: int) -> dict | None:
    """The evaluations a training checkpoint recorded, printed as the final one and the mean of the top ``k``."""
    from .train import top_k_mean

    evals = ckpt.get("evals") if isinstance(ckpt, dict) else None
    if not evals or not any("success_rate" in e for e in evals):
        return None
    summary = top_k_mean(evals, k)
    steps = ", ".join(f"{e['step']}: {e['success_rate']:.0%}" for e in sorted(evals, key=lambda e: e["step"])
                      if "success_rate" in e)
    print(f"during training ({summary['evaluations']} evaluations; step: success {steps}): final "
          f"{summary['final']:.0%}, mean of the top {summary['k']} {summary['top_k_mean']:.0%} "
          f"(best at step {summary['best_step']})")
    return {**summary, "evals": list(evals)}


def cmd_history_use(args):
    """The history-use diagnostic of a checkpoint on its dataset (or --data)."""
    from .data import DemoDataset
    from .diagnose import format_table, history_use
    from .policy import CausalDiffusionPolicy, read_checkpoint

    _at_least("--windows", args.windows, 2)
    _at_least("--shift", args.shift, 1)
    ckpt = read_checkpoint(args.checkpoint)
    run = ckpt.get("run", {}) if isinstance(ckpt, dict) else {}
    data = args.data or (Path(run["data"]) if run.get("data") else None)
    if data is None:
        raise CLIError(f"{args.checkpoint} does not say its dataset: pass --data")
    if args.json:
        _check_writable(Path(args.json), "--json")
    policy = CausalDiffusionPolicy.load(args.checkpoint)
    dataset = DemoDataset.load(data)
    recorded = run.get("data_fingerprint")
    if recorded is not None and dataset.fingerprint() != recorded:
        if args.data is None:  # the path as the run recorded it now names another dataset (or a changed one)
            raise CLIError(f"{data} is not the dataset {args.checkpoint} was trained on (by its manifest's "
                           "checksum); pass --data with that dataset, or --data to diagnose on this one")
        print(f"note: {data} is not the dataset {args.checkpoint} was trained on (by checksum)")
    result = history_use(policy, dataset, windows=args.windows, seed=args.seed, shift=args.shift)
    print(format_table(result))
    if args.json:
        from .folders import write_json_atomic

        write_json_atomic(Path(args.json), {"checkpoint": str(args.checkpoint), "data": str(data), **result})
    return result


def cmd_export_pretrained(args):
    """A checkpoint's policy (a training checkpoint's EMA weights) as ``config.json`` + ``model.safetensors``."""
    from .policy import CausalDiffusionPolicy

    if not Path(args.checkpoint).exists():
        raise CLIError(f"--checkpoint {args.checkpoint} does not exist")
    policy = CausalDiffusionPolicy.load(args.checkpoint)
    if args.push_to_hub:
        from .pretrained import _hub, _looks_like_hub_id

        if _hub() is None:
            raise CLIError("--push-to-hub needs huggingface_hub: pip install 'cdp[import]'")
        if not _looks_like_hub_id(args.push_to_hub):
            raise CLIError(f"--push-to-hub {args.push_to_hub}: not a hub id (owner/name)")
    folder = policy.save_pretrained(args.out)
    print(f"wrote {folder}: load it with CausalDiffusionPolicy.from_pretrained({str(folder)!r})")
    if args.push_to_hub:
        url = policy.push_to_hub(args.push_to_hub)
        print(f"pushed to {args.push_to_hub} ({url}): CausalDiffusionPolicy.from_pretrained({args.push_to_hub!r})")
    return folder


def cmd_export_data(args):
    """A cdp dataset as a Diffusion Policy / DP3 zarr replay buffer (``cdp.data.to_zarr``)."""
    from .data import DemoDataset, to_zarr

    if args.zarr.exists():
        raise CLIError(f"--zarr {args.zarr} exists; give a new path")
    ds = DemoDataset.load(args.data)
    out = to_zarr(ds, args.zarr, key_map=_key_pairs(args.map, "--map"))
    print(f"wrote {out}: {ds.n_episodes} episodes ({len(ds)} frames) as data/<key>, data/action and "
          "meta/episode_ends (`cdp import --zarr` reads it back)")
    return out


def cmd_export(args):
    """A checkpoint's encoder and cached AR step as programs that run with torch alone (see cdp.export)."""
    from .export import export_policy
    from .policy import CausalDiffusionPolicy

    _at_least("--batch", args.batch, 1)
    if not Path(args.checkpoint).exists():
        raise CLIError(f"--checkpoint {args.checkpoint} does not exist")
    policy = CausalDiffusionPolicy.load(args.checkpoint, map_location=args.device or "cpu")
    try:
        folder = export_policy(policy, args.out, batch=args.batch, aot=args.aot, weights=args.weights)
    except ValueError as error:  # int8 where this torch or device has no int8 matmul
        raise CLIError(f"--weights {args.weights}: {error}") from None
    print(f"wrote {folder}: load it with `from cdp_runtime import ExportedPolicy` (sys.path += [{str(folder)!r}])")
    return folder


def cmd_quickstart(args):
    """Demonstrations -> a small CDP -> evaluation, on MetaWorld reach with state observations."""
    preset = PRESETS["quickstart"]
    out = Path(args.out)
    t0 = time.time()
    data = out / "data"
    if not (data / "meta.json").exists():
        cmd_collect(argparse.Namespace(env=preset["env"], obs=preset["obs"], episodes=preset["collect"]["episodes"],
                                       seed=0, max_steps=preset["collect"]["max_steps"], out=data, num_points=None,
                                       end_at_success=False,
                                       image_size=None, quiet=args.quiet))
    run = out / "run"
    resume = (run / "checkpoint.pt").exists()
    trainer, metrics = cmd_train(argparse.Namespace(
        preset="quickstart", config=None, env=None, obs=None, data=data, out=run, policy=args.policy, set=args.set,
        steps=args.steps,
        device=args.device, resume=resume, overwrite=False, other_data=False, logger="csv",
        eval_episodes=preset["eval"]["episodes"], quiet=args.quiet))
    rate = metrics.get("eval/success_rate")
    if rate is None:  # the run had finished before: evaluate its checkpoint again
        from .evaluate import evaluate

        rate = evaluate(trainer.ema.model, preset["env"], preset["obs"], episodes=preset["eval"]["episodes"],
                        max_steps=preset["eval"]["max_steps"])["success_rate"]
    minutes = (time.time() - t0) / 60
    print(f"quickstart: success rate {rate:.0%} on {preset['eval']['episodes']} episodes of {preset['env']} "
          f"in {minutes:.1f} min; checkpoint {run / 'checkpoint.pt'}")
    return rate


def _parser():
    p = argparse.ArgumentParser(prog="cdp", description="Causal Diffusion Policy on TorchRL")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("collect", help="scripted-expert demonstrations to a dataset folder")
    c.add_argument("--env", required=True, help="e.g. metaworld/reach, pusht/push-t, maniskill/pick-cube, "
                                                 "robofactory/lift-barrier (cdp.envs.list_envs())")
    c.add_argument("--obs", default="state", choices=_OBS_CHOICES, help="what the dataset keeps (default state)")
    c.add_argument("--episodes", type=int, default=10, help="demonstrations (MetaWorld: each of a distinct layout)")
    c.add_argument("--max-steps", type=int, default=None, help="episode cap (default: the env's, 200 for MetaWorld)")
    c.add_argument("--seed", type=int, default=0, help="seeds the layouts and the expert: one seed, one dataset")
    c.add_argument("--end-at-success", action="store_true", help="end each demonstration at its first success")
    c.add_argument("--num-points", type=int, help="point_cloud: points a cloud (default 512)")
    c.add_argument("--image-size", type=int, help="pixels: image side (default 128)")
    c.add_argument("--out", required=True, type=Path, help="the dataset folder (written atomically)")
    c.add_argument("--quiet", action="store_true", help="no progress bars")

    t = sub.add_parser("train", help="train a policy on a dataset")
    t.add_argument("--env", help="the env to evaluate on during training (default: the dataset's)")
    t.add_argument("--obs", choices=_OBS_CHOICES, help="the observation type (default: the dataset's)")
    t.add_argument("--data", type=Path, help="the dataset folder (or the `data` of --config)")
    t.add_argument("--config", type=Path, help="a YAML config (a preset file, or a run's config.yaml to repeat it)")
    t.add_argument("--out", required=True, type=Path, help="the run folder: checkpoint, config.yaml, logs")
    t.add_argument("--preset", help=f"one of: {', '.join(sorted(PRESETS))}")
    t.add_argument("--policy", choices=("cdp", "dp"), help="dp: the Diffusion Policy baseline (history 0); default cdp")
    t.add_argument("--set", nargs="+", action="append", metavar="KEY=VALUE",
                   help="override CDPConfig / TrainConfig fields (may be given several times; each key once)")
    t.add_argument("--steps", type=int, help="training steps (default: the preset's or config's)")
    t.add_argument("--device", help="cpu, cuda, cuda:1, mps")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint, exactly")
    t.add_argument("--overwrite", action="store_true", help="replace the previous run's checkpoint and logs in --out")
    t.add_argument("--other-data", action="store_true", help="--resume on a dataset other than the run's")
    t.add_argument("--logger", default="csv", choices=("csv", "tensorboard", "wandb", "none"),
                   help="the TorchRL logger the losses and evaluations go to, in --out (default csv)")
    t.add_argument("--eval-episodes", type=int, help="episodes of the evaluations during and after training "
                                                   "(0: none)")
    t.add_argument("--eval-every", type=int, metavar="N",
                   help="also evaluate every N steps (the EMA weights; recorded in the logs and the checkpoint, "
                        "so `cdp eval` can report the paper's mean of the top k)")
    t.add_argument("--quiet", action="store_true", help="no progress bars")

    e = sub.add_parser("eval", help="evaluate a checkpoint")
    e.add_argument("--checkpoint", required=True, type=Path, help="a run's checkpoint.pt")
    e.add_argument("--env", help="the env to evaluate on (default: the one the run trained for)")
    e.add_argument("--obs", choices=_OBS_CHOICES, help="the observation type (default: the run's)")
    e.add_argument("--episodes", type=int, default=20, help="episodes per noise level (default 20)")
    e.add_argument("--max-steps", type=int, help="episode cap (default: the run's eval_max_steps, else 200)")
    e.add_argument("--seed", type=int, default=100_000,
                   help="seeds the envs, the degradations and the sampling noise: one seed is one evaluation")
    e.add_argument("--num-envs", type=int, default=1, help="envs stepped in lockstep, each in its own process")
    e.add_argument("--noise", type=float, nargs="*", default=[0.0], metavar="STD",
                   help="Gaussian observation noise levels, one evaluation each (default 0)")
    e.add_argument("--json", help="the results file (default: CHECKPOINT.eval.json beside the checkpoint)")
    e.add_argument("--device", help="where the policy runs (cpu, cuda, cuda:1); the envs stay on the CPU")
    e.add_argument("--optimize", choices=("float32", "bfloat16", "auto", "int8"),
                   help="compile the denoising step first (optimize_for_inference): a minute or two at the start, "
                        "faster steps after; auto keeps bfloat16 only where it is native and 10 %% faster; int8: "
                        "the transformer on int8 weights and activations (CPU)")
    e.add_argument("--degrade", nargs="+", action="append", metavar="NAME=VALUE",
                   help="temporal degradations at evaluation: frozen=P[,K] dropped=P latency=D blackout=K[,zeros|last]")
    e.add_argument("--video", type=int, default=0, metavar="N",
                   help="render N episodes from the simulator's camera (any observation type) to MP4s")
    e.add_argument("--video-dir", help="where the MP4s go (default: CHECKPOINT.videos/ beside the checkpoint)")
    e.add_argument("--logger", default="none", choices=("csv", "tensorboard", "wandb", "none"),
                   help="also log the results and videos through a TorchRL logger")
    e.add_argument("--top-k", type=int, default=5, metavar="K",
                   help="of the evaluations the run made during training (`cdp train --eval-every`), report the "
                        "final one and the mean of the best K (the paper's metric; default 5)")
    e.add_argument("--quiet", action="store_true", help="no progress bars")

    i = sub.add_parser("import", help="external demonstrations (Minari, LeRobot, zarr, HDF5) to a dataset folder")
    source = i.add_mutually_exclusive_group(required=True)
    source.add_argument("--minari", metavar="DATASET_ID", help="e.g. D4RL/hammer/expert-v2")
    source.add_argument("--lerobot", metavar="REPO_ID_OR_DIR", help="a LeRobot hub id (lerobot/pusht) or folder")
    source.add_argument("--zarr", metavar="PATH", help="a Diffusion Policy replay buffer (pusht_cchi_v7_replay.zarr)")
    source.add_argument("--hdf5", metavar="PATH", help="a robomimic HDF5 file (low_dim.hdf5, image.hdf5)")
    i.add_argument("--env", help="the cdp env the demonstrations are for (e.g. adroit/hammer); shapes are checked")
    i.add_argument("--obs", choices=_OBS_CHOICES, help="the observation type they give (default: pixels where "
                   "there are images, else state)")
    i.add_argument("--obs-keys", nargs="+", metavar="KEY", help="import only these observations (keys as the dataset names them; dotted = nested: observation.state)")
    i.add_argument("--map", nargs="+", metavar="COLUMN=KEY", help="rename a LeRobot column or a "
                   "zarr / HDF5 array (observation.state=agent_pos, state=observation; a dotted KEY is nested)")
    i.add_argument("--revision", help="LeRobot: the hub revision (a tag, branch or commit)")
    i.add_argument("--local", action="store_true", help="Minari: read the local cache ($MINARI_DATASETS_PATH)")
    i.add_argument("--out", required=True, type=Path, help="the dataset folder to write (new or empty)")

    h = sub.add_parser("history-use", help="does a checkpoint read its action history? (loss and actions with "
                       "its history swapped)")
    h.add_argument("--checkpoint", required=True, type=Path, help="a run's checkpoint.pt")
    h.add_argument("--data", type=Path, help="the windows' dataset (default: the one the run trained on)")
    h.add_argument("--windows", type=int, default=256, help="windows drawn from the dataset (default 256)")
    h.add_argument("--seed", type=int, default=0, help="seeds the windows, the other episodes and the noise")
    h.add_argument("--shift", type=int, help="steps back for the shifted history (default: the history length)")
    h.add_argument("--json", help="also write the result to this JSON file")

    x = sub.add_parser("export", help="a checkpoint as torch.export programs for deployment (torch alone)")
    x.add_argument("--checkpoint", required=True, type=Path, help="a run's checkpoint.pt")
    x.add_argument("--out", required=True, type=Path, help="the export folder (refused if a folder of yours)")
    x.add_argument("--batch", type=int, default=1, help="envs stepped at once")
    x.add_argument("--aot", action="store_true", help="also compile with AOTInductor (minutes)")
    x.add_argument("--weights", default="float32", choices=("float32", "int8"),
                   help="int8: the AR step's transformer on int8 weights and activations (CPU; see README)")
    x.add_argument("--device", help="the device the programs run on (default cpu)")

    d = sub.add_parser("export-data", help="a dataset as a Diffusion Policy / DP3 zarr replay buffer")
    d.add_argument("--data", required=True, type=Path, help="a cdp dataset folder")
    d.add_argument("--zarr", required=True, type=Path, help="the zarr store to write (a new path)")
    d.add_argument("--map", nargs="+", metavar="KEY=NAME", help="rename an observation (agent_pos=state: DP3's name)")

    e = sub.add_parser("export-pretrained", help="a checkpoint as a pretrained folder: config.json + "
                       "model.safetensors (its EMA weights), loaded by CausalDiffusionPolicy.from_pretrained")
    e.add_argument("--checkpoint", required=True, type=Path, help="a run's checkpoint.pt (or a policy.save file)")
    e.add_argument("--out", required=True, type=Path, help="the folder (refused if its config.json is not cdp's)")
    e.add_argument("--push-to-hub", metavar="OWNER/NAME",
                   help="also upload it to this hub repository (huggingface_hub and a login: hf auth login)")

    q = sub.add_parser("quickstart", help="demos -> train -> eval on MetaWorld reach, in minutes on a CPU")
    q.add_argument("--out", default="outputs/quickstart", type=Path, help="its data, run and results folder")
    q.add_argument("--policy", default="cdp", choices=("cdp", "dp"), help="dp: the Diffusion Policy baseline")
    q.add_argument("--set", nargs="+", action="append", metavar="KEY=VALUE",
                   help="override CDPConfig / TrainConfig fields, as train --set")
    q.add_argument("--steps", type=int, help="training steps (default: the quickstart's)")
    q.add_argument("--device", help="cpu, cuda, cuda:1, mps")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


_ARGV: list = []


def main(argv=None) -> int:
    global _ARGV
    _ARGV = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    from .data import DatasetError

    try:
        {"collect": cmd_collect, "train": cmd_train, "eval": cmd_eval, "import": cmd_import,
         "history-use": cmd_history_use, "export": cmd_export, "export-pretrained": cmd_export_pretrained,
         "export-data": cmd_export_data,
         "quickstart": cmd_quickstart}[args.command](args)
    except (CLIError, DatasetError, ValueError, KeyError, RuntimeError, FloatingPointError, OSError, ImportError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        if isinstance(err, KeyError) and isinstance(message, str) and message.isidentifier():
            message = f"missing field {message!r}"  # a bare key name says nothing on its own
        if isinstance(err, OSError) and not isinstance(err, FileNotFoundError) and err.filename:
            message = f"{err.filename}: {err.strerror or err}"
        print(f"cdp: error: {message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
