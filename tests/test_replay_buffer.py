"""Unit tests for the ring replay buffer (mbexplore.data.replay_buffer)."""

from __future__ import annotations

import numpy as np
import pytest

from mbexplore.data.replay_buffer import FIELDS, ReplayBuffer

OBS, ACT = 3, 2


def _transition(i: int):
    """Transition number i, recognizable in every field."""
    obs = np.full(OBS, i, dtype=np.float32)
    action = np.full(ACT, -i, dtype=np.float32)
    next_obs = obs + 0.5
    return obs, action, next_obs, float(10 * i), i % 3 == 0, i % 5 == 0


def _fill(buffer: ReplayBuffer, start: int, stop: int) -> None:
    for i in range(start, stop):
        buffer.add(*_transition(i))


def _check_ids(buffer: ReplayBuffer, ids: list[int]) -> None:
    arrays = buffer.arrays()
    assert set(arrays) == set(FIELDS)
    ids_arr = np.array(ids)
    np.testing.assert_array_equal(arrays["obs"][:, 0], ids_arr.astype(np.float32))
    np.testing.assert_array_equal(arrays["action"][:, 1], -ids_arr.astype(np.float32))
    np.testing.assert_array_equal(arrays["next_obs"], arrays["obs"] + 0.5)
    np.testing.assert_array_equal(arrays["reward"], 10 * ids_arr.astype(np.float32))
    np.testing.assert_array_equal(arrays["terminated"], ids_arr % 3 == 0)
    np.testing.assert_array_equal(arrays["truncated"], ids_arr % 5 == 0)


def test_add_and_len():
    """len counts added transitions; arrays returns them in insertion order with the right shapes."""
    buffer = ReplayBuffer(10, OBS, ACT)
    assert len(buffer) == 0
    assert all(v.shape[0] == 0 for v in buffer.arrays().values())
    _fill(buffer, 0, 4)
    assert len(buffer) == 4
    arrays = buffer.arrays()
    assert arrays["obs"].shape == (4, OBS) and arrays["action"].shape == (4, ACT)
    assert arrays["reward"].shape == (4,) and arrays["terminated"].dtype == bool
    _check_ids(buffer, [0, 1, 2, 3])


def test_wrap_around_keeps_newest_oldest_first():
    """Past capacity the oldest transitions are overwritten; arrays() gives the newest `capacity`, oldest first."""
    buffer = ReplayBuffer(5, OBS, ACT)
    _fill(buffer, 0, 13)
    assert len(buffer) == 5
    _check_ids(buffer, [8, 9, 10, 11, 12])
    _fill(buffer, 13, 15)
    _check_ids(buffer, [10, 11, 12, 13, 14])
    # Exactly full, no wrap yet.
    exact = ReplayBuffer(4, OBS, ACT)
    _fill(exact, 0, 4)
    _check_ids(exact, [0, 1, 2, 3])


def test_arrays_are_copies():
    """Mutating the returned arrays does not change the buffer."""
    buffer = ReplayBuffer(3, OBS, ACT)
    _fill(buffer, 0, 3)
    buffer.arrays()["obs"][:] = 99
    _check_ids(buffer, [0, 1, 2])


def test_state_dict_round_trip_same_capacity():
    """load_state_dict restores the contents and later adds continue in the right order."""
    src = ReplayBuffer(5, OBS, ACT)
    _fill(src, 0, 8)
    dst = ReplayBuffer(5, OBS, ACT)
    dst.load_state_dict(src.state_dict())
    assert len(dst) == 5
    _check_ids(dst, [3, 4, 5, 6, 7])
    _fill(src, 8, 10)
    _fill(dst, 8, 10)
    _check_ids(dst, [5, 6, 7, 8, 9])
    for name in FIELDS:
        np.testing.assert_array_equal(dst.arrays()[name], src.arrays()[name])


def test_state_dict_into_larger_capacity():
    """A wrapped buffer's state loads into a larger one, oldest first, and it then grows before wrapping."""
    src = ReplayBuffer(4, OBS, ACT)
    _fill(src, 0, 6)
    dst = ReplayBuffer(7, OBS, ACT)
    dst.load_state_dict(src.state_dict())
    assert len(dst) == 4
    _check_ids(dst, [2, 3, 4, 5])
    _fill(dst, 6, 9)
    assert len(dst) == 7
    _check_ids(dst, [2, 3, 4, 5, 6, 7, 8])
    _fill(dst, 9, 11)
    _check_ids(dst, [4, 5, 6, 7, 8, 9, 10])


def test_state_dict_into_smaller_capacity_raises():
    """Loading more transitions than the capacity is refused."""
    src = ReplayBuffer(6, OBS, ACT)
    _fill(src, 0, 6)
    with pytest.raises(ValueError):
        ReplayBuffer(5, OBS, ACT).load_state_dict(src.state_dict())


def test_terminated_and_truncated_stored_separately():
    """terminated and truncated are independent flags: every combination is kept as given."""
    buffer = ReplayBuffer(8, OBS, ACT)
    combos = [(False, False), (True, False), (False, True), (True, True)]
    for i, (term, trunc) in enumerate(combos):
        o, a, n, r, _, _ = _transition(i)
        buffer.add(o, a, n, r, term, trunc)
    arrays = buffer.arrays()
    np.testing.assert_array_equal(arrays["terminated"], [c[0] for c in combos])
    np.testing.assert_array_equal(arrays["truncated"], [c[1] for c in combos])


def test_invalid_capacity():
    """capacity < 1 is rejected."""
    with pytest.raises(ValueError):
        ReplayBuffer(0, OBS, ACT)
