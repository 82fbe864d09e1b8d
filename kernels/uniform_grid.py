"""Uniform grid (lecture: "Regular 3D Grids"): build kernels and the 3D-DDA traversal side by side.

Layout: the grid box [lo, lo + res * cell_size] is split into res.x * res.y * res.z cells, linear
index c = (z * res.y + y) * res.x + x. ``ranges[c] = (begin, end)`` indexes ``refs``, the primitive
ids of the triangles overlapping cell c (exact triangle/box test), ascending within a cell.

Build: count (exact overlaps per triangle) -> exclusive scan -> emit (cell, prim) pairs ->
radix sort by cell (stable, so prims stay ascending) -> ranges from the sorted keys (grid.py).

Traversal: the conservative 3D-DDA of grid.py (the cells that the ray widened to a small cube, an
error bound, touches), with deferred acceptance: a hit found beyond the current cell only shortens
the search (design note 3.2).
"""

import warp as wp

from .geometry import (INF, Hit, Ray, Triangles, direction_scale, empty_hit, grid_box, grid_plane, intersect_triangle,
                       make_ray, ray_box, ray_valid, triangle_box_overlap)
from .distance_field import jump_time, walk_next_or_jump
from .grid import all_triangles, fat_radius, fat_walk_start, sweep_too_wide, tri_cells

# direct-mapped mailbox: slot = prim & (MAILBOX_SIZE - 1); a power of two
MAILBOX_SIZE = 8
mailbox_vec = wp.types.vector(length=MAILBOX_SIZE, dtype=wp.int32)
MAILBOX_MASK = wp.constant(MAILBOX_SIZE - 1)


@wp.struct
class UniformGrid:
    tris: Triangles
    ranges: wp.array(dtype=wp.vec2i)  # per cell [begin, end) into refs
    refs: wp.array(dtype=wp.int32)
    lo: wp.vec3  # grid box minimum corner (plane 0 on every axis)
    cell_size: wp.vec3
    inv_cell_size: wp.vec3
    res: wp.vec3i
    max_steps: int  # loop bound: a DDA walk visits at most res.x + res.y + res.z - 2 cells (+ the jumps)
    mailbox: int
    dist: wp.array(dtype=wp.uint8)  # per cell its clearance (distance_field.py); empty when off
    use_dist: int


# ---------------------------------------------------------------- build kernels
@wp.kernel
def count_refs(
    verts: wp.array(dtype=wp.vec3),
    lo: wp.vec3,
    size: wp.vec3,
    inv_size: wp.vec3,
    res: wp.vec3i,
    counts: wp.array(dtype=wp.int32),
    total: wp.array(dtype=wp.int64),
):
    """counts[i] = number of cells triangle i overlaps (exact test, so emit writes no dead refs)."""
    i = wp.tid()
    v0 = verts[3 * i]
    v1 = verts[3 * i + 1]
    v2 = verts[3 * i + 2]
    a, b = tri_cells(verts, i, lo, inv_size, res)
    n = int(0)
    for z in range(a[2], b[2] + 1):
        for y in range(a[1], b[1] + 1):
            for x in range(a[0], b[0] + 1):
                bmin, bmax = grid_box(lo, size, wp.vec3i(x, y, z), wp.vec3i(x + 1, y + 1, z + 1))
                if triangle_box_overlap(v0, v1, v2, bmin, bmax):
                    n += 1
    counts[i] = n
    # 64-bit total: the int32 scan must not have wrapped (checked on the host)
    wp.atomic_add(total, 0, wp.int64(n))


@wp.kernel
def emit_refs(
    verts: wp.array(dtype=wp.vec3),
    lo: wp.vec3,
    size: wp.vec3,
    inv_size: wp.vec3,
    res: wp.vec3i,
    offsets: wp.array(dtype=wp.int32),
    keys: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.int32),
):
    """Writes (cell, prim) for every exact overlap at the triangle's scanned offset; the cell loop
    order equals count_refs', so exactly counts[i] pairs are written."""
    i = wp.tid()
    v0 = verts[3 * i]
    v1 = verts[3 * i + 1]
    v2 = verts[3 * i + 2]
    a, b = tri_cells(verts, i, lo, inv_size, res)
    k = offsets[i]
    for z in range(a[2], b[2] + 1):
        for y in range(a[1], b[1] + 1):
            for x in range(a[0], b[0] + 1):
                bmin, bmax = grid_box(lo, size, wp.vec3i(x, y, z), wp.vec3i(x + 1, y + 1, z + 1))
                if triangle_box_overlap(v0, v1, v2, bmin, bmax):
                    keys[k] = (z * res[1] + y) * res[0] + x
                    values[k] = i
                    k += 1


@wp.kernel
def ranges_from_offsets(offsets: wp.array(dtype=int), ranges: wp.array(dtype=wp.vec2i)):
    """ranges[c] = cell c's [begin, end) from the CSR offsets of the sorted keys (grid.sorted_key_offsets);
    empty cells (0, 0)."""
    c = wp.tid()
    a = offsets[c]
    b = offsets[c + 1]
    if a == b:
        a = 0
        b = 0
    ranges[c] = wp.vec2i(a, b)


# ---------------------------------------------------------------- traversal
@wp.func
def uniform_grid_query(g: UniformGrid, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Conservative 3D-DDA (grid.FatWalk): every cell that the cube of half-size rho swept along the
    ray touches is visited once, in the order its leading face reaches them; the walk stops once the
    next entry time is >= the best t. With the distance field an empty cell of clearance >= 2 makes
    the walk jump over the empty cube around it (distance_field.py)."""
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    lo = g.lo
    cs = g.cell_size
    rx = g.res[0]
    ry = g.res[1]
    rz = g.res[2]
    ghi = wp.vec3(grid_plane(lo[0], cs[0], rx), grid_plane(lo[1], cs[1], ry), grid_plane(lo[2], cs[2], rz))
    rho = fat_radius(ray.o, lo, ghi)
    fat = wp.vec3(rho, rho, rho)
    span = ray_box(ray, lo - fat, ghi + fat, tmin, tmax)
    if not (span[0] <= span[1]):
        return best
    if sweep_too_wide(rho, g.inv_cell_size, g.res, float(rx) * float(ry) * float(rz)):
        return all_triangles(g.tris, ray, tmin, tmax, any_hit)
    w = fat_walk_start(lo, cs, g.inv_cell_size, g.res, ray, rho, span[0], wp.vec3i(1, rx, rx * ry), g.max_steps)

    use_dist = g.use_dist
    best_t = tmax
    best_p = int(-1)
    best_u = float(0.0)
    best_v = float(0.0)
    cost = int(0)
    tests = int(0)
    use_mb = g.mailbox
    mb = mailbox_vec(-1)
    ranges = g.ranges
    refs = g.refs
    tris = g.tris
    go = bool(True)
    while go:
        r = ranges[w.c]
        cost += 1
        j = r[0]
        e = r[1]
        hit_any = bool(False)
        while j < e:
            prim = refs[j]
            j += 1
            if use_mb != 0:
                slot = prim & MAILBOX_MASK
                if mb[slot] == prim:
                    continue
                mb[slot] = prim
            q = intersect_triangle(tris, ray, prim, tmin, best_t)
            tests += 1
            if q[0] < best_t:
                best_t = q[0]
                best_u = q[1]
                best_v = q[2]
                best_p = prim
                if any_hit != 0:
                    hit_any = True
                    break
        if hit_any:
            break
        tj = -INF
        if use_dist != 0 and r[0] == r[1]:
            tj = jump_time(g.dist, w, ray, rho)
        w, go = walk_next_or_jump(w, best_t, tj, span[1], lo, cs, g.inv_cell_size, g.res, ray, rho)

    if w.steps >= w.max_steps:
        best.capped = 1  # the walk's guard (never expected): say so, see geometry.Hit.capped
    best.cost = cost
    best.tests = tests
    if best_p >= 0:
        best.t = best_t
        best.prim = best_p
        best.u = best_u
        best.v = best_v
    return best


@wp.func
def uniform_grid_scaled(g: UniformGrid, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float, any_hit: int) -> Hit:
    """The query on d rescaled by an exact power of two (max |d| in [1, 2); geometry.direction_scale)
    and t scaled back: bit-identical for ordinary directions, and a direction like (0, 0, 1e-30) from
    a user kernel is not mistaken for a zero one. (The library's trace kernel rescales already; then
    the scale is 1.)"""
    s = direction_scale(d)
    h = uniform_grid_query(g, make_ray(o, d * s), tmin / s, tmax / s, any_hit)
    h.t = h.t * s
    return h


@wp.func
def uniform_grid_closest_hit(g: UniformGrid, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return uniform_grid_scaled(g, o, d, tmin, tmax, 0)


@wp.func
def uniform_grid_any_hit(g: UniformGrid, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return uniform_grid_scaled(g, o, d, tmin, tmax, 1)
