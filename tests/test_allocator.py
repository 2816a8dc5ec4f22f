"""runner/allocator.py: freed planning temporaries are reused, not refaulted."""

import subprocess
import sys

import pytest

# A planning step's pattern: several 16 MiB temporaries alive at once, then
# all freed. By default glibc trims the freed top of the heap (more than its
# trim threshold) and the next round faults the memory in again. Prints the
# page faults of 20 rounds after a warm-up.
PROGRAM = """
import resource, sys, torch
from mbexplore.runner.allocator import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory() and keep_freed_memory()
def one_round():
    temporaries = [torch.empty(4 * 2**20).fill_(1.0) for _ in range(4)]
    del temporaries
for _ in range(5):
    one_round()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    one_round()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", PROGRAM, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_is_reused_without_page_faults():
    assert _faults("keep") < 1000
    # The premise: by default, fresh memory faults once per 4 KiB page, up to
    # 20 x 4 x 4,096 times. In about one process of six here the heap happens
    # to lie where glibc cannot trim it and nothing faults, so up to five tries;
    # a C library that never trims has nothing to show, and the test says so.
    if not any(_faults("default") > 20 * 4096 for _ in range(5)):
        pytest.skip("this C library kept the freed memory by default too")
