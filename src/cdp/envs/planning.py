"""Motion-planning experts for the ManiSkill3 tasks, as TorchRL actors.

ManiSkill's own solutions (``mani_skill.examples.motionplanning``) drive an env in a loop;
a collector needs an actor that gives one action per step. Here each task is a short
*script*, a generator per env that reads the current ``"expert_state"`` and yields joint
targets: every motion segment is planned with mplib from the arm's measured joints at the
segment's start (so small tracking errors do not add up), then played one waypoint per step.

Two-arm tasks plan with one ``mplib.Planner`` per arm, each told its arm's base pose; both
arms' segments start together, and the shorter path holds its last waypoint until the longer
one ends. What made the two-arm expert reliable (see ``../shared/experts/robofactory.md``):
the gripper ramps over 20 steps instead of snapping, and each top-down grasp closes along
the object's horizontal axis closest to the TCP's current y-axis, so the wrist never turns
by more than 90 degrees (with a fixed closing direction 12 of 20 screw plans failed).

``expert_state`` layout (all ManiSkill tasks here): per arm qpos (9), TCP pose (7), base
pose (7); then the task's object poses (7 each, position then quaternion wxyz), then its
goal position (3) if it has one.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["ArmPlanner", "PlanningExpert", "ExpertFailure", "top_down_grasp", "ARM_STATE"]

ARM_STATE = 9 + 7 + 7
OPEN, CLOSED = 1.0, -1.0


class ExpertFailure(RuntimeError):
    """A segment could not be planned; the expert then holds still for the rest of the episode."""


def _quat_to_mat(q) -> np.ndarray:
    from transforms3d.quaternions import quat2mat

    return quat2mat(np.asarray(q, dtype=np.float64))


def _mat_to_quat(m) -> np.ndarray:
    from transforms3d.quaternions import mat2quat

    return mat2quat(m)


def top_down_grasp(center, object_quat, tcp_quat, axes=(0, 1)) -> np.ndarray:
    """A (7,) TCP pose that grasps from above, closing along one of the object's ``axes``.

    Of the object's horizontal axes, the one closest (up to sign) to the TCP's current
    y-axis (the Panda's closing direction) is chosen, so the wrist turns as little as possible.
    """
    R, tcp_y = _quat_to_mat(object_quat), _quat_to_mat(np.asarray(tcp_quat)[-4:])[:, 1]
    approach = np.array([0.0, 0.0, -1.0])
    best = None
    for a in axes:
        c = R[:, a].copy()
        c[2] = 0
        c /= np.linalg.norm(c)
        c = c if c @ tcp_y >= 0 else -c
        if best is None or c @ tcp_y > best @ tcp_y:
            best = c
    ortho = np.cross(best, approach)
    return np.concatenate([np.asarray(center, dtype=np.float64), _mat_to_quat(np.stack([ortho, best, approach], 1))])


def shifted(pose, dxyz) -> np.ndarray:
    """``pose`` moved by ``dxyz`` in the world frame, same orientation."""
    out = np.array(pose, dtype=np.float64)
    out[:3] += dxyz
    return out


class ArmPlanner:
    """mplib's planner for one Panda whose base is at ``base_pose`` (7,), TCP as the move group."""

    def __init__(self, base_pose, time_step: float = 0.05, speed: float = 0.9):
        import mplib
        from mani_skill.agents.robots.panda import Panda

        urdf = Panda.urdf_path
        self.planner = mplib.Planner(urdf=urdf, srdf=urdf.replace(".urdf", ".srdf"), move_group="panda_hand_tcp")
        self.planner.set_base_pose(np.asarray(base_pose, dtype=np.float64))
        self.planner.joint_vel_limits = np.asarray(self.planner.joint_vel_limits) * speed
        self.planner.joint_acc_limits = np.asarray(self.planner.joint_acc_limits) * speed
        self.time_step = time_step

    def plan(self, qpos, target) -> np.ndarray:
        """Joint positions (T, 7) from ``qpos`` (9,) to the TCP pose ``target`` (7,), world frame.

        A screw motion first (straight in task space, what the scripts want); RRT-Connect if
        the screw path leaves the joint limits or collides.
        """
        qpos = np.asarray(qpos, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        for _ in range(2):
            result = self.planner.plan_screw(target, qpos, time_step=self.time_step)
            if result["status"] == "Success":
                return result["position"]
        result = self.planner.plan_qpos_to_pose(target, qpos, time_step=self.time_step, wrt_world=True)
        if result["status"] == "Success":
            return result["position"]
        raise ExpertFailure(f"no plan to {np.round(target, 3).tolist()}: {result['status']}")


class _ArmView:
    """One arm's slice of ``expert_state``."""

    def __init__(self, state: np.ndarray, i: int):
        s = state[i * ARM_STATE:(i + 1) * ARM_STATE]
        self.qpos, self.tcp, self.base = s[:9], s[9:16], s[16:23]


class Script:
    """The helpers a task script uses: move arms, ramp grippers, hold; one generator per episode."""

    def __init__(self, planners, state: np.ndarray):
        self.planners = planners
        self.state = state  # the env's current expert_state row, updated by the expert every step
        self.n_arms = len(planners)
        self.target = [self.arm(i).qpos[:7].copy() for i in range(self.n_arms)]
        self.grip = [OPEN] * self.n_arms

    def read(self) -> np.ndarray:
        return self.state

    def arm(self, i: int) -> _ArmView:
        return _ArmView(self.read(), i)

    def objects(self, n: int) -> list[np.ndarray]:
        """The first ``n`` object poses after the arms' block."""
        s = self.read()[self.n_arms * ARM_STATE:]
        return [s[7 * k:7 * k + 7] for k in range(n)]

    def tail(self, n: int) -> np.ndarray:
        return self.read()[-n:]

    def action(self) -> np.ndarray:
        return np.concatenate([np.append(t, g) for t, g in zip(self.target, self.grip)])

    def move(self, *targets):
        """Each arm to its TCP pose (None: stays), all starting now; yields actions until all arrive."""
        paths = []
        for i, target in enumerate(targets):
            if target is None:
                paths.append(self.target[i][None])
            else:
                paths.append(self.planners[i].plan(self.arm(i).qpos, target))
        for t in range(max(len(p) for p in paths)):
            self.target = [p[min(t, len(p) - 1)] for p in paths]
            yield self.action()

    def gripper(self, *states, steps: int = 20):
        """Ramps each arm's gripper (None: unchanged) to its state over ``steps`` steps of 0.1."""
        start = list(self.grip)
        goal = [g if s is None else s for g, s in zip(start, states)]
        for k in range(1, steps + 1):
            self.grip = [a + (b - a) * k / steps for a, b in zip(start, goal)]
            yield self.action()

    def hold(self, steps: int):
        for _ in range(steps):
            yield self.action()


class PlanningExpert(TensorDictModuleBase):
    """A scripted motion-planning expert over any batch of envs, as a TorchRL actor.

    Each env row runs its own script (a generator, restarted where ``"is_init"`` is set) that
    reads ``"expert_state"`` and writes ``"action"``. A segment that cannot be planned ends
    the script: the arms then hold still, so the episode simply fails.

    Args:
        script: ``script(s: Script)`` yielding actions; ``s`` gives the arms and objects.
        bases: each arm's base pose (7,), world frame.
    """

    in_keys = ["expert_state", "is_init"]
    out_keys = ["action"]

    def __init__(self, script, bases):
        super().__init__()
        self.script = script
        self.planners = [ArmPlanner(b) for b in bases]
        self._runs: dict = {}
        self.failures = 0


    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("expert_state")
        flat = state.reshape(-1, state.shape[-1]).double().cpu().numpy()
        init = tensordict.get("is_init", None)
        init = (torch.ones(flat.shape[0], dtype=torch.bool) if init is None
                else init.reshape(-1).cpu())
        actions = []
        for i in range(flat.shape[0]):
            if bool(init[i]) or i not in self._runs:
                s = Script(self.planners, flat[i])
                self._runs[i] = (s, self.script(s))
            s, gen = self._runs[i]
            s.state = flat[i]
            try:
                actions.append(next(gen))
            except StopIteration:
                actions.append(s.action())
            except ExpertFailure:
                self.failures += 1
                self._runs[i] = (s, iter(()))
                actions.append(s.action())
        action = torch.as_tensor(np.stack(actions), dtype=torch.float32, device=state.device)
        tensordict.set("action", action.reshape(*state.shape[:-1], action.shape[-1]))
        return tensordict
