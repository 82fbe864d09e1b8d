"""Shared device math: the ray record, the hit record, the ray-triangle tests, ray-box and
triangle-box tests. Every structure uses these, so each idea exists exactly once."""

from typing import Any

import warp as wp

# Below this magnitude a direction component is treated as +0: the reciprocal becomes +BIG_INV and
# every side/step decision derives from the sign of the reciprocal (never from the sign of -0.0).
TINY_DIR = wp.constant(1.0e-30)
BIG_INV = wp.constant(1.0e30)
INF = wp.constant(float("inf"))
# pbrt's 1 + 2*gamma(3): widening of slab t_far so that rounding never drops a box the ray touches.
SLAB_PAD = wp.constant(1.0 + 2.0 * 3.0 * 5.96e-8 / (1.0 - 3.0 * 5.96e-8))
# The triangle tests work on v - o rounded to float32 (and the watertight test shears it): they decide
# inside/outside for a triangle displaced by a few ulps of max(|o|, |v|). A box must be widened by that
# much so that a structure finds every hit its own triangle test finds: 8 ulps (2^-20) of the magnitude.
BOX_SLACK_REL = wp.constant(2.0**-20)


@wp.struct
class Ray:
    """A ray with everything the traversals and the watertight test precompute once per ray."""

    o: wp.vec3
    d: wp.vec3
    inv_d: wp.vec3  # reciprocal with |d| < TINY_DIR mapped to +BIG_INV (grid DDA: finite steps)
    inv_box: wp.vec3  # reciprocal with |d| < TINY_DIR mapped to +inf (slab test, see ray_box)
    o_lo: wp.vec3  # origin the slab test measures lower box faces from: o + slack (see ray_box)
    o_hi: wp.vec3  # ... and upper faces from: o - slack
    kx: int  # watertight test: permuted axes (kz = dominant axis of d)
    ky: int
    kz: int
    sx: float  # shear constants
    sy: float
    sz: float


@wp.struct
class Hit:
    """Result of one query. t = +inf and prim = -1 on a miss; u, v weight vertices 0 and 1 (as
    wp.mesh_query_ray: the hit point is u*v0 + v*v1 + (1-u-v)*v2);
    cost counts visited cells/nodes, tests the triangles tested (the trace kernel reports cost + tests
    as hits.cost, for the cost heatmap, and tests separately)."""

    t: float
    prim: int
    u: float
    v: float
    cost: int
    tests: int
    capped: int  # 1: a traversal loop reached its step cap, the result may be incomplete (never expected)


@wp.struct
class Triangles:
    """Triangle storage shared by all structures: 3 vec3 per triangle.
    fast == 0: (v0, v1, v2) for the watertight test; fast == 1: (v0, e1 = v1 - v0, e2 = v2 - v0)
    precomputed for Moller-Trumbore."""

    data: wp.array(dtype=wp.vec3)
    fast: int


@wp.func
def safe_inv(x: float):
    if wp.abs(x) < TINY_DIR:
        return BIG_INV
    return 1.0 / x


@wp.func
def slab_inv(x: float):
    if wp.abs(x) < TINY_DIR:
        return INF
    return 1.0 / x


@wp.func
def direction_scale(d: wp.vec3) -> float:
    """Power of two s with max |d * s| in [1, 2) (1 for a zero or non-finite d). Scaling d by s, the
    interval by 1/s and t back by s is exact in every operation of every query (no rounding changes),
    and it keeps directions like (0, 0, 1e-30) away from the TINY_DIR cut-off."""
    m = wp.max(wp.max(wp.abs(d[0]), wp.abs(d[1])), wp.abs(d[2]))
    if not (m > 0.0 and m < INF):
        return 1.0
    s = float(1.0)
    if m >= 1.0 and m < 2.0:  # the common case: unit-length directions
        return s
    # coarse steps of 2^16 then single steps: a few dozen iterations at most for float32
    while m * s >= 131072.0:
        s = s * (1.0 / 65536.0)
    while m * s >= 2.0:
        s = s * 0.5
    while m * s < 1.0 / 65536.0 and s < 1.0e30:  # s stays finite for subnormal directions
        s = s * 65536.0
    while m * s < 1.0 and s < 1.0e30:
        s = s * 2.0
    return s


@wp.func
def dominant_axis(d: Any) -> int:
    """The axis of the largest |d| component, ties to the lower axis: the watertight test's kz
    (make_ray), ray classification's and the light buffer's cube face (d: vec3 or vec3d)."""
    ax = wp.abs(d[0])
    ay = wp.abs(d[1])
    az = wp.abs(d[2])
    k = int(0)
    if ay > ax and ay >= az:
        k = 1
    elif az > ax and az > ay:
        k = 2
    return k


@wp.func
def make_ray(o: wp.vec3, d: wp.vec3) -> Ray:
    r = Ray()
    r.o = o
    r.d = d
    r.inv_d = wp.vec3(safe_inv(d[0]), safe_inv(d[1]), safe_inv(d[2]))
    r.inv_box = wp.vec3(slab_inv(d[0]), slab_inv(d[1]), slab_inv(d[2]))
    r = with_box_slack(r, 0.0)
    kz = dominant_axis(d)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    if d[kz] < 0.0:
        tmp = kx
        kx = ky
        ky = tmp
    r.kx = kx
    r.ky = ky
    r.kz = kz
    dz = d[kz]
    if dz == 0.0:
        # zero or NaN direction: every test must miss; NaN shear guarantees it
        dz = wp.nan
    r.sx = d[kx] / dz
    r.sy = d[ky] / dz
    r.sz = 1.0 / dz
    return r


@wp.func
def with_box_slack(ray: Ray, scene_abs_max: float) -> Ray:
    """The ray with its slab-test origins moved by the triangle tests' position error for origins of
    magnitude |o| and geometry of magnitude scene_abs_max (structures pass their root box's)."""
    r = ray
    m = wp.max(wp.max(wp.abs(ray.o[0]), wp.abs(ray.o[1])), wp.abs(ray.o[2]))
    e = (m + scene_abs_max) * BOX_SLACK_REL
    r.o_lo = ray.o + wp.vec3(e, e, e)
    r.o_hi = ray.o - wp.vec3(e, e, e)
    return r


@wp.func
def box_abs_max(lo: wp.vec3, hi: wp.vec3) -> float:
    a = wp.max(wp.max(wp.abs(lo[0]), wp.abs(lo[1])), wp.abs(lo[2]))
    b = wp.max(wp.max(wp.abs(hi[0]), wp.abs(hi[1])), wp.abs(hi[2]))
    return wp.max(a, b)


@wp.func
def ray_valid(ray: Ray) -> bool:
    """False for NaN/inf components or a zero direction: such rays are a defined miss."""
    for k in range(3):
        if not (wp.abs(ray.o[k]) < INF and wp.abs(ray.d[k]) < INF):
            return False
    return wp.abs(ray.d[0]) + wp.abs(ray.d[1]) + wp.abs(ray.d[2]) > 0.0


@wp.func
def ray_flag(o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> int:
    """0 for a valid ray; else the first problem: 1 origin NaN/inf, 2 direction NaN/inf, 3 zero
    direction, 4 NaN interval, 5 tmin > tmax, 6 tmin < 0 (messages in accel.RAY_FLAG_MESSAGES)."""
    # fast path: a NaN or inf component makes the sum non-finite (a finite sum that overflows only
    # sends the ray to the exact checks below, which then pass it)
    x = o[0] + o[1] + o[2] + d[0] + d[1] + d[2]
    if wp.abs(x) < INF and (d[0] != 0.0 or d[1] != 0.0 or d[2] != 0.0) and tmin <= tmax and tmin >= 0.0:
        return 0
    for k in range(3):
        if not (wp.abs(o[k]) < INF):
            return 1
    for k in range(3):
        if not (wp.abs(d[k]) < INF):
            return 2
    if not (wp.abs(d[0]) + wp.abs(d[1]) + wp.abs(d[2]) > 0.0):
        return 3
    if tmin != tmin or tmax != tmax:
        return 4
    if tmin > tmax:
        return 5
    if tmin < 0.0:
        return 6
    return 0


@wp.struct
class RayBatch:
    """The rays of one batch launch: origins, directions and their [tmin, tmax), per ray (tmins,
    tmaxs) or, where that array is empty, one scalar for all (tmin_s, tmax_s: no n-sized interval
    arrays made for the common scalar call). Built by accel.ray_batch."""

    origins: wp.array(dtype=wp.vec3)
    directions: wp.array(dtype=wp.vec3)
    tmins: wp.array(dtype=float)
    tmaxs: wp.array(dtype=float)
    tmin_s: float
    tmax_s: float


@wp.struct
class HitArrays:
    """Per-ray results of a batch launch (the Hits fields; cost = visits + tests). instance is written
    only by the instanced trace kernel. Built by accel.hit_arrays."""

    t: wp.array(dtype=float)
    prim: wp.array(dtype=int)
    instance: wp.array(dtype=int)
    u: wp.array(dtype=float)
    v: wp.array(dtype=float)
    cost: wp.array(dtype=int)
    tests: wp.array(dtype=int)


@wp.func
def ray_interval(rays: RayBatch, i: int) -> wp.vec2:
    """Ray i's [tmin, tmax)."""
    t0 = rays.tmin_s
    t1 = rays.tmax_s
    if rays.tmins.shape[0] > 0:
        t0 = rays.tmins[i]
    if rays.tmaxs.shape[0] > 0:
        t1 = rays.tmaxs[i]
    return wp.vec2(t0, t1)


@wp.func
def store_hit(out: HitArrays, i: int, t: float, prim: int, u: float, v: float, visits: int, tests: int):
    """Ray i's result (t in the caller's units: the traversal's t times the direction's rescale)."""
    out.t[i] = t
    out.prim[i] = prim
    out.u[i] = u
    out.v[i] = v
    out.cost[i] = visits + tests
    out.tests[i] = tests


@wp.func
def record_bad_ray(o: wp.vec3, d: wp.vec3, tmin: float, tmax: float, i: int, bad: wp.array(dtype=int)):
    """Validation inside the trace kernels: bad[0] counts invalid rays, bad[1] keeps the first one's
    index, bad[2] its ray_flag code (filled in afterwards by bad_ray_code); bad[3] counts rays whose
    traversal reached a step cap (Hit.capped)."""
    if ray_flag(o, d, tmin, tmax) != 0:
        wp.atomic_add(bad, 0, 1)
        wp.atomic_min(bad, 1, i)


@wp.kernel
def bad_ray_code(rays: RayBatch, bad: wp.array(dtype=int)):
    i = bad[1]
    t = ray_interval(rays, i)
    bad[2] = ray_flag(rays.origins[i], rays.directions[i], t[0], t[1])


@wp.func
def empty_hit() -> Hit:
    h = Hit()
    h.t = INF
    h.prim = -1
    h.u = 0.0
    h.v = 0.0
    h.cost = 0
    h.tests = 0
    h.capped = 0
    return h


@wp.func
def plane_distance_f64(ray: Ray, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3) -> float:
    """Ray parameter of the triangle's plane, in float64 (NaN when parallel)."""
    ax = wp.float64(v1[0]) - wp.float64(v0[0])
    ay = wp.float64(v1[1]) - wp.float64(v0[1])
    az = wp.float64(v1[2]) - wp.float64(v0[2])
    bx = wp.float64(v2[0]) - wp.float64(v0[0])
    by = wp.float64(v2[1]) - wp.float64(v0[1])
    bz = wp.float64(v2[2]) - wp.float64(v0[2])
    nx = ay * bz - az * by
    ny = az * bx - ax * bz
    nz = ax * by - ay * bx
    px = wp.float64(v0[0]) - wp.float64(ray.o[0])
    py = wp.float64(v0[1]) - wp.float64(ray.o[1])
    pz = wp.float64(v0[2]) - wp.float64(ray.o[2])
    num = nx * px + ny * py + nz * pz
    den = nx * wp.float64(ray.d[0]) + ny * wp.float64(ray.d[1]) + nz * wp.float64(ray.d[2])
    if den == wp.float64(0.0):
        return wp.nan
    return float(num / den)


@wp.func
def watertight_edges(ray: Ray, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3) -> wp.vec3:
    """The watertight test's three edge functions (U, V, W) of a triangle in the ray's sheared frame
    (Woop, Benthin, Wald 2013): the inside decision of every query that must not leak."""
    a = v0 - ray.o
    b = v1 - ray.o
    c = v2 - ray.o
    az_ = a[ray.kz]
    bz_ = b[ray.kz]
    cz_ = c[ray.kz]
    ax = a[ray.kx] - ray.sx * az_
    ay = a[ray.ky] - ray.sy * az_
    bx = b[ray.kx] - ray.sx * bz_
    by = b[ray.ky] - ray.sy * bz_
    cx = c[ray.kx] - ray.sx * cz_
    cy = c[ray.ky] - ray.sy * cz_
    # The three 2x2 determinants in float64: products of float32 values are exact there, so each
    # determinant is rounded once whether or not the compiler contracts it into an FMA. A shared edge
    # therefore gets exactly opposite values in its two triangles under any module options (a user
    # kernel calling our queries compiles with Warp's default fuse_fp=True) and no ray leaks.
    cxd = wp.float64(cx)
    cyd = wp.float64(cy)
    bxd = wp.float64(bx)
    byd = wp.float64(by)
    axd = wp.float64(ax)
    ayd = wp.float64(ay)
    return wp.vec3(float(cxd * byd - cyd * bxd), float(axd * cyd - ayd * cxd), float(bxd * ayd - byd * axd))


@wp.func
def intersect_watertight(ray: Ray, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, tmin: float, tmax: float):
    """Woop, Benthin, Wald 2013. Returns (t, u, v); t = +inf on a miss; a hit needs tmin <= t < tmax.
    The edge functions are exact-rounded float64 determinants, so shared edges never leak."""
    e = watertight_edges(ray, v0, v1, v2)
    uu = e[0]
    vv = e[1]
    ww = e[2]
    miss = wp.vec3(INF, 0.0, 0.0)
    if (uu < 0.0 or vv < 0.0 or ww < 0.0) and (uu > 0.0 or vv > 0.0 or ww > 0.0):
        return miss
    det = uu + vv + ww
    if not (det != 0.0):  # also rejects NaN
        return miss
    # The inside decision above is watertight; the sheared t = sum(U*z)/det is not accurate for thin
    # triangles (barycentric error x depth range), so t comes from the plane equation in float64.
    tt = plane_distance_f64(ray, v0, v1, v2)
    if not (tt >= tmin and tt < tmax):
        return miss
    return wp.vec3(tt, uu / det, vv / det)  # Warp's convention: u, v weight vertices 0 and 1


@wp.func
def intersect_fast(ray: Ray, v0: wp.vec3, e1: wp.vec3, e2: wp.vec3, tmin: float, tmax: float):
    """Moller-Trumbore on precomputed edges: faster, but may leak through shared edges."""
    miss = wp.vec3(INF, 0.0, 0.0)
    p = wp.cross(ray.d, e2)
    det = wp.dot(e1, p)
    if not (wp.abs(det) > 1.0e-30):
        return miss
    inv = 1.0 / det
    s = ray.o - v0
    u = wp.dot(s, p) * inv
    if u < 0.0 or u > 1.0:
        return miss
    q = wp.cross(s, e1)
    v = wp.dot(ray.d, q) * inv
    if v < 0.0 or u + v > 1.0:
        return miss
    tt = wp.dot(e2, q) * inv
    if not (tt >= tmin and tt < tmax):
        return miss
    return wp.vec3(tt, 1.0 - u - v, u)  # Warp's convention: weights of vertices 0 and 1


@wp.func
def intersect_triangle(tris: Triangles, ray: Ray, prim: int, tmin: float, tmax: float):
    """The one ray-triangle entry point: (t, u, v), t = +inf on a miss."""
    base = prim * 3
    p0 = tris.data[base]
    p1 = tris.data[base + 1]
    p2 = tris.data[base + 2]
    if tris.fast != 0:
        return intersect_fast(ray, p0, p1, p2, tmin, tmax)
    return intersect_watertight(ray, p0, p1, p2, tmin, tmax)


@wp.func
def tri_vertices64(tris: Triangles, j: int):
    """Slot j's vertices in float64; the fast layout's (v0, e1, e2) decoded (exact sums in float64)."""
    a = wp.vec3d(tris.data[3 * j])
    b = wp.vec3d(tris.data[3 * j + 1])
    c = wp.vec3d(tris.data[3 * j + 2])
    if tris.fast != 0:
        b = a + b
        c = a + c
    return a, b, c


@wp.func
def test_prim(tris: Triangles, ray: Ray, prim: int, tmin: float, best: Hit) -> Hit:
    """Tests one primitive on [tmin, best.t) and returns the updated best hit (tests += 1)."""
    r = intersect_triangle(tris, ray, prim, tmin, best.t)
    out = best
    out.tests = best.tests + 1
    if r[0] < best.t:
        out.t = r[0]
        out.u = r[1]
        out.v = r[2]
        out.prim = prim
    return out


@wp.func
def clip_slab(t: wp.vec2, ta: float, tb: float) -> wp.vec2:
    """The interval t cut by one slab, entered and left at ta and tb (either order), t_far padded by
    SLAB_PAD; a NaN (0 * inf) is ignored by the compares. ray_box's step per axis (and that of the
    BVH's 14-DOP and OBB slabs)."""
    if ta > tb:
        tmp = ta
        ta = tb
        tb = tmp
    tb = tb * SLAB_PAD
    t0 = t[0]
    t1 = t[1]
    if ta > t0:
        t0 = ta
    if tb < t1:
        t1 = tb
    return wp.vec2(t0, t1)


@wp.func
def ray_box(ray: Ray, bmin: wp.vec3, bmax: wp.vec3, tmin: float, tmax: float):
    """Slab test; returns (t0, t1) clipped to [tmin, tmax * SLAB_PAD], empty (t0 > t1) when missed.
    Precondition: ray_valid(ray) and 0 <= tmin <= tmax. Conservative in three ways:
    - the box is widened by the triangle tests' own position error (o_lo / o_hi, see with_box_slack),
      whichever the sign of the direction (lower faces measured from o + e, upper from o - e);
    - t_far is widened by SLAB_PAD (pbrt), and so is tmax: the rounded t_near of a flat box can exceed
      a tmax just above the hit (tmax = nextafter(t_hit));
    - a zero direction component has inv_box = +inf: inside the (widened) slab the products are
      -inf / +inf, outside both are +inf of one sign; an origin on a face of a zero-width box gives
      0 * inf = NaN, which the compares ignore. With a finite 1e30, (bmax - o) * 1e30 = 0 clipped
      t_far to 0 for origins on the upper face."""
    t = wp.vec2(tmin, tmax * SLAB_PAD)
    for k in range(3):
        t = clip_slab(t, (bmin[k] - ray.o_lo[k]) * ray.inv_box[k], (bmax[k] - ray.o_hi[k]) * ray.inv_box[k])
    if not (t[0] <= t[1]):  # a miss, or a NaN interval: one canonical empty result
        return wp.vec2(INF, -INF)
    return t


@wp.func
def triangle_box_overlap(v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, bmin: wp.vec3, bmax: wp.vec3) -> bool:
    """Akenine-Moller separating-axis test, conservative: the box is inflated by a relative slack
    (a missing reference is a hole, an extra one only costs a test). Touching counts as overlap."""
    c = (bmin + bmax) * 0.5
    hh = (bmax - bmin) * 0.5
    scale = wp.max(wp.max(wp.abs(c[0]), wp.abs(c[1])), wp.abs(c[2])) + wp.max(wp.max(hh[0], hh[1]), hh[2])
    slack = scale * 1.0e-6
    h = hh + wp.vec3(slack, slack, slack)
    a = v0 - c
    b = v1 - c
    d = v2 - c
    # box axes
    for k in range(3):
        lo = wp.min(wp.min(a[k], b[k]), d[k])
        hi = wp.max(wp.max(a[k], b[k]), d[k])
        if lo > h[k] or hi < -h[k]:
            return False
    e0 = b - a
    e1 = d - b
    e2 = a - d
    # plane of the triangle
    n = wp.cross(e0, e1)
    rad = h[0] * wp.abs(n[0]) + h[1] * wp.abs(n[1]) + h[2] * wp.abs(n[2])
    dist = wp.dot(n, a)
    if wp.abs(dist) > rad * (1.0 + 1.0e-6) + 1.0e-30:
        return False
    # nine edge x axis tests
    for i in range(3):
        e = e0
        if i == 1:
            e = e1
        if i == 2:
            e = e2
        for k in range(3):
            axis = wp.vec3(0.0, 0.0, 0.0)
            axis[k] = 1.0
            ax = wp.cross(axis, e)
            pa = wp.dot(ax, a)
            pb = wp.dot(ax, b)
            pd = wp.dot(ax, d)
            lo = wp.min(wp.min(pa, pb), pd)
            hi = wp.max(wp.max(pa, pb), pd)
            r = h[0] * wp.abs(ax[0]) + h[1] * wp.abs(ax[1]) + h[2] * wp.abs(ax[2])
            r = r * (1.0 + 1.0e-6) + 1.0e-30
            if lo > r or hi < -r:
                return False
    return True


@wp.func
def grid_plane(origin: float, cell_size: float, i: int) -> float:
    """World coordinate of plane i of a regular grid axis. Every cell bound of every grid, in build
    and traversal, comes from here, so neighbouring cells share their plane bit for bit."""
    return origin + float(i) * cell_size


@wp.func
def grid_box(origin: wp.vec3, cell_size: wp.vec3, lo: wp.vec3i, hi: wp.vec3i):
    """World box (min corner, max corner) of the integer cell range [lo, hi) of a grid."""
    bmin = wp.vec3(grid_plane(origin[0], cell_size[0], lo[0]), grid_plane(origin[1], cell_size[1], lo[1]),
                   grid_plane(origin[2], cell_size[2], lo[2]))
    bmax = wp.vec3(grid_plane(origin[0], cell_size[0], hi[0]), grid_plane(origin[1], cell_size[1], hi[1]),
                   grid_plane(origin[2], cell_size[2], hi[2]))
    return bmin, bmax


@wp.func
def triangle_vertex(verts: wp.array(dtype=wp.vec3), prim: int, k: int) -> wp.vec3:
    """Vertex k of triangle prim in the scene's flat per-triangle layout (3 vec3 per triangle)."""
    return verts[prim * 3 + k]


def ray_queries(traverse, handle_type):
    """The four in-kernel queries of a structure whose traversal is ``traverse(h, ray, tmin, tmax,
    any_hit) -> Hit``: (closest_hit, any_hit, closest_prescaled, any_prescaled), each
    ``(h: handle_type, o, d, tmin, tmax) -> Hit``. closest_hit/any_hit take any direction length: d is
    scaled by an exact power of two first (direction_scale: max |d| in [1, 2)), the interval by its
    inverse and t back, exactly, so a user kernel's unscaled direction gives the result accel.trace
    gives and a direction like (0, 0, 1e-30) is not mistaken for a zero one. The prescaled pair is for
    directions the library's trace kernel has scaled already."""

    @wp.func
    def scaled(h: handle_type, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float, any_hit: int) -> Hit:
        s = direction_scale(d)
        r = traverse(h, make_ray(o, d * s), tmin / s, tmax / s, any_hit)
        r.t = r.t * s
        return r

    @wp.func
    def closest_hit(h: handle_type, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
        return scaled(h, o, d, tmin, tmax, 0)

    @wp.func
    def any_hit(h: handle_type, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
        return scaled(h, o, d, tmin, tmax, 1)

    @wp.func
    def closest_prescaled(h: handle_type, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
        return traverse(h, make_ray(o, d), tmin, tmax, 0)

    @wp.func
    def any_prescaled(h: handle_type, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
        return traverse(h, make_ray(o, d), tmin, tmax, 1)

    return closest_hit, any_hit, closest_prescaled, any_prescaled
