"""Data: the replay buffer of real transitions."""

from mbexplore.data.replay_buffer import ReplayBuffer

__all__ = ["ReplayBuffer"]
