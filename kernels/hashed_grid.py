"""Hashed uniform grid: the uniform grid's cells (same box, Cleary resolution, exact overlaps and
conservative 3D-DDA: kernels/grid.py), but only the non-empty cells are stored, in a hash table of
2^k slots keyed by the cell coordinates.

Layout (bucket lists in CSR form, built by sorting, so the build is deterministic):
- ``slot_start`` (2^k + 1 int32): the cells hashing to slot s are entries [slot_start[s], slot_start[s + 1]);
- ``cell_keys`` (M int32): each entry's linear cell index (z * res.y + y) * res.x + x, ascending within a
  slot; ``cell_begin`` (M + 1 int32): its references are refs[cell_begin[j]:cell_begin[j + 1]];
- ``refs``: primitive ids, grouped by entry (slot order), ascending within a cell.
A lookup hashes the cell (FNV-1 over the 12 little-endian bytes of x, y, z, xor-folded to k bits; or
the multiplicative hash: the linear index times 2^32 / phi, top k bits) and compares the keys of one
bucket: a hit costs its rank in the bucket, a miss (an empty cell) the bucket's length, at most
``max_probe`` (the longest bucket; the guard of the loop: reaching past it sets Hit.capped).

Build: count (grid.count_refs) -> scan -> emit (cell, prim) pairs (grid.emit_refs) -> sort by cell ->
unique cells (head flags -> scan: M) -> slot of each cell -> sort cells by slot -> slot CSR
(grid.sorted_key_offsets) -> per-entry counts -> scan -> refs placed in slot order.
"""

import warp as wp

from .geometry import Hit, Ray, Triangles, ray_queries
from .grid import fat_walk_next, grid_walk_open, refs_hit, walk_result, walk_start

wp.set_module_options({"enable_backward": False})

HASH_FNV1 = wp.constant(0)
HASH_MULTIPLICATIVE = wp.constant(1)
FNV_OFFSET = wp.constant(wp.uint32(2166136261))
FNV_PRIME = wp.constant(wp.uint32(16777619))
BYTE = wp.constant(wp.uint32(255))
GOLDEN = wp.constant(wp.uint32(2654435769))  # 2^32 / phi (Knuth's multiplicative hashing)


@wp.struct
class HashedGrid:
    tris: Triangles
    slot_start: wp.array(dtype=wp.int32)  # 2^bits + 1: bucket s = entries [slot_start[s], slot_start[s + 1])
    cell_keys: wp.array(dtype=wp.int32)  # per entry: the linear cell index
    cell_begin: wp.array(dtype=wp.int32)  # per entry + 1: its refs [cell_begin[j], cell_begin[j + 1])
    refs: wp.array(dtype=wp.int32)
    lo: wp.vec3  # grid box minimum corner (plane 0 on every axis)
    cell_size: wp.vec3
    inv_cell_size: wp.vec3
    res: wp.vec3i
    max_steps: int  # walk guard: res.x + res.y + res.z + 1 events
    bits: int  # k: 2^k slots
    hash: int  # HASH_FNV1 or HASH_MULTIPLICATIVE
    max_probe: int  # the longest bucket: a lookup compares at most this many keys


# ---------------------------------------------------------------- hashing
@wp.func
def xor_fold(h: wp.uint32, bits: int) -> int:
    """h folded to bits bits by xor of its bits-wide pieces (FNV's recommended reduction)."""
    if bits <= 0:
        return 0
    mask = (wp.uint32(1) << wp.uint32(bits)) - wp.uint32(1)
    r = h & mask
    s = bits
    while s < 32:
        r = r ^ ((h >> wp.uint32(s)) & mask)
        s += bits
    return int(r)


@wp.func
def fnv1(cell: wp.vec3i) -> wp.uint32:
    """32-bit FNV-1 (multiply, then xor each byte) over x, y, z as little-endian int32 bytes."""
    h = FNV_OFFSET
    for a in range(3):
        v = wp.uint32(cell[a])
        for b in range(4):
            h = h * FNV_PRIME
            h = h ^ ((v >> wp.uint32(8 * b)) & BYTE)
    return h


@wp.func
def cell_slot(hash: int, bits: int, cell: wp.vec3i, key: int) -> int:
    """The slot of a cell (coordinates cell, linear index key) in a table of 2^bits slots."""
    if hash == HASH_FNV1:
        return xor_fold(fnv1(cell), bits)
    if bits <= 0:
        return 0
    return int((wp.uint32(key) * GOLDEN) >> wp.uint32(32 - bits))


@wp.func
def cell_of_key(key: int, res: wp.vec3i) -> wp.vec3i:
    """Coordinates of linear cell index key = (z * res.y + y) * res.x + x."""
    return wp.vec3i(key % res[0], (key / res[0]) % res[1], key / (res[0] * res[1]))


@wp.func
def hashed_lookup(g: HashedGrid, cell: wp.vec3i, key: int):
    """(begin, end, probes, capped): the references of the cell (empty range for an empty cell) and
    the keys compared; capped when the bucket is longer than max_probe (a broken table)."""
    s = cell_slot(g.hash, g.bits, cell, key)
    b = g.slot_start[s]
    e = g.slot_start[s + 1]
    n = wp.min(e - b, g.max_probe)
    for j in range(b, b + n):
        if g.cell_keys[j] == key:
            return g.cell_begin[j], g.cell_begin[j + 1], j - b + 1, 0
    return 0, 0, n, wp.where(e - b > g.max_probe, 1, 0)


# ---------------------------------------------------------------- build kernels
@wp.kernel
def cell_heads(keys: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32)):
    """flags[i] = 1 where sorted keys[i] starts a new cell (flags holds one more entry, left 0)."""
    i = wp.tid()
    f = 1
    if i > 0:
        if keys[i - 1] == keys[i]:
            f = 0
    flags[i] = f


@wp.func
def ref_cell(flags: wp.array(dtype=wp.int32), heads: wp.array(dtype=wp.int32), i: int) -> int:
    """The unique-cell number of sorted reference i (heads: the exclusive scan of flags)."""
    return heads[i] - 1 + flags[i]


@wp.kernel
def cell_entries(keys: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32), heads: wp.array(dtype=wp.int32),
                 n: int, res: wp.vec3i, hash: int, bits: int, ukey: wp.array(dtype=wp.int32),
                 ubegin: wp.array(dtype=wp.int32), slots: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32)):
    """Per sorted reference i that starts a cell u: the cell's key, first reference and slot (the sort
    key of the next pass, with u as its value); ubegin[M] = n."""
    i = wp.tid()
    if i == 0:
        ubegin[heads[n]] = n
    if flags[i] != 0:
        u = heads[i]
        key = keys[i]
        ukey[u] = key
        ubegin[u] = i
        slots[u] = cell_slot(hash, bits, cell_of_key(key, res), key)
        order[u] = u


@wp.kernel
def slot_entries(order: wp.array(dtype=wp.int32), ukey: wp.array(dtype=wp.int32), ubegin: wp.array(dtype=wp.int32),
                 cell_keys: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                 entry_of: wp.array(dtype=wp.int32)):
    """Entry j of the table (cells sorted by slot) holds cell u = order[j]: its key and reference count."""
    j = wp.tid()
    u = order[j]
    cell_keys[j] = ukey[u]
    counts[j] = ubegin[u + 1] - ubegin[u]
    entry_of[u] = j


@wp.kernel
def place_refs(values: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32), heads: wp.array(dtype=wp.int32),
               ubegin: wp.array(dtype=wp.int32), entry_of: wp.array(dtype=wp.int32),
               cell_begin: wp.array(dtype=wp.int32), refs: wp.array(dtype=wp.int32)):
    """Sorted reference i goes to its cell's entry, same rank within the cell (prims stay ascending)."""
    i = wp.tid()
    u = ref_cell(flags, heads, i)
    refs[cell_begin[entry_of[u]] + i - ubegin[u]] = values[i]


@wp.kernel
def bucket_stats(slot_start: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int64)):
    """Per slot: out = (longest bucket, non-empty slots, sum of the probes of every stored cell's
    lookup: 1 + 2 + ... + length)."""
    s = wp.tid()
    n = slot_start[s + 1] - slot_start[s]
    wp.atomic_max(out, 0, wp.int64(n))
    if n > 0:
        wp.atomic_add(out, 1, wp.int64(1))
        wp.atomic_add(out, 2, wp.int64(n) * wp.int64(n + 1) / wp.int64(2))


@wp.kernel
def probe_all_cells(g: HashedGrid, out: wp.array(dtype=wp.int64)):
    """One thread per grid cell, its lookup: out = (found cells, their probes, the most; empty cells,
    their probes, the most; lookups past the cap)."""
    c = wp.tid()
    b, e, probes, capped = hashed_lookup(g, cell_of_key(c, g.res), c)
    p = wp.int64(probes)
    if e > b:
        wp.atomic_add(out, 0, wp.int64(1))
        wp.atomic_add(out, 1, p)
        wp.atomic_max(out, 2, p)
    else:
        wp.atomic_add(out, 3, wp.int64(1))
        wp.atomic_add(out, 4, p)
        wp.atomic_max(out, 5, p)
    wp.atomic_add(out, 6, wp.int64(capped))


# ---------------------------------------------------------------- traversal
@wp.func
def hashed_grid_query(g: HashedGrid, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """The uniform grid's conservative 3D-DDA (grid.FatWalk: every cell the ray widened to a small cube
    touches, nearest first, until the next entry time is >= the best t); each cell is looked up in the
    hash table, an empty one costs one bucket scan."""
    walking, w, rho, t_exit, early = grid_walk_open(g.tris, g.lo, g.cell_size, g.inv_cell_size, g.res,
                                                    g.max_steps, ray, tmin, tmax, any_hit)
    if not walking:
        return early

    best_t, best_u, best_v, best_p, cost, tests = walk_start(tmax)
    capped = int(0)
    go = bool(True)
    while go:
        cost += 1
        b, e, probes, cap = hashed_lookup(g, w.cur, w.c)
        capped = capped | cap
        if e > b:
            best_t, best_u, best_v, best_p, nt, done = refs_hit(g.tris, g.refs, b, e, ray, tmin, best_t,
                                                                best_u, best_v, best_p, any_hit)
            tests += nt
            if done:
                break
        w, go = fat_walk_next(w, best_t)

    # the walk's guard (never expected) or a probe cap: say so, see geometry.Hit.capped
    return walk_result(best_t, best_u, best_v, best_p, cost, tests, capped | wp.where(w.steps >= w.max_steps, 1, 0))


# the in-kernel queries: any direction length, and the pair for the trace kernel's prescaled directions
hashed_grid_closest_hit, hashed_grid_any_hit, hashed_grid_closest_prescaled, hashed_grid_any_prescaled = ray_queries(hashed_grid_query, HashedGrid)
