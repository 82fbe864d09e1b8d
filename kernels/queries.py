"""Point and counting queries on the BVH handle: closest point, hit counting along a ray, inside/outside
by ray parity, signed distance. Each has a 4-wide traversal (h.wnodes) and a binary one (h.nodes), and
a dispatcher that uses whichever tree the build kept (the 4-wide one when both are there).

Closest point: nearest box first with a small fixed stack (children prefetched, as traverse_wide4);
boxes farther than the best distance are culled. The point-triangle distance is float64 (triangles
decoded from the "fast" layout when the build used it), so the distance is that of the stored float32
triangle, rounded once.

Counting: every triangle of every leaf whose box the ray meets, tested with intersect_triangle (the test
trace uses, watertight or fast as built). Leaves partition the slots, so a triangle is counted once.

Contains (ray parity; needs a closed mesh, see warp_accel/queries.py): casts along the fixed
directions of contains_direction; a cast is discarded ("tie") when one of the triangles it crosses at
t >= 0 could be counted wrongly by rounding:
- watertight layout: an edge function is exactly 0 (the ray meets an edge or a vertex; the watertight
  test then accepts both triangles of the edge) -- otherwise the sheared float32 vertices are shared bit
  for bit by neighbouring triangles, so the count is exact for a closed, slightly perturbed mesh;
- fast layout (v0, e1, e2 in float32: a shared vertex decodes differently per triangle): an edge
  function, in float64, within the decoding error of 0;
- either layout: the sign of t is uncertain: the point lies within eps (PARITY_EPS_REL of the point's and
  the scene's magnitude) of the triangle's plane, widened by how much that plane may tilt under a
  perturbation of eps at the hit distance (grazing rays, thin triangles), or the plane is degenerate.
The first clean cast decides; when all casts tie (points on or within ~eps of the surface) the majority
of their raw parities does, half or more counting as inside."""

import warp as wp

from .bvh import (BvhHandle, Bvh4Node, StackI, WStackI, bvh_ray, node_skip, prefetch_child, ray_box4, sort4_desc,
                  two_hit_lanes)
from .geometry import (INF, Ray, Triangles, direction_scale, intersect_triangle, ray_box, ray_valid,
                       tri_vertices64, watertight_edges)

# no gradients; no FMA contraction in the batch kernels (as the trace kernel: the watertight test's
# shared-edge argument wants each sheared coordinate rounded the same way in every triangle)
wp.set_module_options({"enable_backward": False, "fuse_fp": False})

# float64 twins of the traversal stacks (the same bounds: see kernels/bvh.py WIDE_STACK_SIZE, STACK_SIZE)
WStackD = wp.types.vector(length=67, dtype=wp.float64)
StackD = wp.types.vector(length=64, dtype=wp.float64)
# A box's squared distance is rounded float32 differences squared in float64 (relative error < 2^-22):
# scaled by this it never exceeds the exact one, so culling never drops a box that holds the answer.
BOX_LOWER = wp.constant(wp.float64(1.0 - 2.0**-20))
# contains: the perturbation that the tie rule guards against, relative to max|p| + the scene's abs max
# (8x the watertight test's own rounding of v - o and of the shear; 16x the fast layout's decoding)
PARITY_EPS_REL = wp.constant(2.0**-20)
NUM_CONTAINS_DIRS = wp.constant(8)
MAX_DIST_PAD = wp.constant(wp.float64(1.0 + 2.0**-22))
# fast layout: decoding error 2^-24 |e| per coordinate, at most doubled by the shear, x4 by the edge
# function's two products: 2^-20 is a 4x margin; float64 rounding of the products: 2^-48 of them
DECODE_TOL_REL = wp.constant(2.0**-20)
F64_TOL_REL = wp.constant(2.0**-48)


@wp.struct
class PointHit:
    """Closest point result: dist = +inf and prim = -1 when nothing lies within max_dist; u, v weight
    vertices 0 and 1 (wp.mesh_eval_position's convention); point = u v0 + v v1 + (1 - u - v) v2.
    visits counts nodes (wide or binary) visited, tests the triangles measured."""

    dist: float
    prim: int
    u: float
    v: float
    point: wp.vec3
    visits: int
    tests: int


@wp.func
def empty_point_hit() -> PointHit:
    r = PointHit()
    r.dist = INF
    r.prim = -1
    r.u = 0.0
    r.v = 0.0
    r.point = wp.vec3(0.0)
    r.visits = 0
    r.tests = 0
    return r


@wp.func
def finite3(p: wp.vec3) -> bool:
    return wp.abs(p[0]) < INF and wp.abs(p[1]) < INF and wp.abs(p[2]) < INF


@wp.func
def abs_max3(p: wp.vec3) -> float:
    return wp.max(wp.max(wp.abs(p[0]), wp.abs(p[1])), wp.abs(p[2]))


# ---------------------------------------------------------------- point-triangle distance (float64)


@wp.func
def closest_on_segment(ap: wp.vec3d, ab: wp.vec3d):
    """(squared distance, parameter s of a + s ab) for the point a + ap."""
    ll = wp.dot(ab, ab)
    s = wp.float64(0.0)
    if ll > wp.float64(0.0):
        s = wp.clamp(wp.dot(ap, ab) / ll, wp.float64(0.0), wp.float64(1.0))
    r = ap - ab * s
    return wp.dot(r, r), s


@wp.func
def closest_on_triangle(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d) -> wp.vec3d:
    """(squared distance, weight of a, weight of b) of the point of triangle abc closest to p, by the
    Voronoi regions of vertices, edges and face. Degenerate triangles: the nearest of the three edges."""
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= zero and d2 <= zero:
        return wp.vec3d(wp.dot(ap, ap), one, zero)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= zero and d4 <= d3:
        return wp.vec3d(wp.dot(bp, bp), zero, one)
    vc = d1 * d4 - d3 * d2
    if vc <= zero and d1 >= zero and d3 <= zero:
        s = wp.where(d1 - d3 > zero, d1 / (d1 - d3), zero)  # 0 / 0 only for a == b
        r = ap - ab * s
        return wp.vec3d(wp.dot(r, r), one - s, s)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= zero and d5 <= d6:
        return wp.vec3d(wp.dot(cp, cp), zero, zero)
    vb = d5 * d2 - d1 * d6
    if vb <= zero and d2 >= zero and d6 <= zero:
        s = wp.where(d2 - d6 > zero, d2 / (d2 - d6), zero)
        r = ap - ac * s
        return wp.vec3d(wp.dot(r, r), one - s, zero)
    va = d3 * d6 - d5 * d4
    if va <= zero and d4 - d3 >= zero and d5 - d6 >= zero:
        s = wp.where((d4 - d3) + (d5 - d6) > zero, (d4 - d3) / ((d4 - d3) + (d5 - d6)), zero)
        r = bp - (c - b) * s
        return wp.vec3d(wp.dot(r, r), zero, one - s)
    den = va + vb + vc
    if den > zero:
        v = vb / den
        w = vc / den
        r = ap - ab * v - ac * w
        return wp.vec3d(wp.dot(r, r), one - v - w, v)
    # a degenerate triangle whose regions did not decide (rounding): its edges
    e_ab, s_ab = closest_on_segment(ap, ab)
    e_ac, s_ac = closest_on_segment(ap, ac)
    e_bc, s_bc = closest_on_segment(bp, c - b)
    out = wp.vec3d(e_ab, one - s_ab, s_ab)
    if e_ac < out[0]:
        out = wp.vec3d(e_ac, one - s_ac, zero)
    if e_bc < out[0]:
        out = wp.vec3d(e_bc, zero, one - s_bc)
    return out


@wp.func
def box_lower(lo: wp.vec3, hi: wp.vec3, p: wp.vec3) -> wp.float64:
    """A lower bound of the squared distance from p to the box (0 inside; +inf for an inverted box)."""
    dx = wp.max(wp.max(lo[0] - p[0], p[0] - hi[0]), 0.0)
    dy = wp.max(wp.max(lo[1] - p[1], p[1] - hi[1]), 0.0)
    dz = wp.max(wp.max(lo[2] - p[2], p[2] - hi[2]), 0.0)
    x = wp.float64(dx)
    y = wp.float64(dy)
    z = wp.float64(dz)
    return (x * x + y * y + z * z) * BOX_LOWER


@wp.func
def box_lower4(node: Bvh4Node, p: wp.vec3) -> wp.vec4d:
    out = wp.vec4d()
    for k in range(4):
        out[k] = box_lower(wp.vec3(node.lo_x[k], node.lo_y[k], node.lo_z[k]),
                           wp.vec3(node.hi_x[k], node.hi_y[k], node.hi_z[k]), p)
    return out


@wp.struct
class PointBest:
    d2: wp.float64  # the best squared distance; before the first find, max_dist^2 padded (see start_best)
    limit: float  # max_dist: a find needs its reported (float32) distance <= limit
    w0: wp.float64
    w1: wp.float64
    slot: int
    visits: int
    tests: int


@wp.func
def start_best(max_dist: float) -> PointBest:
    b = PointBest()
    md = wp.float64(max_dist)
    # padded by the float32 rounding of the reported distance (2^-24 relative, 2^-23 squared), so that
    # max_dist = a distance this query reported finds that triangle again
    b.d2 = md * md * MAX_DIST_PAD
    b.limit = max_dist
    b.w0 = wp.float64(0.0)
    b.w1 = wp.float64(0.0)
    b.slot = -1
    b.visits = 0
    b.tests = 0
    return b


@wp.func
def test_point_leaf(h: BvhHandle, pd: wp.vec3d, first: int, count: int, best: PointBest) -> PointBest:
    """Measures slots [first, first + count); a triangle replaces the best only when strictly closer
    (the first found of equally close ones stays), or when none was found yet and its distance, rounded
    as reported, is <= max_dist."""
    out = best
    for j in range(first, first + count):
        out.tests += 1
        a, b, c = tri_vertices64(h.tris, j)
        r = closest_on_triangle(pd, a, b, c)
        if (out.slot >= 0 and r[0] < out.d2) or (out.slot < 0 and float(wp.sqrt(r[0])) <= out.limit):
            out.d2 = r[0]
            out.w0 = r[1]
            out.w1 = r[2]
            out.slot = j
    return out


@wp.func
def finish_point(h: BvhHandle, pd: wp.vec3d, best: PointBest) -> PointHit:
    out = empty_point_hit()
    out.visits = best.visits
    out.tests = best.tests
    if best.slot < 0:
        return out
    a, b, c = tri_vertices64(h.tris, best.slot)
    q = a * best.w0 + b * best.w1 + c * (wp.float64(1.0) - best.w0 - best.w1)
    out.dist = float(wp.sqrt(best.d2))
    out.prim = h.prim_idx[best.slot]
    out.u = float(best.w0)
    out.v = float(best.w1)
    out.point = wp.vec3(q)
    return out


@wp.func
def bvh_closest_point_wide4(h: BvhHandle, p: wp.vec3, max_dist: float) -> PointHit:
    """Closest point within max_dist (inclusive) on the 4-wide tree; misses when the build has none.
    The visit order is the ray traversal's (kernels/bvh.py traverse_wide4) with the box's squared
    distance as key: nearest first, the others pushed farthest deepest, popped ones culled again."""
    if h.num_wnodes == 0 or not finite3(p) or not (max_dist >= 0.0):
        return empty_point_hit()
    pd = wp.vec3d(p)
    best = start_best(max_dist)
    if box_lower(h.root_lo, h.root_hi, p) > best.d2:
        return finish_point(h, pd, best)
    st_r = WStackI()
    st_d = WStackD()
    sp = int(0)
    cur = int(0)
    mask = (1 << h.leaf_bits) - 1
    ninf = wp.float64(-INF)
    while True:
        if cur < 0:
            v = -1 - cur
            best = test_point_leaf(h, pd, v >> h.leaf_bits, (v & mask) + 1, best)
        else:
            node = h.wnodes[cur]
            best.visits += 1
            # the children's cache misses overlap this node's work (as traverse_wide4): 1.03-1.45x measured
            for k in range(4):
                prefetch_child(h, node.ref[k])
            dd = box_lower4(node, p)
            h0 = dd[0] <= best.d2
            h1 = dd[1] <= best.d2
            h2 = dd[2] <= best.d2
            h3 = dd[3] <= best.d2
            nh = wp.where(h0, 1, 0) + wp.where(h1, 1, 0) + wp.where(h2, 1, 0) + wp.where(h3, 1, 0)
            if nh == 1:
                cur = wp.where(h0, node.ref[0], wp.where(h1, node.ref[1], wp.where(h2, node.ref[2], node.ref[3])))
                continue
            if nh == 2:
                ra, ka, rb, kb = two_hit_lanes(h0, h1, h2, h3, dd, node.ref)
                near_a = ka <= kb
                st_r[sp] = wp.where(near_a, rb, ra)
                st_d[sp] = wp.where(near_a, kb, ka)
                sp += 1
                cur = wp.where(near_a, ra, rb)
                continue
            if nh > 2:
                a0, r0, a1, r1, a2, r2, a3, r3 = sort4_desc(
                    wp.where(h0, dd[0], ninf), node.ref[0], wp.where(h1, dd[1], ninf), node.ref[1],
                    wp.where(h2, dd[2], ninf), node.ref[2], wp.where(h3, dd[3], ninf), node.ref[3])
                # descending: the farthest pushed first, the nearest (index nh - 1) visited next
                st_r[sp] = r0
                st_d[sp] = a0
                st_r[sp + 1] = r1
                st_d[sp + 1] = a1
                st_r[sp + 2] = r2
                st_d[sp + 2] = a2
                sp += nh - 1
                cur = wp.where(nh == 3, r2, r3)
                continue
        found = int(0)
        while sp > 0:
            sp -= 1
            if st_d[sp] <= best.d2:
                cur = st_r[sp]
                found = 1
                break
        if found == 0:
            break
    return finish_point(h, pd, best)


@wp.func
def bvh_closest_point_binary(h: BvhHandle, p: wp.vec3, max_dist: float) -> PointHit:
    """Closest point within max_dist (inclusive) on the binary tree (nearer child first, the other on
    a stack: one push per level, depth <= STACK_SIZE); misses when the build did not keep it."""
    if h.num_nodes == 0 or not finite3(p) or not (max_dist >= 0.0):
        return empty_point_hit()
    pd = wp.vec3d(p)
    best = start_best(max_dist)
    root = h.nodes[0]
    if box_lower(root.lo, root.hi, p) > best.d2:
        return finish_point(h, pd, best)
    st_i = StackI()
    st_d = StackD()
    sp = int(0)
    i = int(0)
    while True:
        node = h.nodes[i]
        best.visits += 1
        nxt = int(-1)
        if node.skip < 0:
            best = test_point_leaf(h, pd, node.first, -node.skip, best)
        else:
            l = i + 1
            r = node.first
            nl = h.nodes[l]
            nr = h.nodes[r]
            dl = box_lower(nl.lo, nl.hi, p)
            dr = box_lower(nr.lo, nr.hi, p)
            hl = dl <= best.d2
            hr = dr <= best.d2
            if hl and hr:
                if dl <= dr:
                    nxt = l
                    st_i[sp] = r
                    st_d[sp] = dr
                else:
                    nxt = r
                    st_i[sp] = l
                    st_d[sp] = dl
                sp += 1
            elif hl:
                nxt = l
            elif hr:
                nxt = r
        while nxt < 0 and sp > 0:
            sp -= 1
            if st_d[sp] <= best.d2:
                nxt = st_i[sp]
        if nxt < 0:
            break
        i = nxt
    return finish_point(h, pd, best)


@wp.func
def bvh_closest_point(h: BvhHandle, p: wp.vec3, max_dist: float) -> PointHit:
    """Closest point on the mesh within max_dist (inclusive; inf: anywhere), on whichever tree the
    build kept. prim is the original triangle index, -1 when none is within max_dist."""
    if h.num_wnodes > 0:
        return bvh_closest_point_wide4(h, p, max_dist)
    return bvh_closest_point_binary(h, p, max_dist)


# ---------------------------------------------------------------- counting and parity


@wp.func
def plane_side(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d, eps: wp.float64, edge_tie: int) -> int:
    """For a triangle (vertices relative to the ray origin) that the ray's 2D test accepts: 1 when it is
    crossed at t >= 0, 0 behind the origin, 2 (tie) when that sign, or the 2D decision (edge_tie), may be
    wrong: see the module docstring."""
    e1 = b - a
    e2 = c - a
    n = wp.cross(e1, e2)
    nn = wp.length(n)
    num = wp.dot(n, a)
    den = wp.dot(n, d)
    if not (nn > wp.float64(0.0) and den != wp.float64(0.0)):
        return 2
    lmax = wp.max(wp.max(wp.length(e1), wp.length(e2)), wp.length(c - b))
    dist_along = wp.abs(num) * wp.length(d) / wp.abs(den)  # |t| |d|
    # |num| / nn is the origin's distance to the plane; the plane may move by eps and tilt by
    # ~ eps lmax / nn (eps over the triangle's height), which moves it by that times the hit distance
    if not (wp.abs(num) > wp.float64(2.0) * eps * (nn + dist_along * lmax)):
        return 2
    if num * den < wp.float64(0.0):
        return 0
    if edge_tie != 0:
        return 2
    return 1


@wp.func
def parity_watertight(ray: Ray, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, eps: wp.float64) -> int:
    """intersect_watertight's 2D decision, the same arithmetic; then plane_side (0 miss, 1 hit, 2 tie).
    An exactly zero edge function is a tie; a triangle whose three are zero (a projection of zero area)
    adds nothing to the parity and is ignored: its neighbours' shared edges are then zero too."""
    e = watertight_edges(ray, v0, v1, v2)
    uu = e[0]
    vv = e[1]
    ww = e[2]
    if (uu < 0.0 or vv < 0.0 or ww < 0.0) and (uu > 0.0 or vv > 0.0 or ww > 0.0):
        return 0
    if not (uu + vv + ww != 0.0):
        return 0
    edge_tie = wp.where(uu == 0.0 or vv == 0.0 or ww == 0.0, 1, 0)
    o = wp.vec3d(ray.o)
    return plane_side(wp.vec3d(v0) - o, wp.vec3d(v1) - o, wp.vec3d(v2) - o, wp.vec3d(ray.d), eps, edge_tie)


@wp.func
def edge_sign(x: wp.float64, tol: wp.float64) -> int:
    if x > tol:
        return 1
    if x < -tol:
        return -1
    return 0


@wp.func
def parity_fast(ray: Ray, v0: wp.vec3, e1: wp.vec3, e2: wp.vec3, eps: wp.float64) -> int:
    """The fast layout: the 2D test in float64 on the decoded triangle; an edge function within the
    decoding error (e = v1 - v0 rounded to float32: 2^-24 |e| per coordinate, 16x margin) of 0 is a tie,
    so every other decision is the one of the original vertices. Point triangles (e1 = e2 = 0) add
    nothing."""
    if e1[0] == 0.0 and e1[1] == 0.0 and e1[2] == 0.0 and e2[0] == 0.0 and e2[1] == 0.0 and e2[2] == 0.0:
        return 0
    a = wp.vec3d(v0) - wp.vec3d(ray.o)
    b = a + wp.vec3d(e1)
    c = a + wp.vec3d(e2)
    d = wp.vec3d(ray.d)
    sx = d[ray.kx] / d[ray.kz]
    sy = d[ray.ky] / d[ray.kz]
    ax = a[ray.kx] - sx * a[ray.kz]
    ay = a[ray.ky] - sy * a[ray.kz]
    bx = b[ray.kx] - sx * b[ray.kz]
    by = b[ray.ky] - sy * b[ray.kz]
    cx = c[ray.kx] - sx * c[ray.kz]
    cy = c[ray.ky] - sy * c[ray.kz]
    uu = cx * by - cy * bx
    vv = ax * cy - ay * cx
    ww = bx * ay - by * ax
    lm = wp.float64(abs_max3(wp.vec3(wp.max(wp.abs(e1[0]), wp.abs(e2[0])), wp.max(wp.abs(e1[1]), wp.abs(e2[1])),
                                     wp.max(wp.abs(e1[2]), wp.abs(e2[2])))))
    ma = wp.max(wp.abs(ax), wp.abs(ay))
    mb = wp.max(wp.abs(bx), wp.abs(by))
    mc = wp.max(wp.abs(cx), wp.abs(cy))
    k = wp.float64(DECODE_TOL_REL) * lm
    r = wp.float64(F64_TOL_REL)
    su = edge_sign(uu, k * (mb + mc) + r * mb * mc)
    sv = edge_sign(vv, k * (ma + mc) + r * ma * mc)
    sw = edge_sign(ww, k * (ma + mb) + r * ma * mb)
    if (su < 0 or sv < 0 or sw < 0) and (su > 0 or sv > 0 or sw > 0):
        return 0
    edge_tie = wp.where(su == 0 or sv == 0 or sw == 0, 1, 0)
    return plane_side(a, b, c, d, eps, edge_tie)


@wp.func
def count_prim(tris: Triangles, ray: Ray, j: int, tmin: float, tmax: float, mode: int, eps: wp.float64,
               acc: wp.vec3i) -> wp.vec3i:
    """acc = (count, tie, tests). mode 0: intersect_triangle on [tmin, tmax) (what trace tests);
    mode 1: the parity classification (tmin = 0, tmax = inf)."""
    out = acc
    out[2] = acc[2] + 1
    if mode == 0:
        r = intersect_triangle(tris, ray, j, tmin, tmax)
        if r[0] < tmax:
            out[0] = acc[0] + 1
    else:
        p0 = tris.data[3 * j]
        p1 = tris.data[3 * j + 1]
        p2 = tris.data[3 * j + 2]
        c = int(0)
        if tris.fast != 0:
            c = parity_fast(ray, p0, p1, p2, eps)
        else:
            c = parity_watertight(ray, p0, p1, p2, eps)
        if c == 1:
            out[0] = acc[0] + 1
        elif c == 2:
            out[1] = 1
            # a tie counts as the watertight test would (for the all-tie majority vote)
            if intersect_triangle(tris, ray, j, 0.0, INF)[0] < INF:
                out[0] = acc[0] + 1
    return out


@wp.func
def cast_wide4(h: BvhHandle, ray: Ray, tmin: float, tmax: float, mode: int, eps: wp.float64) -> wp.vec3i:
    """Every leaf whose box the ray meets on [tmin, tmax), any order (a stack of child references;
    a visit pushes its hit children: the same bound as traverse_wide4's stack)."""
    acc = wp.vec3i(0)
    if h.num_wnodes == 0:
        return acc
    rt = ray_box(ray, h.root_lo, h.root_hi, tmin, tmax)
    if not (rt[0] <= rt[1]):
        return acc
    st = WStackI()
    sp = int(0)
    cur = int(0)
    mask = (1 << h.leaf_bits) - 1
    while True:
        if cur < 0:
            v = -1 - cur
            first = v >> h.leaf_bits
            for j in range(first, first + (v & mask) + 1):
                acc = count_prim(h.tris, ray, j, tmin, tmax, mode, eps, acc)
        else:
            node = h.wnodes[cur]
            for k in range(4):  # as in bvh_closest_point_wide4: 1.06-1.3x measured
                prefetch_child(h, node.ref[k])
            t0, t1 = ray_box4(ray, node, tmin, tmax)
            for k in range(4):
                if t0[k] <= t1[k]:
                    st[sp] = node.ref[k]
                    sp += 1
        if sp == 0:
            break
        sp -= 1
        cur = st[sp]
    return acc


@wp.func
def cast_binary(h: BvhHandle, ray: Ray, tmin: float, tmax: float, mode: int, eps: wp.float64) -> wp.vec3i:
    """Every leaf whose box the ray meets: the stackless skip-pointer walk of the binary tree."""
    acc = wp.vec3i(0)
    i = int(0)
    while i < h.num_nodes:
        node = h.nodes[i]
        b = ray_box(ray, node.lo, node.hi, tmin, tmax)
        if b[0] <= b[1]:
            if node.skip < 0:
                for j in range(node.first, node.first - node.skip):
                    acc = count_prim(h.tris, ray, j, tmin, tmax, mode, eps, acc)
            i = i + 1
        else:
            i = node_skip(node, i)
    return acc


@wp.func
def count_ray(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float, tree: int) -> int:
    """tree: 0 the 4-wide one, 1 the binary one. Direction rescaled by a power of two as trace does."""
    s = direction_scale(d)
    ray = bvh_ray(h, o, d * s)
    if not (ray_valid(ray) and tmin >= 0.0 and tmin <= tmax):
        return 0
    acc = wp.vec3i(0)
    if tree == 0:
        acc = cast_wide4(h, ray, tmin / s, tmax / s, 0, wp.float64(0.0))
    else:
        acc = cast_binary(h, ray, tmin / s, tmax / s, 0, wp.float64(0.0))
    return acc[0]


@wp.func
def bvh_count_hits_wide4(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> int:
    """Triangles that the build's triangle test hits at tmin <= t < tmax, on the 4-wide tree."""
    return count_ray(h, o, d, tmin, tmax, 0)


@wp.func
def bvh_count_hits_binary(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> int:
    """As bvh_count_hits_wide4 on the binary tree."""
    return count_ray(h, o, d, tmin, tmax, 1)


@wp.func
def bvh_count_hits(h: BvhHandle, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> int:
    """Number of triangles hit along the ray at tmin <= t < tmax (each once), with the test trace
    uses; on whichever tree the build kept. 0 for an invalid ray or interval."""
    if h.num_wnodes > 0:
        return count_ray(h, o, d, tmin, tmax, 0)
    return count_ray(h, o, d, tmin, tmax, 1)


@wp.func
def contains_direction(k: int) -> wp.vec3:
    """The fixed cast directions: unit, pseudo-random (seeded once), no component near 0, no two
    components of similar magnitude (far from axes, diagonals and lattice directions)."""
    if k == 0:
        return wp.vec3(0.601172, -0.772988, 0.202685)
    if k == 1:
        return wp.vec3(-0.380803, 0.538843, -0.751424)
    if k == 2:
        return wp.vec3(0.813694, -0.16888, 0.556221)
    if k == 3:
        return wp.vec3(-0.853564, -0.472881, -0.218662)
    if k == 4:
        return wp.vec3(-0.355035, 0.778028, 0.518289)
    if k == 5:
        return wp.vec3(0.303609, 0.499685, 0.811256)
    if k == 6:
        return wp.vec3(0.774247, 0.526271, -0.35154)
    return wp.vec3(-0.418918, -0.2876, 0.861274)


@wp.func
def contains_tree(h: BvhHandle, p: wp.vec3, tree: int) -> wp.vec2i:
    """(inside 0/1, casts): casts = number of the deciding clean cast (1 .. NUM_CONTAINS_DIRS), or 0
    when every cast tied and the majority of their parities decided."""
    if not finite3(p):
        return wp.vec2i(0, 0)
    eps = wp.float64(PARITY_EPS_REL) * (wp.float64(abs_max3(p)) + wp.float64(h.abs_max))
    odd = int(0)
    for k in range(NUM_CONTAINS_DIRS):
        ray = bvh_ray(h, p, contains_direction(k))
        acc = wp.vec3i(0)
        if tree == 0:
            acc = cast_wide4(h, ray, 0.0, INF, 1, eps)
        else:
            acc = cast_binary(h, ray, 0.0, INF, 1, eps)
        par = acc[0] % 2
        if acc[1] == 0:
            return wp.vec2i(par, k + 1)
        odd += par
    return wp.vec2i(wp.where(2 * odd >= NUM_CONTAINS_DIRS, 1, 0), 0)


@wp.func
def bvh_contains_info(h: BvhHandle, p: wp.vec3) -> wp.vec2i:
    """(inside 0/1, casts) by ray parity (see the module docstring); meaningful for closed meshes only."""
    if h.num_wnodes > 0:
        return contains_tree(h, p, 0)
    return contains_tree(h, p, 1)


@wp.func
def bvh_contains(h: BvhHandle, p: wp.vec3) -> bool:
    """True when p is inside the (closed) mesh, by ray parity with the tie rule of the module docstring."""
    return bvh_contains_info(h, p)[0] != 0


@wp.func
def bvh_signed_distance(h: BvhHandle, p: wp.vec3, max_dist: float) -> float:
    """Distance to the closest point, negative inside (bvh_contains); +-inf when nothing is within max_dist."""
    r = bvh_closest_point(h, p, max_dist)
    if bvh_contains(h, p):
        return -r.dist
    return r.dist


# ---------------------------------------------------------------- batch kernels (warp_accel/queries.py)

BLOCK = wp.constant(64)


@wp.func
def block_index(tid: int, first: int, stride: int) -> int:
    """Item of launch thread tid when blocks first, first + stride, ... go to one host thread."""
    return ((tid // BLOCK) * stride + first) * BLOCK + tid % BLOCK


@wp.kernel
def closest_point_kernel(h: BvhHandle, points: wp.array(dtype=wp.vec3), max_dist: float, tree: int,
                         with_sign: int, first: int, stride: int, out_dist: wp.array(dtype=float),
                         out_prim: wp.array(dtype=int), out_u: wp.array(dtype=float),
                         out_v: wp.array(dtype=float), out_point: wp.array(dtype=wp.vec3),
                         out_inside: wp.array(dtype=int), out_visits: wp.array(dtype=int),
                         out_tests: wp.array(dtype=int)):
    i = block_index(wp.tid(), first, stride)
    if i >= points.shape[0]:
        return
    p = points[i]
    r = PointHit()
    if tree == 0:
        r = bvh_closest_point_wide4(h, p, max_dist)
    else:
        r = bvh_closest_point_binary(h, p, max_dist)
    d = r.dist
    if with_sign != 0:
        c = contains_tree(h, p, tree)
        out_inside[i] = c[0]
        if c[0] != 0:
            d = -d
    out_dist[i] = d
    out_prim[i] = r.prim
    out_u[i] = r.u
    out_v[i] = r.v
    out_point[i] = r.point
    out_visits[i] = r.visits
    out_tests[i] = r.tests


@wp.kernel
def count_hits_kernel(h: BvhHandle, origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                      tmins: wp.array(dtype=float), tmaxs: wp.array(dtype=float), tree: int, first: int,
                      stride: int, out_count: wp.array(dtype=int)):
    i = block_index(wp.tid(), first, stride)
    if i >= origins.shape[0]:
        return
    out_count[i] = count_ray(h, origins[i], directions[i], tmins[i], tmaxs[i], tree)


@wp.kernel
def contains_kernel(h: BvhHandle, points: wp.array(dtype=wp.vec3), tree: int, first: int, stride: int,
                    out_inside: wp.array(dtype=int), out_casts: wp.array(dtype=int)):
    i = block_index(wp.tid(), first, stride)
    if i >= points.shape[0]:
        return
    c = contains_tree(h, points[i], tree)
    out_inside[i] = c[0]
    out_casts[i] = c[1]


@wp.kernel
def brute_closest_point_kernel(tris: Triangles, prim_idx: wp.array(dtype=int), num_tris: int,
                               points: wp.array(dtype=wp.vec3), out_dist: wp.array(dtype=float),
                               out_prim: wp.array(dtype=int)):
    """Every point against every triangle (the same float64 distance): the benchmark's brute force."""
    i = wp.tid()
    pd = wp.vec3d(points[i])
    best = wp.float64(INF)
    slot = int(-1)
    for j in range(num_tris):
        a, b, c = tri_vertices64(tris, j)
        r = closest_on_triangle(pd, a, b, c)
        if r[0] < best:
            best = r[0]
            slot = j
    out_dist[i] = float(wp.sqrt(best))
    out_prim[i] = wp.where(slot >= 0, prim_idx[wp.max(slot, 0)], -1)
