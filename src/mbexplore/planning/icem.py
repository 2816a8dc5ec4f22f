"""iCEM: the improved cross-entropy method (Pinneri et al. 2020; thesis ref. [3]).

Same interface as :class:`~mbexplore.planning.cem.CEMOptimizer`, with the
paper's changes that cut the number of sampled sequences:

* colored noise: samples are correlated in time, with power spectrum
  ``1 / f**noise_beta`` (beta = 0 is CEM's white noise; 2 gives smooth actions);
* a decaying population: iteration ``i`` samples
  ``max(population_size * population_decay**-i, 2 * num_elites)`` sequences;
* elites kept: a fraction ``keep_elite_fraction`` of the elites joins the next
  iteration's candidates, and the final elites, shifted by one step (their new
  last step drawn from the next step's initial distribution), join the first
  iteration of the next environment step (reset at episode starts);
* the distribution's mean itself is evaluated in the last iteration;
* ``return_mean_elites=False`` executes the best sequence seen ("best action");
  the next step still starts from the shifted mean (the paper's Algorithm 1),
  not from that sequence (:meth:`ICEMOptimizer.warm_start_source`).
"""

from __future__ import annotations

import math

import torch

from mbexplore.planning.cem import CEMOptimizer, Objective


def colored_noise(
    shape: tuple[int, int, int], beta: float, generator: torch.Generator, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """Gaussian noise (P, H, A) of unit variance per entry whose power along H falls as ``1 / f**beta``.

    Each sequence (per action dim) is the inverse real FFT of Gaussian Fourier
    coefficients with standard deviation ``f**(-beta/2)``, the zero frequency
    weighted like the lowest nonzero one (``1 / H``). The coefficients of the
    zero frequency and, for even ``H``, of the Nyquist frequency are real (those
    of a real signal are), drawn with the variance of a complex one's two
    parts together. Every sequence keeps its zero-frequency part, so a sample
    can shift the whole plan one way (at ``beta = 2`` that part carries most
    of the power); the whole is divided by the exact expected standard
    deviation, not sequence by sequence, so ``beta = 0`` is white noise.
    The ``colorednoise`` package (which Pinneri et al.'s code and mbrl-lib's
    iCEM use) leaves the zero frequency out of that divisor, so its samples are
    wider than unit variance: std ~1.15 at ``beta = 2``, ``H = 15``. At the same
    initial variance, this iCEM searches a little narrower than theirs.
    """
    population, horizon, action_dim = shape
    if beta == 0 or horizon == 1:
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    freqs = torch.fft.rfftfreq(horizon, device=device, dtype=torch.float32)
    freqs[0] = freqs[1]
    scale = freqs ** (-beta / 2)  # std of each coefficient's real and imaginary parts
    n_freq = freqs.numel()
    real = torch.randn(population, action_dim, n_freq, generator=generator, device=device) * scale
    imag = torch.randn(population, action_dim, n_freq, generator=generator, device=device) * scale
    # The real-only coefficients: the zero frequency and, for even H, the last
    # (Nyquist). Slices, not a list index: a list becomes a host tensor copied to
    # the device at every call.
    real_only = slice(0, 1), slice(n_freq - 1, n_freq) if horizon % 2 == 0 else slice(0, 0)
    for part in real_only:
        real[..., part] *= math.sqrt(2.0)
        imag[..., part] = 0.0
    # irfft's y_t = (X_0 + 2 sum_k Re(X_k e^{2 pi i k t / H}) [+ X_{H/2} (-1)^t]) / H: each interior
    # frequency adds 4 scale_k^2 to H^2 Var(y_t), each real-only one 2 scale_k^2, the same at every t.
    weight = torch.full_like(scale, 4.0)
    for part in real_only:
        weight[part] = 2.0
    std = torch.sqrt((weight * scale**2).sum()) / horizon
    signal = torch.fft.irfft(torch.complex(real, imag), n=horizon, dim=-1) / std
    return signal.transpose(1, 2).to(dtype)  # (P, H, A)


class ICEMOptimizer(CEMOptimizer):
    """iCEM (see the module docstring); samples are clipped to the bounds."""

    def __init__(
        self,
        num_iterations: int,
        population_size: int,
        elite_ratio: float,
        alpha: float,
        lower_bound: torch.Tensor,
        upper_bound: torch.Tensor,
        return_mean_elites: bool = True,
        noise_beta: float = 2.0,
        population_decay: float = 1.25,
        keep_elite_fraction: float = 0.3,
    ):
        super().__init__(num_iterations, population_size, elite_ratio, alpha, lower_bound, upper_bound,
                         clipped_normal=True, return_mean_elites=return_mean_elites)
        self.noise_beta = noise_beta
        self.population_decay = population_decay
        self.keep_elite_fraction = keep_elite_fraction
        self.num_kept = int(math.floor(keep_elite_fraction * self.num_elites))
        self.kept_elites: torch.Tensor | None = None  # (K', H, A) carried to the next step
        self.last_num_sequences = 0  # sequences evaluated by the last optimize (model cost / (particles * H))
        self.last_mean: torch.Tensor | None = None  # (H, A) the distribution's mean at the end of the last optimize

    def population_at(self, iteration: int) -> int:
        # Divided, as iCEM writes it: N / gamma**i (a multiplication by gamma**-i can
        # round an exact integer down by one sequence).
        return max(int(self.population_size / self.population_decay**iteration), 2 * self.num_elites)

    def reset(self) -> None:
        self.kept_elites = None

    def optimize(self, objective: Objective, initial_mean: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        mu = initial_mean.clone()
        var = self.initial_variance(mu.shape[0]).to(mu)
        best_value = torch.full((), -math.inf, device=mu.device)  # no host-to-device copy
        best = mu.clone()
        carried = None
        if self.kept_elites is not None and self.num_kept > 0:
            # Last step's elites, shifted by one step like the mean. Each one's freed last
            # step is a draw from this step's first distribution there (mean's last step,
            # the initial std; clipped like every sample), as in Pinneri et al.'s code
            # (mbrl-lib's draws it too, unclipped), so the carried elites do not all end
            # in the same action.
            count, _, action_dim = self.kept_elites.shape
            draw = torch.randn((count, 1, action_dim), generator=generator, device=mu.device, dtype=mu.dtype)
            last = torch.clamp(initial_mean[-1:] + draw * var[-1:].sqrt(), self.lower_bound, self.upper_bound)
            carried = torch.cat([self.kept_elites[:, 1:], last], 1)
        evaluated = 0
        elites = mu.unsqueeze(0)
        for i in range(self.num_iterations):
            n = self.population_at(i)
            noise = colored_noise((n, *mu.shape), self.noise_beta, generator, mu.device, mu.dtype)
            population = torch.clamp(mu + noise * var.sqrt(), self.lower_bound, self.upper_bound)
            extra = [carried] if carried is not None else []
            if i == self.num_iterations - 1:
                extra.append(mu.unsqueeze(0))
            if extra:
                population = torch.cat([population, *extra])
            evaluated += population.shape[0]
            mu, var, elites, best, best_value = self._refit(population, objective(population), mu, var, best, best_value)
            carried = elites[: self.num_kept] if self.num_kept > 0 else None
        self.kept_elites = elites[: self.num_kept].clone() if self.num_kept > 0 else None
        self.last_num_sequences = evaluated
        self.last_mean = mu
        return mu if self.return_mean_elites else best

    def warm_start_source(self, returned: torch.Tensor) -> torch.Tensor:
        """The last optimize's final mean, also when the best sequence was returned: one lucky
        draw of the particles' noise then does not become the centre of the next step's search."""
        return returned if self.last_mean is None else self.last_mean

    def state_dict(self) -> dict:
        return {"kept_elites": None if self.kept_elites is None else self.kept_elites.cpu()}

    def load_state_dict(self, state: dict) -> None:
        kept = state.get("kept_elites")
        self.kept_elites = None if kept is None else kept.to(self.lower_bound.device)
