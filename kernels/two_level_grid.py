"""Two-level grid (Kalojanov, Billeter, Slusallek 2011): a coarse uniform top grid whose non-empty
cells each hold their own dense block of leaves, built by sorting (primitive, cell) pairs, and
traversed by a nested 3D-DDA. Build kernels and traversal side by side.

Layout: top_cells[c] = (first leaf, rx | ry << 8 | rz << 16) -- res 0 marks an empty top cell with
no leaves; a top cell's leaves are a dense rx*ry*rz block (x fastest) in the global leaf array;
leaf_offsets (L + 1 ints, CSR) give each leaf's range in refs (primitive ids, ascending per leaf)."""

import warp as wp

from .geometry import Hit, Ray, Triangles, empty_hit, make_ray, ray_box, ray_valid, test_prim, triangle_box_overlap

# bbox -> cell range padding, in cell units: a triangle touching a cell plane goes to both sides,
# so the rounding of the range never drops a cell that the traversal may put the hit point in
RANGE_PAD = wp.constant(1.0e-4)
LEAF_MAX_RES = wp.constant(255)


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
def cell_plane(org: float, size: float, i: int) -> float:
    """The i-th cell plane of one axis; every cell bound of build and traversal comes from here."""
    return org + float(i) * size


@wp.func
def cell_box(org: wp.vec3, size: wp.vec3, c: wp.vec3i):
    """World box of cell c of a grid with origin org and cell size size (top cells and leaves)."""
    lo = wp.vec3(cell_plane(org[0], size[0], c[0]), cell_plane(org[1], size[1], c[1]), cell_plane(org[2], size[2], c[2]))
    hi = wp.vec3(
        cell_plane(org[0], size[0], c[0] + 1), cell_plane(org[1], size[1], c[1] + 1), cell_plane(org[2], size[2], c[2] + 1)
    )
    return lo, hi


@wp.func
def unpack_res(packed: int) -> wp.vec3i:
    return wp.vec3i(packed & 255, (packed >> 8) & 255, (packed >> 16) & 255)


@wp.func
def leaf_size(top_size: wp.vec3, r: wp.vec3i) -> wp.vec3:
    return wp.vec3(top_size[0] / float(r[0]), top_size[1] / float(r[1]), top_size[2] / float(r[2]))


@wp.func
def grid_res(ext: wp.vec3, target: float, max_res: int) -> wp.vec3i:
    """Cleary's formula: res_i = floor(ext_i * cbrt(target / volume)), >= 1. Axes that would get
    less than one cell are fixed to 1 and the density is redistributed over the others (flat
    scenes would otherwise get ~1/(flat fraction) times too many cells)."""
    free = wp.vec3i(1, 1, 1)
    r = float(0.0)
    for _it in range(3):
        k = int(0)
        vol = float(1.0)
        for a in range(3):
            if free[a] != 0:
                k += 1
                vol *= ext[a]
        r = float(0.0)
        if k > 0 and vol > 0.0 and target > 0.0:
            r = wp.pow(target / vol, 1.0 / float(k))
        changed = int(0)
        for a in range(3):
            if free[a] != 0 and ext[a] * r < 1.0:
                free[a] = 0
                changed = 1
        if changed == 0:
            break
    res = wp.vec3i(1, 1, 1)
    for a in range(3):
        if free[a] != 0:
            x = wp.clamp(wp.floor(ext[a] * r), 1.0, float(max_res))
            res[a] = int(x)
    return res


@wp.func
def tri_bounds(verts: wp.array(dtype=wp.vec3), p: int):
    # the build always reads the scene's (v0, v1, v2), whatever layout the traversal test uses
    v0 = verts[3 * p]
    v1 = verts[3 * p + 1]
    v2 = verts[3 * p + 2]
    return wp.min(wp.min(v0, v1), v2), wp.max(wp.max(v0, v1), v2)


@wp.func
def cell_range(bmin: wp.vec3, bmax: wp.vec3, org: wp.vec3, inv: wp.vec3, dims: wp.vec3i):
    """Cells [lo, hi] (inclusive) touched by box [bmin, bmax], padded by RANGE_PAD cells, clamped."""
    lo = wp.vec3i(0, 0, 0)
    hi = wp.vec3i(0, 0, 0)
    for a in range(3):
        top = float(dims[a] - 1)
        # clamp in float first: never cast an out-of-range float to int
        x0 = wp.clamp(wp.floor((bmin[a] - org[a]) * inv[a] - RANGE_PAD), 0.0, top)
        x1 = wp.clamp(wp.floor((bmax[a] - org[a]) * inv[a] + RANGE_PAD), 0.0, top)
        lo[a] = int(x0)
        hi[a] = int(x1)
    return lo, hi


# ---------------------------------------------------------------- build kernels


@wp.kernel
def scene_bounds(verts: wp.array(dtype=wp.vec3), box: wp.array(dtype=float)):
    p = wp.tid()
    lo, hi = tri_bounds(verts, p)
    for a in range(3):
        wp.atomic_min(box, a, lo[a])
        wp.atomic_max(box, 3 + a, hi[a])


@wp.kernel
def top_grid_setup(box: wp.array(dtype=float), target: float, max_res: int, out: wp.array(dtype=float)):
    """One thread: guarded extent, padded box and top resolution -> out = (org, size, dims)."""
    lo = wp.vec3(box[0], box[1], box[2])
    hi = wp.vec3(box[3], box[4], box[5])
    e = hi - lo
    emax = wp.max(wp.max(e[0], e[1]), e[2])
    mag = wp.max(wp.max(wp.max(wp.abs(lo[0]), wp.abs(lo[1])), wp.max(wp.abs(lo[2]), wp.abs(hi[0]))), wp.max(wp.abs(hi[1]), wp.abs(hi[2])))
    if not (emax > 0.0):  # all triangles in one point
        emax = wp.max(mag * 1.0e-3, 1.0e-6)
    for a in range(3):
        # flat scene guard: every extent >= 1e-4 of the largest, kept centred on the geometry
        ea = wp.max(e[a], 1.0e-4 * emax)
        c = 0.5 * (lo[a] + hi[a])
        lo[a] = c - 0.5 * ea
        hi[a] = c + 0.5 * ea
        e[a] = ea
    res = grid_res(e, target, max_res)
    for a in range(3):
        # pad after choosing the resolution: no geometry on the outer faces; at least a few ulps
        pad = wp.max(1.0e-3 * e[a], 1.0e-6 * mag)
        o = lo[a] - pad
        s = (hi[a] + pad - o) / float(res[a])
        out[a] = o
        out[3 + a] = s
        out[6 + a] = float(res[a])


@wp.kernel
def count_top_pairs(
    verts: wp.array(dtype=wp.vec3), org: wp.vec3, inv: wp.vec3, dims: wp.vec3i, counts: wp.array(dtype=int)
):
    p = wp.tid()
    bmin, bmax = tri_bounds(verts, p)
    lo, hi = cell_range(bmin, bmax, org, inv, dims)
    counts[p] = (hi[0] - lo[0] + 1) * (hi[1] - lo[1] + 1) * (hi[2] - lo[2] + 1)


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
    bmin, bmax = tri_bounds(verts, p)
    lo, hi = cell_range(bmin, bmax, org, inv, dims)
    o = offsets[p]
    for z in range(lo[2], hi[2] + 1):
        for y in range(lo[1], hi[1] + 1):
            for x in range(lo[0], hi[0] + 1):
                keys[o] = x + dims[0] * (y + dims[1] * z)
                vals[o] = p
                o += 1


@wp.kernel
def csr_from_sorted(keys: wp.array(dtype=int), n: int, num_bins: int, offsets: wp.array(dtype=int)):
    """Sorted keys -> offsets[k] = first index with key >= k (num_bins + 1 entries): each thread
    fills the gap of bins that start at its position; no atomics, deterministic."""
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
    r = grid_res(cell_size, density * float(n), LEAF_MAX_RES)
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
def leaf_pairs(
    verts: wp.array(dtype=wp.vec3),
    org: wp.vec3,
    cell_size: wp.vec3,
    dims: wp.vec3i,
    top_cells: wp.array(dtype=wp.vec2i),
    cell: int,
    prim: int,
    exact: int,
    keys: wp.array(dtype=int),
    vals: wp.array(dtype=int),
    out: int,
    emit: int,
) -> int:
    """Counts (emit == 0) or writes at out (emit == 1) the (leaf, prim) pairs of one top-level pair;
    count and emit run the same code, so they always agree."""
    tc = top_cells[cell]
    r = unpack_res(tc[1])
    top_lo, top_hi = cell_box(org, cell_size, top_coords(cell, dims))
    ls = leaf_size(cell_size, r)
    inv = wp.vec3(1.0 / ls[0], 1.0 / ls[1], 1.0 / ls[2])
    bmin, bmax = tri_bounds(verts, prim)
    lo, hi = cell_range(bmin, bmax, top_lo, inv, r)
    v0 = verts[3 * prim]
    v1 = verts[3 * prim + 1]
    v2 = verts[3 * prim + 2]
    n = int(0)
    for z in range(lo[2], hi[2] + 1):
        for y in range(lo[1], hi[1] + 1):
            for x in range(lo[0], hi[0] + 1):
                lc = wp.vec3i(x, y, z)
                keep = True
                if exact != 0:
                    llo, lhi = cell_box(top_lo, ls, lc)
                    keep = triangle_box_overlap(v0, v1, v2, llo, lhi)
                if keep:
                    if emit != 0:
                        keys[out + n] = tc[0] + x + r[0] * (y + r[1] * z)
                        vals[out + n] = prim
                    n += 1
    return n


@wp.kernel
def count_leaf_pairs(
    verts: wp.array(dtype=wp.vec3),
    org: wp.vec3,
    cell_size: wp.vec3,
    dims: wp.vec3i,
    top_cells: wp.array(dtype=wp.vec2i),
    top_keys: wp.array(dtype=int),
    top_vals: wp.array(dtype=int),
    exact: int,
    counts: wp.array(dtype=int),
):
    j = wp.tid()
    counts[j] = leaf_pairs(verts, org, cell_size, dims, top_cells, top_keys[j], top_vals[j], exact, counts, counts, 0, 0)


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
    offsets: wp.array(dtype=int),
    keys: wp.array(dtype=int),
    vals: wp.array(dtype=int),
):
    j = wp.tid()
    leaf_pairs(verts, org, cell_size, dims, top_cells, top_keys[j], top_vals[j], exact, keys, vals, offsets[j], 1)


# ---------------------------------------------------------------- traversal


@wp.func
def step_dir(inv_d: float) -> int:
    # from the sign of the reciprocal, never of d: -0.0 has a +BIG_INV reciprocal and steps +1
    if inv_d > 0.0:
        return 1
    return -1


@wp.func
def argmin3(v: wp.vec3) -> int:
    if v[0] <= v[1] and v[0] <= v[2]:
        return 0
    if v[1] <= v[2]:
        return 1
    return 2


@wp.func
def dda_start(ray: Ray, t: float, org: wp.vec3, size: wp.vec3, res: wp.vec3i):
    """Cell containing the ray point at t (clamped into the grid), step directions and the t of
    the next plane per axis (recomputed from the integer cell index, so errors do not accumulate)."""
    p = ray.o + ray.d * t
    c = wp.vec3i(0, 0, 0)
    s = wp.vec3i(0, 0, 0)
    tn = wp.vec3(0.0, 0.0, 0.0)
    for a in range(3):
        x = wp.clamp(wp.floor((p[a] - org[a]) / size[a]), 0.0, float(res[a] - 1))
        c[a] = int(x)
        s[a] = step_dir(ray.inv_d[a])
        nxt = c[a]
        if s[a] > 0:
            nxt = c[a] + 1
        tn[a] = (cell_plane(org[a], size[a], nxt) - ray.o[a]) * ray.inv_d[a]
    return c, s, tn


@wp.func
def traverse_leaves(
    h: TwoLevelGridHandle, ray: Ray, tmin: float, best: Hit, tc: wp.vec2i, top: wp.vec3i, t_enter: float, t_exit: float, any_hit: int
) -> Hit:
    """Inner DDA over the leaves of one top cell on [t_enter, t_exit]; returns once the best hit
    lies before the current leaf's exit (deferred acceptance: a hit past the exit is kept but the
    walk goes on, since a nearer one may sit in a later leaf)."""
    out = best
    r = unpack_res(tc[1])
    top_lo, top_hi = cell_box(h.org, h.cell_size, top)
    ls = leaf_size(h.cell_size, r)
    c, s, tn = dda_start(ray, t_enter, top_lo, ls, r)
    cap = r[0] + r[1] + r[2] + 3
    for _it in range(cap):
        out.cost += 1
        a = argmin3(tn)
        le = wp.min(tn[a], t_exit)
        leaf = tc[0] + c[0] + r[0] * (c[1] + r[1] * c[2])
        for j in range(h.leaf_offsets[leaf], h.leaf_offsets[leaf + 1]):
            out = test_prim(h.tris, ray, h.refs[j], tmin, out)
            if any_hit != 0 and out.prim >= 0:
                return out
        if out.t <= le or le >= t_exit:
            return out
        c[a] = c[a] + s[a]
        if c[a] < 0 or c[a] >= r[a]:
            return out
        nxt = c[a]
        if s[a] > 0:
            nxt = c[a] + 1
        tn[a] = (cell_plane(top_lo[a], ls[a], nxt) - ray.o[a]) * ray.inv_d[a]
    return out


@wp.func
def two_level_grid_query(h: TwoLevelGridHandle, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    best.t = tmax
    grid_hi = wp.vec3(
        cell_plane(h.org[0], h.cell_size[0], h.dims[0]),
        cell_plane(h.org[1], h.cell_size[1], h.dims[1]),
        cell_plane(h.org[2], h.cell_size[2], h.dims[2]),
    )
    seg = ray_box(ray, h.org, grid_hi, tmin, tmax)
    t_enter = seg[0]
    t1 = seg[1]
    if t_enter <= t1:
        c, s, tn = dda_start(ray, t_enter, h.org, h.cell_size, h.dims)
        cap = h.dims[0] + h.dims[1] + h.dims[2] + 3
        for _it in range(cap):
            best.cost += 1
            a = argmin3(tn)
            t_exit = wp.min(tn[a], t1)
            tc = h.top_cells[c[0] + h.dims[0] * (c[1] + h.dims[1] * c[2])]
            if tc[1] != 0:
                best = traverse_leaves(h, ray, tmin, best, tc, c, t_enter, t_exit, any_hit)
                if any_hit != 0 and best.prim >= 0:
                    return best
            if best.t <= t_exit or t_exit >= t1:
                break
            c[a] = c[a] + s[a]
            if c[a] < 0 or c[a] >= h.dims[a]:
                break
            nxt = c[a]
            if s[a] > 0:
                nxt = c[a] + 1
            tn[a] = (cell_plane(h.org[a], h.cell_size[a], nxt) - ray.o[a]) * ray.inv_d[a]
            t_enter = wp.max(t_enter, t_exit)  # monotone
    if best.prim < 0:
        best.t = wp.inf
    return best


@wp.func
def two_level_grid_closest_hit(h: TwoLevelGridHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return two_level_grid_query(h, make_ray(o, d), tmin, tmax, 0)


@wp.func
def two_level_grid_any_hit(h: TwoLevelGridHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return two_level_grid_query(h, make_ray(o, d), tmin, tmax, 1)
