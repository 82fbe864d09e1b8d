"""octree: sparse octree built level by level in Warp kernels (Morton-keyed children, radix sort), traversed
stackless in the ray's octant order with parent pointers."""

import math

import numpy as np
import warp as wp

from .kernels import grid as G
from .kernels import octree as K

from .accel import Accel, concat_into, register, tree_stats
from .grid_common import checked_scan, grid_setup
from .params import BudgetError, Param, check_budget

TRI_BYTES = 36
# one level while it is built: per reference (prim, node, mask, count, offset), per node (coordinates,
# count, start, child sum, split, leaf refs and offsets, 8 child flags, first child), per new
# reference (sort keys and values at twice the count, heads, their scan, its node), per new node
# (coordinates, start, parent, count), per leaf reference (its list)
REF_BYTES = 5 * 4
NODE_BYTES = 12 + 7 * 4 + 8 * 4
NEW_REF_BYTES = 16 + 3 * 4
NEW_NODE_BYTES = 12 + 3 * 4
LEAF_REF_BYTES = 4
# kept per node: two words and the parent index
KEPT_NODE_BYTES = 12


def _scalar(a, i):
    return int(a[i : i + 1].numpy()[0])


@register("octree")
class OctreeAccel(Accel):
    """Sparse octree over the cube of the padded scene box. Per level, in kernels: the children each
    reference's triangle overlaps (shared triangle-box test) -> split where the node has more than
    leaf_size references, is above max_depth and splitting pays (traversal_cost (1 + children / 4) +
    sum_k n_k / 4 < n, in triangle tests) -> scans -> (child Morton key, prim) pairs, radix-sorted -> the next level's
    nodes. Triangles that overlap several leaves are referenced by each. In-kernel queries:
    ``octree_closest_hit(accel.handle, o, d, tmin, tmax)`` and ``octree_any_hit``."""

    handle_type = K.Octree
    closest_fn = K.octree_closest_hit
    any_fn = K.octree_any_hit
    trace_closest_fn = K.octree_closest_prescaled
    trace_any_fn = K.octree_any_prescaled

    @classmethod
    def schema(cls):
        return {
            # measured single-thread against warp_mesh on camera rays (bunny, sponza): 3 best of 1.5-5
            "traversal_cost": Param(3.0, "cost of one node visit in triangle tests: a node of n references splits only where "
                                    "traversal_cost (1 + children / 4) + sum of the children's references / 4 < n",
                                    "number", lo=0.0, lo_open=True, hi=1e6),
            "leaf_size": Param(None, "nodes with at most this many references stay leaves; None: "
                               "floor(5/3 traversal_cost), at least 1 (below it no split can pay)", "int", lo=1,
                               hi=1 << 20, none=True),
            "max_depth": Param(None, "deepest level; None: ceil(log4(N / leaf_size)) + 3 + ceil(log2(longest / "
                               "middle extent of the scene box)), a surface's cells at that depth", "int", lo=0,
                               hi=int(K.MAX_DEPTH), none=True),
            "max_memory_bytes": Param(4 * 2**30, "the build's peak, checked before each level allocates (a level "
                                      "that would pass it is not split)", "bytes"),
        }

    @classmethod
    def variants(cls):
        """One traversal and one builder: no option changes which code runs."""
        return [("default", {})]

    # ---- derived parameters
    def leaf_size(self) -> int:
        s = self.param("leaf_size")
        if s is None:
            s = max(1, int(math.floor(5.0 / 3.0 * float(self.param("traversal_cost")))))
        return int(s)

    def max_depth(self, ext=None) -> int:
        d = self.param("max_depth")
        if d is not None:
            return int(d)
        n = max(1, self.scene.num_triangles)
        d = math.ceil(math.log(max(n / self.leaf_size(), 1.0), 4)) + 3
        if ext is not None:
            e = np.sort(np.asarray(ext, np.float64))
            if e[1] > 0:
                d += int(min(8, max(0, math.ceil(math.log2(e[2] / e[1])))))
        return int(min(max(d, 1), K.MAX_DEPTH))

    def _check_params(self):
        super()._check_params()
        n = self.scene.num_triangles
        least = n * (TRI_BYTES + REF_BYTES + LEAF_REF_BYTES) + NODE_BYTES + KEPT_NODE_BYTES
        check_budget("octree", least, self.param("max_memory_bytes"), f"the root level of {n} triangles")

    def _modules(self):
        return [G, K]

    def planes(self):
        """Per axis the mid-planes of the inner nodes and the root cube's faces, as the traversal
        computes them (geometry.grid_plane in float32), sorted and unique."""
        depth, coord, inner = self._node_info()
        lo = np.asarray(self._lo, np.float32)
        sizes = self.arrays["sizes"].numpy()
        out = []
        for a in range(3):
            s = sizes[depth[inner] + 1]
            mids = lo[a] + (2 * coord[inner, a] + 1).astype(np.float32) * s
            faces = lo[a] + np.float32([0, 1]) * sizes[0]
            out.append(np.unique(np.concatenate([mids, faces]).astype(np.float32)))
        return out

    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        verts = self.scene.tri_verts_array(dev)

        def timed(name, fn):
            with self.timed_pass(name):
                return fn()

        # the root cube: the padded scene box (grid.padded_box) grown to its longest edge
        lo, hi, _ = timed("bounds", lambda: grid_setup(verts, 1.0, 1))
        ext = hi.astype(np.float64) - lo
        edge = np.float32(ext.max())
        while np.any(lo + edge < hi):
            edge = np.nextafter(edge, np.float32(np.inf))
        max_depth = self.max_depth(ext)
        leaf_size = self.leaf_size()
        tc = float(self.param("traversal_cost"))
        budget = self.param("max_memory_bytes")
        sizes_np = (np.float64(edge) * 2.0 ** -np.arange(max_depth + 2, dtype=np.float64)).astype(np.float32)
        sizes = wp.array(sizes_np, dtype=float, device=dev)
        lo_v = wp.vec3(*lo.tolist())
        tris = timed("triangles", self.triangles)

        refs = wp.empty(max(n, 1), dtype=int, device=dev)
        ref_node = wp.empty(max(n, 1), dtype=int, device=dev)
        timed("bounds", lambda: wp.launch(K.init_root, n, [refs, ref_node], device=dev))
        nd_coord = wp.zeros(1, dtype=wp.vec3i, device=dev)
        nd_start = wp.zeros(1, dtype=int, device=dev)
        nd_count = wp.full(1, n, dtype=int, device=dev)
        level_words, level_parents, level_prims = [], [], []
        parents = wp.full(1, -1, dtype=int, device=dev)
        m, r = 1, n
        node_total, leaf_total, depth = 0, 0, 0
        stopped_by = None
        kept = n * TRI_BYTES + sizes_np.nbytes
        while m > 0:
            can_split = 1 if depth < max_depth else 0
            masks = wp.zeros(max(r, 1), dtype=int, device=dev)
            nd_sum = wp.zeros(m, dtype=int, device=dev)
            nd_kids = wp.zeros(m, dtype=int, device=dev)
            if can_split and r:
                timed("children", lambda: wp.launch(K.child_masks, r, [
                    verts, refs, ref_node, nd_coord, nd_count, lo_v, float(sizes_np[depth + 1]), leaf_size, masks,
                    nd_sum, nd_kids], device=dev))
            split = wp.empty(m, dtype=int, device=dev)
            leaf_refs = wp.zeros(m + 1, dtype=int, device=dev)
            leaf_off = wp.empty(m + 1, dtype=int, device=dev)
            counts = wp.zeros(r + 1, dtype=int, device=dev)
            offsets = wp.empty(r + 1, dtype=int, device=dev)
            held = kept + KEPT_NODE_BYTES * node_total + 4 * leaf_total + r * REF_BYTES + m * NODE_BYTES
            while True:
                def decide():
                    wp.launch(K.decide_split, m, [nd_count, nd_sum, nd_kids, leaf_size, can_split, tc, split, leaf_refs],
                              device=dev)
                    wp.launch(K.ref_child_counts, r, [ref_node, masks, split, counts], device=dev)

                timed("split", decide)
                leaf_r = timed("scan", lambda: checked_scan(leaf_refs, leaf_off, m, r, "octree", "leaf references",
                                                            "max_depth"))
                new_r = timed("scan", lambda: checked_scan(counts, offsets, r, 8 * r, "octree", "references",
                                                           "max_depth or leaf_size"))
                need = held + new_r * (NEW_REF_BYTES + NEW_NODE_BYTES) + leaf_r * LEAF_REF_BYTES
                if new_r > 0 and need > budget:
                    stopped_by = "max_memory_bytes"
                    can_split = 0  # this level stays leaves
                    continue
                check_budget("octree", need, budget, f"level {depth} ({m} nodes, {r} references) as leaves")
                break
            keys = wp.empty(2 * max(new_r, 1), dtype=int, device=dev)
            values = wp.empty(2 * max(new_r, 1), dtype=int, device=dev)
            leaf_prims = wp.empty(max(leaf_r, 1), dtype=int, device=dev)
            timed("emit", lambda: wp.launch(K.emit_refs, r, [
                refs, ref_node, masks, split, nd_start, offsets, leaf_off, keys, values, leaf_prims], device=dev))
            if new_r:
                end_bit = max(1, int(8 * m - 1).bit_length())
                timed("sort", lambda: wp.utils.radix_sort_pairs(keys, values, new_r, 0, end_bit))
            heads = wp.zeros(new_r + 1, dtype=int, device=dev)
            head_scan = wp.empty(new_r + 1, dtype=int, device=dev)
            if new_r:
                timed("emit", lambda: wp.launch(K.key_heads, new_r, [keys, heads], device=dev))
            new_m = timed("scan", lambda: checked_scan(heads, head_scan, new_r, new_r, "octree", "nodes", "max_depth"))
            next_coord = wp.empty(max(new_m, 1), dtype=wp.vec3i, device=dev)
            next_start = wp.empty(max(new_m, 1), dtype=int, device=dev)
            next_count = wp.empty(max(new_m, 1), dtype=int, device=dev)
            next_parent = wp.empty(max(new_m, 1), dtype=int, device=dev)
            next_node = wp.empty(max(new_r, 1), dtype=int, device=dev)
            child_flags = wp.zeros(8 * m, dtype=int, device=dev)
            first_child = wp.zeros(m, dtype=int, device=dev)
            words = wp.empty(2 * m, dtype=int, device=dev)

            def nodes():
                if new_r:
                    wp.launch(K.emit_nodes, new_r, [keys, heads, head_scan, nd_coord, node_total, next_coord, next_start,
                                                    next_parent, next_node, child_flags, first_child], device=dev)
                    wp.launch(K.node_counts, new_m, [next_start, new_m, new_r, next_count], device=dev)
                wp.launch(K.node_words, m, [split, nd_count, child_flags, first_child, leaf_off, node_total + m,
                                            leaf_total, words], device=dev)

            timed("nodes", nodes)
            level_words.append(words)
            level_parents.append(parents)
            level_prims.append((leaf_prims, leaf_r))
            node_total += m
            leaf_total += leaf_r
            if new_m:
                depth += 1
            m, r = new_m, new_r
            nd_coord, nd_start, nd_count, parents = next_coord, next_start, next_count, next_parent
            refs, ref_node = values, next_node

        # one node array, one parent array, one reference list (levels in order)
        final = KEPT_NODE_BYTES * node_total + 4 * leaf_total
        check_budget("octree", kept + 2 * final, budget, f"the assembly of {node_total} nodes and {leaf_total} "
                     f"references", lower="max_depth")
        all_words = wp.empty(2 * node_total, dtype=int, device=dev)
        all_parents = wp.empty(node_total, dtype=int, device=dev)
        prims = wp.empty(max(leaf_total, 1), dtype=int, device=dev)

        def assemble():
            concat_into(all_words, [(w, w.shape[0] // 2) for w in level_words], scale=2)  # 2 words a node
            concat_into(all_parents, [(p, w.shape[0] // 2) for w, p in zip(level_words, level_parents)])
            concat_into(prims, level_prims)

        timed("assemble", assemble)
        del level_words, level_parents, level_prims

        h = K.Octree()
        h.tris = tris
        h.words = all_words
        h.parents = all_parents
        h.prims = prims
        h.sizes = sizes
        h.lo = lo_v
        h.hi = wp.vec3(*(lo + edge).astype(np.float32).tolist())
        h.depth = int(depth)
        h.max_steps = 2 * node_total + 2
        self.handle = h
        self._lo = lo.astype(np.float32)
        self.arrays["nodes"] = all_words
        self.arrays["parents"] = all_parents
        self.arrays["prims"] = prims
        self.arrays["sizes"] = sizes

        w = all_words.numpy().reshape(-1, 2)
        self.stats.update(
            **tree_stats(w[(w[:, 0] & 3) == 1, 0] >> 2, n, node_total, depth, max_depth),
            leaf_size=int(leaf_size),
            traversal_cost=tc,
            root_lo=tuple(float(x) for x in lo),
            root_edge=float(edge),
            stopped_by=stopped_by,
        )

    # ---- host-side decoding (planes, tests): mirrors the node accessors in kernels/octree.py
    def _node_info(self):
        """(depth, coordinates (nodes, 3), inner flag) of every node, decoded level by level."""
        w = self.arrays["nodes"].numpy().reshape(-1, 2)
        nn = w.shape[0]
        depth = np.zeros(nn, np.int64)
        coord = np.zeros((nn, 3), np.int64)
        inner = (w[:, 0] & 3) == 0
        level = np.array([0])
        while level.size:
            nxt = []
            for i in level[inner[level]]:
                mask = int(w[i, 0]) >> 2
                first = int(w[i, 1])
                q = 0
                for k in range(8):
                    if (mask >> k) & 1:
                        j = first + q
                        q += 1
                        depth[j] = depth[i] + 1
                        coord[j] = 2 * coord[i] + np.array([k & 1, (k >> 1) & 1, (k >> 2) & 1])
                        nxt.append(j)
            level = np.array(nxt, np.int64)
        return depth, coord, inner

    def leaves(self):
        """List of (lo, hi, prims) for every leaf (boxes as the traversal computes them)."""
        depth, coord, inner = self._node_info()
        w = self.arrays["nodes"].numpy().reshape(-1, 2)
        prims = self.arrays["prims"].numpy()
        sizes = self.arrays["sizes"].numpy()
        out = []
        for i in np.nonzero(~inner)[0]:
            s = sizes[depth[i]]
            blo = (self._lo + coord[i].astype(np.float32) * s).astype(np.float32)
            bhi = (self._lo + (coord[i] + 1).astype(np.float32) * s).astype(np.float32)
            c = int(w[i, 0]) >> 2
            out.append((blo, bhi, prims[int(w[i, 1]) : int(w[i, 1]) + c]))
        return out
