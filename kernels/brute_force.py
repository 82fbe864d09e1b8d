"""Brute force: every ray tests every triangle. The small-scene oracle, and the fast-mode
precomputation shared by all structures."""

import warp as wp

from .geometry import Hit, Ray, Triangles, empty_hit, ray_queries, ray_valid, test_prim


@wp.kernel
def precompute_fast(src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    """(v0, v1, v2) -> (v0, e1, e2) for the Moller-Trumbore ('fast') test."""
    i = wp.tid()
    v0 = src[3 * i]
    dst[3 * i] = v0
    dst[3 * i + 1] = src[3 * i + 1] - v0
    dst[3 * i + 2] = src[3 * i + 2] - v0


@wp.struct
class BruteForce:
    tris: Triangles
    num_tris: int


@wp.func
def brute_force_query(h: BruteForce, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    best = empty_hit()
    if not ray_valid(ray):
        return best
    best.t = tmax
    for p in range(h.num_tris):
        best = test_prim(h.tris, ray, p, tmin, best)
        if any_hit != 0 and best.prim >= 0:
            break
    if best.prim < 0:
        best.t = wp.inf
    return best


brute_force_closest_hit, brute_force_any_hit, brute_force_closest_prescaled, brute_force_any_prescaled = ray_queries(
    brute_force_query, BruteForce)
