"""Unit tests for the CEM optimizer (mbexplore.planning.cem)."""

from __future__ import annotations

import math

import pytest
import torch

from mbexplore.planning.cem import CEMOptimizer

H, A = 5, 2


def _cem(lb=(-1.0, -1.0), ub=(1.0, 1.0), **kwargs) -> CEMOptimizer:
    params = dict(num_iterations=10, population_size=300, elite_ratio=0.1, alpha=0.1)
    params.update(kwargs)
    return CEMOptimizer(lower_bound=torch.tensor(lb), upper_bound=torch.tensor(ub), **params)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("clipped_normal", [True, False])
def test_finds_optimum_of_shifted_quadratic(clipped_normal):
    """CEM maximizes -sum((x - c)^2) to within 0.05 of c (inside the bounds), for both samplers."""
    c = torch.tensor([0.3, -0.6])
    cem = _cem(clipped_normal=clipped_normal, num_iterations=15)
    result = cem.optimize(lambda x: -((x - c) ** 2).sum(dim=(1, 2)), torch.zeros(H, A), _gen(0))
    assert result.shape == (H, A)
    assert (result - c).abs().max().item() < 0.05


def test_nan_candidates_never_win():
    """Candidates valued NaN (first action > 0) rank last: with the unconstrained optimum at 0.5, the
    result is the best non-NaN value, x0 just below 0, not pulled into the NaN region."""
    cem = _cem(num_iterations=12)

    def objective(x):
        x0 = x[:, 0, 0]
        return torch.where(x0 > 0, torch.full_like(x0, math.nan), -((x0 - 0.5) ** 2))

    for clipped_normal in (True, False):
        cem.clipped_normal = clipped_normal
        result = cem.optimize(objective, torch.zeros(H, A), _gen(1))
        assert torch.isfinite(result).all()
        assert result[0, 0].item() <= 0.0
        assert result[0, 0].item() > -0.1
        best = _cem(num_iterations=12, clipped_normal=clipped_normal, return_mean_elites=False).optimize(
            objective, torch.zeros(H, A), _gen(1)
        )
        assert -0.1 < best[0, 0].item() <= 0.0


def test_all_nan_objective_does_not_crash():
    """When every candidate is NaN the optimizer still returns a finite sequence inside the bounds."""
    cem = _cem(num_iterations=3)
    result = cem.optimize(lambda x: torch.full((x.shape[0],), math.nan), torch.zeros(H, A), _gen(0))
    assert torch.isfinite(result).all()
    assert (result >= -1).all() and (result <= 1).all()


@pytest.mark.parametrize("clipped_normal", [True, False])
def test_samples_respect_bounds(clipped_normal):
    """Every evaluated candidate lies within [lower_bound, upper_bound], also when the optimum is outside."""
    lb, ub = torch.tensor([-1.0, -2.0]), torch.tensor([2.0, 0.5])
    cem = _cem(lb=lb.tolist(), ub=ub.tolist(), clipped_normal=clipped_normal, num_iterations=8)
    seen = []
    target = torch.tensor([5.0, -5.0])  # outside the box: the search presses against the bounds

    def objective(x):
        seen.append(x.clone())
        return -((x - target) ** 2).sum(dim=(1, 2))

    result = cem.optimize(objective, ((lb + ub) / 2).expand(H, A).clone(), _gen(2))
    pop = torch.cat(seen)
    assert pop.shape == (8 * 300, H, A)
    assert (pop >= lb).all() and (pop <= ub).all()
    assert (result >= lb - 1e-6).all() and (result <= ub + 1e-6).all()
    # It moved far from the midpoint (0.5, -0.75) towards the pressed bounds (2, -2).
    assert result[:, 0].min().item() > 1.4 and result[:, 1].max().item() < -1.4


def test_return_best_seen_sequence():
    """return_mean_elites=False returns a sequence that was actually evaluated, the best one seen."""
    cem = _cem(return_mean_elites=False, num_iterations=6, population_size=100)
    seen, values = [], []
    c = torch.tensor([0.2, 0.4])

    def objective(x):
        v = -((x - c) ** 2).sum(dim=(1, 2))
        seen.append(x.clone())
        values.append(v.clone())
        return v

    result = cem.optimize(objective, torch.zeros(H, A), _gen(3))
    pop, vals = torch.cat(seen), torch.cat(values)
    matches = (pop == result).flatten(1).all(dim=1)
    assert matches.any(), "the returned sequence was never evaluated"
    assert vals[matches].max() == vals.max()


def test_return_mean_elites_differs_from_best():
    """The default returns the momentum-updated elite mean, which is generally not an evaluated sample."""
    cem = _cem(num_iterations=4, population_size=100)
    seen = []

    def objective(x):
        seen.append(x.clone())
        return -((x - 0.3) ** 2).sum(dim=(1, 2))

    result = cem.optimize(objective, torch.zeros(H, A), _gen(3))
    assert not (torch.cat(seen) == result).flatten(1).all(dim=1).any()


def test_deterministic_given_generator():
    """The same generator seed gives the same result; a different seed a different one."""
    cem = _cem(num_iterations=3)
    objective = lambda x: -((x - 0.1) ** 2).sum(dim=(1, 2))  # noqa: E731
    a = cem.optimize(objective, torch.zeros(H, A), _gen(7))
    b = cem.optimize(objective, torch.zeros(H, A), _gen(7))
    c = cem.optimize(objective, torch.zeros(H, A), _gen(8))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_num_elites_and_initial_variance():
    """num_elites is ceil(ratio * population) (at least 1); the initial variance is (ub - lb)^2 / 16."""
    assert _cem(population_size=7, elite_ratio=0.1).num_elites == 1
    assert _cem(population_size=25, elite_ratio=0.1).num_elites == 3
    assert _cem(population_size=10, elite_ratio=0.0).num_elites == 1
    var = _cem(lb=(-1.0, 0.0), ub=(1.0, 4.0)).initial_variance(3)
    torch.testing.assert_close(var, torch.tensor([[0.25, 1.0]] * 3))


def test_truncated_standard_normal_is_the_truncated_distribution_from_a_fixed_number_of_draws():
    """The GPU's sampler (inverse CDF, no rejection rounds) stays in [-2, 2], has the truncated
    normal's mean, std and tail mass, repeats for the same generator state, and draws exactly one
    uniform per sample whatever the values."""
    from scipy import stats

    from mbexplore.planning.cem import TRUNCATION, truncated_standard_normal

    x = truncated_standard_normal((400_000,), _gen(3), torch.device("cpu"), torch.float32)
    assert x.dtype == torch.float32 and x.abs().max() <= TRUNCATION
    reference = stats.truncnorm(-TRUNCATION, TRUNCATION)
    assert abs(x.mean().item()) < 0.005
    assert abs(x.std().item() - reference.std()) < 0.003
    assert abs((x.abs() > 1.5).float().mean().item() - 2 * reference.sf(1.5)) < 0.002
    assert torch.equal(x, truncated_standard_normal((400_000,), _gen(3), torch.device("cpu"), torch.float32))
    generator = _gen(4)
    truncated_standard_normal((1000,), generator, torch.device("cpu"), torch.float32)
    after_one_draw_each = torch.rand(3, generator=generator)
    generator = _gen(4)
    torch.empty(1000).uniform_(generator=generator)
    assert torch.equal(after_one_draw_each, torch.rand(3, generator=generator))
