"""Two-level grid (Kalojanov, Billeter, Slusallek 2011): a coarse uniform top grid whose non-empty
cells each hold their own dense block of leaves, built by sorting (primitive, cell) pairs, and
traversed by a nested 3D-DDA. Build kernels and traversal side by side.

Layout: top_cells[c] = (first leaf, rx | ry << 8 | rz << 16) -- res 0 marks an empty top cell with
no leaves; a top cell's leaves are a dense rx*ry*rz block (x fastest) in the global leaf array;
leaf_offsets (L + 1 ints, CSR) give each leaf's range in refs (primitive ids, ascending per leaf)."""

import warp as wp

from .geometry import (Hit, Ray, Triangles, dda_axis, empty_hit, grid_box, grid_coord, grid_plane, intersect_triangle,
                       make_ray, ray_box, ray_valid, triangle_box_overlap)

# bbox -> cell range padding, in cell units: a triangle touching a cell plane goes to both sides,
# so the rounding of the range never drops a cell that the traversal may put the hit point in
RANGE_PAD = wp.constant(1.0e-4)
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
def sum_counts(counts: wp.array(dtype=int), total: wp.array(dtype=wp.float64)):
    """Overflow guard: the int32 scan would wrap silently, a float64 sum does not."""
    wp.atomic_add(total, 0, wp.float64(counts[wp.tid()]))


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
    bmin, bmax = tri_bounds(verts, prim)
    lo, hi = cell_range(bmin, bmax, top_lo, inv, r)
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
    """Outer 3D-DDA over top cells; in a non-empty top cell, an inner 3D-DDA over its leaves on the
    top cell's [t_enter, t_exit]. A hit is never thrown away, but the walk stops only once the best
    hit lies before the current leaf's exit (deferred acceptance: a nearer hit can sit in a later
    leaf when a triangle crosses the boundary). Per-axis state is kept in scalars and the
    next-plane t is recomputed from integer plane indices, so rounding never accumulates. Step
    directions come from the sign of inv_d (a -0.0 component has inv_d = +BIG_INV)."""
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    org = h.org
    cs = h.cell_size
    dx = h.dims[0]
    dy = h.dims[1]
    dz = h.dims[2]
    ghi = wp.vec3(grid_plane(org[0], cs[0], dx), grid_plane(org[1], cs[1], dy), grid_plane(org[2], cs[2], dz))
    span = ray_box(ray, org, ghi, tmin, tmax)
    if not (span[0] <= span[1]):
        return best
    t1 = span[1]
    ox = ray.o[0]
    oy = ray.o[1]
    oz = ray.o[2]
    vx = ray.inv_d[0]
    vy = ray.inv_d[1]
    vz = ray.inv_d[2]
    icx = 1.0 / cs[0]
    icy = 1.0 / cs[1]
    icz = 1.0 / cs[2]
    p = ray.o + span[0] * ray.d
    ix = grid_coord(org[0], cs[0], icx, dx, p[0])
    iy = grid_coord(org[1], cs[1], icy, dy, p[1])
    iz = grid_coord(org[2], cs[2], icz, dz, p[2])
    sx, nx, tnx = dda_axis(org[0], cs[0], ix, ox, vx)
    sy, ny, tny = dda_axis(org[1], cs[1], iy, oy, vy)
    sz, nz, tnz = dda_axis(org[2], cs[2], iz, oz, vz)
    c = (iz * dy + iy) * dx + ix

    best_t = tmax  # search bound; a hit shortens it
    best_p = int(-1)
    best_u = float(0.0)
    best_v = float(0.0)
    cost = int(0)
    tris = h.tris
    refs = h.refs
    offs = h.leaf_offsets
    top_cells = h.top_cells
    t_enter = span[0]
    done = bool(False)
    steps = int(0)
    max_steps = dx + dy + dz + 3
    while steps < max_steps:
        steps += 1
        cost += 1
        t_exit = wp.min(wp.min(tnx, tny), wp.min(tnz, t1))
        tc = top_cells[c]
        if tc[1] != 0:
            rx = tc[1] & 255
            ry = (tc[1] >> 8) & 255
            rz = (tc[1] >> 16) & 255
            # a 1x1x1 top cell (common where few refs) needs no inner DDA: its single leaf is
            # left at the top cell's exit (next-plane t's = t_exit end the leaf loop at once)
            leaf = tc[0]
            lx = int(0)
            ly = int(0)
            lz = int(0)
            lsx = int(1)
            lsy = int(1)
            lsz = int(1)
            lnx = int(1)
            lny = int(1)
            lnz = int(1)
            ltx = t_exit
            lty = t_exit
            ltz = t_exit
            tlo = org
            ls = cs
            if tc[1] != SINGLE_LEAF:
                tlo, thi = cell_box(org, cs, wp.vec3i(ix, iy, iz))
                ls = leaf_size(cs, wp.vec3i(rx, ry, rz))
                q = ray.o + t_enter * ray.d
                lx = grid_coord(tlo[0], ls[0], float(rx) * icx, rx, q[0])
                ly = grid_coord(tlo[1], ls[1], float(ry) * icy, ry, q[1])
                lz = grid_coord(tlo[2], ls[2], float(rz) * icz, rz, q[2])
                lnx = lx + 1
                if vx < 0.0:
                    lsx = -1
                    lnx = lx
                lny = ly + 1
                if vy < 0.0:
                    lsy = -1
                    lny = ly
                lnz = lz + 1
                if vz < 0.0:
                    lsz = -1
                    lnz = lz
                ltx = (grid_plane(tlo[0], ls[0], lnx) - ox) * vx
                lty = (grid_plane(tlo[1], ls[1], lny) - oy) * vy
                ltz = (grid_plane(tlo[2], ls[2], lnz) - oz) * vz
                leaf = tc[0] + (lz * ry + ly) * rx + lx
            lsteps = int(0)
            lmax = rx + ry + rz + 3
            while lsteps < lmax:
                lsteps += 1
                cost += 1
                j = offs[leaf]
                e = offs[leaf + 1]
                while j < e:
                    prim = refs[j]
                    j += 1
                    r = intersect_triangle(tris, ray, prim, tmin, best_t)
                    cost += 1
                    if r[0] < best_t:
                        best_t = r[0]
                        best_u = r[1]
                        best_v = r[2]
                        best_p = prim
                        if any_hit != 0:
                            done = True
                            break
                if done:
                    break
                if ltx <= lty and ltx <= ltz:
                    if best_t <= ltx or ltx >= t_exit:
                        break
                    lx += lsx
                    if lx < 0 or lx >= rx:
                        break
                    lnx += lsx
                    ltx = (grid_plane(tlo[0], ls[0], lnx) - ox) * vx
                    leaf += lsx
                elif lty <= ltz:
                    if best_t <= lty or lty >= t_exit:
                        break
                    ly += lsy
                    if ly < 0 or ly >= ry:
                        break
                    lny += lsy
                    lty = (grid_plane(tlo[1], ls[1], lny) - oy) * vy
                    leaf += lsy * rx
                else:
                    if best_t <= ltz or ltz >= t_exit:
                        break
                    lz += lsz
                    if lz < 0 or lz >= rz:
                        break
                    lnz += lsz
                    ltz = (grid_plane(tlo[2], ls[2], lnz) - oz) * vz
                    leaf += lsz * rx * ry
            if done:
                break
        if best_t <= t_exit or t_exit >= t1:
            break
        t_enter = wp.max(t_enter, t_exit)  # monotone
        if tnx <= tny and tnx <= tnz:
            ix += sx
            if ix < 0 or ix >= dx:
                break
            nx += sx
            tnx = (grid_plane(org[0], cs[0], nx) - ox) * vx
            c += sx
        elif tny <= tnz:
            iy += sy
            if iy < 0 or iy >= dy:
                break
            ny += sy
            tny = (grid_plane(org[1], cs[1], ny) - oy) * vy
            c += sy * dx
        else:
            iz += sz
            if iz < 0 or iz >= dz:
                break
            nz += sz
            tnz = (grid_plane(org[2], cs[2], nz) - oz) * vz
            c += sz * dx * dy

    best.cost = cost
    if best_p >= 0:
        best.t = best_t
        best.prim = best_p
        best.u = best_u
        best.v = best_v
    return best


@wp.func
def two_level_grid_closest_hit(h: TwoLevelGridHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return two_level_grid_query(h, make_ray(o, d), tmin, tmax, 0)


@wp.func
def two_level_grid_any_hit(h: TwoLevelGridHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return two_level_grid_query(h, make_ray(o, d), tmin, tmax, 1)
