"""bvh: tree invariants after the build, ray-by-ray agreement with brute_force for every
builder x traversal, degenerate input, signed zeros, and a user kernel calling the query."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from scenes.procedural import make_scene
from warp_accel.kernels import bvh as K

from conftest import build_cached

BUILDERS = ["binned_sah", "sweep_sah", "median"]
TRAVERSALS = ["stackless", "ordered", "heap"]
SEED = 11


def random_dirs(rng, n):
    d = rng.normal(size=(n, 3))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def box_points(scene, rng, n, grow=0.0):
    lo, hi = scene.bounds
    ext = hi - lo
    return (lo - grow * ext + rng.random((n, 3)) * ext * (1 + 2 * grow)).astype(np.float32)


def node_arrays(accel):
    """(lo, hi, skip, first, count) with the leaf encoding (skip = -count) decoded."""
    nodes = accel.arrays["nodes"].numpy()
    raw = nodes["skip"].astype(np.int64)
    leaf = raw < 0
    skip = np.where(leaf, np.arange(len(raw)) + 1, raw)
    count = np.where(leaf, -raw, 0)
    return nodes["lo"], nodes["hi"], skip, nodes["first"].astype(np.int64), count


def check_invariants(accel):
    """Every triangle in exactly one leaf; boxes contain children and leaf triangles; left child =
    i + 1, right child = skip of the left one, skip = i + subtree size; depth and leaf size bounds."""
    scene = accel.scene
    n = scene.num_triangles
    lo, hi, skip, first, count = node_arrays(accel)
    m = len(skip)
    assert m == accel.stats["nodes"]
    order = accel.arrays["prim_idx"].numpy()
    assert np.array_equal(np.sort(order), np.arange(n)), "prim_idx is not a permutation"
    leaves = np.flatnonzero(count > 0)
    covered = np.zeros(n, np.int64)
    for i in leaves:
        covered[first[i]:first[i] + count[i]] += 1
    assert np.all(covered == 1), "leaf ranges must cover every slot exactly once"
    assert count.max() <= accel.param("max_leaf_size")
    # leaf triangles inside leaf boxes (the reordered triangle copy is what the traversal tests)
    tv = scene.tri_vertices[order]  # (n, 3, 3), slot order
    for i in leaves:
        t = tv[first[i]:first[i] + count[i]].reshape(-1, 3)
        assert np.all(t >= lo[i]) and np.all(t <= hi[i]), f"leaf {i} box does not contain its triangles"
    # depth-first structure, walked iteratively from the root
    depth_of = np.zeros(m, np.int64)
    assert skip[0] == m
    assert wp.types.type_size_in_bytes(K.BvhNode) == 32
    for i in range(m):
        if count[i] > 0:
            assert skip[i] == i + 1, f"leaf {i}: skip {skip[i]} != {i + 1}"
            continue
        left, right = i + 1, first[i]
        assert right == skip[left], f"node {i}: right child {right} != skip of left {skip[left]}"
        assert skip[right] == skip[i], f"node {i}: subtree ends differ"
        for c in (left, right):
            assert np.all(lo[c] >= lo[i]) and np.all(hi[c] <= hi[i]), f"node {i} does not contain child {c}"
            depth_of[c] = depth_of[i] + 1
    assert int(depth_of.max()) == accel.stats["depth"]
    assert accel.stats["depth"] <= accel.param("max_depth") <= int(K.STACK_SIZE)
    assert accel.stats["leaves"] == len(leaves)
    # exact memory: the kept arrays
    expect = sum(a.size * wp.types.type_size_in_bytes(a.dtype) for a in accel.arrays.values())
    assert accel.stats["memory_bytes"] == expect


def assert_agrees(scene, origins, dirs, tmin=0.0, tmax=np.inf, **params):
    for any_hit in (False, True):
        accel = build_cached(scene, "bvh", **params)
        ref = build_cached(scene, "brute_force")
        hits = accel.trace(origins, dirs, tmin, tmax, any_hit=any_hit)
        ref_hits = ref.trace(origins, dirs, tmin, tmax, any_hit=any_hit)
        cmp = wa.compare(hits, ref_hits, scene, origins, dirs, tmin, tmax, any_hit=any_hit)
        assert cmp.ref_wrong == 0, cmp
        assert cmp.ours_wrong == 0, f"{params} any_hit={any_hit}: wrong rays {cmp.ours_wrong_rays[:10]}: {cmp}"
        # beyond the oracle's tolerance: hit/miss must match exactly
        assert cmp.hit_miss == 0, f"{params} any_hit={any_hit}: {cmp}"
    return hits


@pytest.fixture(scope="module")
def soup():
    return make_scene("soup", seed=1, n=1500)


@pytest.fixture(scope="module")
def sphere():
    return make_scene("sphere", seed=0, subdivisions=3)


@pytest.fixture(scope="module")
def identical():
    """1000 copies of one triangle: identical boxes and centroids."""
    v = np.array([[0.1, 0.2, 0.3], [0.9, 0.25, 0.35], [0.4, 0.8, 0.3]], np.float32)
    f = np.tile(np.arange(3, dtype=np.int32), (1000, 1))
    return wa.Scene(v, f, name="identical_1000")


@pytest.fixture(scope="module")
def slivers():
    return make_scene("slivers", seed=2, n=600)


@pytest.mark.parametrize("builder", BUILDERS)
def test_invariants(builder, soup, sphere, identical, slivers):
    for scene in (soup, sphere, identical, slivers):
        check_invariants(build_cached(scene, "bvh", builder=builder))


@pytest.mark.parametrize("builder", BUILDERS)
@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_agrees_with_brute_force(builder, traversal, soup):
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 700, grow=0.2)
    d = random_dirs(rng, 700)
    # and finite intervals, as shadow rays have
    tmax = 0.01 + rng.random(700).astype(np.float32) * 0.5
    assert_agrees(soup, o, d, builder=builder, traversal=traversal)
    assert_agrees(soup, o, d, 0.01, tmax, builder=builder, traversal=traversal)


@pytest.mark.parametrize("builder", BUILDERS)
@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_icosphere_from_inside_no_escapes(builder, traversal, sphere):
    v = sphere.vertices.astype(np.float64)
    f = sphere.faces
    c = v.mean(axis=0)
    targets = np.concatenate([v, 0.5 * (v[f[:, 0]] + v[f[:, 1]]), v[f].mean(axis=1)])
    o = np.repeat(c[None], len(targets), 0).astype(np.float32)
    d = (targets - c).astype(np.float32)
    hits = assert_agrees(sphere, o, d, builder=builder, traversal=traversal)
    assert int((hits.prim == -1).sum()) == 0
    closest = build_cached(sphere, "bvh", builder=builder, traversal=traversal).trace(o, d)
    assert int((closest.prim == -1).sum()) == 0, "rays escaped a closed mesh"


@pytest.mark.parametrize("builder", BUILDERS)
def test_degenerate_identical_and_slivers(builder, identical, slivers):
    rng = np.random.default_rng(SEED)
    acc = build_cached(identical, "bvh", builder=builder)
    # identical centroids: the index fallback halves them, so depth ~ log2(1000 / max_leaf)
    assert acc.stats["depth"] <= int(np.ceil(np.log2(1000 / acc.param("max_leaf_size")))) + 1
    o = (np.array([0.45, 0.4, -1.0]) + rng.normal(scale=0.1, size=(300, 3))).astype(np.float32)
    d = np.tile(np.array([0, 0, 1], np.float32), (300, 1))
    for traversal in TRAVERSALS:
        assert_agrees(identical, o, d, builder=builder, traversal=traversal)
    o2 = box_points(slivers, rng, 500, grow=0.1)
    d2 = random_dirs(rng, 500)
    for traversal in TRAVERSALS:
        assert_agrees(slivers, o2, d2, builder=builder, traversal=traversal)


@pytest.mark.parametrize("builder", BUILDERS)
def test_sliced_partition_same_tree(builder, soup, identical):
    """Several partition work items per node (the GPU setting, exercised here on the CPU) give
    the same tree as one."""
    for scene in (soup, identical):
        one = build_cached(scene, "bvh", builder=builder)
        many = wa.build(scene, "bvh", builder=builder, slices=3)
        check_invariants(many)
        for key in ("nodes", "depth", "leaf_size_hist"):
            assert one.stats[key] == many.stats[key]
        assert np.array_equal(one.arrays["prim_idx"].numpy(), many.arrays["prim_idx"].numpy())
        assert np.array_equal(one.arrays["nodes"].numpy(), many.arrays["nodes"].numpy())


def test_depth_bound_and_params(identical, soup):
    # max_depth bounds the tree: SAH splits give way to balanced halving near the limit
    acc = wa.build(soup, "bvh", max_depth=9, max_leaf_size=4)
    check_invariants(acc)
    assert acc.stats["depth"] <= 9
    with pytest.raises(ValueError):
        wa.build(identical, "bvh", max_depth=3, max_leaf_size=8)  # 1000 / 8 needs depth 7
    with pytest.raises(ValueError):
        wa.build(soup, "bvh", max_depth=65)
    with pytest.raises(ValueError):
        wa.build(soup, "bvh", builder="octree")
    with pytest.raises(ValueError):
        wa.build(soup, "bvh", traversal="recursive")
    with pytest.raises(TypeError):
        wa.build(soup, "bvh", cost_ratio="high")
    with pytest.raises(ValueError):
        wa.build(soup, "bvh", bins=1)
    with pytest.raises(ValueError):
        wa.build(soup, "bvh", max_memory_bytes=1000)
    # one triangle: a single leaf
    one = wa.Scene(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]]))
    acc = wa.build(one, "bvh")
    check_invariants(acc)
    assert acc.stats["nodes"] == 1
    h = acc.trace(np.array([[0.2, 0.2, 0.2]], np.float32), np.array([[1, 1, 1]], np.float32))
    assert h.prim[0] == 0


def test_sah_and_stats(soup):
    stats = {b: build_cached(soup, "bvh", builder=b).stats for b in BUILDERS}
    for b, s in stats.items():
        assert s["sah_cost"] > 0 and s["nodes"] == 2 * s["leaves"] - 1
        assert set(s["pass_seconds"]) >= {"eval", "split", "partition", "dfs"}
    # the exact sweep is never worse than the object median in the cost it minimises
    assert stats["sweep_sah"]["sah_cost"] <= stats["median"]["sah_cost"]
    # a larger intersection cost makes smaller leaves
    small = wa.build(soup, "bvh", cost_ratio=4.0).stats["mean_leaf_size"]
    large = wa.build(soup, "bvh", cost_ratio=0.25).stats["mean_leaf_size"]
    assert small < large


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_signed_zero_directions(traversal, soup):
    rng = np.random.default_rng(SEED)
    dirs = []
    for a in range(3):
        for s in (1.0, -1.0):
            for z in (0.0, -0.0):
                d = [z, z, z]
                d[a] = s
                dirs.append(d)
            # two components nonzero, the third +-0
            for z in (0.0, -0.0):
                d = [s * 0.6, s * 0.8, s * 0.6]
                d[a] = z
                dirs.append(d)
    dirs = np.array(dirs, np.float32)
    assert np.signbit(dirs[dirs == 0]).any()
    origins = box_points(soup, rng, 120, grow=0.1)
    o = np.repeat(origins, len(dirs), 0)
    d = np.tile(dirs, (len(origins), 1))
    assert_agrees(soup, o, d, traversal=traversal)


def test_invalid_rays_are_misses(soup):
    acc = build_cached(soup, "bvh")
    o = np.array([[0.5, 0.5, 0.5], [np.nan, 0, 0], [0.5, 0.5, 0.5]], np.float32)
    d = np.array([[0, 0, 0], [1, 0, 0], [np.inf, 0, 0]], np.float32)
    for any_hit in (False, True):
        h = acc.trace(o, d, any_hit=any_hit, validate=False)
        assert np.all(h.prim == -1) and np.all(np.isinf(h.t))


@wp.kernel
def user_closest(handle: K.BvhHandle, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
                 out_t: wp.array(dtype=float), out_prim: wp.array(dtype=int), out_any: wp.array(dtype=int)):
    i = wp.tid()
    h = K.bvh_closest_hit(handle, origins[i], dirs[i], 0.0, 1.0e30)
    out_t[i] = h.t
    out_prim[i] = h.prim
    a = K.bvh_any_hit_stackless(handle, origins[i], dirs[i], 0.0, 1.0e30)
    out_any[i] = a.prim


def test_user_kernel_calls_query(soup):
    rng = np.random.default_rng(SEED)
    acc = build_cached(soup, "bvh")
    o = box_points(soup, rng, 400, grow=0.1)
    d = random_dirs(rng, 400)
    n = len(o)
    t = wp.empty(n, dtype=float)
    prim = wp.empty(n, dtype=int)
    anyp = wp.empty(n, dtype=int)
    wp.launch(user_closest, n, [acc.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), t, prim, anyp])
    ref = acc.trace(o, d)
    assert np.array_equal(prim.numpy(), ref.prim)
    assert np.array_equal(t.numpy(), ref.t)
    assert np.array_equal(anyp.numpy() >= 0, ref.prim >= 0)


def test_heap_fallback_when_full():
    """Big overlapping triangles around the origins: many boxes contain the origin, all entered at
    t = tmin, so the closest-first frontier outgrows the 32-entry heap and subtree walks take over."""
    rng = np.random.default_rng(SEED)
    scene = make_scene("soup", seed=3, n=3000, size=0.45)
    o = (0.5 + rng.normal(scale=0.02, size=(300, 3))).astype(np.float32)
    d = random_dirs(rng, 300)
    tmax = np.concatenate([np.full(150, 1e-3), np.full(150, np.inf)]).astype(np.float32)
    assert_agrees(scene, o, d, 0.0, tmax, traversal="heap", max_leaf_size=1)


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_fast_triangle_test_matches_brute_force_fast(traversal, soup):
    """With triangle_test='fast' the reordered (v0, e1, e2) copy is tested: same hits as brute force."""
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 600, grow=0.2)
    d = random_dirs(rng, 600)
    acc = wa.build(soup, "bvh", traversal=traversal, triangle_test="fast")
    ref = build_cached(soup, "brute_force", triangle_test="fast")
    for any_hit in (False, True):
        h = acc.trace(o, d, any_hit=any_hit)
        r = ref.trace(o, d, any_hit=any_hit)
        assert np.array_equal(h.hit, r.hit)
        if not any_hit:
            assert np.array_equal(h.prim, r.prim) and np.array_equal(h.t, r.t)


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_empty_interval_is_miss(traversal, soup):
    """tmin > tmax (unvalidated) is a miss for closest and any hit."""
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 200)
    d = random_dirs(rng, 200)
    acc = build_cached(soup, "bvh", traversal=traversal)
    for any_hit in (False, True):
        h = acc.trace(o, d, tmin=2.0, tmax=1.0, any_hit=any_hit, validate=False)
        assert np.all(h.prim == -1)
        assert acc.trace(o, d, any_hit=any_hit).hit.any()


def test_build_deterministic(soup, sphere):
    """Two builds of one scene are identical node for node (serial CPU passes, fused partition)."""
    for scene in (soup, sphere):
        for builder in BUILDERS:
            a = wa.build(scene, "bvh", builder=builder)
            b = wa.build(scene, "bvh", builder=builder)
            assert np.array_equal(a.arrays["nodes"].numpy(), b.arrays["nodes"].numpy())
            assert np.array_equal(a.arrays["prim_idx"].numpy(), b.arrays["prim_idx"].numpy())


def test_sweep_then_bins(soup, identical):
    """sweep_sah with few exact-sweep levels: the deeper levels switch to bins (per-level rule)."""
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 500, grow=0.1)
    d = random_dirs(rng, 500)
    for scene in (soup, identical):
        acc = wa.build(scene, "bvh", builder="sweep_sah", sweep_levels=3)
        check_invariants(acc)
    assert_agrees(soup, o, d, builder="sweep_sah", sweep_levels=3)
