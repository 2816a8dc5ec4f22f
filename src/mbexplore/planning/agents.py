"""Agents that act in the real environment: the MPC planner and a uniform-random agent."""

from __future__ import annotations

import time

import numpy as np
import torch

from mbexplore.planning.cem import CEMOptimizer
from mbexplore.planning.trajectory_sampling import TrajectorySampler


class RandomAgent:
    """Uniform random actions in the box ``[low, high]``, from an explicit numpy generator."""

    def __init__(self, low: np.ndarray, high: np.ndarray, rng: np.random.Generator):
        self.low, self.high, self.rng = low, high, rng
        self.last_planning_time = 0.0

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(self.low, self.high).astype(np.float32)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


class MPCAgent:
    """Model-predictive control: replan every step, execute the first action (thesis 2.4.2).

    The agent owns the warm start (Alg. 2.2 line 3, mu_t <- mu_{t-1}): after each
    plan the optimizer's warm-start sequence (the returned plan; iCEM's mean) is
    shifted by one step and the freed last step is filled with the middle of the
    action range, as mbrl-lib's trajectory optimizer does. ``reset`` forgets the
    plan at the start of an episode.
    """

    def __init__(
        self,
        optimizer: CEMOptimizer,
        sampler: TrajectorySampler,
        horizon: int,
        device: torch.device,
    ):
        self.optimizer, self.sampler = optimizer, sampler
        self.horizon, self.device = horizon, device
        self.midpoint = ((optimizer.lower_bound + optimizer.upper_bound) / 2).to(device)
        self.plan = self.midpoint.expand(horizon, -1).clone()
        self.last_planning_time = 0.0

    def reset(self) -> None:
        self.plan = self.midpoint.expand(self.horizon, -1).clone()
        if hasattr(self.optimizer, "reset"):
            self.optimizer.reset()  # iCEM forgets the elites it carries across steps

    @torch.inference_mode()
    def plan_actions(self, obs: np.ndarray) -> torch.Tensor:
        """The optimized action sequence (H, A) from ``obs``; also advances the warm start."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        plan = self.optimizer.optimize(
            lambda population: self.sampler.evaluate(obs_t, population), self.plan, self.sampler.generator
        )
        warm = self.optimizer.warm_start_source(plan)
        self.plan = torch.cat([warm[1:], self.midpoint.unsqueeze(0)])
        return plan

    def act(self, obs: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        action = self.plan_actions(obs)[0].cpu().numpy().astype(np.float32)
        self.last_planning_time = time.perf_counter() - start
        return action

    def state_dict(self) -> dict:
        state = {"plan": self.plan.cpu()}
        if hasattr(self.optimizer, "state_dict"):
            state["optimizer"] = self.optimizer.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.plan = state["plan"].to(self.device)
        if "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
