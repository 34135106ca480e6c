"""Env transforms: frame stacking for the policy's T_o frames, and the degradations of the robustness study."""
from __future__ import annotations

import torch
from torchrl.data import Unbounded
from torchrl.envs.transforms import CatFrames, Compose, Transform, UnsqueezeTransform

__all__ = ["FrameStack", "GaussianNoise", "SubsamplePoints", "DropPoints", "OccludePoints", "LowerResolution",
           "RenderFrames", "FrozenSensor", "DroppedFrames", "ObservationLatency", "Blackout", "TEMPORAL",
           "temporal_degradation"]


def FrameStack(shapes: dict, n_frames: int) -> Compose:
    """Give each observation key a leading frame dim of the last ``n_frames`` frames.

    ``shapes`` maps each key to its per-frame shape; the first frames of an
    episode repeat the reset observation, as Diffusion Policy pads them.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), FrameStack({"observation": (3,)}, 2))
        >>> env.reset()["observation"].shape
        torch.Size([2, 3])
    """
    transforms = []
    for key, shape in shapes.items():
        dim = -len(shape) - 1
        transforms.append(UnsqueezeTransform(dim=dim, in_keys=[key], out_keys=[key]))
        transforms.append(CatFrames(N=n_frames, dim=dim, in_keys=[key], out_keys=[key], padding="same"))
    return Compose(*transforms)


class _ObservationDegradation(Transform):
    """A transform on one observation key, at reset and at every step; other keys are left alone."""

    def __init__(self, key, seed: int | None = None):
        super().__init__(in_keys=[key], out_keys=[key])
        self.key = key
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def forward(self, tensordict):
        return self._call(tensordict)


class GaussianNoise(_ObservationDegradation):
    """Adds N(0, std^2) to one observation (point cloud, state, or image in [0, 1] units for uint8).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = GaussianNoise("point_cloud", std=0.01, seed=0)
        >>> td = t(TensorDict(point_cloud=torch.zeros(64, 3), agent_pos=torch.zeros(4)))
        >>> 0.005 < td["point_cloud"].std().item() < 0.015, bool((td["agent_pos"] == 0).all())
        (True, True)
    """

    def __init__(self, key, std: float, seed: int | None = None):
        super().__init__(key, seed)
        self.std = float(std)

    def _apply_transform(self, obs):
        noise = torch.randn(obs.shape, generator=self.generator).to(obs.device)
        if obs.dtype == torch.uint8:
            return (obs.float() + 255.0 * self.std * noise).round().clamp(0, 255).to(torch.uint8)
        return obs + self.std * noise.to(obs.dtype)


class SubsamplePoints(_ObservationDegradation):
    """Keeps a random ``n`` of a point cloud's points (the paper's 64 and 128-point settings)."""

    def __init__(self, key, n: int, seed: int | None = None):
        super().__init__(key, seed)
        self.n = int(n)

    def _apply_transform(self, obs):
        N = obs.shape[-2]
        if self.n > N:
            raise ValueError(f"SubsamplePoints({self.key!r}): asked for {self.n} points of a {N}-point cloud")
        idx = torch.randperm(N, generator=self.generator)[: self.n].to(obs.device)
        return obs.index_select(-2, idx)

    def transform_observation_spec(self, observation_spec):
        spec = observation_spec[self.key]
        shape = list(spec.shape)
        shape[-2] = self.n
        observation_spec[self.key] = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
        return observation_spec


def _refill(obs, keep):
    """The kept points of each cloud in ``obs`` [..., N, C], repeated cyclically to N: same shape, fewer distinct
    points, as a sensor that returns fewer hits would give after the fixed-size sampling of the pipeline."""
    lead, (N, C) = obs.shape[:-2], obs.shape[-2:]
    flat, keep = obs.reshape(-1, N, C), keep.reshape(-1, N)
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)        # kept points first
    n_kept = keep.sum(1, keepdim=True).clamp(min=1)                          # (clouds, 1)
    slot = torch.arange(N, device=obs.device)[None] % n_kept                 # (clouds, N)
    idx = order.gather(1, slot)
    return flat.gather(1, idx[..., None].expand(-1, -1, C)).reshape(*lead, N, C)


class _PointLoss(_ObservationDegradation):
    """A degradation that loses a ``fraction`` of a point cloud's points (``_refill`` keeps the shape)."""

    def __init__(self, key, fraction: float, seed: int | None = None):
        super().__init__(key, seed)
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"{type(self).__name__}({key!r}): fraction must lie in [0, 1), got {fraction}")
        self.fraction = float(fraction)


class DropPoints(_PointLoss):
    """Sensor dropout: each point of a cloud is lost with probability ``fraction`` (the shape is kept by
    repeating the points that remain).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cloud = torch.arange(64.).reshape(64, 1).expand(64, 3)
        >>> out = DropPoints("point_cloud", fraction=0.75, seed=0)(TensorDict(point_cloud=cloud))["point_cloud"]
        >>> out.shape, out[:, 0].unique().numel() < 32
        (torch.Size([64, 3]), True)
    """

    def _apply_transform(self, obs):
        keep = torch.rand(obs.shape[:-1], generator=self.generator).to(obs.device) >= self.fraction
        return _refill(obs, keep)


class OccludePoints(_PointLoss):
    """Occlusion: the ``fraction`` of a cloud's points lying furthest along a random horizontal direction are
    hidden, as by an object between the camera and that side of the scene (the shape is kept by repeating
    the visible points). A new direction for every observation.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cloud = torch.randn(128, 3)
        >>> out = OccludePoints("point_cloud", fraction=0.5, seed=0)(TensorDict(point_cloud=cloud))["point_cloud"]
        >>> out.shape, out.unique(dim=0).shape[0] <= 64
        (torch.Size([128, 3]), True)
    """

    def _apply_transform(self, obs):
        lead, N = obs.shape[:-2], obs.shape[-2]
        angle = 2 * torch.pi * torch.rand(lead.numel() or 1, generator=self.generator)
        direction = torch.stack([angle.cos(), angle.sin()], dim=-1).to(obs.device, obs.dtype)  # (clouds, 2)
        along = (obs.reshape(-1, N, obs.shape[-1])[..., :2] * direction[:, None]).sum(-1)     # (clouds, N)
        n_hidden = int(round(self.fraction * N))
        keep = torch.ones_like(along, dtype=torch.bool)
        if n_hidden:
            keep.scatter_(1, along.topk(n_hidden, dim=1).indices, False)
        return _refill(obs, keep.reshape(*lead, N))


class LowerResolution(_ObservationDegradation):
    """Renders an image at ``size`` x ``size`` and scales it back up: less detail, same shape."""

    def __init__(self, key, size: int):
        super().__init__(key)
        self.size = int(size)

    def _apply_transform(self, obs):
        import torch.nn.functional as F

        lead, (C, H, W) = obs.shape[:-3], obs.shape[-3:]
        x = obs.reshape(-1, C, H, W).float()
        x = F.interpolate(F.interpolate(x, size=(self.size, self.size), mode="area"), size=(H, W), mode="nearest")
        if obs.dtype == torch.uint8:
            x = x.round().clamp(0, 255).to(torch.uint8)
        return x.reshape(*lead, C, H, W).to(obs.dtype)


class _TemporalDegradation(Transform):
    """Observations that stop arriving or arrive late: at every step the policy's frame (of every key in
    ``keys``, together, as one sensor's) is the true one or an earlier one, by a seeded pattern.

    Applied to single frames before the policy's frame stacking, so a stale frame is stale in the stack
    too; shapes and dtypes are kept. ``self.pattern`` logs, per step, how many steps old the delivered
    frame is (0 = fresh; -1 = blacked out with zeros), for tests and reports. Evaluation only: training
    data stays clean, as in the paper.
    """

    def __init__(self, keys=None, seed: int | None = None):
        keys = None if keys is None else [keys] if isinstance(keys, (str, tuple)) else list(keys)
        super().__init__(in_keys=keys or [], out_keys=keys or [])
        self.keys = keys   # None: every observation the env gives (found at the first reset)
        self.generator = torch.Generator().manual_seed(0 if seed is None else seed)
        self.pattern: list[int] = []

    def _rand(self) -> float:
        return float(torch.rand((), generator=self.generator))

    def _reset(self, tensordict, tensordict_reset):
        if self.keys is None:
            skip = {"expert_state", "success", "done", "terminated", "truncated", "step_count", "is_init"}
            self.keys = [k for k in tensordict_reset.keys() if k not in skip
                         and isinstance(tensordict_reset.get(k), torch.Tensor)]
            self.in_keys, self.out_keys = list(self.keys), list(self.keys)
        self._history = [tensordict_reset.select(*self.in_keys).clone()]   # true frames, oldest first
        self._t = 0
        self._start_episode()
        self.pattern.append(0)
        return tensordict_reset

    def _start_episode(self):
        pass

    def _step(self, tensordict, next_tensordict):
        self._t += 1
        self._history.append(next_tensordict.select(*self.in_keys).clone())
        age = self._age()                                   # how many steps old the delivered frame is
        self._history = self._history[-(self._max_age() + 1):]
        self.pattern.append(age)
        if age == -1:
            for key in self.in_keys:
                next_tensordict.set(key, torch.zeros_like(next_tensordict.get(key)))
        elif age > 0:
            old = self._history[max(0, len(self._history) - 1 - age)]
            for key in self.in_keys:
                next_tensordict.set(key, old.get(key).clone())
        return next_tensordict

    def _max_age(self) -> int:
        raise NotImplementedError

    def _age(self) -> int:
        raise NotImplementedError

    def forward(self, tensordict):
        return tensordict


class FrozenSensor(_TemporalDegradation):
    """With probability ``p`` at each step a stall starts: the last frame delivered repeats for ``k`` steps.
    A stall starts only after a fresh frame (the sensor delivers between stalls)."""

    def __init__(self, keys=None, p: float = 0.05, k: int = 5, seed: int | None = None):
        super().__init__(keys, seed)
        if not 0 <= p <= 1 or k < 1:
            raise ValueError(f"FrozenSensor: p must lie in [0, 1] and k be >= 1, got p={p}, k={k}")
        self.p, self.k = float(p), int(k)

    def _start_episode(self):
        self._stall_left, self._stall_age = 0, 0

    def _max_age(self):
        return self.k

    def _age(self):
        fresh_before = self._stall_left == 0 and self._stall_age == 0
        if self._stall_left == 0:
            self._stall_age = 0
        if fresh_before and self._rand() < self.p:
            self._stall_left, self._stall_age = self.k, 0
        if self._stall_left:
            self._stall_left -= 1
            self._stall_age += 1
            return min(self._stall_age, self._t)
        return 0


class DroppedFrames(_TemporalDegradation):
    """Each step's frame is lost with probability ``p`` and the previous delivered frame is seen again
    (consecutive losses repeat the same frame)."""

    def __init__(self, keys=None, p: float = 0.1, seed: int | None = None):
        super().__init__(keys, seed)
        if not 0 <= p <= 1:
            raise ValueError(f"DroppedFrames: p must lie in [0, 1], got {p}")
        self.p = float(p)

    def _start_episode(self):
        self._age_now = 0

    def _max_age(self):
        return max(1, self._age_now + 1)

    def _age(self):
        self._age_now = min(self._age_now + 1, self._t) if self._rand() < self.p else 0
        return self._age_now


class ObservationLatency(_TemporalDegradation):
    """The policy sees the frame from ``d`` steps earlier (the episode's first frame until then)."""

    def __init__(self, keys=None, d: int = 1):
        super().__init__(keys)
        if d < 0:
            raise ValueError(f"ObservationLatency: d must be >= 0, got {d}")
        self.d = int(d)

    def _max_age(self):
        return self.d

    def _age(self):
        return min(self.d, self._t)


class Blackout(_TemporalDegradation):
    """``k`` steps without a sensor, from a random step in ``[1, start_within]`` of each episode: zeros
    (``fill="zeros"``) or the last frame before it (``fill="last"``)."""

    def __init__(self, keys=None, k: int = 10, fill: str = "zeros", start_within: int = 50, seed: int | None = None):
        super().__init__(keys, seed)
        if k < 1 or fill not in ("zeros", "last") or start_within < 1:
            raise ValueError(f"Blackout: k >= 1, fill 'zeros' or 'last', start_within >= 1; got {k}, {fill!r}, "
                             f"{start_within}")
        self.k, self.fill, self.start_within = int(k), fill, int(start_within)

    def _start_episode(self):
        self._start = 1 + int(torch.randint(self.start_within, (), generator=self.generator))

    def _max_age(self):
        return self.k

    def _age(self):
        if not self._start <= self._t < self._start + self.k:
            return 0
        return -1 if self.fill == "zeros" else self._t - self._start + 1


def temporal_degradation(name: str, value: str, keys=None, seed: int = 0):
    """A temporal degradation from ``cdp eval --degrade NAME=VALUE`` (see :data:`TEMPORAL`)."""
    parts = value.split(",")
    most = {"frozen": 2, "dropped": 1, "latency": 1, "blackout": 2}.get(name)
    if most is not None and len(parts) > most:  # an extra part would be shown in the results but never used
        raise ValueError(f"--degrade {name}={value}: takes {TEMPORAL[name].split(':')[0]}, got {len(parts)} parts")
    try:
        if name == "frozen":
            return FrozenSensor(keys, float(parts[0]), int(parts[1]) if len(parts) > 1 else 5, seed=seed)
        if name == "dropped":
            return DroppedFrames(keys, float(parts[0]), seed=seed)
        if name == "latency":
            return ObservationLatency(keys, int(parts[0]))
        if name == "blackout":
            return Blackout(keys, int(parts[0]), fill=parts[1] if len(parts) > 1 else "zeros", seed=seed)
    except (ValueError, IndexError) as err:
        raise ValueError(f"--degrade {name}={value}: {err}") from None
    raise ValueError(f"--degrade {name}: not a degradation (one of {', '.join(TEMPORAL)})")


# The temporal degradations by the name `cdp eval --degrade NAME=VALUE` gives them, and their VALUE.
TEMPORAL = {"frozen": "P[,K]: a stall starts with probability P a step, K steps (default 5)",
            "dropped": "P: each frame lost with probability P",
            "latency": "D: frames D steps late",
            "blackout": "K[,zeros|last]: K steps without the sensor, once an episode"}


class RenderFrames(Transform):
    """Keeps a frame of the simulator's camera at every reset and step, whatever the policy observes.

    The frames go to ``self.episodes`` (a list per episode of ``(H, W, 3)`` uint8 arrays), not into
    the tensordict, so specs, collectors and buffers are unchanged; the env must run in this process
    (a ``SerialEnv``, not a ``ParallelEnv``). The base env (or a gym wrapper in it) gives the frame
    through a ``render_frame()`` method, as cdp's MetaWorld, Adroit, Push-T and ManiSkill3 envs do.
    """

    def __init__(self, max_episodes: int | None = None):
        super().__init__(in_keys=[], out_keys=[])
        self.max_episodes = max_episodes
        self.episodes: list[list] = []
        self._render = None

    def _renderer(self):
        if self._render is None:
            base = self.parent.base_env
            chain = [base]
            env = getattr(base, "_env", None)
            while env is not None:
                chain.append(env)
                env = getattr(env, "env", None)
            found = next((e.render_frame for e in chain if callable(getattr(e, "render_frame", None))), None)
            if found is None:
                raise ValueError(f"RenderFrames: {type(base).__name__} gives no render_frame(); videos need one")
            self._render = found
        return self._render

    def _keep(self):
        return self.max_episodes is None or len(self.episodes) <= self.max_episodes

    def _reset(self, tensordict, tensordict_reset):
        if self.max_episodes is None or len(self.episodes) < self.max_episodes + 1:
            self.episodes.append([self._renderer()()])
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        if self.episodes and self._keep():
            self.episodes[-1].append(self._renderer()())
        return next_tensordict

    def forward(self, tensordict):
        return tensordict
