"""Keep freed heap memory inside the process instead of handing it back to the operating system.

PyTorch's CPU tensors come from malloc. glibc serves large blocks with mmap and trims the heap's
top, so memory that a planner decision or a training step frees goes back to the kernel, and the
next one faults it in again, page by page. On a virtual machine that reports free pages to its
host (virtio-balloon free page reporting) that memory is taken away within seconds and is slow to
fault back, so decisions spaced seconds apart pay for it; back to back they do not, as malloc
reuses the blocks first (docs/performance.md).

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
