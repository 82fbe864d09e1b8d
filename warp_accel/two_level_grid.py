"""two_level_grid: Kalojanov, Billeter, Slusallek 2011 -- a uniform top grid whose cells each get
their own leaf resolution, built by sorting (primitive, cell) pairs; nested 3D-DDA traversal."""

import math
import time
from contextlib import contextmanager

import numpy as np
import warp as wp

from .kernels import two_level_grid as K

from .accel import Accel, register

_I32_MAX = 2**31 - 1


def _is_number(x):
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


@register("two_level_grid")
class TwoLevelGridAccel(Accel):
    handle_type = K.TwoLevelGridHandle
    closest_fn = K.two_level_grid_closest_hit
    any_fn = K.two_level_grid_any_hit

    @classmethod
    def defaults(cls):
        return {
            # lambda1: top cells per triangle (Cleary's formula); 1/16 as in the authors' code
            "top_density": 1.0 / 16.0,
            # lambda2: leaves per reference of a top cell
            "leaf_density": 1.2,
            # drop (leaf, prim) pairs whose triangle misses the leaf box (SAT), not just its bbox
            "exact_leaf_test": True,
            # build refuses (ValueError) when its live arrays would exceed this
            "max_memory_bytes": 4 * 2**30,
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
        from .uniform_grid import grid_planes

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

    def _check_params(self):
        super()._check_params()
        for name in ("top_density", "leaf_density"):
            v = self.param(name)
            if not _is_number(v):
                raise TypeError(f"{name} must be a number, got {type(v).__name__}")
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not isinstance(self.param("exact_leaf_test"), (bool, np.bool_)):
            raise TypeError(f"exact_leaf_test must be a bool, got {type(self.param('exact_leaf_test')).__name__}")
        m = self.param("max_memory_bytes")
        if not isinstance(m, (int, np.integer)) or isinstance(m, bool):
            raise TypeError(f"max_memory_bytes must be an int, got {type(m).__name__}")
        if m <= 0:
            raise ValueError(f"max_memory_bytes must be > 0, got {m}")

    def _modules(self):
        return [K]

    # ---- build helpers
    @contextmanager
    def _pass(self, name):
        t0 = time.perf_counter()
        yield
        wp.synchronize_device(self.device)
        self.stats["pass_seconds"][name] = self.stats["pass_seconds"].get(name, 0.0) + time.perf_counter() - t0

    def _alloc(self, n, dtype=int, what=""):
        """wp.empty after checking the live total (kept + temporary arrays) against max_memory_bytes."""
        nbytes = int(n) * wp.types.type_size_in_bytes(dtype)
        if self._live + nbytes > self.param("max_memory_bytes"):
            raise ValueError(
                f"two_level_grid: {what} needs {nbytes / 2**20:.1f} MiB on top of {self._live / 2**20:.1f} MiB, "
                f"over max_memory_bytes = {self.param('max_memory_bytes') / 2**20:.1f} MiB "
                f"(lower top_density / leaf_density)"
            )
        self._live += nbytes
        return wp.empty(max(int(n), 1), dtype=dtype, device=self.device)

    def _free(self, *arrays):
        for a in arrays:
            self._live -= a.size * wp.types.type_size_in_bytes(a.dtype)

    def _scan_total(self, counts, offsets, n, max_count, what):
        """Exclusive scan of counts[:n] into offsets; returns the total (two scalars read back).
        Where n * max_count could pass int32, the total is first checked in float64."""
        if n * max_count > _I32_MAX // 2:
            total = wp.zeros(1, dtype=wp.float64, device=self.device)
            wp.launch(K.sum_counts, n, [counts, total], device=self.device)
            t = float(total.numpy()[0])
            if t > _I32_MAX // 2:
                raise ValueError(f"two_level_grid: {t:.0f} {what} overflow int32; lower top_density / leaf_density")
        wp.utils.array_scan(counts, offsets, inclusive=False)
        total = int(offsets[n - 1 : n].numpy()[0]) + int(counts[n - 1 : n].numpy()[0])
        return total

    def _build(self):
        dev = self.device
        st = self.stats
        st["pass_seconds"] = {}
        n = self.scene.num_triangles
        tris = self.triangles()
        verts = self.scene.tri_verts_array(dev)  # the build always reads (v0, v1, v2)
        self._live = sum(a.size * wp.types.type_size_in_bytes(a.dtype) for a in {id(a): a for a in (tris.data, verts)}.values())

        # 1. scene box and top grid (one thread), read back as 9 scalars
        with self._pass("top_grid"):
            box = wp.array(np.array([np.inf] * 3 + [-np.inf] * 3, dtype=np.float32), device=dev)
            wp.launch(K.scene_bounds, n, [verts, box], device=dev)
            g = wp.empty(9, dtype=float, device=dev)
            wp.launch(K.top_grid_setup, 1, [box, float(self.param("top_density")) * n, 1 << 16, g], device=dev)
            g = g.numpy()
        org = wp.vec3(*g[0:3])
        size = wp.vec3(*g[3:6])
        dims_np = [int(x) for x in g[6:9]]
        dims = wp.vec3i(*dims_np)
        inv = wp.vec3(*(1.0 / np.float32(g[3:6])))
        num_cells = dims_np[0] * dims_np[1] * dims_np[2]
        if num_cells > _I32_MAX - 1:
            raise ValueError(f"two_level_grid: top grid {dims_np} has too many cells; lower top_density")

        # 2. (prim, top cell) pairs from triangle bounds: count -> scan -> emit -> sort -> ranges
        with self._pass("top_pairs"):
            counts = self._alloc(n, what="top pair counts")
            offsets = self._alloc(n, what="top pair offsets")
            wp.launch(K.count_top_pairs, n, [verts, org, inv, dims, counts], device=dev)
            r1 = self._scan_total(counts, offsets, n, num_cells, "top-level references")
            if r1 > _I32_MAX // 2:
                raise ValueError(f"two_level_grid: {r1} top-level references overflow int32; lower top_density")
            top_keys = self._alloc(2 * r1, what="top pair keys")
            top_vals = self._alloc(2 * r1, what="top pair values")
            wp.launch(K.emit_top_pairs, n, [verts, org, inv, dims, offsets, top_keys, top_vals], device=dev)
            self._free(counts, offsets)
            del counts, offsets
        with self._pass("top_sort"):
            wp.utils.radix_sort_pairs(top_keys, top_vals, r1)
        with self._pass("top_ranges"):
            top_offsets = self._alloc(num_cells + 1, what="top cell ranges")
            wp.launch(K.csr_from_sorted, r1 + 1, [top_keys, r1, num_cells, top_offsets], device=dev)

        # 3. per top cell its leaf resolution from its count and lambda2; leaf offsets by scan
        with self._pass("leaf_resolution"):
            leaf_counts = self._alloc(num_cells, what="leaf counts")
            packed = self._alloc(num_cells, what="leaf resolutions")
            first = self._alloc(num_cells, what="first leaves")
            wp.launch(
                K.leaf_resolution, num_cells, [top_offsets, size, float(self.param("leaf_density")), leaf_counts, packed],
                device=dev,
            )
            num_leaves = self._scan_total(leaf_counts, first, num_cells, 255**3, "leaves")
            if num_leaves > _I32_MAX - 1:
                raise ValueError(f"two_level_grid: {num_leaves} leaves overflow int32; lower leaf_density")
            top_cells = self._alloc(num_cells, dtype=wp.vec2i, what="top cells")
            wp.launch(K.write_top_cells, num_cells, [first, packed, top_cells], device=dev)
            self._free(leaf_counts, packed, first, top_offsets)
            del leaf_counts, packed, first, top_offsets

        # 4. (prim, leaf) candidates from bboxes, one thread per top-level pair; the exact test
        #    marks dead candidates with key = num_leaves; sort; leaf ranges (CSR); the live refs
        #    are the prefix before the dead ones
        exact = 1 if self.param("exact_leaf_test") else 0
        with self._pass("leaf_pairs"):
            counts = self._alloc(r1, what="leaf pair counts")
            offsets = self._alloc(r1, what="leaf pair offsets")
            args = [verts, org, size, dims, top_cells, top_keys, top_vals]
            wp.launch(K.count_leaf_pairs, r1, args + [counts], device=dev)
            cand = self._scan_total(counts, offsets, r1, 255**3, "leaf references")
            if cand > _I32_MAX // 2:
                raise ValueError(f"two_level_grid: {cand} leaf references overflow int32; lower leaf_density")
            keys = self._alloc(2 * cand, what="leaf pair keys")
            vals = self._alloc(2 * cand, what="leaf pair values")
            wp.launch(K.emit_leaf_pairs, r1, args + [exact, num_leaves, offsets, keys, vals], device=dev)
            self._free(counts, offsets, top_keys, top_vals)
            del counts, offsets, top_keys, top_vals
        with self._pass("leaf_sort"):
            wp.utils.radix_sort_pairs(keys, vals, cand)
        with self._pass("leaf_ranges"):
            leaf_offsets = self._alloc(num_leaves + 1, what="leaf ranges")
            wp.launch(K.csr_from_sorted, cand + 1, [keys, cand, num_leaves, leaf_offsets], device=dev)
            r2 = int(leaf_offsets[num_leaves : num_leaves + 1].numpy()[0])
            refs = self._alloc(r2, what="references")
            wp.copy(refs, vals, count=r2)
            self._free(keys, vals)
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
