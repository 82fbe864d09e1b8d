"""Irregular grid (Perard-Gayot, Kalojanov, Slusallek 2017): build kernels (top grid, octree levels,
concatenation, SAH merging, voxel-map flattening, cell expansion) and the traversal, side by side.

All cell bounds are integers on the virtual grid V = D * 2^S; `cell_plane` is the one formula that
turns such an integer into a world coordinate, used by build, merge, expansion and traversal alike.
Voxel-map words are int32 = (target << 2) | span (span 0: leaf, target = cell; span k: inner node
of 8^k consecutive words at target).

Traversal: conservative like the uniform grid's (every voxel that the ray widened by its rounding
error touches is covered: grid.FatWalk over voxels), hopping from expanded box to expanded box where
that is unambiguous; see irregular_grid_query."""

import warp as wp

# build and traversal only: no adjoints (halves the compile time of this module)
wp.set_module_options({"enable_backward": False})

from .geometry import (INF, Hit, Ray, Triangles, empty_hit, grid_box, grid_plane, ray_box,
                       ray_queries, ray_valid, triangle_box_overlap)
from .grid import (FatAxis, all_triangles, cleary_resolution, fat_block_next, fat_drop_rears, fat_enter, fat_front_time,
                   fat_hold, fat_next_event, fat_radius, fat_rear_time, fat_unpend, fat_walk_start, sweep_too_wide,
                   emit_tri_cells, refs_hit, tri_bounds, tri_cell_count, walk_result, walk_start)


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
    """Voxel -> owning cell; works for plain (span 1) and flattened (span <= 3) maps. Each level uses
    >= 1 of the S bits below the top cell, so a valid map ends within S levels; a map that would go
    deeper is broken and gives -1 (callers stop: the traversal reports it as capped)."""
    s = info.shift
    w = voxel_map[(v[0] >> s) + info.dims[0] * ((v[1] >> s) + info.dims[1] * (v[2] >> s))]
    used = span_of(w)
    while span_of(w) != 0:
        if used > s:
            return -1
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
# pass 2: top-level references


@wp.kernel
def k_top_count(verts: wp.array(dtype=wp.vec3), bmin: wp.vec3, top_scale: wp.vec3, dims: wp.vec3i,
                counts: wp.array(dtype=int)):
    p = wp.tid()
    counts[p] = tri_cell_count(verts, p, bmin, top_scale, dims)


@wp.kernel
def k_top_emit(verts: wp.array(dtype=wp.vec3), bmin: wp.vec3, top_scale: wp.vec3, dims: wp.vec3i,
               offsets: wp.array(dtype=int), ref_prim: wp.array(dtype=int), ref_cell: wp.array(dtype=int),
               cell_count: wp.array(dtype=int)):
    # one thread per triangle: on the CPU a launch is one thread, so balancing buys nothing
    p = wp.tid()
    end = emit_tri_cells(verts, p, bmin, top_scale, dims, offsets[p], ref_cell, ref_prim)
    for o in range(offsets[p], end):
        wp.atomic_add(cell_count, ref_cell[o], 1)


@wp.kernel
def k_top_depth(cell_ext: wp.vec3, second_density: float, max_shift: int, cell_count: wp.array(dtype=int),
                depth: wp.array(dtype=int), max_depth: wp.array(dtype=int)):
    c = wp.tid()
    n = cell_count[c]
    d = int(0)
    if n > 0:
        # the octree depth that gives the cell about the resolution Cleary's formula asks for
        res = cleary_resolution(cell_ext, second_density * float(n), 1 << 30)
        m = wp.max(wp.max(res[0], res[1]), res[2])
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
        if m < 0:
            return  # broken map (see lookup): no proposal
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
                  absorbed: wp.array(dtype=int), broken: wp.array(dtype=int)):
    """Chain heads walk their chain and pair positions (0,1), (2,3), ...: disjoint pairs. Chains run
    along +axis, so no walk is longer than the cell count; a longer one counts in ``broken``."""
    c = wp.tid()
    pc = prv[c]
    prv[c] = -1  # reset for the next pass (only this thread reads prv[c])
    if pc >= 0 or nxt[c] < 0:
        return
    cur = c
    walked = int(0)
    while cur >= 0:
        walked += 2
        if walked > nxt.shape[0] + 1:
            wp.atomic_add(broken, 0, 1)
            break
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
            if m < 0:
                dlim = 0  # broken map (see lookup): no expansion
                break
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
def load_cell(grid: IrregularGrid, c: int, compact: int):
    """(lo, hi, first, end) of a cell in the grid's encoding (compact: grid.compact, or the constant a
    built grid's query compiles in)."""
    if compact != 0:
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


@wp.func(inline=True)
def cube_cells(u: float, rg: float, n: int):
    """Voxels [lo, hi] on one axis of the cube around voxel coordinate u (half-size rg voxels)."""
    # clamped >= 0 first: truncation is floor
    return int(wp.clamp(u - rg, 0.0, float(n - 1))), int(wp.clamp(u + rg, 0.0, float(n - 1)))


@wp.func(inline=True)
def box_exit(a: FatAxis, clo: int, chi: int):
    """(plane, voxel inside it, time the cube reaches it) of the face of box [clo, chi) that the cube
    leaves through on this axis."""
    if a.s < 0:
        return clo, clo, (grid_plane(a.org, a.size, clo) - a.oe) * a.inv
    return chi, chi - 1, (grid_plane(a.org, a.size, chi) - a.oe) * a.inv


@wp.func(inline=True)
def supercover_axis(a: FatAxis, lo: int, hi: int, v: int, clo: int, chi: int, inner: int, crossing: bool) -> FatAxis:
    """The supercover state of one axis just before the cube reaches a face of box [clo, chi) at tb:
    [lo, hi] the cube's voxels there, v the voxel visited last, inner the box's voxel inside the exit
    face; crossing: this is the axis of the face. Fronts stay in the box and not behind v; rears not
    behind the box (the voxels up to there are covered)."""
    r = a
    f = hi
    b = lo
    near = clo
    if a.s < 0:
        f = lo
        b = hi
        near = chi - 1
    if crossing:
        f = inner
    if a.s > 0:
        f = wp.min(wp.max(f, v), inner)
        b = wp.min(wp.max(b, near), f)
    else:
        f = wp.max(wp.min(f, v), inner)
        b = wp.max(wp.min(b, near), f)
    r.f = f
    r.b = b
    r.te = fat_front_time(r)
    r.tl = fat_rear_time(r)
    return r


def make_irregular_grid_query(cell_encoding=None):
    """The traversal with the cell encoding compiled in (1: 16-byte cells, 0: 32-byte) for a built
    grid, or read from the handle at run time (None: the class-level queries, for any grid)."""

    @wp.func
    def irregular_grid_query(grid: IrregularGrid, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
        """Conservative traversal (grid.FatWalk over voxels): every voxel of the virtual grid that the
        ray widened to a cube of half-size rho touches is covered, in the order the cube reaches it:
        visited (its owning cell tested) or passed inside the expanded box of a tested cell (every
        triangle overlapping that box is in the cell). Two modes:
        - hop (the common case): the cube lies in the box of the cell just tested; the next voxel is
          the one the cube enters when its leading face reaches the nearest box face, provided that it
          straddles no voxel plane of the other axes there and reaches no other face before it has left
          the box behind (otherwise the supercover mode takes over at that point);
        - supercover: the walk's 3D-DDA over voxels with per-axis front and rear voxels, back to hops
          once the cube lies in one voxel again.
        A hit only shortens the search (entry times are lower bounds); all planes are integer voxel
        planes (cell_plane). Sides come from the sign of inv_d, so -0.0 acts like +0.0."""
        best = empty_hit()
        if not ray_valid(ray) or not (tmin <= tmax):
            return best
        compact = grid.compact
        if wp.static(cell_encoding is not None):
            compact = wp.static(cell_encoding)
        info = grid.info
        bmin = info.bmin
        gv = info.g
        vrx = info.vres[0]
        vry = info.vres[1]
        vrz = info.vres[2]
        rho = fat_radius(ray.o, bmin, info.bmax)
        fat = wp.vec3(rho, rho, rho)
        span = ray_box(ray, bmin - fat, info.bmax + fat, tmin, tmax)
        if not (span[0] <= span[1]):
            return best
        # a cube many voxels wide (a small object seen from very far: rho is a fair part of the scene):
        # every triangle is tested once instead
        if sweep_too_wide(rho, gv, info.vres, float(grid.num_cells)):
            return all_triangles(grid.tris, ray, tmin, tmax, any_hit)
        # voxels are looked up by coordinates: no linear index (stride 0); the loop has its own bound
        w = fat_walk_start(bmin, info.h, gv, info.vres, ray, rho, span[0], wp.vec3i(0, 0, 0), 0)
        w.tpend = INF  # supercover mode: INF, or the fast state (see grid.FatWalk)
        sx = w.x.s
        sy = w.y.s
        sz = w.z.s
        dlx = w.x.dl
        dly = w.y.dl
        dlz = w.z.dl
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

        best_t, best_u, best_v, best_p, cost, tests = walk_start(tmax)
        tris = grid.tris
        refs = grid.refs
        voxel_map = grid.voxel_map
        lastc = int(-1)  # the cell tested last, and its (expanded) box in voxels
        clo = wp.vec3i(0, 0, 0)
        chi = wp.vec3i(0, 0, 0)
        # hop mode: the cube lies in box [clo, chi) from t0 on (before t0 it also touched the voxel behind
        # the last crossed face, on axis kh); vis is the voxel to visit next. The start cube straddles
        # voxel planes (a block of several voxels): the supercover state first
        hop = not w.multi
        hopped = hop  # a hop has happened (or starts at once)
        t0 = float(-INF)
        kh = int(0)
        vis = w.cur
        need_visit = bool(True)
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
                    if cell < 0:
                        steps = grid.max_steps  # broken map (see lookup): reported as capped below
                        break
                if cell != lastc:
                    lastc = cell
                    clo, chi, first, end = load_cell(grid, cell, compact)
                    best_t, best_u, best_v, best_p, nt, done = refs_hit(tris, refs, first, end, ray, tmin, best_t,
                                                                        best_u, best_v, best_p, any_hit)
                    tests += nt
                    if done:
                        break
                if w.multi:
                    more, cur, c = fat_block_next(w)
                    if more:
                        w.cur = cur
                        vis = cur
                        need_visit = True
                        continue
                    w.multi = False
            steps += 1
            if hop:
                hopped = True
                # when the cube reaches each face of the box (at the end of the grid: leaves the grid)
                kx, inx, tbx = box_exit(w.x, clo[0], chi[0])
                ky, iny, tby = box_exit(w.y, clo[1], chi[1])
                kz, inz, tbz = box_exit(w.z, clo[2], chi[2])
                tb = float(INF)
                kb = int(0)
                if tbx < tb:
                    tb = tbx
                    kb = 0
                if tby < tb:
                    tb = tby
                    kb = 1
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
                        ly, hy = cube_cells(ogy + tb * dgy, rgy, vry)
                        lz, hz = cube_cells(ogz + tb * dgz, rgz, vrz)
                        if inx == w.x.last:
                            # the box reaches the end of the grid: nothing beyond; done unless another
                            # face comes before the cube has left the grid (then the supercover state)
                            if tby > tb + dlx and tbz > tb + dlx:
                                break
                        else:
                            clean = ly == hy and lz == hz and tby > tb + dlx and tbz > tb + dlx
                        nv = wp.vec3i(inx + sx, ly, lz)
                        t0 = tb + dlx
                    elif kb == 1:
                        lx, hx = cube_cells(ogx + tb * dgx, rgx, vrx)
                        lz, hz = cube_cells(ogz + tb * dgz, rgz, vrz)
                        if iny == w.y.last:
                            if tbx > tb + dly and tbz > tb + dly:
                                break
                        else:
                            clean = lx == hx and lz == hz and tbx > tb + dly and tbz > tb + dly
                        nv = wp.vec3i(lx, iny + sy, lz)
                        t0 = tb + dly
                    else:
                        lx, hx = cube_cells(ogx + tb * dgx, rgx, vrx)
                        ly, hy = cube_cells(ogy + tb * dgy, rgy, vry)
                        if inz == w.z.last:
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
                    px = (p2[0] - bmin[0]) * gv[0]
                    py = (p2[1] - bmin[1]) * gv[1]
                    pz = (p2[2] - bmin[2]) * gv[2]
                    w.x = supercover_axis(w.x, index_range(px - rgx, 0, vrx - 1), index_range(px + rgx, 0, vrx - 1),
                                          vis[0], clo[0], chi[0], inx, kb == 0)
                    w.y = supercover_axis(w.y, index_range(py - rgy, 0, vry - 1), index_range(py + rgy, 0, vry - 1),
                                          vis[1], clo[1], chi[1], iny, kb == 1)
                    w.z = supercover_axis(w.z, index_range(pz - rgz, 0, vrz - 1), index_range(pz + rgz, 0, vrz - 1),
                                          vis[2], clo[2], chi[2], inz, kb == 2)
                else:
                    # the next face comes before the cube has left the voxel behind the last one: the
                    # supercover state at the voxel just visited, that voxel behind pending until t0
                    w.x = fat_hold(w.x, vis[0], wp.where(kh == 0, t0, -INF))
                    w.y = fat_hold(w.y, vis[1], wp.where(kh == 1, t0, -INF))
                    w.z = fat_hold(w.z, vis[2], wp.where(kh == 2, t0, -INF))
                    w.x.te = fat_front_time(w.x)
                    w.y.te = fat_front_time(w.y)
                    w.z.te = fat_front_time(w.z)
                hop = False
                w.tpend = INF
                w.multi = False
                continue
            # supercover mode: next event, the cube entering a new voxel on the earliest axis
            k, te = fat_next_event(w)
            if best_t <= te:
                break
            if w.tpend < te:
                # the cube lies in the single voxel f, visited last: back to hops from tpend on
                hop = True
                t0 = w.tpend
                kh = w.kpend
                vis = wp.vec3i(w.x.f, w.y.f, w.z.f)
                continue
            # (w is rebound only after the last break/continue: Warp would select whole structs there)
            wd = fat_drop_rears(fat_unpend(w), te)
            if wd.x.b == wd.x.f and wd.y.b == wd.y.f and wd.z.b == wd.z.f and not hopped:
                # the start cube straddled voxel planes and now lies in one voxel (all voxels it touched
                # are visited): hops from here, from the box of that voxel's cell. (After a hop the
                # fronts may only be covered, not visited: there the fast state below leads back.)
                hop = True
                t0 = -INF
                vis = wp.vec3i(wd.x.f, wd.y.f, wd.z.f)
                need_visit = True
                w.multi = False
                continue
            we, ok = fat_enter(wd, k, te)
            if not ok:
                break
            w = we
            vis = we.cur
            need_visit = True

        # the walk's guard (never expected, or a broken map) reached: say so
        return walk_result(best_t, best_u, best_v, best_p, cost, tests, wp.where(steps >= grid.max_steps, 1, 0))


    return irregular_grid_query


irregular_grid_query = make_irregular_grid_query()

# the in-kernel queries: any direction length, and the pair for the trace kernel's prescaled directions
irregular_grid_closest_hit, irregular_grid_any_hit, irregular_grid_closest_prescaled, irregular_grid_any_prescaled = \
    ray_queries(irregular_grid_query, IrregularGrid)
# a built grid's own: its cell encoding compiled in (compact -> queries)
QUERIES = {c: ray_queries(make_irregular_grid_query(c), IrregularGrid) for c in (0, 1)}
