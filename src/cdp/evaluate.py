"""Evaluation of a policy through a TorchRL Collector with the CDPActor."""
from __future__ import annotations

import math

import torch

__all__ = ["evaluate", "write_mp4"]


def write_mp4(path, frames: torch.Tensor, fps: int = 10) -> None:
    """``frames`` (T, 3, H, W) uint8 as an H.264 MP4 (PyAV; odd sizes are padded by a pixel), atomically."""
    import os
    from pathlib import Path

    try:
        import av
    except ImportError:
        raise ImportError("writing MP4 videos needs PyAV: pip install 'cdp[video]'") from None
    path = Path(path)
    x = frames.permute(0, 2, 3, 1).contiguous()                               # (T, H, W, 3)
    H, W = x.shape[1] + x.shape[1] % 2, x.shape[2] + x.shape[2] % 2
    x = torch.nn.functional.pad(x, (0, 0, 0, W - x.shape[2], 0, H - x.shape[1])).numpy()
    tmp = path.with_name(f".{path.name}.tmp")
    with av.open(str(tmp), "w", format="mp4") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for frame in x:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    os.replace(tmp, path)


def _degradations(obs: str, noise: float, dropout: float = 0.0, occlusion: float = 0.0):
    from .envs import DropPoints, GaussianNoise, OccludePoints

    key = {"state": "observation", "pixels": "pixels", "point_cloud": "point_cloud", "keypoints": "keypoints"}[obs]
    if (dropout or occlusion) and obs != "point_cloud":
        raise ValueError(f"evaluate: dropout and occlusion degrade point clouds; obs is {obs!r}")
    out = []
    if dropout:
        out.append(DropPoints(key, dropout, seed=1))
    if occlusion:
        out.append(OccludePoints(key, occlusion, seed=2))
    if noise:
        out.append(GaussianNoise(key, std=noise, seed=0))
    return tuple(out)


@torch.no_grad()
def evaluate(policy, env_name: str, obs: str = "state", episodes: int = 20, max_steps: int = 200, seed: int = 100_000,
             n_envs: int = 1, noise: float = 0.0, dropout: float = 0.0, occlusion: float = 0.0,
             use_cache: bool | None = None, progress: bool = False,
             env_kwargs: dict | None = None, return_frames: bool = False, video_episodes: int = 0,
             degrade: dict | None = None) -> dict:
    """Success rate, mean return, mean best-step reward and mean length of ``policy`` on ``episodes`` episodes.

    ``policy`` is a :class:`~cdp.CausalDiffusionPolicy` (run through a :class:`~cdp.CDPActor`), or any
    other TorchRL actor (a ``TensorDictModuleBase`` that reads the env's observation keys and writes
    ``"action"``: another library's policy behind an adapter) with an ``obs_frames`` attribute, the
    frames it reads on each observation; both then run the same episodes with the same seeds.

    Episodes end at their first success (MetaWorld's evaluation rule) or at
    ``max_steps``. Each of the ``n_envs`` envs (a ``ParallelEnv`` when more
    than one) runs the same number of episodes, so the fast, successful
    episodes of one env cannot crowd out the slow ones of another. ``noise``
    adds Gaussian noise of that scale to the main observation (point cloud,
    image or state), as the paper's robustness study does; ``dropout`` loses
    that fraction of a point cloud's points at random, ``occlusion`` hides
    that fraction on one side of the scene (``DropPoints``, ``OccludePoints``).
    ``degrade`` adds temporal degradations, ``{name: value}`` as ``cdp eval --degrade`` takes them
    (``{"latency": "3", "frozen": "0.05,10"}``, see :data:`cdp.envs.transforms.TEMPORAL`), to every
    observation key, seeded from ``seed``; each env gets its own seed.
    ``seed`` seeds the envs, the degradations and the policy's sampling noise, so one seed is one
    evaluation; torch's global RNG is left as it was (an evaluation mid-training moves no run's RNG).
    ``video_episodes`` renders the first episodes of the first env from the simulator's camera,
    whatever the policy observes, into ``out["videos"]`` (``(T, 3, H, W)`` uint8 each).
    """
    for name, value in (("episodes", episodes), ("n_envs", n_envs), ("max_steps", max_steps)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"evaluate: {name} must be a positive integer, got {value!r}")
    if n_envs > episodes:  # each env runs the same number of episodes: more envs than episodes run extra ones
        raise ValueError(f"evaluate: n_envs ({n_envs}) is more than episodes ({episodes}); each env runs at least one "
                         "episode, so use n_envs <= episodes")
    from torchrl.collectors import Collector
    from torchrl.envs import ParallelEnv
    from tqdm.auto import tqdm

    from .actor import CDPActor, exclude_state
    from .envs import make_env

    env_kwargs = dict(env_kwargs or {})
    transforms = _degradations(obs, noise, dropout, occlusion)

    from .envs import RenderFrames

    recorder = RenderFrames(max_episodes=video_episodes) if video_episodes else None

    from .envs.transforms import temporal_degradation

    for name, value in (degrade or {}).items():  # checked here, before any env is built
        temporal_degradation(name, str(value))

    # Read here, not in make(): a ParallelEnv pickles make() for its workers, and with it anything it closes
    # over; an optimised policy (its compiled step) does not pickle.
    from .policy import CausalDiffusionPolicy

    ours = isinstance(policy, CausalDiffusionPolicy)
    obs_frames = policy.config.obs_frames if ours else getattr(policy, "obs_frames", None)
    if isinstance(obs_frames, bool) or not isinstance(obs_frames, int) or obs_frames < 1:
        raise ValueError(f"evaluate: {type(policy).__name__} is not a CausalDiffusionPolicy, so it must say the frames "
                         f"it reads on each observation as a positive int `obs_frames` (got {obs_frames!r})")
    if use_cache is not None and not ours:
        # the K/V cache is CDPActor's; another actor keeps (or not) its own, so the flag would be silently dropped
        raise ValueError(f"evaluate: use_cache={use_cache!r} is for a CausalDiffusionPolicy (its CDPActor's K/V cache); "
                         f"{type(policy).__name__} runs as it is: leave use_cache at None")

    def make(i=0):
        temporal = tuple(temporal_degradation(n, str(v), seed=seed + 1000 * i + j)
                         for j, (n, v) in enumerate((degrade or {}).items()))
        env = make_env(env_name, obs=obs, max_steps=max_steps, seed=seed + 1000 * i, obs_frames=obs_frames,
                       terminate_on_success=True, transforms=transforms + temporal, **env_kwargs)
        if recorder is not None and i == 0:
            env.append_transform(recorder)
        return env

    import functools

    from torchrl.envs import SerialEnv

    # The recorder keeps its frames in this process: its env runs here (SerialEnv), not in a worker.
    batched = SerialEnv if recorder is not None else ParallelEnv
    env = make() if n_envs == 1 else batched(n_envs, [functools.partial(make, i) for i in range(n_envs)])
    if n_envs > 1:
        env.set_seed(seed)
    was_training = policy.training
    policy.eval()
    actor = CDPActor(policy, use_cache=use_cache) if ours else policy
    quota = math.ceil(episodes / n_envs)
    # The policy's sampling noise comes from torch's RNG: seeded here, so one seed is one evaluation (the same
    # episodes and the same noise), and restored after, so an evaluation mid-training leaves the run's RNG alone.
    device = next(iter(policy.parameters()), torch.empty(0)).device
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        collector = Collector(env, actor, frames_per_batch=max_steps * n_envs, total_frames=-1,
                              auto_register_policy_transforms=True, postproc=exclude_state)
        running = [{"return": 0.0, "length": 0, "success": False, "max_reward": -math.inf} for _ in range(n_envs)]
        done_eps = [[] for _ in range(n_envs)]
        frames = []
        bar = tqdm(total=quota * n_envs, desc=f"eval {env_name}", unit="ep", disable=not progress)
        try:
            for data in collector:
                data = data.reshape(n_envs, -1)
                reward = data.get(("next", "reward")).reshape(n_envs, -1)
                success = data.get(("next", "success")).reshape(n_envs, -1)
                done = data.get(("next", "done")).reshape(n_envs, -1)
                if return_frames and "pixels" in data.keys() and len(frames) < max_steps:
                    frames.append(data.get("pixels")[0, :, -1])
                for i in range(n_envs):
                    for t in range(reward.shape[1]):
                        r = running[i]
                        r["return"] += float(reward[i, t])
                        r["max_reward"] = max(r["max_reward"], float(reward[i, t]))
                        r["length"] += 1
                        r["success"] |= bool(success[i, t])
                        if done[i, t]:
                            if len(done_eps[i]) < quota:
                                done_eps[i].append(dict(r))
                                bar.update(1)
                            running[i] = {"return": 0.0, "length": 0, "success": False, "max_reward": -math.inf}
                if all(len(d) >= quota for d in done_eps):
                    break
        finally:
            collector.shutdown()  # may close the env already (a ParallelEnv), which closing twice would refuse
            bar.close()
            if not getattr(env, "is_closed", False):
                env.close()
            policy.train(was_training)
    eps = [e for d in done_eps for e in d][:episodes] if n_envs == 1 else [e for d in done_eps for e in d]
    out = {
        "episodes": len(eps),
        "success_rate": sum(e["success"] for e in eps) / len(eps),
        "mean_return": sum(e["return"] for e in eps) / len(eps),
        "mean_length": sum(e["length"] for e in eps) / len(eps),
        # The best step of each episode (Push-T: coverage / 0.95, capped at 1; MetaWorld: success flags).
        "mean_max_reward": sum(e["max_reward"] for e in eps) / len(eps),
        # Each episode's outcome, env by env in the order they ended: two evaluations with one seed pair up
        # episode by episode (a paired comparison of two policies on the same initial states).
        "successes": [bool(e["success"]) for e in eps],
        "env": env_name, "obs": obs, "noise": noise, "seed": seed, "degrade": dict(degrade or {}),
    }
    if return_frames and frames:
        out["frames"] = torch.cat(frames)[:max_steps]
    if recorder is not None:
        import numpy as np

        done = [ep for ep in recorder.episodes if len(ep) > 1][:video_episodes]
        out["videos"] = [torch.from_numpy(np.stack(ep)).permute(0, 3, 1, 2).contiguous() for ep in done]
    return out
