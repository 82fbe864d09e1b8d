"""hierarchical_grid: the layers are uniform grids over their own triangles (each layer equals the
uniform grid built on its triangles alone), the triangles are split by size (disjoint, every one in a
layer, bigger triangles in later layers), the grouping follows the scene's statistics (scale
invariant, empty groups make no layer), ray-by-ray agreement with brute_force for every layer count,
bad parameters and the memory budget."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel.kernels import hierarchical_grid as K
from warp_accel.scenes.procedural import make_scene

from conftest import check_against

KIND = "hierarchical_grid"


def stadium(ratio=1000.0):
    return make_scene("stadium", subdivisions=3, ratio=ratio)


def random_rays(scene, seed, n):
    rng = np.random.default_rng(seed)
    lo, hi = scene.bounds
    o = (lo + rng.random((n, 3)) * (hi - lo)).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    return o, d


def toward(scene, target_lo, target_hi, seed, n):
    """Rays from random points of the scene box toward random points of [target_lo, target_hi]."""
    rng = np.random.default_rng(seed)
    lo, hi = scene.bounds
    o = lo + rng.random((n, 3)) * (hi - lo)
    t = np.asarray(target_lo) + rng.random((n, 3)) * (np.asarray(target_hi) - np.asarray(target_lo))
    return o.astype(np.float32), (t - o).astype(np.float32)


def layers_of(g):
    h = g.handle
    return [getattr(h, f) for f in ("l0", "l1", "l2")[: g.stats["layers"]]]


def layer_prims(layer):
    return np.unique(layer.refs.numpy()[: int(layer.ranges.numpy()[:, 1].max())])


def assert_clean(result):
    """check_against's (Comparison, hits): the same triangle test as brute force, so the same hits."""
    cmp, hits = result
    assert cmp.hit_miss == 0 and cmp.t_diff == 0 and cmp.ours_wrong == 0, cmp
    assert hits.capped == 0


# ------------------------------------------------------------------ structure
def test_stadium_layers_split_by_size():
    s = stadium()
    g = wa.build(s, KIND)
    n = s.num_triangles
    assert g.stats["layers"] >= 2  # teapot and stadium walls apart: the case the structure is for
    assert g.stats["model_cost"] < g.stats["model_cost_one_layer"]
    prims = [layer_prims(L) for L in layers_of(g)]
    allp = np.concatenate(prims)
    assert len(allp) == len(np.unique(allp)) == n  # disjoint, every triangle in a layer
    tv = s.vertices[s.faces].astype(np.float64)
    size = (tv.max(1) - tv.min(1)).max(1)
    for a, b in zip(prims, prims[1:]):  # finest layer first
        assert size[a].max() <= size[b].min() * 2 ** 0.25 + 1e-12
    walls = np.flatnonzero(size > 100.0)
    assert len(walls) == 12 and np.isin(walls, prims[-1]).all()
    # each layer's box is the box of its own triangles (padded), not the scene box
    for L, p, st in zip(layers_of(g), prims, g.stats["layer_stats"]):
        lo = np.array([L.lo[k] for k in range(3)])
        hi = np.array(st["grid_hi"])
        tlo, thi = tv[p].reshape(-1, 3).min(0), tv[p].reshape(-1, 3).max(0)
        assert (lo <= tlo).all() and (hi >= thi).all()
        assert (hi - lo <= (thi - tlo) * 1.01 + 1e-3 * (thi - tlo).max() + 1e-30).all()
        assert st["triangles"] == len(p)


@pytest.mark.parametrize("layers", [None, 2, 3])
def test_each_layer_is_the_uniform_grid_of_its_triangles(layers):
    s = stadium()
    g = wa.build(s, KIND, layers=layers)
    for L in layers_of(g):
        p = layer_prims(L)
        sub = wa.Scene(s.vertices, s.faces[p])
        u = wa.build(sub, "uniform_grid", density=g.stats["density"]).handle
        assert [L.res[k] for k in range(3)] == [u.res[k] for k in range(3)]
        assert [L.lo[k] for k in range(3)] == [u.lo[k] for k in range(3)]
        assert [L.cell_size[k] for k in range(3)] == [u.cell_size[k] for k in range(3)]
        np.testing.assert_array_equal(L.ranges.numpy(), u.ranges.numpy())
        m = int(u.ranges.numpy()[:, 1].max())
        np.testing.assert_array_equal(L.refs.numpy()[:m], p[u.refs.numpy()[:m]])


def test_grouping_is_scale_invariant_and_deterministic():
    a = wa.build(stadium(), KIND)
    b = wa.build(wa.Scene(stadium().vertices * np.float32(1024.0), stadium().faces), KIND)
    c = wa.build(stadium(), KIND)
    assert [L["triangles"] for L in a.stats["layer_stats"]] == [L["triangles"] for L in b.stats["layer_stats"]]
    for x, y in zip(layers_of(a), layers_of(c)):
        np.testing.assert_array_equal(x.ranges.numpy(), y.ranges.numpy())
        np.testing.assert_array_equal(x.refs.numpy(), y.refs.numpy())


def test_one_size_one_layer():
    """A scene of equal triangles fills one size bin: even 3 layers asked for give one (no empty layer)."""
    rng = np.random.default_rng(3)
    base = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0]], np.float32)
    v = (base[None] + rng.random((200, 1, 3)).astype(np.float32)).reshape(-1, 3)
    s = wa.Scene(v, np.arange(600).reshape(-1, 3))
    for layers in (None, 3):
        g = wa.build(s, KIND, layers=layers)
        assert g.stats["layers"] == 1 and g.stats["layer_stats"][0]["triangles"] == 200


def test_planes_are_every_layers_cell_planes():
    g = wa.build(stadium(), KIND)
    planes = g.planes(max_per_axis=1 << 20)
    for L in layers_of(g):
        for k in range(3):
            idx = np.arange(L.res[k] + 1).astype(np.float32)
            want = (np.float32(L.lo[k]) + idx * np.float32(L.cell_size[k])).astype(np.float32)
            assert np.isin(want, planes[k]).all()
    few = g.planes()
    assert all(len(p) <= 64 for p in few)


# ------------------------------------------------------------------ rays vs brute force
@pytest.mark.parametrize("layers", [None, 1, 2, 3])
@pytest.mark.parametrize("any_hit", [False, True])
def test_stadium_vs_brute_force(layers, any_hit):
    s = stadium()
    o, d = random_rays(s, 5, 600)
    o2, d2 = toward(s, (-0.7, 0.0, -0.7), (0.7, 0.8, 0.7), 6, 600)  # at the teapot
    o, d = np.concatenate([o, o2]), np.concatenate([d, d2])
    assert_clean(check_against(s, KIND, o, d, any_hit=any_hit, layers=layers))


@pytest.mark.parametrize("name, kw", [("room", {}), ("soup", {"n": 2000}), ("flat", {"res": 32})])
def test_procedural_vs_brute_force(name, kw):
    s = make_scene(name, **kw)
    o, d = random_rays(s, 7, 500)
    for params in ({}, {"layers": 3, "mailbox": False}):
        assert_clean(check_against(s, KIND, o, d, **params))
        assert_clean(check_against(s, KIND, o, d, any_hit=True, **params))


def test_intervals_clip_every_layer():
    s = stadium()
    o, d = toward(s, (-0.7, 0.0, -0.7), (0.7, 0.8, 0.7), 8, 1000)
    rng = np.random.default_rng(9)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    t0 = rng.random(1000).astype(np.float32) * 300
    t1 = (t0 + rng.random(1000) * 400).astype(np.float32)
    assert_clean(check_against(s, KIND, o, d, tmin=t0, tmax=t1))
    assert_clean(check_against(s, KIND, o, d, tmin=t0, tmax=t1, any_hit=True))


# ------------------------------------------------------------------ parameters and budget
@pytest.mark.parametrize("params, exc", [
    ({"density": 0.0}, ValueError), ({"density": "3"}, TypeError), ({"layers": 0}, ValueError),
    ({"layers": K.MAX_LAYERS + 1}, ValueError), ({"layers": 1.5}, TypeError), ({"max_resolution": 0}, ValueError),
    ({"mailbox": 1}, TypeError), ({"max_memory_bytes": -1}, ValueError), ({"levels": 2}, TypeError),
])
def test_bad_params(params, exc):
    with pytest.raises(exc):
        wa.build(stadium(), KIND, **params)


def test_memory_limit_refuses_before_allocating():
    s = stadium()
    need = wa.build(s, KIND).stats["memory_bytes"]
    with pytest.raises(wa.params.BudgetError, match="max_memory_bytes"):
        wa.build(s, KIND, max_memory_bytes=need // 4)
    with pytest.raises(MemoryError, match="density"):
        wa.build(s, KIND, density=1e6, max_memory_bytes=2**26)
