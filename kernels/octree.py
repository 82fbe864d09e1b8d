"""Sparse octree: level-by-level build kernels and the stackless parent-pointer traversal, side by side.

Geometry. The root is a cube [lo, lo + E]^3 over the padded scene box (grid.padded_box). A node at
depth l has integer coordinates c (0 <= c < 2^l per axis) and box [plane(l, c), plane(l, c + 1)] with
plane(l, i) = geometry.grid_plane(lo, size[l], i), size[l] = E * 2^-l rounded once. Multiplying by a
power of two is exact, so plane(l + 1, 2i) == plane(l, i) bit for bit: a child's faces are its
parent's faces and mid-planes, in the build (child boxes for the triangle-box test) and in the
traversal (ray parameters of the planes).

Node layout (two int32 words per node, plus a parent index):
  word0  inner: child mask (bit k: child k exists; k = x | y << 1 | z << 2, bit set = upper half) << 2
         leaf:  (reference count << 2) | 1
  word1  inner: index of the first existing child; child k is first + popcount(mask below bit k)
         leaf:  offset of the leaf's first primitive in ``prims``
Empty children are not stored (sparse). Nodes are stored level by level (breadth first), each level
in Morton order of its nodes (the build's sort keys), so the children of a node are contiguous.

Build, per level (all kernels; the host reads back sizes only): child masks of every reference (the
children whose box the triangle overlaps, shared triangle_box_overlap) and their sum per node ->
split decision per node (more than leaf_size references, depth below max_depth, and the split pays
by the cost estimate, in triangle tests: traversal_cost (1 + children / 4) + sum_k n_k / 4 < n, a
child's surface being a quarter of its parent's) -> scans -> emit (child key = node * 8 + k, prim) pairs and leaf lists -> radix sort by key
-> unique keys become the next level's nodes (Morton order), their parents' masks and first children.

Traversal: depth-first in the ray's octant order (Revelles et al. 2000: with q = k ^ mirror, mirror
bit a set where the ray goes down axis a, a ray crosses a node's children in increasing q) over
"fat" node boxes: every box is widened by a per-ray pad rho (grid.fat_radius: the triangle tests'
position error and the rounding of the plane parameters, the grids' and kd-tree's bound), i.e. each
slab becomes [t(near plane) - pad_a, t(far plane) + pad_a] with pad_a = rho |inv_a|
(kdtree.plane_recips, which also caps the reciprocals). Stackless: the state is the node, its depth
and coordinates; after a node the walk goes up by its parent pointer and resumes at the next child
in q order (the parent's slab times are recomputed from its coordinates, bit for bit as before).
A child is entered when its fat interval is non-empty and starts before the best hit. Ending early:
every node visited after leaf L starts at or after exit(L) - 2 pad_a for an axis a (the axis of the
mid-plane that separates them at their lowest common ancestor), so once the best hit lies before
exit(L) - 2 max_a pad_a the search is over; a hit beyond that (a triangle that spans several leaves)
only shortens the search; such triangles are tested once per ray (the grids' mailbox). A new best hit before the leaf it was found in (a grazing hit whose plane
t lies away from its triangle, as in the kd-tree) switches the culling by the best hit off.
"""

import warp as wp

# build passes without adjoints; the planes of build and traversal rounded alike (no FMA contraction,
# like the trace kernels)
wp.set_module_options({"enable_backward": False, "fuse_fp": False})

from .geometry import INF, Hit, Ray, Triangles, empty_hit, grid_plane, ray_queries, ray_valid, test_prim
from .geometry import triangle_box_overlap
from .grid import MAILBOX_MASK, all_triangles, fat_radius, mailbox_vec
from .kdtree import plane_recips

# deepest level the layout allows: coordinates 2^MAX_DEPTH stay exact in float32 and the sizes table
# has MAX_DEPTH + 2 entries
MAX_DEPTH = wp.constant(20)
LEAF_TAG = wp.constant(1)
# the early end needs best_t below exit - 2 pad (see the module docstring); the factor covers the
# rounding of the subtraction (the pads are ~16x the plane times' rounding)
END_PAD = wp.constant(2.5)


@wp.struct
class Octree:
    tris: Triangles
    words: wp.array(dtype=int)  # 2 per node
    parents: wp.array(dtype=int)  # parent node index (-1 for the root)
    prims: wp.array(dtype=int)  # leaf reference lists (triangle indices)
    sizes: wp.array(dtype=float)  # node edge per depth: E * 2^-l
    lo: wp.vec3  # root cube's lower corner
    hi: wp.vec3  # ... and upper corner (plane(0, 1))
    depth: int  # deepest level built
    max_steps: int


# ---------------------------------------------------------------- node accessors (one place)
@wp.func
def is_leaf(w0: int) -> bool:
    return (w0 & 3) == LEAF_TAG


@wp.func
def child_mask(w0: int) -> int:
    return w0 >> 2


@wp.func
def leaf_count(w0: int) -> int:
    return w0 >> 2


@wp.func
def popcount8(x: int) -> int:
    y = x - ((x >> 1) & 0x55)
    y = (y & 0x33) + ((y >> 2) & 0x33)
    return (y + (y >> 4)) & 0x0F


@wp.func
def child_index(w0: int, w1: int, k: int) -> int:
    """Node index of existing child k of an inner node."""
    return w1 + popcount8(child_mask(w0) & ((1 << k) - 1))


@wp.func
def child_coords(c: wp.vec3i, k: int) -> wp.vec3i:
    return wp.vec3i(2 * c[0] + (k & 1), 2 * c[1] + ((k >> 1) & 1), 2 * c[2] + ((k >> 2) & 1))


@wp.func
def node_box(lo: wp.vec3, size: float, c: wp.vec3i):
    return (wp.vec3(grid_plane(lo[0], size, c[0]), grid_plane(lo[1], size, c[1]), grid_plane(lo[2], size, c[2])),
            wp.vec3(grid_plane(lo[0], size, c[0] + 1), grid_plane(lo[1], size, c[1] + 1),
                    grid_plane(lo[2], size, c[2] + 1)))


# ---------------------------------------------------------------- build kernels
@wp.kernel
def init_root(refs: wp.array(dtype=int), ref_node: wp.array(dtype=int)):
    j = wp.tid()
    refs[j] = j
    ref_node[j] = 0


@wp.kernel
def child_masks(
    verts: wp.array(dtype=wp.vec3),
    refs: wp.array(dtype=int),
    ref_node: wp.array(dtype=int),
    nd_coord: wp.array(dtype=wp.vec3i),
    nd_count: wp.array(dtype=int),
    lo: wp.vec3,
    child_size: float,
    leaf_size: int,
    masks: wp.array(dtype=int),
    nd_sum: wp.array(dtype=int),
    nd_kids: wp.array(dtype=int),
):
    """Children of its node that each reference's triangle overlaps (of nodes with more than
    leaf_size references), their count summed per node and their union per node (nd_kids).
    Candidates come from the triangle's box against the node's mid-planes; several are tested with triangle_box_overlap (never none:
    a triangle kept by the parent's slack keeps every candidate)."""
    j = wp.tid()
    i = ref_node[j]
    masks[j] = 0
    if nd_count[i] <= leaf_size:
        return
    p = refs[j]
    v0 = verts[3 * p]
    v1 = verts[3 * p + 1]
    v2 = verts[3 * p + 2]
    tl = wp.min(wp.min(v0, v1), v2)
    th = wp.max(wp.max(v0, v1), v2)
    c = nd_coord[i]
    sides = wp.vec3i(0, 0, 0)  # bit 0: lower half a candidate, bit 1: upper half
    for a in range(3):
        mid = grid_plane(lo[a], child_size, 2 * c[a] + 1)
        s = int(0)
        if tl[a] <= mid:
            s = s | 1
        if th[a] >= mid:
            s = s | 2
        if s == 0:
            s = 3  # NaN: both
        sides[a] = s
    cand = int(0)
    for k in range(8):
        if ((sides[0] >> (k & 1)) & 1) != 0 and ((sides[1] >> ((k >> 1) & 1)) & 1) != 0 and (
                (sides[2] >> ((k >> 2) & 1)) & 1) != 0:
            cand = cand | (1 << k)
    m = cand
    if popcount8(cand) > 1:
        m = int(0)
        for k in range(8):
            if ((cand >> k) & 1) != 0:
                bmin, bmax = node_box(lo, child_size, child_coords(c, k))
                if triangle_box_overlap(v0, v1, v2, bmin, bmax):
                    m = m | (1 << k)
        if m == 0:
            m = cand
    masks[j] = m
    wp.atomic_add(nd_sum, i, popcount8(m))
    wp.atomic_or(nd_kids, i, m)


@wp.kernel
def decide_split(
    nd_count: wp.array(dtype=int),
    nd_sum: wp.array(dtype=int),
    nd_kids: wp.array(dtype=int),
    leaf_size: int,
    can_split: int,
    traversal_cost: float,
    split: wp.array(dtype=int),
    leaf_refs: wp.array(dtype=int),
):
    """split[i] = 1 where node i has more than leaf_size references and splitting pays: a ray that
    visits the node tests its n triangles as a leaf; split, it visits the node and then, each with
    the probability a quarter (a child's surface is a quarter of its parent's), every child: a
    visit and its n_k tests. In triangle tests: traversal_cost (1 + children / 4) + sum n_k / 4 < n."""
    i = wp.tid()
    n = nd_count[i]
    s = int(0)
    split_cost = traversal_cost * (1.0 + 0.25 * float(popcount8(nd_kids[i]))) + 0.25 * float(nd_sum[i])
    if can_split != 0 and n > leaf_size and split_cost < float(n):
        s = 1
    split[i] = s
    leaf_refs[i] = n * (1 - s)


@wp.kernel
def ref_child_counts(ref_node: wp.array(dtype=int), masks: wp.array(dtype=int), split: wp.array(dtype=int),
                     counts: wp.array(dtype=int)):
    j = wp.tid()
    c = int(0)
    if split[ref_node[j]] != 0:
        c = popcount8(masks[j])
    counts[j] = c


@wp.kernel
def emit_refs(
    refs: wp.array(dtype=int),
    ref_node: wp.array(dtype=int),
    masks: wp.array(dtype=int),
    split: wp.array(dtype=int),
    nd_start: wp.array(dtype=int),
    offsets: wp.array(dtype=int),
    leaf_off: wp.array(dtype=int),
    keys: wp.array(dtype=int),
    values: wp.array(dtype=int),
    leaf_prims: wp.array(dtype=int),
):
    """(child key = node * 8 + k, prim) pairs of references in split nodes; leaf lists of the others
    (in reference order)."""
    j = wp.tid()
    i = ref_node[j]
    p = refs[j]
    if split[i] == 0:
        leaf_prims[leaf_off[i] + j - nd_start[i]] = p
        return
    m = masks[j]
    q = offsets[j]
    for k in range(8):
        if ((m >> k) & 1) != 0:
            keys[q] = i * 8 + k
            values[q] = p
            q += 1


@wp.kernel
def key_heads(keys: wp.array(dtype=int), heads: wp.array(dtype=int)):
    j = wp.tid()
    h = int(1)
    if j > 0:
        if keys[j - 1] == keys[j]:
            h = 0
    heads[j] = h


@wp.kernel
def emit_nodes(
    keys: wp.array(dtype=int),
    heads: wp.array(dtype=int),
    head_scan: wp.array(dtype=int),
    nd_coord: wp.array(dtype=wp.vec3i),
    base: int,
    next_coord: wp.array(dtype=wp.vec3i),
    next_start: wp.array(dtype=int),
    next_parent: wp.array(dtype=int),
    next_node: wp.array(dtype=int),
    child_flags: wp.array(dtype=int),
    first_child: wp.array(dtype=int),
):
    """Every reference learns its next-level node; the first reference of each key makes the node
    (coordinates, first reference, parent) and marks it in its parent's child flags."""
    j = wp.tid()
    t = head_scan[j] + heads[j] - 1
    next_node[j] = t
    if heads[j] == 0:
        return
    key = keys[j]
    i = key >> 3
    k = key & 7
    next_coord[t] = child_coords(nd_coord[i], k)
    next_start[t] = j
    next_parent[t] = base + i
    child_flags[key] = 1
    if j == 0 or (keys[j - 1] >> 3) != i:
        first_child[i] = t


@wp.kernel
def node_counts(next_start: wp.array(dtype=int), m: int, r: int, next_count: wp.array(dtype=int)):
    t = wp.tid()
    e = r
    if t + 1 < m:
        e = next_start[t + 1]
    next_count[t] = e - next_start[t]


@wp.kernel
def node_words(
    split: wp.array(dtype=int),
    nd_count: wp.array(dtype=int),
    child_flags: wp.array(dtype=int),
    first_child: wp.array(dtype=int),
    leaf_off: wp.array(dtype=int),
    next_base: int,
    leaf_base: int,
    words: wp.array(dtype=int),
):
    i = wp.tid()
    if split[i] == 0:
        words[2 * i] = (nd_count[i] << 2) | LEAF_TAG
        words[2 * i + 1] = leaf_base + leaf_off[i]
        return
    m = int(0)
    for k in range(8):
        if child_flags[8 * i + k] != 0:
            m = m | (1 << k)
    words[2 * i] = m << 2
    words[2 * i + 1] = next_base + first_child[i]


# ---------------------------------------------------------------- traversal
@wp.func(inline=True)
def node_span(sizes: wp.array(dtype=float), lo: wp.vec3, o: wp.vec3, inv: wp.vec3, pad: wp.vec3, depth: int,
              c: wp.vec3i, tmin: float, tmax: float):
    """(tn, tf): the fat interval of node (depth, c) clipped to [tmin, tmax]. (The arrays and vectors
    come hoisted out of the handle: a struct argument is copied per call.)"""
    size = sizes[depth]
    tn = tmin
    tf = tmax
    for a in range(3):
        ta = (grid_plane(lo[a], size, c[a]) - o[a]) * inv[a]
        tb = (grid_plane(lo[a], size, c[a] + 1) - o[a]) * inv[a]
        if inv[a] < 0.0:
            tmp = ta
            ta = tb
            tb = tmp
        tn = wp.max(tn, ta - pad[a])
        tf = wp.min(tf, tb + pad[a])
    return tn, tf


@wp.func(inline=True)
def node_mids(sizes: wp.array(dtype=float), lo: wp.vec3, o: wp.vec3, inv: wp.vec3, pad: wp.vec3, depth: int,
              c: wp.vec3i):
    """Per axis t_mid - pad and t_mid + pad of node (depth, c)'s mid-plane: where the fat ray enters
    the far half and leaves the near half."""
    half = sizes[depth + 1]
    mlo = wp.vec3(0.0, 0.0, 0.0)
    mhi = wp.vec3(0.0, 0.0, 0.0)
    for a in range(3):
        tm = (grid_plane(lo[a], half, 2 * c[a] + 1) - o[a]) * inv[a]
        mlo[a] = tm - pad[a]
        mhi[a] = tm + pad[a]
    return mlo, mhi


@wp.func
def octree_traverse(h: Octree, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Stackless depth-first traversal in octant order with parent pointers (module docstring)."""
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    o = ray.o
    rho = fat_radius(o, h.lo, h.hi)
    # a small object seen from very far: the fat ray (cube of half-size rho) spans w leaves of the
    # deepest level at once and would visit about as many nodes as there are (w^2 per step over at
    # most 3 * 2^depth steps, as the grids' sweep_too_wide): every triangle once instead
    w = 1.0 + 2.0 * rho / h.sizes[h.depth]
    if w >= 2.0 and w * w * 3.0 * float(1 << h.depth) > float(h.words.shape[0] / 2):
        return all_triangles(h.tris, ray, tmin, tmax, any_hit)
    inv, pad = plane_recips(ray, rho)
    pmax = wp.max(wp.max(pad[0], pad[1]), pad[2])
    mirror = int(0)
    for a in range(3):
        if inv[a] < 0.0:
            mirror = mirror | (1 << a)
    words = h.words  # hoisted: one copy per ray
    parents = h.parents
    prims = h.prims
    sizes = h.sizes
    tris = h.tris
    lo = h.lo
    max_steps = h.max_steps
    best.t = tmax
    node = int(0)
    depth = int(0)
    c = wp.vec3i(0, 0, 0)
    kk = int(0)  # next child (in octant order q) to consider at an inner node
    steps = int(0)
    exhaustive = bool(False)
    mb = mailbox_vec(-1)  # the grids' direct-mapped cache of the triangles tested
    # the root: entered when its fat interval is not empty. tn, tf: the current node's interval
    # (known after a descent, recomputed after an ascent)
    tn, tf = node_span(sizes, lo, o, inv, pad, 0, c, tmin, tmax)
    go = tn <= tf
    known = bool(True)
    while go and steps < max_steps:
        steps += 1
        w0 = words[2 * node]
        up = bool(True)
        if is_leaf(w0):
            n = leaf_count(w0)
            off = words[2 * node + 1]
            t_prev = best.t
            for q in range(n):
                prim = prims[off + q]
                slot = prim & MAILBOX_MASK
                if mb[slot] != prim:  # else tested in an earlier leaf already (it spans several)
                    mb[slot] = prim
                    best = test_prim(tris, ray, prim, tmin, best)
                    if any_hit != 0 and best.prim >= 0:
                        break
            if any_hit != 0 and best.prim >= 0:
                break
            if best.t < t_prev and best.t < tn:
                exhaustive = True  # a grazing hit before its leaf: no culling by it from now on
            if not exhaustive and best.t < tf - END_PAD * pmax:
                break  # every later node starts after the best hit
        else:
            if not known:
                tn, tf = node_span(sizes, lo, o, inv, pad, depth, c, tmin, tmax)
            mlo, mhi = node_mids(sizes, lo, o, inv, pad, depth, c)
            mask = child_mask(w0)
            cut = best.t
            if exhaustive:
                cut = INF
            for q in range(kk, 8):
                k = q ^ mirror
                if ((mask >> k) & 1) != 0:
                    en = tn
                    ex = tf
                    for a in range(3):
                        if ((q >> a) & 1) != 0:
                            en = wp.max(en, mlo[a])
                        else:
                            ex = wp.min(ex, mhi[a])
                    if en <= ex and en < cut:
                        node = child_index(w0, words[2 * node + 1], k)
                        depth += 1
                        c = child_coords(c, k)
                        kk = 0
                        tn = en
                        tf = ex
                        known = True
                        up = False
                        break
        if up:
            if depth == 0:
                break
            k = (c[0] & 1) | ((c[1] & 1) << 1) | ((c[2] & 1) << 2)
            kk = (k ^ mirror) + 1
            node = parents[node]
            depth -= 1
            c = wp.vec3i(c[0] >> 1, c[1] >> 1, c[2] >> 1)
            known = False
    if steps >= max_steps:
        best.capped = 1  # the safety cap: never expected (each node is entered once, resumed <= 8 times)
    best.cost = best.cost + steps
    if best.prim < 0:
        best.t = INF
    return best


# the in-kernel queries: any direction length, and the pair for the trace kernel's prescaled directions
octree_closest_hit, octree_any_hit, octree_closest_prescaled, octree_any_prescaled = ray_queries(octree_traverse, Octree)
