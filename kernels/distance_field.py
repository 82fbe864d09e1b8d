"""Distance fields / proximity clouds (Cohen & Sheffer 1994) over a regular grid: per empty cell its
Chebyshev (L-infinity) clearance in cells to the nearest non-empty cell, and the walk's jump over the
empty cube that clearance guarantees.

Field: dist[c] = 0 for a non-empty cell, else min(d, DIST_CAP) with d = max_a |c_a - n_a| minimised
over the non-empty cells n (uint8, saturating: a stored value is always a lower bound of d, exact
below DIST_CAP). Built exactly with a 3D summed-area table of the occupancy (one int32 per lattice
point, a temporary): d >= r iff the (2r - 1)-cube around c holds no non-empty cell, an O(1) box count,
so each cell finds d by a galloping then binary search over r (O(log d) box counts; no per-line
sequential transform, no sweep count to cap).

Jump: in an empty cell e with clearance c >= MIN_JUMP (any c >= 2 would be correct), every cell of
the cube B = [e - (c - 1), e + (c - 1)] is empty. The conservative walk (grid.FatWalk) visits the
cells that a cube of half-size rho around the ray touches; while the ray stays inside B shrunk by
2 rho (rho for the walk's cube, rho again for the rounding of the exit time, a few ulps of the same
magnitude M that rho is 2^-19 of), the walk would visit only cells of B: nothing to test. So the walk
restarts (grid.fat_walk_start, the same start as at the grid entry) where the ray leaves the shrunk
B. The restart block is every cell the cube touches there, so a non-empty cell the fat cube reaches
right after B is visited as before. Cells of the current block not visited yet are touched by the
cube at the current event time: inside B too (checked: the ray at that time must be inside the
shrunk B)."""

import warp as wp

wp.set_module_options({"enable_backward": False})

from .geometry import INF, Ray, grid_plane
from .grid import FatAxis, FatWalk, fat_walk_next, fat_walk_start

DIST_CAP = wp.constant(255)  # uint8 saturation
# the smallest clearance a jump is taken from: c = 1 is the cell itself; a c = 2 jump saves one or two DDA
# steps and costs a restart (fat_walk_start: three axes set up) of about as much, so 3 (single-thread A/B
# on sponza under load: 2 visited fewer cells, the speed difference was inside the noise)
MIN_JUMP = wp.constant(3)


# ---------------------------------------------------------------- build: summed-area table, field
@wp.kernel
def occupancy(ranges: wp.array(dtype=wp.vec2i), res: wp.vec3i, sat: wp.array(dtype=wp.int32)):
    """sat at lattice point (x + 1, y + 1, z + 1) (a (res + 1)^3 lattice, x fastest, zeroed) = 1 where
    cell (x, y, z) holds a reference."""
    c = wp.tid()
    x = c % res[0]
    y = (c / res[0]) % res[1]
    z = c / (res[0] * res[1])
    r = ranges[c]
    if r[0] != r[1]:
        sat[((z + 1) * (res[1] + 1) + y + 1) * (res[0] + 1) + x + 1] = 1


@wp.kernel
def prefix_lines(sat: wp.array(dtype=wp.int32), dims: wp.vec3i, axis: int):
    """One thread per lattice line along ``axis``: the inclusive running sum in place (three launches,
    one per axis, make the summed-area table)."""
    t = wp.tid()
    stride = int(1)
    n = dims[0]
    base = int(0)
    if axis == 0:
        base = t * dims[0]
    elif axis == 1:
        stride = dims[0]
        n = dims[1]
        base = (t / dims[0]) * dims[0] * dims[1] + t % dims[0]
    else:
        stride = dims[0] * dims[1]
        n = dims[2]
        base = t
    acc = int(0)
    for i in range(n):
        k = base + i * stride
        acc = acc + sat[k]
        sat[k] = acc


@wp.func
def sat_at(sat: wp.array(dtype=wp.int32), dims: wp.vec3i, x: int, y: int, z: int) -> wp.int64:
    return wp.int64(sat[(z * dims[1] + y) * dims[0] + x])


@wp.func
def cube_count(sat: wp.array(dtype=wp.int32), dims: wp.vec3i, res: wp.vec3i, x: int, y: int, z: int,
               r: int) -> wp.int64:
    """Non-empty cells within Chebyshev distance r of cell (x, y, z) (the cube clamped to the grid)."""
    x0 = wp.max(x - r, 0)
    y0 = wp.max(y - r, 0)
    z0 = wp.max(z - r, 0)
    x1 = wp.min(x + r, res[0] - 1) + 1
    y1 = wp.min(y + r, res[1] - 1) + 1
    z1 = wp.min(z + r, res[2] - 1) + 1
    top = sat_at(sat, dims, x1, y1, z1) - sat_at(sat, dims, x0, y1, z1) - sat_at(sat, dims, x1, y0, z1)
    top = top + sat_at(sat, dims, x0, y0, z1)
    bot = sat_at(sat, dims, x1, y1, z0) - sat_at(sat, dims, x0, y1, z0) - sat_at(sat, dims, x1, y0, z0)
    bot = bot + sat_at(sat, dims, x0, y0, z0)
    return top - bot


@wp.kernel
def clearance(ranges: wp.array(dtype=wp.vec2i), sat: wp.array(dtype=wp.int32), res: wp.vec3i,
              dist: wp.array(dtype=wp.uint8)):
    """dist[c]: 0 for a non-empty cell, else the smallest r with a non-empty cell within Chebyshev
    distance r (DIST_CAP when there is none within DIST_CAP - 1: a lower bound)."""
    c = wp.tid()
    r = ranges[c]
    if r[0] != r[1]:
        dist[c] = wp.uint8(0)
        return
    x = c % res[0]
    y = (c / res[0]) % res[1]
    z = c / (res[0] * res[1])
    dims = wp.vec3i(res[0] + 1, res[1] + 1, res[2] + 1)
    # invariant: no non-empty cell within lo; one within hi (or hi == DIST_CAP)
    lo = int(0)
    hi = int(1)
    while hi < DIST_CAP and cube_count(sat, dims, res, x, y, z, hi) == wp.int64(0):
        lo = hi
        hi = wp.min(2 * hi, DIST_CAP)
    while hi - lo > 1:
        mid = (lo + hi) / 2
        if cube_count(sat, dims, res, x, y, z, mid) > wp.int64(0):
            hi = mid
        else:
            lo = mid
    dist[c] = wp.uint8(hi)


# ---------------------------------------------------------------- traversal: the jump
@wp.func
def cube_axis_times(a: FatAxis, cell: int, c: int, o: float, m: float) -> wp.vec2:
    """(entry, exit) times of the ray on one axis through the cells [cell - c + 1, cell + c - 1] shrunk
    by m on both sides, in the walk's own arithmetic (grid_plane, the axis' inv_d and step side: a
    zero direction component has a finite 1e30 reciprocal, so no NaN)."""
    far = grid_plane(a.org, a.size, cell + a.e + a.s * (c - 1))
    near = grid_plane(a.org, a.size, cell + 1 - a.e - a.s * (c - 1))
    s = float(a.s)
    return wp.vec2((near - (o - s * m)) * a.inv, (far - (o + s * m)) * a.inv)


@wp.func
def clearance_exit(w: FatWalk, ray: Ray, rho: float, c: int) -> float:
    """Where the ray leaves the clearance cube of the walk's current cell (clearance c) shrunk by 2 rho;
    -INF when the ray at the walk's current event time is not inside it (then no jump)."""
    m = 2.0 * rho
    tx = cube_axis_times(w.x, w.cur[0], c, ray.o[0], m)
    ty = cube_axis_times(w.y, w.cur[1], c, ray.o[1], m)
    tz = cube_axis_times(w.z, w.cur[2], c, ray.o[2], m)
    t_in = wp.max(wp.max(tx[0], ty[0]), tz[0])
    t_out = wp.min(wp.min(tx[1], ty[1]), tz[1])
    if t_in <= w.t and t_out > w.t:
        return t_out
    return -INF


@wp.func
def jump_time(dist: wp.array(dtype=wp.uint8), w: FatWalk, ray: Ray, rho: float) -> float:
    """The jump target from the walk's current (empty) cell, or -INF for an ordinary step."""
    c = int(dist[w.c])
    if c < MIN_JUMP:
        return -INF
    return clearance_exit(w, ray, rho, c)


@wp.func(inline=True)
def walk_next_or_jump(w: FatWalk, best_t: float, tj: float, t_end: float, org: wp.vec3, size: wp.vec3,
                      inv_size: wp.vec3, res: wp.vec3i, ray: Ray, rho: float):
    """grid.fat_walk_next, or (tj > the walk's time) the jump: the walk restarted at tj (its steps
    carried over, the jump counted as one); the walk is over when tj is past best_t or t_end (where
    the fat cube leaves the grid box). Returns (walk, more).
    Step cap: the walk's own steps (its fronts' advances, monotone along the ray also across restarts)
    are at most res.x + res.y + res.z + 1 =: S; the caller sets max_steps = 2 S and jumps are taken
    only while steps < S, so max_steps is never reached by a sound walk (only ever fewer jumps)."""
    if tj > w.t and 2 * w.steps < w.max_steps:
        steps = w.steps + 1
        if tj >= best_t or tj >= t_end or steps >= w.max_steps:
            r = w
            r.steps = steps
            return r, False
        nw = fat_walk_start(org, size, inv_size, res, ray, rho, tj, w.stride, w.max_steps)
        nw.steps = steps
        return nw, True
    nxt, more = fat_walk_next(w, best_t)
    return nxt, more
