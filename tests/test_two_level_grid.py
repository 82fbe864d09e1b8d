"""two_level_grid: structure invariants checked with numpy, and ray-by-ray agreement with
brute_force (judged by the float64 oracle through wa.compare)."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel import rays
from warp_accel.kernels import two_level_grid as K
from warp_accel.scenes.procedural import make_scene

from conftest import check_against, every_origin_every_dir, random_dirs, signed_zero_dirs

KIND = "two_level_grid"


def tri_soup(seed, n, size=0.3):
    rng = np.random.default_rng(seed)
    c = rng.random((n, 1, 3))
    v = (c + (rng.random((n, 3, 3)) - 0.5) * size * rng.random((n, 1, 1))).reshape(-1, 3)
    return wa.Scene(v.astype(np.float32), np.arange(3 * n).reshape(-1, 3), name=f"soup{seed}")


def assert_clean(cmp):
    assert cmp.ref_wrong == 0, f"oracle kind wrong: {cmp}"
    assert cmp.ours_wrong == 0, f"oracle-confirmed errors on rays {cmp.ours_wrong_rays[:10]}: {cmp}"


# ---------------------------------------------------------------- numpy model of the structure


def grid_of(accel):
    h = accel.handle
    org = np.array(h.org, np.float32)
    size = np.array(h.cell_size, np.float32)
    dims = np.array(h.dims, np.int64)
    top = h.top_cells.numpy()
    offs = h.leaf_offsets.numpy()
    refs = h.refs.numpy()
    return org, size, dims, top, offs, refs


def plane(org, size, i):
    """float32 mirror of geometry.grid_plane."""
    return np.float32(org) + np.float32(i) * np.float32(size)


def leaf_boxes(accel):
    """Yields (global leaf id, lo, hi) of every leaf, in float32 exactly as the kernels compute them."""
    org, size, dims, top, _, _ = grid_of(accel)
    for cid in range(len(top)):
        first, packed = int(top[cid, 0]), int(top[cid, 1])
        if packed == 0:
            continue
        c = (cid % dims[0], (cid // dims[0]) % dims[1], cid // (dims[0] * dims[1]))
        r = (packed & 255, (packed >> 8) & 255, (packed >> 16) & 255)
        tlo = np.array([plane(org[a], size[a], c[a]) for a in range(3)], np.float32)
        ls = np.array([size[a] / np.float32(r[a]) for a in range(3)], np.float32)
        for z in range(r[2]):
            for y in range(r[1]):
                for x in range(r[0]):
                    lc = (x, y, z)
                    lo = np.array([plane(tlo[a], ls[a], lc[a]) for a in range(3)], np.float64)
                    hi = np.array([plane(tlo[a], ls[a], lc[a] + 1) for a in range(3)], np.float64)
                    yield first + x + r[0] * (y + r[1] * z), lo, hi


def tri_box_overlap(tris, lo, hi):
    """Exact float64 separating-axis test of many triangles (T,3,3) against one box; touching counts."""
    c = 0.5 * (lo + hi)
    h = 0.5 * (hi - lo)
    v = tris - c
    ok = np.all((v.min(axis=1) <= h) & (v.max(axis=1) >= -h), axis=1)
    e = [v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]]
    n = np.cross(e[0], e[1])
    ok &= np.abs(np.einsum("ij,ij->i", n, v[:, 0])) <= np.abs(n) @ h
    for ei in e:
        for k in range(3):
            ax = np.cross(np.eye(3)[k], ei)
            p = np.einsum("tj,tkj->tk", ax, v)
            r = np.abs(ax) @ h
            ok &= ~((p.min(axis=1) > r) | (p.max(axis=1) < -r))
    return ok


@pytest.mark.parametrize("exact", [True, False])
def test_invariants_tiny_scene(exact):
    scene = tri_soup(3, 40, size=0.6)
    accel = wa.build(scene, KIND, top_density=1.0, leaf_density=4.0, exact_leaf_test=exact)
    org, size, dims, top, offs, refs = grid_of(accel)
    st = accel.stats
    # sizes and ranges
    assert tuple(dims) == st["top_dims"] and np.all(dims >= 1) and len(top) == np.prod(dims)
    assert len(refs) == st["refs"] and len(offs) == st["leaves"] + 1
    assert offs[0] == 0 and offs[-1] == len(refs) and np.all(np.diff(offs) >= 0)
    assert np.all((refs >= 0) & (refs < scene.num_triangles))
    res = np.stack([top[:, 1] & 255, (top[:, 1] >> 8) & 255, (top[:, 1] >> 16) & 255], 1)
    nonempty = top[:, 1] != 0
    assert np.all(res[nonempty] >= 1) and np.all(res[nonempty] <= 255) and np.all(top[:, 1] >> 24 == 0)
    # leaf blocks are consecutive, in top cell order
    counts = np.where(nonempty, res.prod(axis=1), 0)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    assert np.all(top[nonempty, 0] == first[nonempty]) and counts.sum() == st["leaves"]
    assert st["leaves"] > 50  # the test is about many small leaves
    # refs strictly ascending within each leaf
    for i in range(len(offs) - 1):
        assert np.all(np.diff(refs[offs[i]:offs[i + 1]]) > 0)
    # every triangle overlapping a leaf box (shrunk by 1e-6 of the leaf, to skip mere touching)
    # is in that leaf's list; with the exact test, no triangle lies clearly outside its leaf
    tris = scene.tri_vertices.astype(np.float64)
    seen = 0
    for leaf, lo, hi in leaf_boxes(accel):
        eps = 1e-6 * (hi - lo)
        must = np.flatnonzero(tri_box_overlap(tris, lo + eps, hi - eps))
        have = refs[offs[leaf]:offs[leaf + 1]]
        missing = np.setdiff1d(must, have)
        assert len(missing) == 0, f"leaf {leaf} [{lo}, {hi}] misses triangles {missing}"
        if exact:
            pad = 1e-3 * (hi - lo)
            allowed = np.flatnonzero(tri_box_overlap(tris, lo - pad, hi + pad))
            assert len(np.setdiff1d(have, allowed)) == 0, f"leaf {leaf} holds triangles that miss it"
        seen += 1
    assert seen == st["leaves"]
    # memory reported exactly from the kept arrays
    mb = st["memory_breakdown"]
    assert mb["top_cells"] == 8 * len(top) and mb["leaf_offsets"] == 4 * len(offs) and mb["refs"] == 4 * len(refs)
    assert st["memory_bytes"] == sum(mb.values())
    assert set(st["pass_seconds"]) >= {"top_pairs", "top_sort", "leaf_pairs", "leaf_sort"}


def test_deterministic_build():
    scene = tri_soup(5, 300)
    a = wa.build(scene, KIND, leaf_density=3.0)
    b = wa.build(scene, KIND, leaf_density=3.0)
    for x, y in zip(grid_of(a), grid_of(b)):
        assert np.array_equal(x, y)


def test_top_resolution_follows_density():
    scene = tri_soup(6, 2000)
    for lam in (1.0 / 16.0, 0.5, 2.0):
        cells = wa.build(scene, KIND, top_density=lam).stats["top_cells"]
        assert 0.3 * lam * 2000 <= cells <= 3.0 * lam * 2000 + 8


# ---------------------------------------------------------------- agreement with the oracle


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("params", [{}, {"exact_leaf_test": False}, {"top_density": 2.0, "leaf_density": 4.0}])
def test_random_scene_vs_brute_force(seed, params):
    scene = tri_soup(seed, 500)
    rng = np.random.default_rng(seed)
    n = 1500
    o = (rng.random((n, 3)) * 1.4 - 0.2).astype(np.float32)
    d = random_dirs(rng, n)
    for any_hit in (False, True):
        cmp, hits = check_against(scene, KIND, o, d, any_hit=any_hit, **params)
        assert_clean(cmp)
        assert hits.hit.sum() > n // 8


def test_fast_triangle_test_vs_brute_force():
    scene = tri_soup(2, 400)
    rng = np.random.default_rng(2)
    o = (rng.random((1000, 3)) * 1.4 - 0.2).astype(np.float32)
    d = random_dirs(rng, 1000)
    a = wa.build(scene, KIND, triangle_test="fast")
    b = wa.build(scene, "brute_force", triangle_test="fast")
    ha, hb = a.trace(o, d), b.trace(o, d)
    assert np.array_equal(ha.prim, hb.prim) and np.array_equal(ha.t, hb.t)


def test_icosphere_from_inside_no_escapes():
    scene = make_scene("sphere", seed=0)
    rng = np.random.default_rng(11)
    n = 3000
    lo, hi = scene.bounds
    c = 0.5 * (lo + hi)
    r = 0.45 * float(np.min(hi - lo))
    o = (c + random_dirs(rng, n) * r * rng.random((n, 1)) ** (1 / 3)).astype(np.float32)
    d = random_dirs(rng, n)
    d[:300, 1:] = 0.0  # axis-parallel too
    d[:300, 0] = np.sign(d[:300, 0])
    for any_hit in (False, True):
        cmp, hits = check_against(scene, KIND, o, d, any_hit=any_hit)
        assert_clean(cmp)
        assert int((hits.prim == -1).sum()) == 0


def test_axis_parallel_signed_zero_rays():
    scene = tri_soup(4, 300)
    rng = np.random.default_rng(4)
    dirs = signed_zero_dirs()
    assert np.signbit(dirs).sum() > 6
    o, d = every_origin_every_dir((rng.random((200, 3)) * 1.2 - 0.1).astype(np.float32), dirs)
    for any_hit in (False, True):
        cmp, _ = check_against(scene, KIND, o, d, any_hit=any_hit)
        assert_clean(cmp)


def test_origins_on_top_and_leaf_planes():
    scene = tri_soup(7, 400)
    params = dict(top_density=0.5, leaf_density=2.0)
    accel = wa.build(scene, KIND, **params)
    org, size, dims, top, _, _ = grid_of(accel)
    rng = np.random.default_rng(7)
    n = 1200
    # top cell planes on one axis (or all three: lattice points), plus leaf planes of non-empty cells
    k = rng.integers(0, dims + 1, size=(n, 3))
    o_top = plane(org, size, k).astype(np.float32)
    o_mix = (org + rng.random((n, 3)) * size * dims).astype(np.float32)
    ax = rng.integers(0, 3, n)
    o_mix[np.arange(n), ax] = o_top[np.arange(n), ax]
    leaves = [(lo, hi) for _, lo, hi in leaf_boxes(accel)]
    pick = rng.integers(0, len(leaves), n)
    o_leaf = np.array([leaves[i][0] for i in pick], np.float32)
    o = np.concatenate([o_top, o_mix, o_leaf])
    m = len(o)
    d = np.concatenate([random_dirs(rng, m // 2), np.sign(rng.normal(size=(m - m // 2, 3)))]).astype(np.float32)
    d[d == 0] = 1.0
    axis_rays = np.eye(3, dtype=np.float32)[rng.integers(0, 3, m)] * rng.choice([-1.0, 1.0], (m, 1)).astype(np.float32)
    o = np.concatenate([o, o])
    d = np.concatenate([d, axis_rays])
    for any_hit in (False, True):
        cmp, _ = check_against(scene, KIND, o, d, any_hit=any_hit, **params)
        assert_clean(cmp)


def test_flat_scene():
    rng = np.random.default_rng(8)
    g = np.stack(np.meshgrid(np.arange(11), np.arange(11), indexing="ij"), -1).reshape(-1, 2) / 10.0
    v = np.concatenate([g, np.zeros((len(g), 1))], 1).astype(np.float32)
    f = []
    for i in range(10):
        for j in range(10):
            a = i * 11 + j
            f += [[a, a + 11, a + 12], [a, a + 12, a + 1]]
    scene = wa.Scene(v, np.array(f), name="flat")
    accel = wa.build(scene, KIND)
    dims = accel.stats["top_dims"]
    assert min(dims) >= 1 and dims[2] == 1 and accel.stats["top_cells"] <= 64
    n = 1000
    o = np.concatenate([rng.random((n, 2)) * 1.2 - 0.1, rng.normal(size=(n, 1))], 1).astype(np.float32)
    d = random_dirs(rng, n)
    # grazing rays in the plane and rays straight down onto it
    o2 = np.concatenate([rng.random((n, 2)), np.zeros((n, 1))], 1).astype(np.float32)
    d2 = np.concatenate([random_dirs(rng, n)[:, :2], np.full((n, 1), -0.0)], 1).astype(np.float32)
    o3 = np.concatenate([rng.random((n, 2)), np.ones((n, 1))], 1).astype(np.float32)
    d3 = np.tile(np.array([[-0.0, 0.0, -1.0]], np.float32), (n, 1))
    o, d = np.concatenate([o, o2, o3]), np.concatenate([d, d2, d3])
    for any_hit in (False, True):
        cmp, hits = check_against(scene, KIND, o, d, any_hit=any_hit)
        assert_clean(cmp)
    assert hits.hit[2 * n:].all()


def test_tmin_tmax_intervals():
    scene = tri_soup(9, 500)
    rng = np.random.default_rng(9)
    n = 1500
    o = rng.random((n, 3)).astype(np.float32)
    d = random_dirs(rng, n) * rng.uniform(0.1, 5.0, (n, 1)).astype(np.float32)
    s = np.linalg.norm(d, axis=1)
    tmin = (rng.uniform(0.0, 0.3, n) / s).astype(np.float32)
    tmax = (tmin + rng.uniform(0.0, 0.5, n) / s).astype(np.float32)
    for any_hit in (False, True):
        cmp, hits = check_against(scene, KIND, o, d, tmin, tmax, any_hit=any_hit)
        assert_clean(cmp)
        h = hits.hit
        assert np.all(hits.t[h] >= tmin[h]) and np.all(hits.t[h] < tmax[h])


def test_teapot_vs_warp_mesh():
    scene = wa.load_scene(wa.scenes_dir() + "/utah_teapot.ply")
    o, d = rays.camera_rays(scene, 64, 48)
    ro, rd = rays.random_rays(scene, 3000, seed=1)
    o, d = np.concatenate([o, ro]), np.concatenate([d, rd])
    cmp, hits = check_against(scene, KIND, o, d, ref_kind="warp_mesh")
    assert cmp.ours_wrong == 0, cmp
    assert hits.hit.sum() > 1000


# ---------------------------------------------------------------- parameters and API


@pytest.mark.parametrize(
    "params,exc",
    [
        ({"top_density": 0.0}, ValueError),
        ({"top_density": -1.0}, ValueError),
        ({"top_density": float("nan")}, ValueError),
        ({"top_density": float("inf")}, ValueError),
        ({"top_density": "big"}, TypeError),
        ({"leaf_density": 0}, ValueError),
        ({"leaf_density": True}, TypeError),
        ({"exact_leaf_test": 1}, TypeError),
        ({"max_memory_bytes": 0}, ValueError),
        ({"max_memory_bytes": "1GB"}, TypeError),
        ({"max_memory_bytes": 1.5}, ValueError),  # a number of bytes, far too few: BudgetError
        ({"cells": 3}, TypeError),
    ],
)
def test_bad_params(params, exc):
    with pytest.raises(exc):
        wa.build(tri_soup(0, 10), KIND, **params)


def test_memory_limit_refuses_before_allocating():
    scene = tri_soup(1, 200)
    with pytest.raises(ValueError, match="max_memory_bytes"):
        wa.build(scene, KIND, top_density=5.0, leaf_density=50.0, max_memory_bytes=200_000)
    ok = wa.build(scene, KIND, max_memory_bytes=10**8)
    assert ok.stats["memory_bytes"] < 10**8


@wp.kernel
def user_closest_kernel(
    h: K.TwoLevelGridHandle,
    o: wp.array(dtype=wp.vec3),
    d: wp.array(dtype=wp.vec3),
    out_t: wp.array(dtype=float),
    out_prim: wp.array(dtype=int),
):
    i = wp.tid()
    hit = K.two_level_grid_closest_hit(h, o[i], d[i], 0.0, 1.0e30)
    out_t[i] = hit.t
    out_prim[i] = hit.prim


def test_user_kernel_query():
    scene = tri_soup(10, 300)
    accel = wa.build(scene, KIND)
    rng = np.random.default_rng(10)
    o = rng.random((500, 3)).astype(np.float32)
    d = random_dirs(rng, 500)
    t = wp.empty(500, dtype=float)
    p = wp.empty(500, dtype=int)
    wp.launch(user_closest_kernel, 500, [accel.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), t, p])
    ref = accel.trace(o, d)
    assert np.array_equal(p.numpy(), ref.prim) and np.array_equal(t.numpy(), ref.t)
    assert (ref.prim >= 0).sum() > 100


# ------------------------------------------------------------------ issue 9: conservative traversal
# The traversal walks the cells that the ray widened by its rounding error touches: a small dense
# object seen from far away, origins exactly on the real cell planes with rays lying in them, and
# interval ends at the hit must give exactly what brute force with the same triangle test gives
# (conftest.assert_finds_what_its_test_finds: same hit/miss, same closest t, oracle-judged excuses).

from conftest import assert_finds_what_its_test_finds, build_cached, warp_grid_planes  # noqa: E402,F401

def test_issue9_declared_planes_are_bit_exact():
    """planes() holds top-level planes grid_plane(org, cell_size, i) and leaf planes
    grid_plane(top cell corner, cell_size / res, j), as the traversal computes them."""
    g = wa.build(make_scene("room", seed=0, n_boxes=2, n_spheres=1, sphere_subdivisions=2), KIND)
    org = [float(g.handle.org[k]) for k in range(3)]
    size = [float(g.handle.cell_size[k]) for k in range(3)]
    dims = [int(g.handle.dims[k]) for k in range(3)]
    top = g.arrays["top_cells"].numpy()
    for k, p in enumerate(g.planes(10**6)):
        allowed = [warp_grid_planes(org[k], size[k], np.arange(dims[k] + 1))]
        for cell in np.flatnonzero(top[:, 1] != 0):
            ijk = (cell % dims[0], (cell // dims[0]) % dims[1], cell // (dims[0] * dims[1]))
            r = (int(top[cell, 1]) >> (8 * k)) & 255
            corner = warp_grid_planes(org[k], size[k], [ijk[k]])[0]
            ls = np.float32(size[k]) / np.float32(r)  # leaf_size: cell_size / float(r)
            allowed.append(warp_grid_planes(corner, ls, np.arange(r + 1)))
        assert np.isin(p, np.concatenate(allowed)).all()
        assert len(p) > dims[k]  # the leaf planes are declared too
