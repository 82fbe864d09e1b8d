"""Grid math shared by the grids (uniform, hashed, two-level, irregular), each idea once: the scene box
and its padding, Cleary's resolution formula, box -> cell range, the exact (cell, prim) pairs of a
regular grid, sorted keys -> cell ranges, the int64 total of a count array, the conservative ("fat
ray") 3D-DDA: one walk state and its step, and the triangle tests of one cell's references.

Cell planes and boxes themselves come from geometry.grid_plane / grid_box."""

import warp as wp

# the kernels here are build passes: no adjoints (the @wp.funcs compile into their callers' modules)
wp.set_module_options({"enable_backward": False})

from .geometry import (BOX_SLACK_REL, INF, Hit, Ray, Triangles, box_abs_max, empty_hit, grid_box, grid_plane,
                       intersect_triangle, ray_box, ray_valid, triangle_box_overlap)

# the direct-mapped mailbox of the triangles a walk tested (uniform grid, octree): slot = prim & (size - 1)
MAILBOX_SIZE = 8  # a power of two
mailbox_vec = wp.types.vector(length=MAILBOX_SIZE, dtype=wp.int32)
MAILBOX_MASK = wp.constant(MAILBOX_SIZE - 1)

# ---------------------------------------------------------------- scene box, padding, resolution
# Padding of the scene box, per side and axis, the largest of: a fraction of the axis (no geometry on
# the outer faces), a fraction of the largest extent (a flat axis gets a thickness of its own), 64+
# float32 ulps of the largest coordinate (outlasts the rounding of every plane, so each triangle stays
# strictly inside plane 0 .. plane res) and a floor for a scene in one point at the origin.
PAD_REL = wp.constant(1.0e-3)
PAD_FLAT_REL = wp.constant(1.0e-5)
PAD_MAG_REL = wp.constant(8.0e-6)
PAD_MIN = wp.constant(1.0e-30)
# bbox -> cell range widening, in cell units: floor() of a coordinate on a cell plane may fall on either
# side, so a triangle touching a plane goes to both cells (an extra candidate costs a test, a missing
# one is a hole)
RANGE_EPS = wp.constant(1.0e-4)


@wp.func
def tri_bounds(verts: wp.array(dtype=wp.vec3), p: int):
    """Bounding box of triangle p in the scene's (v0, v1, v2) layout (what every build reads)."""
    a = verts[3 * p]
    b = verts[3 * p + 1]
    c = verts[3 * p + 2]
    return wp.min(wp.min(a, b), c), wp.max(wp.max(a, b), c)


@wp.kernel
def scene_bounds(verts: wp.array(dtype=wp.vec3), box: wp.array(dtype=float)):
    """box = (min xyz, max xyz) of the triangles (start it at (+inf, -inf)): stray vertices no face
    uses do not count."""
    p = wp.tid()
    lo, hi = tri_bounds(verts, p)
    for a in range(3):
        wp.atomic_min(box, a, lo[a])
        wp.atomic_max(box, 3 + a, hi[a])


@wp.func
def padded_box(lo: wp.vec3, hi: wp.vec3):
    """The grid box of the triangle box [lo, hi] (see PAD_REL)."""
    e = hi - lo
    emax = wp.max(wp.max(e[0], e[1]), e[2])
    floor_pad = wp.max(wp.max(PAD_FLAT_REL * emax, PAD_MAG_REL * box_abs_max(lo, hi)), PAD_MIN)
    plo = lo
    phi = hi
    for a in range(3):
        pad = wp.max(PAD_REL * e[a], floor_pad)
        plo[a] = lo[a] - pad
        phi[a] = hi[a] + pad
    return plo, phi


@wp.func
def cleary_resolution(ext: wp.vec3, target: float, max_res: int) -> wp.vec3i:
    """Cleary's formula: res_a = floor(ext_a * cbrt(target / volume)) in [1, max_res], for about
    target cells as close to cubes as the box allows. An axis that would get less than one cell (flat
    or thin boxes) is pinned to 1 and the target spread over the others, so a flat box still gets
    ~target cells in its plane. In float64: the volume of a large box overflows float32."""
    free = wp.vec3i(0, 0, 0)
    for a in range(3):
        if ext[a] > 0.0:
            free[a] = 1
    r = wp.float64(0.0)
    for _it in range(3):
        k = int(0)
        vol = wp.float64(1.0)
        for a in range(3):
            if free[a] != 0:
                k += 1
                vol = vol * wp.float64(ext[a])
        r = wp.float64(0.0)
        if k > 0 and target > 0.0:
            r = wp.pow(wp.float64(target) / vol, wp.float64(1.0) / wp.float64(k))
        changed = int(0)
        for a in range(3):
            if free[a] != 0 and wp.float64(ext[a]) * r < wp.float64(1.0):
                free[a] = 0
                changed = 1
        if changed == 0:
            break
    res = wp.vec3i(1, 1, 1)
    for a in range(3):
        if free[a] != 0:
            # clamped in float first: never cast an out-of-range float to int
            x = wp.clamp(wp.floor(wp.float64(ext[a]) * r), wp.float64(1.0), wp.float64(max_res))
            res[a] = int(x)
    return res


@wp.kernel
def grid_setup(box: wp.array(dtype=float), target: float, max_res: int, out_box: wp.array(dtype=float),
               out_res: wp.array(dtype=int)):
    """One thread: the padded grid box of the triangle box `box` and Cleary's resolution for `target`
    cells over it (what the host reads back to size a grid)."""
    lo, hi = padded_box(wp.vec3(box[0], box[1], box[2]), wp.vec3(box[3], box[4], box[5]))
    res = cleary_resolution(hi - lo, target, max_res)
    for a in range(3):
        out_box[a] = lo[a]
        out_box[3 + a] = hi[a]
        out_res[a] = res[a]


@wp.func
def box_cells(bmin: wp.vec3, bmax: wp.vec3, org: wp.vec3, inv: wp.vec3, res: wp.vec3i):
    """Cells [lo, hi] (inclusive) of a grid (origin org, inverse cell size inv, res cells per axis)
    that the box [bmin, bmax] may touch, widened by RANGE_EPS cells and clamped; NaN: the whole axis."""
    lo = wp.vec3i(0, 0, 0)
    hi = wp.vec3i(0, 0, 0)
    for a in range(3):
        top = float(res[a] - 1)
        x0 = wp.floor((bmin[a] - org[a]) * inv[a] - RANGE_EPS)
        x1 = wp.floor((bmax[a] - org[a]) * inv[a] + RANGE_EPS)
        hi[a] = res[a] - 1
        if x0 > 0.0:
            lo[a] = wp.min(int(wp.min(x0, top)), res[a] - 1)  # float(res - 1) may round up
        if x1 < top:
            hi[a] = int(wp.max(x1, 0.0))
    return lo, hi


@wp.func
def tri_cells(verts: wp.array(dtype=wp.vec3), p: int, org: wp.vec3, inv: wp.vec3, res: wp.vec3i):
    """box_cells of triangle p's bounding box."""
    bmin, bmax = tri_bounds(verts, p)
    return box_cells(bmin, bmax, org, inv, res)


@wp.func
def tri_cell_count(verts: wp.array(dtype=wp.vec3), p: int, org: wp.vec3, inv: wp.vec3, res: wp.vec3i) -> int:
    """How many cells tri_cells gives triangle p (its bounding box's, no exact test)."""
    lo, hi = tri_cells(verts, p, org, inv, res)
    return (hi[0] - lo[0] + 1) * (hi[1] - lo[1] + 1) * (hi[2] - lo[2] + 1)


@wp.func
def emit_tri_cells(verts: wp.array(dtype=wp.vec3), p: int, org: wp.vec3, inv: wp.vec3, res: wp.vec3i, o: int,
                   keys: wp.array(dtype=int), vals: wp.array(dtype=int)) -> int:
    """Writes (cell key, p) for each of tri_cells' cells from slot o on, x fastest; returns the end slot."""
    lo, hi = tri_cells(verts, p, org, inv, res)
    k = o
    for z in range(lo[2], hi[2] + 1):
        for y in range(lo[1], hi[1] + 1):
            for x in range(lo[0], hi[0] + 1):
                keys[k] = x + res[0] * (y + res[1] * z)
                vals[k] = p
                k += 1
    return k


# ---------------------------------------------------------------- exact cell overlaps: (cell, prim) pairs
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


# ---------------------------------------------------------------- sizes: sorted keys -> ranges, totals
@wp.kernel
def sorted_key_offsets(keys: wp.array(dtype=int), n: int, num_bins: int, offsets: wp.array(dtype=int)):
    """n + 1 threads; ascending keys[:n] in [0, num_bins) -> offsets[k] = first index with key >= k
    (num_bins + 1 entries, CSR: bin k is [offsets[k], offsets[k + 1])). Each thread fills the bins
    that start at its position: no atomics, deterministic."""
    i = wp.tid()
    prev = int(-1)
    if i > 0:
        prev = keys[i - 1]
    cur = num_bins
    if i < n:
        cur = keys[i]
    for k in range(prev + 1, cur + 1):
        offsets[k] = i


@wp.kernel
def sum_counts(counts: wp.array(dtype=int), total: wp.array(dtype=wp.int64)):
    """int64 sum of int32 counts: an int32 scan wraps silently, this does not."""
    wp.atomic_add(total, 0, wp.int64(counts[wp.tid()]))


# ---------------------------------------------------------------- conservative ("fat ray") 3D-DDA
# The walk visits every cell that the ray, widened to a cube of half-size rho (max norm), touches, in
# the order the cube's leading face reaches them: a supercover 3D-DDA with per-axis front and rear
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
# Every plane is recomputed from grid_plane (the function the builds use for cell boxes), never
# accumulated; the side of every step comes from the sign of inv_d, so -0.0 steps up like +0.0.
# Inlining: the per-cell step (fat_walk_next) and the pieces of a step are forced inline so the walk
# state stays in registers; fat_general_step, the walk start and the set-up are left to the compiler
# (forcing them too measured no faster and doubled the trace kernels' compile time: the hint inlines
# the adjoints as well).
FAT_REL = wp.constant(2.0 * BOX_SLACK_REL)


@wp.func
def fat_radius(o: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> float:
    """Half-size of the cube the walk sweeps along the ray (see FAT_REL)."""
    mo = wp.max(wp.max(wp.abs(o[0]), wp.abs(o[1])), wp.abs(o[2]))
    return FAT_REL * (mo + box_abs_max(lo, hi)) + 1.0e-37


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
    coordinate x on one axis (see FatAxis)."""
    a = fat_index(origin, inv_size, n, x - rho)
    b = fat_index(origin, inv_size, n, x + rho)
    if inv < 0.0:
        return -1, 0, 0, a, b
    return 1, 1, n - 1, b, a


@wp.struct
class FatAxis:
    """One axis of the walk. (plane - oe) * inv is when the cube enters the next cell, (plane - ol) *
    inv when it leaves the cell before that plane (at the last cell: the grid)."""

    org: float  # grid origin on this axis
    size: float  # cell size
    inv: float  # the ray's inv_d on this axis
    s: int  # step, +1 or -1
    e: int  # plane offset: the plane between cells f and f + s is f + e
    last: int  # the last cell in the step direction
    f: int  # front cell (the cube's leading face)
    b: int  # rear cell (its trailing face)
    oe: float  # origin moved by the leading face
    ol: float  # ... and by the trailing face
    te: float  # next event: the cube enters cell f + s (f the last cell: it leaves the grid)
    tl: float  # the trailing face leaves cell b (INF: b == f)
    dl: float  # 2 rho |inv|: how long the cube takes to cross a plane


@wp.func(inline=True)
def fat_front_time(a: FatAxis) -> float:
    """Next event time of front cell a.f (entering the next cell, or leaving the grid)."""
    return (grid_plane(a.org, a.size, a.f + a.e) - wp.where(a.f == a.last, a.ol, a.oe)) * a.inv


@wp.func(inline=True)
def fat_rear_time(a: FatAxis) -> float:
    """When the cube leaves rear cell a.b (INF while a.b is the front cell)."""
    if a.b == a.f:
        return INF
    return (grid_plane(a.org, a.size, a.b + a.e) - a.ol) * a.inv


@wp.func
def fat_axis(origin: float, size: float, inv_size: float, n: int, x: float, o: float, inv: float,
             rho: float) -> FatAxis:
    """Start state of one axis for the cube of half-size rho around ray point coordinate x."""
    a = FatAxis()
    a.org = origin
    a.size = size
    a.inv = inv
    s, e, last, f, b = fat_range(origin, inv_size, n, x, inv, rho)
    a.s = s
    a.e = e
    a.last = last
    a.f = f
    a.b = b
    a.oe = o + float(s) * rho
    a.ol = o - float(s) * rho
    a.dl = 2.0 * rho * wp.abs(inv)
    a.te = fat_front_time(a)
    a.tl = fat_rear_time(a)
    return a


@wp.func(inline=True)
def fat_advance(a: FatAxis) -> FatAxis:
    """The front moves into the next cell (the caller checked a.f != a.last)."""
    r = a
    r.f = a.f + a.s
    r.te = fat_front_time(r)
    return r


@wp.func(inline=True)
def fat_drop_rear(a: FatAxis, te: float) -> FatAxis:
    """Rear cells the cube has left (strictly) before te."""
    r = a
    while r.b != r.f and r.tl < te:
        r.b = r.b + r.s
        r.tl = fat_rear_time(r)
    return r


@wp.struct
class FatWalk:
    """The walk: three axes, the block of cells to visit now (the new front slab times the other
    axes' ranges) with its odometer (x fastest), and the fast state: the cube in one cell except that
    the cell left behind by the last step on axis kpend is still touched until tpend (tpend = INF: the
    general state; -INF: the cube in one cell, nothing pending)."""

    x: FatAxis
    y: FatAxis
    z: FatAxis
    lo: wp.vec3i  # block [lo, hi]
    hi: wp.vec3i
    cur: wp.vec3i  # the cell to visit (the odometer in a block)
    stride: wp.vec3i  # linear index c = dot(cur, stride); zero where the caller needs none
    dc: wp.vec3i  # stride * step per axis
    c: int
    multi: bool  # the block has more than one cell
    tpend: float
    kpend: int
    t: float  # event time at which the cube reached the current cells
    steps: int  # events so far; the walk ends at max_steps (a guard against a broken structure)
    max_steps: int


@wp.func
def fat_walk_start(org: wp.vec3, size: wp.vec3, inv_size: wp.vec3, res: wp.vec3i, ray: Ray, rho: float, t: float,
                   stride: wp.vec3i, max_steps: int) -> FatWalk:
    """The walk over a grid (origin org, cell size size, res cells) from ray parameter t (where the
    cube is in the grid box): its first block is every cell the cube touches there."""
    p = ray.o + t * ray.d
    w = FatWalk()
    w.x = fat_axis(org[0], size[0], inv_size[0], res[0], p[0], ray.o[0], ray.inv_d[0], rho)
    w.y = fat_axis(org[1], size[1], inv_size[1], res[1], p[1], ray.o[1], ray.inv_d[1], rho)
    w.z = fat_axis(org[2], size[2], inv_size[2], res[2], p[2], ray.o[2], ray.inv_d[2], rho)
    w.lo = wp.vec3i(wp.min(w.x.f, w.x.b), wp.min(w.y.f, w.y.b), wp.min(w.z.f, w.z.b))
    w.hi = wp.vec3i(wp.max(w.x.f, w.x.b), wp.max(w.y.f, w.y.b), wp.max(w.z.f, w.z.b))
    w.cur = w.lo
    w.stride = stride
    w.dc = wp.vec3i(w.x.s * stride[0], w.y.s * stride[1], w.z.s * stride[2])
    w.c = w.lo[0] * stride[0] + w.lo[1] * stride[1] + w.lo[2] * stride[2]
    w.multi = w.lo[0] != w.hi[0] or w.lo[1] != w.hi[1] or w.lo[2] != w.hi[2]
    w.tpend = INF
    if not w.multi:
        w.tpend = -INF
    w.kpend = 0
    w.t = t
    w.steps = 0
    w.max_steps = max_steps
    return w


@wp.func(inline=True)
def fat_block_next(w: FatWalk):
    """(True, cell, its linear index): the next cell of the current block (odometer, x fastest);
    (False, ...) when the block is done."""
    cur = w.cur
    if cur[0] < w.hi[0]:
        cur[0] = cur[0] + 1
        return True, cur, w.c + w.stride[0]
    if cur[1] < w.hi[1] or cur[2] < w.hi[2]:
        cur[0] = w.lo[0]
        if cur[1] < w.hi[1]:
            cur[1] = cur[1] + 1
        else:
            cur[1] = w.lo[1]
            cur[2] = cur[2] + 1
        return True, cur, cur[0] * w.stride[0] + cur[1] * w.stride[1] + cur[2] * w.stride[2]
    return False, cur, w.c


@wp.func
def fat_next_event(w: FatWalk):
    """(axis, time) of the next event: the earliest front on x, y, z (ties in that order)."""
    if w.x.te <= w.y.te and w.x.te <= w.z.te:
        return 0, w.x.te
    if w.y.te <= w.z.te:
        return 1, w.y.te
    return 2, w.z.te


@wp.func(inline=True)
def fat_hold(a: FatAxis, v: int, t_behind: float) -> FatAxis:
    """The axis with the cube in cell v alone (front = rear), except that (t_behind > -INF) the cell
    behind v is still touched until t_behind."""
    r = a
    r.f = v
    r.b = v
    r.tl = INF
    if t_behind > -INF:
        r.b = v - a.s
        r.tl = t_behind
    return r


@wp.func(inline=True)
def fat_unpend(w: FatWalk) -> FatWalk:
    """From the fast state to the general one: the pending cell left behind becomes the rear."""
    r = w
    if w.tpend < INF:
        r.x = fat_hold(w.x, w.x.f, wp.where(w.kpend == 0, w.tpend, -INF))
        r.y = fat_hold(w.y, w.y.f, wp.where(w.kpend == 1, w.tpend, -INF))
        r.z = fat_hold(w.z, w.z.f, wp.where(w.kpend == 2, w.tpend, -INF))
        r.tpend = INF
    return r


@wp.func(inline=True)
def fat_drop_rears(w: FatWalk, te: float) -> FatWalk:
    r = w
    r.x = fat_drop_rear(r.x, te)
    r.y = fat_drop_rear(r.y, te)
    r.z = fat_drop_rear(r.z, te)
    return r


@wp.func(inline=True)
def fat_enter(w: FatWalk, k: int, te: float):
    """The general state's step at event (k, te) (rears already dropped): the front of axis k enters
    its next slab; the new block is that slab times the other axes' current ranges. Back to the fast
    state when the cube is in one cell again. (walk, False): the cube has left the grid."""
    r = w
    lo = wp.vec3i(0, 0, 0)
    hi = wp.vec3i(0, 0, 0)
    if k == 0:
        if r.x.f == r.x.last:
            return r, False
        single = r.x.b == r.x.f
        r.x = fat_advance(r.x)
        if single:
            r.x.tl = te + r.x.dl
        lo = wp.vec3i(r.x.f, wp.min(r.y.f, r.y.b), wp.min(r.z.f, r.z.b))
        hi = wp.vec3i(r.x.f, wp.max(r.y.f, r.y.b), wp.max(r.z.f, r.z.b))
        if single and r.y.b == r.y.f and r.z.b == r.z.f:
            r.tpend = r.x.tl
            r.kpend = 0
    elif k == 1:
        if r.y.f == r.y.last:
            return r, False
        single = r.y.b == r.y.f
        r.y = fat_advance(r.y)
        if single:
            r.y.tl = te + r.y.dl
        lo = wp.vec3i(wp.min(r.x.f, r.x.b), r.y.f, wp.min(r.z.f, r.z.b))
        hi = wp.vec3i(wp.max(r.x.f, r.x.b), r.y.f, wp.max(r.z.f, r.z.b))
        if single and r.x.b == r.x.f and r.z.b == r.z.f:
            r.tpend = r.y.tl
            r.kpend = 1
    else:
        if r.z.f == r.z.last:
            return r, False
        single = r.z.b == r.z.f
        r.z = fat_advance(r.z)
        if single:
            r.z.tl = te + r.z.dl
        lo = wp.vec3i(wp.min(r.x.f, r.x.b), wp.min(r.y.f, r.y.b), r.z.f)
        hi = wp.vec3i(wp.max(r.x.f, r.x.b), wp.max(r.y.f, r.y.b), r.z.f)
        if single and r.x.b == r.x.f and r.y.b == r.y.f:
            r.tpend = r.z.tl
            r.kpend = 2
    r.lo = lo
    r.hi = hi
    r.cur = lo
    r.c = lo[0] * r.stride[0] + lo[1] * r.stride[1] + lo[2] * r.stride[2]
    r.multi = lo[0] != hi[0] or lo[1] != hi[1] or lo[2] != hi[2]
    r.t = te
    return r, True


@wp.func
def fat_general_step(w: FatWalk, k: int, te: float):
    """The general state's step at event (k, te): the pending rear, the rears left behind, the new
    front slab (the cube straddles planes: rare where rho is small against the cells)."""
    nxt, entered = fat_enter(fat_drop_rears(fat_unpend(w), te), k, te)
    return nxt, entered


@wp.func(inline=True)
def fat_walk_next(w: FatWalk, best_t: float):
    """The step: (walk, True) with the next cell to visit (w.cur, w.c), (walk, False) when the walk
    is over: the cube has left the grid, or the next entry time is >= best_t (entry times are lower
    bounds, so a hit found beyond the current cell only shortens the search and no nearer hit is
    left behind). The common case, the fast state's step (one cell before and after: a plain 3D-DDA
    step, the cell left behind pending until te + dl), is written out per axis: a step dispatched on
    a run-time axis measured 5-10% slower. No struct variable is rebound inside a branch (Warp would
    select whole structs after it)."""
    r = w
    if r.multi:
        more, cur, c = fat_block_next(r)
        if more:
            r.cur = cur
            r.c = c
            return r, True
    r.steps = r.steps + 1
    if r.steps >= r.max_steps:
        return r, False
    k = int(0)
    te = float(0.0)
    if r.x.te <= r.y.te and r.x.te <= r.z.te:
        te = r.x.te
        if best_t <= te:
            return r, False
        if r.tpend < te:
            if r.x.f == r.x.last:
                return r, False
            r.x = fat_advance(r.x)
            r.c = r.c + r.dc[0]
            r.cur[0] = r.x.f
            r.tpend = te + r.x.dl
            r.kpend = 0
            r.t = te
            return r, True
    elif r.y.te <= r.z.te:
        te = r.y.te
        if best_t <= te:
            return r, False
        if r.tpend < te:
            if r.y.f == r.y.last:
                return r, False
            r.y = fat_advance(r.y)
            r.c = r.c + r.dc[1]
            r.cur[1] = r.y.f
            r.tpend = te + r.y.dl
            r.kpend = 1
            r.t = te
            return r, True
        k = 1
    else:
        te = r.z.te
        if best_t <= te:
            return r, False
        if r.tpend < te:
            if r.z.f == r.z.last:
                return r, False
            r.z = fat_advance(r.z)
            r.c = r.c + r.dc[2]
            r.cur[2] = r.z.f
            r.tpend = te + r.z.dl
            r.kpend = 2
            r.t = te
            return r, True
        k = 2
    nxt, entered = fat_general_step(r, k, te)
    return nxt, entered


@wp.func
def sweep_too_wide(rho: float, inv_size: wp.vec3, res: wp.vec3i, cells: float) -> bool:
    """True when the cube is at least a cell wide and the walk would visit about as many cells as the
    structure has: (1 + 2 rho / size)^2 cells per step over res.x + res.y + res.z steps."""
    w = 1.0 + 2.0 * rho * wp.max(wp.max(inv_size[0], inv_size[1]), inv_size[2])
    return w >= 2.0 and w * w * float(res[0] + res[1] + res[2]) > cells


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


@wp.func(inline=True)
def walk_start(tmax: float):
    """A grid walk's state before any cell: (best_t, best_u, best_v, best_p, cost, tests) = (tmax: the
    search bound that each hit shortens, 0, 0, no triangle, no cell visited, no triangle tested)."""
    return tmax, float(0.0), float(0.0), int(-1), int(0), int(0)


@wp.func
def walk_result(best_t: float, best_u: float, best_v: float, best_p: int, cost: int, tests: int, capped: int) -> Hit:
    """A grid walk's answer: its best hit (a miss while best_p < 0), counters, and whether a loop guard
    ended it (see geometry.Hit.capped)."""
    best = empty_hit()
    best.capped = capped
    best.cost = cost
    best.tests = tests
    if best_p >= 0:
        best.t = best_t
        best.prim = best_p
        best.u = best_u
        best.v = best_v
    return best


@wp.func(inline=True)
def refs_hit(tris: Triangles, refs: wp.array(dtype=wp.int32), j: int, e: int, ray: Ray, tmin: float, best_t: float,
             best_u: float, best_v: float, best_p: int, any_hit: int):
    """Tests the triangles refs[j:e] (a cell's references) against the ray in [tmin, best_t):
    (best_t, best_u, best_v, best_p, tests, done) with the nearest hit so far; done: an any-hit
    query found one (stop)."""
    tests = int(0)
    done = bool(False)
    bt = best_t
    bu = best_u
    bv = best_v
    bp = best_p
    k = j
    while k < e:
        prim = refs[k]
        k += 1
        q = intersect_triangle(tris, ray, prim, tmin, bt)
        tests += 1
        if q[0] < bt:
            bt = q[0]
            bu = q[1]
            bv = q[2]
            bp = prim
            if any_hit != 0:
                done = True
                break
    return bt, bu, bv, bp, tests, done


@wp.func
def grid_walk_begin(lo: wp.vec3, cs: wp.vec3, ics: wp.vec3, res: wp.vec3i, ray: Ray, tmin: float, tmax: float,
                    stride: wp.vec3i, max_steps: int):
    """The start of a conservative walk over a regular grid (origin lo, cell size cs, res cells):
    (state, walk, rho, t_exit): state 0 when the fat ray misses the grid box in [tmin, tmax], 1 when the
    walk would be too wide (sweep_too_wide: test all_triangles instead), 2 with the walk from where the
    cube of half-size rho enters the grid box (t_exit: where it leaves)."""
    ghi = wp.vec3(grid_plane(lo[0], cs[0], res[0]), grid_plane(lo[1], cs[1], res[1]), grid_plane(lo[2], cs[2], res[2]))
    rho = fat_radius(ray.o, lo, ghi)
    fat = wp.vec3(rho, rho, rho)
    span = ray_box(ray, lo - fat, ghi + fat, tmin, tmax)
    w = FatWalk()
    if not (span[0] <= span[1]):
        return 0, w, rho, span[1]
    if sweep_too_wide(rho, ics, res, float(res[0]) * float(res[1]) * float(res[2])):
        return 1, w, rho, span[1]
    return 2, fat_walk_start(lo, cs, ics, res, ray, rho, span[0], stride, max_steps), rho, span[1]


@wp.func
def grid_walk_open(tris: Triangles, lo: wp.vec3, cs: wp.vec3, ics: wp.vec3, res: wp.vec3i, max_steps: int, ray: Ray,
                   tmin: float, tmax: float, any_hit: int):
    """grid_walk_begin for a grid whose cells are numbered x fastest, with the answers that need no walk:
    (walking, walk, rho, t_exit, hit); not walking: hit is the result (an invalid ray or interval or a
    miss of the grid box: empty; a sweep too wide: every triangle tested)."""
    if not ray_valid(ray) or not (tmin <= tmax):
        return False, FatWalk(), 0.0, 0.0, empty_hit()
    state, w, rho, t_exit = grid_walk_begin(lo, cs, ics, res, ray, tmin, tmax, wp.vec3i(1, res[0], res[0] * res[1]),
                                            max_steps)
    if state == 1:
        return False, w, rho, t_exit, all_triangles(tris, ray, tmin, tmax, any_hit)
    return state == 2, w, rho, t_exit, empty_hit()
