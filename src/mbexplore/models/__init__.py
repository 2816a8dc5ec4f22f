"""Models: the probabilistic ensemble, the dynamics model around it, and its trainer."""

from mbexplore.models.dynamics import PROPAGATIONS, DynamicsModel
from mbexplore.models.ensemble import GaussianEnsemble
from mbexplore.models.normalizer import Normalizer
from mbexplore.models.trainer import EnsembleTrainer, FitResult

__all__ = ["PROPAGATIONS", "DynamicsModel", "EnsembleTrainer", "FitResult", "GaussianEnsemble", "Normalizer"]
