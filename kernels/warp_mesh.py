"""The reference: wp.Mesh + wp.mesh_query_ray behind the common query interface.

wp.mesh_query_ray has no tmin and its own t. To honour tmin <= t < tmax exactly, the reported t is
the float64 plane distance from the caller's origin (the same t every structure reports with the
watertight test) and the interval is applied to that t; Warp's query only proposes the face."""

import warp as wp

from .geometry import Hit, empty_hit, make_ray, plane_distance_f64

# prim value of a warp_mesh any-hit: occluded, but mesh_query_ray_anyhit does not say by which face
ANY_HIT_UNKNOWN_PRIM = wp.constant(-2)
# relative widening of the interval handed to Warp, so that Warp's own rounding of t never hides a
# face whose exact t lies inside [tmin, tmax); the exact filter then decides
QUERY_SLACK = wp.constant(1.0e-5)
# faces just before tmin that a query started slightly before tmin may return (a handful at most)
MAX_TMIN_RETRIES = wp.constant(8)


@wp.struct
class WarpMeshHandle:
    mesh: wp.uint64
    points: wp.array(dtype=wp.vec3)
    indices: wp.array(dtype=int)
    exact: int  # 1: the exact interval (the reference); 0: Warp's own call as a user writes it (speed)


@wp.func
def _valid(o: wp.vec3, d: wp.vec3) -> bool:
    ok = wp.abs(d[0]) + wp.abs(d[1]) + wp.abs(d[2]) > 0.0
    for k in range(3):
        if not (wp.abs(o[k]) < wp.inf and wp.abs(d[k]) < wp.inf):
            ok = False
    return ok


@wp.func
def _face_t(h: WarpMeshHandle, o: wp.vec3, d: wp.vec3, face: int) -> float:
    ray = make_ray(o, d)
    return plane_distance_f64(ray, h.points[h.indices[3 * face]], h.points[h.indices[3 * face + 1]],
                              h.points[h.indices[3 * face + 2]])


@wp.func
def _wider(t: float) -> float:
    return t + wp.abs(t) * QUERY_SLACK


@wp.func
def warp_mesh_closest_hit(h: WarpMeshHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    best = empty_hit()
    if not _valid(o, d) or not (tmin <= tmax):
        return best
    if h.exact == 0 and tmin == 0.0:
        q0 = wp.mesh_query_ray(h.mesh, o, d, tmax)
        if q0.result:
            best.t = q0.t
            best.prim = q0.face
            best.u = q0.u
            best.v = q0.v
        return best
    dmax = wp.max(wp.max(wp.abs(d[0]), wp.abs(d[1])), wp.abs(d[2]))
    omax = wp.max(wp.max(wp.abs(o[0]), wp.abs(o[1])), wp.abs(o[2]))
    # start the query before tmin by more than the rounding of o + t*d (in units of t)
    back = (omax / dmax + tmin) * QUERY_SLACK
    t_lo = float(0.0)
    if tmin > back:
        t_lo = tmin - back
    for _attempt in range(MAX_TMIN_RETRIES):
        start = o
        if t_lo > 0.0:
            start = o + t_lo * d
        q = wp.mesh_query_ray(h.mesh, start, d, _wider(tmax) - t_lo)
        if not q.result:
            return best
        t = _face_t(h, o, d, q.face)
        if not (t == t):  # ray parallel to the face's plane: fall back to Warp's t
            t = q.t + t_lo
        if t >= tmax:
            return best
        if t >= tmin:
            best.t = t
            best.prim = q.face
            best.u = q.u  # Warp's convention everywhere: u, v weight vertices 0 and 1
            best.v = q.v
            return best
        # a face before tmin: start past it, no further than tmin the first time; a face Warp keeps
        # returning at t ~ 0 from there is stepped over by a growing relative step
        nxt = q.t + t_lo
        if nxt > tmin:
            nxt = tmin
        if nxt <= t_lo:
            nxt = t_lo + (wp.abs(t_lo) + omax / dmax) * (1.0e-7 * float(1 << (2 * _attempt)))
        t_lo = nxt
    return best


@wp.func
def warp_mesh_any_hit(h: WarpMeshHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    best = empty_hit()
    if not _valid(o, d) or not (tmin <= tmax):
        return best
    if h.exact == 0 and tmin == 0.0:
        if wp.mesh_query_ray_anyhit(h.mesh, o, d, tmax):
            best.t = tmin
            best.prim = ANY_HIT_UNKNOWN_PRIM
        return best
    if tmin == 0.0:
        if wp.mesh_query_ray_anyhit(h.mesh, o, d, tmax * (1.0 - QUERY_SLACK)):
            best.t = tmin  # occluded well inside the interval; Warp does not say by which face
            best.prim = ANY_HIT_UNKNOWN_PRIM
            return best
        if tmax == wp.inf:
            return best
    if not wp.mesh_query_ray_anyhit(h.mesh, o, d, _wider(tmax)):
        return best  # nothing before tmax at all
    # near an interval end, or tmin > 0: the exact closest-hit query decides
    return warp_mesh_closest_hit(h, o, d, tmin, tmax)
