"""Unit tests for the continuous cart-pole task (mbexplore.tasks.cartpole)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils.env_checker import check_env

import mbexplore.tasks  # noqa: F401  (registers the gymnasium id)
from mbexplore.tasks import get_task
from mbexplore.tasks.cartpole import (
    THETA_THRESHOLD,
    X_THRESHOLD,
    ContinuousCartPoleEnv,
    cartpole_reward,
    cartpole_task,
    cartpole_termination,
    make_cartpole_env,
)


def test_env_passes_gymnasium_checker():
    """The raw environment and the TimeLimit-wrapped one pass gymnasium's env_checker."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker warns about e.g. missing render modes
        check_env(ContinuousCartPoleEnv(), skip_render_check=True)
        check_env(make_cartpole_env(50), skip_render_check=True)


def test_planning_reward_and_termination_match_env():
    """On ~200 random real steps (with resets), cartpole_termination on (action, next_obs) equals the
    environment's terminated exactly; the environment pays 1 on every step (so an episode's return
    is its length, as in the thesis's logs) and cartpole_reward 1 on every step but the terminating one."""
    env = make_cartpole_env(200)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    actions, next_obs, rewards, terminateds = [], [], [], []
    episode = 0
    for _ in range(200):
        action = rng.uniform(-1.0, 1.0, size=(1,)).astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(action)
        assert obs.dtype == np.float32 and obs.shape == (4,)
        actions.append(action)
        next_obs.append(obs)
        rewards.append(reward)
        terminateds.append(terminated)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=episode)
    a = torch.as_tensor(np.stack(actions))
    s = torch.as_tensor(np.stack(next_obs))
    r = cartpole_reward(a, s)
    d = cartpole_termination(a, s)
    assert r.shape == (200, 1) and d.shape == (200, 1) and d.dtype == torch.bool
    assert sum(terminateds) >= 3, "random actions should end several episodes"
    np.testing.assert_array_equal(d.squeeze(-1).numpy(), np.array(terminateds))
    assert rewards == [1.0] * 200
    np.testing.assert_array_equal(r.squeeze(-1).numpy(), 1.0 - np.array(terminateds, dtype=np.float32))


def test_termination_thresholds():
    """Termination exactly beyond |x| > 2.4 or |theta| > 12 deg, not at the thresholds."""
    s = torch.tensor([
        [0.0, 0.0, 0.0, 0.0],
        [X_THRESHOLD, 0.0, THETA_THRESHOLD, 0.0],
        [X_THRESHOLD + 1e-3, 0.0, 0.0, 0.0],
        [-X_THRESHOLD - 1e-3, 0.0, 0.0, 0.0],
        [0.0, 5.0, THETA_THRESHOLD + 1e-3, 0.0],
        [0.0, 0.0, -THETA_THRESHOLD - 1e-3, 9.0],
    ])
    a = torch.zeros(6, 1)
    assert cartpole_termination(a, s).squeeze(-1).tolist() == [False, False, True, True, True, True]
    assert cartpole_reward(a, s).squeeze(-1).tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]


def test_time_limit_truncates_at_trial_length():
    """With near-upright starts and zero force, the TimeLimit ends the episode at the trial length with
    truncated=True, terminated=False."""
    for env in (make_cartpole_env(10), cartpole_task(trial_length=10).make_env(), get_task("cartpole", 10).make_env()):
        env.reset(seed=3)
        for t in range(1, 11):
            _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
            assert not terminated
            assert truncated == (t == 10), t


def test_registered_with_gymnasium():
    """'mbexplore/ContinuousCartPole-v0' is registered; gym.make builds a working 200-step env."""
    assert "mbexplore/ContinuousCartPole-v0" in gym.registry
    env = gym.make("mbexplore/ContinuousCartPole-v0")
    assert isinstance(env.unwrapped, ContinuousCartPoleEnv)
    assert env.spec.max_episode_steps == 200
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, _ = env.step(np.array([0.3], dtype=np.float32))
    assert obs.shape == (4,) and reward == 1.0 and not terminated and not truncated
    env.close()


def test_reset_seeding_reproducible():
    """reset(seed) gives the same start state; starts lie in [-0.05, 0.05]."""
    a, _ = make_cartpole_env().reset(seed=7)
    b, _ = make_cartpole_env().reset(seed=7)
    c, _ = make_cartpole_env().reset(seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(np.abs(a) <= 0.05)


def test_task_metadata():
    """The task's sizes match the environment's spaces."""
    task = cartpole_task(200)
    env = task.make_env()
    assert task.obs_dim == env.observation_space.shape[0] == 4
    assert task.action_dim == env.action_space.shape[0] == 1
    assert task.model_input_obs_dim == 4


def test_a_variant_without_an_environment_can_be_planned_with_but_not_trained_on(monkeypatch):
    """A user task with a planning-only reward variant: for_variant refuses training on it with a
    line that says why (it was reported as an unknown variant); an unknown name stays a KeyError."""
    import dataclasses

    import pytest

    import mbexplore.tasks as tasks
    from mbexplore.config import ConfigError

    double = lambda a, s: 2.0 * cartpole_reward(a, s)  # noqa: E731
    task = dataclasses.replace(cartpole_task(), reward_variants={"double": double})
    assert task.reward("double") is double
    with pytest.raises(ValueError, match="cannot train on its reward variant 'double': it has no environment"):
        task.for_variant("double")
    with pytest.raises(KeyError, match="unknown reward variant 'triple'"):
        task.for_variant("triple")
    monkeypatch.setitem(tasks.TASKS, "cartpole", lambda trial_length=200: task)
    with pytest.raises(ConfigError, match="cannot train on its reward variant 'double'"):
        tasks.get_task("cartpole:double", 200)
    with pytest.raises(ConfigError, match=r"unknown reward variant 'triple' for task cartpole \(allowed: double\)"):
        tasks.get_task("cartpole:triple", 200)
