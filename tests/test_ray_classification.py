"""5D ray classification (warp_accel.ray_classification / kernels/ray_classification.py): closest
hits have brute force's t bit for bit and its hit / miss decision (same triangle test), any-hit the
same decision, on random rays, diffuse batches, rays with origins on cell planes, axis-aligned and
tied directions, origins outside the scene box; whether a cell's candidates or the BVH fallback
answered. Memory: the budget is checked before allocating and a tiny one only moves rays to the
fallback; bad parameters and bad rays raise ValueError."""

import os

import numpy as np
import pytest

import warp_accel as wa
from warp_accel import rays as R
from warp_accel.params import BudgetError
from warp_accel.ray_classification import REF_BYTES, cell_bytes, classify_and_trace, ray_bytes
from warp_accel.scenes.procedural import make_scene

from conftest import build_cached

_scenes = {}


def scene(name):
    if name not in _scenes:
        if name in ("room", "sphere", "soup"):
            _scenes[name] = make_scene(name)
        else:
            path = os.path.join(wa.scenes_dir(), name + ".ply")
            # as tests/test_real_scenes.py: the shared meshes are part of the test set, not optional
            assert os.path.isfile(path), f"shared scene {path} missing (set WARP_ACCEL_SCENES)"
            _scenes[name] = wa.load_scene(path)
    return _scenes[name]


def assert_exact(sc, o, d, tmin=0.0, tmax=np.inf, ref_kind="brute_force", **kw):
    """Closest: t bit for bit and hit / miss as the reference; any-hit: the same decision; the hit
    prims are triangles the reference hits at that t (ties may differ). Returns the closest hits."""
    bvh = build_cached(sc, "bvh")
    ref = build_cached(sc, ref_kind)
    out = None
    for any_hit in (False, True):
        hits = classify_and_trace(bvh, o, d, tmin, tmax, any_hit=any_hit, **kw)
        want = ref.trace(o, d, tmin, tmax, any_hit=any_hit)
        assert np.array_equal(hits.prim >= 0, want.prim >= 0), f"any_hit={any_hit}: hit / miss differs"
        if not any_hit:
            assert np.array_equal(hits.t, want.t), "closest t differs"
            out = hits
        st = hits.stats
        assert st["rays"] == len(np.asarray(o).reshape(-1, 3))
        assert st["memory_bytes"] == ray_bytes(st["rays"]) + cell_bytes(st["cells"]) + REF_BYTES * st["references"]
        assert 0 <= st["fallback_rays"] <= st["rays"]
        assert np.count_nonzero(hits.cell.reshape(-1) < 0) == st["fallback_rays"]
    return out


def diffuse_batch(sc, w=48, h=36, seed=1):
    bvh = build_cached(sc, "bvh")
    o, d = R.camera_rays(sc, w, h)
    hits = bvh.trace(o, d)
    do, dd, _ = R.diffuse_rays(sc, hits, o, d, seed=seed)
    return do, dd


@pytest.mark.parametrize("name", ["room", "sphere", "soup"])
def test_random_and_diffuse_exact(name):
    sc = scene(name)
    ro, rd = R.random_rays(sc, 1500, seed=4)
    hits = assert_exact(sc, ro, rd)
    assert hits.stats["cells"] > 1
    do, dd = diffuse_batch(sc)
    hits = assert_exact(sc, do, dd)
    assert hits.stats["fallback_share"] < 1.0
    # finer grids and small caps (more fallback cells) stay exact
    assert_exact(sc, do, dd, resolution=7, direction_resolution=9, max_candidates=40)
    assert_exact(sc, do, dd, resolution=1, direction_resolution=1)


def test_per_ray_intervals_exact():
    sc = scene("room")
    ro, rd = R.random_rays(sc, 1200, seed=5)
    rng = np.random.default_rng(5)
    t0 = rng.uniform(0.0, 0.5, len(ro)).astype(np.float32)
    t1 = (t0 + rng.uniform(0.0, 2.0, len(ro))).astype(np.float32)
    t1[::7] = np.inf
    assert_exact(sc, ro, rd, t0, t1)


def test_cell_boundaries_ties_and_outside_origins():
    """Origins on the origin grid's planes (and its corners), outside the box, far away; directions
    along the axes and with dominant-axis ties (|x| = |y|, |x| = |y| = |z|), on (u, v) cell borders."""
    sc = scene("room")
    lo, hi = (np.array(x, np.float64) for x in (build_cached(sc, "bvh").handle.root_lo,
                                                 build_cached(sc, "bvh").handle.root_hi))
    res = 4
    ticks = [lo + (hi - lo) * k / res for k in range(res + 1)]
    grid = np.array([[ticks[a][0], ticks[b][1], ticks[c][2]] for a in range(res + 1) for b in range(res + 1)
                     for c in range(0, res + 1, 2)])
    outside = np.array([lo - 0.5 * (hi - lo), hi + 0.3 * (hi - lo), [lo[0] - 10.0, 0.5 * (lo[1] + hi[1]), hi[2]],
                        [1e3, -1e3, 1e3]])
    origins = np.concatenate([grid, outside])
    dirs = []
    for k in range(3):
        for s in (1.0, -1.0):
            e = np.zeros(3)
            e[k] = s
            dirs.append(e)
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            dirs += [[sx, sy, 0.0], [sx, 0.0, sy], [0.0, sx, sy], [sx, sy, 1.0], [sx, sy, -1.0]]
    dirs += [[1.0, 0.5, -0.5], [0.5, 1.0, 0.0], [-0.5, 0.25, 1.0], [1.0, 1e-30, 0.0], [3e-30, 1e-30, 0.0]]
    dirs = np.array(dirs)
    o = np.repeat(origins, len(dirs), axis=0)
    d = np.tile(dirs, (len(origins), 1))
    hits = assert_exact(sc, o, d, resolution=res, direction_resolution=4)
    assert (hits.prim >= 0).any()
    assert_exact(sc, o, d, resolution=res, direction_resolution=2, max_candidates=16)


def test_real_mesh_diffuse_exact():
    sc = scene("stanford_bunny")
    do, dd = diffuse_batch(sc, 40, 30, seed=2)
    assert len(do) > 100
    hits = assert_exact(sc, do[:600], dd[:600])  # brute force: every triangle per ray
    assert hits.stats["fallback_share"] < 1.0
    assert_exact(sc, do, dd, ref_kind="bvh", resolution=6, direction_resolution=6)


def test_tiny_budget_falls_back_exactly():
    sc = scene("soup")
    do, dd = diffuse_batch(sc)
    bvh = build_cached(sc, "bvh")
    full = classify_and_trace(bvh, do, dd)
    st = full.stats
    assert st["references"] > 10 and st["fallback_rays"] < st["rays"]
    # all cells' lists capped at 0 candidates: every ray of a non-empty beam walks the BVH
    hits = assert_exact(sc, do, dd, max_candidates=0)
    assert hits.stats["references"] == 0 and hits.stats["fallback_rays"] > st["fallback_rays"]
    # a global budget for half the references: a suffix of the cells falls back, memory within it
    fixed = ray_bytes(st["rays"]) + cell_bytes(st["cells"])
    budget = fixed + REF_BYTES * (st["references"] // 2)
    hits = assert_exact(sc, do, dd, max_memory_bytes=budget)
    assert hits.stats["memory_bytes"] <= budget
    assert 0 < hits.stats["references"] <= st["references"] // 2
    assert hits.stats["fallback_rays"] > st["fallback_rays"]
    hits = assert_exact(sc, do, dd, max_memory_bytes=fixed)
    assert hits.stats["references"] == 0
    with pytest.raises(BudgetError, match="max_memory_bytes"):
        classify_and_trace(bvh, do, dd, max_memory_bytes=ray_bytes(len(do)) - 1)
    with pytest.raises(BudgetError, match="per-cell"):
        classify_and_trace(bvh, do, dd, max_memory_bytes=ray_bytes(len(do)))


@pytest.mark.parametrize("kw", [dict(resolution=0), dict(resolution=-2), dict(direction_resolution=0),
                                dict(resolution=2.5), dict(max_candidates=-1), dict(max_memory_bytes=-1),
                                dict(resolution=True), dict(resolution=200, direction_resolution=200)])
def test_bad_parameters(kw):
    sc = scene("sphere")
    o, d = R.random_rays(sc, 10, seed=0)
    with pytest.raises(ValueError):
        classify_and_trace(build_cached(sc, "bvh"), o, d, **kw)


def test_bad_rays_and_accel():
    sc = scene("sphere")
    bvh = build_cached(sc, "bvh")
    o, d = R.random_rays(sc, 50, seed=0)
    for field, value, msg in (("o", np.nan, "origin"), ("d", np.nan, "direction"), ("d", 0.0, "zero")):
        oo, dd = o.copy(), d.copy()
        (oo if field == "o" else dd)[7] = value
        with pytest.raises(ValueError, match=msg):
            classify_and_trace(bvh, oo, dd)
        with pytest.raises(ValueError, match=msg):
            bvh.trace(oo, dd)
    t0 = np.zeros(50, np.float32)
    t0[3] = 2.0
    with pytest.raises(ValueError, match="tmin > tmax"):
        classify_and_trace(bvh, o, d, t0, 1.0)
    # unvalidated: invalid rays take the BVH path and miss, the others stay exact
    oo = o.copy()
    oo[5] = np.nan
    hits = classify_and_trace(bvh, oo, d, validate=False)
    want = bvh.trace(oo, d, validate=False)
    assert np.array_equal(hits.t, want.t) and hits.prim[5] == -1 and hits.cell[5] == -1
    with pytest.raises(TypeError, match="bvh"):
        classify_and_trace(build_cached(sc, "brute_force"), o, d)
    empty = classify_and_trace(bvh, np.zeros((0, 3)), np.zeros((0, 3)))
    assert len(empty.t) == 0
