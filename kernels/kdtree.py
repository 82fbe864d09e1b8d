"""SAH kd-tree: level-by-level build kernels and the two traversals (near/far with a small
fixed stack, and stackless kd-restart with push-down), side by side.

Node layout (the lecture's 8-byte node, two 32-bit words; the float and int arrays in the handle
are two views of the same memory):
  word0  inner: the split plane as float32 whose 2 low mantissa bits hold the axis (0, 1, 2)
         leaf:  (primitive count << 2) | 3
  word1  inner: index of the child below the plane; the child above is the next node
         leaf:  offset of the leaf's first primitive in ``prims``
The build quantises each split (low bits replaced by the axis) before it classifies triangles, so
the tree is exact for the plane it stores (a split at 0 becomes a denormal, 1.4e-45 on y; the
traversal never relies on the sign of a rounded or underflowed plane distance). ``prims`` index
the triangles in Morton order; ``tri_ids`` maps a hit back to the scene's triangle index.

Traversal is conservative with respect to rounding ("fat planes"): each split plane is widened by a
per-ray spatial pad ``delta = PAD_REL * (max |scene coordinate| + max |origin|)`` that bounds the
rounding of the plane distance ``(s - o) * inv_d``, of the interval arithmetic, and the float32
triangle test's own perturbation of the vertices relative to the origin. The child the ray comes
from (by the sign of its direction) gets ``[t_near, ts + pad]``, the other ``[ts - pad, t_far]``
with ``pad = delta * |inv_d|``; both are visited where they overlap. So a ray lying in a plane, an
origin on a plane (also at a denormal split 0), a hit one ulp before ``tmax`` and a small object
seen from very far all reach every leaf whose triangles the triangle test can hit; a hit is final
only when it lies before the start of every pending interval. Near and far are still decided by the
origin's side, never by the sign of a rounded ``ts``. Reciprocals are capped (plane_recips) so that
``ts`` and the pad stay finite in scenes of magnitude up to ~1e31.
"""

import warp as wp

from .geometry import (
    BIG_INV,
    INF,
    Hit,
    Ray,
    Triangles,
    empty_hit,
    ray_box,
    ray_queries,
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
# A safety cap only: the stack traversal visits a node at most once, restart at most (leaves x depth)
# nodes; a small object seen from very far (every fat plane overlapping) may visit the whole tree.
MAX_STEPS = wp.constant(1 << 28)
# Spatial pad of the split planes in traversal, relative to max |scene coordinate| + max |origin|
# (2^-19 = 32 float32 half-ulps): it covers the rounding of (s - o) * inv_d (3 u), of t +- pad (2 u),
# the root box entry (3 u) and the watertight test's vertex perturbation (a = v - o and the shear:
# about 6 u of max |v - o|), with a margin of 2. For origins inside the scene that is ~4e-6 of its
# magnitude (rarely one extra node); from very far it grows with the distance, as the float32 triangle
# test's own uncertainty does (u = 2^-24).
PAD_REL = wp.constant(1.0 / 524288.0)
PAD_ABS = wp.constant(1.0e-30)
RECIP_CAP_DELTA = wp.constant(2.0**81)  # |inv_d| <= 2^81 / delta in traversal, see plane_recips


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
    mag: float  # max |coordinate| of the root box (scale of the traversal pad)
    traversal: int  # 0 = near/far stack, 1 = kd-restart (restart trail) with push-down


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
def clamp_box(lo: wp.vec3, hi: wp.vec3, blo: wp.vec3, bhi: wp.vec3):
    """Box lo..hi with each corner clamped into blo..bhi, per axis."""
    return wp.min(wp.max(lo, blo), bhi), wp.min(wp.max(hi, blo), bhi)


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
    return clamp_box(tl, th, blo, bhi)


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
    have_prev: int,
):
    """Triangle bounds clipped to the node box, and the tight bounds of each node's references. With
    have_prev, ref_lo/ref_hi hold on entry the box this reference had in the parent (emit_refs): when
    that box lies inside this node's box, so does the triangle's part in the parent, so the clipped
    part is the same and the box is kept (no re-clipping; it is at most the parent's slack wider)."""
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
        kept = bool(False)
        if have_prev != 0:
            pl = ref_lo[j]
            ph = ref_hi[j]
            kept = pl[0] >= blo[0] and pl[1] >= blo[1] and pl[2] >= blo[2]
            kept = kept and ph[0] <= bhi[0] and ph[1] <= bhi[1] and ph[2] <= bhi[2]
            lo = pl
            hi = ph
        if not kept:
            lo, hi = clipped_bounds(a, b, c, blo, bhi)
    else:
        # clamp (not intersect): a triangle kept by the overlap test's slack still gets a valid box
        lo, hi = clamp_box(tl, th, blo, bhi)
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
             c_leaf: float, scale: float):
    """1 (this inner node) + each child's hit probability x (leaf visit + its triangle tests).
    Areas are taken of the extents times scale (a power of two: exact) so that they neither
    overflow nor underflow for scenes of magnitude 1e20 or 1e-20; inv_area is of the scaled extent."""
    el = ext * scale
    el[k] = left * scale
    er = ext * scale
    er[k] = (ext[k] - left) * scale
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
    scale: float,
    axis_out: wp.array(dtype=int),
    words_f: wp.array(dtype=float),
):
    """Leaf or split: empty-space cut first, else the best SAH candidate; either only if it beats the
    leaf cost (the cut-off too: no thin empty slabs split off around a few triangles).
    No child is thinner than min_width (a heuristic: a slab thinner than the traversal's rounding
    pad is always visited with its neighbour, so it would only add a node to every path)."""
    i = wp.tid()
    axis_out[i] = -1
    words_f[2 * i] = 0.0
    c = nd_count[i]
    if c == 0 or force_leaf != 0 or depth >= max_depth:
        return
    lo = nd_lo[i]
    hi = nd_hi[i]
    ext = hi - lo
    # min_volume and vol_eps come scaled (exact powers of two), as do the extents here
    es = ext * scale
    vol = wp.max(es[0], vol_eps) * wp.max(es[1], vol_eps) * wp.max(es[2], vol_eps)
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
    area = box_area(es)
    if not (area > 0.0):
        return
    inv_area = 1.0 / area
    best_cost = c_leaf + c_isect * float(c)  # leaf cost
    if best_axis >= 0:
        # the cut-off must still beat the leaf (no thin empty slabs around a few triangles)
        nl_cut = c
        if best_split < tl[best_axis]:
            nl_cut = 0  # the empty slab is below the plane
        cut = sah_cost(ext, best_axis, best_split - lo[best_axis], inv_area, nl_cut, c - nl_cut, c_isect, 0.0, c_leaf,
                       scale)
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
                    cost = sah_cost(ext, k, left, inv_area, nl, c - below_max, c_isect, empty_bonus, c_leaf, scale)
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
                        cost = sah_cost(ext, k, s - lo[k], inv_area, nl, nr, c_isect, empty_bonus, c_leaf, scale)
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
    ref_lo: wp.array(dtype=wp.vec3),
    ref_hi: wp.array(dtype=wp.vec3),
    next_lo: wp.array(dtype=wp.vec3),
    next_hi: wp.array(dtype=wp.vec3),
):
    """Stable scatter: leaf references to the leaf lists, the others to the children's ranges (with
    their box in this node, which ref_bounds may keep in the child)."""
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
        next_lo[k] = ref_lo[j]
        next_hi[k] = ref_hi[j]
    if flag_r[j] != 0:
        k = base + cnt_l[i] + scan_r[j] - scan_r[st]
        next_refs[k] = p
        next_node[k] = child_off[i] + 1
        next_lo[k] = ref_lo[j]
        next_hi[k] = ref_hi[j]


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
@wp.func(inline=True)
def test_leaf(h: KdTree, ray: Ray, w0: int, w1: int, tmin: float, tn: float, best: Hit, any_hit: int):
    """(best hit, grazing): the leaf's triangles tested; grazing: a new best hit before tn, the
    start of the leaf's interval (see kdtree_stack: from then on no interval is cut by t)."""
    out = best
    n = leaf_count(w0)
    off = leaf_offset(w1)
    for q in range(n):
        out = test_prim(h.tris, ray, h.prims[off + q], tmin, out)
        if any_hit != 0 and out.prim >= 0:
            break
    return out, out.t < best.t and out.t < tn


@wp.func(inline=True)
def split_step(words: wp.array(dtype=int), splits: wp.array(dtype=float), node: int, o: wp.vec3, inv: wp.vec3,
               pad: wp.vec3):
    """Inner node's fat split plane for the ray: (hi1, lo2, ia, near, far, below). hi1: end of the
    interval of the child the origin lies in (near), lo2: start of the other's (far); ia: the
    reciprocal along the split axis; below: the origin is below the plane (on it: ia < 0)."""
    w0 = words[2 * node]
    a = node_axis(w0)
    s = splits[2 * node]
    oa = o[a]
    ia = inv[a]
    ts = (s - oa) * ia
    pa = pad[a]
    near = node_below_child(words[2 * node + 1])
    far = near + 1
    below = oa < s or (oa == s and ia < 0.0)
    if not below:
        near = far
        far = near - 1
    return ts + pa, ts - pa, ia, near, far, below


@wp.func
def close_walk(best: Hit, steps: int, capped: int, tri_ids: wp.array(dtype=int)) -> Hit:
    """A kd-tree / BIH walk's answer: its steps added to the cost, capped also when MAX_STEPS was
    reached (never expected), the hit's triangle in the input numbering; a miss has t = inf."""
    out = best
    out.capped = wp.where(steps >= MAX_STEPS, 1, capped)
    out.cost = best.cost + steps
    if out.prim < 0:
        out.t = INF
    else:
        out.prim = tri_ids[out.prim]
    return out


@wp.func
def plane_pad(mag: float, ray: Ray) -> float:
    """Spatial pad of every split plane (and of the root box) for this ray, see PAD_REL; mag: the
    root box's largest coordinate magnitude. Shared with the BIH's clip planes."""
    m = wp.max(wp.max(wp.abs(ray.o[0]), wp.abs(ray.o[1])), wp.abs(ray.o[2]))
    return PAD_REL * (mag + m) + PAD_ABS


@wp.func
def padded_interval(lo: wp.vec3, hi: wp.vec3, ray: Ray, delta: float, tmin: float, tmax: float):
    """Ray interval in the box widened by delta (the slab test's rounding and the triangle test's
    perturbation near the box faces)."""
    dv = wp.vec3(delta, delta, delta)
    return ray_box(ray, lo - dv, hi + dv, tmin, tmax)


@wp.func
def plane_recips(ray: Ray, delta: float):
    """(inv, pad): the reciprocals the traversal uses and delta in units of t per axis. A zero
    component has the finite reciprocal BIG_INV (1e30), so a ray within delta of a plane parallel to
    it gets [t_near, t_far] in both children, one farther away only its own side. The magnitude is
    capped at 2^81 / delta (components below (|scene| + |o|) * 2^-100 of max |d| then count as
    parallel: over the whole interval such a ray moves far less than delta): (s - o) * inv and delta * inv stay finite
    (else inf - inf = NaN sent every ray in huge scenes into both children). Precondition: max |d|
    in [1, 2) (kdtree_query scales)."""
    cap = BIG_INV
    if delta * BIG_INV > RECIP_CAP_DELTA:
        # at least 2^24: a capped component must stay negligible (it moves <= 2 (|scene| + |o|) / cap
        # over the interval, delta is 2^-19 of that); past |scene| ~ 1e31 float32 overflows anyway
        cap = wp.max(RECIP_CAP_DELTA / delta, 16777216.0)
    inv = ray.inv_d
    pad = wp.vec3(0.0, 0.0, 0.0)
    for k in range(3):
        a = wp.abs(inv[k])
        if a > cap:
            a = cap
            inv[k] = wp.where(inv[k] < 0.0, -cap, cap)
        pad[k] = delta * a
    return inv, pad


@wp.func
def open_walk(lo: wp.vec3, hi: wp.vec3, mag: float, ray: Ray, tmin: float, tmax: float):
    """Start of a fat-plane walk (kd-tree, BIH) over the root box lo..hi: (best, tn, tf, inv, pad), the
    walk's best hit before any (a miss, its t the bound tmax once the walk is open), the box's padded
    interval (empty, not tn <= tf, for an invalid ray or a miss) and plane_recips' reciprocals and
    per-axis pads."""
    best = empty_hit()
    tn = float(INF)
    tf = float(-INF)
    inv = ray.inv_d
    pad = wp.vec3(0.0, 0.0, 0.0)
    if ray_valid(ray):
        delta = plane_pad(mag, ray)
        r = padded_interval(lo, hi, ray, delta, tmin, tmax)
        if r[0] <= r[1]:
            tn = r[0]
            tf = r[1]
            inv, pad = plane_recips(ray, delta)
            best.t = tmax
    return best, tn, tf, inv, pad


@wp.func
def kdtree_stack(h: KdTree, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Near/far traversal with a fixed stack (pbrt) over fat planes (see the module docstring).
    The child the ray comes from gets [t_near, ts + pad], the other [ts - pad, t_far]; an empty
    interval is skipped, so is an empty leaf. Near (the origin's side; on the plane the sign of
    inv_d decides, -0.0 maps to +BIG_INV) is tested first: for coherent origins that branch is
    predictable (deciding by the direction's sign alone measured ~30% slower on the room's primary
    rays), and the two-children case is written out for each order (a shared block behind a flag
    measured ~10% slower: Warp merges every variable a branch assigns). Entries are pushed with t_near no later than the entry below them (the stack stays
    ordered although fat intervals overlap), so after a leaf the search ends once the best hit lies
    before the top entry's t_near. A new best hit that lies before the leaf it was found in can only
    be a grazing one whose plane-equation t is away from its triangle (the float32 inside test passed
    a ray just beside it); a triangle in a later leaf may then report a smaller t as well, so from
    then on every remaining interval is visited (the result is brute force's). Arrays and the ray's
    origin / reciprocal are hoisted out of the loop (one copy per ray). NaN in a pad comparison
    (only inf - inf) visits both children."""
    best, tn, tf, inv, pad = open_walk(h.lo, h.hi, h.mag, ray, tmin, tmax)
    if not (tn <= tf):
        return best
    words = h.words
    splits = h.splits
    o = ray.o
    st_node = wp.empty(shape=STACK_SIZE, dtype=int)
    st_tn = wp.empty(shape=STACK_SIZE, dtype=float)
    st_tf = wp.empty(shape=STACK_SIZE, dtype=float)
    sp = int(0)
    node = int(0)
    steps = int(0)  # nodes visited (the cost)
    exhaustive = bool(False)
    while steps < MAX_STEPS:
        steps += 1
        w0 = words[2 * node]
        if not node_is_leaf(w0):
            hi1, lo2, ia, near, far, below = split_step(words, splits, node, o, inv, pad)
            if below == (ia > 0.0):  # towards the far side: near, then far
                if lo2 > tf:
                    node = near
                elif hi1 < tn:
                    node = far
                else:
                    t2 = tn
                    if lo2 > tn:
                        t2 = lo2
                    t1 = tf
                    if hi1 < tf:
                        t1 = hi1
                    if words[2 * near] == EMPTY_LEAF:
                        node = far  # visiting the empty leaf and popping would give the same
                        tn = t2
                    elif words[2 * far] != EMPTY_LEAF:
                        if sp > 0:
                            if st_tn[sp - 1] < t2:
                                t2 = st_tn[sp - 1]  # keep the stack ordered (a wider interval is exact too)
                        st_node[sp] = far
                        st_tn[sp] = t2
                        st_tf[sp] = tf
                        sp += 1
                        node = near
                        tf = t1
                    else:
                        node = near  # an empty leaf is never pushed
                        tf = t1
            elif hi1 < tn:  # away from it: the far side lies behind
                node = near
            else:  # the ray starts within the pad of the plane: far (behind) first, then near
                t2 = tn
                if lo2 > tn:
                    t2 = lo2
                t1 = tf
                if hi1 < tf:
                    t1 = hi1
                if words[2 * far] == EMPTY_LEAF:
                    node = near
                    tn = t2
                elif words[2 * near] != EMPTY_LEAF:
                    if sp > 0:
                        if st_tn[sp - 1] < t2:
                            t2 = st_tn[sp - 1]
                    st_node[sp] = near
                    st_tn[sp] = t2
                    st_tf[sp] = tf
                    sp += 1
                    node = far
                    tf = t1
                else:
                    node = far
                    tf = t1
            continue
        best, grazing = test_leaf(h, ray, w0, words[2 * node + 1], tmin, tn, best, any_hit)
        if any_hit != 0 and best.prim >= 0:
            break
        if grazing:
            exhaustive = True  # a hit before this leaf (see above): no early end from now on
        # pop the next interval; the top one starts first, so a hit before it ends the search
        if sp == 0:
            break
        if best.t < st_tn[sp - 1] and not exhaustive:
            break
        sp -= 1
        node = st_node[sp]
        tn = st_tn[sp]
        tf = st_tf[sp]
    return close_walk(best, steps, 0, h.tri_ids)


@wp.func
def kdtree_restart(h: KdTree, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Stackless kd-restart with push-down (Foley & Sugerman 2005, Horn et al. 2007) over the same
    fat planes and the same near/far decisions as kdtree_stack. Fat intervals overlap, so progress
    cannot be a t value (a restart at t_far would skip a thin child whose interval lies inside the
    one just left, and a restart at a reduced t would loop); instead a restart trail (Laine 2010) of
    one bit per level below the restart node says which child the next descent takes: it
    re-descends to the next leaf in exactly the order the stack traversal visits them. The restart
    node moves down (push-down) while no pending sibling lies above it; after a leaf the search ends
    once the best hit lies before every pending sibling's interval (or goes on to the end after a
    grazing hit before its leaf, as in kdtree_stack). Each descent follows the trail first (no
    emptiness tests), then chooses freely."""
    best, rtn, rtf, inv, pad = open_walk(h.lo, h.hi, h.mag, ray, tmin, tmax)  # the restart node's interval
    if not (rtn <= rtf):
        return best
    words = h.words
    splits = h.splits
    o = ray.o
    one = wp.int64(1)
    rnode = int(0)  # restart node
    trail = wp.int64(0)  # bit i: take the later child i levels below rnode (for i < tlen)
    tlen = int(0)
    steps = int(0)  # nodes visited (the cost)
    exhaustive = bool(False)
    while steps < MAX_STEPS:
        node = rnode
        tn = rtn
        tf = rtf
        d = int(0)  # level below rnode
        path = wp.int64(0)
        deepest = int(-1)  # deepest level with a pending later child
        min_pend = float(INF)  # earliest start of a pending later child
        # 1. the trail: the prefix of the previous path, then the later child of its deepest pending
        #    level (inner nodes all; the choices were valid when they were made)
        while d < tlen:
            steps += 1
            hi1, lo2, ia, near, far, below = split_step(words, splits, node, o, inv, pad)
            pend = bool(False)
            take2 = ((trail >> wp.int64(d)) & one) != wp.int64(0)  # the later child in t order
            if below == (ia > 0.0):  # towards the far side: t order near, far (branches as below)
                if take2:
                    node = far
                    if lo2 > tn:
                        tn = lo2
                else:
                    node = near
                    if hi1 < tf:
                        tf = hi1
                    if not (lo2 > tf):
                        pend = words[2 * far] != EMPTY_LEAF
            elif take2:
                node = near
                if lo2 > tn:
                    tn = lo2
            else:
                node = far
                if hi1 < tf:
                    tf = hi1
                if not (lo2 > tf):
                    pend = words[2 * near] != EMPTY_LEAF
            if deepest < 0 and not pend:
                rnode = node  # nothing pending above: later descents start here
                rtn = tn
                rtf = tf
                trail = trail >> one
                tlen -= 1
            else:
                if take2:
                    path = path | (one << wp.int64(d))
                if pend:
                    deepest = d
                    t2 = tn
                    if lo2 > tn:
                        t2 = lo2
                    if t2 < min_pend:
                        min_pend = t2
                d += 1
        # 2. free descent to the first leaf with a non-empty interval (the cases written out as in
        #    kdtree_stack; bit: the later child in t order was taken)
        while steps < MAX_STEPS:
            steps += 1
            w0 = words[2 * node]
            if node_is_leaf(w0):
                break
            hi1, lo2, ia, near, far, below = split_step(words, splits, node, o, inv, pad)
            bit = int(0)
            pend = bool(False)
            if below == (ia > 0.0):  # towards the far side: near, then far
                if lo2 > tf:
                    node = near
                elif hi1 < tn:
                    node = far
                    bit = 1
                elif words[2 * near] == EMPTY_LEAF:
                    node = far
                    bit = 1
                    if lo2 > tn:
                        tn = lo2
                else:
                    pend = words[2 * far] != EMPTY_LEAF
                    node = near
                    if hi1 < tf:
                        tf = hi1
            elif hi1 < tn:  # away from it: the far side lies behind
                node = near
                bit = 1
            elif words[2 * far] == EMPTY_LEAF:  # within the pad of the plane: far (behind) first
                node = near
                bit = 1
                if lo2 > tn:
                    tn = lo2
            else:
                pend = words[2 * near] != EMPTY_LEAF
                node = far
                if hi1 < tf:
                    tf = hi1
            if deepest < 0 and not pend:
                rnode = node
                rtn = tn
                rtf = tf
            else:
                if bit != 0:
                    path = path | (one << wp.int64(d))
                if pend:
                    deepest = d
                    t2 = tn
                    if lo2 > tn:
                        t2 = lo2
                    if t2 < min_pend:
                        min_pend = t2
                d += 1
        w0 = words[2 * node]
        if not node_is_leaf(w0):
            break  # step cap reached mid-descent
        best, grazing = test_leaf(h, ray, w0, words[2 * node + 1], tmin, tn, best, any_hit)
        if any_hit != 0 and best.prim >= 0:
            break
        if grazing:
            exhaustive = True  # as in kdtree_stack
        if deepest < 0 or (best.t < min_pend and not exhaustive):
            break
        # next: the later child of the deepest pending level
        b = one << wp.int64(deepest)
        trail = (path & (b - one)) | b
        tlen = deepest + 1
    return close_walk(best, steps, 0, h.tri_ids)


@wp.func
def kdtree_traverse(h: KdTree, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """The traversal h.traversal names, chosen at run time (the kind's class-level default queries);
    a built tree's accel.query_funcs / trace_funcs compile its own one in (QUERIES)."""
    if h.traversal == 0:
        return kdtree_stack(h, ray, tmin, tmax, any_hit)
    return kdtree_restart(h, ray, tmin, tmax, any_hit)


# any direction length, and the pair for the trace kernel's prescaled directions (geometry.ray_queries)
kdtree_closest_hit, kdtree_any_hit, kdtree_closest_hit_prescaled, kdtree_any_hit_prescaled = ray_queries(
    kdtree_traverse, KdTree)
QUERIES = {0: ray_queries(kdtree_stack, KdTree), 1: ray_queries(kdtree_restart, KdTree)}
