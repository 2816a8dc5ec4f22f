"""HalfCheetah, the PETS version (SPEC task table; thesis 4.5.2), on gymnasium's HalfCheetah-v5 model.

Observation (18): ``[v, qpos[1:] (8), qvel (9)]``, ``v`` the root's forward
velocity over the last control step (obs[2] is the root's pitch angle).
Reward ``obs[0] - 0.1 ||a||^2``, no termination, 1000 steps. The model input
drops obs[0] and replaces the angle obs[2] by its sine and cosine; the model's
target for obs[0] is its next value, not a delta (thesis ``no_delta_list: [0]``).

Transfer tasks (thesis 5.5): velocity tracking at a target speed ``v_d``,
``10 exp(-0.3 |obs[0] - v_d|) - 0.1 ||a||^2``, as reward variants
``velocity_<v_d>`` for any number (``velocity_2``, ``velocity_4`` and
``velocity_8`` are the thesis's and are listed).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping
from functools import partial

import torch

from mbexplore.tasks.base import ObsFeatureBlocks, RewardFn, Task, no_termination
from mbexplore.tasks.mujoco_support import (
    INSTALL_HINT,
    load_mujoco_env_state,
    mujoco_available,
    mujoco_envs,
    save_mujoco_env_state,
)

CTRL_COST = 0.1
THESIS_TARGET_VELOCITIES = (2.0, 4.0, 8.0)
VELOCITY_VARIANT_PATTERN = "velocity_<v>"
_VELOCITY = re.compile(r"^velocity_([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)$")


def halfcheetah_feature_blocks(obs: torch.Tensor) -> list[torch.Tensor]:
    """Drop obs[0], replace the angle obs[2] by sin, cos: (N, 18) -> blocks of 1, 1, 1 and 15 columns."""
    angle = obs[..., 2:3]
    return [obs[..., 1:2], torch.sin(angle), torch.cos(angle), obs[..., 3:]]


halfcheetah_obs_to_model_input = ObsFeatureBlocks(halfcheetah_feature_blocks)
"""(N, 18) -> (N, 18): :func:`halfcheetah_feature_blocks` side by side."""


def halfcheetah_reward(action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``obs[0] - 0.1 ||a||^2``: (N, 6), (N, 18) -> (N, 1)."""
    assert next_obs.ndim == 2 and action.ndim == 2
    return next_obs[:, 0:1] - CTRL_COST * action.square().sum(dim=-1, keepdim=True)


def velocity_tracking_reward(action: torch.Tensor, next_obs: torch.Tensor, target: float) -> torch.Tensor:
    """``10 exp(-0.3 |obs[0] - v_d|) - 0.1 ||a||^2`` (thesis 5.5): (N, 6), (N, 18) -> (N, 1)."""
    assert next_obs.ndim == 2 and action.ndim == 2
    tracking = 10.0 * torch.exp(-0.3 * (next_obs[:, 0:1] - target).abs())
    return tracking - CTRL_COST * action.square().sum(dim=-1, keepdim=True)


def parse_velocity_variant(name: str) -> float | None:
    """The target speed of a ``velocity_<v>`` variant name, or None for another name."""
    match = _VELOCITY.match(name)
    if match is None:
        return None
    value = float(match.group(1))
    return value if math.isfinite(value) else None


class VelocityVariants(Mapping[str, RewardFn]):
    """The velocity-tracking rewards by name: any ``velocity_<v>``; iterates the thesis's three."""

    patterns = (VELOCITY_VARIANT_PATTERN,)

    def __getitem__(self, name: str) -> RewardFn:
        target = parse_velocity_variant(name) if isinstance(name, str) else None
        if target is None:
            raise KeyError(name)
        return partial(velocity_tracking_reward, target=target)

    def __iter__(self) -> Iterator[str]:
        return iter(f"velocity_{v:g}" for v in THESIS_TARGET_VELOCITIES)

    @staticmethod
    def canonical(name: str) -> str:
        """One spelling per speed (``velocity_4.0``, ``velocity_04`` -> ``velocity_4``), so one reward
        is never evaluated or stored under two names; other names are returned as they are."""
        target = parse_velocity_variant(name)
        return name if target is None else f"velocity_{target:g}"

    def __len__(self) -> int:
        return len(THESIS_TARGET_VELOCITIES)


def make_halfcheetah_env(max_episode_steps: int = 1000, target_velocity: float | None = None, **env_kwargs):
    """The halfcheetah environment with its time limit (needs MuJoCo)."""
    import gymnasium as gym

    envs = mujoco_envs("halfcheetah")
    env = envs.PetsHalfCheetahEnv(target_velocity=target_velocity, **env_kwargs)
    return gym.wrappers.TimeLimit(env, max_episode_steps=max_episode_steps)


def halfcheetah_task(trial_length: int = 1000) -> Task:
    needs = "" if mujoco_available() else f" (needs: {INSTALL_HINT})"
    return Task(
        name="halfcheetah",
        make_env=lambda: make_halfcheetah_env(trial_length),
        reward_fn=halfcheetah_reward,
        termination_fn=no_termination,
        obs_dim=18,
        action_dim=6,
        obs_to_model_input=halfcheetah_obs_to_model_input,
        no_delta_dims=(0,),
        reward_variants=VelocityVariants(),
        description="HalfCheetah-v5, PETS observation (18), 6 torques, reward forward velocity - 0.1 ||a||^2; "
        f"variants {VELOCITY_VARIANT_PATTERN} track any speed" + needs,
        save_env_state=save_mujoco_env_state,
        load_env_state=load_mujoco_env_state,
        make_variant_env=lambda variant: make_halfcheetah_env(trial_length, parse_velocity_variant(variant)),
    )
