"""TorchRL envs for CDP: a registry of simulators, frame stacking, degradations and experts.

``make_env("metaworld/reach", obs="point_cloud")`` returns a ``TransformedEnv``
whose policy observations carry ``obs_frames`` stacked frames, with a step
counter that truncates at ``max_steps``, an ``InitTracker`` and a
``"success"`` entry.
"""
from __future__ import annotations

from typing import Callable

from torchrl.envs import Compose, EnvBase, GymWrapper, InitTracker, StepCounter, TransformedEnv

from .transforms import (Blackout, DropPoints, DroppedFrames, FrameStack, FrozenSensor, GaussianNoise, LowerResolution,
                         ObservationLatency, OccludePoints, RenderFrames, SubsamplePoints, temporal_degradation)

__all__ = ["make_env", "register_env", "list_envs", "default_max_steps", "eval_max_steps", "policy_observation_shapes", "FrameStack",
           "GaussianNoise", "SubsamplePoints", "DropPoints", "OccludePoints", "LowerResolution", "make_expert",
           "RenderFrames", "FrozenSensor", "DroppedFrames", "ObservationLatency", "Blackout", "temporal_degradation"]

# name prefix -> (factory(task, obs=, seed=, terminate_on_success=, **kw) -> gymnasium or TorchRL env,
#                 tasks, expert factory)
_REGISTRY: dict = {}
_MAX_STEPS: dict = {}
_EVAL_STEPS: dict = {}


def register_env(prefix: str, factory: Callable, tasks, expert: Callable | None = None,
                 max_steps: dict | None = None, eval_steps: dict | None = None) -> None:
    """Add a simulator: ``make_env(f"{prefix}/{task}")`` will call ``factory(task, ...)``.

    ``factory`` returns a gymnasium env (wrapped in TorchRL's ``GymWrapper``) or a TorchRL
    ``EnvBase``; ``expert(task)`` a TorchRL actor that reads ``"expert_state"``;
    ``max_steps`` maps a task to its episode cap for collection (default 200); ``eval_steps``
    to the task's own episode length, where a policy is evaluated longer than its demonstrations.
    """
    _REGISTRY[prefix] = (factory, tuple(tasks), expert)
    _MAX_STEPS.update({f"{prefix}/{t}": int(n) for t, n in (max_steps or {}).items()})
    _EVAL_STEPS.update({f"{prefix}/{t}": int(n) for t, n in (eval_steps or {}).items()})


def default_max_steps(name: str) -> int:
    """The episode cap ``cdp collect`` uses for ``name`` when none is given."""
    _lookup(name)
    return _MAX_STEPS.get(name, 200)


def eval_max_steps(name: str, collected: int | None = None) -> int:
    """The episode length a policy is evaluated at on ``name``: the task's own length where its
    simulator registers one (a learned policy is slower than the expert whose demonstrations stop
    near its success), else ``collected`` (the demonstrations' cap), else :func:`default_max_steps`.

    Example:
        >>> eval_max_steps("robofactory/lift-barrier", collected=130), eval_max_steps("metaworld/reach", 80)
        (250, 80)
    """
    _lookup(name)
    return _EVAL_STEPS.get(name, collected or default_max_steps(name))


def list_envs() -> list[str]:
    return [f"{p}/{t}" for p, (_, tasks, _) in _REGISTRY.items() for t in tasks]


def _lookup(name: str):
    prefix, _, task = name.partition("/")
    if prefix not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; simulators: {', '.join(_REGISTRY)} "
                         "(an env is '<simulator>/<task>'; cdp.envs.list_envs() lists them all)")
    if task not in _REGISTRY[prefix][1]:
        raise ValueError(f"unknown env {name!r}; {prefix} tasks: {', '.join(_REGISTRY[prefix][1])}")
    return prefix, task


# Keys an env gives that are not policy observations.
_NON_POLICY_KEYS = ("expert_state", "success")


def policy_observation_shapes(env) -> dict:
    """Per-frame shapes of the keys a policy reads (everything but bookkeeping and expert keys)."""
    spec = env.observation_spec
    out = {}
    for key in spec.keys(True, True):
        if key in _NON_POLICY_KEYS or key in ("step_count", "is_init"):
            continue
        if key[0] == "cdp" if isinstance(key, tuple) else False:
            continue
        out[key] = tuple(spec[key].shape[len(spec.shape):])
    return out


def make_env(name: str, obs: str = "state", max_steps: int = 200, seed: int = 0, obs_frames: int = 2,
             terminate_on_success: bool = False, device="cpu", transforms=(), **kwargs) -> TransformedEnv:
    """A TorchRL env from the registry, e.g. ``make_env("metaworld/reach", obs="pixels")``.

    Args:
        name: ``"<simulator>/<task>"``; :func:`list_envs` lists them.
        obs: ``"state"``, ``"pixels"`` or ``"point_cloud"``.
        max_steps: episode length (3D Diffusion Policy uses 200 on MetaWorld).
        seed: the env's seed.
        obs_frames: frames stacked on each policy observation (T_o).
        terminate_on_success: end an episode at its first success (evaluation).
        device: where the env's tensors live.
        transforms: extra transforms applied to single frames, before
            stacking (e.g. :class:`GaussianNoise` for the robustness study).
        **kwargs: simulator options (``image_size``, ``num_points``, ``camera``; ManiSkill3's
            also ``num_envs`` and ``sim_backend``).

    Example:
        >>> env = make_env("metaworld/reach", obs="state", max_steps=50)
        >>> td = env.rollout(3)
        >>> td["observation"].shape, td["next", "success"].shape
        (torch.Size([3, 2, 39]), torch.Size([3, 1]))
    """
    prefix, task = _lookup(name)
    factory = _REGISTRY[prefix][0]
    base = factory(task, obs=obs, seed=seed, terminate_on_success=terminate_on_success, **kwargs)
    # A simulator gives a gymnasium env (wrapped here) or a TorchRL env of its own (ManiSkill3's, batched).
    base = base if isinstance(base, EnvBase) else GymWrapper(base, device=device)
    env = TransformedEnv(base, Compose(*transforms))
    shapes = policy_observation_shapes(env)
    env.append_transform(FrameStack(shapes, obs_frames))
    env.append_transform(StepCounter(max_steps))
    env.append_transform(InitTracker())
    env.set_seed(seed)
    return env


def make_expert(name: str):
    """The scripted expert of an env, as a TorchRL actor (reads ``"expert_state"``, writes ``"action"``)."""
    prefix, task = _lookup(name)
    expert = _REGISTRY[prefix][2]
    if expert is None:
        raise ValueError(f"env {name!r} has no scripted expert")
    return expert(task)


def _register_builtin():
    from .experts import MetaWorldExpert
    from .metaworld import METAWORLD_TASKS, make_metaworld_gym

    register_env("metaworld", make_metaworld_gym, METAWORLD_TASKS, MetaWorldExpert)

    # ManiSkill3 imports SAPIEN (and checks for a Vulkan device) only when one of its envs is made.
    def maniskill(task, **kw):
        from .maniskill import make_maniskill_env

        return make_maniskill_env(task, **kw)

    def maniskill_expert(task):
        from .maniskill import make_maniskill_expert

        return make_maniskill_expert(task)

    def robofactory_expert(task):
        from .maniskill import make_robofactory_expert

        return make_robofactory_expert(task)

    def adroit(task, **kw):
        from .adroit import make_adroit_gym

        return make_adroit_gym(task, **kw)

    # No expert: Adroit's demonstrations are D4RL's, through `cdp import --minari`.
    register_env("adroit", adroit, ("hammer", "pen"), None, max_steps={"hammer": 200, "pen": 100})

    def pusht(task, **kw):
        from .pusht import make_pusht_gym

        return make_pusht_gym(task, **kw)

    def pusht_expert(task):
        from .pusht import PushTExpert

        return PushTExpert(task)

    register_env("pusht", pusht, ("push-t",), pusht_expert, max_steps={"push-t": 300})

    # Caps leave the experts (first success at ~90, ~125, ~95 and ~210 steps) room to finish.
    register_env("maniskill", maniskill, ("pick-cube", "stack-cube"), maniskill_expert,
                 max_steps={"pick-cube": 120, "stack-cube": 160})
    # Evaluation runs RoboFactory's own episode lengths (its envs' max_episode_steps).
    register_env("robofactory", maniskill, ("lift-barrier", "place-food"), robofactory_expert,
                 max_steps={"lift-barrier": 130, "place-food": 250},
                 eval_steps={"lift-barrier": 250, "place-food": 300})


def _load_plugins():
    """Simulators from other packages: entry points of group ``cdp.envs`` (a callable that calls
    :func:`register_env`, or a module that does on import), and the modules named in
    ``$CDP_ENV_PLUGINS`` (comma-separated), so one file adds a benchmark to the library and its CLI."""
    import importlib
    import os
    from importlib.metadata import entry_points

    def fault(where: str, err: BaseException) -> ImportError:
        text = str(err).splitlines()[0][:200] if str(err) else ""
        return ImportError(f"{where} ({type(err).__name__}{': ' + text if text else ''})")

    for ep in entry_points(group="cdp.envs"):
        try:
            target = ep.load()
            if callable(target):
                target()
        except Exception as err:  # a broken plugin is named, never a traceback from inside cdp
            raise fault(f"the cdp.envs plugin {ep.name!r} ({ep.value}) failed to load", err) from None
    for name in filter(None, (n.strip() for n in os.environ.get("CDP_ENV_PLUGINS", "").split(","))):
        try:
            module = importlib.import_module(name)
        except Exception as err:  # missing, a syntax error, or raising on import
            raise fault(f"CDP_ENV_PLUGINS: cannot import {name!r}", err) from None
        if callable(getattr(module, "register", None)):
            try:
                module.register()
            except Exception as err:
                raise fault(f"CDP_ENV_PLUGINS: {name}.register() failed", err) from None


_register_builtin()
_load_plugins()
