"""BVH: level-by-level build kernels (median / binned SAH / sweep SAH), the depth-first reorder
with skip (escape) indices, and three traversals (stackless skip-pointer, ordered with a small
stack, closest-first with a small heap), each as closest-hit and any-hit queries on the handle.

Build layout (breadth-first, while building): node n covers slots [start, start + count) of the
primitive list(s); its children are allocated adjacently (child, child + 1), so a level's nodes
are contiguous and sorted by start. Each level: evaluate splits (bins or sweep), decide (cost
model, depth bound), allocate children (scan), stable partition of the slots. Final layout
(depth-first): node i's first child is i + 1, its second child is ``first``, and its skip index
(i + subtree size, the next node when the subtree is done or missed) is ``skip``; a leaf's skip is
implicitly i + 1 and its field holds -count instead."""

import warp as wp

from .geometry import (INF, SLAB_PAD, Hit, Ray, Triangles, box_abs_max, empty_hit, make_ray, ray_box, ray_valid,
                       test_prim, with_box_slack)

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
class BvhHandle:
    tris: Triangles  # reordered: leaf slot j holds triangle prim_idx[j]
    nodes: wp.array(dtype=BvhNode)
    prim_idx: wp.array(dtype=int)
    num_nodes: int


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


@wp.kernel
def prim_bounds(verts: wp.array(dtype=wp.vec3), tri_lo: wp.array(dtype=wp.vec3), tri_hi: wp.array(dtype=wp.vec3),
                cent: wp.array(dtype=wp.vec3), node_lo: wp.array(dtype=wp.vec3), node_hi: wp.array(dtype=wp.vec3),
                node_clo: wp.array(dtype=wp.vec3), node_chi: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    a = verts[3 * i]
    b = verts[3 * i + 1]
    c = verts[3 * i + 2]
    lo = vmin(vmin(a, b), c)
    hi = vmax(vmax(a, b), c)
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
def bin_setup(c: int, nbins: int, clo: wp.vec3, chi: wp.vec3):
    """(bins, per-axis scale) of a node with c primitives."""
    nb = bin_count(c, nbins)
    scale = wp.vec3(bin_scale(clo[0], chi[0], nb), bin_scale(clo[1], chi[1], nb), bin_scale(clo[2], chi[2], nb))
    return nb, scale


@wp.func
def eval_range(kc: int, s: int, c: int, nbins: int, clo: wp.vec3, chi: wp.vec3, slo: wp.array(dtype=wp.vec3),
               shi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float), e_axis: wp.array(dtype=int),
               e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int), e_box: wp.array(dtype=wp.vec3)):
    """Bins the slots [s, s + c) on all three axes in one pass, then sweeps them."""
    inf3 = wp.vec3(INF, INF, INF)
    st = bin_setup(c, nbins, clo, chi)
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
def eval_binned(lb: int, nbins: int, max_leaf: int, cost_ratio: float, n_start: wp.array(dtype=int),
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
        eval_range(k, n_start[n], c, nbins, n_clo[n], n_chi[n], slo, shi, e_cost, e_axis, e_nleft, e_bin, e_box)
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
def partition_binned(lb: int, nbins: int, max_leaf: int, cost_ratio: float, n_start: wp.array(dtype=int),
                     n_count: wp.array(dtype=int), n_child: wp.array(dtype=int), n_lo: wp.array(dtype=wp.vec3),
                     n_hi: wp.array(dtype=wp.vec3), n_clo: wp.array(dtype=wp.vec3), n_chi: wp.array(dtype=wp.vec3),
                     s_rule: wp.array(dtype=int), s_axis: wp.array(dtype=int), s_nleft: wp.array(dtype=int),
                     s_bin: wp.array(dtype=int), child_off: wp.array(dtype=int), lists: wp.array(dtype=int),
                     slo: wp.array(dtype=wp.vec3), shi: wp.array(dtype=wp.vec3), out: wp.array(dtype=int),
                     out_lo: wp.array(dtype=wp.vec3), out_hi: wp.array(dtype=wp.vec3), e_cost: wp.array(dtype=float),
                     e_axis: wp.array(dtype=int), e_nleft: wp.array(dtype=int), e_bin: wp.array(dtype=int),
                     e_box: wp.array(dtype=wp.vec3)):
    """Thread per node, one list (binned_sah on one slice): the stable partition into out, and in
    the same pass over the primitives the binning of both children (their conservative centroid
    bounds are known from emit_children), so the next level needs no separate evaluation pass.
    The children's evaluations go to the next level's slots 2 * child_off + j."""
    k = wp.tid()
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
    st0 = bin_setup(nl, nbins, clo0, n_chi[left])
    st1 = bin_setup(c - nl, nbins, clo1, n_chi[left + 1])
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
                b = a * nb0 + bin_of(ce[a], clo0[a], sc0[a], nb0)
                cnt0[b] = cnt0[b] + 1
                blo0[b] = vmin(blo0[b], lo)
                bhi0[b] = vmax(bhi0[b], hi)
        elif not go_left and need1:
            for a in range(3):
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
                eval_range(kc + j, n_start[left + j], cj, nbins, n_clo[left + j], n_chi[left + j], out_lo, out_hi,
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


@wp.func
def traverse_ordered(h: BvhHandle, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Near child first; the far child goes on a local stack with its entry t, popped entries that
    start beyond the best hit are dropped. One push per level: depth <= STACK_SIZE suffices."""
    best = empty_hit()
    best.t = tmax
    root = h.nodes[0]
    best.cost += 1
    rb = ray_box(ray, root.lo, root.hi, tmin, tmax)
    if not (rb[0] <= rb[1]):
        return finish(h, best)
    st_i = StackI()
    st_t = StackF()
    sp = int(0)
    i = int(0)
    steps = int(0)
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
            bl = ray_box(ray, nl.lo, nl.hi, tmin, best.t)
            br = ray_box(ray, nr.lo, nr.hi, tmin, best.t)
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
            break
        i = nxt
    return finish(h, best)


@wp.func
def traverse_heap(h: BvhHandle, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Closest-first: a binary min-heap on box entry t; the closest hit is final once the smallest
    entry is beyond it. A child that does not fit the full heap is walked stacklessly at once."""
    best = empty_hit()
    best.t = tmax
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
    while hsize > 0 and steps < h.num_nodes:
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
def bvh_ray(h: BvhHandle, o: wp.vec3, d: wp.vec3) -> Ray:
    """The query ray, its box slack sized for this scene's coordinates."""
    root = h.nodes[0]
    return with_box_slack(make_ray(o, d), box_abs_max(root.lo, root.hi))


@wp.func
def bvh_closest_hit_stackless(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    ray = bvh_ray(h, o, d)
    if not (ray_valid(ray) and tmin <= tmax):
        return empty_hit()
    return traverse_stackless(h, ray, tmin, tmax, 0)


@wp.func
def bvh_any_hit_stackless(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    ray = bvh_ray(h, o, d)
    if not (ray_valid(ray) and tmin <= tmax):
        return empty_hit()
    return traverse_stackless(h, ray, tmin, tmax, 1)


@wp.func
def bvh_closest_hit_ordered(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    ray = bvh_ray(h, o, d)
    if not (ray_valid(ray) and tmin <= tmax):
        return empty_hit()
    return traverse_ordered(h, ray, tmin, tmax, 0)


@wp.func
def bvh_any_hit_ordered(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    ray = bvh_ray(h, o, d)
    if not (ray_valid(ray) and tmin <= tmax):
        return empty_hit()
    return traverse_ordered(h, ray, tmin, tmax, 1)


@wp.func
def bvh_closest_hit_heap(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    ray = bvh_ray(h, o, d)
    if not (ray_valid(ray) and tmin <= tmax):
        return empty_hit()
    return traverse_heap(h, ray, tmin, tmax, 0)


@wp.func
def bvh_any_hit_heap(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    ray = bvh_ray(h, o, d)
    if not (ray_valid(ray) and tmin <= tmax):
        return empty_hit()
    return traverse_heap(h, ray, tmin, tmax, 1)


# The defaults: the fastest variant per query type, measured single-thread against warp_mesh on the
# shared scenes (ordered is ahead for closest hits, the stackless walk for any hits). Each is one
# traversal inlined; a runtime switch between variants cost ~10% (larger kernel code).
@wp.func
def bvh_closest_hit(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    """Closest hit in [tmin, tmax): the ordered traversal."""
    return bvh_closest_hit_ordered(h, o, d, tmin, tmax)


@wp.func
def bvh_any_hit(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    """Any hit in [tmin, tmax) (occlusion): the stackless skip-pointer walk."""
    return bvh_any_hit_stackless(h, o, d, tmin, tmax)
