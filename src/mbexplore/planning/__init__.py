"""Planning: the CEM optimizer, trajectory-sampling evaluation, and the agents that act."""

from mbexplore.planning.agents import MPCAgent, RandomAgent
from mbexplore.planning.cem import CEMOptimizer
from mbexplore.planning.icem import ICEMOptimizer
from mbexplore.planning.trajectory_sampling import TrajectorySampler

__all__ = ["CEMOptimizer", "ICEMOptimizer", "MPCAgent", "RandomAgent", "TrajectorySampler"]
