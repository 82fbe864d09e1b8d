"""Two-level grid (Kalojanov, Billeter, Slusallek 2011): a coarse uniform top grid whose non-empty
cells each hold their own dense block of leaves, built by sorting (primitive, cell) pairs, and
traversed by a nested, conservative 3D-DDA (grid.FatWalk, as the uniform grid: every cell that the ray
widened by its rounding error touches). Build kernels and traversal side by side.

Layout: top_cells[c] = (first leaf, rx | ry << 8 | rz << 16) -- res 0 marks an empty top cell with
no leaves; a top cell's leaves are a dense rx*ry*rz block (x fastest) in the global leaf array;
leaf_offsets (L + 1 ints, CSR) give each leaf's range in refs (primitive ids, ascending per leaf)."""

import warp as wp

from .geometry import (Hit, Ray, Triangles, empty_hit, grid_box, grid_plane, ray_box, ray_queries,
                       ray_valid, triangle_box_overlap)
from .grid import (all_triangles, cleary_resolution, fat_radius, fat_walk_next, fat_walk_start, sweep_too_wide,
                   emit_tri_cells, refs_hit, tri_cell_count, tri_cells, walk_result, walk_start)

LEAF_MAX_RES = wp.constant(255)
SINGLE_LEAF = wp.constant(1 | (1 << 8) | (1 << 16))  # packed 1x1x1


@wp.struct
class TwoLevelGridHandle:
    tris: Triangles
    org: wp.vec3  # padded scene box min
    cell_size: wp.vec3  # top cell size
    dims: wp.vec3i  # top grid resolution
    top_cells: wp.array(dtype=wp.vec2i)  # (first leaf, packed leaf res); res 0 = empty
    leaf_offsets: wp.array(dtype=int)  # num_leaves + 1
    refs: wp.array(dtype=int)


# ---------------------------------------------------------------- shared geometry of the grid


@wp.func
def cell_box(org: wp.vec3, size: wp.vec3, c: wp.vec3i):
    """World box of cell c of a grid with origin org and cell size size (top cells and leaves)."""
    return grid_box(org, size, c, c + wp.vec3i(1, 1, 1))


@wp.func
def unpack_res(packed: int) -> wp.vec3i:
    return wp.vec3i(packed & 255, (packed >> 8) & 255, (packed >> 16) & 255)


@wp.func
def leaf_size(top_size: wp.vec3, r: wp.vec3i) -> wp.vec3:
    return wp.vec3(top_size[0] / float(r[0]), top_size[1] / float(r[1]), top_size[2] / float(r[2]))


# ---------------------------------------------------------------- build kernels


@wp.kernel
def count_top_pairs(
    verts: wp.array(dtype=wp.vec3), org: wp.vec3, inv: wp.vec3, dims: wp.vec3i, counts: wp.array(dtype=int)
):
    p = wp.tid()
    counts[p] = tri_cell_count(verts, p, org, inv, dims)


@wp.kernel
def emit_top_pairs(
    verts: wp.array(dtype=wp.vec3),
    org: wp.vec3,
    inv: wp.vec3,
    dims: wp.vec3i,
    offsets: wp.array(dtype=int),
    keys: wp.array(dtype=int),
    vals: wp.array(dtype=int),
):
    p = wp.tid()
    emit_tri_cells(verts, p, org, inv, dims, offsets[p], keys, vals)


@wp.kernel
def leaf_resolution(
    top_offsets: wp.array(dtype=int),
    cell_size: wp.vec3,
    density: float,
    leaf_counts: wp.array(dtype=int),
    packed: wp.array(dtype=int),
):
    c = wp.tid()
    n = top_offsets[c + 1] - top_offsets[c]
    if n == 0:
        leaf_counts[c] = 0
        packed[c] = 0
        return
    r = cleary_resolution(cell_size, density * float(n), LEAF_MAX_RES)
    leaf_counts[c] = r[0] * r[1] * r[2]
    packed[c] = r[0] | (r[1] << 8) | (r[2] << 16)


@wp.kernel
def write_top_cells(first: wp.array(dtype=int), packed: wp.array(dtype=int), top_cells: wp.array(dtype=wp.vec2i)):
    c = wp.tid()
    top_cells[c] = wp.vec2i(first[c], packed[c])


@wp.func
def top_coords(cell: int, dims: wp.vec3i) -> wp.vec3i:
    return wp.vec3i(cell % dims[0], (cell / dims[0]) % dims[1], cell / (dims[0] * dims[1]))


@wp.func
def leaf_candidates(
    verts: wp.array(dtype=wp.vec3),
    org: wp.vec3,
    cell_size: wp.vec3,
    dims: wp.vec3i,
    top_cells: wp.array(dtype=wp.vec2i),
    cell: int,
    prim: int,
):
    """Leaf range [lo, hi] of one top-level pair from the triangle bbox, with the top cell's
    record, lower corner and leaf size (count and emit share it, so they always agree)."""
    tc = top_cells[cell]
    r = unpack_res(tc[1])
    top_lo, top_hi = cell_box(org, cell_size, top_coords(cell, dims))
    ls = leaf_size(cell_size, r)
    inv = wp.vec3(1.0 / ls[0], 1.0 / ls[1], 1.0 / ls[2])
    lo, hi = tri_cells(verts, prim, top_lo, inv, r)
    return tc, r, top_lo, ls, lo, hi


@wp.kernel
def count_leaf_pairs(
    verts: wp.array(dtype=wp.vec3),
    org: wp.vec3,
    cell_size: wp.vec3,
    dims: wp.vec3i,
    top_cells: wp.array(dtype=wp.vec2i),
    top_keys: wp.array(dtype=int),
    top_vals: wp.array(dtype=int),
    counts: wp.array(dtype=int),
):
    j = wp.tid()
    tc, r, top_lo, ls, lo, hi = leaf_candidates(verts, org, cell_size, dims, top_cells, top_keys[j], top_vals[j])
    counts[j] = (hi[0] - lo[0] + 1) * (hi[1] - lo[1] + 1) * (hi[2] - lo[2] + 1)


@wp.func
def point_in_box(p: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> bool:
    return p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2] and p[0] <= hi[0] and p[1] <= hi[1] and p[2] <= hi[2]


@wp.kernel
def emit_leaf_pairs(
    verts: wp.array(dtype=wp.vec3),
    org: wp.vec3,
    cell_size: wp.vec3,
    dims: wp.vec3i,
    top_cells: wp.array(dtype=wp.vec2i),
    top_keys: wp.array(dtype=int),
    top_vals: wp.array(dtype=int),
    exact: int,
    num_leaves: int,
    offsets: wp.array(dtype=int),
    keys: wp.array(dtype=int),
    vals: wp.array(dtype=int),
):
    """Writes every bbox candidate of one top-level pair; with the exact test a candidate whose
    triangle misses the leaf box gets key num_leaves, which sorts it behind every real leaf (so the
    SAT runs once per candidate and the count pass stays bbox-only)."""
    j = wp.tid()
    prim = top_vals[j]
    tc, r, top_lo, ls, lo, hi = leaf_candidates(verts, org, cell_size, dims, top_cells, top_keys[j], prim)
    v0 = verts[3 * prim]
    v1 = verts[3 * prim + 1]
    v2 = verts[3 * prim + 2]
    o = offsets[j]
    for z in range(lo[2], hi[2] + 1):
        for y in range(lo[1], hi[1] + 1):
            for x in range(lo[0], hi[0] + 1):
                key = tc[0] + x + r[0] * (y + r[1] * z)
                if exact != 0:
                    llo, lhi = cell_box(top_lo, ls, wp.vec3i(x, y, z))
                    # a vertex in the (closed) leaf box proves the overlap: the SAT runs only
                    # for the rest (most candidates of small triangles contain a vertex)
                    if not (point_in_box(v0, llo, lhi) or point_in_box(v1, llo, lhi) or point_in_box(v2, llo, lhi)):
                        if not triangle_box_overlap(v0, v1, v2, llo, lhi):
                            key = num_leaves
                keys[o] = key
                vals[o] = prim
                o += 1


# ---------------------------------------------------------------- traversal


@wp.func
def two_level_grid_query(h: TwoLevelGridHandle, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Conservative nested 3D-DDA (grid.FatWalk): the outer walk visits every top cell that the ray
    widened to a cube of half-size rho touches, and in each non-empty one an inner walk visits every
    leaf the cube touches from the time the cube reached the top cell. A hit never ends a walk early:
    each walk stops once its next entry time is >= the best t (entry times are lower bounds, so no
    nearer hit is left behind)."""
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    org = h.org
    cs = h.cell_size
    dx = h.dims[0]
    dy = h.dims[1]
    dz = h.dims[2]
    ghi = wp.vec3(grid_plane(org[0], cs[0], dx), grid_plane(org[1], cs[1], dy), grid_plane(org[2], cs[2], dz))
    rho = fat_radius(ray.o, org, ghi)
    fat = wp.vec3(rho, rho, rho)
    span = ray_box(ray, org - fat, ghi + fat, tmin, tmax)
    if not (span[0] <= span[1]):
        return best
    ics = wp.vec3(1.0 / cs[0], 1.0 / cs[1], 1.0 / cs[2])
    if sweep_too_wide(rho, ics, h.dims, float(dx) * float(dy) * float(dz)):
        return all_triangles(h.tris, ray, tmin, tmax, any_hit)
    w = fat_walk_start(org, cs, ics, h.dims, ray, rho, span[0], wp.vec3i(1, dx, dx * dy), dx + dy + dz + 3)

    best_t, best_u, best_v, best_p, cost, tests = walk_start(tmax)
    tris = h.tris
    refs = h.refs
    offs = h.leaf_offsets
    top_cells = h.top_cells
    done = bool(False)
    capped = int(0)
    go = bool(True)
    while go:
        cost += 1
        tc = top_cells[w.c]
        if tc[1] != 0:
            if tc[1] == SINGLE_LEAF:
                # a 1x1x1 top cell (common where few refs): its one leaf, no inner walk
                best_t, best_u, best_v, best_p, nt, done = refs_hit(tris, refs, offs[tc[0]], offs[tc[0] + 1],
                                                                    ray, tmin, best_t, best_u, best_v, best_p,
                                                                    any_hit)
                tests += nt
            else:
                lr = unpack_res(tc[1])
                tlo, thi = cell_box(org, cs, w.cur)
                il = wp.vec3(float(lr[0]) * ics[0], float(lr[1]) * ics[1], float(lr[2]) * ics[2])
                lw = fat_walk_start(tlo, leaf_size(cs, lr), il, lr, ray, rho, w.t, wp.vec3i(1, lr[0], lr[0] * lr[1]),
                                    lr[0] + lr[1] + lr[2] + 3)
                lgo = bool(True)
                while lgo:
                    cost += 1
                    leaf = tc[0] + lw.c
                    best_t, best_u, best_v, best_p, nt, done = refs_hit(tris, refs, offs[leaf], offs[leaf + 1],
                                                                        ray, tmin, best_t, best_u, best_v,
                                                                        best_p, any_hit)
                    tests += nt
                    if done:
                        break
                    lw, lgo = fat_walk_next(lw, best_t)
                if lw.steps >= lw.max_steps:
                    capped = 1  # the walk's guard (never expected): say so, see geometry.Hit.capped
            if done:
                break
        w, go = fat_walk_next(w, best_t)

    if w.steps >= w.max_steps:
        capped = 1
    return walk_result(best_t, best_u, best_v, best_p, cost, tests, capped)


# the in-kernel queries: any direction length, and the pair for the trace kernel's prescaled directions
two_level_grid_closest_hit, two_level_grid_any_hit, two_level_grid_closest_prescaled, two_level_grid_any_prescaled = ray_queries(two_level_grid_query, TwoLevelGridHandle)
