"""Point and counting queries on the BVH (warp_accel.queries / kernels/queries.py), judged by float64
numpy oracles written independently of the kernels (point-triangle distance by plane projection and
edge distances; ray counts by float64 Moller-Trumbore; inside by the generalized winding number), by
brute force with the build's own triangle test, and compared with wp.Mesh.

Certainty of the oracles: a contains point is judged only when its float64 distance to the surface
exceeds CERTAIN_REL (2^-16) x (max|p| + max|vertex|); nearer points must still run (their casts are
recorded). A ray's count is judged only when no triangle has a barycentric within 1e-7 of 0, t within
1e-6 of tmin or tmax, or a near-parallel determinant."""

import warnings

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel import queries as Q
from warp_accel.kernels import queries as QK
from warp_accel.kernels.bvh import BvhHandle
from warp_accel.kernels.geometry import direction_scale, intersect_triangle, make_ray
from warp_accel.scenes.procedural import box_mesh, icosphere, torus

from conftest import build_cached, shared_scene_paths

CERTAIN_REL = 2.0**-16

BUILDS = [
    pytest.param({}, id="wide4"),
    pytest.param({"traversal": "stackless"}, id="binary"),
    pytest.param({"triangle_test": "fast"}, id="fast-wide4"),
    pytest.param({"traversal": "stackless", "triangle_test": "fast"}, id="fast-binary"),
]


# ---------------------------------------------------------------- scenes (closed meshes)

_scenes = {}


def scene(name):
    if name not in _scenes:
        if name == "sphere":
            v, f = icosphere(3)
            q, _ = np.linalg.qr(np.random.default_rng(5).normal(size=(3, 3)))
            v = v @ q.T * 1.3 + np.array([0.2, -0.1, 0.05])
        elif name == "box":
            v, f = box_mesh([-1, -1, -1], [1, 1, 1], res=(4, 4, 4))  # vertices on the 0.5 lattice
        elif name == "torus":
            v, f = torus((0.1, 0.2, -0.3), 1.0, 0.35, n_major=32, n_minor=16)
        elif name == "nested":  # a box with a sphere inside it: parity 2 (outside) inside the sphere
            bv, bf = box_mesh([-2, -2, -2], [2, 2, 2], res=(2, 2, 2))
            sv, sf = icosphere(2)
            v = np.concatenate([bv, sv])
            f = np.concatenate([bf, sf + len(bv)])
        _scenes[name] = wa.Scene(np.asarray(v, np.float32), np.asarray(f, np.int32), name=name)
    return _scenes[name]


def tri_verts64(sc):
    return sc.vertices.astype(np.float64)[sc.faces]  # (F, 3, 3)


# ---------------------------------------------------------------- float64 oracles


def _seg_dist2(p, a, b):
    ab = b - a
    ll = np.einsum("...k,...k", ab, ab)
    s = np.clip(np.einsum("...k,...k", p - a, ab) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    r = p - (a + s[..., None] * ab)
    return np.einsum("...k,...k", r, r)


def point_tri_dist(P, T):
    """(n, m) float64 distances from points P (n, 3) to triangles T (m, 3, 3): the plane projection when
    it falls inside the triangle, else the nearest of the three edges."""
    P = np.asarray(P, np.float64)
    out = np.empty((len(P), len(T)))
    step = max(1, 400000 // max(1, len(T)))
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    ok = nn > 0
    for s in range(0, len(P), step):
        p = P[s:s + step, None, :]
        ap = p - a
        h = np.einsum("pik,ik->pi", ap, n) / np.where(ok, nn, 1.0)
        q = p - h[..., None] * n
        wa_ = np.einsum("pik,ik->pi", np.cross(c - b, q - b), n)
        wb_ = np.einsum("pik,ik->pi", np.cross(a - c, q - c), n)
        wc_ = np.einsum("pik,ik->pi", np.cross(b - a, q - a), n)
        inside = ok & (wa_ >= 0) & (wb_ >= 0) & (wc_ >= 0)
        d_plane = h * h * nn
        d_edge = np.minimum(np.minimum(_seg_dist2(p, a, b), _seg_dist2(p, b, c)), _seg_dist2(p, c, a))
        out[s:s + step] = np.sqrt(np.where(inside, d_plane, d_edge))
    return out


def winding64(P, T):
    """Generalized winding number (solid angles, van Oosterom-Strackee) of points P (n, 3)."""
    P = np.asarray(P, np.float64)
    w = np.zeros(len(P))
    step = max(1, 400000 // len(T))
    for s in range(0, len(P), step):
        p = P[s:s + step, None, :]
        a, b, c = T[None, :, 0] - p, T[None, :, 1] - p, T[None, :, 2] - p
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("pik,pik->pi", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pik,pik->pi", a, b) * lc + np.einsum("pik,pik->pi", b, c) * la
               + np.einsum("pik,pik->pi", c, a) * lb)
        w[s:s + step] = (2.0 * np.arctan2(num, den)).sum(axis=1) / (4.0 * np.pi)
    return w


def inside_oracle(sc, P):
    """(inside by winding-number parity, certain): certain = farther than CERTAIN_REL from the surface."""
    T = tri_verts64(sc)
    w = winding64(P, T)
    d = point_tri_dist(P, T).min(axis=1)
    scale = np.abs(P).max(axis=1) + np.abs(sc.vertices).max()
    return np.rint(w).astype(int) % 2 == 1, d > CERTAIN_REL * scale


def count_oracle(O, D, T, tmin, tmax):
    """(count, certain) per ray: float64 Moller-Trumbore on every triangle."""
    O = np.asarray(O, np.float64)
    D = np.asarray(D, np.float64)
    v0, e1, e2 = T[:, 0], T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
    pv = np.cross(D[:, None], e2[None])
    det = np.einsum("ik,rik->ri", e1, pv)
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(D, axis=1)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = O[:, None] - v0[None]
        u = np.einsum("rik,rik->ri", s, pv) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("rk,rik->ri", D, q) * inv
        t = np.einsum("ik,rik->ri", e2, q) * inv
    w = 1.0 - u - v
    t0 = np.broadcast_to(tmin, (len(O),))[:, None]
    t1 = np.broadcast_to(tmax, (len(O),))[:, None]
    flat = np.abs(det) <= 1e-9 * scale
    hit = ~flat & (u >= 0) & (v >= 0) & (w >= 0) & (t >= t0) & (t < t1)
    m = 1e-7
    near_edge = ~flat & (np.minimum(np.minimum(u, v), w) > -m) & (np.minimum(np.minimum(np.abs(u), np.abs(v)),
                                                                              np.abs(w)) < m)
    tol = 1e-6 * (1.0 + np.abs(t))
    near_t = ~flat & (u >= -m) & (v >= -m) & (w >= -m) & ((np.abs(t - t0) < tol) | (np.abs(t - t1) < tol))
    # near-parallel triangles are ill-conditioned here: a ray meeting one is not judged
    uncertain = (near_edge & (t >= t0 - tol) & (t < t1 + tol)) | near_t | flat
    return hit.sum(axis=1), ~uncertain.any(axis=1)


# ---------------------------------------------------------------- reference kernels

@wp.kernel
def _brute_count_kernel(h: BvhHandle, n_tris: int, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
                        tmin: float, tmax: float, out: wp.array(dtype=int)):
    """Every triangle of the handle with the build's own test (intersect_triangle), as count_hits scales."""
    i = wp.tid()
    s = direction_scale(d[i])
    ray = make_ray(o[i], d[i] * s)
    c = int(0)
    for j in range(n_tris):
        if intersect_triangle(h.tris, ray, j, tmin / s, tmax / s)[0] < tmax / s:
            c += 1
    out[i] = c


@wp.kernel
def _warp_point_kernel(mesh: wp.uint64, p: wp.array(dtype=wp.vec3), dist: wp.array(dtype=float),
                       face: wp.array(dtype=int), wn: wp.array(dtype=float), par: wp.array(dtype=float)):
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, p[i], 1.0e6)
    face[i] = -1
    dist[i] = wp.inf
    if q.result:
        face[i] = q.face
        dist[i] = wp.length(p[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
    s = wp.mesh_query_point_sign_winding_number(mesh, p[i], 1.0e6, 2.0, 0.5)
    wn[i] = s.sign
    s2 = wp.mesh_query_point_sign_parity(mesh, p[i], 1.0e6, 5, 0.1)
    par[i] = s2.sign


@wp.kernel
def _warp_count_kernel(mesh: wp.uint64, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
                       out: wp.array(dtype=int)):
    i = wp.tid()
    out[i] = wp.mesh_query_ray_count_intersections(mesh, o[i], d[i], -1)


@wp.kernel
def _user_kernel(h: BvhHandle, p: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), dist: wp.array(dtype=float),
                 prim: wp.array(dtype=int), count: wp.array(dtype=int), inside: wp.array(dtype=int),
                 sd: wp.array(dtype=float)):
    """A user's kernel (this test module: Warp's default options) calling the in-kernel queries."""
    i = wp.tid()
    r = QK.bvh_closest_point(h, p[i], 1.0e30)
    dist[i] = r.dist
    prim[i] = r.prim
    count[i] = QK.bvh_count_hits(h, p[i], d[i], 0.0, 1.0e30)
    inside[i] = wp.where(QK.bvh_contains(h, p[i]), 1, 0)
    sd[i] = QK.bvh_signed_distance(h, p[i], 1.0e30)


@wp.kernel
def _classify_kernel(v: wp.array(dtype=wp.vec3), fast: int, o: wp.vec3, d: wp.vec3, out: wp.array(dtype=int)):
    j = wp.tid()
    ray = make_ray(o, d)
    if fast != 0:
        out[j] = QK.parity_fast(ray, v[3 * j], v[3 * j + 1] - v[3 * j], v[3 * j + 2] - v[3 * j], wp.float64(1.0e-6))
    else:
        out[j] = QK.parity_watertight(ray, v[3 * j], v[3 * j + 1], v[3 * j + 2], wp.float64(1.0e-6))


def warp_mesh(sc, winding=True):
    return wp.Mesh(points=wp.array(sc.vertices, dtype=wp.vec3), indices=wp.array(sc.faces.reshape(-1), dtype=int),
                   support_winding_number=winding)


# ---------------------------------------------------------------- point sets


def query_points(sc, n=600, seed=0):
    """Random points around the mesh, near-surface points, and points whose closest point is a vertex
    or an edge (radial projections of vertices and edge midpoints)."""
    rng = np.random.default_rng(seed)
    v = sc.vertices.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    c = 0.5 * (lo + hi)
    ext = hi - lo
    pts = [c + (rng.random((n, 3)) - 0.5) * ext * 1.6]
    k = rng.choice(len(v), min(len(v), 120), replace=False)
    for s in (0.5, 0.97, 1.0 + 2.0**-10, 1.3):
        pts.append(c + (v[k] - c) * s)
    e = v[sc.faces[:, 0]] * 0.5 + v[sc.faces[:, 1]] * 0.5
    ke = rng.choice(len(e), min(len(e), 120), replace=False)
    for s in (0.8, 1.2):
        pts.append(c + (e[ke] - c) * s)
    tv = tri_verts64(sc)[rng.choice(len(sc.faces), 100)]
    b = rng.dirichlet(np.ones(3), 100)
    on = np.einsum("ij,ijk->ik", b, tv)
    pts.append(on)  # on the surface (up to float32 rounding)
    pts.append(on + rng.normal(size=on.shape) * 1e-3 * ext.max())
    return np.concatenate(pts).astype(np.float32)


def contains_points(sc, seed=0):
    """query_points plus lattices aligned with vertex coordinates and points whose first casts pass
    through vertices and edge midpoints (up to the float32 rounding of the point)."""
    rng = np.random.default_rng(seed)
    v = sc.vertices.astype(np.float64)
    pts = [query_points(sc, 1500, seed).astype(np.float64)]
    axes = []
    for k in range(3):
        u = np.unique(v[:, k])
        sel = u[np.linspace(0, len(u) - 1, min(len(u), 13)).astype(int)]
        step = (u.max() - u.min()) / 8.0
        axes.append(np.unique(np.concatenate([sel, [u.min() - step, u.max() + step]])))
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pts.append(g)
    dirs = np.array([[0.601172, -0.772988, 0.202685], [-0.380803, 0.538843, -0.751424]])
    k = rng.choice(len(v), min(len(v), 150), replace=False)
    e = 0.5 * (v[sc.faces[:, 1]] + v[sc.faces[:, 2]])
    ke = rng.choice(len(e), min(len(e), 150), replace=False)
    ext = np.ptp(v, axis=0).max()
    for d in dirs:
        for lam in (0.05, 0.3, 1.1):
            pts.append(v[k] - lam * ext * d)
            pts.append(e[ke] - lam * ext * d)
    return np.concatenate(pts).astype(np.float32)


_oracle_cache = {}


def cached(key, fn):
    if key not in _oracle_cache:
        _oracle_cache[key] = fn()
    return _oracle_cache[key]


# ---------------------------------------------------------------- closest point


@pytest.mark.parametrize("params", BUILDS)
@pytest.mark.parametrize("name", ["sphere", "torus", "box"])
def test_closest_point_matches_float64_brute_force(name, params):
    sc = scene(name)
    accel = build_cached(sc, "bvh", **params)
    P = cached(("qp", name), lambda: query_points(sc))
    D = cached(("dist", name), lambda: point_tri_dist(P, tri_verts64(sc)))
    r = Q.closest_point(accel, P)
    best = D.min(axis=1)
    scale = np.abs(sc.vertices).max() + np.abs(P).max(axis=1)
    # float64 distance of float32 triangles, rounded once; the fast layout's decoded edges add 2^-24 |e|
    tol = 2.0**-22 * (best + scale) if "triangle_test" in params else 2.0**-23 * best + 1e-12
    assert (r.prim >= 0).all()
    np.testing.assert_array_less(np.abs(r.distance - best), tol + 1e-30)
    # the reported triangle is (one of) the closest, and (u, v, point) describe its closest point
    rows = np.arange(len(P))
    assert (D[rows, r.prim] <= best + tol).all()
    tv = tri_verts64(sc)[r.prim]
    assert (r.u >= 0).all() and (r.v >= 0).all() and (r.u + r.v <= 1 + 1e-6).all()
    q = r.u[:, None] * tv[:, 0] + r.v[:, None] * tv[:, 1] + (1.0 - r.u - r.v)[:, None] * tv[:, 2]
    np.testing.assert_allclose(q, r.point, atol=1e-6 * scale.max())
    np.testing.assert_allclose(np.linalg.norm(P - r.point.astype(np.float64), axis=1), r.distance,
                               atol=1e-6 * scale.max())
    assert r.distance.dtype == np.float32 and r.prim.dtype == np.int32


@pytest.mark.parametrize("params", BUILDS[:2])
def test_closest_point_max_dist_and_shapes(params):
    sc = scene("torus")
    accel = build_cached(sc, "bvh", **params)
    P = cached(("qp", "torus"), lambda: query_points(sc))
    best = cached(("dist", "torus"), lambda: point_tri_dist(P, tri_verts64(sc))).min(axis=1)
    md = float(np.median(best))
    r = Q.closest_point(accel, P, max_dist=md)
    far = best > md * (1 + 1e-6)
    near = best < md * (1 - 1e-6)
    assert (r.prim[far] == -1).all() and np.isinf(r.distance[far]).all()
    assert (r.prim[near] >= 0).all()
    full = Q.closest_point(accel, P)
    np.testing.assert_array_equal(r.distance[near], full.distance[near])
    # max_dist is inclusive: the exact distance of a found point still finds it
    r0 = Q.closest_point(accel, P[:50], max_dist=0.0)
    assert (r0.prim[full.distance[:50] > 0] == -1).all()
    i = int(np.argmax(full.distance[:50] > 0))
    again = Q.closest_point(accel, P[i:i + 1], max_dist=float(full.distance[i]))
    assert again.prim[0] == full.prim[i]
    # any leading shape, float64 input, threads do not matter
    sub = P[:60].astype(np.float64).reshape(3, 4, 5, 3)
    r3 = Q.closest_point(accel, sub, threads=1)
    assert r3.distance.shape == (3, 4, 5) and r3.point.shape == (3, 4, 5, 3)
    np.testing.assert_array_equal(r3.distance.reshape(-1), full.distance[:60])
    np.testing.assert_array_equal(r3.prim.reshape(-1), full.prim[:60])
    assert Q.closest_point(accel, np.zeros((0, 3))).distance.shape == (0,)


def test_closest_point_agrees_with_wp_mesh():
    sc = scene("sphere")
    accel = build_cached(sc, "bvh")
    P = cached(("qp", "sphere"), lambda: query_points(sc))
    mesh = warp_mesh(sc)
    n = len(P)
    dist, face, wn, par = (wp.empty(n, dtype=t) for t in (float, int, float, float))
    wp.launch(_warp_point_kernel, n, [mesh.id, wp.array(P, dtype=wp.vec3), dist, face, wn, par])
    r = Q.closest_point(accel, P)
    ok = face.numpy() >= 0
    assert ok.mean() > 0.99
    scale = np.abs(sc.vertices).max() + np.abs(P).max()
    np.testing.assert_allclose(r.distance[ok], dist.numpy()[ok], atol=2e-6 * scale)


# ---------------------------------------------------------------- count_hits


def random_rays(sc, n, seed):
    rng = np.random.default_rng(seed)
    v = sc.vertices.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    c, ext = 0.5 * (lo + hi), hi - lo
    o = c + (rng.random((n, 3)) - 0.5) * ext * 1.5
    tgt = c + (rng.random((n, 3)) - 0.5) * ext * 0.8
    d = (tgt - o) * rng.uniform(0.1, 10.0, (n, 1))
    return o.astype(np.float32), d.astype(np.float32)


@pytest.mark.parametrize("params", BUILDS)
@pytest.mark.parametrize("name", ["sphere", "torus", "nested"])
def test_count_hits_matches_float64_oracle_and_brute_force(name, params):
    sc = scene(name)
    accel = build_cached(sc, "bvh", **params)
    o, d = random_rays(sc, 1500, 1)
    rng = np.random.default_rng(2)
    tmin = np.where(rng.random(len(o)) < 0.5, 0.0, rng.random(len(o)) * 0.5).astype(np.float32)
    tmax = np.where(rng.random(len(o)) < 0.5, np.inf, tmin + rng.random(len(o)) * 1.5).astype(np.float32)
    c = Q.count_hits(accel, o, d, tmin, tmax).count
    ref, certain = cached(("count", name), lambda: count_oracle(o, d, tri_verts64(sc), tmin, tmax))
    assert certain.mean() > 0.97
    bad = np.flatnonzero(certain & (c != ref))
    assert len(bad) == 0, f"{len(bad)} rays miscounted, e.g. {bad[:5]}: {c[bad[:5]]} vs {ref[bad[:5]]}"
    # rays through vertices and edge midpoints, and the random ones: exactly what brute force with the
    # build's own test counts (every hit the test finds, each once)
    v = sc.vertices.astype(np.float64)
    tg = np.concatenate([v[:300], 0.5 * (v[sc.faces[:300, 0]] + v[sc.faces[:300, 1]])])
    o2 = np.concatenate([o[:len(tg)], o]).astype(np.float32)
    d2 = np.concatenate([(tg - o[:len(tg)]), d]).astype(np.float32)
    got = Q.count_hits(accel, o2, d2).count
    out = wp.empty(len(o2), dtype=int)
    wp.launch(_brute_count_kernel, len(o2), [accel.handle, sc.num_triangles, wp.array(o2, dtype=wp.vec3),
                                             wp.array(d2, dtype=wp.vec3), 0.0, float("inf"), out])
    np.testing.assert_array_equal(got, out.numpy())


def test_count_hits_agrees_with_wp_mesh_and_trace():
    sc = scene("torus")
    accel = build_cached(sc, "bvh")
    o, d = random_rays(sc, 1500, 3)
    c = Q.count_hits(accel, o, d).count
    out = wp.empty(len(o), dtype=int)
    mesh = warp_mesh(sc, False)  # kept alive through the launch
    wp.launch(_warp_count_kernel, len(o), [mesh.id, wp.array(o, dtype=wp.vec3),
                                           wp.array(d, dtype=wp.vec3), out])
    assert (c == out.numpy()).mean() > 0.99
    hits = accel.trace(o, d)
    np.testing.assert_array_equal(c > 0, hits.hit)
    # the interval is [tmin, tmax): tmax = t of the first hit excludes it, tmin = t includes it
    h = hits.hit
    before = Q.count_hits(accel, o[h], d[h], tmax=hits.t[h]).count
    assert (before == 0).all()
    from_first = Q.count_hits(accel, o[h], d[h], tmin=hits.t[h]).count
    np.testing.assert_array_equal(from_first, c[h])


# ---------------------------------------------------------------- contains / signed distance


@pytest.mark.parametrize("params", BUILDS)
@pytest.mark.parametrize("name", ["sphere", "box", "torus", "nested"])
def test_contains_exact_away_from_surface(name, params):
    sc = scene(name)
    accel = build_cached(sc, "bvh", **params)
    P = cached(("cp", name), lambda: contains_points(sc))
    inside, certain = cached(("inside", name), lambda: inside_oracle(sc, P))
    r = Q.contains(accel, P)
    wrong = np.flatnonzero(certain & (r.inside != inside))
    assert len(wrong) == 0, f"{len(wrong)} of {int(certain.sum())} certain points misclassified, e.g. {P[wrong[:3]]}"
    assert certain.mean() > 0.8 and inside[certain].any() and (~inside[certain]).any()
    # the fallback (every cast tied) only happens next to the surface
    assert (r.casts[certain] > 0).all()
    assert r.inside.dtype == bool


def test_contains_tie_rule_recasts():
    """Points whose first cast passes exactly through a vertex or along the line of an edge of the box
    [-1, 1]^3 (constructed so that the sheared coordinates are exactly 0): the cast is discarded."""
    sc = scene("box")
    d0 = np.float32([0.601172, -0.772988, 0.202685])
    # make_ray: dominant axis y (kz = 1), d[kz] < 0 so kx = 0, ky = 2; sx = dx / dy, sy = dz / dy
    sx, sy = np.float32(d0[0] / d0[1]), np.float32(d0[2] / d0[1])
    vertex = np.float32([0.5 * sx, -0.5, 0.5 * sy])  # through the vertex (0, -1, 0) at the y = -1 face centre
    edge = np.float32([[0.25, -0.5, 0.5 * sy], [0.2 + 0.5 * sx, -0.5, 0.5 * sy]])  # the line z = 0 of that face
    P = np.concatenate([vertex[None], edge])
    for params in (BUILDS[0].values[0], BUILDS[1].values[0], BUILDS[2].values[0]):
        accel = build_cached(sc, "bvh", **params)
        r = Q.contains(accel, P)
        assert r.inside.all()
        assert (r.casts >= 2).all(), (params, r.casts)
    # the per-triangle rule itself: a ray along z through the diagonal of a split quad hits an edge of
    # both triangles (the watertight test accepts both: count 2) -> tie for both; a ray through the
    # interior -> 1 / 0
    quad = np.float32([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]])
    for fast in (0, 1):
        out = wp.empty(2, dtype=int)
        wp.launch(_classify_kernel, 2, [wp.array(quad, dtype=wp.vec3), fast, wp.vec3(0.5, 0.5, -1.0),
                                        wp.vec3(0.0, 0.0, 1.0), out])
        assert out.numpy().tolist() == [2, 2]
        wp.launch(_classify_kernel, 2, [wp.array(quad, dtype=wp.vec3), fast, wp.vec3(0.7, 0.2, -1.0),
                                        wp.vec3(0.0, 0.0, 1.0), out])
        assert out.numpy().tolist() == [1, 0]
        # behind the origin: not counted, and no tie
        wp.launch(_classify_kernel, 2, [wp.array(quad, dtype=wp.vec3), fast, wp.vec3(0.5, 0.5, 1.0),
                                        wp.vec3(0.0, 0.0, 1.0), out])
        assert out.numpy().tolist() == [0, 0]
        # the origin on the surface: tie
        wp.launch(_classify_kernel, 2, [wp.array(quad, dtype=wp.vec3), fast, wp.vec3(0.7, 0.2, 0.0),
                                        wp.vec3(0.0, 0.3, 1.0), out])
        assert out.numpy()[0] == 2


def test_contains_agrees_with_warp_sign_queries():
    sc = scene("torus")
    accel = build_cached(sc, "bvh")
    P = cached(("cp", "torus"), lambda: contains_points(sc))
    inside, certain = cached(("inside", "torus"), lambda: inside_oracle(sc, P))
    n = len(P)
    dist, face, wn, par = (wp.empty(n, dtype=t) for t in (float, int, float, float))
    mesh = warp_mesh(sc)
    wp.launch(_warp_point_kernel, n, [mesh.id, wp.array(P, dtype=wp.vec3), dist, face, wn, par])
    ours = Q.contains(accel, P).inside
    for sign in (wn.numpy(), par.numpy()):
        warp_inside = sign < 0
        assert (warp_inside[certain] == ours[certain]).mean() > 0.99
        # where Warp disagrees on a certain point, the float64 oracle sides with us (asserted above too)
        assert (ours[certain] == inside[certain]).all()


@pytest.mark.parametrize("params", BUILDS[:3])
def test_signed_distance(params):
    sc = scene("torus")
    accel = build_cached(sc, "bvh", **params)
    P = cached(("qp", "torus"), lambda: query_points(sc))
    sd = Q.signed_distance(accel, P)
    cp = Q.closest_point(accel, P)
    ci = Q.contains(accel, P)
    np.testing.assert_array_equal(np.abs(sd.distance), cp.distance)
    np.testing.assert_array_equal(sd.inside, ci.inside)
    np.testing.assert_array_equal(sd.distance < 0, ci.inside & (cp.distance > 0))
    np.testing.assert_array_equal(sd.prim, cp.prim)
    inside, certain = cached(("inside_qp", "torus"), lambda: inside_oracle(sc, P))
    assert (sd.inside[certain] == inside[certain]).all()


def test_in_kernel_funcs_match_batch_api():
    sc = scene("torus")
    for params in (BUILDS[0].values[0], BUILDS[1].values[0]):
        accel = build_cached(sc, "bvh", **params)
        P = cached(("qp", "torus"), lambda: query_points(sc))[:400]
        _, d = random_rays(sc, len(P), 9)
        n = len(P)
        dist, prim, count, inside, sd = (wp.empty(n, dtype=t) for t in (float, int, int, int, float))
        wp.launch(_user_kernel, n, [accel.handle, wp.array(P, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), dist, prim,
                                    count, inside, sd])
        cp = Q.closest_point(accel, P)
        np.testing.assert_array_equal(dist.numpy(), cp.distance)
        np.testing.assert_array_equal(prim.numpy(), cp.prim)
        np.testing.assert_array_equal(count.numpy(), Q.count_hits(accel, P, d).count)
        np.testing.assert_array_equal(inside.numpy() != 0, Q.contains(accel, P).inside)
        np.testing.assert_array_equal(sd.numpy(), Q.signed_distance(accel, P).distance)


def test_both_trees_kept_and_stack_traversals_agree():
    sc = scene("sphere")
    both = build_cached(sc, "bvh", traversal="wide4", any_traversal="stackless")
    assert both.keeps_wide() and both.keeps_binary()
    binary = build_cached(sc, "bvh", traversal="ordered")
    P = cached(("qp", "sphere"), lambda: query_points(sc))
    a = Q.closest_point(both, P)
    b = Q.closest_point(binary, P)
    np.testing.assert_array_equal(a.distance, b.distance)
    assert (a.visits > 0).all() and (a.tests > 0).all()


# ---------------------------------------------------------------- open meshes and bad input


def test_open_mesh_raises_or_warns():
    v, f = box_mesh([0, 0, 0], [1, 1, 1], res=(2, 2, 2))
    open_scene = wa.Scene(v, f[1:])
    accel = wa.build(open_scene, "bvh")
    info = Q.mesh_closed_info(accel)
    assert info == {"closed": False, "odd_edges": 3}
    assert accel.scene._closed_info[2] == info  # cached on the structure's scene
    P = np.float32([[0.5, 0.5, 0.5], [2, 2, 2]])
    with pytest.raises(ValueError, match="open"):
        Q.contains(accel, P)
    with pytest.raises(ValueError, match="open"):
        Q.signed_distance(accel, P)
    with pytest.warns(UserWarning, match="undefined"):
        r = Q.contains(accel, P, allow_open=True)
    assert r.inside.shape == (2,)
    # closest point and counting need no closed mesh
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Q.closest_point(accel, P)
        Q.count_hits(accel, P, np.float32([[0, 0, 1], [0, 0, 1]]))
    # closed: by bit-identical positions, not indices (an unshared copy of the same vertices is closed)
    vv = v[f].reshape(-1, 3)
    split = wa.build(wa.Scene(vv, np.arange(len(vv)).reshape(-1, 3)), "bvh")
    assert Q.mesh_closed_info(split)["closed"]
    assert Q.contains(split, P).inside.tolist() == [True, False]
    # new positions (update: refit or rebuild) are checked again: moved apart, the copies leave gaps
    split.update(vv + np.random.default_rng(0).normal(size=vv.shape).astype(np.float32) * 1e-3)
    with pytest.raises(ValueError, match="open"):
        Q.contains(split, P)
    # and the structure still pickles with the cache on its scene
    again = __import__("pickle").loads(__import__("pickle").dumps(split))
    assert not Q.mesh_closed_info(again)["closed"]


def test_shared_open_scene_is_refused():
    path = [p for p in shared_scene_paths() if p.endswith("stanford_bunny.ply")]
    # the shared scenes are part of the test setup (as in test_real_scenes.py): missing is a failure
    assert path, f"stanford_bunny.ply not found in {wa.scenes_dir()} (set WARP_ACCEL_SCENES)"
    accel = build_cached(wa.load_scene(path[0]), "bvh")
    with pytest.raises(ValueError, match="open"):
        Q.contains(accel, np.zeros((1, 3), np.float32))


def test_bad_input():
    sc = scene("sphere")
    accel = build_cached(sc, "bvh")
    good = np.zeros((4, 3), np.float32)
    dirs = np.ones((4, 3), np.float32)
    with pytest.raises(TypeError, match="bvh"):
        Q.closest_point(build_cached(sc, "brute_force"), good)
    with pytest.raises(TypeError, match="bvh"):
        Q.contains(build_cached(sc, "brute_force"), good)
    for fn in (Q.closest_point, Q.contains, Q.signed_distance):
        for bad, err in ((np.float32([[0, np.nan, 0]]), ValueError), (np.float32([[np.inf, 0, 0]]), ValueError),
                         (np.zeros((4, 2), np.float32), ValueError), (np.zeros(3, np.float32)[None, :2], ValueError),
                         (np.zeros((4, 3), np.int32), TypeError), (np.float64([[1e300, 0, 0]]), ValueError)):
            with pytest.raises(err):
                fn(accel, bad)
    with pytest.raises(ValueError, match="NaN or inf.*first at \\(1, 0\\)"):
        Q.closest_point(accel, np.float32([[[0, 0, 0], [0, 0, 0]], [[np.nan, 0, 0], [0, 0, 0]]]))
    for md in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="max_dist"):
            Q.closest_point(accel, good, max_dist=md)
    with pytest.raises(TypeError, match="max_dist"):
        Q.closest_point(accel, good, max_dist=np.ones(4))
    with pytest.raises(ValueError, match="zero"):
        Q.count_hits(accel, good, np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match="directions"):
        Q.count_hits(accel, good, np.float32([[np.nan, 1, 1]] * 4))
    with pytest.raises(ValueError, match="tmin > tmax"):
        Q.count_hits(accel, good, dirs, tmin=2.0, tmax=1.0)
    with pytest.raises(ValueError, match="tmin must be >= 0"):
        Q.count_hits(accel, good, dirs, tmin=-1.0)
    with pytest.raises(ValueError, match="NaN"):
        Q.count_hits(accel, good, dirs, tmax=float("nan"))
    with pytest.raises(ValueError, match="leading shape"):
        Q.count_hits(accel, good, dirs[:3])
    with pytest.raises(ValueError, match="leading shape"):
        Q.count_hits(accel, good, dirs, tmax=np.ones(3))
    assert (Q.count_hits(accel, good, dirs, tmin=1.0, tmax=1.0).count == 0).all()
    # tiny and huge direction lengths count the same
    o, d = random_rays(sc, 200, 4)
    c = Q.count_hits(accel, o, d).count
    for s in (2.0**-100, 2.0**-60, 2.0**90):  # powers of two: the same directions
        np.testing.assert_array_equal(Q.count_hits(accel, o, (d.astype(np.float64) * s)).count, c)


def test_queries_are_bvh_methods():
    """accel.closest_point / count_hits / contains / signed_distance are the module functions."""
    from warp_accel import queries
    from warp_accel.scenes.procedural import icosphere

    v, f = icosphere(2)
    accel = wa.build(wa.Scene(v, f), "bvh")
    p = np.float32([[0.1, 0.2, 0.3], [2.0, 0.0, 0.0]])
    a, b = accel.closest_point(p), queries.closest_point(accel, p)
    assert np.array_equal(a.distance, b.distance) and np.array_equal(a.prim, b.prim)
    assert np.array_equal(accel.contains(p).inside, [True, False])
    s = accel.signed_distance(p)
    assert s.distance[0] < 0 < s.distance[1]
    d = np.float32([[1, 0, 0], [1, 0, 0]])
    assert np.array_equal(accel.count_hits(p, d).count, queries.count_hits(accel, p, d).count)
