"""Tasks: a gymnasium environment plus torch reward/termination for planning.

``get_task(name, trial_length)`` builds one; ``TASKS`` lists what exists.
``<task>:<variant>`` (e.g. ``halfcheetah:velocity_4``) is the task trained on one
of its reward variants (:meth:`Task.for_variant`).

The MuJoCo tasks (halfcheetah, walker2d, reacher) need the optional ``mujoco``
extra only to build their environments: their modules import no MuJoCo, and
``make_env`` raises :class:`~mbexplore.config.ConfigError` with the install
command where it is missing.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym

from mbexplore.config import ConfigError
from mbexplore.tasks.base import Task
from mbexplore.tasks.cartpole import cartpole_task
from mbexplore.tasks.halfcheetah import halfcheetah_task
from mbexplore.tasks.reacher import reacher_task
from mbexplore.tasks.walker2d import walker2d_task

TASKS: dict[str, Callable[[int], Task]] = {
    "cartpole": cartpole_task,
    "halfcheetah": halfcheetah_task,
    "walker2d": walker2d_task,
    "reacher": reacher_task,
}
"""Task name -> factory taking the trial length (time limit) in steps."""


def get_task(name: str, trial_length: int) -> Task:
    """Build the task ``name`` (or ``<task>:<variant>``) with episodes of at most ``trial_length`` steps."""
    base, has_variant, variant = name.partition(":")
    if base not in TASKS:
        raise KeyError(f"unknown task '{base}' (allowed: {', '.join(TASKS)})")
    task = TASKS[base](trial_length)
    if not has_variant:
        return task
    try:
        return task.for_variant(variant)
    except KeyError:
        allowed = [*task.reward_variants, *getattr(task.reward_variants, "patterns", ())]
        raise ConfigError(
            f"unknown reward variant '{variant}' for task {base} (allowed: {', '.join(allowed) or 'none'})"
        ) from None
    except ValueError as err:  # a variant the task can plan with but has no environment for
        raise ConfigError(str(err)) from None


def canonical_task_name(name: str) -> str:
    """``<task>:<variant>`` with the variant's one spelling (``halfcheetah:velocity_4.0`` ->
    ``halfcheetah:velocity_4``): one run directory per reward. Unknown names are returned as
    they are, for :func:`get_task` to refuse."""
    base, has_variant, variant = name.partition(":")
    if not has_variant or base not in TASKS:
        return name
    return f"{base}:{TASKS[base]().variant_name(variant)}"


def _register_with_gymnasium() -> None:
    if "mbexplore/ContinuousCartPole-v0" not in gym.registry:
        gym.register(
            id="mbexplore/ContinuousCartPole-v0",
            entry_point="mbexplore.tasks.cartpole:ContinuousCartPoleEnv",
            max_episode_steps=200,
        )


_register_with_gymnasium()

__all__ = ["TASKS", "Task", "get_task"]
