"""Two-level grid (Kalojanov, Billeter, Slusallek 2011): a coarse uniform top grid whose non-empty
cells each hold their own dense block of leaves, built by sorting (primitive, cell) pairs, and
traversed by a nested, conservative 3D-DDA (the walks of uniform_grid: every cell that the ray
widened by its rounding error touches). Build kernels and traversal side by side.

Layout: top_cells[c] = (first leaf, rx | ry << 8 | rz << 16) -- res 0 marks an empty top cell with
no leaves; a top cell's leaves are a dense rx*ry*rz block (x fastest) in the global leaf array;
leaf_offsets (L + 1 ints, CSR) give each leaf's range in refs (primitive ids, ascending per leaf)."""

import warp as wp

from .geometry import (INF, Hit, Ray, Triangles, direction_scale, empty_hit, grid_box, grid_plane, intersect_triangle,
                       make_ray, ray_box, ray_valid, triangle_box_overlap)
from .uniform_grid import all_triangles, fat_axis, fat_radius, sweep_too_wide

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
    """Conservative nested 3D-DDA (see uniform_grid.FAT_REL): the outer walk visits every top cell
    that the ray widened to a cube of half-size rho touches, and in each non-empty one an inner walk
    visits every leaf the cube touches from the time the cube reached the top cell. A hit never
    ends a walk early: the inner walk stops once its next leaf entry time is >= the best t, the outer
    once its next top cell entry time is (entry times are lower bounds, so no nearer hit is left
    behind). Planes are recomputed from integer indices (grid_plane), never accumulated; sides come
    from the sign of inv_d (a -0.0 component has inv_d = +BIG_INV)."""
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
    vx = ray.inv_d[0]
    vy = ray.inv_d[1]
    vz = ray.inv_d[2]
    icx = 1.0 / cs[0]
    icy = 1.0 / cs[1]
    icz = 1.0 / cs[2]
    if sweep_too_wide(rho, wp.vec3(icx, icy, icz), h.dims):
        return all_triangles(h.tris, ray, tmin, tmax, any_hit)
    p = ray.o + span[0] * ray.d
    sx, ex, lastx, fx, bx, oex, olx, tex, tlx = fat_axis(org[0], cs[0], icx, dx, p[0], ray.o[0], vx, rho)
    sy, ey, lasty, fy, by, oey, oly, tey, tly = fat_axis(org[1], cs[1], icy, dy, p[1], ray.o[1], vy, rho)
    sz, ez, lastz, fz, bz, oez, olz, tez, tlz = fat_axis(org[2], cs[2], icz, dz, p[2], ray.o[2], vz, rho)
    dlx = 2.0 * rho * wp.abs(vx)
    dly = 2.0 * rho * wp.abs(vy)
    dlz = 2.0 * rho * wp.abs(vz)
    strx = sx
    stry = sy * dx
    strz = sz * dx * dy
    x0 = wp.min(fx, bx)
    x1 = wp.max(fx, bx)
    y0 = wp.min(fy, by)
    y1 = wp.max(fy, by)
    z0 = wp.min(fz, bz)
    z1 = wp.max(fz, bz)
    x = x0
    y = y0
    z = z0
    c = (z * dy + y) * dx + x
    multi = x0 != x1 or y0 != y1 or z0 != z1
    tpend = float(INF)  # INF: the general state; else the fast state (see uniform_grid)
    if not multi:
        tpend = -INF
    kpend = int(0)
    t_act = span[0]  # when the cube reached the top cells of the current block

    best_t = tmax  # search bound; a hit shortens it
    best_p = int(-1)
    best_u = float(0.0)
    best_v = float(0.0)
    cost = int(0)
    tests = int(0)
    tris = h.tris
    refs = h.refs
    offs = h.leaf_offsets
    top_cells = h.top_cells
    done = bool(False)
    steps = int(0)
    max_steps = dx + dy + dz + 3
    while steps < max_steps:
        cost += 1
        tc = top_cells[c]
        if tc[1] != 0:
            if tc[1] == SINGLE_LEAF:
                # a 1x1x1 top cell (common where few refs): its one leaf, no inner walk
                j = offs[tc[0]]
                e = offs[tc[0] + 1]
                while j < e:
                    prim = refs[j]
                    j += 1
                    r = intersect_triangle(tris, ray, prim, tmin, best_t)
                    tests += 1
                    if r[0] < best_t:
                        best_t = r[0]
                        best_u = r[1]
                        best_v = r[2]
                        best_p = prim
                        if any_hit != 0:
                            done = True
                            break
            else:
                rx = tc[1] & 255
                ry = (tc[1] >> 8) & 255
                rz = (tc[1] >> 16) & 255
                # this top cell (the front cells in the fast state, the odometer in a block)
                cur = wp.vec3i(wp.where(multi, x, fx), wp.where(multi, y, fy), wp.where(multi, z, fz))
                tlo, thi = cell_box(org, cs, cur)
                ls = leaf_size(cs, wp.vec3i(rx, ry, rz))
                ilx = float(rx) * icx
                ily = float(ry) * icy
                ilz = float(rz) * icz
                q = ray.o + t_act * ray.d
                lsx, lex, llastx, lfx, lbx, loex, lolx, ltex, ltlx = fat_axis(tlo[0], ls[0], ilx, rx, q[0],
                                                                                 ray.o[0], vx, rho)
                lsy, ley, llasty, lfy, lby, loey, loly, ltey, ltly = fat_axis(tlo[1], ls[1], ily, ry, q[1],
                                                                                 ray.o[1], vy, rho)
                lsz, lez, llastz, lfz, lbz, loez, lolz, ltez, ltlz = fat_axis(tlo[2], ls[2], ilz, rz, q[2],
                                                                                 ray.o[2], vz, rho)
                ldlx = 2.0 * rho * wp.abs(vx)
                ldly = 2.0 * rho * wp.abs(vy)
                ldlz = 2.0 * rho * wp.abs(vz)
                lstrx = lsx
                lstry = lsy * rx
                lstrz = lsz * rx * ry
                lx0 = wp.min(lfx, lbx)
                lx1 = wp.max(lfx, lbx)
                ly0 = wp.min(lfy, lby)
                ly1 = wp.max(lfy, lby)
                lz0 = wp.min(lfz, lbz)
                lz1 = wp.max(lfz, lbz)
                lx = lx0
                ly = ly0
                lz = lz0
                lc = (lz * ry + ly) * rx + lx
                lmulti = lx0 != lx1 or ly0 != ly1 or lz0 != lz1
                ltpend = float(INF)  # INF: the general state; else the fast state (see uniform_grid)
                if not lmulti:
                    ltpend = -INF
                lkpend = int(0)
                lsteps = int(0)
                lmax = rx + ry + rz + 3
                while lsteps < lmax:
                    cost += 1
                    leaf = tc[0] + lc
                    j = offs[leaf]
                    e = offs[leaf + 1]
                    while j < e:
                        prim = refs[j]
                        j += 1
                        r = intersect_triangle(tris, ray, prim, tmin, best_t)
                        tests += 1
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
                    if lmulti:
                        # the rest of the block (odometer, x fastest)
                        if lx < lx1:
                            lx += 1
                            lc += 1
                            continue
                        if ly < ly1 or lz < lz1:
                            lx = lx0
                            if ly < ly1:
                                ly += 1
                            else:
                                ly = ly0
                                lz += 1
                            lc = (lz * ry + ly) * rx + lx
                            continue
                    lsteps += 1
                    # next leaf event; the inner walk ends when the cube leaves the top cell
                    tel = float(0.0)
                    if ltex <= ltey and ltex <= ltez:
                        tel = ltex
                        if best_t <= tel:
                            break
                        if ltpend < tel:
                            # one cell before and after (the cell left behind is gone): a plain 3D-DDA step
                            if lfx == llastx:
                                break  # the cube has left the grid
                            lfx += lsx
                            lc += lstrx
                            ltex = (grid_plane(tlo[0], ls[0], lfx + lex) - wp.where(lfx == llastx, lolx, loex)) * vx
                            ltpend = tel + ldlx
                            lkpend = 0
                            continue
                    elif ltey <= ltez:
                        tel = ltey
                        if best_t <= tel:
                            break
                        if ltpend < tel:
                            if lfy == llasty:
                                break
                            lfy += lsy
                            lc += lstry
                            ltey = (grid_plane(tlo[1], ls[1], lfy + ley) - wp.where(lfy == llasty, loly, loey)) * vy
                            ltpend = tel + ldly
                            lkpend = 1
                            continue
                    else:
                        tel = ltez
                        if best_t <= tel:
                            break
                        if ltpend < tel:
                            if lfz == llastz:
                                break
                            lfz += lsz
                            lc += lstrz
                            ltez = (grid_plane(tlo[2], ls[2], lfz + lez) - wp.where(lfz == llastz, lolz, loez)) * vz
                            ltpend = tel + ldlz
                            lkpend = 2
                            continue
                    if ltpend < INF:
                        # the cell left behind by the last step is still touched: the full state
                        lbx = lfx
                        lby = lfy
                        lbz = lfz
                        ltlx = INF
                        ltly = INF
                        ltlz = INF
                        if lkpend == 0:
                            lbx = lfx - lsx
                            ltlx = ltpend
                        elif lkpend == 1:
                            lby = lfy - lsy
                            ltly = ltpend
                        else:
                            lbz = lfz - lsz
                            ltlz = ltpend
                        ltpend = INF
                    # general path: rear cells the cube has left (strictly) before te
                    while lbx != lfx and ltlx < tel:
                        lbx += lsx
                        ltlx = INF
                        if lbx != lfx:
                            ltlx = (grid_plane(tlo[0], ls[0], lbx + lex) - lolx) * vx
                    while lby != lfy and ltly < tel:
                        lby += lsy
                        ltly = INF
                        if lby != lfy:
                            ltly = (grid_plane(tlo[1], ls[1], lby + ley) - loly) * vy
                    while lbz != lfz and ltlz < tel:
                        lbz += lsz
                        ltlz = INF
                        if lbz != lfz:
                            ltlz = (grid_plane(tlo[2], ls[2], lbz + lez) - lolz) * vz
                    # the new cells: the new front slab times the current ranges of the other two axes
                    if ltex == tel:
                        if lfx == llastx:
                            break
                        single = lbx == lfx
                        lfx += lsx
                        if lfx == llastx:
                            ltex = (grid_plane(tlo[0], ls[0], lfx + lex) - lolx) * vx
                        else:
                            ltex = (grid_plane(tlo[0], ls[0], lfx + lex) - loex) * vx
                        if single:
                            ltlx = tel + ldlx
                        lx0 = lfx
                        lx1 = lfx
                        ly0 = wp.min(lfy, lby)
                        ly1 = wp.max(lfy, lby)
                        lz0 = wp.min(lfz, lbz)
                        lz1 = wp.max(lfz, lbz)
                        if single and lby == lfy and lbz == lfz:
                            ltpend = ltlx
                            lkpend = 0
                    elif ltey == tel:
                        if lfy == llasty:
                            break
                        single = lby == lfy
                        lfy += lsy
                        if lfy == llasty:
                            ltey = (grid_plane(tlo[1], ls[1], lfy + ley) - loly) * vy
                        else:
                            ltey = (grid_plane(tlo[1], ls[1], lfy + ley) - loey) * vy
                        if single:
                            ltly = tel + ldly
                        lx0 = wp.min(lfx, lbx)
                        lx1 = wp.max(lfx, lbx)
                        ly0 = lfy
                        ly1 = lfy
                        lz0 = wp.min(lfz, lbz)
                        lz1 = wp.max(lfz, lbz)
                        if single and lbx == lfx and lbz == lfz:
                            ltpend = ltly
                            lkpend = 1
                    else:
                        if lfz == llastz:
                            break
                        single = lbz == lfz
                        lfz += lsz
                        if lfz == llastz:
                            ltez = (grid_plane(tlo[2], ls[2], lfz + lez) - lolz) * vz
                        else:
                            ltez = (grid_plane(tlo[2], ls[2], lfz + lez) - loez) * vz
                        if single:
                            ltlz = tel + ldlz
                        lx0 = wp.min(lfx, lbx)
                        lx1 = wp.max(lfx, lbx)
                        ly0 = wp.min(lfy, lby)
                        ly1 = wp.max(lfy, lby)
                        lz0 = lfz
                        lz1 = lfz
                        if single and lbx == lfx and lby == lfy:
                            ltpend = ltlz
                            lkpend = 2
                    lx = lx0
                    ly = ly0
                    lz = lz0
                    lc = (lz * ry + ly) * rx + lx
                    lmulti = lx0 != lx1 or ly0 != ly1 or lz0 != lz1
            if done:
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
                c = (z * dy + y) * dx + x
                continue
        steps += 1
        # next top cell event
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
                tex = (grid_plane(org[0], cs[0], fx + ex) - wp.where(fx == lastx, olx, oex)) * vx
                tpend = te + dlx
                kpend = 0
                t_act = te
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
                tey = (grid_plane(org[1], cs[1], fy + ey) - wp.where(fy == lasty, oly, oey)) * vy
                tpend = te + dly
                kpend = 1
                t_act = te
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
                tez = (grid_plane(org[2], cs[2], fz + ez) - wp.where(fz == lastz, olz, oez)) * vz
                tpend = te + dlz
                kpend = 2
                t_act = te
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
                tlx = (grid_plane(org[0], cs[0], bx + ex) - olx) * vx
        while by != fy and tly < te:
            by += sy
            tly = INF
            if by != fy:
                tly = (grid_plane(org[1], cs[1], by + ey) - oly) * vy
        while bz != fz and tlz < te:
            bz += sz
            tlz = INF
            if bz != fz:
                tlz = (grid_plane(org[2], cs[2], bz + ez) - olz) * vz
        # the new cells: the new front slab times the current ranges of the other two axes
        if tex == te:
            if fx == lastx:
                break
            single = bx == fx
            fx += sx
            if fx == lastx:
                tex = (grid_plane(org[0], cs[0], fx + ex) - olx) * vx
            else:
                tex = (grid_plane(org[0], cs[0], fx + ex) - oex) * vx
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
                tey = (grid_plane(org[1], cs[1], fy + ey) - oly) * vy
            else:
                tey = (grid_plane(org[1], cs[1], fy + ey) - oey) * vy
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
                tez = (grid_plane(org[2], cs[2], fz + ez) - olz) * vz
            else:
                tez = (grid_plane(org[2], cs[2], fz + ez) - oez) * vz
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
        c = (z * dy + y) * dx + x
        multi = x0 != x1 or y0 != y1 or z0 != z1
        t_act = te

    best.cost = cost
    best.tests = tests
    if best_p >= 0:
        best.t = best_t
        best.prim = best_p
        best.u = best_u
        best.v = best_v
    return best


@wp.func
def two_level_grid_scaled(g: TwoLevelGridHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float, any_hit: int) -> Hit:
    """The query on d rescaled by an exact power of two (max |d| in [1, 2); geometry.direction_scale)
    and t scaled back: bit-identical for ordinary directions, and a direction like (0, 0, 1e-30) from
    a user kernel is not mistaken for a zero one. (The library's trace kernel rescales already; then
    the scale is 1.)"""
    s = direction_scale(d)
    h = two_level_grid_query(g, make_ray(o, d * s), tmin / s, tmax / s, any_hit)
    h.t = h.t * s
    return h


@wp.func
def two_level_grid_closest_hit(g: TwoLevelGridHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return two_level_grid_scaled(g, o, d, tmin, tmax, 0)


@wp.func
def two_level_grid_any_hit(g: TwoLevelGridHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return two_level_grid_scaled(g, o, d, tmin, tmax, 1)
