"""Light buffer (Haines & Greenberg 1986): for one point light L, a direction cube around L (6 faces
of R x R cells) with, per cell, the BVH leaf slots of every triangle that may occlude a point seen
from L through that cell; shadow (any-hit) queries test the cell's list instead of walking a tree,
and fall back to the BVH's own any-hit traversal when the light buffer cannot answer.

Directions: face f = 2 k + (w_k < 0) of direction w = x - L holds the directions whose largest
|component| is axis k; on it (u, v) = (w_i, w_j) / |w_k| with i = (k + 1) % 3, j = (k + 2) % 3, both
in [-1, 1]; cell (a, b) covers u in [-1 + 2a/R, -1 + 2(a+1)/R] (v likewise); its *cone* is the set of
points x whose direction lies in the closed cell. Key of cell (f, a, b): (f R + a) R + b; key 6 R^2
is the near list (triangles within the near radius of L), which every query tests too.

Why a query that uses the lists is exact (the build is conservative, float64 throughout):
- The triangle tests decide hits for a triangle displaced by at most e per coordinate (the BVH's own
  model: its boxes are widened by the same e, geometry.with_box_slack); the build uses
  e = (o_bound + abs_max) 2^-20 and the query falls back for origins beyond o_bound. A reported hit
  at t (float32) lies on the ray at t_plane within 2^-20 relative of t, at a point q within e of
  the triangle T.
- Build: per face, T is clipped (Sutherland-Hodgman) against the face's cone widened by m, the
  angular effect of e at T's distance (|u(p) - u(q)| <= 2 e / p_k for |p - q| <= e, p_k >= dist / sqrt(3) -
  2 e); the clipped polygon's (u, v) rectangle, grown by m, gives the cells. So every q within e
  of T whose direction falls in a cell has T in that cell's list, including triangles that straddle
  faces, that lie partly behind the light or cover a whole face. A triangle whose box comes within
  the near radius (+ 4 e) of L goes to the near list instead (its directions are unbounded).
- Query: the segment [tmin (1 - 2^-20), tmax (1 + 2^-20)] of the ray, minus its part inside the
  near ball (there only near-list triangles can be hit), is one or two segments; when all their end
  points lie inside one cell (by a margin that covers float64 rounding), the segments lie in that
  cell's cone (it is convex), so the cell list plus the near list hold every triangle the ray's test
  can report. Otherwise (the segment crosses a cell border, ends at the light's position, tmax is
  infinite, the origin is too large, or the lists are not finished within max_list triangle tests)
  the query is the BVH's any-hit traversal (traverse_wide4).
- Lists hold larger footprints (more cells) first; a triangle whose lower-bound distance from L
  (near_dist) exceeds the segment's largest distance cannot meet it and is skipped untested.
- The assumption behind e is the BVH's (its boxes rely on it alike): a test's decision errors act
  like moving the triangle by at most e, and the reported t is the float32 rounding of the exact
  plane distance. For rays grazing a triangle's plane the point at t and the point within e of T
  may lie apart along the ray; no proof covers that case, the tests (brute force, every ray) do."""

import warp as wp

from .bvh import BvhHandle, bvh_closest_hit, bvh_ray, finish, traverse_wide4
from .geometry import (INF, Hit, Ray, RayBatch, dominant_axis, empty_hit, ray_interval, ray_valid, test_prim,
                       tri_vertices64)

wp.set_module_options({"enable_backward": False, "fuse_fp": False})

Poly8 = wp.types.matrix(shape=(8, 3), dtype=wp.float64)
# rounding margin of the query's cell decision, in (u, v) units (float64 errors are ~1e-13 there)
CELL_MARGIN = wp.constant(wp.float64(1.0e-9))
# rounding margin of the build's rectangles, in (u, v) units (covers the clipping's float64 error)
RECT_MARGIN = wp.constant(wp.float64(1.0e-6))
SEGMENT_PAD = wp.constant(wp.float64(2.0**-20))  # relative widening of [tmin, tmax]: float32 t vs exact t_plane


@wp.struct
class LightBufferHandle:
    bvh: BvhHandle  # the triangles (leaf slot order) and the fallback traversal
    light: wp.vec3d
    res: int  # R
    cell_start: wp.array(dtype=int)  # 6 R^2 + 2: key c's slots are slots[cell_start[c]:cell_start[c + 1]]
    slots: wp.array(dtype=int)  # BVH leaf slots (h.bvh.tris order), each list larger footprints first
    near_dist: wp.array(dtype=float)  # per slot: a lower bound of the distance from the light to T (+- e)
    near_radius: wp.float64
    o_bound: float  # largest |origin coordinate| for which e holds
    max_list: int  # triangles a query tests from the lists at most; then it walks the BVH


@wp.func
def face_frame(w: wp.vec3d, face: int) -> wp.vec3d:
    """(w_i, w_j, s w_k): direction w in the local frame of a cube face (z along the face normal)."""
    k = face // 2
    s = wp.float64(1.0)
    if face % 2 == 1:
        s = wp.float64(-1.0)
    return wp.vec3d(w[(k + 1) % 3], w[(k + 2) % 3], s * w[k])


@wp.func
def clip_value(q: wp.vec3d, plane: int, g: wp.float64) -> wp.float64:
    """>= 0 inside plane `plane` of the widened face cone g z >= +-x, g z >= +-y."""
    c = q[0]
    if plane >= 2:
        c = q[1]
    if plane % 2 == 1:
        c = -c
    return g * q[2] - c


@wp.func
def cell_range(lo: wp.float64, hi: wp.float64, res: int) -> wp.vec2i:
    """Cells [a0, a1] of one face axis that the closed interval [lo, hi] of u touches (clamped)."""
    half = wp.float64(0.5) * wp.float64(res)
    a0 = int(wp.floor((lo + wp.float64(1.0)) * half))
    a1 = int(wp.floor((hi + wp.float64(1.0)) * half))
    return wp.vec2i(wp.clamp(a0, 0, res - 1), wp.clamp(a1, 0, res - 1))


@wp.func
def face_rect(p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d, face: int, res: int, m: wp.float64) -> wp.vec4i:
    """Cells (a0, a1, b0, b1) of face `face` that triangle (p0, p1, p2) (relative to the light) may
    cover, its directional footprint grown by m; a0 > a1 when none."""
    poly = Poly8()
    poly[0] = face_frame(p0, face)
    poly[1] = face_frame(p1, face)
    poly[2] = face_frame(p2, face)
    cnt = int(3)
    g = wp.float64(1.0) + m
    for plane in range(4):
        out = Poly8()
        oc = int(0)
        for e in range(cnt):
            qa = poly[e]
            qb = poly[(e + 1) % cnt]
            da = clip_value(qa, plane, g)
            db = clip_value(qb, plane, g)
            if da >= wp.float64(0.0):
                out[oc] = qa
                oc += 1
            if (da >= wp.float64(0.0)) != (db >= wp.float64(0.0)):
                out[oc] = qa + (qb - qa) * (da / (da - db))
                oc += 1
        poly = out
        cnt = oc
        if cnt == 0:
            return wp.vec4i(1, 0, 1, 0)
    one = wp.float64(1.0)
    ulo = one
    uhi = -one
    vlo = one
    vhi = -one
    for e in range(cnt):
        q = poly[e]
        if q[2] > wp.float64(0.0):
            ulo = wp.min(ulo, q[0] / q[2])
            uhi = wp.max(uhi, q[0] / q[2])
            vlo = wp.min(vlo, q[1] / q[2])
            vhi = wp.max(vhi, q[1] / q[2])
        else:  # at the apex (cannot happen beyond the near radius): the whole face
            ulo = -one
            uhi = one
            vlo = -one
            vhi = one
    pad = m + RECT_MARGIN
    ca = cell_range(ulo - pad, uhi + pad, res)
    cb = cell_range(vlo - pad, vhi + pad, res)
    return wp.vec4i(ca[0], ca[1], cb[0], cb[1])


@wp.func
def box_distance(p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d) -> wp.float64:
    """Distance from the origin (the light) to the triangle's bounding box: a lower bound of its distance."""
    s = wp.float64(0.0)
    for k in range(3):
        lo = wp.min(wp.min(p0[k], p1[k]), p2[k])
        hi = wp.max(wp.max(p0[k], p1[k]), p2[k])
        g = wp.max(wp.max(lo, -hi), wp.float64(0.0))
        s = s + g * g
    return wp.sqrt(s)


@wp.func
def tri_margin(lb: LightBufferHandle, j: int, e: wp.float64):
    """(vertices relative to the light, m): m < 0 puts the triangle in the near list."""
    p0, p1, p2 = tri_vertices64(lb.bvh.tris, j)
    p0 = p0 - lb.light
    p1 = p1 - lb.light
    p2 = p2 - lb.light
    dist = box_distance(p0, p1, p2)
    m = wp.float64(-1.0)
    if dist > lb.near_radius * wp.float64(1.000001) + wp.float64(4.0) * e:
        m = wp.float64(2.0) * e / (dist / wp.sqrt(wp.float64(3.0)) - wp.float64(3.0) * e)
    return p0, p1, p2, m


@wp.kernel
def slot_distances(lb: LightBufferHandle, e: wp.float64, near_dist: wp.array(dtype=float)):
    """Per slot: its box distance from the light less 2 e (every point within e of T is farther),
    rounded down to float32."""
    j = wp.tid()
    p0, p1, p2 = tri_vertices64(lb.bvh.tris, j)
    dist = box_distance(p0 - lb.light, p1 - lb.light, p2 - lb.light) - wp.float64(2.0) * e
    near_dist[j] = float(wp.max(dist, wp.float64(0.0)) * wp.float64(0.999999))


@wp.kernel
def count_cells(lb: LightBufferHandle, e: wp.float64, counts: wp.array(dtype=int), total: wp.array(dtype=wp.int64),
                keys: wp.array(dtype=float), vals: wp.array(dtype=int)):
    """counts[j]: the cell references of slot j; sort keys -count (lists: larger footprints first)."""
    j = wp.tid()
    p0, p1, p2, m = tri_margin(lb, j, e)
    c = int(1)  # the near list
    if m >= wp.float64(0.0):
        c = 0
        for f in range(6):
            r = face_rect(p0, p1, p2, f, lb.res, m)
            if r[0] <= r[1] and r[2] <= r[3]:
                c += (r[1] - r[0] + 1) * (r[3] - r[2] + 1)
    counts[j] = c
    keys[j] = -float(c)
    vals[j] = j
    wp.atomic_add(total, 0, wp.int64(c))


@wp.kernel
def gather_counts(order: wp.array(dtype=int), counts: wp.array(dtype=int), ranked: wp.array(dtype=int)):
    r = wp.tid()
    ranked[r] = counts[order[r]]


@wp.kernel
def emit_cells(lb: LightBufferHandle, e: wp.float64, order: wp.array(dtype=int), offsets: wp.array(dtype=int),
               keys: wp.array(dtype=int), vals: wp.array(dtype=int)):
    """(cell key, slot) of every reference, slots by footprint descending (order; the stable sort by
    key keeps it)."""
    rank = wp.tid()
    j = order[rank]
    p0, p1, p2, m = tri_margin(lb, j, e)
    w = offsets[rank]
    rr = lb.res * lb.res
    if m < wp.float64(0.0):
        keys[w] = 6 * rr
        vals[w] = j
        return
    for f in range(6):
        r = face_rect(p0, p1, p2, f, lb.res, m)
        if r[0] <= r[1] and r[2] <= r[3]:
            for a in range(r[0], r[1] + 1):
                for b in range(r[2], r[3] + 1):
                    keys[w] = f * rr + a * lb.res + b
                    vals[w] = j
                    w += 1


@wp.kernel
def cell_starts(keys: wp.array(dtype=int), total: int, starts: wp.array(dtype=int)):
    """starts[c] = first index of the sorted keys with key >= c (a lower bound search)."""
    c = wp.tid()
    lo = int(0)
    hi = total
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < c:
            lo = mid + 1
        else:
            hi = mid
    starts[c] = lo


@wp.func
def direction_cell(w: wp.vec3d, res: int) -> int:
    """Key of the cell whose closed cone holds direction w (float64) by more than CELL_MARGIN; -1
    near a cell or face border (or for w = 0)."""
    k = dominant_axis(w)
    face = 2 * k
    if w[k] < wp.float64(0.0):
        face += 1
    q = face_frame(w, face)
    if not (q[2] > wp.float64(0.0)):
        return -1
    half = wp.float64(0.5) * wp.float64(res)
    key = face
    for c in range(2):
        x = q[c] / q[2]
        if not (wp.abs(x) < wp.float64(1.0) - CELL_MARGIN):
            return -1
        fx = (x + wp.float64(1.0)) * half
        a = wp.floor(fx)
        if fx - a < CELL_MARGIN * half or a + wp.float64(1.0) - fx < CELL_MARGIN * half:
            return -1
        key = key * res + int(a)
    return key


@wp.func
def piece_cell(lb: LightBufferHandle, o: wp.vec3d, d: wp.vec3d, ta: wp.float64, tb: wp.float64, cell: int) -> int:
    """The cell both end points of the piece [ta, tb] lie in (cell: the one found so far, -2 none
    yet); -1 when they differ; cell unchanged for an empty piece."""
    if not (ta <= tb):
        return cell
    ca = direction_cell(o + ta * d - lb.light, lb.res)
    cb = direction_cell(o + tb * d - lb.light, lb.res)
    if ca < 0 or ca != cb or (cell != -2 and cell != ca):
        return -1
    return ca


@wp.func
def segment_cell(lb: LightBufferHandle, o3: wp.vec3, d3: wp.vec3, tmin: float, tmax: float):
    """(key, far): key of the one cell whose cone holds the ray's padded segment outside the near
    ball, 6 R^2 when all of it is inside the ball (only the near list), -1 when the light buffer
    cannot answer; far: the segment's largest distance from the light (its end points', rounded up)."""
    m = wp.max(wp.max(wp.abs(o3[0]), wp.abs(o3[1])), wp.abs(o3[2]))
    if not (m <= lb.o_bound and tmax < INF):
        return -1, INF
    o = wp.vec3d(o3)
    d = wp.vec3d(d3)
    t0 = wp.float64(tmin) * (wp.float64(1.0) - SEGMENT_PAD)
    t1 = wp.float64(tmax) * (wp.float64(1.0) + SEGMENT_PAD)
    far = float(wp.max(wp.length(o + t0 * d - lb.light), wp.length(o + t1 * d - lb.light)) * wp.float64(1.000001))
    # the near ball |o + t d - L| < near_radius: roots of a t^2 + 2 b t + c (stable form)
    f = o - lb.light
    a = wp.dot(d, d)
    b = wp.dot(f, d)
    c = wp.dot(f, f) - lb.near_radius * lb.near_radius
    disc = b * b - a * c
    cell = int(-2)
    if disc > wp.float64(0.0):
        sq = wp.sqrt(disc)
        qq = -(b + wp.where(b >= wp.float64(0.0), sq, -sq))
        r0 = qq / a
        r1 = c / qq
        lo = wp.min(r0, r1)
        hi = wp.max(r0, r1)
        cell = piece_cell(lb, o, d, t0, wp.min(t1, lo), cell)
        if cell == -1:
            return -1, far
        cell = piece_cell(lb, o, d, wp.max(t0, hi), t1, cell)
    else:
        cell = piece_cell(lb, o, d, t0, t1, cell)
    if cell == -2:
        return 6 * lb.res * lb.res, far
    return cell, far


@wp.func
def scan_list(lb: LightBufferHandle, ray: Ray, key: int, tmin: float, far: float, budget: int, best: Hit):
    """Tests list `key` in its order (larger footprints first) until a hit or `budget` tests,
    skipping triangles whose near_dist exceeds far (they lie beyond the segment); (hit so far,
    budget left, -1 when the budget ran out with triangles left)."""
    out = best
    left = budget
    for s in range(lb.cell_start[key], lb.cell_start[key + 1]):
        j = lb.slots[s]
        if lb.near_dist[j] <= far:
            if left == 0:
                return out, -1
            left -= 1
            out = test_prim(lb.bvh.tris, ray, j, tmin, out)
            if out.prim >= 0:
                return out, left
    return out, left


@wp.func
def light_buffer_any_hit(lb: LightBufferHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    """Any hit in [tmin, tmax): the cell list and the near list where the segment lies in one cell
    (cost 1: the cell lookup; at most max_list triangle tests), else, or when those tests did not
    finish the lists, the BVH's any-hit traversal (cost 1 + its node visits)."""
    ray = bvh_ray(lb.bvh, o, d)
    if not (ray_valid(ray) and tmin <= tmax):
        return empty_hit()
    key, far = segment_cell(lb, o, d, tmin, tmax)
    if key < 0:
        return traverse_wide4(lb.bvh, ray, tmin, tmax, 1)
    near = 6 * lb.res * lb.res
    best = empty_hit()
    best.t = tmax
    best.cost = 1
    left = lb.max_list
    if key < near:
        best, left = scan_list(lb, ray, key, tmin, far, left, best)
    if best.prim < 0 and left >= 0:
        best, left = scan_list(lb, ray, near, tmin, far, left, best)
    if best.prim < 0 and left < 0:
        out = traverse_wide4(lb.bvh, ray, tmin, tmax, 1)
        out.cost += 1
        out.tests += best.tests
        return out
    return finish(lb.bvh, best)


@wp.func
def light_buffer_closest_hit(lb: LightBufferHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> Hit:
    """Closest hits are the BVH's (the light buffer only answers occlusion)."""
    return bvh_closest_hit(lb.bvh, o, d, tmin, tmax)


@wp.kernel
def segment_cells_kernel(lb: LightBufferHandle, rays: RayBatch, out: wp.array(dtype=int)):
    i = wp.tid()
    t = ray_interval(rays, i)
    key, far = segment_cell(lb, rays.origins[i], rays.directions[i], t[0], t[1])
    out[i] = key
