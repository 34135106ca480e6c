"""Push-T (gym-pusht 0.1.8): Diffusion Policy's headline task, with a scripted pushing expert.

Keys, as the other envs give them:

- ``"observation"``: agent xy, block xy and block angle (``obs="state"``, 5-d);
- ``"keypoints"``: the T's 8 corners (16-d) beside ``"agent_pos"`` (``obs="keypoints"``);
- ``"pixels"``: ``uint8 [3, 96, 96]`` beside ``"agent_pos"`` (``obs="pixels"``, Diffusion Policy's);
- ``"expert_state"``: the 5-d state, for the expert only; ``"success"``: coverage > 0.95, the
  package's own rule.

The action is the point the agent is driven to, in [0, 512]^2.

:class:`PushTExpert` is the design of ``../shared/experts/pusht.md``: plan the contact whose
free-body push response best reduces the pose error per step of travel, go there around the
T, push while the contact still helps, replan.
"""
from __future__ import annotations

import heapq
import math
import os

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["PUSHT_TASKS", "make_pusht_gym", "PushTExpert"]

PUSHT_TASKS = ("push-t",)


class PushTObservations(gym.Wrapper):
    """The package's observations as cdp's keys."""

    def __init__(self, env, obs: str = "state"):
        super().__init__(env)
        if obs not in ("state", "keypoints", "pixels"):
            raise ValueError(f"Push-T observations are 'state', 'keypoints' or 'pixels', got {obs!r}")
        self.obs_type = obs
        box = gym.spaces.Box
        spaces = {"expert_state": box(-np.inf, np.inf, (5,), np.float64), "success": box(0, 1, (1,), np.bool_)}
        if obs == "state":
            spaces["observation"] = box(-np.inf, np.inf, (5,), np.float32)
        else:
            spaces["agent_pos"] = box(0, 512, (2,), np.float32)
        if obs == "keypoints":
            spaces["keypoints"] = box(-np.inf, np.inf, (16,), np.float32)
        if obs == "pixels":
            spaces["pixels"] = box(0, 255, (3, 96, 96), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)

    def _observe(self, info):
        base = self.env.unwrapped
        state = np.concatenate([np.array(base.agent.position), np.array(base.block.position),
                                [base.block.angle % (2 * np.pi)]])
        out = {"expert_state": state, "success": np.array([bool(info.get("is_success", False))])}
        if self.obs_type == "state":
            out["observation"] = state.astype(np.float32)
        else:
            out["agent_pos"] = state[:2].astype(np.float32)
        if self.obs_type == "keypoints":
            out["keypoints"] = base.get_keypoints(base._block_shapes).reshape(-1).astype(np.float32)
        if self.obs_type == "pixels":
            out["pixels"] = np.ascontiguousarray(base._render().transpose(2, 0, 1))
        return out

    def render_frame(self) -> np.ndarray:
        """A (H, W, 3) uint8 frame of the scene (for evaluation videos, whatever the policy observes)."""
        return np.ascontiguousarray(self.env.unwrapped._render())

    def reset(self, **kwargs):
        _, info = self.env.reset(**kwargs)
        return self._observe(info), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(info), reward, terminated, truncated, info


class _KeepGoing(gym.Wrapper):
    """Demonstrations run to the step cap: the package terminates at the first success."""

    def step(self, action):
        obs, reward, _, truncated, info = self.env.step(action)
        return obs, reward, False, truncated, info


def make_pusht_gym(task: str, obs: str = "state", seed: int = 0, terminate_on_success: bool = False,
                   **kwargs) -> gym.Env:
    if task not in PUSHT_TASKS:
        raise ValueError(f"unknown Push-T task {task!r}; known: {', '.join(PUSHT_TASKS)}")
    import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)

    env = gym.make("gym_pusht/PushT-v0", obs_type="state", render_mode="rgb_array", max_episode_steps=None,
                   disable_env_checker=True, **kwargs)
    env = PushTObservations(env, obs)
    if not terminate_on_success:
        env = _KeepGoing(env)
    env.reset(seed=seed)
    return env


# ---- the expert ------------------------------------------------------------------------------
# Block frame: origin at the midpoint of the bar's outer edge; bar x in [-60, 60], y in [0, 30];
# stem x in [-15, 15], y in [30, 120]; centre of gravity (0, 45), mass 1, inertia 3000.
_RECTS = ((-60.0, 0.0, 60.0, 30.0), (-15.0, 30.0, 15.0, 120.0))
_COG = np.array([0.0, 45.0])
_INERTIA = 3000.0
_OUTLINE = np.array([(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)], float)
_GOAL = np.array([256.0, 256.0, math.pi / 4])
_AGENT_R, _RHO = 15.0, 35.0
_V_TRANSIT, _V_PUSH, _ACCEL = 34.0, 20.0, 8.0


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _dist_to_t(p: np.ndarray) -> np.ndarray:
    """Distance of block-frame points (..., 2) to the T (0 inside)."""
    d = np.full(p.shape[:-1], np.inf)
    for x0, y0, x1, y1 in _RECTS:
        dx = np.maximum(np.maximum(x0 - p[..., 0], 0), p[..., 0] - x1)
        dy = np.maximum(np.maximum(y0 - p[..., 1], 0), p[..., 1] - y1)
        d = np.minimum(d, np.hypot(dx, dy))
    return d


def _edges():
    out = []
    for i in range(8):
        a, b = _OUTLINE[i], _OUTLINE[(i + 1) % 8]
        t = (b - a) / np.linalg.norm(b - a)
        out.append((a, b, np.array([t[1], -t[0]])))  # the outline runs clockwise in y-up: normal points out
    return out


def _candidates():
    """Contact points on the outer edges (block frame) with their inward normals and responses."""
    pts = []
    for a, b, n_out in _edges():
        length = np.linalg.norm(b - a)
        for s in np.arange(4.0, length - 4.0 + 1e-9, 3.0):
            p = a + (b - a) * s / length
            centre = p + _AGENT_R * n_out
            if _dist_to_t(centre) < _AGENT_R - 0.5:  # the agent would hit another part of the T
                continue
            n_in = -n_out
            r = p - _COG
            k = r[0] * n_in[1] - r[1] * n_in[0]
            den = 1 + k * k / _INERTIA
            pts.append((p, n_out, n_in / den, (k / _INERTIA) / den))
    return pts


def _nodes():
    out = []
    for i in range(8):
        _, _, n_a = _edges()[i - 1]
        _, _, n_b = _edges()[i]
        out.append(_OUTLINE[i] + 25 * (n_a + n_b))
    return np.array(out)


class _Plan:
    def __init__(self, path, end, push_dir, pose):
        self.path, self.end, self.push_dir, self.pose = path, end, push_dir, pose
        self.wp = 0


class _PushTRun:
    """One episode of the expert: a cursor, a mode and a plan."""

    def __init__(self, state):
        self.cursor = np.array(state[:2], float)
        self.vel = np.zeros(2)
        self.mode, self.plan, self.at_end = "PLAN", None, 0

    # -- geometry -------------------------------------------------------------------------------
    @staticmethod
    def error(pose):
        pos, theta = pose[:2], pose[2]
        cog = pos + _rot(theta) @ _COG
        goal_cog = _GOAL[:2] + _rot(_GOAL[2]) @ _COG
        return np.array([*(goal_cog - cog), _RHO * _wrap(_GOAL[2] - theta)])

    @staticmethod
    def to_block(pose, w):
        return _rot(pose[2]).T @ (np.asarray(w) - pose[:2])

    @staticmethod
    def to_world(pose, b):
        return pose[:2] + _rot(pose[2]) @ np.asarray(b)

    def _segment_clear(self, pose, a, b, clearance):
        n = max(2, int(np.linalg.norm(b - a) / 2) + 1)
        seg = np.linspace(a, b, n)
        return bool(_dist_to_t(np.stack([self.to_block(pose, q) for q in seg])).min() >= clearance)

    def _path(self, pose, start, goal):
        """Waypoints (world) from ``start`` to ``goal`` around the T inflated by 22 px (Dijkstra)."""
        waypoints = []
        start_b = self.to_block(pose, start)
        own = float(_dist_to_t(start_b))
        if own < 22:  # inside the inflated region: escape along the nearest outward normal first
            p, n_in = self._nearest_boundary(start_b)
            escape_b = start_b - n_in * (23 - own)
            start = self.to_world(pose, escape_b)
            waypoints.append(start)
        nodes = [start, goal] + [self.to_world(pose, v) for v in _nodes()]
        ok = [True, True] + [bool(np.all((q >= 18) & (q <= 494))) for q in nodes[2:]]
        start_clear = min(21.5, own - 0.5) if own < 22 and not waypoints else 21.5
        dist = {0: 0.0}
        prev = {}
        heap = [(0.0, 0)]
        while heap:
            d, i = heapq.heappop(heap)
            if i == 1:
                break
            if d > dist.get(i, np.inf):
                continue
            for j in range(len(nodes)):
                if j == i or not ok[j]:
                    continue
                clearance = start_clear if i == 0 else 21.5
                if not self._segment_clear(pose, nodes[i], nodes[j], clearance):
                    continue
                nd = d + float(np.linalg.norm(nodes[j] - nodes[i]))
                if nd < dist.get(j, np.inf):
                    dist[j], prev[j] = nd, i
                    heapq.heappush(heap, (nd, j))
        if 1 not in dist:
            return None, np.inf
        chain, j = [], 1
        while j != 0:
            chain.append(nodes[j])
            j = prev[j]
        return waypoints + chain[::-1], dist[1]

    # -- planning -------------------------------------------------------------------------------
    def replan(self, state):
        agent, pose = np.array(state[:2]), np.array(state[2:5])
        E = self.error(pose)
        R = _rot(pose[2])
        scored = []
        for p, n_out, dxy, dth in _CANDIDATES:
            g = np.array([*(R @ dxy), _RHO * dth])
            delta = float(np.clip(g @ E / (g @ g), 0, 120))
            if delta <= 0.05:
                continue
            pre = self.to_world(pose, p + (_AGENT_R + 8) * n_out)
            if np.any(pre < 22) or np.any(pre > 490):
                continue
            progress = np.linalg.norm(E) - np.linalg.norm(E - delta * g)
            if progress <= 0:
                continue
            scored.append((progress, p, n_out, delta, pre))
        # The path search is the costly part: only for the most promising contacts.
        scored.sort(key=lambda s: -s[0])
        best, best_rate = None, 0.0
        for progress, p, n_out, delta, pre in scored[:12]:
            path, length = self._path(pose, agent, pre)
            if path is None:
                continue
            steps = length / _V_TRANSIT + (8 + delta) / _V_PUSH + 12
            if progress / steps > best_rate:
                end = self.to_world(pose, p + _AGENT_R * n_out - delta * n_out)
                best, best_rate = _Plan(path, end, R @ (-n_out), pose.copy()), progress / steps
        if best is None:
            away = agent - (pose[:2] + R @ _COG)
            self.mode = "IDLE"
            self.plan = _Plan([agent + 10 * away / max(1e-6, np.linalg.norm(away))], None, None, pose.copy())
        else:
            self.mode, self.plan, self.at_end = "TRANSIT", best, 0

    # -- acting -----------------------------------------------------------------------------------
    def _move_cursor(self, target, vmax):
        to = target - self.cursor
        d = float(np.linalg.norm(to))
        if d <= max(float(np.linalg.norm(self.vel)), 1e-6):
            self.cursor, self.vel = target.copy(), np.zeros(2)
            return
        want = to / d * min(vmax, d)
        dv = want - self.vel
        n = float(np.linalg.norm(dv))
        if n > _ACCEL:
            dv *= _ACCEL / n
        self.vel = self.vel + dv
        self.cursor = self.cursor + self.vel

    def act(self, state) -> np.ndarray:
        agent, pose = np.array(state[:2]), np.array(state[2:5])
        E = self.error(pose)
        if abs(E[0]) < 0.3 and abs(E[1]) < 0.3 and abs(E[2]) < _RHO * math.radians(0.3):
            return self.cursor.copy()  # in place: hold still
        for _ in range(3):
            if self.mode == "PLAN":
                self.replan(state)
            plan = self.plan
            if self.mode == "IDLE":
                self._move_cursor(plan.path[0], _V_TRANSIT)
                self.mode = "PLAN"
                return self.cursor.copy()
            moved = (np.linalg.norm(pose[:2] - plan.pose[:2]) > 1.0
                     or abs(_wrap(pose[2] - plan.pose[2])) > 0.01)
            if self.mode == "TRANSIT":
                if moved:
                    self.mode = "PLAN"
                    continue
                while plan.wp < len(plan.path) - 1 and np.linalg.norm(agent - plan.path[plan.wp]) < 35:
                    plan.wp += 1
                if plan.wp == len(plan.path) - 1 and np.linalg.norm(agent - plan.path[-1]) < 18:
                    self.mode = "PUSH"
                    continue
                self._move_cursor(plan.path[plan.wp], _V_TRANSIT)
                return self.cursor.copy()
            if self.mode == "PUSH":
                agent_b = self.to_block(pose, agent)
                if _dist_to_t(agent_b) < _AGENT_R + 0.5:
                    # The actual contact: the nearest boundary point; does pushing there still help?
                    contact = self._nearest_boundary(agent_b)
                    if contact is not None:
                        p, n_in = contact
                        r = p - _COG
                        k = r[0] * n_in[1] - r[1] * n_in[0]
                        den = 1 + k * k / _INERTIA
                        g = np.array([*(_rot(pose[2]) @ (n_in / den)), _RHO * (k / _INERTIA) / den])
                        if g @ E < 0:
                            self.mode = "PLAN"
                            continue
                remaining = float(np.linalg.norm(plan.end - self.cursor))
                if np.linalg.norm(agent - plan.end) < 1.5 or self.at_end >= 3:
                    self.mode = "PLAN"
                    continue
                if remaining < 1e-6:
                    self.at_end += 1
                    return self.cursor.copy()
                step = float(np.clip(0.8 * remaining, 1, 20))
                self.cursor = self.cursor + (plan.end - self.cursor) * min(1.0, step / remaining)
                self.vel = np.zeros(2)
                return self.cursor.copy()
        return self.cursor.copy()

    @staticmethod
    def _nearest_boundary(q):
        best, best_d = None, np.inf
        for a, b, n_out in _edges():
            t = np.clip((q - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
            p = a + t * (b - a)
            d = np.linalg.norm(q - p)
            if d < best_d:
                best, best_d = (p, -n_out), d
        return best


_CANDIDATES = _candidates()


class PushTExpert(TensorDictModuleBase):
    """The scripted Push-T expert over any batch of envs, as a TorchRL actor.

    Reads ``"expert_state"`` (agent xy, block xy, block angle) and ``"is_init"``, writes
    ``"action"`` (the point the agent is driven to). One plan per env row, restarted at resets.
    """

    in_keys = ["expert_state", "is_init"]
    out_keys = ["action"]

    def __init__(self, task: str = "push-t"):
        super().__init__()
        self._runs: dict = {}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("expert_state")
        flat = state.reshape(-1, state.shape[-1]).double().cpu().numpy()
        init = tensordict.get("is_init", None)
        init = torch.ones(flat.shape[0], dtype=torch.bool) if init is None else init.reshape(-1).cpu()
        actions = []
        for i, row in enumerate(flat):
            if bool(init[i]) or i not in self._runs:
                self._runs[i] = _PushTRun(row)
            actions.append(np.clip(self._runs[i].act(row), 0, 512))
        action = torch.as_tensor(np.stack(actions), dtype=torch.float32, device=state.device)
        tensordict.set("action", action.reshape(*state.shape[:-1], 2))
        return tensordict
