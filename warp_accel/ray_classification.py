"""5D ray classification (Arvo & Kirk 1987) for batches of (secondary) rays on a built BVH: the
batch is grouped into 5D cells (direction cube face x a D x D grid of its (u, v) x an R^3 grid of
origins over the scene box), each occupied cell gets the conservative candidate list of its beam
(one beam walk of the BVH's 4-wide tree, sorted by beam entry), and each ray tests its cell's
candidates, nearest entry first, until the next entry lies beyond its best hit
(kernels/ray_classification.py: the cells, the beam test and why results are exact).

    import warp_accel as wa
    from warp_accel.ray_classification import classify_and_trace
    accel = wa.build(scene, "bvh")
    hits = classify_and_trace(accel, do, dd)         # Hits as accel.trace gives them, plus .stats

Results: closest hits have the t of brute force / the BVH bit for bit (the same triangle test on
the same rays), any-hit the same hit / miss decision; prim (and u, v) may differ only between
triangles hit at the same t. Input kinds and validation as ``accel.trace``.

Bounded memory: a cell whose list would exceed ``max_candidates`` triangles, and every cell whose
list would end beyond what ``max_memory_bytes`` leaves for candidate references, sends its rays to
the BVH's own traversal (``stats['fallback_rays']``); the per-ray and per-cell arrays are checked
against ``max_memory_bytes`` before they are allocated (BudgetError, a ValueError, when they alone do
not fit). ``stats['memory_bytes']``: the bytes of every array the batch allocated (the BVH and the
output arrays not counted). Not a registered structure kind: it needs a BVH and works per batch."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from . import parallel
from .accel import Hits, _Rays, hit_arrays, new_bad_ray_record, note_capped, raise_for_bad_rays, ray_batch
from .packets import check_accel
from .params import check_budget

MAX_KEYS = 2**31 - 2  # 6 D^2 R^3 + 1 keys must fit the int32 sort
REF_BYTES = 8  # per candidate reference: its BVH leaf slot and its beam entry (float32)


@dataclass
class ClassifiedHits(Hits):
    """Hits plus ``stats`` (the batch's cells, candidates, fallback share, times, memory) and
    ``cell``: per ray its cell index, -1 where it took the BVH's traversal."""

    stats: dict = field(default_factory=dict)
    cell: np.ndarray = None


def _kernels():
    from .kernels import ray_classification as RK

    return RK


def _check_int(name, x, lo):
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {x!r}")
    return int(x)


def check_params(resolution, direction_resolution, max_candidates, max_memory_bytes):
    r = _check_int("resolution", resolution, 1)
    dr = _check_int("direction_resolution", direction_resolution, 1)
    cap = _check_int("max_candidates", max_candidates, 0)
    budget = _check_int("max_memory_bytes", max_memory_bytes, 0)
    if 6 * dr * dr * r**3 + 1 > MAX_KEYS:
        raise ValueError(f"6 direction_resolution^2 resolution^3 = {6 * dr * dr * r**3} cells exceed the int32 "
                         f"keys; lower resolution or direction_resolution")
    return r, dr, cap, budget


def ray_bytes(n: int) -> int:
    """Per-batch arrays sized by the ray count: keys and values (2 n each, the radix sort's), cell
    heads and their scan, the per-ray cell."""
    return 4 * (2 * n + 2 * n + n + n + n)


def cell_bytes(cells: int) -> int:
    """Per occupied cell: first ray (cells + 1), candidate count, list size, offset."""
    return 4 * (cells + 1) + 4 * 3 * cells


def classify_and_trace(accel, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False, resolution=8,
                       direction_resolution=8, max_candidates=256, max_memory_bytes=2**30, threads=None,
                       validate=True) -> ClassifiedHits:
    """Classifies the batch and traces it (see the module doc); ``accel``: a 'bvh' build (4-wide
    tree). ``resolution``: origin cells per axis (R); ``direction_resolution``: (u, v) cells per
    face axis (D). Returns ClassifiedHits in the input's kind and leading shape."""
    check_accel(accel, "ray classification")
    rays = _Rays(origins, directions, tmin, tmax, accel.device)
    dev, n = accel.device, rays.n
    out = {k: wp.empty(n, dtype=float if k in ("t", "u", "v") else int, device=dev)
           for k in ("t", "prim", "u", "v", "cost", "tests")}
    bad = new_bad_ray_record(dev) if validate else None
    stats, cell = classify_and_trace_device(accel, rays.o, rays.d, rays.t0, rays.t1, any_hit, out,
                                            resolution=resolution, direction_resolution=direction_resolution,
                                            max_candidates=max_candidates, max_memory_bytes=max_memory_bytes,
                                            threads=threads, flags=bad)
    if validate and n:
        raise_for_bad_rays(bad, rays)
    hits = rays.wrap(out)
    cells = rays.wrap(dict.fromkeys(("t", "prim", "u", "v", "cost"), cell)).t
    return ClassifiedHits(**vars(hits), stats=stats, cell=cells)


def classify_and_trace_device(accel, o, d, t0, t1, any_hit, out, resolution=8, direction_resolution=8,
                              max_candidates=256, max_memory_bytes=2**30, threads=None, flags=None):
    """Rays already on the device (flat vec3 arrays; t0/t1 per-ray arrays or scalars) into ``out``
    (t, prim, u, v, cost, tests arrays). No validation unless ``flags`` (new_bad_ray_record) is
    given. Returns (stats, per-ray cell wp.array). What the benchmark times."""
    RK = _kernels()
    check_accel(accel, "ray classification")
    r, dr, cap, budget = check_params(resolution, direction_resolution, max_candidates, max_memory_bytes)
    dev = accel.device
    h = accel.handle
    n = int(o.shape[0])
    validate = 0 if flags is None else 1
    if flags is None:
        flags = new_bad_ray_record(dev)
    rays = ray_batch(o, d, t0, t1, dev)
    times = {}
    mem = ray_bytes(n)
    check_budget("ray_classification", mem, budget, f"the per-ray arrays of {n} rays")
    ray_cell = wp.empty(n, dtype=int, device=dev)
    if n == 0:
        return {"rays": 0, "cells": 0, "memory_bytes": 0, "fallback_rays": 0}, ray_cell

    t_start = time.perf_counter()
    g = RK.ClassifyGrid()
    lo = np.array(h.root_lo, dtype=np.float64)
    hi = np.array(h.root_hi, dtype=np.float64)
    ext = hi - lo
    g.lo = wp.vec3d(*lo)
    g.inv_size = wp.vec3d(*[r / e if e > 0 else 0.0 for e in ext])
    g.res = r
    g.dres = dr
    g.invalid_key = 6 * dr * dr * r**3
    keys = wp.empty(2 * n, dtype=int, device=dev)
    vals = wp.empty(2 * n, dtype=int, device=dev)
    wp.launch(RK.classify_kernel, n, [g, rays, validate, flags, keys, vals], device=dev)
    if n > 1:
        wp.utils.radix_sort_pairs(keys, vals, n)
    heads = wp.empty(n, dtype=int, device=dev)
    scan = wp.empty(n, dtype=int, device=dev)
    wp.launch(RK.cell_heads, n, [keys, heads], device=dev)
    wp.utils.array_scan(heads, scan, inclusive=True)
    cells = int(scan.numpy()[n - 1])
    times["sort"] = time.perf_counter() - t_start

    t = time.perf_counter()
    mem += cell_bytes(cells)
    check_budget("ray_classification", mem, budget, f"the per-ray and per-cell arrays ({n} rays, {cells} cells)")
    first = wp.empty(cells + 1, dtype=int, device=dev)
    wp.launch(RK.cell_firsts, n, [heads, scan, n, first], device=dev)
    counts = wp.empty(cells, dtype=int, device=dev)
    sizes = wp.empty(cells, dtype=int, device=dev)
    offsets = wp.empty(cells, dtype=int, device=dev)
    wp.launch(RK.count_candidates, cells, [g, h, keys, vals, o, d, first, cap, counts, sizes,
                                           wp.empty(0, dtype=float, device=dev)], device=dev)
    wp.utils.array_scan(sizes, offsets, inclusive=False)
    times["count"] = time.perf_counter() - t
    t = time.perf_counter()
    sz = sizes.numpy()
    want = int(sz.sum())
    ref_budget = max(0, (budget - mem) // REF_BYTES)
    if want > ref_budget:  # the cells past the budget walk the BVH (a suffix: offsets stay valid)
        wp.launch(RK.cut_to_budget, cells, [sizes, offsets, min(ref_budget, 2**31 - 1), counts], device=dev)
    cnt = counts.numpy()
    refs = int(np.maximum(cnt, 0).sum())
    mem += REF_BYTES * refs
    cands = wp.empty(refs, dtype=int, device=dev)
    entry = wp.empty(refs, dtype=float, device=dev)
    wp.launch(RK.emit_candidates, cells, [g, h, keys, vals, o, d, first, counts, offsets, cands, entry], device=dev)
    wp.synchronize_device(dev)
    times["emit"] = time.perf_counter() - t
    classify_s = time.perf_counter() - t_start

    t = time.perf_counter()
    block = int(RK.BLOCK)
    flag = 1 if any_hit else 0
    hits = hit_arrays(out)

    def launch(first_block, stride, count):
        wp.launch(RK.trace_cells, count * block,
                  [h, vals, n, first, cells, counts, offsets, cands, entry, rays, flag, first_block, stride, hits,
                   ray_cell, flags], device=dev)

    parallel.run_interleaved(launch, -(-n // block), threads if dev.is_cpu else 1)
    wp.synchronize_device(dev)
    trace_s = time.perf_counter() - t
    note_capped(accel, flags)

    fst = first.numpy()
    per_cell = np.diff(fst)
    kept = cnt >= 0
    fallback_rays = int(per_cell[~kept].sum())
    stats = {
        "rays": n,
        "resolution": r,
        "direction_resolution": dr,
        "max_candidates": cap,
        "cells": cells,
        "rays_per_cell_mean": float(per_cell.mean()),
        "rays_per_cell_max": int(per_cell.max()),
        "cells_fallback": int((~kept).sum()),
        "fallback_rays": fallback_rays,
        "fallback_share": fallback_rays / n,
        "candidates_per_cell_mean": float(cnt[kept].mean()) if kept.any() else 0.0,
        "candidates_per_cell_max": int(cnt[kept].max()) if kept.any() else 0,
        "candidates_wanted": want,
        "references": refs,
        "memory_bytes": int(mem),
        "classify_seconds": classify_s,
        "trace_seconds": trace_s,
        "pass_seconds": times,
    }
    return stats, ray_cell
