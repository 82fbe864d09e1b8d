"""Uniform grid (lecture: "Regular 3D Grids"): build kernels and the 3D-DDA traversal side by side.

Layout: the grid box [lo, lo + res * cell_size] is split into res.x * res.y * res.z cells, linear
index c = (z * res.y + y) * res.x + x. ``ranges[c] = (begin, end)`` indexes ``refs``, the primitive
ids of the triangles overlapping cell c (exact triangle/box test), ascending within a cell.

Build: count (exact overlaps per triangle) -> exclusive scan -> emit (cell, prim) pairs ->
radix sort by cell (stable, so prims stay ascending) -> ranges from the boundaries of equal keys.

Traversal: a conservative Amanatides-Woo 3D-DDA with integer cell stepping: it walks the cells that
the ray widened to a small cube (an error bound, see FAT_REL) touches, so rounding of plane distances
far from the origin never skips a cell that holds a hit. Every plane is recomputed from
``grid_plane`` (the same function the build uses for cell boxes), never accumulated, and a hit found
beyond the current cell only shortens the search (deferred acceptance, design note 3.2): the walk
stops once the next cell's (lowered) entry time is >= the best t.
"""

import warp as wp

from .geometry import (BOX_SLACK_REL, INF, Hit, Ray, Triangles, direction_scale, empty_hit, grid_box, grid_plane,
                       intersect_triangle, make_ray, ray_box, ray_valid, triangle_box_overlap)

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


# ---------------------------------------------------------------- conservative ("fat ray") traversal
# The traversal visits every cell that the ray, widened to a cube of half-size rho (max norm), touches,
# in the order the cube's leading face reaches them: a supercover 3D-DDA with per-axis front and rear
# cells. rho is an error bound, in units of M = max|o| + max|grid box corner| (every coordinate,
# difference and hit point involved is bounded by M):
#  - the triangle tests decide inside/outside on float32 v - o (and the watertight shear): the ray they
#    effectively test is displaced by up to geometry.BOX_SLACK_REL * M (8 ulps) from the exact ray
#    (what makes brute force itself lose rays on a small object seen from far away; a grid must find
#    every hit its triangle test finds, so it must visit the cells of the displaced ray too);
#  - an event time (plane +- rho - o) * inv carries 3 roundings (<= ~5 u M along the axis, u = 2^-24),
#    start points o + t * d and cell indices floor((x - origin) * inv_size) ~5 u M more, the hit t
#    (float64 plane distance rounded to float32) ~2 u M.
# rho = 2 * BOX_SLACK_REL * M covers the sum with room to spare. In ordinary scenes rho is ~1e-5 of a
# cell and the few extra cells cost nothing measurable; for an object a million times smaller than its
# distance it is a fair part of the object, and the walk visits what the float32 ray can touch.
FAT_REL = wp.constant(2.0 * BOX_SLACK_REL)


@wp.func
def fat_radius(o: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> float:
    """Half-size of the cube the traversal sweeps along the ray (see FAT_REL)."""
    mo = wp.max(wp.max(wp.abs(o[0]), wp.abs(o[1])), wp.abs(o[2]))
    ml = wp.max(wp.max(wp.abs(lo[0]), wp.abs(lo[1])), wp.abs(lo[2]))
    mh = wp.max(wp.max(wp.abs(hi[0]), wp.abs(hi[1])), wp.abs(hi[2]))
    return FAT_REL * (mo + wp.max(ml, mh)) + 1.0e-37


@wp.func
def fat_index(origin: float, inv_size: float, n: int, x: float) -> int:
    """floor((x - origin) / size) clamped to [0, n - 1] (x already widened by rho: no plane fix-up)."""
    f = wp.floor((x - origin) * inv_size)
    if not (f >= 0.0):  # also NaN
        return 0
    if f >= float(n - 1):
        return n - 1
    return int(f)


@wp.func
def fat_range(origin: float, inv_size: float, n: int, x: float, inv: float, rho: float):
    """(step s, plane offset e, last cell, front cell, rear cell) of the cube of half-size rho around
    coordinate x on one axis (see fat_axis)."""
    a = fat_index(origin, inv_size, n, x - rho)
    b = fat_index(origin, inv_size, n, x + rho)
    if inv < 0.0:
        return -1, 0, 0, a, b
    return 1, 1, n - 1, b, a


@wp.func
def fat_axis(origin: float, size: float, inv_size: float, n: int, x: float, o: float, inv: float, rho: float):
    """Start state of one axis for the cube of half-size rho around ray point coordinate x:
    (step s, plane offset e (the plane between cells f and f + s is f + e), last cell, front cell f,
    rear cell r, origin moved by the cube's leading face (oe) and trailing face (ol), next event time,
    rear leave time (INF: none pending)). (plane - oe) * inv is when the cube enters the next cell,
    (plane - ol) * inv when it leaves the cell before that plane (at the last cell: the grid). The side
    comes from the sign of the reciprocal, so -0.0 steps up like +0.0."""
    s, e, last, f, r = fat_range(origin, inv_size, n, x, inv, rho)
    oe = o + float(s) * rho
    ol = o - float(s) * rho
    # next event: the cube entering cell f + s, or (f is the last cell) leaving the grid
    te = float(0.0)
    if f == last:
        te = (grid_plane(origin, size, f + e) - ol) * inv
    else:
        te = (grid_plane(origin, size, f + e) - oe) * inv
    tl = INF
    if r != f:
        tl = (grid_plane(origin, size, r + e) - ol) * inv
    return s, e, last, f, r, oe, ol, te, tl


@wp.func
def all_triangles(tris: Triangles, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Every triangle once: the query of last resort when the cube the walk sweeps (see FAT_REL) is as
    wide as a good part of the grid (a small object seen from very far away), where the walk would
    visit more cells than there are and test triangles several times."""
    best = empty_hit()
    best_t = tmax
    n = tris.data.shape[0] / 3
    for prim in range(n):
        q = intersect_triangle(tris, ray, prim, tmin, best_t)
        if q[0] < best_t:
            best_t = q[0]
            best.u = q[1]
            best.v = q[2]
            best.prim = prim
            if any_hit != 0:
                best.tests = prim + 1
                best.t = best_t
                return best
    best.tests = n
    if best.prim >= 0:
        best.t = best_t
    return best


@wp.func
def sweep_too_wide(rho: float, inv_size: wp.vec3, res: wp.vec3i) -> bool:
    """True when the cube is at least a cell wide and the walk would visit about as many cells as
    the grid has: (1 + 2 rho / size)^2 cells per step over res.x + res.y + res.z steps."""
    w = 1.0 + 2.0 * rho * wp.max(wp.max(inv_size[0], inv_size[1]), inv_size[2])
    return w >= 2.0 and w * w * float(res[0] + res[1] + res[2]) > float(res[0]) * float(res[1]) * float(res[2])


@wp.func
def uniform_grid_query(g: UniformGrid, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Conservative 3D-DDA (see FAT_REL): every cell that the cube of half-size rho swept along the
    ray touches is visited once, in the order its leading face reaches them (per axis: the front
    cell, the rear cell still touched, the next entry and rear leave times). A hit found in a cell
    only shortens the search: the walk stops once the next entry time is >= the best t, and every
    entry time is a lower bound, so no nearer hit is left behind. The common case (the cube in one
    cell, the cell left behind gone before the next event) is a plain 3D-DDA step."""
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    lo = g.lo
    cs = g.cell_size
    ics = g.inv_cell_size
    rx = g.res[0]
    ry = g.res[1]
    rz = g.res[2]
    ghi = wp.vec3(grid_plane(lo[0], cs[0], rx), grid_plane(lo[1], cs[1], ry), grid_plane(lo[2], cs[2], rz))
    rho = fat_radius(ray.o, lo, ghi)
    fat = wp.vec3(rho, rho, rho)
    span = ray_box(ray, lo - fat, ghi + fat, tmin, tmax)
    if not (span[0] <= span[1]):
        return best
    if sweep_too_wide(rho, ics, g.res):
        return all_triangles(g.tris, ray, tmin, tmax, any_hit)
    p = ray.o + span[0] * ray.d
    vx = ray.inv_d[0]
    vy = ray.inv_d[1]
    vz = ray.inv_d[2]
    sx, ex, lastx, fx, bx, oex, olx, tex, tlx = fat_axis(lo[0], cs[0], ics[0], rx, p[0], ray.o[0], vx, rho)
    sy, ey, lasty, fy, by, oey, oly, tey, tly = fat_axis(lo[1], cs[1], ics[1], ry, p[1], ray.o[1], vy, rho)
    sz, ez, lastz, fz, bz, oez, olz, tez, tlz = fat_axis(lo[2], cs[2], ics[2], rz, p[2], ray.o[2], vz, rho)
    dlx = 2.0 * rho * wp.abs(vx)
    dly = 2.0 * rho * wp.abs(vy)
    dlz = 2.0 * rho * wp.abs(vz)
    strx = sx
    stry = sy * rx
    strz = sz * rx * ry
    x0 = wp.min(fx, bx)
    x1 = wp.max(fx, bx)
    y0 = wp.min(fy, by)
    y1 = wp.max(fy, by)
    z0 = wp.min(fz, bz)
    z1 = wp.max(fz, bz)
    x = x0
    y = y0
    z = z0
    c = (z * ry + y) * rx + x
    multi = x0 != x1 or y0 != y1 or z0 != z1
    # fast state: the cube is in one cell (rear == front on every axis) except that the cell left
    # behind by the last step may still be touched until tpend (on axis kpend)
    tpend = float(INF)  # INF: the general state (a range of several cells on some axis)
    if not multi:
        tpend = -INF
    kpend = int(0)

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
    steps = int(0)
    max_steps = g.max_steps
    while steps < max_steps:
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
        if multi:
            # the rest of the block (odometer, x fastest)
            if x < x1:
                x += 1
                c += 1
                continue
            if y < y1 or z < z1:
                x = x0
                if y < y1:
                    y += 1
                else:
                    y = y0
                    z += 1
                c = (z * ry + y) * rx + x
                continue
        steps += 1
        # next event: the cube entering a new cell on the earliest axis (or leaving the grid)
        te = float(0.0)
        if tex <= tey and tex <= tez:
            te = tex
            if best_t <= te:
                break
            if tpend < te:
                # one cell before and after (the cell left behind is gone): a plain 3D-DDA step
                if fx == lastx:
                    break  # the cube has left the grid
                fx += sx
                c += strx
                tex = (grid_plane(lo[0], cs[0], fx + ex) - wp.where(fx == lastx, olx, oex)) * vx
                tpend = te + dlx
                kpend = 0
                continue
        elif tey <= tez:
            te = tey
            if best_t <= te:
                break
            if tpend < te:
                if fy == lasty:
                    break
                fy += sy
                c += stry
                tey = (grid_plane(lo[1], cs[1], fy + ey) - wp.where(fy == lasty, oly, oey)) * vy
                tpend = te + dly
                kpend = 1
                continue
        else:
            te = tez
            if best_t <= te:
                break
            if tpend < te:
                if fz == lastz:
                    break
                fz += sz
                c += strz
                tez = (grid_plane(lo[2], cs[2], fz + ez) - wp.where(fz == lastz, olz, oez)) * vz
                tpend = te + dlz
                kpend = 2
                continue
        if tpend < INF:
            # the cell left behind by the last step is still touched: the full state
            bx = fx
            by = fy
            bz = fz
            tlx = INF
            tly = INF
            tlz = INF
            if kpend == 0:
                bx = fx - sx
                tlx = tpend
            elif kpend == 1:
                by = fy - sy
                tly = tpend
            else:
                bz = fz - sz
                tlz = tpend
            tpend = INF
        # general path: rear cells the cube has left (strictly) before te
        while bx != fx and tlx < te:
            bx += sx
            tlx = INF
            if bx != fx:
                tlx = (grid_plane(lo[0], cs[0], bx + ex) - olx) * vx
        while by != fy and tly < te:
            by += sy
            tly = INF
            if by != fy:
                tly = (grid_plane(lo[1], cs[1], by + ey) - oly) * vy
        while bz != fz and tlz < te:
            bz += sz
            tlz = INF
            if bz != fz:
                tlz = (grid_plane(lo[2], cs[2], bz + ez) - olz) * vz
        # the new cells: the new front slab times the current ranges of the other two axes
        if tex == te:
            if fx == lastx:
                break
            single = bx == fx
            fx += sx
            if fx == lastx:
                tex = (grid_plane(lo[0], cs[0], fx + ex) - olx) * vx
            else:
                tex = (grid_plane(lo[0], cs[0], fx + ex) - oex) * vx
            if single:
                tlx = te + dlx
            x0 = fx
            x1 = fx
            y0 = wp.min(fy, by)
            y1 = wp.max(fy, by)
            z0 = wp.min(fz, bz)
            z1 = wp.max(fz, bz)
            if single and by == fy and bz == fz:
                tpend = tlx
                kpend = 0
        elif tey == te:
            if fy == lasty:
                break
            single = by == fy
            fy += sy
            if fy == lasty:
                tey = (grid_plane(lo[1], cs[1], fy + ey) - oly) * vy
            else:
                tey = (grid_plane(lo[1], cs[1], fy + ey) - oey) * vy
            if single:
                tly = te + dly
            x0 = wp.min(fx, bx)
            x1 = wp.max(fx, bx)
            y0 = fy
            y1 = fy
            z0 = wp.min(fz, bz)
            z1 = wp.max(fz, bz)
            if single and bx == fx and bz == fz:
                tpend = tly
                kpend = 1
        else:
            if fz == lastz:
                break
            single = bz == fz
            fz += sz
            if fz == lastz:
                tez = (grid_plane(lo[2], cs[2], fz + ez) - olz) * vz
            else:
                tez = (grid_plane(lo[2], cs[2], fz + ez) - oez) * vz
            if single:
                tlz = te + dlz
            x0 = wp.min(fx, bx)
            x1 = wp.max(fx, bx)
            y0 = wp.min(fy, by)
            y1 = wp.max(fy, by)
            z0 = fz
            z1 = fz
            if single and bx == fx and by == fy:
                tpend = tlz
                kpend = 2
        x = x0
        y = y0
        z = z0
        c = (z * ry + y) * rx + x
        multi = x0 != x1 or y0 != y1 or z0 != z1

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
