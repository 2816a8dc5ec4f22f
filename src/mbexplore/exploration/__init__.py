"""Exploration by ensemble disagreement (thesis ch. 3): the objective, eps and D_unc."""

from mbexplore.exploration.objective import MAPS, ExplorationObjective
from mbexplore.exploration.schedule import (
    EpsilonSchedule,
    UncertaintySampling,
    adaptive_frequency,
    steps_after_random_trial,
)

__all__ = ["MAPS", "EpsilonSchedule", "ExplorationObjective", "UncertaintySampling", "adaptive_frequency",
           "steps_after_random_trial"]
