"""What the MuJoCo tasks share: the optional dependency, and exact snapshots of their envs.

Nothing here imports ``mujoco`` at module level: the tasks (their torch reward,
termination and preprocessing) exist without it, and only building an
environment needs it. Without it, building one raises
:class:`~mbexplore.config.ConfigError` with the one line that says what to install.
"""

from __future__ import annotations

import copy
import importlib.util
import os
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np

from mbexplore.config import ConfigError

INSTALL_HINT = "pip install 'mbexplore[mujoco]'"
"""How to get what the MuJoCo tasks need (the ``mujoco`` extra of pyproject.toml)."""


def mujoco_available() -> bool:
    """Whether the ``mujoco`` package can be imported (checked without importing it)."""
    try:
        return importlib.util.find_spec("mujoco") is not None
    except (ImportError, ValueError):
        return False


def mujoco_envs(task: str) -> ModuleType:
    """The module of the MuJoCo environments, or ConfigError naming the install command."""
    try:
        import mujoco  # noqa: F401

        from mbexplore.tasks import mujoco_envs as module
    except ImportError as err:
        raise ConfigError(
            f"task {task} needs MuJoCo, which is not installed ({err.name or err}): {INSTALL_HINT}"
        ) from None
    except RuntimeError as err:  # `import mujoco` refuses a MUJOCO_GL it does not know
        if "MUJOCO_GL" not in str(err):
            raise
        raise ConfigError(
            f"task {task}: MuJoCo does not start with MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r} ({err}); "
            "unset MUJOCO_GL, or set it to egl or osmesa (headless) or glfw"
        ) from None
    return module


def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        env = env.env
    return None


def save_mujoco_env_state(env: gym.Env) -> dict[str, Any]:
    """Everything that decides the future of a MuJoCo task env, as plain arrays.

    The simulator's full integration state (``mj_getState`` with
    ``mjSTATE_INTEGRATION``: time, qpos, qvel, act, warm start, controls,
    applied forces, mocap poses, ...), the env's ``np_random`` (resets draw from
    it), the TimeLimit's elapsed steps, and what the env keeps outside the
    simulator (``extra_state()``: the cheetah's last velocity, the reacher's goal).
    """
    import mujoco

    base = env.unwrapped
    kind = mujoco.mjtState.mjSTATE_INTEGRATION
    physics = np.empty(mujoco.mj_stateSize(base.model, kind), dtype=np.float64)
    mujoco.mj_getState(base.model, base.data, physics, kind)
    limit = _time_limit(env)
    return {
        "physics": physics,
        "np_random": copy.deepcopy(base.np_random.bit_generator.state),
        "np_random_seed": base.np_random_seed,
        "elapsed_steps": None if limit is None else limit._elapsed_steps,
        "extra": copy.deepcopy(base.extra_state()),
    }


def load_mujoco_env_state(env: gym.Env, state: dict[str, Any]) -> gym.Env:
    """Restore :func:`save_mujoco_env_state` into ``env`` (a fresh one or the same); returns it."""
    import mujoco

    base = env.unwrapped
    mujoco.mj_setState(base.model, base.data, np.asarray(state["physics"], dtype=np.float64),
                       mujoco.mjtState.mjSTATE_INTEGRATION)
    # Derived quantities (positions of sites, contacts) for rendering and
    # inspection; mj_forward reads the state and writes none of it.
    mujoco.mj_forward(base.model, base.data)
    rng_state = state["np_random"]
    rng = np.random.Generator(getattr(np.random, rng_state["bit_generator"])())
    rng.bit_generator.state = copy.deepcopy(rng_state)
    base.np_random = rng
    base._np_random_seed = state["np_random_seed"]
    limit = _time_limit(env)
    if limit is not None:
        limit._elapsed_steps = state["elapsed_steps"]
    base.load_extra_state(copy.deepcopy(state["extra"]))
    return env
