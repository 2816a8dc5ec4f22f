"""Continuous cart-pole (SPEC; thesis 4.5.1).

Classic cart-pole physics (Barto et al. 1983, as in gymnasium's CartPole) with
a continuous force ``10 N * a``, ``a`` in [-1, 1]; termination when
``|x| > 2.4`` or ``|theta| > 12 deg``. Termination is decided on the float32
observation the agent sees, so the planner's ``termination_fn`` agrees with
the environment exactly.

The two rewards differ on one step, as in the thesis's code (mbrl-lib's
``cartpole_continuous`` environment and ``reward_fns.cartpole``): the
environment pays 1 for every step, the one on which the pole falls included,
so an episode's return is its length (the thesis's logs: every cart-pole
episode's return equals its step count); the planner's reward is 1 only for
a step that does not terminate.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from mbexplore.tasks.base import Task

X_THRESHOLD = 2.4
THETA_THRESHOLD = 12 * 2 * math.pi / 360


class ContinuousCartPoleEnv(gym.Env):
    """Cart-pole balancing with a continuous force; observation ``(x, x_dot, theta, theta_dot)``."""

    metadata = {"render_modes": []}

    gravity = 9.8
    masscart = 1.0
    masspole = 0.1
    length = 0.5  # half the pole's length
    force_mag = 10.0
    tau = 0.02  # seconds between state updates (Euler integration)

    def __init__(self) -> None:
        high = np.array(
            [X_THRESHOLD * 2, np.finfo(np.float32).max, THETA_THRESHOLD * 2, np.finfo(np.float32).max],
            dtype=np.float32,
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.state: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(low=-0.05, high=0.05, size=(4,))
        return self.state.astype(np.float32), {}

    def step(self, action):
        assert self.state is not None, "call reset() before step()"
        force = self.force_mag * float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        x, x_dot, theta, theta_dot = self.state
        total_mass = self.masspole + self.masscart
        polemass_length = self.masspole * self.length
        costheta, sintheta = math.cos(theta), math.sin(theta)
        temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * costheta**2 / total_mass)
        )
        xacc = temp - polemass_length * thetaacc * costheta / total_mass
        x = x + self.tau * x_dot
        x_dot = x_dot + self.tau * xacc
        theta = theta + self.tau * theta_dot
        theta_dot = theta_dot + self.tau * thetaacc
        self.state = np.array([x, x_dot, theta, theta_dot])
        obs = self.state.astype(np.float32)
        terminated = bool(abs(obs[0]) > X_THRESHOLD or abs(obs[2]) > THETA_THRESHOLD)
        # 1 on the terminating step too (gymnasium's CartPole, the thesis's environment).
        return obs, 1.0, terminated, False, {}


def cartpole_termination(action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``|x| > 2.4`` or ``|theta| > 12 deg``; (N, O) -> (N, 1) bool."""
    assert next_obs.ndim == 2
    x, theta = next_obs[:, 0], next_obs[:, 2]
    return ((x.abs() > X_THRESHOLD) | (theta.abs() > THETA_THRESHOLD)).unsqueeze(-1)


def cartpole_reward(action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The planner's reward: 1 while not terminated, 0 on the terminating step; (N, O) -> (N, 1).

    (The environment pays 1 on that step too; see the module docstring.)
    """
    return (~cartpole_termination(action, next_obs)).to(next_obs.dtype)


def make_cartpole_env(max_episode_steps: int = 200) -> gym.Env:
    return gym.wrappers.TimeLimit(ContinuousCartPoleEnv(), max_episode_steps=max_episode_steps)


def cartpole_task(trial_length: int = 200) -> Task:
    return Task(
        name="cartpole",
        make_env=lambda: make_cartpole_env(trial_length),
        reward_fn=cartpole_reward,
        termination_fn=cartpole_termination,
        obs_dim=4,
        action_dim=1,
        description="continuous cart-pole: 4-dim state, force in [-1, 1] x 10 N, reward 1 per upright step",
    )
