"""Light buffer for shadow rays (Haines & Greenberg 1986) on a built BVH: a direction cube around
one point light whose cells list the triangles that may occlude what is seen through them
(kernels/light_buffer.py: the layout, the conservative build and why queries are exact).

    accel = wa.build(scene, "bvh")
    lb = LightBuffer(accel, light)                 # light: the point the shadow rays end at
    so, sd, stmax, _ = wa.rays.shadow_rays(scene, hits, o, d, light=light)
    occluded = lb.trace(so, sd, tmax=stmax, any_hit=True).prim >= 0

``lb.trace`` is ``Accel.trace`` (same inputs, validation and Hits); any-hit rays whose segment, as
seen from the light, lies in one cell test that cell's list and the near list, larger footprints
first, skipping triangles farther from the light than the segment (``cost`` 1 + tests); every other
ray (crossing a cell border, tmax infinite, origin beyond ``stats['o_bound']``, lists not finished
within ``max_list`` tests) is the BVH's any-hit traversal; closest-hit rays are the BVH's. The hit /
miss decision equals brute force's any-hit on every ray (prim: any occluder). The light buffer keeps
only the cell lists (``memory_bytes``); the BVH (its triangles, the fallback) is shared, not copied.
It is not a registered structure kind (it needs a BVH and a light)."""

from __future__ import annotations

import math
import time

import numpy as np
import warp as wp

from .accel import Accel, _Rays, ray_batch
from .params import Param, check_budget
from .packets import check_accel

# A shadow ray aimed at the light passes it at delta <= sqrt(3) 2^-24 o_bound (float32 rounding of
# d = L - o); NEAR_ULPS * 2^-24 o_bound * R as the near radius keeps its tail's direction within
# about 1/NEAR_ULPS of a cell (2 / R) of the line's until the ray enters the near ball.
NEAR_ULPS = 32.0
MAX_RESOLUTION = 2048


def _kernels():
    from .kernels import light_buffer as LK

    return LK


class LightBuffer(Accel):
    """Light buffer of ``bvh`` (a 'bvh' build with the 4-wide tree) for the point ``light``."""

    kind = "light_buffer"

    def __init__(self, bvh, light, **params):
        check_accel(bvh, "a light buffer")
        light = np.asarray(light, dtype=np.float64).reshape(-1)
        if light.shape != (3,) or not np.all(np.isfinite(light)):
            raise ValueError(f"light must be 3 finite numbers, got {light!r}")
        self.bvh = bvh
        self.light = light
        super().__init__(bvh.scene, device=bvh.device, triangle_test=bvh.triangle_test, **params)

    @classmethod
    def schema(cls):
        return {
            "resolution": Param(None, "cells along a cube face edge (R); None: round(sqrt(cells_per_triangle * "
                                "triangles / 6))", "int", lo=1, hi=MAX_RESOLUTION, none=True),
            "cells_per_triangle": Param(1.0, "cube cells (6 R^2) per triangle when resolution is None: a triangle "
                                        "of average footprint then covers about (sqrt(D) + 1)^2 cells for depth "
                                        "complexity D (the list length)", "number", lo=0.0, lo_open=True, hi=64.0),
            "max_list": Param(None, "triangle tests a query spends on the lists at most; a ray whose lists are not "
                              "finished by then walks the BVH; None: the BVH's SAH cost of a ray / cost_ratio (its "
                              "traversal is expected to be cheaper beyond)", "int", lo=0, none=True),
            "max_memory_bytes": Param(2**30, "the build's peak (cell starts, counts, keys and values to sort, the "
                                      "kept lists), checked before allocating", "bytes"),
        }

    def resolution(self) -> int:
        r = self.param("resolution")
        if r is None:
            n = self.scene.num_triangles
            r = int(round(math.sqrt(self.param("cells_per_triangle") * n / 6.0)))
            r = min(MAX_RESOLUTION, max(1, r))
        return r

    def _check_params(self):
        super()._check_params()
        r = self.resolution()
        check_budget("light_buffer", self._fixed_bytes(r), self.param("max_memory_bytes"),
                     f"the cell starts and counts (resolution {r})", "resolution")

    def _fixed_bytes(self, r):
        return 4 * (6 * r * r + 2) + 28 * self.scene.num_triangles + 8  # starts; distances, sort, counts

    def _modules(self):
        return [_kernels()]

    def update(self, vertices, mode="auto"):
        raise NotImplementedError("a light buffer follows its BVH's build: update the BVH, then make a new "
                                  "LightBuffer")

    def _build(self):
        LK = _kernels()
        dev = self.device
        n = self.scene.num_triangles
        r = self.resolution()
        passes = {}
        bh = self.bvh.handle
        lmax = float(np.abs(self.light).max())
        o_bound = float(np.float32(2.0 * max(bh.abs_max, lmax)))
        e = (o_bound + bh.abs_max) * 2.0**-20  # geometry.BOX_SLACK_REL of the largest origin accepted
        near = NEAR_ULPS * 2.0**-24 * o_bound * r
        sah = float(self.bvh.stats["tree_sah_cost"]) / float(self.bvh.param("cost_ratio"))
        max_list = self.param("max_list")
        if max_list is None:
            max_list = int(math.ceil(sah))

        h = LK.LightBufferHandle()
        h.bvh = bh
        h.light = wp.vec3d(*self.light)
        h.res = r
        h.near_radius = near
        h.o_bound = o_bound
        h.max_list = max_list
        ncells = 6 * r * r

        t = time.perf_counter()
        h.cell_start = wp.empty(0, dtype=int, device=dev)
        h.slots = wp.empty(0, dtype=int, device=dev)
        h.near_dist = wp.empty(n, dtype=float, device=dev)
        wp.launch(LK.slot_distances, n, [h, wp.float64(e), h.near_dist], device=dev)
        passes["distances"] = time.perf_counter() - t
        t = time.perf_counter()
        counts = wp.empty(max(1, n), dtype=int, device=dev)
        total = wp.zeros(1, dtype=wp.int64, device=dev)
        okeys = wp.empty(max(2, 2 * n), dtype=float, device=dev)
        order = wp.empty(max(2, 2 * n), dtype=int, device=dev)
        wp.launch(LK.count_cells, n, [h, wp.float64(e), counts, total, okeys, order], device=dev)
        refs = int(total.numpy()[0])
        passes["count"] = time.perf_counter() - t
        check_budget("light_buffer", self._fixed_bytes(r) + 16 * refs + 4 * refs, self.param("max_memory_bytes"),
                     f"{refs} cell references (resolution {r})", "resolution")
        if refs >= 2**31 // 2:
            raise ValueError(f"light_buffer: {refs} cell references exceed the int32 sort; lower resolution")
        t = time.perf_counter()
        if n > 1:
            wp.utils.radix_sort_pairs(okeys, order, n)  # larger footprints first, stable
        del okeys
        ranked = wp.empty(max(1, n), dtype=int, device=dev)
        offsets = wp.empty(max(1, n), dtype=int, device=dev)
        wp.launch(LK.gather_counts, n, [order, counts, ranked], device=dev)
        passes["order"] = time.perf_counter() - t

        t = time.perf_counter()
        wp.utils.array_scan(ranked, offsets, inclusive=False)
        passes["scan"] = time.perf_counter() - t
        t = time.perf_counter()
        keys = wp.empty(max(2, 2 * refs), dtype=int, device=dev)
        vals = wp.empty(max(2, 2 * refs), dtype=int, device=dev)
        wp.launch(LK.emit_cells, n, [h, wp.float64(e), order, offsets, keys, vals], device=dev)
        passes["emit"] = time.perf_counter() - t
        t = time.perf_counter()
        if refs > 1:
            wp.utils.radix_sort_pairs(keys, vals, refs)
        passes["sort"] = time.perf_counter() - t
        t = time.perf_counter()
        starts = wp.empty(ncells + 2, dtype=int, device=dev)
        wp.launch(LK.cell_starts, ncells + 2, [keys, refs, starts], device=dev)
        slots = wp.clone(vals[:refs]) if refs else wp.empty(0, dtype=int, device=dev)
        passes["ranges"] = time.perf_counter() - t
        del keys, vals, counts, ranked, offsets, order
        h.cell_start = starts
        h.slots = slots
        self.arrays["cell_start"] = starts
        self.arrays["slots"] = slots
        self.arrays["near_dist"] = h.near_dist
        self.handle = h

        t = time.perf_counter()
        st = starts.numpy()
        lengths = np.diff(st[: ncells + 1])
        passes["stats"] = time.perf_counter() - t
        self.stats.update({
            "resolution": r,
            "cells": ncells,
            "references": refs,
            "references_per_triangle": refs / max(1, n),
            "near_list": int(st[ncells + 1] - st[ncells]),
            "mean_list": float(lengths.mean()) if ncells else 0.0,
            "max_list_length": int(lengths.max()) if ncells else 0,
            "cells_over_max_list": int((lengths > max_list).sum()),  # their rays may still finish early
            "empty_cells": int((lengths == 0).sum()),
            "max_list": max_list,
            "slack": e,
            "near_radius": near,
            "o_bound": o_bound,
            "light": [float(x) for x in self.light],
            "pass_seconds": passes,
            "bvh_memory_bytes": self.bvh.stats["memory_bytes"],
        })

    def segment_cells(self, origins, directions, tmin=0.0, tmax=np.inf):
        """Per ray (numpy, the rays' leading shape): the cell key its any-hit query tests, 6 R^2 for
        the near list only, -1 when it walks the BVH (what ``trace(any_hit=True)`` decides)."""
        LK = _kernels()
        rays = _Rays(origins, directions, tmin, tmax, self.device)
        out = wp.empty(rays.n, dtype=int, device=self.device)
        if rays.n:
            wp.launch(LK.segment_cells_kernel, rays.n,
                      [self.handle, ray_batch(rays.o, rays.d, rays.t0, rays.t1, self.device), out], device=self.device)
        return out.numpy().reshape(rays.shape)


LightBuffer.handle_type = _kernels().LightBufferHandle
LightBuffer.closest_fn = _kernels().light_buffer_closest_hit
LightBuffer.any_fn = _kernels().light_buffer_any_hit
