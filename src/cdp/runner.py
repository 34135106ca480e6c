"""PolicyRunner: ``select_action(observation) -> action`` and ``reset()``, for a robot loop without a TorchRL env.

A LeRobot user's habit: one env frame in, one action out, the policy keeping its
own queues. :class:`CDPActor` needs stacked frames (``CatFrames``), ``"is_init"``
(``InitTracker``) and its state carried in the tensordict from step to step, as
a TorchRL env and collector give them; the runner keeps all three itself: the
last ``obs_frames`` frames of each env (the first frame of an episode repeated,
as ``CatFrames(padding="same")`` pads), which envs start an episode, and the
actor's history, K/V cache and action queue. It gives the actions
``CDPActor`` gives in a collector on the same frames (tested).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from .actor import CDPActor
from .policy import CausalDiffusionPolicy

__all__ = ["PolicyRunner"]


def _lookup(observation, key):
    """``observation[key]`` for a nested key given as a TensorDict, a tuple-keyed dict, nested dicts or
    LeRobot's dotted names (``{"observation.state": x}``, as a LeRobot policy's ``select_action`` takes)."""
    if isinstance(observation, TensorDictBase) or not isinstance(key, tuple):
        return observation.get(key, None)
    for name in (key, ".".join(key)):
        if name in observation:
            return observation[name]
    inner = observation
    for part in key:
        if not hasattr(inner, "get"):
            return None
        inner = inner.get(part, None)
    return inner


class PolicyRunner:
    """Runs a :class:`~cdp.CausalDiffusionPolicy` one env frame at a time, for ``batch_size`` envs.

    Args:
        policy: the policy (put in eval mode here).
        batch_size: B, the envs stepped together (1 for one robot).
        deterministic: under TorchRL's ``DETERMINISTIC`` mode (zero initial noise: the same frames give the same
            actions, as the exported runtime's default), or sampling (``False``, as a collector does).
        use_cache, check_finite: as :class:`~cdp.CDPActor`'s.

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from cdp import CDPConfig, CausalDiffusionPolicy, PolicyRunner
        >>> cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1)
        >>> policy = CausalDiffusionPolicy.from_specs(
        ...     Composite(observation=Unbounded(shape=(2, 5))), Bounded(-1, 1, shape=(3,)), cfg)
        >>> runner = PolicyRunner(policy, batch_size=2)
        >>> runner.reset()                                     # both envs start an episode
        >>> runner.select_action({"observation": torch.zeros(2, 5)}).shape   # one frame each, in env units
        torch.Size([2, 3])
        >>> runner.reset(env_ids=[1])                          # env 1 starts again; env 0 goes on
        >>> runner.select_action({"observation": torch.ones(5)[None].expand(2, 5)}).shape
        torch.Size([2, 3])

    A nested key (``("observation", "state")``, as LeRobot data imports) may come as a TensorDict, nested
    dicts or LeRobot's flat name: ``{"observation.state": x}``.
    """

    def __init__(self, policy: CausalDiffusionPolicy, batch_size: int = 1, deterministic: bool = True,
                 use_cache: bool | None = None, check_finite: bool = True):
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ValueError(f"PolicyRunner: batch_size must be a count >= 1, got {batch_size!r}")
        self.policy = policy.eval()
        self.actor = CDPActor(policy, use_cache=use_cache, check_finite=check_finite)
        self.batch_size = batch_size
        self.deterministic = deterministic
        self._frames = None   # {key: (B, T_o, *frame)}: each env's last T_o frames
        self._state = None    # the actor's "cdp" state after the last action, (B, ...)
        self._starts = torch.ones(batch_size, dtype=torch.bool)  # envs whose next frame starts an episode

    def reset(self, env_ids=None) -> None:
        """Start a new episode in every env, or in ``env_ids`` (the others go on as they were)."""
        if env_ids is None:
            self._starts[:] = True
            return
        ids = torch.as_tensor(env_ids, dtype=torch.long).reshape(-1)
        if ids.numel() and (ids.min() < 0 or ids.max() >= self.batch_size):
            raise IndexError(f"PolicyRunner.reset: env_ids {ids.tolist()} out of range for batch_size "
                             f"{self.batch_size}")
        self._starts[ids] = True

    def _frame(self, observation) -> tuple[dict, bool]:
        """The observation as ``{key: (B, *frame)}`` on the policy's device, and whether it came unbatched."""
        if not hasattr(observation, "get") or not hasattr(observation, "keys"):
            raise TypeError(f"PolicyRunner.select_action: observation must be a dict (or TensorDict) of the keys "
                            f"{self.policy.obs_keys}, got {type(observation).__name__}")
        out, unbatched = {}, None
        for key in self.policy.obs_keys:
            x = _lookup(observation, key)
            if x is None:
                raise KeyError(f"PolicyRunner.select_action: observation key {key!r} is missing (it has "
                               f"{sorted(map(str, observation.keys()))}; the policy reads {self.policy.obs_keys})")
            x = torch.as_tensor(x)
            frame = tuple(self.policy.obs_shapes[key])
            one = tuple(x.shape) == frame
            if not one and tuple(x.shape) != (self.batch_size, *frame):
                raise ValueError(f"PolicyRunner.select_action: observation {key!r} has shape {list(x.shape)}; "
                                 f"one frame is {list(frame)}, so give [{self.batch_size}, "
                                 f"{', '.join(map(str, frame))}] (or {list(frame)} with batch_size 1)")
            if one and self.batch_size != 1:
                raise ValueError(f"PolicyRunner.select_action: observation {key!r} is one frame {list(frame)}, but "
                                 f"the runner steps {self.batch_size} envs: give [{self.batch_size}, ...]")
            unbatched = one if unbatched is None else unbatched
            out[key] = (x[None] if one else x).to(self.policy.device)
        return out, bool(unbatched)

    @torch.no_grad()
    def select_action(self, observation) -> torch.Tensor:
        """The action for the newest frame of each env: ``{key: [B, *frame]}`` in env units -> ``[B, A]`` (a
        frame without the batch dim, with ``batch_size`` 1, gives ``[A]``)."""
        frame, unbatched = self._frame(observation)
        starts = self._starts.to(self.policy.device)
        if self._frames is None:
            starts = torch.ones_like(starts)
        frames = {}
        for key, x in frame.items():
            fresh = x.unsqueeze(1).expand(-1, self.policy.config.obs_frames, *x.shape[1:])  # an episode's first frame
            if self._frames is None:
                frames[key] = fresh.clone()
            else:
                rolled = torch.cat([self._frames[key][:, 1:], x.unsqueeze(1)], dim=1)
                where = starts.view(-1, *([1] * (rolled.dim() - 1)))
                frames[key] = torch.where(where, fresh, rolled)
        td = TensorDict({**frames, "is_init": starts.view(-1, 1).clone()}, batch_size=[self.batch_size],
                        device=self.policy.device)
        if self._state is not None:
            td.set("cdp", self._state)
        mode = ExplorationType.DETERMINISTIC if self.deterministic else ExplorationType.RANDOM
        with set_exploration_type(mode):
            td = self.actor(td)   # raises before writing anything on a bad frame; then nothing here moves either
        self._frames, self._state = frames, td.get("cdp")
        self._starts[:] = False
        action = td.get("action")
        return action[0] if unbatched else action
