"""two_level_grid: Kalojanov, Billeter, Slusallek 2011 -- a uniform top grid whose cells each get
their own leaf resolution, built by sorting (primitive, cell) pairs; nested 3D-DDA traversal."""


import numpy as np
import warp as wp

from .kernels import grid as G
from .kernels import two_level_grid as K

from .accel import Accel, register
from .params import Param
from .grid_common import I32_MAX, cell_sizes, check_size, checked_scan, grid_planes, grid_setup

KIND = "two_level_grid"
# (prim, cell) pair counts: the radix sort runs on twice as many int32 keys
PAIRS_MAX = I32_MAX // 2


@register("two_level_grid")
class TwoLevelGridAccel(Accel):
    handle_type = K.TwoLevelGridHandle
    closest_fn = K.two_level_grid_closest_hit
    any_fn = K.two_level_grid_any_hit
    trace_closest_fn = K.two_level_grid_closest_prescaled
    trace_any_fn = K.two_level_grid_any_prescaled

    @classmethod
    def schema(cls):
        return {
            "top_density": Param(1.0 / 16.0, "lambda1: top cells per triangle (Cleary's formula; 1/16 as in the "
                                 "authors' code)", "number", lo=0.0, lo_open=True),
            "leaf_density": Param(1.2, "lambda2: leaves per reference of a top cell", "number", lo=0.0, lo_open=True),
            "exact_leaf_test": Param(True, "drop (leaf, triangle) pairs whose triangle misses the leaf box (SAT), "
                                     "not just its bounding box", "bool"),
            "max_memory_bytes": Param(4 * 2**30, "live arrays (kept + temporary), checked before each allocation",
                                      "bytes"),
        }

    @classmethod
    def variants(cls):
        """Every option that changes which code runs: the exact leaf test only changes the build (which
        leaves reference a triangle), so it is the one variant besides the default."""
        return [("default", {}), ("bbox leaves", {"exact_leaf_test": False})]

    def planes(self, max_per_axis: int = 64):
        """[x, y, z] float32 arrays: the top-level cell planes as the traversal computes them
        (geometry.grid_plane: org + float(i) * cell_size, two float32 roundings), and the leaf planes
        of up to a few non-empty top cells (grid_plane(top cell corner, cell_size / res, i)); at most
        max_per_axis per axis."""
        org = np.array([self.handle.org[k] for k in range(3)], np.float32)
        size = np.array([self.handle.cell_size[k] for k in range(3)], np.float32)
        dims = [int(self.handle.dims[k]) for k in range(3)]
        top = grid_planes(org, size, dims, max_per_axis // 2)
        tc = self.arrays["top_cells"].numpy()
        multi = np.flatnonzero((tc[:, 1] != 0) & (tc[:, 1] != (1 | (1 << 8) | (1 << 16))))
        out = []
        for k in range(3):
            leaf = []
            for cell in multi[np.linspace(0, len(multi) - 1, min(len(multi), 4)).astype(int)] if len(multi) else []:
                ijk = (cell % dims[0], (cell // dims[0]) % dims[1], cell // (dims[0] * dims[1]))
                r = (int(tc[cell, 1]) >> (8 * k)) & 255
                corner = org[k] + np.float32(ijk[k]) * size[k]  # grid_plane(org, cs, i), float32
                ls = size[k] / np.float32(r)  # leaf_size: cell_size / float(r), float32
                leaf.append(corner + np.arange(r + 1).astype(np.float32) * ls)
            p = np.unique(np.concatenate([top[k]] + leaf).astype(np.float32))
            if len(p) > max_per_axis:
                p = p[np.unique(np.linspace(0, len(p) - 1, max_per_axis).round().astype(int))]
            out.append(p.astype(np.float32))
        return out

    def _modules(self):
        return [G, K]

    # ---- build helpers
    def budget_hint(self):
        return "top_density / leaf_density"

    def _scan_total(self, counts, offsets, n, max_count, what, lower, limit=PAIRS_MAX):
        """Exclusive scan of counts[:n] into offsets; the total as a Python int, checked against limit
        (in int64 where n * max_count could pass it) before anything is sized from it."""
        return checked_scan(counts, offsets, n, n * max_count, KIND, what, lower, limit)

    def _build(self):
        dev = self.device
        st = self.stats
        n = self.scene.num_triangles
        tris = self.triangles()
        verts = self.scene.tri_verts_array(dev)  # the build always reads (v0, v1, v2)
        self.hold_inputs(tris.data, verts)  # read by every pass

        # 1. scene box and top grid (grid_common.grid_setup: padded box, Cleary's resolution)
        with self.timed_pass("top_grid"):
            lo, hi, res = grid_setup(verts, float(self.param("top_density")) * n, 1 << 16)
            size_np, inv_np = cell_sizes(lo, hi, res)
        org = wp.vec3(*lo.tolist())
        size = wp.vec3(*size_np.tolist())
        dims_np = [int(x) for x in res]
        dims = wp.vec3i(*dims_np)
        inv = wp.vec3(*inv_np.tolist())
        num_cells = check_size(KIND, f"top cells {tuple(dims_np)}", int(np.prod(res)), "top_density", I32_MAX - 1)

        # 2. (prim, top cell) pairs from triangle bounds: count -> scan -> emit -> sort -> ranges
        with self.timed_pass("top_pairs"):
            counts = self.alloc(n, what="top pair counts")
            offsets = self.alloc(n, what="top pair offsets")
            wp.launch(K.count_top_pairs, n, [verts, org, inv, dims, counts], device=dev)
            r1 = self._scan_total(counts, offsets, n, num_cells, "top-level references", "top_density")
            top_keys = self.alloc(2 * r1, what="top pair keys")
            top_vals = self.alloc(2 * r1, what="top pair values")
            wp.launch(K.emit_top_pairs, n, [verts, org, inv, dims, offsets, top_keys, top_vals], device=dev)
            self.free(counts, offsets)
            del counts, offsets
        with self.timed_pass("top_sort"):
            wp.utils.radix_sort_pairs(top_keys, top_vals, r1)
        with self.timed_pass("top_ranges"):
            top_offsets = self.alloc(num_cells + 1, what="top cell ranges")
            wp.launch(G.sorted_key_offsets, r1 + 1, [top_keys, r1, num_cells, top_offsets], device=dev)

        # 3. per top cell its leaf resolution from its count and lambda2; leaf offsets by scan
        with self.timed_pass("leaf_resolution"):
            leaf_counts = self.alloc(num_cells, what="leaf counts")
            packed = self.alloc(num_cells, what="leaf resolutions")
            first = self.alloc(num_cells, what="first leaves")
            wp.launch(
                K.leaf_resolution, num_cells, [top_offsets, size, float(self.param("leaf_density")), leaf_counts, packed],
                device=dev,
            )
            num_leaves = self._scan_total(leaf_counts, first, num_cells, 255**3, "leaves", "leaf_density", I32_MAX - 1)
            top_cells = self.alloc(num_cells, dtype=wp.vec2i, what="top cells")
            wp.launch(K.write_top_cells, num_cells, [first, packed, top_cells], device=dev)
            self.free(leaf_counts, packed, first, top_offsets)
            del leaf_counts, packed, first, top_offsets

        # 4. (prim, leaf) candidates from bboxes, one thread per top-level pair; the exact test
        #    marks dead candidates with key = num_leaves; sort; leaf ranges (CSR); the live refs
        #    are the prefix before the dead ones
        exact = 1 if self.param("exact_leaf_test") else 0
        with self.timed_pass("leaf_pairs"):
            counts = self.alloc(r1, what="leaf pair counts")
            offsets = self.alloc(r1, what="leaf pair offsets")
            args = [verts, org, size, dims, top_cells, top_keys, top_vals]
            wp.launch(K.count_leaf_pairs, r1, args + [counts], device=dev)
            cand = self._scan_total(counts, offsets, r1, 255**3, "leaf references", "leaf_density")
            keys = self.alloc(2 * cand, what="leaf pair keys")
            vals = self.alloc(2 * cand, what="leaf pair values")
            wp.launch(K.emit_leaf_pairs, r1, args + [exact, num_leaves, offsets, keys, vals], device=dev)
            self.free(counts, offsets, top_keys, top_vals)
            del counts, offsets, top_keys, top_vals
        with self.timed_pass("leaf_sort"):
            wp.utils.radix_sort_pairs(keys, vals, cand)
        with self.timed_pass("leaf_ranges"):
            leaf_offsets = self.alloc(num_leaves + 1, what="leaf ranges")
            wp.launch(G.sorted_key_offsets, cand + 1, [keys, cand, num_leaves, leaf_offsets], device=dev)
            r2 = int(leaf_offsets[num_leaves : num_leaves + 1].numpy()[0])
            refs = self.alloc(r2, what="references")
            wp.copy(refs, vals, count=r2)
            self.free(keys, vals)
            del keys, vals

        h = K.TwoLevelGridHandle()
        h.tris = tris
        h.org = org
        h.cell_size = size
        h.dims = dims
        h.top_cells = top_cells
        h.leaf_offsets = leaf_offsets
        h.refs = refs
        self.handle = h
        self.arrays.update(top_cells=top_cells, leaf_offsets=leaf_offsets, refs=refs)
        st.update(
            top_dims=tuple(dims_np),
            top_cells=num_cells,
            top_refs=r1,
            leaves=num_leaves,
            leaf_candidates=cand,
            refs=r2,
            refs_per_triangle=r2 / n,
            memory_breakdown={k: int(a.size * wp.types.type_size_in_bytes(a.dtype)) for k, a in self.arrays.items()},
        )
