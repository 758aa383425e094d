"""The CPU allocator setting training runs with: `keep_freed_memory` (glibc's ``mallopt``)."""
from __future__ import annotations

import ctypes


def keep_freed_memory() -> bool:
    """glibc only: serve every allocation from the heap (``M_MMAP_MAX`` 0) and never trim it
    (``M_TRIM_THRESHOLD`` 2 GiB), so a freed tensor's pages are reused by the next one instead of
    being returned to the kernel and faulted in, zero-filled, again (by default glibc maps blocks
    above 32 MiB, such as every ``(B, M, K, C)`` tensor at batch 16, fresh each time). An A/B in fresh
    processes (`benchmarks/allocator_ab.py`, `benchmarks/results/train.md`): the paper network at
    batch 16 takes about 1.5x less CPU a step with it (a million page faults a step spared) and
    holds 0.6-0.8 GiB more at its peak; the quick run's tensors stay below the threshold and it
    makes no measurable difference there. So `train` calls it on every CPU run. The same as
    ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=2147483647`` in the environment. False where
    unavailable (not glibc)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_max = -1, -4
        return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**31 - 1))
    except (OSError, AttributeError):
        return False
