"""Irregular grid (Perard-Gayot, Kalojanov, Slusallek 2017): build kernels (top grid, octree levels,
concatenation, SAH merging, voxel-map flattening, cell expansion) and the traversal, side by side.

All cell bounds are integers on the virtual grid V = D * 2^S; `cell_plane` is the one formula that
turns such an integer into a world coordinate, used by build, merge, expansion and traversal alike.
Voxel-map words are int32 = (target << 2) | span (span 0: leaf, target = cell; span k: inner node
of 8^k consecutive words at target).

Traversal: conservative like the uniform grid's (every voxel that the ray widened by its rounding
error touches is covered), hopping from expanded box to expanded box where that is unambiguous;
see irregular_grid_query."""

import warp as wp

# build and traversal only: no adjoints (halves the compile time of this module)
wp.set_module_options({"enable_backward": False})

from .geometry import (INF, Hit, Ray, Triangles, direction_scale, empty_hit, grid_box, grid_plane, intersect_triangle,
                       make_ray, ray_box, ray_valid, triangle_box_overlap)
from .uniform_grid import all_triangles, fat_radius, fat_range

# relative widening of triangle bbox index ranges (in units of the target cell width): the exact
# SAT filter runs afterwards, so extra candidates only cost a test while a missing one is a hole
RANGE_SLACK = wp.constant(1.0e-4)


@wp.struct
class GridInfo:
    """The header: scene box, voxel size h and its inverse g, top dims D, shift S, virtual res V."""

    bmin: wp.vec3
    bmax: wp.vec3
    h: wp.vec3
    g: wp.vec3
    dims: wp.vec3i
    vres: wp.vec3i
    shift: int


@wp.struct
class IrregularGrid:
    tris: Triangles
    info: GridInfo
    voxel_map: wp.array(dtype=int)
    cell_lo: wp.array(dtype=wp.vec4i)  # lo.xyz, first ref
    cell_hi: wp.array(dtype=wp.vec4i)  # hi.xyz (expanded box), end ref
    refs: wp.array(dtype=int)
    # compact encoding (§2.8): 16 bytes per cell, lo/hi as uint16 pairs, end = next cell's first
    compact: int
    cells: wp.array(dtype=wp.vec4i)
    max_steps: int
    num_cells: int


# ---------------------------------------------------------------------------------------------
# shared helpers


@wp.func
def cell_plane(info: GridInfo, axis: int, k: int) -> float:
    """World coordinate of integer voxel plane k on an axis: the only such formula in the kind."""
    return grid_plane(info.bmin[axis], info.h[axis], k)


@wp.func
def cell_box(info: GridInfo, lo: wp.vec3i, hi: wp.vec3i):
    return grid_box(info.bmin, info.h, lo, hi)


@wp.func
def span_of(w: int) -> int:
    return w & 3


@wp.func
def target_of(w: int) -> int:
    return w >> 2


@wp.func
def lookup(voxel_map: wp.array(dtype=int), info: GridInfo, v: wp.vec3i) -> int:
    """Voxel -> owning cell; works for plain (span 1) and flattened (span <= 3) maps."""
    s = info.shift
    w = voxel_map[(v[0] >> s) + info.dims[0] * ((v[1] >> s) + info.dims[1] * (v[2] >> s))]
    used = span_of(w)
    while span_of(w) != 0:
        k = span_of(w)
        m = (1 << k) - 1
        sh = s - used
        qx = (v[0] >> sh) & m
        qy = (v[1] >> sh) & m
        qz = (v[2] >> sh) & m
        w = voxel_map[target_of(w) + qx + (qy << k) + (qz << (2 * k))]
        used = used + span_of(w)
    return target_of(w)


@wp.func
def tri_bounds(verts: wp.array(dtype=wp.vec3), p: int):
    a = verts[3 * p]
    b = verts[3 * p + 1]
    c = verts[3 * p + 2]
    return wp.min(wp.min(a, b), c), wp.max(wp.max(a, b), c)


@wp.func
def tri_overlaps_cell(verts: wp.array(dtype=wp.vec3), info: GridInfo, p: int, lo: wp.vec3i, hi: wp.vec3i) -> bool:
    bl, bh = cell_box(info, lo, hi)
    return triangle_box_overlap(verts[3 * p], verts[3 * p + 1], verts[3 * p + 2], bl, bh)


@wp.func
def half_area(info: GridInfo, lo: wp.vec3i, hi: wp.vec3i) -> float:
    ex = float(hi[0] - lo[0]) * info.h[0]
    ey = float(hi[1] - lo[1]) * info.h[1]
    ez = float(hi[2] - lo[2]) * info.h[2]
    return ex * ey + ey * ez + ez * ex


@wp.func
def xyz(v: wp.vec4i) -> wp.vec3i:
    return wp.vec3i(v[0], v[1], v[2])


@wp.func
def index_range(x: float, lo_bound: int, hi_bound: int) -> int:
    """floor(x) clamped to [lo_bound, hi_bound], without casting NaN/inf."""
    f = wp.floor(x)
    if not (f >= float(lo_bound)):
        return lo_bound
    if not (f <= float(hi_bound)):
        return hi_bound
    return int(f)


# ---------------------------------------------------------------------------------------------
# pass 1: triangle bounds and scene box


@wp.kernel
def k_scene_bounds(verts: wp.array(dtype=wp.vec3), out_lo: wp.array(dtype=float), out_hi: wp.array(dtype=float)):
    p = wp.tid()
    lo, hi = tri_bounds(verts, p)
    for k in range(3):
        wp.atomic_min(out_lo, k, lo[k])
        wp.atomic_max(out_hi, k, hi[k])


# ---------------------------------------------------------------------------------------------
# pass 2: top-level references


@wp.func
def top_range(verts: wp.array(dtype=wp.vec3), p: int, bmin: wp.vec3, top_scale: wp.vec3, dims: wp.vec3i):
    lo, hi = tri_bounds(verts, p)
    a = wp.cw_mul(lo - bmin, top_scale)
    b = wp.cw_mul(hi - bmin, top_scale)
    rl = wp.vec3i(0, 0, 0)
    rh = wp.vec3i(0, 0, 0)
    for k in range(3):
        rl[k] = index_range(a[k] - RANGE_SLACK, 0, dims[k] - 1)
        rh[k] = index_range(b[k] + RANGE_SLACK, 0, dims[k] - 1)
    return rl, rh


@wp.kernel
def k_top_count(verts: wp.array(dtype=wp.vec3), bmin: wp.vec3, top_scale: wp.vec3, dims: wp.vec3i,
                counts: wp.array(dtype=int)):
    p = wp.tid()
    rl, rh = top_range(verts, p, bmin, top_scale, dims)
    counts[p] = (rh[0] - rl[0] + 1) * (rh[1] - rl[1] + 1) * (rh[2] - rl[2] + 1)


@wp.kernel
def k_top_emit(verts: wp.array(dtype=wp.vec3), bmin: wp.vec3, top_scale: wp.vec3, dims: wp.vec3i,
               offsets: wp.array(dtype=int), ref_prim: wp.array(dtype=int), ref_cell: wp.array(dtype=int),
               cell_count: wp.array(dtype=int)):
    # one thread per triangle: on the CPU a launch is one thread, so balancing buys nothing
    p = wp.tid()
    rl, rh = top_range(verts, p, bmin, top_scale, dims)
    o = offsets[p]
    for z in range(rl[2], rh[2] + 1):
        for y in range(rl[1], rh[1] + 1):
            for x in range(rl[0], rh[0] + 1):
                c = x + dims[0] * (y + dims[1] * z)
                ref_prim[o] = p
                ref_cell[o] = c
                wp.atomic_add(cell_count, c, 1)
                o += 1


@wp.func
def grid_resolution(ext: wp.vec3, density: float, n: int) -> wp.vec3:
    """Cleary's formula, dims = ext * cbrt(density*n/vol), with thin axes pinned to 1 and the count
    spread over the others (a flat or linear cell would otherwise get an absurd resolution)."""
    active = wp.vec3i(1, 1, 1)
    res = wp.vec3(1.0, 1.0, 1.0)
    for it in range(3):
        prod = float(1.0)
        k = int(0)
        for a in range(3):
            if active[a] != 0:
                prod = prod * ext[a]
                k += 1
        if k == 0:
            break
        r = wp.pow(density * float(n) / prod, 1.0 / float(k))
        again = False
        for a in range(3):
            if active[a] != 0:
                if ext[a] * r < 1.0:
                    active[a] = 0
                    res[a] = 1.0
                    again = True
                else:
                    res[a] = ext[a] * r
        if not again:
            break
    return res


@wp.kernel
def k_top_depth(cell_ext: wp.vec3, second_density: float, max_shift: int, cell_count: wp.array(dtype=int),
                depth: wp.array(dtype=int), max_depth: wp.array(dtype=int)):
    c = wp.tid()
    n = cell_count[c]
    d = int(0)
    if n > 0:
        res = grid_resolution(cell_ext, second_density, n)
        m = int(1)
        for k in range(3):
            s = wp.floor(res[k])
            if s > float(m):
                if s > 1.0e9:
                    m = 1000000000
                else:
                    m = int(s)
        while (1 << d) < m and d < max_shift:
            d += 1
    depth[c] = d
    wp.atomic_max(max_depth, 0, d)


@wp.kernel
def k_top_cells(info: GridInfo, lvl_lo: wp.array(dtype=wp.vec3i)):
    c = wp.tid()
    x = c % info.dims[0]
    y = (c // info.dims[0]) % info.dims[1]
    z = c // (info.dims[0] * info.dims[1])
    lvl_lo[c] = wp.vec3i(x << info.shift, y << info.shift, z << info.shift)


@wp.kernel
def k_top_filter(verts: wp.array(dtype=wp.vec3), info: GridInfo, lvl_lo: wp.array(dtype=wp.vec3i),
                 ref_prim: wp.array(dtype=int), ref_cell: wp.array(dtype=int)):
    i = wp.tid()
    c = ref_cell[i]
    lo = lvl_lo[c]
    s = 1 << info.shift
    hi = lo + wp.vec3i(s, s, s)
    p = ref_prim[i]
    # a vertex inside the closed box decides it without the SAT (the SAT accepts it too)
    bl, bh = cell_box(info, lo, hi)
    for t in range(3):
        q = verts[3 * p + t]
        if q[0] >= bl[0] and q[0] <= bh[0] and q[1] >= bl[1] and q[1] <= bh[1]:
            if q[2] >= bl[2] and q[2] <= bh[2]:
                return
    if not tri_overlaps_cell(verts, info, p, lo, hi):
        ref_cell[i] = -1  # dead: flows through the level loop and is dropped there


# ---------------------------------------------------------------------------------------------
# pass 3: octree levels


@wp.kernel
def k_dec_remaining(remaining: wp.array(dtype=int)):
    c = wp.tid()
    remaining[c] = wp.max(remaining[c] - 1, 0)


@wp.kernel
def k_classify(verts: wp.array(dtype=wp.vec3), info: GridInfo, ref_prim: wp.array(dtype=int),
               ref_cell: wp.array(dtype=int), lvl_lo: wp.array(dtype=wp.vec3i), half: int,
               remaining: wp.array(dtype=int), split: wp.array(dtype=int), kept: wp.array(dtype=int),
               mask: wp.array(dtype=int), nchild: wp.array(dtype=int), n: int):
    """Marks the cells that split (a live ref and depth left in their top cell) and gives each ref
    its kept flag (live ref of a leaf) or the mask of children the triangle really overlaps."""
    i = wp.tid()
    if i == 0:
        kept[n] = 0  # the scans read one entry past the refs
        nchild[n] = 0
    c = ref_cell[i]
    kept[i] = 0
    mask[i] = 0
    nchild[i] = 0
    if c < 0:
        return
    lo = lvl_lo[c]
    s = info.shift
    top = (lo[0] >> s) + info.dims[0] * ((lo[1] >> s) + info.dims[1] * (lo[2] >> s))
    if remaining[top] <= 0:
        kept[i] = 1
        return
    split[c] = 1  # concurrent writers store the same value
    p = ref_prim[i]
    tl, th = tri_bounds(verts, p)
    # half-space pruning against the mid-planes, with the SAT's slack so it never prunes more
    lower = wp.vec3i(1, 1, 1)
    upper = wp.vec3i(1, 1, 1)
    for k in range(3):
        mid = cell_plane(info, k, lo[k] + half)
        eps = (wp.abs(mid) + float(2 * half) * info.h[k]) * 1.0e-5
        if th[k] < mid - eps:
            upper[k] = 0
        if tl[k] > mid + eps:
            lower[k] = 0
    # one candidate child: the triangle overlaps the parent (exact test at the level above) and its
    # bbox meets only that child, so it overlaps the child; no SAT needed
    ncand = (upper[0] + lower[0]) * (upper[1] + lower[1]) * (upper[2] + lower[2])
    if ncand == 1:
        j1 = upper[0] + 2 * upper[1] + 4 * upper[2]
        mask[i] = 1 << j1
        nchild[i] = 1
        return
    m = int(0)
    n = int(0)
    for j in range(8):
        bx = j & 1
        by = (j >> 1) & 1
        bz = (j >> 2) & 1
        ok = True
        if (bx == 1 and upper[0] == 0) or (bx == 0 and lower[0] == 0):
            ok = False
        if (by == 1 and upper[1] == 0) or (by == 0 and lower[1] == 0):
            ok = False
        if (bz == 1 and upper[2] == 0) or (bz == 0 and lower[2] == 0):
            ok = False
        if ok:
            clo = lo + wp.vec3i(bx * half, by * half, bz * half)
            chi = clo + wp.vec3i(half, half, half)
            bl, bh = cell_box(info, clo, chi)
            # a vertex inside the closed child box decides it without the SAT
            inside = False
            for t in range(3):
                q = verts[3 * p + t]
                if q[0] >= bl[0] and q[0] <= bh[0] and q[1] >= bl[1] and q[1] <= bh[1]:
                    if q[2] >= bl[2] and q[2] <= bh[2]:
                        inside = True
            if inside or tri_overlaps_cell(verts, info, p, clo, chi):
                m = m | (1 << j)
                n += 1
    mask[i] = m
    nchild[i] = n


@wp.kernel
def k_emit_level(ref_prim: wp.array(dtype=int), ref_cell: wp.array(dtype=int), kept: wp.array(dtype=int),
                 kept_off: wp.array(dtype=int), mask: wp.array(dtype=int), child_off: wp.array(dtype=int),
                 split_off: wp.array(dtype=int), level_offset: int, out_prim: wp.array(dtype=int),
                 out_cell: wp.array(dtype=int), new_prim: wp.array(dtype=int), new_cell: wp.array(dtype=int)):
    """Stable on both sides: kept refs keep their order; children refs follow their parents' order,
    so refs stay ascending by primitive within every cell."""
    i = wp.tid()
    c = ref_cell[i]
    p = ref_prim[i]
    if kept[i] != 0:
        o = kept_off[i]
        out_prim[o] = p
        out_cell[o] = level_offset + c
        return
    m = mask[i]
    if m == 0:
        return
    o = child_off[i]
    base = 8 * split_off[c]
    for j in range(8):
        if (m >> j) & 1 != 0:
            new_prim[o] = p
            new_cell[o] = base + j
            o += 1


@wp.kernel
def k_make_children(lvl_lo: wp.array(dtype=wp.vec3i), split: wp.array(dtype=int), split_off: wp.array(dtype=int),
                    half: int, next_lo: wp.array(dtype=wp.vec3i)):
    c = wp.tid()
    if split[c] == 0:
        return
    lo = lvl_lo[c]
    base = 8 * split_off[c]
    for j in range(8):
        next_lo[base + j] = lo + wp.vec3i((j & 1) * half, ((j >> 1) & 1) * half, ((j >> 2) & 1) * half)


# ---------------------------------------------------------------------------------------------
# pass 4: concatenation into the initial grid


@wp.kernel
def k_level_to_global(lvl_lo: wp.array(dtype=wp.vec3i), split: wp.array(dtype=int), split_off: wp.array(dtype=int),
                      level_offset: int, next_offset: int, side: int, g_lo: wp.array(dtype=wp.vec3i),
                      g_side: wp.array(dtype=int), g_leaf: wp.array(dtype=int), g_child: wp.array(dtype=int)):
    c = wp.tid()
    i = level_offset + c
    g_lo[i] = lvl_lo[c]
    g_side[i] = side
    if split[c] != 0:
        g_leaf[i] = 0
        g_child[i] = next_offset + 8 * split_off[c]
    else:
        g_leaf[i] = 1
        g_child[i] = -1


@wp.kernel
def k_build_map_cells(g_lo: wp.array(dtype=wp.vec3i), g_side: wp.array(dtype=int), g_leaf: wp.array(dtype=int),
                      g_child: wp.array(dtype=int), cid: wp.array(dtype=int), voxel_map: wp.array(dtype=int),
                      cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i)):
    i = wp.tid()
    if g_leaf[i] != 0:
        c = cid[i]
        voxel_map[i] = c << 2
        lo = g_lo[i]
        s = g_side[i]
        cell_lo[c] = wp.vec4i(lo[0], lo[1], lo[2], 0)
        cell_hi[c] = wp.vec4i(lo[0] + s, lo[1] + s, lo[2] + s, 0)
    else:
        voxel_map[i] = (g_child[i] << 2) | 1


@wp.kernel
def k_ref_counts(kept_cell: wp.array(dtype=int), cid: wp.array(dtype=int), counts: wp.array(dtype=int)):
    i = wp.tid()
    wp.atomic_add(counts, cid[kept_cell[i]], 1)


@wp.kernel
def k_ref_scatter(kept_prim: wp.array(dtype=int), kept_cell: wp.array(dtype=int), cid: wp.array(dtype=int),
                  first: wp.array(dtype=int), fill: wp.array(dtype=int), refs: wp.array(dtype=int)):
    """Counting sort by cell; the slot order within a cell is whatever the atomics give, k_ref_ranges
    sorts each cell's (unique) primitives, so the result does not depend on it."""
    i = wp.tid()
    c = cid[kept_cell[i]]
    refs[first[c] + wp.atomic_add(fill, c, 1)] = kept_prim[i]


@wp.kernel
def k_ref_ranges(first: wp.array(dtype=int), cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i),
                 refs: wp.array(dtype=int), bad: wp.array(dtype=int)):
    # ranges are the scan of the counts (empty cells included: the ranges stay contiguous, which the
    # compact encoding relies on)
    c = wp.tid()
    a = first[c]
    b = first[c + 1]
    v = cell_lo[c]
    v[3] = a
    cell_lo[c] = v
    u = cell_hi[c]
    u[3] = b
    cell_hi[c] = u
    # insertion sort: linear when the scatter kept the level order (ascending), as on the CPU
    for i in range(a + 1, b):
        x = refs[i]
        j = i - 1
        while j >= a and refs[j] > x:
            refs[j + 1] = refs[j]
            j -= 1
        refs[j + 1] = x
    # the build's ascending check, fused: sorted, so only a duplicate can break strict order
    for i in range(a + 1, b):
        if refs[i - 1] >= refs[i]:
            wp.atomic_add(bad, 0, 1)


@wp.kernel
def k_check_ascending(cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i), refs: wp.array(dtype=int),
                      bad: wp.array(dtype=int)):
    c = wp.tid()
    a = cell_lo[c][3]
    b = cell_hi[c][3]
    for i in range(a + 1, b):
        if refs[i - 1] >= refs[i]:
            wp.atomic_add(bad, 0, 1)


# ---------------------------------------------------------------------------------------------
# pass 5: SAH merging


@wp.func
def union_count(refs: wp.array(dtype=int), a0: int, a1: int, b0: int, b1: int) -> int:
    i = a0
    j = b0
    n = int(0)
    while i < a1 and j < b1:
        x = refs[i]
        y = refs[j]
        if x <= y:
            i += 1
        if y <= x:
            j += 1
        n += 1
    return n + (a1 - i) + (b1 - j)


@wp.kernel
def k_merge_propose(info: GridInfo, voxel_map: wp.array(dtype=int), cell_lo: wp.array(dtype=wp.vec4i),
                    cell_hi: wp.array(dtype=wp.vec4i), refs: wp.array(dtype=int), axis: int, sched: int,
                    pass_id: int, stamp: wp.array(dtype=int), rejpass: wp.array(dtype=wp.vec3i),
                    nbr: wp.array(dtype=wp.vec3i), nxt: wp.array(dtype=int), prv: wp.array(dtype=int),
                    ucount: wp.array(dtype=int)):
    """A cell proposes to merge with its aligned successor along `axis` when the SAH cost does not
    grow. A rejection is remembered (pass, neighbour): it is final until either cell changes, which
    the creation stamps tell, so later passes skip re-evaluating it."""
    c = wp.tid()
    nxt[c] = -1
    l4 = cell_lo[c]
    h4 = cell_hi[c]
    lo = xyz(l4)
    hi = xyz(h4)
    n1 = h4[3] - l4[3]
    ucount[c] = n1
    if hi[axis] >= info.vres[axis]:
        return
    s = info.shift
    # schedule: keep early merges across top-cell boundaries power-of-two aligned
    if (lo[axis] & ((1 << s) - 1)) == 0 and ((lo[axis] >> s) & sched) != 0:
        return
    rp = rejpass[c]
    nb = nbr[c]
    if rp[axis] >= 0:
        if stamp[nb[axis]] < rp[axis]:  # neighbour unchanged since the rejection
            return  # same pair as when it was rejected
    # nb[axis] >= 0: the owner of q recorded while c had its current box (a changed cell gets -1),
    # kept current by k_remap_nbr, so it equals the lookup and saves the octree walk
    m = nb[axis]
    if m < 0:
        q = wp.vec3i(lo[0], lo[1], lo[2])
        q[axis] = hi[axis]
        m = lookup(voxel_map, info, q)
    # recorded now, undone below if accepted (an accepted proposer always changes this pass)
    rp[axis] = pass_id
    nb[axis] = m
    rejpass[c] = rp
    nbr[c] = nb
    ml4 = cell_lo[m]
    mh4 = cell_hi[m]
    mlo = xyz(ml4)
    mhi = xyz(mh4)
    if mlo[axis] != hi[axis]:
        return
    for k in range(3):
        if k != axis:
            if mlo[k] != lo[k] or mhi[k] != hi[k]:
                return
    n2 = mh4[3] - ml4[3]
    a1 = half_area(info, lo, hi)
    a2 = half_area(info, mlo, mhi)
    uhi = wp.vec3i(mhi[0], mhi[1], mhi[2])
    for k in range(3):
        if k != axis:
            uhi[k] = hi[k]
    a12 = half_area(info, lo, uhi)
    before = a1 * float(n1 + 1) + a2 * float(n2 + 1)
    if a12 * float(wp.max(n1, n2) + 1) > before:
        return
    u = union_count(refs, l4[3], h4[3], ml4[3], mh4[3])
    if a12 * float(u + 1) <= before:
        rp[axis] = -1
        rejpass[c] = rp
        nxt[c] = m
        prv[m] = c  # unique writer: the aligned successor of a cell is unique
        ucount[c] = u


@wp.kernel
def k_merge_init(prv: wp.array(dtype=int), partner: wp.array(dtype=int), absorbed: wp.array(dtype=int),
                 stamp: wp.array(dtype=int), rejpass: wp.array(dtype=wp.vec3i), nbr: wp.array(dtype=wp.vec3i)):
    c = wp.tid()
    prv[c] = -1
    partner[c] = -1
    absorbed[c] = 0
    stamp[c] = 0
    rejpass[c] = wp.vec3i(-1, -1, -1)
    nbr[c] = wp.vec3i(-1, -1, -1)


@wp.kernel
def k_merge_match(nxt: wp.array(dtype=int), prv: wp.array(dtype=int), partner: wp.array(dtype=int),
                  absorbed: wp.array(dtype=int)):
    """Chain heads walk their chain and pair positions (0,1), (2,3), ...: disjoint pairs."""
    c = wp.tid()
    pc = prv[c]
    prv[c] = -1  # reset for the next pass (only this thread reads prv[c])
    if pc >= 0 or nxt[c] < 0:
        return
    cur = c
    while cur >= 0:
        nx = nxt[cur]
        if nx < 0:
            break
        partner[cur] = nx
        absorbed[nx] = 1
        cur = nxt[nx]


@wp.kernel
def k_merge_sizes(cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i), partner: wp.array(dtype=int),
                  absorbed: wp.array(dtype=int), ucount: wp.array(dtype=int), keep: wp.array(dtype=int),
                  newcount: wp.array(dtype=int), n: int):
    c = wp.tid()
    if c == 0:
        keep[n] = 0  # reused buffers: the scans read one entry past the cells
        newcount[n] = 0
    if absorbed[c] != 0:
        keep[c] = 0
        newcount[c] = 0
    else:
        keep[c] = 1
        newcount[c] = 0
        if partner[c] >= 0:
            newcount[c] = ucount[c]  # only unions need new space; other cells keep their ranges


@wp.kernel
def k_merge_emit(cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i), refs: wp.array(dtype=int),
                 partner: wp.array(dtype=int), absorbed: wp.array(dtype=int), new_index: wp.array(dtype=int),
                 ref_base: int, ref_off: wp.array(dtype=int), out_lo: wp.array(dtype=wp.vec4i),
                 out_hi: wp.array(dtype=wp.vec4i),
                 out_refs: wp.array(dtype=int), new_id: wp.array(dtype=int), pass_id: int, stamp: wp.array(dtype=int),
                 rejpass: wp.array(dtype=wp.vec3i), nbr: wp.array(dtype=wp.vec3i), out_stamp: wp.array(dtype=int),
                 out_rejpass: wp.array(dtype=wp.vec3i), out_nbr: wp.array(dtype=wp.vec3i)):
    c = wp.tid()
    if absorbed[c] != 0:
        absorbed[c] = 0  # reset for the next pass (only this thread reads it here)
        return
    nid = new_index[c]
    new_id[c] = nid
    p = partner[c]
    partner[c] = -1
    if p < 0:
        out_stamp[nid] = stamp[c]
        out_rejpass[nid] = rejpass[c]
        out_nbr[nid] = nbr[c]  # old ids: remapped by k_remap_nbr once new_id is complete
    else:
        out_stamp[nid] = pass_id
        out_rejpass[nid] = wp.vec3i(-1, -1, -1)
        out_nbr[nid] = wp.vec3i(-1, -1, -1)
    o = ref_base + ref_off[c]
    l4 = cell_lo[c]
    h4 = cell_hi[c]
    if p < 0:
        # refs stay where they are in the pool (compacted once after the last pass)
        out_lo[nid] = l4
        out_hi[nid] = h4
        return
    new_id[p] = nid
    ml4 = cell_lo[p]
    mh4 = cell_hi[p]
    # sorted union without duplicates
    i = l4[3]
    j = ml4[3]
    a1 = h4[3]
    b1 = mh4[3]
    k = o
    while i < a1 or j < b1:
        x = int(2147483647)
        y = int(2147483647)
        if i < a1:
            x = refs[i]
        if j < b1:
            y = refs[j]
        if x <= y:
            out_refs[k] = x
            i += 1
            if x == y:
                j += 1
        else:
            out_refs[k] = y
            j += 1
        k += 1
    out_lo[nid] = wp.vec4i(wp.min(l4[0], ml4[0]), wp.min(l4[1], ml4[1]), wp.min(l4[2], ml4[2]), o)
    out_hi[nid] = wp.vec4i(wp.max(h4[0], mh4[0]), wp.max(h4[1], mh4[1]), wp.max(h4[2], mh4[2]), k)


@wp.kernel
def k_cell_counts(cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i), counts: wp.array(dtype=int)):
    c = wp.tid()
    counts[c] = cell_hi[c][3] - cell_lo[c][3]


@wp.kernel
def k_compact_refs(cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i), refs: wp.array(dtype=int),
                   first: wp.array(dtype=int), out_refs: wp.array(dtype=int), bad: wp.array(dtype=int)):
    c = wp.tid()
    l4 = cell_lo[c]
    h4 = cell_hi[c]
    o = first[c]
    prev = int(-1)
    for i in range(l4[3], h4[3]):
        x = refs[i]
        if x <= prev:  # the merge's ascending check, fused (refs are >= 0)
            wp.atomic_add(bad, 0, 1)
        prev = x
        out_refs[o + i - l4[3]] = x
    cell_lo[c] = wp.vec4i(l4[0], l4[1], l4[2], o)
    cell_hi[c] = wp.vec4i(h4[0], h4[1], h4[2], o + h4[3] - l4[3])


@wp.kernel
def k_remap_nbr(nbr: wp.array(dtype=wp.vec3i), new_id: wp.array(dtype=int)):
    c = wp.tid()
    nb = nbr[c]
    for k in range(3):
        if nb[k] >= 0:
            nb[k] = new_id[nb[k]]
    nbr[c] = nb


@wp.kernel
def k_map_remap(voxel_map: wp.array(dtype=int), new_id: wp.array(dtype=int)):
    i = wp.tid()
    w = voxel_map[i]
    if span_of(w) == 0:
        voxel_map[i] = new_id[target_of(w)] << 2


# ---------------------------------------------------------------------------------------------
# pass 6: flattening the voxel map


@wp.kernel
def k_collapse(voxel_map: wp.array(dtype=int), depth: wp.array(dtype=int), start: int):
    """Bottom-up, one level per launch: 8 equal leaf children collapse into a leaf; depth of the rest."""
    i = start + wp.tid()
    w = voxel_map[i]
    if span_of(w) == 0:
        depth[i] = 0
        return
    t = target_of(w)
    c0 = voxel_map[t]
    same = span_of(c0) == 0
    d = int(0)
    for j in range(8):
        cj = voxel_map[t + j]
        if cj != c0:
            same = False
        d = wp.max(d, depth[t + j])
    if same:
        voxel_map[i] = c0
        depth[i] = 0
    else:
        depth[i] = d + 1


@wp.kernel
def k_node_sizes(voxel_map: wp.array(dtype=int), depth: wp.array(dtype=int), start: int, max_span: int,
                 sizes: wp.array(dtype=int)):
    c = wp.tid()
    i = start + c
    if span_of(voxel_map[i]) == 0:
        sizes[c] = 0
    else:
        d = wp.min(depth[i], max_span)
        sizes[c] = 1 << (3 * d)


@wp.kernel
def k_node_offsets(voxel_map: wp.array(dtype=int), start: int, base: int, scanned: wp.array(dtype=int),
                   node_off: wp.array(dtype=int)):
    c = wp.tid()
    i = start + c
    if span_of(voxel_map[i]) != 0:
        node_off[i] = base + scanned[c]


@wp.func
def flat_word(voxel_map: wp.array(dtype=int), depth: wp.array(dtype=int), node_off: wp.array(dtype=int), i: int,
              max_span: int) -> int:
    w = voxel_map[i]
    if span_of(w) == 0:
        return w
    return (node_off[i] << 2) | wp.min(depth[i], max_span)


@wp.kernel
def k_flat_top(voxel_map: wp.array(dtype=int), depth: wp.array(dtype=int), node_off: wp.array(dtype=int),
               max_span: int, out_map: wp.array(dtype=int)):
    i = wp.tid()
    out_map[i] = flat_word(voxel_map, depth, node_off, i, max_span)


@wp.kernel
def k_flat_fill(voxel_map: wp.array(dtype=int), depth: wp.array(dtype=int), node_off: wp.array(dtype=int),
                start: int, max_span: int, out_map: wp.array(dtype=int)):
    """One thread per node of the level (no search for the node of a word): each of its 8^d output
    words walks d octree steps from it."""
    c = wp.tid()
    i = start + c
    if span_of(voxel_map[i]) == 0:
        return
    d = wp.min(depth[i], max_span)
    base = node_off[i]
    for slot in range(1 << (3 * d)):
        cur = i
        x = int(0)
        y = int(0)
        z = int(0)
        for k in range(d):
            digit = (slot >> (3 * (d - 1 - k))) & 7
            x = (x << 1) | (digit & 1)
            y = (y << 1) | ((digit >> 1) & 1)
            z = (z << 1) | (digit >> 2)
            w = voxel_map[cur]
            if span_of(w) != 0:  # shallower branches replicate their leaf into every slot they cover
                cur = target_of(w) + digit
        out_map[base + x + ((y + (z << d)) << d)] = flat_word(voxel_map, depth, node_off, cur, max_span)


# ---------------------------------------------------------------------------------------------
# pass 7: cell expansion


@wp.func
def is_subset(refs: wp.array(dtype=int), a0: int, a1: int, b0: int, b1: int) -> bool:
    """refs[a0:a1] subset of refs[b0:b1] (both strictly ascending)."""
    if a1 - a0 > b1 - b0:
        return False
    j = b0
    for i in range(a0, a1):
        x = refs[i]
        while j < b1 and refs[j] < x:
            j += 1
        if j >= b1 or refs[j] != x:
            return False
        j += 1
    return True


@wp.func
def expand_dir(info: GridInfo, voxel_map: wp.array(dtype=int), box: wp.array(dtype=wp.vec4i),
               refs: wp.array(dtype=int), tri_lo: wp.array(dtype=wp.vec3),
               tri_hi: wp.array(dtype=wp.vec3), lo: wp.vec3i, hi: wp.vec3i, r0: int, r1: int, axis: int,
               positive: int, subset_only: int):
    """Returns (d, dmax): how far the face on side `positive` of axis may move, and the layer limit."""
    b = (axis + 1) % 3
    e = (axis + 2) % 3
    q = wp.vec3i(0, 0, 0)
    if positive != 0:
        q[axis] = hi[axis]
    else:
        q[axis] = lo[axis] - 1
    dmax = int(1 << 30)
    dlim = int(1 << 30)
    # cross-section of the cell in world space (for the precise variant's bbox test)
    bl, bh = cell_box(info, lo, hi)
    j = lo[e]
    while j < hi[e] and dlim > 0:
        rowstep = int(1 << 30)
        i = lo[b]
        while i < hi[b] and dlim > 0:
            q[b] = i
            q[e] = j
            m = lookup(voxel_map, info, q)
            ml4 = box[2 * m]
            mh4 = box[2 * m + 1]
            if positive != 0:
                dmax = wp.min(dmax, mh4[axis] - hi[axis])
            else:
                dmax = wp.min(dmax, lo[axis] - ml4[axis])
            rowstep = wp.min(rowstep, mh4[e] - j)
            if subset_only != 0:
                if not is_subset(refs, ml4[3], mh4[3], r0, r1):
                    dlim = 0
            else:
                # cap by the bbox of every neighbour primitive missing from this cell
                k = r0
                for t in range(ml4[3], mh4[3]):
                    p = refs[t]
                    while k < r1 and refs[k] < p:
                        k += 1
                    if k < r1 and refs[k] == p:
                        continue
                    pl = tri_lo[p]
                    ph = tri_hi[p]
                    if pl[b] > bh[b] or ph[b] < bl[b] or pl[e] > bh[e] or ph[e] < bl[e]:
                        continue
                    if positive != 0:
                        pp = index_range((pl[axis] - info.bmin[axis]) * info.g[axis], 0, info.vres[axis])
                        if cell_plane(info, axis, pp) >= pl[axis]:
                            pp -= 1
                        dlim = wp.min(dlim, wp.max(pp - hi[axis], 0))
                    else:
                        pp = index_range((ph[axis] - info.bmin[axis]) * info.g[axis], -1, info.vres[axis]) + 1
                        if cell_plane(info, axis, pp) <= ph[axis]:
                            pp += 1
                        dlim = wp.min(dlim, wp.max(lo[axis] - pp, 0))
            i = mh4[b]
        j += rowstep
    return wp.min(dmax, dlim), dmax


@wp.kernel
def k_expand_axis(info: GridInfo, voxel_map: wp.array(dtype=int), box: wp.array(dtype=wp.vec4i),
                  refs: wp.array(dtype=int), tri_lo: wp.array(dtype=wp.vec3),
                  tri_hi: wp.array(dtype=wp.vec3), axis: int, subset_only: int, face_memo: int,
                  retry: wp.array(dtype=int), out_box: wp.array(dtype=wp.vec4i)):
    """retry bits 0..2: axis may still grow; bits 3 + 2*axis + side (subset rule only): that face is
    blocked for good. A blocked face met a neighbour whose refs are not a subset; every voxel inside
    any cell's box is owned by a cell with a subset of its refs (the rule keeps this), so the walk
    over the face, which only grows sideways, meets such a neighbour again: skipping it is exact."""
    c = wp.tid()
    # boxes as (lo, hi) pairs: a neighbour's box is one cache line, not two
    l4 = box[2 * c]
    h4 = box[2 * c + 1]
    # copy through (double buffering): a skipped cell keeps its current box
    out_box[2 * c] = l4
    out_box[2 * c + 1] = h4
    bits = retry[c]
    bit = 1 << axis
    if (bits & bit) == 0:
        return
    lo = xyz(l4)
    hi = xyz(h4)
    again = False
    bpos = 1 << (3 + 2 * axis)
    bneg = bpos << 1
    if hi[axis] < info.vres[axis] and (bits & bpos) == 0:
        d, dmax = expand_dir(info, voxel_map, box, refs, tri_lo, tri_hi, lo, hi, l4[3], h4[3], axis, 1,
                             subset_only)
        h4[axis] = hi[axis] + d
        if d == dmax:
            again = True
        elif d == 0 and face_memo != 0:
            bits = bits | bpos
    if lo[axis] > 0 and (bits & bneg) == 0:
        d, dmax = expand_dir(info, voxel_map, box, refs, tri_lo, tri_hi, lo, hi, l4[3], h4[3], axis, 0,
                             subset_only)
        l4[axis] = lo[axis] - d
        if d == dmax:
            again = True
        elif d == 0 and face_memo != 0:
            bits = bits | bneg
    out_box[2 * c] = l4
    out_box[2 * c + 1] = h4
    if not again:
        bits = bits & ~bit
    retry[c] = bits


@wp.kernel
def k_pack_boxes(cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i), box: wp.array(dtype=wp.vec4i)):
    c = wp.tid()
    box[2 * c] = cell_lo[c]
    box[2 * c + 1] = cell_hi[c]


@wp.kernel
def k_unpack_boxes(box: wp.array(dtype=wp.vec4i), cell_lo: wp.array(dtype=wp.vec4i),
                   cell_hi: wp.array(dtype=wp.vec4i)):
    c = wp.tid()
    cell_lo[c] = box[2 * c]
    cell_hi[c] = box[2 * c + 1]


@wp.kernel
def k_compress(cell_lo: wp.array(dtype=wp.vec4i), cell_hi: wp.array(dtype=wp.vec4i), cells: wp.array(dtype=wp.vec4i)):
    c = wp.tid()
    l4 = cell_lo[c]
    h4 = cell_hi[c]
    cells[c] = wp.vec4i(l4[0] | (l4[1] << 16), l4[2] | (h4[0] << 16), h4[1] | (h4[2] << 16), l4[3])
    if c == cell_lo.shape[0] - 1:
        cells[c + 1] = wp.vec4i(0, 0, 0, h4[3])


@wp.func
def load_cell(grid: IrregularGrid, c: int):
    """(lo, hi, first, end) of a cell in either encoding."""
    if grid.compact != 0:
        w = grid.cells[c]
        end = grid.cells[c + 1][3]
        lo = wp.vec3i(w[0] & 65535, (w[0] >> 16) & 65535, w[1] & 65535)
        hi = wp.vec3i((w[1] >> 16) & 65535, w[2] & 65535, (w[2] >> 16) & 65535)
        return lo, hi, w[3], end
    l4 = grid.cell_lo[c]
    h4 = grid.cell_hi[c]
    return xyz(l4), xyz(h4), l4[3], h4[3]


@wp.kernel
def k_tri_boxes(verts: wp.array(dtype=wp.vec3), tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3)):
    p = wp.tid()
    lo, hi = tri_bounds(verts, p)
    tri_lo[p] = lo
    tri_hi[p] = hi


@wp.kernel
def k_lookup_voxels(info: GridInfo, voxel_map: wp.array(dtype=int), voxels: wp.array(dtype=wp.vec3i),
                    out: wp.array(dtype=int)):
    """Test helper: the owning cell of each voxel."""
    i = wp.tid()
    out[i] = lookup(voxel_map, info, voxels[i])


# ---------------------------------------------------------------------------------------------
# traversal


@wp.func
def irregular_grid_query(grid: IrregularGrid, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Conservative traversal (see uniform_grid.FAT_REL): every voxel of the virtual grid that the
    ray widened to a cube of half-size rho touches is covered, in the order the cube reaches it:
    visited (its owning cell tested) or passed inside the expanded box of a tested cell (every
    triangle overlapping that box is in the cell). Two modes:
    - hop (the common case): the cube lies in the box of the cell just tested; the next voxel is
      the one the cube enters when its leading face reaches the nearest box face, provided that it
      straddles no voxel plane of the other axes there and reaches no other face before it has left
      the box behind (otherwise the supercover mode takes over at that point);
    - supercover: a 3D-DDA over voxels with per-axis front and rear voxels (see uniform_grid), back
      to hops once the cube lies in one voxel again.
    A hit only shortens the search (entry times are lower bounds); all planes are integer voxel
    planes (cell_plane). Sides come from the sign of inv_d, so -0.0 acts like +0.0."""
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    info = grid.info
    bmin = info.bmin
    hv = info.h
    gv = info.g
    vrx = info.vres[0]
    vry = info.vres[1]
    vrz = info.vres[2]
    rho = fat_radius(ray.o, bmin, info.bmax)
    fat = wp.vec3(rho, rho, rho)
    span = ray_box(ray, bmin - fat, info.bmax + fat, tmin, tmax)
    if not (span[0] <= span[1]):
        return best
    vx = ray.inv_d[0]
    vy = ray.inv_d[1]
    vz = ray.inv_d[2]
    # a cube many voxels wide (a small object seen from very far: rho is a fair part of the scene)
    # would make the walk visit (1 + 2 rho / h)^2 voxels per step, more than there are cells: then
    # every triangle is tested once instead
    w = 1.0 + 2.0 * rho * wp.max(wp.max(gv[0], gv[1]), gv[2])
    if w >= 2.0 and w * w * float(vrx + vry + vrz) > float(grid.num_cells):
        return all_triangles(grid.tris, ray, tmin, tmax, any_hit)
    p = ray.o + span[0] * ray.d
    sx, ex, lastx, fx, bx = fat_range(bmin[0], gv[0], vrx, p[0], vx, rho)
    oex = ray.o[0] + float(sx) * rho  # the cube's leading face enters the next voxel at (plane - oe) * inv
    olx = ray.o[0] - float(sx) * rho  # its trailing face leaves the voxel before the plane at (plane - ol) * inv
    dlx = 2.0 * rho * wp.abs(vx)
    tex = float(INF)
    tlx = float(INF)
    sy, ey, lasty, fy, by = fat_range(bmin[1], gv[1], vry, p[1], vy, rho)
    oey = ray.o[1] + float(sy) * rho  # the cube's leading face enters the next voxel at (plane - oe) * inv
    oly = ray.o[1] - float(sy) * rho  # its trailing face leaves the voxel before the plane at (plane - ol) * inv
    dly = 2.0 * rho * wp.abs(vy)
    tey = float(INF)
    tly = float(INF)
    sz, ez, lastz, fz, bz = fat_range(bmin[2], gv[2], vrz, p[2], vz, rho)
    oez = ray.o[2] + float(sz) * rho  # the cube's leading face enters the next voxel at (plane - oe) * inv
    olz = ray.o[2] - float(sz) * rho  # its trailing face leaves the voxel before the plane at (plane - ol) * inv
    dlz = 2.0 * rho * wp.abs(vz)
    tez = float(INF)
    tlz = float(INF)
    x0 = wp.min(fx, bx)
    x1 = wp.max(fx, bx)
    y0 = wp.min(fy, by)
    y1 = wp.max(fy, by)
    z0 = wp.min(fz, bz)
    z1 = wp.max(fz, bz)
    x = x0
    y = y0
    z = z0
    multi = x0 != x1 or y0 != y1 or z0 != z1
    if multi:
        # the start cube straddles voxel planes: the supercover state
        tex = (grid_plane(bmin[0], hv[0], fx + ex) - wp.where(fx == lastx, olx, oex)) * vx
        if bx != fx:
            tlx = (grid_plane(bmin[0], hv[0], bx + ex) - olx) * vx
        tey = (grid_plane(bmin[1], hv[1], fy + ey) - wp.where(fy == lasty, oly, oey)) * vy
        if by != fy:
            tly = (grid_plane(bmin[1], hv[1], by + ey) - oly) * vy
        tez = (grid_plane(bmin[2], hv[2], fz + ez) - wp.where(fz == lastz, olz, oez)) * vz
        if bz != fz:
            tlz = (grid_plane(bmin[2], hv[2], bz + ez) - olz) * vz
    # the ray in voxel coordinates (u = og + t * dg) and the cube half-size in voxel units, per axis
    ogx = (ray.o[0] - bmin[0]) * gv[0]
    dgx = ray.d[0] * gv[0]
    ogy = (ray.o[1] - bmin[1]) * gv[1]
    dgy = ray.d[1] * gv[1]
    ogz = (ray.o[2] - bmin[2]) * gv[2]
    dgz = ray.d[2] * gv[2]
    rgx = rho * gv[0]
    rgy = rho * gv[1]
    rgz = rho * gv[2]

    best_t = tmax  # search bound; a hit shortens it
    best_p = int(-1)
    best_u = float(0.0)
    best_v = float(0.0)
    cost = int(0)
    tests = int(0)
    tris = grid.tris
    refs = grid.refs
    voxel_map = grid.voxel_map
    lastc = int(-1)  # the cell tested last, and its (expanded) box in voxels
    clo = wp.vec3i(0, 0, 0)
    chi = wp.vec3i(0, 0, 0)
    # hop mode: the cube lies in box [clo, chi) from t0 on (before t0 it also touched the voxel behind
    # the last crossed face, on axis kh); vis is the voxel to visit next
    hop = not multi
    hopped = hop  # a hop has happened (or starts at once)
    t0 = float(-INF)
    kh = int(0)
    vis = wp.vec3i(x0, y0, z0)
    need_visit = bool(True)
    tpend = float(INF)  # supercover mode: INF, or the fast state (see uniform_grid)
    kpend = int(0)
    done = bool(False)
    steps = int(0)
    while steps < grid.max_steps:
        if need_visit:
            need_visit = False
            cell = lastc
            # outside hops, a voxel in the box of the cell tested last is covered: no look-up
            inside = vis[0] >= clo[0] and vis[0] < chi[0] and vis[1] >= clo[1] and vis[1] < chi[1]
            if hop or lastc < 0 or not (inside and vis[2] >= clo[2] and vis[2] < chi[2]):
                cell = lookup(voxel_map, info, vis)
                cost += 1
            if cell != lastc:
                lastc = cell
                clo, chi, first, end = load_cell(grid, cell)
                for i in range(first, end):
                    prim = refs[i]
                    q = intersect_triangle(tris, ray, prim, tmin, best_t)
                    tests += 1
                    if q[0] < best_t:
                        best_t = q[0]
                        best_u = q[1]
                        best_v = q[2]
                        best_p = prim
                        if any_hit != 0:
                            done = True
                            break
                if done:
                    break
            if multi:
                # the rest of the block (odometer, x fastest)
                if x < x1:
                    x += 1
                    vis = wp.vec3i(x, y, z)
                    need_visit = True
                    continue
                if y < y1 or z < z1:
                    x = x0
                    if y < y1:
                        y += 1
                    else:
                        y = y0
                        z += 1
                    vis = wp.vec3i(x, y, z)
                    need_visit = True
                    continue
                multi = False
        steps += 1
        if hop:
            hopped = True
            # when the cube reaches each face of the box (at the end of the grid: leaves the grid)
            tb = float(INF)
            kb = int(0)
            kx = chi[0]
            inx = chi[0] - 1
            if sx < 0:
                kx = clo[0]
                inx = clo[0]
            tbx = (grid_plane(bmin[0], hv[0], kx) - oex) * vx
            if tbx < tb:
                tb = tbx
                kb = 0
            ky = chi[1]
            iny = chi[1] - 1
            if sy < 0:
                ky = clo[1]
                iny = clo[1]
            tby = (grid_plane(bmin[1], hv[1], ky) - oey) * vy
            if tby < tb:
                tb = tby
                kb = 1
            kz = chi[2]
            inz = chi[2] - 1
            if sz < 0:
                kz = clo[2]
                inz = clo[2]
            tbz = (grid_plane(bmin[2], hv[2], kz) - oez) * vz
            if tbz < tb:
                tb = tbz
                kb = 2
            if best_t <= tb:
                break
            if tb > t0:
                # the cube's voxel range on the other two axes at tb (voxel coordinates +- rho / h)
                clean = bool(False)
                nv = vis
                if kb == 0:
                    uy = ogy + tb * dgy
                    ly = int(wp.clamp(uy - rgy, 0.0, float(vry - 1)))  # clamped >= 0: truncation is floor
                    hy = int(wp.clamp(uy + rgy, 0.0, float(vry - 1)))
                    uz = ogz + tb * dgz
                    lz = int(wp.clamp(uz - rgz, 0.0, float(vrz - 1)))  # clamped >= 0: truncation is floor
                    hz = int(wp.clamp(uz + rgz, 0.0, float(vrz - 1)))
                    if inx == lastx:
                        # the box reaches the end of the grid: nothing beyond; done unless another
                        # face comes before the cube has left the grid (then the supercover state)
                        if tby > tb + dlx and tbz > tb + dlx:
                            break
                    else:
                        clean = ly == hy and lz == hz and tby > tb + dlx and tbz > tb + dlx
                    nv = wp.vec3i(inx + sx, ly, lz)
                    t0 = tb + dlx
                elif kb == 1:
                    ux = ogx + tb * dgx
                    lx = int(wp.clamp(ux - rgx, 0.0, float(vrx - 1)))  # clamped >= 0: truncation is floor
                    hx = int(wp.clamp(ux + rgx, 0.0, float(vrx - 1)))
                    uz = ogz + tb * dgz
                    lz = int(wp.clamp(uz - rgz, 0.0, float(vrz - 1)))  # clamped >= 0: truncation is floor
                    hz = int(wp.clamp(uz + rgz, 0.0, float(vrz - 1)))
                    if iny == lasty:
                        # the box reaches the end of the grid: nothing beyond; done unless another
                        # face comes before the cube has left the grid (then the supercover state)
                        if tbx > tb + dly and tbz > tb + dly:
                            break
                    else:
                        clean = lx == hx and lz == hz and tbx > tb + dly and tbz > tb + dly
                    nv = wp.vec3i(lx, iny + sy, lz)
                    t0 = tb + dly
                else:
                    ux = ogx + tb * dgx
                    lx = int(wp.clamp(ux - rgx, 0.0, float(vrx - 1)))  # clamped >= 0: truncation is floor
                    hx = int(wp.clamp(ux + rgx, 0.0, float(vrx - 1)))
                    uy = ogy + tb * dgy
                    ly = int(wp.clamp(uy - rgy, 0.0, float(vry - 1)))  # clamped >= 0: truncation is floor
                    hy = int(wp.clamp(uy + rgy, 0.0, float(vry - 1)))
                    if inz == lastz:
                        # the box reaches the end of the grid: nothing beyond; done unless another
                        # face comes before the cube has left the grid (then the supercover state)
                        if tbx > tb + dlz and tby > tb + dlz:
                            break
                    else:
                        clean = lx == hx and ly == hy and tbx > tb + dlz and tby > tb + dlz
                    nv = wp.vec3i(lx, ly, inz + sz)
                    t0 = tb + dlz
                if clean:
                    # one new voxel; the cube lies in its cell's box once it has left this one
                    vis = nv
                    need_visit = True
                    kh = kb
                    continue
                # several voxels or faces at once: the supercover state just before tb (fronts in
                # the box; the voxels up to there are covered)
                p2 = ray.o + tb * ray.d
                lox = index_range((p2[0] - bmin[0]) * gv[0] - rgx, 0, vrx - 1)
                hix = index_range((p2[0] - bmin[0]) * gv[0] + rgx, 0, vrx - 1)
                loy = index_range((p2[1] - bmin[1]) * gv[1] - rgy, 0, vry - 1)
                hiy = index_range((p2[1] - bmin[1]) * gv[1] + rgy, 0, vry - 1)
                loz = index_range((p2[2] - bmin[2]) * gv[2] - rgz, 0, vrz - 1)
                hiz = index_range((p2[2] - bmin[2]) * gv[2] + rgz, 0, vrz - 1)
                #
                fx = hix
                bx = lox
                nearx = clo[0]
                if sx < 0:
                    fx = lox
                    bx = hix
                    nearx = chi[0] - 1
                if kb == 0:
                    fx = inx
                if sx > 0:
                    fx = wp.min(wp.max(fx, vis[0]), inx)
                    bx = wp.min(wp.max(bx, nearx), fx)
                else:
                    fx = wp.max(wp.min(fx, vis[0]), inx)
                    bx = wp.max(wp.min(bx, nearx), fx)
                tex = (grid_plane(bmin[0], hv[0], fx + ex) - wp.where(fx == lastx, olx, oex)) * vx
                tlx = INF
                if bx != fx:
                    tlx = (grid_plane(bmin[0], hv[0], bx + ex) - olx) * vx
                fy = hiy
                by = loy
                neary = clo[1]
                if sy < 0:
                    fy = loy
                    by = hiy
                    neary = chi[1] - 1
                if kb == 1:
                    fy = iny
                if sy > 0:
                    fy = wp.min(wp.max(fy, vis[1]), iny)
                    by = wp.min(wp.max(by, neary), fy)
                else:
                    fy = wp.max(wp.min(fy, vis[1]), iny)
                    by = wp.max(wp.min(by, neary), fy)
                tey = (grid_plane(bmin[1], hv[1], fy + ey) - wp.where(fy == lasty, oly, oey)) * vy
                tly = INF
                if by != fy:
                    tly = (grid_plane(bmin[1], hv[1], by + ey) - oly) * vy
                fz = hiz
                bz = loz
                nearz = clo[2]
                if sz < 0:
                    fz = loz
                    bz = hiz
                    nearz = chi[2] - 1
                if kb == 2:
                    fz = inz
                if sz > 0:
                    fz = wp.min(wp.max(fz, vis[2]), inz)
                    bz = wp.min(wp.max(bz, nearz), fz)
                else:
                    fz = wp.max(wp.min(fz, vis[2]), inz)
                    bz = wp.max(wp.min(bz, nearz), fz)
                tez = (grid_plane(bmin[2], hv[2], fz + ez) - wp.where(fz == lastz, olz, oez)) * vz
                tlz = INF
                if bz != fz:
                    tlz = (grid_plane(bmin[2], hv[2], bz + ez) - olz) * vz
            else:
                # the next face comes before the cube has left the voxel behind the last one: the
                # supercover state at the voxel just visited, that voxel behind pending until t0
                fx = vis[0]
                bx = vis[0]
                tlx = INF
                fy = vis[1]
                by = vis[1]
                tly = INF
                fz = vis[2]
                bz = vis[2]
                tlz = INF
                if kh == 0 and t0 > -INF:
                    bx = fx - sx
                    tlx = t0
                elif kh == 1 and t0 > -INF:
                    by = fy - sy
                    tly = t0
                elif kh == 2 and t0 > -INF:
                    bz = fz - sz
                    tlz = t0
                tex = (grid_plane(bmin[0], hv[0], fx + ex) - wp.where(fx == lastx, olx, oex)) * vx
                tey = (grid_plane(bmin[1], hv[1], fy + ey) - wp.where(fy == lasty, oly, oey)) * vy
                tez = (grid_plane(bmin[2], hv[2], fz + ez) - wp.where(fz == lastz, olz, oez)) * vz
            hop = False
            tpend = INF
            multi = False
            continue
        # supercover mode: next event, the cube entering a new voxel on the earliest axis
        te = float(0.0)
        if tex <= tey and tex <= tez:
            te = tex
        elif tey <= tez:
            te = tey
        else:
            te = tez
        if best_t <= te:
            break
        if tpend < te:
            # the cube lies in the single voxel f, visited last: back to hops from tpend on
            hop = True
            t0 = tpend
            kh = kpend
            vis = wp.vec3i(fx, fy, fz)
            continue
        if tpend < INF:
            # the voxel left behind by the last step is still touched: the full state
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
                tlx = (grid_plane(bmin[0], hv[0], bx + ex) - olx) * vx
        while by != fy and tly < te:
            by += sy
            tly = INF
            if by != fy:
                tly = (grid_plane(bmin[1], hv[1], by + ey) - oly) * vy
        while bz != fz and tlz < te:
            bz += sz
            tlz = INF
            if bz != fz:
                tlz = (grid_plane(bmin[2], hv[2], bz + ez) - olz) * vz
        if bx == fx and by == fy and bz == fz and not hopped:
            # the start cube straddled voxel planes and now lies in one voxel (all voxels it touched
            # are visited): hops from here, from the box of that voxel's cell. (After a hop the
            # fronts may only be covered, not visited: there the fast state below leads back.)
            hop = True
            t0 = -INF
            vis = wp.vec3i(fx, fy, fz)
            need_visit = True
            multi = False
            continue
        # the new cells: the new front slab times the current ranges of the other two axes
        if tex == te:
            if fx == lastx:
                break
            single = bx == fx
            fx += sx
            if fx == lastx:
                tex = (grid_plane(bmin[0], hv[0], fx + ex) - olx) * vx
            else:
                tex = (grid_plane(bmin[0], hv[0], fx + ex) - oex) * vx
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
                tey = (grid_plane(bmin[1], hv[1], fy + ey) - oly) * vy
            else:
                tey = (grid_plane(bmin[1], hv[1], fy + ey) - oey) * vy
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
                tez = (grid_plane(bmin[2], hv[2], fz + ez) - olz) * vz
            else:
                tez = (grid_plane(bmin[2], hv[2], fz + ez) - oez) * vz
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
        multi = x0 != x1 or y0 != y1 or z0 != z1
        vis = wp.vec3i(x, y, z)
        need_visit = True

    best.cost = cost
    best.tests = tests
    if best_p >= 0:
        best.t = best_t
        best.prim = best_p
        best.u = best_u
        best.v = best_v
    return best


@wp.func
def irregular_grid_scaled(g: IrregularGrid, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float, any_hit: int) -> Hit:
    """The query on d rescaled by an exact power of two (max |d| in [1, 2); geometry.direction_scale)
    and t scaled back: bit-identical for ordinary directions, and a direction like (0, 0, 1e-30) from
    a user kernel is not mistaken for a zero one. (The library's trace kernel rescales already; then
    the scale is 1.)"""
    s = direction_scale(d)
    h = irregular_grid_query(g, make_ray(o, d * s), tmin / s, tmax / s, any_hit)
    h.t = h.t * s
    return h


@wp.func
def irregular_grid_closest_hit(g: IrregularGrid, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return irregular_grid_scaled(g, o, d, tmin, tmax, 0)


@wp.func
def irregular_grid_any_hit(g: IrregularGrid, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return irregular_grid_scaled(g, o, d, tmin, tmax, 1)
