"""mbexplore/_torch_workarounds.py: oneMKL VML's first-call race (pytorch/pytorch#188792)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from mbexplore import _torch_workarounds

RACY = ("exp", "log", "sin", "cos", "sqrt")  # seen returning low-accuracy values here on a first 2-thread call


def test_the_warm_up_calls_each_function_on_one_value_of_each_dtype(monkeypatch):
    calls = []
    for name in _torch_workarounds.VML_FUNCTIONS:
        original = getattr(torch, name)
        monkeypatch.setattr(torch, name, lambda x, _name=name, _f=original: (calls.append((_name, x.dtype, x.numel())), _f(x))[1])
    _torch_workarounds.warm_up_vml_dispatch()
    assert set(RACY) <= set(_torch_workarounds.VML_FUNCTIONS)
    assert sorted(map(str, calls)) == sorted(str((name, dtype, 1)) for name in _torch_workarounds.VML_FUNCTIONS
                                   for dtype in (torch.float32, torch.float64))


_FIRST_CALLS = """
import torch
x = torch.rand(700, 6, generator=torch.Generator().manual_seed(1)) * 0.8 + 0.1
import mbexplore  # noqa: F401
torch.set_num_threads(2)
bad = 0
for name in {racy!r}:
    fn = getattr(torch, name)
    y = fn(x)  # the first call of fn in this process on 4,200 values: split over 2 threads
    bad += int(not torch.equal(y, torch.stack([fn(row) for row in x])))  # rows of 6: one thread
print(bad)
"""


@pytest.mark.expensive
def test_first_parallel_calls_in_fresh_processes_are_exact():
    """The race itself: 40 fresh processes, each calling exp, log, sin, cos and sqrt for the first
    time on 2 threads after importing mbexplore. Without the warm-up about 1 such call in 10 had
    one thread's half wrong here (13 of 125), so a broken warm-up fails this almost surely."""
    script = _FIRST_CALLS.format(racy=RACY)
    wrong = 0
    for _ in range(40):
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
        wrong += int(done.stdout.strip().splitlines()[-1])
    assert wrong == 0
