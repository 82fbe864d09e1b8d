"""bvh: tree invariants after the build (binary and 4-wide), the 4-wide slab test bit for bit
against geometry.ray_box, ray-by-ray agreement with brute_force for every builder x traversal,
degenerate input, signed zeros, the wide stack bound on deep trees, memory of the kept trees, and
user kernels calling the queries."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel.scenes.procedural import make_scene
from warp_accel.kernels import bvh as K

from conftest import box_points, build_cached, check_against, every_origin_every_dir, random_dirs, signed_zero_dirs

BUILDERS = ["binned_sah", "sweep_sah", "median"]
TRAVERSALS = ["stackless", "ordered", "heap", "wide4"]
BINARY = {"traversal": "ordered"}  # a build that keeps the binary nodes (and only those)
SEED = 11


def node_arrays(accel):
    """(lo, hi, skip, first, count) with the leaf encoding (skip = -count) decoded."""
    nodes = accel.arrays["nodes"].numpy()
    raw = nodes["skip"].astype(np.int64)
    leaf = raw < 0
    skip = np.where(leaf, np.arange(len(raw)) + 1, raw)
    count = np.where(leaf, -raw, 0)
    return nodes["lo"], nodes["hi"], skip, nodes["first"].astype(np.int64), count


def check_invariants(accel):
    """The kept trees' invariants and the exact memory count."""
    assert ("nodes" in accel.arrays) == accel.keeps_binary()
    assert ("wide_nodes" in accel.arrays) == accel.keeps_wide()
    if accel.keeps_binary():
        check_binary(accel)
    if accel.keeps_wide():
        check_wide(accel)
    order = accel.arrays["prim_idx"].numpy()
    assert np.array_equal(np.sort(order), np.arange(accel.scene.num_triangles)), "prim_idx is not a permutation"
    # exact memory: the kept arrays, nothing else
    expect = sum(a.size * wp.types.type_size_in_bytes(a.dtype) for a in accel.arrays.values())
    assert accel.stats["memory_bytes"] == expect


def check_binary(accel):
    """Every triangle in exactly one leaf; boxes contain children and leaf triangles; left child =
    i + 1, right child = skip of the left one, skip = i + subtree size; depth and leaf size bounds."""
    scene = accel.scene
    n = scene.num_triangles
    lo, hi, skip, first, count = node_arrays(accel)
    m = len(skip)
    assert m == accel.stats["nodes"]
    order = accel.arrays["prim_idx"].numpy()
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


def wide_arrays(accel):
    """(lo (m, 4, 3), hi (m, 4, 3), ref (m, 4), count (m, 4)) of the wide nodes, lanes as children."""
    w = accel.arrays["wide_nodes"].numpy()
    lo = np.stack([w["lo_x"], w["lo_y"], w["lo_z"]], axis=-1)
    hi = np.stack([w["hi_x"], w["hi_y"], w["hi_z"]], axis=-1)
    return lo, hi, w["ref"].astype(np.int64), w["count"].astype(np.int64)


def check_wide(accel):
    """The 4-wide tree: 128-byte nodes; used slots first, unused ones with the inverted box; leaf
    references decode to (first, count) with count <= max_leaf_size; every wide node but the root
    referenced exactly once; every slot in exactly one leaf (so every triangle reachable exactly
    once); a child's box contains its node's child boxes or its leaf's triangles; the root box
    contains everything; the stack bound the traversal relies on; the stats."""
    scene = accel.scene
    n = scene.num_triangles
    h = accel.handle
    assert wp.types.type_size_in_bytes(K.Bvh4Node) == 128
    lo, hi, ref, count = wide_arrays(accel)
    m = len(ref)
    assert m == accel.stats["wide_nodes"] == h.num_wnodes >= 1
    used = count >= 0
    for i in range(m):
        k = int(used[i].sum())
        assert k >= 1 and used[i, :k].all(), f"wide node {i}: used slots must come first"
    assert np.all(ref[~used] == -1)
    assert np.all(lo[~used] == np.inf) and np.all(hi[~used] == -np.inf), "unused slots: inverted box"
    assert np.all(lo[used] <= hi[used])
    bits = h.leaf_bits
    leaf = used & (count > 0)
    interior = used & (count == 0)
    assert np.all(ref[leaf] < 0) and np.all(ref[interior] >= 0)
    v = -1 - ref[leaf]
    firsts, counts = v >> bits, (v & ((1 << bits) - 1)) + 1
    assert np.array_equal(counts, count[leaf]), "leaf references decode to their counts"
    assert counts.max() <= accel.param("max_leaf_size")
    assert len(counts) == accel.stats["wide_leaves"]
    covered = np.zeros(n, np.int64)
    for f, c in zip(firsts, counts):
        covered[f:f + c] += 1
    assert np.all(covered == 1), "wide leaves must cover every slot exactly once"
    kids = ref[interior]
    assert np.array_equal(np.sort(kids), np.arange(1, m)), "every wide node but the root is one node's child"
    # boxes: a child box contains what it stands for (the reordered triangles for a leaf)
    tv = scene.tri_vertices[accel.arrays["prim_idx"].numpy()]
    for i, k in zip(*np.nonzero(used)):
        if count[i, k] > 0:
            f, c = (-1 - ref[i, k]) >> bits, count[i, k]
            t = tv[f:f + c].reshape(-1, 3)
            assert np.all(t >= lo[i, k]) and np.all(t <= hi[i, k]), f"wide leaf {i}/{k} misses its triangles"
        else:
            j = ref[i, k]
            u = used[j]
            assert np.all(lo[j][u] >= lo[i, k]) and np.all(hi[j][u] <= hi[i, k]), f"wide node {i}/{k} box"
    root_lo, root_hi = np.array(h.root_lo, np.float32), np.array(h.root_hi, np.float32)
    assert np.all(lo[used] >= root_lo) and np.all(hi[used] <= root_hi)
    assert h.abs_max == max(np.abs(root_lo).max(), np.abs(root_hi).max())
    # the stack bound: entries below each node (its ancestors' other children), top-down
    pend = np.zeros(m, np.int64)
    depth = np.zeros(m, np.int64)
    need = 0
    for i in range(m):  # parents come before their children (allocated when the parent is made)
        k = int(used[i].sum())
        need = max(need, pend[i] + k - 1)
        for c in ref[i][interior[i]]:
            assert c > i
            pend[c] = pend[i] + k - 1
            depth[c] = depth[i] + 1
    assert need == accel.stats["wide_stack_need"] <= int(K.WIDE_STACK_SIZE)
    assert int(depth.max()) == accel.stats["wide_depth"]
    assert accel.stats["wide_sah_cost"] > 0


def assert_agrees(scene, origins, dirs, tmin=0.0, tmax=np.inf, **params):
    for any_hit in (False, True):
        cmp, hits = check_against(scene, "bvh", origins, dirs, tmin, tmax, any_hit=any_hit, **params)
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
        check_invariants(build_cached(scene, "bvh", builder=builder))  # the default: wide only
        check_invariants(build_cached(scene, "bvh", builder=builder, **BINARY))
        both = build_cached(scene, "bvh", builder=builder, traversal="wide4", any_traversal="stackless")
        assert both.keeps_binary() and both.keeps_wide()
        check_invariants(both)


def test_kept_trees_and_memory(soup):
    """Only the trees the selected traversals walk are kept (and counted); both when mixed."""
    wide = build_cached(soup, "bvh")
    binary = build_cached(soup, "bvh", **BINARY)
    both = build_cached(soup, "bvh", traversal="ordered", any_traversal="wide4")
    assert wide.stats["traversal"] == wide.stats["any_traversal"] == "wide4"
    assert "nodes" not in wide.arrays and wide.handle.num_nodes == 0 and not wide.stats["binary_nodes_kept"]
    assert "wide_nodes" not in binary.arrays and binary.handle.num_wnodes == 0 and "wide_nodes" not in binary.stats
    assert set(both.arrays) == {"triangles", "prim_idx", "nodes", "wide_nodes"}
    size = {k: a.size * wp.types.type_size_in_bytes(a.dtype) for k, a in both.arrays.items()}
    assert wide.stats["memory_bytes"] == size["triangles"] + size["prim_idx"] + size["wide_nodes"]
    assert binary.stats["memory_bytes"] == size["triangles"] + size["prim_idx"] + size["nodes"]
    assert size["wide_nodes"] == 128 * wide.stats["wide_nodes"]
    # the same tree underneath: same slots, same wide nodes
    assert np.array_equal(wide.arrays["prim_idx"].numpy(), both.arrays["prim_idx"].numpy())
    assert np.array_equal(wide.arrays["wide_nodes"].numpy(), both.arrays["wide_nodes"].numpy())
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 500, grow=0.2)
    d = random_dirs(rng, 500)
    assert_agrees(soup, o, d, traversal="ordered", any_traversal="wide4")
    assert_agrees(soup, o, d, traversal="wide4", any_traversal="heap")


@wp.kernel
def box4_vs_box(o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), tmin: wp.array(dtype=float),
                tmax: wp.array(dtype=float), nodes: wp.array(dtype=K.Bvh4Node), slack: float,
                wide: wp.array(dtype=wp.vec2), ref: wp.array(dtype=wp.vec2)):
    """Lane k of ray_box4 and ray_box on child box k, for one ray and one node per thread."""
    i = wp.tid()
    ray = K.with_box_slack(K.make_ray(o[i], d[i]), slack)
    node = nodes[i]
    t0, t1 = K.ray_box4(ray, node, tmin[i], tmax[i])
    for k in range(4):
        wide[4 * i + k] = wp.vec2(t0[k], t1[k])
        lo = wp.vec3(node.lo_x[k], node.lo_y[k], node.lo_z[k])
        hi = wp.vec3(node.hi_x[k], node.hi_y[k], node.hi_z[k])
        ref[4 * i + k] = K.ray_box(ray, lo, hi, tmin[i], tmax[i])


def test_ray_box4_is_ray_box_bit_for_bit():
    """The 4-wide slab test gives every lane ray_box's hit decision, and on a hit its t0 and t1 bit
    for bit: random boxes and rays, plus origins exactly on box faces, zero and -0 direction
    components, flat boxes, huge and tiny coordinates, intervals ending on the faces; an unused slot
    (inverted infinite box) always misses."""
    rng = np.random.default_rng(SEED)
    n = 20000
    planes = np.float32([-2.0, -1.0, -0.5, 0.0, 0.25, 1.0, 3.0, 1e-30, -7e-20, 1e20, -3e30])
    c = rng.choice(planes, size=(n, 4, 3, 2))
    c = np.where(rng.random((n, 4, 3, 2)) < 0.5, c, rng.normal(size=(n, 4, 3, 2)) * 2.0).astype(np.float32)
    lo, hi = np.minimum(c[..., 0], c[..., 1]), np.maximum(c[..., 0], c[..., 1])
    flat = rng.random((n, 4, 3)) < 0.1
    hi = np.where(flat, lo, hi)
    o = np.where(rng.random((n, 3)) < 0.4, rng.choice(planes, size=(n, 3)), rng.normal(size=(n, 3)) * 2.0)
    o = o.astype(np.float32)
    on_face = rng.random(n) < 0.3  # origin on a face of lane 0
    ax = rng.integers(0, 3, n)
    o[on_face, ax[on_face]] = np.where(rng.random(on_face.sum()) < 0.5, lo[on_face, 0, ax[on_face]],
                                       hi[on_face, 0, ax[on_face]])
    d = rng.normal(size=(n, 3)).astype(np.float32)
    zero = rng.random((n, 3)) < 0.25
    d[zero] = np.where(rng.random(zero.sum()) < 0.5, 0.0, -0.0)
    d[~np.any(d != 0, axis=1), 0] = 1.0  # valid rays only (the precondition)
    d[rng.random(n) < 0.05] *= np.float32(1e-25)
    tmin = np.where(rng.random(n) < 0.5, 0.0, rng.random(n)).astype(np.float32)
    tmax = np.where(rng.random(n) < 0.4, np.inf, tmin + rng.random(n) * 3.0).astype(np.float32)
    unused = rng.random((n, 4)) < 0.1
    lo[unused], hi[unused] = np.inf, -np.inf
    rec = np.zeros(n, dtype=K.Bvh4Node.numpy_dtype())
    for a, name in enumerate("xyz"):
        rec["lo_" + name] = lo[..., a]
        rec["hi_" + name] = hi[..., a]
    rec["count"] = np.where(unused, -1, 1)
    nodes = wp.array(rec, dtype=K.Bvh4Node)
    for slack in (0.0, 10.0):
        wide = wp.empty(4 * n, dtype=wp.vec2)
        ref = wp.empty(4 * n, dtype=wp.vec2)
        wp.launch(box4_vs_box, n, [wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), wp.array(tmin),
                                   wp.array(tmax), nodes, slack, wide, ref])
        w = wide.numpy().reshape(n, 4, 2)
        r = ref.numpy().reshape(n, 4, 2)
        w_hit = w[..., 0] <= w[..., 1]
        r_hit = r[..., 0] <= r[..., 1]
        assert not w_hit[unused].any(), "an unused slot was hit"
        r_hit[unused] = False  # ray_box has no notion of an unused slot
        assert np.array_equal(w_hit, r_hit)
        assert np.array_equal(w[w_hit].view(np.uint32), r[r_hit].view(np.uint32)), "t0/t1 differ from ray_box"
        assert r_hit.mean() > 0.03 and (~r_hit).mean() > 0.5  # both outcomes well represented
        assert r_hit[zero.any(axis=1)].sum() > 100 and r_hit[on_face].sum() > 100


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
        one = build_cached(scene, "bvh", builder=builder, traversal="wide4", any_traversal="ordered")
        many = wa.build(scene, "bvh", builder=builder, slices=3, traversal="wide4", any_traversal="ordered")
        check_invariants(many)
        for key in ("nodes", "depth", "leaf_size_hist", "wide_nodes"):
            assert one.stats[key] == many.stats[key]
        for key in ("prim_idx", "nodes", "wide_nodes"):
            assert np.array_equal(one.arrays[key].numpy(), many.arrays[key].numpy())


def test_depth_bound_and_params(identical, soup):
    # max_depth bounds the tree: SAH splits give way to balanced halving near the limit
    acc = wa.build(soup, "bvh", max_depth=9, max_leaf_size=4, traversal="wide4", any_traversal="ordered")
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
    for params in ({}, BINARY):
        acc = wa.build(one, "bvh", **params)
        check_invariants(acc)
        assert acc.stats["nodes"] == 1
        for any_hit in (False, True):
            h = acc.trace(np.array([[0.2, 0.2, 0.2]], np.float32), np.array([[1, 1, 1]], np.float32), any_hit=any_hit)
            assert h.prim[0] == 0
    assert acc.stats.get("wide_nodes") is None
    assert wa.build(one, "bvh").stats["wide_nodes"] == 1  # a root node with one leaf
    big = wa.Scene(np.zeros((3, 3), np.float32), np.zeros((40000, 3), np.int32))
    with pytest.raises(ValueError):  # wide leaf references: 31 bits for first slot and count
        wa.build(big, "bvh", max_leaf_size=1 << 16)
    wa.build(big, "bvh", max_leaf_size=1 << 16, **BINARY)  # no wide leaves: fine


def test_sah_and_stats(soup):
    stats = {b: build_cached(soup, "bvh", builder=b).stats for b in BUILDERS}
    for b, s in stats.items():
        assert s["sah_cost"] > 0 and s["nodes"] == 2 * s["leaves"] - 1
        assert set(s["pass_seconds"]) >= {"eval", "split", "partition", "dfs", "collapse"}
        # the collapse: fewer, fuller nodes, a lower SAH cost (a wide visit counted as one binary one)
        assert s["wide_nodes"] < s["nodes"] / 2 and 2.0 < s["wide_mean_children"] <= 4.0
        assert s["wide_depth"] < s["depth"] and s["wide_sah_cost"] < s["sah_cost"]
        assert s["wide_leaves"] <= s["leaves"]
    # the exact sweep is never worse than the object median in the cost it minimises
    assert stats["sweep_sah"]["sah_cost"] <= stats["median"]["sah_cost"]
    # a larger intersection cost makes smaller leaves
    small = wa.build(soup, "bvh", cost_ratio=4.0).stats["mean_leaf_size"]
    large = wa.build(soup, "bvh", cost_ratio=0.25).stats["mean_leaf_size"]
    assert small < large


@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_signed_zero_directions(traversal, soup):
    rng = np.random.default_rng(SEED)
    dirs = signed_zero_dirs(off_axis=(0.6, 0.8, 0.6))  # also two components nonzero, the third +-0
    assert np.signbit(dirs[dirs == 0]).any()
    o, d = every_origin_every_dir(box_points(soup, rng, 120, grow=0.1), dirs)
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
                 out_t: wp.array(dtype=float), out_prim: wp.array(dtype=int), out_any: wp.array(dtype=int),
                 out_bin: wp.array(dtype=int)):
    i = wp.tid()
    h = K.bvh_closest_hit(handle, origins[i], dirs[i], 0.0, 1.0e30)
    out_t[i] = h.t
    out_prim[i] = h.prim
    a = K.bvh_any_hit(handle, origins[i], dirs[i], 0.0, 1.0e30)
    out_any[i] = a.prim
    b = K.bvh_any_hit_stackless(handle, origins[i], dirs[i], 0.0, 1.0e30)
    out_bin[i] = b.prim


def test_user_kernel_calls_query(soup):
    """The default queries on a default build; a query needs a build that keeps its tree (on one
    that does not it returns misses, never reads out of bounds)."""
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 400, grow=0.1)
    d = random_dirs(rng, 400)
    n = len(o)
    for params in ({}, {"traversal": "wide4", "any_traversal": "stackless"}, BINARY):
        acc = build_cached(soup, "bvh", **params)
        t = wp.empty(n, dtype=float)
        prim = wp.empty(n, dtype=int)
        anyp = wp.empty(n, dtype=int)
        binp = wp.empty(n, dtype=int)
        wp.launch(user_closest, n, [acc.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), t, prim,
                                    anyp, binp])
        ref = acc.trace(o, d)
        assert ref.hit.any()
        if not acc.keeps_wide():  # the default queries walk the wide tree: misses without it
            assert np.all(prim.numpy() == -1) and np.all(np.isinf(t.numpy())) and np.all(anyp.numpy() == -1)
        else:
            assert np.array_equal(prim.numpy(), ref.prim)
            assert np.array_equal(t.numpy(), ref.t)
            assert np.array_equal(anyp.numpy() >= 0, ref.prim >= 0)
        if acc.keeps_binary():
            assert np.array_equal(binp.numpy() >= 0, ref.prim >= 0)
        else:
            assert np.all(binp.numpy() == -1)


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
            a = wa.build(scene, "bvh", builder=builder, traversal="wide4", any_traversal="ordered")
            b = wa.build(scene, "bvh", builder=builder, traversal="wide4", any_traversal="ordered")
            for key in ("nodes", "wide_nodes", "prim_idx"):
                assert np.array_equal(a.arrays[key].numpy(), b.arrays[key].numpy())


def test_sweep_then_bins(soup, identical):
    """sweep_sah with few exact-sweep levels: the deeper levels switch to bins (per-level rule)."""
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 500, grow=0.1)
    d = random_dirs(rng, 500)
    for scene in (soup, identical):
        acc = wa.build(scene, "bvh", builder="sweep_sah", sweep_levels=3, traversal="wide4", any_traversal="ordered")
        check_invariants(acc)
    assert_agrees(soup, o, d, builder="sweep_sah", sweep_levels=3)


def chain_scene(n=70, ratio=1.6):
    """Pairs of triangles at geometrically growing distances and sizes along x: the SAH peels one
    pair off per level, so every spine node of the binary tree has a small sibling subtree, the
    wide nodes along the spine have several children each, and the stack the wide traversal may
    need grows by up to 3 a level: the collapse's stack bound binds (it opens fewer children)."""
    v, f = [], []
    for i in range(n):
        x = ratio ** i
        s = 0.3 * x
        for j in range(2):
            y = j * 0.5 * x
            b = len(v)
            v += [[x, y, 0.0], [x + s, y + s, 0.0], [x, y + s, s]]
            f.append([b, b + 1, b + 2])
    return wa.Scene(np.array(v, np.float32), np.array(f, np.int32), name="chain")


def test_deep_tree_keeps_the_wide_stack_bound():
    """Where the traversal stack would overflow, the collapse opens fewer children: the stack need
    stays within WIDE_STACK_SIZE, and the queries agree with brute force on rays that enter every
    box of the spine."""
    scene = chain_scene()
    acc = wa.build(scene, "bvh", max_leaf_size=1, traversal="wide4", any_traversal="ordered")
    check_invariants(acc)
    assert 40 < acc.stats["wide_stack_need"] <= int(K.WIDE_STACK_SIZE)
    rng = np.random.default_rng(SEED)
    o = np.concatenate([box_points(scene, rng, 300, grow=0.05),
                        np.float32([-1.0, 0.0, 0.0]) + rng.random((200, 3)).astype(np.float32) * [0, 0.3, 0.3]])
    d = np.concatenate([random_dirs(rng, 300),
                        np.float32([1.0, 0.0, 0.0]) + rng.normal(size=(200, 3)).astype(np.float32) * 1e-3])
    tmax = np.where(rng.random(500) < 0.5, np.inf, rng.random(500) * 1e6).astype(np.float32)
    assert_agrees(scene, o, d, max_leaf_size=1, traversal="wide4")
    assert_agrees(scene, o, d, 0.0, tmax, max_leaf_size=1, traversal="wide4")
