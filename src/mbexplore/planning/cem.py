"""The cross-entropy method over action sequences (thesis Alg. 2.2).

The optimizer knows nothing of models or environments: it maximizes an
``objective(population (P, H, A)) -> (P,)`` over sequences inside box bounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

Objective = Callable[[torch.Tensor], torch.Tensor]
"""``objective(population (P, H, A)) -> values (P,)``, higher is better."""

TRUNCATION = 2.0
"""CEM's truncated-normal samples lie within this many standard deviations of the mean (PETS, mbrl-lib)."""


def truncated_standard_normal(
    shape: tuple[int, ...], generator: torch.Generator, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """Standard normal samples truncated to ``[-TRUNCATION, TRUNCATION]``, exactly, from one uniform each.

    Inverse-CDF sampling: ``u`` uniform on ``[Phi(-c), Phi(c)]``, ``x = sqrt(2) erfinv(2u - 1)``:
    a fixed number of draws, so no host synchronization (torch's ``trunc_normal_``
    rejects and redraws until no sample is out of bounds, and asking "any left?" is
    a synchronization per round on a GPU).
    """
    tail = 0.5 * math.erfc(TRUNCATION / math.sqrt(2.0))  # Phi(-c)
    u = torch.empty(shape, device=device, dtype=torch.float32).uniform_(tail, 1.0 - tail, generator=generator)
    # Clamped against rounding at the ends of the interval.
    return (torch.erfinv(2.0 * u - 1.0) * math.sqrt(2.0)).clamp_(-TRUNCATION, TRUNCATION).to(dtype)


class CEMOptimizer:
    """CEM with momentum, as the thesis ran it (mbrl-lib's ``CEMOptimizer``).

    Each iteration samples ``population_size`` sequences from a diagonal
    Gaussian, keeps the ``ceil(elite_ratio * population_size)`` best and moves
    the Gaussian towards them: ``mu <- alpha mu + (1 - alpha) mean(elites)``,
    likewise the variance (``alpha`` is the momentum). Sampling is either a
    normal clipped to the bounds (``clipped_normal``) or a normal truncated at
    2 std whose variance is shrunk so that 2 std stay within the bounds.

    A candidate whose value is NaN is given -inf: it can never be an elite
    unless every candidate is broken.
    """

    def __init__(
        self,
        num_iterations: int,
        population_size: int,
        elite_ratio: float,
        alpha: float,
        lower_bound: torch.Tensor,
        upper_bound: torch.Tensor,
        clipped_normal: bool = False,
        return_mean_elites: bool = True,
    ):
        self.num_iterations = num_iterations
        self.population_size = population_size
        self.num_elites = max(1, math.ceil(elite_ratio * population_size))
        self.alpha = alpha
        self.lower_bound, self.upper_bound = lower_bound, upper_bound  # (A,)
        self.clipped_normal = clipped_normal
        self.return_mean_elites = return_mean_elites

    def initial_variance(self, horizon: int) -> torch.Tensor:
        """(H, A): a quarter of the action range as std, i.e. ``(ub - lb)^2 / 16``."""
        return ((self.upper_bound - self.lower_bound) ** 2 / 16).expand(horizon, -1).clone()

    def _sample(self, mu: torch.Tensor, var: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        shape = (self.population_size, *mu.shape)
        if self.clipped_normal:
            noise = torch.randn(shape, generator=generator, device=mu.device, dtype=mu.dtype)
            return torch.clamp(mu + noise * var.sqrt(), self.lower_bound, self.upper_bound)
        # Shrink the variance so mu +- 2 std stays inside the bounds, then truncate at 2 std.
        room = torch.minimum(mu - self.lower_bound, self.upper_bound - mu)
        constrained_var = torch.minimum((room / TRUNCATION) ** 2, var)
        if mu.device.type == "cpu":
            # torch's rejection sampler: the random stream every recorded CPU result and the
            # learning tests ran with (the inverse-CDF draw is the same distribution, another stream).
            noise = torch.empty(shape, device=mu.device, dtype=mu.dtype)
            torch.nn.init.trunc_normal_(noise, mean=0.0, std=1.0, a=-TRUNCATION, b=TRUNCATION, generator=generator)
        else:  # on a GPU, without the rejection rounds' synchronizations
            noise = truncated_standard_normal(shape, generator, mu.device, mu.dtype)
        return noise * constrained_var.sqrt() + mu

    def optimize(self, objective: Objective, initial_mean: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Maximize ``objective`` starting from ``initial_mean`` (H, A); returns a sequence (H, A).

        The returned sequence is the final (momentum-updated) mean of the elites,
        or with ``return_mean_elites=False`` the best single sequence seen.
        """
        mu = initial_mean.clone()
        var = self.initial_variance(mu.shape[0]).to(mu)
        best_value = torch.full((), -math.inf, device=mu.device)  # no host-to-device copy
        best = mu.clone()
        for _ in range(self.num_iterations):
            population = self._sample(mu, var, generator)
            mu, var, _, best, best_value = self._refit(population, objective(population), mu, var, best, best_value)
        return mu if self.return_mean_elites else best

    def warm_start_source(self, returned: torch.Tensor) -> torch.Tensor:
        """The sequence (H, A) the next step's mean starts from, shifted by the agent: the one
        :meth:`optimize` returned, as mbrl-lib's trajectory optimizer (the thesis's) does."""
        return returned

    def _refit(self, population, values, mu, var, best, best_value):
        """One CEM update from scored candidates (P, H, A), values (P,).

        Returns the new mean and variance (momentum ``alpha``), the elites
        (best first), and the best sequence and value seen so far.
        """
        values = torch.where(torch.isnan(values), torch.full_like(values, -math.inf), values)
        elite_values, elite_idx = values.topk(min(self.num_elites, population.shape[0]))
        elites = population[elite_idx]
        mu = self.alpha * mu + (1 - self.alpha) * elites.mean(dim=0)
        var = self.alpha * var + (1 - self.alpha) * elites.var(dim=0, unbiased=False)
        # Tensor ops rather than a Python `if`, so no device synchronization.
        best = torch.where(elite_values[0] > best_value, elites[0], best)
        best_value = torch.maximum(elite_values[0], best_value)
        return mu, var, elites, best, best_value
