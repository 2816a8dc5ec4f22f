"""What a task is: a gymnasium environment plus the pieces the planner needs.

The planner never calls the real environment. It predicts next observations
with the learned model and scores them with the task's reward and termination
written as pure torch functions of ``(action, next_obs)`` (mbrl-lib's
convention), so they run on whole batches of imagined particles at once.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import torch

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``reward(action (N, A), next_obs (N, O)) -> (N, 1)`` float."""
TerminationFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``termination(action (N, A), next_obs (N, O)) -> (N, 1)`` bool."""
ObsTransform = Callable[[torch.Tensor], torch.Tensor]
"""``transform(obs (N, O)) -> model input features (N, I)``."""


def no_termination(action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """For tasks that only end at their time limit: never terminated, shape (N, 1)."""
    return torch.zeros(next_obs.shape[0], 1, dtype=torch.bool, device=next_obs.device)


def identity_obs(obs: torch.Tensor) -> torch.Tensor:
    return obs


class ObsFeatureBlocks:
    """An observation transform whose features are column blocks laid side by side.

    ``blocks(obs)`` returns the blocks, (N, w_i) each (slices of ``obs`` or new columns such
    as ``sin(obs[:, 2:3])``); calling the transform concatenates them, (N, sum w_i). A dealt
    model step on a native forward (``DynamicsModel.step``) reads the blocks where they are
    instead (one pass that also normalizes and deals them), so the concatenation, which for
    HalfCheetah's 4,000 planning particles cost more than the transform's sin and cos, is never
    made in planning. Both give the same values.
    """

    def __init__(self, blocks: Callable[[torch.Tensor], list[torch.Tensor]]):
        self.blocks = blocks
        self.__doc__ = blocks.__doc__

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.cat(self.blocks(obs), dim=-1)

    def __repr__(self) -> str:
        return f"ObsFeatureBlocks({self.blocks.__qualname__})"


def pickle_env_state(env: gym.Env) -> bytes:
    """Default snapshot of an environment for exact resume: the whole object.

    Works for pure-Python environments (their physics state, step counter and
    ``np_random`` all live in the object). Tasks whose simulator state does not
    pickle provide their own ``save_env_state`` / ``load_env_state``.
    """
    return pickle.dumps(env)


def unpickle_env_state(env: gym.Env, state: bytes) -> gym.Env:
    return pickle.loads(state)


@dataclass(frozen=True)
class Task:
    """A task: its environment factory and the planner's view of it.

    Attributes:
        name: the task's name on the command line.
        make_env: builds a fresh environment, with the time limit applied.
        reward_fn: planning reward, equal to the environment's reward on real transitions
            (cart-pole's is 0 on the terminating step, where its environment pays 1, as
            in the thesis's code).
        termination_fn: planning termination, equal to the environment's ``terminated``.
        obs_dim / action_dim: sizes of observations and actions.
        obs_to_model_input: preprocessing of observations into model input features.
        no_delta_dims: observation dims whose model target is the next value itself,
            not ``next - current`` (SPEC ``no_delta_list``).
        reward_variants: named alternative rewards (transfer tasks, thesis 5.5).
        description: one line for ``mbexplore tasks``.
        save_env_state / load_env_state: snapshot and restore an environment exactly
            (exact resume); the default pickles the whole object.
        make_variant_env: builds an environment whose reward is the named reward
            variant's, so that a variant can be trained on (:meth:`for_variant`);
            None when the task's variants are for planning only.
    """

    name: str
    make_env: Callable[[], gym.Env]
    reward_fn: RewardFn
    termination_fn: TerminationFn
    obs_dim: int
    action_dim: int
    obs_to_model_input: ObsTransform = identity_obs
    no_delta_dims: tuple[int, ...] = ()
    reward_variants: Mapping[str, RewardFn] = field(default_factory=dict)
    description: str = ""
    save_env_state: Callable[[gym.Env], Any] = pickle_env_state
    load_env_state: Callable[[gym.Env, Any], gym.Env] = unpickle_env_state
    make_variant_env: Callable[[str], gym.Env] | None = None

    @property
    def model_input_obs_dim(self) -> int:
        """Width of ``obs_to_model_input`` applied to one observation."""
        return int(self.obs_to_model_input(torch.zeros(1, self.obs_dim)).shape[-1])

    def variant_name(self, variant: str) -> str:
        """The one spelling of a variant that names it in run directories and evaluation.csv
        (a family of variants may accept several, e.g. ``velocity_4.0`` for ``velocity_4``)."""
        canonical = getattr(self.reward_variants, "canonical", None)
        return canonical(variant) if canonical is not None else variant

    def reward(self, variant: str | None = None) -> RewardFn:
        """The reward to plan with: the task's own, or a named transfer variant."""
        if variant is None or variant == "default":
            return self.reward_fn
        if variant not in self.reward_variants:
            allowed = ", ".join(["default", *self.reward_variants])
            raise KeyError(f"unknown reward variant '{variant}' for {self.name} (allowed: {allowed})")
        return self.reward_variants[variant]

    def for_variant(self, variant: str | None) -> "Task":
        """This task with a reward variant as its own reward, to train on it.

        Planning (``reward_fn``) and the environment (``make_env``) both use the
        variant's reward; termination, dims and preprocessing stay the task's.
        The result is named ``<task>:<variant>``, as on the command line.
        ``None`` or ``"default"`` returns the task itself. KeyError for an unknown
        variant; ValueError for a task without ``make_variant_env``.
        """
        if variant is None or variant == "default":
            return self
        variant = self.variant_name(variant)
        reward_fn = self.reward(variant)
        if self.make_variant_env is None:
            raise ValueError(
                f"task {self.name} cannot train on its reward variant '{variant}': it has no environment that pays "
                "it (Task.make_variant_env); evaluate with it instead (mbexplore evaluate --task)"
            )
        make_variant_env = self.make_variant_env
        return replace(
            self,
            name=f"{self.name}:{variant}",
            make_env=lambda: make_variant_env(variant),
            reward_fn=reward_fn,
        )
