"""octree: structural invariants (numpy, small scenes), derived and checked parameters, budgets, and
ray-by-ray agreement with brute_force judged by the float64 oracle through wa.compare."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel.kernels import octree as K
from warp_accel.params import BudgetError
from warp_accel.scenes.procedural import make_scene

from conftest import aimed_and_random_rays, build_cached
from test_kdtree import BOX_MIN_EXTENT, box_points, identical_triangles, lattice_scene, random_dirs, tri_box_overlap_np
from test_kdtree import room, soup  # noqa: F401  (the same module fixtures)

RNG_SEED = 23


def check(scene, o, d, any_hit=False, tmin=0.0, tmax=np.inf, **params):
    accel = build_cached(scene, "octree", **params)
    ref = build_cached(scene, "brute_force", triangle_test=params.get("triangle_test", "watertight"))
    hits = accel.trace(o, d, tmin, tmax, any_hit=any_hit)
    assert hits.capped == 0
    ref_hits = ref.trace(o, d, tmin, tmax, any_hit=any_hit)
    cmp = wa.compare(hits, ref_hits, scene, o, d, tmin, tmax, any_hit=any_hit)
    assert cmp.ours_wrong == 0, f"octree {params} oracle-confirmed errors on rays {cmp.ours_wrong_rays[:10]}: {cmp}"
    return hits, ref_hits


# ---------------------------------------------------------------- structure
@pytest.mark.parametrize("which", ["soup", "lattice"])
def test_every_overlapping_triangle_is_referenced(soup, which):
    scene = lattice_scene() if which == "lattice" else soup
    accel = build_cached(scene, "octree")
    tv = scene.tri_vertices
    leaves = accel.leaves()
    assert len(leaves) == accel.stats["leaves"]
    lo0 = np.array(accel.handle.lo)
    hi0 = np.array(accel.handle.hi)
    refs = 0
    found = np.zeros(scene.num_triangles, bool)
    centroids = tv.astype(np.float64).mean(1)
    tlo, thi = tv.min(1), tv.max(1)
    rng = np.random.default_rng(RNG_SEED)
    checked = set(rng.choice(len(leaves), min(len(leaves), 120), replace=False).tolist())
    for li, (lo, hi, prims) in enumerate(leaves):
        assert np.all(lo < hi) and np.all(lo >= lo0) and np.all(hi <= hi0)
        refs += len(prims)
        assert len(prims) > 0  # sparse: no empty leaves are stored
        assert np.all((prims >= 0) & (prims < scene.num_triangles)) and len(np.unique(prims)) == len(prims)
        if li in checked:  # the float64 overlap test on a sample of the leaves (it is slow in numpy)
            near = np.flatnonzero(np.all((tlo <= hi) & (thi >= lo), axis=1))
            missing = np.setdiff1d(near[tri_box_overlap_np(tv[near], lo, hi)], prims)
            assert missing.size == 0, f"leaf {lo}..{hi} lacks triangles {missing[:10]}"
        inside = np.flatnonzero(np.all((centroids >= lo) & (centroids <= hi), axis=1))
        found[inside[np.isin(inside, prims)]] = True
    # only empty children are left out: every triangle's centroid lies in a stored leaf that references it
    assert found.all(), np.flatnonzero(~found)[:10]
    assert refs == accel.stats["references"]
    assert accel.stats["refs_per_triangle"] == pytest.approx(refs / scene.num_triangles)


def test_node_layout_parents_and_stats(soup):
    accel = build_cached(soup, "octree")
    w = accel.arrays["nodes"].numpy().reshape(-1, 2)
    parents = accel.arrays["parents"].numpy()
    assert w.shape[0] == parents.shape[0] == accel.stats["nodes"]
    inner = np.flatnonzero((w[:, 0] & 3) == 0)
    leaf = (w[:, 0] & 3) == 1
    assert np.all(((w[:, 0] & 3) == 0) | leaf)
    assert leaf.sum() == accel.stats["leaves"]
    assert parents[0] == -1
    # every node but the root is the child of exactly one inner node, which is its parent
    kids = []
    for i in inner:
        mask = int(w[i, 0]) >> 2
        assert 0 < mask < 256
        c = [int(w[i, 1]) + q for q in range(bin(mask).count("1"))]
        assert np.all(parents[c] == i)
        kids += c
    assert np.array_equal(np.sort(kids), np.arange(1, w.shape[0]))
    depth, coord, _ = accel._node_info()
    assert depth.max() == accel.stats["depth"] <= accel.stats["max_depth"]
    for i in inner:  # children's coordinates are 2 c + bits, one level down
        c = [int(w[i, 1]) + q for q in range(bin(int(w[i, 0] >> 2)).count("1"))]
        assert np.all(depth[c] == depth[i] + 1) and np.all(coord[c] // 2 == coord[i])
    # leaf lists back to back, level by level
    counts = w[leaf, 0] >> 2
    assert np.array_equal(np.sort(w[leaf, 1]), np.concatenate([[0], np.cumsum(counts[np.argsort(w[leaf, 1])])[:-1]]))
    assert accel.stats["memory_bytes"] == sum(a.size * wp.types.type_size_in_bytes(a.dtype)
                                              for a in {id(a): a for a in accel.arrays.values()}.values())
    for k in ("bounds", "children", "split", "scan", "emit", "sort", "nodes", "assemble"):
        assert k in accel.stats["pass_seconds"]
    again = wa.build(soup, "octree")  # deterministic
    assert np.array_equal(again.arrays["nodes"].numpy(), accel.arrays["nodes"].numpy())
    assert np.array_equal(again.arrays["prims"].numpy(), accel.arrays["prims"].numpy())


def test_parameters_are_derived_from_the_scene(soup):
    small = wa.build(wa.Scene(soup.vertices, soup.faces[:20]), "octree")
    large = build_cached(soup, "octree")
    assert small.stats["max_depth"] < large.stats["max_depth"]
    assert large.stats["leaf_size"] == 5  # floor(5/3 * 3)
    dear = wa.build(soup, "octree", traversal_cost=6.0)
    assert dear.stats["leaf_size"] == 10 and dear.stats["leaves"] < large.stats["leaves"]
    fixed = wa.build(soup, "octree", leaf_size=1, max_depth=3)
    assert fixed.stats["leaf_size"] == 1 and fixed.stats["depth"] <= 3


def test_parameters_are_checked(soup):
    for bad, exc in [({"leaf_size": 0}, ValueError), ({"leaf_size": 2.5}, TypeError),
                     ({"max_depth": int(K.MAX_DEPTH) + 1}, ValueError), ({"max_depth": -1}, ValueError),
                     ({"traversal_cost": 0.0}, ValueError), ({"traversal_cost": "1"}, TypeError),
                     ({"max_memory_bytes": 0}, ValueError)]:
        with pytest.raises(exc, match="octree"):
            wa.build(soup, "octree", **bad)


def test_memory_budget(soup):
    with pytest.raises(BudgetError, match="max_memory_bytes"):
        wa.build(soup, "octree", max_memory_bytes=10_000)  # refused before any kernel runs
    full = build_cached(soup, "octree")
    # a budget between the root level and the full tree: the build stops splitting and says so
    budget = 3 * soup.num_triangles * (36 + 24)
    tight = wa.build(soup, "octree", max_memory_bytes=budget)
    assert tight.stats["stopped_by"] == "max_memory_bytes" and full.stats["stopped_by"] is None
    assert tight.stats["depth"] < full.stats["depth"]
    assert tight.stats["memory_bytes"] <= budget
    rng = np.random.default_rng(RNG_SEED)
    check(soup, box_points(soup, rng, 800), random_dirs(rng, 800), max_memory_bytes=budget)


def test_planes_are_the_node_planes(soup):
    accel = build_cached(soup, "octree")
    planes = accel.planes()
    lo = np.array(accel.handle.lo, np.float32)
    hi = np.array(accel.handle.hi, np.float32)
    for a in range(3):
        p = planes[a]
        assert p.dtype == np.float32 and len(p) > 2 and p[0] == lo[a] and p[-1] == hi[a]
    # every leaf face is one of them
    for blo, bhi, _ in accel.leaves():
        for a in range(3):
            assert blo[a] in planes[a] and bhi[a] in planes[a]


# ---------------------------------------------------------------- rays
@pytest.mark.parametrize("triangle_test", ["watertight", "fast"])
@pytest.mark.parametrize("any_hit", [False, True])
def test_random_rays_and_intervals(soup, any_hit, triangle_test):
    rng = np.random.default_rng(RNG_SEED + any_hit)
    n = 2000
    o, d = box_points(soup, rng, n, grow=0.3), random_dirs(rng, n)
    t0 = rng.random(n).astype(np.float32) * 0.05
    t1 = np.where(rng.random(n) < 0.5, np.inf, t0 + 0.05 + 0.5 * rng.random(n)).astype(np.float32)
    hits, _ = check(soup, o, d, any_hit=any_hit, tmin=t0, tmax=t1, triangle_test=triangle_test)
    assert hits.hit.sum() > n // 10


def test_room_camera_and_shadow_rays_end_early(room):
    """Camera rays inside the room: exact, and the early end works (a ray visits a small part of the
    tree; without it the walk would resume every ancestor)."""
    from warp_accel import rays as R

    o, d = R.camera_rays(room, 48, 36, inside=True)
    hits, _ = check(room, o, d)
    assert hits.hit.all()
    nodes = build_cached(room, "octree").stats["nodes"]
    assert np.mean(hits.visits) < 0.02 * nodes, (np.mean(hits.visits), nodes)
    so, sd, stmax, _ = R.shadow_rays(room, hits, o, d, light=R.default_light(room, inside=True))
    check(room, so, sd, any_hit=True, tmax=stmax)


def slivers_scene():
    return make_scene("slivers", seed=0, n=600)


def flat_scene():
    return make_scene("flat", seed=0, res=24)


@pytest.mark.parametrize("make", [identical_triangles, slivers_scene, flat_scene, lattice_scene],
                         ids=["identical", "slivers", "flat", "lattice"])
def test_degenerate_scenes(make):
    scene = make()
    accel = build_cached(scene, "octree")
    assert accel.stats["depth"] <= accel.stats["max_depth"]
    rng = np.random.default_rng(RNG_SEED)
    o, d = aimed_and_random_rays(scene, rng, 1500, min_extent=BOX_MIN_EXTENT)
    for any_hit in (False, True):
        hits, _ = check(scene, o, d, any_hit=any_hit)
    assert hits.hit.sum() > 0


@pytest.mark.parametrize("scale", [1e-20, 1e20])
def test_scene_magnitudes_and_far_origins(room, scale):
    """A scaled room, rays with zero direction components and scaled directions; origins 1e4 scene
    sizes away aimed at triangles: exactly what brute force finds."""
    scene = wa.Scene((room.vertices.astype(np.float64) * scale).astype(np.float32), room.faces, name=f"room x{scale:g}")
    rng = np.random.default_rng(RNG_SEED)
    n = 1500
    o = (box_points(room, rng, n, grow=0.0).astype(np.float64) * scale).astype(np.float32)
    d = random_dirs(rng, n)
    d[: n // 3, 0] = 0.0
    d[n // 3: n // 2] *= np.float32(scale)
    hits, _ = check(scene, o, d)
    assert hits.hit.mean() > 0.9
    tv = scene.tri_vertices.astype(np.float64)
    target = np.einsum("ij,ijk->ik", rng.dirichlet([1.0, 1.0, 1.0], n), tv[rng.integers(0, len(tv), n)])
    far = (target + random_dirs(rng, n).astype(np.float64) * 1e4 * scene.diagonal).astype(np.float32)
    hits, _ = check(scene, far, (target - far.astype(np.float64)).astype(np.float32))
    assert hits.hit.mean() > 0.9
