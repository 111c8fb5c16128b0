"""Large array work split across cores: NumPy releases the GIL inside its loops.

Used by the server's folds and merges and by the shared-memory copies of the
client. Each element is handled by exactly one range, in the same way as one
plain loop would, so results do not depend on the split.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np

from rlps.tuning import PARALLEL_MIN

THREADS = max(1, min(4, os.cpu_count() or 1))
_pool: ThreadPoolExecutor | None = None


def ranges(n: int, min_n: int = PARALLEL_MIN) -> list[tuple[int, int]]:
    parts = THREADS if n >= min_n else 1
    step = max(1, -(-n // parts))
    return [(i, min(n, i + step)) for i in range(0, n, step)] or [(0, 0)]


def parallel(n: int, fn: Callable[[int, int], object], min_n: int = PARALLEL_MIN) -> list:
    """fn(start, stop) over [0, n), in parallel ranges from min_n elements; the results in order."""
    global _pool
    parts = ranges(n, min_n)
    if len(parts) == 1:
        return [fn(*parts[0])]
    if _pool is None:
        _pool = ThreadPoolExecutor(THREADS, thread_name_prefix="rlps-par")
    return list(_pool.map(lambda r: fn(*r), parts))


def copy_bytes(dst: memoryview, src: memoryview) -> None:
    """dst[:] = src for two equally long byte views, on every core from PARALLEL_MIN float32
    elements' worth of bytes (below it the hand-offs cost more than the second core gives).
    Below that, one memoryview assignment: a single memcpy, where NumPy's dispatch costs more
    than a small copy itself when its code is not in the cache."""
    if len(src) < PARALLEL_MIN * 4:
        memoryview(dst).cast("B")[:] = memoryview(src).cast("B")
        return
    d = np.frombuffer(dst, np.uint8)
    s = np.frombuffer(src, np.uint8)
    parallel(len(s), lambda lo, hi: np.copyto(d[lo:hi], s[lo:hi]), PARALLEL_MIN * 4)
