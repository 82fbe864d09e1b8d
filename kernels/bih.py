"""BIH (bounding interval hierarchy, Wächter & Keller 2006): level-by-level build kernels and a
near/far traversal with a small fixed stack, side by side.

Node layout (12 bytes, three 32-bit words; the int and float arrays in the handle are two views of
the same memory):
  word0  inner: (index of the left child << 2) | axis (0, 1, 2); the right child is the next node
         leaf:  (offset of the leaf's first triangle << 2) | 3
  word1  inner: the left child's upper clip plane on ``axis`` (max of its triangles' boxes), float32
         leaf:  triangle count
  word2  inner: the right child's lower clip plane on ``axis`` (min of its triangles' boxes), float32
Every triangle is in exactly one leaf (no references, no duplication): the triangles are stored in
leaf order, ``tri_ids`` maps a hit back to the scene's triangle index. The two children's intervals
may overlap (left max > right min) or leave a gap (left max < right min: empty space cut off).

Build, split="middle" (the paper's global heuristic): each node carries a spatial candidate box (the root box,
halved at every split, independent of the triangles); it is split in the middle of its longest
axis and triangles go left or right by the centre of their bounding box. When one side would be
empty the candidate box is replaced by the other half and split again, without making a node (all
box centres lie in that half, so only the node's centre bounds are needed: no pass over the
triangles per halving). split="sah" (the default, measured faster to trace): box centres binned per
axis, each bin keeping its count and the max / min of its triangles' bounds, so the prefix max and
suffix min at every bin boundary are the two planes that split would have; the cheapest by
clipped-box area x count wins. A node whose box centres coincide is split by index (halves of its
list).
The local SAH on the two planes actually found decides leaves (split only where 1 + the children's
area-weighted intersection costs beat the leaf's), below max_leaf_size; max_depth forces a leaf.

Traversal is conservative with respect to rounding in the same way as the kd-tree's fat planes
(kernels/kdtree.py, whose pad and capped reciprocals it reuses): each clip plane is widened by the
per-ray spatial pad delta (kdtree.PAD_REL of the scene's and the origin's magnitude), which bounds the
rounding of ``(plane - o) * inv_d`` and the float32 triangle test's own vertex perturbation. Unlike
a kd-tree, the children overlap, so a hit in the near child does not end the search: the far child
(on the stack with its interval start) is still visited while that start lies before the best t.
"""

import warp as wp

from .geometry import INF, Hit, Ray, Triangles, ray_queries, test_prim
from .bvh import longest_axis
from .kdtree import MAX_STEPS, bin_of, box_area, close_walk, open_walk

# The traversal pushes at most one node per tree level: the builder caps the depth at this size.
STACK_SIZE = wp.constant(64)
LEAF_FLAG = wp.constant(3)
NODE_WORDS = wp.constant(3)
# Candidate-box halvings without a separating split before a node falls back to the index split
# (float32 halving of an extent reaches one ulp in < 280 steps; 64 covers any real distribution).
HALVING_CAP = wp.constant(64)

KIND_LEAF = wp.constant(0)
KIND_MIDDLE = wp.constant(1)
KIND_INDEX = wp.constant(2)
KIND_SAH = wp.constant(3)  # split = the first bin of the right child (binned SAH on the planes)
MAX_BINS = wp.constant(64)  # local sweep storage of sah_choose


@wp.struct
class Bih:
    tris: Triangles  # in leaf order
    words: wp.array(dtype=int)  # 3 words per node
    planes: wp.array(dtype=float)  # float view of ``words`` (words 1, 2 of inner nodes)
    tri_ids: wp.array(dtype=int)  # leaf-order index -> scene triangle index
    lo: wp.vec3  # root box
    hi: wp.vec3
    mag: float  # max |coordinate| of the root box (scale of the traversal pad)


# ---------------------------------------------------------------- build kernels
@wp.kernel
def tri_bounds(verts: wp.array(dtype=wp.vec3), tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    a = verts[3 * i]
    b = verts[3 * i + 1]
    c = verts[3 * i + 2]
    tri_lo[i] = wp.min(wp.min(a, b), c)
    tri_hi[i] = wp.max(wp.max(a, b), c)


@wp.func
def box_centre(tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3), t: int) -> wp.vec3:
    """The point a triangle is classified by (one function: the centre bounds and the classification
    must round alike)."""
    return (tri_lo[t] + tri_hi[t]) * 0.5


@wp.kernel
def centre_bounds(refs: wp.array(dtype=int), ref_node: wp.array(dtype=int), tri_lo: wp.array(dtype=wp.vec3),
                  tri_hi: wp.array(dtype=wp.vec3), c_lo: wp.array(dtype=wp.vec3), c_hi: wp.array(dtype=wp.vec3)):
    j = wp.tid()
    c = box_centre(tri_lo, tri_hi, refs[j])
    wp.atomic_min(c_lo, ref_node[j], c)
    wp.atomic_max(c_hi, ref_node[j], c)


@wp.func
def may_split(i: int, nd_count: wp.array(dtype=int), depth: int, max_depth: int, kind: wp.array(dtype=int),
              axis: wp.array(dtype=int), split: wp.array(dtype=float)) -> bool:
    """Node i starts as a leaf; whether a split may be chosen (more than one triangle, above max_depth)."""
    kind[i] = KIND_LEAF
    axis[i] = 0
    split[i] = 0.0
    return nd_count[i] > 1 and depth < max_depth


@wp.kernel
def choose_split(nd_count: wp.array(dtype=int), cand_lo: wp.array(dtype=wp.vec3), cand_hi: wp.array(dtype=wp.vec3),
                 box_lo: wp.array(dtype=wp.vec3), box_hi: wp.array(dtype=wp.vec3), c_lo: wp.array(dtype=wp.vec3),
                 c_hi: wp.array(dtype=wp.vec3), depth: int, max_depth: int, kind: wp.array(dtype=int),
                 axis: wp.array(dtype=int), split: wp.array(dtype=float)):
    """The paper's global heuristic: the middle of the candidate box's longest axis; a half that
    would hold no box centre replaces the candidate box (the node keeps its triangles)."""
    i = wp.tid()
    if not may_split(i, nd_count, depth, max_depth, kind, axis, split):
        return
    lo = cand_lo[i]
    hi = cand_hi[i]
    clo = c_lo[i]
    chi = c_hi[i]
    if clo == chi:
        kind[i] = KIND_INDEX  # coincident centres: no plane separates them
        axis[i] = longest_axis(box_hi[i] - box_lo[i])
        return
    for it in range(HALVING_CAP):
        a = longest_axis(hi - lo)
        mid = lo[a] + (hi[a] - lo[a]) * 0.5
        if not (mid > lo[a] and mid < hi[a]):
            break  # the candidate extent is one ulp (or not finite): fall back below
        if chi[a] < mid:
            hi[a] = mid  # every centre on the left: halve and retry
        elif clo[a] >= mid:
            lo[a] = mid
        else:
            kind[i] = KIND_MIDDLE
            axis[i] = a
            split[i] = mid
            cand_lo[i] = lo
            cand_hi[i] = hi
            return
    kind[i] = KIND_INDEX
    axis[i] = longest_axis(chi - clo)


@wp.func
def clipped_area(lo: wp.vec3, hi: wp.vec3, scale: float, eps: float) -> float:
    """Surface area (half) of a box whose extents are scaled by a power of two (exact: no overflow
    or underflow in scenes of magnitude 1e20 or 1e-20), each at least eps (flat boxes still rank)."""
    e = (hi - lo) * scale
    return box_area(wp.vec3(wp.max(e[0], eps), wp.max(e[1], eps), wp.max(e[2], eps)))


@wp.kernel
def sah_bins(refs: wp.array(dtype=int), ref_node: wp.array(dtype=int), tri_lo: wp.array(dtype=wp.vec3),
             tri_hi: wp.array(dtype=wp.vec3), nd_count: wp.array(dtype=int), c_lo: wp.array(dtype=wp.vec3),
             c_hi: wp.array(dtype=wp.vec3), nb: int, depth: int, max_depth: int, cnt: wp.array(dtype=int),
             bhi: wp.array(dtype=float), blo: wp.array(dtype=float)):
    """Per node, axis and bin of the box centres: the count, the max upper and min lower bound of the
    triangles' boxes on that axis (the planes each bin boundary would give)."""
    j = wp.tid()
    i = ref_node[j]
    if nd_count[i] <= 1 or depth >= max_depth:
        return
    t = refs[j]
    c = box_centre(tri_lo, tri_hi, t)
    lo = c_lo[i]
    ext = c_hi[i] - lo
    for k in range(3):
        if ext[k] > 0.0:
            q = (i * 3 + k) * nb + bin_of(c[k], lo[k], ext[k], nb)
            wp.atomic_add(cnt, q, 1)
            wp.atomic_max(bhi, q, tri_hi[t][k])
            wp.atomic_min(blo, q, tri_lo[t][k])


@wp.kernel
def sah_choose(nd_count: wp.array(dtype=int), box_lo: wp.array(dtype=wp.vec3), box_hi: wp.array(dtype=wp.vec3),
               c_lo: wp.array(dtype=wp.vec3), c_hi: wp.array(dtype=wp.vec3), nb: int, depth: int, max_depth: int,
               scale: float, eps: float, cnt: wp.array(dtype=int), bhi: wp.array(dtype=float),
               blo: wp.array(dtype=float), kind: wp.array(dtype=int), axis: wp.array(dtype=int),
               split: wp.array(dtype=float)):
    """Binned SAH on the two planes: for every bin boundary of every axis, the left plane (prefix
    max) and the right plane (suffix min) clip the node box on that axis; the cheapest boundary by
    area x count wins (ties: the lower axis, then the lower bin). Coincident centres: index split."""
    i = wp.tid()
    if not may_split(i, nd_count, depth, max_depth, kind, axis, split):
        return
    lo = box_lo[i]
    hi = box_hi[i]
    ext = c_hi[i] - c_lo[i]
    suf = wp.empty(shape=MAX_BINS, dtype=float)
    best = float(INF)
    for k in range(3):
        if ext[k] > 0.0:
            base = (i * 3 + k) * nb
            r = float(INF)
            for q in range(nb - 1, 0, -1):
                r = wp.min(r, blo[base + q])
                suf[q] = r
            nl = int(0)
            l = float(-INF)
            for q in range(1, nb):
                nl += cnt[base + q - 1]
                l = wp.max(l, bhi[base + q - 1])
                if nl > 0 and nl < nd_count[i]:
                    lhi = hi
                    lhi[k] = wp.min(hi[k], l)
                    rlo = lo
                    rlo[k] = wp.max(lo[k], suf[q])
                    c = clipped_area(lo, lhi, scale, eps) * float(nl) + \
                        clipped_area(rlo, hi, scale, eps) * float(nd_count[i] - nl)
                    if c < best:
                        best = c
                        kind[i] = KIND_SAH
                        axis[i] = k
                        split[i] = float(q)
    if kind[i] == KIND_LEAF:
        kind[i] = KIND_INDEX  # coincident centres (or every centre in one bin): halves of the list
        axis[i] = longest_axis(hi - lo)


@wp.kernel
def classify(refs: wp.array(dtype=int), ref_node: wp.array(dtype=int), tri_lo: wp.array(dtype=wp.vec3),
             tri_hi: wp.array(dtype=wp.vec3), nd_start: wp.array(dtype=int), nd_count: wp.array(dtype=int),
             kind: wp.array(dtype=int), axis: wp.array(dtype=int), split: wp.array(dtype=float),
             c_lo: wp.array(dtype=wp.vec3), c_hi: wp.array(dtype=wp.vec3), nb: int,
             right: wp.array(dtype=int), cnt_l: wp.array(dtype=int), lmax: wp.array(dtype=float),
             rmin: wp.array(dtype=float)):
    """Side of each triangle (right[j] = 1: right child) and the two clip planes (atomic max of the
    left triangles' upper bounds, min of the right ones' lower bounds: exact and deterministic)."""
    j = wp.tid()
    i = ref_node[j]
    right[j] = 0
    k = kind[i]
    if k == KIND_LEAF:
        return
    t = refs[j]
    a = axis[i]
    side = int(0)
    if k == KIND_MIDDLE:
        if box_centre(tri_lo, tri_hi, t)[a] >= split[i]:
            side = 1
    elif k == KIND_SAH:
        lo = c_lo[i][a]
        if bin_of(box_centre(tri_lo, tri_hi, t)[a], lo, c_hi[i][a] - lo, nb) >= int(split[i]):
            side = 1
    elif j - nd_start[i] >= nd_count[i] // 2:
        side = 1
    right[j] = side
    if side == 0:
        wp.atomic_add(cnt_l, i, 1)
        wp.atomic_max(lmax, i, tri_hi[t][a])
    else:
        wp.atomic_min(rmin, i, tri_lo[t][a])


@wp.kernel
def finalize(nd_count: wp.array(dtype=int), box_lo: wp.array(dtype=wp.vec3), box_hi: wp.array(dtype=wp.vec3),
             kind: wp.array(dtype=int), axis: wp.array(dtype=int), cnt_l: wp.array(dtype=int),
             lmax: wp.array(dtype=float), rmin: wp.array(dtype=float), max_leaf: int, cost_ratio: float,
             scale: float, eps: float, child_nodes: wp.array(dtype=int), leaf_refs: wp.array(dtype=int)):
    """Leaf or inner node by the local SAH on the planes found (nodes of at most max_leaf triangles),
    then the sizes for the scans: 2 child nodes of an inner node, the triangles of a leaf."""
    i = wp.tid()
    n = nd_count[i]
    if kind[i] != KIND_LEAF and n <= max_leaf:
        a = axis[i]
        lo = box_lo[i]
        hi = box_hi[i]
        lhi = hi
        lhi[a] = wp.min(hi[a], lmax[i])
        rlo = lo
        rlo[a] = wp.max(lo[a], rmin[i])
        area = clipped_area(lo, hi, scale, eps)
        nl = cnt_l[i]
        c_split = 1.0 + cost_ratio * (clipped_area(lo, lhi, scale, eps) * float(nl) +
                                      clipped_area(rlo, hi, scale, eps) * float(n - nl)) / area
        if not (c_split < cost_ratio * float(n)):
            kind[i] = KIND_LEAF
    if kind[i] == KIND_LEAF:
        child_nodes[i] = 0
        leaf_refs[i] = n
    else:
        child_nodes[i] = 2
        leaf_refs[i] = 0


@wp.kernel
def emit_nodes(nd_start: wp.array(dtype=int), nd_count: wp.array(dtype=int), cand_lo: wp.array(dtype=wp.vec3),
               cand_hi: wp.array(dtype=wp.vec3), box_lo: wp.array(dtype=wp.vec3), box_hi: wp.array(dtype=wp.vec3),
               kind: wp.array(dtype=int), axis: wp.array(dtype=int), split: wp.array(dtype=float),
               cnt_l: wp.array(dtype=int), lmax: wp.array(dtype=float), rmin: wp.array(dtype=float),
               child_off: wp.array(dtype=int), leaf_off: wp.array(dtype=int), node_base: int, next_base: int,
               leaf_base: int, words: wp.array(dtype=int), planes: wp.array(dtype=float),
               next_start: wp.array(dtype=int), next_count: wp.array(dtype=int),
               next_cand_lo: wp.array(dtype=wp.vec3), next_cand_hi: wp.array(dtype=wp.vec3),
               next_box_lo: wp.array(dtype=wp.vec3), next_box_hi: wp.array(dtype=wp.vec3)):
    """This level's nodes (breadth-first: node_base + i) and the next level's node records. The next
    level's triangle list drops this level's leaves, so a child's start is its parent's start minus
    the leaf triangles before it."""
    i = wp.tid()
    w = NODE_WORDS * (node_base + i)
    if kind[i] == KIND_LEAF:
        words[w] = ((leaf_base + leaf_off[i]) << 2) | LEAF_FLAG
        words[w + 1] = nd_count[i]
        words[w + 2] = 0
        return
    a = axis[i]
    c = child_off[i]
    words[w] = ((next_base + c) << 2) | a
    lm = lmax[i]
    rm = rmin[i]
    planes[w + 1] = lm
    planes[w + 2] = rm
    st = nd_start[i] - leaf_off[i]
    nl = cnt_l[i]
    next_start[c] = st
    next_count[c] = nl
    next_start[c + 1] = st + nl
    next_count[c + 1] = nd_count[i] - nl
    clo = cand_lo[i]
    chi = cand_hi[i]
    if kind[i] == KIND_MIDDLE:
        lhi = chi
        lhi[a] = split[i]
        rlo = clo
        rlo[a] = split[i]
        next_cand_lo[c] = clo
        next_cand_hi[c] = lhi
        next_cand_lo[c + 1] = rlo
        next_cand_hi[c + 1] = chi
    else:
        next_cand_lo[c] = clo
        next_cand_hi[c] = chi
        next_cand_lo[c + 1] = clo
        next_cand_hi[c + 1] = chi
    blo = box_lo[i]
    bhi = box_hi[i]
    bl = bhi
    bl[a] = wp.min(bhi[a], lm)
    br = blo
    br[a] = wp.max(blo[a], rm)
    next_box_lo[c] = blo
    next_box_hi[c] = bl
    next_box_lo[c + 1] = br
    next_box_hi[c + 1] = bhi


@wp.kernel
def emit_refs(refs: wp.array(dtype=int), ref_node: wp.array(dtype=int), nd_start: wp.array(dtype=int),
              kind: wp.array(dtype=int), right: wp.array(dtype=int), scan_r: wp.array(dtype=int),
              cnt_l: wp.array(dtype=int), child_off: wp.array(dtype=int), leaf_off: wp.array(dtype=int),
              leaf_base: int, order: wp.array(dtype=int), next_refs: wp.array(dtype=int),
              next_node: wp.array(dtype=int)):
    """A leaf's triangles to their final (leaf-order) slots; an inner node's to its children's
    ranges, stable within each side."""
    j = wp.tid()
    i = ref_node[j]
    st = nd_start[i]
    if kind[i] == KIND_LEAF:
        order[leaf_base + leaf_off[i] + j - st] = refs[j]
        return
    rank_r = scan_r[j] - scan_r[st]
    base = st - leaf_off[i]
    k = base + (j - st) - rank_r
    side = right[j]
    if side != 0:
        k = base + cnt_l[i] + rank_r
    next_refs[k] = refs[j]
    next_node[k] = child_off[i] + side


# ---------------------------------------------------------------- traversal
@wp.func
def node_is_leaf(w0: int) -> bool:
    return (w0 & 3) == LEAF_FLAG


@wp.func
def bih_traverse(h: Bih, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Near/far traversal with a fixed stack over fat clip planes. At an inner node on axis a with
    planes L (left max) and R (right min), a ray with inv_d[a] > 0 (zero components count as +,
    geometry.safe_inv) is in the left child for t <= tL + pad and in the right one for
    t >= tR - pad (tX = (X - o[a]) * inv_d[a]); for inv_d[a] < 0 the roles swap. The near child is
    visited first, the far one pushed with its interval start; after a leaf, pending entries that
    start after the best hit are dropped (the children overlap, so a hit in the near child does not
    end the search by itself). As in the kd-tree, a new best hit before the start of the leaf it
    was found in can only be a grazing one whose plane-equation t lies outside its box: from then
    on no interval is cut by t (the result stays brute force's)."""
    best, tn, tf, inv, pad = open_walk(h.lo, h.hi, h.mag, ray, tmin, tmax)  # the kd-tree's fat planes
    if not (tn <= tf):
        return best
    words = h.words
    planes = h.planes
    o = ray.o
    st_node = wp.empty(shape=STACK_SIZE, dtype=int)
    st_tn = wp.empty(shape=STACK_SIZE, dtype=float)
    st_tf = wp.empty(shape=STACK_SIZE, dtype=float)
    sp = int(0)
    node = int(0)
    steps = int(0)
    cut = tmax  # intervals starting after this are skipped: best.t, or +inf once exhaustive
    exhaustive = bool(False)
    capped = int(0)
    while steps < MAX_STEPS:
        steps += 1
        w = NODE_WORDS * node
        w0 = words[w]
        if not node_is_leaf(w0):
            a = w0 & 3
            c = w0 >> 2
            oa = o[a]
            ia = inv[a]
            pa = pad[a]
            tl = (planes[w + 1] - oa) * ia
            tr = (planes[w + 2] - oa) * ia
            near = c
            far = c + 1
            n_tf = tl + pa  # end of the near child's interval
            f_tn = tr - pa  # start of the far child's
            if ia < 0.0:
                near = c + 1
                far = c
                n_tf = tr + pa
                f_tn = tl - pa
            if n_tf > tf:
                n_tf = tf
            if f_tn < tn:
                f_tn = tn
            near_ok = tn <= n_tf
            far_ok = f_tn <= tf and f_tn <= cut
            if near_ok and far_ok:
                if sp < STACK_SIZE:
                    st_node[sp] = far
                    st_tn[sp] = f_tn
                    st_tf[sp] = tf
                    sp += 1
                else:
                    capped = 1  # deeper than the build allows: never expected
                node = near
                tf = n_tf
                continue
            if near_ok:
                node = near
                tf = n_tf
                continue
            if far_ok:
                node = far
                tn = f_tn
                continue
        else:
            n = words[w + 1]
            off = w0 >> 2
            t_prev = best.t
            for q in range(n):
                best = test_prim(h.tris, ray, off + q, tmin, best)
                if any_hit != 0 and best.prim >= 0:
                    break
            if any_hit != 0 and best.prim >= 0:
                break
            if best.t < t_prev and best.t < tn:
                exhaustive = True
            if not exhaustive:
                cut = best.t
            else:
                cut = INF
        # pop the next pending interval that starts no later than the best hit
        found = bool(False)
        while sp > 0:
            sp -= 1
            if st_tn[sp] <= cut:
                node = st_node[sp]
                tn = st_tn[sp]
                tf = st_tf[sp]
                found = True
                break
        if not found:
            break
    return close_walk(best, steps, capped, h.tri_ids)  # MAX_STEPS (kdtree's): a safety cap, every node is visited once


# the in-kernel queries: any direction length, and the pair for the trace kernel's prescaled directions
bih_closest_hit, bih_any_hit, bih_closest_prescaled, bih_any_prescaled = ray_queries(bih_traverse, Bih)
