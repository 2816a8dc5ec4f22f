"""Epsilon and the D_unc schedule (thesis eq. 3.2, 3.4, section 4.2).

After every model training the model uncertainty sigma_m^2 (eq. 3.4: the mean
eq. 3.1 disagreement over the dataset D_unc) is evaluated and

    eps = sigma_m^2 / sigma_max^2,   sigma_max^2 the largest value seen so far,

clamped to [0, 1] (eq. 3.2). The thesis names the jumps of this law as a
limitation (6.2.1) and smoothing as future work (7.2): with
``smoothing < 1`` the law runs on an exponential moving average of sigma_m^2
instead, ``s <- smoothing * sigma_m^2 + (1 - smoothing) * s``; 1 is the
thesis's law.

D_unc is collected at the first training and again once at least ``freq``
training steps have passed since the last collection; ``freq`` starts at
``uncertainty_sample_freq`` and, when adaptive, is set after each collection to
``int(min(max(trial_length / eps, trial_length), num_steps / 10))`` (SPEC),
``num_steps`` counted as the thesis's code counts it, after the random trial,
with the eps in force at the collection, i.e. the previous training's: the
thesis's code sets the interval before it updates eps on the fresh D_unc
(at the first collection eps is 1, so the first interval is ``trial_length``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


@dataclass
class EpsilonSchedule:
    """The adaptive weight of exploration; all of its state is checkpointed."""

    smoothing: float = 1.0
    epsilon: float = 1.0
    sigma_max: float = 0.0  # largest (smoothed) sigma_m^2 so far
    smoothed: float | None = None  # EMA of sigma_m^2 (None before the first update)

    def update(self, sigma_m: float) -> float:
        """Eq. 3.2 with the running maximum; returns the new eps in [0, 1]."""
        if not math.isfinite(sigma_m):
            # A broken evaluation (nan) or a diverged model (inf: eps would be inf / inf)
            # leaves eps as it was.
            return self.epsilon
        if self.smoothed is None:
            self.smoothed = sigma_m
        else:
            self.smoothed = self.smoothing * sigma_m + (1 - self.smoothing) * self.smoothed
        self.sigma_max = max(self.sigma_max, self.smoothed)
        self.epsilon = 0.0 if self.sigma_max <= 0 else min(max(self.smoothed / self.sigma_max, 0.0), 1.0)
        return self.epsilon

    def state_dict(self) -> dict:
        return asdict(self)

    def load_state_dict(self, state: dict) -> None:
        for key, value in state.items():
            setattr(self, key, value)


def adaptive_frequency(epsilon: float, trial_length: int, num_steps: int) -> int:
    """The least number of training steps until the next D_unc collection (thesis 4.2;
    SPEC): the collection comes at the first model training after them.

    ``int(min(max(trial_length / eps, trial_length), num_steps / 10))``; eps = 0
    (a model no longer uncertain) gives the cap ``num_steps / 10``. ``num_steps``:
    the run's steps after its random trial (:func:`steps_after_random_trial`), as
    in the thesis's code, whose step count starts after that trial.
    """
    interval = math.inf if epsilon <= 0 else trial_length / epsilon
    return int(min(max(interval, trial_length), num_steps / 10))


def steps_after_random_trial(num_steps: int, random_steps: int) -> int:
    """What the thesis's code calls ``num_steps``: ours counts the random trial too."""
    return max(num_steps - random_steps, 0)


@dataclass
class UncertaintySampling:
    """When D_unc is (re)collected."""

    frequency: int
    adaptive: bool
    trial_length: int
    num_steps: int
    last_collection_step: int | None = None

    def due(self, env_step: int) -> bool:
        return self.last_collection_step is None or env_step - self.last_collection_step >= self.frequency

    def collected(self, env_step: int, epsilon: float) -> None:
        self.last_collection_step = env_step
        if self.adaptive:
            self.frequency = adaptive_frequency(epsilon, self.trial_length, self.num_steps)

    def state_dict(self) -> dict:
        return asdict(self)

    def load_state_dict(self, state: dict) -> None:
        for key, value in state.items():
            setattr(self, key, value)
