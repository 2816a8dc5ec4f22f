"""Unit tests for TrajectorySampler: termination masking, shapes, the exploration objective."""

from __future__ import annotations

import pytest
import torch

from mbexplore.models.dynamics import DynamicsModel
from mbexplore.models.ensemble import GaussianEnsemble
from mbexplore.planning.trajectory_sampling import TrajectorySampler
from mbexplore.tasks.base import identity_obs, no_termination

OBS, ACT = 2, 1


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _constant_delta_model(propagation: str, delta: float = 1.0) -> DynamicsModel:
    """A real DynamicsModel whose ensemble predicts the target (delta, 0) for any input, with minimal variance."""
    ens = GaussianEnsemble(OBS + ACT, OBS, ensemble_size=3, hidden_size=8, num_hidden_layers=2,
                           generator=_gen(0))
    with torch.no_grad():
        for p in ens.parameters():
            if p is not ens.min_logvar and p is not ens.max_logvar:
                p.zero_()
        ens.head.bias[:, 0, 0] = delta
        ens.head.bias[:, 0, OBS:] = -1e3  # log-variance clamps to min_logvar: std e^-5
    return DynamicsModel(ens, OBS, ACT, identity_obs, propagation=propagation)


def _one_per_step(action, next_obs):
    return torch.ones(next_obs.shape[0], 1)


def _threshold_termination(threshold):
    return lambda action, next_obs: (next_obs[:, 0] > threshold).unsqueeze(-1)


@pytest.mark.parametrize("propagation", ["expectation", "random_model", "fixed_model"])
def test_termination_masks_later_rewards(propagation):
    """obs[0] grows by 1 per step and termination fires at step k=4: with reward 1 per step the value
    is exactly k (the terminating step counts, nothing after it)."""
    k, horizon = 4, 10
    model = _constant_delta_model(propagation)
    sampler = TrajectorySampler(model, _one_per_step, _threshold_termination(k - 0.5), 5, _gen(1))
    values = sampler.evaluate(torch.zeros(OBS), torch.zeros(3, horizon, ACT))
    assert values.shape == (3,)
    torch.testing.assert_close(values, torch.full((3,), float(k)))
    # Without termination every step counts.
    sampler = TrajectorySampler(model, _one_per_step, no_termination, 5, _gen(1))
    torch.testing.assert_close(sampler.evaluate(torch.zeros(OBS), torch.zeros(3, horizon, ACT)),
                               torch.full((3,), float(horizon)))


class _ActionDrivenModel(DynamicsModel):
    """Deterministic transition obs[0] <- obs[0] + action[0]; disagreement 0.5 when asked."""

    def step(self, obs, action, generator, assignment=None, with_disagreement=False, repeats=1):
        next_obs = obs.clone()
        next_obs[:, 0] += action[:, 0]
        disagreement = torch.full((obs.shape[0],), 0.5) if with_disagreement else None
        return next_obs, disagreement


def _action_driven_model() -> _ActionDrivenModel:
    ens = GaussianEnsemble(OBS + ACT, OBS, ensemble_size=2, hidden_size=4, num_hidden_layers=1, generator=_gen(0))
    return _ActionDrivenModel(ens, OBS, ACT, identity_obs, propagation="random_model")


def test_termination_per_candidate_and_reward_after_termination_excluded():
    """Candidates terminating at different steps get exactly the rewards up to and including their
    terminating step; the reward here is obs[0] itself, so later (larger) rewards would show."""
    horizon, threshold = 6, 2.5
    speeds = torch.tensor([0.0, 0.5, 1.0, 3.0])
    actions = speeds.view(-1, 1, 1).expand(-1, horizon, ACT).clone()
    reward = lambda a, s: s[:, :1]  # noqa: E731
    sampler = TrajectorySampler(_action_driven_model(), reward, _threshold_termination(threshold), 3, _gen(0))
    values = sampler.evaluate(torch.zeros(OBS), actions)
    expected = []
    for v in speeds.tolist():
        total = 0.0
        for t in range(1, horizon + 1):
            total += v * t
            if v * t > threshold:
                break
        expected.append(total)
    # speed 0: 0; 0.5: 0.5+1+1.5+2+2.5+3 (terminates at step 6); 1: 1+2+3; 3: 3.
    torch.testing.assert_close(values, torch.tensor(expected))
    assert expected == [0.0, 10.5, 6.0, 3.0]


def test_terminated_particle_stays_dead_even_if_state_recovers():
    """Once a particle terminated, it earns nothing even if a later state no longer satisfies termination."""
    horizon = 5
    # Move +3 (terminates at step 1, threshold 2.5), then -3 back below the threshold.
    actions = torch.tensor([3.0, -3.0, 0.0, 0.0, 0.0]).view(1, horizon, 1)
    sampler = TrajectorySampler(_action_driven_model(), _one_per_step, _threshold_termination(2.5), 2, _gen(0))
    torch.testing.assert_close(sampler.evaluate(torch.zeros(OBS), actions), torch.tensor([1.0]))


@pytest.mark.parametrize("propagation", ["random_model", "fixed_model", "expectation"])
@pytest.mark.parametrize("with_objective", [False, True])
def test_evaluate_shape_and_finite(propagation, with_objective):
    """evaluate returns finite values of shape (population,) for every propagation, with and without
    an exploration objective that needs the disagreement."""
    ens = GaussianEnsemble(OBS + ACT, OBS, ensemble_size=3, hidden_size=16, num_hidden_layers=2,
                           generator=_gen(2))
    model = DynamicsModel(ens, OBS, ACT, identity_obs, propagation=propagation)
    received = []

    class Objective:
        needs_disagreement = True

        def __call__(self, reward, disagreement):
            received.append(disagreement)
            return reward + disagreement

    reward = lambda a, s: -(s**2).sum(-1, keepdim=True)  # noqa: E731
    sampler = TrajectorySampler(model, reward, no_termination, 3, _gen(3),
                                step_objective=Objective() if with_objective else None)
    population, horizon = 7, 5
    actions = torch.rand(population, horizon, ACT, generator=_gen(4)) * 2 - 1
    values = sampler.evaluate(torch.tensor([0.1, -0.3]), actions)
    assert values.shape == (population,)
    assert torch.isfinite(values).all()
    if with_objective:
        assert len(received) == horizon
        assert all(d is not None and d.shape == (population * 3,) and (d >= 0).all() for d in received)


def test_value_is_mean_over_particles():
    """A candidate's value is the mean of its particles' returns (particle k belongs to candidate k // P)."""
    model = _action_driven_model()
    # Reward = each particle's index within its candidate (0..particles-1).
    particles = 4

    def reward(action, next_obs):
        n = next_obs.shape[0]
        return (torch.arange(n) % particles).float().unsqueeze(-1)

    sampler = TrajectorySampler(model, reward, no_termination, particles, _gen(0))
    values = sampler.evaluate(torch.zeros(OBS), torch.zeros(3, 2, ACT))
    # Per step mean over particles of (0,1,2,3) = 1.5; two steps -> 3.
    torch.testing.assert_close(values, torch.full((3,), 3.0))


def test_evaluate_reproducible_with_generator_state():
    """Same generator seed -> identical values; the sampler's generator drives the randomness."""
    ens = GaussianEnsemble(OBS + ACT, OBS, ensemble_size=3, hidden_size=16, num_hidden_layers=2,
                           generator=_gen(2))
    model = DynamicsModel(ens, OBS, ACT, identity_obs)
    actions = torch.rand(5, 4, ACT, generator=_gen(4)) * 2 - 1
    reward = lambda a, s: s[:, :1]  # noqa: E731
    vals = [TrajectorySampler(model, reward, no_termination, 3, _gen(s)).evaluate(torch.zeros(OBS), actions)
            for s in (9, 9, 10)]
    torch.testing.assert_close(vals[0], vals[1], rtol=0, atol=0)
    assert not torch.allclose(vals[0], vals[2])
