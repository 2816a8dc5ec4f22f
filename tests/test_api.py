"""The Python API on a user's own gymnasium env with the user's own reward and termination."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import mbexplore


class PointGoalEnv(gym.Env):
    """A point in the plane moved by its action; the goal is the origin."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1, 1, size=2).astype(np.float32)
        return self.pos.copy(), {}

    def step(self, action):
        self.pos = (self.pos + 0.1 * np.clip(action, -1, 1)).astype(np.float32)
        return self.pos.copy(), float(-np.linalg.norm(self.pos)), False, False, {}


def point_reward(action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    return -next_obs.norm(dim=-1, keepdim=True)


@pytest.mark.slow
def test_train_a_users_own_env_from_python(tmp_path):
    # The README's Python API example, as a user writes it.
    task = mbexplore.Task(
        name="point-goal",
        make_env=lambda: gym.wrappers.TimeLimit(PointGoalEnv(), max_episode_steps=40),
        reward_fn=point_reward,
        termination_fn=mbexplore.no_termination,
        obs_dim=2,
        action_dim=2,
    )
    config = mbexplore.ExperimentConfig(
        task="point-goal", device="cpu",
        train={"num_steps": 240, "trial_length": 40, "freq_train_model": 40, "freq_model_checkpoint": 120},
        dynamics={"hidden_size": 32, "num_hidden_layers": 2},
        planner={"horizon": 8, "population_size": 50, "num_iterations": 3, "num_particles": 5},
    )
    summary = mbexplore.train(config, task=task, run_dir=tmp_path / "run", progress=False)

    assert summary.env_steps == 240 and summary.episodes == 6
    import csv

    with open(tmp_path / "run" / "results.csv") as f:
        returns = [float(r["episode_reward"]) for r in csv.DictReader(f)]
    random_return, planned = returns[0], returns[-3:]
    # Random actions wander (about -30 over 40 steps); planning drives the point to the goal. Over seeds
    # 0-7 the planned episodes' gain on the random one averaged 12.5 with torch.randn's model noise and
    # 12.5 with kernels.standard_normal's; this seed's 11.1 / 12.1, its planned median -15.0 / -14.4
    # (the worst planned episode, -17.7 / -20.4, was above -20 at 1 of those 16 runs).
    assert np.mean(planned) > random_return + 10, returns
    assert np.median(planned) > -20, returns


class Float64PointGoalEnv(PointGoalEnv):
    """The same point, observed in float64 as many gymnasium envs are (e.g. MuJoCo v5)."""

    def __init__(self):
        super().__init__()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed)
        return obs.astype(np.float64), info

    def step(self, action):
        obs, *rest = super().step(action)
        return (obs.astype(np.float64), *rest)


def test_an_exploration_run_on_a_users_float64_env(tmp_path):
    task = mbexplore.Task(
        name="point-goal-64",
        make_env=lambda: gym.wrappers.TimeLimit(Float64PointGoalEnv(), max_episode_steps=20),
        reward_fn=point_reward,
        termination_fn=mbexplore.no_termination,
        obs_dim=2,
        action_dim=2,
    )
    config = mbexplore.ExperimentConfig(
        task="point-goal-64", agent="explore-random", device="cpu",
        train={"num_steps": 60, "trial_length": 20, "freq_train_model": 20, "freq_model_checkpoint": 60},
        dynamics={"hidden_size": 16, "num_hidden_layers": 1},
        planner={"horizon": 4, "population_size": 20, "num_iterations": 2, "num_particles": 5},
        exploration={"num_uncertainty_trajectories": 1},
    )
    summary = mbexplore.train(config, task=task, run_dir=tmp_path / "run", progress=False)
    assert summary.env_steps == 60
    import csv

    with open(tmp_path / "run" / "uncertainty.csv") as f:
        rows = list(csv.DictReader(f))
    # eq. 3.4 on the float64 env's D_unc at every training (20, 40, 60); it was a dtype error
    assert len(rows) == 3 and all(math.isfinite(float(r["model_uncertainty"])) for r in rows), rows

