"""Small builders shared by the tests."""
import re

import torch
from tensordict import TensorDict


# A model and trainer small enough for the CLI tests (`cdp train --set *TINY`).
TINY = ["d_model=32", "n_layers=1", "history=8", "n_valid=4", "n_redundant=0", "chunk=4", "cyclic_period=16",
        "batch_size=8", "warmup_steps=2", "log_every=1", "checkpoint_every=2"]


def window_batch(cfg, obs_shapes, action_dim, B, generator=None, obs_dtype=torch.float32):
    """A random batch of training windows, in the layout ``CausalDiffusionPolicy.loss`` reads."""
    g = generator
    T, L, c = cfg.obs_frames, cfg.history, cfg.chunk

    def obs(*lead):
        out = {}
        for key, shape in obs_shapes.items():
            if len(shape) == 3:
                out[key] = torch.randint(0, 255, (*lead, T, *shape), generator=g, dtype=torch.uint8)
            else:
                out[key] = torch.randn(*lead, T, *shape, generator=g).to(obs_dtype)
        return out

    td = TensorDict(obs(B), batch_size=[B])
    td["action"] = torch.rand(B, cfg.horizon, action_dim, generator=g) * 2 - 1
    td["history"] = TensorDict({
        "action": torch.rand(B, L, action_dim, generator=g) * 2 - 1,
        "mask": torch.ones(B, L, dtype=torch.bool),
        "obs": TensorDict(obs(B, L // c), batch_size=[B, L // c]),
    }, batch_size=[B])
    td["step"] = torch.randint(0, 100, (B,), generator=g)
    return td


def make_pendulum(max_steps=50, frames=2):
    """A cheap TorchRL env with a frame-stacked state: Pendulum, cut at ``max_steps``."""
    from torchrl.envs import Compose, GymEnv, InitTracker, StepCounter, TransformedEnv

    from cdp.envs.transforms import FrameStack

    return TransformedEnv(GymEnv("Pendulum-v1"),
                          Compose(FrameStack({"observation": (3,)}, frames), StepCounter(max_steps), InitTracker()))


def reference_windows(frames, cfg, obs_keys, t):
    """The training windows at frames ``t``, by the index arithmetic of cdp 0.1's ``WindowSampler``
    (kept here, unchanged, as the reference the TorchRL sampler must equal element by element)."""
    obs = {k: frames.get(k) for k in obs_keys}
    actions = frames.get("action").float()
    episode = frames.get("episode").reshape(-1)
    n = episode.shape[0]
    boundary = torch.ones(n, dtype=torch.bool)
    boundary[1:] = episode[1:] != episode[:-1]
    starts = boundary.nonzero().squeeze(-1)
    ends = torch.cat([starts[1:] - 1, torch.tensor([n - 1])])
    ep_of_frame = torch.cumsum(boundary.long(), 0) - 1
    ep_start, ep_end = starts[ep_of_frame], ends[ep_of_frame]

    def frames_at(last, start):
        T = cfg.obs_frames
        idx = torch.maximum(last[..., None] - (T - 1) + torch.arange(T), start[..., None])
        return {k: v[idx] for k, v in obs.items()}

    L, M, c = cfg.history, cfg.horizon, cfg.chunk
    B = t.shape[0]
    start, end = ep_start[t], ep_end[t]
    target_idx = torch.minimum(t[:, None] + torch.arange(M), end[:, None])
    hist_idx = t[:, None] - L + torch.arange(L)
    mask = hist_idx >= start[:, None]
    history = torch.where(mask[..., None], actions[torch.maximum(hist_idx, start[:, None])], 0.0)
    chunk_first = torch.maximum(t[:, None] - L + c * torch.arange(L // c), start[:, None])
    td = TensorDict(frames_at(t, start), batch_size=[B])
    td.set("action", actions[target_idx])
    td.set("history", TensorDict({
        "action": history, "mask": mask,
        "obs": TensorDict(frames_at(chunk_first, start[:, None].expand_as(chunk_first)), batch_size=[B, L // c]),
    }, batch_size=[B]))
    td.set("step", t - start)
    return td


def one_line_error(capsys, argv, *needles):
    """``cdp argv`` exits 2 with one line ``cdp: error: ...`` holding every needle; returns the line."""
    from cdp.cli import main as cli

    assert cli(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cdp: error: "), err
    for needle in needles:
        assert needle in err[0], err[0]
    return err[0]


def micro_gemm_kernels(source: str) -> list:
    """(name, declared noexcept) of each Inductor C++ micro-GEMM kernel defined in generated ``source``."""
    found = re.findall(r"inline void (\w+_micro_gemm\w*_kernel)\(.*?\)\s*(noexcept)?\s*\{", source, re.S)
    return [(name, bool(flag)) for name, flag in found]
