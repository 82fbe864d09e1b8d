"""brute_force: tests every triangle; the oracle for small scenes."""

from .kernels import brute_force as K

from .accel import Accel, register


@register("brute_force")
class BruteForceAccel(Accel):
    handle_type = K.BruteForce
    closest_fn = K.brute_force_closest_hit
    any_fn = K.brute_force_any_hit

    def _modules(self):
        return [K]

    def _build(self):
        h = K.BruteForce()
        h.tris = self.triangles()
        h.num_tris = self.scene.num_triangles
        self.handle = h
