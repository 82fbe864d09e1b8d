"""hierarchical_grid: triangles grouped by size, a uniform grid per group over the box of its own
triangles (Cleary's resolution for its own count), every layer walked per ray, nearest hit kept
(kernels/hierarchical_grid.py: the size bins, the cost model that picks the groups, the traversal)."""


import numpy as np
import warp as wp

from .kernels import grid as G
from .kernels import hierarchical_grid as K
from .kernels import uniform_grid as UK

from .accel import Accel, register
from .params import Param, check_budget
from .grid_common import cell_sizes, check_size, grid_planes, grid_setup
from .uniform_grid import (CELL_BUILD_BYTES, CELL_BYTES, REF_BYTES, SORT_BYTES_PER_REF, TRI_BYTES, build_cells,
                           grid_handle)

KIND = "hierarchical_grid"
LAYER_FIELDS = ("l0", "l1", "l2")


@register(KIND)
class HierarchicalGridAccel(Accel):
    handle_type = K.HierarchicalGrid
    closest_fn = K.hierarchical_grid_closest_hit
    any_fn = K.hierarchical_grid_any_hit
    trace_closest_fn = K.hierarchical_grid_closest_prescaled
    trace_any_fn = K.hierarchical_grid_any_prescaled

    @classmethod
    def schema(cls):
        return {
            "density": Param(3.0, "lambda per layer: cells ~= density x the layer's triangles (Cleary's formula; "
                             "uniform_grid's default)", "number", lo=0.0, lo_open=True),
            "layers": Param(None, "None: as many layers (at most 3) as the cost model finds best; n: the best "
                            "split into exactly n (at most the number of non-empty size bins)", "int", lo=1,
                            hi=K.MAX_LAYERS, none=True),
            "max_resolution": Param(4096, "cells per axis of a layer at most", "int", lo=1, hi=1 << 20),
            "max_memory_bytes": Param(4 * 2**30, "structure arrays plus the build's temporary buffers, checked "
                                      "before allocating", "bytes"),
            "mailbox": Param(True, "per-ray direct-mapped cache of tested triangles (per layer)", "bool"),
        }

    @classmethod
    def variants(cls):
        """What changes which code runs: several layers walked (the cost model often picks one on small
        scenes, so three are forced) and the layers' mailbox (off in the same variant: the walk
        without it is uniform_grid's, tested there too)."""
        return [("default", {}), ("three layers, mailbox=off", {"layers": 3, "mailbox": False})]

    def planes(self, max_per_axis: int = 64):
        """Every layer's cell planes as the traversal computes them (geometry.grid_plane in float32),
        at most max_per_axis per axis, each layer's box faces kept."""
        per = [grid_planes(L["lo"], L["size"], L["res"], max(2, max_per_axis // max(1, len(self._layers))))
               for L in self._layers]
        out = []
        for k in range(3):
            p = np.unique(np.concatenate([q[k] for q in per] or [np.empty(0, np.float32)]).astype(np.float32))
            if len(p) > max_per_axis:
                faces = np.concatenate([[q[k][0], q[k][-1]] for q in per]).astype(np.float32)
                keep = p[np.unique(np.linspace(0, len(p) - 1, max_per_axis - len(faces)).round().astype(int))]
                p = np.unique(np.concatenate([keep, faces]))
            out.append(p.astype(np.float32))
        return out

    def _modules(self):
        return [G, UK, K]

    def _check_budget(self, need, what):
        check_budget(KIND, need, self.param("max_memory_bytes"), what, lower="density or layers")

    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        dens = float(self.param("density"))
        max_res = int(self.param("max_resolution"))

        def timed(name, fn):
            with self.timed_pass(name):
                return fn()

        verts = self.scene.tri_verts_array(dev)  # (v0, v1, v2) whatever the triangle test's layout
        # kept: the triangles; temporaries: the bins, (layer, triangle) pairs twice for the sort
        self._check_budget(n * (TRI_BYTES + 4 + 16), f"{n} triangles and their size bins")
        tris = timed("triangles", self.triangles)
        NB = K.NUM_BINS

        # 1. size bins: count and box per bin (sizes relative to the scene box)
        def statistics():
            box = wp.array(np.array([np.inf] * 3 + [-np.inf] * 3, np.float32), dtype=float, device=dev)
            wp.launch(G.scene_bounds, n, [verts, box], device=dev)
            bins = wp.empty(max(n, 1), dtype=int, device=dev)
            counts = wp.zeros(NB, dtype=int, device=dev)
            boxes = wp.array(np.tile(np.array([np.inf] * 3 + [-np.inf] * 3, np.float32), NB), dtype=float, device=dev)
            wp.launch(K.size_bins, n, [verts, box, bins, counts, boxes], device=dev)
            return box, bins, counts, boxes

        box, bins, counts, boxes = timed("size_bins", statistics)

        # 2. the groups: every run of bins priced, the least-cost partition (one thread)
        def groups():
            costs = wp.empty((NB, NB), dtype=float, device=dev)
            wp.launch(K.group_costs, (NB, NB), [counts, boxes, box, dens, max_res, costs], device=dev)
            nz = wp.empty(NB, dtype=int, device=dev)
            dp = wp.empty((K.MAX_LAYERS, NB), dtype=float, device=dev)
            arg = wp.empty((K.MAX_LAYERS, NB), dtype=int, device=dev)
            bin_layer = wp.empty(NB, dtype=int, device=dev)
            layer_bins = wp.zeros(2 * K.MAX_LAYERS, dtype=int, device=dev)
            out = wp.zeros(3, dtype=float, device=dev)
            forced = self.param("layers") or 0
            wp.launch(K.choose_layers, 1, [counts, costs, int(forced), nz, dp, arg, bin_layer, layer_bins, out],
                      device=dev)
            return bin_layer, layer_bins.numpy(), out.numpy()

        bin_layer, layer_bins, chosen = timed("groups", groups)
        num_layers = int(chosen[0])

        # 3. triangles sorted by layer (stable: ascending ids within a layer), layer ranges
        def by_layer():
            keys = wp.empty(2 * max(n, 1), dtype=int, device=dev)
            ids = wp.empty(2 * max(n, 1), dtype=int, device=dev)
            wp.launch(K.layer_keys, n, [bins, bin_layer, keys, ids], device=dev)
            if n:
                wp.utils.radix_sort_pairs(keys, ids, n, 0, 2)
            offs = wp.empty(num_layers + 1, dtype=int, device=dev)
            wp.launch(G.sorted_key_offsets, n + 1, [keys, n, num_layers, offs], device=dev)
            return ids, offs.numpy()

        ids, offs = timed("layer_sort", by_layer) if num_layers else (None, np.zeros(1, np.int64))
        del bins, bin_layer

        # 4. one uniform grid per layer over its own triangles' box (uniform_grid.build_cells)
        kept = n * TRI_BYTES
        handle = K.HierarchicalGrid()
        handle.layers = num_layers
        self._layers = []
        for layer in range(num_layers):
            first, count = int(offs[layer]), int(offs[layer + 1] - offs[layer])
            lverts = wp.empty(3 * count, dtype=wp.vec3, device=dev)
            timed("gather", lambda: wp.launch(K.gather_layer, count, [verts, ids, first, lverts], device=dev))
            lo, hi, res = timed("geometry", lambda: grid_setup(lverts, dens * count, max_res))
            cells = check_size(KIND, f"cells {tuple(int(r) for r in res)} of layer {layer}", int(np.prod(res)),
                               "density or max_resolution")
            temp = n * 8 + count * TRI_BYTES  # the sorted ids, the layer's gathered triangles
            self._check_budget(kept + temp + cells * (CELL_BYTES + CELL_BUILD_BYTES) +
                               count * (REF_BYTES + SORT_BYTES_PER_REF),
                               f"density={dens}: layer {layer}, {cells} cells ({tuple(int(r) for r in res)})")
            size, inv_size = cell_sizes(lo, hi, res)
            lo_v, size_v, inv_v = (wp.vec3(*x.tolist()) for x in (lo, size, inv_size))
            resv = wp.vec3i(*[int(r) for r in res])

            def check_refs(refs_n, cells=cells, count=count, layer=layer, temp=temp):
                check_size(KIND, f"references of layer {layer} (x2 for the sort)", 2 * refs_n, "density")
                self._check_budget(kept + temp + cells * (CELL_BYTES + CELL_BUILD_BYTES) +
                                   refs_n * (REF_BYTES + SORT_BYTES_PER_REF),
                                   f"density={dens}: layer {layer}, {refs_n} references and their sort")

            ranges, refs, refs_n = build_cells(lverts, count, lo_v, size_v, inv_v, resv, cells, timed, check_refs)
            if refs_n:
                timed("refs", lambda: wp.launch(K.layer_to_scene_ids, refs_n, [refs, ids, first], device=dev))
            del lverts
            kept += cells * CELL_BYTES + refs.size * REF_BYTES
            setattr(handle, LAYER_FIELDS[layer], grid_handle(tris, ranges, refs, lo_v, size_v, inv_v, resv,
                                                              self.param("mailbox")))
            self.arrays[f"ranges{layer}"] = ranges
            self.arrays[f"refs{layer}"] = refs
            lo_bin, hi_bin = int(layer_bins[2 * layer]), int(layer_bins[2 * layer + 1])
            self._layers.append(dict(
                lo=lo, size=size, res=res,
                stats=dict(triangles=count, resolution=tuple(int(r) for r in res), cells=cells, references=refs_n,
                           refs_per_triangle=refs_n / max(count, 1), grid_lo=tuple(float(x) for x in lo),
                           grid_hi=tuple(float(x) for x in hi), cell_size=tuple(float(x) for x in size),
                           # relative triangle sizes (largest bbox extent / the scene's) of its bins
                           size_range=(float(2.0 ** (-(hi_bin + 1) / 4)) if hi_bin < K.NUM_BINS - 1 else 0.0,
                                       float(2.0 ** (-lo_bin / 4))))))
        self.handle = handle
        self.stats.update(
            density=dens,
            layers=num_layers,
            layer_stats=[L["stats"] for L in self._layers],
            references=sum(L["stats"]["references"] for L in self._layers),
            cells=sum(L["stats"]["cells"] for L in self._layers),
            model_cost=float(chosen[1]),
            model_cost_one_layer=float(chosen[2]),
            mailbox=bool(self.param("mailbox")),
        )

