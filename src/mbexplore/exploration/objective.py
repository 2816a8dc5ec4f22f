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
"""The maps by name, as applied to the disagreement (phi): its input is a variance, never negative."""


def _mirrored(transform: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[torch.Tensor], torch.Tensor]:
    """``sign(x) * f(|x|)``: ``f`` itself for x >= 0, mirrored (odd) below 0."""
    return lambda x: transform(x.abs()).copysign(x)


# Task rewards can be negative (half-cheetah's control cost, the reacher's
# distance): log1p and sqrt would give NaN there, which CEM would silently
# rank last. Mirrored they stay monotone, so a better reward still scores higher.
REWARD_MAPS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    name: _mirrored(f) if name in ("log1p", "sqrt") else f for name, f in MAPS.items()
}


class ExplorationObjective:
    """eps-weighted sum of the mapped task reward and the mapped disagreement.

    Args:
        uncertainty_map: name of phi in :data:`MAPS`.
        reward_map: name of the map applied to the reward (:data:`REWARD_MAPS`).
        epsilon: the weight in [0, 1]; updated after every model training (eq. 3.2).

    With ``epsilon = 0`` no disagreement is computed at all and, with the
    identity reward map, the planner scores exactly what PETS scores. (The
    ``explore-policy`` agent's pi_u plans with no objective: the reward alone.)
    """

    def __init__(self, uncertainty_map: str = "log1p", reward_map: str = "identity", epsilon: float = 1.0):
        for name in (uncertainty_map, reward_map):
            if name not in MAPS:
                raise ValueError(f"unknown map '{name}' (allowed: {', '.join(MAPS)})")
        self.phi, self.reward_map = MAPS[uncertainty_map], REWARD_MAPS[reward_map]
        self.epsilon = float(epsilon)

    @property
    def needs_disagreement(self) -> bool:
        return self.epsilon > 0

    def __call__(self, reward: torch.Tensor, disagreement: torch.Tensor | None) -> torch.Tensor:
        """reward (N,), disagreement (N,) or None -> per-step value (N,)."""
        if disagreement is None or self.epsilon == 0:
            return self.reward_map(reward)
        return (1 - self.epsilon) * self.reward_map(reward) + self.epsilon * self.phi(disagreement)
