"""Walker2d (SPEC task table; thesis 4.5.3), on gymnasium's Walker2d-v5 model.

Observation (17): gymnasium's Walker2d observation, ``[height, torso angle,
6 joint angles, 9 velocities clipped to +-10]`` (obs[8] is the forward
velocity). Reward ``obs[8] + 1 - 0.001 ||a||^2``; terminated when the height
leaves (0.8, 2.0) or the angle leaves (-1, 1) (the thesis's mbrl-lib
``walker2d`` reward and termination functions). The thesis's
``no_delta_list`` is ``[0]``: the model predicts the next height itself.

Transfer task (thesis 5.5): ``backwards``, ``-obs[8] + 1 - 0.001 ||a||^2``.
"""

from __future__ import annotations

from functools import partial

import numpy as np
import torch

from mbexplore.tasks.base import Task
from mbexplore.tasks.mujoco_support import (
    INSTALL_HINT,
    load_mujoco_env_state,
    mujoco_available,
    mujoco_envs,
    save_mujoco_env_state,
)

HEIGHT_RANGE = (0.8, 2.0)
ANGLE_LIMIT = 1.0
CTRL_COST = 0.001
VARIANT_DIRECTIONS = {"backwards": -1.0}
"""Reward variants: the sign of the forward-velocity term."""


def unhealthy(height: float, angle: float) -> bool:
    """The environment's termination, in float32 like :func:`walker2d_termination` on float32 states."""
    h, a = np.float32(height), np.float32(angle)
    lo, hi, lim = np.float32(HEIGHT_RANGE[0]), np.float32(HEIGHT_RANGE[1]), np.float32(ANGLE_LIMIT)
    return not (lo < h < hi and -lim < a < lim)


def walker2d_termination(action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Height outside (0.8, 2.0) or angle outside (-1, 1): (N, 17) -> (N, 1) bool."""
    assert next_obs.ndim == 2
    height, angle = next_obs[:, 0], next_obs[:, 1]
    healthy = (height > HEIGHT_RANGE[0]) & (height < HEIGHT_RANGE[1]) & (angle > -ANGLE_LIMIT) & (angle < ANGLE_LIMIT)
    return (~healthy).unsqueeze(-1)


def walker2d_reward(action: torch.Tensor, next_obs: torch.Tensor, direction: float = 1.0) -> torch.Tensor:
    """``direction * obs[8] + 1 - 0.001 ||a||^2``: (N, 6), (N, 17) -> (N, 1)."""
    assert next_obs.ndim == 2 and action.ndim == 2
    ctrl = CTRL_COST * action.square().sum(dim=-1, keepdim=True)
    return direction * next_obs[:, 8:9] + 1.0 - ctrl


def make_walker2d_env(max_episode_steps: int = 1000, direction: float = 1.0, **env_kwargs):
    """The walker2d environment with its time limit (needs MuJoCo)."""
    import gymnasium as gym

    envs = mujoco_envs("walker2d")
    return gym.wrappers.TimeLimit(envs.SpecWalker2dEnv(direction=direction, **env_kwargs), max_episode_steps)


def walker2d_task(trial_length: int = 1000) -> Task:
    needs = "" if mujoco_available() else f" (needs: {INSTALL_HINT})"
    return Task(
        name="walker2d",
        make_env=lambda: make_walker2d_env(trial_length),
        reward_fn=walker2d_reward,
        termination_fn=walker2d_termination,
        obs_dim=17,
        action_dim=6,
        no_delta_dims=(0,),
        reward_variants={name: partial(walker2d_reward, direction=d) for name, d in VARIANT_DIRECTIONS.items()},
        description="Walker2d-v5 (gymnasium obs, 17), 6 torques, reward obs[8] + 1 - 0.001 ||a||^2, "
        "ends when fallen" + needs,
        save_env_state=save_mujoco_env_state,
        load_env_state=load_mujoco_env_state,
        make_variant_env=lambda variant: make_walker2d_env(trial_length, VARIANT_DIRECTIONS[variant]),
    )
