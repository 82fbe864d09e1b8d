"""kdtree: structural invariants (numpy, small scenes) and ray-by-ray agreement with brute_force
for both traversals, judged by the float64 oracle through wa.compare."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel.params import BudgetError
from warp_accel.scenes.procedural import make_scene
from warp_accel.kernels import kdtree as K
from warp_accel.kernels.geometry import Hit  # noqa: F401  (the user kernel's return type)

import conftest
from conftest import (aimed_and_random_rays, build_cached, check_against, every_origin_every_dir, random_dirs,
                      signed_zero_dirs)

TRAVERSALS = ["stack", "restart"]
RNG_SEED = 11


# ---------------------------------------------------------------- helpers
def tri_box_overlap_np(tv, lo, hi, shrink=1e-5):
    """Separating-axis test in float64, vectorised over triangles tv (T, 3, 3). The box is shrunk by
    ``shrink`` of its half size so that float32 touching cases do not count as required overlaps."""
    tv = np.asarray(tv, np.float64)
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    c = (lo + hi) / 2
    h = (hi - lo) / 2 * (1 - shrink)
    v = tv - c
    ok = np.ones(len(tv), bool)
    for k in range(3):
        ok &= (v[:, :, k].min(1) <= h[k]) & (v[:, :, k].max(1) >= -h[k])
    edges = [v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]]
    n = np.cross(edges[0], edges[1])
    ok &= np.abs((n * v[:, 0]).sum(1)) <= (np.abs(n) * h).sum(1)
    for e in edges:
        for k in range(3):
            axis = np.zeros(3)
            axis[k] = 1.0
            a = np.cross(axis, e)
            p = np.einsum("tj,tij->ti", a, v)
            r = (np.abs(a) * h).sum(1)
            ok &= (p.min(1) <= r) & (p.max(1) >= -r)
    return ok


BOX_MIN_EXTENT = 1e-3  # flat scenes get a box of some thickness to put origins in


def box_points(scene, rng, n, grow=0.1):
    return conftest.box_points(scene, rng, n, grow, min_extent=BOX_MIN_EXTENT)


def check(scene, o, d, traversal, any_hit=False, tmin=0.0, tmax=np.inf, **params):
    accel = build_cached(scene, "kdtree", traversal=traversal, **params)
    ref = build_cached(scene, "brute_force")
    hits = accel.trace(o, d, tmin, tmax, any_hit=any_hit)
    ref_hits = ref.trace(o, d, tmin, tmax, any_hit=any_hit)
    cmp = wa.compare(hits, ref_hits, scene, o, d, tmin, tmax, any_hit=any_hit)
    assert cmp.ref_wrong == 0, cmp
    assert cmp.ours_wrong == 0, f"kdtree[{traversal}] oracle-confirmed errors on rays {cmp.ours_wrong_rays[:10]}: {cmp}"
    return hits, ref_hits


def identical_triangles(n=1000):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.5]], np.float32)
    return wa.Scene(np.tile(v, (n, 1)), np.arange(3 * n, dtype=np.int32).reshape(n, 3), name="identical")


_lattice = []


def lattice_scene():
    if not _lattice:
        _lattice.append(lattice_quads())
    return _lattice[0]


@pytest.fixture(scope="module")
def soup():
    return make_scene("soup", seed=3, n=600, size=0.2)


@pytest.fixture(scope="module")
def room():
    return make_scene("room", seed=0)


# ---------------------------------------------------------------- structure
@pytest.mark.parametrize("clip", [False, True])
@pytest.mark.parametrize("which", ["soup", "lattice"])
def test_every_overlapping_triangle_is_referenced(soup, which, clip):
    if which == "lattice":
        soup = lattice_scene()
    accel = build_cached(soup, "kdtree", clip=clip)
    tv = soup.tri_vertices
    leaves = accel.leaves()
    assert len(leaves) == accel.stats["leaves"]
    lo0, hi0 = (np.array(accel.handle.lo), np.array(accel.handle.hi))
    vol = 0.0
    refs = 0
    for lo, hi, prims in leaves:
        assert np.all(lo <= hi) and np.all(lo >= lo0) and np.all(hi <= hi0)
        vol += np.prod(hi.astype(np.float64) - lo)
        refs += len(prims)
        assert np.all((prims >= 0) & (prims < soup.num_triangles))
        assert len(np.unique(prims)) == len(prims)
        need = np.flatnonzero(tri_box_overlap_np(tv, lo, hi))
        missing = np.setdiff1d(need, prims)
        assert missing.size == 0, f"leaf {lo}..{hi} lacks triangles {missing[:10]}"
    # the leaves tile the root box
    assert vol == pytest.approx(np.prod(hi0.astype(np.float64) - lo0), rel=1e-4)
    assert refs == accel.stats["references"]
    assert accel.stats["refs_per_triangle"] == pytest.approx(refs / soup.num_triangles)
    assert accel.stats["depth"] <= accel.stats["max_depth"] <= K.STACK_SIZE


def test_node_layout_and_stats(soup):
    accel = build_cached(soup, "kdtree")
    words = accel.arrays["nodes"].numpy().reshape(-1, 2)
    assert accel.arrays["nodes"].dtype == wp.int32 and words.shape[0] == accel.stats["nodes"]  # 8 bytes a node
    leaf = (words[:, 0] & 3) == 3
    inner = np.flatnonzero(~leaf)
    assert leaf.sum() == accel.stats["leaves"] == len(inner) + 1
    # children adjacent, every node but the root referenced exactly once
    kids = np.concatenate([words[inner, 1], words[inner, 1] + 1])
    assert np.array_equal(np.sort(kids), np.arange(1, len(words)))
    assert accel.stats["memory_bytes"] == sum(a.size * wp.types.type_size_in_bytes(a.dtype)
                                              for a in {id(a): a for a in accel.arrays.values()}.values())
    for k in ("bounds", "bins", "split", "classify", "scan", "emit"):
        assert k in accel.stats["pass_seconds"]
    again = wa.build(soup, "kdtree")
    assert np.array_equal(again.arrays["nodes"].numpy(), accel.arrays["nodes"].numpy())  # deterministic
    assert np.array_equal(again.arrays["prims"].numpy(), accel.arrays["prims"].numpy())


def test_parameters_are_checked(soup):
    with pytest.raises(ValueError):
        wa.build(soup, "kdtree", traversal="ropes-maybe")
    with pytest.raises(ValueError):
        wa.build(soup, "kdtree", max_depth=K.STACK_SIZE + 1)
    with pytest.raises(ValueError):
        wa.build(soup, "kdtree", max_memory_bytes=10_000)
    with pytest.raises(ValueError):
        wa.build(soup, "kdtree", cost_ratio=-1.0)
    with pytest.raises(ValueError):
        wa.build(soup, "kdtree", leaf_cost=-0.5)
    with pytest.raises(TypeError):
        wa.build(soup, "kdtree", no_such_param=1)


def test_memory_budget_forces_leaves_within_it(soup):
    """Between the root level's estimate and the unconstrained peak the build stops splitting where the
    next level would not fit (stats say so), stays within the budget and is still exact."""
    full = build_cached(soup, "kdtree")
    est, peak = full.build_bytes_estimate(), full.stats["peak_live_bytes"]
    assert full.stats["stopped_by"] != "max_memory_bytes" and est < peak
    budget = (est + peak) // 2
    tight = wa.build(soup, "kdtree", max_memory_bytes=budget)
    assert tight.stats["stopped_by"] == "max_memory_bytes"
    assert tight.stats["peak_live_bytes"] <= budget and tight.stats["nodes"] < full.stats["nodes"]
    o, d = aimed_and_random_rays(soup, np.random.default_rng(5), 2000)
    ref = build_cached(soup, "brute_force").trace(o, d)
    cmp = wa.compare(tight.trace(o, d), ref, soup, o, d)
    assert cmp.ours_wrong == 0, cmp
    # the root level is the least it needs: at its estimate it builds (one leaf, at worst), below it refuses
    least = wa.build(soup, "kdtree", max_memory_bytes=est)
    assert least.stats["peak_live_bytes"] <= est
    with pytest.raises(BudgetError, match="max_memory_bytes"):
        wa.build(soup, "kdtree", max_memory_bytes=est - 1)


def test_morton_order_and_leaf_lists(soup):
    accel = build_cached(soup, "kdtree")
    ids = accel.arrays["tri_ids"].numpy()
    assert np.array_equal(np.sort(ids), np.arange(soup.num_triangles))  # a permutation
    tv = accel.arrays["triangles"].numpy().reshape(-1, 3, 3)
    assert np.array_equal(tv, soup.tri_vertices[ids])  # stored in that order
    # leaf lists laid out in node order, back to back
    w = accel.arrays["nodes"].numpy().reshape(-1, 2)
    leaf = (w[:, 0] & 3) == 3
    counts = w[leaf, 0] >> 2
    assert np.array_equal(w[leaf, 1], np.concatenate([[0], np.cumsum(counts)[:-1]]))
    assert counts.sum() == accel.arrays["prims"].shape[0] == accel.stats["references"]


@pytest.mark.parametrize("params", [
    {"cost_ratio": 80.0, "clip": False},  # the lecture's ratio
    {"leaf_cost": 3.0, "empty_cut": 1.0},
    {"cost_ratio": 0.2, "empty_bonus": 0.0, "bins": 4},
])
def test_other_cost_models_agree_with_brute_force(soup, params):
    rng = np.random.default_rng(RNG_SEED + 7)
    o = box_points(soup, rng, 1500, grow=0.3)
    d = random_dirs(rng, 1500)
    for any_hit in (False, True):
        check(soup, o, d, "stack", any_hit=any_hit, **params)


def test_reference_blow_up_is_bounded(soup):
    accel = wa.build(soup, "kdtree", max_ref_factor=1.5, cost_ratio=1000.0)
    assert accel.stats["references"] <= 1.5 * soup.num_triangles
    rng = np.random.default_rng(RNG_SEED)
    check(soup, box_points(soup, rng, 500), random_dirs(rng, 500), "stack", max_ref_factor=1.5, cost_ratio=1000.0)


# ---------------------------------------------------------------- rays
@pytest.mark.parametrize("traversal", TRAVERSALS)
@pytest.mark.parametrize("any_hit", [False, True])
def test_random_rays_agree_with_brute_force(soup, traversal, any_hit):
    rng = np.random.default_rng(RNG_SEED)
    n = 3000
    o = box_points(soup, rng, n, grow=0.3)
    d = random_dirs(rng, n)
    tmax = np.where(rng.random(n) < 0.5, np.inf, 0.05 + rng.random(n) * 0.5).astype(np.float32)
    tmin = (rng.random(n) * 0.05).astype(np.float32)
    hits, ref = check(soup, o, d, traversal, any_hit=any_hit, tmin=tmin, tmax=tmax)
    assert hits.hit.sum() > n // 10  # the test really hits something


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_room_camera_and_shadow_rays(room, traversal):
    from warp_accel import rays as R

    o, d = R.camera_rays(room, 48, 36, inside=True)
    hits, _ = check(room, o, d, traversal)
    so, sd, stmax, _ = R.shadow_rays(room, hits, o, d, light=R.default_light(room, inside=True))
    check(room, so, sd, traversal, any_hit=True, tmax=stmax)


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_icosphere_from_inside_never_escapes(traversal):
    sphere = make_scene("sphere", seed=0, subdivisions=3)
    rng = np.random.default_rng(RNG_SEED)
    n = 4000
    o = (rng.random((n, 3)) - 0.5).astype(np.float32) * 0.5
    o[:50] = 0.0
    # directions through vertices and edge midpoints as well as random ones
    v = sphere.vertices[rng.integers(0, len(sphere.vertices), n // 2)]
    tv = sphere.tri_vertices[rng.integers(0, sphere.num_triangles, n - n // 2)]
    mid = (tv[:, 0] + tv[:, 1]) / 2
    d = np.concatenate([v, mid]) - o
    d[: n // 4] = random_dirs(rng, n // 4)
    for any_hit in (False, True):
        hits, _ = check(sphere, o, d, traversal, any_hit=any_hit)
        assert hits.hit.all(), f"{(~hits.hit).sum()} rays escaped"


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_signed_zero_directions(soup, traversal):
    rng = np.random.default_rng(RNG_SEED)
    dirs = signed_zero_dirs(off_axis=(1.0, 1.0, 1.0))  # also diagonal in two axes, +-0 in the third
    assert np.signbit(dirs).sum() > 12
    origins = box_points(soup, rng, 200, grow=0.1)
    # half of the origins on triangle vertices: rays along the axes graze shared edges
    origins[:100] = soup.tri_vertices[rng.integers(0, soup.num_triangles, 100), rng.integers(0, 3, 100)]
    o, d = every_origin_every_dir(origins, dirs)
    for any_hit in (False, True):
        check(soup, o, d, traversal, any_hit=any_hit)


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_origins_on_split_planes(soup, traversal):
    accel = build_cached(soup, "kdtree")
    words = accel.arrays["nodes"].numpy().reshape(-1, 2)
    splits = accel.arrays["nodes"].numpy().view(np.float32).reshape(-1, 2)[:, 0]
    inner = np.flatnonzero((words[:, 0] & 3) != 3)
    rng = np.random.default_rng(RNG_SEED)
    pick = inner[rng.integers(0, len(inner), 800)]
    o = box_points(soup, rng, len(pick), grow=0.0)
    axis = words[pick, 0] & 3
    o[np.arange(len(pick)), axis] = splits[pick]  # exactly on the stored (quantised) plane
    d = random_dirs(rng, len(pick))
    # a third parallel to the plane (component exactly +-0), a third perpendicular
    third = len(pick) // 3
    d[np.arange(third), axis[:third]] = np.where(rng.random(third) < 0.5, 0.0, -0.0)
    perp = np.zeros((third, 3), np.float32)
    perp[np.arange(third), axis[third:2 * third]] = np.where(rng.random(third) < 0.5, 1.0, -1.0)
    d[third:2 * third] = perp
    for any_hit in (False, True):
        check(soup, o, d, traversal, any_hit=any_hit)


# ---------------------------------------------------------------- degenerate input
def slivers_scene():
    return make_scene("slivers", seed=0, n=600)


def flat_scene():
    return make_scene("flat", seed=0, res=24)


@pytest.mark.parametrize("make", [identical_triangles, slivers_scene, flat_scene], ids=["identical", "slivers", "flat"])
@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_degenerate_scenes(make, traversal):
    scene = make()
    accel = build_cached(scene, "kdtree", traversal=traversal)
    assert accel.stats["depth"] <= accel.stats["max_depth"]
    assert accel.stats["references"] <= 8.0 * scene.num_triangles
    rng = np.random.default_rng(RNG_SEED)
    o, d = aimed_and_random_rays(scene, rng, 1500, min_extent=BOX_MIN_EXTENT)
    for any_hit in (False, True):
        hits, _ = check(scene, o, d, traversal, any_hit=any_hit)
    assert hits.hit.sum() > 0


# ---------------------------------------------------------------- user kernels
@wp.kernel
def user_kernel(h: K.KdTree, origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                out_t: wp.array(dtype=float), out_prim: wp.array(dtype=int), out_occluded: wp.array(dtype=int)):
    i = wp.tid()
    hit = K.kdtree_closest_hit(h, origins[i], directions[i], 0.0, 1.0e30)
    out_t[i] = hit.t
    out_prim[i] = hit.prim
    occ = K.kdtree_any_hit(h, origins[i], directions[i], 0.0, 1.0e30)
    out_occluded[i] = wp.where(occ.prim >= 0, 1, 0)


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_user_kernel_calls_the_queries(soup, traversal):
    accel = build_cached(soup, "kdtree", traversal=traversal)
    rng = np.random.default_rng(RNG_SEED)
    n = 500
    o = box_points(soup, rng, n)
    d = random_dirs(rng, n)
    t = wp.empty(n, dtype=float)
    prim = wp.empty(n, dtype=int)
    occ = wp.empty(n, dtype=int)
    wp.launch(user_kernel, n, [accel.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), t, prim, occ])
    ref = accel.trace(o, d)
    assert np.array_equal(prim.numpy(), ref.prim)
    assert np.array_equal(t.numpy()[ref.hit], ref.t[ref.hit])
    assert np.array_equal(occ.numpy() == 1, ref.hit)


def lattice_quads(n=6):
    """Axis-aligned unit squares in the planes x, y, z = i / 8 (dyadic: bin boundaries and the
    stored splits coincide with them, so in-plane and touching triangles meet the splits)."""
    v, f = [], []
    for axis in range(3):
        for i in range(n + 1):
            for j in range(n):
                for k in range(n):
                    q = np.zeros((4, 3), np.float32)
                    u, w = (axis + 1) % 3, (axis + 2) % 3
                    q[:, axis] = i / 8
                    q[:, u] = np.array([j, j + 1, j + 1, j]) / 8
                    q[:, w] = np.array([k, k, k + 1, k + 1]) / 8
                    b = len(v) * 4
                    v.append(q)
                    f += [[b, b + 1, b + 2], [b, b + 2, b + 3]]
    return wa.Scene(np.concatenate(v), np.array(f, np.int32), name="lattice quads")


@pytest.mark.parametrize("traversal,clip", [("stack", False), ("restart", False), ("stack", True)])
def test_triangles_in_split_planes(traversal, clip):
    scene = lattice_scene()
    accel = build_cached(scene, "kdtree", traversal=traversal, clip=clip)
    w = accel.arrays["nodes"].numpy().reshape(-1, 2)
    s = accel.arrays["nodes"].numpy().view(np.float32).reshape(-1, 2)[:, 0]
    inner = (w[:, 0] & 3) != 3
    planes = np.arange(7) / 8
    assert np.isin(s[inner], planes).sum() > 0  # some splits lie exactly in triangle planes
    rng = np.random.default_rng(RNG_SEED)
    n = 1500
    o = box_points(scene, rng, n, grow=0.2)
    o[: n // 2, 0] = rng.integers(0, 7, n // 2) / 8  # origins in the planes
    d = random_dirs(rng, n)
    d[: n // 4, 0] = 0.0  # rays inside the planes
    for any_hit in (False, True):
        check(scene, o, d, traversal, any_hit=any_hit, clip=clip)


# ---------------------------------------------------------------- issue 9: rounding, planes, far views
VARIANTS = [pytest.param(p, id=name) for name, p in wa.accel._REGISTRY["kdtree"].variants()]


@wp.kernel
def direct_kernel(h: K.KdTree, origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                  tmaxs: wp.array(dtype=float), any_hit: int, out_t: wp.array(dtype=float),
                  out_prim: wp.array(dtype=int)):
    """A user kernel: the @wp.func queries with the caller's (unscaled) directions."""
    i = wp.tid()
    if any_hit != 0:
        hit = K.kdtree_any_hit(h, origins[i], directions[i], 0.0, tmaxs[i])
    else:
        hit = K.kdtree_closest_hit(h, origins[i], directions[i], 0.0, tmaxs[i])
    out_t[i] = hit.t
    out_prim[i] = hit.prim


def direct(accel, o, d, tmax=np.inf, any_hit=False):
    n = len(o)
    t = wp.empty(n, dtype=float)
    prim = wp.empty(n, dtype=int)
    tm = np.broadcast_to(np.asarray(tmax, np.float32), (n,)).copy()
    wp.launch(direct_kernel, n, [accel.handle, wp.array(np.asarray(o, np.float32), dtype=wp.vec3),
                                 wp.array(np.asarray(d, np.float32), dtype=wp.vec3), wp.array(tm, dtype=float),
                                 int(any_hit), t, prim])
    return t.numpy(), prim.numpy()


def point_triangle_distance(p, tri):
    """Euclidean distance (float64) from point p to the triangle tri (3, 3)."""
    a, b, c = tri
    n = np.cross(b - a, c - a)
    nn = float(n @ n)
    if nn > 0.0:
        q = p - (float((p - a) @ n) / nn) * n
        u = float(np.cross(b - q, c - q) @ n) / nn
        v = float(np.cross(c - q, a - q) @ n) / nn
        if u >= 0.0 and v >= 0.0 and u + v <= 1.0:
            return float(np.linalg.norm(p - q))

    def seg(x, y):
        e = y - x
        ee = float(e @ e)
        s = 0.0 if ee == 0.0 else min(1.0, max(0.0, float((p - x) @ e) / ee))
        return float(np.linalg.norm(p - (x + s * e)))

    return min(seg(a, b), seg(b, c), seg(c, a))


def grazing_excuse(scene, o, d, t, prim):
    """True where brute force's t puts the hit point farther from its own triangle than the
    traversal pad assumes (half of kernels/kdtree.py's PAD_REL * (|scene| + |o|)): a grazing ray that
    the float32 inside test passed beside the triangle, whose plane-equation t no box around the
    triangle can contain. Only there may the kd-tree report another (its own consistent) t."""
    mag = float(np.abs(scene.tri_vertices).max())
    tv = scene.tri_vertices.astype(np.float64)
    out = np.zeros(len(t), bool)
    for i in range(len(t)):
        p = o[i].astype(np.float64) + float(t[i]) * d[i].astype(np.float64)
        tol = 2.0**-20 * (mag + float(np.abs(o[i]).max()))
        out[i] = point_triangle_distance(p, tv[prim[i]]) > tol
    return out


def assert_as_brute_force(scene, o, d, params, tmin=0.0, tmax=np.inf, any_hits=(False, True)):
    """What the kd-tree's own triangle test finds: the same hit/miss as brute force, for closest hits
    the same t (bit for bit; the one excuse: brute force's t is a grazing ray's plane distance far
    from its triangle, see grazing_excuse) and no oracle-confirmed error. Returns the closest Hits."""
    out = None
    for any_hit in any_hits:
        cmp, hits = check_against(scene, "kdtree", o, d, tmin, tmax, any_hit=any_hit, **params)
        ref = build_cached(scene, "brute_force").trace(o, d, tmin, tmax, any_hit=any_hit)
        assert cmp.ours_wrong == 0, f"{params} any_hit={any_hit}: oracle-confirmed errors {cmp}"
        lost = np.flatnonzero(ref.hit & ~hits.hit)
        assert lost.size == 0, f"{params} any_hit={any_hit}: {lost.size} hits of brute force lost, rays {lost[:8]}"
        extra = np.flatnonzero(hits.hit & ~ref.hit)
        assert extra.size == 0, f"{params} any_hit={any_hit}: {extra.size} hits brute force does not find"
        if not any_hit:
            dt = np.flatnonzero(hits.hit & (hits.t != ref.t))
            dt = dt[~grazing_excuse(scene, o[dt], d[dt], ref.t[dt], ref.prim[dt])]
            assert dt.size == 0, f"{params}: t differs from brute force on rays {dt[:8]}"
            out = hits
    return out


def tagged_planes(accel):
    planes = accel.planes()
    w = accel.arrays["nodes"].numpy().reshape(-1, 2)
    f = w.view(np.float32)[:, 0]
    inner = (w[:, 0] & 3) != 3
    for k in range(3):
        want = np.unique(f[inner & ((w[:, 0] & 3) == k)])
        assert planes[k].dtype == np.float32 and np.array_equal(planes[k], want)
    return planes


def test_variants_and_planes(soup):
    cls = wa.accel._REGISTRY["kdtree"]
    v = cls.variants()
    assert v[0] == ("default", {})
    assert len({name for name, _ in v}) == len(v)
    assert {"traversal": "restart"} in [p for _, p in v]
    assert {"clip": False} in [p for _, p in v]
    for _, params in v:
        accel = build_cached(soup, "kdtree", **params)
        planes = tagged_planes(accel)
        assert sum(len(p) for p in planes) <= accel.stats["nodes"] - accel.stats["leaves"]  # unique per axis
        assert all(len(p) > 0 for p in planes)


@pytest.mark.parametrize("params", VARIANTS)
def test_rays_in_split_planes_of_a_closed_box(params):
    """Issue 9 bug 1: origins exactly on the stored split planes (and on the box faces) with the
    direction component of that axis exactly +-0, in a closed tessellated box: every ray hits, as
    brute force does (the traversal visits both children of a plane the ray lies in)."""
    from warp_accel.scenes.procedural import box_mesh

    v, f = box_mesh([0, 0, 0], [4, 4, 4], res=(4, 4, 4), inward=True)
    scene = wa.Scene(v.astype(np.float32), f.astype(np.int32), name="box4")
    accel = build_cached(scene, "kdtree", **params)
    planes = tagged_planes(accel)
    rng = np.random.default_rng(RNG_SEED)
    o_list, d_list = [], []
    for a in range(3):
        for x in np.concatenate([planes[a], np.float32([0.0, 4.0])]):
            n = 12
            o = rng.uniform(0.0, 4.0, (n, 3)).astype(np.float32)
            o[: n // 3] = np.round(o[: n // 3])  # on lattice edges / vertices too
            o[:, a] = x
            d = random_dirs(rng, n)
            d[:, a] = np.where(rng.random(n) < 0.5, 0.0, -0.0)
            d[: n // 4] = 0.0
            d[np.arange(n // 4), (a + 1) % 3] = rng.choice([-1.0, 1.0], n // 4)
            o_list.append(o)
            d_list.append(d)
    # issue 9's example: an origin on the upper and on the lower face, direction (0, -1, 0)
    o_list.append(np.float32([[4, 2, 2], [0, 2, 2]]))
    d_list.append(np.float32([[0, -1, 0]] * 2))
    o = np.concatenate(o_list)
    d = np.concatenate(d_list)
    hits = assert_as_brute_force(scene, o, d, params)
    assert hits.hit.all(), f"{int((~hits.hit).sum())} rays escaped a closed box"
    np.testing.assert_array_equal(hits.t[-2:], np.float32([2.0, 2.0]))


@pytest.fixture(scope="module")
def icosphere4():
    import trimesh

    m = trimesh.creation.icosphere(4)
    return wa.Scene(m.vertices.astype(np.float32), m.faces.astype(np.int32), name="icosphere4")


@pytest.mark.parametrize("params", VARIANTS)
def test_split_at_zero_origin_at_zero(params, icosphere4):
    """Issue 9 bug 2: a split plane at 0 (stored as a denormal: the axis tag in the low mantissa
    bits) and origins with a coordinate exactly 0; with |d| >= 2 the plane distance underflows to 0.
    From the centre of the closed sphere nothing escapes, through accel.trace and through a user
    kernel with the unscaled directions."""
    accel = build_cached(icosphere4, "kdtree", **params)
    planes = tagged_planes(accel)
    assert any(((p != 0) & (np.abs(p) < 1e-37)).any() for p in planes), "no denormal split: the test lost its case"
    bf = build_cached(icosphere4, "brute_force")
    o1 = np.zeros((1, 3), np.float32)
    d1 = np.float32([[0.3, 2, 0.2]])
    t_ref = bf.trace(o1, d1).t
    assert t_ref[0] == pytest.approx(0.4916, abs=1e-4)
    np.testing.assert_array_equal(accel.trace(o1, d1).t, t_ref)
    for k in (1.0, 2.0, 4.0):
        t, _ = direct(accel, o1, d1 * np.float32(k))
        np.testing.assert_array_equal(t * np.float32(k), t_ref)
    rng = np.random.default_rng(RNG_SEED)
    o = np.zeros((1024, 3), np.float32)
    u = random_dirs(rng, 1024)
    u[:64, rng.integers(0, 3)] = 0.0  # some of them lie in the planes through 0 as well
    for length in (1.0, 4.0, 8.0):
        d = (u * np.float32(length)).astype(np.float32)
        hits = assert_as_brute_force(icosphere4, o, d, params)
        assert hits.hit.all(), f"|d| = {length}: {int((~hits.hit).sum())} rays escaped"
        for any_hit in (False, True):
            t, prim = direct(accel, o, d, any_hit=any_hit)
            assert np.isfinite(t).all() and (prim >= 0).all(), f"|d| = {length}, user kernel: rays escaped"
            if not any_hit:
                np.testing.assert_array_equal(t, hits.t)


@pytest.mark.parametrize("params", VARIANTS)
def test_tmax_one_ulp_above_the_hit(params):
    """Issue 9 bug 3: a flat root box and tmax = nextafter(t_hit): the hit is found (closest and
    any-hit, trace and user kernel); tmax = t_hit finds nothing."""
    scene = wa.Scene(np.float32([[3, 1, 4], [4, 1, 4], [4, 2, 4]]), np.int32([[0, 1, 2]]), name="one_triangle")
    o = np.float32([[3.02357, 2.1808002, 1.2199064]])
    d = np.float32([[0.31185856, -0.25610885, 0.9149604]])
    accel = build_cached(scene, "kdtree", **params)
    t_hit = build_cached(scene, "brute_force").trace(o, d).t
    assert np.isfinite(t_hit[0])
    up = np.nextafter(t_hit, np.float32(np.inf))
    for any_hit in (False, True):
        h = accel.trace(o, d, 0.0, up, any_hit=any_hit)
        assert h.hit.all(), f"any_hit={any_hit}: tmax = nextafter(t_hit) lost the hit"
        t, _ = direct(accel, o, d, up, any_hit=any_hit)
        assert np.isfinite(t).all()
        assert not accel.trace(o, d, 0.0, t_hit, any_hit=any_hit).hit.any()
    np.testing.assert_array_equal(accel.trace(o, d, 0.0, up).t, t_hit)


@pytest.fixture(scope="module")
def tiny_sphere():
    import trimesh

    m = trimesh.creation.icosphere(5)
    return wa.Scene((m.vertices * 1e-3).astype(np.float32), m.faces.astype(np.int32), name="tiny_sphere")


@pytest.mark.parametrize("params", VARIANTS)
def test_small_dense_object_from_far(params, tiny_sphere):
    """Issue 9 bug 4: icosphere(5) of radius 1e-3 seen from 1000 (rays aimed at points inside
    triangles) and from 3e6 (along the axes, so that float32 directions still aim at it): the
    kd-tree finds exactly what its triangle test finds (restart lost 404 of 2000 at 1000)."""
    rng = np.random.default_rng(RNG_SEED)
    tv = tiny_sphere.tri_vertices.astype(np.float64)
    n = 300
    pick = rng.integers(0, len(tv), 2 * n)
    target = np.einsum("ij,ijk->ik", rng.dirichlet([1.0, 1.0, 1.0], 2 * n), tv[pick])
    o1 = (target[:n] + random_dirs(rng, n).astype(np.float64) * 1000.0).astype(np.float32)
    axis = rng.integers(0, 3, n)
    o2 = target[n:].copy()
    o2[np.arange(n), axis] += rng.choice([-3e6, 3e6], n)
    o2 = o2.astype(np.float32)
    o = np.concatenate([o1, o2])
    d = (target - o.astype(np.float64)).astype(np.float32)
    hits = assert_as_brute_force(tiny_sphere, o, d, params)
    assert hits.hit[:n].mean() > 0.9 and hits.hit[n:].mean() > 0.9  # the rays do aim at the object


@pytest.mark.parametrize("params", VARIANTS)
def test_origins_ten_thousand_scene_sizes_away(params, room):
    """Issue 11: origins 1e4 scene sizes away (the minimum node width only assumed ~16), aimed at
    points on triangles of the room and of a fine sphere, and the same rays with the direction scaled
    by 2^-40 and 2^40 through a user kernel (unscaled): exactly what brute force finds, t scaling back
    bit for bit (before: t of a farther triangle on 2 of 2000 room rays, 1 sphere ray for restart)."""
    rng = np.random.default_rng(5)
    sphere = sphere4()
    for scene in (room, sphere):
        tv = scene.tri_vertices.astype(np.float64)
        n = 2000
        target = np.einsum("ij,ijk->ik", rng.dirichlet([1.0, 1.0, 1.0], n), tv[rng.integers(0, len(tv), n)])
        o = (target + random_dirs(rng, n).astype(np.float64) * 1e4 * scene.diagonal).astype(np.float32)
        d = (target - o.astype(np.float64)).astype(np.float32)
        hits = assert_as_brute_force(scene, o, d, params)
        assert hits.hit.mean() > 0.9
        accel = build_cached(scene, "kdtree", **params)
        for k in (-40, 40):
            s = np.float32(2.0**k)
            t, prim = direct(accel, o, d * s)
            np.testing.assert_array_equal(np.isfinite(t), hits.hit)
            np.testing.assert_array_equal(t[hits.hit] * s, hits.t[hits.hit])


_sphere4 = []


def sphere4():
    if not _sphere4:
        _sphere4.append(make_scene("sphere", seed=0, subdivisions=4))
    return _sphere4[0]


@pytest.mark.parametrize("any_hit", [False, True])
def test_restart_visits_like_the_stack(room, any_hit):
    """The restart trail re-descends to the leaves in the stack traversal's order: identical t and
    primitive per ray (also any-hit), on rays with zero direction components and on-plane origins."""
    rng = np.random.default_rng(RNG_SEED)
    n = 4000
    o = box_points(room, rng, n, grow=0.2)
    d = random_dirs(rng, n)
    d[: n // 4, 1] = 0.0
    stack = build_cached(room, "kdtree")
    restart = build_cached(room, "kdtree", traversal="restart")
    planes = tagged_planes(stack)
    o[: n // 8, 1] = rng.choice(planes[1], n // 8)
    a = stack.trace(o, d, any_hit=any_hit)
    b = restart.trace(o, d, any_hit=any_hit)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.prim, b.prim)


@pytest.mark.parametrize("scale", [1e-20, 1e20, 1e30])
def test_scene_magnitudes(room, scale):
    """A scene scaled by 1e-20 .. 1e30 builds the same kind of tree (areas and volumes were taken in
    float32 and overflowed: one leaf) and traces exactly like brute force, rays with zero direction
    components included (the 1e30 reciprocal times a pad of 1e25 was inf - inf), at about the cost of
    the unscaled scene."""
    scene = wa.Scene((room.vertices.astype(np.float64) * scale).astype(np.float32), room.faces, name=f"room x{scale:g}")
    rng = np.random.default_rng(RNG_SEED)
    n = 2000
    o1 = box_points(room, rng, n, grow=0.0)
    o = (o1.astype(np.float64) * scale).astype(np.float32)
    d = random_dirs(rng, n)
    d[: n // 3, 0] = 0.0
    d[n // 3: n // 2] *= np.float32(scale)
    for params in ({}, {"traversal": "restart"}):
        accel = build_cached(scene, "kdtree", **params)
        assert accel.stats["nodes"] > 1000
        hits = assert_as_brute_force(scene, o, d, params)
        assert hits.hit.mean() > 0.9
        unscaled = build_cached(room, "kdtree", **params).trace(o1, d)
        assert hits.cost.mean() < 1.5 * unscaled.cost.mean(), (params, hits.cost.mean(), unscaled.cost.mean())
