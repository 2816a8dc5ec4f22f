"""Tasks: a gymnasium environment plus torch reward/termination for planning.

``get_task(name, trial_length)`` builds one; ``TASKS`` lists what exists.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym

from mbexplore.tasks.base import Task
from mbexplore.tasks.cartpole import cartpole_task

TASKS: dict[str, Callable[[int], Task]] = {
    "cartpole": cartpole_task,
}
"""Task name -> factory taking the trial length (time limit) in steps."""


def get_task(name: str, trial_length: int) -> Task:
    """Build the task ``name`` with episodes of at most ``trial_length`` steps."""
    if name not in TASKS:
        raise KeyError(f"unknown task '{name}' (allowed: {', '.join(TASKS)})")
    return TASKS[name](trial_length)


def _register_with_gymnasium() -> None:
    if "mbexplore/ContinuousCartPole-v0" not in gym.registry:
        gym.register(
            id="mbexplore/ContinuousCartPole-v0",
            entry_point="mbexplore.tasks.cartpole:ContinuousCartPoleEnv",
            max_episode_steps=200,
        )


_register_with_gymnasium()

__all__ = ["TASKS", "Task", "get_task"]
