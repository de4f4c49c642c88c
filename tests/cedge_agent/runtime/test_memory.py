"""keep_freed_memory: freed blocks stay in the process (glibc), so they are not faulted in again."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

SCRIPT = r"""
import sys
import numpy as np
if sys.argv[1] == "keep":
    from cedge_agent.runtime.memory import keep_freed_memory
    assert keep_freed_memory() and keep_freed_memory()  # idempotent
def rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20
base = rss_mib()
a = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
del a
print(rss_mib() - base)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="the thresholds are glibc's malloc's; /proc is Linux's")
def test_freed_memory_stays_resident_only_with_the_thresholds_raised():
    def resident_after_free(mode: str) -> float:
        out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True)
        return float(out.stdout.strip())

    # glibc's default mmaps a 64 MiB block and unmaps it at free; kept, it stays in the heap
    assert resident_after_free("default") < 16
    assert resident_after_free("keep") > 48
