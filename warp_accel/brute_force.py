"""brute_force: tests every triangle; the oracle for small scenes."""

from .kernels import brute_force as K

from .accel import Accel, register
from .params import Param, check_budget


@register("brute_force")
class BruteForceAccel(Accel):
    handle_type = K.BruteForce
    closest_fn = K.brute_force_closest_hit
    any_fn = K.brute_force_any_hit
    # the trace kernel has scaled the direction already
    trace_closest_fn = K.brute_force_closest_prescaled
    trace_any_fn = K.brute_force_any_prescaled

    @classmethod
    def schema(cls):
        return {"max_memory_bytes": Param(4 * 2**30, "the triangle copy (36 bytes per triangle; the fast test's "
                                          "edges another 36), checked before allocating", "bytes")}

    def _check_params(self):
        super()._check_params()
        n = self.scene.num_triangles
        check_budget("brute_force", 36 * n * (2 if self.triangle_test == "fast" else 1),
                     self.param("max_memory_bytes"), f"{n} triangles")

    def _modules(self):
        return [K]

    def _build(self):
        h = K.BruteForce()
        with self.timed_pass("triangles"):
            h.tris = self.triangles()
        h.num_tris = self.scene.num_triangles
        self.handle = h
