"""The 7-DOF reacher in 3-D (PETS reacher3d; SPEC task table; thesis 4.5.4).

A 7-joint arm (gymnasium's Pusher arm, made PETS's ``reacher3d`` arm, see
:func:`mbexplore.tasks.mujoco_envs.build_reacher_model`) reaches for a goal
drawn anew every episode. State (17): 7 joint angles, the 3-D goal, 7 joint
velocities; 7 torques in [-20, 20]; reward ``-||goal - ee||^2 - 0.01 ||a||^2``;
no termination; 150 steps.

The planner needs the end effector as a function of the predicted joint
angles: :func:`end_effector` is the arm's forward kinematics in torch, built
from the same constants as the MuJoCo model (a test checks it against
MuJoCo's site position). The thesis's model input is the raw state and its
``no_delta_list`` is ``[0]`` (the first joint angle's target is its next value).

The thesis's code (PETS's ``get_EE_pos``, in its environment and its planner
alike) rebuilt each frame after a hinge from a cross product that comes out
negated when the hinge's sine is positive: within the joint limits (elbow and
wrist flex both in [-2.3, 0]) it equals this kinematics; past the elbow's
soft limit of 0 it bends the wrist the other way. Both our environment and
our planner use the exact kinematics, so they agree with each other and with
the simulated arm everywhere.
"""

from __future__ import annotations

import torch

from mbexplore.tasks.base import Task, no_termination
from mbexplore.tasks.mujoco_support import (
    INSTALL_HINT,
    load_mujoco_env_state,
    mujoco_available,
    mujoco_envs,
    save_mujoco_env_state,
)

JOINT_NAMES = (
    "r_shoulder_pan_joint", "r_shoulder_lift_joint", "r_upper_arm_roll_joint", "r_elbow_flex_joint",
    "r_forearm_roll_joint", "r_wrist_flex_joint", "r_wrist_roll_joint",
)
# The body each joint sits in (Pusher asset names), root first.
LINK_NAMES = (
    "r_shoulder_pan_link", "r_shoulder_lift_link", "r_upper_arm_roll_link", "r_elbow_flex_link",
    "r_forearm_roll_link", "r_wrist_flex_link", "r_wrist_roll_link",
)
SHOULDER_POS = (0.0, -0.188, 0.0)
"""World position of the first joint (PETS reacher3d)."""
# Each joint: its position in the frame of the joint before it (at zero
# angles all frames are aligned with the world), and its axis in its own frame.
JOINT_OFFSETS = ((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.4, 0.0, 0.0),
                 (0.0, 0.0, 0.0), (0.321, 0.0, 0.0), (0.0, 0.0, 0.0))
JOINT_AXES = ("z", "y", "x", "y", "x", "y", "x")
EE_OFFSET = (0.16828, 0.0, 0.0)
"""End-effector site in the last joint's frame: PETS's fingertip point."""
JOINT_RANGES = ((-2.2854, 1.714602), (-0.5236, 1.3963), (-3.9, 0.8), (-2.3213, 0.0),
                (None, None), (-2.094, 0.0), (None, None))
"""PETS reacher3d's joint limits; (None, None) for an unlimited joint."""
JOINT_DAMPING = (10.0, 10.0, 0.1, 1.0, 0.1, 0.1, 0.1)
MAX_TORQUE = 20.0
GOAL_MEAN = (0.0, 0.25, 0.0)
GOAL_STD = 0.1
"""The goal of an episode is ``GOAL_MEAN + N(0, GOAL_STD^2 I)`` (PETS reacher3d)."""
CTRL_COST = 0.01


def _rotate(axis: str, cos, sin, x, y, z):
    """A vector ``(x, y, z)`` rotated about a coordinate axis by the angle of ``cos``/``sin``.

    Components are (N,) tensors or Python floats (the constant end-effector
    offset before the first rotation).
    """
    if axis == "x":
        return x, cos * y - sin * z, sin * y + cos * z
    if axis == "y":
        return cos * x + sin * z, y, cos * z - sin * x
    return cos * x - sin * y, sin * x + cos * y, z


def end_effector(joint_angles: torch.Tensor) -> torch.Tensor:
    """Forward kinematics of the arm: joint angles (N, 7) -> end-effector position (N, 3).

    With ``R_i`` the rotation of joint ``i`` about its axis and ``o_i`` its
    offset in the frame before it, the end effector is
    ``shoulder + o_0 + R_0 (o_1 + R_1 (o_2 + ... + R_6 ee))``: evaluated from the
    hand inwards, each joint rotates one 3-vector per row about a coordinate
    axis (two components change), so the whole chain is ~60 elementwise ops on
    (N,) columns. (Chaining 3 x 3 frame matrices, as the forward walk would,
    costs 15x more at the planner's 5,000 rows: stacking each rotation matrix
    and each batched 3 x 3 matmul is a separate small kernel.)
    """
    assert joint_angles.ndim == 2 and joint_angles.shape[1] == 7
    angles = joint_angles.t().contiguous()  # (7, N): each joint's angles contiguous
    cos, sin = torch.cos(angles), torch.sin(angles)
    x, y, z = EE_OFFSET
    for i in reversed(range(7)):
        x, y, z = _rotate(JOINT_AXES[i], cos[i], sin[i], x, y, z)
        ox, oy, oz = JOINT_OFFSETS[i]
        x, y, z = x + ox, y + oy, z + oz
    sx, sy, sz = SHOULDER_POS
    return torch.stack([x + sx, y + sy, z + sz], dim=-1)


def reacher_reward(action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``-||goal - ee(angles)||^2 - 0.01 ||a||^2``: (N, 7), (N, 17) -> (N, 1)."""
    assert next_obs.ndim == 2 and action.ndim == 2
    goal = next_obs[:, 7:10]
    distance = (goal - end_effector(next_obs[:, :7])).square().sum(dim=-1, keepdim=True)
    return -distance - CTRL_COST * action.square().sum(dim=-1, keepdim=True)


def make_reacher_env(max_episode_steps: int = 150, **env_kwargs):
    """The reacher environment with its time limit (needs MuJoCo); ``env_kwargs`` such as ``render_mode``."""
    import gymnasium as gym

    envs = mujoco_envs("reacher")
    return gym.wrappers.TimeLimit(envs.Reacher3DEnv(**env_kwargs), max_episode_steps=max_episode_steps)


def reacher_task(trial_length: int = 150) -> Task:
    needs = "" if mujoco_available() else f" (needs: {INSTALL_HINT})"
    return Task(
        name="reacher",
        make_env=lambda: make_reacher_env(trial_length),
        reward_fn=reacher_reward,
        termination_fn=no_termination,
        obs_dim=17,
        action_dim=7,
        no_delta_dims=(0,),
        description="7-DOF arm reaching a random 3-D goal (PETS reacher3d): 17-dim state, 7 torques, "
        "reward -||goal - ee||^2 - 0.01 ||a||^2" + needs,
        save_env_state=save_mujoco_env_state,
        load_env_state=load_mujoco_env_state,
    )
