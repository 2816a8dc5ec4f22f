"""The replay buffer of real transitions, a ring of fixed capacity."""

from __future__ import annotations

import numpy as np

FIELDS = ("obs", "action", "next_obs", "reward", "terminated", "truncated")


class ReplayBuffer:
    """Stores ``(obs, action, next_obs, reward, terminated, truncated)`` transitions.

    ``terminated`` (a terminal state: the model should learn it) and
    ``truncated`` (a time limit: nothing happened to the system) are kept
    apart. When full, the oldest transitions are overwritten; :meth:`arrays`
    returns the stored ones oldest first.
    """

    def __init__(self, capacity: int, obs_dim: int, action_dim: int):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.action = np.zeros((capacity, action_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=bool)
        self.truncated = np.zeros(capacity, dtype=bool)
        self.cursor = 0  # where the next transition goes
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, next_obs, reward: float, terminated: bool, truncated: bool) -> None:
        i = self.cursor
        self.obs[i], self.action[i], self.next_obs[i] = obs, action, next_obs
        self.reward[i], self.terminated[i], self.truncated[i] = reward, terminated, truncated
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _order(self) -> np.ndarray:
        if self.size < self.capacity:
            return np.arange(self.size)
        return (np.arange(self.capacity) + self.cursor) % self.capacity

    def arrays(self) -> dict[str, np.ndarray]:
        """The stored transitions, oldest first, as copies: field -> (size, ...)."""
        order = self._order()
        return {name: getattr(self, name)[order] for name in FIELDS}

    def state_dict(self) -> dict:
        return {"capacity": self.capacity, "cursor": self.cursor, "size": self.size, **self.arrays()}

    def load_state_dict(self, state: dict) -> None:
        size = state["size"]
        if size > self.capacity:
            raise ValueError(f"the checkpoint's buffer holds {size} transitions, more than the capacity {self.capacity}")
        for name in FIELDS:
            getattr(self, name)[:size] = state[name]
        self.size = size
        self.cursor = size % self.capacity
