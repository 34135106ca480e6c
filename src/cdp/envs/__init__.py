"""TorchRL envs for CDP: a registry of simulators, frame stacking, degradations and experts.

``make_env("metaworld/reach", obs="point_cloud")`` returns a ``TransformedEnv``
whose policy observations carry ``obs_frames`` stacked frames, with a step
counter that truncates at ``max_steps``, an ``InitTracker`` and a
``"success"`` entry.
"""
from __future__ import annotations

from typing import Callable

from torchrl.envs import Compose, GymWrapper, InitTracker, StepCounter, TransformedEnv

from .transforms import FrameStack, GaussianNoise, LowerResolution, SubsamplePoints

__all__ = ["make_env", "register_env", "list_envs", "policy_observation_shapes", "FrameStack",
           "GaussianNoise", "SubsamplePoints", "LowerResolution", "make_expert"]

# name prefix -> (factory(task, obs=, seed=, terminate_on_success=, **kw) -> gymnasium env, tasks, expert factory)
_REGISTRY: dict = {}


def register_env(prefix: str, factory: Callable, tasks, expert: Callable | None = None) -> None:
    """Add a simulator: ``make_env(f"{prefix}/{task}")`` will call ``factory(task, ...)``."""
    _REGISTRY[prefix] = (factory, tuple(tasks), expert)


def list_envs() -> list[str]:
    return [f"{p}/{t}" for p, (_, tasks, _) in _REGISTRY.items() for t in tasks]


def _lookup(name: str):
    prefix, _, task = name.partition("/")
    if prefix not in _REGISTRY or task not in _REGISTRY[prefix][1]:
        raise ValueError(f"unknown env {name!r}; known envs: {', '.join(list_envs())}")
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
        **kwargs: simulator options (``image_size``, ``num_points``, ``camera``).

    Example:
        >>> env = make_env("metaworld/reach", obs="state", max_steps=50)
        >>> td = env.rollout(3)
        >>> td["observation"].shape, td["next", "success"].shape
        (torch.Size([3, 2, 39]), torch.Size([3, 1]))
    """
    prefix, task = _lookup(name)
    factory = _REGISTRY[prefix][0]
    base = GymWrapper(factory(task, obs=obs, seed=seed, terminate_on_success=terminate_on_success, **kwargs),
                      device=device)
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


_register_builtin()
