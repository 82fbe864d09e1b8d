"""Robustness suite: every kind x every variant it declares (plus the fast triangle test), closest-hit
and any-hit, must return exactly what brute force with the same triangle test returns on rays that
other projects' tests and our own bug reports showed to be hard:

- Warp's own ray tests (test_mesh_query_ray.py: parallel-slab boundaries, the shared-edge grid), ported;
- origins exactly on the planes each structure declares (`accel.planes()`), rays lying in them;
- rays in the face planes of a closed box (upper and lower faces), an Embree-style closed sphere far
  from the origin, a small dense object seen from 1e3..3e6 scene sizes away;
- interval ends at the hit (tmax = t_hit, nextafter(t_hit), tmin = nextafter(t_hit), tmin == tmax);
- triangles lying exactly in the structure's own planes; duplicate, reversed and coincident triangles;
- direction lengths from 1e-30 to 1e30;
- a seeded fuzz over lattice scenes (integer vertices, lattice origins, small integer directions).
"""

import numpy as np
import pytest

import warp_accel as wa
from warp_accel.scenes.procedural import box_mesh, icosphere

from conftest import assert_finds_what_its_test_finds as assert_exact
from conftest import STRUCTURE_KINDS, build_cached, kind_variants, random_dirs

# brute force is the reference here (it is judged by the float64 oracle in test_hard_cases.py)
VARIANTS = kind_variants([k for k in STRUCTURE_KINDS if k != "brute_force"])
NO_ESCAPE_NOTE = "watertight test: a closed mesh leaks no ray"


def scene_of(v, f, name):
    return wa.Scene(np.asarray(v, np.float32), np.asarray(f, np.int32), name=name)


def watertight(params):
    return params.get("triangle_test", "watertight") == "watertight"


# ------------------------------------------------------------------------------------------ scenes
@pytest.fixture(scope="module")
def flat_quad():
    """Warp's parallel-slab case: quad [0,2]^2 at z = 0 (a degenerate z-slab)."""
    return scene_of([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]], [[0, 1, 2], [0, 2, 3]], "flat_quad")


@pytest.fixture(scope="module")
def flat_quad_fine():
    """The same quad tessellated 16x16, so trees have interior nodes whose faces lie on the rays."""
    n = 16
    g = np.linspace(0.0, 2.0, n + 1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    p = (i * (n + 1) + j).ravel()
    f = np.concatenate([np.stack([p, p + n + 1, p + n + 2], 1), np.stack([p, p + n + 2, p + 1], 1)])
    return scene_of(v, f, "flat_quad16")


@pytest.fixture(scope="module")
def closed_box():
    v, f = box_mesh([0, 0, 0], [4, 4, 4], res=(4, 4, 4), inward=True)
    return scene_of(v, f, "box4")


@pytest.fixture(scope="module")
def far_sphere():
    """Embree-style: a closed sphere far from the coordinate origin."""
    v, f = icosphere(4)
    return scene_of(v * 2.0 + np.array([1000.0, -2000.0, 500.0]), f, "far_sphere")


@pytest.fixture(scope="module")
def tiny_sphere():
    v, f = icosphere(5)
    return scene_of(v * 1e-3, f, "tiny_sphere")


@pytest.fixture(scope="module")
def single_triangle():
    return scene_of([[3, 1, 4], [4, 1, 4], [4, 2, 4]], [[0, 1, 2]], "one_triangle")


@pytest.fixture(scope="module")
def interval_scene():
    rng = np.random.default_rng(3)
    v, f = icosphere(3)
    parts_v = [v]
    parts_f = [f]
    for k in range(1, 4):
        parts_f.append(f + sum(len(p) for p in parts_v))
        parts_v.append(v * 0.3 + rng.uniform(-2, 2, 3))
    return scene_of(np.concatenate(parts_v), np.concatenate(parts_f), "spheres")


# ------------------------------------------------------------------------- ported from Warp's tests
@pytest.mark.parametrize("kind,params", VARIANTS)
def test_warp_parallel_slab_boundaries(kind, params, flat_quad, flat_quad_fine):
    """Port of Warp's test_mesh_query_ray_parallel_slab_boundaries: origins on the upper and lower
    x/y faces of the box, direction (0, 0, -1); all five rays hit at t = 1."""
    o = np.float32([[2, 1, 1], [0, 1, 1], [1, 2, 1], [1, 0, 1], [1, 1, 1]])
    d = np.float32([[0, 0, -1]] * 5)
    for scene in (flat_quad, flat_quad_fine):
        hits = assert_exact(scene, kind, params, o, d, label=scene.name)
        np.testing.assert_array_equal(hits.t, np.ones(5, np.float32))


@pytest.mark.parametrize("kind,params", VARIANTS)
def test_warp_shared_edge_grid(kind, params):
    """Port of Warp's test_mesh_query_ray_edge: a 30x30 grid of rays over a square of two triangles
    whose shared diagonal many rays cross; every ray hits (watertight test)."""
    scene = scene_of([[0, 0, 0], [0, 0.5, 0], [0.5, 0, 0], [0.5, 0.5, 0]], [[1, 0, 2], [1, 2, 3]], "edge_square")
    xx, yy = np.meshgrid(np.arange(0.1, 0.4, 0.01), np.arange(0.1, 0.4, 0.01))
    o = np.stack([xx.ravel(), yy.ravel(), np.ones(xx.size)], 1).astype(np.float32)
    d = np.tile(np.float32([0, 0, -1]), (len(o), 1))
    hits = assert_exact(scene, kind, params, o, d)
    if watertight(params):
        assert hits.hit.all(), NO_ESCAPE_NOTE


# ------------------------------------------------------------------------------- planes and faces
@pytest.mark.parametrize("kind,params", VARIANTS)
def test_rays_in_box_face_planes(kind, params, closed_box):
    """Origins on every face plane of a closed, tessellated box (upper and lower), directions lying in
    that plane; and lattice origins inside with axis-parallel directions. No ray escapes."""
    rng = np.random.default_rng(11)
    o_list, d_list = [], []
    for a in range(3):
        for face in (0.0, 4.0):
            n = 64
            o = rng.uniform(0.0, 4.0, (n, 3))
            o[: n // 2] = np.round(o[: n // 2])  # half of them on the lattice (edges and vertices too)
            o[:, a] = face
            d = rng.normal(size=(n, 3))
            d[:, a] = 0.0
            d[: n // 4] = 0.0
            d[np.arange(n // 4), (a + 1) % 3] = rng.choice([-1.0, 1.0], n // 4)  # axis-parallel in-plane
            o_list.append(o)
            d_list.append(d)
    lat = rng.integers(1, 4, (96, 3)).astype(np.float64)
    ax = np.zeros((96, 3))
    ax[np.arange(96), rng.integers(0, 3, 96)] = rng.choice([-1.0, 1.0], 96)
    o = np.concatenate(o_list + [lat]).astype(np.float32)
    d = np.concatenate(d_list + [ax]).astype(np.float32)
    hits = assert_exact(closed_box, kind, params, o, d)
    if watertight(params):
        assert hits.hit.all(), f"{NO_ESCAPE_NOTE}: {int((~hits.hit).sum())} escaped"


def plane_rays(scene, planes, rng, per_axis=32, n_per_plane=8):
    """Origins exactly on the given planes (other coordinates random in the scene box, half of them
    on other planes too), directions lying in the plane or random."""
    lo, hi = scene.bounds
    o_list, d_list = [], []
    for a in range(3):
        p = np.asarray(planes[a], np.float32)
        if len(p) == 0:
            continue
        p = p[(p >= lo[a] - (hi[a] - lo[a])) & (p <= hi[a] + (hi[a] - lo[a]))]
        if len(p) > per_axis:
            p = p[np.linspace(0, len(p) - 1, per_axis).astype(int)]
        for x in p:
            o = rng.uniform(lo, hi, (n_per_plane, 3)).astype(np.float32)
            o[:, a] = x
            for b in range(3):  # a quarter of the origins also on a plane of another axis
                q = np.asarray(planes[b], np.float32)
                if b != a and len(q):
                    o[b::4, b] = rng.choice(q, len(o[b::4]))
            d = random_dirs(rng, n_per_plane)
            d[: n_per_plane // 2, a] = 0.0  # half of them lie in the plane
            d[0] = 0.0
            d[0, (a + 1) % 3] = 1.0
            d[1] = 0.0
            d[1, (a + 2) % 3] = -1.0
            o_list.append(o)
            d_list.append(d)
    return np.concatenate(o_list), np.concatenate(d_list)


@pytest.mark.parametrize("kind,params", VARIANTS)
def test_origins_on_declared_planes(kind, params, closed_box, interval_scene):
    """Origins exactly on the planes the structure itself declares (cell planes after padding, split
    planes as stored, node box faces), rays lying in them."""
    rng = np.random.default_rng(5)
    for scene in (closed_box, interval_scene):
        accel = build_cached(scene, kind, "cpu", **params)
        planes = accel.planes()
        if kind not in ("brute_force",):
            assert sum(len(p) for p in planes) > 0, f"{kind} declares no planes"
        if sum(len(p) for p in planes) == 0:
            planes = [np.float32([0.0, 1.0, 2.0])] * 3
        o, d = plane_rays(scene, planes, rng)
        assert_exact(scene, kind, params, o, d, label=scene.name)


def in_plane_triangles(planes, lo, hi, rng, per_axis=6):
    """Small triangles lying exactly in the given planes (inside [lo, hi]), one per picked plane."""
    tris = []
    for a in range(3):
        p = np.asarray(planes[a], np.float32)
        p = p[(p > lo[a]) & (p < hi[a])]
        for x in p[np.linspace(0, len(p) - 1, min(per_axis, len(p))).astype(int)] if len(p) else []:
            c = rng.uniform(lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo)).astype(np.float32)
            e = 0.05 * float(np.max(hi - lo))
            t = np.tile(c, (3, 1))
            b, q = (a + 1) % 3, (a + 2) % 3
            t[1, b] += e
            t[2, q] += e
            t[:, a] = x
            tris.append(t)
    return tris


@pytest.mark.parametrize("kind,params", VARIANTS)
def test_triangles_lying_in_declared_planes(kind, params, interval_scene):
    """Triangles lying exactly in the structure's own cell / split planes / node faces. The planes
    depend on the scene, so the in-plane triangles are added and the structure rebuilt until its
    planes hold them (a fixpoint, reached in a step or two); rays aimed at them, and grazing ones."""
    rng = np.random.default_rng(21)
    lo, hi = interval_scene.bounds
    base_v, base_f = interval_scene.vertices, interval_scene.faces
    planes = build_cached(interval_scene, kind, "cpu", **params).planes()
    scene, lying = interval_scene, 0
    for step in range(4):
        tris = in_plane_triangles(planes, lo, hi, rng)
        if not tris:
            pytest.fail(f"{kind} declares no planes inside its scene")
        v = np.concatenate([base_v] + tris)
        f = np.concatenate([base_f, len(base_v) + np.arange(3 * len(tris)).reshape(-1, 3)])
        scene = scene_of(v, f, f"in_planes{step}")
        accel = wa.build(scene, kind, **params)
        planes = accel.planes()
        t = np.stack(tris)
        lying = sum(int(np.isin(t[i, 0, a], planes[a])) for i in range(len(t)) for a in range(3)
                    if np.all(t[i, :, a] == t[i, 0, a]))
        if lying == len(tris):
            break
    # grids and BVHs reach the fixpoint; a kd-tree re-chooses its splits (some at the new triangles)
    assert lying >= 1, f"none of {len(tris)} triangles lies in {kind}'s planes"
    t = np.stack(tris).astype(np.float64)
    centers = t.mean(axis=1)
    o = (centers + rng.normal(size=centers.shape) * float(np.max(hi - lo))).astype(np.float32)
    d = (centers - o).astype(np.float32)
    o2 = centers.astype(np.float32).copy()  # rays in the triangles' planes, through their centres
    d2 = rng.normal(size=centers.shape).astype(np.float32)
    for i, tri in enumerate(np.stack(tris)):
        a = int(np.flatnonzero(np.all(tri == tri[0], axis=0))[0])
        d2[i, a] = 0.0
        o2[i] = (centers[i] - 0.5 * d2[i]).astype(np.float32)
        o2[i, a] = tri[0, a]
    assert_exact(scene, kind, params, np.concatenate([o, o2]), np.concatenate([d, d2]), label="in-plane triangles")


@pytest.mark.parametrize("kind,params", VARIANTS)
def test_duplicate_and_coincident_triangles(kind, params):
    """Every triangle twice (same winding, and reversed), and overlapping coplanar triangles: ties at
    the same t; a structure may report either triangle of a tie, never another t."""
    v, f = icosphere(2)
    rng = np.random.default_rng(8)
    shift = np.float32([0.0, 0.0, 0.0])
    quad_v = np.float32([[-2, -2, 1.5], [2, -2, 1.5], [2, 2, 1.5], [-2, 2, 1.5], [-1, -3, 1.5], [3, 1, 1.5],
                         [-1, 3, 1.5]])
    quad_f = np.int32([[0, 1, 2], [0, 2, 3], [4, 5, 6]])  # the third overlaps the first two
    verts = np.concatenate([v + shift, quad_v])
    faces = np.concatenate([f, f, f[:, ::-1], quad_f + len(v), quad_f + len(v)])
    scene = scene_of(verts, faces, "duplicates")
    o = rng.uniform(-3, 3, (600, 3)).astype(np.float32)
    d = (rng.uniform(-0.5, 0.5, (600, 3)) - o).astype(np.float32)
    o[:200, 2] = 4.0  # from above the coplanar overlap, straight down through it
    d[:200] = np.float32([0.0, 0.0, -1.0])
    assert_exact(scene, kind, params, o, d, label="duplicates")


# --------------------------------------------------------------------------- precision and scale
@pytest.mark.parametrize("kind,params", VARIANTS)
def test_closed_sphere_far_from_origin(kind, params, far_sphere):
    """Embree-style watertightness: rays from the centre of a closed sphere centred ~2000 units from
    the coordinate origin, towards random directions, vertices and edge midpoints."""
    rng = np.random.default_rng(2)
    v = far_sphere.vertices.astype(np.float64)
    f = far_sphere.faces
    c = np.array([1000.0, -2000.0, 500.0])
    targets = np.concatenate([v, 0.5 * (v[f[:, 0]] + v[f[:, 1]])[:600], c + random_dirs(rng, 600)])
    o = np.repeat(c[None], len(targets), 0).astype(np.float32)
    d = (targets - o).astype(np.float32)
    hits = assert_exact(far_sphere, kind, params, o, d)
    if watertight(params):
        assert hits.hit.all(), f"{NO_ESCAPE_NOTE}: {int((~hits.hit).sum())} escaped"


@pytest.mark.parametrize("kind,params", VARIANTS)
@pytest.mark.parametrize("distance", [1e3, 1e5, 3e6])
def test_small_dense_object_from_far(kind, params, distance, tiny_sphere):
    """icosphere(5) of radius 1e-3 seen from distance/size ratios 1e6 .. 3e9: rays aimed inside
    triangles. The structure must find every hit its triangle test finds."""
    rng = np.random.default_rng(int(distance))
    tv = tiny_sphere.tri_vertices.astype(np.float64)
    pick = rng.integers(0, len(tv), 1000)
    w = rng.dirichlet([1.0, 1.0, 1.0], 1000)
    target = np.einsum("ij,ijk->ik", w, tv[pick])
    o = random_dirs(rng, 1000).astype(np.float64) * distance
    o = o.astype(np.float32)
    d = (target - o.astype(np.float64)).astype(np.float32)
    hits = assert_exact(tiny_sphere, kind, params, o, d, label=f"distance {distance:g}")
    if distance <= 1e3:
        assert hits.hit.mean() > 0.9  # the rays do aim at the object


@pytest.mark.parametrize("kind,params", VARIANTS)
def test_direction_lengths(kind, params, interval_scene, closed_box):
    """Directions scaled by 2^k and by 10^k, k over the float32 range: the result does not depend on
    the length (power-of-two scales: bit-identical t / scale), and |d| = 1e-30 rays are not misses."""
    rng = np.random.default_rng(9)
    o = rng.uniform(-2.5, 2.5, (200, 3)).astype(np.float32)
    d = random_dirs(rng, 200)
    d[:40, 0] = 0.0
    base = assert_exact(interval_scene, kind, params, o, d)
    for k in (-100, -60, -20, 20, 60, 100):
        s = np.float32(2.0**k)
        hits = assert_exact(interval_scene, kind, params, o, d * s, label=f"2^{k}")
        np.testing.assert_array_equal(hits.hit, base.hit)
        np.testing.assert_array_equal(hits.t[base.hit] * s, base.t[base.hit])
    for k in (-30, -10, 10, 30):
        assert_exact(interval_scene, kind, params, o, (d * np.float32(10.0**k)).astype(np.float32),
                     label=f"1e{k}")
    # issue 9, bug 5: the only non-zero component is 1e-30
    hits = assert_exact(closed_box, kind, params, np.float32([[2, 1.5, -4.5], [2, 1.5, 2]]),
                        np.float32([[0, 0, 1e-30], [0, -1e-30, 0]]))
    assert hits.hit.all()


# ------------------------------------------------------------------------------------ intervals
@pytest.mark.parametrize("kind,params", VARIANTS)
def test_interval_ends_at_the_hit(kind, params, interval_scene, single_triangle):
    """tmax = t_hit misses it, tmax = nextafter(t_hit) finds it, tmin = nextafter(t_hit) skips it,
    tmin == tmax finds nothing; the reported t always satisfies tmin <= t < tmax."""
    rng = np.random.default_rng(4)
    o = rng.uniform(-3, 3, (400, 3)).astype(np.float32)
    d = random_dirs(rng, 400)
    ref = build_cached(interval_scene, "brute_force", "cpu",
                       triangle_test=params.get("triangle_test", "watertight")).trace(o, d)
    m = ref.hit
    o, d, th = o[m], d[m], ref.t[m]
    up = np.nextafter(th, np.float32(np.inf))
    for label, t0, t1 in (("tmax=t", 0.0, th), ("tmax=next(t)", 0.0, up), ("tmin=t", th, np.inf),
                          ("tmin=next(t)", up, np.inf), ("tmin=tmax", th, th), ("tmin=tmax=next", up, up)):
        hits = assert_exact(interval_scene, kind, params, o, d, t0, t1, label=label)
        tt = hits.t[hits.hit]
        lo = np.broadcast_to(np.float32(t0), th.shape)[hits.hit]
        hi = np.broadcast_to(np.float32(t1), th.shape)[hits.hit]
        assert np.all((tt >= lo) & (tt < hi)), f"{label}: t outside [tmin, tmax)"
    # issue 9, bug 3: a flat leaf box, tmax one ulp above the hit
    o1 = np.float32([[3.02357, 2.1808002, 1.2199064]])
    d1 = np.float32([[0.31185856, -0.25610885, 0.9149604]])
    t1 = build_cached(single_triangle, "brute_force", "cpu",
                      triangle_test=params.get("triangle_test", "watertight")).trace(o1, d1).t
    assert np.isfinite(t1[0])
    hits = assert_exact(single_triangle, kind, params, o1, d1, 0.0, np.nextafter(t1, np.float32(np.inf)))
    assert hits.hit.all()


def test_warp_mesh_honours_the_interval_exactly(interval_scene):
    """The reference wrapper: the reported t always lies in [tmin, tmax), with interval ends placed at
    its own hit distances (issue 9, bug 6: tmin was applied by moving the origin)."""
    rng = np.random.default_rng(6)
    o = rng.uniform(-3, 3, (1500, 3)).astype(np.float32)
    d = random_dirs(rng, 1500)
    wm = build_cached(interval_scene, "warp_mesh", "cpu")
    bf = build_cached(interval_scene, "brute_force", "cpu")
    ref = wm.trace(o, d)
    m = ref.hit
    o, d, th = o[m], d[m], ref.t[m]
    up = np.nextafter(th, np.float32(np.inf))
    assert not np.any(wm.trace(o, d, 0.0, th).t == th), "tmax = t_hit still returns t_hit"
    h = wm.trace(o, d, 0.0, up)
    np.testing.assert_array_equal(h.t, th)
    for t0, t1 in ((th, np.inf), (up, np.inf), (th, th), (0.5 * th, th)):
        for ah in (False, True):
            h = wm.trace(o, d, t0, t1, any_hit=ah)
            lo = np.broadcast_to(np.float32(t0), th.shape)
            hi = np.broadcast_to(np.float32(t1), th.shape)
            assert np.all((h.t[h.hit] >= lo[h.hit]) & (h.t[h.hit] < hi[h.hit]))
            # against brute force with the same interval: disagreements are oracle ties at most
            b = bf.trace(o, d, t0, t1, any_hit=ah)
            cmp = wa.compare(h, b, interval_scene, o, d, lo, hi, any_hit=ah)
            assert cmp.ours_wrong == 0 and cmp.ref_wrong == 0, cmp
    # tmin just past the hit: the next surface or a miss, never the hit itself
    h = wm.trace(o, d, up, np.inf)
    assert not np.any(h.t == th)


# ----------------------------------------------------------------------------------------- fuzz
def lattice_scene(rng, n_tris=120, size=8):
    """Triangles with integer vertices (many axis-aligned, many sharing planes), plus a closed box."""
    tri = rng.integers(0, size + 1, (n_tris, 3, 3)).astype(np.float64)
    flat = rng.random(n_tris) < 0.5
    axis = rng.integers(0, 3, n_tris)
    tri[flat, :, axis[flat]] = tri[flat, :1, axis[flat]]  # half of them lie in a lattice plane
    bv, bf = box_mesh([0, 0, 0], [size, size, size], res=(2, 2, 2), inward=True)
    v = np.concatenate([tri.reshape(-1, 3), bv])
    f = np.concatenate([np.arange(3 * n_tris).reshape(-1, 3), bf + 3 * n_tris])
    return scene_of(v, f, "lattice")


@pytest.mark.parametrize("kind,params", VARIANTS)
def test_fuzz_lattice_scenes(kind, params):
    """Seeded fuzz: lattice scenes, origins on the lattice (and half-lattice), directions with small
    integer components (many zero). Exactly what brute force finds; bounded size."""
    for seed in range(3):
        rng = np.random.default_rng(100 + seed)
        scene = lattice_scene(rng)
        n = 1500
        o = rng.integers(0, 17, (n, 3)).astype(np.float32) * 0.5
        d = rng.integers(-2, 3, (n, 3)).astype(np.float32)
        zero = ~d.any(axis=1)
        d[zero, 2] = 1.0
        assert_exact(scene, kind, params, o, d, label=f"seed {seed}")


@pytest.fixture(scope="module")
def room_scene():
    from warp_accel.scenes.procedural import make_scene

    return make_scene("room")


@pytest.mark.parametrize("kind,params", VARIANTS)
def test_camera_shadow_diffuse_rays_exact(kind, params, room_scene):
    """The rays the benchmark times, from inside and from outside the room: camera (closest), shadow
    (any-hit, finite tmax) and diffuse (closest) rays must equal brute force exactly as well."""
    from warp_accel import rays

    ref = build_cached(room_scene, "brute_force", "cpu", triangle_test=params.get("triangle_test", "watertight"))
    for inside in (True, False):
        o, d = rays.camera_rays(room_scene, 40, 30, inside=inside)
        assert_exact(room_scene, kind, params, o, d, any_hit=False, label=f"camera inside={inside}")
        h = ref.trace(o, d)
        so, sd, st, _ = rays.shadow_rays(room_scene, h, o, d)
        assert_exact(room_scene, kind, params, so, sd, 0.0, st, any_hit=True, label="shadow")
        do, dd, _ = rays.diffuse_rays(room_scene, h, o, d, seed=1)
        assert_exact(room_scene, kind, params, do, dd, any_hit=False, label="diffuse")
