"""The exploration planning objective (thesis eq. 3.3, Alg. 3.1 line 12).

Per model step and particle::

    value = (1 - eps) * reward_map(r) + eps * phi(var)

with ``var`` the ensemble disagreement of eq. 3.1 at that step. The trajectory
sampler sums the values over the horizon and averages them over particles.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

MAPS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "identity": lambda x: x,
    "log1p": torch.log1p,  # the thesis's default phi (4.1): tames compounding disagreement
    "sqrt": torch.sqrt,
    "tanh": torch.tanh,
}


class ExplorationObjective:
    """eps-weighted sum of the mapped task reward and the mapped disagreement.

    Args:
        uncertainty_map: name of phi in :data:`MAPS`.
        reward_map: name of the map applied to the reward.
        epsilon: the weight in [0, 1]; updated after every model training (eq. 3.2).

    ``enabled = False`` switches exploration off (the policy pi_u of the
    ``explore-policy`` agent plans on the reward alone); so does ``epsilon = 0``,
    in which case no disagreement is computed at all and the planner scores
    exactly what PETS scores.
    """

    def __init__(self, uncertainty_map: str = "log1p", reward_map: str = "identity", epsilon: float = 1.0):
        for name in (uncertainty_map, reward_map):
            if name not in MAPS:
                raise ValueError(f"unknown map '{name}' (allowed: {', '.join(MAPS)})")
        self.phi, self.reward_map = MAPS[uncertainty_map], MAPS[reward_map]
        self.epsilon = float(epsilon)
        self.enabled = True

    @property
    def needs_disagreement(self) -> bool:
        return self.enabled and self.epsilon > 0

    def __call__(self, reward: torch.Tensor, disagreement: torch.Tensor | None) -> torch.Tensor:
        """reward (N,), disagreement (N,) or None -> per-step value (N,)."""
        if not self.enabled:
            return reward
        if disagreement is None or self.epsilon == 0:
            return self.reward_map(reward)
        return (1 - self.epsilon) * self.reward_map(reward) + self.epsilon * self.phi(disagreement)
