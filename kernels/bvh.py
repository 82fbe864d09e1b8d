"""BVH: level-by-level build kernels (median / binned SAH / sweep SAH), the depth-first reorder
with skip (escape) indices, three binary traversals (stackless skip-pointer, ordered with a small
stack, closest-first with a small heap), and a 4-wide tree collapsed from the binary one with its
near-to-far traversal; each traversal as closest-hit and any-hit queries on the handle. The ordered
traversal also runs on spheres, 14-DOPs or oriented boxes as the binary nodes' volumes (h.bv).

Build layout (breadth-first, while building): node n covers slots [start, start + count) of the
primitive list(s); its children are allocated adjacently (child, child + 1), so a level's nodes
are contiguous and sorted by start. Each level: evaluate splits (bins or sweep), decide (cost
model, depth bound), allocate children (scan), stable partition of the slots. Final layout
(depth-first): node i's first child is i + 1, its second child is ``first``, and its skip index
(i + subtree size, the next node when the subtree is done or missed) is ``skip``; a leaf's skip is
implicitly i + 1 and its field holds -count instead.

4-wide layout (Bvh4Node, 128 bytes): the SAH-optimal collapse of the binary tree (collapse_costs,
collapse4_sah_serial) picks up to four binary descendants per wide node; their boxes are copied
into the node as structure of arrays, leaves keep their contiguous slot ranges (a wide leaf may
merge a small binary subtree). Queries on the handle need the tree their traversal walks: a build
keeps the binary nodes only when a binary traversal is selected, the wide nodes only when
"wide4" is (BvhAccel.keeps_binary / keeps_wide); a query on a build without its tree returns
misses."""

from typing import Any

import warp as wp

from .geometry import (BOX_SLACK_REL, INF, SLAB_PAD, Hit, Ray, Triangles, box_abs_max, clip_slab, dominant_axis,
                       empty_hit, make_ray, ray_box, ray_valid, test_prim, with_box_slack)

# no gradients through a build or a query: skip the backward kernels (compile time)
wp.set_module_options({"enable_backward": False})

# Fixed local storage of the traversals. The builder bounds the depth by max_depth <= STACK_SIZE,
# and the ordered traversal pushes at most one entry per level, so the stack never overflows.
STACK_SIZE = wp.constant(64)
# The heap may fill on wide rays; a full heap falls back to a stackless walk of the subtree.
HEAP_SIZE = wp.constant(32)
MAX_BINS = wp.constant(16)  # local bin storage is zeroed per node: keep it small

# split rules (per node, decided by split_nodes)
RULE_LEAF = wp.constant(0)
RULE_BIN = wp.constant(1)  # left = centroid bin <= split_bin on axis
RULE_INDEX = wp.constant(2)  # left = the first nleft slots of the axis' list (sweep, median)
RULE_HALVE = wp.constant(3)  # as RULE_INDEX with nleft = c / 2: the fallback (no useful plane, depth limit)

StackI = wp.types.vector(length=64, dtype=wp.int32)
StackF = wp.types.vector(length=64, dtype=wp.float32)
HeapI = wp.types.vector(length=32, dtype=wp.int32)
# The 4-wide traversal's stack. The collapse guarantees it never holds more than WIDE_STACK_SIZE
# entries (see sah_children); 3 more slots take the unconditional writes of traverse_wide4.
WIDE_STACK_SIZE = wp.constant(64)
WStackI = wp.types.vector(length=67, dtype=wp.int32)
WStackF = wp.types.vector(length=67, dtype=wp.float32)
HeapF = wp.types.vector(length=32, dtype=wp.float32)
BinI = wp.types.vector(length=16, dtype=wp.int32)
BinF = wp.types.vector(length=16, dtype=wp.float32)
# bins of all three axes of one node (rows axis * nb + bin); one set per child while partitioning
# their parent. Per child, not one double-size set: funcs take them by value (copies per sweep).
BinI3 = wp.types.vector(length=48, dtype=wp.int32)
BinB3 = wp.types.matrix(shape=(48, 3), dtype=wp.float32)


@wp.struct
class BvhNode:
    """32 bytes, two per cache line. A leaf's subtree ends at i + 1, so its skip field is free
    to hold the primitive count; read the fields only through the accessors below."""

    lo: wp.vec3
    hi: wp.vec3
    skip: int  # interior: depth-first index after this subtree (>= 1); leaf: -count
    first: int  # interior: right (second) child; leaf: first primitive slot


@wp.func
def node_count(node: BvhNode) -> int:
    """Primitives of a leaf; 0 for an interior node."""
    return wp.max(-node.skip, 0)


@wp.func
def node_skip(node: BvhNode, i: int) -> int:
    """Where the walk continues after node i's subtree."""
    if node.skip < 0:
        return i + 1
    return node.skip


@wp.struct
class Bvh4Node:
    """One 4-wide node, 128 bytes (two cache lines). The boxes of its (up to) four children as
    structure of arrays: lane k of lo_x is child k's lower x face, and so on, so the four slab
    tests are the same operations on four lanes. ref[k] is child k: >= 0 an interior child (its
    wide node index), < 0 a leaf, -1 - (first slot << leaf_bits | count - 1) (leaf_ref), one int
    that carries a leaf through the traversal stack. ref comes first: it is in the first cache
    line, so the children's addresses are known as soon as that line arrives (prefetch_child).
    count[k] is the leaf's size (0: interior child, -1: unused slot), for the build's checks and
    the tests; the traversal does not read it. Used slots come first; an unused slot has the
    inverted box lo = +inf, hi = -inf, which ray_box4 misses for every ray, and ref -1 (a valid
    slot address, only ever prefetched)."""

    ref: wp.vec4i
    lo_x: wp.vec4
    hi_x: wp.vec4
    lo_y: wp.vec4
    hi_y: wp.vec4
    lo_z: wp.vec4
    hi_z: wp.vec4
    count: wp.vec4i


@wp.struct
class BvhHandle:
    tris: Triangles  # reordered: leaf slot j holds triangle prim_idx[j]
    nodes: wp.array(dtype=BvhNode)  # the binary tree (empty when only wide traversals were selected)
    prim_idx: wp.array(dtype=int)
    num_nodes: int  # binary nodes (0 when they were not kept)
    wnodes: wp.array(dtype=Bvh4Node)  # the 4-wide tree collapsed from it (empty unless a wide traversal is selected)
    num_wnodes: int
    leaf_bits: int  # wide leaf references: count - 1 in the low leaf_bits bits (see leaf_ref)
    abs_max: float  # max |coordinate| of the root box (the rays' box slack, see bvh_ray)
    root_lo: wp.vec3  # the root box, as the binary root node holds it (the wide traversal tests it first)
    root_hi: wp.vec3
    # per binary node, the volume bounding_volume names beyond its box (empty for "aabb"): "sphere"
    # (centre, radius) at i; "dop14" the four diagonal slabs' lower ends at 2i, upper ends at 2i + 1;
    # "obb" axis k (xyz) with its slab's lower end (w) at 4i + k, the three upper ends at 4i + 3
    bv: wp.array(dtype=wp.vec4)


# ---------------------------------------------------------------- build helpers


@wp.func
def vmin(a: wp.vec3, b: wp.vec3) -> wp.vec3:
    """wp.min without its NaN handling (two compares per component; build inputs are finite): the
    bin box updates are the build's hot loops (~5% of a build, measured). Same result on finite values."""
    return wp.vec3(wp.where(a[0] <= b[0], a[0], b[0]), wp.where(a[1] <= b[1], a[1], b[1]),
                   wp.where(a[2] <= b[2], a[2], b[2]))


@wp.func
def vmax(a: wp.vec3, b: wp.vec3) -> wp.vec3:
    return wp.vec3(wp.where(a[0] >= b[0], a[0], b[0]), wp.where(a[1] >= b[1], a[1], b[1]),
                   wp.where(a[2] >= b[2], a[2], b[2]))


@wp.func
def centroid(lo: wp.vec3, hi: wp.vec3) -> wp.vec3:
    # box centre: the one formula for binning and for side decisions (bit-identical bins)
    return (lo + hi) * 0.5


@wp.func
def half_area(lo: wp.vec3, hi: wp.vec3) -> float:
    d = hi - lo
    return d[0] * d[1] + d[1] * d[2] + d[2] * d[0]


@wp.func
def bin_of(x: float, clo: float, scale: float, nbins: int) -> int:
    # scale is finite (extent > 1e-30), so (x - clo) * scale is finite; clamped both ways for safety
    return wp.max(0, wp.min(int((x - clo) * scale), nbins - 1))


@wp.func
def bin_scale(clo: float, chi: float, nbins: int) -> float:
    ext = chi - clo
    if ext > 1.0e-30:
        return float(nbins) / ext
    return 0.0


@wp.func
def obvious_leaf(c: int, max_leaf: int, cost_ratio: float) -> bool:
    """Every split costs more than Ct = 1, so a leaf that costs c * Ci <= 1 needs no evaluation."""
    return c <= max_leaf and float(c) * cost_ratio <= 1.0


@wp.func
def depth_need(c: int, max_leaf: int) -> int:
    """Balanced halvings until every part fits a leaf: ceil(log2(ceil(c / max_leaf)))."""
    m = (c + max_leaf - 1) // max_leaf
    k = int(0)
    while (1 << k) < m:
        k += 1
    return k


@wp.func
def tri_box(verts: wp.array(dtype=wp.vec3), p: int):
    """Box of triangle p of the 3-vertices-per-triangle array (the build's and the refit's)."""
    a = verts[3 * p]
    b = verts[3 * p + 1]
    c = verts[3 * p + 2]
    return vmin(vmin(a, b), c), vmax(vmax(a, b), c)


@wp.kernel
def prim_bounds(verts: wp.array(dtype=wp.vec3), tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3),
                cent: wp.array(dtype=wp.vec3), node_lo: wp.array(dtype=wp.vec3), node_hi: wp.array(dtype=wp.vec3),
                node_clo: wp.array(dtype=wp.vec3), node_chi: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    lo, hi = tri_box(verts, i)
    ce = centroid(lo, hi)
    tri_lo[i] = lo
    tri_hi[i] = hi
    cent[i] = ce
    wp.atomic_min(node_lo, 0, lo)
    wp.atomic_max(node_hi, 0, hi)
    wp.atomic_min(node_clo, 0, ce)
    wp.atomic_max(node_chi, 0, ce)


@wp.kernel
def centroid_keys(cent: wp.array(dtype=wp.vec3), axis: int, keys: wp.array(dtype=float), vals: wp.array(dtype=int)):
    i = wp.tid()
    keys[i] = cent[i][axis]
    vals[i] = i


@wp.kernel
def iota(out: wp.array(dtype=int)):
    i = wp.tid()
    out[i] = i


@wp.kernel
def copy_int(src: wp.array(dtype=int), dst: wp.array(dtype=int), offset: int):
    i = wp.tid()
    dst[offset + i] = src[i]


@wp.kernel
def gather_slots(lists: wp.array(dtype=int), tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3),
                 slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3)):
    """Slot boxes travel with the lists: the level passes then read memory in order, not by prim."""
    j = wp.tid()
    p = lists[j]
    slo[j] = tri_lo[p]
    shi[j] = tri_hi[p]


@wp.func
def write_eval(k: int, cost: float, axis: int, nleft: int, sbin: int, llo: wp.vec3, lhi: wp.vec3, rlo: wp.vec3,
               rhi: wp.vec3, e_cost: wp.array(dtype=float), e_axis: wp.array(dtype=int),
               e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int), e_box: wp.array(dtype=wp.vec3)):
    e_cost[k] = cost
    e_axis[k] = axis
    e_nleft[k] = nleft
    e_bin[k] = sbin
    e_box[4 * k] = llo
    e_box[4 * k + 1] = lhi
    e_box[4 * k + 2] = rlo
    e_box[4 * k + 3] = rhi


@wp.func
def sweep_bins(kc: int, cnt: BinI3, blo: BinB3, bhi: BinB3, off: int, nb: int, scale: wp.vec3,
               e_cost: wp.array(dtype=float), e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int),
               e_bin: wp.array(dtype=int), e_box: wp.array(dtype=wp.vec3)):
    """Sweeps the planes between the bins of one node (rows off + axis * nb + bin) on each axis and
    writes the best plane with its two child boxes (exact: unions of bin boxes) to eval slot kc.
    Cost = nL * areaL + nR * areaR (normalised in split_nodes)."""
    inf3 = wp.vec3(INF, INF, INF)
    lar = BinF()
    lcn = BinI()
    best = INF
    best_a = int(0)
    best_b = int(-1)
    best_nl = int(0)
    for a in range(3):
        if scale[a] == 0.0:
            continue  # all centroids on one plane: no bin split on this axis
        o = off + a * nb
        # left sweep: area and count of bins [0, b]
        alo = inf3
        ahi = -inf3
        acc = int(0)
        for b in range(nb - 1):
            acc += cnt[o + b]
            alo = vmin(alo, blo[o + b])
            ahi = vmax(ahi, bhi[o + b])
            lcn[b] = acc
            lar[b] = 0.0
            if acc > 0:
                lar[b] = half_area(alo, ahi)
        # right sweep evaluates the plane between bins b-1 and b
        alo = inf3
        ahi = -inf3
        acc = int(0)
        for i in range(nb - 1):
            b = nb - 1 - i
            acc += cnt[o + b]
            alo = vmin(alo, blo[o + b])
            ahi = vmax(ahi, bhi[o + b])
            nl = lcn[b - 1]
            if nl > 0 and acc > 0:
                cost = lar[b - 1] * float(nl) + half_area(alo, ahi) * float(acc)
                if cost < best:
                    best = cost
                    best_a = a
                    best_b = b - 1
                    best_nl = nl
    llo = inf3
    lhi = -inf3
    rlo = inf3
    rhi = -inf3
    if best_b >= 0:
        o = off + best_a * nb
        for b in range(nb):
            if b <= best_b:
                llo = vmin(llo, blo[o + b])
                lhi = vmax(lhi, bhi[o + b])
            else:
                rlo = vmin(rlo, blo[o + b])
                rhi = vmax(rhi, bhi[o + b])
    write_eval(kc, best, best_a, best_nl, best_b, llo, lhi, rlo, rhi, e_cost, e_axis, e_nleft, e_bin, e_box)


@wp.func
def bin_count(c: int, nbins: int) -> int:
    """Bins per axis of a node with c primitives (binning and side decisions must agree). About c / 2:
    small nodes' sweeps were ~20% of a build, and c bins instead of c / 2 made no measurable
    difference to the traversal (same SAH cost to 0.5%)."""
    return wp.min(nbins, wp.max((c + 1) // 2, 2))


@wp.func
def bin_setup(c: int, nbins: int, clo: wp.vec3, chi: wp.vec3, bin_axes: int):
    """(bins, per-axis scale) of a node with c primitives. bin_axes 1: only the axis of the largest
    centroid extent is binned (Wald 2007): the others get scale 0, which the binning and the sweep
    skip (as they skip an axis whose centroids all lie on one plane)."""
    nb = bin_count(c, nbins)
    scale = wp.vec3(bin_scale(clo[0], chi[0], nb), bin_scale(clo[1], chi[1], nb), bin_scale(clo[2], chi[2], nb))
    if bin_axes == 1:
        k = dominant_axis(chi - clo)
        scale = wp.vec3(wp.where(k == 0, scale[0], 0.0), wp.where(k == 1, scale[1], 0.0),
                        wp.where(k == 2, scale[2], 0.0))
    return nb, scale


@wp.func
def eval_range(kc: int, s: int, c: int, nbins: int, bin_axes: int, clo: wp.vec3, chi: wp.vec3,
               slo: wp.array(dtype=wp.vec3),
               shi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float), e_axis: wp.array(dtype=int),
               e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int), e_box: wp.array(dtype=wp.vec3)):
    """Bins the slots [s, s + c) on the binned axes in one pass, then sweeps them."""
    inf3 = wp.vec3(INF, INF, INF)
    st = bin_setup(c, nbins, clo, chi, bin_axes)
    nb = st[0]
    scale = st[1]
    cnt = BinI3()
    blo = BinB3()
    bhi = BinB3()
    for b in range(3 * nb):
        blo[b] = inf3
        bhi[b] = -inf3
    for p in range(s, s + c):
        lo = slo[p]
        hi = shi[p]
        ce = centroid(lo, hi)
        for a in range(3):
            if scale[a] != 0.0:  # the sweep skips the other axes
                b = a * nb + bin_of(ce[a], clo[a], scale[a], nb)
                cnt[b] = cnt[b] + 1
                blo[b] = vmin(blo[b], lo)
                bhi[b] = vmax(bhi[b], hi)
    sweep_bins(kc, cnt, blo, bhi, 0, nb, scale, e_cost, e_axis, e_nleft, e_bin, e_box)


@wp.func
def needs_eval(c: int, max_leaf: int, cost_ratio: float) -> bool:
    return c > 1 and not obvious_leaf(c, max_leaf, cost_ratio)


@wp.func
def no_split(kc: int, e_cost: wp.array(dtype=float), e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int),
             e_bin: wp.array(dtype=int), e_box: wp.array(dtype=wp.vec3)):
    inf3 = wp.vec3(INF, INF, INF)
    write_eval(kc, INF, 0, 0, -1, inf3, -inf3, inf3, -inf3, e_cost, e_axis, e_nleft, e_bin, e_box)


@wp.kernel
def eval_binned(lb: int, nbins: int, bin_axes: int, max_leaf: int, cost_ratio: float, n_start: wp.array(dtype=int),
                n_count: wp.array(dtype=int), n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3),
                slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float),
                e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int),
                e_box: wp.array(dtype=wp.vec3)):
    """Thread per node: binned SAH evaluation (with one slice only the root level: later levels
    are evaluated by partition_binned while it writes the children's slots)."""
    k = wp.tid()
    n = lb + k
    c = n_count[n]
    if needs_eval(c, max_leaf, cost_ratio):
        eval_range(k, n_start[n], c, nbins, bin_axes, n_clo[n], n_chi[n], slo, shi, e_cost, e_axis, e_nleft, e_bin,
                   e_box)
    else:
        no_split(k, e_cost, e_axis, e_nleft, e_bin, e_box)


@wp.func
def range_box(slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3), begin: int, end: int):
    lo = wp.vec3(INF, INF, INF)
    hi = wp.vec3(-INF, -INF, -INF)
    for p in range(begin, end):
        lo = vmin(lo, slo[p])
        hi = vmax(hi, shi[p])
    return lo, hi


@wp.kernel
def eval_sweep(lb: int, num: int, n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
               slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3), right_area: wp.array(dtype=float),
               e_cost: wp.array(dtype=float), e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int),
               e_bin: wp.array(dtype=int), e_box: wp.array(dtype=wp.vec3)):
    """Thread per node: the plane sweep over the node's centroid-sorted list on each axis (every
    object boundary is a candidate: exact SAH). right_area[axis * num + p] holds the area of slots
    [p, end) from the right-to-left pass."""
    k = wp.tid()
    n = lb + k
    inf3 = wp.vec3(INF, INF, INF)
    c = n_count[n]
    if c <= 1:
        write_eval(k, INF, 0, 0, -1, inf3, -inf3, inf3, -inf3, e_cost, e_axis, e_nleft, e_bin, e_box)
        return
    s = n_start[n]
    best = INF
    best_a = int(0)
    best_nl = int(0)
    for axis in range(3):
        base = axis * num
        alo = inf3
        ahi = -inf3
        for i in range(c):
            p = s + c - 1 - i
            alo = vmin(alo, slo[base + p])
            ahi = vmax(ahi, shi[base + p])
            right_area[base + p] = half_area(alo, ahi)
        alo = inf3
        ahi = -inf3
        for i in range(1, c):
            alo = vmin(alo, slo[base + s + i - 1])
            ahi = vmax(ahi, shi[base + s + i - 1])
            cost = half_area(alo, ahi) * float(i) + right_area[base + s + i] * float(c - i)
            # ties go to the more balanced split (identical boxes would otherwise peel one at a time)
            if cost < best or (cost == best and axis == best_a and wp.abs(2 * i - c) < wp.abs(2 * best_nl - c)):
                best = cost
                best_a = axis
                best_nl = i
    base = best_a * num
    lb_ = range_box(slo, shi, base + s, base + s + best_nl)
    rb_ = range_box(slo, shi, base + s + best_nl, base + s + c)
    write_eval(k, best, best_a, best_nl, -1, lb_[0], lb_[1], rb_[0], rb_[1], e_cost, e_axis, e_nleft, e_bin, e_box)


@wp.kernel
def eval_median(lb: int, num: int, n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
                n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3), slo: wp.array(dtype=wp.vec3),
                shi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float),
                e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int),
                e_box: wp.array(dtype=wp.vec3)):
    """Thread per node: the centroid median on the longest centroid axis, with its SAH cost (for
    the stopping rule) and child boxes."""
    k = wp.tid()
    n = lb + k
    inf3 = wp.vec3(INF, INF, INF)
    c = n_count[n]
    if c <= 1:
        write_eval(k, INF, 0, 0, -1, inf3, -inf3, inf3, -inf3, e_cost, e_axis, e_nleft, e_bin, e_box)
        return
    axis = longest_axis(n_chi[n] - n_clo[n])
    s = n_start[n]
    nl = c // 2
    base = axis * num
    lb_ = range_box(slo, shi, base + s, base + s + nl)
    rb_ = range_box(slo, shi, base + s + nl, base + s + c)
    cost = half_area(lb_[0], lb_[1]) * float(nl) + half_area(rb_[0], rb_[1]) * float(c - nl)
    write_eval(k, cost, axis, nl, -1, lb_[0], lb_[1], rb_[0], rb_[1], e_cost, e_axis, e_nleft, e_bin, e_box)


@wp.func
def longest_axis(ext: wp.vec3) -> int:
    a = int(0)
    if ext[1] > ext[a]:
        a = 1
    if ext[2] > ext[a]:
        a = 2
    return a


@wp.func
def split_one(k: int, lb: int, m: int, level: int, max_depth: int, max_leaf: int, cost_ratio: float, bin_rule: int,
                nlists: int,
                n_count: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3), n_hi: wp.array(dtype=wp.vec3),
                n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float),
                e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int),
                s_rule: wp.array(dtype=int), s_axis: wp.array(dtype=int), s_nleft: wp.array(dtype=int),
                s_bin: wp.array(dtype=int), do_split: wp.array(dtype=int)):
    """The stopping rule (leaf cost c*Ci vs Ct + Ci*(nL*AL + nR*AR)/A, Ct = 1, Ci = cost_ratio, leaves
    at most max_leaf) and the depth guarantee: an SAH split is taken only if balanced halving can
    still finish every child by max_depth; otherwise (or without a useful plane) halve by index."""
    n = lb + k
    c = n_count[n]
    rule = RULE_LEAF
    axis = int(0)
    nleft = int(0)
    sbin = int(-1)
    if c > 1 and not (c <= max_leaf and level >= max_depth) and not obvious_leaf(c, max_leaf, cost_ratio):
        best = e_cost[k]
        nl = e_nleft[k]
        axis = e_axis[k]
        ok = best < INF and nl > 0 and nl < c
        if ok:
            if level + 1 + depth_need(wp.max(nl, c - nl), max_leaf) > max_depth:
                ok = False
        area = half_area(n_lo[n], n_hi[n])
        if ok and not (best < area * float(c) * 0.99999):
            ok = False  # both children as large as the node (identical boxes): no SAH gain, halve instead
        split_cost = 1.0 + cost_ratio * float(c)
        if ok and area > 0.0:
            split_cost = 1.0 + cost_ratio * best / area
        leaf_cost = cost_ratio * float(c)
        if c <= max_leaf and (leaf_cost <= split_cost or not ok):
            rule = RULE_LEAF
        elif ok:
            nleft = nl
            if bin_rule != 0:
                rule = RULE_BIN
                sbin = e_bin[k]
            else:
                rule = RULE_INDEX
        else:
            # fallback by index: halves in the longest centroid axis' order (any order with one list)
            rule = RULE_HALVE
            nleft = c // 2
            axis = longest_axis(n_chi[n] - n_clo[n])
    if rule == RULE_HALVE and nlists == 1:
        axis = 0
    s_rule[k] = rule
    s_axis[k] = axis
    s_nleft[k] = nleft
    s_bin[k] = sbin
    if rule == RULE_LEAF:
        do_split[k] = 0
    else:
        do_split[k] = 1


@wp.kernel
def split_nodes(lb: int, m: int, level: int, max_depth: int, max_leaf: int, cost_ratio: float, bin_rule: int,
                nlists: int,
                n_count: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3), n_hi: wp.array(dtype=wp.vec3),
                n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float),
                e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int),
                s_rule: wp.array(dtype=int), s_axis: wp.array(dtype=int), s_nleft: wp.array(dtype=int),
                s_bin: wp.array(dtype=int), do_split: wp.array(dtype=int)):
    k = wp.tid()
    if k == 0:
        do_split[m] = 0  # the scan's end: the total of splits
    split_one(k, lb, m, level, max_depth, max_leaf, cost_ratio, bin_rule, nlists, n_count, n_lo, n_hi, n_clo, n_chi,
              e_cost, e_axis, e_nleft, e_bin, s_rule, s_axis, s_nleft, s_bin, do_split)


@wp.kernel
def scan_splits(m: int, do_split: wp.array(dtype=int), child_off: wp.array(dtype=int)):
    """One thread: exclusive scan of the split flags, total at [m] (a replayed launch is cheaper
    than a scan call on small CPU levels; the GPU path uses wp.utils.array_scan)."""
    acc = int(0)
    for k in range(m):
        child_off[k] = acc
        acc += do_split[k]
    child_off[m] = acc


@wp.func
def emit_one(k: int, lb: int, le: int, n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
             n_child: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3), n_hi: wp.array(dtype=wp.vec3),
             n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3), do_split: wp.array(dtype=int),
             child_off: wp.array(dtype=int), s_rule: wp.array(dtype=int), s_nleft: wp.array(dtype=int),
             e_box: wp.array(dtype=wp.vec3)):
    """Allocates the two children (adjacent) and sets their boxes from the evaluated split. Their
    centroid bounds are the parent's clipped to the child box: conservative, which is all binning
    needs. Halved nodes get their bounds from halve_bounds after the partition."""
    n = lb + k
    if do_split[k] == 0:
        n_child[n] = -1
        return
    left = le + 2 * child_off[k]
    n_child[n] = left
    s = n_start[n]
    c = n_count[n]
    nl = s_nleft[k]
    halve = s_rule[k] == RULE_HALVE
    clo = n_clo[n]
    chi = n_chi[n]
    for j in range(2):
        m = left + j
        if j == 0:
            n_start[m] = s
            n_count[m] = nl
        else:
            n_start[m] = s + nl
            n_count[m] = c - nl
        n_child[m] = -1
        if halve:
            n_lo[m] = wp.vec3(INF, INF, INF)
            n_hi[m] = wp.vec3(-INF, -INF, -INF)
        else:
            lo = e_box[4 * k + 2 * j]
            hi = e_box[4 * k + 2 * j + 1]
            n_lo[m] = lo
            n_hi[m] = hi
            n_clo[m] = vmax(clo, lo)
            n_chi[m] = vmin(chi, hi)


@wp.kernel
def emit_children(lb: int, le: int, n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
                  n_child: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3), n_hi: wp.array(dtype=wp.vec3),
                  n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3), do_split: wp.array(dtype=int),
                  child_off: wp.array(dtype=int), s_rule: wp.array(dtype=int), s_nleft: wp.array(dtype=int),
                  e_box: wp.array(dtype=wp.vec3)):
    emit_one(wp.tid(), lb, le, n_start, n_count, n_child, n_lo, n_hi, n_clo, n_chi, do_split, child_off, s_rule,
             s_nleft, e_box)


@wp.kernel
def split_level_serial(lb: int, le: int, m: int, level: int, max_depth: int, max_leaf: int, cost_ratio: float,
                       bin_rule: int, nlists: int, n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
                       n_child: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3), n_hi: wp.array(dtype=wp.vec3),
                       n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float),
                       e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int),
                       e_box: wp.array(dtype=wp.vec3), s_rule: wp.array(dtype=int), s_axis: wp.array(dtype=int),
                       s_nleft: wp.array(dtype=int), s_bin: wp.array(dtype=int), do_split: wp.array(dtype=int),
                       child_off: wp.array(dtype=int)):
    """One thread (CPU, where a launch runs on one thread anyway): split_nodes, the scan and
    emit_children of a whole level in one launch instead of three."""
    acc = int(0)
    for k in range(m):
        split_one(k, lb, m, level, max_depth, max_leaf, cost_ratio, bin_rule, nlists, n_count, n_lo, n_hi, n_clo,
                  n_chi, e_cost, e_axis, e_nleft, e_bin, s_rule, s_axis, s_nleft, s_bin, do_split)
        child_off[k] = acc
        acc += do_split[k]
        emit_one(k, lb, le, n_start, n_count, n_child, n_lo, n_hi, n_clo, n_chi, do_split, child_off, s_rule,
                 s_nleft, e_box)
    child_off[m] = acc


@wp.func
def halve_child_bounds(left: int, n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
                       slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3), n_lo: wp.array(dtype=wp.vec3),
                       n_hi: wp.array(dtype=wp.vec3), n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3)):
    """Exact bounds of the two children of a halved node (the rare fallback), from the partitioned
    slots."""
    for j in range(2):
        m = left + j
        lo = wp.vec3(INF, INF, INF)
        hi = wp.vec3(-INF, -INF, -INF)
        clo = wp.vec3(INF, INF, INF)
        chi = wp.vec3(-INF, -INF, -INF)
        s = n_start[m]
        for p in range(s, s + n_count[m]):
            lo = vmin(lo, slo[p])
            hi = vmax(hi, shi[p])
            ce = centroid(slo[p], shi[p])
            clo = vmin(clo, ce)
            chi = vmax(chi, ce)
        n_lo[m] = lo
        n_hi[m] = hi
        n_clo[m] = clo
        n_chi[m] = chi


@wp.kernel
def halve_bounds(lb: int, s_rule: wp.array(dtype=int), n_child: wp.array(dtype=int), n_start: wp.array(dtype=int),
                 n_count: wp.array(dtype=int), slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3),
                 n_lo: wp.array(dtype=wp.vec3), n_hi: wp.array(dtype=wp.vec3), n_clo: wp.array(dtype=wp.vec3),
                 n_chi: wp.array(dtype=wp.vec3)):
    """With several slices per node (the scatter does this itself with one)."""
    k = wp.tid()
    if s_rule[k] == RULE_HALVE:
        halve_child_bounds(n_child[lb + k], n_start, n_count, slo, shi, n_lo, n_hi, n_clo, n_chi)


@wp.func
def slice_range(s: int, c: int, sl: int, nslices: int):
    return wp.vec2i(s + c * sl // nslices, s + c * (sl + 1) // nslices)


@wp.struct
class SideRule:
    """Everything that decides a primitive's side in one node (see side_of)."""

    rule: int
    start: int
    nleft: int
    axis: int
    clo: float
    scale: float
    nb: int
    sbin: int


@wp.func
def side_rule(k: int, n: int, nbins: int, n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
              n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3), s_rule: wp.array(dtype=int),
              s_axis: wp.array(dtype=int), s_nleft: wp.array(dtype=int), s_bin: wp.array(dtype=int)) -> SideRule:
    r = SideRule()
    r.rule = s_rule[k]
    r.start = n_start[n]
    r.nleft = s_nleft[k]
    r.axis = s_axis[k]
    r.sbin = s_bin[k]
    # the same bin count and scale as eval_binned, so the bins are bit-identical
    r.nb = bin_count(n_count[n], nbins)
    r.clo = n_clo[n][r.axis]
    r.scale = bin_scale(r.clo, n_chi[n][r.axis], r.nb)
    return r


@wp.func
def side_of_c(r: SideRule, p: int, ce: wp.vec3) -> bool:
    """True if the primitive in slot p (of the rule's list, box centre ce) goes left."""
    if r.rule == RULE_BIN:
        return bin_of(ce[r.axis], r.clo, r.scale, r.nb) <= r.sbin
    return p - r.start < r.nleft


@wp.func
def side_of(r: SideRule, p: int, lo: wp.vec3, hi: wp.vec3) -> int:
    """1 if the primitive in slot p (of the rule's list, with box lo, hi) goes left."""
    if r.rule == RULE_BIN:
        if bin_of(centroid(lo, hi)[r.axis], r.clo, r.scale, r.nb) <= r.sbin:
            return 1
        return 0
    if p - r.start < r.nleft:
        return 1
    return 0


@wp.kernel
def mark_sides(lb: int, num: int, nbins: int, nslices: int, n_start: wp.array(dtype=int),
               n_count: wp.array(dtype=int), n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3),
               s_rule: wp.array(dtype=int), s_axis: wp.array(dtype=int), s_nleft: wp.array(dtype=int),
               s_bin: wp.array(dtype=int), lists: wp.array(dtype=int), slo: wp.array(dtype=wp.vec3),
               shi: wp.array(dtype=wp.vec3), side: wp.array(dtype=int)):
    """Thread (node, slice), three lists: side[prim] from the rule on its list (the split axis'
    list for index rules), so that all three lists partition the same way."""
    t = wp.tid()
    k = t // nslices
    sl = t - k * nslices
    if s_rule[k] == RULE_LEAF:
        return
    n = lb + k
    r = side_rule(k, n, nbins, n_start, n_count, n_clo, n_chi, s_rule, s_axis, s_nleft, s_bin)
    rg = slice_range(r.start, n_count[n], sl, nslices)
    base = 0
    if r.rule != RULE_BIN:
        base = r.axis * num
    for p in range(rg[0], rg[1]):
        prim = lists[base + p]
        side[prim] = side_of(r, p, slo[base + p], shi[base + p])


@wp.func
def side_at(inline_side: int, r: SideRule, p: int, prim: int, lo: wp.vec3, hi: wp.vec3,
            side: wp.array(dtype=int)) -> int:
    # one list: the rule applies to the slot directly; three lists: mark_sides stored it per prim
    if inline_side != 0:
        return side_of(r, p, lo, hi)
    return side[prim]


@wp.kernel
def count_left(lb: int, base: int, nbins: int, nslices: int, inline_side: int, n_start: wp.array(dtype=int),
               n_count: wp.array(dtype=int), n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3),
               s_rule: wp.array(dtype=int), s_axis: wp.array(dtype=int), s_nleft: wp.array(dtype=int),
               s_bin: wp.array(dtype=int), lists: wp.array(dtype=int), slo: wp.array(dtype=wp.vec3),
               shi: wp.array(dtype=wp.vec3), side: wp.array(dtype=int), slice_left: wp.array(dtype=int)):
    t = wp.tid()
    k = t // nslices
    sl = t - k * nslices
    slice_left[t] = 0
    if s_rule[k] == RULE_LEAF:
        return
    n = lb + k
    r = side_rule(k, n, nbins, n_start, n_count, n_clo, n_chi, s_rule, s_axis, s_nleft, s_bin)
    rg = slice_range(r.start, n_count[n], sl, nslices)
    acc = int(0)
    for p in range(rg[0], rg[1]):
        acc += side_at(inline_side, r, p, lists[base + p], slo[base + p], shi[base + p], side)
    slice_left[t] = acc


@wp.kernel
def scatter_sides(lb: int, base: int, nbins: int, nslices: int, inline_side: int, n_start: wp.array(dtype=int),
                  n_count: wp.array(dtype=int), n_child: wp.array(dtype=int), n_clo: wp.array(dtype=wp.vec3),
                  n_chi: wp.array(dtype=wp.vec3), s_rule: wp.array(dtype=int), s_axis: wp.array(dtype=int),
                  s_nleft: wp.array(dtype=int), s_bin: wp.array(dtype=int), slice_off: wp.array(dtype=int),
                  lists: wp.array(dtype=int), slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3),
                  side: wp.array(dtype=int), out: wp.array(dtype=int), out_lo: wp.array(dtype=wp.vec3),
                  out_hi: wp.array(dtype=wp.vec3), n_lo: wp.array(dtype=wp.vec3), n_hi: wp.array(dtype=wp.vec3)):
    """Thread (node, slice): the stable partition from lists into out (the lists ping-pong between
    levels; a leaf's slots stay in the buffer of its level). A slice's left rank starts at its
    exclusive scan offset within the node (slice_off; 0 with one slice)."""
    t = wp.tid()
    k = t // nslices
    sl = t - k * nslices
    if s_rule[k] == RULE_LEAF:
        return
    n = lb + k
    r = side_rule(k, n, nbins, n_start, n_count, n_clo, n_chi, s_rule, s_axis, s_nleft, s_bin)
    s = r.start
    rg = slice_range(s, n_count[n], sl, nslices)
    nl = r.nleft
    lrank = int(0)
    if nslices > 1:
        lrank = slice_off[t] - slice_off[k * nslices]
    rrank = (rg[0] - s) - lrank
    for p in range(rg[0], rg[1]):
        prim = lists[base + p]
        lo = slo[base + p]
        hi = shi[base + p]
        q = base + s + nl + rrank
        if side_at(inline_side, r, p, prim, lo, hi, side) != 0:
            q = base + s + lrank
            lrank += 1
        else:
            rrank += 1
        out[q] = prim
        out_lo[q] = lo
        out_hi[q] = hi
    if nslices == 1 and base == 0 and r.rule == RULE_HALVE:
        halve_child_bounds(n_child[n], n_start, n_count, out_lo, out_hi, n_lo, n_hi, n_clo, n_chi)


@wp.kernel
def partition_binned(lb: int, nbins: int, bin_axes: int, max_leaf: int, cost_ratio: float, n_start: wp.array(dtype=int),
                     n_count: wp.array(dtype=int), n_child: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3),
                     n_hi: wp.array(dtype=wp.vec3), n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3),
                     s_rule: wp.array(dtype=int), s_axis: wp.array(dtype=int), s_nleft: wp.array(dtype=int),
                     s_bin: wp.array(dtype=int), child_off: wp.array(dtype=int), lists: wp.array(dtype=int),
                     slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3), out: wp.array(dtype=int),
                     out_lo: wp.array(dtype=wp.vec3), out_hi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float),
                     e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int),
                     e_box: wp.array(dtype=wp.vec3), first: int, stride: int):
    """Thread per node, one list (binned_sah on one slice): the stable partition into out, and in
    the same pass over the primitives the binning of both children (their conservative centroid
    bounds are known from emit_children), so the next level needs no separate evaluation pass.
    The children's evaluations go to the next level's slots 2 * child_off + j. Nodes first,
    first + stride, ... of the level (one launch per host thread: the nodes write disjoint ranges)."""
    k = first + wp.tid() * stride
    rule = s_rule[k]
    if rule == RULE_LEAF:
        return
    n = lb + k
    r = side_rule(k, n, nbins, n_start, n_count, n_clo, n_chi, s_rule, s_axis, s_nleft, s_bin)
    s = r.start
    c = n_count[n]
    nl = r.nleft
    left = n_child[n]
    kc = 2 * child_off[k]
    inf3 = wp.vec3(INF, INF, INF)
    need0 = needs_eval(nl, max_leaf, cost_ratio) and rule != RULE_HALVE
    need1 = needs_eval(c - nl, max_leaf, cost_ratio) and rule != RULE_HALVE
    clo0 = n_clo[left]
    clo1 = n_clo[left + 1]
    st0 = bin_setup(nl, nbins, clo0, n_chi[left], bin_axes)
    st1 = bin_setup(c - nl, nbins, clo1, n_chi[left + 1], bin_axes)
    nb0 = st0[0]
    nb1 = st1[0]
    sc0 = st0[1]
    sc1 = st1[1]
    cnt0 = BinI3()
    blo0 = BinB3()
    bhi0 = BinB3()
    cnt1 = BinI3()
    blo1 = BinB3()
    bhi1 = BinB3()
    for b in range(3 * nb0):
        blo0[b] = inf3
        bhi0[b] = -inf3
    for b in range(3 * nb1):
        blo1[b] = inf3
        bhi1[b] = -inf3
    lrank = int(0)
    rrank = int(0)
    for p in range(s, s + c):
        prim = lists[p]
        lo = slo[p]
        hi = shi[p]
        q = int(0)
        ce = centroid(lo, hi)
        go_left = side_of_c(r, p, ce)
        if go_left:
            q = s + lrank
            lrank += 1
        else:
            q = s + nl + rrank
            rrank += 1
        out[q] = prim
        out_lo[q] = lo
        out_hi[q] = hi
        if go_left and need0:
            for a in range(3):
                if sc0[a] != 0.0:  # the sweep skips the other axes
                    b = a * nb0 + bin_of(ce[a], clo0[a], sc0[a], nb0)
                    cnt0[b] = cnt0[b] + 1
                    blo0[b] = vmin(blo0[b], lo)
                    bhi0[b] = vmax(bhi0[b], hi)
        elif not go_left and need1:
            for a in range(3):
                if sc1[a] != 0.0:
                    b = a * nb1 + bin_of(ce[a], clo1[a], sc1[a], nb1)
                    cnt1[b] = cnt1[b] + 1
                    blo1[b] = vmin(blo1[b], lo)
                    bhi1[b] = vmax(bhi1[b], hi)
    if rule == RULE_HALVE:
        # the fallback: exact child bounds first, then a second pass evaluates the children
        halve_child_bounds(left, n_start, n_count, out_lo, out_hi, n_lo, n_hi, n_clo, n_chi)
        for j in range(2):
            cj = n_count[left + j]
            if needs_eval(cj, max_leaf, cost_ratio):
                eval_range(kc + j, n_start[left + j], cj, nbins, bin_axes, n_clo[left + j], n_chi[left + j], out_lo,
                           out_hi,
                           e_cost, e_axis, e_nleft, e_bin, e_box)
            else:
                no_split(kc + j, e_cost, e_axis, e_nleft, e_bin, e_box)
        return
    if need0:
        sweep_bins(kc, cnt0, blo0, bhi0, 0, nb0, sc0, e_cost, e_axis, e_nleft, e_bin, e_box)
    else:
        no_split(kc, e_cost, e_axis, e_nleft, e_bin, e_box)
    if need1:
        sweep_bins(kc + 1, cnt1, blo1, bhi1, 0, nb1, sc1, e_cost, e_axis, e_nleft, e_bin, e_box)
    else:
        no_split(kc + 1, e_cost, e_axis, e_nleft, e_bin, e_box)


# ---------------------------------------------------------------- depth-first reorder


@wp.kernel
def subtree_sizes(lb: int, n_child: wp.array(dtype=int), size: wp.array(dtype=int)):
    """One level, bottom-up: size = 1 + sizes of the two children."""
    n = lb + wp.tid()
    c = n_child[n]
    if c < 0:
        size[n] = 1
    else:
        size[n] = 1 + size[c] + size[c + 1]


@wp.func
def emit_node(n: int, n_child: wp.array(dtype=int), size: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3),
              n_hi: wp.array(dtype=wp.vec3), n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
              dfs: wp.array(dtype=int), level_list: wp.array(dtype=int), nodes: wp.array(dtype=BvhNode),
              order: wp.array(dtype=int)):
    """Node n, top-down (its dfs slot is set): the first child follows its parent,
    the second follows the first's subtree, and the node goes to its depth-first slot. The child
    with the larger surface goes first: the stackless walk visits it first, and it is the likelier
    occluder for any-hit rays. A leaf's primitives are copied from the list buffer of its level."""
    d = dfs[n]
    node = BvhNode()
    node.lo = n_lo[n]
    node.hi = n_hi[n]
    c = n_child[n]
    if c < 0:
        node.first = n_start[n]
        node.skip = -n_count[n]
        for j in range(node.first, node.first + n_count[n]):
            order[j] = level_list[j]
    else:
        a = c
        b = c + 1
        if half_area(n_lo[b], n_hi[b]) > half_area(n_lo[a], n_hi[a]):
            a = c + 1
            b = c
        dfs[a] = d + 1
        dfs[b] = d + 1 + size[a]
        node.first = d + 1 + size[a]  # the second child
        node.skip = d + size[n]
    nodes[d] = node


@wp.kernel
def emit_level(lb: int, n_child: wp.array(dtype=int), size: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3),
               n_hi: wp.array(dtype=wp.vec3), n_start: wp.array(dtype=int), n_count: wp.array(dtype=int),
               dfs: wp.array(dtype=int), level_list: wp.array(dtype=int), nodes: wp.array(dtype=BvhNode),
               order: wp.array(dtype=int)):
    """One level, top-down."""
    emit_node(lb + wp.tid(), n_child, size, n_lo, n_hi, n_start, n_count, dfs, level_list, nodes, order)


@wp.kernel
def dfs_serial(num_nodes: int, level_end: wp.array(dtype=int), n_child: wp.array(dtype=int),
               size: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3), n_hi: wp.array(dtype=wp.vec3),
               n_start: wp.array(dtype=int), n_count: wp.array(dtype=int), dfs: wp.array(dtype=int),
               list0: wp.array(dtype=int), list1: wp.array(dtype=int), nodes: wp.array(dtype=BvhNode),
               order: wp.array(dtype=int)):
    """One thread (CPU): subtree_sizes and emit_level of all levels in two passes (children have
    larger breadth-first indices than their parents). Level L's leaves read list L % 2; level L
    ends at level_end[L]."""
    for i in range(num_nodes):
        nd = num_nodes - 1 - i
        c = n_child[nd]
        if c < 0:
            size[nd] = 1
        else:
            size[nd] = 1 + size[c] + size[c + 1]
    dfs[0] = 0
    level = int(0)
    for nd in range(num_nodes):
        while nd >= level_end[level]:
            level += 1
        if level % 2 == 0:
            emit_node(nd, n_child, size, n_lo, n_hi, n_start, n_count, dfs, list0, nodes, order)
        else:
            emit_node(nd, n_child, size, n_lo, n_hi, n_start, n_count, dfs, list1, nodes, order)


@wp.kernel
def reorder_tris(order: wp.array(dtype=int), src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    j = wp.tid()
    p = order[j]
    for k in range(3):
        dst[3 * j + k] = src[3 * p + k]


@wp.kernel
def tree_stats(nodes: wp.array(dtype=BvhNode), cost_ratio: float, sah: wp.array(dtype=float),
               leaf_hist: wp.array(dtype=int)):
    """SAH cost relative to the root's area: sum of A_n/A_root * (1 for interior, Ci*count for leaves)."""
    i = wp.tid()
    n = nodes[i]
    root = nodes[0]
    ar = half_area(root.lo, root.hi)
    a = half_area(n.lo, n.hi)
    rel = float(1.0)
    if ar > 0.0:
        rel = a / ar
    cnt = node_count(n)
    if cnt > 0:
        wp.atomic_add(sah, 0, rel * cost_ratio * float(cnt))
        wp.atomic_add(leaf_hist, cnt, 1)
    else:
        wp.atomic_add(sah, 0, rel)


# ---------------------------------------------------------------- 4-wide collapse


@wp.func
def leaf_ref(first: int, count: int, leaf_bits: int) -> int:
    """A leaf as one negative int: -1 - (first << leaf_bits | count - 1) (count >= 1)."""
    return -1 - ((first << leaf_bits) | (count - 1))


@wp.kernel
def collapse_costs(num_nodes: int, nodes: wp.array(dtype=BvhNode), cost_ratio: float, max_leaf: int,
                   sub_n: wp.array(dtype=int), sub_first: wp.array(dtype=int), height: wp.array(dtype=int),
                   fcost: wp.array(dtype=wp.vec4), fsplit: wp.array(dtype=wp.vec4i), leafwin: wp.array(dtype=int)):
    """One thread, bottom-up (children follow their parent in depth-first order): the SAH-optimal
    4-wide collapse of Ylitie, Karras, Laine 2017 (their 8-wide dynamic program, for 4). Costs are
    relative to the root's area, a wide node visit costs Ct = 1 and a triangle test Ci = cost_ratio:
      C(n) = min(leaf: A(n) Ci N(n) if N(n) <= max_leaf, node: A(n) Ct + G4(n)), the cost of n as one
             child slot of its parent (a wide leaf of all its triangles, or a wide node of its own);
      Gs(n) = min over j of F(left, j) + F(right, s - j): n opened, its two children sharing s slots;
      F(n, s) = min(C(n), Gs(n)) (F(n, 1) = C(n)): the cheapest way to cover n's subtree with at most
             s children of the wide node above.
    A wide leaf may merge a binary subtree: its slots are contiguous ([sub_first, + sub_n)), so the
    triangles stay in leaf order. fcost[n][s - 1] = F(n, s); fsplit[n][s - 1] = +j when opening n is
    cheaper for s slots, -j when not (j: the best share of the first child); leafwin[n] = 1 when C(n)
    is the leaf. height: binary subtree height (for the stack bound, see sah_children)."""
    ar = half_area(nodes[0].lo, nodes[0].hi)
    inv_ar = float(1.0)
    if ar > 0.0:
        inv_ar = 1.0 / ar
    for i in range(num_nodes):
        nd = num_nodes - 1 - i
        node = nodes[nd]
        a = half_area(node.lo, node.hi) * inv_ar
        if node.skip < 0:
            cnt = -node.skip
            sub_n[nd] = cnt
            sub_first[nd] = node.first
            height[nd] = 0
            cl = a * cost_ratio * float(cnt)
            fcost[nd] = wp.vec4(cl)
            fsplit[nd] = wp.vec4i(0)
            leafwin[nd] = 1
        else:
            l = nd + 1
            r = node.first
            n = sub_n[l] + sub_n[r]
            sub_n[nd] = n
            sub_first[nd] = wp.min(sub_first[l], sub_first[r])
            height[nd] = 1 + wp.max(height[l], height[r])
            fl = fcost[l]
            fr = fcost[r]
            g2 = fl[0] + fr[0]
            g3 = fl[0] + fr[1]
            j3 = int(1)
            if fl[1] + fr[0] < g3:
                g3 = fl[1] + fr[0]
                j3 = 2
            g4 = fl[0] + fr[2]
            j4 = int(1)
            if fl[1] + fr[1] < g4:
                g4 = fl[1] + fr[1]
                j4 = 2
            if fl[2] + fr[0] < g4:
                g4 = fl[2] + fr[0]
                j4 = 3
            cn = a + g4
            cl = float(INF)
            if n <= max_leaf:
                cl = a * cost_ratio * float(n)
            cc = wp.min(cn, cl)
            leafwin[nd] = wp.where(cl <= cn, 1, 0)
            fcost[nd] = wp.vec4(cc, wp.min(cc, g2), wp.min(cc, g3), wp.min(cc, g4))
            fsplit[nd] = wp.vec4i(0, wp.where(g2 < cc, 1, -1), wp.where(g3 < cc, j3, -j3), wp.where(g4 < cc, j4, -j4))


@wp.func
def sah_roots(nodes: wp.array(dtype=BvhNode), fsplit: wp.array(dtype=wp.vec4i), b: int, s: int):
    """The children (binary nodes, at most s) of the wide node made from binary node b: b opened into
    s slots, following the cost program's choices down (a node is opened again while that is
    cheaper for its share of the slots). Depth-first order, the first child first."""
    roots = wp.vec4i(-1)
    m = int(0)
    st_n = wp.vec4i(0)
    st_s = wp.vec4i(0)
    j = wp.abs(fsplit[b][s - 1])
    # right part pushed first: the first child's roots come first
    st_n[0] = nodes[b].first
    st_s[0] = s - j
    st_n[1] = b + 1
    st_s[1] = j
    sp = int(2)
    while sp > 0:
        sp -= 1
        c = st_n[sp]
        t = st_s[sp]
        jj = int(0)
        if t > 1:
            jj = fsplit[c][t - 1]
        if jj <= 0:
            roots[m] = c
            m += 1
        else:
            st_n[sp] = nodes[c].first
            st_s[sp] = t - jj
            st_n[sp + 1] = c + 1
            st_s[sp + 1] = jj
            sp += 2
    return roots, m


@wp.func
def sah_children(nodes: wp.array(dtype=BvhNode), fsplit: wp.array(dtype=wp.vec4i), height: wp.array(dtype=int),
                 leafwin: wp.array(dtype=int), b: int, pend: int):
    """sah_roots with the most slots (4, 3, 2) that keep the traversal stack bounded. pend entries
    may lie on traverse_wide4's stack below this node; with m children each child has
    pend + m - 1 below it. Invariant: every wide node made from binary node c with pend p has
    p + height(c) <= WIDE_STACK_SIZE (true at the root: height <= max_depth <= 64). Two slots
    (b's own children, pend + 1 + height(child) <= pend + height(b)) always keep it; more are
    used only if every child that becomes a wide node keeps it and the stack holds the leaves'
    pend + m - 1. So the stack never overflows. On the shared scenes the bound does not bind (the
    trees are identical with a 96-entry bound; the largest need is 61, the 1M-triangle kitchen);
    a long chain of small subtrees makes it bind (tests/test_bvh.py)."""
    roots = wp.vec4i(-1)
    m = int(0)
    for i in range(3):
        s = 4 - i
        roots, m = sah_roots(nodes, fsplit, b, s)
        ok = True
        for k in range(4):
            if k < m:
                hk = height[roots[k]]
                if leafwin[roots[k]] != 0:
                    hk = 0
                if pend + m - 1 + hk > WIDE_STACK_SIZE:
                    ok = False
        if ok:
            break
    return roots, m


@wp.kernel
def collapse4_sah_serial(nodes: wp.array(dtype=BvhNode), fsplit: wp.array(dtype=wp.vec4i),
                         height: wp.array(dtype=int), leafwin: wp.array(dtype=int), sub_n: wp.array(dtype=int),
                         sub_first: wp.array(dtype=int), leaf_bits: int, wnodes: wp.array(dtype=Bvh4Node),
                         src: wp.array(dtype=int), pend: wp.array(dtype=int), wdepth: wp.array(dtype=int),
                         stack: wp.array(dtype=int), info: wp.array(dtype=int)):
    """One thread, top-down: the wide nodes chosen by collapse_costs. A wide node's interior children
    are allocated together (adjacent records) when it is made, and made depth-first (the first
    child next), so a subtree's nodes stay close. Child boxes are the binary nodes' boxes, copied:
    the wide traversal tests exactly the boxes the binary one tests. A child whose best cost is a
    leaf becomes a wide leaf of its whole binary subtree's slots. A root that is best as a leaf (a
    small scene) gives a root node with that one leaf. pend[w]: the stack entries that may lie
    below wide node w while it is current (see sah_children); wdepth: its depth.
    info = (wide nodes, stack need = max(pend[w] + children - 1), depth, leaves, children total).
    (One thread: a wide node is made once and touched once; ~0.1 s for a million triangles. The
    CPU runs a launch on one thread anyway; a GPU would want one launch per level.)"""
    inf = float(INF)
    src[0] = 0
    pend[0] = 0
    wdepth[0] = 0
    nw = int(1)
    sp = int(1)
    stack[0] = 0
    need = int(0)
    depth = int(0)
    leaves = int(0)
    total = int(0)
    while sp > 0:
        sp -= 1
        w = stack[sp]
        b = src[w]
        ch = wp.vec4i(b, -1, -1, -1)
        m = int(1)
        if leafwin[b] == 0:
            ch, m = sah_children(nodes, fsplit, height, leafwin, b, pend[w])
        total += m
        # children by decreasing surface area: a two-hit visit breaks a tie of entry t (e.g. two
        # boxes around the origin, both entered at tmin) in this order, the larger box first (the
        # likelier occluder, as emit_node orders the binary children)
        for k in range(1, 4):
            if k < m:
                j = k
                while j > 0 and half_area(nodes[ch[j - 1]].lo, nodes[ch[j - 1]].hi) < half_area(nodes[ch[j]].lo,
                                                                                                 nodes[ch[j]].hi):
                    tmp = ch[j - 1]
                    ch[j - 1] = ch[j]
                    ch[j] = tmp
                    j -= 1
        node = Bvh4Node()
        lox = wp.vec4(inf)
        loy = wp.vec4(inf)
        loz = wp.vec4(inf)
        hix = wp.vec4(-inf)
        hiy = wp.vec4(-inf)
        hiz = wp.vec4(-inf)
        ref = wp.vec4i(-1)
        count = wp.vec4i(-1)
        first_new = nw
        for k in range(4):
            if k < m:
                c = ch[k]
                nc = nodes[c]
                lox[k] = nc.lo[0]
                loy[k] = nc.lo[1]
                loz[k] = nc.lo[2]
                hix[k] = nc.hi[0]
                hiy[k] = nc.hi[1]
                hiz[k] = nc.hi[2]
                if leafwin[c] != 0:
                    ref[k] = leaf_ref(sub_first[c], sub_n[c], leaf_bits)
                    count[k] = sub_n[c]
                    leaves += 1
                else:
                    cw = nw
                    nw += 1
                    src[cw] = c
                    pend[cw] = pend[w] + m - 1
                    wdepth[cw] = wdepth[w] + 1
                    depth = wp.max(depth, wdepth[cw])
                    ref[k] = cw
                    count[k] = 0
        need = wp.max(need, pend[w] + m - 1)
        for i in range(nw - first_new):
            stack[sp] = nw - 1 - i
            sp += 1
        node.lo_x = lox
        node.lo_y = loy
        node.lo_z = loz
        node.hi_x = hix
        node.hi_y = hiy
        node.hi_z = hiz
        node.ref = ref
        node.count = count
        wnodes[w] = node
    info[0] = nw
    info[1] = need
    info[2] = depth
    info[3] = leaves
    info[4] = total


@wp.kernel
def root_abs_max(nodes: wp.array(dtype=BvhNode), out: wp.array(dtype=float)):
    out[0] = box_abs_max(nodes[0].lo, nodes[0].hi)


@wp.kernel
def copy_wnodes(src: wp.array(dtype=Bvh4Node), dst: wp.array(dtype=Bvh4Node)):
    i = wp.tid()
    dst[i] = src[i]


# ---------------------------------------------------------------- refit
# Bounds recomputed bottom-up for moved vertices, topology kept. Children always have larger
# indices than their parent (binary: i + 1 and first; wide: allocated when the parent is made), so
# a reverse index order is bottom-up: one thread walks it on the CPU (a launch runs on one thread
# anyway); a GPU launches one level at a time, deepest first (order/begin from the host).


@wp.func
def slots_box(verts: wp.array(dtype=wp.vec3), prim_idx: wp.array(dtype=int), first: int, count: int):
    lo = wp.vec3(INF)
    hi = wp.vec3(-INF)
    for s in range(first, first + count):
        p = s  # verts in leaf-slot order (the watertight layout): read in order
        if prim_idx.shape[0] > 0:
            p = prim_idx[s]
        tlo, thi = tri_box(verts, p)
        lo = vmin(lo, tlo)
        hi = vmax(hi, thi)
    return lo, hi


@wp.func
def refit_binary_node(i: int, verts: wp.array(dtype=wp.vec3), prim_idx: wp.array(dtype=int),
                      nodes: wp.array(dtype=BvhNode)):
    n = nodes[i]
    if n.skip < 0:
        llo, lhi = slots_box(verts, prim_idx, n.first, -n.skip)
        n.lo = llo
        n.hi = lhi
    else:
        a = nodes[i + 1]
        c = nodes[n.first]
        n.lo = vmin(a.lo, c.lo)
        n.hi = vmax(a.hi, c.hi)
    nodes[i] = n


@wp.func
def refit_wide_node(w: int, verts: wp.array(dtype=wp.vec3), prim_idx: wp.array(dtype=int),
                    wnodes: wp.array(dtype=Bvh4Node), leaf_bits: int):
    """Child k's box: the union of its wide child's lanes, or of its leaf's triangles."""
    n = wnodes[w]
    for k in range(4):
        if n.count[k] >= 0:
            lo = wp.vec3(INF)
            hi = wp.vec3(-INF)
            r = n.ref[k]
            if r >= 0:
                c = wnodes[r]
                for j in range(4):
                    if c.count[j] >= 0:
                        lo = vmin(lo, wp.vec3(c.lo_x[j], c.lo_y[j], c.lo_z[j]))
                        hi = vmax(hi, wp.vec3(c.hi_x[j], c.hi_y[j], c.hi_z[j]))
            else:
                code = -1 - r
                lo, hi = slots_box(verts, prim_idx, code >> leaf_bits, (code & ((1 << leaf_bits) - 1)) + 1)
            n.lo_x[k] = lo[0]
            n.lo_y[k] = lo[1]
            n.lo_z[k] = lo[2]
            n.hi_x[k] = hi[0]
            n.hi_y[k] = hi[1]
            n.hi_z[k] = hi[2]
    wnodes[w] = n


@wp.kernel
def refit_binary_serial(num: int, verts: wp.array(dtype=wp.vec3), prim_idx: wp.array(dtype=int),
                        nodes: wp.array(dtype=BvhNode)):
    for k in range(num):
        refit_binary_node(num - 1 - k, verts, prim_idx, nodes)


@wp.kernel
def refit_binary_level(order: wp.array(dtype=int), begin: int, verts: wp.array(dtype=wp.vec3),
                       prim_idx: wp.array(dtype=int), nodes: wp.array(dtype=BvhNode)):
    refit_binary_node(order[begin + wp.tid()], verts, prim_idx, nodes)


@wp.kernel
def refit_wide_serial(num: int, verts: wp.array(dtype=wp.vec3), prim_idx: wp.array(dtype=int),
                      wnodes: wp.array(dtype=Bvh4Node), leaf_bits: int):
    for k in range(num):
        refit_wide_node(num - 1 - k, verts, prim_idx, wnodes, leaf_bits)


@wp.kernel
def refit_wide_level(order: wp.array(dtype=int), begin: int, verts: wp.array(dtype=wp.vec3),
                     prim_idx: wp.array(dtype=int), wnodes: wp.array(dtype=Bvh4Node), leaf_bits: int):
    refit_wide_node(order[begin + wp.tid()], verts, prim_idx, wnodes, leaf_bits)


@wp.kernel
def wide_root_box(wnodes: wp.array(dtype=Bvh4Node), out: wp.array(dtype=wp.vec3)):
    n = wnodes[0]
    lo = wp.vec3(INF)
    hi = wp.vec3(-INF)
    for j in range(4):
        if n.count[j] >= 0:
            lo = vmin(lo, wp.vec3(n.lo_x[j], n.lo_y[j], n.lo_z[j]))
            hi = vmax(hi, wp.vec3(n.hi_x[j], n.hi_y[j], n.hi_z[j]))
    out[0] = lo
    out[1] = hi


@wp.kernel
def wide_sah(wnodes: wp.array(dtype=Bvh4Node), root_area: float, cost_ratio: float, sah: wp.array(dtype=float)):
    """SAH cost of the 4-wide tree relative to the root's area: 1 per wide node visit (the root's
    included by the caller), cost_ratio per triangle of a leaf, each weighted by its box's area."""
    n = wnodes[wp.tid()]
    acc = float(0.0)
    for j in range(4):
        c = n.count[j]
        if c >= 0:
            a = half_area(wp.vec3(n.lo_x[j], n.lo_y[j], n.lo_z[j]), wp.vec3(n.hi_x[j], n.hi_y[j], n.hi_z[j]))
            if c == 0:
                acc += a
            else:
                acc += a * cost_ratio * float(c)
    wp.atomic_add(sah, 0, acc / root_area)


# ---------------------------------------------------------------- traversals


@wp.func
def test_leaf(h: BvhHandle, ray: Ray, node: BvhNode, tmin: float, best: Hit, any_hit: int) -> Hit:
    out = best
    for j in range(node.first, node.first - node.skip):
        out = test_prim(h.tris, ray, j, tmin, out)
        if any_hit != 0 and out.prim >= 0:
            return out
    return out


@wp.func
def finish(h: BvhHandle, best: Hit) -> Hit:
    out = best
    if out.prim >= 0:
        out.prim = h.prim_idx[out.prim]
    else:
        out.t = INF
    return out


@wp.func
def walk_range(h: BvhHandle, ray: Ray, begin: int, end: int, tmin: float, best: Hit, any_hit: int) -> Hit:
    """Stackless skip-pointer walk over the depth-first range [begin, end) (a whole subtree): a hit
    node goes to i + 1 (its first child, or past a leaf), a missed one to its skip. Indices only
    grow: it ends."""
    out = best
    i = begin
    while i < end:
        node = h.nodes[i]
        out.cost += 1
        b = ray_box(ray, node.lo, node.hi, tmin, out.t)
        if b[0] <= b[1]:
            if node.skip < 0:
                out = test_leaf(h, ray, node, tmin, out, any_hit)
                if any_hit != 0 and out.prim >= 0:
                    return out
            i = i + 1  # into the first child, or past a leaf
        else:
            i = node_skip(node, i)
    return out


@wp.func
def traverse_stackless(h: BvhHandle, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    best = empty_hit()
    best.t = tmax
    best = walk_range(h, ray, 0, h.num_nodes, tmin, best, any_hit)
    return finish(h, best)


def ordered_traversal(setup, enter):
    """The ordered-stack traversal of the binary tree for one node volume: ``setup(h, ray)`` is what
    the volume test needs per ray (computed once), ``enter(h, ray, pre, i, node, tmin, tmax) -> vec2``
    the (t0, t1) interval of node i's volume, empty (t0 > t1) when missed, conservative as ray_box.
    The box version (aabb_setup, aabb_enter) is traverse_ordered."""

    @wp.func
    def traverse(h: BvhHandle, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
        """Near child first; the far child goes on a local stack with its entry t, popped entries that
        start beyond the best hit are dropped. One push per level: depth <= STACK_SIZE suffices."""
        best = empty_hit()
        best.t = tmax
        if h.num_nodes == 0:  # a build without the binary nodes (only wide traversals selected)
            return finish(h, best)
        pre = setup(h, ray)
        root = h.nodes[0]
        best.cost += 1
        rb = enter(h, ray, pre, 0, root, tmin, tmax)
        if not (rb[0] <= rb[1]):
            return finish(h, best)
        st_i = StackI()
        st_t = StackF()
        sp = int(0)
        i = int(0)
        steps = int(0)
        done = bool(False)
        while steps < h.num_nodes:
            steps += 1
            node = h.nodes[i]
            nxt = int(-1)
            if node.skip < 0:
                best = test_leaf(h, ray, node, tmin, best, any_hit)
                if any_hit != 0 and best.prim >= 0:
                    return finish(h, best)
            else:
                l = i + 1
                r = node.first
                nl = h.nodes[l]
                nr = h.nodes[r]
                best.cost += 2
                bl = enter(h, ray, pre, l, nl, tmin, best.t)
                br = enter(h, ray, pre, r, nr, tmin, best.t)
                hl = bl[0] <= bl[1]
                hr = br[0] <= br[1]
                if hl and hr:
                    if bl[0] <= br[0]:
                        nxt = l
                        st_i[sp] = r
                        st_t[sp] = br[0]
                    else:
                        nxt = r
                        st_i[sp] = l
                        st_t[sp] = bl[0]
                    sp += 1
                elif hl:
                    nxt = l
                elif hr:
                    nxt = r
            while nxt < 0 and sp > 0:
                sp -= 1
                if st_t[sp] <= best.t * SLAB_PAD:  # the entry t is rounded: compare as ray_box does
                    nxt = st_i[sp]
            if nxt < 0:
                done = True
                break
            i = nxt
        if not done:
            best.capped = 1  # every node is visited at most once: never expected
        return finish(h, best)

    return traverse


@wp.func
def aabb_setup(h: BvhHandle, ray: Ray) -> int:
    return 0  # the box test's per-ray values are in the Ray already


@wp.func
def aabb_enter(h: BvhHandle, ray: Ray, pre: int, i: int, node: BvhNode, tmin: float, tmax: float) -> wp.vec2:
    return ray_box(ray, node.lo, node.hi, tmin, tmax)


traverse_ordered = ordered_traversal(aabb_setup, aabb_enter)


# ---------------------------------------------------------------- other node volumes (bounding_volume)
# The same binary tree (nodes, skip indices, leaves), each node also bounded by a sphere, a 14-DOP or
# an oriented box, which the ordered traversal tests instead of the box (sphere, obb: three slabs on
# the node's principal axes) or after it (dop14: the box is its three axis slabs, four diagonal slabs
# follow). Built from each node's slot range (a subtree's slots are contiguous, node_ranges_serial).
# Exact like ray_box: the volumes are rounded outwards to
# float32 at the build, the tests run in float64 and widen them by the triangle tests' position
# error (with_box_slack's e), and the t intervals come back rounded outwards.

DOP_AXES = wp.constant(4)  # the diagonals (1, 1, 1), (1, 1, -1), (1, -1, 1), (-1, 1, 1) (diag_proj)
F32_ROUND = wp.constant(2.0**-23)  # > float32's relative rounding error (2^-24)
TINY_ND = wp.constant(2.0**-40)  # a smaller n.d (diagonal, OBB axis) counts as 0 (as TINY_DIR)
F64_SLACK = wp.constant(2.0**-40)  # of |o - c|: the float64 sphere test's own rounding
OBB_SWEEPS = wp.constant(6)  # Jacobi sweeps of a 3x3 covariance: converged to float64 well before


@wp.func
def f32_down(x: wp.float64) -> float:
    """A float32 <= x: lowered by more than the conversion's rounding (1e-30: its absolute part near 0)."""
    return float(x - wp.abs(x) * wp.float64(F32_ROUND) - wp.float64(1.0e-30))


@wp.func
def f32_up(x: wp.float64) -> float:
    return float(x + wp.abs(x) * wp.float64(F32_ROUND) + wp.float64(1.0e-30))


@wp.func
def vec3d_of(v: wp.vec3) -> wp.vec3d:
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.func
def diag_proj(v: wp.vec3d) -> wp.vec4d:
    """v on the four diagonals (unnormalised: sums of float32 values, exact in float64 but for far
    apart exponents); the build and the traversal use this one function."""
    return wp.vec4d(v[0] + v[1] + v[2], v[0] + v[1] - v[2], v[0] - v[1] + v[2], -v[0] + v[1] + v[2])


@wp.kernel
def node_ranges_serial(num: int, nodes: wp.array(dtype=BvhNode), ranges: wp.array(dtype=wp.vec2i)):
    """One thread, bottom-up (children have larger indices): node i's subtree holds slots
    [ranges[i][0], ranges[i][1]); contiguous, but not in depth-first order (larger child first)."""
    for k in range(num):
        i = num - 1 - k
        n = nodes[i]
        if n.skip < 0:
            ranges[i] = wp.vec2i(n.first, n.first - n.skip)
        else:
            a = ranges[i + 1]
            b = ranges[n.first]
            ranges[i] = wp.vec2i(wp.min(a[0], b[0]), wp.max(a[1], b[1]))


@wp.func
def jacobi_rotate(a: wp.mat33d, v: wp.mat33d, p: int, q: int):
    """One Jacobi rotation zeroing a[p, q] of the symmetric a (Golub & Van Loan 8.5); v collects them."""
    apq = a[p, q]
    if apq == wp.float64(0.0):
        return a, v
    theta = (a[q, q] - a[p, p]) / (wp.float64(2.0) * apq)
    t = wp.float64(1.0) / (wp.abs(theta) + wp.sqrt(theta * theta + wp.float64(1.0)))  # 0 when theta^2 overflows
    if theta < wp.float64(0.0):
        t = -t
    c = wp.float64(1.0) / wp.sqrt(t * t + wp.float64(1.0))
    j = wp.identity(n=3, dtype=wp.float64)
    j[p, p] = c
    j[q, q] = c
    j[p, q] = t * c
    j[q, p] = -t * c
    return wp.mul(wp.transpose(j), wp.mul(a, j)), wp.mul(v, j)


@wp.func
def obb_axes(verts: wp.array(dtype=wp.vec3), prim_idx: wp.array(dtype=int), r: wp.vec2i, c: wp.vec3d) -> wp.mat33d:
    """Columns: the principal axes of the vertices of slots [r[0], r[1]) (covariance about c, cyclic
    Jacobi sweeps); any orthonormal frame is correct (the slabs are fitted to it), PCA makes it tight."""
    s1 = wp.vec3d()
    s2 = wp.mat33d()
    for s in range(r[0], r[1]):
        p = prim_idx[s]
        for k in range(3):
            x = vec3d_of(verts[3 * p + k]) - c
            s1 = s1 + x
            s2 = s2 + wp.outer(x, x)
    inv = wp.float64(1.0) / wp.float64(3 * (r[1] - r[0]))
    m = s1 * inv
    a = s2 * inv - wp.outer(m, m)
    v = wp.identity(n=3, dtype=wp.float64)
    for _sweep in range(OBB_SWEEPS):
        a, v = jacobi_rotate(a, v, 0, 1)
        a, v = jacobi_rotate(a, v, 0, 2)
        a, v = jacobi_rotate(a, v, 1, 2)
    return v


@wp.kernel
def node_volumes(kind: int, nodes: wp.array(dtype=BvhNode), ranges: wp.array(dtype=wp.vec2i),
                 verts: wp.array(dtype=wp.vec3), prim_idx: wp.array(dtype=int), bv: wp.array(dtype=wp.vec4)):
    """Node i's volume over its triangles' vertices. kind 1 (sphere): centred on the box centre, the
    radius the largest vertex distance (float64, rounded up); kind 2 (dop14): the vertices' diagonal
    projections' min and max, rounded outwards; kind 3 (obb): their projections' range on the node's
    principal axes as stored (float32), rounded outwards."""
    i = wp.tid()
    r = ranges[i]
    n = nodes[i]
    c = vec3d_of(centroid(n.lo, n.hi))
    ax = wp.identity(n=3, dtype=wp.float64)
    if kind == 3:
        ax = obb_axes(verts, prim_idx, r, c)
        for k in range(3):  # the axes as the traversal reads them
            for j in range(3):
                ax[j, k] = wp.float64(float(ax[j, k]))
    far = wp.float64(0.0)
    lo = wp.vec4d(wp.float64(INF))
    hi = wp.vec4d(wp.float64(-INF))
    for s in range(r[0], r[1]):
        p = prim_idx[s]
        for k in range(3):
            v = vec3d_of(verts[3 * p + k])
            if kind == 1:
                far = wp.max(far, wp.length_sq(v - c))
            else:
                q = diag_proj(v)
                if kind == 3:
                    pv = wp.mul(v, ax)
                    q = wp.vec4d(pv[0], pv[1], pv[2], wp.float64(0.0))
                for a in range(DOP_AXES):
                    lo[a] = wp.min(lo[a], q[a])
                    hi[a] = wp.max(hi[a], q[a])
    # the projections' float64 rounding (absolute: of the coordinates' magnitude)
    e = wp.vec4d(wp.float64(box_abs_max(n.lo, n.hi)) * wp.float64(4.0 * F64_SLACK))
    lo = lo - e
    hi = hi + e
    if kind == 1:
        bv[i] = wp.vec4(float(c[0]), float(c[1]), float(c[2]), f32_up(wp.sqrt(far)))
    elif kind == 2:
        bv[2 * i] = wp.vec4(f32_down(lo[0]), f32_down(lo[1]), f32_down(lo[2]), f32_down(lo[3]))
        bv[2 * i + 1] = wp.vec4(f32_up(hi[0]), f32_up(hi[1]), f32_up(hi[2]), f32_up(hi[3]))
    else:
        for k in range(3):
            bv[4 * i + k] = wp.vec4(float(ax[0, k]), float(ax[1, k]), float(ax[2, k]), f32_down(lo[k]))
        bv[4 * i + 3] = wp.vec4(f32_up(hi[0]), f32_up(hi[1]), f32_up(hi[2]), 0.0)


@wp.struct
class BvRay:
    """The ray in float64 for the sphere, 14-DOP and OBB tests, computed once per ray (bv_setup)."""

    o: wp.vec3d
    d: wp.vec3d
    inv_dd: wp.float64  # 1 / |d|^2
    e: wp.float64  # the triangle tests' position error per axis (with_box_slack), rounded up
    # dop14, as Ray's o_lo, o_hi, inv_box for the four diagonals: diag_proj(o) + w, diag_proj(o) - w
    # (w = 4e: a projection on (+-1, +-1, +-1) moves by 3e at most), 1 / diag_proj(d)
    o_lo: wp.vec4
    o_hi: wp.vec4
    inv_nd: wp.vec4
    w_obb: float  # obb: its slabs' widening, 3e (a unit axis: |n|_1 <= sqrt(3); the rest for rounding)


@wp.func
def slab_inv64(nd: wp.float64) -> float:
    """1 / nd rounded to float32, +inf where |nd| < TINY_ND (as geometry.slab_inv for a direction)."""
    if wp.abs(nd) >= wp.float64(TINY_ND):
        return float(wp.float64(1.0) / nd)
    return INF


@wp.func
def bv_setup(h: BvhHandle, ray: Ray) -> BvRay:
    p = BvRay()
    p.o = vec3d_of(ray.o)
    p.d = vec3d_of(ray.d)
    p.inv_dd = wp.float64(1.0) / wp.dot(p.d, p.d)  # d != 0 (ray_valid)
    m = wp.max(wp.max(wp.abs(ray.o[0]), wp.abs(ray.o[1])), wp.abs(ray.o[2]))
    p.e = (wp.float64(m) + wp.float64(h.abs_max)) * wp.float64(BOX_SLACK_REL) * wp.float64(1.01)
    # diag_proj(o), diag_proj(d) from float64; |diag_proj(d)| < TINY_ND counts as 0 (as slab_inv)
    no = diag_proj(p.o)
    nd = diag_proj(p.d)
    inv = wp.vec4(slab_inv64(nd[0]), slab_inv64(nd[1]), slab_inv64(nd[2]), slab_inv64(nd[3]))
    w = wp.vec4(f32_up(wp.float64(4.0) * p.e))
    o = wp.vec4(float(no[0]), float(no[1]), float(no[2]), float(no[3]))
    p.o_lo = o + w
    p.o_hi = o - w
    p.inv_nd = inv
    p.w_obb = f32_up(wp.float64(3.0) * p.e)
    return p


@wp.func
def interval_f32(t0: wp.float64, t1: wp.float64) -> wp.vec2:
    """A float64 (t0, t1) rounded outwards to float32; ray_box's empty interval when t0 > t1 (or NaN)."""
    if not (t0 <= t1):
        return wp.vec2(INF, -INF)
    return wp.vec2(f32_down(t0), f32_up(t1))


@wp.func
def sphere_enter(h: BvhHandle, ray: Ray, pre: BvRay, i: int, node: BvhNode, tmin: float, tmax: float) -> wp.vec2:
    """Ray-sphere interval from the closest approach (the perpendicular offset l, not the cancelling
    b^2 - ac form); the radius widened by 2e (the position error, sqrt(3) e in 3D) and the float64
    rounding of l (of |o - c|); clipped as ray_box clips."""
    s = h.bv[i]
    f = pre.o - vec3d_of(wp.vec3(s[0], s[1], s[2]))
    tc = -wp.dot(f, pre.d) * pre.inv_dd
    l = f + pre.d * tc
    fm = wp.max(wp.max(wp.abs(f[0]), wp.abs(f[1])), wp.abs(f[2]))
    rad = wp.float64(s[3]) + wp.float64(2.0) * pre.e + fm * wp.float64(F64_SLACK)
    disc = rad * rad - wp.dot(l, l)
    if not (disc >= wp.float64(0.0)):
        return wp.vec2(INF, -INF)
    hc = wp.sqrt(disc * pre.inv_dd)
    return interval_f32(wp.max(tc - hc, wp.float64(tmin)), wp.min(tc + hc, wp.float64(tmax * SLAB_PAD)))


@wp.func
def dop14_enter(h: BvhHandle, ray: Ray, pre: BvRay, i: int, node: BvhNode, tmin: float, tmax: float) -> wp.vec2:
    """The box (ray_box), then the four diagonal slabs in float32 as ray_box's slabs (clip_slab): the
    per-ray projections come from float64 (bv_setup), the slabs are widened by w = 4e, of which 3e is
    the position error and e covers the float32 rounding of lo - (n.o + w) (< 2^-24 (9 (|o| + |v|) +
    2 w) < 0.6 e); t_far is padded for the products' rounding as ray_box pads it."""
    b = ray_box(ray, node.lo, node.hi, tmin, tmax)
    if not (b[0] <= b[1]):
        return b
    lo = h.bv[2 * i]
    hi = h.bv[2 * i + 1]
    for a in range(DOP_AXES):
        b = clip_slab(b, (lo[a] - pre.o_lo[a]) * pre.inv_nd[a], (hi[a] - pre.o_hi[a]) * pre.inv_nd[a])
    if not (b[0] <= b[1]):
        return wp.vec2(INF, -INF)
    return b


@wp.func
def obb_enter(h: BvhHandle, ray: Ray, pre: BvRay, i: int, node: BvhNode, tmin: float, tmax: float) -> wp.vec2:
    """Three slabs on the node's own axes (xyz of bv[4i + k], lower ends in their w, upper ends in
    bv[4i + 3]), the box not tested: n.o and n.d in float64 (n.d may cancel: its reciprocal must keep
    its relative accuracy), then clip_slab in float32 as the 14-DOP's; widened by 3e, of which sqrt(3) e
    is the position error and the rest covers the rounding (< 2^-24 (6 (|o| + |v|) + 2 w) < 0.4 e)."""
    up = h.bv[4 * i + 3]
    w = pre.w_obb
    t = wp.vec2(tmin, tmax * SLAB_PAD)
    for k in range(3):
        a = h.bv[4 * i + k]
        n = vec3d_of(wp.vec3(a[0], a[1], a[2]))
        no = float(wp.dot(n, pre.o))
        inv = slab_inv64(wp.dot(n, pre.d))
        t = clip_slab(t, (a[3] - (no + w)) * inv, (up[k] - (no - w)) * inv)
    if not (t[0] <= t[1]):
        return wp.vec2(INF, -INF)
    return t


traverse_ordered_sphere = ordered_traversal(bv_setup, sphere_enter)
traverse_ordered_dop14 = ordered_traversal(bv_setup, dop14_enter)
traverse_ordered_obb = ordered_traversal(bv_setup, obb_enter)




@wp.func
def traverse_heap(h: BvhHandle, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Closest-first: a binary min-heap on box entry t; the closest hit is final once the smallest
    entry is beyond it. A child that does not fit the full heap is walked stacklessly at once."""
    best = empty_hit()
    best.t = tmax
    if h.num_nodes == 0:  # a build without the binary nodes (only wide traversals selected)
        return finish(h, best)
    root = h.nodes[0]
    best.cost += 1
    rb = ray_box(ray, root.lo, root.hi, tmin, tmax)
    if not (rb[0] <= rb[1]):
        return finish(h, best)
    ht = HeapF()
    hn = HeapI()
    hsize = int(1)
    ht[0] = rb[0]
    hn[0] = 0
    steps = int(0)
    while hsize > 0:
        if steps >= h.num_nodes:
            best.capped = 1  # every node is pushed at most once: never expected
            break
        steps += 1
        # pop the minimum
        t_top = ht[0]
        i = hn[0]
        hsize -= 1
        lt = ht[hsize]
        ln = hn[hsize]
        j = int(0)
        while True:
            c = 2 * j + 1
            if c >= hsize:
                break
            if c + 1 < hsize and ht[c + 1] < ht[c]:
                c = c + 1
            if ht[c] >= lt:
                break
            ht[j] = ht[c]
            hn[j] = hn[c]
            j = c
        if hsize > 0:
            ht[j] = lt
            hn[j] = ln
        if t_top > best.t * SLAB_PAD:  # the entry t is rounded: compare as ray_box does
            break
        node = h.nodes[i]
        if node.skip < 0:
            best = test_leaf(h, ray, node, tmin, best, any_hit)
            if any_hit != 0 and best.prim >= 0:
                return finish(h, best)
        else:
            for side in range(2):
                ch = i + 1
                if side == 1:
                    ch = node.first
                cn = h.nodes[ch]
                best.cost += 1
                b = ray_box(ray, cn.lo, cn.hi, tmin, best.t)
                if b[0] <= b[1]:
                    if hsize < HEAP_SIZE:
                        # push with sift-up
                        j = hsize
                        hsize += 1
                        while j > 0:
                            par = (j - 1) // 2
                            if ht[par] <= b[0]:
                                break
                            ht[j] = ht[par]
                            hn[j] = hn[par]
                            j = par
                        ht[j] = b[0]
                        hn[j] = ch
                    else:
                        best = walk_range(h, ray, ch, node_skip(cn, ch), tmin, best, any_hit)
                        if any_hit != 0 and best.prim >= 0:
                            return finish(h, best)
    return finish(h, best)


@wp.func
def slab4(lo: wp.vec4, hi: wp.vec4, o_lo: float, o_hi: float, inv: float, t0: wp.vec4, t1: wp.vec4):
    """One axis of ray_box for four boxes at once (lane k: child k); ray_box4 explains why every
    lane gets the bits ray_box gets for that box. t1 is kept without SLAB_PAD (see ray_box4)."""
    n0 = t0
    n1 = t1
    if inv >= 0.0:
        for k in range(4):
            near = (lo[k] - o_lo) * inv
            far = (hi[k] - o_hi) * inv
            n0[k] = wp.where(near > n0[k], near, n0[k])
            n1[k] = wp.where(far < n1[k], far, n1[k])
    else:
        for k in range(4):
            near = (hi[k] - o_hi) * inv
            far = (lo[k] - o_lo) * inv
            n0[k] = wp.where(near > n0[k], near, n0[k])
            n1[k] = wp.where(far < n1[k], far, n1[k])
    return n0, n1


@wp.func
def ray_box4(ray: Ray, node: Bvh4Node, tmin: float, tmax: float):
    """ray_box for the four child boxes of a wide node: (t0, t1) per lane, a hit where t0 <= t1,
    each lane bit for bit what ray_box returns for that box (a miss may differ: ray_box returns one
    canonical empty interval). Same precondition (valid ray, 0 <= tmin <= tmax).

    Why the values are identical:
    - ray_box computes ta = (lo - o_lo) * inv, tb = (hi - o_hi) * inv per axis and swaps them when
      ta > tb. For a box (lo <= hi; o_lo >= o_hi) that happens exactly when inv < 0: inv is finite
      or +inf (slab_inv), never -inf or NaN, and rounding is monotone, so ta <= tb for inv >= 0
      (0 * inf = NaN only where the exact difference is 0, and then the other one is NaN or on the
      right side, never reordered) and ta >= tb for inv < 0 (equal values: swapped or not, the
      same). So near and far are chosen by the sign of inv, once per ray and axis (a branch every
      node of a ray takes the same way), not by a compare per box.
    - ray_box starts t1 at tmax * SLAB_PAD and keeps min(t1, far * SLAB_PAD) by "if far' < t1"
      (NaN ignored). Multiplying by SLAB_PAD > 1 is monotone (rounded or not), so the minimum of
      the padded values is the padded minimum: t1 = min(tmax, far_x, far_y, far_z) * SLAB_PAD,
      one multiply per lane instead of four.
    - t0 = max(tmin, near_x, near_y, near_z) by the same compares as ray_box's.
    An inverted box (lo = +inf, hi = -inf: an unused slot) gives near = +inf, far = -inf whatever
    the sign of inv: always a miss."""
    t0 = wp.vec4(tmin)
    t1 = wp.vec4(tmax)
    x0, x1 = slab4(node.lo_x, node.hi_x, ray.o_lo[0], ray.o_hi[0], ray.inv_box[0], t0, t1)
    y0, y1 = slab4(node.lo_y, node.hi_y, ray.o_lo[1], ray.o_hi[1], ray.inv_box[1], x0, x1)
    z0, z1 = slab4(node.lo_z, node.hi_z, ray.o_lo[2], ray.o_hi[2], ray.inv_box[2], y0, y1)
    return z0, z1 * SLAB_PAD


# A cache prefetch hint: the one native snippet of the traversal (Warp has no prefetch builtin). It
# changes no value, only when memory is read; it is a no-op in CUDA code (GPU threads hide latency
# by numbers instead).
PREFETCH_SNIPPET = """
#if !defined(__CUDA_ARCH__)
    const char* p_ = (const char*)wp::address(arr, i);
    __builtin_prefetch(p_);
    __builtin_prefetch(p_ + 64);
#endif
"""


@wp.func_native(PREFETCH_SNIPPET)
def prefetch_wnode(arr: wp.array(dtype=Bvh4Node), i: int):
    """A hint that node i will be read soon (two cache lines); nothing on CUDA."""
    ...


@wp.func_native(PREFETCH_SNIPPET)
def prefetch_vec3(arr: wp.array(dtype=wp.vec3), i: int):
    """A hint that arr[i] and the next 64 bytes will be read soon; nothing on CUDA."""
    ...


@wp.func
def prefetch_child(h: BvhHandle, ref: int):
    """Prefetch what visiting child reference ref reads first: the wide node, or the leaf's first
    triangles (an unused slot, ref -1, names slot 0: a valid address)."""
    if ref >= 0:
        prefetch_wnode(h.wnodes, ref)
    else:
        prefetch_vec3(h.tris.data, 3 * ((-1 - ref) >> h.leaf_bits))


@wp.func
def order2(ka: Any, ra: int, kb: Any, rb: int):
    """Compare-exchange for a descending sort: (larger key, its ref, smaller key, its ref), by
    selects rather than branches (the order of box entries is not predictable). Keys: float32
    entry t (traversals) or float64 distance (point queries)."""
    c = ka < kb
    return wp.where(c, kb, ka), wp.where(c, rb, ra), wp.where(c, ka, kb), wp.where(c, ra, rb)


@wp.func(inline=True)
def sort4_desc(k0: Any, r0: int, k1: Any, r1: int, k2: Any, r2: int, k3: Any, r3: int):
    """Four (key, ref) pairs by descending key (a 5-exchange network): (a0, r0, ..., a3, r3) with
    a0 >= a1 >= a2 >= a3. Callers key the lanes to skip -inf, so those sort last."""
    a0, s0, a1, s1 = order2(k0, r0, k1, r1)
    a2, s2, a3, s3 = order2(k2, r2, k3, r3)
    a0, s0, a2, s2 = order2(a0, s0, a2, s2)
    a1, s1, a3, s3 = order2(a1, s1, a3, s3)
    a1, s1, a2, s2 = order2(a1, s1, a2, s2)
    return a0, s0, a1, s1, a2, s2, a3, s3


@wp.func(inline=True)
def two_hit_lanes(h0: bool, h1: bool, h2: bool, h3: bool, keys: Any, refs: wp.vec4i):
    """With exactly two of the four lanes hit: (first hit lane's ref, its key, last one's ref, its
    key); the first is one of lanes 0..2, the last one of 1..3."""
    ra = wp.where(h0, refs[0], wp.where(h1, refs[1], refs[2]))
    ka = wp.where(h0, keys[0], wp.where(h1, keys[1], keys[2]))
    rb = wp.where(h3, refs[3], wp.where(h2, refs[2], refs[1]))
    kb = wp.where(h3, keys[3], wp.where(h2, keys[2], keys[1]))
    return ra, ka, rb, kb


@wp.func
def traverse_wide4(h: BvhHandle, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """4-wide, near to far. The root box first (a ray that misses the scene costs one slab test),
    then from the root node: the four child boxes are tested at once (ray_box4), the hit children
    are ordered by entry t, the nearest is visited next and the others are pushed with their entry
    t, the farthest deepest; a popped entry that starts beyond the best hit is dropped, as in
    traverse_ordered. A stack entry is a child reference (Bvh4Node.ref: a wide node, or a leaf's
    slots). The order costs only what the hits need: one hit is the next node by selects, two
    take one compare and one push, three or four a 5-exchange sorting network (missed lanes keyed
    -inf sort last) and three unconditional stack writes (sp advances by hits - 1; the stack has 3
    spare entries for them): no branch on the entry order, which is not predictable. The
    common one-hit visit skipping the network and the stack was worth +20%, the two-hit path a few
    % more (measured). Any-hit visits in the same order (measured faster than the stored,
    larger-box-first order and than leaves first). cost counts wide nodes visited (4 box tests
    each), tests the triangles. A build without wide nodes (binary traversals only) gives misses."""
    best = empty_hit()
    best.t = tmax
    if h.num_wnodes == 0:
        return finish(h, best)
    root_t = ray_box(ray, h.root_lo, h.root_hi, tmin, tmax)
    if not (root_t[0] <= root_t[1]):
        return finish(h, best)
    st_r = WStackI()
    st_t = WStackF()
    sp = int(0)
    cur = int(0)
    mask = (1 << h.leaf_bits) - 1
    ninf = float(-INF)
    while True:
        if cur < 0:
            v = -1 - cur
            first = v >> h.leaf_bits
            for j in range(first, first + (v & mask) + 1):
                best = test_prim(h.tris, ray, j, tmin, best)
                if any_hit != 0 and best.prim >= 0:
                    return finish(h, best)
        else:
            node = h.wnodes[cur]
            best.cost += 1
            # all four children (hit or not) are asked for now, so that their cache misses overlap
            # this node's box tests (one CPU thread otherwise waits for each miss in turn): +7% closest,
            # +12% shadow rays, measured
            for k in range(4):
                prefetch_child(h, node.ref[k])
            t0, t1 = ray_box4(ray, node, tmin, best.t)
            h0 = t0[0] <= t1[0]
            h1 = t0[1] <= t1[1]
            h2 = t0[2] <= t1[2]
            h3 = t0[3] <= t1[3]
            nh = wp.where(h0, 1, 0) + wp.where(h1, 1, 0) + wp.where(h2, 1, 0) + wp.where(h3, 1, 0)
            if nh == 1:
                cur = wp.where(h0, node.ref[0], wp.where(h1, node.ref[1], wp.where(h2, node.ref[2], node.ref[3])))
                continue
            if nh == 2:
                ra, ta, rb, tb = two_hit_lanes(h0, h1, h2, h3, t0, node.ref)
                near_a = ta <= tb
                st_r[sp] = wp.where(near_a, rb, ra)
                st_t[sp] = wp.where(near_a, tb, ta)
                sp += 1
                cur = wp.where(near_a, ra, rb)
                continue
            if nh > 2:
                a0, r0, a1, r1, a2, r2, a3, r3 = sort4_desc(
                    wp.where(h0, t0[0], ninf), node.ref[0], wp.where(h1, t0[1], ninf), node.ref[1],
                    wp.where(h2, t0[2], ninf), node.ref[2], wp.where(h3, t0[3], ninf), node.ref[3])
                # descending: a0 >= a1 >= a2 >= a3, the nearest hit at nh - 1 (2 or 3)
                st_r[sp] = r0
                st_t[sp] = a0
                st_r[sp + 1] = r1
                st_t[sp + 1] = a1
                st_r[sp + 2] = r2
                st_t[sp + 2] = a2
                sp += nh - 1
                cur = wp.where(nh == 3, r2, r3)
                continue
        found = int(0)
        while sp > 0:
            sp -= 1
            # the entry t is rounded: compare as ray_box does. Any-hit returns at its first hit, so
            # there best.t is still tmax, and every pushed entry passed ray_box with t0 <= tmax * SLAB_PAD
            if any_hit != 0 or st_t[sp] <= best.t * SLAB_PAD:
                cur = st_r[sp]
                found = 1
                break
        if found == 0:
            break
    return finish(h, best)


@wp.func
def bvh_ray(h: BvhHandle, o: wp.vec3, d: wp.vec3) -> Ray:
    """The query ray, its box slack sized for this scene's coordinates (h.abs_max: the root box's
    largest |coordinate|, box_abs_max of it, stored at the build)."""
    return with_box_slack(make_ray(o, d), h.abs_max)


def bvh_queries(traverse):
    """(closest-hit, any-hit) queries on the handle for a traversal ``traverse(h, ray, tmin, tmax, any_hit)``."""

    @wp.func
    def closest(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
        ray = bvh_ray(h, o, d)
        if not (ray_valid(ray) and tmin <= tmax):
            return empty_hit()
        return traverse(h, ray, tmin, tmax, 0)

    @wp.func
    def any_hit(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
        ray = bvh_ray(h, o, d)
        if not (ray_valid(ray) and tmin <= tmax):
            return empty_hit()
        return traverse(h, ray, tmin, tmax, 1)

    return closest, any_hit


bvh_closest_hit_stackless, bvh_any_hit_stackless = bvh_queries(traverse_stackless)
bvh_closest_hit_ordered, bvh_any_hit_ordered = bvh_queries(traverse_ordered)
bvh_closest_hit_heap, bvh_any_hit_heap = bvh_queries(traverse_heap)
bvh_closest_hit_wide4, bvh_any_hit_wide4 = bvh_queries(traverse_wide4)
bvh_closest_hit_sphere, bvh_any_hit_sphere = bvh_queries(traverse_ordered_sphere)
bvh_closest_hit_dop14, bvh_any_hit_dop14 = bvh_queries(traverse_ordered_dop14)
bvh_closest_hit_obb, bvh_any_hit_obb = bvh_queries(traverse_ordered_obb)


# The defaults: the fastest variant per query type, measured single-thread against warp_mesh on the
# shared scenes (the 4-wide traversal for closest and any hits; see warp_accel/bvh.py AUTO_*). Each is
# one traversal inlined; a runtime switch between variants cost ~10% (larger kernel code). They need
# a build that keeps the wide nodes (the default does).
@wp.func
def bvh_closest_hit(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    """Closest hit in [tmin, tmax): the 4-wide traversal."""
    return bvh_closest_hit_wide4(h, o, d, tmin, tmax)


@wp.func
def bvh_any_hit(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    """Any hit in [tmin, tmax) (occlusion): the 4-wide traversal."""
    return bvh_any_hit_wide4(h, o, d, tmin, tmax)


# ---------------------------------------------------------------- bottom-up (PLOC) build and reinsertion
#
# Both work on a pointer tree (ClusterTree): node k has a box, two children (left < 0: a leaf,
# holding plist[first : first + count]) and a parent (-1: the root). PLOC makes one with a leaf per
# triangle (leaves 0..n-1 in Morton order (kdtree.morton_codes), interior nodes n..2n-2 in merge order); a top-down build
# is converted to one (clusters_from_nodes); reinsertion moves its subtrees; emit_cluster_tree
# turns it into the depth-first BvhNode layout every traversal, the 4-wide collapse and the refit use.


@wp.struct
class ClusterTree:
    lo: wp.array(dtype=wp.vec3)
    hi: wp.array(dtype=wp.vec3)
    left: wp.array(dtype=int)  # -1: a leaf
    right: wp.array(dtype=int)
    parent: wp.array(dtype=int)  # -1: the root
    first: wp.array(dtype=int)  # leaf: its first entry of plist
    count: wp.array(dtype=int)  # leaf: its primitives
    plist: wp.array(dtype=int)  # primitive ids


@wp.kernel
def ploc_leaves(sorted_prims: wp.array(dtype=int), tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3),
                ct: ClusterTree, clusters: wp.array(dtype=int)):
    """Leaf i holds the i-th triangle in Morton order; the first cluster array lists the leaves."""
    i = wp.tid()
    p = sorted_prims[i]
    ct.lo[i] = tri_lo[p]
    ct.hi[i] = tri_hi[p]
    ct.left[i] = -1
    ct.right[i] = -1
    ct.parent[i] = -1
    ct.first[i] = i
    ct.count[i] = 1
    ct.plist[i] = p
    clusters[i] = i


@wp.kernel
def ploc_nearest(m: int, radius: int, pair_mode: int, clusters: wp.array(dtype=int), ct: ClusterTree,
                 nn: wp.array(dtype=int)):
    """Each cluster's nearest neighbour within radius positions: the smallest merged box surface,
    ties to the lower position (a strict total order on pairs, so the best pair overall is mutual and
    every pass merges). pair_mode (the iteration cap was reached): neighbours i ^ 1, which halves the
    clusters every pass."""
    i = wp.tid()
    if pair_mode != 0:
        j = i ^ 1
        if j >= m:
            j = i
        nn[i] = j
        return
    a = clusters[i]
    lo = ct.lo[a]
    hi = ct.hi[a]
    best = float(0.0)
    bj = i
    for j in range(wp.max(0, i - radius), wp.min(m, i + radius + 1)):
        if j != i:
            b = clusters[j]
            d = half_area(vmin(lo, ct.lo[b]), vmax(hi, ct.hi[b]))
            if bj == i or d < best:
                best = d
                bj = j
    nn[i] = bj


@wp.kernel
def ploc_flags(nn: wp.array(dtype=int), merge: wp.array(dtype=int), keep: wp.array(dtype=int)):
    """Mutual neighbours merge at the lower position; the upper one is dropped."""
    i = wp.tid()
    j = nn[i]
    mutual = j != i and nn[j] == i
    merge[i] = 0
    keep[i] = 1
    if mutual and i < j:
        merge[i] = 1
    if mutual and i > j:
        keep[i] = 0


@wp.kernel
def ploc_merge(base: int, clusters: wp.array(dtype=int), nn: wp.array(dtype=int), merge: wp.array(dtype=int),
               merge_end: wp.array(dtype=int), keep: wp.array(dtype=int), keep_end: wp.array(dtype=int),
               ct: ClusterTree, out: wp.array(dtype=int)):
    """New nodes base + (merges before i), numbered by the inclusive scan merge_end; the kept
    clusters compacted in order by the inclusive scan keep_end."""
    i = wp.tid()
    if keep[i] == 0:
        return
    c = clusters[i]
    if merge[i] != 0:
        b = clusters[nn[i]]
        node = base + merge_end[i] - 1
        ct.lo[node] = vmin(ct.lo[c], ct.lo[b])
        ct.hi[node] = vmax(ct.hi[c], ct.hi[b])
        ct.left[node] = c
        ct.right[node] = b
        ct.parent[node] = -1
        ct.first[node] = 0
        ct.count[node] = 0
        ct.parent[c] = node
        ct.parent[b] = node
        c = node
    out[keep_end[i] - 1] = c


@wp.kernel
def clusters_from_nodes(nodes: wp.array(dtype=BvhNode), ct: ClusterTree):
    """The depth-first tree as a pointer tree (same indices; plist is its prim_idx)."""
    d = wp.tid()
    nd = nodes[d]
    ct.lo[d] = nd.lo
    ct.hi[d] = nd.hi
    if d == 0:
        ct.parent[0] = -1
    if nd.skip < 0:
        ct.left[d] = -1
        ct.right[d] = -1
        ct.first[d] = nd.first
        ct.count[d] = -nd.skip
    else:
        ct.left[d] = d + 1
        ct.right[d] = nd.first
        ct.first[d] = 0
        ct.count[d] = 0
        ct.parent[d + 1] = d
        ct.parent[nd.first] = d


@wp.func
def collect_prims(ct: ClusterTree, k: int, slot: int, stack: wp.array(dtype=int), order: wp.array(dtype=int)) -> int:
    """Writes the primitives of subtree k, leaves left to right, to order[slot:]; returns the end."""
    top = int(1)
    stack[0] = k
    for _it in range(stack.shape[0]):  # each pass pops one node of the subtree
        if top == 0:
            break
        top -= 1
        c = stack[top]
        if ct.left[c] < 0:
            for j in range(ct.count[c]):
                order[slot] = ct.plist[ct.first[c] + j]
                slot += 1
        else:
            stack[top] = ct.right[c]
            stack[top + 1] = ct.left[c]
            top += 2
    return slot


@wp.func
def slots_bounds(tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3), order: wp.array(dtype=int),
                 s: int, c: int):
    lo = tri_lo[order[s]]
    hi = tri_hi[order[s]]
    for j in range(s + 1, s + c):
        lo = vmin(lo, tri_lo[order[j]])
        hi = vmax(hi, tri_hi[order[j]])
    return lo, hi


@wp.kernel
def emit_cluster_tree(root: wp.array(dtype=int), num: int, ct: ClusterTree, max_leaf: int, cost_ratio: float,
                      max_depth: int, tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3),
                      pre: wp.array(dtype=int), stack: wp.array(dtype=int), cnt: wp.array(dtype=int),
                      cost: wp.array(dtype=float), leafwin: wp.array(dtype=int), estack: wp.array(dtype=wp.vec4i),
                      nodes: wp.array(dtype=BvhNode), order: wp.array(dtype=int), info: wp.array(dtype=int)):
    """One thread: the pointer tree (num nodes reachable from root[0]) to the depth-first layout.
    Bottom-up, each subtree's SAH cost (Ct = 1, Ci = cost_ratio, unnormalised areas) as a leaf
    (<= max_leaf primitives) or split: a subtree that is cheaper as one leaf becomes one (its
    primitives contiguous). Top-down, in depth-first order: a node is split as in the pointer tree
    while its larger child can still reach leaves by balanced halving within max_depth; otherwise
    its primitives are halved by index (the top-down builders' fallback), so depth <= max_depth
    whenever the root's balanced halving fits (BvhAccel._check_params). Children go larger surface
    first, as emit_node. info: nodes, depth, 1 if the emit stack overflowed (a bug)."""
    # parents before children
    top = int(1)
    stack[0] = root[0]
    npre = int(0)
    for _it in range(num):
        if top == 0:
            break
        top -= 1
        k = stack[top]
        pre[npre] = k
        npre += 1
        if ct.left[k] >= 0:
            stack[top] = ct.right[k]
            stack[top + 1] = ct.left[k]
            top += 2
    # bottom-up costs
    for t in range(npre):
        k = pre[npre - 1 - t]
        a = half_area(ct.lo[k], ct.hi[k])
        l = ct.left[k]
        if l < 0:
            cnt[k] = ct.count[k]
            cost[k] = cost_ratio * float(cnt[k]) * a
            leafwin[k] = 0
            if cnt[k] <= max_leaf:
                leafwin[k] = 1
        else:
            r = ct.right[k]
            cnt[k] = cnt[l] + cnt[r]
            split = a + cost[l] + cost[r]
            as_leaf = cost_ratio * float(cnt[k]) * a
            leafwin[k] = 0
            cost[k] = split
            if cnt[k] <= max_leaf and as_leaf <= split:
                leafwin[k] = 1
                cost[k] = as_leaf
    # top-down emit: entries (node, depth, parent to patch with this index or -1, count);
    # node >= 0: a pointer-tree node, node < 0: the slots [-1 - node, -1 - node + count) to halve
    cap = estack.shape[0]
    etop = int(1)
    estack[0] = wp.vec4i(root[0], 0, -1, 0)
    nxt = int(0)
    slot = int(0)
    deepest = int(0)
    overflow = int(0)
    for _it in range(2 * order.shape[0]):  # every pass emits one node; at most 2 * primitives - 1 of them
        if etop == 0:
            break
        etop -= 1
        e = estack[etop]
        d = nxt
        nxt += 1
        if e[2] >= 0:
            pn = nodes[e[2]]
            pn.first = d
            nodes[e[2]] = pn
        depth = e[1]
        deepest = wp.max(deepest, depth)
        k = e[0]
        s = int(0)
        c = int(0)
        node = BvhNode()
        if k >= 0:
            node.lo = ct.lo[k]
            node.hi = ct.hi[k]
            l = ct.left[k]
            r = ct.right[k]
            if leafwin[k] != 0:
                node.first = slot
                node.skip = -cnt[k]
                slot = collect_prims(ct, k, slot, stack, order)
                nodes[d] = node
                continue
            if l >= 0 and depth + 1 + depth_need(wp.max(cnt[l], cnt[r]), max_leaf) <= max_depth:
                if half_area(ct.lo[r], ct.hi[r]) > half_area(ct.lo[l], ct.hi[l]):
                    l = ct.right[k]
                    r = ct.left[k]
                node.first = 0
                node.skip = 0  # set by the skip pass below
                nodes[d] = node
                if etop + 2 > cap:
                    overflow = 1
                    break
                estack[etop] = wp.vec4i(r, depth + 1, d, 0)
                estack[etop + 1] = wp.vec4i(l, depth + 1, -1, 0)
                etop += 2
                continue
            s = slot
            c = cnt[k]
            slot = collect_prims(ct, k, slot, stack, order)
        else:
            s = -1 - k
            c = e[3]
            blo, bhi = slots_bounds(tri_lo, tri_hi, order, s, c)
            node.lo = blo
            node.hi = bhi
        if c <= max_leaf:
            node.first = s
            node.skip = -c
            nodes[d] = node
            continue
        node.first = 0
        node.skip = 0
        nodes[d] = node
        h = c // 2
        if etop + 2 > cap:
            overflow = 1
            break
        estack[etop] = wp.vec4i(-1 - (s + h), depth + 1, d, c - h)
        estack[etop + 1] = wp.vec4i(-1 - s, depth + 1, -1, h)
        etop += 2
    # skip indices: an interior node's subtree ends where its second child's does
    for t in range(nxt):
        i = nxt - 1 - t
        nd = nodes[i]
        if nd.skip >= 0:
            nd.skip = node_skip(nodes[nd.first], nd.first)
            nodes[i] = nd
    info[0] = nxt
    info[1] = deepest
    info[2] = overflow


@wp.kernel
def copy_nodes(src: wp.array(dtype=BvhNode), dst: wp.array(dtype=BvhNode)):
    i = wp.tid()
    dst[i] = src[i]


@wp.kernel
def reinsert_keys(ct: ClusterTree, keys: wp.array(dtype=float), vals: wp.array(dtype=int)):
    """Inefficiency of each node (Bittner et al. 2013, m_comb = m_area * m_sum * m_min; a leaf is its
    own child), negated: an ascending sort puts the worst first."""
    i = wp.tid()
    a = half_area(ct.lo[i], ct.hi[i])
    m = a
    l = ct.left[i]
    if l >= 0:
        al = half_area(ct.lo[l], ct.hi[l])
        ar = half_area(ct.lo[ct.right[i]], ct.hi[ct.right[i]])
        m = a * (a / wp.max(0.5 * (al + ar), 1.0e-30)) * (a / wp.max(wp.min(al, ar), 1.0e-30))
    keys[i] = -m
    vals[i] = i


@wp.func
def refit_up(ct: ClusterTree, k: int):
    """Boxes of k and its ancestors from their children."""
    for _it in range(ct.lo.shape[0]):
        if k < 0:
            break
        l = ct.left[k]
        r = ct.right[k]
        ct.lo[k] = vmin(ct.lo[l], ct.lo[r])
        ct.hi[k] = vmax(ct.hi[l], ct.hi[r])
        k = ct.parent[k]


@wp.func
def replace_child(ct: ClusterTree, g: int, old: int, new: int):
    if ct.left[g] == old:
        ct.left[g] = new
    else:
        ct.right[g] = new


@wp.func
def heap_push(hn: wp.array(dtype=int), hk: wp.array(dtype=float), size: int, node: int, key: float) -> int:
    """Binary min-heap on key in (hn, hk); returns the new size."""
    i = size
    for _it in range(32):
        if i == 0:
            break
        p = (i - 1) // 2
        if hk[p] <= key:
            break
        hn[i] = hn[p]
        hk[i] = hk[p]
        i = p
    hn[i] = node
    hk[i] = key
    return size + 1


@wp.func
def heap_pop(hn: wp.array(dtype=int), hk: wp.array(dtype=float), size: int) -> int:
    """Removes the top (read it from hn[0], hk[0] first); returns the new size."""
    size -= 1
    node = hn[size]
    key = hk[size]
    i = int(0)
    for _it in range(32):
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and hk[c + 1] < hk[c]:
            c += 1
        if hk[c] >= key:
            break
        hn[i] = hn[c]
        hk[i] = hk[c]
        i = c
    if size > 0:
        hn[i] = node
        hk[i] = key
    return size


@wp.kernel
def reinsert_serial(ct: ClusterTree, root: wp.array(dtype=int), cands: wp.array(dtype=int), num: int,
                    hn: wp.array(dtype=int), hk: wp.array(dtype=float), moved: wp.array(dtype=int)):
    """One thread, candidates in order: take subtree x out (its parent p leaves with it, the sibling
    takes p's place), find the node whose sibling it is best made by branch and bound (Bittner et al.
    2013: cost = the new parent's surface plus the growth of every ancestor; a subtree is pruned
    when its induced cost plus x's surface cannot beat the best), and put it back there with p as
    the new parent. The old place is a candidate, so the sum of interior surfaces never grows
    (up to rounding). moved[0] counts the subtrees that changed place."""
    for t in range(num):
        x = cands[t]
        r0 = root[0]
        p = ct.parent[x]
        if x == r0 or p == r0:
            continue
        g = ct.parent[p]
        s = ct.left[p]
        if s == x:
            s = ct.right[p]
        replace_child(ct, g, p, s)
        ct.parent[s] = g
        refit_up(ct, g)
        lo = ct.lo[x]
        hi = ct.hi[x]
        ax = half_area(lo, hi)
        best = s
        best_cost = float(INF)
        size = heap_push(hn, hk, 0, r0, 0.0)
        for _it in range(hn.shape[0]):  # every pass pops one node (each node is pushed once)
            if size == 0:
                break
            c = hn[0]
            ic = hk[0]
            size = heap_pop(hn, hk, size)
            if ic + ax >= best_cost:
                break
            u = half_area(vmin(lo, ct.lo[c]), vmax(hi, ct.hi[c]))
            if ic + u < best_cost:
                best_cost = ic + u
                best = c
            if ct.left[c] >= 0:
                ic2 = ic + u - half_area(ct.lo[c], ct.hi[c])
                if ic2 + ax < best_cost and size + 2 <= hn.shape[0]:
                    size = heap_push(hn, hk, size, ct.left[c], ic2)
                    size = heap_push(hn, hk, size, ct.right[c], ic2)
        if best != s:
            moved[0] = moved[0] + 1
        gb = ct.parent[best]
        if gb < 0:
            root[0] = p
        else:
            replace_child(ct, gb, best, p)
        ct.parent[p] = gb
        ct.left[p] = best
        ct.right[p] = x
        ct.parent[best] = p
        ct.parent[x] = p
        refit_up(ct, p)
