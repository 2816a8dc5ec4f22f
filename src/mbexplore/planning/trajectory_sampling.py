"""Trajectory sampling: score action sequences by imagined returns (PETS 4; thesis 2.4.3).

Each of the ``P`` candidate sequences is rolled out from the current
observation by ``num_particles`` particles through the dynamics model; a
particle's return is the sum over the horizon of its per-step values up to and
including the step at which it terminates (nothing after it), and a sequence's
value is the mean over its particles.

For PETS the per-step value is the task reward ``r(a, s')``. With an
exploration objective it is ``(1 - eps) * reward_map(r) + eps * phi(var)``
(thesis Alg. 3.1 line 12, eq. 3.3), with ``var`` the ensemble disagreement of
eq. 3.1 at that particle's model step.
"""

from __future__ import annotations

from typing import Protocol

import torch

from mbexplore.models.dynamics import DynamicsModel
from mbexplore.tasks.base import RewardFn, TerminationFn


class StepObjective(Protocol):
    """Combines the task reward with the disagreement into one per-step value."""

    @property
    def needs_disagreement(self) -> bool: ...

    def __call__(self, reward: torch.Tensor, disagreement: torch.Tensor | None) -> torch.Tensor: ...


class TrajectorySampler:
    """Evaluates populations of action sequences on the learned model.

    Args:
        model: the dynamics model (its ``propagation`` decides the member dealing).
        reward_fn / termination_fn: the task's planning functions of ``(action, next_obs)``.
        num_particles: particles per candidate sequence.
        generator: source of every random draw of the rollouts.
        step_objective: the exploration objective; None plans on the reward alone (PETS).
    """

    def __init__(
        self,
        model: DynamicsModel,
        reward_fn: RewardFn,
        termination_fn: TerminationFn,
        num_particles: int,
        generator: torch.Generator,
        step_objective: StepObjective | None = None,
    ):
        self.model = model
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        self.num_particles = num_particles
        self.generator = generator
        self.step_objective = step_objective

    @torch.inference_mode()
    def evaluate(self, obs: torch.Tensor, action_sequences: torch.Tensor) -> torch.Tensor:
        """obs: (O,) the current observation; action_sequences: (P, H, A) -> values (P,)."""
        with self.model.frozen_weights():  # no training between the model steps of one evaluation
            return self._evaluate(obs, action_sequences)

    def _evaluate(self, obs: torch.Tensor, action_sequences: torch.Tensor) -> torch.Tensor:
        population, horizon, _ = action_sequences.shape
        n = population * self.num_particles
        # Particle k belongs to candidate k // num_particles.
        states = obs.to(action_sequences.dtype).expand(n, -1)
        # (H, N, A): each model step's actions contiguous (a strided (N, A) slice of (N, H, A)
        # made the reward's ||a||^2 several times slower).
        actions = action_sequences.transpose(0, 1).repeat_interleave(self.num_particles, dim=1).contiguous()
        fixed = self.model.propagation == "fixed_model"
        assignment = self.model.draw_assignment(n, self.generator) if fixed else None
        objective = self.step_objective
        with_disagreement = objective is not None and objective.needs_disagreement
        total = torch.zeros(n, dtype=states.dtype, device=states.device)
        alive = torch.ones(n, dtype=torch.bool, device=states.device)
        for t in range(horizon):
            action = actions[t]
            # At t = 0 all particles of a candidate share state and action, so the
            # model may run once per candidate where that saves evaluations
            # (DynamicsModel.step, `repeats`).
            states, disagreement = self.model.step(
                states, action, self.generator, assignment=assignment, with_disagreement=with_disagreement,
                repeats=self.num_particles if t == 0 else 1,
            )
            reward = self.reward_fn(action, states).squeeze(-1)
            value = reward if objective is None else objective(reward, disagreement)
            # A terminated particle earns nothing after the step that ended it.
            total = total + torch.where(alive, value, 0.0)  # (a float64 reward promotes the returns, as before)
            alive.logical_and_(self.termination_fn(action, states).squeeze(-1).logical_not())
        return total.view(population, self.num_particles).mean(dim=1)
