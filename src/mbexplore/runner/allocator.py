"""Keep freed memory in the process, so planning's temporaries do not refault.

One planning step allocates and frees the same few megabyte-sized tensors
dozens of times (CEM samples, particle states, member outputs). glibc's
malloc hands allocations above its mmap threshold straight back to the kernel
when they are freed and trims the top of the heap past its trim threshold, so
the next step's allocation of the same size is fresh memory again, zeroed by
the kernel one 4 KiB page fault at a time. Measured at the cart-pole
exploration preset (bf16, 2 threads, preallocated hidden activations
already): 18,000 page faults (75 MB) per environment step and 1.85 s per
step by default; 11 faults and 1.64 s with the thresholds raised.

``keep_freed_memory`` raises both thresholds once per process. The cost is
that the process keeps up to the peak of its transient memory instead of
returning it; on other C libraries (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import sys

# From glibc's malloc.h.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 * 2**20  # glibc's upper limit on 64-bit systems
TRIM_THRESHOLD_BYTES = 1 * 2**30

_done = False


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds; True where they were set (Linux/glibc)."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        # The process's own symbols: on Linux they include the C library's, with
        # no search for it (ctypes.util.find_library may start ldconfig).
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    _done = ok
    return ok
