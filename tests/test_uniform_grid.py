"""uniform_grid: structure invariants on tiny scenes, ray-by-ray agreement with brute_force (same
triangle test, so hit/miss must match exactly), robustness cases, bad parameters, and a user kernel
that calls the in-kernel query."""

import numpy as np
import pytest

import warp_accel as wa
from warp_accel.kernels.uniform_grid import uniform_grid_any_hit, uniform_grid_closest_hit
from warp_accel.scenes.procedural import make_scene

import conftest

SEED = 11
KIND = "uniform_grid"


def soup_scene(n=40, size=0.4, seed=SEED):
    return conftest.soup_scene(n, size, seed)


def box_points(scene, rng, n, grow=0.1):
    return conftest.box_points(scene, rng, n, grow)


def grid_arrays(g):
    h = g.handle
    return h.ranges.numpy(), h.refs.numpy(), np.array(g.stats["resolution"])


def cell_boxes(g):
    """World boxes of every cell, computed in float32 exactly as geometry.grid_plane does: lo + float(i) * size."""
    lo = np.array(g.stats["grid_lo"], np.float32)
    size = np.array(g.stats["cell_size"], np.float32)
    rx, ry, rz = g.stats["resolution"]
    z, y, x = np.meshgrid(np.arange(rz), np.arange(ry), np.arange(rx), indexing="ij")
    idx = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)  # linear order: x fastest
    bmin = lo + idx.astype(np.float32) * size
    bmax = lo + (idx + 1).astype(np.float32) * size
    return bmin.astype(np.float64), bmax.astype(np.float64)


def sat_overlap(tri, bmin, bmax, slack):
    """(T, C) Akenine-Moller separating-axis test in float64; boxes grown by `slack` (may be < 0)."""
    c = 0.5 * (bmin + bmax)
    h = 0.5 * (bmax - bmin) + slack  # (C, 3)
    v = tri[:, None, :, :] - c[None, :, None, :]  # (T, C, 3 verts, 3)
    sep = np.zeros(v.shape[:2], bool)
    for k in range(3):
        sep |= (v[..., k].min(axis=2) > h[None, :, k]) | (v[..., k].max(axis=2) < -h[None, :, k])
    e = [tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]]
    axes = [np.cross(e[0], e[1])]
    for ed in e:
        for k in range(3):
            u = np.zeros(3)
            u[k] = 1.0
            axes.append(np.cross(u, ed))
    for ax in axes:  # (T, 3)
        p = np.einsum("tcvk,tk->tcv", v, ax)
        r = np.einsum("ck,tk->tc", h, np.abs(ax))
        sep |= (p.min(axis=2) > r) | (p.max(axis=2) < -r)
    return ~sep


# ------------------------------------------------------------------ structure invariants
@pytest.mark.parametrize("density", [0.5, 3.0, 20.0])
def test_invariants(density):
    s = soup_scene(30)
    g = wa.build(s, "uniform_grid", density=density)
    ranges, refs, res = grid_arrays(g)
    cells = int(np.prod(res))
    assert ranges.shape == (cells, 2)
    assert g.stats["cells"] == cells and g.stats["references"] == len(refs)
    # cells ~ density * N, within the rounding of three axes
    assert 0.3 * density * 30 <= cells <= 3.0 * density * 30 + 8
    # ranges tile the ref array in cell order: non-empty ranges are consecutive and cover [0, R)
    b, e = ranges[:, 0], ranges[:, 1]
    assert np.all(b <= e)
    nz = e > b
    assert b[nz][0] == 0 and e[nz][-1] == len(refs)
    assert np.array_equal(b[nz][1:], e[nz][:-1])
    assert np.all(b[~nz] == 0) and np.all(e[~nz] == 0)
    # refs strictly ascending within a cell (stable sort of prim-ordered pairs)
    for c in np.flatnonzero(nz):
        lst = refs[b[c]:e[c]]
        assert np.all(np.diff(lst) > 0), f"cell {c}: {lst}"
    # exactness: every triangle overlapping a cell box (float64 SAT) is listed; nothing else is
    tri = s.tri_vertices.astype(np.float64)
    bmin, bmax = cell_boxes(g)
    listed = np.zeros((len(tri), cells), bool)
    for c in np.flatnonzero(nz):
        listed[refs[b[c]:e[c]], c] = True
    scale = np.abs(np.concatenate([bmin, bmax])).max()
    must = sat_overlap(tri, bmin, bmax, 0.0)
    may = sat_overlap(tri, bmin, bmax, 1e-5 * scale)
    assert not np.any(must & ~listed), f"missing references: {np.argwhere(must & ~listed)[:5]}"
    assert not np.any(listed & ~may), f"dead references: {np.argwhere(listed & ~may)[:5]}"
    # the grid box holds every triangle strictly inside
    lo, hi = s.bounds
    assert np.all(bmin.min(axis=0) < lo) and np.all(bmax.max(axis=0) > hi)
    # memory exactly accounted: ranges + refs + triangles
    assert g.stats["memory_bytes"] == cells * 8 + len(refs) * 4 + s.num_triangles * 36
    assert set(g.stats["pass_seconds"]) >= {"count", "scan", "emit", "sort", "ranges"}


def test_build_is_deterministic():
    s = soup_scene(60)
    a, b = wa.build(s, "uniform_grid"), wa.build(s, "uniform_grid")
    for x, y in zip(grid_arrays(a), grid_arrays(b)):
        assert np.array_equal(x, y)


def test_cuboid_cells_and_flat_guard():
    s = make_scene("flat")
    g = wa.build(s, "uniform_grid", density=2.0)
    res = np.array(g.stats["resolution"])
    lo, hi = s.bounds
    flat_axis = int(np.argmin(hi - lo))
    assert res[flat_axis] == 1 and np.prod(res) >= s.num_triangles  # the plane still gets ~2N cells
    # long thin box: cells stay roughly cubes
    v = np.array([[0, 0, 0], [100, 0, 0], [0, 1, 1], [100, 1, 1]], np.float32)
    g = wa.build(wa.Scene(v, [[0, 1, 2], [1, 3, 2]] * 50), "uniform_grid", density=4.0)
    size = np.array(g.stats["cell_size"])
    assert size.max() / size.min() < 2.0


# ------------------------------------------------------------------ agreement with brute_force
def agree(scene, o, d, tmin=0.0, tmax=np.inf, triangle_test="watertight", **params):
    g = wa.build(scene, "uniform_grid", triangle_test=triangle_test, **params)
    bf = wa.build(scene, "brute_force", triangle_test=triangle_test)
    for any_hit in (False, True):
        hg = g.trace(o, d, tmin, tmax, any_hit=any_hit)
        hb = bf.trace(o, d, tmin, tmax, any_hit=any_hit)
        # the same triangle test on the same rays: the set of hit rays is identical
        assert np.array_equal(hg.prim >= 0, hb.prim >= 0), f"any_hit={any_hit}: {np.flatnonzero((hg.prim >= 0) != (hb.prim >= 0))[:10]}"
        if not any_hit:
            hit = hb.prim >= 0
            assert np.array_equal(hg.t[hit], hb.t[hit]), "closest t differs from brute force"
            cmp = wa.compare(hg, hb, scene, o, d, tmin, tmax)
            assert cmp.ours_wrong == 0, cmp
        else:
            hit = hg.prim >= 0
            assert np.all((hg.t[hit] >= np.broadcast_to(tmin, hg.t.shape)[hit]) & (hg.t[hit] < np.broadcast_to(tmax, hg.t.shape)[hit]))
        assert np.all(hg.cost[hg.prim >= 0] >= 2)
    return g


@pytest.mark.parametrize("mailbox", [False, True])
@pytest.mark.parametrize("triangle_test", ["watertight", "fast"])
def test_agrees_with_brute_force_soup(mailbox, triangle_test):
    rng = np.random.default_rng(SEED)
    s = soup_scene(300, size=0.3)
    o, d = conftest.random_box_rays(s, rng, 3000, grow=0.1)
    agree(s, o, d, triangle_test=triangle_test, mailbox=mailbox, density=3.0)


@pytest.mark.parametrize("mailbox", [False, True])
def test_agrees_with_brute_force_sphere_intervals(mailbox):
    rng = np.random.default_rng(SEED + 1)
    s = make_scene("sphere", subdivisions=3)
    n = 3000
    o = box_points(s, rng, n, grow=0.5)
    d = unit(rng.normal(size=(n, 3))) * rng.uniform(0.1, 10.0, (n, 1)).astype(np.float32)  # not unit
    tmin = rng.uniform(0.0, 0.5, n).astype(np.float32)
    tmax = np.where(rng.random(n) < 0.5, np.inf, rng.uniform(0.5, 3.0, n)).astype(np.float32)
    agree(s, o, d, tmin, tmax, mailbox=mailbox)


def test_agrees_on_slivers_and_big_triangles():
    rng = np.random.default_rng(SEED + 2)
    s = make_scene("slivers", n=300)
    o = box_points(s, rng, 2000)
    agree(s, o, unit(rng.normal(size=(2000, 3))), density=8.0)
    big = soup_scene(20, size=3.0)  # each triangle spans many cells
    agree(big, box_points(big, rng, 2000), unit(rng.normal(size=(2000, 3))), density=50.0, mailbox=True)


# ------------------------------------------------------------------ robustness
def test_closed_sphere_from_inside_no_escapes():
    rng = np.random.default_rng(SEED + 3)
    s = make_scene("sphere", subdivisions=3)
    tri = s.tri_vertices.astype(np.float64)
    # aim at vertices and edge midpoints (shared by several triangles) and at random directions
    targets = np.concatenate([tri[:, 0], 0.5 * (tri[:, 0] + tri[:, 1]), unit(rng.normal(size=(2000, 3)))])
    for o0 in ([0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [0.0, 0.5, 0.0]):
        o = np.broadcast_to(np.array(o0, np.float32), targets.shape).copy()
        d = (targets - o).astype(np.float32)
        for mailbox in (False, True):
            g = wa.build(s, "uniform_grid", mailbox=mailbox, density=4.0)
            for any_hit in (False, True):
                h = g.trace(o, d, any_hit=any_hit)
                assert np.all(h.prim >= 0), f"{int((h.prim < 0).sum())} escapes from {o0}"


def test_axis_parallel_signed_zero():
    rng = np.random.default_rng(SEED + 4)
    s = soup_scene(200, size=0.3)
    o = box_points(s, rng, 300, grow=0.0)
    dirs = []
    for k in range(3):
        for sign in (1.0, -1.0):
            for zero in (0.0, -0.0):
                d = np.full(3, zero, np.float32)
                d[k] = sign
                dirs.append(d)
    o = np.repeat(o, len(dirs), axis=0)
    d = np.tile(np.array(dirs), (300, 1))
    assert np.any(np.signbit(d) & (d == 0))
    agree(s, o, d)
    agree(s, o, d, mailbox=True)
    # from outside the box, along each axis, towards the scene
    sph = make_scene("sphere", subdivisions=2)
    o2 = np.array([[-3, 0.1, -0.0], [3, -0.0, 0.2], [0.0, -3, -0.0], [-0.0, 3, 0.1], [0.1, 0.0, -3], [-0.0, 0.2, 3]], np.float32)
    d2 = np.array([[1, 0, -0.0], [-1, -0.0, 0], [-0.0, 1, 0], [0, -1, -0.0], [-0.0, 0, 1], [0, -0.0, -1]], np.float32)
    h = wa.build(sph, "uniform_grid").trace(o2, d2)
    assert np.all(h.prim >= 0)
    agree(sph, o2, d2)


def test_origins_on_cell_planes():
    rng = np.random.default_rng(SEED + 5)
    s = soup_scene(200, size=0.3)
    g = wa.build(s, "uniform_grid", density=3.0)
    lo = np.array(g.stats["grid_lo"], np.float32)
    size = np.array(g.stats["cell_size"], np.float32)
    res = np.array(g.stats["resolution"])
    n = 3000
    o = box_points(s, rng, n, grow=0.0)
    k = rng.integers(0, 3, n)
    i = rng.integers(0, res[k] + 1)  # includes the grid box faces
    o[np.arange(n), k] = lo[k] + i.astype(np.float32) * size[k]
    d = unit(rng.normal(size=(n, 3)))
    ax = rng.random(n) < 0.3  # some axis-parallel, lying in or leaving the plane
    d[ax] = 0.0
    d[ax, rng.integers(0, 3, int(ax.sum()))] = rng.choice([-1.0, 1.0], int(ax.sum()))
    agree(s, o, d, density=3.0)
    agree(s, o, d, density=3.0, mailbox=True)


def test_triangles_in_cell_planes():
    rng = np.random.default_rng(SEED + 6)
    s0 = soup_scene(100, size=0.3)
    # same N and bounds as the final scene, so both get the same grid
    v = s0.tri_vertices.copy()
    v = np.concatenate([v, v[:4]])
    g0 = wa.build(wa.Scene(v.reshape(-1, 3), np.arange(v.shape[0] * 3).reshape(-1, 3)), "uniform_grid", density=2.0)
    lo = np.array(g0.stats["grid_lo"], np.float32)
    size = np.array(g0.stats["cell_size"], np.float32)
    res = np.array(g0.stats["resolution"])
    for j in range(4):
        k = j % 3
        plane = lo[k] + np.float32(res[k] // 2 + j % 2) * size[k]
        t = 0.25 + rng.random((3, 3)).astype(np.float32) * 0.5
        t[:, k] = plane
        v[100 + j] = t
    s = wa.Scene(v.reshape(-1, 3), np.arange(v.shape[0] * 3).reshape(-1, 3))
    g = wa.build(s, "uniform_grid", density=2.0)
    assert g.stats["resolution"] == g0.stats["resolution"] and g.stats["grid_lo"] == g0.stats["grid_lo"]
    o = box_points(s, rng, 3000)
    agree(s, o, unit(rng.normal(size=(3000, 3))), density=2.0)


def test_flat_scene():
    rng = np.random.default_rng(SEED + 7)
    s = make_scene("flat")
    lo, hi = s.bounds
    n = 2000
    o = box_points(s, rng, n, grow=0.2)
    d = unit(rng.normal(size=(n, 3)))
    k = int(np.argmin(hi - lo))
    d[:200] = 0.0
    d[:200, k] = np.where(np.arange(200) % 2 == 0, 1.0, -1.0)  # perpendicular, others -0.0/+0.0
    d[:100, (k + 1) % 3] = -0.0
    agree(s, o, d)


def test_misses_outside_cost_zero_and_threads():
    s = soup_scene(200)
    g = wa.build(s, "uniform_grid")
    h = g.trace(np.array([[10.0, 10.0, 10.0]], np.float32), np.array([[1.0, 0.0, 0.0]], np.float32))
    assert h.prim[0] == -1 and h.cost[0] == 0 and np.isinf(h.t[0])
    rng = np.random.default_rng(SEED)
    o = box_points(s, rng, 5000)
    d = unit(rng.normal(size=(5000, 3)))
    a, b = g.trace(o, d, threads=1), g.trace(o, d, threads=2)
    assert np.array_equal(a.t, b.t) and np.array_equal(a.prim, b.prim) and np.array_equal(a.cost, b.cost)


# ------------------------------------------------------------------ parameters
@pytest.mark.parametrize("params", [
    dict(density=0.0), dict(density=-1.0), dict(density=float("nan")), dict(density=float("inf")),
    dict(max_resolution=0), dict(max_memory_bytes=0), dict(max_memory_bytes=1000),
    dict(density=1e9),
])
def test_bad_params_raise_value_error(params):
    with pytest.raises(ValueError):
        wa.build(soup_scene(50), "uniform_grid", **params)


@pytest.mark.parametrize("params", [dict(density="2"), dict(mailbox="yes"), dict(max_resolution=2.5), dict(cells=3)])
def test_bad_param_types_raise_type_error(params):
    with pytest.raises(TypeError):
        wa.build(soup_scene(50), "uniform_grid", **params)


def test_memory_budget_checked_after_count():
    s = soup_scene(50, size=2.0)  # large triangles: many more references than triangles
    g = wa.build(s, "uniform_grid", density=20.0)
    exact = g.stats["memory_bytes"]
    refs = g.stats["references"]
    build_extra = g.stats["cells"] * 4  # the CSR offsets the ranges are made from
    # enough for cells + N refs (the pre-check), not for the actual references and their sort
    budget = exact + build_extra - refs * 4 + s.num_triangles * 20 + 1
    with pytest.raises(ValueError, match="max_memory_bytes"):
        wa.build(s, "uniform_grid", density=20.0, max_memory_bytes=budget)
    wa.build(s, "uniform_grid", density=20.0, max_memory_bytes=exact + build_extra + refs * 16)


# ------------------------------------------------------------------ in-kernel use from a user kernel
def test_user_kernel_calls_in_kernel_query():
    rng = np.random.default_rng(SEED + 8)
    s = make_scene("sphere", subdivisions=2)
    g = wa.build(s, "uniform_grid")
    n = 2000
    o = box_points(s, rng, n, grow=0.5)
    d = unit(rng.normal(size=(n, 3)))
    # the module-level named funcs (what the docs show), not query_funcs()
    ref = conftest.assert_user_kernel_matches_trace(g, o, d, uniform_grid_closest_hit, uniform_grid_any_hit)
    assert 0 < (ref.prim >= 0).sum() < n


# ------------------------------------------------------------------ issue 9: conservative traversal
# The traversal walks the cells that the ray widened by its rounding error touches: a small dense
# object seen from far away, origins exactly on the real cell planes with rays lying in them, and
# interval ends at the hit must give exactly what brute force with the same triangle test gives
# (conftest.assert_finds_what_its_test_finds: same hit/miss, same closest t, oracle-judged excuses).

from conftest import assert_finds_what_its_test_finds, build_cached, unit, warp_grid_planes

def test_issue9_declared_planes_are_bit_exact():
    """planes() returns exactly what the traversal computes: grid_plane(lo, cell_size, i), all i."""
    g = wa.build(make_scene("room", seed=0, n_boxes=2, n_spheres=1, sphere_subdivisions=2), KIND)
    planes = g.planes(10**6)
    for k in range(3):
        n = int(g.stats["resolution"][k])
        ref = warp_grid_planes(g.stats["grid_lo"][k], g.stats["cell_size"][k], np.arange(n + 1))
        assert np.array_equal(planes[k], ref)
        assert len(g.planes()[k]) <= 64
