"""Unit tests for the MPC agent's warm start and the random agent."""

from __future__ import annotations

import numpy as np
import torch

from mbexplore.models.dynamics import DynamicsModel
from mbexplore.models.ensemble import GaussianEnsemble
from mbexplore.planning.agents import MPCAgent, RandomAgent
from mbexplore.planning.cem import CEMOptimizer
from mbexplore.planning.trajectory_sampling import TrajectorySampler
from mbexplore.tasks.base import identity_obs, no_termination

OBS, ACT, H = 2, 2, 4
LB, UB = torch.tensor([-1.0, 0.0]), torch.tensor([3.0, 2.0])  # midpoint (1, 1)


def _agent(seed: int = 0) -> MPCAgent:
    ens = GaussianEnsemble(OBS + ACT, OBS, ensemble_size=3, hidden_size=16, num_hidden_layers=2,
                           generator=torch.Generator().manual_seed(0))
    model = DynamicsModel(ens, OBS, ACT, identity_obs, propagation="random_model")
    # Reward prefers the first action near 2.5 and the second near 0.2, independently of the model.
    target = torch.tensor([2.5, 0.2])
    reward = lambda a, s: -((a - target) ** 2).sum(-1, keepdim=True)  # noqa: E731
    sampler = TrajectorySampler(model, reward, no_termination, 2, torch.Generator().manual_seed(seed))
    cem = CEMOptimizer(num_iterations=3, population_size=40, elite_ratio=0.2, alpha=0.1,
                       lower_bound=LB, upper_bound=UB)
    return MPCAgent(cem, sampler, H, torch.device("cpu"))


def test_initial_plan_is_midpoint():
    """A fresh agent's plan is the midpoint of the action box at every step."""
    agent = _agent()
    torch.testing.assert_close(agent.plan, torch.ones(H, ACT))


def test_plan_actions_shifts_warm_start():
    """After planning, agent.plan is the optimized plan shifted by one with the midpoint appended."""
    agent = _agent()
    obs = np.zeros(OBS, dtype=np.float32)
    plan = agent.plan_actions(obs)
    assert plan.shape == (H, ACT)
    assert not torch.allclose(plan, torch.ones(H, ACT))  # the optimizer really moved it
    expected = torch.cat([plan[1:], torch.ones(1, ACT)])
    torch.testing.assert_close(agent.plan, expected, rtol=0, atol=0)


def test_icem_executing_its_best_sequence_warm_starts_from_its_mean():
    """iCEM's "best action" option (return_mean_elites=False) executes the best sequence seen, and
    the next step starts from the shifted mean (Pinneri et al.'s Algorithm 1), not from that
    sequence; plain CEM warm-starts from what it returned, as mbrl-lib does."""
    from mbexplore.planning.icem import ICEMOptimizer

    agent = _agent()
    agent.optimizer = ICEMOptimizer(num_iterations=3, population_size=40, elite_ratio=0.2, alpha=0.1,
                                    lower_bound=LB, upper_bound=UB, return_mean_elites=False)
    plan = agent.plan_actions(np.zeros(OBS, dtype=np.float32))
    mean = agent.optimizer.last_mean
    assert not torch.equal(plan, mean)  # the best sequence is a sample, not the mean
    torch.testing.assert_close(agent.plan, torch.cat([mean[1:], torch.ones(1, ACT)]), rtol=0, atol=0)
    cem = _agent().optimizer
    assert cem.warm_start_source(plan) is plan


def test_act_returns_first_action_and_warm_starts_next_plan():
    """act() executes the first planned action, stores the shifted plan, and the next optimization
    starts from that shifted plan."""
    a, b = _agent(seed=3), _agent(seed=3)
    obs = np.array([0.1, -0.2], dtype=np.float32)
    starts: list[torch.Tensor] = []
    original = a.optimizer.optimize

    def recording(objective, initial_mean, generator):
        starts.append(initial_mean.clone())
        return original(objective, initial_mean, generator)

    a.optimizer.optimize = recording
    action = a.act(obs)
    plan = b.plan_actions(obs)  # same seeds: the same optimization
    assert isinstance(action, np.ndarray) and action.dtype == np.float32 and action.shape == (ACT,)
    np.testing.assert_array_equal(action, plan[0].numpy())
    torch.testing.assert_close(a.plan, torch.cat([plan[1:], torch.ones(1, ACT)]), rtol=0, atol=0)
    assert a.last_planning_time > 0
    a.act(obs)
    torch.testing.assert_close(starts[0], torch.ones(H, ACT))
    torch.testing.assert_close(starts[1], torch.cat([plan[1:], torch.ones(1, ACT)]), rtol=0, atol=0)


def test_reset_restores_midpoint_plan():
    """reset() forgets the warm start: the plan is the midpoint again."""
    agent = _agent()
    agent.act(np.zeros(OBS, dtype=np.float32))
    assert not torch.allclose(agent.plan, torch.ones(H, ACT))
    agent.reset()
    torch.testing.assert_close(agent.plan, torch.ones(H, ACT), rtol=0, atol=0)


def test_mpc_state_dict_round_trip():
    """The warm-start plan survives state_dict / load_state_dict."""
    a, b = _agent(), _agent()
    a.act(np.zeros(OBS, dtype=np.float32))
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(b.plan, a.plan, rtol=0, atol=0)


def test_random_agent_within_bounds():
    """RandomAgent's actions lie in [low, high], are float32, and cover the box."""
    low, high = np.array([-1.0, 0.0, 5.0]), np.array([1.0, 0.5, 6.0])
    agent = RandomAgent(low, high, np.random.default_rng(0))
    actions = np.stack([agent.act(np.zeros(2)) for _ in range(500)])
    assert actions.dtype == np.float32 and actions.shape == (500, 3)
    assert (actions >= low.astype(np.float32)).all() and (actions <= high.astype(np.float32)).all()
    assert (actions.max(0) - actions.min(0) > 0.8 * (high - low)).all()


def test_random_agent_reproducible():
    """The same numpy seed gives the same action sequence; another seed a different one."""
    low, high = np.array([-1.0]), np.array([1.0])
    agents = [RandomAgent(low, high, np.random.default_rng(seed)) for seed in (4, 4, 5)]
    runs = [np.stack([agent.act(None) for _ in range(20)]) for agent in agents]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])
