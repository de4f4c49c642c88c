"""Keep freed heap memory inside the process instead of handing it back to the operating system.

PyTorch's CPU tensors come from malloc. glibc serves large blocks with mmap and trims the heap's
top, so memory that a planner decision or a training step frees goes back to the kernel, and the
next one faults it in again, page by page. On a virtual machine that reports free pages to its
host (virtio-balloon free page reporting) that memory is taken away within seconds, and faulting
it back costs about 3 s per GiB: measured on this project's 2-core VM (benchmarks/bench_memory.py),
touching a freed 512 MiB block again took 0.07 s at once and 1.40 s five seconds later (kept: 0.03
and 0.04). In one process, Walker2d planner decisions (10 envs x 64 candidates) 5 s apart took 8.69
s with glibc's defaults and 7.98 s with freed memory kept; back to back, as in an evaluation, the
same (7.75 and 7.98: malloc reuses the blocks before the host takes them).

:func:`keep_freed_memory` raises glibc's mmap and trim thresholds once per process, so freed blocks
stay in malloc's free lists and are reused; the process keeps its peak heap. Elsewhere (not glibc)
it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 1 << 30  # blocks below 1 GiB come from the heap (and return to it)
TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int: never trim below ~2 GiB of free top

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Apply the thresholds (idempotent). Returns whether glibc accepted them."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # musl and other libcs have no mallopt
            return False
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied
