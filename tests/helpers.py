"""Small builders shared by the tests."""
import torch
from tensordict import TensorDict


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
