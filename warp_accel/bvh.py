"""bvh: bounding volume hierarchy built level by level in kernels (median, binned SAH, sweep SAH) or
bottom-up by agglomerative clustering (PLOC), optionally improved by subtree reinsertion, stored depth-first with skip indices; stackless, ordered-stack and closest-first-heap traversals of
the binary tree, and a 4-wide tree collapsed from it by the SAH (the default traversal). The binary
nodes may also carry spheres, 14-DOPs or oriented boxes (bounding_volume), which the ordered
traversal then tests."""

import math
import time

import numpy as np
import warp as wp

from .kernels import bvh as K
from .kernels import kdtree as KD  # its Morton codes order the PLOC leaves

from . import parallel
from .accel import Accel, register
from .params import Param, check_budget

BUILDERS = ("binned_sah", "sweep_sah", "median")  # top-down, level by level
# bottom-up: PLOC, parallel locally-ordered clustering (Meister & Bittner 2018) of the Morton-sorted
# triangles into a pointer tree, then emitted to the same depth-first layout (emit_cluster_tree)
BOTTOM_UP = ("ploc",)
# traversal -> (closest-hit query, any-hit query)
TRAVERSALS = {
    "stackless": (K.bvh_closest_hit_stackless, K.bvh_any_hit_stackless),
    "ordered": (K.bvh_closest_hit_ordered, K.bvh_any_hit_ordered),
    "heap": (K.bvh_closest_hit_heap, K.bvh_any_hit_heap),
    "wide4": (K.bvh_closest_hit_wide4, K.bvh_any_hit_wide4),
}
WIDE_TRAVERSALS = ("wide4",)  # these need the 4-wide nodes; the others the binary ones
# "auto": the fastest per query type (what bvh_closest_hit / bvh_any_hit are), measured
# single-thread against warp_mesh on the shared scenes, several views each: wide4 for both
# (closest and shadow rays faster than every binary traversal on every scene and view measured)
AUTO_CLOSEST = "wide4"
AUTO_ANY = "wide4"
NODE_BYTES = 32
WIDE_NODE_BYTES = 128
# bounding_volume -> (closest-hit, any-hit) ordered traversal testing it, kernels.bvh.node_volumes'
# kind code, bytes per binary node on top of the node (h.bv); the box itself is the node's
BOUNDING_VOLUMES = {
    "aabb": (None, 0, 0),
    "sphere": ((K.bvh_closest_hit_sphere, K.bvh_any_hit_sphere), 1, 16),
    "dop14": ((K.bvh_closest_hit_dop14, K.bvh_any_hit_dop14), 2, 32),
    "obb": ((K.bvh_closest_hit_obb, K.bvh_any_hit_obb), 3, 64),
}


@register("bvh")
class BvhAccel(Accel):
    handle_type = K.BvhHandle
    closest_fn = K.bvh_closest_hit
    any_fn = K.bvh_any_hit

    @classmethod
    def schema(cls):
        return {
            "builder": Param("binned_sah", "binary tree builder: binned SAH, exact sweep SAH (binned below "
                             "sweep_levels), median split (top-down), or ploc (bottom-up clustering)", "str",
                             choices=BUILDERS + BOTTOM_UP),
            "ploc_radius": Param(16, "ploc: neighbours searched on each side in the Morton-sorted cluster array",
                                 "int", lo=1, hi=256),
            "ploc_max_iterations": Param(None, "ploc: nearest-neighbour merge passes before the clusters left are "
                                         "paired off by position (halving per pass); None: 8 * log2(triangles) + 32",
                                         "int", lo=0, hi=1 << 20, none=True),
            "reinsert_passes": Param(0, "after any builder: passes of subtree reinsertion (Bittner et al. 2013), "
                                     "each moving the reinsert_batch most inefficient nodes to their best place; "
                                     "0: off", "int", lo=0, hi=64),
            "reinsert_batch": Param(0.05, "reinsertion: fraction of the tree's nodes taken out per pass", "number",
                                    lo=0.0, lo_open=True, hi=1.0),
            "traversal": Param("auto", "closest-hit traversal (and any-hit unless any_traversal is set); auto: "
                               "wide4, the fastest measured for both (ordered for a bounding_volume other than aabb)",
                               "str", choices=("auto",) + tuple(TRAVERSALS)),
            "any_traversal": Param(None, "any-hit traversal; None: as traversal", "str",
                                   choices=("auto",) + tuple(TRAVERSALS), none=True),
            "bounding_volume": Param("aabb", "binary node volume the traversal tests: aabb (the node boxes), sphere "
                                     "(around each box centre, holding the node's triangles), dop14 (the box and "
                                     "four diagonal slabs) or obb (a box on the node's principal axes); other than "
                                     "aabb: the same tree, ordered traversal only", "str",
                                     choices=tuple(BOUNDING_VOLUMES)),
            # Ct: a binary node, and for the collapse a wide node visit (~ one watertight test here, measured)
            "cost_ratio": Param(1.0, "SAH intersection : traversal cost, for the binary splits and the 4-wide "
                                "collapse", "number", lo=0.0, lo_open=True),
            "max_leaf_size": Param(8, "most triangles per binary leaf", "int", lo=1, hi=1 << 16),
            "bins": Param(16, "SAH bins per axis (binned_sah, and sweep_sah below sweep_levels)", "int", lo=2,
                          hi=int(K.MAX_BINS)),
            "bin_axes": Param(3, "axes binned per node: 3, or 1 (the largest centroid extent only, Wald 2007: "
                              "about a third of the binning work)", "int", lo=1, hi=3),
            "sweep_levels": Param(64, "sweep_sah: levels that use the exact sweep; deeper ones bin", "int", lo=0,
                                  hi=1 << 16),
            "max_depth": Param(48, "deepest binary level (the traversal stack holds 64)", "int", lo=1,
                               hi=int(K.STACK_SIZE)),
            "slices": Param(None, "partition work items per node; None: 1 on the CPU, 4 on a GPU", "int", lo=1,
                            hi=1024, none=True),
            "max_memory_bytes": Param(4 * 2**30, "the arrays the build holds at once (its peak), checked before "
                                      "building (an estimate up to the level loop) and before each allocation",
                                      "bytes"),
            "rebuild_growth": Param(1.3, "update(mode='auto') rebuilds when a refit's SAH cost exceeds the last "
                                    "build's by this factor", "number", lo=1.0),
        }

    def _check_params(self):
        super()._check_params()
        if self.param("bin_axes") not in (1, 3):
            raise ValueError(f"bvh: bin_axes must be 1 or 3, got {self.param('bin_axes')!r}")
        bv = self.param("bounding_volume")
        if bv != "aabb" and self._selected() != ("ordered", "ordered"):
            raise ValueError(f"bvh: bounding_volume={bv!r} has the ordered traversal only; got traversal="
                             f"{self.param('traversal')!r}, any_traversal={self.param('any_traversal')!r} (use "
                             f"'ordered' or 'auto')")
        check_budget("bvh", self.build_bytes_estimate(), self.param("max_memory_bytes"),
                     "the build up to its level loop (estimated)")
        # balanced halving must reach max_leaf_size within max_depth
        n = self.scene.num_triangles
        if self.keeps_wide() and (max(1, n) - 1) >> (31 - self.leaf_bits()) > 0:
            raise ValueError(f"bvh: {n} triangles with max_leaf_size={self.param('max_leaf_size')} do not fit "
                             f"the 4-wide leaf references (31 bits of first slot and count); lower max_leaf_size")
        need = max(0, math.ceil(math.log2(max(1, -(-n // self.param("max_leaf_size"))))))
        if need > self.param("max_depth"):
            raise ValueError(f"bvh: {n} triangles need depth {need} with max_leaf_size="
                             f"{self.param('max_leaf_size')} > max_depth={self.param('max_depth')}")

    @classmethod
    def variants(cls):
        out = [("default", {})]
        for b in BUILDERS:
            for t in TRAVERSALS:
                out.append((f"{b}-{t}", {"builder": b, "traversal": t}))
        # the bottom-up builder and the reinsertion feed the same layout, walked by the same
        # traversals: PLOC's tree on a binary traversal (the stackless walk reads every skip index),
        # a reinserted tree on the 4-wide one (tests/test_bvh_builders.py crosses the rest)
        out.append(("ploc-stackless", {"builder": "ploc", "traversal": "stackless"}))
        out.append(("binned_sah-reinsert", {"reinsert_passes": 2}))
        out.append(("binned_sah-one-axis", {"bin_axes": 1}))
        for bv in BOUNDING_VOLUMES:
            if bv != "aabb":
                out.append((bv, {"bounding_volume": bv}))
        return out

    def planes(self):
        """Node box faces (lower and upper, every node of every kept tree, and the root box the wide
        traversal tests first), as stored."""
        out = [[np.float32([self.handle.root_lo[k], self.handle.root_hi[k]])] for k in range(3)]
        if "nodes" in self.arrays:
            nodes = self.arrays["nodes"].numpy()
            for k in range(3):
                out[k] += [nodes["lo"][:, k], nodes["hi"][:, k]]
        if "wide_nodes" in self.arrays:
            w = self.arrays["wide_nodes"].numpy()
            used = w["count"] >= 0
            for k, c in enumerate("xyz"):
                out[k] += [w["lo_" + c][used], w["hi_" + c][used]]
        return [np.unique(np.concatenate(p)).astype(np.float32) for p in out]

    def _selected(self):
        """(closest-hit traversal, any-hit traversal) as chosen, "auto" resolved."""
        return self._traversal("traversal", AUTO_CLOSEST), self._traversal("any_traversal", AUTO_ANY)

    def leaf_bits(self):
        """Bits of a wide leaf reference that hold count - 1 (Bvh4Node.ref)."""
        return max(0, (self.param("max_leaf_size") - 1).bit_length())

    def keeps_binary(self):
        """Whether the build keeps the binary nodes (a binary traversal is selected)."""
        return any(t not in WIDE_TRAVERSALS for t in self._selected())

    def keeps_wide(self):
        """Whether the build makes and keeps the 4-wide nodes (wide4 is selected)."""
        return any(t in WIDE_TRAVERSALS for t in self._selected())

    def build_bytes_estimate(self) -> int:
        """Bytes the build holds at once up to the end of its level loop (checked before anything is
        built), from the sizes _build allocates there (all sized by n; the binary tree at its largest,
        2n - 1 nodes). The level scratch goes before the depth-first pass, and the later passes (kept
        nodes, the 4-wide collapse, node volumes) are sized from the real node count: each of their
        arrays is checked by Accel.alloc as it is made (stats["peak_live_bytes"] is the build's peak)."""
        n = self.scene.num_triangles
        lists = 1 if self.param("builder") == "binned_sah" else 3
        slices = self.param("slices") or (1 if self.device.is_cpu else 4)
        per_tri = (2 * 36  # the triangles' vertices and the triangle test's copy (one array where they agree)
                   + 36  # triangle boxes and centroids
                   + 2 * 60  # breadth-first node records (2n nodes at most)
                   + lists * 2 * (4 + 24)  # ping-pong lists with their slot boxes
                   + (4 if lists == 3 else 0)  # per-primitive side
                   + (12 if self.param("builder") == "sweep_sah" else 0)  # sweep areas
                   + 64 + 16 + 8  # per-level evaluation (costs, axes, counts, bins, child boxes), split rules
                   + (8 * slices if slices > 1 else 0)  # per-slice counts and offsets
                   + (16 if lists == 3 else 0))  # sort keys and values
        if self.param("builder") in BOTTOM_UP or self.param("reinsert_passes") > 0:
            per_tri += (2 * 44 + 4  # the pointer tree (2n nodes: box, children, parent, leaf range), plist
                        + 16 + 2 * 4 + 5 * 4  # Morton keys and values; cluster lists; per-pass flags and scans
                        + 2 * (4 * 4 + 4)  # emit: order, stack, counts, leaf flags, costs per node
                        + 2 * NODE_BYTES + 4  # the emitted nodes before the exact copy; the order
                        + 2 * (16 + 8))  # reinsertion: sort keys and values, heap, per node
        return per_tri * n

    def _modules(self):
        return [K, KD] if self.param("builder") in BOTTOM_UP else [K]

    def _traversal(self, name, auto):
        t = self.param(name)
        if t is None:
            t = self.param("traversal")
        if t == "auto":
            return auto if self.param("bounding_volume") == "aabb" else "ordered"
        return t

    def trace_funcs(self):
        """The chosen closest-hit and any-hit traversals, each compiled in (no runtime switch); the
        same functions serve user kernels (they rescale the direction themselves)."""
        bv = BOUNDING_VOLUMES[self.param("bounding_volume")][0]
        if bv is not None:
            return bv
        return (TRAVERSALS[self._traversal("traversal", AUTO_CLOSEST)][0],
                TRAVERSALS[self._traversal("any_traversal", AUTO_ANY)][1])

    def query_funcs(self):
        return self.trace_funcs()

    def _node_volumes(self, nodes, num_nodes, order, verts):
        """h.bv for the bounding_volume: each binary node's sphere, diagonal slabs or oriented box over its
        slot range."""
        _, code, nbytes = BOUNDING_VOLUMES[self.param("bounding_volume")]
        dev = self.device
        ranges = self.alloc(num_nodes, wp.vec2i, "node volume ranges")
        wp.launch(K.node_ranges_serial, 1, [num_nodes, nodes, ranges], device=dev)
        bv = self.alloc(num_nodes * nbytes // 16, wp.vec4, "node volumes")
        wp.launch(K.node_volumes, num_nodes, [code, nodes, ranges, verts, order, bv], device=dev)
        return bv

    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        builder = self.param("builder")
        nbins = self.param("bins")
        bin_axes = self.param("bin_axes")
        max_leaf = self.param("max_leaf_size")
        max_depth = self.param("max_depth")
        ratio = float(self.param("cost_ratio"))
        sweep_levels = self.param("sweep_levels") if builder == "sweep_sah" else 0
        reinsert_passes = self.param("reinsert_passes")
        self._builder_stats = {}
        nlists = 1 if builder == "binned_sah" else 3
        slices = self.param("slices") or (1 if dev.is_cpu else 4)
        # one list on one slice: the partition also bins the children (one pass per level)
        fused = builder == "binned_sah" and slices == 1
        passes = self.stats["pass_seconds"]

        def timed(name, fn, *a, **kw):
            with self.timed_pass(name):
                return fn(*a, **kw)

        def launch(name, kernel, dim, args):
            timed(name, wp.launch, kernel, dim, args, device=dev)

        # per-level kernels are recorded once per buffer parity and replayed with the few
        # arguments that change (packing ~25 arguments per launch dominated small scenes)
        recorded = {}

        def replay_untimed(kernel, dim, args, vary, key):
            cmd = recorded.get(key)
            if cmd is None:
                cmd = wp.launch(kernel, dim, args, device=dev, record_cmd=True)
                recorded[key] = cmd
            else:
                for i in vary:
                    cmd.set_param_at_index(i, args[i])
                cmd.set_dim(dim)
            cmd.launch()

        def replay(name, kernel, dim, args, vary, parity=0):
            with self.timed_pass(name):
                replay_untimed(kernel, dim, args, vary, (kernel, parity))

        # the per-node partition over the host threads (interleaved nodes: the top levels' few large
        # nodes spread over the threads); one recorded command per thread slot
        part_threads = parallel.default_threads() if dev.is_cpu else 1

        def replay_nodes(name, kernel, m, args, vary, parity):
            nargs = len(args)

            def part(first, stride, count):
                replay_untimed(kernel, count, args + [first, stride], tuple(vary) + (nargs, nargs + 1),
                               (kernel, parity, first, stride))

            with self.timed_pass(name):
                parallel.run_interleaved(part, m, part_threads, min_per_thread=1)

        max_nodes = max(1, 2 * n - 1)
        verts = self.hold_inputs(self.scene.tri_verts_array(dev))

        # --- per-triangle boxes and centroids, root bounds
        def alloc():
            a = {}
            a["tri_lo"] = self.alloc(n, wp.vec3, "tri_lo")
            a["tri_hi"] = self.alloc(n, wp.vec3, "tri_hi")
            a["cent"] = self.alloc(n, wp.vec3, "cent")
            a["n_lo"] = self.alloc(max_nodes, wp.vec3, "n_lo")
            a["n_hi"] = self.alloc(max_nodes, wp.vec3, "n_hi")
            a["n_clo"] = self.alloc(max_nodes, wp.vec3, "n_clo")
            a["n_chi"] = self.alloc(max_nodes, wp.vec3, "n_chi")
            a["n_start"] = self.alloc(max_nodes, int, "n_start", fill=0)
            a["n_count"] = self.alloc(max_nodes, int, "n_count", fill=0)
            a["n_child"] = self.alloc(max_nodes, int, "n_child", fill=-1)
            return a

        A = timed("alloc", alloc)
        inf = float("inf")
        for key, v in (("n_lo", inf), ("n_hi", -inf), ("n_clo", inf), ("n_chi", -inf)):
            A[key][0:1].fill_(wp.vec3(v, v, v))
        A["n_count"][0:1].fill_(n)
        launch("prim_bounds", K.prim_bounds, n, [verts, A["tri_lo"], A["tri_hi"], A["cent"], A["n_lo"], A["n_hi"],
                                                 A["n_clo"], A["n_chi"]])

        ct = None  # the pointer tree of the bottom-up builder or of the reinsertion
        if builder in BOTTOM_UP:
            ct, ct_root, ct_num = self._ploc_tree(A, launch, timed)
        else:
            # --- primitive lists: one in any order (binned), or one per axis sorted by centroid
            lists = self.alloc(nlists * n, int, "lists")
            other = self.alloc(nlists * n, int, "other")
            bufs = [lists, other]  # level L reads bufs[L % 2] and writes bufs[(L + 1) % 2]
            if nlists == 1:
                launch("lists", K.iota, n, [lists])
            else:
                keys = self.alloc(2 * n, float, "keys")
                vals = self.alloc(2 * n, int, "vals")
                for axis in range(3):
                    launch("sort", K.centroid_keys, n, [A["cent"], axis, keys, vals])
                    timed("sort", wp.utils.radix_sort_pairs, keys, vals, n)
                    launch("sort", K.copy_int, n, [vals, lists, axis * n])
                del keys, vals
            slo = self.alloc(nlists * n, wp.vec3, "slo")
            shi = self.alloc(nlists * n, wp.vec3, "shi")
            launch("lists", K.gather_slots, nlists * n, [lists, A["tri_lo"], A["tri_hi"], slo, shi])
            other_lo = self.alloc(nlists * n, wp.vec3, "other_lo")
            other_hi = self.alloc(nlists * n, wp.vec3, "other_hi")
            side = self.alloc(n if nlists == 3 else 1, int, "side", fill=0)  # per-prim side, three lists only
            right_area = self.alloc(3 * n, float, "right_area") if sweep_levels > 0 else None

            # per-level scratch, sized for the widest level (<= n nodes)
            cap = max(1, n)
            e_cost = self.alloc(cap, float, "e_cost")
            e_axis = self.alloc(cap, int, "e_axis")
            e_nleft = self.alloc(cap, int, "e_nleft")
            e_bin = self.alloc(cap, int, "e_bin")
            e_box = self.alloc(4 * cap, wp.vec3, "e_box")  # per node: left lo, hi, right lo, hi
            E = [e_cost, e_axis, e_nleft, e_bin, e_box]
            s_rule = self.alloc(cap, int, "s_rule")
            s_axis = self.alloc(cap, int, "s_axis")
            s_nleft = self.alloc(cap, int, "s_nleft")
            s_bin = self.alloc(cap, int, "s_bin")
            do_split = self.alloc(cap + 1, int, "do_split")
            child_off = self.alloc(cap + 1, int, "child_off")
            child_off_host = child_off.numpy() if dev.is_cpu else None
            slice_left = self.alloc(cap * slices + 1, int, "slice_left") if slices > 1 else None
            slice_off = self.alloc(cap * slices + 1, int, "slice_off") if slices > 1 else do_split  # unread
            levels = []  # (begin, end) of each level's nodes
            lb, le = 0, 1
            level = 0
            while lb < le:
                levels.append((lb, le))
                m = le - lb
                if level < sweep_levels:
                    launch("eval", K.eval_sweep, m, [lb, n, A["n_start"], A["n_count"], slo, shi, right_area] + E)
                    bin_rule = 0
                elif builder == "median":
                    launch("eval", K.eval_median, m, [lb, n, A["n_start"], A["n_count"], A["n_clo"], A["n_chi"], slo,
                                                      shi] + E)
                    bin_rule = 0
                elif not fused or level == 0:
                    launch("eval", K.eval_binned, m, [lb, nbins, bin_axes, max_leaf, ratio, A["n_start"], A["n_count"],
                                                      A["n_clo"], A["n_chi"], slo, shi] + E)
                    bin_rule = 1
                else:
                    bin_rule = 1  # evaluated by the previous level's partition_binned
                if dev.is_cpu:
                    # one thread anyway: split, scan and emit in one launch (launch overhead per level)
                    replay("split", K.split_level_serial, 1, [lb, le, m, level, max_depth, max_leaf, ratio, bin_rule,
                                                              nlists, A["n_start"], A["n_count"], A["n_child"], A["n_lo"],
                                                              A["n_hi"], A["n_clo"], A["n_chi"], e_cost, e_axis, e_nleft,
                                                              e_bin, e_box, s_rule, s_axis, s_nleft, s_bin, do_split,
                                                              child_off], (0, 1, 2, 3, 7))
                    nsplit = int(child_off_host[m])  # a view of the CPU array: no copy
                else:
                    replay("split", K.split_nodes, m, [lb, m, level, max_depth, max_leaf, ratio, bin_rule, nlists,
                                                       A["n_count"], A["n_lo"], A["n_hi"], A["n_clo"], A["n_chi"],
                                                       e_cost, e_axis, e_nleft, e_bin, s_rule, s_axis, s_nleft, s_bin,
                                                       do_split], (0, 1, 2, 6))
                    timed("split", wp.utils.array_scan, do_split[:m + 1], child_off[:m + 1], inclusive=False)
                    nsplit = int(child_off[m:m + 1].numpy()[0])
                    replay("split", K.emit_children, m, [lb, le, A["n_start"], A["n_count"], A["n_child"], A["n_lo"],
                                                         A["n_hi"], A["n_clo"], A["n_chi"], do_split, child_off, s_rule,
                                                         s_nleft, e_box], (0, 1))
                if nsplit == 0:
                    break
                ms = m * slices
                inline_side = 1 if nlists == 1 else 0
                if not inline_side:
                    launch("partition", K.mark_sides, ms, [lb, n, nbins, slices, A["n_start"], A["n_count"],
                                                           A["n_clo"], A["n_chi"], s_rule, s_axis, s_nleft, s_bin,
                                                           lists, slo, shi, side])
                if fused:
                    replay_nodes("partition", K.partition_binned, m, [lb, nbins, bin_axes, max_leaf, ratio, A["n_start"],
                                                                      A["n_count"], A["n_child"], A["n_lo"], A["n_hi"],
                                                                      A["n_clo"], A["n_chi"], s_rule, s_axis, s_nleft,
                                                                      s_bin, child_off, lists, slo, shi, other, other_lo,
                                                                      other_hi] + E, (0,), level % 2)
                for li in range(0 if fused else nlists):
                    base = li * n
                    if slices > 1:
                        launch("partition", K.count_left, ms, [lb, base, nbins, slices, inline_side, A["n_start"],
                                                               A["n_count"], A["n_clo"], A["n_chi"], s_rule, s_axis,
                                                               s_nleft, s_bin, lists, slo, shi, side, slice_left])
                        timed("partition", wp.utils.array_scan, slice_left[:ms], slice_off[:ms], inclusive=False)
                    launch("partition", K.scatter_sides, ms, [lb, base, nbins, slices, inline_side, A["n_start"],
                                                              A["n_count"], A["n_child"], A["n_clo"], A["n_chi"], s_rule,
                                                              s_axis, s_nleft, s_bin, slice_off, lists, slo, shi, side,
                                                              other, other_lo, other_hi, A["n_lo"], A["n_hi"]])
                if slices > 1 and not fused:
                    launch("partition", K.halve_bounds, m, [lb, s_rule, A["n_child"], A["n_start"], A["n_count"],
                                                            other_lo, other_hi, A["n_lo"], A["n_hi"], A["n_clo"],
                                                            A["n_chi"]])
                lists, other = other, lists
                slo, other_lo = other_lo, slo
                shi, other_hi = other_hi, shi
                lb, le = le, le + 2 * nsplit
                level += 1

            num_nodes = levels[-1][1]
            depth = len(levels) - 1
            # the level scratch goes before the depth-first pass allocates the kept nodes (the build's
            # peak is then the larger of the level loop and the collapse, not their sum); the recorded
            # launches hold their arguments
            recorded.clear()
            del slo, shi, other_lo, other_hi, side, right_area, E, e_cost, e_axis, e_nleft, e_bin, e_box
            del s_rule, s_axis, s_nleft, s_bin, do_split, child_off, child_off_host, slice_left, slice_off
            keep_a = reinsert_passes > 0  # _emit_tree reads the node arrays
            if not keep_a:
                for key in ("tri_lo", "tri_hi", "cent", "n_clo", "n_chi"):
                    del A[key]
            # the ordered traversal pushes at most one entry per level below the root
            if depth > max_depth or depth > int(K.STACK_SIZE):
                raise ValueError(f"bvh: depth {depth} exceeds max_depth {max_depth} (builder bug)")

            # --- depth-first order: subtree sizes bottom-up, offsets top-down, then scatter
            size = self.alloc(num_nodes, int, "size")
            dfs = self.alloc(num_nodes, int, "dfs", fill=0)
            nodes = self.alloc(num_nodes, K.BvhNode, "nodes")
            order = self.alloc(n, int, "order")
            if dev.is_cpu:
                # one thread anyway: all levels in one launch (two launches per level before)
                level_end = wp.array([le for _, le in levels], dtype=int, device=dev)
                launch("dfs", K.dfs_serial, 1, [num_nodes, level_end, A["n_child"], size, A["n_lo"], A["n_hi"],
                                                A["n_start"], A["n_count"], dfs, bufs[0], bufs[1], nodes, order])
            else:
                for lb, le in reversed(levels):
                    replay("dfs", K.subtree_sizes, le - lb, [lb, A["n_child"], size], (0,))
                for level, (lb, le) in enumerate(levels):
                    replay("dfs", K.emit_level, le - lb, [lb, A["n_child"], size, A["n_lo"], A["n_hi"], A["n_start"],
                                                          A["n_count"], dfs, bufs[level % 2], nodes, order], (0,),
                           parity=level % 2)
            del bufs, lists, other, size, dfs
            recorded.clear()
            if not keep_a:
                A.clear()
        if reinsert_passes > 0 and ct is None:
            ct, ct_root, ct_num = self._cluster_tree_of(nodes, order, num_nodes, launch, timed)
        if reinsert_passes > 0:
            self._reinsert(ct, ct_root, ct_num, launch, timed)
        if ct is not None:
            nodes, order, num_nodes, depth = self._emit_tree(ct, ct_root, ct_num, A, launch, timed)
            del ct

        # --- triangles in leaf order (one copy, in the layout of triangle_test)
        src = timed("reorder", self.triangles)
        self.hold_inputs(src.data)
        tris = K.Triangles()
        tris.fast = src.fast
        tris.data = self.alloc(3 * n, wp.vec3, "tris.data")
        launch("reorder", K.reorder_tris, n, [order, src.data, tris.data])
        self.arrays["triangles"] = tris.data
        self.arrays["nodes"] = nodes
        self.arrays["prim_idx"] = order
        abs_max = wp.empty(1, dtype=float, device=dev)
        launch("reorder", K.root_abs_max, 1, [nodes, abs_max])

        # --- the 4-wide tree, collapsed from the binary one by the SAH (bottom-up costs, then the
        # nodes top-down; one thread each: every binary node is touched once)
        wide_info = None
        wnodes = wp.empty(0, dtype=K.Bvh4Node, device=dev)
        if self.keeps_wide():
            cap = max(1, (num_nodes + 1) // 2)  # <= the binary interior nodes, or 1 (a one-leaf tree)
            leaf_bits = self.leaf_bits()
            height = self.alloc(num_nodes, int, "height")
            wtmp = self.alloc(cap, K.Bvh4Node, "wtmp")
            scratch = [self.alloc(cap, int, "scratch") for _ in range(4)]
            info = self.alloc(5, int, "info", fill=0)
            sub_n = self.alloc(num_nodes, int, "sub_n")
            sub_first = self.alloc(num_nodes, int, "sub_first")
            fcost = self.alloc(num_nodes, wp.vec4, "fcost")
            fsplit = self.alloc(num_nodes, wp.vec4i, "fsplit")
            leafwin = self.alloc(num_nodes, int, "leafwin")
            launch("collapse", K.collapse_costs, 1, [num_nodes, nodes, ratio, max_leaf, sub_n, sub_first, height,
                                                     fcost, fsplit, leafwin])
            wide_sah = float(fcost[0:1].numpy()[0][0])
            launch("collapse", K.collapse4_sah_serial, 1, [nodes, fsplit, height, leafwin, sub_n, sub_first,
                                                           leaf_bits, wtmp] + scratch + [info])
            del sub_n, sub_first, fcost, fsplit, leafwin
            wide_info = [int(x) for x in info.numpy()]
            if wide_info[1] > int(K.WIDE_STACK_SIZE):
                raise ValueError(f"bvh: the wide traversal needs {wide_info[1]} stack entries > "
                                 f"{int(K.WIDE_STACK_SIZE)} (builder bug)")
            wnodes = self.hold(wp.empty(wide_info[0], dtype=K.Bvh4Node, device=dev))
            launch("collapse", K.copy_wnodes, wide_info[0], [wtmp, wnodes])
            del wtmp, scratch, height
            self.arrays["wide_nodes"] = wnodes

        h = K.BvhHandle()
        h.tris = tris
        h.nodes = nodes
        h.prim_idx = order
        h.num_nodes = num_nodes
        h.wnodes = wnodes
        h.num_wnodes = wnodes.shape[0]
        h.leaf_bits = leaf_bits if wide_info is not None else 0
        h.abs_max = float(abs_max.numpy()[0])
        root = nodes[0:1].numpy()[0]
        h.root_lo = wp.vec3(*[float(x) for x in root["lo"]])
        h.root_hi = wp.vec3(*[float(x) for x in root["hi"]])
        h.bv = wp.empty(0, dtype=wp.vec4, device=dev)
        if self.param("bounding_volume") != "aabb":
            h.bv = timed("volumes", self._node_volumes, nodes, num_nodes, order, verts)
            self.arrays["bounding_volumes"] = h.bv
        self.handle = h
        self._levels = None  # refit's per-level orders, made on the first GPU refit
        self.num_nodes = num_nodes
        wp.synchronize_device(dev)
        passes_total = sum(passes.values())

        # --- stats (after the build passes; kept out of pass_seconds' build total)
        with self.timed_pass("stats"):
            sah = wp.zeros(1, dtype=float, device=dev)
            hist = wp.zeros(max_leaf + 1, dtype=int, device=dev)
            wp.launch(K.tree_stats, num_nodes, [nodes, ratio, sah, hist], device=dev)
            hist = hist.numpy()
            leaves = int(hist.sum())
            sizes = np.arange(len(hist))
        self.stats.update({
            "builder": builder,
            "traversal": self._traversal("traversal", AUTO_CLOSEST),
            "any_traversal": self._traversal("any_traversal", AUTO_ANY),
            "nodes": num_nodes,
            "leaves": leaves,
            "depth": depth,
            "sah_cost": float(sah.numpy()[0]),
            "cost_ratio": ratio,
            "leaf_size_hist": {int(s): int(c) for s, c in zip(sizes, hist) if c},
            "mean_leaf_size": float((sizes * hist).sum() / max(1, leaves)),
            "max_leaf_size": int(sizes[hist > 0].max()) if leaves else 0,
            "build_passes_seconds": passes_total,
            "node_bytes": NODE_BYTES,
            "bounding_volume": self.param("bounding_volume"),
            "bounding_volume_bytes": BOUNDING_VOLUMES[self.param("bounding_volume")][2],  # per node, on top
            "reinsert_passes": reinsert_passes,
            **self._builder_stats,
        })
        if wide_info is not None:
            self.stats.update({
                "wide_nodes": wide_info[0],
                "wide_depth": wide_info[2],
                "wide_leaves": wide_info[3],
                "wide_mean_children": wide_info[4] / max(1, wide_info[0]),
                "wide_stack_need": wide_info[1],
                "wide_sah_cost": wide_sah,
                "wide_node_bytes": WIDE_NODE_BYTES,
            })
        self.stats["tree_sah_cost"] = self.tree_sah_cost()
        self.stats["build_tree_sah_cost"] = self.stats["tree_sah_cost"]
        if not self.keeps_binary():
            # only wide traversals selected: the binary nodes were a build step, not kept
            del self.arrays["nodes"]
            h.nodes = wp.empty(0, dtype=K.BvhNode, device=dev)
            h.num_nodes = 0
            self.stats["binary_nodes_kept"] = False
        else:
            self.stats["binary_nodes_kept"] = True

    # ---------------------------------------------------------------- bottom-up build, reinsertion
    def ploc_iteration_cap(self) -> int:
        """ploc_max_iterations, None resolved: a multiple of log2(n), the passes PLOC needs when each
        merges a fixed fraction of the clusters (the cap only binds on pathological inputs)."""
        cap = self.param("ploc_max_iterations")
        if cap is None:
            cap = 8 * max(1, math.ceil(math.log2(max(2, self.scene.num_triangles)))) + 32
        return cap

    def _pointer_tree(self, num, plist):
        dev = self.device
        ct = K.ClusterTree()
        ct.lo = wp.empty(num, dtype=wp.vec3, device=dev)
        ct.hi = wp.empty(num, dtype=wp.vec3, device=dev)
        for name in ("left", "right", "parent", "first", "count"):
            setattr(ct, name, wp.empty(num, dtype=int, device=dev))
        ct.plist = plist
        return ct

    def _ploc_tree(self, A, launch, timed):
        """PLOC: Morton-sorted leaves, then passes of nearest neighbour (within ploc_radius positions),
        merge of mutual pairs and compaction (two scans), until one cluster is left; the host reads the
        cluster count after each pass. Returns (pointer tree, root (1-element array), its nodes)."""
        dev, n = self.device, self.scene.num_triangles
        radius = self.param("ploc_radius")
        cap = self.ploc_iteration_cap()
        keys = wp.empty(2 * n, dtype=int, device=dev)
        vals = wp.empty(2 * n, dtype=int, device=dev)
        verts = self.scene.tri_verts_array(dev)
        launch("morton", KD.morton_codes, n, [verts, A["n_clo"], A["n_chi"], keys, vals])
        timed("morton", wp.utils.radix_sort_pairs, keys, vals, n)
        num = 2 * n - 1
        ct = self._pointer_tree(num, wp.empty(n, dtype=int, device=dev))
        clusters = wp.empty(n, dtype=int, device=dev)
        other = wp.empty(n, dtype=int, device=dev)
        launch("ploc", K.ploc_leaves, n, [vals, A["tri_lo"], A["tri_hi"], ct, clusters])
        del keys, vals
        nn, merge, keep, merge_end, keep_end = (wp.empty(n, dtype=int, device=dev) for _ in range(5))
        m, base, it, pair, paired = n, n, 0, 0, 0
        while m > 1:
            if it >= cap:
                pair = 1
            if it >= cap + 64:  # pairing halves the clusters: 32 passes would do
                raise RuntimeError(f"bvh: ploc did not finish in {it} passes (builder bug)")
            launch("ploc", K.ploc_nearest, m, [m, radius, pair, clusters, ct, nn])
            launch("ploc", K.ploc_flags, m, [nn, merge, keep])
            timed("ploc", wp.utils.array_scan, merge[:m], merge_end[:m], inclusive=True)
            timed("ploc", wp.utils.array_scan, keep[:m], keep_end[:m], inclusive=True)
            launch("ploc", K.ploc_merge, m, [base, clusters, nn, merge, merge_end, keep, keep_end, ct, other])
            left = int(keep_end[m - 1:m].numpy()[0])
            paired += pair
            if left == m:  # no mutual pair (only non-finite surfaces can do that): pair off by position
                pair = 1
            base += m - left
            m = left
            clusters, other = other, clusters
            it += 1
        if base != num:
            raise RuntimeError(f"bvh: ploc made {base} nodes, not {num} (builder bug)")
        self._builder_stats.update({"ploc_iterations": it, "ploc_paired_iterations": paired,
                                    "ploc_radius": radius, "ploc_max_iterations": cap})
        return ct, wp.clone(clusters[0:1]), num

    def _cluster_tree_of(self, nodes, order, num_nodes, launch, timed):
        """A top-down build's depth-first nodes as a pointer tree (for the reinsertion)."""
        ct = self._pointer_tree(num_nodes, order)
        launch("reinsert", K.clusters_from_nodes, num_nodes, [nodes, ct])
        self._builder_stats["sah_cost_before_reinsert"] = self._binary_sah(nodes, num_nodes)
        return ct, wp.zeros(1, dtype=int, device=self.device), num_nodes

    def _binary_sah(self, nodes, num_nodes):
        sah = wp.zeros(1, dtype=float, device=self.device)
        hist = wp.zeros(self.param("max_leaf_size") + 1, dtype=int, device=self.device)
        wp.launch(K.tree_stats, num_nodes, [nodes, float(self.param("cost_ratio")), sah, hist], device=self.device)
        return float(sah.numpy()[0])

    def _reinsert(self, ct, root, num, launch, timed):
        """reinsert_passes passes: the nodes by inefficiency (a parallel key pass and a sort), then the
        worst reinsert_batch of them taken out and put back at their best place (one thread)."""
        dev = self.device
        batch = min(num, max(1, math.ceil(self.param("reinsert_batch") * num)))
        keys = wp.empty(2 * num, dtype=float, device=dev)
        vals = wp.empty(2 * num, dtype=int, device=dev)
        hn = wp.empty(num + 1, dtype=int, device=dev)
        hk = wp.empty(num + 1, dtype=float, device=dev)
        moved = wp.zeros(1, dtype=int, device=dev)
        for _ in range(self.param("reinsert_passes")):
            launch("reinsert", K.reinsert_keys, num, [ct, keys, vals])
            timed("reinsert", wp.utils.radix_sort_pairs, keys, vals, num)
            launch("reinsert", K.reinsert_serial, 1, [ct, root, vals, batch, hn, hk, moved])
        self._builder_stats.update({"reinsert_batch_nodes": batch, "reinsert_moved": int(moved.numpy()[0])})

    def _emit_tree(self, ct, root, num, A, launch, timed):
        """The pointer tree in the depth-first layout (leaves merged by the SAH, depth bounded by
        max_depth): (nodes, order, node count, depth)."""
        dev, n = self.device, self.scene.num_triangles
        max_depth = self.param("max_depth")
        pre, stack, cnt, leafwin = (wp.empty(num, dtype=int, device=dev) for _ in range(4))
        cost = wp.empty(num, dtype=float, device=dev)
        estack = wp.empty(2 * max_depth + 4, dtype=wp.vec4i, device=dev)
        wide = wp.empty(2 * n - 1, dtype=K.BvhNode, device=dev)
        order = wp.empty(n, dtype=int, device=dev)
        info = wp.zeros(3, dtype=int, device=dev)
        launch("emit", K.emit_cluster_tree, 1, [root, num, ct, self.param("max_leaf_size"),
                                                float(self.param("cost_ratio")), max_depth, A["tri_lo"],
                                                A["tri_hi"], pre, stack, cnt, cost, leafwin, estack, wide, order,
                                                info])
        num_nodes, depth, overflow = (int(x) for x in info.numpy())
        if overflow or depth > max_depth or num_nodes > 2 * n - 1:
            raise RuntimeError(f"bvh: emitting the tree failed ({num_nodes} nodes, depth {depth}, "
                               f"overflow {overflow}; builder bug)")
        nodes = wp.empty(num_nodes, dtype=K.BvhNode, device=dev)
        launch("emit", K.copy_nodes, num_nodes, [wide, nodes])
        return nodes, order, num_nodes, depth

    # ---------------------------------------------------------------- refit
    @classmethod
    def can_refit(cls) -> bool:
        return True

    def tree_sah_cost(self) -> float:
        """SAH cost (relative to the root's area; Ct = 1, Ci = cost_ratio) of the tree the closest-hit
        traversal walks: the quality measure of a refit against the last build."""
        dev, h = self.device, self.handle
        ratio = float(self.param("cost_ratio"))
        sah = wp.zeros(1, dtype=float, device=dev)
        if self._selected()[0] in WIDE_TRAVERSALS:
            lo, hi = np.asarray(h.root_lo, np.float64), np.asarray(h.root_hi, np.float64)
            e = hi - lo
            area = float(e[0] * e[1] + e[1] * e[2] + e[2] * e[0])
            if area <= 0.0:
                return 1.0
            wp.launch(K.wide_sah, h.num_wnodes, [h.wnodes, area, ratio, sah], device=dev)
            return 1.0 + float(sah.numpy()[0])
        hist = wp.zeros(self.param("max_leaf_size") + 1, dtype=int, device=dev)
        wp.launch(K.tree_stats, h.num_nodes, [h.nodes, ratio, sah, hist], device=dev)
        return float(sah.numpy()[0])

    def refit(self, vertices):
        """Moves the vertices (same triangles) and recomputes every node box bottom-up, topology
        kept: no split is re-decided, so the tree's quality may drop after large motion (see
        ``stats["refit_sah_growth"]`` and ``update``). ``vertices``: the scene's shape, numpy or wp.array."""
        self.update(vertices, mode="refit")

    def _update(self, scene, mode):
        if mode == "rebuild":
            self._rebuild(scene)
            return "rebuild"
        self._refit_to(scene)
        growth = self.stats["refit_sah_growth"]
        if mode == "auto" and growth > self.param("rebuild_growth"):
            self._rebuild(scene)
            return "refit+rebuild"
        return "refit"

    def _refit_levels(self):
        """Per tree: node indices deepest level first, and each level's (begin, count); for one
        launch per level on a GPU. Computed once per build from the topology."""
        if getattr(self, "_levels", None) is None:
            out = {}
            h = self.handle
            if h.num_nodes:
                nd = h.nodes.numpy()
                skip, first = nd["skip"], nd["first"]
                frontier, levels = np.array([0]), []
                while len(frontier):
                    levels.append(frontier)
                    inner = frontier[skip[frontier] >= 0]
                    frontier = np.concatenate([inner + 1, first[inner]])
                out["binary"] = levels[::-1]
            if h.num_wnodes:
                ref = h.wnodes.numpy()["ref"]
                frontier, levels = np.array([0]), []
                while len(frontier):
                    levels.append(frontier)
                    r = ref[frontier]
                    frontier = r[r >= 0]
                out["wide"] = levels[::-1]
            self._levels = {k: (wp.array(np.concatenate(v).astype(np.int32), dtype=int, device=self.device),
                                [len(x) for x in v]) for k, v in out.items()}
        return self._levels

    def _refit_to(self, scene):
        dev, h = self.device, self.handle
        t0 = time.perf_counter()
        self.scene = scene
        verts = scene.tri_verts_array(dev)
        kept = h.tris.data
        src = self.triangles()  # the new vertices in the layout of triangle_test
        self.arrays["triangles"] = kept
        wp.launch(K.reorder_tris, scene.num_triangles, [h.prim_idx, src.data, kept], device=dev)
        if not src.fast:
            # the kept triangles are the vertices in leaf-slot order: boxes from them, read in order
            verts, slot_prim = kept, wp.empty(0, dtype=int, device=dev)
        else:
            slot_prim = h.prim_idx
        # the CPU walks each tree in one launch; a GPU (or a test, _refit_by_level) one level at a time
        levels = self._refit_levels() if not dev.is_cpu or getattr(self, "_refit_by_level", False) else None
        if h.num_nodes:
            if levels is None:
                wp.launch(K.refit_binary_serial, 1, [h.num_nodes, verts, slot_prim, h.nodes], device=dev)
            else:
                order, sizes = levels["binary"]
                for begin, count in zip(np.cumsum([0] + sizes[:-1]), sizes):
                    wp.launch(K.refit_binary_level, count, [order, int(begin), verts, slot_prim, h.nodes],
                              device=dev)
        if h.num_wnodes:
            if levels is None:
                wp.launch(K.refit_wide_serial, 1, [h.num_wnodes, verts, slot_prim, h.wnodes, h.leaf_bits],
                          device=dev)
            else:
                order, sizes = levels["wide"]
                for begin, count in zip(np.cumsum([0] + sizes[:-1]), sizes):
                    wp.launch(K.refit_wide_level, count, [order, int(begin), verts, slot_prim, h.wnodes,
                                                          h.leaf_bits], device=dev)
        if h.bv.shape[0]:
            h.bv = self._node_volumes(h.nodes, h.num_nodes, h.prim_idx, scene.tri_verts_array(dev))
            self.arrays["bounding_volumes"] = h.bv
        if h.num_nodes:
            root = h.nodes[0:1].numpy()[0]
            lo, hi = root["lo"], root["hi"]
        else:
            box = wp.empty(2, dtype=wp.vec3, device=dev)
            wp.launch(K.wide_root_box, 1, [h.wnodes, box], device=dev)
            lo, hi = box.numpy()
        h.root_lo = wp.vec3(*[float(x) for x in lo])
        h.root_hi = wp.vec3(*[float(x) for x in hi])
        h.abs_max = float(np.abs(np.concatenate([lo, hi]).astype(np.float32)).max())
        wp.synchronize_device(dev)
        seconds = time.perf_counter() - t0
        sah = self.tree_sah_cost()
        self.stats["tree_sah_cost"] = sah
        self.stats["refit_sah_growth"] = sah / self.stats["build_tree_sah_cost"]
        self.stats["refit_seconds"] = seconds
        self.stats["refits"] = self.stats.get("refits", 0) + 1

    # ---------------------------------------------------------------- point and counting queries
    def closest_point(self, points, max_dist=np.inf, threads=None):
        """Nearest point on the mesh for each point (..., 3): distance, prim, u, v, point (see
        warp_accel.queries.closest_point)."""
        from . import queries

        return queries.closest_point(self, points, max_dist=max_dist, threads=threads)

    def count_hits(self, origins, directions, tmin=0.0, tmax=np.inf, threads=None):
        """Triangles each ray crosses in [tmin, tmax), each counted once (warp_accel.queries.count_hits)."""
        from . import queries

        return queries.count_hits(self, origins, directions, tmin=tmin, tmax=tmax, threads=threads)

    def contains(self, points, allow_open=False, threads=None):
        """Inside / outside of a closed mesh by ray parity with a tie rule (warp_accel.queries.contains)."""
        from . import queries

        return queries.contains(self, points, allow_open=allow_open, threads=threads)

    def signed_distance(self, points, max_dist=np.inf, allow_open=False, threads=None):
        """Distance to the mesh, negative inside (warp_accel.queries.signed_distance)."""
        from . import queries

        return queries.signed_distance(self, points, max_dist=max_dist, allow_open=allow_open, threads=threads)
