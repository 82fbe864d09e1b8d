"""bih: bounding interval hierarchy (Wächter & Keller 2006) built level by level in Warp kernels;
near/far traversal with a small fixed stack over fat clip planes."""

import math

import numpy as np
import warp as wp

from .kernels import bih as K
from .kernels import kdtree as KD

from .accel import Accel, register, tree_stats
from .params import Param, check_budget

NODE_BYTES = 12
SPLITS = ("middle", "sah")
# Bytes the build holds per triangle at its peak, from the arrays _build allocates (a tree has at
# most 2N - 1 nodes: no leaf is empty; a level at most N nodes, its children at most N):
_BUILD_BYTES_PER_TRI = (
    2 * NODE_BYTES  # the node array (2N words triples at most) ...
    + 2 * NODE_BYTES  # ... and its exact-size copy
    + 24  # triangle boxes
    + 4 * 4 + 4 * 2  # refs, ref_node, side flags, their scan; next level's refs, ref_node
    + 4  # leaf order
    + 36 * 2  # triangles in leaf order (and their fast-test layout)
    + 4  # tri_ids
    + 2 * (8 + 48 + 24 + 24 + 16 + 16)  # per node, this level and the next: start, count, candidate and
                                       # real boxes, centre bounds, kind/axis/split/cnt_l/lmax/rmin, scans
)
_BUDGET_FIXED = 4096  # scalars, scan totals


def _scalar(a, i):
    return int(a[i : i + 1].numpy()[0])


@register("bih")
class BihAccel(Accel):
    """Bounding interval hierarchy: two clip planes per node (the left child's max and the right
    child's min on one axis), 12-byte nodes, every triangle in exactly one leaf (stored in leaf
    order; ``tri_ids`` maps back to scene indices). The build, in kernels per level: box centre
    bounds -> the split: binned SAH on the planes each bin boundary gives (default), or the paper's
    global heuristic, the middle of the spatial candidate box's longest axis (halved without a node
    while one side would be empty) -> classify by box centre with atomic min/max of the planes ->
    the local SAH on those planes decides leaves (up to max_leaf_size) -> scans -> emit. Nodes are breadth-first (pairs of siblings adjacent). In-kernel
    queries: ``bih_closest_hit(accel.handle, o, d, tmin, tmax)`` and ``bih_any_hit``."""

    handle_type = K.Bih
    # the trace kernel has scaled the direction already; the query's own rescale is then one compare
    closest_fn = K.bih_closest_hit
    any_fn = K.bih_any_hit
    trace_closest_fn = K.bih_closest_prescaled
    trace_any_fn = K.bih_any_prescaled

    @classmethod
    def schema(cls):
        return {
            # the BVH's measured ratio (a node visit ~ one watertight test here): the same kind of node
            # measured (bench, 2 views, one thread): sah traced 1.5x (bunny) and 2.1x (sponza) faster
            # primary rays than middle, for ~2x the build time
            "split": Param("sah", "split rule: binned SAH on the two planes, or the paper's global heuristic "
                           "(middle of the spatial candidate box's longest axis; faster build, slower trace)",
                           "str", choices=SPLITS),
            "bins": Param(16, "SAH bins per axis (split='sah')", "int", lo=2, hi=int(K.MAX_BINS)),
            "cost_ratio": Param(1.0, "SAH intersection : traversal cost, deciding leaves from the two planes "
                                "found", "number", lo=0.0, lo_open=True),
            "max_leaf_size": Param(16, "nodes with more triangles always split (unless at max_depth or "
                                   "coincident); at most this many, the SAH decides", "int", lo=1, hi=1 << 16),
            "max_depth": Param(None, "deepest level (a leaf there whatever its size); None: 2 log2 N + 8 "
                               "(capped at the traversal stack)", "int", lo=0, hi=int(K.STACK_SIZE), none=True),
            "max_memory_bytes": Param(2**32, "the build's peak (kept plus temporary arrays), checked before "
                                      "allocating", "bytes"),
        }

    @classmethod
    def variants(cls):
        """One traversal; the two split rules (the other parameters change the tree, not the code that
        runs: the index-split and depth-limit paths are data-driven, tests/test_bih.py builds them)."""
        return [("default", {}), ("middle", {"split": "middle"})]

    def planes(self):
        """Both clip planes of every inner node on its axis, as stored, and the root box faces."""
        w = self.arrays["nodes"].numpy().reshape(-1, 3)
        f = w.view(np.float32)
        inner = (w[:, 0] & 3) != 3
        axis = w[:, 0] & 3
        lo, hi = np.array(self.handle.lo, np.float32), np.array(self.handle.hi, np.float32)
        return [np.unique(np.concatenate([f[inner & (axis == k), 1], f[inner & (axis == k), 2],
                                          [lo[k], hi[k]]])).astype(np.float32) for k in range(3)]

    def max_depth(self):
        d = self.param("max_depth")
        if d is None:
            d = int(round(2 * math.log2(max(1, self.scene.num_triangles)) + 8))
        return min(d, int(K.STACK_SIZE))

    def build_bytes_estimate(self) -> int:
        per_tri = _BUILD_BYTES_PER_TRI
        if self.param("split") == "sah":
            # count, upper and lower plane per node, axis and bin; a level splits at most N / 2 nodes
            per_tri += 3 * self.param("bins") * 12 // 2 + 1
        return per_tri * max(1, self.scene.num_triangles) + _BUDGET_FIXED

    def _check_params(self):
        super()._check_params()
        n = self.scene.num_triangles
        if 2 * n >= 1 << 29:
            raise ValueError(f"bih: {n} triangles do not fit the node layout (child index and leaf offset "
                             f"in 30 bits: fewer than 2^28 triangles)")
        check_budget("bih", self.build_bytes_estimate(), self.param("max_memory_bytes"),
                     f"the build (estimated peak for {n} triangles)")

    def _modules(self):
        return [K, KD]

    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        verts = self.scene.tri_verts_array(dev)
        p = self.param
        max_depth = self.max_depth()
        sah = p("split") == "sah"
        nb = int(p("bins"))

        def timed(name, fn):
            with self.timed_pass(name):
                return fn()

        big = 3.0e38
        lo0 = wp.full(1, wp.vec3(big, big, big), dtype=wp.vec3, device=dev)
        hi0 = wp.full(1, wp.vec3(-big, -big, -big), dtype=wp.vec3, device=dev)
        tri_lo = wp.empty(max(n, 1), dtype=wp.vec3, device=dev)
        tri_hi = wp.empty(max(n, 1), dtype=wp.vec3, device=dev)
        refs = wp.empty(max(n, 1), dtype=int, device=dev)
        ref_node = wp.empty(max(n, 1), dtype=int, device=dev)

        def root():
            wp.launch(KD.scene_bounds, 3 * n, [verts, lo0, hi0], device=dev)
            wp.launch(K.tri_bounds, n, [verts, tri_lo, tri_hi], device=dev)
            wp.launch(KD.init_root, n, [refs, ref_node], device=dev)

        timed("bounds", root)
        root_lo = lo0.numpy()[0]
        root_hi = hi0.numpy()[0]
        if n == 0:
            root_lo = root_hi = np.zeros(3, np.float32)
        ext = root_hi.astype(np.float64) - root_lo
        ext_max = float(ext.max())
        # areas of extents times this power of two (largest root extent in [1, 2)): exact, no overflow
        area_scale = 2.0 ** -math.floor(math.log2(ext_max)) if ext_max > 0 and math.isfinite(ext_max) else 1.0
        area_scale = min(max(area_scale, 2.0**-126), 2.0**126)
        area_eps = 1e-6  # of the scaled root extent (~1): flat boxes still rank by their other extents

        max_nodes = max(1, 2 * n - 1)
        words = wp.zeros(3 * max_nodes, dtype=int, device=dev)
        planes = words.view(float)
        order = wp.empty(max(n, 1), dtype=int, device=dev)

        nd_start = wp.zeros(1, dtype=int, device=dev)
        nd_count = wp.full(1, n, dtype=int, device=dev)
        cand_lo, cand_hi = wp.clone(lo0), wp.clone(hi0)
        box_lo, box_hi = wp.clone(lo0), wp.clone(hi0)
        if n == 0:
            cand_lo.zero_(), cand_hi.zero_(), box_lo.zero_(), box_hi.zero_()
        m, r = 1, n
        node_total, leaf_total, depth = 0, 0, 0
        while m > 0:
            c_lo = wp.full(m, wp.vec3(big, big, big), dtype=wp.vec3, device=dev)
            c_hi = wp.full(m, wp.vec3(-big, -big, -big), dtype=wp.vec3, device=dev)
            kind = wp.empty(m, dtype=int, device=dev)
            axis = wp.empty(m, dtype=int, device=dev)
            split = wp.empty(m, dtype=float, device=dev)

            def choose():
                wp.launch(K.centre_bounds, r, [refs, ref_node, tri_lo, tri_hi, c_lo, c_hi], device=dev)
                if sah:
                    cnt = wp.zeros(m * 3 * nb, dtype=int, device=dev)
                    bhi = wp.full(m * 3 * nb, -big, dtype=float, device=dev)
                    blo = wp.full(m * 3 * nb, big, dtype=float, device=dev)
                    wp.launch(K.sah_bins, r, [refs, ref_node, tri_lo, tri_hi, nd_count, c_lo, c_hi, nb, depth,
                                              max_depth, cnt, bhi, blo], device=dev)
                    wp.launch(K.sah_choose, m, [nd_count, box_lo, box_hi, c_lo, c_hi, nb, depth, max_depth,
                                                float(area_scale), float(area_eps), cnt, bhi, blo, kind, axis,
                                                split], device=dev)
                else:
                    wp.launch(K.choose_split, m, [nd_count, cand_lo, cand_hi, box_lo, box_hi, c_lo, c_hi, depth,
                                                  max_depth, kind, axis, split], device=dev)

            timed("split", choose)
            right = wp.empty(max(r, 1), dtype=int, device=dev)
            scan_r = wp.empty(max(r, 1), dtype=int, device=dev)
            cnt_l = wp.zeros(m, dtype=int, device=dev)
            lmax = wp.full(m, -big, dtype=float, device=dev)
            rmin = wp.full(m, big, dtype=float, device=dev)
            timed("classify", lambda: wp.launch(K.classify, r, [
                refs, ref_node, tri_lo, tri_hi, nd_start, nd_count, kind, axis, split, c_lo, c_hi, nb, right, cnt_l,
                lmax, rmin],
                device=dev))
            child_nodes = wp.zeros(m + 1, dtype=int, device=dev)
            leaf_refs = wp.zeros(m + 1, dtype=int, device=dev)
            child_off = wp.empty(m + 1, dtype=int, device=dev)
            leaf_off = wp.empty(m + 1, dtype=int, device=dev)

            def sizes():
                wp.launch(K.finalize, m, [nd_count, box_lo, box_hi, kind, axis, cnt_l, lmax, rmin,
                                          int(p("max_leaf_size")), float(p("cost_ratio")), float(area_scale),
                                          float(area_eps), child_nodes, leaf_refs], device=dev)
                wp.utils.array_scan(child_nodes, child_off, inclusive=False)
                wp.utils.array_scan(leaf_refs, leaf_off, inclusive=False)
                if r > 0:
                    wp.utils.array_scan(right, scan_r, inclusive=False)

            timed("scan", sizes)
            new_m, leaf_r = _scalar(child_off, m), _scalar(leaf_off, m)
            new_r = r - leaf_r
            nm = max(new_m, 1)
            next_start = wp.empty(nm, dtype=int, device=dev)
            next_count = wp.empty(nm, dtype=int, device=dev)
            next_cand = [wp.empty(nm, dtype=wp.vec3, device=dev) for _ in range(2)]
            next_box = [wp.empty(nm, dtype=wp.vec3, device=dev) for _ in range(2)]
            next_refs = wp.empty(max(new_r, 1), dtype=int, device=dev)
            next_node = wp.empty(max(new_r, 1), dtype=int, device=dev)

            def emit():
                wp.launch(K.emit_nodes, m, [
                    nd_start, nd_count, cand_lo, cand_hi, box_lo, box_hi, kind, axis, split, cnt_l, lmax, rmin,
                    child_off, leaf_off, node_total, node_total + m, leaf_total, words, planes,
                    next_start, next_count, next_cand[0], next_cand[1], next_box[0], next_box[1]], device=dev)
                wp.launch(K.emit_refs, r, [refs, ref_node, nd_start, kind, right, scan_r, cnt_l, child_off,
                                           leaf_off, leaf_total, order, next_refs, next_node], device=dev)

            timed("emit", emit)
            node_total += m
            leaf_total += leaf_r
            if new_m > 0:
                depth += 1
            m, r = new_m, new_r
            nd_start, nd_count = next_start, next_count
            cand_lo, cand_hi = next_cand
            box_lo, box_hi = next_box
            refs, ref_node = next_refs, next_node

        def assemble():
            nodes = wp.empty(3 * node_total, dtype=int, device=dev)
            wp.copy(nodes, words, count=3 * node_total)
            sorted_verts = wp.empty(max(3 * n, 1), dtype=wp.vec3, device=dev)
            wp.launch(KD.gather_tris, n, [verts, order, sorted_verts], device=dev)
            return nodes, sorted_verts

        nodes, sorted_verts = timed("assemble", assemble)
        del words, planes

        h = K.Bih()
        h.tris = self.triangles(sorted_verts)
        h.words = nodes
        h.planes = nodes.view(float)
        h.tri_ids = order
        h.lo = wp.vec3(*root_lo.tolist())
        h.hi = wp.vec3(*root_hi.tolist())
        h.mag = float(np.abs(np.concatenate([root_lo, root_hi])).max())
        self.handle = h
        self.arrays["nodes"] = nodes
        self.arrays["tri_ids"] = order

        w = nodes.numpy().reshape(-1, 3)
        self.stats.update(
            **tree_stats(w[(w[:, 0] & 3) == 3, 1], n, node_total, depth, max_depth),
            node_bytes=NODE_BYTES,
            cost_ratio=float(p("cost_ratio")),
            max_leaf_size=int(p("max_leaf_size")),
            split=p("split"),
        )

    # ---- host-side decoding (tests, debugging)
    def leaves(self):
        """(lo, hi, scene triangle indices) of every leaf: the box the clip planes on the path give
        (root box clipped by each ancestor's plane on its axis), walking the tree on the host."""
        w = self.arrays["nodes"].numpy().reshape(-1, 3)
        f = w.view(np.float32)
        ids = self.arrays["tri_ids"].numpy()
        out, todo = [], [(0, np.float32(self.handle.lo), np.float32(self.handle.hi))]
        while todo:
            i, lo, hi = todo.pop()
            w0 = int(w[i, 0])
            if (w0 & 3) == 3:
                off = w0 >> 2
                out.append((lo, hi, ids[off : off + int(w[i, 1])]))
                continue
            a, c = w0 & 3, w0 >> 2
            hl, lr = hi.copy(), lo.copy()
            hl[a] = min(hl[a], f[i, 1])
            lr[a] = max(lr[a], f[i, 2])
            todo.append((c, lo, hl))
            todo.append((c + 1, lr, hi))
        return out
