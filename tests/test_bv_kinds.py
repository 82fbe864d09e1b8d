"""bvh bounding_volume (issue 14 item 5): spheres, 14-DOPs and oriented boxes as binary node volumes on
the tree the box build makes. The volumes hold their nodes' triangles (checked in float64) and are not padded
beyond rounding, the tree is the box build's, memory is exact; rays agree with brute force (the same
triangle test) exactly, closest and any hit, on random rays, on rays grazing the volumes (tangent to
the spheres at their farthest vertices, in the diagonal planes through a cube's corners, in the face
planes of a rotated cube, near and far
from the coordinate origin) and after a refit; bad values are refused. The robustness suite runs both
volumes as variants (bvh.variants) and tests/test_real_scenes.py on the shared scenes."""

import numpy as np
import pytest

import warp_accel as wa
from warp_accel.scenes.procedural import box_mesh, icosphere, make_scene

from conftest import assert_finds_what_its_test_finds as assert_exact
from conftest import box_points, build_cached, random_dirs
from test_bvh import check_invariants, node_arrays

VOLUMES = ["sphere", "dop14", "obb"]
BYTES = {"sphere": 16, "dop14": 32, "obb": 64}
DIAG = np.array([[1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]], np.float64)  # kernels.bvh.diag_proj
SEED = 23


@pytest.fixture(scope="module")
def scenes():
    v = np.array([[0.1, 0.2, 0.3], [0.9, 0.25, 0.35], [0.4, 0.8, 0.3]], np.float32)
    identical = wa.Scene(v, np.tile(np.arange(3, dtype=np.int32), (300, 1)), name="identical_300")
    return {"soup": make_scene("soup", seed=1, n=1500), "sphere": make_scene("sphere", seed=0, subdivisions=3),
            "slivers": make_scene("slivers", seed=2, n=600), "identical": identical}


def subtree_slots(accel):
    """Per binary node, [begin, end) of its subtree's slots (numpy, bottom-up), checked contiguous."""
    lo, hi, skip, first, count = node_arrays(accel)
    m = len(skip)
    a, b, c = np.zeros(m, np.int64), np.zeros(m, np.int64), count.copy()
    for i in range(m - 1, -1, -1):
        if count[i] > 0:
            a[i], b[i] = first[i], first[i] + count[i]
        else:
            l, r = i + 1, first[i]
            a[i], b[i], c[i] = min(a[l], a[r]), max(b[l], b[r]), c[l] + c[r]
    assert np.array_equal(b - a, c), "a subtree's slots are not contiguous"
    return a, b


def check_volumes(accel):
    """Each node's volume holds every vertex of its subtree's triangles (float64), rounded outwards by
    no more than float32 rounding: the sphere's radius is the farthest vertex from its centre, the
    centre the box centre; the 14-DOP's diagonal slabs are the vertices' projections' range; the OBB's
    axes are orthonormal (to float32 rounding) and its slabs the projections' range on them."""
    bv = accel.param("bounding_volume")
    vol = accel.arrays["bounding_volumes"].numpy().astype(np.float64)
    lo, hi = node_arrays(accel)[:2]
    m = len(lo)
    assert vol.shape == (BYTES[bv] // 16 * m, 4)
    assert accel.stats["bounding_volume"] == bv and accel.stats["traversal"] == "ordered"
    tv = accel.scene.tri_vertices[accel.arrays["prim_idx"].numpy()].astype(np.float64)
    a, b = subtree_slots(accel)
    for i in range(m):
        pts = tv[a[i]:b[i]].reshape(-1, 3)
        mag = np.abs(pts).max() + 1e-30
        if bv == "sphere":
            c, r = vol[i, :3], vol[i, 3]
            assert np.array_equal(c, (0.5 * (lo[i] + hi[i])).astype(np.float32)), f"node {i}: centre"
            far = np.sqrt(((pts - c) ** 2).sum(axis=1)).max()
            assert far <= r, f"node {i}: a vertex {far!r} from the centre, radius {r!r}"
            assert r <= far + 4e-7 * (far + mag), f"node {i}: radius {r!r} padded beyond rounding ({far!r})"
        else:
            if bv == "dop14":
                p = pts @ DIAG.T
                plo, phi = vol[2 * i], vol[2 * i + 1]
            else:
                axes = vol[4 * i:4 * i + 3, :3]  # rows
                assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-6), f"node {i}: axes not orthonormal"
                p = pts @ axes.T
                plo, phi = vol[4 * i:4 * i + 3, 3], vol[4 * i + 3, :3]
            assert np.all(p.min(axis=0) >= plo) and np.all(p.max(axis=0) <= phi), f"node {i}: {bv} slabs"
            assert np.all(plo >= p.min(axis=0) - 4e-7 * 3 * mag) and np.all(phi <= p.max(axis=0) + 4e-7 * 3 * mag)


@pytest.mark.parametrize("bv", VOLUMES)
def test_volumes_hold_their_triangles_on_the_box_tree(bv, scenes):
    for name, scene in scenes.items():
        acc = build_cached(scene, "bvh", bounding_volume=bv)
        check_invariants(acc)  # the binary tree, prim_idx a permutation, memory = the kept arrays exactly
        check_volumes(acc)
        box = build_cached(scene, "bvh", traversal="ordered")
        assert np.array_equal(acc.arrays["nodes"].numpy(), box.arrays["nodes"].numpy()), f"{name}: another tree"
        assert np.array_equal(acc.arrays["prim_idx"].numpy(), box.arrays["prim_idx"].numpy())
        per_node = BYTES[bv]
        assert acc.stats["bounding_volume_bytes"] == per_node
        assert acc.stats["memory_bytes"] == box.stats["memory_bytes"] + per_node * acc.stats["nodes"]


@pytest.mark.parametrize("bv", VOLUMES)
def test_random_rays_exact(bv, scenes):
    rng = np.random.default_rng(SEED)
    for name in ("soup", "sphere"):
        scene = scenes[name]
        n = 1500
        o = box_points(scene, rng, n, grow=0.2)
        targets = scene.vertices[rng.integers(0, len(scene.vertices), n // 2)]
        d = np.concatenate([random_dirs(rng, n // 2), targets - o[n // 2:]]).astype(np.float32)
        hits = assert_exact(scene, "bvh", {"bounding_volume": bv}, o, d, label=name)
        assert (hits.prim >= 0).sum() > n // 4
        # the counts are comparable with the box tree's: visits = volume tests, tests = triangles
        box = build_cached(scene, "bvh", traversal="ordered").trace(o, d)
        assert np.all(hits.visits >= 1) and np.all(box.visits >= 1)
        assert np.array_equal(hits.t, box.t)


def grazing_rays(scene, kind, rng, n):
    """Rays touching the scene's extreme vertices tangentially: sphere, tangent to the sphere through
    the vertex farthest from the box centre (every such vertex of an icosphere); dop14, lying in the
    diagonal plane through a cube corner; obb, in a face plane of a rotated cube, through a corner."""
    lo, hi = scene.bounds
    c = 0.5 * (lo.astype(np.float64) + hi)
    v = scene.vertices.astype(np.float64)
    if kind == "sphere":
        dist = np.linalg.norm(v - c, axis=1)
        p = v[dist >= dist.max() * (1 - 1e-6)]
        p = p[rng.integers(0, len(p), n)]
        normal = (p - c) / np.linalg.norm(p - c, axis=1, keepdims=True)
    elif kind == "dop14":
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        k = rng.integers(0, 8, n)
        p = corners[k]
        normal = np.sign(p - c) / np.sqrt(3.0)
    else:
        c = v.mean(axis=0)
        w, axes = np.linalg.eigh(np.cov((v - c).T))
        proj = (v - c) @ axes
        corner = np.all(np.abs(np.abs(proj) - np.abs(proj).max(axis=0)) < 1e-2, axis=1)  # float32 at 1e4
        p = v[corner][rng.integers(0, corner.sum(), n)]
        k = rng.integers(0, 3, n)
        normal = axes[:, k].T * np.sign(((p - c) @ axes)[np.arange(n), k])[:, None]
    t = np.cross(normal, rng.normal(size=(n, 3)))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    t += rng.normal(scale=1e-7, size=(n, 3)) * np.where(rng.random((n, 1)) < 0.5, 1, 0)  # just off, half of them
    diag = np.linalg.norm(hi.astype(np.float64) - lo)
    o = p - t * diag * rng.uniform(0.1, 3.0, (n, 1))
    return o.astype(np.float32), (p - o).astype(np.float32)


@pytest.mark.parametrize("bv", VOLUMES)
@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_grazing_rays_exact(bv, offset):
    rng = np.random.default_rng(SEED)
    if bv == "sphere":
        v, f = icosphere(3)
    else:
        v, f = box_mesh([0, 0, 0], [1, 1, 1], res=(2, 2, 2))
        if bv == "obb":  # rotated and stretched, so its principal axes are the box's, not the coordinate axes
            a, b = 0.5, 0.3
            rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ \
                np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
            v = (np.asarray(v, np.float64) * [1.0, 0.6, 0.3]) @ rot.T
    scene = wa.Scene((np.asarray(v, np.float64) * 2.0 + offset).astype(np.float32), np.asarray(f, np.int32),
                     name=f"grazing_{bv}_{offset:g}")
    o, d = grazing_rays(scene, bv, rng, 3000)
    hits = assert_exact(scene, "bvh", {"bounding_volume": bv}, o, d, label=f"offset {offset}")
    assert (hits.prim >= 0).sum() > 0  # some of them touch the vertex or corner


@pytest.mark.parametrize("bv", VOLUMES)
def test_refit_recomputes_the_volumes(bv, scenes):
    scene = scenes["sphere"]
    acc = wa.build(scene, "bvh", bounding_volume=bv)
    v = scene.vertices.astype(np.float64)
    moved = (v + 0.3 * np.sin(3.0 * v[:, [1, 2, 0]]) + [0.5, 0.0, 0.0]).astype(np.float32)
    assert acc.update(moved, mode="refit") == "refit"
    check_volumes(acc)
    rng = np.random.default_rng(SEED)
    o = box_points(acc.scene, rng, 1000, grow=0.2)
    assert_exact(acc.scene, "bvh", {"bounding_volume": bv}, o, random_dirs(rng, 1000), accel=acc, label="refit")


def test_bad_values_refused(scenes):
    scene = scenes["soup"]
    with pytest.raises(ValueError, match="bounding_volume must be one of"):
        wa.build(scene, "bvh", bounding_volume="dop18")
    with pytest.raises(TypeError, match="bounding_volume must be a string"):
        wa.build(scene, "bvh", bounding_volume=1)
    for bad in ({"traversal": "wide4"}, {"traversal": "stackless"}, {"any_traversal": "heap"},
                {"traversal": "ordered", "any_traversal": "wide4"}):
        with pytest.raises(ValueError, match="has the ordered traversal only"):
            wa.build(scene, "bvh", bounding_volume="sphere", **bad)
    acc = build_cached(scene, "bvh", bounding_volume="dop14", traversal="ordered", any_traversal="auto")
    assert not acc.keeps_wide() and acc.keeps_binary()



def test_bench_bv_kinds_quickest(tmp_path):
    """bench/bv_kinds.py at its smallest: the record, one tree for every volume, 0 mismatches."""
    import json
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))
    import bv_kinds

    out = tmp_path / "bv.json"
    bv_kinds.main(["--scenes", "soup", "--views", "1", "--width", "16", "--height", "12", "--repeats", "1",
                   "--out", str(out)])
    r = json.loads(out.read_text())
    assert r["command"].startswith("python bench/bv_kinds.py --scenes soup") and "commit" in r
    (sc,) = r["scenes"]
    assert all(sc["same_tree"].values()) and set(sc["builds"]) == {"aabb", *VOLUMES}
    for s in ("primary", "shadow"):
        for bv in ("aabb", *VOLUMES):
            e = sc["views"][0][s][bv]
            assert e["hit_mismatches"] == 0 and e["t_mismatches"] == 0 and e["bv_tests_per_ray"] >= 1
    assert (tmp_path / "bv.md").read_text() == bv_kinds.markdown(r)
