"""RoboFactory's two-arm tasks, Lift Barrier and Place Food, rebuilt from ManiSkill3 primitives.

RoboFactory (MIT) defines ``LiftBarrier-rf`` and ``PlaceFood-rf`` as ManiSkill3 envs whose
meshes are downloaded at run time, which our machines cannot do. These rebuilds keep its
layout (two Pandas facing each other across the table, joint-position control at 20 Hz),
its randomisation ranges where a primitive allows and its success rules; the differences
are listed in the README ("RoboFactory rebuilds").

Both arms are one agent here: the action is ``[arm 0 (y = -0.75): 7 joint targets, gripper;
arm 1 (y = +0.75): 7 joint targets, gripper]``, 16 numbers, gripper in [-1 (closed), 1].

Importing this module registers ``LiftBarrier-cdp-v1`` and ``PlaceFood-cdp-v1`` with
ManiSkill (it needs a Vulkan device: :mod:`cdp.envs.vulkan`).
"""
from __future__ import annotations

import numpy as np
import torch

from .vulkan import import_sapien

sapien = import_sapien()

from mani_skill.envs.sapien_env import BaseEnv  # noqa: E402
from mani_skill.sensors.camera import CameraConfig  # noqa: E402
from mani_skill.utils import sapien_utils  # noqa: E402
from mani_skill.utils.building import actors  # noqa: E402
from mani_skill.utils.registration import register_env  # noqa: E402
from mani_skill.utils.scene_builder.table import TableSceneBuilder  # noqa: E402
from mani_skill.utils.structs.pose import Pose  # noqa: E402

__all__ = ["LiftBarrierEnv", "PlaceFoodEnv", "ARM_BASES"]

# The two arms' bases (TableSceneBuilder's two-Panda layout): position, yaw.
ARM_BASES = ((np.array([0.0, -0.75, 0.0]), np.pi / 2), (np.array([0.0, 0.75, 0.0]), -np.pi / 2))


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) quaternions of rotations about world z."""
    return torch.stack([torch.cos(yaw / 2), 0 * yaw, 0 * yaw, torch.sin(yaw / 2)], dim=-1)


class _TwoArmTableEnv(BaseEnv):
    """Two Pandas facing each other across ManiSkill's table; one camera over the workspace."""

    SUPPORTED_ROBOTS = [("panda", "panda")]
    # RoboFactory's objects are cut to this box (world frame) for point clouds.
    workspace = ((-0.4, -0.55, 0.005), (0.4, 0.55, 0.6))

    def __init__(self, *args, robot_uids=("panda", "panda"), robot_init_qpos_noise=0.02, **kwargs):
        self.robot_init_qpos_noise = robot_init_qpos_noise
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self):
        # In front of the table, between the arms, looking down at the shared workspace.
        pose = sapien_utils.look_at(eye=[0.55, 0.0, 0.55], target=[-0.05, 0.0, 0.05])
        return [CameraConfig("base_camera", pose, 64, 64, np.deg2rad(75), 0.01, 10)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.9, 0.6, 0.7], target=[0.0, 0.0, 0.1])
        return CameraConfig("render_camera", pose, 256, 256, 1.0, 0.01, 10)

    def _load_agent(self, options: dict):
        super()._load_agent(options, [sapien.Pose(p=[0, -0.75, 0]), sapien.Pose(p=[0, 0.75, 0])])

    def _load_table(self):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()

    @property
    def arms(self):
        return self.agent.agents

    def arm_state(self) -> torch.Tensor:
        """Per arm: qpos (9), TCP pose (7, quaternion wxyz), base pose (7): (N, 46)."""
        parts = []
        for arm in self.arms:
            parts += [arm.robot.get_qpos(), arm.tcp.pose.raw_pose, arm.robot.pose.raw_pose]
        return torch.cat(parts, dim=-1)

    def _get_obs_extra(self, info: dict):
        obs = {f"tcp_pose_{i}": arm.tcp.pose.raw_pose for i, arm in enumerate(self.arms)}
        if "state" in self.obs_mode:
            obs.update(self._object_state())
        return obs

    def expert_state(self) -> torch.Tensor:
        return torch.cat([self.arm_state(), *self._object_state().values()], dim=-1)

    def compute_dense_reward(self, obs, action, info):
        return info["success"].float()

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info)


@register_env("LiftBarrier-cdp-v1", max_episode_steps=250)
class LiftBarrierEnv(_TwoArmTableEnv):
    """Both arms grasp a long bar at its two ends and lift it together.

    **Randomisation**: the bar's centre x in +-0.1 m, y in +-0.025 m, yaw in +-10 degrees.
    **Success**: the bar's centre is higher than 0.15 m and both arms are grasping it.
    Expert-state objects: the bar's pose (7).
    """

    half_size = (0.02, 0.30, 0.02)  # long axis along world y, between the arms
    grasp_offset = 0.22  # the grasp points, along the bar from its centre

    def _load_scene(self, options: dict):
        self._load_table()
        builder = self.scene.create_actor_builder()
        builder.add_box_collision(half_size=self.half_size, density=200,
                                  material=sapien.pysapien.physx.PhysxMaterial(0.3, 0.3, 0.0))
        builder.add_box_visual(half_size=self.half_size,
                               material=sapien.render.RenderMaterial(base_color=[0.85, 0.55, 0.1, 1]))
        builder.initial_pose = sapien.Pose(p=[0, 0, self.half_size[2]])
        self.barrier = builder.build(name="barrier")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            xyz = torch.zeros((b, 3))
            xyz[:, 0] = (torch.rand(b) * 2 - 1) * 0.1
            xyz[:, 1] = (torch.rand(b) * 2 - 1) * 0.025
            xyz[:, 2] = self.half_size[2]
            yaw = (torch.rand(b) * 2 - 1) * np.deg2rad(10)
            self.barrier.set_pose(Pose.create_from_pq(p=xyz, q=_yaw_quat(yaw)))

    def _object_state(self) -> dict:
        return {"barrier_pose": self.barrier.pose.raw_pose}

    def evaluate(self):
        lifted = self.barrier.pose.p[:, 2] > 0.15
        grasped = [arm.is_grasping(self.barrier) for arm in self.arms]
        return {"lifted": lifted, "grasped_0": grasped[0], "grasped_1": grasped[1],
                "success": lifted & grasped[0] & grasped[1]}


@register_env("PlaceFood-cdp-v1", max_episode_steps=300)
class PlaceFoodEnv(_TwoArmTableEnv):
    """Arm 1 takes the lid off a pot; arm 0 puts the food in it.

    **Layout**: a fixed hollow pot (0.16 m square, 0.08 m walls) at x in [-0.15, 0.15], y = 0,
    covered by a lid with a handle; the food (a 4 x 7 x 3 cm box) 0.22 m toward arm 0.
    **Success**: the food is below 0.1 m, within 0.1 m of the pot's centre in xy, and arm 0
    has let go of it. Expert-state objects: pot, lid and food poses (7 each).
    """

    pot_half = 0.08
    wall = 0.005
    pot_height = 0.08
    food_half = (0.02, 0.035, 0.015)
    lid_half = (0.09, 0.09, 0.005)
    handle_half = (0.015, 0.04, 0.015)

    def _load_scene(self, options: dict):
        self._load_table()
        pot = self.scene.create_actor_builder()
        grey = sapien.render.RenderMaterial(base_color=[0.5, 0.5, 0.55, 1])
        h, w, H = self.pot_half, self.wall, self.pot_height
        for pose, half in [((0, 0, w), (h, h, w)),  # floor
                           ((h - w, 0, H / 2), (w, h, H / 2)), ((-h + w, 0, H / 2), (w, h, H / 2)),
                           ((0, h - w, H / 2), (h, w, H / 2)), ((0, -h + w, H / 2), (h, w, H / 2))]:
            pot.add_box_collision(sapien.Pose(p=pose), half_size=half)
            pot.add_box_visual(sapien.Pose(p=pose), half_size=half, material=grey)
        pot.initial_pose = sapien.Pose(p=[0, 0, 0])
        self.pot = pot.build_kinematic(name="pot")

        lid = self.scene.create_actor_builder()
        blue = sapien.render.RenderMaterial(base_color=[0.2, 0.35, 0.8, 1])
        handle_z = self.lid_half[2] + self.handle_half[2]
        lid.add_box_collision(half_size=self.lid_half, density=200)
        lid.add_box_visual(half_size=self.lid_half, material=blue)
        lid.add_box_collision(sapien.Pose(p=[0, 0, handle_z]), half_size=self.handle_half, density=200)
        lid.add_box_visual(sapien.Pose(p=[0, 0, handle_z]), half_size=self.handle_half, material=blue)
        lid.initial_pose = sapien.Pose(p=[0, 0, H + self.lid_half[2]])
        self.lid = lid.build(name="lid")

        self.food = actors.build_box(self.scene, half_sizes=list(self.food_half), color=[0.75, 0.2, 0.15, 1],
                                     name="food", initial_pose=sapien.Pose(p=[0, -0.22, self.food_half[2]]))

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            pot = torch.zeros((b, 3))
            pot[:, 0] = -0.15 + torch.rand(b) * 0.3
            one = _yaw_quat(torch.zeros(b))
            self.pot.set_pose(Pose.create_from_pq(p=pot, q=one))
            lid = pot.clone()
            lid[:, 2] = self.pot_height + self.lid_half[2]
            self.lid.set_pose(Pose.create_from_pq(p=lid, q=one))
            food = pot.clone()
            food[:, 1] = -0.22
            food[:, 2] = self.food_half[2]
            self.food.set_pose(Pose.create_from_pq(p=food, q=one))

    def _object_state(self) -> dict:
        return {"pot_pose": self.pot.pose.raw_pose, "lid_pose": self.lid.pose.raw_pose,
                "food_pose": self.food.pose.raw_pose}

    def evaluate(self):
        food, pot = self.food.pose.p, self.pot.pose.p
        low = food[:, 2] < 0.1
        inside = torch.linalg.norm(food[:, :2] - pot[:, :2], dim=-1) < 0.1
        released = ~self.arms[0].is_grasping(self.food)
        return {"food_low": low, "food_in_pot": inside, "released": released,
                "success": low & inside & released}


# ---- the two-arm experts' scripts (cdp.envs.planning runs them) -------------------------------
def lift_barrier_script(s):
    """Both arms: 10 cm above the bar's grasp points, down, close, lift 20 cm together."""
    from .planning import CLOSED, _quat_to_mat, shifted, top_down_grasp

    bar = s.objects(1)[0]
    along = _quat_to_mat(bar[3:])[:, 1] * LiftBarrierEnv.grasp_offset
    ends = sorted([bar[:3] - along, bar[:3] + along], key=lambda p: p[1])  # arm 0 sits at -y
    grasps = [top_down_grasp(ends[i], bar[3:], s.arm(i).tcp, axes=(0,)) for i in range(2)]
    yield from s.move(*(shifted(g, [0, 0, 0.1]) for g in grasps))
    yield from s.move(*grasps)
    yield from s.gripper(CLOSED, CLOSED)
    yield from s.move(*(shifted(g, [0, 0, 0.2]) for g in grasps))
    yield from s.hold(10)


def place_food_script(s):
    """Arm 1 lifts the lid off and away; arm 0 picks the food, puts it over the pot, lets go."""
    from .planning import CLOSED, OPEN, shifted, top_down_grasp

    pot, lid, food = s.objects(3)
    env = PlaceFoodEnv
    handle = lid[:3] + [0, 0, env.lid_half[2] + env.handle_half[2]]
    take = top_down_grasp(handle, lid[3:], s.arm(1).tcp, axes=(0,))
    pick = top_down_grasp(food[:3], food[3:], s.arm(0).tcp, axes=(0,))
    yield from s.move(shifted(pick, [0, 0, 0.1]), shifted(take, [0, 0, 0.1]))
    yield from s.move(pick, take)
    yield from s.gripper(CLOSED, CLOSED)
    yield from s.move(shifted(pick, [0, 0, 0.2]), shifted(take, [0, 0, 0.25]))
    yield from s.move(None, shifted(take, [0, 0.2, 0.25]))
    above = np.concatenate([pot[:3] + [0, 0, 0.2], pick[3:]])
    yield from s.move(above, None)
    yield from s.gripper(OPEN, None, steps=10)
    yield from s.move(shifted(above, [0, 0, 0.1]), None)
    yield from s.hold(10)
