"""kdtree: SAH kd-tree built level by level in Warp kernels; near/far (stack) or kd-restart traversal."""

import math

import numpy as np
import warp as wp

from .kernels import kdtree as K

from .accel import Accel, concat_into, register, tree_stats
from .params import Param, check_budget

TRAVERSALS = {"stack": 0, "restart": 1}

# bytes held per reference while one level is built (refs, ref_node, clipped box 24, side flags,
# their scans, next level's refs + ref_node + carried box 24) plus its final leaf entry
_BUILD_BYTES_PER_REF = 4 + 4 + 24 + 4 * 4 + 8 + 24 + 4
# per level node: box 24, start, count, tight box 24, axis, counts, 6 alloc/scan words, words 8, bins slot
_BUILD_BYTES_PER_NODE = 24 + 8 + 24 + 4 + 8 + 24 + 8 + 8


def _final_bytes(nodes: int, refs: int) -> int:
    """The assembly and depth-first layout of the kept tree: per node the level lists' words, the
    assembled words, sizes, positions, pairs and the permuted copy; per leaf reference the level
    lists', the assembled and the reordered entries. (The level lists stay until the layout is done:
    released before it, the kept arrays landed in reused memory and traced 4-5 % slower, measured.)"""
    return 36 * nodes + 12 * refs


def _scalar(a, i):
    return int(a[i : i + 1].numpy()[0])


@register("kdtree")
class KdTreeAccel(Accel):
    """SAH kd-tree (lecture cost model). Triangles are first stored in Morton order of their
    centroids (``tri_ids`` maps back to scene indices). Per level, in kernels: reference bounds
    (clipped to the node box by default) -> binned (or, in small nodes, exact) bound events -> split
    choice (empty-space cut-off first, SAH with an empty bonus; either only when it beats the leaf
    cost; leaf at max_depth or small volume) -> side flags (straddlers tested against each child box)
    -> scans -> emit children and leaves. Then one contiguous node array in depth-first order of
    sibling pairs, leaf lists in the same order. In-kernel queries:
    ``kdtree_closest_hit(accel.handle, o, d, tmin, tmax)`` and ``kdtree_any_hit``."""

    handle_type = K.KdTree
    # the trace kernel scales every direction to max |d| in [1, 2) first (exactly, by a power of two),
    # so it calls the queries that skip the kd-tree's own rescale; user kernels call
    # kdtree_closest_hit / kdtree_any_hit, which rescale any direction
    closest_fn = K.kdtree_closest_hit_prescaled
    any_fn = K.kdtree_any_hit_prescaled

    def trace_funcs(self):
        """The chosen traversal compiled in (no runtime switch on the handle's traversal field)."""
        return K.QUERIES[TRAVERSALS[self.param("traversal")]][2:]

    def query_funcs(self):
        return K.QUERIES[TRAVERSALS[self.param("traversal")]][:2]

    @classmethod
    def schema(cls):
        return {
            # the lecture's 80:1; with clipping and the 8 + log2 N depth limit, 2 and 80 measured within
            # noise (bunny, sponza, teapot); without them 80 built 7-8x duplication
            "cost_ratio": Param(80.0, "SAH intersection : traversal cost", "number", lo=0.0, lo_open=True),
            "leaf_cost": Param(0.0, "cost of visiting a leaf (in traversal steps), charged to each child", "number",
                               lo=0.0),
            "empty_bonus": Param(0.2, "SAH discount for a candidate with an empty side", "number", lo=0.0, hi=1.0,
                                 hi_open=True),
            "empty_cut": Param(0.1, "split off an empty slab of at least this fraction of the extent first (1: "
                               "never)", "number", lo=0.0, hi=1.0, lo_open=True),
            "min_volume": Param(1e-9, "small-volume stop, fraction of the root volume", "number", lo=0.0),
            "max_depth": Param(None, "deepest level; None: round(8 + log2 N) (deeper trees traced no faster on the "
                               "shared scenes but took up to 2x the build time and memory)", "int", lo=0,
                               hi=int(K.STACK_SIZE), none=True),
            "max_ref_factor": Param(8.0, "references (leaf entries) at most this many per triangle", "number",
                                    lo=1.0),
            "bins": Param(32, "SAH bins per axis", "int", lo=2, hi=1024),
            "clip": Param(True, "bound events of triangles clipped to the node box (perfect splits), else of "
                          "their boxes", "bool"),
            "traversal": Param("stack", "near/far with a stack, or the stackless kd-restart", "str",
                               choices=tuple(sorted(TRAVERSALS))),
            "max_memory_bytes": Param(2**32, "the arrays the build holds at once: the root level is checked before "
                                      "building; a deeper level is built only where it and the final assembly "
                                      "fit, else its nodes become leaves (stats['stopped_by'])", "bytes"),
        }

    @classmethod
    def variants(cls):
        """Default (stack traversal, clipped bounds), the stackless restart traversal, and the build
        without clipping (another bound-event code path)."""
        return [("default", {}), ("restart", {"traversal": "restart"}), ("clip=off", {"clip": False})]

    def planes(self):
        """Split planes per axis exactly as the traversal reads them (word0 of inner nodes as float32,
        axis tag in the low mantissa bits included), sorted and unique."""
        w = self.arrays["nodes"].numpy().reshape(-1, 2)
        f = w.view(np.float32)[:, 0]
        inner = (w[:, 0] & 3) != 3
        axis = w[:, 0] & 3
        return [np.unique(f[inner & (axis == k)]).astype(np.float32) for k in range(3)]

    def _check_params(self):
        super()._check_params()
        p = self.param
        m = p("max_memory_bytes")
        # up front: the root level (scene and Morton-ordered copies, one reference per triangle, a
        # one-leaf tree); each later level is built only while the build's live arrays, that level
        # and the final assembly fit, else the remaining nodes become leaves (stats["stopped_by"])
        check_budget("kdtree", self.build_bytes_estimate(), m, "the root level (estimated)")

    def build_bytes_estimate(self) -> int:
        """Bytes the root level holds: the vertices and their Morton-ordered copy (and the fast test's
        precomputed copy), Morton keys and ids, one reference per triangle with its level arrays."""
        n = self.scene.num_triangles
        copies = 3 if self.triangle_test == "fast" else 2
        return n * (36 * copies + 16 + 4 + _BUILD_BYTES_PER_REF) + _final_bytes(1, n) + _BUILD_BYTES_PER_NODE

    def _modules(self):
        return [K]

    def max_depth(self):
        d = self.param("max_depth")
        if d is None:
            d = int(round(8 + math.log2(max(1, self.scene.num_triangles))))
        return min(d, K.STACK_SIZE)

    def _triangles(self, verts):
        """Triangles struct over ``verts`` (Morton order) in the layout ``triangle_test`` asks for."""
        from .kernels.brute_force import precompute_fast

        tris = K.Triangles()
        if self.triangle_test == "fast":
            data = self.alloc(verts.shape[0], wp.vec3, "fast triangle data")
            wp.launch(precompute_fast, self.scene.num_triangles, [verts, data], device=self.device)
            tris.data, tris.fast = data, 1
        else:
            tris.data, tris.fast = verts, 0
        self.arrays["triangles"] = tris.data
        return tris

    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        verts = self.hold_inputs(self.scene.tri_verts_array(dev))
        p = self.param
        nb = p("bins")
        max_depth = self.max_depth()
        max_refs = int(p("max_ref_factor") * n)
        mem_limit = p("max_memory_bytes")

        def timed(name, fn):
            with self.timed_pass(name):
                fn()

        big = 3.0e38
        nd_lo = self.alloc(1, wp.vec3, "kd-tree build", fill=wp.vec3(big, big, big))
        nd_hi = self.alloc(1, wp.vec3, "kd-tree build", fill=wp.vec3(-big, -big, -big))
        refs = self.alloc(n, int, "kd-tree build")
        ref_node = self.alloc(n, int, "kd-tree build")

        def root():
            wp.launch(K.scene_bounds, 3 * n, [verts, nd_lo, nd_hi], device=dev)
            wp.launch(K.init_root, n, [refs, ref_node], device=dev)

        timed("bounds", root)

        # triangles stored in Morton order of their centroids: leaves near in space test triangles near
        # in memory (measured ~8% on the 69K-triangle bunny); tri_ids maps hits back to scene order
        codes = self.alloc(2 * max(n, 1), int, "kd-tree build")
        tri_ids = self.alloc(2 * max(n, 1), int, "kd-tree build")
        sorted_verts = self.alloc(3 * n, wp.vec3, "kd-tree build")

        def morton():
            wp.launch(K.morton_codes, n, [verts, nd_lo, nd_hi, codes, tri_ids], device=dev)
            wp.utils.radix_sort_pairs(codes, tri_ids, n)
            wp.launch(K.gather_tris, n, [verts, tri_ids, sorted_verts], device=dev)

        timed("morton", morton)
        ids = self.alloc(max(n, 1), int, "kd-tree build")
        wp.copy(ids, tri_ids, count=n)
        tri_ids = ids
        codes = None  # the Morton keys go
        verts = sorted_verts
        tris = self._triangles(verts)
        nd_start = self.alloc(1, int, "kd-tree build", fill=0)
        nd_count = self.alloc(1, int, "kd-tree build", fill=n)
        root_lo = nd_lo.numpy()[0]
        root_hi = nd_hi.numpy()[0]
        ext = (root_hi.astype(np.float64) - root_lo)
        diag = float(np.linalg.norm(ext))
        vol_eps = max(diag * 1e-6, 1e-30)
        root_vol = float(np.prod(np.maximum(ext, vol_eps)))
        min_volume = p("min_volume") * root_vol
        # areas and volumes are computed of extents times this power of two (largest root extent in
        # [1, 2)): exact, so trees are the same as unscaled, but scenes of magnitude 1e20 or 1e-20 no
        # longer overflow / underflow float32 (which made them one leaf)
        ext_max = float(ext.max())
        area_scale = 2.0 ** -math.floor(math.log2(ext_max)) if ext_max > 0 and math.isfinite(ext_max) else 1.0
        area_scale = min(max(area_scale, 2.0**-126), 2.0**126)
        min_volume_s = min_volume * area_scale**3
        vol_eps_s = vol_eps * area_scale
        # thinnest child slab: a build heuristic only (slabs thinner than the traversal's rounding pad
        # would be visited together with their neighbours); traversal is exact without it
        min_width = 1e-6 * (float(np.abs(np.concatenate([root_lo, root_hi])).max()) + diag)

        level_words, level_prims = [], []
        m, r = 1, n
        node_total, leaf_total, depth = 0, 0, 0
        stopped_by = None
        ref_lo = self.alloc(r, wp.vec3, "kd-tree build")  # then each level's from emit_refs
        ref_hi = self.alloc(r, wp.vec3, "kd-tree build")
        have_prev = 0
        while m > 0:
            tight_lo = self.alloc(m, wp.vec3, "kd-tree build", fill=wp.vec3(big, big, big))
            tight_hi = self.alloc(m, wp.vec3, "kd-tree build", fill=wp.vec3(-big, -big, -big))
            timed("bounds", lambda: wp.launch(
                K.ref_bounds, r, [verts, refs, ref_node, nd_lo, nd_hi, ref_lo, ref_hi, tight_lo, tight_hi,
                                 int(p("clip")), have_prev], device=dev))

            need = self.alloc(m + 1, int, "kd-tree build", fill=0)
            bin_slot = self.alloc(m + 1, int, "kd-tree build")

            def slots():
                wp.launch(K.bin_flags, m, [nd_count, need], device=dev)
                wp.utils.array_scan(need, bin_slot, inclusive=False)

            timed("scan", slots)
            n_slots = _scalar(bin_slot, m)
            bins = self.alloc(max(1, n_slots * 6 * nb), int, "kd-tree build", fill=0)
            timed("bins", lambda: wp.launch(
                K.bin_events, r, [ref_node, ref_lo, ref_hi, nd_lo, nd_hi, nd_count, bin_slot, nb, bins], device=dev))

            axis = self.alloc(m, int, "kd-tree build")
            words = self.alloc(2 * m, int, "kd-tree build", fill=0)
            words_f = words.view(float)
            force = 0
            while True:
                timed("split", lambda: (
                    wp.launch(K.choose_split, m, [
                        nd_lo, nd_hi, nd_start, nd_count, tight_lo, tight_hi, bin_slot, bins, ref_lo, ref_hi,
                        nb, depth, max_depth, force, float(p("cost_ratio")), float(p("leaf_cost")), float(p("empty_bonus")),
                        float(p("empty_cut")), float(min_volume_s), float(vol_eps_s), float(min_width),
                        float(area_scale), axis, words_f],
                        device=dev),
                    wp.launch(K.tag_axis, m, [axis, words], device=dev)))
                flag_l = self.alloc(r, int, "kd-tree build")
                flag_r = self.alloc(r, int, "kd-tree build")
                cnt_l = self.alloc(m, int, "kd-tree build", fill=0)
                cnt_r = self.alloc(m, int, "kd-tree build", fill=0)
                timed("classify", lambda: wp.launch(K.classify, r, [
                    verts, refs, ref_node, ref_lo, ref_hi, nd_lo, nd_hi, axis, words_f,
                    flag_l, flag_r, cnt_l, cnt_r], device=dev))
                child_refs = self.alloc(m + 1, int, "kd-tree build", fill=0)
                leaf_refs = self.alloc(m + 1, int, "kd-tree build", fill=0)
                child_nodes = self.alloc(m + 1, int, "kd-tree build", fill=0)
                ref_off = self.alloc(m + 1, int, "kd-tree build")
                leaf_off = self.alloc(m + 1, int, "kd-tree build")
                child_off = self.alloc(m + 1, int, "kd-tree build")

                def alloc():
                    wp.launch(K.node_alloc, m, [axis, nd_count, cnt_l, cnt_r, child_refs, leaf_refs, child_nodes],
                              device=dev)
                    wp.utils.array_scan(child_refs, ref_off, inclusive=False)
                    wp.utils.array_scan(leaf_refs, leaf_off, inclusive=False)
                    wp.utils.array_scan(child_nodes, child_off, inclusive=False)

                timed("scan", alloc)
                new_r, leaf_r, new_m = _scalar(ref_off, m), _scalar(leaf_off, m), _scalar(child_off, m)
                # bounds: references (leaf entries so far + live ones never shrink) and memory: what the
                # build holds, the next level's arrays and the final assembly of all that is kept
                need_bytes = (self._live_bytes + 8 * r + 4 * leaf_r + new_r * _BUILD_BYTES_PER_REF
                              + new_m * _BUILD_BYTES_PER_NODE + _final_bytes(node_total + m + new_m,
                                                                            leaf_total + leaf_r + new_r))
                if force == 0 and new_r > 0 and (leaf_total + leaf_r + new_r > max_refs or need_bytes > mem_limit):
                    stopped_by = "max_ref_factor" if leaf_total + leaf_r + new_r > max_refs else "max_memory_bytes"
                    force = 1
                    continue
                break

            scan_l = self.alloc(r, int, "kd-tree build")
            scan_r = self.alloc(r, int, "kd-tree build")

            def scans():
                wp.utils.array_scan(flag_l, scan_l, inclusive=False)
                wp.utils.array_scan(flag_r, scan_r, inclusive=False)

            timed("scan", scans)
            next_lo = self.alloc(max(new_m, 1), wp.vec3, "kd-tree build")
            next_hi = self.alloc(max(new_m, 1), wp.vec3, "kd-tree build")
            next_start = self.alloc(max(new_m, 1), int, "kd-tree build")
            next_count = self.alloc(max(new_m, 1), int, "kd-tree build")
            next_refs = self.alloc(max(new_r, 1), int, "kd-tree build")
            next_node = self.alloc(max(new_r, 1), int, "kd-tree build")
            leaf_prims = self.alloc(max(leaf_r, 1), int, "kd-tree build")
            next_ref_lo = self.alloc(max(new_r, 1), wp.vec3, "kd-tree build")
            next_ref_hi = self.alloc(max(new_r, 1), wp.vec3, "kd-tree build")

            def emit():
                wp.launch(K.emit_nodes, m, [
                    axis, nd_lo, nd_hi, nd_count, cnt_l, cnt_r, ref_off, leaf_off, child_off,
                    leaf_total, node_total + m, words, words_f, next_lo, next_hi, next_start, next_count], device=dev)
                wp.launch(K.emit_refs, r, [
                    refs, ref_node, axis, nd_start, flag_l, flag_r, scan_l, scan_r, cnt_l, ref_off, leaf_off,
                    child_off, leaf_prims, next_refs, next_node, ref_lo, ref_hi, next_ref_lo, next_ref_hi], device=dev)

            timed("emit", emit)
            level_words.append(words)
            level_prims.append((leaf_prims, leaf_r))
            node_total += m
            leaf_total += leaf_r
            if new_m > 0:
                depth += 1
            m, r = new_m, new_r
            nd_lo, nd_hi, nd_start, nd_count = next_lo, next_hi, next_start, next_count
            refs, ref_node = next_refs, next_node
            ref_lo, ref_hi, have_prev = next_ref_lo, next_ref_hi, 1

        # one contiguous node array (breadth-first, as emitted) and one leaf primitive list
        all_words = self.alloc(2 * node_total, int, "kd-tree build")
        prims = self.alloc(max(leaf_total, 1), int, "kd-tree build")

        def assemble():
            concat_into(all_words, [(w, w.shape[0]) for w in level_words])
            concat_into(prims, level_prims)

        timed("assemble", assemble)
        bases = np.cumsum([0] + [w.shape[0] // 2 for w in level_words])

        # depth-first layout of the sibling pairs (breadth-first order scatters a ray's path)
        def layout():
            size = self.alloc(node_total, int, "kd-tree build")
            pos = self.alloc(node_total, int, "kd-tree build", fill=0)
            pair = self.alloc(node_total, int, "kd-tree build")
            for lv in reversed(range(len(bases) - 1)):
                wp.launch(K.subtree_sizes, int(bases[lv + 1] - bases[lv]), [all_words, int(bases[lv]), size], device=dev)
            pair.fill_(1)  # root's children at 1, 2 (only entry 0 is read before it is written)
            for lv in range(len(bases) - 1):
                wp.launch(K.dfs_positions, int(bases[lv + 1] - bases[lv]), [all_words, int(bases[lv]), size, pos, pair],
                          device=dev)
            out = self.alloc(all_words.shape[0], int, "kd-tree nodes")
            wp.launch(K.permute_nodes, node_total, [all_words, pos, pair, out], device=dev)
            return out

        def leaf_order(words, prims):
            size = self.alloc(node_total, int, "kd-tree build")
            off = self.alloc(node_total, int, "kd-tree build")
            out = self.alloc(prims.shape[0], int, "leaf references")
            wp.launch(K.leaf_sizes, node_total, [words, size], device=dev)
            wp.utils.array_scan(size, off, inclusive=False)
            wp.launch(K.reorder_prims, node_total, [words, off, prims, out], device=dev)
            return out

        with self.timed_pass("layout"):
            all_words = layout()
            prims = leaf_order(all_words, prims)
        # the level lists and the last level's arrays go (closures above name them: rebound, not deleted)
        level_words = level_prims = refs = ref_node = ref_lo = ref_hi = nd_lo = nd_hi = nd_start = nd_count = None

        h = K.KdTree()
        h.tris = tris
        h.words = all_words
        h.splits = all_words.view(float)
        h.prims = prims
        h.tri_ids = tri_ids
        h.lo = wp.vec3(*root_lo.tolist())
        h.hi = wp.vec3(*root_hi.tolist())
        h.mag = float(np.abs(np.concatenate([root_lo, root_hi])).max())
        h.traversal = TRAVERSALS[p("traversal")]
        self.handle = h
        self.arrays["nodes"] = all_words
        self.arrays["prims"] = prims
        self.arrays["tri_ids"] = tri_ids

        w = all_words.numpy().reshape(-1, 2)
        self.stats.update(
            **tree_stats(w[(w[:, 0] & 3) == 3, 0] >> 2, n, node_total, depth, max_depth),
            stopped_by=stopped_by,
            traversal=p("traversal"),
        )

    # ---- host-side decoding (tests, debugging): mirrors the node accessors in kernels/kdtree.py
    def leaves(self):
        """List of (lo, hi, prims) for every leaf, walking the tree on the host."""
        w = self.arrays["nodes"].numpy().reshape(-1, 2)
        f = self.arrays["nodes"].numpy().view(np.float32).reshape(-1, 2)
        prims = self.arrays["tri_ids"].numpy()[self.arrays["prims"].numpy()]  # scene triangle indices
        lo0 = np.array(self.handle.lo, dtype=np.float32)
        hi0 = np.array(self.handle.hi, dtype=np.float32)
        out, todo = [], [(0, lo0, hi0)]
        while todo:
            i, lo, hi = todo.pop()
            w0, w1 = int(w[i, 0]), int(w[i, 1])
            if (w0 & 3) == 3:
                c = w0 >> 2
                out.append((lo, hi, prims[w1 : w1 + c]))
                continue
            a, s = w0 & 3, f[i, 0]
            hl, lr = hi.copy(), lo.copy()
            hl[a] = s
            lr[a] = s
            todo.append((w1, lo, hl))
            todo.append((w1 + 1, lr, hi))
        return out
