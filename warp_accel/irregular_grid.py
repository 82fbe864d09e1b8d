"""irregular_grid: Perard-Gayot, Kalojanov, Slusallek 2017 (design note ../shared/design/irregular-grid.md).

Pass order: scene box -> top refs (exact filter) -> octree levels -> concatenation -> SAH merging
-> voxel-map flattening -> cell expansion. Every pass is a Warp kernel sequence; the host only reads
back scalar sizes (scan totals), so builds are deterministic."""


import numpy as np
import warp as wp

from .kernels import grid as G
from .kernels import irregular_grid as K

from .accel import Accel, register
from .params import Param
from .grid_common import I32_MAX, cell_sizes, check_size, checked_scan, grid_setup

PRESETS = {
    "default": {"top_density": 0.12, "second_density": 2.4},
    "paper": {"top_density": 0.15, "second_density": 3.0},  # hagrid README's "match the paper"
}

# virtual resolution per axis stays below this, so voxel coordinates and map targets fit in int32
MAX_VRES = 1 << 29
# voxel-map words are int32 (target << 2) | span: targets (cell ids, word offsets) below 2^29
MAX_TARGET = 1 << 29


KIND = "irregular_grid"
# what to lower when a total is too large: it grows with both densities
LOWER = "top_density / second_density"


@register("irregular_grid")
class IrregularGridAccel(Accel):
    """Parameters: ``preset`` ("default": top/second density 0.12/2.4, "paper": 0.15/3.0),
    ``top_density`` / ``second_density`` (override the preset), ``merge_alpha`` (merge rounds go on
    while a round keeps fewer than alpha of the cells; <= 0 disables merging), ``flatten`` and
    ``flatten_span`` (octree levels per voxel-map node, 1..3), ``expansion_passes``,
    ``expansion_subset_only`` (False: the more precise bbox-capped rule), ``expansion_memo`` (skip
    faces found blocked; False re-walks them, same result), ``compress`` (16-byte
    cells where the virtual resolution allows), ``max_memory_bytes``, ``keep_stages`` (tests).

    ``stats``: per-pass ``pass_seconds``; ``cells``, ``refs``, ``map_words``, ``shift`` (S),
    ``top_dims`` (D), ``virtual_resolution`` (D * 2^S), ``cells_initial``, ``merge_rounds``, ..."""

    handle_type = K.IrregularGrid
    closest_fn = K.irregular_grid_closest_hit
    any_fn = K.irregular_grid_any_hit
    trace_closest_fn = K.irregular_grid_closest_prescaled
    trace_any_fn = K.irregular_grid_any_prescaled

    def _compact(self) -> int:
        # before the build (module preloading) the encoding `compress` asks for; the 32-byte fallback
        # (a virtual resolution of 65536 or more) is known once built
        return int(self.handle.compact) if self.handle is not None else int(bool(self.param("compress")))

    def trace_funcs(self):
        """This grid's traversal, its cell encoding compiled in (K.make_irregular_grid_query)."""
        return K.QUERIES[self._compact()][2:]

    def query_funcs(self):
        return K.QUERIES[self._compact()][:2]

    @classmethod
    def schema(cls):
        return {
            "preset": Param("default", "densities: default (top 0.12, second 2.4) or the paper's (0.15, 3.0)",
                            "str", choices=tuple(sorted(PRESETS))),
            "top_density": Param(None, "top cells per triangle; None: from the preset", "number", lo=0.0,
                                 lo_open=True, none=True),
            "second_density": Param(None, "second-level (octree) density; None: from the preset", "number", lo=0.0,
                                    lo_open=True, none=True),
            "merge_alpha": Param(0.995, "merge rounds go on while they merge more than (1 - alpha) of the cells "
                                 "(<= 1: the loop ends)", "number", hi=1.0),
            "merge_memo": Param(True, "skip re-evaluating rejected pairs that did not change (same result, "
                                "faster)", "bool"),
            "flatten": Param(True, "flatten the octree voxel map", "bool"),
            "flatten_span": Param(3, "octree levels per flattened map node (1: a compacted octree)", "int", lo=1,
                                  hi=3),
            "expansion_passes": Param(3, "cell expansion passes", "int", lo=0, hi=1 << 10),
            "expansion_subset_only": Param(True, "expand only over cells whose triangles are a subset", "bool"),
            "expansion_memo": Param(True, "never re-walk a face found blocked (same result, faster)", "bool"),
            "compress": Param(True, "16-byte cells where the voxel resolution is < 65536 per axis, else 32-byte",
                              "bool"),
            "max_memory_bytes": Param(8 << 30, "the arrays the build holds at once (its peak), checked before each "
                                      "allocation and before each pass", "bytes"),
            "keep_stages": Param(False, "tests: numpy snapshots of cells / references / map after every pass",
                                 "bool"),
        }

    @classmethod
    def variants(cls):
        """Every option that changes which code runs or which cells and boxes the traversal meets:
        precise (bbox-capped) expansion, no expansion (unexpanded boxes), no merging, the unflattened
        and the compacted-octree voxel map, the 32-byte cell encoding."""
        return [("default", {}), ("precise expansion", {"expansion_subset_only": False}),
                ("expansion_passes=0", {"expansion_passes": 0}), ("merge_alpha=0", {"merge_alpha": 0.0}),
                ("flatten=off", {"flatten": False}), ("flatten_span=1", {"flatten_span": 1}),
                ("compress=off", {"compress": False})]

    def planes(self, max_per_axis: int = 64):
        """[x, y, z] float32 arrays: voxel planes as the traversal computes them (cell_plane =
        geometry.grid_plane(bmin, h, k): bmin + float(k) * h, two float32 roundings): the top-level
        planes (k a multiple of 2^S) and the faces of the (expanded) cell boxes, at most
        max_per_axis per axis (evenly spread over the sorted set)."""
        v = np.asarray(self._vres, np.int64)
        h = np.array([self.info.h[k] for k in range(3)], np.float32)
        lo, hi = self._cell_bounds()
        out = []
        for k in range(3):
            top = np.arange(0, int(v[k]) + 1, 1 << int(self._shift))
            if len(top) > max_per_axis // 2:
                top = top[np.unique(np.linspace(0, len(top) - 1, max_per_axis // 2).round().astype(int))]
            faces = np.unique(np.concatenate([lo[:, k], hi[:, k]]))
            faces = np.setdiff1d(faces, top)
            room = max_per_axis - len(top)
            if len(faces) > room:
                faces = faces[np.unique(np.linspace(0, len(faces) - 1, room).round().astype(int))]
            idx = np.unique(np.concatenate([top, faces]))
            out.append((self._bmin[k] + idx.astype(np.float32) * h[k]).astype(np.float32))
        return out

    def _cell_bounds(self):
        """(lo, hi) integer voxel boxes of the final cells (either encoding)."""
        if self.handle.compact:
            w = self.arrays["cells"].numpy()[:-1]
            lo = np.stack([w[:, 0] & 65535, (w[:, 0] >> 16) & 65535, w[:, 1] & 65535], 1)
            hi = np.stack([(w[:, 1] >> 16) & 65535, w[:, 2] & 65535, (w[:, 2] >> 16) & 65535], 1)
            return lo, hi
        return self.arrays["cell_lo"].numpy()[:, :3], self.arrays["cell_hi"].numpy()[:, :3]

    def density(self, name):
        x = self.param(name)
        return float(PRESETS[self.param("preset")][name] if x is None else x)

    def _modules(self):
        return [G, K]

    # ---- helpers
    def budget_hint(self):
        return "top_density / second_density"

    def _scan(self, src: wp.array, n: int, bound: int, what: str, lower: str = LOWER, limit: int = I32_MAX - 1):
        """Exclusive scan of src[0:n+1] (src[n] must be 0); returns (offsets, total). ``bound`` is an upper
        bound of the total (Python int): where it passes int32 the total is summed in int64 and checked
        first (grid_common.checked_scan), so a wrapped scan never sizes an array."""
        out = self.alloc(n + 1, int, f"{what} offsets")
        return out, checked_scan(src, out, n, bound, KIND, what, lower, limit)

    def _clone(self, a: wp.array, what: str) -> wp.array:
        out = self.alloc(a.shape[0], a.dtype, what)
        wp.copy(out, a)
        return out

    def _launch(self, kernel, dim, inputs):
        wp.launch(kernel, dim, inputs, device=self.device)

    def _snapshot(self, name):
        if self.param("keep_stages"):
            self.stages[name] = {
                "cell_lo": self._cell_lo.numpy().copy(),
                "cell_hi": self._cell_hi.numpy().copy(),
                "refs": self._refs.numpy().copy(),
                "voxel_map": self._map.numpy().copy(),
            }

    # ---- the build
    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        self.stages = {}
        tris = self.triangles()
        verts = self.scene.tri_verts_array(dev)  # (v0, v1, v2) whatever the triangle test
        self._verts = verts
        self.hold_inputs(tris.data, verts)  # read by every pass

        with self.timed_pass("scene_box"):
            info = self._scene_box(verts, n)
        with self.timed_pass("top_refs"):
            lvl_lo, ref_prim, ref_cell, depth = self._top_refs(verts, n, info)
        with self.timed_pass("octree_levels"):
            levels, kept = self._octree(verts, info, lvl_lo, ref_prim, ref_cell, depth)
        with self.timed_pass("concatenate"):
            self._concat(levels, kept)
        self._snapshot("build")
        self.stats["cells_initial"] = self._num_cells
        self.stats["refs_initial"] = self._num_refs

        with self.timed_pass("merge"):
            self._merge()
        self._snapshot("merge")
        if self.param("flatten"):
            with self.timed_pass("flatten"):
                self._flatten()
            self._snapshot("flatten")
        with self.timed_pass("expand"):
            self._expand()

        h = K.IrregularGrid()
        h.tris = tris
        h.info = self.info
        h.voxel_map = self._map
        h.refs = self._refs
        compact = self.param("compress") and int(max(self._vres)) < 65536
        if compact:
            with self.timed_pass("compress"):
                cells = self.alloc(self._num_cells + 1, wp.vec4i, "16-byte cells")
                self._launch(K.k_compress, self._num_cells, [self._cell_lo, self._cell_hi, cells])
            empty = wp.empty(0, dtype=wp.vec4i, device=self.device)
            h.compact, h.cells, h.cell_lo, h.cell_hi = 1, cells, empty, empty
            self.arrays["cells"] = cells
            self._cell_lo = self._cell_hi = None  # the 32-byte cells are not kept
        else:
            h.compact, h.cells, h.cell_lo, h.cell_hi = 0, wp.empty(0, dtype=wp.vec4i, device=self.device), \
                self._cell_lo, self._cell_hi
            self.arrays["cell_lo"] = self._cell_lo
            self.arrays["cell_hi"] = self._cell_hi
        self.stats["compressed"] = bool(compact)
        v = self._vres
        # every step moves a front voxel forward on one axis or jumps (and a jump is followed by a
        # step): the loop ends by itself, the cap only guards against a broken structure
        h.max_steps = int(2 * (v[0] + v[1] + v[2]) + 8)
        h.num_cells = int(self._num_cells)
        self.handle = h
        self.arrays["voxel_map"] = self._map
        self.arrays["refs"] = self._refs
        self.stats.update(
            cells=self._num_cells,
            refs=self._num_refs,
            map_words=int(self._map.shape[0]),
            shift=self._shift,
            top_dims=tuple(int(x) for x in self._dims),
            virtual_resolution=tuple(int(x) for x in v),
            levels=len(levels),
            refs_per_triangle=self._num_refs / max(1, n),
            top_density=self.density("top_density"),
            second_density=self.density("second_density"),
        )

    def _scene_box(self, verts, n):
        # padded scene box and Cleary's top resolution (grid_common.grid_setup), dims made even
        bmin, bmax, dims = grid_setup(verts, self.density("top_density") * n, MAX_VRES)
        dims += dims % 2
        # top-level voxel-map words are map targets; cap before the top grid is sized
        ntop = check_size(KIND, f"top cells {tuple(int(d) for d in dims)}", int(np.prod(dims)), "top_density",
                          MAX_TARGET - 1)
        # cap so the top grid cannot exhaust memory on absurd aspect ratios
        self.budget_check("top grid", ntop * 40, live=True)
        self._bmin, self._bmax = bmin, bmax
        self._dims = dims
        info = K.GridInfo()
        info.bmin = wp.vec3(*bmin.tolist())
        info.bmax = wp.vec3(*bmax.tolist())
        info.dims = wp.vec3i(*dims.tolist())
        return info

    def _top_refs(self, verts, n, info):
        dims = self._dims
        ntop = int(np.prod(dims))
        self._ntop = ntop
        top_size, top_inv = cell_sizes(self._bmin, self._bmax, dims)
        top_scale = wp.vec3(*top_inv.tolist())
        counts = self.alloc(n + 1, int, "counts", fill=0)
        self._launch(K.k_top_count, n, [verts, info.bmin, top_scale, info.dims, counts])
        # a triangle's bbox touches at most every top cell
        offsets, r0 = self._scan(counts, n, n * ntop, "top-level references", "top_density")
        self.budget_check("top-level references", r0 * 16, live=True)
        ref_prim = self.alloc(max(r0, 1), int, "top-level references")
        ref_cell = self.alloc(max(r0, 1), int, "top-level references")
        cell_count = self.alloc(ntop, int, "top cell counts", fill=0)
        self._launch(K.k_top_emit, n, [verts, info.bmin, top_scale, info.dims, offsets, ref_prim, ref_cell, cell_count])
        # per-top-cell octree depth from the (unfiltered) bbox counts; S = max depth
        max_shift = 0
        while (int(dims.max()) << (max_shift + 1)) < MAX_VRES:
            max_shift += 1
        depth = self.alloc(ntop, int, "depth")
        max_depth = self.alloc(1, int, "max depth", fill=0)
        cell_ext = wp.vec3(*top_size.tolist())
        self._launch(K.k_top_depth, ntop, [cell_ext, self.density("second_density"), max_shift, cell_count, depth,
                                            max_depth])
        s = int(max_depth.numpy()[0])
        self._shift = s
        vres = dims << s
        self._vres = vres
        info.shift = s
        info.vres = wp.vec3i(*vres.tolist())
        h, g = cell_sizes(self._bmin, self._bmax, vres)
        info.h = wp.vec3(*h.tolist())
        info.g = wp.vec3(*g.tolist())
        self.info = info
        lvl_lo = self.alloc(ntop, wp.vec3i, "top cells")
        self._launch(K.k_top_cells, ntop, [info, lvl_lo])
        if r0 > 0:
            self._launch(K.k_top_filter, r0, [verts, info, lvl_lo, ref_prim, ref_cell])
        self._r0 = r0
        self.stats["top_refs_bbox"] = r0
        return lvl_lo, ref_prim, ref_cell, depth

    def _octree(self, verts, info, lvl_lo, ref_prim, ref_cell, remaining):
        """Level by level: mark splits -> keep flags / child masks (exact test) -> stable emit."""
        levels = []  # (lo, split, split_off, count, side, offset)
        kept = []  # (prim, global cell) arrays of the refs that stay in their level's leaves
        ncells = self._ntop
        nrefs = self._r0
        side = 1 << self._shift
        offset = 0
        while True:
            split = self.alloc(ncells + 1, int, "octree split flags", fill=0)
            fill = None if nrefs > 0 else 0  # k_classify writes every entry
            kflag = self.alloc(nrefs + 1, int, "octree reference flags", fill=fill)
            mask = self.alloc(nrefs + 1, int, "octree reference flags", fill=fill)
            nchild = self.alloc(nrefs + 1, int, "octree reference flags", fill=fill)
            half = side // 2
            if nrefs > 0:
                # marks the splitting cells too (before `remaining` counts this level down)
                self._launch(K.k_classify, nrefs, [verts, info, ref_prim, ref_cell, lvl_lo, half, remaining, split,
                                                    kflag, mask, nchild, nrefs])
            self._launch(K.k_dec_remaining, self._ntop, [remaining])
            split_off, nsplit = self._scan(split, ncells, ncells, "splitting cells")
            kept_off, nkept = self._scan(kflag, nrefs, nrefs, "kept references")
            # a reference goes to at most 8 children
            child_off, nchildren = self._scan(nchild, nrefs, 8 * nrefs, "octree child references", "second_density")
            if nsplit > 0:
                # the next level's cells are voxel-map words too (map targets)
                check_size(KIND, "voxel-map words", offset + ncells + 8 * nsplit, "second_density", MAX_TARGET - 1)
                self.budget_check("octree level", 8 * nsplit * 40 + nrefs * 40 + nchildren * 8, live=True)
            out_prim = self.alloc(max(nkept, 1), int, "kept references")
            out_cell = self.alloc(max(nkept, 1), int, "kept references")
            new_prim = self.alloc(max(nchildren, 1), int, "octree child references")
            new_cell = self.alloc(max(nchildren, 1), int, "octree child references")
            if nrefs > 0:
                self._launch(K.k_emit_level, nrefs, [ref_prim, ref_cell, kflag, kept_off, mask, child_off, split_off,
                                                      offset, out_prim, out_cell, new_prim, new_cell])
            kept.append((out_prim, out_cell, nkept))
            levels.append((lvl_lo, split, split_off, ncells, side, offset))
            if nsplit == 0:
                break
            next_lo = self.alloc(8 * nsplit, wp.vec3i, "octree child cells")
            self._launch(K.k_make_children, ncells, [lvl_lo, split, split_off, half, next_lo])
            offset += ncells
            lvl_lo, ncells, side = next_lo, 8 * nsplit, half
            ref_prim, ref_cell, nrefs = new_prim, new_cell, nchildren
        return levels, kept

    def _concat(self, levels, kept):
        last = levels[-1]
        words = check_size(KIND, "voxel-map words", last[5] + last[3], "second_density", MAX_TARGET - 1)
        nrefs = check_size(KIND, "references", sum(k[2] for k in kept), LOWER)
        # with merging on, the refs live at the start of the merge pool (unions are appended to it)
        cap = max(nrefs, 1) if float(self.param("merge_alpha")) <= 0.0 else min(3 * nrefs + 1024, I32_MAX)
        self.budget_check("initial grid", words * 60 + cap * 4, live=True)
        g_lo = self.alloc(words, wp.vec3i, "voxel-map words")
        g_side = self.alloc(words, int, "voxel-map words")
        g_leaf = self.alloc(words + 1, int, "voxel-map words", fill=0)
        g_child = self.alloc(words, int, "voxel-map words")
        for lo, split, split_off, count, side, offset in levels:
            self._launch(K.k_level_to_global, count, [lo, split, split_off, offset, offset + count, side, g_lo, g_side,
                                                       g_leaf, g_child])
        cid, ncells = self._scan(g_leaf, words, words, "cells")
        voxel_map = self.alloc(words, int, "voxel map")
        # every cell is a leaf word: k_build_map_cells writes all of them, ranges included
        cell_lo = self.alloc(ncells, wp.vec4i, "cells")
        cell_hi = self.alloc(ncells, wp.vec4i, "cells")
        self._launch(K.k_build_map_cells, words, [g_lo, g_side, g_leaf, g_child, cid, voxel_map, cell_lo, cell_hi])
        if self.param("keep_stages"):  # tests: the input of the counting sort, for a reference sort
            self.concat_input = {"prim": np.concatenate([k[0].numpy()[: k[2]] for k in kept]),
                                 "word": np.concatenate([k[1].numpy()[: k[2]] for k in kept]),
                                 "cid": cid.numpy()[:words].copy()}
        self._pool = self.alloc(cap, int, "reference pool")
        refs = self._pool[: max(nrefs, 1)]
        if nrefs > 0:
            # counting sort straight from each level's kept refs (no concatenation, no radix sort)
            counts = self.alloc(ncells + 1, int, "counts", fill=0)
            for prim, cell, cnt in kept:
                if cnt:
                    self._launch(K.k_ref_counts, cnt, [cell, cid, counts])
            first, _ = self._scan(counts, ncells, nrefs, "references")
            fill = self.alloc(ncells, int, "reference fill counts", fill=0)
            for prim, cell, cnt in kept:
                if cnt:
                    self._launch(K.k_ref_scatter, cnt, [prim, cell, cid, first, fill, refs])
            bad = self.alloc(1, int, "check flag", fill=0)
            self._launch(K.k_ref_ranges, ncells, [first, cell_lo, cell_hi, refs, bad])
            nbad = int(bad.numpy()[0])
            if nbad:
                raise RuntimeError(f"irregular_grid: {nbad} references out of order after build (build bug)")
        self._map, self._cell_lo, self._cell_hi, self._refs = voxel_map, cell_lo, cell_hi, refs
        self._num_cells, self._num_refs = ncells, nrefs
        self._level_words = [(lv[5], lv[3]) for lv in levels]

    def _check_ascending(self, where):
        bad = self.alloc(1, int, "check flag", fill=0)
        self._launch(K.k_check_ascending, self._num_cells, [self._cell_lo, self._cell_hi, self._refs, bad])
        nbad = int(bad.numpy()[0])
        if nbad:
            raise RuntimeError(f"irregular_grid: {nbad} references out of order after {where} (build bug)")

    # ---- SAH merging
    def _merge(self):
        alpha = float(self.param("merge_alpha"))
        self.stats["merge_rounds"] = 0
        self.stats["merge_passes_cells"] = []
        if alpha <= 0.0:
            self._pool = None
            return
        rounds = 0
        n = self._num_cells
        # every per-pass buffer is allocated once at the initial cell count (cells only shrink) and
        # used through views; the kernels reset what the next pass expects (prv, partner, absorbed)
        self._mb = {k: self.alloc(n, int, "merge buffers") for k in ("nxt", "prv", "ucount", "partner", "absorbed",
                                                                     "new_id")}
        for k in ("keep", "newcount", "new_index", "ref_off"):
            self._mb[k] = self.alloc(n + 1, int, "merge buffers")
        self._mb["broken"] = self.alloc(1, int, "merge flag", fill=0)
        # double buffers (current, next) of the per-cell state
        self._mdb = {"lo": (self._cell_lo, self.alloc(n, wp.vec4i, "merge cell buffers")),
                     "hi": (self._cell_hi, self.alloc(n, wp.vec4i, "merge cell buffers"))}
        for k, t in (("stamp", int), ("rejpass", wp.vec3i), ("nbr", wp.vec3i)):
            self._mdb[k] = (self.alloc(n, t, "merge cell buffers"), self.alloc(n, t, "merge cell buffers"))
        self._launch(K.k_merge_init, n, [self._mb["prv"], self._mb["partner"], self._mb["absorbed"],
                                         self._mdb["stamp"][0], self._mdb["rejpass"][0], self._mdb["nbr"][0]])
        # per-cell memory of rejected proposals (see k_merge_propose)
        self._stamp = self._mdb["stamp"][0]
        self._rejpass = self._mdb["rejpass"][0]
        self._nbr = self._mdb["nbr"][0]
        self._pass_id = 0
        self._merged_any = False
        self._pool_size = self._num_refs  # self._pool: from _concat, grown geometrically
        while True:
            before = self._num_cells
            sched = (1 << (rounds + 1)) - 1 if rounds <= 3 else 0
            for axis in range(3):
                self._merge_pass(axis, sched)
                self.stats["merge_passes_cells"].append(self._num_cells)
                if self.param("keep_stages"):
                    self._snapshot(f"merge_pass_{rounds}_{axis}")
            rounds += 1
            if not (self._num_cells < alpha * before):
                break
        self.stats["merge_rounds"] = rounds
        if int(self._mb["broken"].numpy()[0]):
            raise RuntimeError("irregular_grid: a merge chain longer than the cell count (build bug)")
        if self._merged_any:
            # exact-size arrays (views of the n-sized buffers would keep the buffers alive)
            self._cell_lo = self._clone(self._cell_lo, "cells")
            self._cell_hi = self._clone(self._cell_hi, "cells")
            nbad = self._compact_refs()  # checks the order on the way
            if nbad:
                raise RuntimeError(f"irregular_grid: {nbad} references out of order after merge (build bug)")
        else:
            if self._pool.shape[0] > self._refs.shape[0]:
                self._refs = self._clone(self._refs, "references")  # exact size: the pool's spare room is not kept
            self._check_ascending("merge")
        self._stamp = self._rejpass = self._nbr = self._mb = self._mdb = self._pool = None

    def _compact_refs(self):
        """Merge passes append unions to a growing pool; one pass lays the refs out in cell order."""
        n = self._num_cells
        counts = self.alloc(n + 1, int, "counts", fill=0)
        self._launch(K.k_cell_counts, n, [self._cell_lo, self._cell_hi, counts])
        # the cells' refs are ranges of the pool
        first, total = self._scan(counts, n, self._pool_size, "references")
        refs = self.alloc(max(total, 1), int, "compacted references")
        bad = self.alloc(1, int, "check flag", fill=0)
        self._launch(K.k_compact_refs, n, [self._cell_lo, self._cell_hi, self._refs, first, refs, bad])
        self._refs, self._num_refs = refs, total
        return int(bad.numpy()[0])

    def _merge_pass(self, axis, sched):
        n = self._num_cells
        mb = self._mb
        self._pass_id += 1
        pid = self._pass_id
        nxt, prv, ucount = mb["nxt"], mb["prv"], mb["ucount"]
        partner, absorbed, new_id = mb["partner"], mb["absorbed"], mb["new_id"]
        keep, newcount = mb["keep"], mb["newcount"]
        if not self.param("merge_memo"):
            self._rejpass.fill_(wp.vec3i(-1, -1, -1))
        self._launch(K.k_merge_propose, n, [self.info, self._map, self._cell_lo, self._cell_hi, self._refs, axis, sched,
                                            pid, self._stamp, self._rejpass, self._nbr, nxt, prv, ucount])
        self._launch(K.k_merge_match, n, [nxt, prv, partner, absorbed, mb["broken"]])
        self._launch(K.k_merge_sizes, n, [self._cell_lo, self._cell_hi, partner, absorbed, ucount, keep, newcount, n])
        new_index = mb["new_index"][: n + 1]
        ncells = checked_scan(keep[: n + 1], new_index, n + 1, n, KIND, "cells", LOWER)
        if ncells == n:
            return  # nothing merged: partner / absorbed are still all clear
        ref_off = mb["ref_off"][: n + 1]
        # a union is at most its two cells' refs, disjoint pairs: at most every ref of the pool
        nunion = checked_scan(newcount[: n + 1], ref_off, n + 1, self._pool_size, KIND, "merged references", LOWER)
        base = self._pool_size
        need = max(check_size(KIND, "merge pool references", base + nunion, LOWER), 1)
        self.budget_check("merge reference pool", (base + nunion) * 4 * 2, live=True)
        if self._pool.shape[0] < need:
            # geometric growth: the unions of later passes are appended without copying the pool
            pool = self.alloc(min(max(need, 2 * base, 1024), I32_MAX), int, "merge reference pool")
            if base > 0:
                wp.copy(pool, self._refs, count=base)
            self._pool = pool
        pool = self._pool
        db = self._mdb
        cur_lo, nxt_lo = db["lo"]
        cur_hi, nxt_hi = db["hi"]
        out_lo, out_hi = nxt_lo[:ncells], nxt_hi[:ncells]
        out_stamp = db["stamp"][1][:ncells]
        out_rejpass = db["rejpass"][1][:ncells]
        out_nbr = db["nbr"][1][:ncells]
        # the pool is read (ranges below base) and appended to (from base) by the same launch
        self._launch(K.k_merge_emit, n, [self._cell_lo, self._cell_hi, pool, partner, absorbed, new_index, base,
                                         ref_off,
                                         out_lo, out_hi, pool, new_id, pid, self._stamp, self._rejpass, self._nbr,
                                         out_stamp, out_rejpass, out_nbr])
        self._launch(K.k_remap_nbr, ncells, [out_nbr, new_id])
        for k in ("lo", "hi", "stamp", "rejpass", "nbr"):
            db[k] = (db[k][1], db[k][0])
        self._stamp, self._rejpass, self._nbr = out_stamp, out_rejpass, out_nbr
        self._launch(K.k_map_remap, self._map.shape[0], [self._map, new_id])
        self._cell_lo, self._cell_hi = out_lo, out_hi
        self._num_cells = ncells
        self._pool_size = base + nunion
        self._refs = pool[: self._pool_size]
        self._merged_any = True

    # ---- flattening
    def _flatten(self):
        old = self._map
        words = old.shape[0]
        depth = self.alloc(words, int, "map depths")  # k_collapse writes every word (levels tile the map)
        for offset, count in reversed(self._level_words):
            self._launch(K.k_collapse, count, [old, depth, offset])
        node_off = self.alloc(words, int, "flattened map offsets", fill=-1)
        base = self._ntop
        nlev = len(self._level_words)
        span = self.param("flatten_span")
        roots = list(range(0, nlev, span))
        per_level = []
        for lv in roots:
            offset, count = self._level_words[lv]
            sizes = self.alloc(count + 1, int, "flattened node sizes", fill=0)
            self._launch(K.k_node_sizes, count, [old, depth, offset, span, sizes])
            # a node takes 8^span words at most
            scanned, total = self._scan(sizes, count, count << (3 * span), "flattened voxel-map words", LOWER,
                                   MAX_TARGET - 1)
            base = check_size(KIND, "flattened voxel-map words", base + total, LOWER, MAX_TARGET - 1)
            self._launch(K.k_node_offsets, count, [old, offset, base - total, scanned, node_off])
            per_level.append((offset, count, scanned, total))
        self.budget_check("flattened voxel map", base * 4, live=True)
        new = self.alloc(base, int, "flattened voxel map")
        self._launch(K.k_flat_top, self._ntop, [old, depth, node_off, span, new])
        for offset, count, scanned, total in per_level:
            if total > 0:
                self._launch(K.k_flat_fill, count, [old, depth, node_off, offset, span, new])
        self._map = new

    # ---- expansion
    def _expand(self):
        passes = self.param("expansion_passes")
        if passes == 0 or self._num_cells == 0:
            return
        n = self._num_cells
        subset_only = 1 if self.param("expansion_subset_only") else 0
        face_memo = 1 if subset_only and self.param("expansion_memo") else 0
        tri_lo = self.alloc(self.scene.num_triangles, wp.vec3, "triangle boxes")
        tri_hi = self.alloc(self.scene.num_triangles, wp.vec3, "triangle boxes")
        if not subset_only:
            self._launch(K.k_tri_boxes, self.scene.num_triangles, [self._verts, tri_lo, tri_hi])
        retry = self.alloc(n, int, "expansion retry masks", fill=7)
        box = self.alloc(2 * n, wp.vec4i, "expansion boxes")  # (lo, hi) pairs, double buffered
        box_b = self.alloc(2 * n, wp.vec4i, "expansion boxes")
        self._launch(K.k_pack_boxes, n, [self._cell_lo, self._cell_hi, box])
        for p in range(passes):
            for axis in range(3):
                self._launch(K.k_expand_axis, n, [self.info, self._map, box, self._refs, tri_lo, tri_hi, axis,
                                                  subset_only, face_memo, retry, box_b])
                box, box_b = box_b, box
            if self.param("keep_stages") or p == passes - 1:
                self._launch(K.k_unpack_boxes, n, [box, self._cell_lo, self._cell_hi])
            self._snapshot(f"expand_{p}")

    # ---- test helpers
    def lookup_voxels(self, voxels, voxel_map=None):
        """Owning cell of each voxel (int (M, 3)) through the given (or the final) voxel map."""
        dev = self.device
        vm = self._map if voxel_map is None else wp.array(np.asarray(voxel_map, dtype=np.int32), dtype=int, device=dev)
        vx = wp.array(np.ascontiguousarray(voxels, dtype=np.int32), dtype=wp.vec3i, device=dev)
        out = wp.empty(vx.shape[0], dtype=int, device=dev)
        self._launch(K.k_lookup_voxels, vx.shape[0], [self.info, vm, vx, out])
        return out.numpy()

    def cell_world_boxes(self, cell_lo, cell_hi):
        """World boxes of integer cell bounds, by the same formula as the kernels (float32)."""
        h = np.array([self.info.h[0], self.info.h[1], self.info.h[2]], dtype=np.float32)
        return (self._bmin + cell_lo[:, :3].astype(np.float32) * h, self._bmin + cell_hi[:, :3].astype(np.float32) * h)
