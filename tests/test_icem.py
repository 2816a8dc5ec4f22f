"""iCEM: colored noise, decaying population, kept elites, and that it optimizes."""

from __future__ import annotations

import math

import pytest
import torch

from mbexplore.planning.icem import ICEMOptimizer, colored_noise


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _low_frequency_share(x: torch.Tensor) -> float:
    power = torch.fft.rfft(x.transpose(1, 2), dim=-1).abs() ** 2
    return float(power[..., 1:3].sum() / power[..., 1:].sum())


def test_colored_noise_is_standardized_and_low_frequency():
    white = colored_noise((400, 30, 2), 0.0, _gen(), torch.device("cpu"), torch.float32)
    red = colored_noise((400, 30, 2), 2.0, _gen(), torch.device("cpu"), torch.float32)
    assert red.shape == (400, 30, 2)
    assert red.std().item() == pytest.approx(1.0, abs=0.05)
    assert _low_frequency_share(red) > 3 * _low_frequency_share(white)
    # consecutive actions are strongly correlated with beta = 2, not with white noise
    corr = lambda x: torch.corrcoef(torch.stack([x[:, :-1].flatten(), x[:, 1:].flatten()]))[0, 1]  # noqa: E731
    assert corr(red) > 0.7 and abs(corr(white)) < 0.1


@pytest.mark.parametrize("horizon", [15, 16])
def test_colored_noise_has_unit_variance_at_every_step_and_keeps_its_zero_frequency(horizon):
    x = colored_noise((20000, horizon, 1), 2.0, _gen(4), torch.device("cpu"), torch.float32)
    per_step = x.var(dim=0).flatten()
    assert per_step.min().item() > 0.95 and per_step.max().item() < 1.05
    # A sample may shift the whole sequence one way: its mean over the horizon varies (at beta = 2
    # the zero frequency carries most of the power); subtracting each sequence's mean made it 0.
    assert x.mean(dim=1).std().item() > 0.4


def test_icem_with_red_noise_can_push_every_step_to_a_bound():
    """Maximise the sum of the actions in [-1, 1]: the plan must move as a whole, which noise
    without its zero frequency cannot sample."""
    objective = lambda pop: pop.sum(dim=(1, 2))  # noqa: E731
    opt = _optimizer(num_iterations=5, population_size=350, noise_beta=2.0,
                     lower_bound=torch.full((1,), -1.0), upper_bound=torch.full((1,), 1.0))
    solution = opt.optimize(objective, torch.zeros(15, 1), _gen(5))
    assert solution.mean().item() > 0.8 and solution.min().item() > 0.3


def _optimizer(**kw):
    args = dict(num_iterations=4, population_size=100, elite_ratio=0.1, alpha=0.1,
                lower_bound=torch.full((2,), -1.0), upper_bound=torch.full((2,), 1.0))
    args.update(kw)
    return ICEMOptimizer(**args)


def test_population_decays_to_twice_the_elites():
    opt = _optimizer(population_size=100, population_decay=2.0, num_iterations=6)
    assert [opt.population_at(i) for i in range(6)] == [100, 50, 25, 20, 20, 20]


def test_icem_finds_the_optimum_of_a_shifted_quadratic():
    target = torch.tensor([0.4, -0.3])
    objective = lambda pop: -((pop - target) ** 2).sum(dim=(1, 2))  # noqa: E731
    opt = _optimizer(num_iterations=8, population_size=200, noise_beta=0.0)
    solution = opt.optimize(objective, torch.zeros(5, 2), _gen(1))
    torch.testing.assert_close(solution, target.expand(5, 2), atol=0.08, rtol=0)
    # + elites kept from the previous iteration, + the mean in the last one
    assert opt.last_num_sequences == sum(opt.population_at(i) for i in range(8)) + 7 * opt.num_kept + 1


def test_kept_elites_are_shifted_into_the_next_step_and_reset_clears_them():
    seen = []

    def objective(pop):
        seen.append(pop.clone())
        return -(pop**2).sum(dim=(1, 2))

    opt = _optimizer(num_iterations=2, keep_elite_fraction=0.5)  # 10 elites -> 5 kept
    opt.optimize(objective, torch.zeros(6, 2), _gen(2))
    kept = opt.kept_elites.clone()
    assert kept.shape == (5, 6, 2)
    seen.clear()
    opt.optimize(objective, torch.zeros(6, 2), _gen(3))
    first = seen[0]
    assert first.shape[0] == opt.population_at(0) + 5
    torch.testing.assert_close(first[-5:, :-1], kept[:, 1:])
    last = first[-5:, -1]  # the freed last step: drawn, inside the bounds, not one shared action
    assert torch.all(last >= -1) and torch.all(last <= 1)
    assert torch.unique(last[:, 0]).numel() == 5
    opt.reset()
    assert opt.kept_elites is None


def test_carried_elites_last_step_is_drawn_from_the_initial_distribution():
    """Pinneri et al.'s code and mbrl-lib's draw each carried elite's new last action from
    the step's first distribution: around the warm start's last step, with the initial std
    (a quarter of the range), clipped to the bounds."""
    opt = ICEMOptimizer(num_iterations=2, population_size=4000, elite_ratio=0.5, alpha=0.1,
                        lower_bound=-torch.ones(2), upper_bound=torch.ones(2), keep_elite_fraction=1.0)
    seen = []

    def objective(pop):
        seen.append(pop.clone())
        return -(pop**2).sum(dim=(1, 2))

    opt.optimize(objective, torch.zeros(3, 2), _gen(4))
    seen.clear()
    warm_start = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.3, -0.2]])
    opt.optimize(objective, warm_start, _gen(5))
    last = seen[0][-opt.num_kept:, -1]  # (2000, 2); the mean joins only the last iteration
    torch.testing.assert_close(last.mean(0), torch.tensor([0.3, -0.2]), atol=0.05, rtol=0)
    # std 0.5, a little less where the clip at the bound near 0.3 + 1.4 std bites
    assert torch.all(last.std(0) > 0.42) and torch.all(last.std(0) < 0.52)
    assert torch.all(last.abs() <= 1) and (last.abs() == 1).any()


def test_nan_candidates_never_win():
    def objective(pop):
        value = -((pop[:, :, 0] - 0.9) ** 2).sum(1)
        return torch.where(pop[:, 0, 0] > 0, torch.full_like(value, math.nan), value)

    opt = _optimizer(num_iterations=5, return_mean_elites=False)
    best = opt.optimize(objective, torch.zeros(4, 2), _gen(4))
    assert -0.1 < best[0, 0] <= 0  # the best allowed value, not merely an allowed one
