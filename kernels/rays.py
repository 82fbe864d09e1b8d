"""Warp kernels of the ray generators (camera, shadow, diffuse, random); one module."""

import warp as wp


@wp.kernel
def camera_kernel(
    eye: wp.vec3,
    right: wp.vec3,  # scaled by tan(fov/2) * aspect
    up: wp.vec3,  # scaled by tan(fov/2)
    forward: wp.vec3,
    width: int,
    height: int,
    origins: wp.array(dtype=wp.vec3),
    directions: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    px = i % width
    py = i // width  # row 0 at the top
    sx = 2.0 * (float(px) + 0.5) / float(width) - 1.0
    sy = 1.0 - 2.0 * (float(py) + 0.5) / float(height)
    origins[i] = eye
    directions[i] = wp.normalize(forward + sx * right + sy * up)


@wp.func
def hit_frame(
    verts: wp.array(dtype=wp.vec3), prim: int, u: float, v: float, d: wp.vec3
):
    """Hit point from the barycentrics (on the triangle, not o + t*d drifted along the ray) and the
    unit geometric normal facing against the incoming direction d."""
    p0 = verts[prim * 3]
    p1 = verts[prim * 3 + 1]
    p2 = verts[prim * 3 + 2]
    # Warp's convention: u, v weight vertices 0 and 1
    uu = wp.clamp(u, 0.0, 1.0)
    vv = wp.clamp(v, 0.0, 1.0 - uu)
    p = p2 + uu * (p0 - p2) + vv * (p1 - p2)
    n = wp.cross(p1 - p0, p2 - p0)
    ln = wp.length(n)
    if ln > 0.0 and ln == ln:
        n = n / ln
    else:  # degenerate triangle (should not be hit): back along the ray
        n = -wp.normalize(d)
    if wp.dot(n, d) > 0.0:
        n = -n
    return p, n


@wp.func
def offset_eps(p: wp.vec3, eps: float) -> float:
    """Scale-aware offset: eps (relative to the scene size) plus ~5 float32 ulps of the coordinates,
    so translated scenes (large |p|, small extent) still escape their own surface."""
    m = wp.max(wp.max(wp.abs(p[0]), wp.abs(p[1])), wp.abs(p[2]))
    return eps + 6.0e-7 * m


@wp.kernel
def shadow_kernel(
    verts: wp.array(dtype=wp.vec3),
    prim: wp.array(dtype=int),
    hu: wp.array(dtype=float),
    hv: wp.array(dtype=float),
    in_o: wp.array(dtype=wp.vec3),
    in_d: wp.array(dtype=wp.vec3),
    light: wp.vec3,
    eps: float,
    tmax_hit: float,
    out_o: wp.array(dtype=wp.vec3),
    out_d: wp.array(dtype=wp.vec3),
    out_tmax: wp.array(dtype=float),
    mask: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    pr = prim[i]
    if pr < 0:
        # miss: a harmless ray (tmin = tmax = 0 never hits) with a valid direction
        out_o[i] = in_o[i]
        out_d[i] = in_d[i]
        out_tmax[i] = 0.0
        mask[i] = 0
        return
    p, n = hit_frame(verts, pr, hu[i], hv[i], in_d[i])
    o = p + offset_eps(p, eps) * n
    d = light - o
    if wp.length_sq(d) == 0.0:  # light exactly at the origin: nothing can occlude
        out_o[i] = o
        out_d[i] = n
        out_tmax[i] = 0.0
        mask[i] = 0
        return
    out_o[i] = o
    out_d[i] = d
    out_tmax[i] = tmax_hit
    mask[i] = 1


@wp.func
def onb_to_world(n: wp.vec3, x: float, y: float, z: float) -> wp.vec3:
    """Local (x, y, z) with z along unit n -> world (Duff et al. 2017 branchless basis)."""
    s = wp.where(n[2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (s + n[2])
    b = n[0] * n[1] * a
    t = wp.vec3(1.0 + s * n[0] * n[0] * a, s * b, -s * n[0])
    bt = wp.vec3(b, s + n[1] * n[1] * a, -n[1])
    return x * t + y * bt + z * n


@wp.kernel
def diffuse_kernel(
    verts: wp.array(dtype=wp.vec3),
    prim: wp.array(dtype=int),
    hu: wp.array(dtype=float),
    hv: wp.array(dtype=float),
    in_o: wp.array(dtype=wp.vec3),
    in_d: wp.array(dtype=wp.vec3),
    eps: float,
    seed: int,
    out_o: wp.array(dtype=wp.vec3),
    out_d: wp.array(dtype=wp.vec3),
    out_n: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    pr = prim[i]
    if pr < 0:
        out_o[i] = in_o[i]
        out_d[i] = in_d[i]
        out_n[i] = wp.vec3(0.0, 0.0, 0.0)
        mask[i] = 0
        return
    p, n = hit_frame(verts, pr, hu[i], hv[i], in_d[i])
    state = wp.rand_init(seed, i)
    # Malley: uniform on the disk lifted to the hemisphere = cosine-weighted
    disk = wp.sample_unit_disk(state)
    z = wp.sqrt(wp.max(0.0, 1.0 - disk[0] * disk[0] - disk[1] * disk[1]))
    z = wp.max(z, 1.0e-4)  # never exactly tangent to the surface
    out_o[i] = p + offset_eps(p, eps) * n
    out_d[i] = wp.normalize(onb_to_world(n, disk[0], disk[1], z))
    out_n[i] = n
    mask[i] = 1


@wp.kernel
def random_kernel(
    lo: wp.vec3,
    hi: wp.vec3,
    seed: int,
    out_o: wp.array(dtype=wp.vec3),
    out_d: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    state = wp.rand_init(seed, i)
    o = wp.vec3(wp.randf(state, lo[0], hi[0]), wp.randf(state, lo[1], hi[1]), wp.randf(state, lo[2], hi[2]))
    out_o[i] = o
    out_d[i] = wp.sample_unit_sphere_surface(state)


@wp.kernel
def hit_record_kernel(
    verts: wp.array(dtype=wp.vec3),
    mesh_ids: wp.array(dtype=int),
    prim: wp.array(dtype=int),
    u: wp.array(dtype=float),
    v: wp.array(dtype=float),
    d: wp.array(dtype=wp.vec3),
    face_forward: int,
    out_normal: wp.array(dtype=wp.vec3),
    out_point: wp.array(dtype=wp.vec3),
    out_geom: wp.array(dtype=int),
):
    """The optional fields of a hit record: unit geometric normal (winding order, or facing the ray),
    hit point from the barycentrics (on the triangle), mesh id. NaN / -1 where there is no triangle."""
    i = wp.tid()
    pr = prim[i]
    if pr < 0:
        out_normal[i] = wp.vec3(wp.nan, wp.nan, wp.nan)
        out_point[i] = wp.vec3(wp.nan, wp.nan, wp.nan)
        out_geom[i] = -1
        return
    p0 = verts[pr * 3]
    p1 = verts[pr * 3 + 1]
    p2 = verts[pr * 3 + 2]
    n = wp.cross(p1 - p0, p2 - p0)
    ln = wp.length(n)
    if ln > 0.0:
        n = n / ln
    if face_forward != 0 and wp.dot(n, d[i]) > 0.0:
        n = -n
    out_normal[i] = n
    # Warp's convention: u, v weight vertices 0 and 1
    out_point[i] = u[i] * p0 + v[i] * p1 + (1.0 - u[i] - v[i]) * p2
    out_geom[i] = mesh_ids[pr]
