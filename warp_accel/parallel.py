"""Splitting a CPU launch over a persistent thread pool. Warp's CPU device runs one launch on one
host thread and releases the GIL, so launches on disjoint sub-ranges from several threads run in
parallel. Modules must be loaded before (Accel does it at build time)."""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

_pools: dict[int, ThreadPoolExecutor] = {}
_lock = threading.Lock()


def default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _get_pool(n):
    with _lock:
        if n not in _pools:
            _pools[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix=f"warp-accel-{n}")
        return _pools[n]


def run_chunks(fn, n: int, threads=None, min_chunk: int = 256):
    """Calls fn(a, b) over [0, n) split into contiguous chunks, one per thread."""
    if n <= 0:
        return
    if threads is None:
        threads = default_threads()
    if not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive int or None, got {threads!r}")
    # more chunks than threads balances rays of uneven cost
    chunks = 1 if threads == 1 else min(threads * 16, max(1, n // min_chunk))
    if chunks <= 1:
        fn(0, n)
        return
    bounds = [n * i // chunks for i in range(chunks + 1)]
    pool = _get_pool(threads)
    futures = [pool.submit(fn, bounds[i], bounds[i + 1]) for i in range(chunks) if bounds[i + 1] > bounds[i]]
    for f in futures:
        f.result()
