"""SAH kd-tree: level-by-level build kernels and the two traversals (near/far with a small
fixed stack, and stackless kd-restart with push-down), side by side.

Node layout (the lecture's 8-byte node, two 32-bit words; the float and int arrays in the handle
are two views of the same memory):
  word0  inner: the split plane as float32 whose 2 low mantissa bits hold the axis (0, 1, 2)
         leaf:  (primitive count << 2) | 3
  word1  inner: index of the child below the plane; the child above is the next node
         leaf:  offset of the leaf's first primitive in ``prims``
The build quantises each split (low bits replaced by the axis) before it classifies triangles, so
the tree is exact for the plane it stores. ``prims`` index the triangles in Morton order;
``tri_ids`` maps a hit back to the scene's triangle index.
"""

import warp as wp

from .geometry import (
    INF,
    Hit,
    Ray,
    Triangles,
    empty_hit,
    make_ray,
    ray_box,
    ray_valid,
    test_prim,
    triangle_box_overlap,
)

# Fixed traversal stack: the near/far traversal pushes at most one node per tree level, so the
# builder caps the depth at this size.
STACK_SIZE = wp.constant(48)
LEAF_FLAG = wp.constant(3)
EMPTY_LEAF = wp.constant(3)  # word0 of a leaf with no primitives
# Nodes with at most this many references evaluate every bound event exactly (O(n^2), small n);
# larger nodes use binned events.
SMALL_NODE = wp.constant(12)
# Bound-event candidates are moved this far off the triangle (relative to the node extent), so the
# triangle that defines the plane lands on one side only instead of touching it.
EVENT_MARGIN = wp.constant(1.0e-5)
MAX_STEPS = wp.constant(1 << 20)


# ---------------------------------------------------------------- node accessors (one place)
@wp.func
def node_is_leaf(w0: int) -> bool:
    return (w0 & 3) == LEAF_FLAG


@wp.func
def node_axis(w0: int) -> int:
    return w0 & 3


@wp.func
def node_below_child(w1: int) -> int:
    # the child above the plane is node_below_child(w1) + 1
    return w1


@wp.func
def leaf_count(w0: int) -> int:
    return w0 >> 2


@wp.func
def leaf_offset(w1: int) -> int:
    return w1


@wp.func
def make_leaf_word0(count: int) -> int:
    return (count << 2) | LEAF_FLAG


@wp.func
def tag_split_word0(bits: int, axis: int) -> int:
    return (bits & ~3) | axis


@wp.struct
class KdTree:
    tris: Triangles
    words: wp.array(dtype=int)  # 2 words per node
    splits: wp.array(dtype=float)  # float view of ``words`` (word0 of inner nodes)
    prims: wp.array(dtype=int)  # leaf primitive lists (indices into tris, Morton order)
    tri_ids: wp.array(dtype=int)  # Morton-order index -> scene triangle index
    lo: wp.vec3  # root box
    hi: wp.vec3
    traversal: int  # 0 = near/far stack, 1 = kd-restart with push-down


# ---------------------------------------------------------------- build kernels
@wp.func
def box_area(e: wp.vec3) -> float:
    return e[0] * e[1] + e[1] * e[2] + e[2] * e[0]


@wp.kernel
def scene_bounds(verts: wp.array(dtype=wp.vec3), lo: wp.array(dtype=wp.vec3), hi: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    wp.atomic_min(lo, 0, verts[i])
    wp.atomic_max(hi, 0, verts[i])


@wp.func
def spread_bits(x: int) -> int:
    # 10 bits -> every third bit of 30
    x = x & 0x3FF
    x = (x | (x << 16)) & 0x30000FF
    x = (x | (x << 8)) & 0x300F00F
    x = (x | (x << 4)) & 0x30C30C3
    x = (x | (x << 2)) & 0x9249249
    return x


@wp.kernel
def morton_codes(verts: wp.array(dtype=wp.vec3), lo: wp.array(dtype=wp.vec3), hi: wp.array(dtype=wp.vec3),
                 codes: wp.array(dtype=int), ids: wp.array(dtype=int)):
    """30-bit Morton code of each centroid: triangles near in space end up near in memory."""
    i = wp.tid()
    c = (verts[3 * i] + verts[3 * i + 1] + verts[3 * i + 2]) / 3.0
    b = lo[0]
    e = hi[0] - b
    q = wp.vec3i(0, 0, 0)
    for k in range(3):
        if e[k] > 0.0:
            f = wp.clamp((c[k] - b[k]) / e[k] * 1024.0, 0.0, 1023.0)  # clamp in float (NaN-safe below)
            if f == f:
                q[k] = int(f)
    codes[i] = spread_bits(q[0]) | (spread_bits(q[1]) << 1) | (spread_bits(q[2]) << 2)
    ids[i] = i


@wp.kernel
def gather_tris(verts: wp.array(dtype=wp.vec3), ids: wp.array(dtype=int), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    j = ids[i]
    out[3 * i] = verts[3 * j]
    out[3 * i + 1] = verts[3 * j + 1]
    out[3 * i + 2] = verts[3 * j + 2]


@wp.kernel
def init_root(refs: wp.array(dtype=int), ref_node: wp.array(dtype=int)):
    j = wp.tid()
    refs[j] = j
    ref_node[j] = 0


@wp.func
def clipped_bounds(a: wp.vec3, b: wp.vec3, c: wp.vec3, blo: wp.vec3, bhi: wp.vec3):
    """Bounds of the triangle clipped to the box (Sutherland-Hodgman over the 6 planes; "perfect
    splits"), widened by a rounding slack so that they never under-cover the true part. A
    triangle that clips away entirely (kept by the overlap test's slack) gets its clamped box."""
    poly = wp.empty(shape=10, dtype=wp.vec3)
    tmp = wp.empty(shape=10, dtype=wp.vec3)
    poly[0] = a
    poly[1] = b
    poly[2] = c
    n = int(3)
    tl = wp.min(wp.min(a, b), c)
    th = wp.max(wp.max(a, b), c)
    for k in range(3):
        for side in range(2):
            plane = blo[k]
            sgn = float(1.0)
            if side == 1:
                plane = bhi[k]
                sgn = -1.0
            # planes the triangle's box does not cross cut nothing
            if (side == 0 and tl[k] >= plane) or (side == 1 and th[k] <= plane) or n == 0:
                continue
            m = int(0)
            for i in range(n):
                p = poly[i]
                q = poly[(i + 1) % n]
                dp = (p[k] - plane) * sgn
                dq = (q[k] - plane) * sgn
                if dp >= 0.0:
                    tmp[m] = p
                    m += 1
                if (dp >= 0.0) != (dq >= 0.0):
                    x = p + (q - p) * (dp / (dp - dq))
                    x[k] = plane
                    tmp[m] = x
                    m += 1
            for i in range(m):
                poly[i] = tmp[i]
            n = m
    if n > 0:
        tl = poly[0]
        th = poly[0]
        for i in range(1, n):
            tl = wp.min(tl, poly[i])
            th = wp.max(th, poly[i])
        mag = wp.max(wp.max(wp.abs(blo), wp.abs(bhi)), wp.max(wp.abs(tl), wp.abs(th)))
        slack = (bhi - blo) * 1.0e-6 + mag * 1.0e-6
        tl = tl - slack
        th = th + slack
    lo = wp.vec3(wp.clamp(tl[0], blo[0], bhi[0]), wp.clamp(tl[1], blo[1], bhi[1]), wp.clamp(tl[2], blo[2], bhi[2]))
    hi = wp.vec3(wp.clamp(th[0], blo[0], bhi[0]), wp.clamp(th[1], blo[1], bhi[1]), wp.clamp(th[2], blo[2], bhi[2]))
    return lo, hi


@wp.kernel
def ref_bounds(
    verts: wp.array(dtype=wp.vec3),
    refs: wp.array(dtype=int),
    ref_node: wp.array(dtype=int),
    nd_lo: wp.array(dtype=wp.vec3),
    nd_hi: wp.array(dtype=wp.vec3),
    ref_lo: wp.array(dtype=wp.vec3),
    ref_hi: wp.array(dtype=wp.vec3),
    tight_lo: wp.array(dtype=wp.vec3),
    tight_hi: wp.array(dtype=wp.vec3),
    clip: int,
):
    """Triangle bounds clipped to the node box, and the tight bounds of each node's references."""
    j = wp.tid()
    p = refs[j]
    i = ref_node[j]
    a = verts[3 * p]
    b = verts[3 * p + 1]
    c = verts[3 * p + 2]
    blo = nd_lo[i]
    bhi = nd_hi[i]
    tl = wp.min(wp.min(a, b), c)
    th = wp.max(wp.max(a, b), c)
    lo = tl
    hi = th
    inside = tl[0] >= blo[0] and tl[1] >= blo[1] and tl[2] >= blo[2]
    inside = inside and th[0] <= bhi[0] and th[1] <= bhi[1] and th[2] <= bhi[2]
    if clip != 0 and not inside:
        lo, hi = clipped_bounds(a, b, c, blo, bhi)
    else:
        # clamp (not intersect): a triangle kept by the overlap test's slack still gets a valid box
        lo = wp.vec3(wp.clamp(tl[0], blo[0], bhi[0]), wp.clamp(tl[1], blo[1], bhi[1]), wp.clamp(tl[2], blo[2], bhi[2]))
        hi = wp.vec3(wp.clamp(th[0], blo[0], bhi[0]), wp.clamp(th[1], blo[1], bhi[1]), wp.clamp(th[2], blo[2], bhi[2]))
    ref_lo[j] = lo
    ref_hi[j] = hi
    wp.atomic_min(tight_lo, i, lo)
    wp.atomic_max(tight_hi, i, hi)


@wp.kernel
def bin_flags(nd_count: wp.array(dtype=int), need: wp.array(dtype=int)):
    i = wp.tid()
    need[i] = 0
    if nd_count[i] > SMALL_NODE:
        need[i] = 1


@wp.func
def bin_of(x: float, lo: float, ext: float, nb: int) -> int:
    f = (x - lo) / ext * float(nb)
    f = wp.clamp(f, 0.0, float(nb - 1))  # clamp in float: never cast inf to int
    return int(f)


@wp.kernel
def bin_events(
    ref_node: wp.array(dtype=int),
    ref_lo: wp.array(dtype=wp.vec3),
    ref_hi: wp.array(dtype=wp.vec3),
    nd_lo: wp.array(dtype=wp.vec3),
    nd_hi: wp.array(dtype=wp.vec3),
    nd_count: wp.array(dtype=int),
    bin_slot: wp.array(dtype=int),
    nb: int,
    bins: wp.array(dtype=int),
):
    """Per node x axis x bin counts of min events (slot 0) and max events (slot 1)."""
    j = wp.tid()
    i = ref_node[j]
    if nd_count[i] <= SMALL_NODE:
        return
    base = bin_slot[i] * 6 * nb
    lo = nd_lo[i]
    ext = nd_hi[i] - lo
    for k in range(3):
        if ext[k] > 0.0:
            bmin = bin_of(ref_lo[j][k], lo[k], ext[k], nb)
            bmax = bin_of(ref_hi[j][k], lo[k], ext[k], nb)
            wp.atomic_add(bins, base + (k * nb + bmin) * 2, 1)
            wp.atomic_add(bins, base + (k * nb + bmax) * 2 + 1, 1)


@wp.func
def event_margin(ext: float, lo: float, hi: float) -> float:
    # larger than the split's quantisation (<= 3 ulp of |plane|), so it cannot undo the margin
    mag = wp.max(wp.abs(lo), wp.abs(hi))
    return wp.max(EVENT_MARGIN * ext, mag * 1.0e-6)


@wp.func
def sah_cost(ext: wp.vec3, k: int, left: float, inv_area: float, nl: int, nr: int, c_isect: float, empty_bonus: float,
             c_leaf: float):
    """1 (this inner node) + each child's hit probability x (leaf visit + its triangle tests)."""
    el = ext
    el[k] = left
    er = ext
    er[k] = ext[k] - left
    pl = box_area(el) * inv_area
    pr = box_area(er) * inv_area
    cost = 1.0 + pl * (c_leaf + c_isect * float(nl)) + pr * (c_leaf + c_isect * float(nr))
    if nl == 0 or nr == 0:
        cost = cost * (1.0 - empty_bonus)
    return cost


@wp.kernel
def choose_split(
    nd_lo: wp.array(dtype=wp.vec3),
    nd_hi: wp.array(dtype=wp.vec3),
    nd_start: wp.array(dtype=int),
    nd_count: wp.array(dtype=int),
    tight_lo: wp.array(dtype=wp.vec3),
    tight_hi: wp.array(dtype=wp.vec3),
    bin_slot: wp.array(dtype=int),
    bins: wp.array(dtype=int),
    ref_lo: wp.array(dtype=wp.vec3),
    ref_hi: wp.array(dtype=wp.vec3),
    nb: int,
    depth: int,
    max_depth: int,
    force_leaf: int,
    c_isect: float,
    c_leaf: float,
    empty_bonus: float,
    empty_cut: float,
    min_volume: float,
    vol_eps: float,
    min_width: float,
    axis_out: wp.array(dtype=int),
    words_f: wp.array(dtype=float),
):
    """Leaf or split: empty-space cut first, else the best SAH candidate; either only if it beats the
    leaf cost (the cut-off too: no thin empty slabs split off around a few triangles).
    No child is thinner than min_width: a slab that a ray crosses in less than a rounding step of t
    would be skipped by kd-restart (the plane's t equals t_near)."""
    i = wp.tid()
    axis_out[i] = -1
    words_f[2 * i] = 0.0
    c = nd_count[i]
    if c == 0 or force_leaf != 0 or depth >= max_depth:
        return
    lo = nd_lo[i]
    hi = nd_hi[i]
    ext = hi - lo
    vol = wp.max(ext[0], vol_eps) * wp.max(ext[1], vol_eps) * wp.max(ext[2], vol_eps)
    if vol <= min_volume:
        return  # small-volume stop
    # empty-space cut-off: split off the largest empty slab if it is at least empty_cut of the extent
    tl = tight_lo[i]
    th = tight_hi[i]
    best_axis = int(-1)
    best_split = float(0.0)
    best_frac = empty_cut
    for k in range(3):
        if ext[k] > 0.0:
            margin = event_margin(ext[k], lo[k], hi[k])
            fl = (tl[k] - lo[k]) / ext[k]
            s = tl[k] - margin
            if fl >= best_frac and s > lo[k] + min_width and s < hi[k] - min_width:
                best_frac = fl
                best_axis = k
                best_split = s
            fr = (hi[k] - th[k]) / ext[k]
            s = th[k] + margin
            if fr >= best_frac and s > lo[k] + min_width and s < hi[k] - min_width:
                best_frac = fr
                best_axis = k
                best_split = s
    area = box_area(ext)
    if not (area > 0.0):
        return
    inv_area = 1.0 / area
    best_cost = c_leaf + c_isect * float(c)  # leaf cost
    if best_axis >= 0:
        # the cut-off must still beat the leaf (no thin empty slabs around a few triangles)
        nl_cut = c
        if best_split < tl[best_axis]:
            nl_cut = 0  # the empty slab is below the plane
        cut = sah_cost(ext, best_axis, best_split - lo[best_axis], inv_area, nl_cut, c - nl_cut, c_isect, 0.0, c_leaf)
        if cut < best_cost:
            axis_out[i] = best_axis
            words_f[2 * i] = best_split
            return
        best_axis = -1
    if c > SMALL_NODE:
        base = bin_slot[i] * 6 * nb
        for k in range(3):
            if ext[k] > 0.0:
                nl = int(0)
                below_max = int(0)
                for j in range(1, nb):
                    nl += bins[base + (k * nb + j - 1) * 2]
                    below_max += bins[base + (k * nb + j - 1) * 2 + 1]
                    left = ext[k] * float(j) / float(nb)
                    cost = sah_cost(ext, k, left, inv_area, nl, c - below_max, c_isect, empty_bonus, c_leaf)
                    if cost < best_cost and left > min_width and ext[k] - left > min_width:
                        best_cost = cost
                        best_axis = k
                        best_split = lo[k] + left
    else:
        start = nd_start[i]
        for k in range(3):
            if ext[k] > 0.0:
                margin = event_margin(ext[k], lo[k], hi[k])
                for e in range(2 * c):
                    r = start + e // 2
                    s = ref_lo[r][k] - margin
                    if e % 2 == 1:
                        s = ref_hi[r][k] + margin
                    if s > lo[k] + min_width and s < hi[k] - min_width:
                        nl = int(0)
                        nr = int(0)
                        for q in range(start, start + c):
                            if ref_lo[q][k] <= s:
                                nl += 1
                            if ref_hi[q][k] >= s:
                                nr += 1
                        cost = sah_cost(ext, k, s - lo[k], inv_area, nl, nr, c_isect, empty_bonus, c_leaf)
                        if cost < best_cost:
                            best_cost = cost
                            best_axis = k
                            best_split = s
    if best_axis >= 0:
        axis_out[i] = best_axis
        words_f[2 * i] = best_split


@wp.kernel
def tag_axis(axis: wp.array(dtype=int), words_i: wp.array(dtype=int)):
    """Quantise each split: its two low mantissa bits become the axis (separate launch from the
    float write, so the int and float views never alias inside one kernel)."""
    i = wp.tid()
    a = axis[i]
    if a >= 0:
        words_i[2 * i] = tag_split_word0(words_i[2 * i], a)


@wp.kernel
def classify(
    verts: wp.array(dtype=wp.vec3),
    refs: wp.array(dtype=int),
    ref_node: wp.array(dtype=int),
    ref_lo: wp.array(dtype=wp.vec3),
    ref_hi: wp.array(dtype=wp.vec3),
    nd_lo: wp.array(dtype=wp.vec3),
    nd_hi: wp.array(dtype=wp.vec3),
    axis: wp.array(dtype=int),
    words_f: wp.array(dtype=float),
    flag_l: wp.array(dtype=int),
    flag_r: wp.array(dtype=int),
    cnt_l: wp.array(dtype=int),
    cnt_r: wp.array(dtype=int),
):
    """Side flags of each reference. Touching the plane counts for both sides; a triangle whose
    box straddles the plane is tested against each child box exactly."""
    j = wp.tid()
    i = ref_node[j]
    a = axis[i]
    flag_l[j] = 0
    flag_r[j] = 0
    if a < 0:
        return
    s = words_f[2 * i]
    l = ref_lo[j][a]
    h = ref_hi[j][a]
    gl = l <= s
    gr = h >= s
    if l < s and h > s:
        p = refs[j]
        v0 = verts[3 * p]
        v1 = verts[3 * p + 1]
        v2 = verts[3 * p + 2]
        blo = nd_lo[i]
        bhi = nd_hi[i]
        mhi = bhi
        mhi[a] = s
        mlo = blo
        mlo[a] = s
        gl = triangle_box_overlap(v0, v1, v2, blo, mhi)
        gr = triangle_box_overlap(v0, v1, v2, mlo, bhi)
        if not gl and not gr:  # cannot happen in exact arithmetic; never drop a reference
            gl = True
            gr = True
    if gl:
        flag_l[j] = 1
        wp.atomic_add(cnt_l, i, 1)
    if gr:
        flag_r[j] = 1
        wp.atomic_add(cnt_r, i, 1)


@wp.kernel
def node_alloc(
    axis: wp.array(dtype=int),
    nd_count: wp.array(dtype=int),
    cnt_l: wp.array(dtype=int),
    cnt_r: wp.array(dtype=int),
    child_refs: wp.array(dtype=int),
    leaf_refs: wp.array(dtype=int),
    child_nodes: wp.array(dtype=int),
):
    i = wp.tid()
    if axis[i] < 0:
        child_refs[i] = 0
        leaf_refs[i] = nd_count[i]
        child_nodes[i] = 0
    else:
        child_refs[i] = cnt_l[i] + cnt_r[i]
        leaf_refs[i] = 0
        child_nodes[i] = 2


@wp.kernel
def emit_nodes(
    axis: wp.array(dtype=int),
    nd_lo: wp.array(dtype=wp.vec3),
    nd_hi: wp.array(dtype=wp.vec3),
    nd_count: wp.array(dtype=int),
    cnt_l: wp.array(dtype=int),
    cnt_r: wp.array(dtype=int),
    ref_off: wp.array(dtype=int),
    leaf_off: wp.array(dtype=int),
    child_off: wp.array(dtype=int),
    leaf_base: int,
    next_base: int,
    words_i: wp.array(dtype=int),
    words_f: wp.array(dtype=float),
    next_lo: wp.array(dtype=wp.vec3),
    next_hi: wp.array(dtype=wp.vec3),
    next_start: wp.array(dtype=int),
    next_count: wp.array(dtype=int),
):
    """Final node words of this level and the records of the next level's nodes."""
    i = wp.tid()
    a = axis[i]
    if a < 0:
        words_i[2 * i] = make_leaf_word0(nd_count[i])
        words_i[2 * i + 1] = leaf_base + leaf_off[i]
        return
    k = child_off[i]
    words_i[2 * i + 1] = next_base + k
    s = words_f[2 * i]
    lo = nd_lo[i]
    hi = nd_hi[i]
    mhi = hi
    mhi[a] = s
    mlo = lo
    mlo[a] = s
    next_lo[k] = lo
    next_hi[k] = mhi
    next_start[k] = ref_off[i]
    next_count[k] = cnt_l[i]
    next_lo[k + 1] = mlo
    next_hi[k + 1] = hi
    next_start[k + 1] = ref_off[i] + cnt_l[i]
    next_count[k + 1] = cnt_r[i]


@wp.kernel
def emit_refs(
    refs: wp.array(dtype=int),
    ref_node: wp.array(dtype=int),
    axis: wp.array(dtype=int),
    nd_start: wp.array(dtype=int),
    flag_l: wp.array(dtype=int),
    flag_r: wp.array(dtype=int),
    scan_l: wp.array(dtype=int),
    scan_r: wp.array(dtype=int),
    cnt_l: wp.array(dtype=int),
    ref_off: wp.array(dtype=int),
    leaf_off: wp.array(dtype=int),
    child_off: wp.array(dtype=int),
    leaf_prims: wp.array(dtype=int),
    next_refs: wp.array(dtype=int),
    next_node: wp.array(dtype=int),
):
    """Stable scatter: leaf references to the leaf lists, the others to the children's ranges."""
    j = wp.tid()
    i = ref_node[j]
    p = refs[j]
    st = nd_start[i]
    if axis[i] < 0:
        leaf_prims[leaf_off[i] + j - st] = p
        return
    base = ref_off[i]
    if flag_l[j] != 0:
        k = base + scan_l[j] - scan_l[st]
        next_refs[k] = p
        next_node[k] = child_off[i]
    if flag_r[j] != 0:
        k = base + cnt_l[i] + scan_r[j] - scan_r[st]
        next_refs[k] = p
        next_node[k] = child_off[i] + 1


@wp.kernel
def subtree_sizes(words: wp.array(dtype=int), base: int, size: wp.array(dtype=int)):
    """Bottom-up, one level at a time: nodes in the subtree of each node."""
    n = base + wp.tid()
    w0 = words[2 * n]
    if node_is_leaf(w0):
        size[n] = 1
    else:
        c = node_below_child(words[2 * n + 1])
        size[n] = 1 + size[c] + size[c + 1]


@wp.kernel
def dfs_positions(words: wp.array(dtype=int), base: int, size: wp.array(dtype=int),
                  pos: wp.array(dtype=int), pair: wp.array(dtype=int)):
    """Top-down: depth-first order of sibling pairs. A node's children go to pair[n], pair[n] + 1;
    the below child's subtree follows them, then the above child's."""
    n = base + wp.tid()
    w0 = words[2 * n]
    if node_is_leaf(w0):
        return
    c = node_below_child(words[2 * n + 1])
    q = pair[n]
    pos[c] = q
    pos[c + 1] = q + 1
    pair[c] = q + 2
    pair[c + 1] = q + 1 + size[c]


@wp.kernel
def permute_nodes(words: wp.array(dtype=int), pos: wp.array(dtype=int), pair: wp.array(dtype=int),
                  out: wp.array(dtype=int)):
    n = wp.tid()
    w0 = words[2 * n]
    p = pos[n]
    out[2 * p] = w0
    if node_is_leaf(w0):
        out[2 * p + 1] = words[2 * n + 1]
    else:
        out[2 * p + 1] = pair[n]


@wp.kernel
def leaf_sizes(words: wp.array(dtype=int), size: wp.array(dtype=int)):
    n = wp.tid()
    w0 = words[2 * n]
    size[n] = 0
    if node_is_leaf(w0):
        size[n] = leaf_count(w0)


@wp.kernel
def reorder_prims(words: wp.array(dtype=int), off: wp.array(dtype=int), prims: wp.array(dtype=int),
                  out_prims: wp.array(dtype=int)):
    """Leaf lists in node (depth-first) order: neighbouring leaves read neighbouring lists."""
    n = wp.tid()
    w0 = words[2 * n]
    if not node_is_leaf(w0):
        return
    src = leaf_offset(words[2 * n + 1])
    dst = off[n]
    for q in range(leaf_count(w0)):
        out_prims[dst + q] = prims[src + q]
    words[2 * n + 1] = dst


# ---------------------------------------------------------------- traversal
@wp.func
def test_leaf(h: KdTree, ray: Ray, w0: int, w1: int, tmin: float, best: Hit, any_hit: int) -> Hit:
    out = best
    n = leaf_count(w0)
    off = leaf_offset(w1)
    for q in range(n):
        out = test_prim(h.tris, ray, h.prims[off + q], tmin, out)
        if any_hit != 0 and out.prim >= 0:
            break
    return out


@wp.func
def below_first(ray: Ray, axis: int, split: float) -> bool:
    """Does the ray start on the side below the plane? On the plane, the sign of inv_d decides
    (-0.0 maps to +BIG_INV: the ray counts as moving up)."""
    o = ray.o[axis]
    return o < split or (o == split and ray.inv_d[axis] < 0.0)


@wp.func
def kdtree_stack(h: KdTree, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Near/far traversal with a fixed stack (pbrt). A hit found in a leaf ends the search once it
    lies inside that leaf's interval (t <= t_far); a hit beyond is kept but the search goes on.
    Arrays and the ray's origin / reciprocal are hoisted out of the loop (one copy per ray). An empty
    leaf on either side of a crossed plane is skipped instead of visited (or pushed and popped)."""
    best = empty_hit()
    if not ray_valid(ray):
        return best
    r = ray_box(ray, h.lo, h.hi, tmin, tmax)
    tn = r[0]
    tf = r[1]
    if not (tn <= tf):
        return best
    best.t = tmax
    words = h.words
    splits = h.splits
    prims = h.prims
    o = ray.o
    inv = ray.inv_d
    st_node = wp.empty(shape=STACK_SIZE, dtype=int)
    st_tn = wp.empty(shape=STACK_SIZE, dtype=float)
    st_tf = wp.empty(shape=STACK_SIZE, dtype=float)
    sp = int(0)
    node = int(0)
    cost = int(0)
    steps = int(0)
    while steps < MAX_STEPS:
        steps += 1
        cost += 1
        w0 = words[2 * node]
        if not node_is_leaf(w0):
            a = node_axis(w0)
            s = splits[2 * node]
            oa = o[a]
            ia = inv[a]
            ts = (s - oa) * ia
            # below_first, inlined: on the plane, the sign of inv_d decides
            first = node_below_child(words[2 * node + 1])
            second = first + 1
            if not (oa < s or (oa == s and ia < 0.0)):
                second = first
                first = first + 1
            if ts > tf or ts <= 0.0:
                node = first
            elif ts < tn:
                node = second
            elif words[2 * first] == EMPTY_LEAF:
                node = second  # visiting the empty near leaf and popping would give the same
                tn = ts
            elif words[2 * second] != EMPTY_LEAF:
                st_node[sp] = second
                st_tn[sp] = ts
                st_tf[sp] = tf
                sp += 1
                node = first
                tf = ts
            else:
                node = first  # an empty far leaf is never pushed
                tf = ts
            continue
        n = leaf_count(w0)
        off = leaf_offset(words[2 * node + 1])
        for q in range(n):
            best = test_prim(h.tris, ray, prims[off + q], tmin, best)
            if any_hit != 0 and best.prim >= 0:
                break
        if best.prim >= 0 and (any_hit != 0 or best.t <= tf):
            break
        # pop the next interval; entries are ordered, so one beyond the hit ends the search
        if sp == 0:
            break
        sp -= 1
        node = st_node[sp]
        tn = st_tn[sp]
        tf = st_tf[sp]
        if best.prim >= 0 and best.t < tn:
            break
    best.cost = best.cost + cost
    if best.prim < 0:
        best.t = INF
    else:
        best.prim = h.tri_ids[best.prim]
    return best


@wp.func
def kdtree_restart(h: KdTree, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Stackless kd-restart with push-down (Foley & Sugerman 2005, Horn et al. 2007): after a leaf
    the search restarts at t_far from the deepest node whose interval held the whole remaining
    segment. Leaf intervals grow strictly (a plane at t <= t_near sends the ray to the far side),
    so the loop always advances."""
    best = empty_hit()
    if not ray_valid(ray):
        return best
    r = ray_box(ray, h.lo, h.hi, tmin, tmax)
    tn = r[0]
    t_end = r[1]
    if not (tn <= t_end):
        return best
    best.t = tmax
    restart = int(0)
    cost = int(0)
    steps = int(0)
    while steps < MAX_STEPS:
        node = restart
        tf = t_end
        push_down = bool(True)
        # descend to the leaf that holds t_near
        while steps < MAX_STEPS:
            steps += 1
            cost += 1
            w0 = h.words[2 * node]
            w1 = h.words[2 * node + 1]
            if node_is_leaf(w0):
                break
            a = node_axis(w0)
            s = h.splits[2 * node]
            ts = (s - ray.o[a]) * ray.inv_d[a]
            first = node_below_child(w1)
            second = first + 1
            if not below_first(ray, a, s):
                first = second
                second = first - 1
            if ts > tf or ts <= 0.0:
                node = first
            elif ts <= tn:
                node = second
            else:
                node = first
                tf = ts
                push_down = False
            if push_down:
                restart = node
        w0 = h.words[2 * node]
        w1 = h.words[2 * node + 1]
        if not node_is_leaf(w0):
            break  # step cap reached mid-descent
        best = test_leaf(h, ray, w0, w1, tmin, best, any_hit)
        if best.prim >= 0 and (any_hit != 0 or best.t <= tf):
            break
        if tf >= t_end:
            break
        tn = tf
        if best.prim >= 0 and best.t < tn:
            break
    best.cost = best.cost + cost
    if best.prim < 0:
        best.t = INF
    else:
        best.prim = h.tri_ids[best.prim]
    return best


@wp.func
def kdtree_query(h: KdTree, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float, any_hit: int) -> Hit:
    ray = make_ray(o, d)
    if h.traversal == 0:
        return kdtree_stack(h, ray, tmin, tmax, any_hit)
    return kdtree_restart(h, ray, tmin, tmax, any_hit)


@wp.func
def kdtree_closest_hit(h: KdTree, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return kdtree_query(h, o, d, tmin, tmax, 0)


@wp.func
def kdtree_any_hit(h: KdTree, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    return kdtree_query(h, o, d, tmin, tmax, 1)
