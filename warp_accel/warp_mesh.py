"""warp_mesh: wp.Mesh + wp.mesh_query_ray, the reference every structure is compared with."""

import time

from .kernels import warp_mesh as K
import warp as wp

from .accel import Accel, register
from .params import Param, check_budget


@register("warp_mesh")
class WarpMeshAccel(Accel):
    handle_type = K.WarpMeshHandle
    closest_fn = K.warp_mesh_closest_hit
    any_fn = K.warp_mesh_any_hit
    rebuild_on_load = True  # wp.Mesh lives in native memory: pickling rebuilds it (deterministic)

    @classmethod
    def schema(cls):
        return {
            "bvh_constructor": Param("sah", "wp.Mesh's BVH builder", "str", choices=("sah", "median", "lbvh")),
            "bvh_leaf_size": Param(None, "wp.Mesh's leaf size; None: Warp's default", "int", lo=1, none=True),
            # "exact": the reference; "warp": Warp's own calls as a user writes them (what speed is compared to)
            "interval": Param("exact", "exact: tmin <= t < tmax applied exactly to the float64 plane-distance t "
                              "(the reference); warp: Warp's own query and t (the speed reference)", "str",
                              choices=("exact", "warp")),
            "max_memory_bytes": Param(4 * 2**30, "points, indices and wp.Mesh's native BVH (as "
                                      "extra_memory_bytes counts it), checked before building", "bytes"),
        }

    def _check_params(self):
        super()._check_params()
        v, n = self.scene.vertices.shape[0], self.scene.num_triangles
        check_budget("warp_mesh", 12 * v + 12 * n + self.native_bvh_bytes(), self.param("max_memory_bytes"),
                     f"{n} triangles")
        if self.triangle_test != "watertight":
            raise ValueError("warp_mesh uses Warp's own triangle test; triangle_test='fast' does not apply")

    def _build(self):
        pts = self.scene.points_array(self.device)
        idx = self.scene.indices_array(self.device)
        with self.timed_pass("mesh"):
            self.mesh = wp.Mesh(points=pts, indices=idx, bvh_constructor=self.param("bvh_constructor"),
                                bvh_leaf_size=self.param("bvh_leaf_size"))
        self.arrays["points"] = pts
        self.arrays["indices"] = idx
        h = K.WarpMeshHandle()
        h.mesh = self.mesh.id
        h.points = pts
        h.indices = idx
        h.exact = 1 if self.param("interval") == "exact" else 0
        self.handle = h

    @classmethod
    def can_refit(cls) -> bool:
        return True

    def _update(self, scene, mode):
        if mode == "rebuild":
            self._rebuild(scene)
            return "rebuild"
        # wp.Mesh.refit: the points overwritten in place (the mesh keeps their address), bounds redone
        t0 = time.perf_counter()
        pts = self.arrays["points"]
        pts.assign(scene.vertices)
        scene._device_cache[("pts", str(self.device))] = pts
        self.scene = scene
        self.mesh.refit()
        wp.synchronize_device(self.device)
        self.stats["refit_seconds"] = time.perf_counter() - t0
        return "refit"

    def native_bvh_bytes(self) -> int:
        """wp.Mesh's BVH in native memory Warp does not expose, counted as Warp 1.20's native code
        allocates it (mesh.cpp, bvh.cpp): per-triangle bounds (2 x vec3), 2F-1 nodes (two 16-byte
        halves + a parent index; allocated for 2F-1 whatever the leaf size), primitive indices."""
        n = self.scene.num_triangles
        return 24 * n + 36 * (2 * n - 1) + 4 * n

    def extra_memory_bytes(self):
        self.stats["memory_note"] = "points + indices + native BVH: 24 B/tri bounds + 36 B x (2F-1) nodes + 4 B/tri"
        return self.native_bvh_bytes()
