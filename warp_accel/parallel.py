"""Splitting a CPU launch over a persistent thread pool. Warp's CPU device runs one launch on one
host thread and releases the GIL, so launches on disjoint, interleaved parts of a batch from several
threads run in parallel. Modules must be loaded before (Accel does it at build time)."""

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


def run_interleaved(fn, n: int, threads=None, min_per_thread: int = 8):
    """Calls fn(first, stride, count) once per thread; together the calls cover [0, n) exactly once,
    thread j taking items j, j + stride, ... Interleaving balances uneven per-item cost (the rays of
    an image region that hits geometry) with a single launch per thread, since every launch costs
    tens of microseconds of Python-side argument packing under the GIL."""
    if n <= 0:
        return
    if threads is None:
        threads = default_threads()
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise ValueError(f"threads must be a positive int or None, got {threads!r}")
    threads = max(1, min(threads, n // min_per_thread))
    if threads == 1:
        fn(0, 1, n)
        return
    pool = _get_pool(threads)
    futures = [pool.submit(fn, j, threads, (n - j + threads - 1) // threads) for j in range(threads)]
    for f in futures:
        f.result()
