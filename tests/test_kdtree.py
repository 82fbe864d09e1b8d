"""kdtree: structural invariants (numpy, small scenes) and ray-by-ray agreement with brute_force
for both traversals, judged by the float64 oracle through wa.compare."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from scenes.procedural import make_scene
from warp_accel.kernels import kdtree as K
from warp_accel.kernels.geometry import Hit  # noqa: F401  (the user kernel's return type)

from conftest import build_cached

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


def random_dirs(rng, n):
    d = rng.normal(size=(n, 3))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def box_points(scene, rng, n, grow=0.1):
    lo, hi = scene.bounds
    ext = np.maximum(hi - lo, 1e-3)
    return (lo - grow * ext + rng.random((n, 3)) * ext * (1 + 2 * grow)).astype(np.float32)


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
    assert accel.stats["duplication"] == pytest.approx(refs / soup.num_triangles)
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
    dirs = []
    for a in range(3):
        for s in (1.0, -1.0):
            for z in (0.0, -0.0):
                d = [z, z, z]
                d[a] = s
                dirs.append(d)
                d2 = [s, s, s]
                d2[a] = z  # diagonal in the other two axes, +-0 in this one
                dirs.append(d2)
    dirs = np.array(dirs, np.float32)
    assert np.signbit(dirs).sum() > 12
    origins = box_points(soup, rng, 200, grow=0.1)
    # half of the origins on triangle vertices: rays along the axes graze shared edges
    origins[:100] = soup.tri_vertices[rng.integers(0, soup.num_triangles, 100), rng.integers(0, 3, 100)]
    o = np.repeat(origins, len(dirs), 0)
    d = np.tile(dirs, (len(origins), 1))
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
    n = 1500
    o = box_points(scene, rng, n, grow=0.5)
    target = box_points(scene, rng, n, grow=0.0)
    d = np.where(rng.random((n, 1)) < 0.5, target - o, random_dirs(rng, n)).astype(np.float32)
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
