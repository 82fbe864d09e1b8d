"""Uniform grid (lecture: "Regular 3D Grids"): build kernels and the 3D-DDA traversal side by side.

Layout: the grid box [lo, lo + res * cell_size] is split into res.x * res.y * res.z cells, linear
index c = (z * res.y + y) * res.x + x. ``ranges[c] = (begin, end)`` indexes ``refs``, the primitive
ids of the triangles overlapping cell c (exact triangle/box test), ascending within a cell.

Build: count (exact overlaps per triangle) -> exclusive scan -> emit (cell, prim) pairs ->
radix sort by cell (stable, so prims stay ascending) -> ranges from the boundaries of equal keys.

Traversal: Amanatides-Woo 3D-DDA with integer cell stepping. Every plane is recomputed from
``cell_plane`` (the same function the build uses for cell boxes), never accumulated, and a hit found
beyond the current cell's exit only shortens the search (deferred acceptance, design note 3.2):
the walk stops in the first cell whose exit t is >= the best t.
"""

import warp as wp

from .geometry import (Hit, Ray, Triangles, dda_axis, empty_hit, grid_box, grid_coord, grid_plane, intersect_triangle,
                       make_ray, ray_box, ray_valid, triangle_box_overlap)

# direct-mapped mailbox: slot = prim & (MAILBOX_SIZE - 1); a power of two
MAILBOX_SIZE = 8
mailbox_vec = wp.types.vector(length=MAILBOX_SIZE, dtype=wp.int32)
MAILBOX_MASK = wp.constant(MAILBOX_SIZE - 1)
# cell-range widening in the build, in cell units: floor() of a coordinate on a cell plane may fall on
# either side; the exact overlap test then decides, so this adds no references, only candidates.
RANGE_EPS = wp.constant(1.0e-4)


@wp.struct
class UniformGrid:
    tris: Triangles
    ranges: wp.array(dtype=wp.vec2i)  # per cell [begin, end) into refs
    refs: wp.array(dtype=wp.int32)
    lo: wp.vec3  # grid box minimum corner (plane 0 on every axis)
    cell_size: wp.vec3
    inv_cell_size: wp.vec3
    res: wp.vec3i
    max_steps: int  # loop bound: a DDA walk visits at most res.x + res.y + res.z - 2 cells
    mailbox: int


# ---------------------------------------------------------------- cell geometry (used everywhere)
@wp.func
def cell_range(lo: float, inv_size: float, n: int, a: float, b: float):
    """Cells [i0, i1] on one axis that the interval [a, b] may touch (widened by RANGE_EPS)."""
    fa = (a - lo) * inv_size - RANGE_EPS
    fb = (b - lo) * inv_size + RANGE_EPS
    i0 = int(0)
    i1 = n - 1
    if fa > 0.0:
        i0 = wp.min(int(wp.min(fa, float(n))), n - 1)
    if fb < float(n):
        i1 = wp.max(int(wp.max(fb, 0.0)), 0)
    return i0, i1


# ---------------------------------------------------------------- build kernels
@wp.func
def tri_cell_bounds(lo: wp.vec3, inv_size: wp.vec3, res: wp.vec3i, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3):
    tmin = wp.min(wp.min(v0, v1), v2)
    tmax = wp.max(wp.max(v0, v1), v2)
    x0, x1 = cell_range(lo[0], inv_size[0], res[0], tmin[0], tmax[0])
    y0, y1 = cell_range(lo[1], inv_size[1], res[1], tmin[1], tmax[1])
    z0, z1 = cell_range(lo[2], inv_size[2], res[2], tmin[2], tmax[2])
    return wp.vec3i(x0, y0, z0), wp.vec3i(x1, y1, z1)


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
    a, b = tri_cell_bounds(lo, inv_size, res, v0, v1, v2)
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
    a, b = tri_cell_bounds(lo, inv_size, res, v0, v1, v2)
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
def cell_ranges(keys: wp.array(dtype=wp.int32), count: int, ranges: wp.array(dtype=wp.vec2i)):
    """ranges[c] from the boundaries of runs of equal keys in the sorted keys (empty cells stay (0, 0))."""
    i = wp.tid()
    c = keys[i]
    if i == 0:
        ranges[c][0] = 0
    elif keys[i - 1] != c:
        ranges[c][0] = i
    if i == count - 1:
        ranges[c][1] = count
    elif keys[i + 1] != c:
        ranges[c][1] = i + 1


# ---------------------------------------------------------------- traversal
@wp.func
def uniform_grid_query(g: UniformGrid, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    lo = g.lo
    cs = g.cell_size
    rx = g.res[0]
    ry = g.res[1]
    rz = g.res[2]
    ghi = wp.vec3(grid_plane(lo[0], cs[0], rx), grid_plane(lo[1], cs[1], ry), grid_plane(lo[2], cs[2], rz))
    span = ray_box(ray, lo, ghi, tmin, tmax)
    if not (span[0] <= span[1]):
        return best
    ox = ray.o[0]
    oy = ray.o[1]
    oz = ray.o[2]
    vx = ray.inv_d[0]
    vy = ray.inv_d[1]
    vz = ray.inv_d[2]
    # entry cell: the cell of the clipped start point, clamped into the grid
    p = ray.o + span[0] * ray.d
    ix = grid_coord(lo[0], cs[0], g.inv_cell_size[0], rx, p[0])
    iy = grid_coord(lo[1], cs[1], g.inv_cell_size[1], ry, p[1])
    iz = grid_coord(lo[2], cs[2], g.inv_cell_size[2], rz, p[2])
    # step signs from inv_d (|d| < TINY_DIR, including -0.0, has inv_d = +BIG_INV: steps up, never reached)
    sx, nx, tnx = dda_axis(lo[0], cs[0], ix, ox, vx)
    sy, ny, tny = dda_axis(lo[1], cs[1], iy, oy, vy)
    sz, nz, tnz = dda_axis(lo[2], cs[2], iz, oz, vz)
    strx = sx
    stry = sy * rx
    strz = sz * rx * ry
    c = (iz * ry + iy) * rx + ix

    best_t = tmax  # search bound; a hit shortens it
    best_p = int(-1)
    best_u = float(0.0)
    best_v = float(0.0)
    cost = int(0)
    use_mb = g.mailbox
    mb = mailbox_vec(-1)
    ranges = g.ranges
    refs = g.refs
    tris = g.tris
    steps = int(0)
    max_steps = g.max_steps  # each step moves one axis one cell forward: bounded
    while steps < max_steps:
        steps += 1
        r = ranges[c]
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
                    continue  # tested before on [tmin, a larger best_t): same answer
                mb[slot] = prim
            q = intersect_triangle(tris, ray, prim, tmin, best_t)
            cost += 1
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
        # leave through the nearest exit plane; stop once the best hit is no farther than this cell's
        # exit (later cells start beyond it). tmax is the initial best_t, so it ends the walk too.
        if tnx <= tny and tnx <= tnz:
            if best_t <= tnx:
                break
            ix += sx
            if ix < 0 or ix >= rx:
                break
            nx += sx
            tnx = (grid_plane(lo[0], cs[0], nx) - ox) * vx
            c += strx
        elif tny <= tnz:
            if best_t <= tny:
                break
            iy += sy
            if iy < 0 or iy >= ry:
                break
            ny += sy
            tny = (grid_plane(lo[1], cs[1], ny) - oy) * vy
            c += stry
        else:
            if best_t <= tnz:
                break
            iz += sz
            if iz < 0 or iz >= rz:
                break
            nz += sz
            tnz = (grid_plane(lo[2], cs[2], nz) - oz) * vz
            c += strz

    best.cost = cost
    if best_p >= 0:
        best.t = best_t
        best.prim = best_p
        best.u = best_u
        best.v = best_v
    return best


@wp.func
def uniform_grid_closest_hit(g: UniformGrid, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return uniform_grid_query(g, make_ray(o, d), tmin, tmax, 0)


@wp.func
def uniform_grid_any_hit(g: UniformGrid, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return uniform_grid_query(g, make_ray(o, d), tmin, tmax, 1)
