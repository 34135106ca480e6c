"""Scripted experts as TorchRL actors, so the collectors that evaluate policies also gather demos."""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["MetaWorldExpert"]


class MetaWorldExpert(TensorDictModuleBase):
    """MetaWorld's scripted policy for a task, over any batch of envs.

    Example:
        >>> from cdp.envs import make_env
        >>> env = make_env("metaworld/reach", max_steps=80)
        >>> td = env.rollout(80, MetaWorldExpert("reach"))
        >>> bool(td["next", "success"].any())
        True
    """

    in_keys = ["expert_state"]
    out_keys = ["action"]

    def __init__(self, task: str):
        super().__init__()
        import warnings

        from metaworld.policies import ENV_POLICY_MAP

        name = f"{task}-v3"
        if name not in ENV_POLICY_MAP:
            raise ValueError(f"MetaWorld has no scripted policy for {name!r}")
        self.task = task
        self._policy = ENV_POLICY_MAP[name]()
        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("expert_state")
        flat = state.reshape(-1, state.shape[-1]).cpu().numpy()
        actions = np.stack([self._policy.get_action(s) for s in flat]).clip(-1, 1)
        action = torch.as_tensor(actions, dtype=torch.float32, device=state.device)
        tensordict.set("action", action.reshape(*state.shape[:-1], action.shape[-1]))
        return tensordict
