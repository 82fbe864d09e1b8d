"""uniform_grid: one regular grid over the scene box, traversed by 3D-DDA (lecture: "Regular 3D Grids")."""


import numpy as np
import warp as wp

from .kernels import distance_field as D
from .kernels import grid as G
from .kernels import uniform_grid as K

from .accel import Accel, register
from .params import Param, check_budget
from .grid_common import cell_sizes, check_size, grid_planes, grid_setup

# bytes per cell (vec2i range; while building also its CSR offset), per reference (int32 prim id), per
# triangle (3 vec3)
CELL_BYTES = 8
CELL_BUILD_BYTES = 4
REF_BYTES = 4
TRI_BYTES = 36
# the radix sort holds keys + values at twice the count while it runs
SORT_BYTES_PER_REF = 16
# distance field: one uint8 clearance per cell; while building, the int32 summed-area table of the
# occupancy over the (res + 1)^3 lattice
DIST_BYTES = 1
SAT_BYTES = 4


def build_cells(verts, n, lo, size, inv_size, resv, cells, timed, check_refs):
    """The cells of one uniform grid (origin lo, cell size size, resv cells) over the n triangles of
    verts ((v0, v1, v2) layout): count exact overlaps -> scan -> emit (cell, prim) -> radix sort by
    cell -> ranges (grid.sorted_key_offsets). ``timed(name, fn)`` runs and times a pass;
    ``check_refs(refs_n)`` raises before the references are allocated. Returns (ranges, refs, refs_n);
    refs hold indices into verts' triangles."""
    dev = verts.device
    counts = wp.zeros(n + 1, dtype=wp.int32, device=dev)  # last entry 0: the scan's end is the total
    total = wp.zeros(1, dtype=wp.int64, device=dev)
    timed("count", lambda: wp.launch(G.count_refs, n, [verts, lo, size, inv_size, resv, counts, total], device=dev))
    offsets = wp.empty(n + 1, dtype=wp.int32, device=dev)
    timed("scan", lambda: wp.utils.array_scan(counts, offsets, inclusive=False))
    refs_n = int(total.numpy()[0])
    check_refs(refs_n)

    cap = 2 * max(refs_n, 1)
    keys = wp.empty(cap, dtype=wp.int32, device=dev)
    values = wp.empty(cap, dtype=wp.int32, device=dev)
    timed("emit", lambda: wp.launch(G.emit_refs, n, [verts, lo, size, inv_size, resv, offsets, keys, values], device=dev))
    end_bit = max(1, int(cells - 1).bit_length())
    if refs_n > 0:
        timed("sort", lambda: wp.utils.radix_sort_pairs(keys, values, refs_n, 0, end_bit))
    offs = wp.empty(cells + 1, dtype=int, device=dev)
    ranges = wp.empty(cells, dtype=wp.vec2i, device=dev)

    def cell_ranges():
        wp.launch(G.sorted_key_offsets, refs_n + 1, [keys, refs_n, cells, offs], device=dev)
        wp.launch(K.ranges_from_offsets, cells, [offs, ranges], device=dev)

    timed("ranges", cell_ranges)
    refs = wp.empty(max(refs_n, 1), dtype=wp.int32, device=dev)
    timed("refs", lambda: wp.copy(refs, values, count=refs_n) if refs_n else None)
    return ranges, refs, refs_n


def grid_handle(tris, ranges, refs, lo, size, inv_size, resv, mailbox, dist=None) -> K.UniformGrid:
    """The traversal's handle of one grid built by build_cells (dist: its distance field, or None)."""
    g = K.UniformGrid()
    g.tris = tris
    g.ranges = ranges
    g.refs = refs
    g.lo = lo
    g.cell_size = size
    g.inv_cell_size = inv_size
    g.res = resv
    g.max_steps = int(resv[0]) + int(resv[1]) + int(resv[2]) + 1
    if dist is not None:
        g.max_steps *= 2  # jumps count steps too (kernels/distance_field.walk_next_or_jump)
    g.mailbox = 1 if mailbox else 0
    g.dist = dist if dist is not None else wp.empty(0, dtype=wp.uint8, device=ranges.device)
    return g


@register("uniform_grid")
class UniformGridAccel(Accel):
    handle_type = K.UniformGrid
    closest_fn = K.uniform_grid_closest_hit
    any_fn = K.uniform_grid_any_hit

    def _variant(self):
        return bool(self.param("distance_field")), bool(self.param("mailbox"))

    def trace_funcs(self):
        """This grid's traversal: the distance field's jumps and the mailbox compiled in only where the
        build asked for them (K.make_uniform_grid_query)."""
        return K.QUERIES[self._variant()][2:]

    def query_funcs(self):
        return K.QUERIES[self._variant()][:2]

    @classmethod
    def schema(cls):
        return {
            # measured single-thread against warp_mesh on camera rays: 3-5 best on dabrovic_sponza and the
            # teapot; 2-3 on large, mostly empty scenes
            "density": Param(3.0, "lambda: cells ~= density x triangles (Cleary's formula)", "number", lo=0.0,
                             lo_open=True),
            "max_resolution": Param(4096, "cells per axis at most", "int", lo=1, hi=1 << 20),
            "max_memory_bytes": Param(4 * 2**30, "structure arrays plus the sort's temporary buffers, checked "
                                      "before allocating", "bytes"),
            # 1-3% faster on the teapot and sponza
            "mailbox": Param(True, "per-ray direct-mapped cache of tested triangles", "bool"),
            "distance_field": Param(False, "per empty cell its Chebyshev clearance to the nearest non-empty cell "
                                    "(uint8); the walk jumps over the empty cube it guarantees (Cohen & Sheffer "
                                    "1994)", "bool"),
        }

    @classmethod
    def variants(cls):
        """Every option that changes which traversal code runs: the per-ray mailbox, the distance field."""
        return [("default", {}), ("mailbox=off", {"mailbox": False}), ("distance_field", {"distance_field": True})]

    def planes(self, max_per_axis: int = 64):
        """Cell planes per axis as the traversal computes them (geometry.grid_plane in float32:
        lo + float(i) * cell_size, two roundings, no FMA), at most max_per_axis per axis (evenly
        spread, both grid box faces included)."""
        return grid_planes(self._lo, self._size, self._res, max_per_axis)

    def _geometry(self, verts):
        """Grid box and resolution (grid_common.grid_setup: the padded scene box, Cleary's formula for
        density * N cells); raises ValueError before anything is sized from them when the cells alone
        overflow int32 or exceed the memory budget."""
        dens = self.param("density")
        mem = self.param("max_memory_bytes")
        n = self.scene.num_triangles
        lo, hi, res = grid_setup(verts, float(dens) * n, int(self.param("max_resolution")))
        cells = check_size("uniform_grid", f"cells {tuple(int(r) for r in res)}", int(np.prod(res)),
                           "density or max_resolution")
        least = cells * (CELL_BYTES + CELL_BUILD_BYTES) + n * (TRI_BYTES + REF_BYTES + SORT_BYTES_PER_REF)
        if self.param("distance_field"):
            least = max(least, cells * CELL_BYTES + n * (TRI_BYTES + REF_BYTES) + self._field_bytes(res))
        field = " with distance_field" if self.param("distance_field") else ""
        check_budget("uniform_grid", least, mem, f"density={dens}: {cells} cells ({tuple(int(r) for r in res)}){field}",
                     lower="density")
        self._lo = lo
        self._res = res
        self._size, self._inv_size = cell_sizes(lo, hi, res)

    @staticmethod
    def _field_bytes(res):
        """Bytes the distance field build holds: the field and the summed-area table (int32-checked)."""
        lattice = check_size("uniform_grid", "distance field lattice points", int(np.prod(np.asarray(res) + 1)),
                             "density or max_resolution")
        return int(np.prod(res)) * DIST_BYTES + lattice * SAT_BYTES

    def _distance_field(self, ranges, refs_n, timed):
        """The clearance per cell (kernels/distance_field.py), after the budget check: structure arrays
        plus the field and its summed-area table."""
        dev = self.device
        res = self._res
        cells = int(np.prod(res))
        n = self.scene.num_triangles
        need = cells * CELL_BYTES + refs_n * REF_BYTES + n * TRI_BYTES + self._field_bytes(res)
        check_budget("uniform_grid", need, self.param("max_memory_bytes"),
                     f"distance_field: {cells} cells ({tuple(int(r) for r in res)}) and their summed-area table",
                     lower="density")
        resv = wp.vec3i(*[int(r) for r in res])
        dims = [int(r) + 1 for r in res]
        sat = wp.zeros(dims[0] * dims[1] * dims[2], dtype=wp.int32, device=dev)
        dist = wp.empty(cells, dtype=wp.uint8, device=dev)

        def table():
            wp.launch(D.occupancy, cells, [ranges, resv, sat], device=dev)
            for axis in range(3):
                wp.launch(D.prefix_lines, (dims[0] * dims[1] * dims[2]) // dims[axis],
                          [sat, wp.vec3i(*dims), axis], device=dev)

        timed("field_table", table)
        timed("field", lambda: wp.launch(D.clearance, cells, [ranges, sat, resv, dist], device=dev))
        return dist

    def _modules(self):
        return [G, K, D]

    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        verts = self.scene.tri_verts_array(dev)  # (v0, v1, v2) whatever the triangle test's layout
        with self.timed_pass("geometry"):
            self._geometry(verts)
        res = self._res
        cells = int(np.prod(res))
        lo = wp.vec3(*self._lo.tolist())
        size = wp.vec3(*self._size.tolist())
        inv_size = wp.vec3(*self._inv_size.tolist())
        resv = wp.vec3i(*[int(r) for r in res])

        def timed(name, fn):
            with self.timed_pass(name):
                return fn()

        tris = timed("triangles", self.triangles)

        def check_refs(refs_n):
            mem = self.param("max_memory_bytes")
            need = cells * (CELL_BYTES + CELL_BUILD_BYTES) + refs_n * REF_BYTES + n * TRI_BYTES
            # the radix sort runs on 2 * refs int32 keys
            check_size("uniform_grid", "references (x2 for the sort)", 2 * refs_n, "density")
            check_budget("uniform_grid", need + refs_n * SORT_BYTES_PER_REF, mem,
                         f"density={self.param('density')}: {refs_n} references and their sort", lower="density")

        ranges, refs, refs_n = build_cells(verts, n, lo, size, inv_size, resv, cells, timed, check_refs)
        use_dist = bool(self.param("distance_field"))
        dist = self._distance_field(ranges, refs_n, timed) if use_dist else None
        if use_dist:
            self.arrays["distance_field"] = dist

        self.arrays["ranges"] = ranges
        self.arrays["refs"] = refs
        self.handle = grid_handle(tris, ranges, refs, lo, size, inv_size, resv, self.param("mailbox"), dist)
        self.stats.update(
            density=float(self.param("density")),
            resolution=tuple(int(r) for r in res),
            cells=cells,
            references=refs_n,
            refs_per_triangle=refs_n / max(n, 1),
            mailbox=bool(self.param("mailbox")),
            distance_field=use_dist,
            grid_lo=tuple(float(x) for x in self._lo),
            cell_size=tuple(float(x) for x in self._size),
        )
