"""A stand-in for DexArt, written as a user would add the real one: one file, one ``register()``.

The contract (README, "Adding a simulator"): a factory that returns a gymnasium env whose
observation is a Dict with the policy keys (``"observation"`` for state, or ``"agent_pos"``
beside ``"point_cloud"`` [N, 3] / ``"pixels"`` uint8 [3, H, W]), ``"success"`` (bool, shape (1,))
and, for a scripted expert, ``"expert_state"``; an expert factory giving a TorchRL actor that
reads ``"expert_state"`` and writes ``"action"``; per-task episode caps.

Here a "laptop": a lid hinged at the origin, opened by pushing a point hand up under its edge.
"""
import gymnasium as gym
import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase

from cdp.envs import register_env

TASKS = ("laptop", "toilet")


class FakeArticulation(gym.Env):
    def __init__(self, task, obs="state", seed=0, terminate_on_success=False, num_points=64):
        self.task, self.obs_type, self.num_points = task, obs, num_points
        self.terminate_on_success = terminate_on_success
        self.rng = np.random.default_rng(seed)
        box = gym.spaces.Box
        spaces = {"expert_state": box(-np.inf, np.inf, (5,), np.float64), "success": box(0, 1, (1,), np.bool_)}
        if obs == "state":
            spaces["observation"] = box(-np.inf, np.inf, (5,), np.float32)
        elif obs == "point_cloud":
            spaces["agent_pos"] = box(-np.inf, np.inf, (3,), np.float32)
            spaces["point_cloud"] = box(-np.inf, np.inf, (num_points, 3), np.float32)
        else:
            raise ValueError(f"fake DexArt has no {obs!r} observations")
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = box(-1, 1, (3,), np.float32)

    def _obs(self):
        state = np.concatenate([self.hand, [self.angle, self.edge]])
        out = {"expert_state": state, "success": np.array([self.angle > 1.0])}
        if self.obs_type == "state":
            out["observation"] = state.astype(np.float32)
        else:
            out["agent_pos"] = self.hand.astype(np.float32)
            s = self.rng.uniform(0, 1, (self.num_points, 2))
            lid = np.stack([s[:, 0] * self.edge * np.cos(self.angle), s[:, 1] * 0.3,
                            s[:, 0] * self.edge * np.sin(self.angle)], -1)
            out["point_cloud"] = lid.astype(np.float32)
        return out

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.hand = self.rng.uniform([-0.1, 0.0, 0.0], [0.1, 0.3, 0.1])
        self.angle, self.edge = 0.0, float(self.rng.uniform(0.25, 0.35))
        return self._obs(), {}

    def step(self, action):
        self.hand = self.hand + 0.05 * np.clip(action, -1, 1)
        tip = np.array([self.edge * np.cos(self.angle), 0.15, self.edge * np.sin(self.angle)])
        if np.linalg.norm(self.hand - tip) < 0.06 and self.hand[2] > tip[2]:
            self.angle = min(np.pi / 2, self.angle + 0.1)
        obs = self._obs()
        success = bool(obs["success"][0])
        return obs, float(success), success and self.terminate_on_success, False, {"success": success}


class FakeExpert(TensorDictModuleBase):
    """Moves the hand under the lid's edge, then lifts."""

    in_keys, out_keys = ["expert_state"], ["action"]

    def __init__(self, task):
        super().__init__()

    def forward(self, td):
        s = td.get("expert_state").double()
        hand, angle, edge = s[..., :3], s[..., 3], s[..., 4]
        tip = torch.stack([edge * torch.cos(angle), torch.full_like(edge, 0.15), edge * torch.sin(angle)], -1)
        target = tip + torch.tensor([-0.03, 0.0, 0.03], dtype=s.dtype)
        td.set("action", ((target - hand) / 0.05).clamp(-1, 1).float())
        return td


def register():
    register_env("dexart", FakeArticulation, TASKS, FakeExpert, max_steps={"laptop": 60, "toilet": 60},
                 eval_steps={"laptop": 80, "toilet": 80})
