"""The reference: wp.Mesh + wp.mesh_query_ray behind the common query interface."""

import warp as wp

from .geometry import Hit, empty_hit

# prim value of a warp_mesh any-hit: occluded, but mesh_query_ray_anyhit does not say by which face
ANY_HIT_UNKNOWN_PRIM = wp.constant(-2)


@wp.struct
class WarpMeshHandle:
    mesh: wp.uint64


@wp.func
def _valid(o: wp.vec3, d: wp.vec3) -> bool:
    ok = wp.abs(d[0]) + wp.abs(d[1]) + wp.abs(d[2]) > 0.0
    for k in range(3):
        if not (wp.abs(o[k]) < wp.inf and wp.abs(d[k]) < wp.inf):
            ok = False
    return ok


@wp.func
def warp_mesh_closest_hit(h: WarpMeshHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    best = empty_hit()
    if not _valid(o, d) or not (tmin <= tmax):
        return best
    # wp.mesh_query_ray has no tmin: start the query at o + tmin*d
    q = wp.mesh_query_ray(h.mesh, o + tmin * d, d, tmax - tmin)
    if q.result:
        t = q.t + tmin
        if t >= tmin and t < tmax:
            best.t = t
            best.prim = q.face
            # Warp's (u, v) weight vertices 0 and 1; ours weight vertices 1 and 2
            best.u = q.v
            best.v = 1.0 - q.u - q.v
    return best


@wp.func
def warp_mesh_any_hit(h: WarpMeshHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    best = empty_hit()
    if not _valid(o, d) or not (tmin <= tmax):
        return best
    if wp.mesh_query_ray_anyhit(h.mesh, o + tmin * d, d, tmax - tmin):
        best.t = tmin
        best.prim = ANY_HIT_UNKNOWN_PRIM
    return best
