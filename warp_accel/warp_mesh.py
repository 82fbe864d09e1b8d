"""warp_mesh: wp.Mesh + wp.mesh_query_ray, the reference every structure is compared with."""

from .kernels import warp_mesh as K
import warp as wp

from .accel import Accel, register


@register("warp_mesh")
class WarpMeshAccel(Accel):
    handle_type = K.WarpMeshHandle
    closest_fn = K.warp_mesh_closest_hit
    any_fn = K.warp_mesh_any_hit

    @classmethod
    def defaults(cls):
        return {"bvh_constructor": "sah", "bvh_leaf_size": None}

    def _check_params(self):
        super()._check_params()
        if self.triangle_test != "watertight":
            raise ValueError("warp_mesh uses Warp's own triangle test; triangle_test='fast' does not apply")

    def _build(self):
        pts = self.scene.points_array(self.device)
        idx = self.scene.indices_array(self.device)
        self.mesh = wp.Mesh(points=pts, indices=idx, bvh_constructor=self.param("bvh_constructor"),
                            bvh_leaf_size=self.param("bvh_leaf_size"))
        self.arrays["points"] = pts
        self.arrays["indices"] = idx
        h = K.WarpMeshHandle()
        h.mesh = self.mesh.id
        self.handle = h

    def extra_memory_bytes(self):
        # wp.Mesh's BVH lives in native memory that Warp does not expose: estimate it as Warp lays it
        # out (two 16-byte bound records per node, 2*leaves-1 nodes, plus the primitive index array).
        n = self.scene.num_triangles
        leaf = self.param("bvh_leaf_size") or 1
        leaves = max(1, -(-n // leaf))
        self.stats["memory_note"] = "BVH part estimated: 32 B/node x (2*leaves-1) + 4 B/triangle"
        return 32 * (2 * leaves - 1) + 4 * n
