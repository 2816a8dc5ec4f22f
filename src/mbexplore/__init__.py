"""mbexplore: sample-efficient model-based RL.

PETS (probabilistic ensembles, trajectory sampling, CEM model-predictive
control) extended with exploration guided by the ensemble's disagreement,
weighted against the task reward by an adaptive epsilon (the thesis in
``shared/seed/thesis.md``).

The Python API in one place::

    from mbexplore import ExperimentConfig, Task, load_config, train
"""

from mbexplore import _torch_workarounds  # noqa: F401  (first: applied before anything runs on torch's threads)
from mbexplore.config import ConfigError, ExperimentConfig, load_config
from mbexplore.runner.api import resume_run, start_run, train
from mbexplore.runner.loop import RunInterrupted
from mbexplore.tasks import TASKS, Task, get_task
from mbexplore.tasks.base import no_termination

__version__ = "0.1.0"

__all__ = [
    "TASKS",
    "ConfigError",
    "ExperimentConfig",
    "RunInterrupted",
    "Task",
    "get_task",
    "load_config",
    "no_termination",
    "resume_run",
    "start_run",
    "train",
]
