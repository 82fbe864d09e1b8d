"""hashed_grid: the uniform grid's cells, only the non-empty ones stored, in a hash table of 2^k slots
(bucket lists) keyed by the cell coordinates; traversed by the uniform grid's conservative 3D-DDA."""

import math

import numpy as np
import warp as wp

from .kernels import grid as G
from .kernels import hashed_grid as K

from .accel import Accel, register
from .params import Param, check_budget
from .grid_common import cell_sizes, check_size, grid_planes, grid_setup

HASHES = {"fnv1": 0, "multiplicative": 1}
# bytes kept per stored cell (key + first reference), per slot (bucket start), per reference, per
# triangle (3 vec3)
ENTRY_BYTES = 8
SLOT_BYTES = 4
REF_BYTES = 4
TRI_BYTES = 36
# while building, per reference: the radix sort's (cell, prim) pairs at twice the count (16), the head
# flags and their scan (8); per stored cell: its key, first reference, slot pair for the sort at twice
# the count, the entry counts and the inverse order (36)
SORT_BYTES_PER_REF = 16
HEAD_BYTES_PER_REF = 8
BUILD_BYTES_PER_CELL = 36
MAX_BITS = 30  # 2^30 + 1 slots still index with int32


def table_bits(cells: int, load_factor: float) -> int:
    """k = ceil(log2(cells / load_factor)), at least 0: the smallest table whose load (stored cells per
    slot) is at most load_factor."""
    need = cells / load_factor
    return 0 if need <= 1.0 else int(math.ceil(math.log2(need)))


@register("hashed_grid")
class HashedGridAccel(Accel):
    handle_type = K.HashedGrid
    closest_fn = K.hashed_grid_closest_hit
    any_fn = K.hashed_grid_any_hit
    trace_closest_fn = K.hashed_grid_closest_prescaled
    trace_any_fn = K.hashed_grid_any_prescaled

    @classmethod
    def schema(cls):
        return {
            # the uniform grid's default: the same cells, so memory and speed compare cell for cell
            "density": Param(3.0, "lambda: grid cells ~= density x triangles (Cleary's formula); only the non-empty "
                             "ones are stored", "number", lo=0.0, lo_open=True),
            "max_resolution": Param(4096, "cells per axis at most", "int", lo=1, hi=1 << 20),
            "load_factor": Param(1.0, "stored cells per hash slot at most: 2^k slots, k = ceil(log2(non-empty cells / "
                                 "load_factor))", "number", lo=1.0 / 64, hi=64.0),
            # multiplicative: fewer keys compared per lookup than FNV-1 on all 11 shared scenes and 1.38-1.82x
            # its primary-ray speed (docs/hash-probes.md, docs/benchmark-hash.md)
            "hash": Param("multiplicative", "cell hash: 'multiplicative' (linear cell index x 2^32/phi, top k bits) "
                          "or 'fnv1' (FNV-1 over the coordinates' bytes, xor-folded to k bits)", "str",
                          choices=tuple(HASHES)),
            "max_memory_bytes": Param(4 * 2**30, "structure arrays plus the build's temporary buffers, checked "
                                      "before allocating", "bytes"),
        }

    @classmethod
    def variants(cls):
        """Every option that changes which code runs: the hash function."""
        return [("default", {}), ("hash=fnv1", {"hash": "fnv1"})]

    def planes(self, max_per_axis: int = 64):
        """Cell planes per axis as the traversal computes them (those of the uniform grid)."""
        return grid_planes(self._lo, self._size, self._res, max_per_axis)

    def _modules(self):
        return [G, K]

    def _budget(self, need, what, lower="density"):
        check_budget("hashed_grid", need, self.param("max_memory_bytes"), what, lower=lower)

    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        dens = float(self.param("density"))
        verts = self.scene.tri_verts_array(dev)

        def timed(name, fn):
            with self.timed_pass(name):
                return fn()

        # the uniform grid's box and resolution; only the linear cell index must fit int32 (no array
        # is sized by the cell count)
        lo, hi, res = timed("geometry", lambda: grid_setup(verts, dens * n, int(self.param("max_resolution"))))
        cells = check_size("hashed_grid", f"cells {tuple(int(r) for r in res)}", int(np.prod(res)),
                           "density or max_resolution")
        self._budget(n * (TRI_BYTES + REF_BYTES + SORT_BYTES_PER_REF), f"{n} triangles")
        self._lo, self._res = lo, res
        self._size, self._inv_size = cell_sizes(lo, hi, res)
        lov = wp.vec3(*lo.tolist())
        size = wp.vec3(*self._size.tolist())
        inv_size = wp.vec3(*self._inv_size.tolist())
        resv = wp.vec3i(*[int(r) for r in res])
        tris = timed("triangles", self.triangles)

        # (cell, prim) pairs: the uniform grid's exact overlaps
        counts = wp.zeros(n + 1, dtype=wp.int32, device=dev)
        total = wp.zeros(1, dtype=wp.int64, device=dev)
        timed("count", lambda: wp.launch(G.count_refs, n, [verts, lov, size, inv_size, resv, counts, total], device=dev))
        offsets = wp.empty(n + 1, dtype=wp.int32, device=dev)
        timed("scan", lambda: wp.utils.array_scan(counts, offsets, inclusive=False))
        r = int(total.numpy()[0])
        check_size("hashed_grid", "references (x2 for the sort)", 2 * r, "density")
        ref_bytes = n * TRI_BYTES + r * (REF_BYTES + SORT_BYTES_PER_REF + HEAD_BYTES_PER_REF)
        self._budget(ref_bytes, f"density={dens}: {r} references and their sort")
        keys = wp.empty(2 * max(r, 1), dtype=wp.int32, device=dev)
        values = wp.empty(2 * max(r, 1), dtype=wp.int32, device=dev)
        timed("emit", lambda: wp.launch(G.emit_refs, n, [verts, lov, size, inv_size, resv, offsets, keys, values],
                                        device=dev))
        if r > 0:
            timed("sort", lambda: wp.utils.radix_sort_pairs(keys, values, r, 0, max(1, int(cells - 1).bit_length())))
        del counts, offsets, total

        # unique cells: head flags -> scan
        flags = wp.zeros(r + 1, dtype=wp.int32, device=dev)
        heads = wp.empty(r + 1, dtype=wp.int32, device=dev)

        def unique():
            wp.launch(K.cell_heads, r, [keys, flags], device=dev)
            wp.utils.array_scan(flags, heads, inclusive=False)
            return int(heads[r:r + 1].numpy()[0])

        m = timed("unique", unique)
        bits = table_bits(m, float(self.param("load_factor")))
        slots = check_size("hashed_grid", "hash slots", 1 << bits, "density or raise load_factor", 1 << MAX_BITS)
        self._budget(ref_bytes + m * (ENTRY_BYTES + BUILD_BYTES_PER_CELL) + (slots + 1) * SLOT_BYTES,
                     f"density={dens}: {r} references, {m} stored cells in {slots} slots",
                     lower="density or raise load_factor")
        hash_id = HASHES[self.param("hash")]

        # the cells' slots, the cells sorted by slot (stable: keys ascending within a bucket), the buckets
        ukey = wp.empty(max(m, 1), dtype=wp.int32, device=dev)
        ubegin = wp.empty(m + 1, dtype=wp.int32, device=dev)
        skeys = wp.empty(2 * max(m, 1), dtype=wp.int32, device=dev)
        order = wp.empty(2 * max(m, 1), dtype=wp.int32, device=dev)
        if r > 0:
            timed("slots", lambda: wp.launch(K.cell_entries, r, [keys, flags, heads, r, resv, hash_id, bits, ukey, ubegin,
                                                                 skeys, order], device=dev))
        else:
            ubegin.zero_()
        if m > 0 and bits > 0:
            timed("sort_slots", lambda: wp.utils.radix_sort_pairs(skeys, order, m, 0, bits))
        slot_start = wp.empty(slots + 1, dtype=wp.int32, device=dev)
        timed("buckets", lambda: wp.launch(G.sorted_key_offsets, m + 1, [skeys, m, slots, slot_start], device=dev))

        # the table's entries in slot order, their references placed to match
        cell_keys = wp.empty(max(m, 1), dtype=wp.int32, device=dev)
        ecounts = wp.zeros(m + 1, dtype=wp.int32, device=dev)
        entry_of = wp.empty(max(m, 1), dtype=wp.int32, device=dev)
        cell_begin = wp.empty(m + 1, dtype=wp.int32, device=dev)
        refs = wp.empty(max(r, 1), dtype=wp.int32, device=dev)

        def entries():
            wp.launch(K.slot_entries, m, [order, ukey, ubegin, cell_keys, ecounts, entry_of], device=dev)
            wp.utils.array_scan(ecounts, cell_begin, inclusive=False)
            wp.launch(K.place_refs, r, [values, flags, heads, ubegin, entry_of, cell_begin, refs], device=dev)

        timed("entries", entries)
        bstats = wp.zeros(3, dtype=wp.int64, device=dev)
        timed("bucket_stats", lambda: wp.launch(K.bucket_stats, slots, [slot_start, bstats], device=dev))
        max_probe, used, probes = (int(x) for x in bstats.numpy())
        del keys, values, flags, heads, ukey, ubegin, skeys, order, ecounts, entry_of

        self.arrays.update(slot_start=slot_start, cell_keys=cell_keys, cell_begin=cell_begin, refs=refs)
        g = K.HashedGrid()
        g.tris = tris
        g.slot_start = slot_start
        g.cell_keys = cell_keys
        g.cell_begin = cell_begin
        g.refs = refs
        g.lo = lov
        g.cell_size = size
        g.inv_cell_size = inv_size
        g.res = resv
        g.max_steps = int(res.sum()) + 1
        g.bits = bits
        g.hash = hash_id
        g.max_probe = max_probe
        self.handle = g
        self.stats.update(
            density=dens,
            resolution=tuple(int(x) for x in res),
            cells=cells,
            stored_cells=m,
            occupancy=m / max(cells, 1),
            references=r,
            refs_per_triangle=r / max(n, 1),
            hash=self.param("hash"),
            load_factor=float(self.param("load_factor")),
            table_bits=bits,
            slots=slots,
            slots_used=used,
            load=m / slots,
            max_probe=max_probe,
            mean_probe_stored=probes / max(m, 1),
            grid_lo=tuple(float(x) for x in lo),
            cell_size=tuple(float(x) for x in self._size),
        )

    def probe_stats(self) -> dict:
        """Looks up every cell of the grid (a diagnostic kernel over all cells): the keys compared per
        lookup of the stored (found) and the empty (missed) cells, mean and max, and lookups past the
        cap (0 for a sound table)."""
        out = wp.zeros(7, dtype=wp.int64, device=self.device)
        wp.launch(K.probe_all_cells, int(self.stats["cells"]), [self.handle, out], device=self.device)
        f, fp, fmax, e, ep, emax, capped = (int(x) for x in out.numpy())
        return dict(found=f, found_mean=fp / max(f, 1), found_max=fmax, empty=e, empty_mean=ep / max(e, 1),
                    empty_max=emax, capped=capped)
