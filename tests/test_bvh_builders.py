"""bvh construction principles beside the top-down SAH builder: bottom-up PLOC clustering and
subtree reinsertion (after any builder). Both end in the same depth-first layout, so every traversal,
the 4-wide collapse and the refit run on them: tree invariants (every triangle in one leaf, child
boxes inside parents, depth bound), ray-by-ray agreement with brute force on small procedural and
real scenes, the SAH cost (tree_sah_cost) the reinsertion must not raise, the iteration cap and
depth fallbacks, parameter checks, determinism."""

import os

import numpy as np
import pytest

import warp_accel as wa
from warp_accel import rays as R
from warp_accel.kernels import bvh as K

from conftest import build_cached
from test_bvh import (BINARY, SEED, TRAVERSALS, assert_agrees, box_points, chain_scene, check_invariants,  # noqa: F401
                      identical, random_dirs, slivers, soup, sphere)

PLOC = {"builder": "ploc"}
# builds that exercise the new code paths, with both trees kept (wide4 closest, stackless any-hit)
CASES = {
    "ploc": PLOC,
    "ploc-reinsert": {"builder": "ploc", "reinsert_passes": 2},
    "binned_sah-reinsert": {"reinsert_passes": 2},
    "sweep_sah-reinsert": {"builder": "sweep_sah", "reinsert_passes": 1, "reinsert_batch": 0.2},
}
BOTH = {"traversal": "wide4", "any_traversal": "stackless"}


@pytest.mark.parametrize("case", CASES)
def test_invariants(case, soup, sphere, identical, slivers):
    for scene in (soup, sphere, identical, slivers):
        acc = build_cached(scene, "bvh", **CASES[case], **BOTH)
        assert acc.keeps_binary() and acc.keeps_wide()
        check_invariants(acc)  # permutation, leaf cover, boxes nest, depth, wide tree, exact memory
        s = acc.stats
        assert s["nodes"] == 2 * s["leaves"] - 1
        assert s["tree_sah_cost"] == s["build_tree_sah_cost"] > 0


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("traversal", TRAVERSALS)
def test_agrees_with_brute_force(case, traversal, soup, sphere):
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 500, grow=0.2)
    d = random_dirs(rng, 500)
    tmax = 0.01 + rng.random(500).astype(np.float32) * 0.5
    assert_agrees(soup, o, d, traversal=traversal, **CASES[case])
    assert_agrees(soup, o, d, 0.01, tmax, traversal=traversal, **CASES[case])
    # from inside a closed mesh: no ray escapes
    c = sphere.vertices.mean(axis=0)
    o2 = np.repeat(c[None], 300, 0).astype(np.float32)
    hits = assert_agrees(sphere, o2, random_dirs(rng, 300), traversal=traversal, **CASES[case])
    assert int((hits.prim == -1).sum()) == 0


def test_degenerate_scenes_agree(identical, slivers):
    rng = np.random.default_rng(SEED)
    o = (np.array([0.45, 0.4, -1.0]) + rng.normal(scale=0.1, size=(200, 3))).astype(np.float32)
    d = np.tile(np.array([0, 0, 1], np.float32), (200, 1))
    o2 = box_points(slivers, rng, 300, grow=0.1)
    d2 = random_dirs(rng, 300)
    for case in (CASES["ploc-reinsert"], CASES["binned_sah-reinsert"]):
        for traversal in ("stackless", "wide4"):
            assert_agrees(identical, o, d, traversal=traversal, **case)
            assert_agrees(slivers, o2, d2, traversal=traversal, **case)


def real_scene(name):
    path = os.path.join(wa.scenes_dir(), name + ".ply")
    assert os.path.exists(path), f"shared scene {path} missing (set WARP_ACCEL_SCENES)"
    return wa.load_scene(path)


@pytest.mark.parametrize("name,inside", [("utah_teapot", False), ("cornell_box_original", True)])
def test_real_scenes_agree_with_brute_force(name, inside):
    """An object and an interior: camera rays and the diffuse bounces off their hits, ray by ray."""
    scene = real_scene(name)
    o, d = R.camera_rays(scene, 16, 12, inside=inside)
    h = build_cached(scene, "brute_force").trace(o, d)
    do, dd, _ = R.diffuse_rays(scene, h, o, d, seed=3)
    for case in (PLOC, CASES["ploc-reinsert"], CASES["binned_sah-reinsert"]):
        for traversal in ("stackless", "wide4"):
            for rays in ((o, d), (do, dd)):
                assert_agrees(scene, *rays, traversal=traversal, **case)
        check_invariants(build_cached(scene, "bvh", **case, **BOTH))


def test_reinsertion_lowers_the_sah_cost(soup, sphere):
    """The reinsertion never raises the tree's SAH cost (tree_sah_cost of the binary tree), it moves
    subtrees, and more passes are no worse; PLOC's tree is in the same range as the SAH build's."""
    for scene in (soup, sphere):
        base = build_cached(scene, "bvh", **BINARY)
        opt = build_cached(scene, "bvh", reinsert_passes=4, reinsert_batch=0.2, **BINARY)
        assert opt.stats["sah_cost_before_reinsert"] == pytest.approx(base.stats["sah_cost"], rel=1e-6)
        assert opt.stats["tree_sah_cost"] <= base.stats["tree_sah_cost"] * (1 + 1e-5)
        ploc = build_cached(scene, "bvh", builder="ploc", **BINARY)
        ploc_opt = build_cached(scene, "bvh", builder="ploc", reinsert_passes=4, reinsert_batch=0.2, **BINARY)
        assert ploc_opt.stats["reinsert_moved"] > 0
        assert ploc_opt.stats["tree_sah_cost"] <= ploc.stats["tree_sah_cost"] * (1 + 1e-5)
        assert 0.5 < ploc.stats["tree_sah_cost"] / base.stats["tree_sah_cost"] < 2.0
        for acc in (opt, ploc_opt):
            assert set(acc.stats["pass_seconds"]) >= {"reinsert", "emit"}
            assert acc.stats["reinsert_passes"] == 4
    s = build_cached(soup, "bvh", builder="ploc", **BINARY).stats
    assert {"ploc", "morton", "emit"} <= set(s["pass_seconds"])
    assert np.ceil(np.log2(soup.num_triangles)) <= s["ploc_iterations"] <= s["ploc_max_iterations"]
    assert s["ploc_paired_iterations"] == 0


def test_iteration_cap_pairs_off(soup):
    """ploc_max_iterations=0: every pass pairs clusters by position (a balanced tree over the Morton
    order), still a valid tree; a small cap switches part way."""
    rng = np.random.default_rng(SEED)
    o = box_points(soup, rng, 300, grow=0.2)
    d = random_dirs(rng, 300)
    for cap in (0, 3):
        acc = wa.build(soup, "bvh", builder="ploc", ploc_max_iterations=cap, **BOTH)
        check_invariants(acc)
        s = acc.stats
        assert s["ploc_iterations"] - s["ploc_paired_iterations"] == cap
        if cap == 0:  # halving from n clusters to one
            assert s["ploc_paired_iterations"] == int(np.ceil(np.log2(soup.num_triangles)))
        else:
            assert s["ploc_paired_iterations"] > 0
        assert_agrees(soup, o, d, builder="ploc", ploc_max_iterations=cap, traversal="stackless")


def test_depth_bound_falls_back_to_halving():
    """The chain scene clusters into a spine ~ one level per pair, deeper than max_depth: the emit
    halves the deep subtrees by index, so the depth bound holds and the queries stay exact."""
    scene = chain_scene()
    rng = np.random.default_rng(SEED)
    o = np.concatenate([box_points(scene, rng, 300, grow=0.05),
                        np.float32([-1.0, 0.0, 0.0]) + rng.random((200, 3)).astype(np.float32) * [0, 0.3, 0.3]])
    d = np.concatenate([random_dirs(rng, 300),
                        np.float32([1.0, 0.0, 0.0]) + rng.normal(size=(200, 3)).astype(np.float32) * 1e-3])
    depths = {}
    for params, extra in (({"max_leaf_size": 2}, {}), ({"max_leaf_size": 2, "max_depth": 7}, {"reinsert_passes": 2})):
        acc = wa.build(scene, "bvh", builder="ploc", **params, **extra, **BOTH)
        check_invariants(acc)
        depths[acc.param("max_depth")] = acc.stats["depth"]
        assert_agrees(scene, o, d, builder="ploc", traversal="stackless", **params, **extra)
        assert_agrees(scene, o, d, builder="ploc", traversal="wide4", **params, **extra)
    # the bound binds: with the default max_depth the tree is deeper than 7, with max_depth=7 it is 7
    assert depths[48] > 7 and depths[7] <= 7


def test_params_checked(soup):
    for bad in ({"ploc_radius": 0}, {"ploc_radius": 257}, {"ploc_max_iterations": -1}, {"reinsert_passes": -1},
                {"reinsert_passes": 65}, {"reinsert_batch": 0.0}, {"reinsert_batch": 1.5}, {"builder": "lbvh"}):
        with pytest.raises(ValueError):
            wa.build(soup, "bvh", **bad)
    with pytest.raises(TypeError):
        wa.build(soup, "bvh", builder="ploc", ploc_radius=2.5)
    with pytest.raises(ValueError):  # the budget covers the pointer tree before anything is allocated
        wa.build(soup, "bvh", builder="ploc", max_memory_bytes=1000)
    acc = build_cached(soup, "bvh", builder="ploc")
    assert acc.build_bytes_estimate() > build_cached(soup, "bvh").build_bytes_estimate()
    one = wa.Scene(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]]))
    for params in (PLOC, {"builder": "ploc", "reinsert_passes": 3}, {"reinsert_passes": 1}):
        acc = wa.build(one, "bvh", **params, **BOTH)
        check_invariants(acc)
        assert acc.stats["nodes"] == 1
        h = acc.trace(np.array([[0.2, 0.2, 0.2]], np.float32), np.array([[1, 1, 1]], np.float32))
        assert h.prim[0] == 0


def test_deterministic_and_refit(soup):
    """Two builds are identical node for node; the refit walks the emitted tree like any other."""
    a = wa.build(soup, "bvh", builder="ploc", reinsert_passes=2, **BOTH)
    b = wa.build(soup, "bvh", builder="ploc", reinsert_passes=2, **BOTH)
    for key in ("nodes", "wide_nodes", "prim_idx"):
        assert np.array_equal(a.arrays[key].numpy(), b.arrays[key].numpy())
    moved = soup.vertices + np.float32(0.01) * np.sin(soup.vertices * 7).astype(np.float32)
    a.refit(moved)
    check_invariants(a)
    fresh = wa.Scene(moved, soup.faces)
    rng = np.random.default_rng(SEED)
    o = box_points(fresh, rng, 300, grow=0.2)
    d = random_dirs(rng, 300)
    ref = wa.build(fresh, "brute_force")
    for any_hit in (False, True):
        cmp = wa.compare(a.trace(o, d, any_hit=any_hit), ref.trace(o, d, any_hit=any_hit), fresh, o, d,
                         any_hit=any_hit)
        assert cmp.ours_wrong == 0 and cmp.hit_miss == 0, cmp
    assert int(K.STACK_SIZE) >= a.stats["depth"]
